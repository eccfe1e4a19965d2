"""AgentNode (entry point ``agent``): the MORL-NFQ controller on ROS 2.

Acts epsilon-greedy on every ``press/observation`` with :class:`morl_control.learning.nfq.MorlNfq` (the one
learner implementation), publishes ``press/bhf_command``, stores each finished episode, retrains in a
background thread every ``retrain_period`` episodes (decisions keep using the previous models until the
new ones are swapped in whole, at an episode boundary), takes new weights from ``morl/weights`` at the
next episode boundary (republished on ``morl/active_weights``), logs every message of every episode to
one MCAP file (:class:`morl_control.log.episode_log.EpisodeLogWriter`; with ``log_rotate_episodes`` a
new part file every that many episodes, so the writer's index stays bounded), checkpoints every
``checkpoint_period`` episodes and on shutdown, and resumes from a checkpoint.

SIGINT / SIGTERM: the MCAP file is finished, the checkpoint written, exit status 0.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from morl_interfaces.topics import (ACTIVE_WEIGHTS, BHF_COMMAND, EPISODE_RESULT, OBSERVATION, Q_ESTIMATE,
                                   RETRAIN_EVENT, STATUS, WEIGHTS, MessageError)
from morl_interfaces.scalarization import check_weights
from morl_interfaces.ros_io import from_msg, init_node_process, qos_for, to_msg

if TYPE_CHECKING:  # torch is imported lazily (``agent --help`` stays fast)
    from morl_control.learning.retrain_worker import RetrainWorker

N_STAGES = 5
MAX_AWAITING_RESULT = 4  # finished episodes kept while their result may still be in flight
BHF_LEVELS_KN = (20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0)
LATENCY_HISTORY = 100_000  # decisions kept for the run's percentiles (bounded memory)
LATENCY_WINDOW_EPISODES = 100  # one p50/p99 entry per this many learned episodes
LATENCY_WINDOWS_KEPT = 10_000

# Learner settings: one declared ROS parameter per scalar field of morl_control.learning.nfq.LearnerConfig
# (same name, same default), plus hidden_stage_<t> for its hidden_layers and lbfgs.<field>.
LEARNER_PARAMETER_DOCS = {
    "variant": "morl (the paper's vector Q) | baseline (scalar NFQ, D reset per task) | relabelled | "
               "weight_conditioned",
    "update": "off_policy (the paper's Q-learning target) | on_policy (SARSA)",
    "learning_rate": "alpha of the NFQ target update (paper: 0.7)",
    "epsilon0": "initial exploration rate (paper: 0.1)",
    "epsilon_decay": "lambda of epsilon_i = epsilon0 * exp(-lambda i) (paper: 1e-3)",
    "epsilon_index": "task (i restarts at each reconfiguration) | global",
    "retrain_every": "retrain the Q networks every this many episodes (paper: 50)",
}
RETRAIN_MODES = ("process", "thread")
# Node settings that are not the learner's.
AGENT_PARAMETERS: dict[str, tuple[Any, str]] = {
    "w_infeed": (5.0, "initial weight of material efficiency"),
    "w_thickness": (5.0, "initial weight of wall thickness"),
    "seed": (0, "learner seed (exploration, network initialization)"),
    "background_retrain": (True, "retrain in the background (False: inline, stalls the loop)"),
    "retrain_mode": ("thread", "where a background retrain runs: thread (default: fastest decisions on a "
                               "quiet 2-core machine) | process (a worker process: the fit never holds the "
                               "agent's GIL; for machines with cores to spare)"),
    "checkpoint_path": ("", "learner checkpoint file; empty = no checkpoints"),
    "checkpoint_period": (100, "write the checkpoint every this many episodes (and on shutdown)"),
    "resume": (True, "load checkpoint_path at start when it exists"),
    "log_path": ("", "MCAP log of this run; '{stamp}' is replaced by the start time; empty = no log"),
    "log_fsync": (False, "fsync the log at every episode end (power-loss safe, slower)"),
    "log_rotate_episodes": (0, "start a new log part (<stem>.partNNN.mcap) after this many episodes in the "
                               "current one (bounds the writer's in-memory index); 0 = one file per run"),
    "episode_timeout_s": (5.0, "discard an unfinished episode after this long without a press message for it"),
    "weights_discovery_s": (1.0, "listen this long for latched morl/weights before controlling"),
    "stats_path": ("", "JSON file for decision-latency statistics, written on shutdown; empty = none"),
}


def learner_parameters() -> dict[str, tuple[Any, str]]:
    """(default, description) of every learner parameter, read off LearnerConfig's defaults."""
    from dataclasses import asdict

    from morl_control.learning.nfq import LearnerConfig

    defaults = LearnerConfig().to_dict()
    out: dict[str, tuple[Any, str]] = {}
    for name, value in defaults.items():
        if name == "hidden_layers":
            for stage, sizes in enumerate(value):
                out[f"hidden_stage_{stage}"] = (list(sizes), f"hidden layer sizes of the stage-{stage} Q network")
        elif name == "weight_grid":
            out["weight_grid"] = ([float(x) for pair in value for x in pair],
                                  "weight_conditioned: training weights, flat (w_infeed, w_thickness) pairs")
        elif name == "lbfgs":
            for key, sub in asdict(LearnerConfig().lbfgs).items():
                out[f"lbfgs.{key}"] = (sub, f"L-BFGS setting {key}")
        else:
            out[name] = (value, LEARNER_PARAMETER_DOCS.get(name, f"learner setting {name}"))
    return out


