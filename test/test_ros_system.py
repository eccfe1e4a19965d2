"""Press and agent as separate processes over real DDS: episodes, reconfiguration, log, resume."""
import signal
from pathlib import Path

import numpy as np
import pytest
from std_msgs.msg import Float64MultiArray

from morl_control.log import read_log
from morl_interfaces.ros_io import from_msg, qos_for, to_msg
from morl_interfaces.topics import ACTIVE_WEIGHTS, EPISODE_RESULT, STATUS, WEIGHTS

from conftest import python_module_command, wait_for_subscribers

REPO = Path(__file__).resolve().parents[1]


def agent_command(tmp_path: Path, *overrides: str, log: str = "run.mcap") -> list[str]:
    args = ["--ros-args", "--params-file", str(REPO / "config" / "agent.yaml"),
            "-p", f"log_path:={tmp_path / log}", "-p", f"checkpoint_path:={tmp_path / 'agent.pt'}",
            "-p", "lbfgs.max_iter:=30"]
    for override in overrides:
        args += ["-p", override]
    return python_module_command("morl_control.ros.agent_node", *args)


def press_command(episodes: int, *overrides: str) -> list[str]:
    args = ["--ros-args", "--params-file", str(REPO / "config" / "press.yaml"), "-p", f"episodes:={episodes}"]
    for override in overrides:
        args += ["-p", override]
    return python_module_command("sim_node.node", *args)


class Watcher:
    """Results, active weights and status seen by the test process."""

    def __init__(self, node):
        self.results, self.active, self.status = [], [], []
        node.create_subscription(Float64MultiArray, EPISODE_RESULT.name,
                                 lambda m: self.results.append(from_msg(EPISODE_RESULT, m)), qos_for(EPISODE_RESULT))
        node.create_subscription(Float64MultiArray, ACTIVE_WEIGHTS.name,
                                 lambda m: self.active.append(from_msg(ACTIVE_WEIGHTS, m)), qos_for(ACTIVE_WEIGHTS))
        node.create_subscription(Float64MultiArray, STATUS.name,
                                 lambda m: self.status.append(from_msg(STATUS, m)), qos_for(STATUS))

    def episode_count(self) -> int:
        return self.status[-1]["episode_count"] if self.status else 0


def test_120_episodes_with_a_weight_change_are_logged_once_each(ros_node, spawn, tmp_path):
    watcher = Watcher(ros_node)
    weights_pub = ros_node.create_publisher(Float64MultiArray, WEIGHTS.name, qos_for(WEIGHTS))
    agent = spawn("agent", agent_command(tmp_path, "w_infeed:=9.0", "w_thickness:=1.0"))
    press = spawn("press", press_command(120))
    wait_for_subscribers(ros_node, weights_pub, timeout=30)
    assert ros_node.spin_until(lambda: len(watcher.results) >= 60, 90), press.output()[-2000:]
    weights_pub.publish(to_msg(WEIGHTS, {"w_infeed": 3.0, "w_thickness": 7.0}))
    assert ros_node.spin_until(lambda: not press.alive() and watcher.episode_count() >= 120, 120), \
        agent.output()[-3000:]
    assert press.wait(5) == 0
    assert agent.stop(signal.SIGINT) == 0, agent.output()[-3000:]

    log = read_log(tmp_path / "run.mcap")
    assert log.recovery.finished and not log.recovery.damaged, log.recovery.summary()
    ids = [record.episode for record in log.episodes]
    assert sorted(ids) == list(range(120))
    for record in log.episodes:
        assert record.observations.shape == (6, 4) and np.isfinite(record.observations).all()
        assert np.isin(record.bhf_kN, np.arange(20, 141, 20)).all()
    changes = sorted(log.weights_changes, key=lambda c: c.effective_episode)
    assert [c.weights for c in changes] == [(9.0, 1.0), (3.0, 7.0)]
    switch = changes[1].effective_episode
    assert 60 <= switch < 120  # published after result 59: episode 60 is the first boundary it can take
    for record in log.episodes:  # whole episodes under one set of weights
        expected = (9.0, 1.0) if record.episode < switch else (3.0, 7.0)
        assert tuple(record.weights) == expected, record.episode
    assert watcher.active[-1]["effective_episode"] == switch
    assert log.retrain_events, "retraining every 50 episodes must show in the log"

    # The independent reader decodes every message.
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    commands = 0
    with Reader(tmp_path / "run.mcap") as reader:
        for connection, _, raw in reader.messages():
            message = typestore.deserialize_cdr(raw, connection.msgtype)
            commands += connection.topic == "/press/bhf_command"  # absolute, as rosbag2 records it
            assert len(message.layout.dim) == len(message.data)
    assert commands == 120 * 5


