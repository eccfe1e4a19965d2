"""Goal policy (greedy in the scalarized Q) and the epsilon-greedy exploration schedule.

Random choices use one numpy generator per learner and draw a fixed number of variates per decision,
so a learner's random stream does not depend on what it (or any other learner) decided.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ExplorationSchedule:
    """``epsilon_i = epsilon0 * exp(-decay * i)``; ``i`` counts episodes within the task or globally."""

    epsilon0: float = 0.1
    decay: float = 1e-3
    index: str = "task"  # "task": i restarts at each reconfiguration; "global": i counts all episodes

    def __post_init__(self) -> None:
        if not (0.0 <= self.epsilon0 <= 1.0):
            raise ValueError(f"epsilon0 must lie in [0, 1], got {self.epsilon0}")
        if not (self.decay >= 0.0 and np.isfinite(self.decay)):
            raise ValueError(f"epsilon decay must be finite and >= 0, got {self.decay}")
        if self.index not in ("task", "global"):
            raise ValueError(f"epsilon index must be 'task' or 'global', got {self.index!r}")

    def epsilon(self, task_episode, global_episode):
        """Exploration rate for the episode with the given (0-based) indices; arrays broadcast."""
        i = task_episode if self.index == "task" else global_episode
        return self.epsilon0 * np.exp(-self.decay * np.asarray(i, dtype=np.float64))


def argmax_ties(scores: np.ndarray, tie_keys: np.ndarray | None = None) -> np.ndarray:
    """Argmax over the last axis; exact ties go to the largest ``tie_keys`` entry (first index if None)."""
    scores = np.asarray(scores)
    if tie_keys is None:
        return np.argmax(scores, axis=-1)
    best = scores == scores.max(axis=-1, keepdims=True)
    return np.argmax(np.where(best, tie_keys, -np.inf), axis=-1)


def epsilon_greedy(scores: np.ndarray, epsilon: float, rng: np.random.Generator,
                   random_ties: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Epsilon-greedy actions for one learner: ``scores (..., A)`` -> (actions (...), explored (...)).

    Draws, per decision, one uniform for the explore test, one uniform action and A tie-break keys,
    whatever the outcome.
    """
    scores = np.asarray(scores)
    batch_shape, n_actions = scores.shape[:-1], scores.shape[-1]
    explore_draw = rng.random(batch_shape)
    random_action = rng.integers(0, n_actions, size=batch_shape)
    keys = rng.random((*batch_shape, n_actions))
    greedy = argmax_ties(scores, keys if random_ties else None)
    explored = explore_draw < epsilon
    return np.where(explored, random_action, greedy), explored
