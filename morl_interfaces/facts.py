"""The process facts that the press, the controller, the log and the study share (one source each).

A cup is drawn in ``N_STAGES`` control stages. Before each stage the press reports one observation
row (``OBSERVATION_VALUE_FIELDS``), and one more after the last stage, so an episode has
``N_STAGES + 1`` rows; the controller picks one of ``N_ACTIONS`` blank-holder force levels per stage.
The episode ends with a reward vector in ``OBJECTIVES`` order. The levels themselves belong to the
process description (``schedule.bhf_levels_kN`` of :class:`sim_node.process.ProcessConfig`); the
values here are its defaults.
"""
from __future__ import annotations

from collections.abc import Sequence

N_STAGES = 5
N_OBSERVATION_ROWS = N_STAGES + 1
OBSERVATION_VALUE_FIELDS = ("punch_force_N", "blank_infeed_mm", "bh_offset_mm", "bhf_applied_kN")
N_OBSERVATION_VALUES = len(OBSERVATION_VALUE_FIELDS)
DEFAULT_BHF_LEVELS_KN = (20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0)
N_ACTIONS = len(DEFAULT_BHF_LEVELS_KN)
OBJECTIVES = ("infeed", "thickness")
"""Objective order everywhere: 0 = material efficiency (blank infeed), 1 = wall thickness."""
N_OBJECTIVES = len(OBJECTIVES)
WEIGHT_FIELDS = tuple(f"w_{name}" for name in OBJECTIVES)
REWARD_FIELDS = tuple(f"reward_{name}" for name in OBJECTIVES)
LEVEL_TOLERANCE_KN = 1e-6


def level_index(bhf_kN: float, levels_kN: Sequence[float] = DEFAULT_BHF_LEVELS_KN,
                tol: float = LEVEL_TOLERANCE_KN) -> int | None:
    """Index of ``bhf_kN`` among the BHF levels, or None when it is off the grid."""
    for index, level in enumerate(levels_kN):
        if abs(float(level) - float(bhf_kN)) <= tol:
            return index
    return None


def same_levels(a: Sequence[float], b: Sequence[float], tol: float = LEVEL_TOLERANCE_KN) -> bool:
    """Whether two sets of BHF levels are the same, in the same order."""
    return len(a) == len(b) and all(abs(float(x) - float(y)) <= tol for x, y in zip(a, b, strict=True))