def learner_config_dict(values: Mapping[str, Any]) -> dict[str, Any]:
    """The learner parameters in ``LearnerConfig.from_dict`` form."""
    out: dict[str, Any] = {"hidden_layers": [], "lbfgs": {}}
    stages = sorted(int(k.rsplit("_", 1)[1]) for k in values if k.startswith("hidden_stage_"))
    for name, value in values.items():
        if name.startswith("hidden_stage_"):
            continue
        if name.startswith("lbfgs."):
            out["lbfgs"][name.split(".", 1)[1]] = value
        elif name == "weight_grid":
            flat = list(value)
            if len(flat) % 2:
                raise AgentConfigError(f"parameter weight_grid needs (w_infeed, w_thickness) pairs, got {flat}")
            out["weight_grid"] = [flat[i:i + 2] for i in range(0, len(flat), 2)]
        else:
            out[name] = value
    out["hidden_layers"] = [list(values[f"hidden_stage_{k}"]) for k in stages]
    return out


class AgentConfigError(ValueError):
    """Invalid agent settings."""


def action_of_bhf(bhf_kN: float) -> int | None:
    """Action index of a BHF level, None when off the grid."""
    for index, level in enumerate(BHF_LEVELS_KN):
        if abs(level - bhf_kN) <= 1e-6:
            return index
    return None


@dataclass
class EpisodeInProgress:
    """What the agent has seen and done in one episode (the current one, or one awaiting its result)."""

    episode: int
    observations: np.ndarray = field(default_factory=lambda: np.full((N_STAGES + 1, 4), np.nan))
    actions: np.ndarray = field(default_factory=lambda: np.full(N_STAGES, -1, dtype=int))
    result: dict[str, float] | None = None
    latest_stage: int = -1
    last_message_s: float = field(default_factory=time.monotonic)
    finished: bool = False

    def has_observation(self, stage: int) -> bool:
        return not np.isnan(self.observations[stage]).any()

    def complete(self) -> bool:
        return bool(not np.isnan(self.observations).any() and (self.actions >= 0).all()
                    and self.result is not None)

    def transitions(self) -> int:
        """Stages with an observation and a decision (what discarding this episode throws away)."""
        return int(sum(self.has_observation(k) and self.actions[k] >= 0 for k in range(N_STAGES)))

    def applied_actions(self) -> np.ndarray:
        """Actions the press actually applied (row k+1's ``bhf_applied_kN``): they differ from the
        commanded ones where the press held its safe BHF after a missed deadline."""
        applied = self.actions.copy()
        for stage in range(N_STAGES):
            action = action_of_bhf(float(self.observations[stage + 1, 3]))
            if action is not None:
                applied[stage] = action
        return applied


def applied_actions_of(observations: np.ndarray, commanded: np.ndarray) -> np.ndarray:
    """Applied action per stage from the ``bhf_applied_kN`` column (commanded where off the grid)."""
    applied = np.asarray(commanded, dtype=int).copy()
    for stage in range(N_STAGES):
        action = action_of_bhf(float(observations[stage + 1, 3]))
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


def percentile_ms(latencies_ns: Sequence[int], q: float) -> float | None:
    return None if not len(latencies_ns) else float(np.percentile(np.asarray(latencies_ns) / 1e6, q))


def build_parser() -> argparse.ArgumentParser:
    epilog = "ROS parameters (set with --ros-args -p name:=value or --params-file config/agent.yaml):\n"
    epilog += "\n".join(f"  {name:<22} {desc} (default {default!r})"
                        for name, (default, desc) in {**learner_parameters(), **AGENT_PARAMETERS}.items())
    return argparse.ArgumentParser(prog="agent", description=__doc__.split("\n\n")[0], epilog=epilog,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)


