"""Evaluation helpers: expectation deviation, greedy evaluation on the simulator, oracle reference."""
import numpy as np
import pytest

from morl_control.learning import evaluation
from morl_control.learning.evaluation import (
    OracleReference,
    dataset_expectation_deviation,
    evaluate_greedy,
    expectation_deviation,
)
from morl_control.learning.nfq import BatchedMorlNfq, LearnerConfig, MorlNfq
from morl_interfaces.scalarization import WeightsError, harmonic_mean

from synthetic_mdp import NORMALIZER, ConflictMdp, run_learner


def test_expectation_deviation_values():
    q = np.zeros((2, 5, 2))
    q[0] = [4.0, 4.0]
    q[1] = [2.0, 8.0]
    rewards = np.array([[4.0, 4.0], [4.0, 4.0]])
    d = expectation_deviation(q, rewards, (5, 5))
    np.testing.assert_allclose(d[0], 0.0)
    np.testing.assert_allclose(d[1], 3.2 - 4.0)
    scalar = expectation_deviation(np.full((2, 5), 5.0), rewards, (5, 5))  # scalar Q is already H
    np.testing.assert_allclose(scalar, 1.0)


def test_expectation_deviation_rejects_bad_input():
    with pytest.raises(ValueError, match="q_estimates"):
        expectation_deviation(np.zeros((3, 4, 2)), np.zeros((3, 2)), (5, 5))
    with pytest.raises(WeightsError):
        expectation_deviation(np.zeros((3, 5, 2)), np.zeros((3, 2)), (-1, 5))


@pytest.mark.parametrize("preset", [{"preset": "paper"}, {}])  # the paper's row state, the default history
def test_dataset_expectation_deviation_matches_models(preset):
    learner = MorlNfq(LearnerConfig.from_dict({**preset, "retrain_every": 30, "epsilon0": 1.0, "epsilon_decay": 0.0,
                                               "hidden_layers": [[5], [10, 10], [10, 10], [10, 10], [10, 10]],
                                               "lbfgs": {"max_iter": 30}}), (5, 5), seed=0, normalizer=NORMALIZER)
    run_learner(learner, ConflictMdp(0), 30)
    d = dataset_expectation_deviation(learner)
    obs, actions, rewards = learner.dataset(0)
    q4 = learner.q_values(4, obs[None, :, :5])[0][np.arange(30), actions[:, 4]]  # histories: rows 0..4
    w = np.array([5.0, 5.0])
    np.testing.assert_allclose(d[:, 4], harmonic_mean(q4, w) - harmonic_mean(rewards, w))


def test_greedy_evaluation_of_untrained_learners_runs_the_lowest_bhf_on_common_friction():
    sim = pytest.importorskip("sim_node.process")
    learner = BatchedMorlNfq(LearnerConfig(), 2, [[5, 5], [9, 1]], seed=0)
    result = evaluate_greedy(learner, n_episodes=20, seed=3, oracle=OracleReference((5, 5), 8.0, 7.0, (0,) * 5, 6.0, 0))
    assert np.all(result.schedules == 0)  # Q = 0 everywhere: goal-policy ties go to 20 kN
    friction = sim.sample_friction(sim.ProcessConfig(), np.random.default_rng(3), 20)
    expected = sim.simulate_schedules(np.zeros((20, 5), dtype=int), friction)["rewards"]
    np.testing.assert_allclose(result.rewards[0], expected, atol=1e-9)
    np.testing.assert_allclose(result.rewards[1], expected, atol=1e-9)
    np.testing.assert_array_equal(result.friction, friction)  # the episodes' friction comes with the results
    h = harmonic_mean(expected, np.array([9.0, 1.0]))
    assert result.mean_h[1] == pytest.approx(h.mean())
    assert result.sem_h[1] == pytest.approx(h.std(ddof=1) / np.sqrt(20))
    np.testing.assert_allclose(result.oracle_fraction, result.mean_h / 8.0)


def test_an_observation_error_shifts_what_the_policies_see_and_not_the_process():
    pytest.importorskip("sim_node.process")

    class Recorder:  # a goal policy that plays 20 kN and keeps the rows it was shown
        n_learners, weights = 1, np.array([[5.0, 5.0]])

        def __init__(self):
            self.seen = []

        def greedy_actions(self, t, rows):
            self.seen.append(np.array(rows))
            return np.zeros(rows.shape[:2], dtype=np.int64)

    error = np.zeros((6, 4))
    error[2, 0], error[3, 1] = 5000.0, -0.1  # the force after stage 2, the infeed after stage 3
    plain, shifted = Recorder(), Recorder()
    a = evaluate_greedy(plain, n_episodes=10, seed=4)
    b = evaluate_greedy(shifted, n_episodes=10, seed=4, observation_error=lambda mu: error)
    for t in range(5):
        np.testing.assert_allclose(shifted.seen[t] - plain.seen[t], np.broadcast_to(error[t], (1, 10, 4)))
    np.testing.assert_array_equal(a.rewards, b.rewards)  # the parts are the same; only the view differs


def test_oracle_reference_reduces_the_solution_space(monkeypatch):
    ss = pytest.importorskip("sim_node.solution_space")
    schedules = ss.all_schedules()
    rewards = np.zeros((2, len(schedules), 2))
    rewards[0, :, 0] = schedules.sum(1)  # level 0: infeed grows with the BHF
    rewards[0, :, 1] = 30 - schedules.sum(1)
    rewards[1, :, 0] = 1.0
    rewards[1, :, 1] = 1.0 + (schedules[:, 0] == 2)

    class Space:
        pass

    space = Space()
    space.rewards, space.schedules = rewards, schedules
    space.friction_probabilities = np.array([0.5, 0.5])
    space.friction_levels = np.array([0.01, 0.02])
    monkeypatch.setattr(evaluation, "_solution_space", lambda key: space)
    monkeypatch.setattr(ss, "feedback_value", lambda *a, **k: 0.0)
    ref = evaluation.oracle_reference((1, 1))
    h = harmonic_mean(rewards, np.array([1.0, 1.0]))
    assert ref.clairvoyant == pytest.approx(0.5 * h[0].max() + 0.5 * h[1].max())
    assert ref.best_open_loop == pytest.approx((0.5 * h[0] + 0.5 * h[1]).max())
    assert ref.clairvoyant >= ref.best_open_loop >= ref.best_constant
    assert len(set(ref.best_open_loop_schedule)) >= 1 and 0 <= ref.best_constant_action < 7
