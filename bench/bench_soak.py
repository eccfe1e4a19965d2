"""Soak: >= 3000 episodes over DDS (press and agent as separate processes, paper settings), new
weights every 500 episodes. Samples the agent's memory, threads and open files once a second and
reads its decision-latency p99 per 100 episodes; writes bench/results/soak.json and soak_p99.png.

    python bench/bench_soak.py [--episodes 3000] [--reconfigure-every 500] [--log-rotate-episodes 500]

With ``--log-rotate-episodes N`` the agent rotates its log every N episodes; the run is read back as
one (``read_run``) and its figures are added to soak.json under ``rotated`` (the run without
rotation stays at the top level), with the memory growth of both side by side in ``memory_comparison``.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
RESULTS = REPO / "bench" / "results"
TASKS = [(9.0, 1.0), (3.0, 7.0), (5.0, 5.0), (1.0, 9.0), (7.0, 3.0), (2.0, 8.0), (8.0, 2.0)]


def proc_stats(pid: int) -> dict[str, int]:
    """RSS (kB), threads and open file descriptors of a process, from /proc."""
    status = Path(f"/proc/{pid}/status").read_text().splitlines()
    fields = {line.split(":")[0]: line.split(":")[1].split() for line in status if ":" in line}
    return {"rss_kB": int(fields["VmRSS"][0]), "threads": int(fields["Threads"][0]),
            "fds": len(os.listdir(f"/proc/{pid}/fd"))}


def rss_slope_bytes_per_episode(samples: list[dict], from_episode: int) -> float:
    """Least-squares slope of RSS over episodes after warm-up (less noisy than end minus warm)."""
    import numpy as np

    kept = [s for s in samples if s["episode_count"] >= from_episode]
    if len({s["episode_count"] for s in kept}) < 2:
        return float("nan")
    slope = np.polyfit([s["episode_count"] for s in kept], [s["rss_kB"] for s in kept], 1)[0]
    return round(float(slope) * 1024, 1)


def start(name: str, module: str, params: str, overrides: dict, out: Path) -> subprocess.Popen:
    args = [sys.executable, "-m", module, "--ros-args", "--params-file", str(REPO / "config" / params)]
    for key, value in overrides.items():
        args += ["-p", f"{key}:={value}"]
    log = open(out / f"{name}.log", "wb")
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=REPO)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=3000)
    parser.add_argument("--reconfigure-every", type=int, default=500)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--log-rotate-episodes", type=int, default=0,
                        help="agent parameter log_rotate_episodes (0: one log file, the default)")
    args = parser.parse_args(argv)
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float64MultiArray

    from morl_control.log import find_parts, read_run
    from morl_interfaces.ros_io import from_msg, qos_for, to_msg
    from morl_interfaces.topics import ACTIVE_WEIGHTS, STATUS, WEIGHTS

    work = Path(tempfile.mkdtemp(prefix="soak-"))
    agent = start("agent", "morl_control.ros.agent_node", "agent.yaml", {
        "log_path": work / "soak.mcap", "checkpoint_path": work / "agent.pt", "stats_path": work / "stats.json",
        "w_infeed": TASKS[0][0], "w_thickness": TASKS[0][1], "log_rotate_episodes": args.log_rotate_episodes}, work)
    press = start("press", "sim_node.node", "press.yaml", {"episodes": args.episodes}, work)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("bench_soak")
    status, active = {"episode_count": 0, "sample_episodes": 0}, []
    node.create_subscription(Float64MultiArray, STATUS.name, lambda m: status.update(from_msg(STATUS, m)),
                             qos_for(STATUS))
    node.create_subscription(Float64MultiArray, ACTIVE_WEIGHTS.name,
                             lambda m: active.append(from_msg(ACTIVE_WEIGHTS, m)), qos_for(ACTIVE_WEIGHTS))
    weights_pub = node.create_publisher(Float64MultiArray, WEIGHTS.name, qos_for(WEIGHTS))
    samples, next_task, last_sample = [], 1, 0.0
    started = time.monotonic()
    try:
        while status["episode_count"] < args.episodes:
            rclpy.spin_once(node, timeout_sec=0.05)
            if agent.poll() is not None or time.monotonic() - started > 3600:
                raise RuntimeError(f"agent exited ({agent.poll()}) or soak timed out; see {work}/agent.log")
            if status["episode_count"] >= next_task * args.reconfigure_every - 1:
                w = TASKS[next_task % len(TASKS)]
                weights_pub.publish(to_msg(WEIGHTS, {"w_infeed": w[0], "w_thickness": w[1]}))
                next_task += 1
            if time.monotonic() - last_sample >= 1.0:
                last_sample = time.monotonic()
                samples.append({"t_s": round(last_sample - started, 2), "episode_count": status["episode_count"],
                                "sample_episodes": status["sample_episodes"], **proc_stats(agent.pid)})
        elapsed = time.monotonic() - started
    finally:
        for proc in (press, agent):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        codes = [proc.wait(120) for proc in (press, agent)]
        node.destroy_node()
        rclpy.try_shutdown()
    stats = json.loads((work / "stats.json").read_text())
    log = read_run(work / "soak.mcap")  # the first file and its parts, if rotated
    log_files = len(find_parts(work / "soak.mcap"))
    windows = stats["windows"]

    def at(episodes: int) -> dict:
        return min(samples, key=lambda s: abs(s["episode_count"] - episodes))

    warm, end = at(args.reconfigure_every), samples[-1]
    d_bytes_per_episode = (6 * 4 + 5 + 2) * 8  # observations, actions, rewards (float64/int64)
    grown_episodes = max(end["sample_episodes"] - warm["sample_episodes"], 1)
    rss_growth_kB = end["rss_kB"] - warm["rss_kB"]
    p99 = [w["p99_ms"] for w in windows]
    half = len(p99) // 2
    summary = {
        "episodes": status["episode_count"], "elapsed_s": round(elapsed, 1),
        "episodes_per_s": round(status["episode_count"] / elapsed, 1),
        "exit_codes": {"press": codes[0], "agent": codes[1]},
        "log": {"complete_episodes": log.recovery.complete_episodes, "finished": log.recovery.finished,
                "damaged": log.recovery.damaged, "discarded": len(log.discarded),
                "weights_changes": [(c.effective_episode, c.weights) for c in log.weights_changes],
                "retrains": len(log.retrain_events), "files": log_files,
                "log_rotate_episodes": args.log_rotate_episodes},
        "agent": {"rejected_messages": stats["rejected_messages"], "discarded_episodes": stats["discarded_episodes"],
                  "retrains": stats["retrains"]},
        "memory": {"rss_kB_at_warm": warm["rss_kB"], "rss_kB_at_end": end["rss_kB"], "rss_growth_kB": rss_growth_kB,
                   "from_episode": warm["episode_count"], "to_episode": end["episode_count"],
                   "growth_bytes_per_episode": round(rss_growth_kB * 1024 / grown_episodes, 1),
                   "sample_set_bytes_per_episode": d_bytes_per_episode,
                   "rss_slope_bytes_per_episode": rss_slope_bytes_per_episode(samples, warm["episode_count"]),
                   "note": "D grows by doubling its capacity; the MCAP writer keeps one chunk index per episode"
                           + (f" of the open part (a new part every {args.log_rotate_episodes} episodes)"
                              if args.log_rotate_episodes else "")},
        "threads": {"min_after_warm": min(s["threads"] for s in samples if s["episode_count"] >= warm["episode_count"]),
                    "max_after_warm": max(s["threads"] for s in samples if s["episode_count"] >= warm["episode_count"]),
                    "end": end["threads"]},
        "fds": {"min_after_warm": min(s["fds"] for s in samples if s["episode_count"] >= warm["episode_count"]),
                "max_after_warm": max(s["fds"] for s in samples if s["episode_count"] >= warm["episode_count"]),
                "end": end["fds"]},
        "latency_p99_ms": {"first_half_median": float(sorted(p99[:half])[half // 2]) if half else None,
                           "second_half_median": float(sorted(p99[half:])[(len(p99) - half) // 2]) if p99 else None,
                           "max": max(p99) if p99 else None, "run_p99_idle": stats["idle"]["p99_ms"],
                           "run_p99_retraining": stats["retraining"]["p99_ms"]},
        "windows": windows, "samples": samples,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    result_path, figure_name = args.out / "soak.json", "soak_p99.png"
    if args.log_rotate_episodes:  # keep the run without rotation; add this one beside it
        figure_name = "soak_rotated_p99.png"
        base = json.loads(result_path.read_text()) if result_path.exists() else {}
        base["rotated"] = summary
        if "memory" in base:
            base["memory_comparison"] = {
                "one_file": {k: base["memory"].get(k, rss_slope_bytes_per_episode(base["samples"],
                                                                                   base["memory"]["from_episode"])
                            if k == "rss_slope_bytes_per_episode" else None)
                    for k in ("growth_bytes_per_episode", "rss_slope_bytes_per_episode", "rss_growth_kB",
                                                             "from_episode", "to_episode")},
                f"rotate_every_{args.log_rotate_episodes}": {
                    k: summary["memory"][k] for k in ("growth_bytes_per_episode", "rss_slope_bytes_per_episode",
                                                       "rss_growth_kB",
                                                       "from_episode", "to_episode")},
                "sample_set_bytes_per_episode": d_bytes_per_episode}
        result_path.write_text(json.dumps(base, indent=1))
    else:
        result_path.write_text(json.dumps(summary, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax1.plot([w["episode_count"] for w in windows], p99, "o-", label="p99")
    ax1.plot([w["episode_count"] for w in windows], [w["p50_ms"] for w in windows], ".-", label="p50")
    for k in range(1, args.episodes // args.reconfigure_every):
        ax1.axvline(k * args.reconfigure_every, color="grey", lw=0.5)
    ax1.set_ylabel("decision latency [ms]")
    ax1.legend()
    ax2.plot([s["episode_count"] for s in samples], [s["rss_kB"] / 1024 for s in samples], label="agent RSS [MiB]")
    ax2.set_xlabel("episodes")
    ax2.set_ylabel("RSS [MiB]")
    ax1.set_title("soak: decision latency per 100 episodes (grey: reconfigurations) and memory")
    fig.tight_layout()
    fig.savefig(args.out / figure_name, dpi=100)
    for key in ("episodes", "elapsed_s", "episodes_per_s", "exit_codes", "memory", "threads", "fds", "latency_p99_ms"):
        print(f"{key}: {summary[key]}")
    print(f"log: {summary['log']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
