"""What every node of the package shares: parameters from config dataclasses, QoS, main()."""

from __future__ import annotations

import dataclasses
import logging
import signal
import threading
import typing
from typing import Any, Callable, Dict, List, Optional, Type, TypeVar

import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

from cvdsfm_ros.core.config import ConfigError, field_type, validate_value

C = TypeVar('C')

# REP-2003: sensor data best effort with a small queue.
SENSOR_QOS = qos_profile_sensor_data
# Latched data (maps, tiles, datum): reliable and transient local.
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         history=HistoryPolicy.KEEP_LAST)
# Small, frequent sensor inputs (fixes, headings, camera infos): best effort like SensorDataQoS
# but deep enough to ride out a callback held up by an update (a flood of 10 Hz fixes is 5 s).
SMALL_SENSOR_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT,
                              durability=DurabilityPolicy.VOLATILE,
                              history=HistoryPolicy.KEEP_LAST)
# A pose output in AMCL's style: KeepLast(1), reliable, transient local.
POSE_QOS = LATCHED_QOS
# Navigation measurements (one per image): reliable, transient local, a few deep so a burst of
# images localized in one update all reach a subscriber.
NAV_QOS = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
# Derived data between our own nodes (features, matches, priors): reliable, deep queue.
RELIABLE_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
# The front ends' outputs (features, matches, priors), which cross hosts in a split graph:
# reliable, and deep enough that what a front end published while its link was down stays in
# its writer's history to be resent when the link is back (within the Fast DDS lease of
# config/fastdds_multihost.xml), and that the burst that then comes fits in the reader's.
# Matches come several per image (one message per pair), features at up to ~300 KB each.
FEATURES_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
MATCHES_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
PRIORS_QOS = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)

_ROS_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
}
_ROS_ARRAY_TYPES = {
    bool: ParameterType.PARAMETER_BOOL_ARRAY,
    int: ParameterType.PARAMETER_INTEGER_ARRAY,
    float: ParameterType.PARAMETER_DOUBLE_ARRAY,
    str: ParameterType.PARAMETER_STRING_ARRAY,
}


_FAR = 1.0e300  # the far end of a float range open on that side
_FAR_INT = 2 ** 62


def descriptor_for(cls: type, f: dataclasses.Field, live: bool = True) -> ParameterDescriptor:
    """Build the ROS parameter descriptor of one config field from its type and metadata.

    Read-only unless ``live`` (the node applies it when set) and not marked read_only.
    """
    t = field_type(cls, f)
    meta = f.metadata
    if typing.get_origin(t) in (tuple, list):
        ptype = _ROS_ARRAY_TYPES[typing.get_args(t)[0]]
    else:
        ptype = _ROS_TYPES[t]
    desc = ParameterDescriptor(name=f.name, type=ptype,
                               description=meta.get('help', ''),
                               read_only=bool(meta.get('read_only', False)) or not live)
    lo, hi = meta.get('min'), meta.get('max')
    if lo is not None or hi is not None:  # a half-open range gets the type's far end
        if t is float:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(-_FAR if lo is None else lo),
                to_value=float(_FAR if hi is None else hi), step=0.0)]
        elif t is int:
            desc.integer_range = [IntegerRange(from_value=int(-_FAR_INT if lo is None else lo),
                                               to_value=int(_FAR_INT if hi is None else hi),
                                               step=1)]
    if t is float:
        # an integer literal (``-p x:=5``) is a valid float value: the type is checked here
        desc.dynamic_typing = True
    if meta.get('choices'):
        desc.additional_constraints = 'one of: ' + ', '.join(map(str, meta['choices']))
    return desc


