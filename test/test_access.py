"""Who may command the press, and where a restarted press starts, over real DDS: the press as its own
process, a fake agent and an intruder as nodes in this process. The applied BHF the press reports in
its observations is the ground truth of which command it took."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Float64MultiArray, String

from morl_interfaces.description import parse_press_description
from morl_interfaces.facts import N_STAGES
from morl_interfaces.ros_io import LATCHED_QOS, from_msg, qos_for, to_msg
from morl_interfaces.topics import BHF_COMMAND, EPISODE_RESULT, OBSERVATION, PRESS_DESCRIPTION, STATUS

REPO = Path(__file__).resolve().parents[1]
LEVELS = (20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0)


def press_args(*overrides: str) -> list[str]:
    args = [sys.executable, "-m", "sim_node.node", "--ros-args", "--params-file", str(REPO / "config" / "press.yaml")]
    for override in overrides:
        args += ["-p", override]
    return args


def agent_choice(episode: int, stage: int) -> float:
    """The fake agent's BHF: never the intruder's 140 kN, different from stage to stage."""
    return LEVELS[(3 * episode + stage) % 6]


class FakeAgent:
    """Answers each observation with ``agent_choice`` after ``delay_s`` (so a racing intruder is first);
    records every observation and result it sees. ``next_episode`` publishes a latched morl/status."""

    def __init__(self, node, delay_s: float = 0.0, next_episode: int | None = None, command_qos=None):
        self.node = node
        self.delay_s = delay_s
        self.observations: dict[tuple[int, int], dict] = {}
        self.results: dict[int, dict] = {}
        self.commanded: dict[tuple[int, int], float] = {}
        self._due: list[tuple[float, dict]] = []
        self.command_pub = node.create_publisher(Float64MultiArray, BHF_COMMAND.name,
                                                 command_qos or qos_for(BHF_COMMAND))
        node.create_subscription(Float64MultiArray, OBSERVATION.name, self._on_observation, qos_for(OBSERVATION))
        node.create_subscription(Float64MultiArray, EPISODE_RESULT.name, self._on_result, qos_for(EPISODE_RESULT))
        node.create_timer(0.005, self._flush)
        if next_episode is not None:
            self.status_pub = node.create_publisher(Float64MultiArray, STATUS.name, qos_for(STATUS))
            self.status_pub.publish(to_msg(STATUS, {
                "episode_count": next_episode, "epsilon": 0.1, "sample_episodes": next_episode, "retrain_count": 0,
                "last_retrain_end_s": 0.0, "last_retrain_duration_s": 0.0, "next_episode": next_episode,
                "log_degraded": 0, "unlogged_episodes": 0}))

    def _on_observation(self, msg) -> None:
        obs = from_msg(OBSERVATION, msg)
        key = (obs["episode"], obs["stage"])
        self.observations.setdefault(key, obs)
        if obs["stage"] < N_STAGES:
            bhf = agent_choice(*key)
            self.commanded[key] = bhf
            self._due.append((time.monotonic() + self.delay_s, {"episode": key[0], "stage": key[1], "bhf_kN": bhf}))
        self._flush()

    def _flush(self) -> None:
        now = time.monotonic()
        for item in [d for d in self._due if d[0] <= now]:
            self._due.remove(item)
            self.command_pub.publish(to_msg(BHF_COMMAND, item[1]))

    def _on_result(self, msg) -> None:
        result = from_msg(EPISODE_RESULT, msg)
        self.results[result["episode"]] = result

    def applied_matches_commands(self) -> tuple[int, list]:
        """(stages checked, mismatches): the press's applied BHF against this agent's commands."""
        checked, wrong = 0, []
        for (episode, stage), obs in self.observations.items():
            if stage >= 1 and (episode, stage - 1) in self.commanded:
                checked += 1
                if obs["bhf_applied_kN"] != self.commanded[(episode, stage - 1)]:
                    wrong.append((episode, stage, obs["bhf_applied_kN"], self.commanded[(episode, stage - 1)]))
        return checked, wrong


class Intruder:
    """Races a 140 kN command for every pending stage it sees."""

    def __init__(self, node):
        self.sent = 0
        self.pub = node.create_publisher(Float64MultiArray, BHF_COMMAND.name, qos_for(BHF_COMMAND))
        node.create_subscription(Float64MultiArray, OBSERVATION.name, self._on_observation, qos_for(OBSERVATION))

    def _on_observation(self, msg) -> None:
        obs = from_msg(OBSERVATION, msg)
        if obs["stage"] < N_STAGES:
            self.pub.publish(to_msg(BHF_COMMAND, {"episode": obs["episode"], "stage": obs["stage"], "bhf_kN": 140.0}))
            self.sent += 1


@pytest.fixture
def graph(ros_context, request):
    """Nodes in this process (each its own name, so its own publishers' node in the graph) on one executor."""
    executor = SingleThreadedExecutor(context=ros_context)
    nodes = []

    def make(name: str):
        node = rclpy.create_node(name, context=ros_context)
        executor.add_node(node)
        nodes.append(node)
        return node

    def spin_until(predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            executor.spin_once(timeout_sec=0.02)
        return predicate()

    def remove(node) -> None:
        executor.remove_node(node)
        nodes.remove(node)
        node.destroy_node()

    make.spin_until = spin_until
    make.remove = remove
    yield make
    for node in list(nodes):
        remove(node)
    executor.shutdown()


def test_racing_intruder_changes_no_applied_bhf_and_is_counted(graph, spawn):
    agent = FakeAgent(graph("fake_agent"), delay_s=0.02)
    press = spawn("press", press_args("episodes:=10"))
    assert graph.spin_until(lambda: len(agent.results) >= 2, 40), press.output()[-2000:]
    intruder = Intruder(graph("intruder"))  # joins once the press is paired with the agent
    assert graph.spin_until(lambda: len(agent.results) >= 10, 60), press.output()[-2000:]
    assert press.wait(20) == 0, press.output()[-2000:]
    checked, wrong = agent.applied_matches_commands()
    assert checked >= 8 * N_STAGES and not wrong, wrong
    assert intruder.sent >= 5 * N_STAGES
    output = press.output()
    assert output.count("rejecting commands from /intruder") == 1, output[-3000:]
    assert "paired with the agent /fake_agent" in output
    assert "commands from 1 unpaired publishers" in output


def test_configured_agent_node_is_the_only_commander_from_the_first_stage(graph, spawn):
    intruder = Intruder(graph("early_intruder"))  # there first: would pair without agent_node
    agent = FakeAgent(graph("cell_agent"), delay_s=0.02)
    press = spawn("press", press_args("episodes:=4", "agent_node:=/cell_agent"))
    assert graph.spin_until(lambda: len(agent.results) >= 4, 60), press.output()[-2000:]
    assert press.wait(20) == 0, press.output()[-2000:]
    checked, wrong = agent.applied_matches_commands()
    assert checked == 4 * N_STAGES and not wrong, wrong
    assert intruder.sent >= 4 * N_STAGES
    assert "only from the configured agent_node /cell_agent" in press.output()


def test_pairing_follows_a_restarted_agent(graph, spawn):
    first = graph("agent_a")
    agent = FakeAgent(first)
    press = spawn("press", press_args("episodes:=0"))
    assert graph.spin_until(lambda: len(agent.results) >= 2, 40), press.output()[-2000:]
    graph.remove(first)  # a clean stop: its publisher leaves the graph
    restarted = FakeAgent(graph("agent_b"))
    assert graph.spin_until(lambda: len(restarted.results) >= 2, 40), press.output()[-2000:]
    checked, wrong = restarted.applied_matches_commands()
    assert checked >= N_STAGES and not wrong, wrong
    assert press.stop() == 0
    output = press.output()
    assert "paired with the agent /agent_b" in output and "left press/bhf_command" in output, output[-3000:]


def run_fake_agent(name: str) -> None:
    """A FakeAgent as its own process (a process that can be killed): prints each result's episode."""
    rclpy.init()
    node = rclpy.create_node(name)
    agent = FakeAgent(node)
    printed = set()
    while True:
        rclpy.spin_once(node, timeout_sec=0.05)
        for episode in sorted(set(agent.results) - printed):
            printed.add(episode)
            print(f"result {episode}", flush=True)


def test_pairing_follows_an_agent_restarted_after_sigkill_before_its_dds_lease_ends(spawn):
    agent = [sys.executable, "-c", f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
                                   f"import test_access; test_access.run_fake_agent('agent')"]
    first = spawn("agent1", agent)
    press = spawn("press", press_args("episodes:=0"))
    assert first.wait_for_output("result 2", 40), press.output()[-2000:]
    first.kill()
    killed = time.monotonic()
    second = spawn("agent2", agent)
    assert second.wait_for_output("result", 30), press.output()[-2000:]
    resumed_s = time.monotonic() - killed
    assert press.stop() == 0
    assert resumed_s < 15, f"{resumed_s:.1f} s: the press waited for the DDS lease of the killed agent"
    assert "while a new publisher of its node commands (a restart)" in press.output()


def test_press_restarted_with_defaults_continues_from_the_agent_status(graph, spawn):
    agent = FakeAgent(graph("running_agent"), next_episode=37)
    description = []
    graph("reader").create_subscription(String, PRESS_DESCRIPTION, lambda m: description.append(m.data), LATCHED_QOS)
    press = spawn("press", press_args("episodes:=2"))
    # The latched description reaches the reader once discovery matches them, maybe after the results.
    assert graph.spin_until(lambda: len(agent.results) >= 2 and description, 40), press.output()[-2000:]
    assert press.wait(20) == 0
    assert sorted(agent.results) == [37, 38]
    assert min(agent.observations)[0] == 37
    assert "episodes from 37 (the agent's morl/status next_episode)" in press.output()
    assert parse_press_description(description[0]) == {"bhf_levels_kN": list(LEVELS), "n_stages": N_STAGES,
                                                        "node": "/press"}


def test_the_command_subscription_takes_the_standard_qos_overrides(graph, spawn):
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    agent = FakeAgent(graph("best_effort_agent"), command_qos=best_effort)
    override = "qos_overrides./press/bhf_command.subscription.reliability:=best_effort"
    press = spawn("press", press_args("episodes:=2", override))
    assert graph.spin_until(lambda: len(agent.results) >= 2, 40), press.output()[-2000:]
    assert press.wait(20) == 0


def test_node_started_without_a_discovery_range_stays_on_localhost():
    env = {k: v for k, v in os.environ.items() if k not in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS",
                                                             "ROS_LOCALHOST_ONLY")}
    proc = subprocess.run(press_args("wait_for_agent_s:=0.3"), env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 1 and "no controller matched" in output, output
    assert "discovery LOCALHOST (default; ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET for a multi-host cell)" in output
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    proc = subprocess.run(press_args("wait_for_agent_s:=0.3"), env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert "discovery SUBNET (ROS_AUTOMATIC_DISCOVERY_RANGE)" in proc.stdout + proc.stderr


SECURITY_FILES = ("identity_ca.cert.pem", "cert.pem", "key.pem", "permissions_ca.cert.pem", "governance.p7s",
                  "permissions.p7s")


def test_a_node_starts_with_an_sros2_enclave(tmp_path):
    """SROS2 where the install has it (docs/security.md); the PyPI wheels lack the DDS security plugins."""
    import shutil

    probe_store = tmp_path / "probe"
    (probe_store / "enclaves" / "probe").mkdir(parents=True)
    for name in SECURITY_FILES:
        (probe_store / "enclaves" / "probe" / name).write_text("placeholder\n")
    secure = {"ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": "Enforce"}
    probe = subprocess.run(
        [sys.executable, "-c", "import rclpy; rclpy.init(args=['probe', '--ros-args', '--enclave', '/probe']); "
                               "rclpy.create_node('probe')"],
        env={**os.environ, **secure, "ROS_SECURITY_KEYSTORE": str(probe_store)}, capture_output=True, text=True,
        timeout=60)
    if "doesn't have the security libraries" in probe.stderr:
        pytest.skip("this Fast DDS has no security plugins (the PyPI ROS wheels): SROS2 needs a full ROS install")
    ros2 = shutil.which("ros2")
    if ros2 is None or subprocess.run([ros2, "security", "--help"], capture_output=True).returncode != 0:
        pytest.skip("the DDS library has security plugins, but sros2 (ros2 security) is not installed")
    keystore = tmp_path / "keystore"
    for verb in (["create_keystore", str(keystore)], ["create_enclave", str(keystore), "/morl_control/press"]):
        created = subprocess.run([ros2, "security", *verb], capture_output=True, text=True, timeout=120)
        assert created.returncode == 0, created.stdout + created.stderr
    proc = subprocess.run(press_args("wait_for_agent_s:=0.5", "episodes:=1") + ["--enclave", "/morl_control/press"],
                          env={**os.environ, **secure, "ROS_SECURITY_KEYSTORE": str(keystore)}, cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 1 and "press ready" in output and "no controller matched" in output, output
