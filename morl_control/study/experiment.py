"""The seed paper's study at scale: many MORL-NFQ experiments on the vectorized simulator, no ROS.

One *experiment* is a sequence of tasks (objective weights, ``w_thickness`` drawn from 1..9,
``w_infeed = 10 - w_thickness``), each of ``episodes_per_task`` episodes. Every variant (paper
off-policy, paper on-policy, baseline, relabelled, weight-conditioned) runs the same sequences with
the same friction and measurement-noise draws per episode (paired comparison). The experiments of
one variant are trained together as one :class:`~morl_control.learning.nfq.BatchedMorlNfq` (K learners in
lockstep, each learner's result independent of the batch).

Outputs under the run directory::

    config.yaml                     the resolved study config (a rerun must match it)
    sequences.json                  the task sequences (weights per experiment and task position)
    records/<variant>/exp_NNNNN.parquet      per-episode records (columns: ``RECORD_COLUMNS``)
    evaluations/<variant>/exp_NNNNN.parquet  greedy-policy evaluations at every bin end
    mcap/<variant>/exp_NNNNN.mcap   optional, the live agent's log format (``replay`` reads it)

An experiment is finished when its records file exists (written atomically, last); a rerun skips
finished experiments. CLI: ``morl-study CONFIG [--run-dir DIR] [--results DIR] [--executor local|ray]``.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from morl_interfaces.facts import N_STAGES
from morl_interfaces.processes import exit_with_parent

REPO_ROOT = Path(__file__).resolve().parents[2]
N_OBS = 4
EXECUTORS = ("local", "ray")
LEARNER_VARIANTS = ("morl", "baseline", "relabelled", "weight_conditioned")
RECORD_COLUMNS = (
    "experiment", "variant", "task_position", "w_infeed", "w_thickness", "episode", "task_episode",
    "reward_infeed", "reward_thickness", "h", "failed", "epsilon", "explored_stages",
    *[f"action_{t}" for t in range(N_STAGES)],
    *[f"q{t}_infeed" for t in range(N_STAGES)], *[f"q{t}_thickness" for t in range(N_STAGES)],
    *[f"q{t}_h" for t in range(N_STAGES)],
    "friction", "rim_draw_in_mm", "min_thickness_mm",
)
EVALUATION_COLUMNS = ("experiment", "variant", "task_position", "w_infeed", "w_thickness", "task_episode",
                      "greedy_h", "greedy_h_sem", "greedy_failure_rate", "oracle_h", "oracle_fraction")
# keys of the config that do not change results (may differ on a resumed run)
EXECUTION_KEYS = ("batch_size", "workers", "executor", "mcap")


class StudyConfigError(ValueError):
    """A study config with a missing, unknown or invalid key."""


class StudyError(RuntimeError):
    """A run directory that does not fit the config, or records that cannot be read."""


# ----------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class VariantSpec:
    """One study variant: a name, and the learner settings that differ from the study's learner."""

    name: str
    learner: Mapping[str, Any]

    @property
    def learner_variant(self) -> str:
        return str(self.learner.get("variant", "morl"))

    @property
    def is_baseline(self) -> bool:
        return self.learner_variant == "baseline"


