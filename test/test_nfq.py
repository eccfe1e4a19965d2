"""The MORL-NFQ learner: learning on synthetic MDPs, variants, reconfiguration, seeds, checkpoints, bad input."""
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from morl_control.learning.checkpoint import CheckpointError, payload_digest
from morl_control.learning.evaluation import expectation_deviation
from morl_control.learning.nfq import BatchedMorlNfq, ConfigError, EpisodeError, LearnerConfig, MorlNfq
from morl_control.learning.qfunction import LbfgsSettings
from morl_interfaces.scalarization import WeightsError, harmonic_mean

from synthetic_mdp import NORMALIZER, ConflictMdp, MatchingMdp, run_learner

SMALL = dict(hidden_layers=((5,), (10, 10), (20, 20), (20, 20), (20, 20)), lbfgs=LbfgsSettings(max_iter=60))


def paper(**settings) -> LearnerConfig:
    """The paper preset with ``settings`` changed (the tests of the paper's method)."""
    return replace(LearnerConfig.paper(), **settings)


def greedy_value(learner, mdp, n=400, weights=(5.0, 5.0)):
    _, _, rewards = mdp.run(lambda t, rows: learner.greedy_actions(t, rows[None])[0], n)
    return float(harmonic_mean(rewards, np.asarray(weights, float)).mean())


def episode(mdp_seed=0):
    """One valid episode (observations, actions, reward) from the matching MDP."""
    obs, act, rew = MatchingMdp(mdp_seed).run(lambda t, rows: np.full(len(rows), 2), 1)
    return obs[0], act[0], rew[0]


@pytest.mark.parametrize("update", ["off_policy", "on_policy"])
def test_both_update_modes_learn_the_optimal_policy(update):
    learner = MorlNfq(paper(update=update, retrain_every=25, **SMALL), (5, 5), seed=1, normalizer=NORMALIZER)
    run_learner(learner, MatchingMdp(0), 250)
    value = greedy_value(learner, MatchingMdp(99))
    random_rewards = MatchingMdp(98).run(lambda t, rows: np.random.default_rng(t).integers(0, 7, len(rows)), 400)[2]
    random_value = float(harmonic_mean(random_rewards, np.array([5.0, 5.0])).mean())
    assert value >= 0.85 * MatchingMdp.optimal_value > random_value + 3.0, (value, random_value)
    # the greedy schedule is the known optimum for a revealed context
    obs = np.zeros((1, 4))
    obs[0, 3] = 10.0
    assert learner.greedy_action(0, obs[0]) in (2, 3, 4)


def test_one_hot_action_input_learns_the_optimal_policy():
    config = paper(action_input="one_hot", retrain_every=25, **SMALL)
    learner = MorlNfq(config, (5, 5), seed=1, normalizer=NORMALIZER)
    assert [s.n_inputs for s in config.network_specs()] == [4 + 7] * 5  # the row state, one input per action
    run_learner(learner, MatchingMdp(0), 250)
    assert greedy_value(learner, MatchingMdp(99)) >= 0.85 * MatchingMdp.optimal_value
    history = LearnerConfig(action_input="one_hot")
    assert [s.n_inputs for s in history.network_specs()] == [4 * (t + 1) + 7 for t in range(5)]
    assert [s.n_inputs for s in LearnerConfig(action_input="bhf").network_specs()] == [4 * (t + 1) + 1
                                                                                       for t in range(5)]


def test_expectation_deviation_off_policy_biased_on_policy_unbiased():
    config = dict(retrain_every=25, epsilon0=0.3, epsilon_decay=0.0, **SMALL)
    deviations = {}
    for update in ("off_policy", "on_policy"):
        learner = MorlNfq(paper(update=update, **config), (5, 5), seed=1, normalizer=NORMALIZER)
        rewards, q_taken = run_learner(learner, ConflictMdp(0, noise=0.3), 250)
        deviations[update] = expectation_deviation(q_taken, rewards, (5, 5))[100:]  # after warm-up
    off, on = deviations["off_policy"], deviations["on_policy"]
    sem = lambda d: d.std(0, ddof=1) / np.sqrt(len(d))  # noqa: E731
    # off-policy: positive bias, growing with the estimation horizon T - t (paper, Fig. 5)
    assert np.all(off.mean(0)[:4] > 5 * sem(off)[:4])
    assert np.all(np.diff(off.mean(0)[:4]) < 0)
    # on-policy: mean near zero, far below the off-policy bias
    assert np.all(np.abs(on.mean(0)) < 0.3)
    assert np.abs(on.mean(0)[:3]).max() < 0.15 * off.mean(0)[:3].min()


