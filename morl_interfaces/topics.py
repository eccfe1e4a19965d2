"""Field conventions of every topic (and of the MCAP log), with no ROS import.

Every message is a ``std_msgs/msg/Float64MultiArray`` whose ``layout.dim`` holds one
``MultiArrayDimension`` per field: ``label`` = the field name, ``size`` = 1, ``stride`` = 1, and
``data[i]`` is the value of field ``layout.dim[i].label``. Integers (episode, stage, flags) are carried
as exact float64. Fields prefixed ``sim_`` are simulator ground truth that a real press would not
report; a controller must never use them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence


class MessageError(ValueError):
    """A message that does not follow its topic's field convention."""


@dataclass(frozen=True)
class QosSpec:
    """A topic's QoS as plain data: ROS profiles (``ros_io``) and the MCAP channel metadata
    (``episode_log``) are both built from it. Reliable everywhere: a lost observation or command would
    stall a lockstep press."""

    depth: int = 10
    durability: str = "volatile"  # "volatile" | "transient_local" (latched: late joiners get the last)
    history: str = "keep_last"
    reliability: str = "reliable"


STREAM_QOS = QosSpec(depth=10)
LATCHED_QOS = QosSpec(depth=1, durability="transient_local")
LATEST_QOS = QosSpec(depth=1)  # a "latest value" stream: only the newest sample matters


@dataclass(frozen=True)
class TopicSpec:
    name: str
    fields: tuple[str, ...]
    integer_fields: tuple[str, ...] = ()
    qos: QosSpec = STREAM_QOS

    def encode(self, values: Mapping[str, float]) -> tuple[list[str], list[float]]:
        """Labels and data for this topic, in the canonical field order."""
        missing = [f for f in self.fields if f not in values]
        extra = [k for k in values if k not in self.fields]
        if missing or extra:
            raise MessageError(f"{self.name}: missing fields {missing}, unknown fields {extra}")
        return list(self.fields), [float(values[f]) for f in self.fields]

    def decode(self, labels: Sequence[str], data: Sequence[float]) -> dict[str, float]:
        """Validated field dict; raises MessageError naming what is wrong."""
        labels = list(labels)
        if len(labels) != len(data):
            raise MessageError(f"{self.name}: {len(labels)} labels but {len(data)} values")
        if sorted(labels) != sorted(self.fields) or len(set(labels)) != len(labels):
            raise MessageError(f"{self.name}: labels {labels}, expected {list(self.fields)}")
        out: dict[str, float] = {}
        for label, value in zip(labels, data):
            value = float(value)
            if not math.isfinite(value):
                raise MessageError(f"{self.name}: field {label!r} is not finite ({value})")
            if label in self.integer_fields:
                if value != int(value) or value < 0:
                    raise MessageError(f"{self.name}: field {label!r} must be a non-negative integer, got {value}")
                value = int(value)
            out[label] = value
        return out


OBSERVATION = TopicSpec(
    "press/observation",
    ("episode", "stage", "punch_force_N", "blank_infeed_mm", "bh_offset_mm", "bhf_applied_kN"),
    integer_fields=("episode", "stage"),
)
"""``stage`` k in 0..5 is the observation *before* control stage k (k = 5: after the last stage).
Stage 0 is the pre-measurement observation of zeros (the reference's first decision has no data)."""

BHF_COMMAND = TopicSpec(
    "press/bhf_command", ("episode", "stage", "bhf_kN"), integer_fields=("episode", "stage")
)

EPISODE_RESULT = TopicSpec(
    "press/episode_result",
    ("episode", "reward_infeed", "reward_thickness", "failed", "deadline_missed",
     "sim_friction", "sim_rim_draw_in_mm", "sim_min_thickness_mm"),
    integer_fields=("episode", "failed", "deadline_missed"),
)

WEIGHTS = TopicSpec("morl/weights", ("w_infeed", "w_thickness"), qos=LATCHED_QOS)

ACTIVE_WEIGHTS = TopicSpec(
    "morl/active_weights", ("w_infeed", "w_thickness", "effective_episode"), integer_fields=("effective_episode",),
    qos=LATCHED_QOS,
)

STATUS = TopicSpec(
    "morl/status",
    ("episode_count", "epsilon", "sample_episodes", "retrain_count", "last_retrain_end_s",
     "last_retrain_duration_s"),
    integer_fields=("episode_count", "sample_episodes", "retrain_count"),
    qos=LATEST_QOS,
)

Q_ESTIMATE = TopicSpec(
    "morl/q_estimate",
    ("episode", "stage", "action", "q_infeed", "q_thickness", "q_scalarized", "epsilon", "explored"),
    integer_fields=("episode", "stage", "action", "explored"),
)
"""Logged by the agent for each decision: the Q vector of the chosen action (Fig. 5 analysis)."""

RETRAIN_EVENT = TopicSpec(
    "morl/retrain",
    ("retrain_index", "episode_count", "sample_episodes", "duration_s"),
    integer_fields=("retrain_index", "episode_count", "sample_episodes"),
)

ALL_TOPICS = {spec.name: spec for spec in (OBSERVATION, BHF_COMMAND, EPISODE_RESULT, WEIGHTS, ACTIVE_WEIGHTS,
                                            STATUS, Q_ESTIMATE, RETRAIN_EVENT)}