@dataclass(frozen=True)
class StudyConfig:
    """All settings of a study (see config/study_paper.yaml for the meaning of each key)."""

    name: str
    seed: int
    experiments: int
    tasks_per_sequence: int
    episodes_per_task: int
    variants: tuple[VariantSpec, ...]
    w_thickness_choices: tuple[int, ...] = tuple(range(1, 10))
    weight_sum: float = 10.0
    distinct_consecutive: bool = True
    baseline_tasks: str = "all"
    bin_size: int = 250
    eval_episodes: int = 200
    batch_size: int = 100
    workers: int = 1
    executor: str = "local"
    mcap: bool = False
    learner: Mapping[str, Any] = field(default_factory=dict)
    process: Mapping[str, Any] | str | None = None

    REQUIRED = ("name", "seed", "experiments", "tasks_per_sequence", "episodes_per_task", "variants")

    def __post_init__(self) -> None:
        from morl_control.learning.nfq import ConfigError, LearnerConfig

        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise StudyConfigError(f"study config 'seed' must be a non-negative integer, got {self.seed!r}")
        ints = {"experiments": self.experiments, "tasks_per_sequence": self.tasks_per_sequence,
                "episodes_per_task": self.episodes_per_task, "bin_size": self.bin_size,
                "batch_size": self.batch_size, "workers": self.workers}
        for key, value in ints.items():
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise StudyConfigError(f"study config {key!r} must be a positive integer, got {value!r}")
        if isinstance(self.eval_episodes, bool) or not isinstance(self.eval_episodes, int) or \
                not (self.eval_episodes == 0 or self.eval_episodes >= 2):
            raise StudyConfigError(f"study config 'eval_episodes' must be 0 (off) or >= 2, got {self.eval_episodes!r}")
        if self.episodes_per_task % self.bin_size:
            raise StudyConfigError(f"study config 'bin_size' ({self.bin_size}) must divide 'episodes_per_task' "
                                   f"({self.episodes_per_task})")
        choices = np.asarray(self.w_thickness_choices, dtype=float)
        if choices.size == 0 or np.any(~np.isfinite(choices)) or np.any(choices < 0) \
                or np.any(choices > self.weight_sum) or not np.isfinite(self.weight_sum):
            raise StudyConfigError(f"study config 'w_thickness_choices' must lie in [0, weight_sum={self.weight_sum}], "
                                   f"got {list(self.w_thickness_choices)}")
        if self.distinct_consecutive and self.tasks_per_sequence > 1 and len(set(self.w_thickness_choices)) < 2:
            raise StudyConfigError("study config 'distinct_consecutive' needs at least two 'w_thickness_choices'")
        if self.baseline_tasks not in ("all", "first"):
            raise StudyConfigError(f"study config 'baseline_tasks' must be 'all' or 'first', "
                                   f"got {self.baseline_tasks!r}")
        if self.executor not in EXECUTORS:
            raise StudyConfigError(f"study config 'executor' must be one of {list(EXECUTORS)}, got {self.executor!r}")
        if not self.variants:
            raise StudyConfigError("study config 'variants' is empty")
        names = [v.name for v in self.variants]
        if len(set(names)) != len(names):
            raise StudyConfigError(f"study config 'variants' has duplicate names: {names}")
        for v in self.variants:
            try:
                LearnerConfig.from_dict({**self.learner, **v.learner})
            except ConfigError as exc:
                raise StudyConfigError(f"study config variants.{v.name}: {exc}") from None
        self.process_config()  # raises for a bad process section

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> StudyConfig:
        """Config from a mapping (a top-level ``study:`` section plus ``variants``, ``learner``, ``process``,
        or all keys flat). Missing required or unknown keys raise StudyConfigError naming them."""
        if not isinstance(data, Mapping):
            raise StudyConfigError(f"study config must be a mapping, got {type(data).__name__}")
        flat = dict(data)
        if "study" in flat:
            section = flat.pop("study")
            if not isinstance(section, Mapping):
                raise StudyConfigError("study config 'study' must be a mapping")
            flat.update(section)
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(flat) - known)
        if unknown:
            raise StudyConfigError(f"unknown study config keys {unknown}; known: {sorted(known)}")
        missing = [k for k in cls.REQUIRED if k not in flat]
        if missing:
            raise StudyConfigError(f"study config lacks required keys {missing}")
        raw_variants = flat["variants"]
        if not isinstance(raw_variants, Mapping):
            raise StudyConfigError("study config 'variants' must map variant names to learner settings")
        variants = []
        for name, settings in raw_variants.items():
            if settings is None:
                settings = {}
            if not isinstance(settings, Mapping):
                raise StudyConfigError(f"study config variants.{name} must be a mapping of learner settings")
            variants.append(VariantSpec(str(name), dict(settings)))
        flat["variants"] = tuple(variants)
        learner = flat.get("learner") or {}
        if not isinstance(learner, Mapping):
            raise StudyConfigError("study config 'learner' must be a mapping")
        flat["learner"] = dict(learner)
        if "w_thickness_choices" in flat:
            try:
                flat["w_thickness_choices"] = tuple(int(x) if float(x).is_integer() else float(x)
                                                    for x in flat["w_thickness_choices"])
            except (TypeError, ValueError):
                raise StudyConfigError(f"study config 'w_thickness_choices' must be a list of numbers, "
                                       f"got {flat['w_thickness_choices']!r}") from None
        for key in ("weight_sum",):
            if key in flat:
                try:
                    flat[key] = float(flat[key])
                except (TypeError, ValueError):
                    raise StudyConfigError(f"study config {key!r} must be a number, got {flat[key]!r}") from None
        for key in ("distinct_consecutive", "mcap"):
            if key in flat and not isinstance(flat[key], bool):
                raise StudyConfigError(f"study config {key!r} must be true or false, got {flat[key]!r}")
        try:
            return cls(**flat)
        except TypeError as exc:
            raise StudyConfigError(f"study config: {exc}") from None

    @classmethod
    def from_yaml(cls, path: str | Path) -> StudyConfig:
        try:
            data = yaml.safe_load(Path(path).read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise StudyConfigError(f"cannot read study config {path}: {exc}") from None
        return cls.from_dict(data or {})

    def to_dict(self) -> dict[str, Any]:
        """YAML-able form that ``from_dict`` reads back to an equal config."""
        return {"study": {"name": self.name, "seed": int(self.seed), "experiments": self.experiments,
                          "tasks_per_sequence": self.tasks_per_sequence, "episodes_per_task": self.episodes_per_task,
                          "w_thickness_choices": list(self.w_thickness_choices), "weight_sum": self.weight_sum,
                          "distinct_consecutive": self.distinct_consecutive, "baseline_tasks": self.baseline_tasks,
                          "bin_size": self.bin_size, "eval_episodes": self.eval_episodes,
                          "batch_size": self.batch_size, "workers": self.workers, "executor": self.executor,
                          "mcap": self.mcap},
                "variants": {v.name: dict(v.learner) for v in self.variants},
                "learner": dict(self.learner),
                "process": copy.deepcopy(self.process) if not isinstance(self.process, str) else self.process}

    def replace(self, **changes: Any) -> StudyConfig:
        data = self.to_dict()
        for key, value in changes.items():
            if key in data["study"]:
                data["study"][key] = value
            else:
                data[key] = value
        return StudyConfig.from_dict(data)

    def variant(self, name: str) -> VariantSpec:
        for v in self.variants:
            if v.name == name:
                return v
        raise StudyConfigError(f"no variant {name!r} in the study; variants: {[v.name for v in self.variants]}")

    def learner_config(self, variant: VariantSpec):
        from morl_control.learning.nfq import LearnerConfig

        return LearnerConfig.from_dict({**self.learner, **variant.learner})

    def process_config(self):
        """The simulator config: a mapping, a YAML path (relative to the repository), or None (defaults)."""
        from sim_node.process import ConfigError, ProcessConfig

        try:
            if self.process is None:
                return ProcessConfig()
            if isinstance(self.process, str):
                path = Path(self.process)
                return ProcessConfig.from_yaml(path if path.is_absolute() else REPO_ROOT / path)
            return ProcessConfig.from_dict(dict(self.process))
        except (ConfigError, OSError) as exc:
            raise StudyConfigError(f"study config 'process': {exc}") from None

    def tasks_for(self, variant: VariantSpec) -> int:
        """Task positions a variant runs (the baseline may run only the first)."""
        return 1 if variant.is_baseline and self.baseline_tasks == "first" else self.tasks_per_sequence

    def episodes_for(self, variant: VariantSpec) -> int:
        return self.tasks_for(variant) * self.episodes_per_task

    def result_dict(self) -> dict[str, Any]:
        """The config less the keys that do not change any result, with the process config resolved (a
        process file whose content changes changes the results)."""
        data = self.resolved_dict()
        for key in EXECUTION_KEYS:
            data["study"].pop(key, None)
        return data

    def resolved_dict(self) -> dict[str, Any]:
        """`to_dict` with the process config as the full mapping it resolves to."""
        return {**self.to_dict(), "process": self.process_config().to_dict()}


# ----------------------------------------------------------------------------------------------
# paired random streams


def _stream(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), *map(int, keys)]))


