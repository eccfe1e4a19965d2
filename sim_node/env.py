"""Gymnasium-style single-episode view of the press (and an MO-Gymnasium registration when available).

``DeepDrawingEnv`` follows the Gymnasium API without requiring gymnasium: ``reset(seed=...)`` returns
``(observation, info)`` and ``step(action)`` returns ``(observation, reward_vector, terminated,
truncated, info)``. The observation is the raw row of ``OBSERVATION_FIELDS`` plus the stage index
``k`` (0..5) as a fifth entry, so a policy can tell the pre-measurement zeros of k = 0 apart.
The reward vector is ``(infeed, thickness)``, non-zero only at the terminal step.

When ``gymnasium`` is installed the class is a ``gymnasium.Env`` with Box/Discrete spaces, and when
``mo_gymnasium`` is installed ``register_mo_env()`` registers it as ``morl-deep-drawing-v0``.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from sim_node.process import N_ACTIONS, N_STAGES, OBSERVATION_FIELDS, REWARD_FIELDS, DeepDrawingProcess, ProcessConfig

ENV_ID = "morl-deep-drawing-v0"

try:  # optional dependency: real gymnasium spaces and base class
    import gymnasium as _gym
    from gymnasium import spaces as _spaces

    _EnvBase: type = _gym.Env
except ImportError:  # pragma: no cover - exercised when gymnasium is absent
    _gym = None  # type: ignore[assignment]
    _spaces = None  # type: ignore[assignment]
    _EnvBase = object


class DeepDrawingEnv(_EnvBase):
    """One press episode at a time; the noisy observables plus the stage index as observation."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, config: ProcessConfig | None = None, friction: float | None = None) -> None:
        self.config = config or ProcessConfig()
        self.fixed_friction = friction
        self._process = DeepDrawingProcess(self.config)
        self._started = False
        self._done = False
        ranges = self.config.observation_range_array
        self.observation_fields = OBSERVATION_FIELDS + ("stage",)
        self.reward_fields = REWARD_FIELDS
        self.n_actions = N_ACTIONS
        if _spaces is not None:
            low = np.concatenate([ranges[:, 0] - 10 * (ranges[:, 1] - ranges[:, 0]), [0.0]]).astype(np.float64)
            high = np.concatenate([ranges[:, 1] + 10 * (ranges[:, 1] - ranges[:, 0]), [N_STAGES]]).astype(np.float64)
            self.observation_space = _spaces.Box(low=low, high=high, dtype=np.float64)
            self.action_space = _spaces.Discrete(N_ACTIONS)
            self.reward_space = _spaces.Box(low=0.0, high=self.config.reward.scale, shape=(2,), dtype=np.float64)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode; a seed re-creates the friction and noise streams. options: {"friction": mu}."""
        if _gym is not None:
            super().reset(seed=seed)  # gymnasium bookkeeping (np_random); the press has its own streams
        if seed is not None or not self._started:
            self._process = DeepDrawingProcess(self.config, seed=seed)
        friction = (options or {}).get("friction", self.fixed_friction)
        obs = self._process.reset(1, friction=None if friction is None else [friction])
        self._started, self._done = True, False
        return self._with_stage(obs[0], 0), {"friction": float(self._process.friction[0])}

    def step(self, action: Any) -> tuple[np.ndarray, np.ndarray, bool, bool, dict[str, Any]]:
        """Apply BHF action 0..6 for the current stage."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError(f"episode finished after {N_STAGES} stages; call reset()")
        a = np.asarray(action)
        if a.shape not in ((), (1,)):
            raise ValueError(f"action must be a single integer 0..{N_ACTIONS - 1}, got shape {a.shape}")
        obs, reward, done, info = self._process.step(a.reshape(1))
        self._done = done
        single = {k: (v[0] if isinstance(v, np.ndarray) else v) for k, v in info.items()}
        single["failed"] = bool(single["failed"])
        return self._with_stage(obs[0], self._process.stage), reward[0], done, False, single

    @staticmethod
    def _with_stage(row: np.ndarray, stage: int) -> np.ndarray:
        return np.concatenate([row, [float(stage)]])


def register_mo_env() -> bool:
    """Register ``morl-deep-drawing-v0`` with gymnasium (for MO-Gymnasium's ``mo_gym.make``).

    Returns False (and does nothing) when gymnasium is not installed.
    """
    if _gym is None:
        return False
    if ENV_ID not in _gym.registry:
        _gym.register(id=ENV_ID, entry_point="sim_node.env:DeepDrawingEnv", max_episode_steps=N_STAGES)
    return True


try:  # register on import when MO-Gymnasium is present, so `mo_gym.make(ENV_ID)` just works
    import mo_gymnasium as _mo_gym  # noqa: F401

    register_mo_env()
except ImportError:
    pass
