"""The ordinary ways to reconfigure a running agent, and one owner per state file, over DDS: a positional
``{data: [w_infeed, w_thickness]}``, ``ros2 param set``-style parameter changes, a volatile publisher
(refused with the override that fixes it, then taken with that override), and a second agent on the
same checkpoint (exit 2, one line naming the file and the holder)."""
from __future__ import annotations

from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from morl_interfaces.ros_io import from_msg, qos_for
from morl_interfaces.topics import ACTIVE_WEIGHTS, WEIGHTS

from conftest import python_module_command

AGENT = "morl_control.ros.agent_node"


def agent_args(*params: str) -> list[str]:
    return python_module_command(AGENT, "--ros-args", "-p", "weights_discovery_s:=0.0", *params)


def set_parameters(node, target: str, parameters: list[Parameter]):
    from rcl_interfaces.srv import SetParameters

    client = node.create_client(SetParameters, f"{target}/set_parameters")
    assert node.spin_until(lambda: client.service_is_ready(), 30), "the agent's parameter service is not up"
    future = client.call_async(SetParameters.Request(parameters=[p.to_parameter_msg() for p in parameters]))
    assert node.spin_until(lambda: future.done(), 30)
    return future.result().results


def test_positional_weights_and_parameter_changes_reconfigure(ros_node, spawn):
    active: list[dict] = []
    ros_node.create_subscription(Float64MultiArray, ACTIVE_WEIGHTS.name,
                                 lambda m: active.append(from_msg(ACTIVE_WEIGHTS, m)), qos_for(ACTIVE_WEIGHTS))
    agent = spawn("agent", agent_args())
    press = spawn("press", python_module_command("sim_node.node"))
    assert ros_node.spin_until(lambda: bool(active), 90), agent.output()[-2000:]
    publisher = ros_node.create_publisher(Float64MultiArray, WEIGHTS.name, qos_for(WEIGHTS))
    msg = Float64MultiArray()
    msg.data = [3.0, 7.0]  # what `ros2 topic pub /morl/weights ... "{data: [3, 7]}"` sends
    publisher.publish(msg)
    assert ros_node.spin_until(lambda: (active[-1]["w_infeed"], active[-1]["w_thickness"]) == (3.0, 7.0), 60), \
        agent.output()[-2000:]
    results = set_parameters(ros_node, "/agent", [Parameter("w_thickness", value=1.0)])
    assert results[0].successful, results[0].reason
    assert ros_node.spin_until(lambda: (active[-1]["w_infeed"], active[-1]["w_thickness"]) == (3.0, 1.0), 60)
    bad = set_parameters(ros_node, "/agent", [Parameter("w_thickness", value=-2.0)])
    assert not bad[0].successful and "w_thickness must be non-negative" in bad[0].reason
    frozen = set_parameters(ros_node, "/agent", [Parameter("retrain_every", value=10)])
    assert not frozen[0].successful and "start-up only" in frozen[0].reason
    assert agent.stop() == 0 and press.stop() == 0


def test_volatile_publisher_gets_the_fix_named_and_works_with_the_override(ros_node, spawn):
    volatile = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    publisher = ros_node.create_publisher(Float64MultiArray, WEIGHTS.name, volatile)
    agent = spawn("agent", agent_args())
    hint = "-p qos_overrides./morl/weights.subscription.durability:=volatile"
    assert agent.wait_for_output(hint, 90), agent.output()[-2000:]
    assert agent.output().count("incompatible durability") == 1
    assert agent.stop() == 0
    overridden = spawn("agent2", agent_args("-p", "qos_overrides./morl/weights.subscription.durability:=volatile"))
    assert ros_node.spin_until(lambda: publisher.get_subscription_count() >= 1, 90), overridden.output()[-2000:]
    msg = Float64MultiArray()
    msg.data = [2.0, 8.0]
    publisher.publish(msg)
    assert overridden.wait_for_output("weights [2.0, 8.0] received", 30), overridden.output()[-2000:]
    assert overridden.stop() == 0


def test_a_second_agent_on_a_held_checkpoint_exits_2_naming_file_and_holder(tmp_path, spawn):
    checkpoint = tmp_path / "agent.pt"
    first = spawn("first", agent_args("-p", f"checkpoint_path:={checkpoint}"))
    assert first.wait_for_output("agent ready", 90), first.output()[-2000:]
    second = spawn("second", python_module_command(AGENT, "--ros-args", "-r", "__ns:=/cell2",
                                                   "-p", f"checkpoint_path:={checkpoint}"))
    assert second.wait(60) == 2
    lines = [line for line in second.output().splitlines() if line.startswith("agent:")]
    assert len(lines) == 1 and str(checkpoint) in lines[0] and f"pid {first.pid}" in lines[0] \
        and "node /agent" in lines[0], second.output()
    assert "Traceback" not in second.output()
    assert first.stop() == 0
    third = spawn("third", agent_args("-p", f"checkpoint_path:={checkpoint}"))
    assert third.wait_for_output("agent ready", 90), "released when the holder exits"
    assert third.stop() == 0


def test_with_a_key_foreign_unsigned_weights_change_nothing_and_signed_ones_apply(ros_node, spawn, tmp_path):
    key = tmp_path / "weights.key"
    key.write_text("0123456789abcdef0123456789abcdef\n")
    key.chmod(0o600)
    active: list[dict] = []
    ros_node.create_subscription(Float64MultiArray, ACTIVE_WEIGHTS.name,
                                 lambda m: active.append(from_msg(ACTIVE_WEIGHTS, m)), qos_for(ACTIVE_WEIGHTS))
    agent = spawn("agent", agent_args("-p", f"weights_key_file:={key}"))
    press = spawn("press", python_module_command("sim_node.node"))
    assert ros_node.spin_until(lambda: bool(active), 90), agent.output()[-2000:]
    intruder = ros_node.create_publisher(Float64MultiArray, WEIGHTS.name, qos_for(WEIGHTS))
    assert ros_node.spin_until(lambda: intruder.get_subscription_count() >= 1, 30)
    msg = Float64MultiArray()
    msg.data = [1e-6, 1e6]
    intruder.publish(msg)
    assert agent.wait_for_output("rejected weights from /morl/weights: ", 30), agent.output()[-2000:]
    frozen = set_parameters(ros_node, "/agent", [Parameter("w_thickness", value=9.0)])
    assert not frozen[0].successful and "signed weights only" in frozen[0].reason
    signer = spawn("reconfigure", python_module_command("morl_control.ros.reconfigure", "--w-infeed", "3",
                                                        "--w-thickness", "7", "--key-file", str(key)))
    assert signer.wait(60) == 0, signer.output()
    assert ros_node.spin_until(lambda: (active[-1]["w_infeed"], active[-1]["w_thickness"]) == (3.0, 7.0), 30)
    assert all((a["w_infeed"], a["w_thickness"]) in ((5.0, 5.0), (3.0, 7.0)) for a in active), active
    assert agent.stop() == 0 and press.stop() == 0
