"""Faults over real DDS, press and agent as separate processes: kills, restarts, a silent press, a
silent agent, signals at awkward moments, a killed log writer. Each test asserts what is kept: every
completed episode once in memory and in the logs, the interrupted ones discarded and marked."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from std_msgs.msg import Float64MultiArray
from test_ros_system import Watcher, agent_command, press_command

from morl_control.learning.checkpoint import load_checkpoint
from morl_control.log import read_log
from morl_interfaces.ros_io import from_msg, qos_for
from morl_interfaces.topics import OBSERVATION

REPO = Path(__file__).resolve().parents[1]
FAST = ("lbfgs.max_iter:=10", "weights_discovery_s:=0.3")


def learned_dataset(checkpoint: Path):
    learner, extra = load_checkpoint(checkpoint)
    obs, actions, rewards = learner.dataset(0)
    return learner, extra, obs, actions, rewards


def applied_actions(observations: np.ndarray) -> np.ndarray:
    """Action index of the BHF the press reports as applied in rows 1..5."""
    return np.rint(observations[:, 1:, 3] / 20.0).astype(int) - 1


def assert_memory_matches_logs(checkpoint: Path, logs: list[Path]) -> list[int]:
    """Every complete, undiscarded episode of the logs is in D exactly once, in id order, with the
    applied actions; returns the learned ids."""
    contents = [read_log(path) for path in logs]
    ids = [r.episode for c in contents for r in c.episodes]
    assert len(ids) == len(set(ids)), f"an episode is complete in two logs: {sorted(ids)}"
    records = sorted((r for c in contents for r in c.episodes), key=lambda r: r.episode)
    _, _, obs, actions, rewards = learned_dataset(checkpoint)
    assert len(obs) == len(records), (len(obs), [r.episode for r in records])
    np.testing.assert_array_equal(obs, np.array([r.observations for r in records]).reshape(-1, 6, 4))
    np.testing.assert_array_equal(rewards, np.array([r.reward for r in records]).reshape(-1, 2))
    np.testing.assert_array_equal(actions, applied_actions(obs))
    return [r.episode for r in records]


def test_agent_sigkill_mid_episode_restart_keeps_every_completed_episode_once(ros_node, spawn, tmp_path):
    watcher = Watcher(ros_node)
    settings = (*FAST, "retrain_every:=15", "checkpoint_period:=10")
    agent = spawn("agent1", agent_command(tmp_path, *settings, log="a.mcap"))
    press = spawn("press", press_command(0))
    assert ros_node.spin_until(lambda: watcher.episode_count() >= 25, 60), agent.output()[-2000:]
    agent.kill()  # SIGKILL: no log footer, checkpoint up to 10 episodes old
    killed_at = watcher.episode_count()

    before = read_log(tmp_path / "a.mcap")
    assert not before.recovery.finished
    interrupted = [e for e in before.recovery.incomplete_episodes if e > max(r.episode for r in before.episodes)]
    watcher.status.clear()
    agent = spawn("agent2", agent_command(tmp_path, *settings, log="b.mcap"))
    assert agent.wait_for_output("recovered", 30), agent.output()
    assert ros_node.spin_until(lambda: watcher.episode_count() >= killed_at + 20, 60), agent.output()[-3000:]
    assert press.stop(signal.SIGINT) == 0
    assert agent.stop(signal.SIGTERM) == 0, agent.output()[-3000:]

    after = read_log(tmp_path / "b.mcap")
    assert after.recovery.finished
    for episode in interrupted:  # discarded and marked in the new log, never learned
        assert episode in after.discarded and "interrupted" in after.discarded[episode]
    learned = assert_memory_matches_logs(tmp_path / "agent.pt", [tmp_path / "a.mcap", tmp_path / "b.mcap"])
    assert not set(learned) & set(after.discarded)
    # Nothing completed was lost: the only ids missing from the learned range are discarded ones.
    missing = set(range(max(learned) + 1)) - set(learned)
    assert missing <= set(after.discarded), (missing, after.discarded)
    assert after.retrain_events, "learning continues after the restart"


def test_press_killed_mid_episode_agent_times_out_and_resumes_with_the_next(ros_node, spawn, tmp_path):
    watcher = Watcher(ros_node)
    agent = spawn("agent", agent_command(tmp_path, *FAST, "episode_timeout_s:=1.5"))
    press = spawn("press1", press_command(0))
    observations = []
    ros_node.create_subscription(Float64MultiArray, OBSERVATION.name,
                                 lambda m: observations.append(from_msg(OBSERVATION, m)), qos_for(OBSERVATION))
    assert ros_node.spin_until(lambda: len(watcher.results) >= 10, 60), agent.output()[-2000:]
    while True:  # freeze the press; kill it once it is inside an episode (not between two)
        os.kill(press.pid, signal.SIGSTOP)
        ros_node.spin_until(lambda: False, 0.3)  # what it sent arrives
        if observations[-1]["stage"] < 5:
            break
        os.kill(press.pid, signal.SIGCONT)
        ros_node.spin_until(lambda: False, 0.05)
    press.kill()
    last_result = max(r["episode"] for r in watcher.results)
    assert agent.wait_for_output("timed out", 15), agent.output()[-2000:]
    learned_before = watcher.episode_count()
    press = spawn("press2", press_command(10, f"first_episode:={last_result + 2}"))
    assert press.wait(60) == 0, press.output()[-2000:]
    assert ros_node.spin_until(lambda: watcher.episode_count() >= learned_before + 10, 20), agent.output()[-2000:]
    assert agent.stop() == 0

    log = read_log(tmp_path / "run.mcap")
    # The episode the press died in (and one whose result died with it, when that happens) is
    # discarded with the reason; every other episode is learned once.
    assert log.discarded and all("timed out" in reason for reason in log.discarded.values()), log.discarded
    assert set(log.discarded) <= {last_result, last_result + 1}
    assert not log.recovery.incomplete_episodes  # nothing unfinished is left unmarked
    ids = assert_memory_matches_logs(tmp_path / "agent.pt", [tmp_path / "run.mcap"])
    assert set(range(last_result + 2, last_result + 12)) <= set(ids)  # resumed with the next episode
    assert set(range(last_result + 2)) - set(ids) == set(log.discarded)


def test_timed_press_with_a_silent_agent_holds_safe_bhf_and_the_agent_learns_the_applied_force(
        ros_node, spawn, tmp_path):
    watcher = Watcher(ros_node)
    agent = spawn("agent", agent_command(tmp_path, *FAST))
    press = spawn("press", press_command(14, "mode:=timed", "period_s:=0.12", "safe_bhf_kN:=80.0"))
    assert ros_node.spin_until(lambda: len(watcher.results) >= 3, 60), press.output()[-2000:]
    for _ in range(3):  # the agent goes silent for several stages, three times
        os.kill(agent.pid, signal.SIGSTOP)
        time.sleep(0.5)
        os.kill(agent.pid, signal.SIGCONT)
        ros_node.spin_until(lambda: False, 1.0)
    # Spun while the press runs: results left queued meanwhile could overflow the subscription's depth.
    assert ros_node.spin_until(lambda: len(watcher.results) >= 14, 60), press.output()[-2000:]
    assert press.wait(60) == 0, press.output()[-2000:]
    assert agent.stop() == 0, agent.output()[-2000:]
    assert "holding safe BHF 80" in press.output()
    assert any(r["deadline_missed"] for r in watcher.results)

    log = read_log(tmp_path / "run.mcap")
    learned = assert_memory_matches_logs(tmp_path / "agent.pt", [tmp_path / "run.mcap"])  # D = applied
    missed = [r for r in log.episodes if r.deadline_missed]
    assert missed and all(r.episode in learned for r in missed)
    for record in missed:  # the press's flag and the applied 80 kN agree with the log
        assert 80.0 in record.observations[1:, 3]


def test_sigint_and_sigterm_at_any_moment_finish_the_log_and_the_checkpoint(ros_node, spawn, tmp_path):
    watcher = Watcher(ros_node)
    press = spawn("press", press_command(0))
    logs = []
    # (moment, signal): during the weights discovery window, mid-run, while a retrain runs.
    for index, (moment, sig) in enumerate((("discovery", signal.SIGTERM), ("running", signal.SIGINT),
                                           ("retraining", signal.SIGTERM))):
        name = f"run{index}.mcap"
        overrides = ["lbfgs.max_iter:=200", "retrain_every:=4", "weights_discovery_s:=2.0"]
        agent = spawn(f"agent{index}", agent_command(tmp_path, *overrides, log=name))
        if moment == "discovery":
            assert agent.wait_for_output("agent ready", 30), agent.output()
        else:
            start = watcher.episode_count()
            assert ros_node.spin_until(lambda start=start: watcher.episode_count() >= start + 6, 60), \
                agent.output()[-2000:]
            if moment == "retraining":
                assert ros_node.spin_until(lambda: watcher.status[-1]["retrain_count"] >= 1, 30)
                ros_node.spin_until(lambda: watcher.episode_count() % 4 == 0, 10)  # a retrain just started
        assert agent.stop(sig) == 0, f"{moment}: {agent.output()[-2000:]}"
        log = read_log(tmp_path / name)
        assert log.recovery.finished and not log.recovery.damaged, log.recovery.summary()
        logs.append(tmp_path / name)
        assert_memory_matches_logs(tmp_path / "agent.pt", logs)
    assert press.stop(signal.SIGTERM) == 0
    assert "press done" in press.output()


def test_killed_writer_replay_recovers_complete_episodes_and_damaged_files_get_a_report(
        ros_node, spawn, tmp_path):
    watcher = Watcher(ros_node)
    agent = spawn("agent", agent_command(tmp_path, *FAST))
    press = spawn("press", press_command(0))
    assert ros_node.spin_until(lambda: watcher.episode_count() >= 12, 60), agent.output()[-2000:]
    agent.kill()
    learned = watcher.episode_count()  # each one ended its chunk before its status went out
    press.kill()
    log_path = tmp_path / "run.mcap"
    data = log_path.read_bytes()
    completed = read_log(log_path).episodes
    assert len(completed) >= learned
    variants = {"truncated.mcap": data[: len(data) * 2 // 3],
                "corrupted.mcap": data[:len(data) // 2] + bytes(64) + data[len(data) // 2 + 64:],
                "garbage.mcap": os.urandom(4096), "empty.mcap": b""}
    for name, content in variants.items():
        (tmp_path / name).write_bytes(content)
    names = ["run.mcap", *variants]
    replay = subprocess.run([sys.executable, "-m", "morl_control.log.replay", *names, "--no-figures"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=120)
    output = replay.stdout + replay.stderr
    assert "Traceback" not in output, output
    assert replay.returncode == 1  # garbage and empty files hold no episode: said, not raised
    assert f"NOT finished (writer killed or file cut off); {len(completed)} complete episodes recovered" in output
    assert "corrupted.mcap: " in output and "truncated.mcap: " in output  # a report for each file
    assert "does not start with the MCAP magic" in output
    for name in ("truncated.mcap", "corrupted.mcap"):
        recovered = read_log(tmp_path / name).episodes
        assert 0 < len(recovered) <= len(completed) - (name == "truncated.mcap")
        originals = {r.episode: r for r in completed}
        for record in recovered:  # what is recovered is exactly what was recorded
            np.testing.assert_array_equal(record.observations, originals[record.episode].observations)
            np.testing.assert_array_equal(record.reward, originals[record.episode].reward)
