"""The agent's MCAP log of a run: its parts, their rotation, and logging through disk faults.

Every episode lies whole in one part. With ``rotate_every`` > 0 a new part (``<stem>.partNNN.mcap``)
starts after that many episodes; episodes still awaiting their result keep writing to the old part,
which is finished when they end. When a write fails (a full disk, an I/O error) the log turns
*degraded*: the failing part is closed as far as it can be, control goes on, the episodes in the gap are
*unlogged* (the caller records them so), and at each later episode boundary a new part is tried.
Without a path the log is off and every call is a no-op, so callers never branch on it.
"""
from __future__ import annotations

import errno
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from morl_control.log import (
    PART_METADATA,
    ROTATION_METADATA,
    EpisodeLogWriter,
    LogError,
    is_finished,
    part_path,
    repair_log,
)
from morl_interfaces.topics import TopicSpec

OK, DEGRADED, OFF = "ok", "degraded", "off"


def describe_failure(exc: BaseException) -> str:
    """A write failure in words: ENOSPC is named, as the operator will look for it."""
    code = getattr(exc, "errno", None) or getattr(getattr(exc, "__cause__", None), "errno", None)
    text = str(exc)
    if code == errno.ENOSPC:
        named = "no space left on device" in text.lower()
        return f"{text} (ENOSPC)" if named else f"no space left on device (ENOSPC): {text}"
    return text


def unused_run_path(path: Path) -> Path:
    """``path``, or ``<stem>.N<suffix>`` when an earlier run left that file (never overwrite a record)."""
    if not path.exists():
        return path
    suffix = 1
    while path.with_name(f"{path.stem}.{suffix}{path.suffix}").exists():
        suffix += 1
    return path.with_name(f"{path.stem}.{suffix}{path.suffix}")


