"""The episode log's record types, file conventions and errors (no I/O here).

File layout (plain MCAP, readable by rosbag2, Foxglove, ``rosbags`` and ``mcap``):

- profile ``ros2``; one schema ``std_msgs/msg/Float64MultiArray`` (encoding ``ros2msg``, the full
  definition with its ``MultiArrayLayout`` / ``MultiArrayDimension`` sections as rosbag2 writes it);
  one channel per topic of :data:`morl_interfaces.topics.ALL_TOPICS`, message encoding ``cdr``,
  channel metadata ``offered_qos_profiles`` (rosbag2's YAML form); ``log_time`` / ``publish_time`` in ns.
- one zstd chunk per episode, with a CRC: :meth:`EpisodeLogWriter.end_episode` closes the chunk and
  flushes it to disk, so a crash loses at most the episode in progress, and a damaged chunk is
  detected (CRC) and dropped instead of yielding wrong numbers.
- topics recorded by their absolute names, as rosbag2 does: ``/press/observation`` in the root
  namespace, ``/cell1/press/observation`` for a cell run in ``/cell1`` (metadata ``morl_control.namespace``).
- run-level metadata (versions, config, variant, channel table) as MCAP metadata records.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import numpy as np
import yaml

from morl_interfaces.facts import DEFAULT_BHF_LEVELS_KN as BHF_LEVELS_KN
from morl_interfaces.facts import N_OBSERVATION_ROWS as N_OBSERVATIONS
from morl_interfaces.facts import N_STAGES, OBSERVATION_VALUE_FIELDS
from morl_interfaces.topics import (
    ACTIVE_WEIGHTS,
    ALL_TOPICS,
    BHF_COMMAND,
    EPISODE_RESULT,
    OBSERVATION,
    Q_ESTIMATE,
    RETRAIN_EVENT,
    WEIGHTS,
    TopicSpec,
)

SCHEMA_NAME = "std_msgs/msg/Float64MultiArray"
_SEPARATOR = "=" * 80
_DEPRECATION_NOTE = """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.
"""
# Verbatim std_msgs (Jazzy) .msg files, concatenated the way rosbag2 writes a ros2msg schema.
FLOAT64_MULTI_ARRAY_DEFINITION = f"""{_DEPRECATION_NOTE}
# Please look at the MultiArrayLayout message definition for
# documentation on all multiarrays.

MultiArrayLayout  layout        # specification of data layout
float64[]         data          # array of data

{_SEPARATOR}
MSG: std_msgs/MultiArrayLayout
{_DEPRECATION_NOTE}
# The multiarray declares a generic multi-dimensional array of a
# particular data type.  Dimensions are ordered from outer most
# to inner most.
#
# Accessors should ALWAYS be written in terms of dimension stride
# and specified outer-most dimension first.
#
# multiarray(i,j,k) = data[data_offset + dim_stride[1]*i + dim_stride[2]*j + k]
#
# A standard, 3-channel 640x480 image with interleaved color channels
# would be specified as:
#
# dim[0].label  = "height"
# dim[0].size   = 480
# dim[0].stride = 3*640*480 = 921600  (note dim[0] stride is just size of image)
# dim[1].label  = "width"
# dim[1].size   = 640
# dim[1].stride = 3*640 = 1920
# dim[2].label  = "channel"
# dim[2].size   = 3
# dim[2].stride = 3
#
# multiarray(i,j,k) refers to the ith row, jth column, and kth channel.

MultiArrayDimension[] dim # Array of dimension properties
uint32 data_offset        # padding bytes at front of data

{_SEPARATOR}
MSG: std_msgs/MultiArrayDimension
{_DEPRECATION_NOTE}
string label   # label of given dimension
uint32 size    # size of given dimension (in type units)
uint32 stride  # stride of given dimension
"""

TOPIC_QOS: dict[str, tuple[str, int, str, str]] = {
    name: (spec.qos.history, spec.qos.depth, spec.qos.reliability, spec.qos.durability)
    for name, spec in ALL_TOPICS.items()
}
"""topic -> (history, depth, reliability, durability), from each topic's ``TopicSpec.qos``."""