def declare_config(node: Node, cls: Type[C], prefix: str = '',
                   on_change: Optional[Callable[[C], None]] = None) -> C:
    """Declare one ROS parameter per field of ``cls`` and return the resulting config.

    Values come from the node's parameter overrides (YAML / command line) or the dataclass
    defaults; each is validated like the core validates it. Without ``on_change`` every
    parameter is read-only (the node reads it at start-up); with it, the fields not marked
    read_only may be set at runtime: a set-parameters callback rejects bad values and, for
    accepted ones, rebuilds the config and calls ``on_change`` with it.
    """
    defaults = cls()  # every config dataclass has defaults for all fields
    names: Dict[str, str] = {}
    for f in dataclasses.fields(cls):
        pname = prefix + f.name
        names[pname] = f.name
        default = getattr(defaults, f.name)
        desc = descriptor_for(cls, f, live=on_change is not None)
        if isinstance(default, tuple):
            # An empty list does not tell ROS its element type: declare the type instead.
            default = list(default) if default else Parameter.Type(desc.type)
        node.declare_parameter(pname, default, desc)
    values = {}
    for pname, fname in names.items():
        try:
            value = node.get_parameter(pname).value
        except ParameterUninitializedException:  # an array declared empty
            value = None
        if value is None:
            value = ()
        try:
            values[fname] = validate_value(cls, fname, value)
        except ConfigError as e:
            raise ConfigError(f'parameter {pname}: {e}') from None
    holder: List[C] = [cls(**values)]

    def _check(params: List[Any]) -> SetParametersResult:
        updated = dataclasses.asdict(holder[0])
        for p in params:
            if p.name not in names:
                continue
            try:
                updated[names[p.name]] = validate_value(cls, names[p.name], p.value)
            except ConfigError as e:
                return SetParametersResult(successful=False, reason=str(e))
        try:
            new = cls(**updated)
        except (ValueError, TypeError) as e:
            return SetParametersResult(successful=False, reason=str(e))
        if new != holder[0]:
            holder[0] = new
            if on_change is not None:
                on_change(new)
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(_check)
    return holder[0]


def image_id(vehicle: str, stamp_ns: int) -> str:
    """Return the unique id of an image: '<vehicle>/<stamp in ns>'."""
    return f'{vehicle}/{stamp_ns}'


