"""Learner settings beyond the paper's: the history state, data input scaling, warm starts, target
clipping, and the paper preset the study pins."""
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import morl_control.learning.nfq as nfq_module
from morl_control.learning.nfq import BatchedMorlNfq, ConfigError, EpisodeError, LearnerConfig, MorlNfq
from morl_control.learning.qfunction import LbfgsSettings, NetworkSpec, forward, init_parameters
from morl_interfaces.scalarization import harmonic_mean

from synthetic_mdp import NORMALIZER, MatchingMdp, run_learner

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(hidden_layers=((5,), (10, 10), (20, 20), (20, 20), (20, 20)), lbfgs=LbfgsSettings(max_iter=60))
PAPER_ROW = dict(state="row", input_scaling="range", action_input="bhf", warm_start=False, target_clip=False)
TINY_LONG_FIT = dict(hidden_layers=((5,), (5, 5), (10, 10), (10, 10), (10, 10)), lbfgs=LbfgsSettings(max_iter=100))


def paper_with(**settings) -> LearnerConfig:
    """The paper preset with the settings under test changed (one change at a time)."""
    return replace(LearnerConfig.paper(), **settings)


class RecallMdp:
    """A context c in {0, 1} shows only in the observation after stage 0; the optimal last action is
    1 + 4c and every other action is free. Only a learner that remembers row 1 can act on c at stage 4."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def run(self, policy, n: int):
        context = self.rng.integers(0, 2, size=n)
        obs = np.zeros((n, 6, 4))
        obs[:, 0, 3] = 10.0
        actions = np.zeros((n, 5), dtype=np.int64)
        for t in range(5):
            actions[:, t] = policy(t, obs[:, t])
            shown = 10.0 + 10.0 * context if t == 0 else np.full(n, 5.0)
            obs[:, t + 1] = np.stack([shown, np.full(n, t + 1.0), np.zeros(n), (actions[:, t] + 1) * 20.0], axis=1)
        miss = np.abs(actions[:, 4] - (1 + 4 * context)).astype(float)
        rewards = np.stack([10.0 - 1.5 * miss, 10.0 - 1.0 * miss], axis=1).clip(0.0, None)
        return obs, actions, rewards


def greedy_h(learner, mdp, n=400):
    _, _, rewards = mdp.run(lambda t, rows: learner.greedy_actions(t, rows[None])[0], n)
    return float(harmonic_mean(rewards, np.array([5.0, 5.0])).mean())


def fitted_offline(config, normalizer=NORMALIZER, episodes=100, seed=2):
    """One learner fitted once on episodes of uniformly random schedules."""
    learner = BatchedMorlNfq(config, 1, (5, 5), seed=seed, normalizer=normalizer)
    rng = np.random.default_rng(0)
    obs, act, rew = RecallMdp(0).run(lambda t, rows: rng.integers(0, 7, len(rows)), episodes)
    for e in range(episodes):
        learner.record_episodes(obs[e][None], act[e][None], rew[e][None])
    learner.retrain()
    return learner


def test_history_state_acts_on_an_observation_the_current_row_no_longer_shows():
    row, history = (greedy_h(fitted_offline(paper_with(state=state, input_scaling="data", **TINY_LONG_FIT)),
                             RecallMdp(9)) for state in ("row", "history"))
    # the row learner can only guess c at stage 4 (half the episodes miss by 4 levels)
    assert history >= 8.5 and row <= 7.7, (history, row)


def test_history_inputs_grow_by_one_row_per_stage():
    config = LearnerConfig(state="history", variant="weight_conditioned", action_input="bhf")
    assert [s.n_inputs for s in config.network_specs()] == [4 + 1 + 2, 8 + 1 + 2, 12 + 1 + 2, 16 + 1 + 2, 20 + 1 + 2]
    one_hot = LearnerConfig(state="history", variant="weight_conditioned")
    assert [s.n_inputs for s in one_hot.network_specs()] == [4 * (t + 1) + 7 + 2 for t in range(5)]
    assert [s.n_inputs for s in LearnerConfig(**PAPER_ROW).network_specs()] == [5] * 5


def trained_history_learner(n_learners=1):
    learner = BatchedMorlNfq(paper_with(state="history", retrain_every=30, epsilon0=0.5, **SMALL), n_learners,
                             (5, 5), seed=1, normalizer=NORMALIZER)
    mdp = RecallMdp(0)
    for _ in range(30):
        obs, act, rew = mdp.run(lambda t, rows: np.random.default_rng(t).integers(0, 7, len(rows)), n_learners)
        learner.record_episodes(obs, act, rew)
    learner.retrain()
    return learner


def test_history_state_remembers_the_episode_in_progress_and_stage_0_starts_a_new_one():
    learner = trained_history_learner()
    rows = [np.array([0.0, 0.0, 0.0, 10.0]), np.array([10.0, 1.0, 0.0, 40.0]), np.array([20.0, 1.0, 0.0, 40.0])]
    later = np.array([5.0, 2.0, 0.0, 60.0])
    tables = []
    for shown in rows[1:]:
        BatchedMorlNfq.act(learner, 0, rows[0][None])
        BatchedMorlNfq.act(learner, 1, shown[None])
        tables.append(BatchedMorlNfq.act(learner, 2, later[None]).q_tables[0])
    assert not np.allclose(tables[0], tables[1])  # the same row at stage 2, different episodes so far
    # a history given whole is what the learner remembered
    history = np.stack([rows[0], rows[2], later])[None, None]
    np.testing.assert_allclose(learner.q_values(2, history)[0, 0], tables[1])


def test_history_queries_need_the_earlier_stages_or_whole_histories():
    learner = trained_history_learner()
    rows = np.ones((1, 3, 4))
    with pytest.raises(EpisodeError, match="history state: stage 2"):
        learner.q_values(2, rows)
    learner.q_values(0, rows)
    learner.q_values(1, rows)
    stepped = learner.q_values(2, rows)
    np.testing.assert_array_equal(stepped, learner.q_values(2, np.ones((1, 3, 3, 4))))
    with pytest.raises(EpisodeError, match="history state: stage 3"):
        learner.q_values(3, np.ones((1, 5, 4)))  # other episodes than the ones walked through


def test_history_state_batch_equals_each_learner_alone():
    batch = trained_history_learner(3)
    for j in range(3):
        alone = BatchedMorlNfq(batch.config, 1, (5, 5), seed=[batch.seeds[j]], normalizer=NORMALIZER)
        o, a, r = batch.dataset(j)
        for e in range(len(a)):
            alone.record_episodes(o[e][None], a[e][None], r[e][None])
        alone.retrain()
        for t in range(5):
            assert torch.equal(alone.models.thetas[t][0], batch.models.thetas[t][j])


def test_importing_the_package_turns_on_mkls_reproducible_mode_and_keeps_a_callers_choice():
    probe = "import morl_control, os; print(os.environ['MKL_CBWR'])"
    env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    for preset, expected in ((None, "AUTO"), ("AVX2", "AVX2")):
        run_env = env if preset is None else {**env, "MKL_CBWR": preset}
        out = subprocess.run([sys.executable, "-c", probe], env=run_env, capture_output=True, text=True, check=True)
        assert out.stdout.strip() == expected


def test_ensemble_q_is_the_mean_of_independently_initialized_members():
    config = paper_with(state="history", input_scaling="data", ensemble=3, retrain_every=30, **SMALL)
    learner = fitted_offline(config, episodes=30)
    spec = learner._specs[4]
    assert spec.members == 3 and learner.models.thetas[4].shape == (1, 3 * spec.member.n_params)
    obs, _, _ = learner.dataset(0)
    members = learner.models.thetas[4].view(3, spec.member.n_params)
    assert not torch.equal(members[0], members[1])
    history = obs[None, :4, :5]
    q = learner.q_values(4, history)[0]  # (4 episodes, 7 actions, 2)
    x = learner._inputs(learner._stage_states(learner.normalizer(history), 4)[:, :, None].repeat(7, 2),
                        np.broadcast_to(np.arange(7), (1, 4, 7)), None).reshape(1, 28, -1)
    each = forward(spec.member, members, x.expand(3, -1, -1)).double().numpy() * 10.0
    np.testing.assert_allclose(q.reshape(28, 2), each.mean(0), rtol=1e-6, atol=1e-9)


def test_exploration_bonus_makes_explorative_choices_optimistic_where_members_disagree():
    bonus = 3.0
    config = paper_with(state="history", input_scaling="data", ensemble=3, retrain_every=30, epsilon0=0.0,
                        exploration_bonus=bonus, **SMALL)
    learner = fitted_offline(config, episodes=30)
    spec = learner._specs[4]
    members = learner.models.thetas[4].view(3, spec.member.n_params)
    obs, _, _ = learner.dataset(0)
    w = np.array([5.0, 5.0])
    explorative, greedy, optimistic = [], [], []
    for e in range(len(obs)):
        for t in range(5):
            decision = learner.act(t, obs[e, t][None])
        explorative.append(int(decision.actions[0]))
        greedy.append(int(learner.greedy_actions(4, obs[e, :5][None, None])[0, 0]))
        history = obs[None, e:e + 1, :5]
        x = learner._inputs(learner._stage_states(learner.normalizer(history), 4)[:, :, None].repeat(7, 2),
                            np.broadcast_to(np.arange(7), (1, 1, 7)), None).reshape(1, 7, -1)
        each = forward(spec.member, members, x.expand(3, -1, -1)).double().numpy() * 10.0  # (3, 7, 2)
        optimistic.append(int(np.argmax(harmonic_mean(each.mean(0) + bonus * each.std(0), w))))
        np.testing.assert_allclose(decision.q_tables[0], each.mean(0), rtol=1e-6, atol=1e-9)  # reported Q: the mean
    assert explorative == optimistic
    assert explorative != greedy  # the members disagree somewhere, and the goal policy ignores it


@pytest.mark.parametrize("key", ["exploration_bonus", "pessimism"])
def test_spread_multiples_are_checked(key):
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match=key):
            LearnerConfig(**{key: bad})
    with pytest.raises(ConfigError, match="ensemble"):
        LearnerConfig(**{key: 1.0}, ensemble=1)
    assert getattr(LearnerConfig.paper(), key) == 0.0


def members_q(learner, history, stage=4):
    """Each ensemble member's Q for every action (members, episodes, 7, 2), in reward units."""
    spec = learner._specs[stage]
    members = learner.models.thetas[stage].view(learner.config.ensemble, spec.member.n_params)
    m = history.shape[1]
    x = learner._inputs(learner._stage_states(learner.normalizer(history), stage)[:, :, None].repeat(7, 2),
                        np.broadcast_to(np.arange(7), (1, m, 7)), None).reshape(1, m * 7, -1)
    each = forward(spec.member, members, x.expand(learner.config.ensemble, -1, -1)).double().numpy() * 10.0
    return each.reshape(learner.config.ensemble, m, 7, -1)