def test_late_agent_gets_latched_weights_and_invalid_input_is_rejected(ros_node, spawn, tmp_path):
    watcher = Watcher(ros_node)
    weights_pub = ros_node.create_publisher(Float64MultiArray, WEIGHTS.name, qos_for(WEIGHTS))
    weights_pub.publish(to_msg(WEIGHTS, {"w_infeed": 2.0, "w_thickness": 8.0}))  # before any agent exists
    # The discovery window ends once the latched sample is in; a long bound costs nothing when it arrives.
    agent = spawn("agent", agent_command(tmp_path, "w_infeed:=5.0", "w_thickness:=5.0", "weights_discovery_s:=20.0"))
    press = spawn("press", press_command(0))
    assert ros_node.spin_until(lambda: len(watcher.active) >= 1, 60), agent.output()[-2000:]
    assert watcher.active[0]["w_infeed"] == 2.0 and watcher.active[0]["w_thickness"] == 8.0
    assert watcher.active[0]["effective_episode"] == 0

    bad = to_msg(WEIGHTS, {"w_infeed": -1.0, "w_thickness": 8.0})
    weights_pub.publish(bad)
    from morl_interfaces.topics import BHF_COMMAND
    command_pub = ros_node.create_publisher(Float64MultiArray, BHF_COMMAND.name, qos_for(BHF_COMMAND))
    wait_for_subscribers(ros_node, command_pub)
    command_pub.publish(to_msg(BHF_COMMAND, {"episode": 10**6, "stage": 0, "bhf_kN": 40.0}))
    assert agent.wait_for_output("rejected weights", 20), agent.output()[-2000:]
    # Before the agent's first command pairs, the wrong id is rejected; after it, the unpaired publisher is.
    assert ros_node.spin_until(lambda: "rejected command" in press.output()
                               or "rejecting commands from" in press.output(), 20), press.output()[-2000:]
    seen = len(watcher.results)
    assert ros_node.spin_until(lambda: len(watcher.results) >= seen + 5, 30), "the nodes must keep running"
    assert agent.alive() and press.alive()
    assert watcher.active[-1]["w_infeed"] == 2.0  # the invalid weights never took effect
    assert press.stop() == 0
    assert agent.stop() == 0


def test_press_rejects_off_grid_force_and_holds_safe_bhf_on_deadline_miss(ros_node, spawn):
    from morl_interfaces.topics import BHF_COMMAND, OBSERVATION

    observations = []
    ros_node.create_subscription(Float64MultiArray, OBSERVATION.name,
                                 lambda m: observations.append(from_msg(OBSERVATION, m)), qos_for(OBSERVATION))
    results = []
    ros_node.create_subscription(Float64MultiArray, EPISODE_RESULT.name,
                                 lambda m: results.append(from_msg(EPISODE_RESULT, m)), qos_for(EPISODE_RESULT))
    command_pub = ros_node.create_publisher(Float64MultiArray, BHF_COMMAND.name, qos_for(BHF_COMMAND))
    press = spawn("press", press_command(1, "mode:=timed", "period_s:=0.5", "safe_bhf_kN:=80.0"))
    assert ros_node.spin_until(lambda: len(observations) >= 1, 30), press.output()
    command_pub.publish(to_msg(BHF_COMMAND, {"episode": 0, "stage": 0, "bhf_kN": 55.0}))  # off the grid
    # Stage 0 misses its deadline; answer stages 1..4 correctly.
    answered = set()

    def answer() -> bool:
        for obs in observations:
            if 1 <= obs["stage"] <= 4 and obs["stage"] not in answered:
                answered.add(obs["stage"])
                command_pub.publish(to_msg(BHF_COMMAND, {"episode": 0, "stage": obs["stage"], "bhf_kN": 120.0}))
        return bool(results)

    assert ros_node.spin_until(answer, 30), press.output()
    assert "is not one of the levels" in press.output()
    stage1 = next(o for o in observations if o["stage"] == 1)
    stage5 = next(o for o in observations if o["stage"] == 5)
    assert stage1["bhf_applied_kN"] == 80.0 and stage5["bhf_applied_kN"] == 120.0
    assert results[0]["deadline_missed"] == 1
    assert press.wait(10) == 0


