"""Conversion between ``std_msgs/msg/Float64MultiArray`` and the topic conventions of
:mod:`morl_interfaces.topics`, plus the QoS profile of every topic.

This is the only module that knows how a :class:`~morl_interfaces.topics.TopicSpec` maps onto a ROS
message; nodes and tools call :func:`to_msg` / :func:`from_msg` and :func:`qos_for`.
"""
from __future__ import annotations

import argparse
import sys
from typing import Mapping, Sequence

import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from morl_interfaces.topics import ALL_TOPICS, MessageError, QosSpec, TopicSpec
from morl_interfaces.topics import LATCHED_QOS as LATCHED_SPEC
from morl_interfaces.topics import LATEST_QOS as LATEST_SPEC
from morl_interfaces.topics import STREAM_QOS as STREAM_SPEC

_HISTORY = {"keep_last": HistoryPolicy.KEEP_LAST, "keep_all": HistoryPolicy.KEEP_ALL}
_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE, "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}


def qos_profile(qos: QosSpec) -> QoSProfile:
    """The rclpy profile of a :class:`~morl_interfaces.topics.QosSpec`."""
    return QoSProfile(history=_HISTORY[qos.history], depth=qos.depth,
                      reliability=_RELIABILITY[qos.reliability], durability=_DURABILITY[qos.durability])


STREAM_QOS = qos_profile(STREAM_SPEC)
LATCHED_QOS = qos_profile(LATCHED_SPEC)
STATUS_QOS = qos_profile(LATCHED_SPEC)
TOPIC_QOS: dict[str, QoSProfile] = {name: qos_profile(spec.qos) for name, spec in ALL_TOPICS.items()}


def qos_for(spec: TopicSpec) -> QoSProfile:
    """The QoS profile of ``spec``'s topic (publisher and subscriber use the same one)."""
    try:
        return TOPIC_QOS[spec.name]
    except KeyError:
        raise MessageError(f"no QoS profile defined for topic {spec.name!r}") from None


def to_msg(spec: TopicSpec, values: Mapping[str, float]) -> Float64MultiArray:
    """A ``Float64MultiArray`` with one labelled dimension per field of ``spec``.

    Raises :class:`MessageError` when a field is missing or unknown.
    """
    labels, data = spec.encode(values)
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=1, stride=1) for label in labels]
    msg.layout.data_offset = 0
    msg.data = data
    return msg


def from_msg(spec: TopicSpec, msg: Float64MultiArray) -> dict[str, float]:
    """Validated field dict of a received message; raises :class:`MessageError` naming the problem."""
    if not isinstance(msg, Float64MultiArray):
        raise MessageError(f"{spec.name}: expected std_msgs/msg/Float64MultiArray, got {type(msg).__name__}")
    if msg.layout.data_offset != 0:
        raise MessageError(f"{spec.name}: layout.data_offset must be 0, got {msg.layout.data_offset}")
    return spec.decode([dim.label for dim in msg.layout.dim], list(msg.data))


def init_node_process(prog: str, argv: Sequence[str], parser: argparse.ArgumentParser) -> int | None:
    """Shared start of a node program: ``--help`` (and no other plain options) through ``parser``,
    then ``rclpy.init`` without rclpy's own signal handlers (the node owns SIGINT/SIGTERM).

    Returns None when ROS is initialised, else the exit status (2) after a message naming the problem.
    """
    try:
        plain_args = remove_ros_args(list(argv))[1:]
    except Exception as exc:  # rclpy's RCLInvalidROSArgsError has no public base class
        print(f"{prog}: invalid --ros-args: {exc}", file=sys.stderr)
        return 2
    parser.parse_args(plain_args)
    try:
        rclpy.init(args=list(argv), signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # malformed --params-file and the like (rclpy raises RCLError)
        print(f"{prog}: cannot start: {exc}", file=sys.stderr)
        return 2
    return None


__all__ = ["ALL_TOPICS", "LATCHED_QOS", "STATUS_QOS", "STREAM_QOS", "TOPIC_QOS", "from_msg", "init_node_process", "qos_for",
           "to_msg"]
