"""The MORL-NFQ learner (seed paper, sections II-III) and its scalar variants, K learners at once.

``BatchedMorlNfq`` is the one implementation: K independent learners, each with its own sample set
D, objective weights, random streams and stage networks Q_0..Q_4 (parameters stacked ``(K, P_t)``).
``MorlNfq`` is the single-learner (K = 1) view with scalar arguments, used by the agent node.

Variants (``LearnerConfig.variant``):
- ``morl``: the paper's vector Q_t(s, a) -> R^2, off- or on-policy update; D kept across tasks.
- ``baseline``: the paper's single-objective NFQ, scalar target H(R, w); D and models reset per task.
- ``relabelled``: scalar Q, D kept, scalar targets H(R, w) recomputed for the current w at every
  retraining (exact for terminal-only rewards).
- ``weight_conditioned``: scalar Q_t(s, a, w), trained on D relabelled over a grid of weights, so a
  new w is served zero-shot.

Network input of stage t: the state, then the candidate action (``LearnerConfig.action_input``: its BHF /
140 kN, the paper's, or a one-hot vector over the 7 actions), then (weight-conditioned only) w / sum(w).
The state (``LearnerConfig.state``) is the stage's observation row normalized by ``StateNormalizer``
(``row``, 4 values: the paper's) or the episode's rows 0..t so far (``history``, 4 (t + 1) values), from
which friction can be inferred.
"""
from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import yaml

from morl_control.learning.policy import ExplorationSchedule, argmax_ties, epsilon_greedy
from morl_control.learning.qfunction import (
    DTYPE,
    EnsembleSpec,
    LbfgsSettings,
    NetworkSpec,
    fit_lbfgs_batched,
    forward,
    init_parameters,
)
from morl_interfaces.facts import DEFAULT_BHF_LEVELS_KN, N_ACTIONS, N_OBJECTIVES, N_STAGES
from morl_interfaces.facts import N_OBSERVATION_VALUES as N_OBSERVATIONS
from morl_interfaces.scalarization import WeightsError, scalarization, validate_weights

# The network's action input: the default level of each action index over the largest one. It encodes
# the index only; a press with other levels maps the same indices onto its own forces.
ACTION_FEATURE_KN = np.asarray(DEFAULT_BHF_LEVELS_KN, dtype=float)
BHF_SCALE_KN = float(max(DEFAULT_BHF_LEVELS_KN))
# Network inputs of each action index (rows), per LearnerConfig.action_input.
ACTION_INPUTS = {"bhf": (ACTION_FEATURE_KN / BHF_SCALE_KN)[:, None], "one_hot": np.eye(N_ACTIONS)}
VARIANTS = ("morl", "baseline", "relabelled", "weight_conditioned")
STATES = ("row", "history")
DEFAULT_CONFIG_PATH = Path(__file__).resolve().parents[2] / "config" / "learner.yaml"
PREDICT_GROUP_ROWS = 1 << 16  # network input rows evaluated at once when predicting (memory bound)


class ConfigError(ValueError):
    """A learner configuration with an unknown, missing or invalid key."""


class EpisodeError(ValueError):
    """An observation, action or reward that does not fit the learner's contract."""


