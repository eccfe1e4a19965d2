"""The episode log reader: rebuilds the episodes of one file, also from a file whose writer was killed
or whose bytes were damaged (a damaged chunk is dropped by its CRC, unparseable bytes are skipped)."""
from __future__ import annotations

import io
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_ros2.decoder import DecoderFactory

from morl_control.log.records import (
    _CHANNELS_METADATA,
    _MAX_CHUNK_BYTES,
    DISCARDED_METADATA_PREFIX,
    FLOAT64_MULTI_ARRAY_DEFINITION,
    LOST_METADATA_PREFIX,
    N_OBSERVATIONS,
    N_STAGES,
    NAMESPACE_METADATA,
    OBSERVATION_VALUE_FIELDS,
    REPAIR_METADATA,
    SCHEMA_NAME,
    EpisodeRecord,
    LogContents,
    LogError,
    RecoveryReport,
    RetrainEvent,
    WeightsChange,
)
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
    TopicSpec,
)

_RUN_TOPICS = {ACTIVE_WEIGHTS.name, WEIGHTS.name, RETRAIN_EVENT.name, STATUS.name}  # not parts of an episode

_RECORD_TYPES: dict[int, Any] = {
    Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
    Opcode.CHUNK: Chunk, Opcode.METADATA: Metadata, Opcode.DATA_END: DataEnd, Opcode.ATTACHMENT: Attachment,
}
MAGIC = b"\x89MCAP0\r\n"
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, CRC


@dataclass
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    channel_table: dict[int, str] = field(default_factory=dict)  # from the metadata record
    messages: list[tuple[Message, int]] = field(default_factory=list)  # with the file offset of its record
    lost_at: list[int] = field(default_factory=list)  # file offsets of dropped chunks / skipped bytes
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    header: Header | None = None
    # the data section in file order: (offset, kind, item) with kind "chunk" (its messages), "message",
    # "metadata", "attachment" or "lost" (the number of bytes dropped there)
    items: list[tuple[int, str, Any]] = field(default_factory=list)


def _parse_record(opcode: int, body: bytes) -> Any:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    return _RECORD_TYPES[opcode].read(stream)


def _chunk_records(chunk: Chunk) -> list[Any]:
    if chunk.uncompressed_size > _MAX_CHUNK_BYTES or chunk.compression not in ("", "zstd", "lz4"):
        raise ValueError(f"implausible chunk header (size {chunk.uncompressed_size}, "
                         f"compression {chunk.compression!r})")
    if chunk.uncompressed_crc == 0:
        raise ValueError("chunk carries no CRC")
    return breakup_chunk(chunk, validate_crc=True)


def _scan_records(data: bytes, report: RecoveryReport) -> _Scan:
    """Every readable record; a damaged chunk is dropped, unparseable bytes are skipped up to the next
    chunk whose CRC checks out."""
    scan = _Scan()
    pos = 0
    if data[:8] == MAGIC:
        pos = 8
    else:
        report.problems.append("the file does not start with the MCAP magic bytes")
    size = len(data)
    in_data = True  # before the DataEnd record: records after it are the summary's

    def take(record: Any, in_chunk: bool, offset: int) -> None:
        if isinstance(record, Schema):
            scan.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            # a Channel from a CRC-checked chunk wins over one from the (unchecked) summary
            if in_chunk or record.id not in scan.channels:
                scan.channels[record.id] = record
        elif isinstance(record, Message):
            scan.messages.append((record, offset))
            if in_chunk:
                scan.items[-1][2].append(record)
            else:
                scan.items.append((offset, "message", record))
        elif isinstance(record, Metadata):
            scan.metadata[record.name] = dict(record.metadata)
            scan.items.append((offset, "metadata", record))
            if record.name.startswith(LOST_METADATA_PREFIX):  # a repaired copy: data was lost here
                scan.lost_at.append(offset)
        elif isinstance(record, Attachment):
            scan.items.append((offset, "attachment", record))
        elif isinstance(record, Header):
            scan.header = record

    def lose(offset: int, size: int) -> None:
        scan.lost_at.append(offset)
        scan.items.append((offset, "lost", size))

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
            lose(pos, size - pos)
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
            lose(pos, nxt - pos)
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
                lose(pos, end - pos)
                pos = end
            else:
                nxt = resync(pos + 1)
                report.problems.append(f"unparseable {Opcode(opcode).name} record at byte {pos}")
                report.unreadable_bytes += nxt - pos
                lose(pos, nxt - pos)
                pos = nxt
            continue
        if isinstance(record, Chunk):
            try:
                inner = _chunk_records(record)
            except Exception as exc:  # noqa: BLE001
                report.lost_chunks += 1
                report.problems.append(f"damaged chunk at byte {pos} dropped: {exc}")
                lose(pos, end - pos)
                pos = end
                continue
            scan.items.append((pos, "chunk", []))
            for item in inner:
                take(item, True, pos)
        elif isinstance(record, DataEnd):
            in_data = False
        elif isinstance(record, Footer):
            report.finished = data[end:end + 8] == MAGIC
            if not report.finished:
                report.problems.append("footer present but the closing magic bytes are missing or damaged")
            break
        elif in_data or isinstance(record, (Schema, Channel)):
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


