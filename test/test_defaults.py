"""The nodes as a new user starts them: `ros2 run morl_control press` and `ros2 run morl_control agent`
with no parameters at all, from an empty folder. The closed loop runs, SIGINT stops both with exit 0,
and nothing is written where the user stands (no log, no checkpoint by default)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from morl_control.agent.settings import AGENT_PARAMETERS

BIN = Path(sys.executable).parent


def start(name: str, cwd: Path, log: Path, *args: str) -> subprocess.Popen:
    executable = BIN / name  # the program `ros2 run morl_control <name>` starts
    if not executable.exists():
        pytest.fail(f"{executable} is not installed (pip install -e .)")
    return subprocess.Popen([str(executable), *args], cwd=cwd, stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                            env=dict(os.environ), start_new_session=True)


def stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    try:
        return proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


def test_press_and_agent_with_no_parameters_run_the_closed_loop(tmp_path, ros_node):
    from std_msgs.msg import Float64MultiArray

    from morl_interfaces.ros_io import from_msg, qos_for
    from morl_interfaces.topics import STATUS

    status: list[dict] = []
    ros_node.create_subscription(Float64MultiArray, STATUS.name, lambda m: status.append(from_msg(STATUS, m)),
                                 qos_for(STATUS))
    folder = tmp_path / "empty"
    folder.mkdir()
    press = start("press", folder, tmp_path / "press.log")
    agent = start("agent", folder, tmp_path / "agent.log")
    try:
        assert ros_node.spin_until(lambda: bool(status) and status[-1]["episode_count"] >= 1, 60), \
            (tmp_path / "agent.log").read_text()[-3000:]
        started = time.monotonic()
        assert ros_node.spin_until(lambda: status[-1]["episode_count"] >= 21, 25), \
            f"{status[-1]['episode_count']} episodes in 25 s"
        rate = (status[-1]["episode_count"] - 1) / (time.monotonic() - started)
        assert agent.poll() is None and press.poll() is None
    finally:
        agent_status, press_status = stop(agent), stop(press)
    agent_log, press_log = (tmp_path / "agent.log").read_text(), (tmp_path / "press.log").read_text()
    assert agent_status == 0, agent_log[-3000:]
    assert press_status == 0, press_log[-3000:]
    assert "Traceback" not in agent_log + press_log
    assert "log none, checkpoint none" in agent_log and rate > 0
    assert "learner morl/off_policy (defaults), state history, ensemble 5" in agent_log
    assert list(folder.iterdir()) == [], "the defaults write nothing where the user stands"


def test_every_documented_default_is_what_the_agent_declares():
    """config/agent.yaml documents the defaults for a plant cell: every key is a declared parameter."""
    import yaml

    from morl_control.agent.settings import LEARNER_PRESET_PARAMETER, learner_parameters

    text = (Path(__file__).resolve().parents[1] / "config" / "agent.yaml").read_text()
    documented = yaml.safe_load(text)["/**"]["ros__parameters"]
    declared = {LEARNER_PRESET_PARAMETER: "", **learner_parameters(), **AGENT_PARAMETERS}
    assert set(documented) <= set(declared), sorted(set(documented) - set(declared))
