"""Every episode in one ROS 2-profile MCAP file: the writer the agent and the study use, and a reader
that rebuilds the episodes, also from a file whose writer was killed or whose bytes were damaged.

File layout (plain MCAP, readable by rosbag2, Foxglove, ``rosbags`` and ``mcap``):

- profile ``ros2``; one schema ``std_msgs/msg/Float64MultiArray`` (encoding ``ros2msg``, the full
  definition with its ``MultiArrayLayout`` / ``MultiArrayDimension`` sections as rosbag2 writes it);
  one channel per topic of :data:`morl_interfaces.topics.ALL_TOPICS`, message encoding ``cdr``,
  channel metadata ``offered_qos_profiles`` (rosbag2's YAML form); ``log_time`` / ``publish_time`` in ns.
- one zstd chunk per episode, with a CRC: :meth:`EpisodeLogWriter.end_episode` closes the chunk and
  flushes it to disk, so a crash loses at most the episode in progress, and a damaged chunk is
  detected (CRC) and dropped instead of yielding wrong numbers.
- run-level metadata (versions, config, variant, channel table) as MCAP metadata records.

No ROS import: this module is plain Python over the ``mcap`` and ``mcap-ros2-support`` libraries.
"""
from __future__ import annotations

import atexit
import io
import math
import os
import platform
import re
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic  # the encoder mcap_ros2.writer.Writer itself uses
from mcap_ros2.decoder import DecoderFactory

from morl_interfaces.topics import (
    ACTIVE_WEIGHTS,
    ALL_TOPICS,
    BHF_COMMAND,
    EPISODE_RESULT,
    OBSERVATION,
    Q_ESTIMATE,
    RETRAIN_EVENT,
    STATUS,
    WEIGHTS,
    MessageError,
    TopicSpec,
)

__all__ = [
    "BHF_LEVELS_KN", "EpisodeLogWriter", "episode_messages", "EpisodeRecord", "FLOAT64_MULTI_ARRAY_DEFINITION", "LogContents",
    "LogError", "N_OBSERVATIONS", "N_STAGES", "RecoveryReport", "RetrainEvent", "SCHEMA_NAME",
    "TOPIC_QOS", "WeightsChange", "offered_qos_profiles_yaml", "read_log",
    "PART_METADATA", "part_info", "part_path", "find_parts", "merge_logs", "read_run",
]

from morl_interfaces.facts import DEFAULT_BHF_LEVELS_KN as BHF_LEVELS_KN  # noqa: E402
from morl_interfaces.facts import N_OBSERVATION_ROWS as N_OBSERVATIONS  # noqa: E402
from morl_interfaces.facts import N_STAGES, OBSERVATION_VALUE_FIELDS  # noqa: E402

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

    @property
    def damaged(self) -> bool:
        return bool(not self.finished or self.lost_chunks or self.unreadable_bytes or self.invalid_messages
                    or self.truncated)

    def summary(self) -> str:
        """One paragraph for a user: what was recovered and what was lost."""
        state = "finished cleanly" if self.finished else "NOT finished (writer killed or file cut off)"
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
                                       **dict(zip(OBSERVATION_VALUE_FIELDS, obs[k].tolist()))}))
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


# ---------------------------------------------------------------------------------------------- writer
class _ChunkPerEpisodeWriter(McapWriter):
    """``mcap.writer.Writer`` plus an explicit chunk boundary (the library only cuts chunks by size)."""

    def close_chunk(self) -> None:
        self._Writer__finalize_chunk()  # type: ignore[attr-defined]


if not hasattr(McapWriter, "_Writer__finalize_chunk"):  # pragma: no cover - guards a library change
    raise ImportError("the installed mcap library has no Writer.__finalize_chunk; episode_log needs mcap 1.x")


def _metadata_value(value: Any) -> str:
    return value if isinstance(value, str) else yaml.safe_dump(value, sort_keys=False).strip()


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for package in ("morl_control", "numpy", "torch", "mcap", "mcap-ros2-support"):
        try:
            out[package] = version(package)
        except PackageNotFoundError:
            out[package] = "not installed"
    return out