@pytest.mark.parametrize("variant", ["morl", "relabelled"])  # vector and scalar Q networks
def test_batched_learners_equal_each_learner_alone(variant):
    config = paper(variant=variant, retrain_every=10, update="on_policy", **SMALL)
    seeds = [11, 12, 13, 14]
    batch = BatchedMorlNfq(config, 4, [[5, 5], [9, 1], [1, 9], [3, 7]], seeds, NORMALIZER)
    mdps = [MatchingMdp(100 + j) for j in range(4)]
    for _ in range(20):
        obs = np.zeros((4, 6, 4))
        obs[:, 0, 3] = 10.0
        actions = np.zeros((4, 5), dtype=np.int64)
        rewards = np.zeros((4, 2))
        # drive each learner's MDP with the batch's decisions, stage by stage
        contexts = [m.rng.integers(0, 2) for m in mdps]
        for t in range(5):
            actions[:, t] = batch.act(t, obs[:, t]).actions
            for j in range(len(mdps)):
                obs[j, t + 1] = [10 + 10 * contexts[j], t + 1, 0, (actions[j, t] + 1) * 20]
        rewards[:, 0] = 10 - 0.4 * np.abs(actions - 3).sum(1)
        rewards[:, 1] = 10 - 0.2 * np.abs(actions - 1).sum(1)
        if batch.record_episodes(obs, actions, rewards):
            batch.retrain()
        if _ == 0:
            recorded = (obs.copy(), actions.copy(), rewards.copy())
    for j, seed in enumerate(seeds):
        alone = MorlNfq(config, batch.weights[j], seed, NORMALIZER)
        o, a, r = batch.dataset(j)
        for e in range(len(a)):
            for t in range(5):
                assert alone.act(t, o[e, t]).action == a[e, t]
            if alone.record_episode(o[e], a[e], r[e]):
                alone.retrain()
        for t in range(5):  # bitwise: one torch thread, alignment-independent kernels (decisions L5, L16)
            assert torch.equal(alone.models.thetas[t][0], batch.models.thetas[t][j])
    assert recorded[1].shape == (4, 5)


def test_same_seed_same_results_and_different_seed_differs():
    def run(seed):
        learner = MorlNfq(paper(retrain_every=10, **SMALL), (5, 5), seed=seed, normalizer=NORMALIZER)
        rewards, q = run_learner(learner, MatchingMdp(3), 20)
        return rewards, q, learner.models.thetas[2]

    a, b, c = run(7), run(7), run(8)
    assert all(np.array_equal(x, y) for x, y in zip(a[:2], b[:2], strict=True)) and torch.equal(a[2], b[2])
    assert not torch.equal(a[2], c[2])


def test_reconfiguration_keeps_data_and_baseline_empties_it():
    morl = MorlNfq(paper(retrain_every=10, **SMALL), (9, 1), seed=0, normalizer=NORMALIZER)
    base = MorlNfq(paper(variant="baseline", retrain_every=10, **SMALL), (9, 1), seed=0, normalizer=NORMALIZER)
    for learner in (morl, base):
        run_learner(learner, MatchingMdp(0), 20)
        assert learner.dataset_size == 20 and learner.models.trained[0]
    thetas_before = [t.clone() for t in morl.models.thetas]
    assert morl.set_weights((1, 9)) and base.set_weights((1, 9))
    assert morl.dataset_size == 20 and morl.task_episode == 0 and morl.episode_count == 20
    assert all(torch.equal(a, b) for a, b in zip(thetas_before, morl.models.thetas, strict=True))
    assert base.dataset_size == 0 and not base.models.trained[0]
    assert np.all(base.act(2, np.ones(4)).q_table == 0.0)
    # the same weights again are no new task
    assert not morl.set_weights((1, 9))


def test_relabelled_targets_follow_new_weights():
    learner = MorlNfq(paper(variant="relabelled", retrain_every=40, epsilon0=1.0, epsilon_decay=0.0, **SMALL),
                      (9, 1), seed=0, normalizer=NORMALIZER)
    run_learner(learner, ConflictMdp(0), 40)
    obs, actions, rewards = learner.dataset(0)
    h_old, h_new = (harmonic_mean(rewards, np.asarray(w, float)) for w in ((9, 1), (1, 9)))

    def q4_error(expected):
        q = learner.q_values(4, obs[None, :, 4])[0]
        return np.abs(q[np.arange(len(actions)), actions[:, 4], 0] - expected).mean()

    alpha = learner.config.learning_rate
    first = alpha * h_old  # Q_old = 0 before the first training
    assert q4_error(first) < 0.2 < q4_error(alpha * h_new)
    learner.set_weights((1, 9))
    for _ in range(3):
        learner.retrain()
    assert learner.dataset_size == 40
    expected = (1 - alpha) ** 3 * first + (1 - (1 - alpha) ** 3) * h_new
    assert q4_error(expected) < 0.2 < q4_error(h_old)


