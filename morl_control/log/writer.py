"""The episode log writer: one run to one ROS 2-profile MCAP file, one chunk per episode."""
from __future__ import annotations

import atexit
import math
import os
import platform
import struct
import threading
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic  # the encoder mcap_ros2.writer.Writer itself uses

from morl_control.log.records import (
    _CHANNELS_METADATA,
    _EVENT_TOPICS,
    DISCARDED_METADATA_PREFIX,
    FLOAT64_MULTI_ARRAY_DEFINITION,
    SCHEMA_NAME,
    EpisodeRecord,
    LogError,
    episode_messages,
    offered_qos_profiles_yaml,
)
from morl_interfaces.topics import ACTIVE_WEIGHTS, ALL_TOPICS, TopicSpec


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
