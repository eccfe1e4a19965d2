"""Write failures of the episode log and of learner checkpoints: typed errors that name the disk, a log
file that holds exactly the episodes reported written, a broken writer that never touches the file
again, atomic checkpoints. Failures are injected (os.write / os.fsync / the file object refuse)."""
from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest
from test_episode_log import assert_same_episode, make_episode

from morl_control.log import EpisodeLogWriter, LogError, LogWriteError, is_finished, read_log, repair_log
from morl_interfaces import topics as m


class Disk:
    """Makes os.write / os.fsync on one file descriptor fail with ``code`` while ``full`` is set;
    ``partial`` lets a failing write put half its bytes down first (as a filling disk does)."""

    def __init__(self, monkeypatch, fd_of, code=errno.ENOSPC, partial=False):
        self.fd_of, self.code, self.partial = fd_of, code, partial
        self.full = False
        self.fail_fsync_only = False
        self.writes = 0
        real_write, real_fsync = os.write, os.fsync

        def write(fd, data):
            if fd == self.fd_of():
                self.writes += 1
                if self.full and not self.fail_fsync_only:
                    if self.partial and len(data) > 1:
                        real_write(fd, bytes(data[:len(data) // 2]))
                    raise OSError(self.code, os.strerror(self.code))
            return real_write(fd, data)

        def fsync(fd):
            if self.full and fd == self.fd_of():
                raise OSError(self.code, os.strerror(self.code))
            return real_fsync(fd)

        monkeypatch.setattr(os, "write", write)
        monkeypatch.setattr(os, "fsync", fsync)


def open_writer(path, monkeypatch, **disk_kwargs):
    holder: list[EpisodeLogWriter] = []
    disk = Disk(monkeypatch, lambda: holder[0]._fd if holder else -1, **disk_kwargs)
    log = EpisodeLogWriter(path, fsync=True, namespace="/cell1")
    holder.append(log)
    return log, disk


def assert_standard_readers_open(path: Path, episodes: int) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None
        results = [msg for _, channel, _, msg in reader.iter_decoded_messages()
                   if channel.topic.endswith("/press/episode_result")]
    assert len(results) == episodes
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts.get("/cell1/press/episode_result", 0) == episodes


@pytest.mark.parametrize("partial", [False, True])
def test_a_full_disk_at_episode_end_raises_in_words_and_keeps_the_episodes_on_disk(tmp_path, monkeypatch, partial):
    path = tmp_path / "run.mcap"
    rng = np.random.default_rng(0)
    log, disk = open_writer(path, monkeypatch, partial=partial)
    records = [make_episode(e, rng) for e in range(4)]
    for record in records[:3]:
        assert log.write_episode(record) == record.episode + 1  # reported on disk
    on_disk = path.stat().st_size
    disk.full = True
    with pytest.raises(LogWriteError, match="no space left on device") as failure:
        log.write_episode(records[3])
    assert failure.value.errno == errno.ENOSPC and str(path) in str(failure.value)
    assert isinstance(failure.value, LogError)
    assert log.broken and path.stat().st_size == on_disk  # cut back to the last episode boundary
    assert [e.episode for e in read_log(path).episodes] == [0, 1, 2]

    # broken: everything fails at once, with the same type, without touching the file
    writes = disk.writes
    for attempt in (lambda: log.write_episode(records[3]), lambda: log.end_episode(),
                    lambda: log.add_metadata("x", {"a": 1}), lambda: log.mark_discarded(3, "lost"),
                    lambda: log.write(m.WEIGHTS, {"w_infeed": 1.0, "w_thickness": 2.0}, 5)):
        with pytest.raises(LogWriteError, match="no space left on device") as again:
            attempt()
        assert again.value.errno == errno.ENOSPC
    assert disk.writes == writes and path.stat().st_size == on_disk

    disk.full = False  # space came back before the close: the close finishes what is on disk
    log.close()
    assert is_finished(path)
    contents = read_log(path)
    assert [e.episode for e in contents.episodes] == [0, 1, 2] and contents.recovery.finished
    assert not contents.recovery.damaged
    for got, want in zip(contents.episodes, records, strict=False):
        assert_same_episode(got, want)
    assert_standard_readers_open(path, 3)


def test_close_of_a_broken_writer_on_a_still_full_disk_never_raises_and_repair_finishes_it(tmp_path, monkeypatch):
    path = tmp_path / "run.mcap"
    rng = np.random.default_rng(1)
    log, disk = open_writer(path, monkeypatch)
    for e in range(2):
        log.write_episode(make_episode(e, rng))
    disk.full = True
    with pytest.raises(LogWriteError):
        log.write_episode(make_episode(2, rng))
    log.close()  # does not raise
    log.close()
    assert not is_finished(path)
    assert [e.episode for e in read_log(path).episodes] == [0, 1]
    disk.full = False
    assert repair_log(path) == path
    assert is_finished(path) and (tmp_path / "run.mcap.unfinished").exists()
    assert_standard_readers_open(path, 2)


def test_an_fsync_failure_is_a_write_failure(tmp_path, monkeypatch):
    path = tmp_path / "run.mcap"
    rng = np.random.default_rng(2)
    log, disk = open_writer(path, monkeypatch, code=errno.EIO)
    log.write_episode(make_episode(0, rng))
    disk.full, disk.fail_fsync_only = True, True
    with pytest.raises(LogWriteError, match="input/output error") as failure:
        log.write_episode(make_episode(1, rng))
    assert failure.value.errno == errno.EIO and log.broken
    disk.full = False
    log.close()
    assert [e.episode for e in read_log(path).episodes] == [0]  # the episode whose fsync failed is not there


def test_an_event_message_and_metadata_fail_the_same_way(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    for name, action in (("weights", lambda log: log.write_weights_change((1.0, 2.0), 1)),
                         ("metadata", lambda log: log.add_metadata("run", {"note": "x"})),
                         ("discard", lambda log: log.mark_discarded(1, "timed out"))):
        path = tmp_path / f"{name}.mcap"
        log, disk = open_writer(path, monkeypatch)
        log.write_episode(make_episode(0, rng))
        disk.full = True
        with pytest.raises(LogWriteError, match="no space left on device"):
            action(log)
        log.close()
        disk.full = False
        assert [e.episode for e in read_log(path).episodes] == [0], name
        monkeypatch.undo()


def test_a_failing_close_raises_once_and_leaves_a_repairable_file(tmp_path, monkeypatch):
    path = tmp_path / "run.mcap"
    rng = np.random.default_rng(4)
    log, disk = open_writer(path, monkeypatch)
    for e in range(3):
        log.write_episode(make_episode(e, rng))
    disk.full = True
    with pytest.raises(LogWriteError, match="no space left on device"):
        log.close()
    log.close()  # closed: nothing more
    assert log.closed and not is_finished(path)
    disk.full = False
    repair_log(path)
    assert [e.episode for e in read_log(path).episodes] == [0, 1, 2]
    assert_standard_readers_open(path, 3)


def test_a_close_whose_first_write_fails_finishes_on_the_second_try(tmp_path, monkeypatch):
    path = tmp_path / "run.mcap"
    rng = np.random.default_rng(5)
    log, disk = open_writer(path, monkeypatch)
    log.write_episode(make_episode(0, rng))
    real_write = os.write
    failed = []

    def once(fd, data):  # the disk refuses one write, then has room again
        if fd == log._fd and not failed:
            failed.append(fd)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", once)
    log.close()  # no error: the file is finished
    assert failed and is_finished(path)
    assert [e.episode for e in read_log(path).episodes] == [0]


def test_open_failures_name_the_path_and_the_cause_and_leave_no_file(tmp_path, monkeypatch):
    real_open = os.open

    def refuse(path, flags, mode=0o777, **kwargs):
        if str(path).endswith(".mcap"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_open(path, flags, mode, **kwargs)

    monkeypatch.setattr(os, "open", refuse)
    with pytest.raises(LogWriteError, match=r"cannot create log .*a\.mcap: no space left on device") as failure:
        EpisodeLogWriter(tmp_path / "a.mcap")
    assert failure.value.errno == errno.ENOSPC
    monkeypatch.undo()

    real_write = os.write
    monkeypatch.setattr(os, "write", lambda fd, data: (_ for _ in ()).throw(OSError(errno.ENOSPC, "full")))
    with pytest.raises(LogWriteError, match="no space left on device"):
        EpisodeLogWriter(tmp_path / "b.mcap")  # the header cannot be written
    monkeypatch.setattr(os, "write", real_write)
    assert not (tmp_path / "b.mcap").exists()  # a restart is not confused by an empty file
    with pytest.raises(LogError, match="already exists"):
        (tmp_path / "c.mcap").write_bytes(b"x")
        EpisodeLogWriter(tmp_path / "c.mcap")


def test_a_second_writer_of_the_same_file_is_refused(tmp_path):
    path = tmp_path / "run.mcap"
    with EpisodeLogWriter(path, fsync=False):
        with pytest.raises(LogError, match="being written by another process"):
            EpisodeLogWriter(path, overwrite=True, fsync=False)
        with pytest.raises(LogError, match="being written"):
            repair_log(path)


# ----------------------------------------------------------------------------------- checkpoints
def small_learner():
    from morl_control.learning.nfq import LearnerConfig, MorlNfq

    learner = MorlNfq(LearnerConfig(), (5.0, 5.0), 0)
    rng = np.random.default_rng(0)
    for _ in range(3):
        obs = rng.uniform(0, 50, size=(6, 4))
        learner.record_episode(obs, rng.integers(0, 7, size=5), rng.uniform(0, 1, size=2))
    return learner


class RefusingFile:
    """A file object whose ``write`` (or ``flush``) fails like a full disk."""

    def __init__(self, inner, where):
        self.inner, self.where = inner, where

    def write(self, data):
        if self.where == "write":
            self.inner.write(bytes(data)[:100])
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.inner.write(data)

    def flush(self):
        if self.where == "flush":
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.inner.flush()

    def fileno(self):
        return self.inner.fileno()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.inner.close()


@pytest.mark.parametrize("where", ["write", "flush", "fsync"])
def test_a_checkpoint_on_a_full_disk_names_the_disk_and_keeps_the_previous_one(tmp_path, monkeypatch, where):
    import morl_control.learning.checkpoint as checkpoint

    learner = small_learner()
    path = tmp_path / "agent.pt"
    checkpoint.save_learner(learner, path, extra={"last_learned_episode": 2})
    before = path.read_bytes()
    learner.record_episode(np.full((6, 4), 10.0), np.zeros(5, dtype=int), np.ones(2) * 0.5)
    if where == "fsync":
        def fsync(fd):
            raise OSError(errno.ENOSPC, "No space left on device")
        monkeypatch.setattr(checkpoint.os, "fsync", fsync)
    else:
        real_fdopen = os.fdopen
        monkeypatch.setattr(checkpoint.os, "fdopen", lambda fd, mode: RefusingFile(real_fdopen(fd, mode), where))
    with pytest.raises(checkpoint.CheckpointWriteError) as failure:
        checkpoint.save_learner(learner, path, extra={"last_learned_episode": 3})
    monkeypatch.undo()
    assert str(failure.value) == f"cannot write checkpoint {path}: no space left on device"
    assert failure.value.errno == errno.ENOSPC and isinstance(failure.value, checkpoint.CheckpointError)
    assert path.read_bytes() == before  # the previous checkpoint is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.pt"]  # no temporary file left
    _, extra = checkpoint.load_checkpoint(path)
    assert extra == {"last_learned_episode": 2}


def test_a_checkpoint_in_a_folder_that_cannot_be_created_names_the_cause(tmp_path):
    from morl_control.learning.checkpoint import CheckpointWriteError, save_learner

    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(CheckpointWriteError, match="cannot write checkpoint .*: not a directory|file exists"):
        save_learner(small_learner(), tmp_path / "file" / "agent.pt")