class Logbook:
    """The log parts of one agent run.

    Args:
        path: the run's first file (None: no log).
        metadata: the run's metadata (settings, learner) written into every part.
        fsync: fsync at every episode end.
        rotate_every: episodes per part (0: one part).
        logger: ``info``/``warning``/``error`` sink.
        on_part_change: called after a part is finished or opened (the caller checkpoints the lineage).
        weights: returns the weights in force (re-logged at the top of each new part).
    """

    def __init__(self, path: Path | None, metadata: Mapping[str, Mapping[str, Any]], fsync: bool, rotate_every: int,
                 logger: Any, on_part_change: Callable[[], object] = lambda: None,
                 weights: Callable[[], tuple[float, float]] = lambda: (float("nan"), float("nan")),
                 namespace: str = "/"):
        self.metadata = dict(metadata)
        self.fsync = fsync
        self.rotate_every = rotate_every
        self.logger = logger
        self.on_part_change = on_part_change
        self.weights = weights
        self.namespace = namespace
        self.first_path: Path | None = None
        self.writer: EpisodeLogWriter | None = None
        self.draining: EpisodeLogWriter | None = None
        self.draining_episodes: set[int] = set()
        self.part_index = 0
        self.part_episodes = 0
        self.rotations_deferred = 0
        self.unlogged: set[int] = set()
        self.open_episodes: set[int] = set()  # begun in the current part, not ended yet
        self.failure: str | None = None
        self.abandoned: list[Path] = []  # parts a failure left unfinished, finished once space returns
        if path is None:
            self.state = OFF
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        first = unused_run_path(path)
        if first != path:
            logger.warning(f"{path} exists (an earlier run); logging to {first.name} instead")
        self.first_path = first
        self.state = OK
        self.writer = self._open(first, {"run": first.name, "part_index": 0})  # errors here: start-up fails

    # ------------------------------------------------------------------ queries
    @property
    def enabled(self) -> bool:
        return self.state != OFF

    @property
    def path(self) -> Path | None:
        """The part now written (None when off or degraded)."""
        return self.writer.path if self.writer is not None else None

    @property
    def open_paths(self) -> list[Path]:
        """The parts that may still receive episodes: one draining after a rotation, then the current one."""
        return [w.path for w in (self.draining, self.writer) if w is not None]

    @property
    def messages_written(self) -> int:
        return sum(w.messages_written for w in (self.writer, self.draining) if w is not None)

    def is_logged(self, episode: int) -> bool:
        return self.enabled and episode not in self.unlogged

    # ------------------------------------------------------------------ episode boundary
    def begin_episode(self, episode: int, awaiting: set[int], previous_open: bool) -> None:
        """Before any message of ``episode`` is logged: rotate when due, or retry a degraded log."""
        if self.state == OFF:
            return
        if self.state == DEGRADED:
            self._retry(episode, awaiting)
        elif self.rotate_every > 0 and self.part_episodes >= self.rotate_every:
            if self.draining is not None or previous_open:
                self.rotations_deferred += 1
            else:
                self._rotate(episode, awaiting)
        if self.state == DEGRADED:
            self.unlogged.add(episode)
        else:
            self.part_episodes += 1
            self.open_episodes.add(episode)

    def write(self, spec: TopicSpec, values: Mapping[str, float], stamp_ns: int) -> None:
        episode = values.get("episode")
        if self.state != OK or (episode is not None and int(episode) in self.unlogged):
            return
        writer = self._writer_for(int(episode)) if episode is not None else self.writer
        self._guard(writer, lambda w: w.write(spec, values, stamp_ns))

    def mark_discarded(self, episode: int, reason: str) -> None:
        if self.state == OK and episode not in self.unlogged:
            self._guard(self._writer_for(episode), lambda w: w.mark_discarded(episode, reason))

    def end_episode(self, episode: int) -> bool:
        """Close ``episode`` in its part; True when all its messages are in the log."""
        if self.state != OK or episode in self.unlogged:
            self.episode_left(episode)
            return False
        writer = self._writer_for(episode)
        ok = self._guard(writer, lambda w: w.end_episode())
        self.episode_left(episode)
        return ok and episode not in self.unlogged

    def episode_left(self, episode: int) -> None:
        """``episode`` ended or was discarded: finish the draining part once nothing of it is open."""
        self.open_episodes.discard(episode)
        if episode not in self.draining_episodes:
            return
        self.draining_episodes.discard(episode)
        if not self.draining_episodes and self.draining is not None:
            self._close_quietly(self.draining)
            self.draining = None
            self.on_part_change()

    def log_weights_change(self, weights: tuple[float, float], effective_episode: int) -> None:
        if self.state == OK:
            self._guard(self.writer, lambda w: w.write_weights_change(weights, effective_episode))

    def close(self) -> None:
        for writer in (self.draining, self.writer):
            if writer is not None:
                self._close_quietly(writer)
        if self.abandoned:
            self._finish_abandoned()
        self.draining = self.writer = None
        self.draining_episodes.clear()

    # ------------------------------------------------------------------ internals
    def _open(self, path: Path, part: Mapping[str, Any]) -> EpisodeLogWriter:
        return EpisodeLogWriter(path, metadata={**self.metadata, PART_METADATA: dict(part)}, fsync=self.fsync,
                                namespace=self.namespace)

    def _writer_for(self, episode: int) -> EpisodeLogWriter | None:
        return self.draining if episode in self.draining_episodes else self.writer

    def _guard(self, writer: EpisodeLogWriter | None, action: Callable[[EpisodeLogWriter], Any]) -> bool:
        if writer is None:
            return False
        try:
            action(writer)
            return True
        except (LogError, OSError) as exc:
            self._degrade(writer, exc)
            return False

    def _degrade(self, failed: EpisodeLogWriter, exc: BaseException) -> None:
        """A part could not be written: close what can be closed, mark what is open as unlogged."""
        self.failure = describe_failure(exc) if str(failed.path) in str(exc) else \
            f"cannot write the log {failed.path}: {describe_failure(exc)}"
        if failed is self.draining:
            self.unlogged |= self.draining_episodes
            self.draining_episodes.clear()
            self.draining = None
        else:
            self.unlogged |= self.draining_episodes | self.open_episodes
            self.open_episodes = set()
            if self.draining is not None:
                self._close_quietly(self.draining)
            self.draining, self.draining_episodes = None, set()
            self.writer = None
            self.state = DEGRADED
        self._close_quietly(failed)
        self.logger.error(f"log degraded: {self.failure}; control goes on, episodes are learned and counted as "
                          f"unlogged until a new part can be written")

    def _next_part_path(self) -> Path:
        assert self.first_path is not None
        index = self.part_index + 1
        while part_path(self.first_path, index).exists():  # a stray file: skip it, never overwrite
            index += 1
        self.part_index = index
        return part_path(self.first_path, index)

    def _new_part(self, next_episode: int, previous: str) -> EpisodeLogWriter:
        assert self.first_path is not None
        path = self._next_part_path()
        weights = self.weights()
        writer = self._open(path, {
            "run": self.first_path.name, "part_index": self.part_index, "previous_part": previous,
            "first_episode": int(next_episode), "carried_effective_episode": int(next_episode),
            "carried_w_infeed": weights[0], "carried_w_thickness": weights[1]})
        writer.write_weights_change(weights, int(next_episode))
        return writer

    def _rotate(self, next_episode: int, awaiting: set[int]) -> None:
        old = self.writer
        assert old is not None
        try:
            new = self._new_part(next_episode, old.path.name)
        except (LogError, OSError) as exc:  # keep logging to the open part; try again at the next boundary
            self.logger.error(f"log rotation failed, still logging to {old.path}: {describe_failure(exc)}")
            return
        episodes_in_part = self.part_episodes
        try:
            old.add_metadata(ROTATION_METADATA, {"next_part": new.path.name, "episodes_in_part": episodes_in_part})
        except (LogError, OSError) as exc:
            self.logger.error(f"cannot note the rotation in {old.path}: {describe_failure(exc)}")
        if awaiting:  # their results still go to the old part; it is finished after them
            self.draining, self.draining_episodes = old, set(awaiting)
            self.open_episodes -= self.draining_episodes
        else:
            self._close_quietly(old)
        self.writer = new
        self.part_episodes = 0
        self.on_part_change()
        self.logger.info(f"log rotated after {episodes_in_part} episodes: {old.path.name} finished, "
                         f"logging to {new.path.name} from episode {next_episode}")

    def _retry(self, next_episode: int, awaiting: set[int]) -> None:
        previous = self.first_path.name if self.first_path is not None else ""
        try:
            self.writer = self._new_part(next_episode, previous)
        except (LogError, OSError) as exc:
            self.failure = f"cannot open a new log part: {describe_failure(exc)}"
            return
        self.state = OK
        self.failure = None
        self.part_episodes = 0
        self.on_part_change()
        self.logger.info(f"log resumed in {self.writer.path.name} from episode {next_episode} "
                         f"({len(self.unlogged)} episodes unlogged in the gap)")
        self._finish_abandoned()

    def _finish_abandoned(self) -> None:
        """Give the parts a failure left unfinished their finished copy (the standard readers need it)."""
        for path in list(self.abandoned):
            try:
                repair_log(path)
            except (LogError, OSError) as exc:
                self.logger.error(f"log part {path} stays unfinished for now: {describe_failure(exc)}")
                continue
            self.abandoned.remove(path)
            self.logger.info(f"finished the log part {path.name} that the failure left open")

    def _close_quietly(self, writer: EpisodeLogWriter) -> None:
        try:
            writer.close()
        except (LogError, OSError) as exc:
            self.logger.error(f"log part {writer.path} left unfinished ({describe_failure(exc)}); "
                              f"`morl-replay --repair {writer.path}` makes it readable")
        if writer.path.exists() and not is_finished(writer.path) and not _remove_if_empty(writer.path):
            self.abandoned.append(writer.path)


def _remove_if_empty(path: Path) -> bool:
    try:
        if path.stat().st_size == 0:
            os.remove(path)
            return True
    except OSError:
        pass
    return False
