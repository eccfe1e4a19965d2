"""Runs split in files: part file names, finding a run's files, merging their contents.

A run's files: the first file ``run.mcap``, its rotation parts ``run.part001.mcap``, ``run.part002.mcap``,
...; after a restart the agent, never overwriting a record, logs to ``run.1.mcap`` (then ``run.2.mcap``,
...), each with its own parts (``run.1.part001.mcap``).
"""
from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from morl_control.log.reader import read_log
from morl_control.log.records import (
    PART_METADATA,
    EpisodeRecord,
    LogContents,
    LogError,
    RecoveryReport,
    WeightsChange,
)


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


def find_run_files(first: str | os.PathLike) -> list[Path]:
    """Every file of the run whose first file is ``first``, in order: ``first`` and its parts, then each
    restart file ``<stem>.N<suffix>`` (N = 1, 2, ... in numeric order) with its parts. Raises LogError
    like :func:`find_parts`."""
    files = find_parts(first)
    first = Path(first)
    pattern = re.compile(rf"^{re.escape(first.stem)}\.(\d+){re.escape(first.suffix)}$")
    restarts = []
    for candidate in first.parent.iterdir():
        match = pattern.match(candidate.name)
        if match and candidate.is_file():
            restarts.append((int(match.group(1)), candidate))
    for _, restart in sorted(restarts):
        files.extend(find_parts(restart))
    return files


def _run_name(name: str) -> str:
    """The run a restart file belongs to: ``run.2.mcap`` -> ``run.mcap``."""
    return re.sub(r"\.\d+(\.[^.]+)$", r"\1", name)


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
    runs = {_run_name(str(info["run"])) for info in infos if "run" in info}
    if len(runs) > 1:
        problems.append(f"the joined files name different runs: {sorted(runs)}")
    if len(runs) <= 1 and all(isinstance(info.get("part_index"), int) for info in infos):
        segments: list[list[int]] = []  # the parts of the first file, then of each restart file
        previous: object = object()
        for info in infos:
            if info.get("run") != previous:
                segments.append([])
                previous = info.get("run")
            segments[-1].append(info["part_index"])
        for known in segments:
            if known != list(range(known[0], known[0] + len(known))):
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
        discarded=discarded, part_recoveries=reports, namespace=parts[0].namespace)


def read_run(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> LogContents:
    """A whole run as one :class:`LogContents`: ``paths`` is the run's first file (its parts and restart
    files beside it are found with :func:`find_run_files`) or an explicit list of files (a first file in
    the list brings its parts and restart files along; files named twice are read once)."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    files: list[Path] = []
    for path in paths:
        path = Path(path)
        expanded = [path] if re.search(r"\.part\d{3,}$", path.stem) else find_run_files(path)
        for item in expanded:
            if all(item.resolve() != seen.resolve() for seen in files):
                files.append(item)
    if not files:
        raise LogError("read_run needs at least one log file")
    return merge_logs([read_log(path) for path in files])
