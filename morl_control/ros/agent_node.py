"""AgentNode (entry point ``agent``): the MORL-NFQ controller on ROS 2, a thin adapter over
:class:`morl_control.agent.core.AgentCore`.

It declares the parameters, decodes ``press/observation``, ``press/episode_result`` and ``morl/weights``,
hands them to the core, and publishes ``press/bhf_command``, ``morl/active_weights`` and ``morl/status``.
``ros2 param set <node> w_thickness 7`` reconfigures through the same path as ``morl/weights``.

SIGINT / SIGTERM: the core finishes the MCAP log and writes the checkpoint, exit status 0.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray, String

from morl_control.agent.settings import (
    AGENT_PARAMETERS,
    LEARNER_PRESET_DOC,
    LEARNER_PRESET_PARAMETER,
    WEIGHT_PARAMETERS,
    AgentConfigError,
    AgentSettings,
    bhf_levels_of,
    learner_parameters,
)
from morl_control.agent.state_files import StateFileBusy
from morl_interfaces.description import parse_press_description
from morl_interfaces.ros_io import LATCHED_QOS as LATCHED_PROFILE
from morl_interfaces.ros_io import discovery_summary, from_msg, init_node_process, qos_for, to_msg
from morl_interfaces.ros_qos import QOS_OVERRIDE_PREFIX, incompatible_qos_events, overridable
from morl_interfaces.topics import (
    ACTIVE_WEIGHTS,
    BHF_COMMAND,
    EPISODE_RESULT,
    OBSERVATION,
    PRESS_DESCRIPTION,
    STATUS,
    WEIGHTS,
    MessageError,
    TopicSpec,
)


def build_parser() -> argparse.ArgumentParser:
    epilog = "ROS parameters (set with --ros-args -p name:=value or --params-file config/agent.yaml):\n"
    parameters = {LEARNER_PRESET_PARAMETER: ("", LEARNER_PRESET_DOC), **learner_parameters(), **AGENT_PARAMETERS}
    epilog += "\n".join(f"  {name:<24} {desc} (default {default!r})" for name, (default, desc) in parameters.items())
    epilog += (f"\n  {QOS_OVERRIDE_PREFIX + '<topic>.<publisher|subscription>.<policy>':<24} QoS overrides "
               "(reliability, durability, history, depth)")
    return argparse.ArgumentParser(prog="agent", description=__doc__.split("\n\n")[0], epilog=epilog,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)


class AgentNode(Node):
    """Parameters, publishers, subscriptions and a timer around one :class:`AgentCore`."""

    def __init__(self, node_name: str = "agent", **kwargs: Any):
        super().__init__(node_name, **kwargs)
        from morl_control.agent.core import TIMEOUT_TICK_S, AgentCore

        # the preset first: it sets the defaults of the learner parameters declared after it
        self.declare_parameter(LEARNER_PRESET_PARAMETER, "", ParameterDescriptor(description=LEARNER_PRESET_DOC))
        learner_params = learner_parameters(self.get_parameter(LEARNER_PRESET_PARAMETER).value)
        for name, (default, desc) in {**learner_params, **AGENT_PARAMETERS}.items():
            self.declare_parameter(name, default, ParameterDescriptor(description=desc))
        unknown = sorted(name for name in set(self._parameter_overrides) - set(self._parameters)
                         if not name.startswith(QOS_OVERRIDE_PREFIX))
        if unknown:
            raise AgentConfigError(f"unknown agent parameters {unknown}; `agent --help` lists them")
        values = {name: self.get_parameter(name).value for name in AGENT_PARAMETERS}
        settings = AgentSettings.from_values(values, node=self.get_fully_qualified_name())
        verifier = None
        if settings.weights_key_file:
            from morl_interfaces.signing import WeightsVerifier, load_key

            verifier = WeightsVerifier(load_key(settings.weights_key_file))
        self.publishers_by_topic = {spec.name: self.create_publisher(
            Float64MultiArray, spec.name, qos_for(spec), qos_overriding_options=overridable())
            for spec in (BHF_COMMAND, ACTIVE_WEIGHTS, STATUS)}
        self.core = AgentCore(settings, {name: self.get_parameter(name).value for name in learner_params},
                              bhf_levels_of(settings.process_config_path), self._publish, self.get_logger(),
                              verifier=verifier, namespace=self.get_namespace())
        self.fatal: Exception | None = None
        self.weights_sub = self._subscribe(WEIGHTS, self._on_weights)
        self.create_subscription(String, PRESS_DESCRIPTION, self._on_description, LATCHED_PROFILE)
        self.create_timer(TIMEOUT_TICK_S, self.core.check_timeouts)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.core.publish_status()  # latched: a press that starts later continues after our episodes
        self.get_logger().info(f"{self.core.startup_summary()}; {discovery_summary()}")

    # ------------------------------------------------------------------ wiring
    def _publish(self, spec: TopicSpec, values: Any) -> None:
        self.publishers_by_topic[spec.name].publish(to_msg(spec, values))

    def _subscribe(self, spec: TopicSpec, callback: Any):
        holder: dict[str, Any] = {}
        events = incompatible_qos_events(lambda: holder["sub"].topic_name, lambda: holder["sub"].qos_profile,
                                         self.get_logger().warning)
        holder["sub"] = self.create_subscription(Float64MultiArray, spec.name, callback, qos_for(spec),
                                                 event_callbacks=events, qos_overriding_options=overridable())
        return holder["sub"]

    def start_control(self) -> None:
        """Subscribe to the press. Called after the weights discovery window, so that latched weights
        published before this agent started are in force from its first episode."""
        self._subscribe(OBSERVATION, self._on_observation)
        self._subscribe(EPISODE_RESULT, self._on_result)

    def latched_weights_settled(self, elapsed_s: float, window_s: float) -> bool:
        """Whether the weights discovery may end: as soon as a latched sample is in hand; else after
        ``window_s``, unless a ``morl/weights`` publisher is matched whose sample has not arrived yet (a
        loaded machine can take longer than the window between matching and delivery): then up to 3
        windows in all."""
        if self.core.pending_weights is not None:
            return True
        if elapsed_s < window_s:
            return False
        return self.weights_sub.get_publisher_count() == 0 or elapsed_s >= 3 * window_s

    # ------------------------------------------------------------------ callbacks
    def _decoded(self, spec: TopicSpec, msg: Float64MultiArray, what: str) -> dict[str, float] | None:
        try:
            return from_msg(spec, msg)
        except MessageError as exc:
            self.core._reject(what, str(exc))
            return None

    def _on_weights(self, msg: Float64MultiArray) -> None:
        values = self._decoded(WEIGHTS, msg, "weights")
        if values is not None and self.core.on_weights(values, source=self.weights_sub.topic_name) is None:
            self._sync_weight_parameters()

    def _sync_weight_parameters(self) -> None:
        """``ros2 param get`` shows the weights taken last, whichever way they came."""
        weights = self.core.pending_weights
        self._syncing = True
        try:
            self.set_parameters([Parameter(name, value=float(w))
                                 for name, w in zip(WEIGHT_PARAMETERS, weights, strict=True)])
        finally:
            self._syncing = False

    def _on_observation(self, msg: Float64MultiArray) -> None:
        received_ns = time.perf_counter_ns()
        values = self._decoded(OBSERVATION, msg, "observation")
        if values is not None:
            self.core.on_observation(values, received_ns)

    def _on_result(self, msg: Float64MultiArray) -> None:
        values = self._decoded(EPISODE_RESULT, msg, "episode result")
        if values is not None:
            self.core.on_result(values)

    def _on_description(self, msg: String) -> None:
        try:
            self.core.check_press_description(parse_press_description(msg.data))
        except AgentConfigError as exc:
            self.fatal = exc
        except MessageError as exc:
            self.core._reject("press description", str(exc))

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        """``w_infeed`` / ``w_thickness`` reconfigure at the next episode boundary; the rest is read at
        start-up only (a change would silently not apply)."""
        changed = {p.name: p.value for p in params}
        if getattr(self, "_syncing", False):
            return SetParametersResult(successful=True)
        others = sorted(n for n in changed if n not in WEIGHT_PARAMETERS and not n.startswith(QOS_OVERRIDE_PREFIX)
                        and n != "use_sim_time")
        if others:
            return SetParametersResult(successful=False, reason=f"{others} are read at start-up only; restart "
                                                                f"the agent to change them")
        if not any(n in WEIGHT_PARAMETERS for n in changed):
            return SetParametersResult(successful=True)
        if self.core.verifier is not None:
            return SetParametersResult(successful=False, reason="this agent takes signed weights only "
                                                                "(morl-reconfigure --key-file)")
        latest = self.core.pending_weights if self.core.pending_weights is not None else self.core.weights
        weights = {n: changed.get(n, latest[i]) for i, n in enumerate(WEIGHT_PARAMETERS)}
        problem = self.core.on_weights({n: float(v) for n, v in weights.items()}, source="parameters")
        return SetParametersResult(successful=problem is None, reason=problem or "")


def main(argv: Sequence[str] | None = None) -> int:
    # First of all: a SIGINT/SIGTERM from here on ends the run cleanly (log finished, checkpoint, 0).
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    argv = list(sys.argv if argv is None else ["agent", *argv])
    # The retrain thread holds the GIL between torch calls; a short switch interval bounds how long
    # a decision waits for it (default 5 ms, the whole latency budget).
    sys.setswitchinterval(0.0005)
    status = init_node_process("agent", argv, build_parser())
    if status is not None:
        return status
    node = None
    try:
        node = AgentNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        window = node.core.settings.weights_discovery_s
        started = time.monotonic()
        while not stop.is_set() and node.fatal is None \
                and not node.latched_weights_settled(time.monotonic() - started, window):
            executor.spin_once(timeout_sec=0.05)
        if node.fatal is None:
            node.start_control()
        while not stop.is_set() and node.fatal is None:
            executor.spin_once(timeout_sec=0.1)
        if node.fatal is not None:
            raise node.fatal
        return 0
    except (AgentConfigError, StateFileBusy, MessageError, ValueError, ParameterException) as exc:
        print(f"agent: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a start-up that cannot write its files at all
        print(f"agent: cannot start: {exc}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.core.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