class EpisodeLogWriter:
    """Writes one run to a ROS 2-profile MCAP file, one chunk per episode.

    ``write(spec, values, stamp_ns)`` logs one message (validated against ``spec``'s field convention:
    a bad message raises :class:`~morl_interfaces.topics.MessageError` and writes nothing);
    ``end_episode()`` puts everything written so far on disk; ``close()`` finishes the file (summary,
    indexes, footer). Thread-safe. Use it as a context manager; it also closes at interpreter exit.

    ``metadata`` maps record names to key/value dicts (values that are not strings are stored as YAML),
    e.g. ``{"config": {...}, "run": {"variant": "paper_off_policy"}}``; versions are added as
    ``morl_control.versions``. An existing file is never overwritten unless ``overwrite=True``.
    ``fsync=True`` makes ``end_episode`` wait until the OS has the bytes on the device (power-loss safe);
    with False they are in the OS cache, which survives a crash of this process.
    """

    def __init__(self, path: str | os.PathLike, metadata: Mapping[str, Mapping[str, Any]] | None = None,
                 *, overwrite: bool = False, fsync: bool = True, compress: bool = True) -> None:
        self.path = Path(path)
        self._fsync = fsync
        self._lock = threading.Lock()
        self._closed = False
        self._episodes_ended = 0
        self._durable_bytes = 0
        self._last_active_weights: tuple[float, float] | None = None
        try:
            self._stream = open(self.path, "wb" if overwrite else "xb")
        except FileExistsError:
            raise LogError(f"{self.path} already exists; refusing to overwrite a recorded log") from None
        except OSError as exc:
            raise LogError(f"cannot create log {self.path}: {exc.strerror or exc}") from None
        self._writer = _ChunkPerEpisodeWriter(
            self._stream, chunk_size=64 * 2**20,  # never cut by size: chunks end at episode ends
            compression=CompressionType.ZSTD if compress else CompressionType.NONE, enable_crcs=True)
        from mcap_ros2 import __version__ as ros2_support_version

        self._writer.start(profile="ros2", library=f"morl_control episode_log; mcap-ros2-support/{ros2_support_version}")
        self._schema_id = self._writer.register_schema(
            SCHEMA_NAME, SchemaEncoding.ROS2, FLOAT64_MULTI_ARRAY_DEFINITION.encode())
        self._encode = serialize_dynamic(SCHEMA_NAME, FLOAT64_MULTI_ARRAY_DEFINITION)[SCHEMA_NAME]
        self._templates: dict[str, bytes] = {}
        self._little_endian_doubles = {len(s.fields): struct.Struct(f"<{len(s.fields)}d") for s in ALL_TOPICS.values()}
        # All channels up front, in a fixed order; the table is also a metadata record (outside chunks)
        # so messages stay decodable when the chunk holding the Channel records is damaged.
        self._channel_ids: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        for topic in ALL_TOPICS:
            self._channel_ids[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.CDR, schema_id=self._schema_id,
                metadata={"offered_qos_profiles": offered_qos_profiles_yaml(topic)})
            self._sequence[topic] = 0
        self._writer.add_metadata(_CHANNELS_METADATA, {str(i): t for t, i in self._channel_ids.items()})
        self._writer.add_metadata("morl_control.versions", _versions())
        for name, data in (metadata or {}).items():
            self._add_metadata_unlocked(name, data)
        self._sync()
        atexit.register(self.close)

    # -- public API
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def episodes_ended(self) -> int:
        """How many times :meth:`end_episode` has been called."""
        return self._episodes_ended

    @property
    def durable_bytes(self) -> int:
        """File size up to which the content is on disk (after the last :meth:`end_episode`)."""
        return self._durable_bytes

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Adds a run-level metadata record (written to disk at once)."""
        with self._lock:
            self._check_open()
            self._add_metadata_unlocked(name, data)
            self._sync()

    def write(self, spec: TopicSpec, values: Mapping[str, float], stamp_ns: int) -> None:
        """Logs one message of ``spec``'s topic at ``stamp_ns`` (ns, used as log and publish time)."""
        if not isinstance(spec, TopicSpec) or ALL_TOPICS.get(spec.name) != spec:
            raise LogError(f"unknown topic spec {spec!r}; the log holds {sorted(ALL_TOPICS)}")
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)) or stamp_ns < 0:
            raise LogError(f"{spec.name}: stamp_ns must be a non-negative integer of nanoseconds, got {stamp_ns!r}")
        labels, data = spec.encode(values)
        spec.decode(labels, data)  # finiteness, integer fields: raises MessageError naming the field
        payload = self._cdr(spec, data)
        with self._lock:
            self._check_open()
            self._sequence[spec.name] += 1
            self._writer.add_message(channel_id=self._channel_ids[spec.name], log_time=int(stamp_ns),
                                     publish_time=int(stamp_ns), data=payload,
                                     sequence=self._sequence[spec.name] & 0xFFFFFFFF)
            if spec.name == ACTIVE_WEIGHTS.name:
                self._last_active_weights = (float(values["w_infeed"]), float(values["w_thickness"]))
            if spec.name in _EVENT_TOPICS:  # rare and important: on disk at once
                self._flush_unlocked()

    @property
    def messages_written(self) -> int:
        """How many messages :meth:`write` has logged so far."""
        return sum(self._sequence.values())

    def mark_discarded(self, episode: int, reason: str) -> None:
        """Records that ``episode`` is discarded (never learned from) and why; on disk at once. Its
        messages stay in the file; :func:`read_log` lists it in ``discarded``, not in ``episodes``."""
        if isinstance(episode, bool) or not isinstance(episode, (int, np.integer)) or episode < 0:
            raise LogError(f"discarded episode id must be a non-negative integer, got {episode!r}")
        with self._lock:
            self._check_open()
            self._writer.close_chunk()
            self._add_metadata_unlocked(f"{DISCARDED_METADATA_PREFIX}{int(episode)}",
                                        {"episode": str(int(episode)), "reason": str(reason)})
            self._sync()

    def end_episode(self) -> None:
        """Closes the current chunk and puts everything written so far on disk."""
        with self._lock:
            self._check_open()
            self._flush_unlocked()
            self._episodes_ended += 1

    def write_weights_change(self, weights: Sequence[float], effective_episode: int,
                             stamp_ns: int | None = None) -> None:
        """Logs ``morl/active_weights``: ``weights`` = (w_infeed, w_thickness) in force from ``effective_episode``."""
        w_infeed, w_thickness = (float(x) for x in weights)
        self.write(ACTIVE_WEIGHTS, {"w_infeed": w_infeed, "w_thickness": w_thickness,
                                    "effective_episode": effective_episode},
                   time.time_ns() if stamp_ns is None else stamp_ns)

    def write_episode(self, record: EpisodeRecord, stamp_ns: int | None = None, *, new_task: bool = False) -> None:
        """Logs a whole episode the way the live agent does (observations, commands, Q estimates, result)
        and ends it. Writes ``morl/active_weights`` first when ``record.weights`` differ from the weights
        last logged, or when ``new_task`` (a task that repeats the previous weights)."""
        t = time.time_ns() if stamp_ns is None else int(stamp_ns)
        messages = episode_messages(record)
        weights = tuple(float(x) for x in record.weights)
        if all(math.isfinite(x) for x in weights) and (new_task or weights != self._last_active_weights):
            messages.insert(0, (ACTIVE_WEIGHTS, {"w_infeed": weights[0], "w_thickness": weights[1],
                                                 "effective_episode": int(record.episode)}))
        # Validate everything before writing anything: a bad record leaves no partial episode behind.
        for spec, values in messages:
            spec.decode(*spec.encode(values))
        for i, (spec, values) in enumerate(messages):
            self.write(spec, values, t + i)
        self.end_episode()

    def close(self) -> None:
        """Finishes the file (summary and footer) and closes it; safe to call more than once."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            atexit.unregister(self.close)
            try:
                self._writer.finish()
                self._stream.flush()
                if self._fsync:
                    os.fsync(self._stream.fileno())
            finally:
                self._stream.close()

    finish = close

    def __enter__(self) -> "EpisodeLogWriter":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- internals
    def _cdr(self, spec: TopicSpec, data: list[float]) -> bytes:
        """CDR bytes of the message. ``data`` (float64[]) is the last field, so the library encodes the
        fixed layout of a topic once (a template with zeros) and only the trailing values change."""
        template = self._templates.get(spec.name)
        if template is None:
            template = self._encode({
                "layout": {"dim": [{"label": f, "size": 1, "stride": 1} for f in spec.fields], "data_offset": 0},
                "data": [0.0] * len(spec.fields),
            })[:-8 * len(spec.fields)]
            if template[:2] != b"\x00\x01":  # CDR_LE encapsulation: the doubles are little-endian
                raise LogError(f"unexpected CDR encapsulation {template[:4]!r} from mcap_ros2")
            self._templates[spec.name] = template
        return template + self._little_endian_doubles[len(data)].pack(*data)

    def _check_open(self) -> None:
        if self._closed:
            raise LogError(f"log {self.path} is already closed")

    def _add_metadata_unlocked(self, name: str, data: Mapping[str, Any]) -> None:
        if not isinstance(name, str) or not name:
            raise LogError(f"metadata name must be a non-empty string, got {name!r}")
        if not isinstance(data, Mapping):
            raise LogError(f"metadata {name!r} must be a mapping of keys to values, got {type(data).__name__}")
        self._writer.add_metadata(name, {str(k): _metadata_value(v) for k, v in data.items()})

    def _flush_unlocked(self) -> None:
        self._writer.close_chunk()
        self._sync()

    def _sync(self) -> None:
        self._stream.flush()
        if self._fsync:
            os.fsync(self._stream.fileno())
        self._durable_bytes = self._stream.tell()


# ---------------------------------------------------------------------------------------------- reader
_RECORD_TYPES = {
    Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
    Opcode.CHUNK: Chunk, Opcode.METADATA: Metadata, Opcode.DATA_END: DataEnd,
}
_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    channel_table: dict[int, str] = field(default_factory=dict)  # from the metadata record
    messages: list[tuple[Message, int]] = field(default_factory=list)  # with the file offset of its record
    lost_at: list[int] = field(default_factory=list)  # file offsets of dropped chunks / skipped bytes
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def _parse_record(opcode: int, body: bytes) -> Any:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    return _RECORD_TYPES[opcode].read(stream)


def _chunk_records(chunk: Chunk) -> list[Any]:
    if chunk.uncompressed_size > _MAX_CHUNK_BYTES or chunk.compression not in ("", "zstd", "lz4"):
        raise ValueError(f"implausible chunk header (size {chunk.uncompressed_size}, compression {chunk.compression!r})")
    if chunk.uncompressed_crc == 0:
        raise ValueError("chunk carries no CRC")
    return breakup_chunk(chunk, validate_crc=True)


def _scan_records(data: bytes, report: RecoveryReport) -> _Scan:
    """Every readable record; a damaged chunk is dropped, unparseable bytes are skipped up to the next
    chunk whose CRC checks out."""
    scan = _Scan()
    pos = 0
    if data[:8] == _MAGIC:
        pos = 8
    else:
        report.problems.append("the file does not start with the MCAP magic bytes")
    size = len(data)

    def take(record: Any, in_chunk: bool, offset: int) -> None:
        if isinstance(record, Schema):
            scan.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            # a Channel from a CRC-checked chunk wins over one from the (unchecked) summary
            if in_chunk or record.id not in scan.channels:
                scan.channels[record.id] = record
        elif isinstance(record, Message):
            scan.messages.append((record, offset))
        elif isinstance(record, Metadata):
            scan.metadata[record.name] = dict(record.metadata)

    def resync(start: int) -> int:
        """Offset of the next parseable chunk record at or after ``start`` (``size`` if none)."""
        candidate = data.find(bytes([Opcode.CHUNK]), start)
        while candidate != -1 and candidate + 9 <= size:
            (length,) = struct.unpack_from("<Q", data, candidate + 1)
            if candidate + 9 + length <= size:
                try:
                    _chunk_records(_parse_record(Opcode.CHUNK, data[candidate + 9:candidate + 9 + length]))
                    return candidate
                except Exception:  # noqa: BLE001 - not a chunk start; keep looking
                    pass
            candidate = data.find(bytes([Opcode.CHUNK]), candidate + 1)
        return size

    while pos < size:
        if size - pos < 9:
            report.truncated = True
            report.unreadable_bytes += size - pos
            break
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        if end > size:
            nxt = resync(pos + 1)
            if nxt == size:  # nothing readable follows: the file was cut inside this record
                report.truncated = True
            else:
                report.problems.append(f"unparseable record at byte {pos}")
            report.unreadable_bytes += nxt - pos
            scan.lost_at.append(pos)
            pos = nxt
            continue
        if opcode not in _RECORD_TYPES and opcode not in (Opcode.MESSAGE,):
            pos = end  # indexes and summary records: not needed to rebuild episodes
            continue
        try:
            record = _parse_record(opcode, data[pos + 9:end])
        except Exception as exc:  # noqa: BLE001 - a damaged file must never raise
            if opcode == Opcode.CHUNK:
                report.lost_chunks += 1
                report.problems.append(f"damaged chunk at byte {pos} dropped ({type(exc).__name__})")
                scan.lost_at.append(pos)
                pos = end
            else:
                nxt = resync(pos + 1)
                report.problems.append(f"unparseable {Opcode(opcode).name} record at byte {pos}")
                report.unreadable_bytes += nxt - pos
                scan.lost_at.append(pos)
                pos = nxt
            continue
        if isinstance(record, Chunk):
            try:
                inner = _chunk_records(record)
            except Exception as exc:  # noqa: BLE001
                report.lost_chunks += 1
                report.problems.append(f"damaged chunk at byte {pos} dropped: {exc}")
                scan.lost_at.append(pos)
                pos = end
                continue
            for item in inner:
                take(item, True, pos)
        elif isinstance(record, Footer):
            report.finished = data[end:end + 8] == _MAGIC
            if not report.finished:
                report.problems.append("footer present but the closing magic bytes are missing or damaged")
            break
        else:
            take(record, False, pos)
        pos = end
    table = scan.metadata.get(_CHANNELS_METADATA, {})
    for key, topic in table.items():
        try:
            scan.channel_table[int(key)] = topic
        except ValueError:
            report.problems.append(f"channel table entry {key!r} is not a channel id")
    return scan


@dataclass
class _EpisodeParts:
    observations: dict[int, tuple[list[float], int]] = field(default_factory=dict)
    commands: dict[int, float] = field(default_factory=dict)
    q: dict[int, dict[str, float]] = field(default_factory=dict)
    result: dict[str, float] | None = None
    first_ns: int = 2**63
    last_ns: int = 0
    last_offset: int = 0  # file offset of the chunk holding its last part

    def complete(self) -> bool:
        return (len(self.observations) == N_OBSERVATIONS and len(self.commands) == N_STAGES
                and len(self.q) == N_STAGES and self.result is not None)


def _decoded_messages(scan: _Scan, report: RecoveryReport) -> Iterator[tuple[TopicSpec, dict[str, float], int, int]]:
    factory = DecoderFactory()
    fallback_schema = Schema(id=0, name=SCHEMA_NAME, encoding=SchemaEncoding.ROS2,
                             data=FLOAT64_MULTI_ARRAY_DEFINITION.encode())
    unknown_channels: set[int] = set()
    for message, offset in sorted(scan.messages, key=lambda mo: (mo[0].log_time, mo[1], mo[0].sequence)):
        channel = scan.channels.get(message.channel_id)
        topic = channel.topic if channel is not None else scan.channel_table.get(message.channel_id)
        spec = ALL_TOPICS.get(topic) if topic is not None else None
        if spec is None:
            unknown_channels.add(message.channel_id)
            continue
        schema = scan.schemas.get(channel.schema_id) if channel is not None else None
        if schema is None or schema.name != SCHEMA_NAME:
            schema = fallback_schema
        try:
            decoded = factory.decoder_for(MessageEncoding.CDR, schema)(message.data)
            values = spec.decode([d.label for d in decoded.layout.dim], list(decoded.data))
        except Exception as exc:  # noqa: BLE001 - MessageError or undecodable CDR
            report.invalid_messages += 1
            if report.invalid_messages <= 5:
                report.problems.append(f"{topic}: message at {message.log_time} ns ignored: {exc}")
            continue
        yield spec, values, message.log_time, offset
    if unknown_channels:
        report.problems.append(f"messages on unknown channel ids {sorted(unknown_channels)} ignored")


def read_log(path: str | os.PathLike) -> LogContents:
    """Rebuilds the episodes of one log. A damaged or truncated file is read as far as it is readable
    (see :attr:`LogContents.recovery`); only a missing or unreadable path raises :class:`LogError`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise LogError(f"log {path} does not exist") from None
    except IsADirectoryError:
        raise LogError(f"log {path} is a directory, expected an .mcap file") from None
    except OSError as exc:
        raise LogError(f"cannot read log {path}: {exc.strerror or exc}") from None
    report = RecoveryReport(path=str(path), file_size=len(data), finished=False)
    scan = _scan_records(data, report)

    parts: dict[int, _EpisodeParts] = {}
    weights_changes: list[WeightsChange] = []
    weights_requests: list[tuple[int, tuple[float, float]]] = []
    retrains: list[RetrainEvent] = []
    status: list[dict[str, float]] = []

    def part(episode: int, stamp: int) -> _EpisodeParts:
        p = parts.setdefault(episode, _EpisodeParts())
        p.first_ns, p.last_ns = min(p.first_ns, stamp), max(p.last_ns, stamp)
        p.last_offset = max(p.last_offset, offset)
        return p

    def store(table: dict, key: int, value: Any) -> None:
        if key in table:
            report.duplicate_messages += 1
        else:
            table[key] = value

    change_offsets: dict[int, int] = {}  # id(WeightsChange) -> file offset
    for spec, v, stamp, offset in _decoded_messages(scan, report):
        if spec is OBSERVATION:
            if v["stage"] > N_STAGES:
                report.invalid_messages += 1
                continue
            store(part(v["episode"], stamp).observations, v["stage"], [v[f] for f in OBSERVATION_VALUE_FIELDS])
        elif spec is BHF_COMMAND:
            if v["stage"] >= N_STAGES:
                report.invalid_messages += 1
                continue
            store(part(v["episode"], stamp).commands, v["stage"], v["bhf_kN"])
        elif spec is Q_ESTIMATE:
            if v["stage"] >= N_STAGES:
                report.invalid_messages += 1
                continue
            store(part(v["episode"], stamp).q, v["stage"], v)
        elif spec is EPISODE_RESULT:
            p = part(v["episode"], stamp)
            if p.result is not None:
                report.duplicate_messages += 1
            else:
                p.result = v
        elif spec is ACTIVE_WEIGHTS:
            change = WeightsChange(v["effective_episode"], (v["w_infeed"], v["w_thickness"]), stamp)
            weights_changes.append(change)
            change_offsets[id(change)] = offset
        elif spec is WEIGHTS:
            weights_requests.append((stamp, (v["w_infeed"], v["w_thickness"])))
        elif spec is RETRAIN_EVENT:
            retrains.append(RetrainEvent(v["retrain_index"], v["episode_count"], v["sample_episodes"],
                                         v["duration_s"], stamp))
        elif spec is STATUS:
            status.append(v)

    weights_changes.sort(key=lambda c: (c.effective_episode, c.stamp_ns))
    discarded: dict[int, str] = {}
    for name, entry in scan.metadata.items():
        if name.startswith(DISCARDED_METADATA_PREFIX):
            try:
                discarded[int(entry.get("episode", name[len(DISCARDED_METADATA_PREFIX):]))] = entry.get("reason", "")
            except ValueError:
                report.problems.append(f"metadata record {name!r} does not name an episode")
    report.discarded_episodes = sorted(discarded)
    episodes: list[EpisodeRecord] = []
    unknown_weights = 0
    for ep in sorted(parts):
        p = parts[ep]
        if ep in discarded:
            continue
        if not p.complete():
            report.incomplete_episodes.append(ep)
            continue
        assert p.result is not None
        in_force = [c for c in weights_changes if c.effective_episode <= ep]
        weights = in_force[-1].weights if in_force else (np.nan, np.nan)
        # A weights change lost in a dropped chunk would make the attribution wrong: say "unknown".
        since = change_offsets[id(in_force[-1])] if in_force else -1
        if any(since < lost < p.last_offset for lost in scan.lost_at):
            weights = (np.nan, np.nan)
            unknown_weights += 1
        r = p.result
        episodes.append(EpisodeRecord(
            episode=ep,
            observations=np.array([p.observations[k] for k in range(N_OBSERVATIONS)], dtype=float),
            bhf_kN=np.array([p.commands[k] for k in range(N_STAGES)], dtype=float),
            q_vectors=np.array([[p.q[k]["q_infeed"], p.q[k]["q_thickness"]] for k in range(N_STAGES)], dtype=float),
            q_scalarized=np.array([p.q[k]["q_scalarized"] for k in range(N_STAGES)], dtype=float),
            epsilon=np.array([p.q[k]["epsilon"] for k in range(N_STAGES)], dtype=float),
            explored=np.array([bool(p.q[k]["explored"]) for k in range(N_STAGES)]),
            reward=np.array([r["reward_infeed"], r["reward_thickness"]], dtype=float),
            failed=bool(r["failed"]), deadline_missed=bool(r["deadline_missed"]),
            sim_friction=float(r["sim_friction"]), sim_rim_draw_in_mm=float(r["sim_rim_draw_in_mm"]),
            sim_min_thickness_mm=float(r["sim_min_thickness_mm"]),
            weights=np.array(weights, dtype=float),
            start_ns=p.first_ns, end_ns=p.last_ns,
        ))
    report.complete_episodes = len(episodes)
    if unknown_weights:
        report.problems.append(f"weights in force unknown (NaN) for {unknown_weights} episode(s) that follow "
                               "damaged data, which may have held a weights change")
    return LogContents(path=str(path), episodes=episodes, weights_changes=weights_changes,
                       weights_requests=weights_requests, retrain_events=retrains, status=status,
                       metadata={k: v for k, v in scan.metadata.items()
                                 if k != _CHANNELS_METADATA and not k.startswith(DISCARDED_METADATA_PREFIX)},
                       recovery=report, discarded=discarded)