def _namespace_of(scan: _Scan) -> str | None:
    """The recorded namespace; else the one an absolute channel name implies; None for relative names."""
    recorded = scan.metadata.get(NAMESPACE_METADATA, {}).get("namespace")
    if recorded:
        return recorded
    topics = [c.topic for c in scan.channels.values()] + list(scan.channel_table.values())
    for topic in topics:
        for name in ALL_TOPICS:
            if topic.endswith("/" + name) and topic.startswith("/"):
                return topic[:-len(name) - 1] or "/"
    return None


def spec_for_topic(topic: str, namespace: str | None) -> TopicSpec | None:
    """The topic spec a channel's name stands for: ``/cell1/press/observation`` in namespace ``/cell1``,
    or a relative name as older logs recorded it (``press/observation``)."""
    spec = ALL_TOPICS.get(topic)
    if spec is not None:
        return spec
    if namespace is not None:
        prefix = "/" if namespace == "/" else namespace + "/"
        if topic.startswith(prefix):
            return ALL_TOPICS.get(topic[len(prefix):])
    return None


def _decoded_messages(scan: _Scan, report: RecoveryReport,
                      namespace: str | None) -> Iterator[tuple[TopicSpec, dict[str, float], int, int, Message]]:
    factory = DecoderFactory()
    fallback_schema = Schema(id=0, name=SCHEMA_NAME, encoding=SchemaEncoding.ROS2,
                             data=FLOAT64_MULTI_ARRAY_DEFINITION.encode())
    unknown_channels: set[int] = set()
    for message, offset in sorted(scan.messages, key=lambda mo: (mo[0].log_time, mo[1], mo[0].sequence)):
        channel = scan.channels.get(message.channel_id)
        topic = channel.topic if channel is not None else scan.channel_table.get(message.channel_id)
        spec = spec_for_topic(topic, namespace) if topic is not None else None
        if spec is None:
            unknown_channels.add(message.channel_id)
            continue
        schema = scan.schemas.get(channel.schema_id) if channel is not None else None
        if schema is None or schema.name != SCHEMA_NAME:
            schema = fallback_schema
        try:
            decoder = factory.decoder_for(MessageEncoding.CDR, schema)
            assert decoder is not None  # our schema is ros2msg, which mcap_ros2 decodes
            decoded = decoder(message.data)
            values = spec.decode([d.label for d in decoded.layout.dim], list(decoded.data))
        except Exception as exc:  # noqa: BLE001 - MessageError or undecodable CDR
            report.invalid_messages += 1
            if report.invalid_messages <= 5:
                report.problems.append(f"{topic}: message at {message.log_time} ns ignored: {exc}")
            continue
        yield spec, values, message.log_time, offset, message
    if unknown_channels:
        report.problems.append(f"messages on unknown channel ids {sorted(unknown_channels)} ignored")


def read_log(path: str | os.PathLike) -> LogContents:
    """Rebuilds the episodes of one log. A damaged or truncated file is read as far as it is readable
    (see :attr:`LogContents.recovery`); only a missing or unreadable path raises :class:`LogError`."""
    path = Path(path)
    return rebuild(read_bytes(path), path).contents