# ----------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class LearnerConfig:
    """All learner settings. The defaults are the paper's method with the changes docs/learner.md
    measures (history state, data input scaling, one input per action, scalarized off-policy maximum,
    epsilon0 0.2, warm-started fits of 150 L-BFGS steps, ensembles of 3, a goal policy cautious by half the
    members' spread); ``paper()`` gives the paper's settings."""

    variant: str = "morl"
    update: str = "off_policy"  # "off_policy" (Q-learning target) or "on_policy" (SARSA, a' sampled)
    off_policy_max: str = "scalarized"  # a' = argmax_a f(Q_t+1(s', a), w), or "componentwise" (the paper's)
    scalarization: str = "harmonic"
    state: str = "history"  # "history": the episode's rows so far; "row": the stage's observation row (paper)
    input_scaling: str = "data"  # "data": standardized over D at each fit; "range": observation ranges only
    action_input: str = "one_hot"  # "one_hot": one input per action; "bhf": the candidate BHF / 140 kN (paper)
    hidden_layers: tuple[tuple[int, ...], ...] = ((5,), (10, 10), (20, 20), (20, 20), (20, 20))
    retrain_every: int = 50
    learning_rate: float = 0.7
    discount: float = 1.0
    epsilon0: float = 0.2
    epsilon_decay: float = 1e-3
    epsilon_index: str = "task"
    random_ties: bool = True
    reward_scale: float = 10.0
    ensemble: int = 5  # networks per stage, fitted from independent inits; Q is their mean
    # explorative choices score f(mean + bonus * spread of the members' Q, w): optimism where they disagree
    exploration_bonus: float = 0.0
    # the goal policy scores f(mean - pessimism * spread of the members' Q, w): caution where they disagree
    pessimism: float = 0.5
    target_clip: bool = False  # clip fit targets to the reward range [0, reward_scale]
    warm_start: bool = True  # start each fit from the installed networks instead of a fresh init
    weight_grid: tuple[tuple[float, float], ...] = tuple((10.0 - k, float(k)) for k in range(1, 10))
    torch_threads: int = 1
    lbfgs: LbfgsSettings = field(default_factory=LbfgsSettings)

    def __post_init__(self) -> None:
        choices = {"variant": VARIANTS, "update": ("off_policy", "on_policy"),
                   "off_policy_max": ("componentwise", "scalarized"), "scalarization": ("harmonic", "arithmetic"),
                   "state": STATES, "input_scaling": ("range", "data"), "action_input": tuple(ACTION_INPUTS),
                   "epsilon_index": ("task", "global")}
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ConfigError(f"learner config {key!r} = {getattr(self, key)!r}; choose one of {list(allowed)}")
        if len(self.hidden_layers) != N_STAGES or any(len(h) == 0 or min(h) < 1 for h in self.hidden_layers):
            raise ConfigError(f"learner config 'hidden_layers' needs {N_STAGES} non-empty lists of positive sizes, "
                              f"got {self.hidden_layers}")
        positive = {"retrain_every": self.retrain_every, "reward_scale": self.reward_scale, "ensemble": self.ensemble,
                    "torch_threads": self.torch_threads, "lbfgs.max_iter": self.lbfgs.max_iter,
                    "lbfgs.history_size": self.lbfgs.history_size, "lbfgs.max_line_search": self.lbfgs.max_line_search}
        for key, value in positive.items():
            if not value > 0:
                raise ConfigError(f"learner config {key!r} must be positive, got {value}")
        if not 0.0 < self.learning_rate <= 1.0:
            raise ConfigError(f"learner config 'learning_rate' must lie in (0, 1], got {self.learning_rate}")
        if not 0.0 <= self.discount <= 1.0:
            raise ConfigError(f"learner config 'discount' must lie in [0, 1], got {self.discount}")
        for key in ("exploration_bonus", "pessimism"):  # multiples of the ensemble members' spread
            value = getattr(self, key)
            if not (np.isfinite(value) and value >= 0.0):
                raise ConfigError(f"learner config {key!r} must be finite and >= 0, got {value}")
            if value > 0.0 and self.ensemble < 2:
                raise ConfigError(f"learner config {key!r} > 0 needs 'ensemble' >= 2 (the members' spread)")
        try:
            _ = self.exploration  # its own checks raise
            validate_weights(np.asarray(self.weight_grid, dtype=float))
        except (ValueError, WeightsError) as exc:
            raise ConfigError(f"learner config: {exc}") from None

    @property
    def exploration(self) -> ExplorationSchedule:
        return ExplorationSchedule(self.epsilon0, self.epsilon_decay, self.epsilon_index)

    @property
    def vector_q(self) -> bool:
        """True when Q outputs one value per objective (the paper's MORL learner)."""
        return self.variant == "morl"

    @property
    def n_outputs(self) -> int:
        return N_OBJECTIVES if self.vector_q else 1

    def state_size(self, stage: int) -> int:
        """Length of the network's state input at ``stage``."""
        return N_OBSERVATIONS * (stage + 1 if self.state == "history" else 1)

    def n_inputs(self, stage: int) -> int:
        return (self.state_size(stage) + ACTION_INPUTS[self.action_input].shape[1]
                + (N_OBJECTIVES if self.variant == "weight_conditioned" else 0))

    @property
    def keeps_data_across_tasks(self) -> bool:
        return self.variant != "baseline"

    def network_specs(self) -> list[NetworkSpec]:
        return [NetworkSpec(self.n_inputs(t), tuple(h), self.n_outputs) for t, h in enumerate(self.hidden_layers)]

    @classmethod
    def paper(cls) -> LearnerConfig:
        """The seed paper's settings (docs/decisions/learner.md): the preset the study reproduces it with."""
        return cls(**PAPER_SETTINGS)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> LearnerConfig:
        """Config from a (possibly partial) mapping; absent keys keep their defaults, or those of the
        preset named by the key ``preset`` (one of ``PRESETS``).

        Unknown keys or values of the wrong type raise ConfigError naming the key.
        """
        data = dict(data or {})
        preset = data.pop("preset", None)
        if preset is not None and preset not in PRESETS:
            raise ConfigError(f"learner config 'preset' = {preset!r}; choose one of {list(PRESETS)}")
        base = getattr(cls, PRESETS[preset])() if preset is not None else cls()
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown learner config keys {unknown}; known: {sorted(known)}")
        kwargs: dict[str, Any] = {}
        try:
            for key, value in data.items():
                if key == "lbfgs":
                    if not isinstance(value, Mapping):
                        raise ConfigError("learner config 'lbfgs' must be a mapping")
                    lbfgs_known = {f.name for f in fields(LbfgsSettings)}
                    bad = sorted(set(value) - lbfgs_known)
                    if bad:
                        raise ConfigError(f"unknown learner config keys {['lbfgs.' + b for b in bad]}")
                    kwargs[key] = replace(base.lbfgs, **{k: type(getattr(base.lbfgs, k))(v) for k, v in value.items()})
                elif key == "hidden_layers":
                    kwargs[key] = tuple(tuple(int(n) for n in layer) for layer in value)
                elif key == "weight_grid":
                    kwargs[key] = tuple((float(a), float(b)) for a, b in value)
                else:
                    default = getattr(base, key)
                    if isinstance(default, bool):
                        if not isinstance(value, bool):
                            raise ConfigError(f"learner config {key!r} must be true or false, got {value!r}")
                        kwargs[key] = value
                    else:
                        kwargs[key] = type(default)(value)
        except ConfigError:
            raise
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"learner config {key!r} = {data[key]!r} is invalid: {exc}") from None
        return replace(base, **kwargs)

    @classmethod
    def from_yaml(cls, path: str | Path = DEFAULT_CONFIG_PATH) -> LearnerConfig:
        """Config from a YAML file (a plain mapping, or one under a top-level ``learner:`` key)."""
        try:
            data = yaml.safe_load(Path(path).read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"cannot read learner config {path}: {exc}") from None
        if isinstance(data, Mapping) and set(data) == {"learner"}:
            data = data["learner"]
        if data is not None and not isinstance(data, Mapping):
            raise ConfigError(f"learner config {path} must hold a mapping")
        return cls.from_dict(data)

    def to_dict(self) -> dict[str, Any]:
        """JSON/YAML-able dict that ``from_dict`` reads back to an equal config."""
        out = asdict(self)
        out["hidden_layers"] = [list(h) for h in self.hidden_layers]
        out["weight_grid"] = [list(w) for w in self.weight_grid]
        return out


# The seed paper's learner (docs/decisions/learner.md, L1-L8): every setting the defaults improve on.
PAPER_SETTINGS: dict[str, Any] = dict(
    variant="morl", update="off_policy", off_policy_max="componentwise", scalarization="harmonic", state="row",
    input_scaling="range", action_input="bhf", hidden_layers=((5,), (10, 10), (50, 50), (50, 50), (50, 50)),
    retrain_every=50,
    learning_rate=0.7, discount=1.0, epsilon0=0.1, epsilon_decay=1e-3, epsilon_index="task", random_ties=True,
    reward_scale=10.0, ensemble=1, exploration_bonus=0.0, pessimism=0.0, target_clip=False, warm_start=False,
    lbfgs=LbfgsSettings(max_iter=50, history_size=10, tolerance_grad=1e-6, tolerance_change=1e-9,
                        max_line_search=10, armijo_c1=1e-4))
PRESETS = {"paper": "paper"}  # preset name -> LearnerConfig class method


