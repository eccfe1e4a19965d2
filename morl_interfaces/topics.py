"""Field conventions of every topic (and of the MCAP log), with no ROS import.

Every message is a ``std_msgs/msg/Float64MultiArray`` whose ``layout.dim`` holds one
``MultiArrayDimension`` per field: ``label`` = the field name, ``size`` = 1, ``stride`` = 1, and
``data[i]`` is the value of field ``layout.dim[i].label``. Integers (episode, stage, flags) are carried
as exact float64. Fields prefixed ``sim_`` are simulator ground truth that a real press would not
report; a controller must never use them.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from morl_interfaces.facts import OBSERVATION_VALUE_FIELDS, REWARD_FIELDS, WEIGHT_FIELDS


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
    optional_fields: tuple[str, ...] = ()
    """Fields a message may carry beside ``fields`` (all of them or none), e.g. a signature."""
    positional: bool = False
    """Accept a message without a layout whose data are ``fields`` in order (what a person types)."""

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
        if not labels and self.positional and len(data) == len(self.fields):
            labels = list(self.fields)
        if len(labels) != len(data):
            hint = (f"; send {{data: [{', '.join(self.fields)}]}} without a layout, or one label per value"
                    if self.positional else f"; label each value: {list(self.fields)}")
            raise MessageError(f"{self.name}: {len(labels)} labels but {len(data)} values{hint}")
        accepted = [sorted(self.fields)]
        if self.optional_fields:
            accepted.append(sorted(self.fields + self.optional_fields))
        if sorted(labels) not in accepted or len(set(labels)) != len(labels):
            optional = [f"optionally {list(self.optional_fields)}"] if self.optional_fields else []
            expected = list(self.fields) + optional
            raise MessageError(f"{self.name}: labels {labels}, expected {expected}")
        out: dict[str, float] = {}
        for label, value in zip(labels, data, strict=True):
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
    ("episode", "stage", *OBSERVATION_VALUE_FIELDS),
    integer_fields=("episode", "stage"),
)
"""``stage`` k in 0..5 is the observation *before* control stage k (k = 5: after the last stage).
Stage 0 is the pre-measurement observation of zeros (the reference's first decision has no data)."""

BHF_COMMAND = TopicSpec(
    "press/bhf_command", ("episode", "stage", "bhf_kN"), integer_fields=("episode", "stage")
)

EPISODE_RESULT = TopicSpec(
    "press/episode_result",
    ("episode", *REWARD_FIELDS, "failed", "deadline_missed",
     "sim_friction", "sim_rim_draw_in_mm", "sim_min_thickness_mm"),
    integer_fields=("episode", "failed", "deadline_missed"),
)

SIGNATURE_FIELDS = ("sequence", "stamp_ms", *(f"mac_{i}" for i in range(8)))
"""A signed ``morl/weights`` message also carries these (``morl_interfaces.signing``): a sequence number
that grows with every message of a sender, the send time in ms since the epoch, and the HMAC-SHA256
over the weights, sequence and time, as eight 32-bit unsigned integers."""

WEIGHTS = TopicSpec("morl/weights", WEIGHT_FIELDS, integer_fields=SIGNATURE_FIELDS, qos=LATCHED_QOS,
                    optional_fields=SIGNATURE_FIELDS, positional=True)

ACTIVE_WEIGHTS = TopicSpec(
    "morl/active_weights", (*WEIGHT_FIELDS, "effective_episode"), integer_fields=("effective_episode",),
    qos=LATCHED_QOS,
)

STATUS = TopicSpec(
    "morl/status",
    ("episode_count", "epsilon", "sample_episodes", "retrain_count", "last_retrain_end_s",
     "last_retrain_duration_s", "next_episode", "log_degraded", "unlogged_episodes"),
    integer_fields=("episode_count", "sample_episodes", "retrain_count", "next_episode", "log_degraded",
                    "unlogged_episodes"),
    qos=LATCHED_QOS,
)
"""Latched: a press that starts later reads ``next_episode`` (the first id the agent has not seen) and
continues from there. ``log_degraded`` = 1 while the log cannot be written (the agent's log says why);
``unlogged_episodes`` counts the episodes learned in such gaps."""

PRESS_DESCRIPTION = "press/description"
"""Latched ``std_msgs/msg/String``: JSON ``{"bhf_levels_kN": [...], "n_stages": 5, "node": "/press"}``, what
the press offers; an agent with other levels refuses it in one line naming both sets."""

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
