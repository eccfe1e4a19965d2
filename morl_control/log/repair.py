"""Repair of an unfinished log (the analogue of ``ros2 bag reindex``), and the summary section that
finishes a log in place.

A log whose writer was killed (``kill -9``, a power cut) or stopped by a full disk has no summary, no
indexes and no footer: ``morl-replay`` reads it, standard readers (rosbags ``AnyReader``, mcap's
default reader, Foxglove) refuse it. :func:`repair_log` writes a finished copy that holds every complete
episode with its messages, the run's other messages, metadata and attachments, one chunk per original
chunk, indexed, with the summary section; the copy takes the original name (a run's parts keep their
names) and the original is kept as ``<name>.unfinished``.
"""
from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import yaml
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Message,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType

from morl_control.log.parts import find_run_files
from morl_control.log.reader import MAGIC, _parse_record, _Scan, is_finished, read_bytes, rebuild, spec_for_topic
from morl_control.log.records import (
    _CHANNELS_METADATA,
    FLOAT64_MULTI_ARRAY_DEFINITION,
    LOST_METADATA_PREFIX,
    REPAIR_METADATA,
    SCHEMA_NAME,
    LogError,
    LogWriteError,
    offered_qos_profiles_yaml,
)
from morl_control.log.writer import _ChunkPerEpisodeWriter

UNFINISHED_SUFFIX = ".unfinished"


def repair_log(path: str | os.PathLike) -> Path:
    """Finish a copy of the unfinished (or damaged) log ``path`` and return ``path``, which then names
    the finished copy; the original is kept as ``<path>.unfinished`` (``.unfinished.1``, ... when that
    name holds another file). A finished, undamaged log is left as it is (repairing twice changes
    nothing). The copy holds the complete episodes only: the messages of an episode the log ends inside
    (or whose parts were lost) are left out, and :func:`read_log` of the copy lists those ids in
    ``recovery.incomplete_episodes`` and the original's name in ``recovery.repaired_from``.

    Raises LogError for a file that is not MCAP, is missing, or is still being written by a running
    writer, and LogWriteError when the copy cannot be written (no temporary file is left behind)."""
    path = Path(path)
    data = read_bytes(path)
    if not data.startswith(MAGIC) and not (len(data) < len(MAGIC) and MAGIC.startswith(data)):
        raise LogError(f"{path} is not an MCAP file (it does not start with the MCAP magic bytes); not repaired")
    _refuse_if_being_written(path)
    rebuilt = rebuild(data, path)
    report = rebuilt.contents.recovery
    if report.finished and not report.damaged:
        return path
    original = _unfinished_name(path)
    tmp = path.with_name(path.name + ".repair.tmp")
    try:
        with open(tmp, "wb") as stream:
            _write_copy(stream, rebuilt.scan, rebuilt.decoded, set(report.incomplete_episodes),
                        rebuilt.contents.namespace, {
                            "source": original.name, "file_size": str(len(data)),
                            "dropped_episodes": yaml.safe_dump(sorted(report.incomplete_episodes),
                                                               default_flow_style=True).strip(),
                            "lost_chunks": str(report.lost_chunks), "unreadable_bytes": str(report.unreadable_bytes),
                            "truncated": str(report.truncated).lower()})
            stream.flush()
            os.fsync(stream.fileno())
        _keep_original(path, original)
        os.replace(tmp, path)
        _sync_folder(path.parent)
    except OSError as exc:
        _remove_quietly(tmp)
        raise LogWriteError(f"cannot write the repaired copy of {path}: {_words(exc)}", path, exc.errno) from None
    except BaseException:
        _remove_quietly(tmp)
        raise
    return path


def repair_unfinished_logs(target: str | os.PathLike,
                           on_error: Callable[[Path, LogError], None] | None = None) -> list[Path]:
    """Repair every unfinished log of a run or a folder; returns the repaired paths (the finished copies,
    under the original names), in run order.

    ``target`` is a folder (every ``*.mcap`` in it) or a run's first file (its parts and restart files,
    :func:`find_run_files`; nothing when it does not exist). Only files without a footer are repaired
    (a cheap test of the last bytes), so calling it at every start costs little. A file that cannot be
    repaired raises its LogError, or with ``on_error`` is passed to it and the others are still repaired.
    Call it before a writer opens a file there: a file being written is refused, not touched."""
    target = Path(target)
    if target.is_dir():
        candidates = sorted(p for p in target.glob("*.mcap") if p.is_file())
    elif target.is_file():
        candidates = find_run_files(target)
    else:
        return []
    repaired = []
    for candidate in candidates:
        if is_finished(candidate):
            continue
        try:
            repaired.append(repair_log(candidate))
        except LogError as exc:
            if on_error is None:
                raise
            on_error(candidate, exc)
    return repaired


