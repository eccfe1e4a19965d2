"""Conversion between ``std_msgs/msg/Float64MultiArray`` and the topic conventions of
:mod:`morl_interfaces.topics`, the QoS profile of every topic, the shared start of a node process
(discovery range, security check) and a subscription that tells which publisher sent each message.

This is the only module that knows how a :class:`~morl_interfaces.topics.TopicSpec` maps onto a ROS
message; nodes and tools call :func:`to_msg` / :func:`from_msg` and :func:`qos_for`.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import sys
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rclpy.type_support import check_is_valid_msg_type
from rclpy.utilities import remove_ros_args
from rclpy.waitable import NumberOfEntities, Waitable
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from morl_interfaces.topics import ALL_TOPICS, MessageError, QosSpec, TopicSpec
from morl_interfaces.topics import LATCHED_QOS as LATCHED_SPEC
from morl_interfaces.topics import STREAM_QOS as STREAM_SPEC

_HISTORY = {"keep_last": HistoryPolicy.KEEP_LAST, "keep_all": HistoryPolicy.KEEP_ALL}
_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE, "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}


def qos_profile(qos: QosSpec) -> QoSProfile:
    """The rclpy profile of a :class:`~morl_interfaces.topics.QosSpec`."""
    return QoSProfile(history=_HISTORY[qos.history], depth=qos.depth,
                      reliability=_RELIABILITY[qos.reliability], durability=_DURABILITY[qos.durability])


STREAM_QOS = qos_profile(STREAM_SPEC)
LATCHED_QOS = qos_profile(LATCHED_SPEC)
STATUS_QOS = qos_profile(LATCHED_SPEC)
TOPIC_QOS: dict[str, QoSProfile] = {name: qos_profile(spec.qos) for name, spec in ALL_TOPICS.items()}


def qos_for(spec: TopicSpec) -> QoSProfile:
    """The QoS profile of ``spec``'s topic (publisher and subscriber use the same one); a new object on
    every call, since rclpy's QoS overrides change the profile they are given."""
    if spec.name not in TOPIC_QOS:
        raise MessageError(f"no QoS profile defined for topic {spec.name!r}")
    return qos_profile(ALL_TOPICS[spec.name].qos if spec.name in ALL_TOPICS else spec.qos)


def to_msg(spec: TopicSpec, values: Mapping[str, float]) -> Float64MultiArray:
    """A ``Float64MultiArray`` with one labelled dimension per field of ``spec`` (and per optional
    field, when ``values`` has them).

    Raises :class:`MessageError` when a field is missing or unknown.
    """
    optional = [name for name in spec.optional_fields if name in values]
    labels, data = spec.encode({k: v for k, v in values.items() if k not in optional})
    if optional:  # e.g. the signature of morl/weights: all of them, after the required fields
        if len(optional) != len(spec.optional_fields):
            raise MessageError(f"{spec.name}: optional fields {list(spec.optional_fields)} go all together, "
                               f"got only {optional}")
        labels += list(spec.optional_fields)
        data += [float(values[name]) for name in spec.optional_fields]
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=1, stride=1) for label in labels]
    msg.layout.data_offset = 0
    msg.data = data
    return msg


def from_msg(spec: TopicSpec, msg: Float64MultiArray) -> dict[str, float]:
    """Validated field dict of a received message; raises :class:`MessageError` naming the problem."""
    if not isinstance(msg, Float64MultiArray):
        raise MessageError(f"{spec.name}: expected std_msgs/msg/Float64MultiArray, got {type(msg).__name__}")
    if msg.layout.data_offset != 0:
        raise MessageError(f"{spec.name}: layout.data_offset must be 0, got {msg.layout.data_offset}")
    return spec.decode([dim.label for dim in msg.layout.dim], list(msg.data))


DISCOVERY_RANGES = ("LOCALHOST", "SUBNET", "OFF", "SYSTEM_DEFAULT")
SECURITY_DOC = "docs/security.md"
_discovery_summary = ""


def discovery_setting(environ: MutableMapping[str, str]) -> str:
    """Make localhost-only discovery the default and describe the discovery in force.

    When the environment sets none of ``ROS_AUTOMATIC_DISCOVERY_RANGE``, ``ROS_STATIC_PEERS`` and
    ``ROS_LOCALHOST_ONLY``, sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in ``environ``: a node
    started by hand does not join subnet-wide multicast discovery. Raises ValueError for a range that
    ROS does not know.
    """
    value = environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "")
    peers = environ.get("ROS_STATIC_PEERS", "")
    if not value and not peers and "ROS_LOCALHOST_ONLY" not in environ:
        environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        return "discovery LOCALHOST (default; ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET for a multi-host cell)"
    if value and value not in DISCOVERY_RANGES:
        raise ValueError(f"ROS_AUTOMATIC_DISCOVERY_RANGE={value} is not one of {list(DISCOVERY_RANGES)}")
    text = f"discovery {value} (ROS_AUTOMATIC_DISCOVERY_RANGE)" if value else "discovery by the ROS default range"
    return text + (f", static peers {peers}" if peers else "")