def test_weight_conditioned_serves_a_new_weight_zero_shot():
    learner = MorlNfq(paper(variant="weight_conditioned", retrain_every=60, epsilon0=1.0, epsilon_decay=0.0,
                                    **SMALL), (5, 5), seed=0, normalizer=NORMALIZER)
    run_learner(learner, ConflictMdp(0), 60)
    start = np.array([0.0, 0.0, 0.0, 10.0])
    learner.set_weights((9, 1))
    infeed_first = [learner.greedy_action(0, start)]
    learner.set_weights((1, 9))
    thickness_first = [learner.greedy_action(0, start)]
    assert infeed_first[0] > thickness_first[0]  # infeed reward grows with the BHF


def test_background_retrain_acts_on_old_models_until_installed():
    learner = MorlNfq(paper(retrain_every=10, **SMALL), (5, 5), seed=0, normalizer=NORMALIZER)
    mdp = MatchingMdp(0)
    for _ in range(10):
        obs, act, rew = mdp.run(lambda t, rows: np.zeros(len(rows), dtype=int), 1)
        due = learner.record_episode(obs[0], act[0], rew[0])
    assert due
    models = learner.compute_retrain()
    assert not learner.models.trained[0] and np.all(learner.act(1, obs[0, 1]).q_table == 0)
    learner.install_models(models)
    assert learner.models.trained[0] and np.any(learner.act(1, obs[0, 1]).q_table != 0)


@pytest.mark.parametrize("base", [LearnerConfig.paper(), LearnerConfig(), LearnerConfig(action_input="one_hot"),
                                  LearnerConfig(action_input="bhf")], ids=["paper", "default", "one_hot", "bhf"])
def test_checkpoint_round_trip_continues_identically(tmp_path, base):
    learner = MorlNfq(replace(base, retrain_every=15, update="on_policy", **SMALL), (3, 7), seed=5,
                      normalizer=NORMALIZER)
    run_learner(learner, MatchingMdp(0), 20)
    learner.set_weights((6, 4))
    run_learner(learner, MatchingMdp(1), 5)
    path = tmp_path / "learner.pt"
    learner.save(path)
    loaded = MorlNfq.load(path)
    assert loaded.episode_count == 25 and loaded.task_episode == 5 and loaded.weights.tolist() == [[6.0, 4.0]]
    a = run_learner(learner, MatchingMdp(2), 20)
    b = run_learner(loaded, MatchingMdp(2), 20)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert all(torch.equal(x, y) for x, y in zip(learner.models.thetas, loaded.models.thetas, strict=True))


def drop_config_key(path, key: str) -> None:
    """Rewrite a checkpoint (signed again) as one saved before the config had ``key``."""
    payload = torch.load(path, weights_only=True)
    meta = json.loads(payload["metadata_json"])
    del meta["config"][key]
    payload["metadata_json"] = json.dumps(meta)
    payload["digest"] = payload_digest(payload)
    torch.save(payload, path)


def test_a_checkpoint_config_without_action_input_loads_with_the_bhf_input(tmp_path):
    learner = MorlNfq(paper(retrain_every=15, **SMALL), (5, 5), seed=2, normalizer=NORMALIZER)
    run_learner(learner, MatchingMdp(0), 15)
    path = tmp_path / "learner.pt"
    learner.save(path)
    drop_config_key(path, "action_input")
    loaded = MorlNfq.load(path)
    assert LearnerConfig().action_input == "one_hot" and loaded.config.action_input == "bhf"
    np.testing.assert_array_equal(loaded.q_values(4, np.ones((1, 2, 4))), learner.q_values(4, np.ones((1, 2, 4))))