@dataclass(frozen=True)
class StateNormalizer:
    """Affine map of a raw observation row to roughly [0, 1]: ``(raw - low) / (high - low)``."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    def __post_init__(self) -> None:
        low, high = np.asarray(self.low, float), np.asarray(self.high, float)
        if low.shape != (N_OBSERVATIONS,) or high.shape != (N_OBSERVATIONS,) or not np.all(high > low):
            raise ValueError(f"normalizer needs {N_OBSERVATIONS} ranges with high > low, got {self.low}, {self.high}")

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        low, high = np.asarray(self.low), np.asarray(self.high)
        return (np.asarray(raw, dtype=np.float64) - low) / (high - low)

    @classmethod
    def from_ranges(cls, ranges: Mapping[str, Any], fields: Sequence[str]) -> StateNormalizer:
        """From ``observation_ranges``: per field a (low, high) pair or a width (low = 0).

        The applied BHF is scaled by its range if given, else by 140 kN (the largest level).
        """
        low, high = [], []
        for name in fields[:N_OBSERVATIONS]:
            if name not in ranges:
                if name == "bhf_applied_kN":
                    low.append(0.0)
                    high.append(BHF_SCALE_KN)
                    continue
                raise ConfigError(f"observation_ranges lacks {name!r}")
            value = ranges[name]
            lo, hi = (0.0, float(value)) if np.ndim(value) == 0 else (float(value[0]), float(value[1]))
            low.append(min(lo, hi))
            high.append(max(lo, hi))
        return cls(tuple(low), tuple(high))

    @classmethod
    def from_process_config(cls, process_config: Any = None) -> StateNormalizer:
        """From the ``observation_ranges`` of a ``sim_node.process.ProcessConfig`` (its default if None)."""
        from sim_node import process  # the simulator is pure numpy; imported lazily

        config = process_config if process_config is not None else process.ProcessConfig()
        ranges = config.observation_ranges
        if not isinstance(ranges, Mapping):
            ranges = asdict(ranges) if hasattr(ranges, "__dataclass_fields__") else dict(cast(Any, ranges))
        return cls.from_ranges(ranges, process.OBSERVATION_FIELDS)


# ----------------------------------------------------------------------------------------------
# decisions and models


@dataclass(frozen=True)
class Decision:
    """One learner's choice at one stage."""

    action: int
    q_vector: np.ndarray  # Q_t(s, action): (2,) for the MORL learner, (1,) for scalar variants
    q_scalarized: float  # f(Q_t(s, action), w) (the scalar Q itself for scalar variants)
    epsilon: float
    explored: bool
    q_table: np.ndarray  # Q_t(s, a) for every action, (7, n_outputs)


@dataclass(frozen=True)
class BatchDecision:
    """The K learners' choices at one stage (arrays over the learner axis)."""

    actions: np.ndarray  # (K,)
    q_vectors: np.ndarray  # (K, n_outputs)
    q_scalarized: np.ndarray  # (K,)
    epsilon: np.ndarray  # (K,)
    explored: np.ndarray  # (K,) bool
    q_tables: np.ndarray  # (K, 7, n_outputs)

    def learner(self, k: int) -> Decision:
        return Decision(int(self.actions[k]), self.q_vectors[k].copy(), float(self.q_scalarized[k]),
                        float(self.epsilon[k]), bool(self.explored[k]), self.q_tables[k].copy())


@dataclass(frozen=True)
class StageModels:
    """The stage networks of all K learners: ``thetas[t]`` is ``(K, P_t)``; untrained learners predict 0."""

    thetas: tuple[torch.Tensor, ...]
    trained: np.ndarray  # (K,) bool
    episodes_used: np.ndarray  # (K,) size of D each learner was trained on
    fit_loss: np.ndarray  # (5, K) final training loss per stage (scaled targets)
    fit_iterations: np.ndarray  # (5, K)


# ----------------------------------------------------------------------------------------------
# the learner


SPREAD_FLOOR = 1e-3  # smallest spread a state feature is divided by (constant features stay finite)


