"""Live faults over DDS, press and agent as separate processes, each fault in its own DDS domain and
folder: the agent's log on a full disk, kill -9 of the agent and a restart, a press restarted with its
defaults, the agent stopped for 10 s, a foreign commander, foreign unsigned weights with a key configured.
Writes bench/results/faults.json (what each fault cost and what the log and checkpoint hold).

    python bench/bench_faults.py [--only disk_full,kill9,...] [--keep]

The full-disk fault mounts a 1 MB tmpfs (root only; skipped with a message otherwise).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import with_machine  # noqa: E402  (bench scripts run as `python bench/bench_faults.py`)

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("FASTDDS_BUILTIN_TRANSPORTS", "UDPv4")
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
os.environ["PYTHONUNBUFFERED"] = "1"
os.environ.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
BASE_DOMAIN = random.SystemRandom().randint(101, 190)  # one private domain per fault: base + index
SCENARIOS = ("disk_full", "kill9", "press_restart", "agent_stopped", "foreign_commander", "unsigned_weights")
AGENT_FAST_START = ("weights_discovery_s:=0.3",)


class Proc:
    """A node process in its own session (signals reach only it), output to ``<folder>/<name>.log``."""

    def __init__(self, name: str, module: str, params: dict[str, Any], folder: Path, domain: int,
                 params_file: str | None = None, extra: tuple[str, ...] = ()):
        args = [sys.executable, "-m", module, *extra]
        if params or params_file:
            args.append("--ros-args")
        if params_file:
            args += ["--params-file", str(REPO / "config" / params_file)]
        for key, value in params.items():
            args += ["-p", f"{key}:={value}"]
        self.name = name
        self.log_path = folder / f"{name}.log"
        self._log = open(self.log_path, "wb")
        self.started = time.monotonic()
        self.popen = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO,
                                      env={**os.environ, "ROS_DOMAIN_ID": str(domain)}, start_new_session=True)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def send(self, sig: int) -> None:
        if self.alive():
            os.killpg(self.popen.pid, sig)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 60.0) -> int | None:
        self.send(sig)
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return None

    def kill(self) -> None:
        if self.alive():
            try:
                os.killpg(self.popen.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.popen.wait(10)


class Bus:
    """The bench's own DDS participant on one domain: status, results, observations, commands and active
    weights with their arrival times; further nodes (an intruder) on the same executor."""

    def __init__(self, domain: int):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Float64MultiArray

        from morl_interfaces.ros_io import from_msg, qos_for
        from morl_interfaces.topics import ACTIVE_WEIGHTS, BHF_COMMAND, EPISODE_RESULT, OBSERVATION, STATUS

        self.rclpy = rclpy
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes: list[Any] = []
        self.node = self.make_node("bench_faults")
        self.seen: dict[str, list[tuple[float, dict]]] = {}
        for spec in (STATUS, EPISODE_RESULT, OBSERVATION, BHF_COMMAND, ACTIVE_WEIGHTS):
            series: list[tuple[float, dict]] = []
            self.seen[spec.name] = series
            self.node.create_subscription(
                Float64MultiArray, spec.name,
                lambda m, spec=spec, series=series: series.append((time.monotonic(), from_msg(spec, m))),
                qos_for(spec))

    def make_node(self, name: str):
        node = self.rclpy.create_node(name, context=self.context)
        self.executor.add_node(node)
        self.nodes.append(node)
        return node

    def remove(self, node) -> None:
        self.executor.remove_node(node)
        self.nodes.remove(node)
        node.destroy_node()

    def spin_until(self, predicate: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return predicate()

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def status(self) -> dict:
        return self.seen["morl/status"][-1][1] if self.seen["morl/status"] else {"episode_count": 0}

    def count(self) -> int:
        return int(self.status()["episode_count"])

    def first_after(self, topic: str, t: float, where: Callable[[dict], bool] = lambda v: True) -> tuple | None:
        return next(((s, v) for s, v in self.seen[topic] if s >= t and where(v)), None)

    def close(self) -> None:
        for node in list(self.nodes):
            self.remove(node)
        self.executor.shutdown()
        self.rclpy.try_shutdown(context=self.context)


def since(t0: float, t1: float | None) -> float | None:
    return None if t1 is None else round(t1 - t0, 2)


def wait_for_output(proc: Proc, bus: Bus, text: str, timeout: float) -> float | None:
    """The time ``text`` first appears in ``proc``'s output (spinning the bus meanwhile), or None."""
    found: list[float] = []

    def seen() -> bool:
        if text in proc.output():
            found.append(time.monotonic())
            return True
        return False

    if bus.spin_until(seen, timeout) and found:
        return found[0]
    return None


