"""ROS 2 launch file (real installs): press + agent with their parameter files.

    ros2 launch morl_control morl_control.launch.py [namespace:=cell1] \
        [press_params:=/path/press.yaml] [agent_params:=/path/agent.yaml]

Runtime reconfiguration afterwards: ``ros2 run morl_control reconfigure --w-infeed 3 --w-thickness 7``.
The pip-only equivalent (no ros2cli/launch on PyPI) is ``morl-run``.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, PythonExpression
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = "morl_control"


def generate_launch_description() -> LaunchDescription:
    config_dir = PathJoinSubstitution([FindPackageShare(PACKAGE), "config"])
    arguments = [
        DeclareLaunchArgument("namespace", default_value="", description="namespace of both nodes"),
        DeclareLaunchArgument("press_params", default_value=PathJoinSubstitution([config_dir, "press.yaml"]),
                              description="parameter file of the press node"),
        DeclareLaunchArgument("agent_params", default_value=PathJoinSubstitution([config_dir, "agent.yaml"]),
                              description="parameter file of the agent node"),
    ]
    namespace = LaunchConfiguration("namespace")
    # The press takes commands only from its own cell's agent (publisher pairing by node name).
    agent_name = PythonExpression(["'/' + '", namespace, "'.strip('/') + '/agent' if '", namespace,
                                   "'.strip('/') else '/agent'"])
    press = Node(package=PACKAGE, executable="press", name="press", namespace=namespace,
                 parameters=[LaunchConfiguration("press_params"), {"agent_node": agent_name}],
                 output="screen", emulate_tty=True)
    # SIGINT on shutdown lets the agent finish its MCAP log and write the checkpoint.
    agent = Node(package=PACKAGE, executable="agent", name="agent", namespace=namespace,
                 parameters=[LaunchConfiguration("agent_params")], output="screen", emulate_tty=True,
                 sigterm_timeout="30")
    return LaunchDescription([*arguments, press, agent])
