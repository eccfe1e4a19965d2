"""``reconfigure`` / ``morl-reconfigure``: push new objective weights to a running agent.

Publishes ``morl/weights`` (latched, so an agent that starts later still receives them), then waits
until ``morl/active_weights`` reports the same weights in force (proportional weights count as the
same: the scalarizations normalize them) and prints the episode they took effect. With ``--key-file``
the message is signed (HMAC-SHA256, :mod:`morl_interfaces.signing`; sequence and stamp = the time in ms),
for an agent that has the same key configured. Exit status: 0 confirmed (or sent, with ``--no-wait``),
1 timed out, 2 invalid weights or key file.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from morl_interfaces.scalarization import check_weights, same_preference
from morl_interfaces.signing import KeyFileError, load_key, sign_weights
from morl_interfaces.topics import ACTIVE_WEIGHTS, WEIGHTS, MessageError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reconfigure", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--w-infeed", type=float, required=True, help="weight of material efficiency")
    parser.add_argument("--w-thickness", type=float, required=True, help="weight of wall thickness")
    parser.add_argument("--timeout", type=float, default=30.0,
                        help="seconds to wait for morl/active_weights to confirm (default 30)")
    parser.add_argument("--no-wait", action="store_true", help="publish and exit without waiting")
    parser.add_argument("--key-file", type=Path, default=None,
                        help="sign the weights with the HMAC key in this file (the agent's weights_key_file)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    import rclpy
    from rclpy.utilities import remove_ros_args
    from std_msgs.msg import Float64MultiArray

    from morl_interfaces.ros_io import discovery_summary, from_msg, init_node_process, qos_for, to_msg

    argv = list(sys.argv if argv is None else ["reconfigure", *argv])
    parser = build_parser()
    args = parser.parse_args(remove_ros_args(argv)[1:])
    try:
        weights = check_weights(args.w_infeed, args.w_thickness)
    except ValueError as exc:
        print(f"reconfigure: invalid weights: {exc}", file=sys.stderr)
        return 2
    values = {"w_infeed": float(weights[0]), "w_thickness": float(weights[1])}
    if args.key_file is not None:
        try:
            key = load_key(args.key_file)
        except KeyFileError as exc:
            print(f"reconfigure: {exc}", file=sys.stderr)
            return 2
        now_ms = time.time_ns() // 1_000_000
        values = sign_weights(key, values["w_infeed"], values["w_thickness"], sequence=now_ms, stamp_ms=now_ms)

    status = init_node_process("reconfigure", argv, parser)
    if status is not None:
        return status
    node = rclpy.create_node("reconfigure")
    confirmed: dict[str, float] = {}

    def on_active(msg: Float64MultiArray) -> None:
        try:
            active = from_msg(ACTIVE_WEIGHTS, msg)
        except MessageError as exc:
            node.get_logger().warning(f"ignoring malformed active weights: {exc}")
            return
        if same_preference([active["w_infeed"], active["w_thickness"]], weights):
            confirmed.update(active)

    try:
        publisher = node.create_publisher(Float64MultiArray, WEIGHTS.name, qos_for(WEIGHTS))
        node.create_subscription(Float64MultiArray, ACTIVE_WEIGHTS.name, on_active, qos_for(ACTIVE_WEIGHTS))
        # Wait briefly for the agent so the sample is delivered live; latching covers a later agent.
        deadline = time.monotonic() + min(args.timeout, 5.0)
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        publisher.publish(to_msg(WEIGHTS, values))
        signed = f", signed (sequence {values['sequence']})" if "sequence" in values else ""
        print(f"reconfigure: published w_infeed={weights[0]:g} w_thickness={weights[1]:g}{signed}", flush=True)
        if args.no_wait:
            # Keep the latched sample alive long enough to reach matched subscribers.
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
            return 0
        deadline = time.monotonic() + args.timeout
        while not confirmed and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        if not confirmed:
            print(f"reconfigure: no confirmation on {ACTIVE_WEIGHTS.name} within {args.timeout:g} s "
                  f"(is the agent running, in this ROS_DOMAIN_ID and namespace? {discovery_summary()}; "
                  f"an agent with weights_key_file rejects unsigned or mis-signed weights)", file=sys.stderr)
            return 1
        print(f"reconfigure: active from episode {confirmed['effective_episode']}", flush=True)
        return 0
    except KeyboardInterrupt:
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