# rosbag2 writes "infinite" durations as RMW_DURATION_INFINITE split into sec / nsec.
_INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}
_EVENT_TOPICS = {WEIGHTS.name, ACTIVE_WEIGHTS.name, RETRAIN_EVENT.name}
_CHANNELS_METADATA = "morl_control.channels"
NAMESPACE_METADATA = "morl_control.namespace"
"""Metadata record ``{"namespace": "/cell1"}``: the ROS namespace the run's topics were recorded in."""
REPAIR_METADATA = "morl_control.repair"
"""Metadata record of a repaired copy: ``source`` (the unfinished original's file name), the original's
``file_size``, ``dropped_episodes`` (incomplete, their messages left out), ``lost_chunks``,
``unreadable_bytes``, ``truncated``."""
LOST_METADATA_PREFIX = "morl_control.lost."
"""Metadata record a repair writes where the original had damaged bytes: readers treat its position as a
place where data was lost (a weights change there may be missing)."""
DISCARDED_METADATA_PREFIX = "morl_control.discarded."
"""Metadata record ``<prefix><episode>`` = {"episode", "reason"}: the agent will never learn from that
episode (timed out, interrupted by a crash, joined mid-way); the reader leaves it out of ``episodes``."""
PART_METADATA = "morl_control.part"
"""Metadata record of every agent log file: ``run`` (the first file's name), ``part_index`` (0 for the
first file, 1, 2, ... for ``<stem>.partNNN.mcap``), and in later parts ``previous_part`` and the
``carried_*`` keys naming the weights change re-logged at the top of the part (not a new task)."""
ROTATION_METADATA = "morl_control.rotation"
"""Metadata record written into a part just before it is finished: ``next_part``, ``episodes_in_part``."""
_MAX_CHUNK_BYTES = 256 * 2**20  # no chunk of ours comes near; a larger size field is corruption


class LogError(ValueError):
    """A log that cannot be written or opened as asked (the message names what is wrong)."""


class LogWriteError(LogError):
    """The operating system refused a write, flush, fsync, open or close of a log file (a full disk,
    an I/O error, no permission). ``path`` and ``errno`` say where and why; the message says it in words
    (``cannot write log run.mcap: no space left on device``)."""

    def __init__(self, message: str, path: str | os.PathLike, errno: int | None = None) -> None:
        super().__init__(message)
        self.path = str(path)
        self.errno = errno

    @classmethod
    def from_os_error(cls, path: str | os.PathLike, exc: OSError, doing: str = "write") -> LogWriteError:
        return cls(f"cannot {doing} log {path}: {os_error_words(exc)}", path, exc.errno)


def os_error_words(exc: OSError) -> str:
    """``no space left on device`` for ENOSPC: the system's own words, lower case."""
    words = os.strerror(exc.errno) if exc.errno else (exc.strerror or str(exc) or type(exc).__name__)
    return words[:1].lower() + words[1:]


_NAME_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def normalize_namespace(namespace: str) -> str:
    """A ROS namespace in its absolute form: ``"cell1"`` and ``"/cell1/"`` give ``"/cell1"``, ``""`` and
    ``"/"`` give ``"/"``. Raises LogError for a name ROS would refuse."""
    if not isinstance(namespace, str):
        raise LogError(f"namespace must be a string, got {namespace!r}")
    text = namespace.strip().strip("/")
    tokens = text.split("/") if text else []
    if any(not _NAME_TOKEN.fullmatch(t) for t in tokens):
        raise LogError(f"namespace {namespace!r} is not a valid ROS namespace (tokens of letters, digits and "
                       "underscores, not starting with a digit, separated by single '/')")
    return "/" + "/".join(tokens)


def topic_name(namespace: str, relative: str) -> str:
    """The absolute topic name of ``relative`` (e.g. ``press/observation``) in ``namespace``."""
    namespace = normalize_namespace(namespace)
    return f"/{relative}" if namespace == "/" else f"{namespace}/{relative}"


def offered_qos_profiles_yaml(topic: str) -> str:
    """The ``offered_qos_profiles`` channel metadata of ``topic``, in rosbag2's (Jazzy) YAML form."""
    try:
        history, depth, reliability, durability = TOPIC_QOS[topic]
    except KeyError:
        raise LogError(f"no QoS profile defined for topic {topic!r}") from None
    profile = {
        "history": history, "depth": depth, "reliability": reliability, "durability": durability,
        "deadline": dict(_INFINITE_DURATION), "lifespan": dict(_INFINITE_DURATION),
        "liveliness": "automatic", "liveliness_lease_duration": dict(_INFINITE_DURATION),
        "avoid_ros_namespace_conventions": False,
    }
    return yaml.safe_dump([profile], sort_keys=False)