def test_pessimism_makes_the_goal_policy_cautious_where_members_disagree():
    pessimism = 3.0
    config = paper_with(state="history", input_scaling="data", ensemble=3, retrain_every=30, epsilon0=0.0,
                        pessimism=pessimism, **SMALL)
    learner = fitted_offline(config, episodes=30)
    neutral = BatchedMorlNfq(replace(config, pessimism=0.0), 1, (5, 5), seed=2, normalizer=NORMALIZER)
    neutral.models = learner.models
    obs, _, _ = learner.dataset(0)
    w = np.array([5.0, 5.0])
    history = obs[None, :, :5]
    each = members_q(learner, history)
    cautious = np.argmax(harmonic_mean(each.mean(0) - pessimism * each.std(0), w), axis=-1)
    np.testing.assert_array_equal(learner.greedy_actions(4, history)[0], cautious)
    np.testing.assert_allclose(learner.q_values(4, history)[0], each.mean(0), rtol=1e-6, atol=1e-9)  # Q: the mean
    assert not np.array_equal(neutral.greedy_actions(4, history)[0], cautious)  # the members disagree somewhere
    explorative = []
    for e in range(len(obs)):
        for t in range(5):
            decision = learner.act(t, obs[e, t][None])
        explorative.append(int(decision.actions[0]))
    assert explorative == cautious.tolist()  # epsilon 0: the explorative policy is the goal policy


