"""Repair of unfinished logs: a log cut anywhere (kill -9, a full disk) becomes a finished copy that
rosbags' AnyReader and mcap's default reader open, holding exactly the complete episodes; absolute topic
names with the namespace."""
from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from test_episode_log import assert_same_episode, make_episode, write_run

from morl_control.log import (
    FLOAT64_MULTI_ARRAY_DEFINITION,
    PART_METADATA,
    SCHEMA_NAME,
    EpisodeLogWriter,
    LogError,
    episode_messages,
    is_finished,
    read_log,
    repair_log,
    repair_unfinished_logs,
)
from morl_control.log.replay import main as replay_main


def standard_readers(path: Path) -> dict[str, int]:
    """Message counts per topic as rosbags' AnyReader sees them, checked against mcap's default reader
    (summary present, every message decodable by mcap_ros2)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        mcap_counts: dict[str, int] = {}
        for _, channel, _, message in reader.iter_decoded_messages():
            assert len(message.layout.dim) == len(message.data)
            mcap_counts[channel.topic] = mcap_counts.get(channel.topic, 0) + 1
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections if c.msgcount}
        assert sum(1 for _ in reader.messages()) == sum(counts.values())
    assert counts == mcap_counts
    return counts


def test_a_log_cut_anywhere_repairs_into_a_file_standard_readers_open(tmp_path):
    path = tmp_path / "run.mcap"
    records, durable = write_run(path, 6)
    data = path.read_bytes()
    random_cuts = np.random.default_rng(11).integers(9, len(data), size=8)
    cuts = sorted(set(np.linspace(10, len(data) - 1, 10).astype(int)) | set(random_cuts.tolist())
                  | {durable[1] - 3, durable[3], durable[-1] + 5})
    for cut in cuts:
        folder = tmp_path / f"cut{cut}"
        folder.mkdir()
        cut_path = folder / "run.mcap"
        cut_path.write_bytes(data[:cut])
        before = read_log(cut_path)
        assert repair_log(cut_path) == cut_path
        assert (folder / "run.mcap.unfinished").read_bytes() == data[:cut]  # the original is kept
        after = read_log(cut_path)
        assert after.recovery.finished and not after.recovery.damaged, cut
        assert after.recovery.repaired_from == "run.mcap.unfinished"
        assert [e.episode for e in after.episodes] == [e.episode for e in before.episodes], cut
        for got in after.episodes:
            assert_same_episode(got, records[got.episode])
        n = len(after.episodes)
        counts = standard_readers(cut_path)
        assert counts.get("/press/episode_result", 0) == n and counts.get("/press/observation", 0) == 6 * n, cut
        repaired = cut_path.read_bytes()
        assert repair_log(cut_path) == cut_path and cut_path.read_bytes() == repaired  # idempotent
        assert sorted(p.name for p in folder.iterdir()) == ["run.mcap", "run.mcap.unfinished"]


def killed_writer_script(path: Path, episodes: int | None) -> str:
    """A writer that logs ``episodes`` episodes, begins one more (flushed by a weights request inside
    it) and kills itself; with None it logs until it is killed from outside."""
    return textwrap.dedent(f"""
        import os, signal, sys, numpy as np
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_episode_log import make_episode
        from morl_interfaces import topics as m
        from morl_control.log import EpisodeLogWriter, episode_messages
        rng = np.random.default_rng(0)
        log = EpisodeLogWriter({str(path)!r}, namespace="/cell1", fsync=False)
        e = 0
        while {episodes!r} is None or e < {episodes!r}:
            log.write_episode(make_episode(e, rng))
            print(e, flush=True)
            e += 1
        for spec, values in episode_messages(make_episode(e, rng))[:4]:
            log.write(spec, values, 10 ** 9 + e)
        log.write(m.WEIGHTS, {{"w_infeed": 2.0, "w_thickness": 8.0}}, 10 ** 9 + e)
        os.kill(os.getpid(), signal.SIGKILL)
    """)


def test_a_writer_killed_inside_an_episode_repairs_to_exactly_the_complete_episodes(tmp_path):
    path = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-c", killed_writer_script(path, 4)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    before = read_log(path)
    assert [e.episode for e in before.episodes] == [0, 1, 2, 3] and before.recovery.incomplete_episodes == [4]
    repair_log(path)
    after = read_log(path)
    assert [e.episode for e in after.episodes] == [0, 1, 2, 3]
    assert after.recovery.incomplete_episodes == [4] and after.namespace == "/cell1"
    assert "repaired from run.mcap.unfinished" in after.recovery.summary()
    assert after.weights_requests == before.weights_requests  # the run's other messages are kept
    counts = standard_readers(path)
    # the begun episode's observation and command are left out; the weights request stays
    assert counts["/cell1/press/observation"] == 4 * 6 and counts["/cell1/press/bhf_command"] == 4 * 5
    assert counts["/cell1/morl/weights"] == 1
    assert after.metadata["morl_control.versions"] == before.metadata["morl_control.versions"]


def test_a_writer_killed_from_outside_at_a_random_moment_repairs(tmp_path):
    rng = np.random.default_rng(7)
    for attempt in range(2):
        path = tmp_path / f"run{attempt}.mcap"
        proc = subprocess.Popen([sys.executable, "-c", killed_writer_script(path, None)], stdout=subprocess.PIPE,
                                text=True)
        wanted = int(rng.integers(3, 30))
        ended = -1
        while ended < wanted:
            ended = int(proc.stdout.readline())
        time.sleep(float(rng.uniform(0, 0.05)))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stdout.close()
        assert not is_finished(path)
        before = read_log(path)
        assert len(before.episodes) >= ended + 1  # every episode reported ended is there
        assert repair_unfinished_logs(path) == [path]
        after = read_log(path)
        assert [e.episode for e in after.episodes] == list(range(len(before.episodes)))
        counts = standard_readers(path)
        assert counts["/cell1/press/episode_result"] == len(after.episodes)
        assert counts["/cell1/press/observation"] == 6 * len(after.episodes)


def test_a_damaged_chunk_is_left_out_and_the_weights_it_may_hold_stay_unknown(tmp_path):
    path = tmp_path / "run.mcap"
    records, durable = write_run(path, 8)  # weights change at episode 4
    data = bytearray(path.read_bytes())
    data[(durable[3] + durable[4]) // 2] ^= 0xFF  # inside episode 4's chunk, which holds the weights change
    path.write_bytes(bytes(data))
    before = read_log(path)
    assert before.recovery.finished and before.recovery.lost_chunks == 1
    repair_log(path)
    after = read_log(path)
    assert [e.episode for e in after.episodes] == [e.episode for e in before.episodes] == [0, 1, 2, 3, 5, 6, 7]
    for got, want in zip(after.episodes, before.episodes, strict=True):
        np.testing.assert_array_equal(got.weights, want.weights)  # NaN after the loss, as in the original
    assert np.isnan(after.episode(5).weights).all()
    standard_readers(path)


def test_attachments_and_metadata_are_kept(tmp_path):
    from mcap.data_stream import RecordBuilder
    from mcap.reader import make_reader
    from mcap.records import Attachment

    path = tmp_path / "run.mcap"
    _, durable = write_run(path, 5)
    data = path.read_bytes()
    builder = RecordBuilder()
    Attachment(create_time=1, log_time=2, name="press.yaml", media_type="application/yaml",
               data=b"die_radius_mm: 8\n").write(builder)
    path.write_bytes(data[:durable[1]] + builder.end() + data[durable[1]:durable[3]])  # no summary, no footer
    before = read_log(path)
    repair_log(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        (attachment,) = list(reader.iter_attachments())
        metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
    assert attachment.name == "press.yaml" and attachment.data == b"die_radius_mm: 8\n"
    assert metadata["run"] == before.metadata["run"] == {"variant": "paper_off_policy", "seed": "0"}
    assert metadata["morl_control.repair"]["source"] == "run.mcap.unfinished"
    assert len(read_log(path).episodes) == 4


def test_not_mcap_missing_and_busy_files_are_refused_in_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is a text file, not a log\n" * 10)
    with pytest.raises(LogError, match="is not an MCAP file"):
        repair_log(junk)
    assert junk.read_bytes().startswith(b"this is")  # untouched
    assert replay_main(["--repair", str(junk)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not an MCAP file" in err
    assert replay_main(["--repair", str(tmp_path / "missing.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err

    good, cut = tmp_path / "good.mcap", tmp_path / "cut.mcap"
    write_run(good, 3)
    cut.write_bytes(good.read_bytes()[:-200])
    assert replay_main(["--repair", str(good), str(cut)]) == 0
    out = capsys.readouterr().out
    assert "good.mcap: finished, nothing to repair (3 complete episodes)" in out
    assert "cut.mcap: repaired, 3 complete episodes" in out and "cut.mcap.unfinished" in out
    assert replay_main(["--repair", str(cut)]) == 0
    assert "repaired earlier from cut.mcap.unfinished" in capsys.readouterr().out


def test_a_restart_repairs_every_unfinished_file_of_the_run(tmp_path):
    first = tmp_path / "run.mcap"

    def part(path: Path, run: str, index: int, episodes: range, finish: bool) -> None:
        rng = np.random.default_rng(index)
        log = EpisodeLogWriter(path, metadata={PART_METADATA: {"run": run, "part_index": index}}, fsync=False)
        for e in episodes:
            log.write_episode(make_episode(e, rng))
        on_disk = log.durable_bytes
        log.close()
        if not finish:  # as a killed writer leaves it: no summary, no footer
            with open(path, "r+b") as f:
                f.truncate(on_disk)

    part(first, "run.mcap", 0, range(0, 3), True)
    part(tmp_path / "run.part001.mcap", "run.mcap", 1, range(3, 6), False)
    part(tmp_path / "run.1.mcap", "run.1.mcap", 0, range(6, 8), False)
    part(tmp_path / "other.mcap", "other.mcap", 0, range(2), False)
    finished_bytes = first.read_bytes()
    assert repair_unfinished_logs(first) == [tmp_path / "run.part001.mcap", tmp_path / "run.1.mcap"]
    assert first.read_bytes() == finished_bytes
    assert not is_finished(tmp_path / "other.mcap")  # another run: not touched
    assert repair_unfinished_logs(first) == []
    for name in ("run.mcap", "run.part001.mcap", "run.1.mcap"):
        standard_readers(tmp_path / name)

    (tmp_path / "junk.mcap").write_bytes(b"not a log")
    with pytest.raises(LogError, match="junk.mcap is not an MCAP file"):
        repair_unfinished_logs(tmp_path)
    failed: list[Path] = []
    assert repair_unfinished_logs(tmp_path, on_error=lambda p, exc: failed.append(p)) == [tmp_path / "other.mcap"]
    assert failed == [tmp_path / "junk.mcap"]
    assert repair_unfinished_logs(tmp_path / "never-written.mcap") == []


def test_topics_are_absolute_with_the_namespace_and_old_relative_logs_still_read(tmp_path):
    from mcap_ros2.writer import Writer as Ros2Writer

    cell = tmp_path / "cell.mcap"
    rng = np.random.default_rng(3)
    records = [make_episode(e, rng) for e in range(3)]
    with EpisodeLogWriter(cell, namespace="cell1/", fsync=False) as log:
        for record in records:
            log.write_episode(record)
    contents = read_log(cell)
    assert contents.namespace == "/cell1" and [e.episode for e in contents.episodes] == [0, 1, 2]
    assert set(standard_readers(cell)) >= {"/cell1/press/observation", "/cell1/morl/active_weights"}
    root = tmp_path / "root.mcap"
    with EpisodeLogWriter(root, fsync=False) as log:
        log.write_episode(records[0])
    assert read_log(root).namespace == "/" and "/press/observation" in standard_readers(root)
    for bad in ("/cell 1", "1cell", "/a//b"):
        with pytest.raises(LogError, match="not a valid ROS namespace"):
            EpisodeLogWriter(tmp_path / "bad.mcap", namespace=bad)

    old = tmp_path / "old.mcap"  # relative names, no namespace record: as logs were recorded before
    with open(old, "wb") as f:
        writer = Ros2Writer(f)
        schema = writer.register_msgdef(SCHEMA_NAME, FLOAT64_MULTI_ARRAY_DEFINITION)
        for i, (spec, values) in enumerate(x for record in records for x in episode_messages(record)):
            labels, data = spec.encode(values)
            writer.write_message(spec.name, schema, {
                "layout": {"dim": [{"label": x, "size": 1, "stride": 1} for x in labels], "data_offset": 0},
                "data": data}, log_time=i, publish_time=i)
        writer.finish()
    contents = read_log(old)
    assert contents.namespace is None and [e.episode for e in contents.episodes] == [0, 1, 2]
    for got, want in zip(contents.episodes, records, strict=True):
        assert_same_episode(got, want, weights_may_be_unknown=True)
