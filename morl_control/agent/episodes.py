"""What the agent holds of one episode while it runs, and the bounded set of episode ids it discarded."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from morl_interfaces.facts import N_OBSERVATION_ROWS, N_OBSERVATION_VALUES, N_STAGES, level_index

BHF_APPLIED_COLUMN = 3  # bhf_applied_kN in an observation row


@dataclass
class EpisodeInProgress:
    """What the agent has seen and done in one episode (the current one, or one awaiting its result)."""

    episode: int
    started_s: float
    observations: np.ndarray = field(default_factory=lambda: np.full((N_OBSERVATION_ROWS, N_OBSERVATION_VALUES),
                                                                     np.nan))
    actions: np.ndarray = field(default_factory=lambda: np.full(N_STAGES, -1, dtype=int))
    result: dict[str, float] | None = None
    latest_stage: int = -1
    last_message_s: float = 0.0
    finished: bool = False

    def __post_init__(self) -> None:
        self.last_message_s = self.started_s

    def has_observation(self, stage: int) -> bool:
        return not np.isnan(self.observations[stage]).any()

    def complete(self) -> bool:
        return bool(not np.isnan(self.observations).any() and (self.actions >= 0).all()
                    and self.result is not None)

    def transitions(self) -> int:
        """Stages with an observation and a decision (what discarding this episode throws away)."""
        return int(sum(self.has_observation(k) and self.actions[k] >= 0 for k in range(N_STAGES)))


def applied_actions_of(observations: np.ndarray, commanded: np.ndarray, levels_kN: Sequence[float]) -> np.ndarray:
    """Applied action per stage from the ``bhf_applied_kN`` column of row k+1 (the commanded one where that
    is off the grid): they differ where the press held its safe BHF after a missed deadline."""
    applied = np.asarray(commanded, dtype=int).copy()
    for stage in range(N_STAGES):
        action = level_index(float(observations[stage + 1, BHF_APPLIED_COLUMN]), levels_kN)
        if action is not None:
            applied[stage] = action
    return applied


class RecentIds:
    """A bounded set of episode ids (insertion order; the oldest fall out)."""

    def __init__(self, limit: int = 10_000):
        self._ids: dict[int, None] = {}
        self._limit = limit

    def add(self, episode: int) -> None:
        self._ids[episode] = None
        while len(self._ids) > self._limit:
            self._ids.pop(next(iter(self._ids)))

    def __contains__(self, episode: object) -> bool:
        return episode in self._ids

    def __len__(self) -> int:
        return len(self._ids)

    def tolist(self) -> list[int]:
        return list(self._ids)
