"""Bad settings at start-up: one line naming the problem and exit status 2, never a traceback; and a
study stopped by SIGTERM to its whole process group ends with its usual message."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]


def run(args, tmp_path, env=None, timeout=60) -> tuple[int, list[str]]:
    proc = subprocess.run([sys.executable, *args], cwd=tmp_path, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})
    output = proc.stdout + proc.stderr
    assert "Traceback" not in output, output
    return proc.returncode, [line for line in output.splitlines() if line.strip()]


def params_file(tmp_path, **values) -> Path:
    path = tmp_path / "press.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": values}}).replace("'.inf'", ".inf"))
    return path


def test_study_with_a_seed_that_is_not_an_integer(tmp_path):
    config = yaml.safe_load((REPO / "config" / "study_quick.yaml").read_text())
    config["study"]["seed"] = "abc"
    config["process"] = str(REPO / "config" / "process.yaml")
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(config))
    code, lines = run(["-m", "morl_control.study.experiment", str(path), "--run-dir", str(tmp_path / "run")], tmp_path)
    assert code == 2 and lines == ["morl-study: error: study config 'seed' must be a non-negative integer, got 'abc'"]


@pytest.mark.parametrize("values, line", [
    ({"resend_s": float("inf")}, "press: parameter resend_s must be a finite number of seconds > 0, got inf"),
    ({"seed": 1.5}, "press: parameter seed must be an integer, got 1.5"),
])
def test_press_with_an_infinite_resend_or_a_fractional_seed(tmp_path, values, line):
    path = params_file(tmp_path, **values)
    assert ".inf" in path.read_text() or "1.5" in path.read_text()
    code, lines = run(["-m", "sim_node.node", "--ros-args", "--params-file", str(path)], tmp_path)
    assert code == 2 and lines == [line]


def test_morl_run_names_a_missing_params_file(tmp_path):
    schedule = tmp_path / "run.yaml"
    schedule.write_text(yaml.safe_dump({"press_params": "missing_press.yaml",
                                        "agent_params": str(REPO / "config" / "agent.yaml"),
                                        "tasks": [{"w_infeed": 5, "w_thickness": 5, "episodes": 10}]}))
    code, lines = run(["-m", "morl_control.ros.run", "--schedule", str(schedule), "--out", str(tmp_path / "out")],
                      tmp_path)
    missing = tmp_path / "missing_press.yaml"
    assert code == 2 and lines == [f"morl-run: {schedule}: press_params {missing} does not exist"]
    assert not (tmp_path / "out").exists()


def test_security_enabled_on_wheels_without_security_plugins(tmp_path):
    from morl_interfaces.ros_io import security_plugins_missing

    if not security_plugins_missing():
        pytest.skip("this ROS install has the DDS security plugins (test_security.py covers SROS2)")
    for module in ("sim_node.node", "morl_control.ros.reconfigure"):
        args = ["-m", module] + (["--w-infeed", "1", "--w-thickness", "1"] if "reconfigure" in module else [])
        code, lines = run(args, tmp_path, env={"ROS_SECURITY_ENABLE": "true"})
        assert code == 2 and len(lines) == 1, lines
        assert "ROS_SECURITY_ENABLE=true" in lines[0] and "no security plugins" in lines[0]
        assert "docs/security.md" in lines[0]


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def test_sigterm_to_the_study_process_group_ends_quietly(tmp_path):
    config = {
        "study": {"name": "long", "seed": 7, "experiments": 2, "tasks_per_sequence": 2, "episodes_per_task": 5000,
                  "bin_size": 50, "eval_episodes": 0, "batch_size": 1, "workers": 2},
        "variants": {"off_policy": {"variant": "morl", "update": "off_policy"}},
        "learner": {"retrain_every": 10, "lbfgs": {"max_iter": 5}}}
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump(config))
    proc = subprocess.Popen([sys.executable, "-m", "morl_control.study.experiment", str(path), "--run-dir",
                             str(tmp_path / "run")], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while len(_children(proc.pid)) < 3 and time.monotonic() < deadline:  # manager + 2 workers
            time.sleep(0.2)
        assert len(_children(proc.pid)) >= 3, "workers did not start"
        time.sleep(3.0)  # progress reports are flowing through the manager
        os.killpg(proc.pid, signal.SIGTERM)
        output, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert proc.returncode == 130, output
    assert "Traceback" not in output and "EOFError" not in output, output
    assert output.rstrip().endswith("morl-study: interrupted; finished experiments are kept, a rerun resumes"), output
