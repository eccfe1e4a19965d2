"""A colcon build of the package in a temporary workspace gives the `ros2 run` layout, and it runs."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT

EXCLUDED = shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "*.egg-info", "__pycache__",
                                  "out", "runs", ".pytest_cache", ".hypothesis", "bench")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    colcon = shutil.which("colcon") or str(Path(sys.executable).with_name("colcon"))
    if not Path(colcon).exists():
        pytest.fail("colcon is not installed (requirements.txt lists colcon-core and colcon-ros)")
    root = tmp_path_factory.mktemp("colcon_ws")
    shutil.copytree(REPO_ROOT, root / "src" / "morl_control", ignore=EXCLUDED)
    build = subprocess.run([colcon, "build", "--event-handlers", "console_direct-"], cwd=root,
                           capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    return root


def installed_env(root: Path) -> dict[str, str]:
    """What `source install/setup.sh` gives a shell: the workspace's Python packages first."""
    site = next((root / "install" / "morl_control" / "lib").glob("python3*/site-packages"))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([str(root / "install" / "morl_control"),
                                                env.get("AMENT_PREFIX_PATH", "")])
    return env


def test_ros2_run_layout_is_installed(workspace):
    prefix = workspace / "install" / "morl_control"
    for name in ("agent", "press", "reconfigure", "replay"):
        assert (prefix / "lib" / "morl_control" / name).is_file(), name
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "morl_control").is_file()
    assert (prefix / "share" / "morl_control" / "package.xml").is_file()
    for config in ("press.yaml", "agent.yaml", "run.yaml"):
        assert (prefix / "share" / "morl_control" / "config" / config).is_file(), config
    assert (prefix / "share" / "morl_control" / "launch" / "morl_control.launch.py").is_file()


@pytest.mark.parametrize("name", ["agent", "press"])
def test_installed_nodes_start(workspace, name):
    env = installed_env(workspace)
    executable = workspace / "install" / "morl_control" / "lib" / "morl_control" / name
    run = subprocess.run([str(executable), "--help"], env=env, cwd=workspace, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stderr
    assert f"usage: {name}" in run.stdout and "ROS parameters" in run.stdout
    # The installed copy is what runs, not the editable checkout.
    module = {"agent": "morl_control.ros.agent_node", "press": "sim_node.node"}[name]
    where = subprocess.run([sys.executable, "-c", f"import {module} as m; print(m.__file__)"], env=env, cwd=workspace,
                           capture_output=True, text=True, timeout=60)
    assert where.stdout.strip().startswith(str(workspace / "install")), where.stdout + where.stderr


def test_launch_file_compiles_and_is_installed():
    source = (REPO_ROOT / "launch_scripts" / "morl_control.launch.py").read_text()
    code = compile(source, "morl_control.launch.py", "exec")
    assert "generate_launch_description" in code.co_names
