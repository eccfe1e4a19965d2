"""The episode log writer: one run to one ROS 2-profile MCAP file, one chunk per episode.

All bytes reach the file in one place (:meth:`EpisodeLogWriter._sync`): the MCAP library writes into
memory, and at each episode end (or event, or metadata record) the new bytes are appended to the file and,
with ``fsync``, put on the device. When the system refuses (a full disk, an I/O error) the file is cut back
to the last record boundary that was on disk, so it stays a clean prefix that :func:`repair_log` or the
writer's own :meth:`~EpisodeLogWriter.close` can finish, and the writer is *broken*: it raises
:class:`LogWriteError` at once for everything but ``close``.
"""
from __future__ import annotations

import atexit
import errno
import math
import os
import platform
import struct
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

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
    NAMESPACE_METADATA,
    SCHEMA_NAME,
    EpisodeRecord,
    LogError,
    LogWriteError,
    episode_messages,
    normalize_namespace,
    offered_qos_profiles_yaml,
    topic_name,
)
from morl_interfaces.topics import ACTIVE_WEIGHTS, ALL_TOPICS, TopicSpec


class _ChunkPerEpisodeWriter(McapWriter):
    """``mcap.writer.Writer`` plus an explicit chunk boundary (the library only cuts chunks by size)."""

    def close_chunk(self) -> None:
        self._Writer__finalize_chunk()  # type: ignore[attr-defined]


if not hasattr(McapWriter, "_Writer__finalize_chunk"):  # pragma: no cover - guards a library change
    raise ImportError("the installed mcap library has no Writer.__finalize_chunk; the episode log needs mcap 1.x")


