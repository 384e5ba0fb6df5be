"""The ``bag_player`` node: replay a rosbag2 (sqlite3 or MCAP) into live topics as raw CDR.

Messages are never deserialized: each recorded CDR buffer goes to ``Publisher.publish(bytes)``.
A publisher still needs its message class, resolved from the recorded type name; topics whose
type's Python package is not importable are skipped with a warning. With ``clock`` the bag time
goes out on /clock so nodes with ``use_sim_time`` follow the bag.

With ``loop`` and ``shift_stamps_per_loop`` every pass continues the timeline of the one before:
pass ``i`` publishes each header stamp, and the bag time on /clock, moved by ``i`` times (the
played span plus ``loop_gap_s``), so downstream nodes see new images on every pass. Only a
header that is a message's first field is moved (Image, CameraInfo, NavSatFix, ...); headers
nested deeper (e.g. in tf2_msgs/TFMessage) go out unchanged.
"""

from __future__ import annotations

import importlib
import struct
import sys
import threading
import time
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence, TypeVar

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cvdsfm_ros.core.bag import (BagError, BagMessage, BagReader, PlaybackStats, PlayConfig,
                                 Schedule, format_progress, make_topic_filter, parse_remaps,
                                 play)
from cvdsfm_ros.core.config import ConfigError
from cvdsfm_ros.nodes.common import declare_config
from cvdsfm_ros.nodes.configs import BagPlayerNodeConfig, BagPlayerOptions
from cvdsfm_ros.resources import max_message_bytes

C = TypeVar('C')

# rosbag2's /clock publisher (rclcpp::ClockQoS): keep last 1, best effort, volatile.
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)


NS_PER_S = 1_000_000_000
_CDR_PLAIN = (0x0000, 0x0001, 0x0006, 0x0007)  # CDR and plain XCDR2, big / little endian


def shift_header_stamp(data: bytes, shift_ns: int) -> bytes:
    """Return CDR ``data``, whose first field is a std_msgs/Header, with the stamp moved.

    Raises BagError on an unsupported encapsulation or a stamp outside the int32 seconds range.
    """
    if shift_ns == 0:
        return data
    if len(data) < 12:
        raise BagError(f'a {len(data)}-byte message cannot hold a header')
    kind = int.from_bytes(data[:2], 'big')
    if kind not in _CDR_PLAIN:
        raise BagError(f'cannot shift the stamp of CDR encapsulation 0x{kind:04x}')
    fmt = '<iI' if kind & 1 else '>iI'
    sec, nanosec = struct.unpack_from(fmt, data, 4)
    sec, nanosec = divmod(sec * NS_PER_S + nanosec + shift_ns, NS_PER_S)
    if not -2**31 <= sec < 2**31:
        raise BagError(f'shifted stamp {sec} s is out of the int32 range')
    out = bytearray(data)
    struct.pack_into(fmt, out, 4, sec, nanosec)
    return bytes(out)


def leads_with_header(msg_class: Any) -> bool:
    """Whether the first field of the ROS message class is a std_msgs/Header."""
    fields = iter(msg_class.get_fields_and_field_types().items())
    first = next(fields, None)
    return first is not None and first[1] == 'std_msgs/Header'


class SizeGate:
    """Refuses messages above the transport limit (DDS would drop them without a word).

    Counts the refused messages per topic and warns once per topic, naming size and limit.
    """

    def __init__(self, limit_bytes: int, warn: Callable[[str], None]) -> None:
        self.limit = int(limit_bytes)
        self.warn = warn
        self.refused: Dict[str, int] = {}

    def allows(self, topic: str, size: int) -> bool:
        """Whether a ``size``-byte message on ``topic`` may go out (counts it when not)."""
        if size <= self.limit:
            return True
        n = self.refused.get(topic, 0)
        self.refused[topic] = n + 1
        if n == 0:
            self.warn(f'{topic}: refusing a {size}-byte message, above the {self.limit}-byte '
                      'transport limit (maxMessageSize of the Fast DDS profile, or '
                      'max_message_bytes); later ones on this topic are only counted')
        return False

    @property
    def total(self) -> int:
        """Return the number of messages refused so far."""
        return sum(self.refused.values())

    def summary(self) -> str:
        """One line: how many were refused, per topic (empty when none)."""
        if not self.refused:
            return ''
        per = ', '.join(f'{t}: {n}' for t, n in sorted(self.refused.items()))
        return (f'refused {self.total} messages above the {self.limit}-byte transport limit '
                f'({per})')