def _state_moments(states: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per learner mean and standard deviation (floored) of states ``(K, N, d)`` over its valid samples."""
    weight = mask[..., None].astype(np.float64)
    count = np.maximum(weight.sum(1), 1.0)
    center = (states * weight).sum(1) / count
    spread = np.sqrt((np.square(states - center[:, None]) * weight).sum(1) / count)
    return center, np.maximum(spread, SPREAD_FLOOR)


def _rescale_state_inputs(spec: NetworkSpec, theta: torch.Tensor, center: np.ndarray, spread: np.ndarray,
                          to_raw: bool) -> torch.Tensor:
    """First-layer parameters for standardized state inputs ``(x - center) / spread`` -> raw inputs x
    (``to_raw``), or back. Only the first ``d = center.shape[1]`` inputs (the state) are rescaled."""
    fan_in, fan_out = spec.layer_sizes[0]
    d = center.shape[1]
    out = theta.double().clone()
    weight = out[:, :fan_in * fan_out].view(-1, fan_in, fan_out)
    bias = out[:, fan_in * fan_out:fan_in * fan_out + fan_out]
    c, sd = torch.as_tensor(center, dtype=torch.float64), torch.as_tensor(spread, dtype=torch.float64)
    if to_raw:  # W' = W / sd, b' = b - (c / sd) W
        bias -= torch.einsum("kd,kdo->ko", c / sd, weight[:, :d])
        weight[:, :d] /= sd[:, :, None]
    else:  # W = W' sd, b = b' + c W'
        bias += torch.einsum("kd,kdo->ko", c, weight[:, :d])
        weight[:, :d] *= sd[:, :, None]
    return out.to(theta.dtype)


class _EpisodeRows:
    """Raw observation rows of episodes in progress, stage by stage (the history state's memory)."""

    def __init__(self) -> None:
        self.rows: np.ndarray | None = None  # (..., 6, 4)
        self.next_stage = 0

    def add(self, stage: int, rows: np.ndarray, strict: bool) -> np.ndarray:
        """Store ``rows (..., 4)`` as stage ``stage``; returns rows 0..stage ``(..., stage + 1, 4)``.

        Stage 0 starts new episodes. strict: any other stage must follow the previous one for episodes
        of the same shape (EpisodeError otherwise); lenient: a missing stage takes the newest row known
        before it, and rows of another shape start new episodes.
        """
        shape = rows.shape[:-1]
        continues = self.rows is not None and self.rows.shape[:-2] == shape
        if strict and stage > 0 and not (continues and stage <= self.next_stage):
            raise EpisodeError(f"history state: stage {stage} rows of shape {rows.shape} continue no episodes "
                               f"(give stages 0..{stage - 1} of them first, or histories (..., {stage + 1}, 4))")
        if stage == 0 or not continues:
            self.rows = np.zeros((*shape, N_STAGES + 1, N_OBSERVATIONS))
            self.next_stage = 0
        assert self.rows is not None
        for missing in range(self.next_stage, stage):
            self.rows[..., missing, :] = self.rows[..., missing - 1, :] if missing > 0 else rows
        self.rows[..., stage, :] = rows
        self.next_stage = stage + 1
        return self.rows[..., :stage + 1, :].copy()


def _as_seeds(seed: int | Sequence[int] | None, n_learners: int) -> list[int]:
    if seed is None:
        return [int(s) for s in np.random.SeedSequence().generate_state(n_learners)]
    if np.ndim(seed) == 0:
        if n_learners == 1:
            return [int(cast(int, seed))]
        children = np.random.SeedSequence(int(cast(int, seed))).spawn(n_learners)
        return [int(c.generate_state(1)[0]) for c in children]
    seeds = [int(s) for s in cast(Sequence[int], seed)]
    if len(seeds) != n_learners:
        raise ValueError(f"{len(seeds)} seeds for {n_learners} learners")
    return seeds


class _ThreadLimit:
    """Run torch with a fixed intra-op thread count (1 makes results independent of the batch size)."""

    def __init__(self, n: int):
        self.n = n

    def __enter__(self):
        self.previous = torch.get_num_threads()
        if self.previous != self.n:
            torch.set_num_threads(self.n)

    def __exit__(self, *exc):
        if self.previous != self.n:
            torch.set_num_threads(self.previous)


class BatchedMorlNfq:
    """K independent MORL-NFQ learners trained and queried as one batch.

    Args:
        config: learner settings.
        n_learners: K.
        weights: initial objective weights, ``(2,)`` for all or ``(K, 2)``.
        seed: one int (per-learner seeds spawned from it; K = 1 uses it as is) or K ints.
        normalizer: observation scaling; defaults to the simulator's default ``observation_ranges``.
    """

    def __init__(self, config: LearnerConfig | None = None, n_learners: int = 1, weights: Any = (5.0, 5.0),
                 seed: int | Sequence[int] | None = 0, normalizer: StateNormalizer | None = None):
        if int(n_learners) < 1:
            raise ValueError(f"n_learners must be >= 1, got {n_learners}")
        self.config = config if config is not None else LearnerConfig()
        self.n_learners = int(n_learners)
        self.normalizer = normalizer if normalizer is not None else StateNormalizer.from_process_config()
        self.seeds = _as_seeds(seed, self.n_learners)
        self.act_rngs = [np.random.default_rng(np.random.SeedSequence([s, 0])) for s in self.seeds]
        self.train_rngs = [np.random.default_rng(np.random.SeedSequence([s, 1])) for s in self.seeds]
        self._specs = [EnsembleSpec(spec, self.config.ensemble) for spec in self.config.network_specs()]
        self._scalarize = scalarization(self.config.scalarization)
        self.weights = self._broadcast_weights(weights)
        k = self.n_learners
        self._episodes = np.zeros(k, dtype=np.int64)  # episodes recorded, all tasks
        self._task_episodes = np.zeros(k, dtype=np.int64)  # episodes recorded under the current weights
        self._task_index = np.zeros(k, dtype=np.int64)  # reconfigurations so far
        self._count = np.zeros(k, dtype=np.int64)  # |D| per learner
        self._capacity = 0
        self._observations = np.zeros((k, 0, N_STAGES + 1, N_OBSERVATIONS))
        self._actions = np.zeros((k, 0, N_STAGES), dtype=np.int64)
        self._rewards = np.zeros((k, 0, N_OBJECTIVES))
        self.models = self._untrained_models()
        self._acting_rows = _EpisodeRows()  # history state: rows of the episodes in progress (act)
        self._query_rows = _EpisodeRows()  # ... and of those a caller of q_values walks through
        self._lock = threading.RLock()

    # -- weights and data -----------------------------------------------------------------------

    def _broadcast_weights(self, weights: Any) -> np.ndarray:
        w = validate_weights(weights)
        if w.ndim == 1:
            w = np.broadcast_to(w, (self.n_learners, N_OBJECTIVES))
        if w.shape != (self.n_learners, N_OBJECTIVES):
            raise WeightsError(f"weights must have shape (2,) or ({self.n_learners}, 2), got {w.shape}")
        return np.array(w, dtype=np.float64)

    def _untrained_models(self) -> StageModels:
        k = self.n_learners
        return StageModels(tuple(torch.zeros(k, s.n_params, dtype=DTYPE) for s in self._specs),
                           np.zeros(k, dtype=bool), np.zeros(k, dtype=np.int64),
                           np.zeros((N_STAGES, k)), np.zeros((N_STAGES, k), dtype=np.int64))

    @property
    def episode_counts(self) -> np.ndarray:
        """Episodes recorded per learner over all tasks."""
        return self._episodes.copy()

    @property
    def task_episodes(self) -> np.ndarray:
        """Episodes recorded per learner under its current weights."""
        return self._task_episodes.copy()

    @property
    def task_indices(self) -> np.ndarray:
        """Number of reconfigurations (weight changes) per learner."""
        return self._task_index.copy()

    @property
    def dataset_sizes(self) -> np.ndarray:
        """|D| per learner (episodes)."""
        return self._count.copy()

    def dataset(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of learner k's stored episodes: observations (n, 6, 4), actions (n, 5), rewards (n, 2)."""
        n = self._count[k]
        return self._observations[k, :n].copy(), self._actions[k, :n].copy(), self._rewards[k, :n].copy()

    def epsilon(self) -> np.ndarray:
        """Exploration rate of the episode each learner is in now."""
        return np.asarray(self.config.exploration.epsilon(self._task_episodes, self._episodes), dtype=float)

    def set_weights(self, weights: Any, learners: Sequence[int] | None = None) -> np.ndarray:
        """Reconfigure: new weights from the next decision on; returns the mask of learners whose task changed.

        The same weights again are no new task. D and the models are kept, except by the baseline
        variant, which starts each task from an empty D and untrained models.
        """
        new = self._broadcast_weights(weights)
        selected = np.zeros(self.n_learners, dtype=bool)
        selected[list(range(self.n_learners)) if learners is None else list(learners)] = True
        changed = selected & np.any(new != self.weights, axis=1)
        with self._lock:
            self.weights[changed] = new[changed]
            self._task_episodes[changed] = 0
            self._task_index[changed] += 1
            if not self.config.keeps_data_across_tasks and changed.any():
                self._count[changed] = 0
                models = self.models
                thetas = tuple(torch.where(torch.as_tensor(changed)[:, None], torch.zeros_like(t), t)
                               for t in models.thetas)
                self.models = replace(models, thetas=thetas, trained=models.trained & ~changed,
                                      episodes_used=np.where(changed, 0, models.episodes_used))
        return changed

    def _check_episodes(self, observations: Any, actions: Any, rewards: Any):
        k = self.n_learners
        try:
            obs = np.asarray(observations, dtype=np.float64)
            rew = np.asarray(rewards, dtype=np.float64)
            act_raw = np.asarray(actions)
        except (TypeError, ValueError) as exc:
            raise EpisodeError(f"episode is not numeric: {exc}") from None
        if obs.shape != (k, N_STAGES + 1, N_OBSERVATIONS):
            raise EpisodeError(f"observations must have shape ({k}, {N_STAGES + 1}, {N_OBSERVATIONS}), got {obs.shape}")
        if act_raw.shape != (k, N_STAGES):
            raise EpisodeError(f"actions must have shape ({k}, {N_STAGES}), got {act_raw.shape}")
        if rew.shape != (k, N_OBJECTIVES):
            raise EpisodeError(f"reward must have shape ({k}, {N_OBJECTIVES}), got {rew.shape}")
        if not np.all(np.isfinite(obs)):
            raise EpisodeError("observations contain NaN or infinite values")
        if not np.all(np.isfinite(rew)):
            raise EpisodeError(f"reward contains NaN or infinite values: {rew.tolist()}")
        if act_raw.dtype.kind not in "iuf" or not np.all(np.isfinite(act_raw.astype(float))) \
                or np.any(act_raw.astype(float) != np.round(act_raw.astype(float))):
            raise EpisodeError(f"actions must be integers, got {act_raw.tolist()}")
        act = act_raw.astype(np.int64)
        if np.any((act < 0) | (act >= N_ACTIONS)):
            raise EpisodeError(f"actions must lie in 0..{N_ACTIONS - 1}, got {act.tolist()}")
        return obs, act, rew

    def record_episodes(self, observations: Any, actions: Any, rewards: Any) -> bool:
        """Add one finished episode per learner: observations (K, 6, 4), actions (K, 5), rewards (K, 2).

        Everything is validated before anything is stored (bad input raises EpisodeError, D unchanged).
        Returns True when a retraining is due (every ``retrain_every`` recorded episodes).
        """
        obs, act, rew = self._check_episodes(observations, actions, rewards)
        with self._lock:
            if self._count.max() >= self._capacity:
                self._grow(max(64, 2 * self._capacity))
            rows = np.arange(self.n_learners)
            self._observations[rows, self._count] = obs
            self._actions[rows, self._count] = act
            self._rewards[rows, self._count] = rew
            self._count += 1
            self._episodes += 1
            self._task_episodes += 1
            return bool(np.all(self._episodes % self.config.retrain_every == 0))

    def _grow(self, capacity: int) -> None:
        def grown(a):
            out = np.zeros((a.shape[0], capacity, *a.shape[2:]), dtype=a.dtype)
            out[:, :a.shape[1]] = a
            return out

        self._observations, self._actions, self._rewards = map(
            grown, (self._observations, self._actions, self._rewards))
        self._capacity = capacity

    # -- acting ---------------------------------------------------------------------------------

    def _inputs(self, states: np.ndarray, actions: np.ndarray, weights: np.ndarray | None) -> torch.Tensor:
        """Network inputs (..., n_inputs) from normalized states (..., state size), actions (...), weights (..., 2)."""
        parts = [states, ACTION_INPUTS[self.config.action_input][actions]]
        if self.config.variant == "weight_conditioned":
            assert weights is not None, "the weight-conditioned variant needs the weights"
            parts.append(weights / weights.sum(-1, keepdims=True))
        return torch.as_tensor(np.concatenate(parts, axis=-1), dtype=DTYPE)

    def _predict(self, models: StageModels, stage: int, x: torch.Tensor,
                 learners: slice = slice(None), shift: float = 0.0) -> tuple[np.ndarray, np.ndarray | None]:
        """Q values in reward units for inputs x (k, M, n_inputs) of ``learners``; zero for untrained ones.

        Returns the members' mean and, from the same forward pass, the mean plus ``shift`` times the
        members' standard deviation (None when ``shift`` is 0; negative: a pessimistic version).

        Runs in groups of learners of at most ``PREDICT_GROUP_ROWS`` input rows (memory and cache;
        a learner's outputs do not depend on its group).
        """
        thetas, trained = models.thetas[stage][learners], models.trained[learners]
        spec = self._specs[stage]
        members = spec.members
        k, m = x.shape[:2]
        group = max(1, PREDICT_GROUP_ROWS // max(m * members, 1))
        out = np.empty((k, m, spec.n_outputs))
        shifted = out if shift == 0.0 else np.empty_like(out)
        with torch.no_grad():
            for start in range(0, k, group):
                part = slice(start, start + group)
                theta = thetas[part].reshape(-1, spec.member.n_params)  # (k' * members, P)
                inputs = x[part] if members == 1 else x[part].repeat_interleave(members, 0)
                q = forward(spec.member, theta, inputs).double()
                q = q.view(-1, members, m, spec.n_outputs)
                out[part] = q.mean(1).numpy()
                if shift != 0.0:
                    shifted[part] = out[part] + shift * q.std(1, correction=0).numpy()
        keep = trained[:, None, None]
        out *= self.config.reward_scale
        if shift != 0.0:
            shifted *= self.config.reward_scale
        return np.where(keep, out, 0.0), (np.where(keep, shifted, 0.0) if shift != 0.0 else None)

    def _q_all_actions(self, models: StageModels, stage: int, states: np.ndarray,
                       weights: np.ndarray | None, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray | None]:
        """Q_t for every action: normalized states (K, M, state size) -> (K, M, 7, n_outputs), the
        members' mean and its version shifted by ``shift`` spreads (``_predict``).

        Inputs are built and evaluated per group of learners (the 7-fold inputs of a retraining's
        next states would otherwise take gigabytes at K = 100).
        """
        k, m = states.shape[:2]
        group = max(1, PREDICT_GROUP_ROWS // max(m * N_ACTIONS, 1))
        out = np.empty((k, m, N_ACTIONS, self.config.n_outputs))
        shifted = None if shift == 0.0 else np.empty_like(out)
        for start in range(0, k, group):
            part = slice(start, min(start + group, k))
            kk = part.stop - part.start
            s = np.broadcast_to(states[part, :, None, :], (kk, m, N_ACTIONS, states.shape[-1]))
            a = np.broadcast_to(np.arange(N_ACTIONS), (kk, m, N_ACTIONS))
            w = None if weights is None else np.broadcast_to(weights[part, :, None, :],
                                                             (kk, m, N_ACTIONS, N_OBJECTIVES))
            x = self._inputs(s, a, w).reshape(kk, m * N_ACTIONS, -1)
            mean, shifted_part = self._predict(models, stage, x, part, shift)
            out[part] = mean.reshape(kk, m, N_ACTIONS, -1)
            if shifted is not None and shifted_part is not None:
                shifted[part] = shifted_part.reshape(kk, m, N_ACTIONS, -1)
        return out, shifted

    def _scores(self, q: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Scalar value used for action choice: f(Q, w) for vector Q, Q itself for scalar Q."""
        if self.config.vector_q:
            return self._scalarize(q, weights)
        return q[..., 0]

    def _check_stage_observations(self, stage: Any, observations: Any, ndim: int) -> np.ndarray:
        """Raw rows ``(K, 4)`` (ndim 2) or ``(K, M, 4)`` (ndim 3); with ndim 3 also episode histories
        ``(K, M, stage + 1, 4)`` (rows 0..stage of each episode)."""
        if isinstance(stage, bool) or not isinstance(stage, (int, np.integer)) or not 0 <= stage < N_STAGES:
            raise EpisodeError(f"stage must be an integer in 0..{N_STAGES - 1}, got {stage!r}")
        try:
            obs = np.asarray(observations, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise EpisodeError(f"observation is not numeric: {exc}") from None
        history = ndim == 3 and obs.ndim == 4 and obs.shape[2] == stage + 1
        if (obs.ndim != ndim and not history) or obs.shape[0] != self.n_learners or obs.shape[-1] != N_OBSERVATIONS:
            expected = "(K, 4)" if ndim == 2 else f"(K, M, 4) or (K, M, {stage + 1}, 4)"
            raise EpisodeError(f"observations must have shape {expected} with K = {self.n_learners}, got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise EpisodeError(f"observation contains NaN or infinite values: {obs.tolist()}")
        return obs

    def _stage_states(self, rows: np.ndarray, stage: int) -> np.ndarray:
        """State input at ``stage`` from normalized rows ``(..., R, 4)``, R > stage: row ``stage`` or rows 0..stage."""
        if self.config.state == "history":
            part = rows[..., :stage + 1, :]
            return part.reshape(*part.shape[:-2], -1)
        return rows[..., stage, :]

    def _query_states(self, stage: int, obs: np.ndarray, episodes: _EpisodeRows, strict: bool) -> np.ndarray:
        """Normalized state inputs for the current rows ``(..., 4)`` or histories ``(..., stage + 1, 4)``.

        The history state remembers the rows of the episodes in progress (``episodes``), so callers
        may pass only the current row, stage by stage from stage 0.
        """
        if self.config.state == "row":
            return self.normalizer(obs if obs.ndim == 2 or obs.ndim == 3 else obs[..., stage, :])
        rows = obs if obs.ndim == 4 else episodes.add(stage, obs, strict)
        return self._stage_states(self.normalizer(rows), stage)

    def act(self, stage: int, observations: Any) -> BatchDecision:
        """Explorative (epsilon-greedy) decisions of all learners at ``stage`` for raw rows (K, 4).

        With the history state the learner keeps the rows of the episode in progress: stage 0 starts
        an episode; a stage never shown has the newest row shown before it (or this one) in its place.
        """
        obs = self._check_stage_observations(stage, observations, 2)
        states = self._query_states(stage, obs, self._acting_rows, strict=False)
        models, weights = self.models, self.weights.copy()
        with _ThreadLimit(self.config.torch_threads):
            q_all, q_shifted = self._q_all_actions(models, stage, states[:, None, :], weights[:, None, :],
                                                   self._explore_shift)
        q = q_all[:, 0]
        scores = self._scores(q, weights[:, None, :])
        explore_scores = scores if q_shifted is None else self._scores(q_shifted[:, 0], weights[:, None, :])
        eps = self.epsilon()
        actions = np.empty(self.n_learners, dtype=np.int64)
        explored = np.empty(self.n_learners, dtype=bool)
        for k, rng in enumerate(self.act_rngs):
            a, e = epsilon_greedy(explore_scores[k], eps[k], rng, self.config.random_ties)
            actions[k], explored[k] = a, e
        rows = np.arange(self.n_learners)
        return BatchDecision(actions, q[rows, actions], scores[rows, actions], eps, explored, q)

    def q_values(self, stage: int, observations: Any) -> np.ndarray:
        """Q_t for every action: raw rows (K, M, 4) -> (K, M, 7, n_outputs), current weights.

        Also takes histories (K, M, stage + 1, 4). With the history state, rows (K, M, 4) continue the
        M episodes of the previous call (stage - 1; stage 0 starts new ones); EpisodeError otherwise.
        """
        return self._query_q(stage, observations)[0]

    def greedy_actions(self, stage: int, observations: Any) -> np.ndarray:
        """Goal-policy actions (no exploration, ties to the lowest BHF) for raw rows (K, M, 4) -> (K, M);
        histories as in ``q_values``."""
        mean, cautious = self._query_q(stage, observations, -self.config.pessimism)
        return argmax_ties(self._scores(mean if cautious is None else cautious, self.weights[:, None, None, :]))

    def _query_q(self, stage: int, observations: Any, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray | None]:
        """``q_values`` and its version shifted by ``shift`` members' spreads (``_q_all_actions``)."""
        obs = self._check_stage_observations(stage, observations, 3)
        states = self._query_states(stage, obs, self._query_rows, strict=True)
        weights = np.broadcast_to(self.weights[:, None, :], (*obs.shape[:2], N_OBJECTIVES))
        with _ThreadLimit(self.config.torch_threads):
            return self._q_all_actions(self.models, stage, states, weights, shift)

    @property
    def _explore_shift(self) -> float:
        """Multiple of the members' spread added to their mean for the explorative policy's non-random
        choices: the exploration bonus where set, else the goal policy's pessimism (negative)."""
        return self.config.exploration_bonus if self.config.exploration_bonus > 0.0 else -self.config.pessimism

    # -- retraining -----------------------------------------------------------------------------

    def retrain_snapshot(self) -> RetrainSnapshot:
        """Everything a retraining reads, copied under the learner's lock; picklable, so another
        process can fit it (``fit_snapshot``) while this one keeps acting."""
        with self._lock:
            n = int(self._count.max())
            return RetrainSnapshot(
                config=self.config, normalizer=self.normalizer, n_learners=self.n_learners,
                observations=self._observations[:, :n].copy(), actions=self._actions[:, :n].copy(),
                rewards=self._rewards[:, :n].copy(), counts=self._count.copy(), old_models=self.models,
                weights=self.weights.copy(), epsilon=self.epsilon(),
                train_rng_states=[dict(rng.bit_generator.state) for rng in self.train_rngs])

    def compute_retrain(self) -> StageModels:
        """Train fresh stage networks on a snapshot of D, backwards in time (Q_4 first).

        Does not change the learner's acting state except its training random streams, so it may
        run in a background thread while ``act`` uses the installed models; install the result
        with ``install_models``.
        """
        result = fit_snapshot(self.retrain_snapshot())
        self._set_train_rng_states(result.train_rng_states)
        return result.models

    def _set_train_rng_states(self, states: Sequence[Mapping[str, Any]]) -> None:
        if len(states) != self.n_learners:
            raise ValueError(f"expected {self.n_learners} train random-stream states, got {len(states)}")
        for rng, state in zip(self.train_rngs, states, strict=False):
            rng.bit_generator.state = state

    def install_models(self, models: StageModels,
                       train_rng_states: Sequence[Mapping[str, Any]] | None = None) -> None:
        """Make ``models`` (from ``compute_retrain`` or ``fit_snapshot``) the ones used for acting.

        ``train_rng_states``: the training random streams as a ``fit_snapshot`` run in another
        process left them (``RetrainResult.train_rng_states``); installing them makes the learner
        continue exactly as if it had fitted in this process. None: leave the streams as they are.
        """
        if len(models.thetas) != N_STAGES or any(t.shape != (self.n_learners, s.n_params)
                                                 for t, s in zip(models.thetas, self._specs, strict=False)):
            raise ValueError("models do not match this learner's networks")
        with self._lock:
            if train_rng_states is not None:
                self._set_train_rng_states(train_rng_states)
            self.models = models

    def retrain(self) -> StageModels:
        """``compute_retrain`` then ``install_models``, in the calling thread."""
        models = self.compute_retrain()
        self.install_models(models)
        return models

    def _target_weights(self, weights: np.ndarray) -> np.ndarray:
        """Weights the targets are computed for, (K, G, 2): the current w, or the grid (weight-conditioned)."""
        if self.config.variant == "weight_conditioned":
            grid = np.asarray(self.config.weight_grid, dtype=np.float64)
            return np.broadcast_to(grid, (self.n_learners, *grid.shape)).copy()
        return weights[:, None, :]

    def _fit_all(self, obs, act, rew, counts, old: StageModels, weights, eps) -> StageModels:
        cfg = self.config
        k, n = act.shape[:2]
        target_w = self._target_weights(weights)  # (K, G, 2)
        g = target_w.shape[1]
        states = self.normalizer(obs)  # (K, N, 6, 4)
        mask_kn = (np.arange(n)[None, :] < counts[:, None])
        mask = torch.as_tensor(np.repeat(mask_kn, g, axis=1), dtype=DTYPE)  # (K, N*G), sample-major
        w_ng = np.broadcast_to(target_w[:, None], (k, n, g, N_OBJECTIVES))
        thetas: list[torch.Tensor] = [None] * N_STAGES  # type: ignore[list-item]
        fit_loss = np.zeros((N_STAGES, k))
        fit_iter = np.zeros((N_STAGES, k), dtype=np.int64)
        trained = counts > 0
        new_models: StageModels | None = None
        for t in range(N_STAGES - 1, -1, -1):
            s_now = self._stage_states(states, t)
            s_t = np.broadcast_to(s_now[:, :, None], (k, n, g, s_now.shape[-1]))
            a_t = np.broadcast_to(act[:, :, None, t], (k, n, g))
            x = self._inputs(s_t, a_t, w_ng).reshape(k, n * g, -1)
            q_old = self._predict(old, t, x)[0].reshape(k, n, g, -1)
            if cfg.input_scaling == "data":
                center, spread = _state_moments(s_now, mask_kn)
                scaled = (s_t - center[:, None, None]) / spread[:, None, None]
                x_fit = self._inputs(scaled, a_t, w_ng).reshape(k, n * g, -1)
            else:
                x_fit = x
            if t == N_STAGES - 1:
                if cfg.vector_q:
                    target = np.broadcast_to(rew[:, :, None, :], (k, n, g, N_OBJECTIVES))
                else:
                    target = self._scalarize(rew[:, :, None, :], target_w[:, None])[..., None]
            else:
                next_states = np.repeat(self._stage_states(states, t + 1), g, axis=1)  # (K, N*G, d), sample-major
                assert new_models is not None  # stage t + 1 is fitted before stage t
                chooses = cfg.update == "off_policy" and not (cfg.vector_q and cfg.off_policy_max == "componentwise")
                shift = -cfg.pessimism if chooses else 0.0  # a' is chosen by the goal policy's scores
                q_next, q_low = self._q_all_actions(new_models, t + 1, next_states,
                                                    w_ng.reshape(k, n * g, N_OBJECTIVES), shift)
                q_next = q_next.reshape(k, n, g, N_ACTIONS, -1)
                if q_low is not None:
                    q_low = q_low.reshape(k, n, g, N_ACTIONS, -1)
                target = cfg.discount * self._next_value(q_next, w_ng, eps, q_low)
            y = (1.0 - cfg.learning_rate) * q_old + cfg.learning_rate * target
            if cfg.target_clip:
                y = np.clip(y, 0.0, cfg.reward_scale)
            y_t = torch.as_tensor(y.reshape(k, n * g, -1) / cfg.reward_scale, dtype=DTYPE)
            spec, members = self._specs[t].member, cfg.ensemble
            # members of learner k are rows k * members .. k * members + members - 1
            theta0 = torch.stack([init_parameters(spec, self.train_rngs) for _ in range(members)], 1)
            theta0 = theta0.reshape(k * members, spec.n_params)  # drawn in any case: the same random streams
            ensemble_rows = np.repeat(np.arange(k), members)
            if cfg.input_scaling == "data":
                center, spread = center[ensemble_rows], spread[ensemble_rows]
            if cfg.warm_start:
                previous = old.thetas[t].reshape(k * members, spec.n_params)
                if cfg.input_scaling == "data":
                    previous = _rescale_state_inputs(spec, previous, center, spread, to_raw=False)
                theta0 = torch.where(torch.as_tensor(old.trained[ensemble_rows])[:, None], previous, theta0)
            if members > 1:
                x_fit, y_t, mask_fit = (v.repeat_interleave(members, 0) for v in (x_fit, y_t, mask))
            else:
                mask_fit = mask
            result = fit_lbfgs_batched(spec, theta0, x_fit, y_t, mask_fit, cfg.lbfgs)
            fitted = result.theta
            if cfg.input_scaling == "data":
                fitted = _rescale_state_inputs(spec, fitted, center, spread, to_raw=True)
            fitted = fitted.reshape(k, members * spec.n_params)
            thetas[t] = torch.where(torch.as_tensor(trained)[:, None], fitted, torch.zeros_like(fitted))
            fit_loss[t] = result.loss.double().numpy().reshape(k, members).mean(1)
            fit_iter[t] = result.iterations.numpy().reshape(k, members).max(1)
            new_models = StageModels(tuple(th if th is not None else torch.zeros(k, s.n_params, dtype=DTYPE)
                                           for th, s in zip(thetas, self._specs, strict=False)),
                                     trained, counts.copy(), fit_loss, fit_iter)
        assert new_models is not None
        return new_models

    def _next_value(self, q_next: np.ndarray, w_ng: np.ndarray, eps: np.ndarray,
                    q_choice: np.ndarray | None = None) -> np.ndarray:
        """Bootstrap value from Q_t+1(s', a') (K, N, G, 7, out) -> (K, N, G, out); a' is chosen on
        ``q_choice`` (the goal policy's pessimistic scores) where given, its value is the members' mean."""
        cfg = self.config
        if cfg.update == "off_policy" and cfg.vector_q and cfg.off_policy_max == "componentwise":
            return q_next.max(axis=3)
        scores = self._scores(q_next if q_choice is None else q_choice, w_ng[:, :, :, None, :])  # (K, N, G, 7)
        if cfg.update == "off_policy":
            chosen = argmax_ties(scores)
        else:
            chosen = np.empty(scores.shape[:3], dtype=np.int64)
            for k, rng in enumerate(self.train_rngs):
                chosen[k] = epsilon_greedy(scores[k], eps[k], rng, cfg.random_ties)[0]
        return np.take_along_axis(q_next, chosen[..., None, None], axis=3)[:, :, :, 0]

    # -- checkpoints ----------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write the whole learner state to one file (see ``morl_control.learning.checkpoint``)."""
        from morl_control.learning.checkpoint import save_learner

        save_learner(self, path)

    @classmethod
    def load(cls, path: str | Path) -> BatchedMorlNfq:
        """A learner that continues exactly as the saved one would have."""
        from morl_control.learning.checkpoint import load_learner

        return load_learner(path, as_class=cls)


@dataclass
class RetrainSnapshot:
    """What one retraining reads (``BatchedMorlNfq.retrain_snapshot``): D, the old models, the
    weights, epsilon, the training random-stream states and the learner settings. Picklable."""

    config: LearnerConfig
    normalizer: StateNormalizer
    n_learners: int
    observations: np.ndarray  # (K, N, 6, 4)
    actions: np.ndarray  # (K, N, 5)
    rewards: np.ndarray  # (K, N, 2)
    counts: np.ndarray  # (K,) |D| per learner
    old_models: StageModels
    weights: np.ndarray  # (K, 2)
    epsilon: np.ndarray  # (K,)
    train_rng_states: list[dict[str, Any]]


@dataclass
class RetrainResult:
    """The fitted models and the training random streams as the fit left them."""

    models: StageModels
    train_rng_states: list[dict[str, Any]]


def fit_snapshot(snapshot: RetrainSnapshot) -> RetrainResult:
    """Fit a retraining snapshot (the same ``_fit_all`` as ``compute_retrain``), in any process:
    a scratch learner with the snapshot's settings and random streams does the fitting."""
    fitter = BatchedMorlNfq(snapshot.config, n_learners=snapshot.n_learners, weights=snapshot.weights,
                            normalizer=snapshot.normalizer)
    fitter._set_train_rng_states(snapshot.train_rng_states)
    with _ThreadLimit(snapshot.config.torch_threads):
        models = fitter._fit_all(snapshot.observations, snapshot.actions, snapshot.rewards, snapshot.counts,
                                 snapshot.old_models, snapshot.weights, snapshot.epsilon)
    return RetrainResult(models, [dict(rng.bit_generator.state) for rng in fitter.train_rngs])


class MorlNfq(BatchedMorlNfq):
    """One MORL-NFQ learner (the K = 1 view) with per-episode, per-stage arguments."""

    def __init__(self, config: LearnerConfig | None = None, weights: Any = (5.0, 5.0), seed: int | None = 0,
                 normalizer: StateNormalizer | None = None):
        super().__init__(config, 1, weights, seed, normalizer)

    def act(self, stage: int, observation_row: Any) -> Decision:  # type: ignore[override]
        """Epsilon-greedy decision at ``stage`` for one raw observation row (4,)."""
        row = np.asarray(observation_row, dtype=np.float64) if not isinstance(observation_row, str) else observation_row
        if np.shape(row) != (N_OBSERVATIONS,):
            raise EpisodeError(f"observation row must have shape ({N_OBSERVATIONS},), got {np.shape(row)}")
        return super().act(stage, np.asarray(row)[None, :]).learner(0)

    def record_episode(self, observations: Any, actions: Any, reward: Any) -> bool:
        """Add one episode: observations (6, 4), actions (5,), reward (2,); True when a retrain is due."""
        return self.record_episodes(np.asarray(observations)[None], np.asarray(actions)[None],
                                    np.asarray(reward)[None])

    def set_weights(self, weights: Any, learners: Sequence[int] | None = None) -> bool:  # type: ignore[override]
        """New objective weights from the next decision on; True when they start a new task."""
        return bool(super().set_weights(weights, learners)[0])

    def greedy_action(self, stage: int, observation_row: Any) -> int:
        return int(self.greedy_actions(stage, np.asarray(observation_row, dtype=np.float64)[None, None, :])[0, 0])

    @property
    def episode_count(self) -> int:
        """Episodes recorded over all tasks."""
        return int(self._episodes[0])

    @property
    def task_episode(self) -> int:
        """Episodes recorded under the current weights (the epsilon index by default)."""
        return int(self._task_episodes[0])

    @property
    def dataset_size(self) -> int:
        """|D| in episodes."""
        return int(self._count[0])