def test_pessimism_chooses_the_targets_next_action_and_keeps_the_mean_as_its_value():
    learner = BatchedMorlNfq(LearnerConfig(ensemble=3, pessimism=2.0), 1, (5, 5), seed=0)
    rng = np.random.default_rng(4)
    q_next = rng.uniform(0.0, 10.0, (1, 20, 1, 7, 2))
    q_low = q_next - rng.uniform(0.0, 10.0, q_next.shape)
    w = np.full((1, 20, 1, 2), 5.0)
    chosen = np.argmax(harmonic_mean(q_low, w[:, :, :, None, :]), axis=-1)
    expected = np.take_along_axis(q_next, chosen[..., None, None], axis=3)[:, :, :, 0]
    np.testing.assert_array_equal(learner._next_value(q_next, w, np.zeros(1), q_low), expected)
    assert not np.array_equal(expected, learner._next_value(q_next, w, np.zeros(1)))


def test_ensemble_learners_in_a_batch_equal_each_learner_alone():
    config = LearnerConfig(ensemble=2, hidden_layers=((5,), (5, 5), (10, 10), (10, 10), (10, 10)),
                           lbfgs=LbfgsSettings(max_iter=20))  # the defaults: history, data scaling, warm start
    batch = BatchedMorlNfq(config, 2, [[9, 1], [2, 8]], seed=[4, 5], normalizer=NORMALIZER)
    rng = np.random.default_rng(1)
    obs, act, rew = RecallMdp(1).run(lambda t, rows: rng.integers(0, 7, len(rows)), 30)
    for e in range(15):
        batch.record_episodes(obs[2 * e:2 * e + 2], act[2 * e:2 * e + 2], rew[2 * e:2 * e + 2])
    batch.retrain()
    batch.retrain()  # the second fit starts from the first (warm start)
    for j in range(2):
        alone = BatchedMorlNfq(config, 1, batch.weights[j], seed=[batch.seeds[j]], normalizer=NORMALIZER)
        o, a, r = batch.dataset(j)
        for e in range(len(a)):
            alone.record_episodes(o[e][None], a[e][None], r[e][None])
        alone.retrain()
        alone.retrain()
        assert all(torch.equal(x[0], y[j]) for x, y in zip(alone.models.thetas, batch.models.thetas, strict=True))


