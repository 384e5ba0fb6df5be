"""The ``bag_player`` node: replay a rosbag2 (sqlite3 or MCAP) into live topics as raw CDR.

Messages are never deserialized: each recorded CDR buffer goes to ``Publisher.publish(bytes)``.
A publisher still needs its message class, resolved from the recorded type name; topics whose
type's Python package is not importable are skipped with a warning. With ``clock`` the bag time
goes out on /clock so nodes with ``use_sim_time`` follow the bag.
"""

from __future__ import annotations

import importlib
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, TypeVar

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cvdsfm_ros.core.bag import (BagError, BagReader, PlaybackStats, PlayConfig, Schedule,
                                 format_progress, make_topic_filter, parse_remaps, play)
from cvdsfm_ros.core.config import cfg_field, ConfigError
from cvdsfm_ros.nodes.common import declare_config
from cvdsfm_ros.nodes.configs import BagPlayerNodeConfig

C = TypeVar('C')

# rosbag2's /clock publisher (rclcpp::ClockQoS): keep last 1, best effort, volatile.
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)


_f = cfg_field  # field with help text, range and choices metadata


@dataclass(frozen=True)
class BagPlayerOptions:
    """Publishing and lifetime options of the bag_player node (besides BagPlayerNodeConfig)."""

    qos_depth: int = _f(100, 'publisher queue depth', min=1, max=100000)
    best_effort: bool = _f(False, 'publish best effort (sensor data) instead of reliable')
    clock_rate_hz: float = _f(100.0, '/clock rate between messages', min=1.0, max=10000.0)
    start_delay_s: float = _f(0.0, 'wait this long after creating publishers', min=0.0,
                              max=600.0)
    exit_when_done: bool = _f(True, 'shut the node down when playback ends')
    progress: bool = _f(False, 'print a progress line on stderr')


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
        self.reader = BagReader(cfg.bag_path)
        accept = make_topic_filter(cfg.topics, cfg.exclude)
        remap = parse_remaps(cfg.remap)
        self._bag_pubs: Dict[str, Any] = {}
        playable: List[str] = []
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
        self._clock_pub = None
        if cfg.clock:
            from rosgraph_msgs.msg import Clock
            self._clock_msg = Clock()
            self._clock_pub = self.create_publisher(Clock, '/clock', CLOCK_QOS)
        self.play_config = PlayConfig(
            rate=cfg.rate, loop=cfg.loop, start_offset_s=cfg.start_offset_s,
            topics=tuple(playable), exclude=(), remap=cfg.remap, clock=cfg.clock,
            clock_rate_hz=opt.clock_rate_hz)
        if playable and self.reader.message_count:
            try:  # reject a start offset past the end before anything is published
                Schedule.for_bag(self.reader.start_ns, self.reader.end_ns, self.play_config)
            except BagError:
                self.reader.close()
                raise
        if not playable:
            self.get_logger().error('no playable topic in the bag after selection')
            self.reader.close()
            self.done.set()
            return
        self.get_logger().info(
            f'playing {len(playable)} topics of {cfg.bag_path} at rate {cfg.rate}')
        self._thread = threading.Thread(target=self._run, name='bag_playback', daemon=True)
        self._thread.start()

    # PlaybackSink ------------------------------------------------------------------------
    def publish(self, topic: str, msgtype: str, data: bytes) -> None:
        """Publish one raw CDR buffer."""
        self._bag_pubs[topic].publish(data)

    def clock(self, stamp_ns: int) -> None:
        """Publish the bag time on /clock."""
        if self._clock_pub is not None:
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
    def _wait_for_subscribers(self) -> None:
        """Wait until every publisher has a subscriber, or the configured time has passed."""
        deadline = time.monotonic() + self.config.wait_for_subscribers_s
        while not self._stop.is_set() and time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in self._bag_pubs.values()):
                return
            self._stop.wait(0.01)
        if self.config.wait_for_subscribers_s > 0 and not self._stop.is_set():
            missing = [t for t, p in self._bag_pubs.items() if p.get_subscription_count() == 0]
            self.get_logger().warning(f'playing without subscribers on {missing}')

    def _run(self) -> None:
        """Playback thread body."""
        try:
            self._wait_for_subscribers()
            self._stop.wait(self.options.start_delay_s)
            if not self._stop.is_set():
                self.stats = play(self.reader, self.play_config, self, self._stop)
        except BagError as e:
            self.error = e
            if self._log_errors:
                self.get_logger().error(str(e))
        except Exception as e:  # keep the node alive to report, never a silent thread death
            self.error = e
            self.get_logger().error(f'playback failed: {type(e).__name__}: {e}')
        finally:
            self.reader.close()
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