# ------------------------------------------------------------------------------------- rotated runs
def part_path(first: str | os.PathLike, index: int) -> Path:
    """File of part ``index`` of the run whose first file is ``first``: ``run.mcap`` (0),
    ``run.part001.mcap`` (1), ``run.part002.mcap``, ... next to it."""
    first = Path(first)
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise LogError(f"part index must be a non-negative integer, got {index!r}")
    return first if index == 0 else first.with_name(f"{first.stem}.part{index:03d}{first.suffix}")


def find_parts(first: str | os.PathLike) -> list[Path]:
    """``first`` followed by every ``<stem>.partNNN<suffix>`` beside it, in part order. Raises
    LogError when ``first`` does not exist or is itself a later part."""
    first = Path(first)
    if re.search(r"\.part\d{3,}$", first.stem):
        raise LogError(f"{first} is a later part of a rotated run; give the run's first file")
    if not first.is_file():
        raise LogError(f"log {first} does not exist")
    pattern = re.compile(rf"^{re.escape(first.stem)}\.part(\d{{3,}}){re.escape(first.suffix)}$")
    parts = []
    for candidate in first.parent.iterdir():
        match = pattern.match(candidate.name)
        if match and candidate.is_file():
            parts.append((int(match.group(1)), candidate))
    return [first, *(path for _, path in sorted(parts))]