class LoopShiftingReader:
    """A BagReader whose every pass moves header stamps by ``period_ns`` more than the last.

    :func:`play` reads one ``messages()`` iterator per pass; pass ``i`` yields the messages of
    ``header_topics`` (recorded names) with their header stamp moved by ``i * period_ns``. The
    record stamps stay as recorded, so the playback schedule is unchanged; :meth:`clock_ns`
    turns the bag time of the pass being played into the shifted timeline for /clock.
    """

    def __init__(self, reader: BagReader, period_ns: int, header_topics: Iterable[str]) -> None:
        if period_ns <= 0:
            raise ValueError('period_ns must be positive')
        self.reader = reader
        self.period_ns = int(period_ns)
        self.header_topics = frozenset(header_topics)
        self.passes = 0
        self._last_clock_ns: Optional[int] = None

    def __getattr__(self, name: str) -> Any:
        """Delegate everything else (topics, start_ns, end_ns, message_count) to the reader."""
        if name == 'reader':  # not set yet: no recursion
            raise AttributeError(name)
        return getattr(self.reader, name)

    @property
    def offset_ns(self) -> int:
        """Shift of the pass being played (0 before the first)."""
        return max(self.passes - 1, 0) * self.period_ns

    def clock_ns(self, bag_ns: int) -> int:
        """Return the shifted time for /clock of ``bag_ns``, never earlier than the last one.

        Between two passes the player's clock already wraps to the bag's start while the
        pass count has not moved on yet: that instant keeps the last time.
        """
        t = bag_ns + self.offset_ns
        if self._last_clock_ns is not None and t < self._last_clock_ns:
            return self._last_clock_ns
        self._last_clock_ns = t
        return t

    def messages(self, topics: Optional[Sequence[str]] = None,
                 start_ns: Optional[int] = None) -> Iterator[BagMessage]:
        """Yield one pass of messages, header stamps moved for this pass."""
        shift = self.passes * self.period_ns
        self.passes += 1
        return self._shifted(self.reader.messages(topics, start_ns=start_ns), shift)

    def _shifted(self, messages: Iterator[BagMessage], shift: int) -> Iterator[BagMessage]:
        for msg in messages:
            if shift and msg.topic in self.header_topics:
                msg = msg._replace(data=shift_header_stamp(msg.data, shift))
            yield msg


def resolve_msg_class(msgtype: str) -> Any:
    """Return the Python class of ``'pkg/msg/Type'``; raise ImportError when unavailable."""
    parts = msgtype.split('/')
    if len(parts) != 3 or not all(parts):
        raise ImportError(f'malformed message type name {msgtype!r}')
    pkg, sub, name = parts
    module = importlib.import_module(f'{pkg}.{sub}')
    try:
        return getattr(module, name)
    except AttributeError:
        raise ImportError(f'{pkg}.{sub} has no message {name}') from None