def discovery_summary() -> str:
    """What :func:`init_node_process` found or set, for a node's start-up line."""
    return _discovery_summary


def security_plugins_missing() -> bool:
    """True when ROS security is asked for but this install's Fast DDS has no security plugins.

    The PyPI ROS wheels build Fast DDS without them; their rmw library then holds the error text it
    raises at node creation, which is what is looked for (a full ROS install has the plugins).
    """
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") not in ("rmw_fastrtps_cpp", ""):
        return False
    marker = b"doesn't have the security libraries"
    library_dirs = [Path(rclpy.__file__).resolve().parents[3]]
    prefixes = os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
    library_dirs += [Path(prefix) / "lib" for prefix in prefixes if prefix]
    for directory in library_dirs:
        library = directory / "librmw_fastrtps_shared_cpp.so"
        if library.is_file():
            try:
                return marker in library.read_bytes()
            except OSError:
                return False
    return False


def init_node_process(prog: str, argv: Sequence[str], parser: argparse.ArgumentParser) -> int | None:
    """Shared start of a node program: ``--help`` (and no other plain options) through ``parser``,
    localhost-only discovery unless the environment chooses (:func:`discovery_setting`), a refusal of
    ``ROS_SECURITY_ENABLE=true`` where the DDS library cannot do it, then ``rclpy.init`` without rclpy's
    own signal handlers (the node owns SIGINT/SIGTERM).

    Returns None when ROS is initialised, else the exit status (2) after one line naming the problem.
    """
    global _discovery_summary
    try:
        plain_args = remove_ros_args(list(argv))[1:]
    except Exception as exc:  # rclpy's RCLInvalidROSArgsError has no public base class
        print(f"{prog}: invalid --ros-args: {exc}", file=sys.stderr)
        return 2
    parser.parse_args(plain_args)
    try:
        _discovery_summary = discovery_setting(os.environ)
    except ValueError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if os.environ.get("ROS_SECURITY_ENABLE") == "true" and security_plugins_missing():
        print(f"{prog}: ROS_SECURITY_ENABLE=true, but the PyPI ROS wheels' Fast DDS has no security plugins; "
              f"SROS2 needs a full ROS install (see {SECURITY_DOC}), or unset ROS_SECURITY_ENABLE", file=sys.stderr)
        return 2
    try:
        rclpy.init(args=list(argv), signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # malformed --params-file and the like (rclpy raises RCLError)
        print(f"{prog}: cannot start: {exc}", file=sys.stderr)
        return 2
    return None


# ------------------------------------------------------------------------- publisher-aware subscription
# rclpy 7.1 (Jazzy) hands a subscription callback no publisher GID, so the message is taken through rcl
# directly: rcl_take_serialized_message fills rmw_message_info_t, publisher_gid included.
RMW_GID_STORAGE_SIZE = 16  # rmw/types.h since Iron
RCL_RET_OK = 0
RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401


class _Allocator(ctypes.Structure):
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p), ("reallocate", ctypes.c_void_p),
                ("zero_allocate", ctypes.c_void_p), ("state", ctypes.c_void_p)]


class _SerializedMessage(ctypes.Structure):  # rcutils_uint8_array_t
    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", _Allocator)]


class _Gid(ctypes.Structure):
    _fields_ = [("implementation_identifier", ctypes.c_char_p), ("data", ctypes.c_uint8 * RMW_GID_STORAGE_SIZE)]


class _MessageInfo(ctypes.Structure):
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64), ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", _Gid), ("from_intra_process", ctypes.c_bool)]


_c_libraries: dict[str, Any] = {}


def _rcl() -> tuple[Any, Any]:
    """librcl and librcutils, the copies rclpy loaded (a loaded soname is found without a search)."""
    if not _c_libraries:
        rcl, rcutils = ctypes.CDLL("librcl.so"), ctypes.CDLL("librcutils.so")
        rcutils.rcutils_get_default_allocator.restype = _Allocator
        rcutils.rcutils_uint8_array_init.argtypes = [ctypes.POINTER(_SerializedMessage), ctypes.c_size_t,
                                                     ctypes.POINTER(_Allocator)]
        rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_SerializedMessage)]
        rcl.rcl_take_serialized_message.argtypes = [ctypes.c_void_p, ctypes.POINTER(_SerializedMessage),
                                                    ctypes.POINTER(_MessageInfo), ctypes.c_void_p]
        _c_libraries.update(rcl=rcl, rcutils=rcutils)
    return _c_libraries["rcl"], _c_libraries["rcutils"]


