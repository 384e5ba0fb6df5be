"""``cvdsfm play BAG``: replay a rosbag2 (sqlite3 or MCAP) into live topics as raw CDR."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import List, Optional

from cvdsfm_ros.cli import CliError


def find_fastdds_profile() -> Optional[Path]:
    """Return the package's Fast DDS profile (source tree or install), if there is one."""
    from cvdsfm_ros.resources import config_file
    try:
        return config_file('fastdds.xml')
    except FileNotFoundError:
        return None


def use_fastdds_profile() -> None:
    """Point Fast DDS at the package's profile unless the user chose one (before rclpy.init)."""
    if 'FASTRTPS_DEFAULT_PROFILES_FILE' not in os.environ:
        profile = find_fastdds_profile()
        if profile is not None:
            os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm play``."""
    parser.add_argument('bag', help='rosbag2 directory, or a bare .mcap / .db3 file')
    parser.add_argument('--rate', type=float, default=1.0, help='speed factor (default 1)')
    parser.add_argument('--loop', action='store_true', help='replay again and again')
    parser.add_argument('--shift-stamps-per-loop', action='store_true',
                        help='with --loop: move header stamps and /clock by the bag duration '
                        'plus --loop-gap on every pass, so each pass brings new messages')
    parser.add_argument('--loop-gap', type=float, default=1.0, metavar='S',
                        help='with --shift-stamps-per-loop: bag time between two passes '
                        '(default 1)')
    parser.add_argument('--start-offset', type=float, default=0.0, metavar='S',
                        help='start S seconds into the bag')
    parser.add_argument('--topics', nargs='+', default=[], metavar='T',
                        help='only these topics (exact names or regexes)')
    parser.add_argument('--exclude', nargs='+', default=[], metavar='T',
                        help='not these topics (exact names or regexes)')
    parser.add_argument('--remap', nargs='+', default=[], metavar='OLD:=NEW',
                        help='rename topics')
    parser.add_argument('--clock', action='store_true', help='publish the bag time on /clock')
    parser.add_argument('--clock-rate', type=float, default=100.0, metavar='HZ',
                        help='/clock rate between messages (default 100)')
    parser.add_argument('--best-effort', action='store_true',
                        help='publish best effort (sensor data QoS) instead of reliable')
    parser.add_argument('--qos-depth', type=int, default=100, help='publisher queue depth')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                        help='wait up to S seconds until every topic has a subscriber')
    parser.add_argument('--wait-for-nodes', nargs='+', default=[], metavar='NODE',
                        help='with --wait-for-subscribers: only these nodes\' subscriptions '
                        'count, and each must subscribe to some played topic')
    parser.add_argument('--start-delay', type=float, default=0.0, metavar='S',
                        help='wait S seconds after creating the publishers')
    parser.add_argument('--max-message-bytes', type=int, default=0, metavar='N',
                        help='refuse (skip and count) messages whose serialized size exceeds N '
                        'bytes (default 0: the largest maxMessageSize of the Fast DDS profile '
                        'in use, else 16 MiB)')
    parser.add_argument('--quiet', action='store_true', help='no progress line')


def parameter_overrides(args: argparse.Namespace) -> List['object']:
    """Return the bag_player node parameters equivalent to the command line."""
    from rclpy.parameter import Parameter

    t = Parameter.Type
    out = [
        Parameter('bag_path', t.STRING, str(args.bag)),
        Parameter('rate', t.DOUBLE, float(args.rate)),
        Parameter('loop', t.BOOL, bool(args.loop)),
        Parameter('start_offset_s', t.DOUBLE, float(args.start_offset)),
        Parameter('clock', t.BOOL, bool(args.clock)),
        Parameter('clock_rate_hz', t.DOUBLE, float(args.clock_rate)),
        Parameter('best_effort', t.BOOL, bool(args.best_effort)),
        Parameter('qos_depth', t.INTEGER, int(args.qos_depth)),
        Parameter('wait_for_subscribers_s', t.DOUBLE, float(args.wait_for_subscribers)),
        Parameter('start_delay_s', t.DOUBLE, float(args.start_delay)),
        Parameter('progress', t.BOOL, not args.quiet),
        Parameter('exit_when_done', t.BOOL, True),
        Parameter('shift_stamps_per_loop', t.BOOL, bool(args.shift_stamps_per_loop)),
        Parameter('loop_gap_s', t.DOUBLE, float(args.loop_gap)),
        Parameter('max_message_bytes', t.INTEGER, int(args.max_message_bytes)),
    ]
    for name in ('topics', 'exclude', 'remap', 'wait_for_nodes'):
        values = list(getattr(args, name))
        if values:  # an empty list override would arrive as a BYTE_ARRAY
            out.append(Parameter(name, t.STRING_ARRAY, values))
    return out


def run(args: argparse.Namespace) -> int:
    """Replay the bag in-process with the bag_player node; 0 when the playback completed.

    Messages above the transport limit are refused, one warning per topic and their count at
    the end, without changing the status.
    """
    from cvdsfm_ros.core.bag import BagError, parse_remaps
    from cvdsfm_ros.core.config import ConfigError

    if args.shift_stamps_per_loop and not args.loop:
        raise CliError('--shift-stamps-per-loop needs --loop')
    if args.max_message_bytes < 0:
        raise CliError('--max-message-bytes must be >= 0 (0: the Fast DDS profile\'s limit)')
    try:
        parse_remaps(args.remap)  # fail on syntax before starting any middleware
    except BagError as e:
        raise CliError(str(e)) from None
    use_fastdds_profile()
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from cvdsfm_ros.nodes.bag_player import BagPlayer, spin_player

    rclpy.init(args=[])
    node = None
    try:
        try:
            node = BagPlayer(log_errors=False, parameter_overrides=parameter_overrides(args))
        except (BagError, ConfigError) as e:
            raise CliError(str(e)) from None
        spin_player(node)
        if node.error is not None:
            raise CliError(str(node.error), status=1)
        if not node.done.is_set():  # the context was shut down from outside (Ctrl-C)
            return 130
        if not node.play_config.topics:
            raise CliError('no playable topic in the bag after topic selection', status=1)
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