def part_info(contents: LogContents) -> dict[str, Any]:
    """The :data:`PART_METADATA` record of a log with its values parsed (``part_index`` an int, the
    ``carried_*`` weights floats); empty when the file has none (not written by the agent, or lost)."""
    out: dict[str, Any] = {}
    for key, text in contents.metadata.get(PART_METADATA, {}).items():
        try:
            out[key] = yaml.safe_load(text)
        except yaml.YAMLError:
            out[key] = text
    return out


def _carried_change(contents: LogContents) -> tuple[int, tuple[float, float]] | None:
    """(effective_episode, weights) of the weights change re-logged at the top of a later part."""
    meta = part_info(contents)
    try:
        return (int(meta["carried_effective_episode"]),
                (float(meta["carried_w_infeed"]), float(meta["carried_w_thickness"])))
    except (KeyError, TypeError, ValueError):
        return None


def merge_logs(parts: Sequence[LogContents]) -> LogContents:
    """One :class:`LogContents` for the files of one run (rotated parts, in order): episodes merged by
    id (an id complete in two files is kept once, the first, and reported), discarded marks of every
    file applied to all, weights changes / requests and retrain events merged in time order, the
    weights change re-logged at the top of each later part dropped when it repeats the weights in
    force (it is not a new task), recovery reported in total (``recovery``) and per file
    (``part_recoveries``). Metadata are the first file's, plus ``morl_control.joined`` (the files).
    Pure: reads nothing. Raises LogError for an empty sequence."""
    parts = list(parts)
    if not parts:
        raise LogError("merge_logs needs at least one log")
    problems: list[str] = []
    infos = [part_info(c) for c in parts]
    runs = {str(info["run"]) for info in infos if "run" in info}
    if len(runs) > 1:
        problems.append(f"the joined files name different runs: {sorted(runs)}")
    known = [info["part_index"] for info in infos if isinstance(info.get("part_index"), int)]
    if len(known) == len(parts) and len(runs) <= 1 and known != list(range(known[0], known[0] + len(known))):
        problems.append(f"part indexes {known} are not consecutive: a part is missing or out of order")

    discarded: dict[int, str] = {}
    for contents in parts:
        for episode, reason in contents.discarded.items():
            discarded.setdefault(episode, reason)
    episodes: dict[int, EpisodeRecord] = {}
    duplicates: list[int] = []
    for contents in parts:
        for record in contents.episodes:
            if record.episode in discarded:
                continue
            if record.episode in episodes:
                duplicates.append(record.episode)
            else:
                episodes[record.episode] = record
    if duplicates:
        problems.append(f"{len(duplicates)} episode(s) complete in more than one file, first kept: "
                        f"{sorted(duplicates)[:10]}")

    weights_changes: list[WeightsChange] = []
    for position, contents in enumerate(parts):
        carried = _carried_change(contents) if position else None
        changes = sorted(contents.weights_changes, key=lambda c: (c.effective_episode, c.stamp_ns))
        for change in changes:
            if (carried is not None and weights_changes and (change.effective_episode, change.weights) == carried
                    and weights_changes[-1].weights == carried[1]):
                carried = None  # the re-logged weights in force: drop it once
                continue
            weights_changes.append(change)
    weights_changes.sort(key=lambda c: (c.effective_episode, c.stamp_ns))

    incomplete = sorted({e for c in parts for e in c.recovery.incomplete_episodes}
                        - set(episodes) - set(discarded))
    reports = [c.recovery for c in parts]
    total = RecoveryReport(
        path=" + ".join(r.path for r in reports), file_size=sum(r.file_size for r in reports),
        finished=all(r.finished for r in reports), complete_episodes=len(episodes),
        incomplete_episodes=incomplete, lost_chunks=sum(r.lost_chunks for r in reports),
        unreadable_bytes=sum(r.unreadable_bytes for r in reports),
        invalid_messages=sum(r.invalid_messages for r in reports),
        duplicate_messages=sum(r.duplicate_messages for r in reports) + len(duplicates),
        truncated=any(r.truncated for r in reports), discarded_episodes=sorted(discarded),
        problems=problems + [f"{Path(r.path).name}: {p}" for r in reports for p in r.problems])
    metadata = {name: dict(entry) for name, entry in parts[0].metadata.items()}
    metadata["morl_control.joined"] = {str(i): c.path for i, c in enumerate(parts)}
    return LogContents(
        path=parts[0].path, episodes=[episodes[e] for e in sorted(episodes)], weights_changes=weights_changes,
        weights_requests=sorted((r for c in parts for r in c.weights_requests), key=lambda r: r[0]),
        retrain_events=sorted((e for c in parts for e in c.retrain_events), key=lambda e: e.stamp_ns),
        status=[s for c in parts for s in c.status], metadata=metadata, recovery=total,
        discarded=discarded, part_recoveries=reports)


def read_run(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> LogContents:
    """A whole (rotated) run as one :class:`LogContents`: ``paths`` is the run's first file (its
    ``.partNNN`` files beside it are found with :func:`find_parts`) or an explicit list of files (a
    first file in the list brings its parts along; files named twice are read once)."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    files: list[Path] = []
    for path in paths:
        path = Path(path)
        expanded = [path] if re.search(r"\.part\d{3,}$", path.stem) else find_parts(path)
        for item in expanded:
            if all(item.resolve() != seen.resolve() for seen in files):
                files.append(item)
    if not files:
        raise LogError("read_run needs at least one log file")
    return merge_logs([read_log(path) for path in files])