STREAM_SEQUENCE, STREAM_FRICTION, STREAM_NOISE, STREAM_LEARNER, STREAM_EVALUATION = range(5)


def task_sequences(config: StudyConfig) -> np.ndarray:
    """Weights (experiments, tasks, 2) as (w_infeed, w_thickness); the same for every variant.

    Experiment i's sequence is drawn from its own stream, so adding experiments keeps the first ones.
    With ``distinct_consecutive`` a task never repeats the weights of the one before (a reconfiguration).
    """
    choices = np.asarray(config.w_thickness_choices, dtype=float)
    out = np.zeros((config.experiments, config.tasks_per_sequence, 2))
    for i in range(config.experiments):
        rng = _stream(config.seed, STREAM_SEQUENCE, i)
        previous = None
        for p in range(config.tasks_per_sequence):
            pool = choices if previous is None or not config.distinct_consecutive else choices[choices != previous]
            w_thickness = float(rng.choice(pool))
            out[i, p] = (config.weight_sum - w_thickness, w_thickness)
            previous = w_thickness
    return out


def experiment_friction(config: StudyConfig, experiment: int, process_config) -> np.ndarray:
    """Friction of every episode of one experiment (tasks * episodes,), shared by all variants."""
    from sim_node.process import sample_friction

    rng = _stream(config.seed, STREAM_FRICTION, experiment)
    return sample_friction(process_config, rng, config.tasks_per_sequence * config.episodes_per_task)