def test_restarted_agent_resumes_memory_and_episode_count(ros_node, spawn, tmp_path):
    watcher = Watcher(ros_node)
    # The first run retrains in the worker process (the non-default mode), the resumed one in a thread.
    agent = spawn("agent1", agent_command(tmp_path, "retrain_every:=20", "retrain_mode:=process", log="first.mcap"))
    press = spawn("press1", press_command(30))
    assert ros_node.spin_until(lambda: not press.alive() and watcher.episode_count() >= 30, 90), agent.output()
    assert agent.stop(signal.SIGTERM) == 0, agent.output()[-2000:]
    assert (tmp_path / "agent.pt").is_file()
    watcher.status.clear()
    agent = spawn("agent2", agent_command(tmp_path, "retrain_every:=20", log="second.mcap"))
    assert agent.wait_for_output("resumed from", 30), agent.output()
    # morl/status is volatile: match the new agent's publisher before its 5 episodes (0.1 s) run.
    assert ros_node.spin_until(lambda: ros_node.count_publishers(STATUS.name) >= 1, 30)
    press = spawn("press2", press_command(5, "first_episode:=30"))
    assert ros_node.spin_until(lambda: watcher.episode_count() >= 35, 60), agent.output()[-2000:]
    assert watcher.status[-1]["sample_episodes"] == 35
    assert press.wait(10) == 0
    assert agent.stop() == 0
    assert sorted(r.episode for r in read_log(tmp_path / "second.mcap").episodes) == list(range(30, 35))


def test_press_on_the_fe_backend_serves_real_fe_episodes_and_fails_unsolved_ones(ros_node, spawn, tmp_path):
    """backend: fem over DDS: a committed CalculiX run comes back as the press's observations and
    reward; a schedule whose solve fails (a stand-in ccx that errors) is a failed episode."""
    import yaml

    from morl_interfaces.topics import BHF_COMMAND, OBSERVATION
    from sim_node import fem

    from conftest import seed_fem_cache

    _, row = seed_fem_cache(tmp_path / "cache", "const3_mu0.028")
    failing_ccx = tmp_path / "ccx_fails"
    failing_ccx.write_text('#!/bin/sh\necho " *ERROR: too many cutbacks"\nexit 201\n')
    failing_ccx.chmod(0o755)
    overrides = yaml.safe_load((REPO / "data" / "fe" / "cax8" / "fem.yaml").read_text())
    overrides["fem"]["solver"]["executable"] = str(failing_ccx)
    (tmp_path / "fem.yaml").write_text(yaml.safe_dump(overrides))
    observations, results = [], []
    ros_node.create_subscription(Float64MultiArray, OBSERVATION.name,
                                 lambda m: observations.append(from_msg(OBSERVATION, m)), qos_for(OBSERVATION))
    ros_node.create_subscription(Float64MultiArray, EPISODE_RESULT.name,
                                 lambda m: results.append(from_msg(EPISODE_RESULT, m)), qos_for(EPISODE_RESULT))
    command_pub = ros_node.create_publisher(Float64MultiArray, BHF_COMMAND.name, qos_for(BHF_COMMAND))
    press = spawn("press", press_command(
        2, "backend:=fem", f"fem_config_path:={tmp_path / 'fem.yaml'}", f"fem_cache_dir:={tmp_path / 'cache'}",
        "process.friction.step:=0.028", "process.friction.n_levels:=1",  # every episode at mu = 0.028
        "process.noise.punch_force_fraction:=0.0", "process.noise.blank_infeed_fraction:=0.0",
        "process.noise.bh_offset_fraction:=0.0"))
    schedules = {0: row["actions"], 1: [6] * 5}  # episode 1: 140 kN is not cached, its solve fails
    answered = 0

    def answer() -> bool:
        # Every observation is answered, re-sent ones too: a command published before DDS matched the
        # press's subscription is lost, and the press re-sends the observation until one arrives.
        nonlocal answered
        for obs in observations[answered:]:
            if obs["stage"] < 5:
                bhf = fem.FemConfig().process.bhf_levels_kN[schedules[obs["episode"]][obs["stage"]]]
                command = {"episode": obs["episode"], "stage": obs["stage"], "bhf_kN": bhf}
                command_pub.publish(to_msg(BHF_COMMAND, command))
        answered = len(observations)
        return len(results) >= 2

    assert ros_node.spin_until(answer, 60), press.output()
    first = {o["stage"]: o for o in observations if o["episode"] == 0}
    for stage in range(1, 6):
        assert first[stage]["punch_force_N"] == pytest.approx(row[f"punch_force_N_{stage}"])
        assert first[stage]["blank_infeed_mm"] == pytest.approx(row[f"blank_infeed_mm_{stage}"])
    expected = fem.reward_vector(row["rim_draw_in_mm"], row["min_thickness_mm"], False)
    assert [results[0]["reward_infeed"], results[0]["reward_thickness"]] == pytest.approx(expected)
    assert results[0]["failed"] == 0 and results[0]["sim_rim_draw_in_mm"] == pytest.approx(row["rim_draw_in_mm"])
    assert results[1]["failed"] == 1 and results[1]["reward_infeed"] == results[1]["reward_thickness"] == 0.0
    assert "too many cutbacks" in press.output()
    assert press.wait(20) == 0
