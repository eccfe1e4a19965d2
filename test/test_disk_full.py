"""The agent's log on a small tmpfs that fills during the run (the plant's full disk): control goes on,
the status says the log is degraded, episodes keep coming; when space returns logging resumes in a new
part, and the checkpoint's episode count equals the logged episodes plus the ones flagged unlogged."""
from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
from std_msgs.msg import Float64MultiArray

from morl_interfaces.ros_io import from_msg, qos_for
from morl_interfaces.topics import STATUS

from conftest import python_module_command


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)],
                                           capture_output=True).returncode != 0:
        pytest.skip("mounting a tmpfs needs root")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def fill(folder: Path, leave_bytes: int) -> Path:
    filler = folder / "filler.bin"
    free = os.statvfs(folder).f_bavail * os.statvfs(folder).f_frsize
    with open(filler, "wb") as f:
        f.write(b"\0" * max(free - leave_bytes, 0))
    return filler


def test_log_on_a_full_disk_never_stops_control(ros_node, spawn, small_disk, tmp_path):
    from morl_control.learning.checkpoint import load_checkpoint
    from morl_control.log import is_finished, read_run

    status: list[dict] = []
    ros_node.create_subscription(Float64MultiArray, STATUS.name, lambda m: status.append(from_msg(STATUS, m)),
                                 qos_for(STATUS))
    checkpoint = tmp_path / "agent.pt"
    agent = spawn("agent", python_module_command(
        "morl_control.ros.agent_node", "--ros-args", "-p", f"log_path:={small_disk / 'run.mcap'}",
        "-p", f"checkpoint_path:={checkpoint}", "-p", "weights_discovery_s:=0.0", "-p", "checkpoint_period:=20"))
    press = spawn("press", python_module_command("sim_node.node"))
    assert ros_node.spin_until(lambda: bool(status) and status[-1]["episode_count"] >= 5, 90), agent.output()[-3000:]
    filler = fill(small_disk, leave_bytes=20_000)
    assert ros_node.spin_until(lambda: status[-1]["log_degraded"] == 1, 60), agent.output()[-3000:]
    full_at = status[-1]["episode_count"]
    deadline = time.monotonic() + 15
    ros_node.spin_until(lambda: time.monotonic() > deadline, 20)
    assert agent.alive() and status[-1]["log_degraded"] == 1
    assert status[-1]["episode_count"] >= full_at + 50, "episodes keep coming while the disk is full"
    assert agent.output().count("no space left on device (ENOSPC)") == 1
    filler.unlink()
    assert ros_node.spin_until(lambda: status[-1]["log_degraded"] == 0, 30), agent.output()[-3000:]
    assert agent.wait_for_output("log resumed", 10)
    resumed_at = status[-1]["episode_count"]
    assert ros_node.spin_until(lambda: status[-1]["episode_count"] >= resumed_at + 10, 30)
    assert press.stop() == 0 and agent.stop() == 0
    assert "Traceback" not in agent.output()
    learner, extra = load_checkpoint(checkpoint)
    logs = sorted(small_disk.glob("run*.mcap"))
    assert all(is_finished(path) for path in logs), [p.name for p in logs]
    logged = read_run(small_disk / "run.mcap").episodes
    assert learner.episode_count == len(logged) + extra["unlogged_count"]
    assert extra["unlogged_count"] > 0
