"""PressNode (entry point ``press``): the simulated deep-drawing press on ROS 2.

A thin node over :class:`sim_node.press.PressProtocol` (the episode protocol, modes and pairing are
described there): it declares the parameters, builds the process model (``backend: fast``, the one
simulator core of live system and study, or the CalculiX FE reference ``backend: fem``), and forwards
``press/bhf_command`` (with the sender's GID) and ``morl/status`` to the protocol, publishing the
``press/observation`` and ``press/episode_result`` it returns. ``press/description`` (latched) states
the BHF levels, the stage count and this node's name.
"""
from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import rclpy
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String

from morl_interfaces.description import press_description
from morl_interfaces.ros_io import (
    SenderSubscription,
    discovery_summary,
    from_msg,
    init_node_process,
    publisher_nodes,
    qos_for,
    qos_profile,
    to_msg,
)
from morl_interfaces.ros_qos import QOS_OVERRIDE_PREFIX, overridable
from morl_interfaces.topics import BHF_COMMAND, EPISODE_RESULT, OBSERVATION, PRESS_DESCRIPTION, STATUS, MessageError
from morl_interfaces.topics import LATCHED_QOS as LATCHED_QOS_SPEC
from sim_node.press import (
    BACKENDS,
    PRESS_PARAMETERS,
    Log,
    PressConfigError,
    PressProtocol,
    PressSettings,
    Publish,
    deep_merge,
    nest_dotted,
)

ROS_BUILTIN_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
PROCESS_PREFIX = "process"
"""Nested ``process:`` parameters (noise, friction, ...) override ProcessConfig fields."""


class PressNode(Node):
    """The press: one simulated episode after another, driven by BHF commands over DDS."""

    def __init__(self, node_name: str = "press", **kwargs: Any):
        super().__init__(node_name, allow_undeclared_parameters=True,
                         automatically_declare_parameters_from_overrides=True, **kwargs)
        from sim_node.process import DeepDrawingProcess, ProcessConfig

        for name, (default, _) in PRESS_PARAMETERS.items():
            if not self.has_parameter(name):
                self.declare_parameter(name, default)
        unknown = [name for name in self._parameters
                   if name not in PRESS_PARAMETERS and name not in ROS_BUILTIN_PARAMETERS
                   and not name.startswith((PROCESS_PREFIX + ".", QOS_OVERRIDE_PREFIX))]
        if unknown:
            raise PressConfigError(f"unknown press parameters {sorted(unknown)}; known: "
                                   f"{sorted(PRESS_PARAMETERS)}, {PROCESS_PREFIX}.* and {QOS_OVERRIDE_PREFIX}*")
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
            process = self._fem_process(values)
        elif self.backend == "fast":
            process = DeepDrawingProcess(self.process_config, seed=self.settings.seed)
        else:
            raise PressConfigError(f"parameter backend must be one of {BACKENDS}, got {self.backend!r}")
        self.protocol = PressProtocol(self.settings, self.levels_kN, process)

        self.observation_pub = self.create_publisher(Float64MultiArray, OBSERVATION.name, qos_for(OBSERVATION),
                                                     qos_overriding_options=overridable())
        self.result_pub = self.create_publisher(Float64MultiArray, EPISODE_RESULT.name, qos_for(EPISODE_RESULT),
                                                qos_overriding_options=overridable())
        self.description_pub = self.create_publisher(String, PRESS_DESCRIPTION, qos_profile(LATCHED_QOS_SPEC),
                                                     qos_overriding_options=overridable())
        self.description_pub.publish(String(data=press_description(self.levels_kN, self.get_fully_qualified_name())))
        self.command_sub = SenderSubscription(self, Float64MultiArray, BHF_COMMAND.name, self._on_command,
                                              qos_for(BHF_COMMAND), qos_overriding_options=overridable())
        self.status_sub = self.create_subscription(Float64MultiArray, STATUS.name, self._on_status, qos_for(STATUS),
                                                   qos_overriding_options=overridable())
        self._topic_pubs = {OBSERVATION.name: self.observation_pub, EPISODE_RESULT.name: self.result_pub}
        first = self.settings.first_episode
        self.get_logger().info(
            f"press ready: mode={self.settings.mode} episodes={self.settings.episodes or 'until stopped'} "
            f"seed={self.settings.seed} levels={self.levels_kN} kN first_episode="
            f"{first if first >= 0 else 'from the agent'} commands from "
            f"{self.settings.agent_node or 'the first valid publisher'}; {discovery_summary() or 'discovery as set'}")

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
        """Finish at the next wake-up (signal handlers call this)."""
        self.protocol.request_stop()

    def _on_command(self, msg: Float64MultiArray, sender: bytes) -> None:
        try:
            command = from_msg(BHF_COMMAND, msg)
        except MessageError as exc:
            self._emit(self.protocol.on_malformed(str(exc)))
            return
        self._emit(self.protocol.on_command(command, sender,
                                            lambda: publisher_nodes(self, self.command_sub.topic_name)))

    def _on_status(self, msg: Float64MultiArray) -> None:
        try:
            self.protocol.on_status(from_msg(STATUS, msg))
        except MessageError as exc:
            self.get_logger().warning(f"ignoring a malformed agent status: {exc}")

    def _emit(self, outputs: Sequence[Publish | Log]) -> None:
        for output in outputs:
            if isinstance(output, Publish):
                spec = OBSERVATION if output.topic == OBSERVATION.name else EPISODE_RESULT
                self._topic_pubs[output.topic].publish(to_msg(spec, output.values))
            elif output.level == "error":  # one call site per severity (rclpy requires it)
                self.get_logger().error(output.text)
            elif output.level == "warning":
                self.get_logger().warning(output.text)
            else:
                self.get_logger().info(output.text)

    def _controller_matched(self) -> bool:
        return (self.observation_pub.get_subscription_count() > 0 and self.command_sub.get_publisher_count() > 0
                and self.result_pub.get_subscription_count() > 0)

    def run(self) -> int:
        """Run the configured number of episodes (or until stopped); returns the exit status."""
        protocol = self.protocol
        while not protocol.finished:
            rclpy.spin_once(self, timeout_sec=min(protocol.wait_s(), 0.1))
            if protocol.running_since is None:
                self._emit(protocol.tick(self._controller_matched(), self.status_sub.get_publisher_count()))
            else:
                self._emit(protocol.tick())
        # Give reliable writers a moment to deliver the last result before the process exits.
        end = protocol.clock() + 0.5
        while protocol.clock() < end:
            rclpy.spin_once(self, timeout_sec=0.05)
        self.get_logger().info(protocol.summary())
        return protocol.exit_status

    def destroy_node(self) -> None:
        self.command_sub.destroy()
        super().destroy_node()


def build_parser() -> argparse.ArgumentParser:
    epilog = "ROS parameters (set with --ros-args -p name:=value or --params-file config/press.yaml):\n"
    epilog += "\n".join(f"  {name:<20} {desc} (default {default!r})"
                        for name, (default, desc) in PRESS_PARAMETERS.items())
    epilog += f"\n  {PROCESS_PREFIX + '.*':<20} overrides of sim_node.process.ProcessConfig (noise, friction)"
    epilog += (f"\n  {QOS_OVERRIDE_PREFIX + '<topic>.<publisher|subscription>.<policy>':<20} QoS overrides "
               "(reliability, durability, history, depth)")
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
