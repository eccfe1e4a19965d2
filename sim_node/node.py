"""PressNode (entry point ``press``): the simulated deep-drawing press on ROS 2.

Runs episodes back to back on :class:`sim_node.process.DeepDrawingProcess` (``backend: fast``, the
one simulator core of live system and study) or on the CalculiX FE reference :class:`sim_node.fem.FemProcess`
(``backend: fem``: lockstep only, each new BHF prefix one ccx run of minutes, repeated prefixes cached):
publishes the observation before each control stage on ``press/observation``, waits for that stage's
``press/bhf_command``, simulates the stage, and publishes ``press/episode_result`` after the last one.

Modes:
- ``lockstep`` (default): a stage advances as soon as its command arrives; the pending observation is
  re-sent every ``resend_s`` while no command comes (a controller that joins late or restarts resumes).
- ``timed``: each stage lasts ``period_s``; a command that misses the deadline makes the press hold
  ``safe_bhf_kN`` for that stage, and the episode result carries ``deadline_missed = 1``.

Commands for another episode or stage, or with a force that is not one of the BHF levels, are rejected
with a logged reason and counted; the node keeps running.
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import rclpy
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from morl_interfaces.topics import BHF_COMMAND, EPISODE_RESULT, OBSERVATION, MessageError
from morl_interfaces.ros_io import from_msg, init_node_process, qos_for, to_msg

MODES = ("lockstep", "timed")

# name -> (default, description); every one is a declared ROS parameter (config/press.yaml).
PRESS_PARAMETERS: dict[str, tuple[Any, str]] = {
    "episodes": (0, "episodes to run, then exit 0; 0 = until stopped"),
    "first_episode": (0, "id of the first episode"),
    "seed": (0, "simulator seed (friction and noise streams); -1 = nondeterministic"),
    "mode": ("lockstep", "lockstep | timed"),
    "period_s": (0.05, "timed mode: duration of one control stage (the command deadline)"),
    "safe_bhf_kN": (80.0, "timed mode: BHF held when a command misses its deadline (one of the levels)"),
    "resend_s": (1.0, "lockstep: re-send the pending observation after this long without a command"),
    "wait_for_agent_s": (0.0, "wait this long for a matched controller before starting; 0 = forever"),
    "process_config_path": ("", "YAML file of sim_node.process.ProcessConfig; empty = defaults"),
    "backend": ("fast", "fast (the reduced model, milliseconds) | fem (CalculiX, minutes per stage; lockstep only)"),
    "fem_config_path": ("", "backend fem: YAML of FE-only settings (mesh, solver); empty = the defaults"),
    "fem_cache_dir": ("", "backend fem: FE result cache directory; empty = $MORL_FEM_CACHE or ~/.cache/morl_control/fem"),
}
BACKENDS = ("fast", "fem")
ROS_BUILTIN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
PROCESS_PREFIX = "process"
"""Nested ``process:`` parameters (noise, friction, ...) override ProcessConfig fields."""


class PressConfigError(ValueError):
    """Invalid press node settings."""


@dataclass(frozen=True)
class PressSettings:
    """Validated node settings (everything but the process model)."""

    episodes: int
    first_episode: int
    seed: int | None
    mode: str
    period_s: float
    safe_bhf_kN: float
    resend_s: float
    wait_for_agent_s: float

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any], bhf_levels_kN: Sequence[float]) -> "PressSettings":
        if values["mode"] not in MODES:
            raise PressConfigError(f"parameter mode must be one of {MODES}, got {values['mode']!r}")
        for key in ("episodes", "first_episode"):
            if int(values[key]) < 0:
                raise PressConfigError(f"parameter {key} must be >= 0, got {values[key]}")
        for key in ("period_s", "resend_s"):
            if not float(values[key]) > 0:
                raise PressConfigError(f"parameter {key} must be > 0, got {values[key]}")
        if float(values["wait_for_agent_s"]) < 0:
            raise PressConfigError(f"parameter wait_for_agent_s must be >= 0, got {values['wait_for_agent_s']}")
        if level_index(float(values["safe_bhf_kN"]), bhf_levels_kN) is None:
            raise PressConfigError(f"parameter safe_bhf_kN={values['safe_bhf_kN']} is not one of the BHF "
                                   f"levels {list(bhf_levels_kN)}")
        seed = int(values["seed"])
        return cls(int(values["episodes"]), int(values["first_episode"]), None if seed < 0 else seed,
                   str(values["mode"]), float(values["period_s"]), float(values["safe_bhf_kN"]),
                   float(values["resend_s"]), float(values["wait_for_agent_s"]))


def level_index(bhf_kN: float, levels_kN: Sequence[float], tol: float = 1e-6) -> int | None:
    """Index of ``bhf_kN`` among the BHF levels, or None when it is off the grid."""
    for index, level in enumerate(levels_kN):
        if abs(float(level) - bhf_kN) <= tol:
            return index
    return None


def check_command(command: Mapping[str, float], episode: int, stage: int,
                  levels_kN: Sequence[float]) -> tuple[int | None, str]:
    """``(action index, "")`` for an acceptable command, else ``(None, reason)``."""
    if command["episode"] != episode or command["stage"] != stage:
        return None, (f"command for episode {command['episode']} stage {command['stage']}, "
                      f"but the press waits for episode {episode} stage {stage}")
    action = level_index(command["bhf_kN"], levels_kN)
    if action is None:
        return None, f"BHF {command['bhf_kN']} kN is not one of the levels {list(levels_kN)}"
    return action, ""


def nest_dotted(flat: Mapping[str, Any]) -> dict[str, Any]:
    """``{"noise.force": 1}`` -> ``{"noise": {"force": 1}}`` (ROS flattens nested YAML parameters)."""
    nested: dict[str, Any] = {}
    for dotted, value in flat.items():
        parts = dotted.split(".")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = list(value) if isinstance(value, (list, tuple)) else value
    return nested


def deep_merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


class PressNode(Node):
    """The press: one simulated episode after another, driven by BHF commands over DDS."""

    def __init__(self, node_name: str = "press", **kwargs: Any):
        super().__init__(node_name, allow_undeclared_parameters=True,
                         automatically_declare_parameters_from_overrides=True, **kwargs)
        from sim_node.process import DeepDrawingProcess, ProcessConfig

        for name, (default, desc) in PRESS_PARAMETERS.items():
            if not self.has_parameter(name):
                self.declare_parameter(name, default)
        unknown = [name for name in self._parameters
                   if name not in PRESS_PARAMETERS and name not in ROS_BUILTIN_PARAMETERS
                   and not name.startswith(PROCESS_PREFIX + ".")]
        if unknown:
            raise PressConfigError(f"unknown press parameters {sorted(unknown)}; known: "
                                   f"{sorted(PRESS_PARAMETERS)} and {PROCESS_PREFIX}.*")
        values = {name: self.get_parameter(name).value for name in PRESS_PARAMETERS}
        overrides = nest_dotted({name: param.value for name, param
                                 in self.get_parameters_by_prefix(PROCESS_PREFIX).items()})
        base = (ProcessConfig.from_yaml(values["process_config_path"]) if values["process_config_path"]
                else ProcessConfig())
        self.process_config = ProcessConfig.from_dict(deep_merge(base.to_dict(), overrides))
        self.levels_kN = [float(level) for level in self.process_config.bhf_levels_kN]
        self.settings = PressSettings.from_parameters(values, self.levels_kN)
        self.backend = str(values["backend"])
        if self.backend == "fem":
            self.process = self._fem_process(values)
        elif self.backend == "fast":
            self.process = DeepDrawingProcess(self.process_config, seed=self.settings.seed)
        else:
            raise PressConfigError(f"parameter backend must be one of {BACKENDS}, got {self.backend!r}")

        self.observation_pub = self.create_publisher(Float64MultiArray, OBSERVATION.name, qos_for(OBSERVATION))
        self.result_pub = self.create_publisher(Float64MultiArray, EPISODE_RESULT.name, qos_for(EPISODE_RESULT))
        self.command_sub = self.create_subscription(Float64MultiArray, BHF_COMMAND.name, self._on_command,
                                                    qos_for(BHF_COMMAND))
        self._stop_requested = False
        self._waiting_for: tuple[int, int] | None = None
        self._accepted_action: int | None = None
        self.rejected_commands = 0
        self.episodes_done = 0
        self.deadline_misses = 0
        self.get_logger().info(
            f"press ready: mode={self.settings.mode} episodes={self.settings.episodes or 'until stopped'} "
            f"seed={self.settings.seed} levels={self.levels_kN} kN")

    def _fem_process(self, values: Mapping[str, Any]):
        """The CalculiX backend on this node's process config (geometry, schedule, rewards, noise)."""
        from sim_node import fem

        if self.settings.mode != "lockstep":
            raise PressConfigError("backend fem runs in lockstep mode only: a stage takes minutes to solve, "
                                   "no command deadline can be kept")
        overrides = fem.FemConfig.read_overrides(values["fem_config_path"]) if values["fem_config_path"] else None
        fem_config = fem.FemConfig.for_process(self.process_config, overrides)
        if fem.ccx_executable(fem_config) is None:
            raise PressConfigError(f"backend fem needs the CalculiX solver: '{fem_config.solver.executable}' is not "
                                   "on PATH (Debian: apt install calculix-ccx)")
        self.get_logger().info(f"FE backend: CalculiX {fem_config.mesh.blank_element_type} "
                               f"{fem_config.mesh.radial_elements} x {fem_config.mesh.thickness_elements}, "
                               f"config {fem_config.fingerprint()}; each new BHF prefix is one ccx run")
        return fem.FemProcess(self.process_config, fem_config, seed=self.settings.seed,
                              cache_dir=values["fem_cache_dir"] or None)

    def request_stop(self) -> None:
        """Finish at the next wait point (signal handlers call this)."""
        self._stop_requested = True

    def _on_command(self, msg: Float64MultiArray) -> None:
        try:
            command = from_msg(BHF_COMMAND, msg)
        except MessageError as exc:
            self._reject(f"malformed command: {exc}")
            return
        if self._waiting_for is None:
            self._reject(f"command for episode {command['episode']} stage {command['stage']} "
                         f"while no stage is pending")
            return
        episode, stage = self._waiting_for
        action, reason = check_command(command, episode, stage, self.levels_kN)
        if action is None:
            # A repeat of the command already taken for this stage is a benign duplicate.
            if not (command["episode"] == episode and command["stage"] == stage
                    and self._accepted_action is not None):
                self._reject(reason)
            return
        if self._accepted_action is None:
            self._accepted_action = action

    def _reject(self, reason: str) -> None:
        self.rejected_commands += 1
        self.get_logger().warning(f"rejected command: {reason}")

    def _spin_for(self, seconds: float) -> None:
        rclpy.spin_once(self, timeout_sec=max(seconds, 0.0))

    def _wait_for_agent(self) -> bool:
        limit = self.settings.wait_for_agent_s
        start = time.monotonic()
        announced = False
        while not self._stop_requested:
            if (self.observation_pub.get_subscription_count() > 0
                    and self.command_sub.get_publisher_count() > 0
                    and self.result_pub.get_subscription_count() > 0):
                return True
            if limit and time.monotonic() - start > limit:
                self.get_logger().error(f"no controller matched within {limit:g} s")
                return False
            if not announced:
                self.get_logger().info("waiting for a controller on press/observation and press/bhf_command")
                announced = True
            self._spin_for(0.05)
        return False

    def _publish_observation(self, episode: int, stage: int, row: np.ndarray) -> None:
        values = {"episode": episode, "stage": stage}
        values.update({field: float(v) for field, v in zip(OBSERVATION.fields[2:], row)})
        self.observation_pub.publish(to_msg(OBSERVATION, values))

    def _command_for(self, episode: int, stage: int, row: np.ndarray) -> tuple[int | None, bool]:
        """Publish the observation, wait for the stage's command: ``(action, deadline_missed)``.

        ``action`` is None only when a stop was requested while waiting (lockstep).
        """
        self._waiting_for = (episode, stage)
        self._accepted_action = None
        self._publish_observation(episode, stage, row)
        start = time.monotonic()
        try:
            if self.settings.mode == "timed":
                deadline = start + self.settings.period_s
                while self._accepted_action is None and time.monotonic() < deadline:
                    self._spin_for(deadline - time.monotonic())
                if self._accepted_action is None:
                    self.deadline_misses += 1
                    self.get_logger().warning(
                        f"episode {episode} stage {stage}: no command within {self.settings.period_s:g} s, "
                        f"holding safe BHF {self.settings.safe_bhf_kN:g} kN")
                    return level_index(self.settings.safe_bhf_kN, self.levels_kN), True
                action = self._accepted_action
                # The stage lasts the whole period; later commands for it are rejected.
                while time.monotonic() < deadline:
                    self._spin_for(deadline - time.monotonic())
                return action, False
            last_sent = start
            while self._accepted_action is None and not self._stop_requested:
                self._spin_for(0.1)
                if self._accepted_action is None and time.monotonic() - last_sent > self.settings.resend_s:
                    self._publish_observation(episode, stage, row)
                    last_sent = time.monotonic()
            return self._accepted_action, False
        finally:
            self._waiting_for = None

    def run_episode(self, episode: int) -> bool:
        """Run one episode; False when it was cut short by a stop request."""
        from sim_node.process import N_STAGES

        observation = self.process.reset(1)
        deadline_missed = False
        failure_logged = False
        info: dict[str, Any] = {}
        reward = np.zeros((1, 2))
        for stage in range(N_STAGES):
            action, missed = self._command_for(episode, stage, observation[0])
            if action is None:
                return False
            deadline_missed |= missed
            observation, reward, done, info = self.process.step(np.array([action]))
            if info.get("message") and not failure_logged:
                failure_logged = True
                self.get_logger().error(f"episode {episode} stage {stage}: {info['message']}; the episode is failed")
        self._publish_observation(episode, N_STAGES, observation[0])
        # A failed FE solve has no measure: 0 stands in (the message field must be finite), failed = 1.
        measured = {name: float(np.asarray(info[name]).reshape(-1)[0]) for name in ("rim_draw_in_mm", "min_thickness_mm")}
        measured = {name: value if np.isfinite(value) else 0.0 for name, value in measured.items()}
        result = {
            "episode": episode,
            "reward_infeed": float(reward[0, 0]),
            "reward_thickness": float(reward[0, 1]),
            "failed": int(bool(np.asarray(info["failed"]).reshape(-1)[0])),
            "deadline_missed": int(deadline_missed),
            "sim_friction": float(np.asarray(info["friction"]).reshape(-1)[0]),
            "sim_rim_draw_in_mm": measured["rim_draw_in_mm"],
            "sim_min_thickness_mm": measured["min_thickness_mm"],
        }
        self.result_pub.publish(to_msg(EPISODE_RESULT, result))
        self.episodes_done += 1
        return True

    def run(self) -> int:
        """Run the configured number of episodes (or until stopped); returns the exit status."""
        if not self._wait_for_agent():
            return 0 if self._stop_requested else 1
        episode = self.settings.first_episode
        started = time.monotonic()
        while not self._stop_requested and (self.settings.episodes == 0
                                            or self.episodes_done < self.settings.episodes):
            if not self.run_episode(episode):
                break
            episode += 1
        elapsed = time.monotonic() - started
        # Give reliable writers a moment to deliver the last result before the process exits.
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            self._spin_for(0.05)
        self.get_logger().info(
            f"press done: {self.episodes_done} episodes in {elapsed:.1f} s, "
            f"{self.rejected_commands} rejected commands, {self.deadline_misses} deadline misses")
        return 0