def read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise LogError(f"log {path} does not exist") from None
    except IsADirectoryError:
        raise LogError(f"log {path} is a directory, expected an .mcap file") from None
    except OSError as exc:
        raise LogError(f"cannot read log {path}: {exc.strerror or exc}") from None


def is_finished(path: str | os.PathLike) -> bool:
    """Whether the writer finished ``path`` (it ends with the footer and the closing magic bytes): a
    cheap test that reads the last 37 bytes. False for a missing or unreadable file."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 2 * len(MAGIC) + _FOOTER_BYTES:
                return False
            f.seek(-(len(MAGIC) + _FOOTER_BYTES), os.SEEK_END)
            tail = f.read()
    except OSError:
        return False
    return (tail[-len(MAGIC):] == MAGIC and tail[0] == Opcode.FOOTER
            and struct.unpack_from("<Q", tail, 1)[0] == _FOOTER_BYTES - 9)


@dataclass
class Rebuilt:
    """What :func:`rebuild` found: the contents, the records and the messages that decoded, each with the
    episode it belongs to (None for run-level topics)."""

    contents: LogContents
    scan: _Scan
    decoded: dict[int, int | None]  # id(Message) -> episode


def rebuild(data: bytes, path: Path) -> Rebuilt:
    """:func:`read_log` on bytes already read."""
    report = RecoveryReport(path=str(path), file_size=len(data), finished=False)
    scan = _scan_records(data, report)
    namespace = _namespace_of(scan)
    decoded_episodes: dict[int, int | None] = {}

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
    for spec, v, stamp, offset, message in _decoded_messages(scan, report, namespace):
        decoded_episodes[id(message)] = int(v["episode"]) if "episode" in v and spec.name not in _RUN_TOPICS else None
        if spec is OBSERVATION:
            if v["stage"] > N_STAGES:
                report.invalid_messages += 1
                continue
            row = [v[f] for f in OBSERVATION_VALUE_FIELDS]
            store(part(int(v["episode"]), stamp).observations, int(v["stage"]), row)
        elif spec is BHF_COMMAND:
            if v["stage"] >= N_STAGES:
                report.invalid_messages += 1
                continue
            store(part(int(v["episode"]), stamp).commands, int(v["stage"]), v["bhf_kN"])
        elif spec is Q_ESTIMATE:
            if v["stage"] >= N_STAGES:
                report.invalid_messages += 1
                continue
            store(part(int(v["episode"]), stamp).q, int(v["stage"]), v)
        elif spec is EPISODE_RESULT:
            p = part(int(v["episode"]), stamp)
            if p.result is not None:
                report.duplicate_messages += 1
            else:
                p.result = v
        elif spec is ACTIVE_WEIGHTS:
            change = WeightsChange(int(v["effective_episode"]), (v["w_infeed"], v["w_thickness"]), stamp)
            weights_changes.append(change)
            change_offsets[id(change)] = offset
        elif spec is WEIGHTS:
            weights_requests.append((stamp, (v["w_infeed"], v["w_thickness"])))
        elif spec is RETRAIN_EVENT:
            retrains.append(RetrainEvent(int(v["retrain_index"]), int(v["episode_count"]), int(v["sample_episodes"]),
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
    repair = scan.metadata.get(REPAIR_METADATA)
    if repair is not None:
        report.repaired_from = repair.get("source", "?")
        try:
            report.incomplete_episodes.extend(int(e) for e in yaml.safe_load(repair.get("dropped_episodes", "[]")))
        except (yaml.YAMLError, TypeError, ValueError):
            report.problems.append(f"metadata record {REPAIR_METADATA!r} lists no episode ids")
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
    report.incomplete_episodes.sort()
    if unknown_weights:
        report.problems.append(f"weights in force unknown (NaN) for {unknown_weights} episode(s) that follow "
                               "damaged data, which may have held a weights change")
    contents = LogContents(
        path=str(path), episodes=episodes, weights_changes=weights_changes, weights_requests=weights_requests,
        retrain_events=retrains, status=status,
        metadata={k: v for k, v in scan.metadata.items() if k != _CHANNELS_METADATA
                  and not k.startswith((DISCARDED_METADATA_PREFIX, LOST_METADATA_PREFIX))},
        recovery=report, discarded=discarded, namespace=namespace)
    return Rebuilt(contents, scan, decoded_episodes)