def test_data_scaling_folds_into_the_first_layer_exactly():
    spec = NetworkSpec(9, (20, 20), 2)
    theta = init_parameters(spec, [np.random.default_rng(i) for i in range(3)])
    x = torch.rand(3, 50, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    mask = np.ones((3, 50), dtype=bool)
    mask[1, 25:] = False
    center, spread = nfq_module._state_moments(x[..., :8].numpy() * 0.01 + 0.3, mask)
    raw_x = x.clone()
    raw_x[..., :8] = x[..., :8] * 0.01 + 0.3
    scaled = raw_x.clone()
    scaled[..., :8] = (raw_x[..., :8] - torch.as_tensor(center)[:, None]) / torch.as_tensor(spread)[:, None]
    assert abs(float(scaled[0, :, :8].mean())) < 1e-9 and float(scaled[0, :, :8].std()) == pytest.approx(1.0, 0.05)
    raw_theta = nfq_module._rescale_state_inputs(spec, theta, center, spread, to_raw=True)
    np.testing.assert_allclose(forward(spec, raw_theta.double(), raw_x), forward(spec, theta.double(), scaled),
                               atol=2e-5)
    back = nfq_module._rescale_state_inputs(spec, raw_theta, center, spread, to_raw=False)
    np.testing.assert_allclose(back, theta, atol=2e-5)


def test_data_scaling_learns_features_far_narrower_than_their_range():
    narrow = nfq_module.StateNormalizer(low=(0.0, 0.0, 0.0, 0.0), high=(3000.0, 5.0, 20.0, 140.0))
    values = {scaling: greedy_h(fitted_offline(paper_with(state="history", input_scaling=scaling, **TINY_LONG_FIT),
                                               narrow), RecallMdp(9)) for scaling in ("range", "data")}
    # c moves the first feature by 10 of 3000: 0.003 of its range; ranges alone leave it unused
    assert values["data"] >= 8.5 and values["range"] <= 7.7, values


def test_warm_start_continues_from_the_installed_networks():
    def after_two_fits(warm):
        learner = MorlNfq(paper_with(warm_start=warm, retrain_every=20, **SMALL), (5, 5), seed=0,
                          normalizer=NORMALIZER)
        run_learner(learner, MatchingMdp(0), 20)
        first = [t.clone() for t in learner.models.thetas]
        learner.config = replace(learner.config, lbfgs=LbfgsSettings(max_iter=1))  # one step from the start
        learner.retrain()
        return first, learner.models.thetas

    cold_first, cold_second = after_two_fits(False)
    warm_first, warm_second = after_two_fits(True)
    assert all(torch.equal(a, b) for a, b in zip(cold_first, warm_first, strict=True))  # nothing to start from
    warm_moved = max(float((a - b).abs().max()) for a, b in zip(warm_first, warm_second, strict=True))
    cold_moved = max(float((a - b).abs().max()) for a, b in zip(cold_first, cold_second, strict=True))
    assert warm_moved < 0.5 < cold_moved


def test_target_clip_keeps_fit_targets_in_the_reward_range(monkeypatch):
    targets = []
    fit = nfq_module.fit_lbfgs_batched

    def capture(spec, theta0, x, y, mask, settings):
        targets.append(float(y.max()))
        return fit(spec, theta0, x, y, mask, settings)

    monkeypatch.setattr(nfq_module, "fit_lbfgs_batched", capture)
    for clip in (False, True):
        learner = MorlNfq(paper_with(target_clip=clip, retrain_every=10, **SMALL), (5, 5), seed=0,
                          normalizer=NORMALIZER)
        run_learner(learner, MatchingMdp(0), 10)
        models = learner.models
        big = tuple(t + 0.5 for t in models.thetas)  # every output biased up: predictions beyond 10
        learner.install_models(type(models)(big, models.trained, models.episodes_used, models.fit_loss,
                                            models.fit_iterations))
        targets.clear()
        learner.retrain()
        top = max(targets)
        assert (top <= 1.0) if clip else (top > 1.0), (clip, top)  # targets are fitted divided by 10


def test_paper_preset_is_the_papers_settings_and_files_and_study_configs_pin_it():
    paper = LearnerConfig.paper()
    assert (paper.state, paper.input_scaling, paper.warm_start, paper.target_clip) == ("row", "range", False, False)
    assert (paper.learning_rate, paper.epsilon0, paper.epsilon_decay, paper.retrain_every) == (0.7, 0.1, 1e-3, 50)
    assert paper.hidden_layers == ((5,), (10, 10), (50, 50), (50, 50), (50, 50)) and paper.lbfgs.max_iter == 50
    assert paper.off_policy_max == "componentwise" and paper.update == "off_policy" and paper.ensemble == 1
    assert LearnerConfig.from_dict({"preset": "paper"}) == paper
    assert LearnerConfig.from_yaml(REPO / "config" / "learner_paper.yaml") == paper
    partial = LearnerConfig.from_dict({"preset": "paper", "update": "on_policy", "lbfgs": {"history_size": 5}})
    assert partial.update == "on_policy" and partial.lbfgs.history_size == 5 and partial.lbfgs.max_iter == 50
    assert partial.state == "row"
    with pytest.raises(ConfigError, match="preset"):
        LearnerConfig.from_dict({"preset": "newest"})
    from morl_control.study.experiment import StudyConfig

    for path in sorted((REPO / "config").glob("study_*.yaml")):
        study = StudyConfig.from_yaml(path)
        for variant in study.variants:
            config = study.learner_config(variant)
            assert config == LearnerConfig.from_dict({**LearnerConfig.paper().to_dict(), **variant.learner}), path
