"""Burst: 1000 morl/weights messages within one second to a running agent (press and agent as
separate processes over DDS). Measures whether the agent stays responsive (episodes keep flowing,
decision latency) and that the last weights sent are the ones put in force; writes
bench/results/burst.json.

    python bench/bench_burst.py [--messages 1000] [--seconds 1.0]
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_soak import RESULTS, start  # noqa: E402  (same process helpers, same environment)

os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--messages", type=int, default=1000)
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float64MultiArray

    from morl_control.log import read_log
    from morl_interfaces.ros_io import from_msg, qos_for, to_msg
    from morl_interfaces.topics import ACTIVE_WEIGHTS, EPISODE_RESULT, STATUS, WEIGHTS

    work = Path(tempfile.mkdtemp(prefix="burst-"))
    agent = start("agent", "morl_control.ros.agent_node", "agent.yaml", {
        "log_path": work / "burst.mcap", "checkpoint_path": work / "agent.pt", "stats_path": work / "stats.json"}, work)
    press = start("press", "sim_node.node", "press.yaml", {"episodes": 0}, work)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("bench_burst")
    status, active, results = {"episode_count": 0}, [], []
    node.create_subscription(Float64MultiArray, STATUS.name, lambda m: status.update(from_msg(STATUS, m)),
                             qos_for(STATUS))
    node.create_subscription(Float64MultiArray, ACTIVE_WEIGHTS.name,
                             lambda m: active.append((time.monotonic(), from_msg(ACTIVE_WEIGHTS, m))),
                             qos_for(ACTIVE_WEIGHTS))
    node.create_subscription(Float64MultiArray, EPISODE_RESULT.name,
                             lambda m: results.append(time.monotonic()), qos_for(EPISODE_RESULT))
    publisher = node.create_publisher(Float64MultiArray, WEIGHTS.name, qos_for(WEIGHTS))

    def spin_for(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.01)

    try:
        while status["episode_count"] < 100:
            spin_for(0.1)
            if agent.poll() is not None:
                raise RuntimeError(f"agent exited; see {work}/agent.log")
        spin_for(2.0)
        before = len(results)
        rng = random.Random(0)
        sent = [(rng.uniform(0.5, 9.5), 0.0) for _ in range(args.messages - 1)]
        sent = [(w, 10.0 - w) for w, _ in sent] + [(1.25, 8.75)]  # the last one: distinctive
        burst_start = time.monotonic()
        for index, (w_infeed, w_thickness) in enumerate(sent):
            publisher.publish(to_msg(WEIGHTS, {"w_infeed": w_infeed, "w_thickness": w_thickness}))
            while time.monotonic() < burst_start + (index + 1) * args.seconds / args.messages:
                rclpy.spin_once(node, timeout_sec=0)
        burst_end = time.monotonic()
        during = len(results) - before
        deadline = time.monotonic() + 30
        while not (active and active[-1][1]["w_infeed"] == 1.25) and time.monotonic() < deadline:
            spin_for(0.01)
        confirmed = active[-1][0] - burst_end if active and active[-1][1]["w_infeed"] == 1.25 else None
        spin_for(2.0)
        after_rate = sum(1 for t in results if t > burst_end + 0.5) / 1.5
        before_rate = sum(1 for t in results if burst_start - 2.0 <= t < burst_start) / 2.0
    finally:
        for proc in (press, agent):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        codes = [proc.wait(120) for proc in (press, agent)]
        node.destroy_node()
        rclpy.try_shutdown()
    log = read_log(work / "burst.mcap")
    stats = json.loads((work / "stats.json").read_text())
    final = log.weights_changes[-1]
    summary = {
        "messages_sent": len(sent), "burst_s": round(burst_end - burst_start, 3),
        "received_by_agent": len(log.weights_requests),
        "last_sent": sent[-1], "in_force_at_end": final.weights, "effective_episode": final.effective_episode,
        "applied_last": tuple(final.weights) == sent[-1],
        "confirmation_after_burst_s": None if confirmed is None else round(confirmed, 3),
        "episodes_during_burst": during, "episodes_per_s_before": before_rate, "episodes_per_s_after": after_rate,
        "weights_changes_in_log": len(log.weights_changes), "log_damaged": log.recovery.damaged,
        "decision_p99_ms": stats["idle"]["p99_ms"], "exit_codes": {"press": codes[0], "agent": codes[1]},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "burst.json").write_text(json.dumps(summary, indent=1))
    for key, value in summary.items():
        print(f"{key}: {value}")
    return 0 if summary["applied_last"] else 1


if __name__ == "__main__":
    sys.exit(main())