class _PendingBytes:
    """The MCAP library's output stream: bytes wait in memory until the writer syncs them to the file."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.position = 0  # logical file offset of the end of ``data``

    def write(self, chunk: bytes) -> int:
        self.data += chunk
        self.position += len(chunk)
        return len(chunk)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        pass


def _metadata_value(value: Any) -> str:
    if isinstance(value, str):
        return value
    text = yaml.safe_dump(value, sort_keys=False)
    return text.removesuffix("\n...\n").strip()  # a scalar without YAML's document end marker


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
    with False they are in the OS cache, which survives a crash of this process. ``namespace`` is the
    ROS namespace the topics are recorded in (absolute names: ``/cell1/press/observation``).

    Write failures: every refusal of the system (open, write, fsync, close) raises
    :class:`LogWriteError` naming the path and the cause; after one the writer is :attr:`broken`, the file
    holds exactly what was on disk before the failure, further calls raise the same error type without
    touching the file, and ``close()`` tries to finish the file without raising. The file is locked
    (``flock``) while it is written, so :func:`repair_log` refuses a log that is still being written.
    """

    def __init__(self, path: str | os.PathLike, metadata: Mapping[str, Mapping[str, Any]] | None = None,
                 *, overwrite: bool = False, fsync: bool = True, compress: bool = True,
                 namespace: str = "/") -> None:
        self.path = Path(path)
        self.namespace = normalize_namespace(namespace)
        self._fsync = fsync
        self._lock = threading.Lock()
        self._closed = False
        self._error: LogWriteError | None = None
        self._episodes_ended = 0
        self._durable_bytes = 0
        self._last_active_weights: tuple[float, float] | None = None
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0) | (0 if overwrite else os.O_EXCL)
        try:
            self._fd = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise LogError(f"{self.path} already exists; refusing to overwrite a recorded log") from None
        except OSError as exc:
            raise LogWriteError.from_os_error(self.path, exc, "create") from None
        try:
            _lock_file(self._fd, self.path)  # before truncating: never empty a file another writer holds
        except BaseException:
            os.close(self._fd)
            raise
        try:
            if overwrite:
                try:
                    os.ftruncate(self._fd, 0)
                except OSError as exc:
                    raise LogWriteError.from_os_error(self.path, exc, "create") from None
            self._start(metadata or {}, compress)
        except BaseException:  # a header that cannot be written: no empty file to confuse a restart
            os.close(self._fd)
            _remove_quietly(self.path)
            raise
        atexit.register(self._close_at_exit)

    def _start(self, metadata: Mapping[str, Mapping[str, Any]], compress: bool) -> None:
        self._pending = _PendingBytes()
        self._writer = _ChunkPerEpisodeWriter(
            cast(Any, self._pending), chunk_size=64 * 2**20,  # never cut by size: chunks end at episode ends
            compression=CompressionType.ZSTD if compress else CompressionType.NONE, enable_crcs=True)
        from mcap_ros2 import __version__ as ros2_support_version

        self._writer.start(profile="ros2",
                           library=f"morl_control episode_log; mcap-ros2-support/{ros2_support_version}")
        self._schema_id = self._writer.register_schema(
            SCHEMA_NAME, SchemaEncoding.ROS2, FLOAT64_MULTI_ARRAY_DEFINITION.encode())
        self._encode = serialize_dynamic(SCHEMA_NAME, FLOAT64_MULTI_ARRAY_DEFINITION)[SCHEMA_NAME]
        self._templates: dict[str, bytes] = {}
        self._little_endian_doubles = {len(s.fields): struct.Struct(f"<{len(s.fields)}d") for s in ALL_TOPICS.values()}
        # All channels up front, in a fixed order; the table is also a metadata record (outside chunks)
        # so messages stay decodable when the chunk holding the Channel records is damaged or not written yet.
        self._channel_ids: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        for name in ALL_TOPICS:
            self._channel_ids[name] = self._writer.register_channel(
                topic=topic_name(self.namespace, name), message_encoding=MessageEncoding.CDR,
                schema_id=self._schema_id, metadata={"offered_qos_profiles": offered_qos_profiles_yaml(name)})
            self._sequence[name] = 0
        self._writer.add_metadata(_CHANNELS_METADATA, {str(i): topic_name(self.namespace, t)
                                                       for t, i in self._channel_ids.items()})
        self._writer.add_metadata(NAMESPACE_METADATA, {"namespace": self.namespace})
        self._writer.add_metadata("morl_control.versions", _versions())
        for name, data in metadata.items():
            self._add_metadata_unlocked(name, data)
        self._sync()

    # -- public API
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def broken(self) -> bool:
        """A write failed: nothing more can be logged to this file (open a new one)."""
        return self._error is not None

    @property
    def error(self) -> LogWriteError | None:
        """The write failure that broke the writer, if any."""
        return self._error

    @property
    def episodes_ended(self) -> int:
        """How many episodes :meth:`end_episode` has put on disk."""
        return self._episodes_ended

    @property
    def durable_bytes(self) -> int:
        """File size up to which the content is on disk (after the last :meth:`end_episode`)."""
        return self._durable_bytes

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Adds a run-level metadata record (written to disk at once)."""
        with self._lock:
            self._check_writable()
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
            self._check_writable()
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
            self._check_writable()
            self._writer.close_chunk()
            self._add_metadata_unlocked(f"{DISCARDED_METADATA_PREFIX}{int(episode)}",
                                        {"episode": str(int(episode)), "reason": str(reason)})
            self._sync()

    def end_episode(self) -> int:
        """Closes the current chunk and puts everything written so far on disk. Returns (only then) the
        number of episodes on disk; raises :class:`LogWriteError` when they could not be written, and
        the episode is then not in the file."""
        with self._lock:
            self._check_writable()
            self._flush_unlocked()
            self._episodes_ended += 1
            return self._episodes_ended

    def write_weights_change(self, weights: Sequence[float], effective_episode: int,
                             stamp_ns: int | None = None) -> None:
        """Logs ``morl/active_weights``: ``weights`` = (w_infeed, w_thickness) in force from ``effective_episode``."""
        w_infeed, w_thickness = (float(x) for x in weights)
        self.write(ACTIVE_WEIGHTS, {"w_infeed": w_infeed, "w_thickness": w_thickness,
                                    "effective_episode": effective_episode},
                   time.time_ns() if stamp_ns is None else stamp_ns)

    def write_episode(self, record: EpisodeRecord, stamp_ns: int | None = None, *, new_task: bool = False) -> int:
        """Logs a whole episode the way the live agent does (observations, commands, Q estimates, result)
        and ends it (returns what :meth:`end_episode` returns). Writes ``morl/active_weights`` first when
        ``record.weights`` differ from the weights last logged, or when ``new_task`` (a task that repeats
        the previous weights)."""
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
        return self.end_episode()

    def close(self) -> None:
        """Finishes the file (summary, indexes, footer) and closes it; safe to call more than once.

        A broken writer never raises here: it tries to finish what is on disk; if that fails too the
        file stays unfinished (a clean prefix) for :func:`repair_log`. A healthy writer whose last
        write fails tries the same and raises :class:`LogWriteError` only when the file stays unfinished."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            atexit.unregister(self._close_at_exit)
            failure: LogWriteError | None = None
            try:
                if self._error is None:
                    try:
                        self._writer.finish()
                        self._sync()
                        return
                    except LogWriteError as exc:
                        failure = exc
                if not self._finish_what_is_on_disk() and failure is not None:
                    raise failure
            finally:
                self._release()

    finish = close

    def __enter__(self) -> EpisodeLogWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- internals
    def _close_at_exit(self) -> None:
        try:
            self.close()
        except LogError as exc:
            print(f"episode log: {exc}; the file is left unfinished, `morl-replay --repair {self.path}` "
                  "finishes it", file=sys.stderr)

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

    def _check_writable(self) -> None:
        if self._error is not None:
            raise LogWriteError(f"log {self.path} cannot be written since an earlier failure ({self._error}); "
                                "open a new file to go on logging", self.path, self._error.errno)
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
        """Appends the pending bytes to the file (and fsyncs); on a refusal cuts the file back to the
        last synced boundary, breaks the writer and raises LogWriteError."""
        pending = self._pending
        try:
            with memoryview(pending.data) as view:
                _write_all(self._fd, view)
            if self._fsync:
                os.fsync(self._fd)
        except OSError as exc:
            self._cut_back()
            self._error = LogWriteError.from_os_error(self.path, exc)
            raise self._error from None
        pending.data.clear()
        self._durable_bytes = pending.position

    def _cut_back(self) -> None:
        """The file back to the last synced record boundary (best effort: repair copes with a cut record)."""
        try:
            os.ftruncate(self._fd, self._durable_bytes)
            os.lseek(self._fd, self._durable_bytes, os.SEEK_SET)
        except OSError:
            pass

    def _finish_what_is_on_disk(self) -> bool:
        """Appends summary, indexes and footer for the records on disk; True when the file is finished."""
        from morl_control.log.repair import summary_section

        try:
            os.lseek(self._fd, 0, os.SEEK_SET)
            data = _read_all(self._fd, self._durable_bytes)
            tail = summary_section(data)
            os.lseek(self._fd, self._durable_bytes, os.SEEK_SET)
            _write_all(self._fd, memoryview(tail))
            if self._fsync:
                os.fsync(self._fd)
            return True
        except Exception:  # noqa: BLE001 - closing never raises here; the file stays a clean prefix
            self._cut_back()
            return False

    def _release(self) -> None:
        try:
            os.close(self._fd)
        except OSError:
            pass


def _write_all(fd: int, view: memoryview) -> None:
    done = 0
    while done < len(view):
        written = os.write(fd, view[done:])
        if written <= 0:  # a file system that accepts nothing without saying why
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        done += written


def _read_all(fd: int, size: int) -> bytes:
    parts, done = [], 0
    while done < size:
        block = os.read(fd, size - done)
        if not block:
            break
        parts.append(block)
        done += len(block)
    return b"".join(parts)


def _lock_file(fd: int, path: Path) -> None:
    """An exclusive advisory lock for as long as the file is written (released when the process dies)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise LogError(f"{path} is being written by another process") from None
    except OSError:
        pass  # a file system without locks: write unlocked


def _remove_quietly(path: Path) -> None:
    try:
        os.remove(path)
    except OSError:
        pass
