"""ament_python package `morl_control`: the press simulator (`sim_node`) and the MORL controller."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "morl_control"

# `ros2 run morl_control <name>` looks in lib/morl_control (setup.cfg); the morl-* aliases are the
# same programs under names that are unambiguous on a pip-only PATH.
ENTRY_POINTS = {
    "press": "sim_node.node:main",
    "agent": "morl_control.ros.agent_node:main",
    "reconfigure": "morl_control.ros.reconfigure:main",
    "replay": "morl_control.log.replay:main",
}
ALIASES = {
    "morl-press": "sim_node.node:main",
    "morl-agent": "morl_control.ros.agent_node:main",
    "morl-reconfigure": "morl_control.ros.reconfigure:main",
    "morl-replay": "morl_control.log.replay:main",
    "morl-run": "morl_control.ros.run:main",
    "morl-solution-space": "sim_node.solution_space:main",
    "morl-study": "morl_control.study.experiment:main",
    "morl-fe-dataset": "sim_node.fem_validation:main_dataset",
    "morl-fe-validate": "sim_node.fem_validation:main_validate",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["morl_control", "morl_control.*", "morl_interfaces", "morl_interfaces.*",
                                    "sim_node", "sim_node.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
        ("share/" + PACKAGE + "/launch", glob("launch_scripts/*.py")),
    ],
    # Every runtime dependency; torch pinned as requirements.txt pins it (that version is a CPU wheel there).
    # rclpy and std_msgs are the ROS 2 Jazzy wheels of requirements.txt (a colcon build takes them from the
    # ROS install, package.xml).
    install_requires=[
        "setuptools", "torch==2.13.0", "numpy", "scipy", "pyyaml", "matplotlib", "tqdm", "mcap", "mcap-ros2-support",
        "gymnasium==1.4.0", "pyarrow", "ros-jazzy-rclpy", "ros-jazzy-std-msgs",
    ],
    extras_require={"ray": ["ray"], "mo": ["mo-gymnasium"],
                    "peers": ["morl-baselines==1.3.0", "mo-gymnasium==1.3.3", "stable-baselines3==2.9.0"]},
    zip_safe=True,
    maintainer="morl_control developers",
    maintainer_email="dev@morl-control.invalid",
    description="MORL control of a simulated deep-drawing press over ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [f"{name} = {target}" for name, target in {**ENTRY_POINTS, **ALIASES}.items()],
    },
)