class BagPlayer(Node):
    """Replays one bag on a background thread; ``done`` is set when playback has ended."""

    def __init__(self, log_errors: bool = True, **kwargs: Any) -> None:
        """Declare parameters, open the bag and create publishers (raises BagError).

        ``log_errors`` False leaves reporting a playback error (``error``) to the caller.
        """
        super().__init__('bag_player', **kwargs)
        self._log_errors = log_errors
        self.config = declare_config(self, BagPlayerNodeConfig)
        self.options = declare_config(self, BagPlayerOptions)
        cfg, opt = self.config, self.options
        if not cfg.bag_path:
            raise ConfigError('parameter bag_path is empty: name the bag to play')
        self.done = threading.Event()
        self.error: Optional[BaseException] = None
        self.stats = PlaybackStats()
        self._stop = threading.Event()
        self._last_progress = ''
        self.size_gate = SizeGate(opt.max_message_bytes or max_message_bytes(),
                                  self.get_logger().warning)
        self.reader = BagReader(cfg.bag_path)
        accept = make_topic_filter(cfg.topics, cfg.exclude)
        remap = parse_remaps(cfg.remap)
        self._bag_pubs: Dict[str, Any] = {}
        playable: List[str] = []
        with_header: List[str] = []
        for topic in self.reader.topics:
            if not accept(topic.name):
                continue
            try:
                cls = resolve_msg_class(topic.msgtype)
            except ImportError as e:
                self.get_logger().warning(
                    f'skipping {topic.name}: type {topic.msgtype} is not importable ({e})')
                continue
            qos = QoSProfile(
                depth=opt.qos_depth, history=HistoryPolicy.KEEP_LAST,
                reliability=(ReliabilityPolicy.BEST_EFFORT if opt.best_effort
                             else ReliabilityPolicy.RELIABLE),
                durability=(DurabilityPolicy.TRANSIENT_LOCAL if topic.latched
                            else DurabilityPolicy.VOLATILE))
            out = remap.get(topic.name, topic.name)
            if out not in self._bag_pubs:
                self._bag_pubs[out] = self.create_publisher(cls, out, qos)
            playable.append(topic.name)
            if leads_with_header(cls):
                with_header.append(topic.name)
        self._clock_pub = None
        if cfg.clock:
            from rosgraph_msgs.msg import Clock
            self._clock_msg = Clock()
            self._clock_pub = self.create_publisher(Clock, '/clock', CLOCK_QOS)
        shift = cfg.loop and opt.shift_stamps_per_loop
        if opt.shift_stamps_per_loop and not cfg.loop:
            self.get_logger().warning('shift_stamps_per_loop has no effect without loop')
        self.play_config = PlayConfig(
            rate=cfg.rate, loop=cfg.loop, start_offset_s=cfg.start_offset_s,
            topics=tuple(playable), exclude=(), remap=cfg.remap, clock=cfg.clock,
            clock_rate_hz=opt.clock_rate_hz,
            # the gap also passes in wall time, so shifted stamps keep pace with the clock
            loop_pause_s=opt.loop_gap_s / cfg.rate if shift else 0.0)
        self.shifter: Optional[LoopShiftingReader] = None
        if playable and self.reader.message_count:
            try:  # reject a start offset past the end before anything is published
                sched = Schedule.for_bag(self.reader.start_ns, self.reader.end_ns,
                                         self.play_config)
            except BagError:
                self.reader.close()
                raise
            if shift:
                period_ns = sched.last_ns - sched.first_ns + int(round(opt.loop_gap_s * NS_PER_S))
                self.shifter = LoopShiftingReader(self.reader, period_ns, with_header)
                unchanged = sorted(set(playable) - set(with_header))
                self.get_logger().info(
                    f'shifting header stamps by {period_ns / NS_PER_S:.3f} s per loop'
                    + (f'; no leading header, unchanged: {unchanged}' if unchanged else ''))
        if not playable:
            self.get_logger().error('no playable topic in the bag after selection')
            self.reader.close()
            self.done.set()
            return
        self.get_logger().info(
            f'playing {len(playable)} topics of {cfg.bag_path} at rate {cfg.rate} (messages '
            f'above {self.size_gate.limit} bytes are refused)')
        self._thread = threading.Thread(target=self._run, name='bag_playback', daemon=True)
        self._thread.start()

    # PlaybackSink ------------------------------------------------------------------------
    def publish(self, topic: str, msgtype: str, data: bytes) -> None:
        """Publish one raw CDR buffer (one above the transport limit is refused)."""
        if self.size_gate.allows(topic, len(data)):
            self._bag_pubs[topic].publish(data)

    def clock(self, stamp_ns: int) -> None:
        """Publish the bag time on /clock."""
        if self._clock_pub is not None:
            if self.shifter is not None:
                stamp_ns = self.shifter.clock_ns(stamp_ns)
            self._clock_msg.clock.sec = stamp_ns // 1_000_000_000
            self._clock_msg.clock.nanosec = stamp_ns % 1_000_000_000
            self._clock_pub.publish(self._clock_msg)

    def progress(self, stats: PlaybackStats) -> None:
        """Keep the counters and draw the progress line."""
        self.stats = stats
        if self.options.progress:
            line = format_progress(stats)
            pad = ' ' * max(len(self._last_progress) - len(line), 0)
            sys.stderr.write('\r' + line + pad + ('\n' if stats.done else ''))
            sys.stderr.flush()
            self._last_progress = line

    # -------------------------------------------------------------------------------------
    def _subscribers(self, topic: str) -> set:
        """Names of the nodes subscribed to a played topic (those of wait_for_nodes)."""
        wanted = set(self.config.wait_for_nodes)
        names = {i.node_name for i in self.get_subscriptions_info_by_topic(topic)}
        return names & wanted if wanted else names

    def _missing(self) -> List[str]:
        """Topics without (wanted) subscribers, and wanted nodes subscribed to none."""
        if not self.config.wait_for_nodes:
            return [t for t, p in self._bag_pubs.items() if p.get_subscription_count() == 0]
        subs = {t: self._subscribers(t) for t in self._bag_pubs}
        seen = set().union(*subs.values()) if subs else set()
        return [t for t, n in subs.items() if not n] + \
            [f'node {n}' for n in self.config.wait_for_nodes if n not in seen]

    def _wait_for_subscribers(self) -> None:
        """Wait until every publisher has a subscriber, or the configured time has passed.

        With ``wait_for_nodes``, only those nodes' subscriptions count (a monitor that joined
        first does not start the playback) and each of them must subscribe to some topic.
        """
        deadline = time.monotonic() + self.config.wait_for_subscribers_s
        while not self._stop.is_set() and time.monotonic() < deadline:
            if not self._missing():
                return
            self._stop.wait(0.05)
        if self.config.wait_for_subscribers_s > 0 and not self._stop.is_set():
            self.get_logger().warning(f'playing without subscribers on {self._missing()}')

    def _run(self) -> None:
        """Playback thread body."""
        try:
            self._wait_for_subscribers()
            self._stop.wait(self.options.start_delay_s)
            if not self._stop.is_set():
                source = self.reader if self.shifter is None else self.shifter
                self.stats = play(source, self.play_config, self, self._stop)
        except BagError as e:
            self.error = e
            if self._log_errors:
                self.get_logger().error(str(e))
        except Exception as e:  # keep the node alive to report, never a silent thread death
            self.error = e
            self.get_logger().error(f'playback failed: {type(e).__name__}: {e}')
        finally:
            self.reader.close()
            if self.size_gate.total:
                self.get_logger().warning(self.size_gate.summary())
            self.done.set()

    def close(self) -> None:
        """Stop playback and wait for the thread (called before destroy_node)."""
        self._stop.set()
        thread = getattr(self, '_thread', None)
        if thread is not None:
            thread.join(timeout=5.0)


def spin_player(node: BagPlayer, stay: bool = False) -> None:
    """Spin ``node`` until playback is done (or forever with ``stay``)."""
    while rclpy.ok(context=node.context) and (stay or not node.done.is_set()):
        rclpy.spin_once(node, timeout_sec=0.1)


def main(args: Optional[List[str]] = None) -> int:
    """Entry point: ``ros2 run cvdsfm_ros bag_player --ros-args -p bag_path:=...``."""
    rclpy.init(args=args)
    node: Optional[BagPlayer] = None
    status = 0
    try:
        node = BagPlayer()
        spin_player(node, stay=not node.options.exit_when_done)
        status = 1 if node.error is not None else 0
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (BagError, ConfigError) as e:
        rclpy.logging.get_logger('bag_player').fatal(str(e))
        status = 2
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