def endpoint_gid(gid: Sequence[int]) -> bytes:
    """A GID as ``get_publishers_info_by_topic`` lists it (``endpoint_gid``), as the bytes
    :class:`SenderSubscription` passes."""
    return bytes(gid[:RMW_GID_STORAGE_SIZE])


UNKNOWN_NODE_NAME = "_NODE_NAME_UNKNOWN_"
"""What the graph lists for an endpoint whose node is not discovered yet (rmw_dds_common)."""


def publisher_nodes(node: Any, topic: str) -> dict[bytes, str]:
    """GID -> fully qualified node name of every publisher on ``topic`` whose node the graph knows
    (an endpoint is discovered a moment before the name of its node)."""
    out = {}
    for info in node.get_publishers_info_by_topic(topic):
        if info.node_name == UNKNOWN_NODE_NAME:
            continue
        namespace = info.node_namespace.rstrip("/")
        out[endpoint_gid(info.endpoint_gid)] = f"{namespace}/{info.node_name}"
    return out


class SenderSubscription(Waitable):
    """A subscription whose callback receives ``(msg, publisher_gid)``, the GID as bytes.

    It waits in the node's executor like any subscription (a :class:`rclpy.waitable.Waitable`);
    QoS overrides are declared as for ``create_subscription`` when ``qos_overriding_options`` is given.
    """

    def __init__(self, node: Any, msg_type: Any, topic: str, callback: Callable[[Any, bytes], None],
                 qos: QoSProfile, qos_overriding_options: Any = None):
        super().__init__(node.default_callback_group)
        check_is_valid_msg_type(msg_type)
        if qos_overriding_options is not None:
            from rclpy.qos_overriding_options import _declare_qos_parameters
            from rclpy.subscription import Subscription

            _declare_qos_parameters(Subscription, node, node.resolve_topic_name(topic), qos, qos_overriding_options)
        self.qos_profile = qos
        with node.handle:
            self._subscription = _rclpy.Subscription(node.handle, msg_type, topic, qos.get_c_qos_profile())
        rcl, rcutils = _rcl()
        self._rcl = rcl
        self._buffer = _SerializedMessage()
        allocator = rcutils.rcutils_get_default_allocator()
        if rcutils.rcutils_uint8_array_init(ctypes.byref(self._buffer), 256, ctypes.byref(allocator)) != RCL_RET_OK:
            raise MemoryError("cannot allocate the serialized message buffer")
        self._msg_type = msg_type
        self._callback = callback
        self._node = node
        self._index: int | None = None
        self._ready = False
        node.add_waitable(self)

    @property
    def topic_name(self) -> str:
        with self._subscription:
            return self._subscription.get_topic_name()

    def get_publisher_count(self) -> int:
        with self._subscription:
            return self._subscription.get_publisher_count()

    def _take(self) -> tuple[bytes, bytes] | None:
        info = _MessageInfo()
        with self._subscription:
            ret = self._rcl.rcl_take_serialized_message(self._subscription.pointer, ctypes.byref(self._buffer),
                                                        ctypes.byref(info), None)
        if ret == RCL_RET_SUBSCRIPTION_TAKE_FAILED:
            return None
        if ret != RCL_RET_OK:
            raise RuntimeError(f"{self.topic_name}: rcl_take_serialized_message failed with status {ret}")
        return (ctypes.string_at(self._buffer.buffer, self._buffer.buffer_length),
                bytes(info.publisher_gid.data))

    # Waitable API
    def __enter__(self) -> None:
        self._subscription.__enter__()

    def __exit__(self, t, v, tb) -> None:
        self._subscription.__exit__(t, v, tb)

    def get_num_entities(self) -> NumberOfEntities:
        return NumberOfEntities(num_subs=1)

    def add_to_wait_set(self, wait_set) -> None:
        with self._subscription:
            self._index = wait_set.add_subscription(self._subscription)

    def is_ready(self, wait_set) -> bool:
        if self._index is not None and wait_set.is_ready("subscription", self._index):
            self._ready = True
        return self._ready

    def take_data(self) -> list[tuple[bytes, bytes]]:
        self._ready = False
        taken = []
        while (message := self._take()) is not None:
            taken.append(message)
        return taken

    async def execute(self, taken_data: list[tuple[bytes, bytes]]) -> None:
        for data, gid in taken_data or ():
            self._callback(deserialize_message(data, self._msg_type), gid)

    def destroy(self) -> None:
        """Remove from the node and free the subscription (call before the node is destroyed)."""
        self._node.remove_waitable(self)
        self._subscription.destroy_when_not_in_use()
        _rcl()[1].rcutils_uint8_array_fini(ctypes.byref(self._buffer))


__all__ = ["ALL_TOPICS", "LATCHED_QOS", "STATUS_QOS", "STREAM_QOS", "TOPIC_QOS", "SenderSubscription",
           "discovery_setting", "discovery_summary", "endpoint_gid", "from_msg", "init_node_process",
           "publisher_nodes", "qos_for", "to_msg"]
