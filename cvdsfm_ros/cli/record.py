"""``cvdsfm record OUT.mcap --topics T ...``: record live topics as raw CDR to an MCAP bag.

Subscriptions are raw (no deserialization) and follow the publishers' offered QoS: best
effort when any publisher is best effort, transient local when all are. Stamps are the
receive times on the node's clock. ``OUT.mcap`` gives one bare MCAP file; another name a
rosbag2 directory.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

from cvdsfm_ros.cli import CliError
from cvdsfm_ros.cli.play import use_fastdds_profile


# rosbag2's spelling of an infinite QoS duration.
_INFINITE = (2147483647, 4294967295)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm record``."""
    parser.add_argument('out', help='output: NAME.mcap (one file) or a rosbag2 directory')
    parser.add_argument('--topics', nargs='+', required=True, metavar='T',
                        help='topics to record (exact names)')
    parser.add_argument('--duration', type=float, default=0.0, metavar='S',
                        help='stop after S seconds (default: until Ctrl-C)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='storage of a directory bag (default mcap)')
    parser.add_argument('--qos-depth', type=int, default=1000,
                        help='subscription queue depth (default 1000)')
    parser.add_argument('--msg-dir', nargs='+', default=[], metavar='DIR',
                        help='extra folders of .msg files (<pkg>/msg) for unknown types')
    parser.add_argument('--quiet', action='store_true', help='no summary')


def _msg_dirs(extra: Sequence[str]) -> List[Tuple[str, Path]]:
    """(package, folder) of .msg files to register: our own interfaces plus ``extra``.

    An extra folder is ``<pkg>/msg``: its parent's name is the package name.
    """
    from cvdsfm_ros.resources import msg_dir
    try:
        found = [('cvdsfm_ros', msg_dir())]
    except FileNotFoundError:
        found = []
    return found + [(Path(d).resolve().parent.name, Path(d)) for d in extra]


def _prefixes() -> List[Path]:
    """Install prefixes whose share/<pkg>/msg folders hold interface definitions."""
    paths = [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    return paths + [Path(sys.prefix)]


def _to_bag_qos(profile: Any) -> Any:
    """Convert an rclpy QoSProfile into a rosbags Qos (for the bag's offered_qos_profiles)."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    def t(d: Any) -> Any:
        ns = int(d.nanoseconds)
        if ns <= 0 or ns >= 2**62:  # 0 and 'infinite' both mean no limit to rosbag2
            return QosTime(*_INFINITE) if ns else QosTime(0, 0)
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    return Qos(QosHistory(int(profile.history)), int(profile.depth),
               QosReliability(int(profile.reliability)), QosDurability(int(profile.durability)),
               t(profile.deadline), t(profile.lifespan), QosLiveliness(int(profile.liveliness)),
               t(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


def run(args: argparse.Namespace) -> int:
    """Record until the duration has passed or Ctrl-C; 0 when the bag was written."""
    from cvdsfm_ros.core.bag import BagError, BagWriter, load_typestore, register_from_share

    if args.duration < 0:
        raise CliError('--duration must be >= 0')
    try:
        store = load_typestore(_msg_dirs(args.msg_dir))
        writer = BagWriter(args.out, store, storage=args.storage)
    except BagError as e:
        raise CliError(str(e)) from None
    use_fastdds_profile()
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from cvdsfm_ros.nodes.bag_player import resolve_msg_class

    wanted = list(dict.fromkeys(args.topics))
    skipped: Dict[str, str] = {}
    subs: Dict[str, Any] = {}
    rclpy.init(args=[])
    node = Node('bag_recorder')
    log = node.get_logger()
    clock = node.get_clock()

    def subscribe_new() -> None:
        types = dict(node.get_topic_names_and_types())
        for topic in wanted:
            if topic in subs or topic in skipped or topic not in types:
                continue
            msgtype = types[topic][0]
            try:
                cls = resolve_msg_class(msgtype)
            except ImportError as e:
                skipped[topic] = f'type {msgtype} not importable ({e})'
                log.warning(f'not recording {topic}: {skipped[topic]}')
                continue
            if msgtype not in store.fielddefs and not register_from_share(
                    store, msgtype, _prefixes()):
                skipped[topic] = f'no .msg definition found for {msgtype}'
                log.warning(f'not recording {topic}: {skipped[topic]}')
                continue
            offered = [i.qos_profile for i in node.get_publishers_info_by_topic(topic)]
            best_effort = any(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in offered)
            latched = bool(offered) and all(
                q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
            qos = QoSProfile(
                depth=args.qos_depth, history=HistoryPolicy.KEEP_LAST,
                reliability=(ReliabilityPolicy.BEST_EFFORT if best_effort
                             else ReliabilityPolicy.RELIABLE),
                durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                            else DurabilityPolicy.VOLATILE))
            try:
                bag_qos = [_to_bag_qos(q) for q in offered]
            except (ValueError, TypeError):
                bag_qos = []
            writer.add_topic(topic, msgtype, bag_qos)

            def on_msg(data: bytes, topic: str = topic) -> None:
                writer.write(topic, clock.now().nanoseconds, data)

            subs[topic] = node.create_subscription(cls, topic, on_msg, qos, raw=True)
            log.info(f'recording {topic} [{msgtype}]')

    status = 0
    deadline = time.monotonic() + args.duration if args.duration > 0 else None
    next_poll = 0.0
    try:
        while rclpy.ok() and (deadline is None or time.monotonic() < deadline):
            if time.monotonic() >= next_poll and len(subs) + len(skipped) < len(wanted):
                subscribe_new()
                next_poll = time.monotonic() + 0.2
            rclpy.spin_once(node, timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        status = 0  # Ctrl-C is the normal end of an open-ended recording
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        path = writer.close()
    if not args.quiet:
        for topic in wanted:
            note = f'{writer.counts[topic]} messages' if topic in writer.counts else (
                f'skipped: {skipped[topic]}' if topic in skipped else 'no publisher seen')
            print(f'{topic}: {note}')
        print(f'wrote {path}')
    return status
