"""``morl-run``: the pip-only launcher of the live system (no ros2cli/launch needed).

Starts the press and the agent as separate processes, applies the reconfiguration schedule of a YAML
file (``config/run.yaml``: a list of tasks, each with its weights and episode count) by publishing
``morl/weights`` during the last episode before each task boundary, stops both nodes cleanly (SIGINT:
the agent finishes its MCAP log and checkpoint), then runs ``replay`` on the log.

The agent applies new weights at the first episode boundary after they arrive. The launcher publishes
them once the press reports stage 1 of the episode before the boundary: the agent has then certainly
begun that episode (the lockstep press waits for its stage-0 command), so the switch lands exactly on
the nominal boundary. The log records the actual boundary either way.
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from morl_interfaces.topics import ACTIVE_WEIGHTS, EPISODE_RESULT, OBSERVATION, STATUS, WEIGHTS, MessageError

PACKAGE_ROOT = Path(__file__).resolve().parents[2]


class ScheduleError(ValueError):
    """A reconfiguration schedule that cannot be run."""


@dataclass(frozen=True)
class Task:
    w_infeed: float
    w_thickness: float
    episodes: int


@dataclass(frozen=True)
class RunSchedule:
    tasks: tuple[Task, ...]
    press_params: Path
    agent_params: Path
    seed: int

    @property
    def total_episodes(self) -> int:
        return sum(task.episodes for task in self.tasks)

    def task_starts(self) -> list[int]:
        """Nominal first episode of every task."""
        starts, first = [], 0
        for task in self.tasks:
            starts.append(first)
            first += task.episodes
        return starts

    @classmethod
    def from_yaml(cls, path: Path) -> RunSchedule:
        try:
            data = yaml.safe_load(Path(path).read_text())
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            raise ScheduleError(f"cannot read schedule {path}: {exc}") from None
        if not isinstance(data, dict):
            raise ScheduleError(f"{path}: expected a mapping with key 'tasks'")
        known = {"tasks", "press_params", "agent_params", "seed"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ScheduleError(f"{path}: unknown keys {unknown}; known: {sorted(known)}")
        if not isinstance(data.get("tasks"), list) or not data["tasks"]:
            raise ScheduleError(f"{path}: 'tasks' must be a non-empty list")
        tasks = []
        for index, entry in enumerate(data["tasks"]):
            if not isinstance(entry, dict) or set(entry) != {"w_infeed", "w_thickness", "episodes"}:
                raise ScheduleError(f"{path}: task {index} must have exactly w_infeed, w_thickness, episodes; "
                                    f"got {entry!r}")
            from morl_interfaces.scalarization import check_weights

            try:
                weights = check_weights(entry["w_infeed"], entry["w_thickness"])
            except (TypeError, ValueError) as exc:
                raise ScheduleError(f"{path}: task {index}: {exc}") from None
            episodes = entry["episodes"]
            if not isinstance(episodes, int) or episodes < 2:
                raise ScheduleError(f"{path}: task {index}: episodes must be an integer >= 2, got {episodes!r}")
            tasks.append(Task(float(weights[0]), float(weights[1]), episodes))
        base = Path(path).resolve().parent

        def resolve(key: str, default: str) -> Path:
            if not isinstance(data.get(key, default), str) or not data.get(key, default):
                raise ScheduleError(f"{path}: {key} must be a file path, got {data.get(key)!r}")
            value = Path(data.get(key, default))
            value = value if value.is_absolute() else base / value
            if not value.is_file():
                raise ScheduleError(f"{path}: {key} {value} does not exist")
            return value

        seed = data.get("seed", 0)
        if not isinstance(seed, int):
            raise ScheduleError(f"{path}: seed must be an integer, got {seed!r}")
        return cls(tuple(tasks), resolve("press_params", "press.yaml"), resolve("agent_params", "agent.yaml"),
                   seed)


def default_schedule_path() -> Path:
    """config/run.yaml of the checkout, or of the installed share directory."""
    candidates = [PACKAGE_ROOT / "config" / "run.yaml",
                  Path(sys.prefix) / "share" / "morl_control" / "config" / "run.yaml"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    return candidates[0]


def node_command(module: str, params_file: Path, overrides: dict[str, Any]) -> list[str]:
    command = [sys.executable, "-m", module, "--ros-args", "--params-file", str(params_file)]
    for name, value in overrides.items():
        # YAML form: an empty string must read as '' and a path must stay a string.
        text = yaml.safe_dump(str(value) if isinstance(value, Path) else value, default_flow_style=True)
        command += ["-p", f"{name}:={text.strip().removesuffix('...').strip()}"]
    return command


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="morl-run", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--schedule", type=Path, default=None, help="reconfiguration schedule (config/run.yaml)")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default runs/<time>)")
    parser.add_argument("--episodes-per-task", type=int, default=None, help="override every task's length")
    parser.add_argument("--no-replay", action="store_true", help="skip the replay summary at the end")
    parser.add_argument("--timeout", type=float, default=1800.0, help="give up after this many seconds")
    return parser


class Launcher:
    """Runs the two node processes and publishes the schedule's weights from this process."""

    def __init__(self, schedule: RunSchedule, out_dir: Path):
        self.schedule = schedule
        self.out_dir = out_dir
        self.log_path = out_dir / "run.mcap"
        self.processes: dict[str, subprocess.Popen] = {}
        self.results_seen: set[int] = set()
        self.active: list[dict[str, float]] = []
        self.stop_requested = False

    def start_nodes(self) -> None:
        first = self.schedule.tasks[0]
        agent = node_command("morl_control.ros.agent_node", self.schedule.agent_params, {
            "w_infeed": first.w_infeed, "w_thickness": first.w_thickness, "seed": self.schedule.seed,
            "log_path": self.log_path, "checkpoint_path": self.out_dir / "agent_checkpoint.pt",
            "stats_path": self.out_dir / "agent_stats.json"})
        press = node_command("sim_node.node", self.schedule.press_params, {
            "episodes": self.schedule.total_episodes, "seed": self.schedule.seed})
        for name, command in (("agent", agent), ("press", press)):
            log = open(self.out_dir / f"{name}.log", "wb")
            self.processes[name] = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                                    start_new_session=True)
            log.close()

    def stop_nodes(self, timeout: float = 60.0) -> dict[str, int]:
        codes = {}
        for name in ("press", "agent"):
            proc = self.processes.get(name)
            if proc is None:
                continue
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
            try:
                codes[name] = proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                codes[name] = proc.wait(10)
        return codes

    def exit_report(self, name: str, code: int) -> str:
        """One line on a node that stopped early: its status and the last line of its log."""
        log = self.out_dir / f"{name}.log"
        try:
            lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
        except OSError:
            lines = []
        last = f": {lines[-1].strip()}" if lines else ""
        return f"morl-run: {name} exited with status {code}{last} (log {log})"

    def run(self, timeout: float) -> int:
        """Start the nodes, apply the schedule; ROS is initialised (``init_node_process``)."""
        import rclpy
        from std_msgs.msg import Float64MultiArray
        from tqdm import tqdm

        from morl_interfaces.ros_io import from_msg, qos_for, to_msg

        node = rclpy.create_node("morl_run")
        signal.signal(signal.SIGINT, lambda *_: setattr(self, "stop_requested", True))
        signal.signal(signal.SIGTERM, lambda *_: setattr(self, "stop_requested", True))
        weights_pub = node.create_publisher(Float64MultiArray, WEIGHTS.name, qos_for(WEIGHTS))
        agent_count = {"episodes": 0}

        def on_result(msg):
            try:
                self.results_seen.add(from_msg(EPISODE_RESULT, msg)["episode"])
            except MessageError as exc:
                node.get_logger().warning(f"malformed result: {exc}")

        def on_active(msg):
            try:
                self.active.append(from_msg(ACTIVE_WEIGHTS, msg))
            except MessageError as exc:
                node.get_logger().warning(f"malformed active weights: {exc}")

        def on_status(msg):
            try:
                agent_count["episodes"] = from_msg(STATUS, msg)["episode_count"]
            except MessageError as exc:
                node.get_logger().warning(f"malformed status: {exc}")

        # (episode, stage) of the newest observation: tells when the agent is inside an episode.
        latest_observation = {"episode": -1, "stage": -1}

        def on_observation(msg):
            try:
                obs = from_msg(OBSERVATION, msg)
            except MessageError as exc:
                node.get_logger().warning(f"malformed observation: {exc}")
                return
            if (obs["episode"], obs["stage"]) > (latest_observation["episode"], latest_observation["stage"]):
                latest_observation.update(episode=obs["episode"], stage=obs["stage"])

        node.create_subscription(Float64MultiArray, EPISODE_RESULT.name, on_result, qos_for(EPISODE_RESULT))
        node.create_subscription(Float64MultiArray, OBSERVATION.name, on_observation, qos_for(OBSERVATION))
        node.create_subscription(Float64MultiArray, ACTIVE_WEIGHTS.name, on_active, qos_for(ACTIVE_WEIGHTS))
        node.create_subscription(Float64MultiArray, STATUS.name, on_status, qos_for(STATUS))
        starts = self.schedule.task_starts()
        total = self.schedule.total_episodes
        next_task = 1
        deadline = time.monotonic() + timeout
        status = 0
        self.start_nodes()
        progress = tqdm(total=total, unit="ep", desc="morl-run", file=sys.stderr)
        try:
            while True:
                rclpy.spin_once(node, timeout_sec=0.1)
                progress.update(len(self.results_seen) - progress.n)
                # Publish inside the episode before the boundary (see the module docstring).
                if next_task < len(starts) and (latest_observation["episode"], latest_observation["stage"]) >= (
                        starts[next_task] - 1, 1):
                    task = self.schedule.tasks[next_task]
                    weights_pub.publish(to_msg(WEIGHTS, {"w_infeed": task.w_infeed,
                                                         "w_thickness": task.w_thickness}))
                    progress.write(f"task {next_task}: w_infeed={task.w_infeed:g} "
                                   f"w_thickness={task.w_thickness:g} (nominal start episode {starts[next_task]})")
                    next_task += 1
                press = self.processes["press"].poll()
                agent = self.processes["agent"].poll()
                if press is not None and press != 0:
                    progress.write(self.exit_report("press", press))
                    status = 1
                    break
                if agent is not None:
                    progress.write(self.exit_report("agent", agent))
                    status = 1
                    break
                if press == 0 and agent_count["episodes"] >= total:
                    break
                if self.stop_requested:
                    progress.write("morl-run: interrupted, stopping the nodes")
                    status = 130
                    break
                if time.monotonic() > deadline:
                    progress.write(f"morl-run: timed out after {timeout:g} s")
                    status = 1
                    break
        finally:
            progress.close()
            codes = self.stop_nodes()
            node.destroy_node()
            rclpy.try_shutdown()
        if codes.get("agent", 0) != 0:
            print(f"morl-run: agent exited with status {codes['agent']} on shutdown", file=sys.stderr)
            status = status or 1
        for change in self.active:
            print(f"weights w_infeed={change['w_infeed']:g} w_thickness={change['w_thickness']:g} "
                  f"from episode {change['effective_episode']}")
        return status


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        schedule = RunSchedule.from_yaml(args.schedule or default_schedule_path())
    except ScheduleError as exc:
        print(f"morl-run: {exc}", file=sys.stderr)
        return 2
    if args.episodes_per_task is not None:
        if args.episodes_per_task < 2:
            print("morl-run: --episodes-per-task must be >= 2", file=sys.stderr)
            return 2
        schedule = RunSchedule(tuple(Task(t.w_infeed, t.w_thickness, args.episodes_per_task)
                                     for t in schedule.tasks), schedule.press_params, schedule.agent_params,
                               schedule.seed)
    from morl_interfaces.ros_io import init_node_process

    init_status = init_node_process("morl-run", ["morl-run"], build_parser())
    if init_status is not None:
        return init_status
    out_dir = args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"morl-run: {len(schedule.tasks)} tasks, {schedule.total_episodes} episodes, output in {out_dir}")
    status = Launcher(schedule, out_dir).run(args.timeout)
    log_path = out_dir / "run.mcap"
    if status == 0 and not args.no_replay:
        replay = subprocess.run([sys.executable, "-m", "morl_control.log.replay", str(log_path),
                                 "--out", str(out_dir / "figures")])
        status = replay.returncode
    print(f"morl-run: log {log_path}, node logs {out_dir}/press.log, {out_dir}/agent.log")
    return status


if __name__ == "__main__":
    sys.exit(main())