def experiment_noise(config: StudyConfig, experiment: int, process_config) -> np.ndarray:
    """Measurement noise (tasks * episodes, 5, 4) added to the noise-free rows after each stage."""
    rng = _stream(config.seed, STREAM_NOISE, experiment)
    n = config.tasks_per_sequence * config.episodes_per_task
    return rng.normal(size=(n, N_STAGES, N_OBS)) * np.asarray(process_config.noise_sigma)[None, None, :]


def learner_seed(config: StudyConfig, experiment: int, task_position: int = 0) -> int:
    """Learner seed of one experiment (the baseline gets a fresh learner, and seed, per task)."""
    return int(np.random.SeedSequence([int(config.seed), STREAM_LEARNER, experiment, task_position])
               .generate_state(1)[0])


# ----------------------------------------------------------------------------------------------
# one unit of work: K experiments of one variant, trained together


def run_directory_paths(run_dir: Path, variant: str, experiment: int) -> dict[str, Path]:
    stem = f"exp_{experiment:05d}"
    return {"records": run_dir / "records" / variant / f"{stem}.parquet",
            "evaluations": run_dir / "evaluations" / variant / f"{stem}.parquet",
            "mcap": run_dir / "mcap" / variant / f"{stem}.mcap"}


def _write_parquet(columns: Mapping[str, np.ndarray], path: Path) -> None:
    """Write a table atomically (temporary name, then rename): a file that exists is complete."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    pq.write_table(pa.table({k: np.asarray(v) for k, v in columns.items()}), tmp, compression="zstd")
    os.replace(tmp, path)


class _Recorder:
    """Per-episode arrays of K experiments, filled in lockstep."""

    def __init__(self, k: int, n: int, vector_q: bool):
        self.k, self.n = k, n
        self.obs = np.zeros((k, n, N_STAGES + 1, N_OBS))
        self.actions = np.zeros((k, n, N_STAGES), dtype=np.int8)
        self.q_vec = np.full((k, n, N_STAGES, 2), np.nan)
        self.q_h = np.zeros((k, n, N_STAGES))
        self.epsilon = np.zeros((k, n))
        self.explored = np.zeros((k, n, N_STAGES), dtype=bool)
        self.reward = np.zeros((k, n, 2))
        self.failed = np.zeros((k, n), dtype=bool)
        self.rim = np.zeros((k, n))
        self.thickness = np.zeros((k, n))
        self.vector_q = vector_q


def _greedy_evaluation(learner, config: StudyConfig, experiments: Sequence[int], position: int, task_episode: int,
                       process_config, oracle: Callable[[tuple[float, float]], float]) -> dict[str, np.ndarray]:
    """Goal policy of each learner on ``eval_episodes`` fresh episodes, paired across variants."""
    from morl_interfaces.scalarization import harmonic_mean
    from sim_node.process import DeepDrawingProcess, sample_friction

    k, n = len(experiments), config.eval_episodes
    friction = np.zeros((k, n))
    noise = np.zeros((k, n, N_STAGES, N_OBS))
    sigma = np.asarray(process_config.noise_sigma)
    for j, i in enumerate(experiments):
        rng = _stream(config.seed, STREAM_EVALUATION, i, position, task_episode)
        friction[j] = sample_friction(process_config, rng, n)
        noise[j] = rng.normal(size=(n, N_STAGES, N_OBS)) * sigma
    sim = DeepDrawingProcess(process_config, seed=0)
    obs = sim.reset(k * n, friction=friction.ravel())
    info: dict = {}
    reward = np.zeros((k * n, 2))
    for t in range(N_STAGES):
        actions = learner.greedy_actions(t, obs.reshape(k, n, N_OBS))
        _, reward, _, info = sim.step(actions.reshape(-1))
        obs = info["noise_free_observation"] + noise[:, :, t].reshape(-1, N_OBS)
    rewards = reward.reshape(k, n, 2)
    h = harmonic_mean(rewards, learner.weights[:, None, :])
    failed = np.asarray(info["failed"], dtype=bool).reshape(k, n)
    oracle_h = np.array([oracle((float(w[0]), float(w[1]))) for w in learner.weights])
    return {"greedy_h": h.mean(1), "greedy_h_sem": h.std(1, ddof=1) / np.sqrt(n),
            "greedy_failure_rate": failed.mean(1), "oracle_h": oracle_h, "oracle_fraction": h.mean(1) / oracle_h}


def run_unit(config_data: Mapping[str, Any], variant_name: str, experiments: Sequence[int], run_dir: str | Path,
             progress: Callable[[str, int], None] | None = None) -> list[int]:
    """Train the experiments ``experiments`` of one variant together and write their files.

    ``config_data`` is ``StudyConfig.to_dict()`` (plain data, so the unit can travel to a worker
    process or a Ray task). ``progress(variant, episodes)`` is called as episodes finish.
    Returns the experiments written.
    """
    import torch

    from morl_control.learning.evaluation import oracle_reference
    from morl_control.learning.nfq import BatchedMorlNfq, StateNormalizer
    from morl_interfaces.scalarization import harmonic_mean
    from sim_node.process import DeepDrawingProcess

    config = StudyConfig.from_dict(config_data)
    variant = config.variant(variant_name)
    run_dir = Path(run_dir)
    experiments = [int(i) for i in experiments]
    k = len(experiments)
    learner_config = config.learner_config(variant)
    torch.set_num_threads(learner_config.torch_threads)
    process_config = config.process_config()
    normalizer = StateNormalizer.from_process_config(process_config)
    sequences = task_sequences(config)[experiments]  # (K, tasks, 2)
    n_tasks, n_ep = config.tasks_for(variant), config.episodes_per_task
    total = n_tasks * n_ep
    friction = np.stack([experiment_friction(config, i, process_config) for i in experiments])[:, :total]
    noise = np.stack([experiment_noise(config, i, process_config) for i in experiments])[:, :total]
    oracle_cache: dict[tuple[float, float], float] = {}

    def oracle(w: tuple[float, float]) -> float:
        if w not in oracle_cache:
            oracle_cache[w] = oracle_reference(w, process_config).clairvoyant
        return oracle_cache[w]

    rec = _Recorder(k, total, learner_config.vector_q)
    evaluations: list[dict[str, np.ndarray]] = []
    sim = DeepDrawingProcess(process_config, seed=0)  # its own noise is replaced by the paired draws
    learner = None
    reported = 0
    for position in range(n_tasks):
        weights = sequences[:, position]
        if learner is None or variant.is_baseline:
            learner = BatchedMorlNfq(learner_config, k, weights,
                                     seed=[learner_seed(config, i, position if variant.is_baseline else 0)
                                           for i in experiments], normalizer=normalizer)
        else:
            learner.set_weights(weights)
        for task_episode in range(n_ep):
            e = position * n_ep + task_episode
            obs = sim.reset(k, friction=friction[:, e])
            rec.obs[:, e, 0] = obs
            info: dict = {}
            reward = np.zeros((k, 2))
            for t in range(N_STAGES):
                decision = learner.act(t, obs)
                rec.actions[:, e, t] = decision.actions
                if rec.vector_q:
                    rec.q_vec[:, e, t] = decision.q_vectors
                rec.q_h[:, e, t] = decision.q_scalarized
                rec.explored[:, e, t] = decision.explored
                _, reward, _, info = sim.step(decision.actions)
                obs = info["noise_free_observation"] + noise[:, e, t]
                rec.obs[:, e, t + 1] = obs
            rec.epsilon[:, e] = decision.epsilon
            rec.reward[:, e] = reward
            rec.failed[:, e] = info["failed"]
            rec.rim[:, e] = info["rim_draw_in_mm"]
            rec.thickness[:, e] = info["min_thickness_mm"]
            if learner.record_episodes(rec.obs[:, e], rec.actions[:, e], reward):
                learner.retrain()
            if config.eval_episodes and (task_episode + 1) % config.bin_size == 0:
                result = _greedy_evaluation(learner, config, experiments, position, task_episode + 1,
                                            process_config, oracle)
                result.update(task_position=np.full(k, position), task_episode=np.full(k, task_episode + 1),
                              w_infeed=weights[:, 0], w_thickness=weights[:, 1])
                evaluations.append(result)
            if progress is not None and (e + 1 - reported >= 25 or e + 1 == total):
                progress(variant.name, k * (e + 1 - reported))
                reported = e + 1
    weights_per_episode = np.repeat(sequences[:, :n_tasks], n_ep, axis=1)  # (K, total, 2)
    h = harmonic_mean(rec.reward, weights_per_episode)
    for j, i in enumerate(experiments):
        paths = run_directory_paths(run_dir, variant.name, i)
        if evaluations:
            _write_parquet({"experiment": np.full(len(evaluations), i, dtype=np.int32),
                            "variant": np.array([variant.name] * len(evaluations)),
                            **{c: np.array([ev[c][j] for ev in evaluations]) for c in EVALUATION_COLUMNS[2:]}},
                           paths["evaluations"])
        if config.mcap:
            _write_mcap(paths["mcap"], rec, j, weights_per_episode[j], friction[j], config, variant, i)
        columns: dict[str, np.ndarray] = {
            "experiment": np.full(total, i, dtype=np.int32), "variant": np.array([variant.name] * total),
            "task_position": np.repeat(np.arange(n_tasks, dtype=np.int8), n_ep),
            "w_infeed": weights_per_episode[j, :, 0], "w_thickness": weights_per_episode[j, :, 1],
            "episode": np.arange(total, dtype=np.int32),
            "task_episode": np.tile(np.arange(n_ep, dtype=np.int32), n_tasks),
            "reward_infeed": rec.reward[j, :, 0], "reward_thickness": rec.reward[j, :, 1], "h": h[j],
            "failed": rec.failed[j], "epsilon": rec.epsilon[j].astype(np.float32),
            "explored_stages": rec.explored[j].sum(1).astype(np.int8)}
        for t in range(N_STAGES):
            columns[f"action_{t}"] = rec.actions[j, :, t]
        for t in range(N_STAGES):
            columns[f"q{t}_infeed"] = rec.q_vec[j, :, t, 0].astype(np.float32)
        for t in range(N_STAGES):
            columns[f"q{t}_thickness"] = rec.q_vec[j, :, t, 1].astype(np.float32)
        for t in range(N_STAGES):
            columns[f"q{t}_h"] = rec.q_h[j, :, t].astype(np.float32)
        columns.update(friction=friction[j], rim_draw_in_mm=rec.rim[j].astype(np.float32),
                       min_thickness_mm=rec.thickness[j].astype(np.float32))
        _write_parquet(columns, paths["records"])  # last: its presence marks the experiment finished
    return experiments


def _write_mcap(path: Path, rec: _Recorder, j: int, weights: np.ndarray, friction: np.ndarray,
                config: StudyConfig, variant: VariantSpec, experiment: int) -> None:
    """One experiment in the live agent's MCAP format (``morl-replay`` reads it)."""
    from morl_control.log import BHF_LEVELS_KN, EpisodeLogWriter, EpisodeRecord

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()  # a leftover of an interrupted run: the experiment is being redone
    levels = np.asarray(BHF_LEVELS_KN)
    with EpisodeLogWriter(path, {"study": {"name": config.name, "variant": variant.name, "experiment": str(experiment),
                                    "learner_variant": variant.learner_variant}},
                          fsync=False) as log:
        for e in range(rec.n):
            q_vec = rec.q_vec[j, e] if rec.vector_q else np.repeat(rec.q_h[j, e][:, None], 2, axis=1)
            log.write_episode(EpisodeRecord(
                episode=e, observations=rec.obs[j, e], bhf_kN=levels[rec.actions[j, e].astype(int)], q_vectors=q_vec,
                q_scalarized=rec.q_h[j, e], epsilon=np.full(N_STAGES, rec.epsilon[j, e]), explored=rec.explored[j, e],
                reward=rec.reward[j, e], failed=bool(rec.failed[j, e]), sim_friction=float(friction[e]),
                sim_rim_draw_in_mm=float(rec.rim[j, e]), sim_min_thickness_mm=float(rec.thickness[j, e]),
                weights=weights[e]), stamp_ns=(e + 1) * 1_000_000_000,
                new_task=e > 0 and e % config.episodes_per_task == 0)


