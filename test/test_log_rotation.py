"""Rotated runs: merging the parts of one run (pure, over LogContents), finding them on disk, and
``morl-replay --join``; rotation in the live agent over DDS, and a restart after a kill mid-part."""
from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pytest
from test_episode_log import assert_same_episode, make_episode

from morl_control.log import (
    PART_METADATA,
    EpisodeLogWriter,
    LogError,
    find_parts,
    merge_logs,
    part_info,
    part_path,
    read_log,
    read_run,
)
from morl_control.log.analysis import EpisodeTable, summaries_to_dict, task_summaries
from morl_control.log.replay import main as replay_main

WEIGHTS = [(9.0, 1.0)] * 25 + [(1.0, 9.0)] * 25 + [(5.0, 5.0)] * 20  # 70 episodes, 3 tasks


def records(n: int = 70, seed: int = 3):
    rng = np.random.default_rng(seed)
    return [make_episode(e, rng, weights=WEIGHTS[e]) for e in range(n)]


def write_rotated(first: Path, episodes, every: int) -> list[Path]:
    """Writes ``episodes`` the way the rotating agent does: a part per ``every`` episodes, each with
    its part metadata and the weights in force re-logged at its top."""
    paths = []
    for index, start in enumerate(range(0, len(episodes), every)):
        path = part_path(first, index)
        part = {"run": first.name, "part_index": index}
        chunk = episodes[start:start + every]
        if index:
            w = tuple(float(x) for x in episodes[start - 1].weights)
            part.update(previous_part=paths[-1].name, first_episode=start, carried_effective_episode=start,
                        carried_w_infeed=w[0], carried_w_thickness=w[1])
        with EpisodeLogWriter(path, metadata={PART_METADATA: part}, fsync=False) as log:
            if index:
                log.write_weights_change(w, start, stamp_ns=1_000_000 * start + 1)
            for record in chunk:
                log.write_episode(record, stamp_ns=1_000_000 * (record.episode + 1))
        paths.append(path)
    return paths


def write_single(path: Path, episodes) -> None:
    with EpisodeLogWriter(path, fsync=False) as log:
        for record in episodes:
            log.write_episode(record, stamp_ns=1_000_000 * (record.episode + 1))


def test_merged_parts_equal_the_one_file_run(tmp_path):
    episodes = records()
    paths = write_rotated(tmp_path / "run.mcap", episodes, every=20)
    assert [p.name for p in paths] == ["run.mcap", "run.part001.mcap", "run.part002.mcap", "run.part003.mcap"]
    write_single(tmp_path / "single.mcap", episodes)
    single = read_log(tmp_path / "single.mcap")
    merged = merge_logs([read_log(p) for p in paths])

    assert [r.episode for r in merged.episodes] == list(range(70))
    for got, want in zip(merged.episodes, episodes, strict=False):
        assert_same_episode(got, want)
    # The weights re-logged at the top of each part are not new tasks: same changes as one file.
    assert [(c.effective_episode, c.weights) for c in merged.weights_changes] == \
        [(c.effective_episode, c.weights) for c in single.weights_changes] == [(0, (9.0, 1.0)), (25, (1.0, 9.0)),
                                                                                (50, (5.0, 5.0))]
    assert summaries_to_dict(task_summaries(EpisodeTable.from_log(merged), 10)) == \
        summaries_to_dict(task_summaries(EpisodeTable.from_log(single), 10))
    assert merged.recovery.finished and not merged.recovery.damaged and merged.recovery.complete_episodes == 70
    assert [r.complete_episodes for r in merged.part_recoveries] == [20, 20, 20, 10]
    assert merged.path == str(paths[0]) and merged.metadata["morl_control.joined"]["3"] == str(paths[3])
    # Each part reads on its own, with the weights in force.
    part2 = read_log(paths[2])
    assert part2.episodes[0].episode == 40 and tuple(part2.episodes[0].weights) == (1.0, 9.0)


def test_a_real_task_change_at_a_part_boundary_is_kept(tmp_path):
    episodes = records(40)
    for record in episodes[20:]:
        record.weights = np.array([2.0, 8.0])
    paths = write_rotated(tmp_path / "run.mcap", episodes, every=20)  # carried (9, 1), then (2, 8) at 20
    merged = merge_logs([read_log(p) for p in paths])
    assert [(c.effective_episode, c.weights) for c in merged.weights_changes] == [(0, (9.0, 1.0)), (20, (2.0, 8.0))]
    assert set(EpisodeTable.from_log(merged).task.tolist()) == {0, 1}


