"""What every node of the package shares: parameters from config dataclasses, QoS, main()."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Callable, Dict, List, Optional, Type, TypeVar

import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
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
# A pose output in AMCL's style: KeepLast(1), reliable, transient local.
POSE_QOS = LATCHED_QOS
# Derived data between our own nodes (features, matches, priors): reliable, deep queue.
RELIABLE_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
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


def descriptor_for(cls: type, f: dataclasses.Field) -> ParameterDescriptor:
    """Build the ROS parameter descriptor of one config field from its type and metadata."""
    t = field_type(cls, f)
    meta = f.metadata
    if typing.get_origin(t) in (tuple, list):
        ptype = _ROS_ARRAY_TYPES[typing.get_args(t)[0]]
    else:
        ptype = _ROS_TYPES[t]
    desc = ParameterDescriptor(name=f.name, type=ptype,
                               description=meta.get('help', ''),
                               read_only=bool(meta.get('read_only', False)))
    lo, hi = meta.get('min'), meta.get('max')
    if lo is not None and hi is not None:
        if t is float:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(lo), to_value=float(hi), step=0.0)]
        elif t is int:
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    if meta.get('choices'):
        desc.additional_constraints = 'one of: ' + ', '.join(map(str, meta['choices']))
    return desc


def declare_config(node: Node, cls: Type[C], prefix: str = '',
                   on_change: Optional[Callable[[C], None]] = None) -> C:
    """Declare one ROS parameter per field of ``cls`` and return the resulting config.

    Values come from the node's parameter overrides (YAML / command line) or the dataclass
    defaults; each is validated like the core validates it. A set-parameters callback rejects
    bad values later on and, for accepted ones, rebuilds the config and calls ``on_change``.
    """
    defaults = cls()  # every config dataclass has defaults for all fields
    names: Dict[str, str] = {}
    for f in dataclasses.fields(cls):
        pname = prefix + f.name
        names[pname] = f.name
        default = getattr(defaults, f.name)
        desc = descriptor_for(cls, f)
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
    """Return a vehicle's absolute topic: ('drone0', 'image') -> '/drone0/image'."""
    return '/' + '/'.join(p.strip('/') for p in (vehicle, name) if p.strip('/'))


def run_node(node_factory: Callable[[], Node], args: Optional[List[str]] = None,
             threads: int = 2) -> int:
    """Run a node the standard way: init, spin, stop on Ctrl-C or external shutdown, clean up."""
    rclpy.init(args=args)
    node = None
    status = 0
    try:
        node = node_factory()
        executor = MultiThreadedExecutor(num_threads=threads)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ConfigError as e:
        # Bad configuration is the one thing a node may refuse to start on.
        (node.get_logger() if node else rclpy.logging.get_logger('cvdsfm_ros')).fatal(str(e))
        status = 2
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return status