# --------------------------------------------------------------------------------------------- records
@dataclass
class EpisodeRecord:
    """One complete episode, as logged (the writer's input for :meth:`EpisodeLogWriter.write_episode`
    and the reader's output)."""

    episode: int
    observations: np.ndarray  # (6, 4): row k taken before control stage k (OBSERVATION_VALUE_FIELDS)
    bhf_kN: np.ndarray  # (5,) commanded BHF per stage
    q_vectors: np.ndarray  # (5, 2) Q estimate (infeed, thickness) of the chosen action per stage
    q_scalarized: np.ndarray  # (5,) the learner's scalarized Q of the chosen action
    epsilon: np.ndarray  # (5,) exploration rate in force at each decision
    explored: np.ndarray  # (5,) bool: the action was a random exploration
    reward: np.ndarray  # (2,) (infeed, thickness)
    failed: bool
    sim_friction: float  # simulator ground truth (``sim_`` fields of press/episode_result)
    sim_rim_draw_in_mm: float
    sim_min_thickness_mm: float
    deadline_missed: bool = False
    weights: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))  # (w_infeed, w_thickness)
    start_ns: int = 0
    end_ns: int = 0

    @property
    def actions(self) -> np.ndarray:
        """Action indices 0..6 of the commanded BHF levels (-1 where a force is off the grid)."""
        levels = np.asarray(BHF_LEVELS_KN)
        hit = np.isclose(np.asarray(self.bhf_kN, dtype=float)[:, None], levels[None, :], atol=1e-6)
        return np.where(hit.any(axis=1), hit.argmax(axis=1), -1)


@dataclass(frozen=True)
class WeightsChange:
    """Weights the agent put in force (``morl/active_weights``), effective from ``effective_episode``."""

    effective_episode: int
    weights: tuple[float, float]  # (w_infeed, w_thickness)
    stamp_ns: int


@dataclass(frozen=True)
class RetrainEvent:
    retrain_index: int
    episode_count: int
    sample_episodes: int
    duration_s: float
    stamp_ns: int


@dataclass
class RecoveryReport:
    """How much of a log could be read."""

    path: str
    file_size: int
    finished: bool  # the writer finished the file (footer present)
    complete_episodes: int = 0
    incomplete_episodes: list[int] = field(default_factory=list)  # ids with some parts missing
    lost_chunks: int = 0  # chunks dropped (bad CRC, undecodable)
    unreadable_bytes: int = 0  # bytes skipped because no record could be parsed there
    invalid_messages: int = 0  # messages that do not follow their topic's field convention
    duplicate_messages: int = 0  # a second message for the same episode part (the first is kept)
    truncated: bool = False  # the file ends inside a record
    discarded_episodes: list[int] = field(default_factory=list)  # marked by the agent (see LogContents)
    problems: list[str] = field(default_factory=list)
    repaired_from: str = ""  # a repaired copy: the unfinished original's file name (incomplete_episodes are its)

    @property
    def damaged(self) -> bool:
        return bool(not self.finished or self.lost_chunks or self.unreadable_bytes or self.invalid_messages
                    or self.truncated)

    def summary(self) -> str:
        """One paragraph for a user: what was recovered and what was lost."""
        state = "finished cleanly" if self.finished else "NOT finished (writer killed or file cut off)"
        if self.repaired_from:
            state += f", repaired from {self.repaired_from}"
        lines = [f"{self.path}: {self.file_size} bytes, {state}; "
                 f"{self.complete_episodes} complete episodes recovered"]
        if self.incomplete_episodes:
            shown = ", ".join(str(e) for e in self.incomplete_episodes[:10])
            more = "" if len(self.incomplete_episodes) <= 10 else f", ... ({len(self.incomplete_episodes)} in all)"
            lines.append(f"  incomplete episodes dropped: {shown}{more}")
        if self.discarded_episodes:
            shown = ", ".join(str(e) for e in self.discarded_episodes[:10])
            more = "" if len(self.discarded_episodes) <= 10 else f", ... ({len(self.discarded_episodes)} in all)"
            lines.append(f"  episodes discarded by the agent (not learned from): {shown}{more}")
        if self.lost_chunks:
            lines.append(f"  {self.lost_chunks} damaged chunk(s) dropped (CRC or decoding failure)")
        if self.unreadable_bytes:
            lines.append(f"  {self.unreadable_bytes} unreadable bytes skipped")
        if self.invalid_messages:
            lines.append(f"  {self.invalid_messages} message(s) not following their field convention ignored")
        if self.duplicate_messages:
            lines.append(f"  {self.duplicate_messages} duplicate message(s) ignored (first kept)")
        lines.extend(f"  - {p}" for p in self.problems[:20])
        if len(self.problems) > 20:
            lines.append(f"  - ... {len(self.problems) - 20} more problems")
        return "\n".join(lines)