# ----------------------------------------------------------------------------------------------
# planning, executing, resuming


@dataclass(frozen=True)
class WorkUnit:
    variant: str
    experiments: tuple[int, ...]
    episodes: int  # learner-episodes in the unit (progress total)


def prepare_run_directory(config: StudyConfig, run_dir: str | Path) -> Path:
    """Create the run directory or check that it belongs to this config (results-relevant keys)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "config.yaml"
    if config_path.exists():
        try:
            previous = StudyConfig.from_yaml(config_path).result_dict()
        except StudyConfigError as exc:
            raise StudyError(f"{config_path} is unreadable ({exc}); use another --run-dir") from None
        current = config.result_dict()
        if previous != current:
            differing = sorted(_diff_keys(previous, current))
            raise StudyError(f"{run_dir} holds a run of a different config (differs in {differing}); "
                             f"use another --run-dir to start a new run")
    tmp = config_path.with_suffix(".tmp")
    tmp.write_text(yaml.safe_dump(config.resolved_dict(), sort_keys=False))
    os.replace(tmp, config_path)
    sequences = task_sequences(config)
    (run_dir / "sequences.json").write_text(json.dumps(
        {"columns": ["w_infeed", "w_thickness"], "sequences": sequences.tolist()}))
    return run_dir


def _diff_keys(a: Any, b: Any, prefix: str = "") -> set[str]:
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out: set[str] = set()
        for key in set(a) | set(b):
            out |= _diff_keys(a.get(key), b.get(key), f"{prefix}{key}.")
        return out
    return set() if a == b else {prefix.rstrip(".")}


def finished_experiments(run_dir: str | Path, variant: str) -> set[int]:
    folder = Path(run_dir) / "records" / variant
    if not folder.is_dir():
        return set()
    return {int(p.stem.split("_")[1]) for p in folder.glob("exp_*.parquet")}


def plan_units(config: StudyConfig, run_dir: str | Path) -> list[WorkUnit]:
    """Batches of at most ``batch_size`` unfinished experiments per variant."""
    units = []
    for v in config.variants:
        todo = sorted(set(range(config.experiments)) - finished_experiments(run_dir, v.name))
        for start in range(0, len(todo), config.batch_size):
            chunk = tuple(todo[start:start + config.batch_size])
            units.append(WorkUnit(v.name, chunk, len(chunk) * config.episodes_for(v)))
    return units


def _progress_bars(config: StudyConfig, units: Sequence[WorkUnit], disable: bool):
    from tqdm import tqdm

    bars = {"overall": tqdm(total=sum(u.episodes for u in units), desc="study", unit="ep", disable=disable,
                            position=0, dynamic_ncols=True)}
    for index, v in enumerate(config.variants, start=1):
        total = sum(u.episodes for u in units if u.variant == v.name)
        bars[v.name] = tqdm(total=total, desc=f"  {v.name}", unit="ep", disable=disable or total == 0,
                            position=index, leave=True, dynamic_ncols=True)
    return bars


def run_study(config: StudyConfig, run_dir: str | Path, *, executor: str | None = None, workers: int | None = None,
              show_progress: bool = True) -> dict[str, Any]:
    """Run every unfinished experiment of every variant; returns counts and the wall time.

    Executors: ``local`` (in this process for one worker, else a pool of worker processes) and
    ``ray`` (each work unit a Ray task; connects to ``RAY_ADDRESS`` or starts a local instance).
    """
    executor = executor or config.executor
    workers = workers or config.workers
    if executor not in EXECUTORS:
        raise StudyConfigError(f"executor must be one of {list(EXECUTORS)}, got {executor!r}")
    run_dir = prepare_run_directory(config, run_dir)
    units = plan_units(config, run_dir)
    skipped = {v.name: len(finished_experiments(run_dir, v.name)) for v in config.variants}
    bars = _progress_bars(config, units, disable=not show_progress)

    def advance(variant: str, n: int) -> None:
        bars["overall"].update(n)
        bars[variant].update(n)

    start = time.perf_counter()
    data = config.to_dict()
    try:
        if executor == "ray":
            _run_ray(data, units, run_dir, advance)
        elif workers <= 1 or len(units) <= 1:
            for unit in units:
                run_unit(data, unit.variant, unit.experiments, run_dir, advance)
        else:
            _run_processes(data, units, run_dir, advance, workers)
    finally:
        for bar in bars.values():
            bar.close()
    return {"units": len(units), "experiments_run": sum(len(u.experiments) for u in units),
            "experiments_skipped": skipped, "wall_s": time.perf_counter() - start, "run_dir": str(run_dir)}


def _run_processes(data, units, run_dir, advance, workers: int) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    context = mp.get_context("spawn")  # no forked torch/thread state
    with context.Manager() as manager:
        messages = manager.Queue()
        stop = threading.Event()

        def pump() -> None:
            while not stop.is_set():
                try:
                    advance(*messages.get(timeout=0.2))
                except queue.Empty:
                    continue
                except (EOFError, OSError):  # the manager is gone (a signal to the process group)
                    return

        thread = threading.Thread(target=pump, daemon=True)
        thread.start()
        # Workers end with this process even when it is killed (SIGKILL runs no cleanup).
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=exit_with_parent,
                                   initargs=(os.getpid(),))
        try:
            futures = [pool.submit(_run_unit_reporting, data, u.variant, u.experiments, str(run_dir), messages)
                       for u in units]
            for future in as_completed(futures):
                future.result()  # re-raises a worker's error
        except BaseException:
            # Interrupted (Ctrl-C, SIGTERM) or a worker failed: stop the other workers now instead of
            # waiting for their batches; every finished experiment is already on disk (atomic writes).
            pool.shutdown(wait=False, cancel_futures=True)
            for process in list((pool._processes or {}).values()):  # 3.11 has no public terminate
                process.terminate()
            raise
        else:
            pool.shutdown()
        finally:
            stop.set()
            thread.join()
            while True:
                try:
                    advance(*messages.get_nowait())
                except (queue.Empty, EOFError, OSError):
                    break


def _run_unit_reporting(data, variant, experiments, run_dir, messages) -> list[int]:
    return run_unit(data, variant, experiments, run_dir, lambda v, n: messages.put((v, n)))


def _run_ray(data, units, run_dir, advance) -> None:
    try:
        import ray
    except ImportError:
        raise StudyError("the ray executor needs Ray (pip install 'ray[default]'), which is not installed") from None
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=os.environ.get("RAY_ADDRESS"), include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": str(REPO_ROOT)}})
    try:
        remote = ray.remote(num_cpus=1)(run_unit)
        pending = {remote.remote(data, u.variant, u.experiments, str(run_dir)): u for u in units}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                ray.get(ref)
                unit = pending.pop(ref)
                advance(unit.variant, unit.episodes)
    finally:
        if started_here:
            ray.shutdown()


# ----------------------------------------------------------------------------------------------
# reading a run back


def load_records_file(path: str | Path) -> dict[str, np.ndarray]:
    """One records (or evaluations) file as a dict of columns; StudyError names an unreadable file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise StudyError(f"cannot read {path}: {exc}; delete it to have a rerun redo that experiment") from None
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}