def test_a_checkpoint_config_without_pessimism_loads_with_the_cautionless_goal_policy(tmp_path):
    learner = MorlNfq(LearnerConfig(retrain_every=15, pessimism=0.0, **SMALL), (5, 5), seed=2, normalizer=NORMALIZER)
    run_learner(learner, MatchingMdp(0), 15)
    path = tmp_path / "learner.pt"
    learner.save(path)
    drop_config_key(path, "pessimism")
    loaded = MorlNfq.load(path)
    assert LearnerConfig().pessimism == 0.5 and loaded.config.pessimism == 0.0
    rows = np.random.default_rng(0).uniform(size=(1, 50, 4))
    np.testing.assert_array_equal(loaded.greedy_actions(0, rows), learner.greedy_actions(0, rows))


def test_batched_checkpoint_round_trip(tmp_path):
    batch = BatchedMorlNfq(paper(variant="baseline", retrain_every=5, **SMALL), 2, (5, 5), 3, NORMALIZER)
    obs, act, rew = episode()
    for _ in range(5):
        batch.record_episodes(np.stack([obs, obs]), np.stack([act, act]), np.stack([rew, rew]))
    batch.retrain()
    batch.set_weights((2, 8), learners=[1])
    batch.save(tmp_path / "b.pt")
    loaded = BatchedMorlNfq.load(tmp_path / "b.pt")
    assert loaded.dataset_sizes.tolist() == [5, 0] and loaded.models.trained.tolist() == [True, False]
    np.testing.assert_array_equal(loaded.q_values(3, np.ones((2, 3, 4))), batch.q_values(3, np.ones((2, 3, 4))))


def test_tampered_foreign_and_missing_checkpoints_raise_clear_errors(tmp_path):
    learner = MorlNfq(paper(**SMALL), seed=0, normalizer=NORMALIZER)
    learner.record_episode(*episode())
    path = tmp_path / "ok.pt"
    learner.save(path)
    data = bytearray(path.read_bytes())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(CheckpointError, match="not a readable"):
        MorlNfq.load(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="not a morl_nfq_checkpoint"):
        MorlNfq.load(foreign)
    pickled = tmp_path / "pickled.pt"
    torch.save({"format": "morl_nfq_checkpoint", "obj": LearnerConfig()}, pickled)  # arbitrary object: refused
    with pytest.raises(CheckpointError):
        MorlNfq.load(pickled)
    payload = torch.load(path, weights_only=True)
    payload["version"] = 99
    torch.save(payload, tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="version 99"):
        MorlNfq.load(tmp_path / "v99.pt")
    payload = torch.load(path, weights_only=True)
    payload["theta_3"] = torch.zeros(1, 7)
    torch.save(payload, tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match="network 3"):
        MorlNfq.load(tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match="no such"):
        MorlNfq.load(tmp_path / "absent.pt")


@pytest.mark.parametrize("mutate, error, message", [
    (lambda o, a, r: (o * np.nan, a, r), EpisodeError, "NaN"),
    (lambda o, a, r: (o[:5], a, r), EpisodeError, "observations must have shape"),
    (lambda o, a, r: (o, a + 7, r), EpisodeError, "0..6"),
    (lambda o, a, r: (o, a - 1 - a, r), EpisodeError, "0..6"),
    (lambda o, a, r: (o, a + 0.5, r), EpisodeError, "integers"),
    (lambda o, a, r: (o, a, np.array([np.nan, 1.0])), EpisodeError, "reward"),
    (lambda o, a, r: (o, a, r[:1]), EpisodeError, "reward must have shape"),
])
def test_bad_episodes_raise_and_leave_data_unchanged(mutate, error, message):
    learner = MorlNfq(paper(**SMALL), seed=0, normalizer=NORMALIZER)
    good = episode()
    learner.record_episode(*good)
    before = learner.dataset(0)
    with pytest.raises(error, match=message):
        learner.record_episode(*mutate(*good))
    after = learner.dataset(0)
    assert learner.dataset_size == 1 and learner.episode_count == 1
    assert all(np.array_equal(x, y) for x, y in zip(before, after, strict=True))


@pytest.mark.parametrize("weights, message", [((np.nan, 1), "finite"), ((-1, 5), "non-negative"),
                                              ((0, 0), "all zero"), ((1, 2, 3), "2 components")])
def test_bad_weights_raise_and_change_nothing(weights, message):
    learner = MorlNfq(paper(**SMALL), (4, 6), seed=0, normalizer=NORMALIZER)
    learner.record_episode(*episode())
    with pytest.raises(WeightsError, match=message):
        learner.set_weights(weights)
    assert learner.weights.tolist() == [[4.0, 6.0]] and learner.dataset_size == 1
    with pytest.raises(WeightsError):
        MorlNfq(paper(**SMALL), weights, seed=0, normalizer=NORMALIZER)


