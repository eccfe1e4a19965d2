"""Live system over DDS: decision latency (observation received -> command published) p50/p99 with
and without a retrain running, episodes per second end to end, MCAP bytes per episode.

Press and agent run as separate processes (config/agent.yaml: the learner's defaults, retrain every
50 episodes). Both retrain modes (``retrain_mode`` process and thread) are measured in one run,
alternating, BENCH_ROS_ROUNDS rounds each, so they see the same machine state. Writes bench/results/ros_latency.json.
"""
from __future__ import annotations

import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EPISODES = int(os.environ.get("BENCH_ROS_EPISODES", "300"))
ROUNDS = int(os.environ.get("BENCH_ROS_ROUNDS", "2"))
MODES = ("process", "thread")


def run_once(retrain_mode: str) -> dict | None:
    """One press + agent run; the agent's latency statistics plus throughput and log size."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(101, 200)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               FASTDDS_BUILTIN_TRANSPORTS="UDPv4", AMENT_PREFIX_PATH=os.environ.get("AMENT_PREFIX_PATH", sys.prefix))
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        agent = subprocess.Popen(
            [sys.executable, "-m", "morl_control.ros.agent_node", "--ros-args",
             "--params-file", str(REPO / "config/agent.yaml"),
             "-p", f"log_path:={tmp_path / 'bench.mcap'}", "-p", "checkpoint_path:=''",
             "-p", f"stats_path:={tmp_path / 'stats.json'}", "-p", f"retrain_mode:={retrain_mode}"],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            started = time.monotonic()
            press = subprocess.run(
                [sys.executable, "-m", "sim_node.node", "--ros-args", "--params-file", str(REPO / "config/press.yaml"),
                 "-p", f"episodes:={EPISODES}"], env=env, capture_output=True, text=True, timeout=900)
            if press.returncode != 0:
                print(press.stderr[-2000:], file=sys.stderr)
                return None
            done_line = [line for line in press.stderr.splitlines() + press.stdout.splitlines() if "press done" in line]
            # "press done: N episodes in T s": the press's own clock, from the first episode.
            press_seconds = float(done_line[-1].split(" in ")[1].split(" s")[0]) if done_line else \
                time.monotonic() - started
            time.sleep(1.0)
        finally:
            os.killpg(agent.pid, signal.SIGINT)
            agent.wait(120)
        stats = json.loads((tmp_path / "stats.json").read_text())
        mcap_bytes = (tmp_path / "bench.mcap").stat().st_size
    return {"press_seconds": press_seconds, "stats": stats, "mcap_bytes": mcap_bytes}


def pooled(runs: list[dict], key: str) -> dict:
    """Percentiles over all decisions of all runs of a mode are not recoverable from per-run stats, so
    report the per-run figures and their worst (max) and median."""
    per_run = [{k: run["stats"][key][k] for k in ("decisions", "p50_ms", "p99_ms", "max_ms")} for run in runs]
    p99 = [r["p99_ms"] for r in per_run if r["p99_ms"] is not None]
    return {"runs": per_run, "decisions": sum(r["decisions"] for r in per_run),
            "p50_ms_median": statistics.median(r["p50_ms"] for r in per_run if r["p50_ms"] is not None),
            "p99_ms_median": statistics.median(p99) if p99 else None, "p99_ms_worst": max(p99) if p99 else None,
            "max_ms": max((r["max_ms"] for r in per_run if r["max_ms"] is not None), default=None)}


def main() -> int:
    runs: dict[str, list[dict]] = {mode: [] for mode in MODES}
    for round_ in range(ROUNDS):
        for mode in MODES:  # alternating: slow drifts of the machine's load hit both modes alike
            run = run_once(mode)
            if run is None:
                return 1
            runs[mode].append(run)
            print(f"round {round_} {mode}: idle p99 {run['stats']['idle']['p99_ms']:.2f} ms, "
                  f"retraining p99 {run['stats']['retraining']['p99_ms']:.2f} ms")
    results: dict = {"episodes": EPISODES, "rounds": ROUNDS, "goal_p99_ms": 5.0, "cpu_count": os.cpu_count(),
                     "niceness": os.nice(0)}
    for mode in MODES:
        mode_runs = runs[mode]
        results[mode] = {
            "episodes_per_s": statistics.median(EPISODES / r["press_seconds"] for r in mode_runs),
            "decision_latency_idle_ms": pooled(mode_runs, "idle"),
            "decision_latency_retraining_ms": pooled(mode_runs, "retraining"),
            "retrains": [r["stats"]["retrains"] for r in mode_runs],
            "mcap_bytes_per_episode": statistics.median(r["mcap_bytes"] / EPISODES for r in mode_runs),
        }
    for mode in MODES:
        r = results[mode]
        print(f"{mode}: idle p50/p99 {r['decision_latency_idle_ms']['p50_ms_median']:.2f}/"
              f"{r['decision_latency_idle_ms']['p99_ms_median']:.2f} ms (worst p99 "
              f"{r['decision_latency_idle_ms']['p99_ms_worst']:.2f}), retraining p50/p99 "
              f"{r['decision_latency_retraining_ms']['p50_ms_median']:.2f}/"
              f"{r['decision_latency_retraining_ms']['p99_ms_median']:.2f} ms (worst p99 "
              f"{r['decision_latency_retraining_ms']['p99_ms_worst']:.2f}), {r['episodes_per_s']:.1f} episodes/s, "
              f"retrains {r['retrains']}")
    out = REPO / "bench" / "results" / "ros_latency.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