def stamp_to_ns(stamp: Any) -> int:
    """Convert a builtin_interfaces/Time to integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Any:
    """Convert integer nanoseconds to a builtin_interfaces/Time."""
    from builtin_interfaces.msg import Time
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def vehicle_topic(vehicle: str, name: str) -> str:
    """Return a vehicle's topic, relative to the node's namespace.

    ('drone0', 'image') -> 'drone0/image': ``/drone0/image`` in the root namespace, moved to
    ``/robotA/drone0/image`` by ``-r __ns:=/robotA``. A vehicle given absolute ('/drone0')
    stays absolute.
    """
    parts = '/'.join(p.strip('/') for p in (vehicle, name) if p.strip('/'))
    return '/' + parts if vehicle.startswith('/') else parts


def served_vehicles(serve: Any, vehicles: Any) -> set:
    """Return the vehicles an instance serves: ``serve``, or all of ``vehicles.names`` if empty.

    A name not in ``vehicles.names`` is a ConfigError (the node refuses to start).
    """
    served = set(serve or vehicles.names)
    unknown = sorted(served - set(vehicles.names))
    if unknown:
        raise ConfigError(f'serve_vehicles: {", ".join(unknown)} not in vehicles.names')
    return served


def subscribe_vehicle_sensors(node: Node, vehicles: Any, fixes: Any, headings: Any,
                              on_info: Callable[[str, Any], None],
                              on_image: Optional[Callable[[str, Any], None]] = None,
                              image_vehicles: Optional[Any] = None,
                              heights: Optional[Any] = None) -> None:
    """Subscribe to every vehicle's fix, heading, camera info (and images when ``on_image``).

    Images are raw ``<image_topic>`` or ``<image_topic>/compressed`` with
    ``vehicles.compressed``, of ``image_vehicles`` only when given; the heading topic only when
    ``vehicles.heading_topic`` is set, the height topic (sensor_msgs/Range) when
    ``vehicles.height_topic`` is and ``heights`` takes it.
    """
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu, NavSatFix, Range
    for vehicle in vehicles.names:
        def sub(msg_type: Any, name: str, callback: Callable[[str, Any], None],
                v: str = vehicle, qos: Any = SMALL_SENSOR_QOS) -> None:
            node.create_subscription(msg_type, vehicle_topic(v, name),
                                     lambda m: callback(v, m), qos)

        if on_image is not None and (image_vehicles is None or vehicle in image_vehicles):
            if vehicles.compressed:
                sub(CompressedImage, vehicles.image_topic + '/compressed', on_image,
                    qos=SENSOR_QOS)
            else:
                sub(Image, vehicles.image_topic, on_image, qos=SENSOR_QOS)
        sub(CameraInfo, vehicles.camera_info_topic, on_info)
        sub(NavSatFix, vehicles.fix_topic, fixes.add)
        if vehicles.heading_topic:
            sub(Imu, vehicles.heading_topic, headings.add)
        if heights is not None and vehicles.height_topic:
            sub(Range, vehicles.height_topic, heights.add)


def run_node(node_factory: Callable[[], Node], args: Optional[List[str]] = None,
             threads: int = 2) -> int:
    """Run a node the standard way: init, spin, stop on SIGINT / SIGTERM, clean up, exit 0.

    The signals are handled here, not by rclpy: some native libraries (glog, loaded with
    pycolmap) install a SIGTERM handler of their own that prints a stack trace and kills the
    process before the node could save its state. After the node is built (every library
    loaded) SIGINT and SIGTERM get one Python handler that asks the spin loop to stop; the node's
    ``close()`` (stop workers, save) runs, then the process exits with status 0. A second signal
    while stopping is ignored; the stop itself is bounded by the node's own timeouts.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    status = 0
    stop = threading.Event()
    executor = None

    def _on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _on_signal)
        node = node_factory()
        _forward_core_logs(node)
        for sig in (signal.SIGINT, signal.SIGTERM):  # again: libraries loaded since replace them
            signal.signal(sig, _on_signal)
        executor = MultiThreadedExecutor(num_threads=threads)
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.2)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ConfigError as e:
        # Bad configuration is the one thing a node may refuse to start on.
        (node.get_logger() if node else rclpy.logging.get_logger('cvdsfm_ros')).fatal(str(e))
        status = 2
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)  # stopping already: do not cut the clean-up short
        if node is not None and stop.is_set():
            node.get_logger().info('stopping on signal')
        if executor is not None:
            # Callbacks still running on the executor's threads finish before the node goes.
            executor.shutdown(timeout_sec=5.0)
            pool = getattr(executor, '_executor', None)  # MultiThreadedExecutor's thread pool
            if pool is not None:
                pool.shutdown(wait=True)
        if node is not None:
            close = getattr(node, 'close', None)
            if close is not None:
                try:
                    close()
                except Exception as e:  # noqa: BLE001 - still destroy the node and shut down
                    node.get_logger().error(f'clean-up failed: {e}')
                    status = status or 1
            node.destroy_node()
        rclpy.try_shutdown()
    return status


class _NodeLogHandler(logging.Handler):
    """Forward the core's Python log records to the node's rclpy logger."""

    def __init__(self, node: Node) -> None:
        super().__init__(logging.INFO)
        self.node = node
        self.setFormatter(logging.Formatter('%(name)s: %(message)s'))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
            log = self.node.get_logger()
            if record.levelno >= logging.ERROR:
                log.error(text)
            elif record.levelno >= logging.WARNING:
                log.warn(text)
            else:
                log.info(text)
        except Exception:  # noqa: BLE001 - logging must never raise into the core
            self.handleError(record)


def _forward_core_logs(node: Node) -> None:
    """Send the package's Python logging (the core's) to the node's log, INFO and above."""
    logger = logging.getLogger('cvdsfm_ros')
    logger.setLevel(logging.INFO)
    logger.propagate = False
    logger.handlers = [_NodeLogHandler(node)]