def test_bad_act_arguments_raise():
    learner = MorlNfq(paper(**SMALL), seed=0, normalizer=NORMALIZER)
    with pytest.raises(EpisodeError, match="shape"):
        learner.act(0, np.zeros(3))
    with pytest.raises(EpisodeError, match="NaN"):
        learner.act(0, np.array([0, 0, np.nan, 0]))
    with pytest.raises(EpisodeError, match="stage"):
        learner.act(5, np.zeros(4))


def test_epsilon_schedule_restarts_per_task_and_explores_uniformly_before_training():
    learner = MorlNfq(paper(retrain_every=1000, **SMALL), (5, 5), seed=0, normalizer=NORMALIZER)
    obs, act, rew = episode()
    for _ in range(30):
        learner.record_episode(obs, act, rew)
    assert learner.act(0, obs[0]).epsilon == pytest.approx(0.1 * np.exp(-1e-3 * 30))
    learner.set_weights((2, 8))
    assert learner.act(0, obs[0]).epsilon == pytest.approx(0.1)
    # untrained Q is zero everywhere: random tie-breaking spreads the greedy choice over all actions
    actions = [learner.act(1, obs[1]).action for _ in range(300)]
    counts = np.bincount(actions, minlength=7)
    assert counts.min() > 20
    glob = MorlNfq(paper(epsilon_index="global", **SMALL), (5, 5), seed=0, normalizer=NORMALIZER)
    for _ in range(30):
        glob.record_episode(obs, act, rew)
    glob.set_weights((2, 8))
    assert glob.act(0, obs[0]).epsilon == pytest.approx(0.1 * np.exp(-1e-3 * 30))


def test_config_defaults_file_unknown_and_bad_keys(tmp_path):
    assert LearnerConfig.from_yaml() == LearnerConfig()
    config = LearnerConfig.from_dict({"update": "on_policy", "lbfgs": {"max_iter": 20}})
    assert config.update == "on_policy" and config.lbfgs.max_iter == 20 and config.learning_rate == 0.7
    assert LearnerConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match="learnin_rate"):
        LearnerConfig.from_dict({"learnin_rate": 0.5})
    with pytest.raises(ConfigError, match="lbfgs.max_iters"):
        LearnerConfig.from_dict({"lbfgs": {"max_iters": 5}})
    with pytest.raises(ConfigError, match="update"):
        LearnerConfig.from_dict({"update": "sarsa"})
    with pytest.raises(ConfigError, match="action_input"):
        LearnerConfig.from_dict({"action_input": "onehot"})
    assert LearnerConfig.paper().action_input == "bhf"
    with pytest.raises(ConfigError, match="retrain_every"):
        LearnerConfig.from_dict({"retrain_every": "often"})
    with pytest.raises(ConfigError, match="learning_rate"):
        LearnerConfig.from_dict({"learning_rate": 1.5})
    bad = tmp_path / "bad.yaml"
    bad.write_text("update: [unclosed")
    with pytest.raises(ConfigError, match="cannot read"):
        LearnerConfig.from_yaml(bad)


def test_retraining_in_small_prediction_and_fit_groups_changes_nothing(monkeypatch):
    import morl_control.learning.nfq as nfq_module
    import morl_control.learning.qfunction as qfunction_module

    def trained(group_rows, group_samples):
        monkeypatch.setattr(nfq_module, "PREDICT_GROUP_ROWS", group_rows)
        monkeypatch.setattr(qfunction_module, "MAX_GROUP_SAMPLES", group_samples)
        batch = BatchedMorlNfq(paper(variant="weight_conditioned", retrain_every=10, **SMALL), 3,
                               [[5, 5], [9, 1], [2, 8]], [1, 2, 3], NORMALIZER)
        obs, act, rew = episode()
        rng = np.random.default_rng(0)
        for _ in range(10):
            batch.record_episodes(obs + rng.uniform(0, 1, (3, 6, 4)), rng.integers(0, 7, (3, 5)),
                                  rew + rng.uniform(0, 1, (3, 2)))
        batch.retrain()
        return batch.models.thetas, batch.q_values(2, obs[None, :5].repeat(3, 0))

    whole_thetas, whole_q = trained(1 << 16, 1 << 20)
    grouped_thetas, grouped_q = trained(7 * 90, 90)  # one learner per prediction and fit group
    assert all(torch.equal(a, b) for a, b in zip(whole_thetas, grouped_thetas, strict=True))
    np.testing.assert_array_equal(whole_q, grouped_q)