# ------------------------------------------------------------------------------------- the copy
def _write_copy(stream, scan: _Scan, decoded: dict[int, int | None], dropped: set[int], namespace: str | None,
                repair_record: dict[str, str]) -> None:
    writer = _ChunkPerEpisodeWriter(stream, chunk_size=64 * 2**20, compression=CompressionType.ZSTD,
                                    enable_crcs=True)
    header = scan.header
    writer.start(profile=header.profile if header is not None else "ros2",
                 library=header.library if header is not None else "morl_control episode_log")
    schema_ids = {old: writer.register_schema(s.name, s.encoding, s.data) for old, s in sorted(scan.schemas.items())}
    fallback: list[int] = []

    def fallback_schema() -> int:  # the schema of our channels, for a channel known from the table only
        if not fallback:
            fallback.append(writer.register_schema(SCHEMA_NAME, SchemaEncoding.ROS2,
                                                   FLOAT64_MULTI_ARRAY_DEFINITION.encode()))
        return fallback[0]

    channel_ids: dict[int, int] = {}
    for old in sorted(set(scan.channels) | set(scan.channel_table)):
        channel = scan.channels.get(old)
        if channel is not None:
            schema = schema_ids.get(channel.schema_id, 0) if channel.schema_id else 0
            if channel.schema_id and not schema:
                schema = fallback_schema()
            channel_ids[old] = writer.register_channel(channel.topic, channel.message_encoding, schema,
                                                       dict(channel.metadata))
        else:
            topic = scan.channel_table[old]
            spec = spec_for_topic(topic, namespace)
            metadata = {"offered_qos_profiles": offered_qos_profiles_yaml(spec.name)} if spec is not None else {}
            channel_ids[old] = writer.register_channel(topic, MessageEncoding.CDR, fallback_schema(), metadata)

    def keep(message: Message) -> bool:
        if id(message) not in decoded or message.channel_id not in channel_ids:
            return False  # undecodable, or on a channel nobody can name: read_log ignores it too
        episode = decoded[id(message)]
        return episode is None or episode not in dropped

    def add(message: Message) -> None:
        writer.add_message(channel_ids[message.channel_id], message.log_time, message.data, message.publish_time,
                           message.sequence)

    lost = 0
    for offset, kind, item in scan.items:
        if kind == "message":
            if keep(item):
                add(item)
            continue
        writer.close_chunk()
        if kind == "chunk":
            for message in item:
                if keep(message):
                    add(message)
            writer.close_chunk()
        elif kind == "metadata":
            if item.name == _CHANNELS_METADATA:
                writer.add_metadata(item.name, {str(channel_ids[old]): topic
                                                for old, topic in sorted(scan.channel_table.items())})
            elif item.name != REPAIR_METADATA:
                writer.add_metadata(item.name, dict(item.metadata))
        elif kind == "attachment":
            writer.add_attachment(item.create_time, item.log_time, item.name, item.media_type, item.data)
        elif kind == "lost":
            lost += 1
            writer.add_metadata(f"{LOST_METADATA_PREFIX}{lost}", {"offset": str(offset), "bytes": str(item)})
    writer.close_chunk()
    writer.add_metadata(REPAIR_METADATA, repair_record)
    writer.finish()


def _unfinished_name(path: Path) -> Path:
    candidate, n = path.with_name(path.name + UNFINISHED_SUFFIX), 0
    while candidate.exists() and not _same_file(candidate, path):
        n += 1
        candidate = path.with_name(f"{path.name}{UNFINISHED_SUFFIX}.{n}")
    return candidate


def _keep_original(path: Path, original: Path) -> None:
    """``original`` names the unfinished file too; ``path`` keeps naming it until the copy replaces it."""
    if original.exists():  # an earlier repair stopped after this step
        return
    try:
        os.link(path, original)
    except OSError:  # a file system without hard links: a moment without ``path``
        os.rename(path, original)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _refuse_if_being_written(path: Path) -> None:
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return
    try:
        with open(path, "rb") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                raise LogError(f"{path} is being written by a running process; repair it after that process "
                               "has stopped") from None
            except OSError:
                pass
    except OSError as exc:
        raise LogError(f"cannot read log {path}: {_words(exc)}") from None