def agent(name: str, folder: Path, domain: int, log: Path | None, **params: Any) -> Proc:
    values = {"checkpoint_path": folder / "agent.pt", "stats_path": folder / f"{name}-stats.json",
              **dict(p.split(":=") for p in AGENT_FAST_START), **params}
    if log is not None:
        values["log_path"] = log
    return Proc(name, "morl_control.ros.agent_node", values, folder, domain, params_file="agent.yaml")


def press(name: str, folder: Path, domain: int, **params: Any) -> Proc:
    return Proc(name, "sim_node.node", params, folder, domain)  # the press's defaults unless told


def standard_readers(path: Path) -> dict[str, Any]:
    """Whether rosbags' AnyReader and mcap's default reader open ``path`` and read every message."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out: dict[str, Any] = {}
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            out["anyreader_messages"] = sum(1 for _ in reader.messages())
        out["anyreader_opens"] = True
    except Exception as exc:  # what a user of the reader meets
        out["anyreader_opens"], out["anyreader_error"] = False, f"{type(exc).__name__}: {exc}"[:160]
    try:
        with open(path, "rb") as f:
            out["mcap_messages"] = sum(1 for _ in make_reader(f).iter_messages())
        out["mcap_reader_opens"] = True
    except Exception as exc:
        out["mcap_reader_opens"], out["mcap_error"] = False, f"{type(exc).__name__}: {exc}"[:160]
    return out


def checkpoint_counts(path: Path) -> dict[str, Any]:
    from morl_control.learning.checkpoint import load_checkpoint

    learner, extra = load_checkpoint(path)
    return {"episode_count": learner.episode_count, "unlogged_count": int(extra.get("unlogged_count", 0))}


def stats_of(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    stats = json.loads(path.read_text())
    return {k: stats.get(k) for k in ("episodes", "rejected_messages", "duplicate_messages", "discarded_episodes",
                                      "unlogged_episodes", "retrains")}


def stop_all(*procs: Proc) -> dict[str, int | None]:
    return {p.name: p.stop() for p in procs}


def tracebacks(*procs: Proc) -> int:
    return sum(p.output().count("Traceback") for p in procs)


# ---------------------------------------------------------------------------------------------- faults
def disk_full(folder: Path, domain: int, bus: Bus) -> dict[str, Any]:
    from morl_control.log import is_finished, read_run

    disk = folder / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True,
                             text=True) if os.geteuid() == 0 else None
    if mounted is None or mounted.returncode != 0:
        why = "not root" if mounted is None else (mounted.stderr.strip() or f"mount exited {mounted.returncode}")
        print(f"disk_full: skipped, cannot mount a 1 MB tmpfs ({why})")
        return {"skipped": f"cannot mount a 1 MB tmpfs: {why}"}
    try:
        a = agent("agent", folder, domain, disk / "run.mcap", checkpoint_period=20)
        p = press("press", folder, domain)
        if not bus.spin_until(lambda: bus.count() >= 20, 120):
            raise RuntimeError(f"no episodes; see {a.log_path}")
        filled_at = bus.count()
        t_five = bus.first_after("morl/status", 0.0, lambda v: v["episode_count"] >= 5)[0]
        rate_before = (filled_at - 5) / (time.monotonic() - t_five)
        free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
        filler = disk / "filler.bin"
        t_fill = time.monotonic()
        with open(filler, "wb") as f:
            f.write(b"\0" * max(free - 20_000, 0))  # leave a few episodes' worth
        if not bus.spin_until(lambda: bus.status().get("log_degraded") == 1, 60):
            raise RuntimeError(f"the log never turned degraded; see {a.log_path}")
        full_at, t_full = bus.count(), time.monotonic()
        bus.spin_for(15.0)
        during = bus.count() - full_at
        alive_when_full = a.alive() and bus.status().get("log_degraded") == 1
        filler.unlink()
        t_free = time.monotonic()
        t_resumed = wait_for_output(a, bus, "log resumed", 60)
        resumed_at = bus.count()
        bus.spin_until(lambda: bus.count() >= resumed_at + 20, 60)
        t_status_ok = bus.first_after("morl/status", t_free, lambda v: v["log_degraded"] == 0)
        codes = stop_all(p, a)
        counts = checkpoint_counts(folder / "agent.pt")
        run = read_run(disk / "run.mcap")
        files = sorted(disk.glob("*.mcap"))
        logged = len(run.episodes)
        return {
            "tmpfs_bytes": 1 << 20, "filler_leaves_bytes": 20_000,
            "episodes_before_filling": filled_at, "episodes_before_full": full_at,
            "seconds_filling_to_degraded": since(t_fill, t_full),
            "episodes_per_s_before_full": round(rate_before, 1),
            "full_s": 15.0, "episodes_during_full": during, "episodes_per_s_during_full": round(during / 15.0, 1),
            "agent_up_while_full": alive_when_full,
            "enospc_reports": a.output().count("no space left on device (ENOSPC)"),
            "seconds_free_to_log_resumed": since(t_free, t_resumed),
            "seconds_free_to_status_ok": since(t_free, t_status_ok[0] if t_status_ok else None),
            "episodes_at_stop": bus.count(),
            "log": {"files": [f.name for f in files], "episodes_in_log_parts": logged,
                    "discarded": len(run.discarded), "all_finished": all(is_finished(f) for f in files),
                    "standard_readers": {f.name: standard_readers(f) for f in files}},
            "checkpoint": {**counts, "logged_plus_unlogged": logged + counts["unlogged_count"],
                           "count_equals_logged_plus_unlogged": counts["episode_count"] == logged
                           + counts["unlogged_count"]},
            "exit_codes": codes, "tracebacks": tracebacks(a, p),
        }
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def kill9(folder: Path, domain: int, bus: Bus) -> dict[str, Any]:
    from morl_control.log import read_run

    log = folder / "run.mcap"
    a = agent("agent1", folder, domain, log)
    p = press("press", folder, domain)
    if not bus.spin_until(lambda: bus.count() >= 130, 180):  # past the checkpoint at 100
        raise RuntimeError(f"no episodes; see {a.log_path}")
    a.kill()  # SIGKILL: no footer, checkpoint up to checkpoint_period episodes old
    killed_at = bus.count()
    before = standard_readers(log)
    bus.spin_for(1.0)
    a2 = agent("agent2", folder, domain, log)
    t0 = a2.started
    bus.spin_until(lambda: bus.first_after("morl/status", t0) is not None, 120)
    first_status = bus.first_after("morl/status", t0)
    bus.spin_until(lambda: bus.first_after("press/bhf_command", t0) is not None, 120)
    first_command = bus.first_after("press/bhf_command", t0)
    resumed_count = first_status[1]["episode_count"] if first_status else None
    bus.spin_until(lambda: bus.count() > (resumed_count or killed_at), 60)
    first_learned = bus.first_after("morl/status", t0, lambda v: v["episode_count"] > (resumed_count or killed_at))
    bus.spin_until(lambda: bus.count() >= killed_at + 30, 90)
    codes = stop_all(p, a2)
    recovered = re.search(r"recovered (\d+) episodes", a2.output())
    files = sorted(folder.glob("*.mcap"))
    readers = {f.name: standard_readers(f) for f in files}
    run = read_run(log)
    counts = checkpoint_counts(folder / "agent.pt")
    return {
        "checkpoint_period": 100, "episodes_before_kill": killed_at,
        "killed_log_before_restart": before,
        "seconds_restart_to_first_status": since(t0, first_status[0] if first_status else None),
        "seconds_restart_to_first_decision": since(t0, first_command[0] if first_command else None),
        "seconds_restart_to_first_learned_episode": since(t0, first_learned[0] if first_learned else None),
        "episode_count_at_restart": resumed_count,
        "recovered_from_log": int(recovered.group(1)) if recovered else None,
        "finished_copy_made": "that a previous run left unfinished" in a2.output(),
        "files": sorted(f.name for f in folder.iterdir() if ".mcap" in f.name),
        "standard_readers": readers,
        "every_mcap_opens": all(r["anyreader_opens"] and r["mcap_reader_opens"] for r in readers.values()),
        "checkpoint": counts, "episodes_in_logs": len(run.episodes), "discarded_in_logs": len(run.discarded),
        "discarded_reasons": sorted({v.split(":")[0] for v in run.discarded.values()}),
        "exit_codes": codes, "tracebacks": tracebacks(a2, p),
    }


def kill_inside_an_episode(p: Proc, bus: Bus) -> tuple[int, int]:
    """SIGKILL ``p`` once the agent has answered a stage past the first of an episode; (episode, stage)."""
    observations, commands = bus.seen["press/observation"], bus.seen["press/bhf_command"]
    while True:
        p.send(signal.SIGSTOP)
        bus.spin_for(0.3)  # what it sent arrives, and the agent's answer
        last = observations[-1][1]
        if 1 <= last["stage"] < 5 and any((v["episode"], v["stage"]) == (last["episode"], last["stage"])
                                          for _, v in commands[-3:]):
            p.kill()
            return int(last["episode"]), int(last["stage"])
        p.send(signal.SIGCONT)
        bus.spin_for(0.05 * random.random())


def press_restart(folder: Path, domain: int, bus: Bus, cycles: int = 4) -> dict[str, Any]:
    """``cycles`` times: the press killed inside an episode, a new one started with default parameters."""
    from morl_control.log import read_log

    a = agent("agent", folder, domain, folder / "run.mcap")
    presses = [press("press0", folder, domain)]
    if not bus.spin_until(lambda: bus.count() >= 30, 120):
        raise RuntimeError(f"no episodes; see {a.log_path}")
    trials = []
    for cycle in range(1, cycles + 1):
        killed_episode, killed_stage = kill_inside_an_episode(presses[-1], bus)
        bus.spin_for(0.5)
        before, next_episode = bus.count(), bus.status().get("next_episode")
        rejected_before = a.output().count("rejected observation")
        p = press(f"press{cycle}", folder, domain)  # default parameters
        presses.append(p)
        t0 = p.started
        bus.spin_until(lambda: bus.first_after("morl/status", t0, lambda v: v["episode_count"] > before)  # noqa: B023
                       is not None, 90)
        first_obs = bus.first_after("press/observation", t0)
        first_learned = bus.first_after("morl/status", t0, lambda v: v["episode_count"] > before)  # noqa: B023
        bus.spin_until(lambda: bus.count() >= before + 10, 60)  # noqa: B023
        output = a.output()
        rejected = [line.split("]: ", 1)[-1] for line in output.splitlines() if "rejected observation" in line]
        first_id = int(first_obs[1]["episode"]) if first_obs else None
        trials.append({
            "killed_in_episode": killed_episode, "killed_at_stage": killed_stage,
            "agent_status_next_episode": next_episode, "new_press_first_episode": first_id,
            "ids_collide": first_id is not None and first_id <= killed_episode,
            "seconds_start_to_first_learned_episode": since(t0, first_learned[0] if first_learned else None),
            "rejected_observations": output.count("rejected observation") - rejected_before,
            "first_rejection": rejected[rejected_before][:160] if len(rejected) > rejected_before else None,
        })
    codes = stop_all(presses[-1], a)
    stats = stats_of(folder / "agent-stats.json")
    log = read_log(folder / "run.mcap")
    collided = [t for t in trials if t["ids_collide"]]
    seconds = [t["seconds_start_to_first_learned_episode"] for t in trials]
    return {
        "press_stopped_by": "SIGKILL inside an episode (stage 1 to 4, after the agent answered it)",
        "restarts": cycles, "restarts_with_id_collision": len(collided),
        "seconds_start_to_first_learned_episode": {"min": min(seconds), "max": max(seconds)},
        "seconds_with_collision": [t["seconds_start_to_first_learned_episode"] for t in collided],
        "seconds_without_collision": [t["seconds_start_to_first_learned_episode"] for t in trials
                                      if not t["ids_collide"]],
        "agent_rejected_messages": stats.get("rejected_messages"), "agent_discarded": stats.get("discarded_episodes"),
        "discarded_reasons": {str(k): v[:160] for k, v in log.discarded.items()},
        "trials": trials, "exit_codes": codes, "tracebacks": tracebacks(a, presses[-1]),
    }


def agent_stopped(folder: Path, domain: int, bus: Bus) -> dict[str, Any]:
    from morl_control.log import read_log

    a = agent("agent", folder, domain, folder / "run.mcap")
    p = press("press", folder, domain)
    if not bus.spin_until(lambda: bus.count() >= 30, 120):
        raise RuntimeError(f"no episodes; see {a.log_path}")
    before = bus.count()
    a.send(signal.SIGSTOP)
    bus.spin_for(10.0)
    a.send(signal.SIGCONT)
    t_cont = time.monotonic()
    bus.spin_until(lambda: bus.first_after("morl/status", t_cont, lambda v: v["episode_count"] > before) is not None,
                   60)
    learned = bus.first_after("morl/status", t_cont, lambda v: v["episode_count"] > before)
    result = bus.first_after("press/episode_result", t_cont)
    bus.spin_until(lambda: bus.count() >= before + 20, 60)
    codes = stop_all(p, a)
    output = a.output()
    stall = re.search(r"the agent itself stalled for ([\d.]+) s", output)
    stats = stats_of(folder / "agent-stats.json")
    log = read_log(folder / "run.mcap")
    return {
        "stopped_s": 10.0, "episodes_before": before, "stall_logged": stall is not None,
        "stall_line_seconds": float(stall.group(1)) if stall else None,
        "no_press_message_logged": "no press message" in output,
        "episodes_discarded": stats.get("discarded_episodes"), "discarded_in_log": len(log.discarded),
        "duplicate_messages": stats.get("duplicate_messages"), "rejected_messages": stats.get("rejected_messages"),
        "seconds_sigcont_to_next_result": since(t_cont, result[0] if result else None),
        "seconds_sigcont_to_next_learned_episode": since(t_cont, learned[0] if learned else None),
        "exit_codes": codes, "tracebacks": tracebacks(a, p),
    }


def foreign_commander(folder: Path, domain: int, bus: Bus) -> dict[str, Any]:
    from std_msgs.msg import Float64MultiArray

    from morl_control.log import read_log
    from morl_interfaces.facts import N_STAGES
    from morl_interfaces.ros_io import from_msg, qos_for, to_msg
    from morl_interfaces.topics import BHF_COMMAND, OBSERVATION

    a = agent("agent", folder, domain, folder / "run.mcap")
    p = press("press", folder, domain)
    if not bus.spin_until(lambda: bus.count() >= 5, 120):
        raise RuntimeError(f"no episodes; see {a.log_path}")
    intruder = bus.make_node("intruder")
    publisher = intruder.create_publisher(Float64MultiArray, BHF_COMMAND.name, qos_for(BHF_COMMAND))
    sent = {"n": 0, "first_episode": None}

    def race(msg) -> None:  # answer every pending stage at once with 140 kN, before the agent decides
        obs = from_msg(OBSERVATION, msg)
        if obs["stage"] < N_STAGES:
            publisher.publish(to_msg(BHF_COMMAND, {"episode": obs["episode"], "stage": obs["stage"], "bhf_kN": 140.0}))
            sent["n"] += 1
            if sent["first_episode"] is None:
                sent["first_episode"] = int(obs["episode"]) + 1  # the first episode it races from its start
    intruder.create_subscription(Float64MultiArray, OBSERVATION.name, race, qos_for(OBSERVATION))
    start = bus.count()
    bus.spin_until(lambda: bus.count() >= start + 150, 180)
    last = max(v["episode"] for _, v in bus.seen["press/observation"]) - 1  # the last one it raced whole
    bus.remove(intruder)
    codes = stop_all(p, a)
    done = re.search(r"(\d+) commands from (\d+) unpaired publishers", p.output())
    log = read_log(folder / "run.mcap")
    first = sent["first_episode"] if sent["first_episode"] is not None else last + 1
    raced = [r for r in log.episodes if first <= r.episode <= last]
    stages = differ = agent_140 = 0
    for record in raced:
        for k in range(N_STAGES):
            stages += 1
            agent_140 += record.bhf_kN[k] == 140.0
            differ += record.observations[k + 1, 3] != record.bhf_kN[k]
    return {
        "intruder_commands_sent": sent["n"], "episodes_raced": len(raced),
        "stages_run": stages, "stages_applied_differs_from_agent_command": int(differ),
        "stages_agent_itself_chose_140kN": int(agent_140),
        "press_rejected_intruder_commands": int(done.group(1)) if done else None,
        "press_unpaired_publishers": int(done.group(2)) if done else None,
        "press_rejecting_lines": p.output().count("rejecting commands from /intruder"),
        "press_done_line": (re.search(r"press done: .*", p.output()) or [None])[0],
        "exit_codes": codes, "tracebacks": tracebacks(a, p),
    }


def unsigned_weights(folder: Path, domain: int, bus: Bus) -> dict[str, Any]:
    from std_msgs.msg import Float64MultiArray

    from morl_interfaces.ros_io import qos_for
    from morl_interfaces.topics import WEIGHTS

    key = folder / "weights.key"
    key.write_text(secrets.token_hex(32) + "\n")
    key.chmod(0o600)
    a = agent("agent", folder, domain, folder / "run.mcap", weights_key_file=key)
    p = press("press", folder, domain)
    active = bus.seen["morl/active_weights"]
    if not bus.spin_until(lambda: bool(active) and bus.count() >= 5, 120):
        raise RuntimeError(f"no episodes; see {a.log_path}")
    initial = (active[-1][1]["w_infeed"], active[-1][1]["w_thickness"])
    foreign = bus.make_node("foreign_tool")
    publisher = foreign.create_publisher(Float64MultiArray, WEIGHTS.name, qos_for(WEIGHTS))
    bus.spin_until(lambda: publisher.get_subscription_count() >= 1, 30)
    msg = Float64MultiArray()
    msg.data = [1e-6, 1e6]
    t_sent = time.monotonic()
    publisher.publish(msg)
    t_rejected = wait_for_output(a, bus, "rejected weights from /morl/weights: ", 30)
    count = bus.count()
    bus.spin_until(lambda: bus.count() >= count + 30, 60)  # episodes under the weights that stay
    kept = [(v["w_infeed"], v["w_thickness"]) for t, v in active if t >= t_sent]
    reason = re.search(r"rejected weights from /morl/weights: (.*)", a.output())
    t_reconfigure = time.monotonic()
    signer = Proc("reconfigure", "morl_control.ros.reconfigure", {}, folder, domain,
                  extra=("--w-infeed", "3", "--w-thickness", "7", "--key-file", str(key)))
    bus.spin_until(lambda: not signer.alive(), 60)
    bus.spin_until(lambda: (active[-1][1]["w_infeed"], active[-1][1]["w_thickness"]) == (3.0, 7.0), 30)
    applied = bus.first_after("morl/active_weights", t_reconfigure,
                              lambda v: (v["w_infeed"], v["w_thickness"]) == (3.0, 7.0))
    bus.remove(foreign)
    codes = stop_all(p, a)
    return {
        "key_file_mode": "600", "active_weights_before": initial, "foreign_weights": [1e-6, 1e6],
        "seconds_to_rejection_line": since(t_sent, t_rejected),
        "rejection_reason": reason.group(1)[:160] if reason else None,
        "episodes_after_foreign_weights_checked": bus.count() - count,
        "active_weights_changed_by_foreign": any(w != initial for w in kept),
        "reconfigure_exit_code": signer.popen.returncode,
        "signed_weights_applied": applied is not None,
        "seconds_reconfigure_to_active": since(t_reconfigure, applied[0] if applied else None),
        "signed_effective_episode": applied[1]["effective_episode"] if applied else None,
        "active_weights_at_end": (active[-1][1]["w_infeed"], active[-1][1]["w_thickness"]),
        "exit_codes": codes, "tracebacks": tracebacks(a, p),
    }


FAULTS = {"disk_full": disk_full, "kill9": kill9, "press_restart": press_restart, "agent_stopped": agent_stopped,
          "foreign_commander": foreign_commander, "unsigned_weights": unsigned_weights}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", default=",".join(SCENARIOS), help=f"comma-separated subset of {SCENARIOS}")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--keep", action="store_true", help="keep the work folders (node outputs, logs)")
    args = parser.parse_args(argv)
    chosen = [name.strip() for name in args.only.split(",") if name.strip()]
    unknown = sorted(set(chosen) - set(SCENARIOS))
    if unknown:
        print(f"bench_faults: unknown faults {unknown}; choose from {list(SCENARIOS)}", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="faults-"))
    results: dict[str, Any] = {"load_average_1min_at_start": round(os.getloadavg()[0], 2), "niceness": os.nice(0)}
    started = time.monotonic()
    failed = []
    for index, name in enumerate(SCENARIOS):
        if name not in chosen:
            continue
        folder = work / name
        folder.mkdir()
        bus = Bus(BASE_DOMAIN + index)
        t0 = time.monotonic()
        try:
            results[name] = FAULTS[name](folder, BASE_DOMAIN + index, bus)
        except Exception as exc:  # a fault that did not run as planned is recorded, the others still run
            results[name] = {"error": f"{type(exc).__name__}: {exc}"}
            failed.append(name)
        finally:
            bus.close()
        results[name]["wall_s"] = round(time.monotonic() - t0, 1)
        print(f"{name}: {json.dumps(results[name])}", flush=True)
    results["wall_s"] = round(time.monotonic() - started, 1)
    results["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    args.out.mkdir(parents=True, exist_ok=True)
    if set(chosen) != set(SCENARIOS) and (args.out / "faults.json").exists():  # a subset updates its entries
        results = {**json.loads((args.out / "faults.json").read_text()), **results}
    (args.out / "faults.json").write_text(json.dumps(with_machine(results), indent=1))
    print(f"faults: {args.out / 'faults.json'}; node outputs in {work}" if args.keep or failed else
          f"faults: {args.out / 'faults.json'}")
    if not args.keep and not failed:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