class AgentNode(Node):
    """The controller: decisions on the DDS thread, retraining beside it."""

    def __init__(self, node_name: str = "agent", **kwargs: Any):
        super().__init__(node_name, **kwargs)
        import torch

        from morl_control.learning.nfq import LearnerConfig, MorlNfq

        learner_params = learner_parameters()
        for name, (default, desc) in {**learner_params, **AGENT_PARAMETERS}.items():
            self.declare_parameter(name, default)
        unknown = sorted(set(self._parameter_overrides) - set(self._parameters))
        if unknown:
            raise AgentConfigError(f"unknown agent parameters {unknown}; `agent --help` lists them")
        self.values = {name: self.get_parameter(name).value for name in AGENT_PARAMETERS}
        self._validate_parameters()
        learner_values = {name: self.get_parameter(name).value for name in learner_params}
        self.learner_config = LearnerConfig.from_dict(learner_config_dict(learner_values))
        # Fixed once: the core's per-call thread limit then never toggles the global setting
        # between the control thread and the retrain thread.
        torch.set_num_threads(self.learner_config.torch_threads)
        self.current: EpisodeInProgress | None = None
        self.awaiting_result: dict[int, EpisodeInProgress] = {}
        self.discarded = RecentIds()
        self.last_learned_episode = -1  # observations of this id or older are stale
        self.pending_weights: np.ndarray | None = None
        self.weights_announced = False
        self.rejected_messages = 0
        self.duplicate_messages = 0
        self.discarded_episodes = 0
        self.retrain_thread: threading.Thread | None = None
        self.retrain_worker: "RetrainWorker | None" = None  # retrain_mode "process"
        self.ready_models: Any = None
        self.retrain_started_s = 0.0
        self.retrain_count = 0
        self.last_retrain_end_s = 0.0
        self.last_retrain_duration_s = 0.0
        # Bounded: an agent that runs for weeks must not grow a list per decision.
        self.latencies_idle_ns: deque[int] = deque(maxlen=LATENCY_HISTORY)
        self.latencies_retraining_ns: deque[int] = deque(maxlen=LATENCY_HISTORY)
        self.latency_windows: deque[dict[str, Any]] = deque(maxlen=LATENCY_WINDOWS_KEPT)
        self._window_ns: list[int] = []
        self._window_retraining = 0
        self._lock = threading.Lock()

        checkpoint = Path(self.values["checkpoint_path"]) if self.values["checkpoint_path"] else None
        self.checkpoint = checkpoint
        replay_from: Path | None = None
        if checkpoint is not None and self.values["resume"] and checkpoint.exists():
            from morl_control.learning.checkpoint import load_checkpoint

            self.learner, extra = load_checkpoint(checkpoint, as_class=MorlNfq)
            self.last_learned_episode = int(extra.get("last_learned_episode", self.learner.episode_count - 1))
            for episode in extra.get("discarded", []):
                self.discarded.add(int(episode))
            replay_from = Path(extra["log_path"]) if extra.get("log_path") else None
            self.get_logger().info(f"resumed from {checkpoint}: {self.learner.episode_count} episodes, "
                                   f"{self._sample_episodes()} episodes in the sample set")
        else:
            weights = check_weights(self.values["w_infeed"], self.values["w_thickness"])
            self.learner = MorlNfq(self.learner_config, weights=weights, seed=int(self.values["seed"]))
        self.weights = np.asarray(self.learner.weights[0], dtype=float)
        # Plausible observation values: the normalizer's range widened by its width on both sides
        # (measurement noise leaves the nominal range a little; a factor of 3 is garbage).
        low, high = np.asarray(self.learner.normalizer.low, float), np.asarray(self.learner.normalizer.high, float)
        self.row_low, self.row_high = low - (high - low), high + (high - low)
        # Warm torch up (first calls allocate) without touching the exploration random stream.
        for stage in range(N_STAGES):
            self.learner.q_values(stage, np.zeros((1, 1, 4)))
        self.log = self._open_log()
        retrain_due = self._recover_from_log(replay_from) if replay_from is not None else False
        self.save_checkpoint()  # the lineage (this log) is on disk before the first decision

        self.command_pub = self.create_publisher(Float64MultiArray, BHF_COMMAND.name, qos_for(BHF_COMMAND))
        self.active_pub = self.create_publisher(Float64MultiArray, ACTIVE_WEIGHTS.name, qos_for(ACTIVE_WEIGHTS))
        self.status_pub = self.create_publisher(Float64MultiArray, STATUS.name, qos_for(STATUS))
        self.create_subscription(Float64MultiArray, WEIGHTS.name, self._on_weights, qos_for(WEIGHTS))
        self.create_timer(0.25, self._check_timeouts)
        if self.values["background_retrain"] and self.values["retrain_mode"] == "process":
            # Started once, last (nothing after it raises), and warm before the first retrain is due.
            from morl_control.learning.retrain_worker import RetrainWorker

            self.retrain_worker = RetrainWorker()
        if retrain_due:
            self._start_retrain()
        self.get_logger().info(
            f"agent ready: variant={self.learner_config.variant}/{self.learner_config.update} weights={self.weights.tolist()} "
            f"log={self.log.path if self.log else 'none'}")

    # ------------------------------------------------------------------ setup
    def _validate_parameters(self) -> None:
        v = self.values
        if v["retrain_mode"] not in RETRAIN_MODES:
            raise AgentConfigError(f"parameter retrain_mode must be one of {list(RETRAIN_MODES)}, "
                                   f"got {v['retrain_mode']!r}")
        if v["checkpoint_period"] < 1:
            raise AgentConfigError(f"parameter checkpoint_period must be >= 1, got {v['checkpoint_period']}")
        if not float(v["episode_timeout_s"]) > 0:
            raise AgentConfigError(f"parameter episode_timeout_s must be > 0, got {v['episode_timeout_s']}")
        if isinstance(v["log_rotate_episodes"], bool) or not isinstance(v["log_rotate_episodes"], int) \
                or v["log_rotate_episodes"] < 0:
            raise AgentConfigError(f"parameter log_rotate_episodes must be an integer >= 0 (0 = no rotation), "
                                   f"got {v['log_rotate_episodes']!r}")

    def _open_log(self):
        if not self.values["log_path"]:
            return None
        from morl_control.log.episode_log import EpisodeLogWriter

        path = Path(str(self.values["log_path"]).replace("{stamp}", time.strftime("%Y%m%d-%H%M%S")))
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():  # a restart with a fixed log name: never overwrite what was recorded
            suffix = 1
            while path.with_name(f"{path.stem}.{suffix}{path.suffix}").exists():
                suffix += 1
            self.get_logger().warning(f"{path} exists (an earlier run); logging to "
                                      f"{path.stem}.{suffix}{path.suffix} instead")
            path = path.with_name(f"{path.stem}.{suffix}{path.suffix}")
        self.log_first_path = path
        self.log_part_index = 0
        self.log_rotations_deferred = 0
        self.log_part_episodes = 0  # episodes begun in the current part
        self.draining_log = None  # the finished-to-be part, while episodes begun in it await their result
        self.draining_episodes: set[int] = set()
        return self._log_writer(path, {"run": path.name, "part_index": 0})

    def _log_writer(self, path: Path, part: Mapping[str, Any]):
        from morl_control.log.episode_log import PART_METADATA, EpisodeLogWriter

        return EpisodeLogWriter(path, metadata={"agent": dict(self.values), "learner": self.learner_config.to_dict(),
                                                PART_METADATA: dict(part)},
                                fsync=bool(self.values["log_fsync"]))

    def _rotate_log_if_due(self, next_episode: int) -> None:
        """At an episode boundary: finish the log part and open the next one when the part holds
        ``log_rotate_episodes`` episodes. Every episode lies whole in one part: episodes awaiting their
        result keep writing to the old part until they end (it is finished then); when a later episode
        has already begun (its first messages are in the old part) the rotation waits for the next
        boundary."""
        every = int(self.values["log_rotate_episodes"])
        if self.log is None or every <= 0 or self.log_part_episodes < every:
            return
        if self.draining_log is not None or (self.current is not None and not self.current.finished):
            self.log_rotations_deferred += 1
            return
        self.rotate_log(next_episode)

    def rotate_log(self, next_episode: int) -> None:
        """Finish the current log part, open the next (``<stem>.partNNN.mcap``, never overwriting),
        re-log the weights in force from ``next_episode`` there (the part reads on its own; not a new
        task) and checkpoint, so that a restart recovers from the open part."""
        from morl_control.log.episode_log import ROTATION_METADATA, LogError, part_path

        old = self.log
        index = self.log_part_index + 1
        while part_path(self.log_first_path, index).exists():  # a stray file: skip it, never overwrite
            index += 1
        path = part_path(self.log_first_path, index)
        weights = (float(self.weights[0]), float(self.weights[1]))
        try:
            new = self._log_writer(path, {
                "run": self.log_first_path.name, "part_index": index, "previous_part": old.path.name,
                "first_episode": int(next_episode), "carried_effective_episode": int(next_episode),
                "carried_w_infeed": weights[0], "carried_w_thickness": weights[1]})
        except LogError as exc:  # keep logging to the open part; try again at the next boundary
            self.get_logger().error(f"log rotation failed, still logging to {old.path}: {exc}")
            return
        episodes_in_part = self.log_part_episodes
        old.add_metadata(ROTATION_METADATA, {"next_part": path.name, "episodes_in_part": episodes_in_part})
        if self.awaiting_result:  # their results still go to the old part; it is finished after them
            self.draining_log, self.draining_episodes = old, set(self.awaiting_result)
        else:
            old.close()
        self.log = new
        self.log_part_index = index
        self.log_part_episodes = 0
        new.write_weights_change(weights, int(next_episode))
        self.save_checkpoint()  # the restart lineage now names the open part
        self.get_logger().info(f"log rotated after {episodes_in_part} episodes: {old.path.name} finished, "
                               f"logging to {path.name} from episode {next_episode}")

    def _recover_from_log(self, log_path: Path) -> bool:
        """Learn the episodes that the previous run completed after its last checkpoint (they are in
        its log), and mark the ones it left unfinished as discarded. True when a retrain is due."""
        from morl_control.log.episode_log import LogError, read_log

        try:
            contents = read_log(log_path)
        except LogError as exc:
            self.get_logger().error(f"cannot recover episodes after the checkpoint: {exc}")
            return False
        retrain_due = False
        recovered = 0
        for record in sorted(contents.episodes, key=lambda r: r.episode):
            if record.episode <= self.last_learned_episode or record.episode in self.discarded:
                continue
            weights = np.asarray(record.weights, dtype=float)
            if np.all(np.isfinite(weights)) and not np.array_equal(weights, self.learner.weights[0]):
                self.learner.set_weights(weights)
            applied = applied_actions_of(record.observations, record.actions)
            retrain_due |= bool(self.learner.record_episode(record.observations, applied, record.reward))
            self.last_learned_episode = record.episode
            recovered += 1
        self.weights = np.asarray(self.learner.weights[0], dtype=float)
        interrupted = [e for e in contents.recovery.incomplete_episodes if e > self.last_learned_episode]
        for episode in interrupted:
            self._mark_discarded(episode, f"interrupted: the previous agent run stopped inside it "
                                          f"(incomplete in {log_path})")
        self.get_logger().info(f"recovered {recovered} episodes from {log_path} after the checkpoint; "
                               f"discarded interrupted episodes {interrupted}; {contents.recovery.summary()}")
        return retrain_due

    def _writer_for(self, episode: int):
        """The log part that holds ``episode``'s messages."""
        return self.draining_log if episode in self.draining_episodes else self.log

    def _episode_left_log(self, episode: int) -> None:
        """``episode`` ended or was discarded: finish the draining part once nothing of it is open."""
        if episode not in self.draining_episodes:
            return
        self.draining_episodes.discard(episode)
        if not self.draining_episodes:
            self.draining_log.close()
            self.draining_log = None
            self.save_checkpoint()  # the episodes that drained into the old part are learned

    def _sample_episodes(self) -> int:
        return self.learner.dataset_size

    def _log(self, spec, values) -> None:
        if self.log is not None:
            writer = self._writer_for(values["episode"]) if "episode" in values else self.log
            writer.write(spec, values, time.time_ns())

    def _reject(self, what: str, reason: str) -> None:
        self.rejected_messages += 1
        self.get_logger().warning(f"rejected {what}: {reason}")

    def latched_weights_settled(self, elapsed_s: float, window_s: float) -> bool:
        """Whether the weights discovery may end: after ``window_s``, unless a ``morl/weights``
        publisher is matched whose latched sample has not arrived yet (a loaded machine can take
        longer than the window between matching and delivery); then up to 3 windows in all."""
        if elapsed_s < window_s:
            return False
        waiting_for_sample = self.pending_weights is None and self.count_publishers(WEIGHTS.name) > 0
        return not waiting_for_sample or elapsed_s >= 3 * window_s

    def start_control(self) -> None:
        """Subscribe to the press. Called after the weights discovery window, so that latched weights
        published before this agent started are in force from its first episode."""
        self.create_subscription(Float64MultiArray, OBSERVATION.name, self._on_observation, qos_for(OBSERVATION))
        self.create_subscription(Float64MultiArray, EPISODE_RESULT.name, self._on_result, qos_for(EPISODE_RESULT))

    # ------------------------------------------------------------------ validation
    def row_problem(self, stage: int, row: np.ndarray) -> str | None:
        """Why an observation row is implausible, or None."""
        for name, value, low, high in zip(OBSERVATION.fields[2:], row, self.row_low, self.row_high):
            if not low <= value <= high:
                return f"{name} = {value:g} is outside the plausible range [{low:g}, {high:g}]"
        if stage > 0 and action_of_bhf(float(row[3])) is None:
            return f"bhf_applied_kN = {row[3]:g} is not one of the BHF levels {list(BHF_LEVELS_KN)}"
        return None

    def result_problem(self, result: Mapping[str, float]) -> str | None:
        """Why an episode result is implausible, or None."""
        scale = float(self.learner_config.reward_scale)
        for name in ("reward_infeed", "reward_thickness"):
            if not -1e-9 <= result[name] <= scale * (1 + 1e-9):
                return f"{name} = {result[name]:g} is outside [0, {scale:g}]"
        for name in ("failed", "deadline_missed"):
            if result[name] not in (0, 1):
                return f"{name} must be 0 or 1, got {result[name]}"
        return None

    # ------------------------------------------------------------------ callbacks
    def _on_weights(self, msg: Float64MultiArray) -> None:
        try:
            values = from_msg(WEIGHTS, msg)
            weights = check_weights(values["w_infeed"], values["w_thickness"])
        except (MessageError, ValueError) as exc:
            self._reject("weights", str(exc))
            return
        self._log(WEIGHTS, values)
        self.pending_weights = weights
        self.get_logger().debug(f"weights {weights.tolist()} received; they apply from the next episode")

    def _on_observation(self, msg: Float64MultiArray) -> None:
        received_ns = time.perf_counter_ns()
        try:
            obs = from_msg(OBSERVATION, msg)
        except MessageError as exc:
            self._reject("observation", str(exc))
            return
        episode, stage = obs["episode"], obs["stage"]
        if stage > N_STAGES:
            self._reject("observation", f"stage {stage} is beyond the last observation {N_STAGES}")
            return
        row = np.array([obs[f] for f in OBSERVATION.fields[2:]], dtype=float)
        problem = self.row_problem(stage, row)
        if problem is not None:
            self._reject("observation", f"episode {episode} stage {stage}: {problem}")
            return
        if episode <= self.last_learned_episode:
            self._reject("observation", f"episode {episode} is stale (episode {self.last_learned_episode} "
                                        f"is already learned from)")
            return
        record = self.current if self.current is not None and self.current.episode == episode else None
        if record is None and episode in self.awaiting_result:
            self.duplicate_messages += 1  # its final observation is in; anything more is a repeat
            return
        if record is None:
            current = self.current
            if current is not None and not current.finished and not current.has_observation(N_STAGES):
                self._reject("observation", f"episode {episode} stage {stage} while episode {current.episode} "
                                            f"is at stage {current.latest_stage}; waiting for it to end or to "
                                            f"time out after {self.values['episode_timeout_s']:g} s")
                return
            record = self._begin_episode(episode, stage)
        if record.finished:
            self.duplicate_messages += 1
            return
        if record.has_observation(stage):
            if not np.allclose(record.observations[stage], row, rtol=1e-12, atol=0.0):
                self._reject("observation", f"episode {episode} stage {stage} differs from the one already "
                                            f"received")
                return
            # The press re-sends a pending observation; answer with the decision already taken.
            self.duplicate_messages += 1
            record.last_message_s = time.monotonic()
            if stage < N_STAGES and record.actions[stage] >= 0:
                self.command_pub.publish(to_msg(BHF_COMMAND, {"episode": episode, "stage": stage,
                                                              "bhf_kN": BHF_LEVELS_KN[record.actions[stage]]}))
            return
        if stage < record.latest_stage:
            self._reject("observation", f"episode {episode} stage {stage} arrived after stage {record.latest_stage}")
            return
        if stage > record.latest_stage + 1 and episode not in self.discarded:
            self._mark_discarded(episode, f"observations {record.latest_stage + 1}..{stage - 1} never arrived")
        record.observations[stage] = row
        record.latest_stage = stage
        record.last_message_s = time.monotonic()
        if stage < N_STAGES:
            decision = self.learner.act(stage, row)
            bhf = BHF_LEVELS_KN[int(decision.action)]
            self.command_pub.publish(to_msg(BHF_COMMAND, {"episode": episode, "stage": stage, "bhf_kN": bhf}))
            self._record_latency(time.perf_counter_ns() - received_ns)
            record.actions[stage] = int(decision.action)
            q_vector = np.asarray(decision.q_vector, dtype=float).reshape(-1)
            self._log(OBSERVATION, obs)
            self._log(BHF_COMMAND, {"episode": episode, "stage": stage, "bhf_kN": bhf})
            self._log(Q_ESTIMATE, {"episode": episode, "stage": stage, "action": int(decision.action),
                                   "q_infeed": float(q_vector[0]), "q_thickness": float(q_vector[1]),
                                   "q_scalarized": float(decision.q_scalarized),
                                   "epsilon": float(decision.epsilon), "explored": int(bool(decision.explored))})
        else:
            self._log(OBSERVATION, obs)
            if record.result is not None:  # the result overtook the final observation
                self._finish_episode(record)

    def _on_result(self, msg: Float64MultiArray) -> None:
        try:
            result = from_msg(EPISODE_RESULT, msg)
        except MessageError as exc:
            self._reject("episode result", str(exc))
            return
        problem = self.result_problem(result)
        episode = result["episode"]
        if problem is not None:
            self._reject("episode result", f"episode {episode}: {problem}")
            return
        # DDS orders messages per topic only: the result of episode e may arrive after the first
        # observation of e + 1 (finished episodes wait for it) or before e's final observation.
        if self.current is not None and self.current.episode == episode:
            record = self.current
        else:
            record = self.awaiting_result.get(episode)
        if record is None or record.finished or record.result is not None:
            self._reject("episode result", f"result for episode {episode}, which is not in progress")
            return
        record.result = dict(result)
        record.last_message_s = time.monotonic()
        self._log(EPISODE_RESULT, result)
        if record.has_observation(N_STAGES):
            self._finish_episode(record)

    # ------------------------------------------------------------------ episode boundary
    def _begin_episode(self, episode: int, stage: int) -> EpisodeInProgress:
        previous = self.current
        if previous is not None and not previous.finished:
            self.awaiting_result[previous.episode] = previous  # has its final observation
        while len(self.awaiting_result) > MAX_AWAITING_RESULT:
            stale = self.awaiting_result.pop(next(iter(self.awaiting_result)))
            self._discard(stale, "its result never arrived")
        self.current = None
        self._rotate_log_if_due(episode)  # before any message of this episode is logged
        self.current = EpisodeInProgress(episode)
        self.log_part_episodes += 1
        self._install_ready_models()
        if self.pending_weights is not None:
            self.learner.set_weights(self.pending_weights)
            self.weights = self.pending_weights
            self.pending_weights = None
            self.weights_announced = False
        if not self.weights_announced:
            values = {"w_infeed": float(self.weights[0]), "w_thickness": float(self.weights[1]),
                      "effective_episode": episode}
            self.active_pub.publish(to_msg(ACTIVE_WEIGHTS, values))
            self._log(ACTIVE_WEIGHTS, values)
            self.weights_announced = True
            self.get_logger().info(f"weights {self.weights.tolist()} in force from episode {episode}")
        if stage != 0 and episode not in self.discarded:
            self._mark_discarded(episode, f"joined at stage {stage}: the earlier stages were not seen")
        return self.current

    def _finish_episode(self, record: EpisodeInProgress) -> None:
        record.finished = True
        self.awaiting_result.pop(record.episode, None)
        retrain_due = False
        learned = record.episode not in self.discarded and record.complete()
        if learned:
            assert record.result is not None
            reward = np.array([record.result["reward_infeed"], record.result["reward_thickness"]], dtype=float)
            retrain_due = bool(self.learner.record_episode(record.observations.copy(),
                                                           record.applied_actions(), reward))
            self.last_learned_episode = max(self.last_learned_episode, record.episode)
        elif record.episode not in self.discarded:
            self._mark_discarded(record.episode, "incomplete")
        if self.log is not None:
            self._writer_for(record.episode).end_episode()
            self._episode_left_log(record.episode)
            self._rotate_log_if_due(record.episode + 1)
        if not learned:
            return
        if retrain_due:
            self._start_retrain()
        if self.learner.episode_count % LATENCY_WINDOW_EPISODES == 0:
            self._close_latency_window()
        if self.checkpoint is not None and self.learner.episode_count % int(self.values["checkpoint_period"]) == 0:
            self.save_checkpoint()
        self.publish_status()

    def _mark_discarded(self, episode: int, reason: str) -> None:
        self.discarded.add(episode)
        self.discarded_episodes += 1
        self.get_logger().warning(f"episode {episode} discarded (not learned from): {reason}")
        if self.log is not None:
            self._writer_for(episode).mark_discarded(episode, reason)

    def _discard(self, record: EpisodeInProgress, reason: str) -> None:
        """Drop an unfinished episode: its transitions never reach D; the log says why."""
        record.finished = True
        self.awaiting_result.pop(record.episode, None)
        if record.episode not in self.discarded:
            self._mark_discarded(record.episode, f"{reason}; {record.transitions()} transitions dropped")
        if self.log is not None:
            self._episode_left_log(record.episode)
        if self.current is record:
            self.current = None

    def _check_timeouts(self) -> None:
        """Timer: an episode with no press message for ``episode_timeout_s`` is discarded (the press
        is silent: killed, hung or disconnected); the next episode starts when it is back."""
        limit = float(self.values["episode_timeout_s"])
        now = time.monotonic()
        for record in [self.current, *self.awaiting_result.values()]:
            if record is not None and not record.finished and now - record.last_message_s > limit:
                what = "its result" if record.has_observation(N_STAGES) else f"stage {record.latest_stage + 1}"
                self._discard(record, f"timed out: no press message for {now - record.last_message_s:.1f} s "
                                      f"while waiting for {what}")

    # ------------------------------------------------------------------ latency
    def _record_latency(self, latency_ns: int) -> None:
        retraining = self.retrain_running
        (self.latencies_retraining_ns if retraining else self.latencies_idle_ns).append(latency_ns)
        self._window_ns.append(latency_ns)
        self._window_retraining += retraining

    def _close_latency_window(self) -> None:
        if not self._window_ns:
            return
        self.latency_windows.append({
            "episode_count": self.learner.episode_count, "decisions": len(self._window_ns),
            "p50_ms": percentile_ms(self._window_ns, 50), "p99_ms": percentile_ms(self._window_ns, 99),
            "max_ms": max(self._window_ns) / 1e6, "retraining_fraction": self._window_retraining / len(self._window_ns),
            "sample_episodes": self._sample_episodes()})
        self._window_ns = []
        self._window_retraining = 0

    # ------------------------------------------------------------------ retraining
    @property
    def retrain_running(self) -> bool:
        """A background retrain was started and its models are not installed yet."""
        return self.retrain_thread is not None or (self.retrain_worker is not None and self.retrain_worker.busy)

    def _start_retrain(self) -> None:
        if self.retrain_running:
            self.get_logger().warning("retrain due while the previous one still runs; skipped")
            return
        self.retrain_started_s = time.monotonic()
        if not self.values["background_retrain"]:
            self.learner.install_models(self.learner.compute_retrain())
            self._retrain_finished(time.monotonic() - self.retrain_started_s)
            now = time.monotonic()  # the loop stood still: that is not the press's silence
            for record in [self.current, *self.awaiting_result.values()]:
                if record is not None:
                    record.last_message_s = now
            return
        if self.retrain_worker is not None:
            try:
                self.retrain_worker.submit(self.learner.retrain_snapshot())
            except Exception as exc:  # e.g. the worker could not be restarted: keep acting on the old models
                self.get_logger().error(f"retrain could not be started in the worker process: {exc!r}")
            return
        self.retrain_thread = threading.Thread(target=self._retrain_worker, name="retrain", daemon=True)
        self.retrain_thread.start()

    def _retrain_worker(self) -> None:
        try:
            models = self.learner.compute_retrain()
        except Exception as exc:  # keep acting on the old models; say why
            self.get_logger().error(f"retrain failed: {exc!r}")
            models = None
        with self._lock:
            self.ready_models = (models, time.monotonic() - self.retrain_started_s)

    def _install_ready_models(self, wait_s: float = 0.0) -> None:
        """At an episode boundary: install a finished background retrain's models (and, from the worker
        process, its advanced training random streams). A failed retrain leaves the old models."""
        if self.retrain_worker is not None and self.retrain_worker.busy:
            from morl_control.learning.retrain_worker import RetrainWorkerError

            try:
                result = self.retrain_worker.poll(wait_s)
            except RetrainWorkerError as exc:
                self.get_logger().error(f"retrain failed, acting on the previous models: {exc}")
                return
            if result is not None:
                self.learner.install_models(result.models, train_rng_states=result.train_rng_states)
                self._retrain_finished(time.monotonic() - self.retrain_started_s)
            return
        with self._lock:
            ready, self.ready_models = self.ready_models, None
        if ready is None:
            return
        self.retrain_thread.join()
        self.retrain_thread = None
        models, duration = ready
        if models is not None:
            self.learner.install_models(models)
            self._retrain_finished(duration)

    def _retrain_finished(self, duration_s: float) -> None:
        self.retrain_count += 1
        self.last_retrain_end_s = time.time()
        self.last_retrain_duration_s = duration_s
        self._log(RETRAIN_EVENT, {"retrain_index": self.retrain_count, "episode_count": self.learner.episode_count,
                                  "sample_episodes": self._sample_episodes(), "duration_s": duration_s})
        self.get_logger().info(f"retrain {self.retrain_count} installed ({duration_s:.2f} s, "
                               f"{self._sample_episodes()} episodes)")

    # ------------------------------------------------------------------ status, checkpoint, shutdown
    def publish_status(self) -> None:
        values = {"episode_count": self.learner.episode_count, "epsilon": float(self.learner.epsilon()[0]),
                  "sample_episodes": self._sample_episodes(), "retrain_count": self.retrain_count,
                  "last_retrain_end_s": self.last_retrain_end_s,
                  "last_retrain_duration_s": self.last_retrain_duration_s}
        self.status_pub.publish(to_msg(STATUS, values))
        self._log(STATUS, values)

    def save_checkpoint(self) -> None:
        """Write the checkpoint atomically, with the lineage a restart needs: the last learned episode
        and this run's log (episodes learned after this checkpoint are recovered from it)."""
        if self.checkpoint is None:
            return
        from morl_control.learning.checkpoint import save_learner

        extra = {"last_learned_episode": int(self.last_learned_episode),
                 "log_path": str(self.log.path.resolve()) if self.log is not None else "",
                 "discarded": [int(e) for e in self.discarded.tolist()[-1000:]]}
        save_learner(self.learner, self.checkpoint, extra=extra)  # temp file + rename: never half-written

    def latency_stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"retrains": self.retrain_count, "episodes": self.learner.episode_count,
                               "rejected_messages": self.rejected_messages,
                               "duplicate_messages": self.duplicate_messages,
                               "discarded_episodes": self.discarded_episodes}
        for key, lat in (("idle", self.latencies_idle_ns), ("retraining", self.latencies_retraining_ns)):
            out[key] = {"decisions": len(lat), "p50_ms": percentile_ms(lat, 50), "p99_ms": percentile_ms(lat, 99),
                        "max_ms": None if not lat else max(lat) / 1e6}
        out["windows"] = list(self.latency_windows)
        return out

    def shutdown(self) -> None:
        """Finish the log, write the checkpoint and the statistics (every exit path calls this)."""
        try:
            if self.retrain_thread is not None:
                self.retrain_thread.join(timeout=60)
                self._install_ready_models()
            if self.retrain_worker is not None:
                self._install_ready_models(wait_s=60.0)
        finally:
            if self.retrain_worker is not None:
                self.retrain_worker.close()
        self._close_latency_window()
        try:
            self.save_checkpoint()
        finally:
            if self.log is not None:
                if self.draining_log is not None:
                    self.draining_log.close()
                self.log.close()
            if self.values["stats_path"]:
                Path(self.values["stats_path"]).write_text(json.dumps(self.latency_stats(), indent=2))
        self.get_logger().info(f"agent stopped after {self.learner.episode_count} episodes "
                               f"({self.rejected_messages} rejected messages, {self.discarded_episodes} "
                               f"discarded episodes)")


def main(argv: Sequence[str] | None = None) -> int:
    # First of all: a SIGINT/SIGTERM from here on ends the run cleanly (log finished, checkpoint, 0).
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    argv = list(sys.argv if argv is None else ["agent", *argv])
    # The retrain thread holds the GIL between torch calls; a short switch interval bounds how long
    # a decision waits for it (default 5 ms, the whole latency budget).
    sys.setswitchinterval(0.0005)
    status = init_node_process("agent", argv, build_parser())
    if status is not None:
        return status
    node = None
    try:
        node = AgentNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        window = max(float(node.values["weights_discovery_s"]), 0.0)
        started = time.monotonic()
        while not stop.is_set() and not node.latched_weights_settled(time.monotonic() - started, window):
            executor.spin_once(timeout_sec=0.05)
        node.start_control()
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
        return 0
    except (AgentConfigError, MessageError, ValueError, ParameterException) as exc:
        print(f"agent: {exc}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
