"""The MCAP episode log: round trip, ROS 2 profile checked by independent readers, crash safety and
recovery from truncated or corrupted files."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from morl_control.log import (
    BHF_LEVELS_KN,
    FLOAT64_MULTI_ARRAY_DEFINITION,
    SCHEMA_NAME,
    EpisodeLogWriter,
    EpisodeRecord,
    LogError,
    read_log,
)
from morl_interfaces import topics as m


def make_episode(episode: int, rng: np.random.Generator, weights=(5.0, 5.0)) -> EpisodeRecord:
    obs = np.zeros((6, 4))
    obs[1:] = rng.uniform(0.0, 100.0, size=(5, 4))
    return EpisodeRecord(
        episode=episode, observations=obs,
        bhf_kN=np.asarray(BHF_LEVELS_KN)[rng.integers(0, 7, size=5)],
        q_vectors=rng.uniform(0, 1, size=(5, 2)), q_scalarized=rng.uniform(0, 1, size=5),
        epsilon=np.full(5, 0.1 + episode * 1e-3), explored=rng.random(5) < 0.3,
        reward=rng.uniform(0, 1, size=2), failed=bool(rng.random() < 0.2),
        sim_friction=0.028, sim_rim_draw_in_mm=9.5, sim_min_thickness_mm=2.0,
        weights=np.asarray(weights, dtype=float))


def write_run(path: Path, n: int, seed: int = 0, **kwargs) -> tuple[list[EpisodeRecord], list[int]]:
    """Writes n episodes (weights change at n // 2) and a retrain event; returns the records and the
    durable file size after each episode end."""
    rng = np.random.default_rng(seed)
    records, durable = [], []
    with EpisodeLogWriter(path, metadata={"run": {"variant": "paper_off_policy", "seed": seed}},
                          fsync=False, **kwargs) as log:
        for e in range(n):
            rec = make_episode(e, rng, weights=(9.0, 1.0) if e < n // 2 else (1.0, 9.0))
            log.write_episode(rec, stamp_ns=1_000_000 * (e + 1))
            records.append(rec)
            durable.append(log.durable_bytes)
            if e == 2:
                log.write(m.RETRAIN_EVENT, {"retrain_index": 1, "episode_count": 3, "sample_episodes": 3,
                                            "duration_s": 0.25}, stamp_ns=1_000_000 * (e + 1) + 500)
    return records, durable


def assert_same_episode(got: EpisodeRecord, want: EpisodeRecord, weights_may_be_unknown: bool = False) -> None:
    assert got.episode == want.episode
    for name in ("observations", "bhf_kN", "q_vectors", "q_scalarized", "epsilon", "explored", "reward"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    if not (weights_may_be_unknown and np.isnan(got.weights).all()):
        np.testing.assert_array_equal(got.weights, want.weights)
    assert got.failed == want.failed and got.sim_friction == want.sim_friction
    np.testing.assert_array_equal(got.actions, want.actions)


def test_round_trip_rebuilds_every_episode_with_weights_and_events(tmp_path):
    path = tmp_path / "run.mcap"
    records, _ = write_run(path, 12)
    log = read_log(path)
    assert log.recovery.finished and not log.recovery.damaged
    assert [e.episode for e in log.episodes] == list(range(12))
    for got, want in zip(log.episodes, records, strict=False):
        assert_same_episode(got, want)
    assert [(c.effective_episode, c.weights) for c in log.weights_changes] == [(0, (9.0, 1.0)), (6, (1.0, 9.0))]
    assert [r.retrain_index for r in log.retrain_events] == [1]
    assert log.metadata["run"]["variant"] == "paper_off_policy"
    assert "mcap" in log.metadata["morl_control.versions"]
    assert log.episode(7).episode == 7
    with pytest.raises(KeyError):
        log.episode(99)


def test_mcap_profile_schema_and_qos_follow_ros2(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    write_run(path, 2)
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        (schema,) = summary.schemas.values()
        assert schema.name == SCHEMA_NAME and schema.encoding == "ros2msg"
        assert "MSG: std_msgs/MultiArrayLayout" in schema.data.decode()
        assert "MSG: std_msgs/MultiArrayDimension" in schema.data.decode()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {"/" + name for name in m.ALL_TOPICS}  # absolute, as rosbag2 records them
        assert all(c.message_encoding == "cdr" for c in channels.values())
        assert "transient_local" in channels["/morl/active_weights"].metadata["offered_qos_profiles"]
        assert "depth: 10" in channels["/press/observation"].metadata["offered_qos_profiles"]


def test_schema_text_is_the_installed_std_msgs_definition():
    share = Path(sys.prefix) / "share" / "std_msgs" / "msg"
    if not (share / "Float64MultiArray.msg").exists():
        pytest.skip("std_msgs .msg files not installed")
    sections = FLOAT64_MULTI_ARRAY_DEFINITION.split("=" * 80 + "\n")
    for text, name in zip(sections, ("Float64MultiArray", "MultiArrayLayout", "MultiArrayDimension"), strict=False):
        body = text.split("\n", 1)[1] if text.startswith("MSG: ") else text
        assert body.strip() == (share / f"{name}.msg").read_text().strip()


def test_fast_cdr_path_matches_the_library_encoder(tmp_path):
    rng = np.random.default_rng(5)
    with EpisodeLogWriter(tmp_path / "x.mcap", fsync=False) as log:
        for spec in m.ALL_TOPICS.values():
            data = rng.normal(size=len(spec.fields)).tolist()
            expected = log._encode({"layout": {"dim": [{"label": f, "size": 1, "stride": 1} for f in spec.fields],
                                               "data_offset": 0}, "data": data})
            assert log._cdr(spec, data) == expected, spec.name


def test_rosbags_decodes_the_file_and_its_messages(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = tmp_path / "run.mcap"
    records, _ = write_run(path, 4)
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert topics["/press/observation"].msgtype == SCHEMA_NAME
        qos = topics["/morl/weights"].ext.offered_qos_profiles[0]
        assert qos.durability.name == "TRANSIENT_LOCAL" and qos.depth == 1
        results = []
        for conn, _stamp, raw in reader.messages(connections=[topics["/press/episode_result"]]):
            msg = reader.deserialize(raw, conn.msgtype)
            results.append(m.EPISODE_RESULT.decode([d.label for d in msg.layout.dim], msg.data))
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert [r["episode"] for r in results] == [0, 1, 2, 3]
    assert results[2]["reward_infeed"] == records[2].reward[0]
    assert counts["/press/observation"] == 4 * 6 and counts["/press/bhf_command"] == 4 * 5


def test_bad_input_is_rejected_and_loses_nothing(tmp_path):
    path = tmp_path / "run.mcap"
    rng = np.random.default_rng(1)
    with EpisodeLogWriter(path, fsync=False) as log:
        log.write_episode(make_episode(0, rng))
        with pytest.raises(m.MessageError, match="epsilon"):
            log.write(m.Q_ESTIMATE, {"episode": 1, "stage": 0, "action": 1, "q_infeed": 0.1, "q_thickness": 0.2,
                                     "q_scalarized": 0.1, "epsilon": float("nan"), "explored": 0}, 5)
        with pytest.raises(m.MessageError, match="missing"):
            log.write(m.WEIGHTS, {"w_infeed": 1.0}, 5)
        with pytest.raises(LogError, match="stamp_ns"):
            log.write(m.WEIGHTS, {"w_infeed": 1.0, "w_thickness": 2.0}, -3)
        with pytest.raises(LogError, match="unknown topic"):
            log.write(m.TopicSpec("other", ("x",)), {"x": 1.0}, 5)
        bad = make_episode(1, rng)
        bad.reward = np.array([0.5, np.inf])
        with pytest.raises(m.MessageError, match="reward_thickness"):
            log.write_episode(bad)
        log.write_episode(make_episode(2, rng))
    with pytest.raises(LogError, match="already exists"):
        EpisodeLogWriter(path)
    log = read_log(path)
    assert [e.episode for e in log.episodes] == [0, 2]  # the bad episode left no partial parts behind
    assert not log.recovery.incomplete_episodes and not log.recovery.damaged
    closed = EpisodeLogWriter(tmp_path / "c.mcap", fsync=False)
    closed.close()
    closed.close()  # idempotent
    with pytest.raises(LogError, match="closed"):
        closed.end_episode()


def test_truncation_at_many_cut_points_recovers_every_complete_episode(tmp_path):
    path = tmp_path / "run.mcap"
    records, durable = write_run(path, 8)
    data = path.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    cuts = sorted(set(np.linspace(0, len(data) - 1, 60).astype(int)) | {d - 1 for d in durable} | set(durable))
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        log = read_log(cut_path)
        on_disk = [e for e, end in enumerate(durable) if end <= cut]
        got = [e.episode for e in log.episodes]
        # every episode ended before the cut; the next one too when the cut only hit its chunk's index
        assert got in (on_disk, on_disk + [len(on_disk)]), f"cut at {cut}"
        assert log.recovery.complete_episodes == len(got)
        assert not log.recovery.finished
        for episode in log.episodes:
            assert_same_episode(episode, records[episode.episode])
        assert f"{len(got)} complete episodes" in log.recovery.summary()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 7)), min_size=1, max_size=3))
def test_flipped_bits_never_raise_and_never_give_wrong_numbers(tmp_path_factory, flips):
    path = tmp_path_factory.mktemp("flip") / "run.mcap"
    records, _ = write_run(path, 6)
    data = bytearray(path.read_bytes())
    for where, bit in flips:
        data[int(where * len(data))] ^= 1 << bit
    path.write_bytes(bytes(data))
    log = read_log(path)  # must not raise
    for got in log.episodes:
        assert_same_episode(got, records[got.episode], weights_may_be_unknown=log.recovery.damaged)
    assert log.recovery.complete_episodes == len(log.episodes)


def test_a_corrupted_chunk_loses_only_its_episode_and_is_reported(tmp_path):
    path = tmp_path / "run.mcap"
    records, durable = write_run(path, 6)
    data = bytearray(path.read_bytes())
    middle = (durable[2] + durable[3]) // 2  # inside episode 3's chunk
    data[middle] ^= 0xFF
    path.write_bytes(bytes(data))
    log = read_log(path)
    assert [e.episode for e in log.episodes] == [0, 1, 2, 4, 5]
    assert log.recovery.lost_chunks == 1 and log.recovery.damaged
    assert "damaged chunk" in log.recovery.summary()


def test_garbage_and_missing_files_give_clear_reports(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(3000))
    log = read_log(junk)
    assert log.episodes == [] and log.recovery.damaged
    assert "magic" in log.recovery.summary()
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert read_log(tmp_path / "empty.mcap").recovery.complete_episodes == 0
    with pytest.raises(LogError, match="does not exist"):
        read_log(tmp_path / "missing.mcap")


def test_killed_writer_keeps_every_ended_episode(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import os, signal, numpy as np
        sys_path = {str(Path(__file__).parent)!r}
        import sys; sys.path.insert(0, sys_path)
        from test_episode_log import make_episode
        from morl_interfaces import topics as m
        from morl_control.log import EpisodeLogWriter
        rng = np.random.default_rng(0)
        log = EpisodeLogWriter({str(path)!r})
        for e in range(5):
            log.write_episode(make_episode(e, rng))
        log.write(m.OBSERVATION, {{"episode": 5, "stage": 0, "punch_force_N": 0, "blank_infeed_mm": 0,
                                   "bh_offset_mm": 0, "bhf_applied_kN": 10}}, 10)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -9, proc.stderr
    log = read_log(path)
    assert [e.episode for e in log.episodes] == [0, 1, 2, 3, 4]
    assert not log.recovery.finished and log.recovery.damaged
    assert "NOT finished" in log.recovery.summary()
