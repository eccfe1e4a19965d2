"""QoS that a user can override with ROS's standard parameters, and incompatibility reported with the fix.

Every publisher and subscription of the nodes takes ``qos_overrides.<topic>.<publisher|subscription>.<policy>``
parameters (rclpy ``QoSOverridingOptions``: reliability, durability, history, depth), e.g.
``-p qos_overrides./morl/weights.subscription.durability:=volatile``.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

from rclpy.event_handler import QoSRequestedIncompatibleQoSInfo, SubscriptionEventCallbacks
from rclpy.qos import QoSPolicyKind, qos_policy_name_from_kind
from rclpy.qos_overriding_options import QoSOverridingOptions

OVERRIDABLE_POLICIES = (QoSPolicyKind.RELIABILITY, QoSPolicyKind.DURABILITY, QoSPolicyKind.HISTORY,
                        QoSPolicyKind.DEPTH)
QOS_OVERRIDE_PREFIX = "qos_overrides."
_POLICY_PARAMETER = {"RELIABILITY": "reliability", "DURABILITY": "durability", "HISTORY": "history",
                     "DEPTH": "depth"}
_OTHER_VALUE = {"reliability": ("reliable", "best_effort"), "durability": ("transient_local", "volatile")}


def overridable() -> QoSOverridingOptions:
    return QoSOverridingOptions(OVERRIDABLE_POLICIES)


def incompatible_publisher_hint(topic: str, qos: Any, policy_kind: Any) -> str:
    """One line: which policy of a publisher on ``topic`` does not fit this subscription, and the fix."""
    policy = qos_policy_name_from_kind(policy_kind)
    name = _POLICY_PARAMETER.get(policy, policy.lower())
    ours = getattr(qos, name, None)
    ours_text = getattr(ours, "name", str(ours)).lower() if ours is not None else "?"
    offered = _OTHER_VALUE.get(name, (ours_text, "another value"))
    theirs = offered[1] if offered[0] == ours_text else offered[0]
    return (f"{topic}: a publisher offers an incompatible {name} (this subscription requests {ours_text}); "
            f"publish with {name} {ours_text}, or start this node with "
            f"-p {QOS_OVERRIDE_PREFIX}{topic}.subscription.{name}:={theirs}")


def incompatible_qos_events(topic: Callable[[], str], qos: Callable[[], Any],
                            warn: Callable[[str], None]) -> SubscriptionEventCallbacks:
    """Event callbacks that log :func:`incompatible_publisher_hint` once per new incompatible publisher."""
    seen = {"count": 0}

    def on_incompatible(info: QoSRequestedIncompatibleQoSInfo) -> None:
        if info.total_count > seen["count"]:
            seen["count"] = info.total_count
            warn(incompatible_publisher_hint(topic(), qos(), info.last_policy_kind))

    return SubscriptionEventCallbacks(incompatible_qos=on_incompatible)