def build_parser() -> argparse.ArgumentParser:
    epilog = "ROS parameters (set with --ros-args -p name:=value or --params-file config/press.yaml):\n"
    epilog += "\n".join(f"  {name:<20} {desc} (default {default!r})"
                        for name, (default, desc) in PRESS_PARAMETERS.items())
    epilog += f"\n  {PROCESS_PREFIX + '.*':<20} overrides of sim_node.process.ProcessConfig (noise, friction)"
    return argparse.ArgumentParser(prog="press", description=__doc__.split("\n\n")[0], epilog=epilog,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)


def main(argv: Sequence[str] | None = None) -> int:
    # A stop requested while the node is being built is honoured as soon as it exists (exit 0).
    stop_early: list[int] = []
    signal.signal(signal.SIGINT, lambda sig, _: stop_early.append(sig))
    signal.signal(signal.SIGTERM, lambda sig, _: stop_early.append(sig))
    argv = list(sys.argv if argv is None else ["press", *argv])
    status = init_node_process("press", argv, build_parser())
    if status is not None:
        return status
    node = None
    try:
        node = PressNode()
        if stop_early:
            node.request_stop()
        signal.signal(signal.SIGINT, lambda *_: node.request_stop())
        signal.signal(signal.SIGTERM, lambda *_: node.request_stop())
        return node.run()
    except (PressConfigError, MessageError, ValueError) as exc:
        print(f"press: {exc}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
