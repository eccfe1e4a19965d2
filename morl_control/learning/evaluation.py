"""Evaluation helpers: greedy-policy quality on the vectorized simulator, oracle references, and the
expectation deviation per stage (seed paper, Fig. 5). Pure numpy/torch, no ROS.
"""
from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from morl_control.learning.nfq import N_STAGES, BatchedMorlNfq
from morl_interfaces.scalarization import harmonic_mean, scalarization, validate_weights


@dataclass(frozen=True)
class GreedyEvaluation:
    """Goal-policy results per learner over ``n_episodes`` simulated episodes each."""

    mean_h: np.ndarray  # (K,) mean scalarized reward H(R, w_k)
    sem_h: np.ndarray  # (K,) standard error of that mean
    mean_reward: np.ndarray  # (K, 2)
    failure_rate: np.ndarray  # (K,)
    oracle_fraction: np.ndarray | None  # (K,) mean_h / clairvoyant oracle, when an oracle was given
    schedules: np.ndarray  # (K, n, 5) actions taken
    rewards: np.ndarray  # (K, n, 2)
    friction: np.ndarray | None = None  # (n,) the friction of each episode (the same for every learner)


def evaluate_greedy(learner: BatchedMorlNfq, n_episodes: int = 1000, process_config: Any = None, seed: int = 0,
                    oracle: Any = None, observation_error: Any = None) -> GreedyEvaluation:
    """Run every learner's goal policy (no exploration) on ``n_episodes`` fresh simulated episodes.

    All K x n episodes run in one vectorized simulator; every learner meets the same n friction values
    (common random numbers), measurement noise is drawn per episode. ``oracle``: clairvoyant
    reference value(s), a float or (K,), or an ``OracleReference``; gives ``oracle_fraction``.
    ``observation_error(friction) -> (6, 4)``: added to the rows the policies see (not to the process),
    e.g. a plant's bias against the model the learners trained on.
    """
    from sim_node.process import DeepDrawingProcess, sample_friction

    if n_episodes < 2:
        raise ValueError(f"n_episodes must be >= 2 for a standard error, got {n_episodes}")
    k, n = learner.n_learners, int(n_episodes)
    sim = DeepDrawingProcess(process_config, seed=seed)
    friction = sample_friction(sim.config, np.random.default_rng(seed), n)
    obs = sim.reset(k * n, friction=np.tile(friction, k))
    schedules = np.zeros((k, n, N_STAGES), dtype=np.int64)
    error = None if observation_error is None else np.stack([np.asarray(observation_error(mu), dtype=float)
                                                             for mu in friction])  # (n, 6, 4)
    info: dict = {}
    for t in range(N_STAGES):
        seen = obs.reshape(k, n, -1) if error is None else obs.reshape(k, n, -1) + error[None, :, t, :]
        actions = learner.greedy_actions(t, seen)
        schedules[:, :, t] = actions
        obs, reward, _, info = sim.step(actions.reshape(-1))
    rewards = reward.reshape(k, n, -1)
    failed = np.asarray(info.get("failed", np.zeros(k * n, dtype=bool)), dtype=bool).reshape(k, n)
    h = harmonic_mean(rewards, learner.weights[:, None, :])
    mean_h = h.mean(1)
    sem_h = h.std(1, ddof=1) / np.sqrt(n)
    fraction = None
    if oracle is not None:
        reference = oracle.clairvoyant if isinstance(oracle, OracleReference) else oracle
        fraction = mean_h / np.broadcast_to(np.asarray(reference, dtype=float), (k,))
    return GreedyEvaluation(mean_h, sem_h, rewards.mean(1), failed.mean(1), fraction, schedules, rewards, friction)


def expectation_deviation(q_estimates: Any, rewards: Any, weights: Any, scalarize: str = "harmonic") -> np.ndarray:
    """Per episode and stage: expected minus obtained scalarized return (seed paper, Fig. 5).

    ``q_estimates (n, 5, 2)``: the Q vector the learner expected at each stage for the action it took
    (``Decision.q_vector``), or ``(n, 5, 1)`` / ``(n, 5)`` scalar Q of a scalar variant (already a
    scalarized return); ``rewards (n, 2)``: the terminal reward vectors. Returns ``(n, 5)``:
    ``f(Q_t(s_t, a_t), w) - f(R, w)``.
    """
    w = validate_weights(weights)
    f = scalarization(scalarize)
    q = np.asarray(q_estimates, dtype=np.float64)
    r = np.asarray(rewards, dtype=np.float64)
    if q.ndim == 2:
        q = q[..., None]
    if q.ndim != 3 or q.shape[1] != N_STAGES or r.shape != (q.shape[0], 2) or q.shape[2] not in (1, 2):
        raise ValueError(f"expected q_estimates (n, 5, 2|1) and rewards (n, 2), got {q.shape} and {r.shape}")
    expected = f(q, w) if q.shape[2] == 2 else q[..., 0]
    return expected - f(r, w)[:, None]


def dataset_expectation_deviation(learner: BatchedMorlNfq, k: int = 0) -> np.ndarray:
    """Expectation deviation of learner k's current models on its stored episodes, (|D|, 5)."""
    obs, actions, rewards = learner.dataset(k)
    n = len(actions)
    q = np.zeros((n, N_STAGES, learner.config.n_outputs))
    for t in range(N_STAGES):
        rows = np.zeros((learner.n_learners, n, t + 1, obs.shape[-1]))  # histories: rows 0..t
        rows[k] = obs[:, :t + 1]
        q[:, t] = np.take_along_axis(learner.q_values(t, rows)[k], actions[:, t, None, None], axis=1)[:, 0]
    return expectation_deviation(q, rewards, learner.weights[k], learner.config.scalarization)


# ----------------------------------------------------------------------------------------------
# oracle references from the noise-free simulator


@dataclass(frozen=True)
class OracleReference:
    """Reference values of E_mu[H] for one weight vector over the friction distribution."""

    weights: tuple[float, float]
    clairvoyant: float  # E_mu[max_schedule H]: knows mu before the first stage
    best_open_loop: float  # max_schedule E_mu[H]: one fixed schedule for all episodes
    best_open_loop_schedule: tuple[int, ...]
    best_constant: float  # best single BHF level held for all five stages
    best_constant_action: int


@functools.lru_cache(maxsize=4)
def _solution_space(config_key: str):
    from sim_node import process, solution_space

    config = process.ProcessConfig.from_dict(json.loads(config_key)) if config_key else None
    return solution_space.enumerate_solution_space(config)


def oracle_reference(weights: Any, process_config: Any = None) -> OracleReference:
    """Clairvoyant, best open-loop and best constant E_mu[H(R, w)] from ``sim_node.solution_space``.

    The enumeration of all 7^5 schedules per friction level is cached per process config.
    """
    from sim_node import solution_space

    w = validate_weights(weights)
    key = "" if process_config is None else json.dumps(process_config.to_dict(), sort_keys=True)
    row = solution_space.oracle_table(_solution_space(key), [tuple(w)], feedback_samples=2)["rows"][0]
    return OracleReference((float(w[0]), float(w[1])), float(row["clairvoyant"]), float(row["open_loop"]),
                           tuple(int(a) for a in row["open_loop_schedule"]), float(row["constant"]),
                           int(row["constant_action"]))
