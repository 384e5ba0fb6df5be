"""Standard health reporting: every node publishes diagnostic_msgs/DiagnosticArray.

Once per period each node reports one DiagnosticStatus (name ``<node>: <component>``,
hardware_id the node name) with its counters as key-value pairs: queue depth, drops, rejected
inputs per reason, step time, errors and the last error. The level is ERROR while the node's core
is unavailable, WARN in a period in which drops, rejections or errors rose, OK otherwise; the
message says which. rqt_robot_monitor, diagnostic_aggregator and ``ros2 topic echo
/diagnostics`` read it as they read any driver's.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Optional, Tuple

from rclpy.node import Node

DIAGNOSTICS_TOPIC = '/diagnostics'
OK, WARN, ERROR = 0, 1, 2

# (component, values, rising counters, fatal problem or '') per reported status.
Report = Tuple[str, Dict[str, Any], Dict[str, int], str]


class Diagnostics:
    """Publish the reports of ``collect()`` on /diagnostics every ``period_s``."""

    def __init__(self, node: Node, period_s: float,
                 collect: Callable[[], List[Report]]) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        self.node = node
        self.collect = collect
        self.pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self.last: Dict[Tuple[str, str], int] = {}
        self.timer = node.create_timer(period_s, self.publish)

    def level_of(self, component: str, rising: Dict[str, int],
                 fatal: str) -> Tuple[int, str]:
        """Return (level, message): ERROR on ``fatal``, WARN when a counter rose, else OK."""
        if fatal:
            return ERROR, fatal
        up = []
        for name, value in rising.items():
            before = self.last.get((component, name), 0)
            if value > before:
                up.append(f'{value - before} {name}')
            self.last[(component, name)] = value
        if up:
            return WARN, 'since the last report: ' + ', '.join(up)
        return OK, 'ok'

    def publish(self) -> Optional[Any]:
        """Build and publish one DiagnosticArray; return it (None when collecting failed)."""
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        try:
            reports = self.collect()
        except Exception as e:  # noqa: BLE001 - health reporting must never take a node down
            self.node.get_logger().error(f'diagnostics unavailable: {e}')
            return None
        arr = DiagnosticArray()
        arr.header.stamp = self.node.get_clock().now().to_msg()
        name = self.node.get_name()
        for component, values, rising, fatal in reports:
            level, message = self.level_of(component, rising, fatal)
            st = DiagnosticStatus(level=bytes([level]), name=f'{name}: {component}',
                                  message=message, hardware_id=name)
            for key, value in list(values.items()) + list(rising.items()):
                st.values.append(KeyValue(key=str(key), value=_text(value)))
            arr.status.append(st)
        self.pub.publish(arr)
        return arr


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f'{value:.4g}'
    if isinstance(value, dict):
        return ', '.join(f'{k}: {v}' for k, v in sorted(value.items())) or 'none'
    return str(value)


def worker_values(worker: Any) -> Dict[str, Any]:
    """Return the counters of a BoundedWorker for a report."""
    return {'frames_received': worker.received, 'frames_processed': worker.processed,
            'queue_depth': worker.depth(), 'queue_capacity_per_stream': worker.capacity,
            'drop_policy': worker.drop_policy, 'median_step_s': worker.median_duration_s(),
            'dropped_by_stream': dict(worker.dropped_by_stream)}


class Latency:
    """Per image, the seconds to its first pose, over the newest ``keep`` posed images.

    Counted from its features reaching the node, and from its stamp (ROS time: meaningful live
    and on a replay with /clock; values outside 0-600 s, a replay against the wall clock, are
    not counted).
    """

    def __init__(self, keep: int = 500, max_pending: int = 10000) -> None:
        """Keep the figures of the newest ``keep`` images; forget unposed ones beyond."""
        import collections
        self.pending: 'collections.OrderedDict[str, Tuple[float, int]]' = \
            collections.OrderedDict()
        self.max_pending = int(max_pending)
        self.from_arrival_s: 'collections.deque[float]' = collections.deque(maxlen=keep)
        self.from_stamp_s: 'collections.deque[float]' = collections.deque(maxlen=keep)

    def arrived(self, image_id: str, stamp_ns: int, now_s: float) -> None:
        """Note an image's arrival (``now_s`` monotonic)."""
        self.pending[image_id] = (now_s, int(stamp_ns))
        while len(self.pending) > self.max_pending:
            self.pending.popitem(last=False)

    def posed(self, image_id: str, now_s: float, ros_now_ns: int) -> None:
        """Note a published pose; only an image's first one counts."""
        got = self.pending.pop(image_id, None)
        if got is None:
            return
        self.from_arrival_s.append(now_s - got[0])
        since_stamp = (ros_now_ns - got[1]) * 1e-9
        if 0.0 <= since_stamp <= 600.0:
            self.from_stamp_s.append(since_stamp)

    @staticmethod
    def _pct(values: Any, q: float) -> float:
        import numpy as np
        return float(np.percentile(list(values), q)) if len(values) else float('nan')

    def summary(self) -> Dict[str, float]:
        """Return p50 / p95 of both figures (NaN before the first pose)."""
        return {'latency_p50_s': self._pct(self.from_arrival_s, 50),
                'latency_p95_s': self._pct(self.from_arrival_s, 95),
                'latency_from_stamp_p50_s': self._pct(self.from_stamp_s, 50),
                'latency_from_stamp_p95_s': self._pct(self.from_stamp_s, 95)}
