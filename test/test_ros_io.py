"""Conversion between Float64MultiArray and the topic conventions, and the QoS of each topic."""
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from morl_interfaces.ros_io import from_msg, qos_for, to_msg
from morl_interfaces.topics import (
    ACTIVE_WEIGHTS,
    ALL_TOPICS,
    BHF_COMMAND,
    EPISODE_RESULT,
    OBSERVATION,
    STATUS,
    WEIGHTS,
    MessageError,
)


@given(episode=st.integers(0, 10**9), stage=st.integers(0, 5),
       row=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=4, max_size=4))
def test_observation_round_trip_keeps_every_field(episode, stage, row):
    values = {"episode": episode, "stage": stage, **dict(zip(OBSERVATION.fields[2:], row, strict=True))}
    msg = to_msg(OBSERVATION, values)
    assert [d.label for d in msg.layout.dim] == list(OBSERVATION.fields)
    assert all(d.size == 1 and d.stride == 1 for d in msg.layout.dim)
    assert from_msg(OBSERVATION, msg) == values


def test_decoding_accepts_any_label_order():
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=1, stride=1) for label in ("bhf_kN", "stage", "episode")]
    msg.data = [60.0, 2.0, 7.0]
    assert from_msg(BHF_COMMAND, msg) == {"episode": 7, "stage": 2, "bhf_kN": 60.0}


@pytest.mark.parametrize("labels,data,needle", [
    (["w_infeed"], [1.0], "labels"),
    (["w_infeed", "w_thickness"], [1.0], "2 labels but 1 values"),
    (["w_infeed", "w_thickness"], [math.nan, 1.0], "not finite"),
    (["w_infeed", "w_infeed"], [1.0, 1.0], "labels"),
    (["w_infeed", "w_bogus"], [1.0, 1.0], "w_bogus"),
])
def test_malformed_messages_are_rejected_with_the_reason(labels, data, needle):
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=1, stride=1) for label in labels]
    msg.data = data
    with pytest.raises(MessageError, match=needle):
        from_msg(WEIGHTS, msg)


def test_non_integer_episode_is_rejected():
    msg = to_msg(BHF_COMMAND, {"episode": 1, "stage": 0, "bhf_kN": 20})
    msg.data = [1.5, 0.0, 20.0]
    with pytest.raises(MessageError, match="episode"):
        from_msg(BHF_COMMAND, msg)


def test_encoding_names_missing_fields():
    with pytest.raises(MessageError, match="bhf_kN"):
        to_msg(BHF_COMMAND, {"episode": 1, "stage": 0})


def test_latched_topics_are_transient_local_depth_one():
    for spec in (WEIGHTS, ACTIVE_WEIGHTS):
        qos = qos_for(spec)
        assert qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
        assert qos.history == HistoryPolicy.KEEP_LAST and qos.depth == 1
        assert qos.reliability == ReliabilityPolicy.RELIABLE


def test_stream_topics_are_reliable_keep_last_10_and_status_keeps_1():
    for spec in (OBSERVATION, BHF_COMMAND, EPISODE_RESULT):
        qos = qos_for(spec)
        assert qos.reliability == ReliabilityPolicy.RELIABLE and qos.depth == 10
        assert qos.durability == DurabilityPolicy.VOLATILE
    assert qos_for(STATUS).depth == 1


def test_every_topic_has_a_qos_profile():
    for spec in ALL_TOPICS.values():
        qos_for(spec)