def load_records(run_dir: str | Path, variants: Iterable[str] | None = None,
                 kind: str = "records") -> dict[str, np.ndarray]:
    """All finished experiments' records (or ``kind="evaluations"``) as one dict of columns."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(run_dir) / kind
    if not root.is_dir():
        raise StudyError(f"{root} does not exist: no finished experiments in {run_dir}")
    names = list(variants) if variants is not None else sorted(p.name for p in root.iterdir() if p.is_dir())
    tables = []
    for name in names:
        for path in sorted((root / name).glob("exp_*.parquet")):
            try:
                tables.append(pq.read_table(path))
            except (pa.ArrowInvalid, OSError) as exc:
                raise StudyError(f"cannot read {path}: {exc}; delete it to have a rerun redo that experiment") from None
    if not tables:
        raise StudyError(f"no {kind} files under {root}")
    table = pa.concat_tables(tables)
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}


def record_timing(run_dir: Path, summary: Mapping[str, Any], executor: str, workers: int) -> None:
    """Append this invocation's wall time to ``run_dir/timing.json`` (the results page reports it)."""
    path = Path(run_dir) / "timing.json"
    runs = json.loads(path.read_text())["runs"] if path.exists() else []
    runs.append({"wall_s": summary["wall_s"], "experiments_run": summary["experiments_run"], "executor": executor,
                 "workers": workers, "cpu_count": os.cpu_count(), "finished": time.strftime("%Y-%m-%d %H:%M:%S")})
    path.write_text(json.dumps({"wall_s": sum(r["wall_s"] for r in runs), "runs": runs}, indent=1))