@dataclass
class LogContents:
    """Everything :func:`read_log` rebuilt from one file."""

    path: str
    episodes: list[EpisodeRecord]  # complete episodes, by episode id
    weights_changes: list[WeightsChange]
    weights_requests: list[tuple[int, tuple[float, float]]]  # (stamp_ns, weights) seen on morl/weights
    retrain_events: list[RetrainEvent]
    status: list[dict[str, float]]
    metadata: dict[str, dict[str, str]]
    recovery: RecoveryReport
    discarded: dict[int, str] = field(default_factory=dict)  # episode -> why the agent discarded it
    part_recoveries: list[RecoveryReport] = field(default_factory=list)  # per file, when joined (merge_logs)
    namespace: str | None = None  # ROS namespace of the topics; None for a log of relative topic names

    def episode(self, episode_id: int) -> EpisodeRecord:
        """The complete episode ``episode_id``; KeyError when it is not in the log."""
        for record in self.episodes:
            if record.episode == episode_id:
                return record
        raise KeyError(f"episode {episode_id} is not among the {len(self.episodes)} complete episodes")


def episode_messages(record: EpisodeRecord) -> list[tuple[TopicSpec, dict[str, float]]]:
    """The messages of one episode in the order the live system sends them (observation k, command k,
    Q estimate k, ..., observation 5, result). Raises LogError for arrays of the wrong shape."""
    obs = np.asarray(record.observations, dtype=float)
    if obs.shape != (N_OBSERVATIONS, 4):
        raise LogError(f"episode {record.episode}: observations must have shape (6, 4), got {obs.shape}")
    for name, shape in (("bhf_kN", (N_STAGES,)), ("q_vectors", (N_STAGES, 2)), ("q_scalarized", (N_STAGES,)),
                        ("epsilon", (N_STAGES,)), ("explored", (N_STAGES,)), ("reward", (2,)),
                        ("weights", (2,))):
        if np.shape(getattr(record, name)) != shape:
            raise LogError(f"episode {record.episode}: {name} must have shape {shape}, "
                           f"got {np.shape(getattr(record, name))}")
    ep = int(record.episode)
    actions = record.actions
    messages: list[tuple[TopicSpec, dict[str, float]]] = []
    for k in range(N_OBSERVATIONS):
        messages.append((OBSERVATION, {"episode": ep, "stage": k,
                                       **dict(zip(OBSERVATION_VALUE_FIELDS, obs[k].tolist(), strict=True))}))
        if k < N_STAGES:
            messages.append((BHF_COMMAND, {"episode": ep, "stage": k, "bhf_kN": float(record.bhf_kN[k])}))
            messages.append((Q_ESTIMATE, {
                "episode": ep, "stage": k, "action": int(actions[k]),
                "q_infeed": float(record.q_vectors[k][0]), "q_thickness": float(record.q_vectors[k][1]),
                "q_scalarized": float(record.q_scalarized[k]), "epsilon": float(record.epsilon[k]),
                "explored": int(bool(record.explored[k]))}))
    messages.append((EPISODE_RESULT, {
        "episode": ep, "reward_infeed": float(record.reward[0]), "reward_thickness": float(record.reward[1]),
        "failed": int(bool(record.failed)), "deadline_missed": int(bool(record.deadline_missed)),
        "sim_friction": record.sim_friction, "sim_rim_draw_in_mm": record.sim_rim_draw_in_mm,
        "sim_min_thickness_mm": record.sim_min_thickness_mm}))
    return messages