def test_discards_duplicates_and_damage_are_merged_and_reported(tmp_path):
    episodes = records(30)
    paths = write_rotated(tmp_path / "run.mcap", episodes, every=10)
    with EpisodeLogWriter(tmp_path / "extra.mcap", metadata={PART_METADATA: {"run": "other.mcap", "part_index": 0}},
                          fsync=False) as log:
        log.write_episode(episodes[5], stamp_ns=10**9)  # episode 5 again
        log.mark_discarded(12, "incomplete")  # discards an episode that is complete in part 1
    data = paths[2].read_bytes()
    paths[2].write_bytes(data[:len(data) // 2])  # part 2 cut: killed writer
    parts = [read_log(p) for p in paths] + [read_log(tmp_path / "extra.mcap")]
    merged = merge_logs(parts)
    ids = [r.episode for r in merged.episodes]
    assert 12 not in ids and 12 in merged.discarded and ids.count(5) == 1
    assert ids == sorted(ids) and set(ids) <= set(range(30))
    assert merged.recovery.complete_episodes == len(ids) == sum(r.complete_episodes for r in merged.part_recoveries) - 2
    assert not merged.recovery.finished and merged.recovery.damaged
    assert merged.recovery.incomplete_episodes == parts[2].recovery.incomplete_episodes
    text = "\n".join(merged.recovery.problems)
    assert "different runs" in text and "more than one file" in text
    with pytest.raises(LogError, match="at least one"):
        merge_logs([])


def test_find_parts_orders_by_index_and_rejects_bad_starts(tmp_path):
    first = tmp_path / "run.mcap"
    for index in (0, 2, 10, 1):
        part_path(first, index).write_bytes(b"x")
    (tmp_path / "run.1.mcap").write_bytes(b"x")  # a restarted run's own file, not a part
    assert [p.name for p in find_parts(first)] == ["run.mcap", "run.part001.mcap", "run.part002.mcap",
                                                   "run.part010.mcap"]
    with pytest.raises(LogError, match="later part"):
        find_parts(tmp_path / "run.part002.mcap")
    with pytest.raises(LogError, match="does not exist"):
        find_parts(tmp_path / "missing.mcap")
    with pytest.raises(LogError, match="part index"):
        part_path(first, -1)


def test_replay_join_finds_the_parts_and_reports_per_file_and_total(tmp_path, capsys):
    episodes = records()
    write_rotated(tmp_path / "run.mcap", episodes, every=20)
    write_single(tmp_path / "single.mcap", episodes)
    joined, single = tmp_path / "joined.json", tmp_path / "single.json"
    assert replay_main(["--join", str(tmp_path / "run.mcap"), "--no-figures", "--bin", "10",
                        "--summary-json", str(joined)]) == 0
    out = capsys.readouterr().out
    assert out.count(", finished cleanly;") == 4
    assert "in total (4 files): 70 complete episodes, all finished cleanly" in out
    assert replay_main([str(tmp_path / "single.mcap"), "--no-figures", "--bin", "10",
                        "--summary-json", str(single)]) == 0
    got = json.loads(joined.read_text())[str(tmp_path / "run.mcap")]
    want = json.loads(single.read_text())[str(tmp_path / "single.mcap")]
    assert got["tasks"] == want["tasks"] and got["recovered_episodes"] == 70
    assert [f["recovered_episodes"] for f in got["files"]] == [20, 20, 20, 10]
    # Listing the parts explicitly reads each once.
    assert read_run([tmp_path / "run.mcap", tmp_path / "run.part002.mcap"]).recovery.complete_episodes == 70
    assert replay_main(["--join", str(tmp_path / "run.part001.mcap"), str(tmp_path / "nope.mcap"),
                        "--no-figures"]) == 1
    assert "does not exist" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ over DDS
def test_agent_rotates_its_log_over_dds_and_every_episode_is_in_one_part(ros_node, spawn, tmp_path):
    from test_ros_system import Watcher, agent_command, press_command

    watcher = Watcher(ros_node)
    agent = spawn("agent", agent_command(tmp_path, "log_rotate_episodes:=20", "weights_discovery_s:=0.3",
                                         "lbfgs.max_iter:=10"))
    press = spawn("press", press_command(70))
    assert ros_node.spin_until(lambda: not press.alive() and watcher.episode_count() >= 70, 120), \
        agent.output()[-3000:]
    assert press.wait(5) == 0
    assert agent.stop(signal.SIGINT) == 0, agent.output()[-3000:]

    parts = find_parts(tmp_path / "run.mcap")
    assert [p.name for p in parts] == ["run.mcap", "run.part001.mcap", "run.part002.mcap", "run.part003.mcap"]
    contents = [read_log(p) for p in parts]
    for index, part in enumerate(contents):
        assert part.recovery.finished and not part.recovery.damaged, part.recovery.summary()
        assert part_info(part)["run"] == "run.mcap" and part_info(part)["part_index"] == index
        assert all(np.isfinite(r.weights).all() for r in part.episodes)  # self-contained
    ids = [r.episode for part in contents for r in part.episodes]
    assert sorted(ids) == list(range(70)), "every episode exactly once across the parts"
    assert [len(part.episodes) for part in contents[:3]] == [20, 20, 20]
    assert agent.output().count("log rotated after 20 episodes") == 3

    merged = merge_logs(contents)
    assert [(c.effective_episode, c.weights) for c in merged.weights_changes] == [(0, (5.0, 5.0))]
    # Same summary as one file holding the same episodes.
    write_single(tmp_path / "single.mcap", merged.episodes)
    single = read_log(tmp_path / "single.mcap")
    assert summaries_to_dict(task_summaries(EpisodeTable.from_log(merged), 10)) == \
        summaries_to_dict(task_summaries(EpisodeTable.from_log(single), 10))
    from morl_control.learning.checkpoint import load_checkpoint

    _, extra = load_checkpoint(tmp_path / "agent.pt")
    assert Path(extra["log_path"]).name == "run.part003.mcap"


def test_restart_after_a_kill_mid_part_recovers_the_open_parts_episodes(ros_node, spawn, tmp_path):
    from test_faults import assert_memory_matches_logs
    from test_ros_system import Watcher, agent_command, press_command

    from morl_control.learning.checkpoint import load_checkpoint

    watcher = Watcher(ros_node)
    # Rotation every 20, kill at >= 30: the open part (episodes 20-39) leaves a margin of 10 episodes
    # for the kill to land in, however late the watcher sees the count on a loaded machine.
    settings = ("log_rotate_episodes:=20", "checkpoint_period:=1000", "weights_discovery_s:=0.3",
                "lbfgs.max_iter:=10", "retrain_every:=50")
    agent = spawn("agent1", agent_command(tmp_path, *settings, log="a.mcap"))
    press = spawn("press", press_command(0))
    assert ros_node.spin_until(lambda: watcher.episode_count() >= 30, 60), agent.output()[-2000:]
    agent.kill()  # SIGKILL inside a later part: the checkpoint (written at the rotation) predates its episodes
    _, extra = load_checkpoint(tmp_path / "agent.pt")
    # part 1 unless a loaded machine let the agent rotate again before the kill landed
    open_name = Path(extra["log_path"]).name
    assert open_name in {part_path(tmp_path / "a.mcap", i).name for i in range(1, 10)}, open_name
    open_part = read_log(tmp_path / open_name)
    assert not open_part.recovery.finished and len(open_part.episodes) >= 1

    agent = spawn("agent2", agent_command(tmp_path, *settings, log="a.mcap"))
    assert agent.wait_for_output("recovered", 30), agent.output()[-2000:]
    assert f"recovered {len(open_part.episodes)} episodes from" in agent.output()
    assert ros_node.spin_until(lambda: ros_node.count_publishers("morl/status") >= 1, 30)
    seen = watcher.episode_count()
    assert ros_node.spin_until(lambda: watcher.episode_count() >= seen + 5, 60), agent.output()[-2000:]
    assert press.stop() == 0
    assert agent.stop() == 0
    logs = find_parts(tmp_path / "a.mcap") + find_parts(tmp_path / "a.1.mcap")
    assert_memory_matches_logs(tmp_path / "agent.pt", logs)
    assert (tmp_path / f"{open_name}.unfinished").exists(), "the killed part is kept beside its finished copy"
    assert_standard_readers_open(tmp_path)


def assert_standard_readers_open(folder: Path) -> None:
    """Every .mcap of the folder opens in rosbags' AnyReader and in mcap's default (seeking) reader."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    files = sorted(folder.glob("*.mcap"))
    assert files
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None, path
            assert sum(1 for _ in reader.iter_messages()) > 0, path
        with AnyReader([path]) as bag:
            assert any(c.topic.startswith("/") for c in bag.connections), path
            assert sum(1 for _ in bag.messages()) > 0, path