# ----------------------------------------------------------------------------------------------
# CLI


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="morl-study", description=__doc__.split("\n\n")[0])
    parser.add_argument("config", help="study YAML (config/study_paper.yaml, config/study_quick.yaml)")
    parser.add_argument("--run-dir", help="where records go (default out/study/<name>); a rerun resumes it")
    parser.add_argument("--results", help="write the results page (README.md + PNGs) here after the run")
    parser.add_argument("--executor", choices=EXECUTORS, help="local processes (default) or Ray")
    parser.add_argument("--workers", type=int, help="worker processes for the local executor")
    parser.add_argument("--batch-size", type=int, help="experiments of one variant trained together")
    parser.add_argument("--report-only", action="store_true", help="only write the results page of a run")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)

    def interrupted(signum, frame):  # SIGTERM ends the run like Ctrl-C: workers stopped, records kept
        raise KeyboardInterrupt

    previous_sigterm = signal.signal(signal.SIGTERM, interrupted)
    try:
        config = StudyConfig.from_yaml(args.config)
        if args.batch_size:
            config = config.replace(batch_size=args.batch_size)
        run_dir = Path(args.run_dir or f"out/study/{config.name}")
        if not args.report_only:
            summary = run_study(config, run_dir, executor=args.executor, workers=args.workers,
                                show_progress=not args.no_progress)
            if summary["experiments_run"]:
                record_timing(run_dir, summary, args.executor or config.executor, args.workers or config.workers)
            print(f"ran {summary['experiments_run']} experiments in {summary['wall_s']:.1f} s "
                  f"(already finished: {summary['experiments_skipped']}); records in {run_dir}")
        if args.results:
            from morl_control.study.figures import write_results_page

            # the page names the command that makes the run; --report-only only rewrites the page
            command = "morl-study " + " ".join(a for a in (argv if argv is not None else sys.argv[1:])
                                               if a != "--report-only")
            page = write_results_page(run_dir, args.results, command=command)
            print(f"results page: {page}")
    except (StudyConfigError, StudyError) as exc:
        print(f"morl-study: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("morl-study: interrupted; finished experiments are kept, a rerun resumes", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous_sigterm)
    return 0


if __name__ == "__main__":
    sys.exit(main())
