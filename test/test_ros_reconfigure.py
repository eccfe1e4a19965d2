"""`reconfigure` against a stand-in agent in the test process, over DDS."""

import pytest
from std_msgs.msg import Float64MultiArray

from morl_interfaces.ros_io import from_msg, qos_for, to_msg
from morl_interfaces.scalarization import check_weights, same_preference
from morl_interfaces.topics import ACTIVE_WEIGHTS, WEIGHTS

from conftest import python_module_command, wait_for_publishers


def test_weight_checks_name_the_problem():
    assert list(check_weights(3, 7)) == [3.0, 7.0]
    for args, needle in (((float("nan"), 1), "w_infeed must be finite"), ((-1, 2), "w_infeed must be non-negative"),
                         ((0, 0), "all zero"), ((1, 2e6), "w_thickness must be at most")):
        with pytest.raises(ValueError, match=needle):
            check_weights(*args)
    assert same_preference([1, 9], [0.1, 0.9]) and not same_preference([1, 9], [9, 1])


def test_reconfigure_waits_for_confirmation(ros_node, spawn):
    received = []
    active_pub = ros_node.create_publisher(Float64MultiArray, ACTIVE_WEIGHTS.name, qos_for(ACTIVE_WEIGHTS))

    def on_weights(msg):
        values = from_msg(WEIGHTS, msg)
        received.append(values)
        active_pub.publish(to_msg(ACTIVE_WEIGHTS, {**values, "effective_episode": 42}))

    sub = ros_node.create_subscription(Float64MultiArray, WEIGHTS.name, on_weights, qos_for(WEIGHTS))
    proc = spawn("reconfigure", python_module_command("morl_control.ros.reconfigure", "--w-infeed", "2",
                                                      "--w-thickness", "8", "--timeout", "20"))
    wait_for_publishers(ros_node, sub)
    assert ros_node.spin_until(lambda: not proc.alive(), 30), proc.output()
    assert proc.wait(5) == 0, proc.output()
    assert received == [{"w_infeed": 2.0, "w_thickness": 8.0}]
    assert "active from episode 42" in proc.output()


def test_reconfigure_times_out_with_a_clear_message(spawn):
    proc = spawn("reconfigure", python_module_command("morl_control.ros.reconfigure", "--w-infeed", "2",
                                                      "--w-thickness", "8", "--timeout", "1"))
    assert proc.wait(30) == 1
    assert "no confirmation on morl/active_weights within 1 s" in proc.output()


def test_reconfigure_refuses_invalid_weights(spawn):
    proc = spawn("reconfigure", python_module_command("morl_control.ros.reconfigure", "--w-infeed", "-1",
                                                      "--w-thickness", "8"))
    assert proc.wait(30) == 2
    assert "invalid weights: weight w_infeed must be non-negative" in proc.output()