def _sync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove_quietly(path: Path) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


def _words(exc: OSError) -> str:
    from morl_control.log.records import os_error_words

    return os_error_words(exc)


# ------------------------------------------------------------------------ finishing in place
def summary_section(data: bytes) -> bytes:
    """The bytes that finish ``data``, a log cut at a record boundary (what a broken writer left on
    disk): the DataEnd record, the summary (schemas, channels, statistics, chunk, attachment and
    metadata indexes, summary offsets) and the footer, laid out as ``mcap.writer.Writer.finish`` does.
    Raises LogError when ``data`` is not such a prefix."""
    if not data.startswith(MAGIC):
        raise LogError("not an MCAP file")
    schemas: dict[int, Schema] = {}
    channels: dict = {}
    chunk_indexes: list[ChunkIndex] = []
    attachment_indexes: list[AttachmentIndex] = []
    metadata_indexes: list[MetadataIndex] = []
    counts: dict[int, int] = {}
    times: list[int] = []
    chunk_count = 0
    last_chunk: ChunkIndex | None = None
    pos, size = len(MAGIC), len(data)
    while pos < size:
        if size - pos < 9:
            raise LogError(f"the file ends inside a record at byte {pos}")
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        if end > size:
            raise LogError(f"the file ends inside a record at byte {pos}")
        if opcode == Opcode.MESSAGE_INDEX and last_chunk is not None:
            (channel_id,) = struct.unpack_from("<H", data, pos + 9)
            last_chunk.message_index_offsets[channel_id] = pos
            last_chunk.message_index_length += end - pos
            pos = end
            continue
        last_chunk = None
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            raise LogError(f"the file is already finished (record {Opcode(opcode).name} at byte {pos})")
        if opcode in (Opcode.CHUNK, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.ATTACHMENT,
                      Opcode.METADATA):
            record = _parse_record(opcode, data[pos + 9:end])
            inner = [record]
            if opcode == Opcode.CHUNK:
                chunk_count += 1
                last_chunk = ChunkIndex(
                    message_start_time=record.message_start_time, message_end_time=record.message_end_time,
                    chunk_start_offset=pos, chunk_length=end - pos, message_index_offsets={},
                    message_index_length=0, compression=record.compression, compressed_size=len(record.data),
                    uncompressed_size=record.uncompressed_size)
                chunk_indexes.append(last_chunk)
                inner = breakup_chunk(record, validate_crc=True)
            elif opcode == Opcode.ATTACHMENT:
                attachment_indexes.append(AttachmentIndex(
                    offset=pos, length=end - pos, create_time=record.create_time, log_time=record.log_time,
                    data_size=len(record.data), name=record.name, media_type=record.media_type))
            elif opcode == Opcode.METADATA:
                metadata_indexes.append(MetadataIndex(offset=pos, length=end - pos, name=record.name))
            for item in inner:
                if isinstance(item, Schema):
                    schemas.setdefault(item.id, item)
                elif isinstance(item, Message):
                    counts[item.channel_id] = counts.get(item.channel_id, 0) + 1
                    times.append(item.log_time)
                elif isinstance(item, Channel):
                    channels.setdefault(item.id, item)
        pos = end

    statistics = Statistics(
        attachment_count=len(attachment_indexes), channel_count=len(channels), channel_message_counts=counts,
        chunk_count=chunk_count, message_count=sum(counts.values()), message_end_time=max(times, default=0),
        message_start_time=min(times, default=0), metadata_count=len(metadata_indexes), schema_count=len(schemas))
    head = RecordBuilder()
    DataEnd(data_section_crc=0).write(head)
    head_bytes = head.end()
    summary_start = size + len(head_bytes)
    builder = RecordBuilder()
    offsets: list[SummaryOffset] = []
    for opcode, records in ((Opcode.SCHEMA, list(schemas.values())), (Opcode.CHANNEL, list(channels.values())),
                            (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, chunk_indexes),
                            (Opcode.ATTACHMENT_INDEX, attachment_indexes), (Opcode.METADATA_INDEX, metadata_indexes)):
        start = builder.count
        for record in records:
            record.write(builder)
        offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                     group_length=builder.count - start))
    summary_offset_start = summary_start + builder.count
    for offset in offsets:
        offset.write(builder)
    summary = builder.end()
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
                     zlib.crc32(summary))
    footer = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(footer)
    return head_bytes + summary + footer.end() + MAGIC
