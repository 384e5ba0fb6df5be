"""Tests of the bag reader/writer core, ``cvdsfm play`` and ``cvdsfm record``.

ROS traffic stays on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a domain of its
own per test run, for the test process and every subprocess it starts.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import pytest

from cvdsfm_ros.core.bag import (BagError, BagReader, BagWriter, PlayConfig, PlaybackStats,
                                 Schedule, load_typestore, make_topic_filter, parse_remaps,
                                 play)

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = int(os.environ.get('ROS_DOMAIN_ID') or os.getpid() % 200 + 20)  # conftest's
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 50_000_000  # 20 Hz in bag time
CLI = 'import sys; from cvdsfm_ros.cli import main; sys.exit(main(sys.argv[1:]))'


def _have_own_msgs() -> bool:
    """Whether the generated cvdsfm_ros interfaces are importable."""
    try:
        from cvdsfm_ros.msg import CrossViewPrior  # noqa: F401
    except ImportError:
        return False
    return True


def ros_env() -> Dict[str, str]:
    """Environment that keeps DDS on loopback, in this run's domain, with our profile."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
    env.pop('ROS_LOCALHOST_ONLY', None)
    profile = REPO / 'config' / 'fastdds.xml'
    if profile.is_file():
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
    return env


@pytest.fixture(autouse=True)
def _local_ros(monkeypatch: pytest.MonkeyPatch) -> None:
    """Apply :func:`ros_env` to the test process too."""
    for k, v in ros_env().items():
        if os.environ.get(k) != v:
            monkeypatch.setenv(k, v)
    monkeypatch.delenv('ROS_LOCALHOST_ONLY', raising=False)


def _typestore() -> object:
    """Jazzy types plus the project's interfaces, registered from msg/*.msg."""
    return load_typestore([('cvdsfm_ros', REPO / 'msg')])


ODD_MSG = 'float64 value\n'  # a type whose Python package does not exist


def write_bag(path: Path, storage: str, n: int = 6, own: bool = True,
              size: Tuple[int, int] = (48, 64), odd: bool = False,
              latched: bool = False) -> List[Tuple[str, int, bytes]]:
    """Write a bag of Image, CompressedImage, NavSatFix (+ CrossViewPrior); return its rows.

    ``odd`` adds a topic of a type no Python package provides; ``latched`` records /gps/fix
    as offered transient local.
    """
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_types_from_msg

    ts = _typestore()
    if odd:
        ts.register(get_types_from_msg(ODD_MSG, 'no_such_pkg/msg/Odd'))
    never = QosTime(0, 0)
    fix_qos = [Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE,
                   QosDurability.TRANSIENT_LOCAL, never, never, QosLiveliness.AUTOMATIC,
                   never, False)] if latched else []
    T = ts.types
    rng = np.random.default_rng(7)
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    rows: List[Tuple[str, int, bytes]] = []
    h, w = size
    with Writer(path, version=9, storage_plugin=plugin) as bag:
        conns = {
            '/cam/image': bag.add_connection('/cam/image', 'sensor_msgs/msg/Image', typestore=ts),
            '/cam/image/compressed': bag.add_connection(
                '/cam/image/compressed', 'sensor_msgs/msg/CompressedImage', typestore=ts),
            '/gps/fix': bag.add_connection('/gps/fix', 'sensor_msgs/msg/NavSatFix', typestore=ts,
                                           offered_qos_profiles=fix_qos),
        }
        if odd:
            conns['/odd'] = bag.add_connection('/odd', 'no_such_pkg/msg/Odd', typestore=ts)
        if own:
            conns['/prior'] = bag.add_connection('/prior', 'cvdsfm_ros/msg/CrossViewPrior',
                                                 typestore=ts)
        for i in range(n):
            t = T0_NS + i * PERIOD_NS
            hdr = T['std_msgs/msg/Header'](T['builtin_interfaces/msg/Time'](
                t // 10**9, t % 10**9), 'cam')
            msgs = {
                '/cam/image': T['sensor_msgs/msg/Image'](
                    hdr, h, w, 'rgb8', 0, 3 * w, rng.integers(0, 256, h * w * 3, np.uint8)),
                '/cam/image/compressed': T['sensor_msgs/msg/CompressedImage'](
                    hdr, 'jpeg', rng.integers(0, 256, 200 + i, np.uint8)),
                '/gps/fix': T['sensor_msgs/msg/NavSatFix'](
                    hdr, T['sensor_msgs/msg/NavSatStatus'](0, 1), 52.0 + i * 1e-5, 5.1, 3.0,
                    np.arange(9, dtype=np.float64) * 0.1 + i, 2),
            }
            if odd:
                msgs['/odd'] = T['no_such_pkg/msg/Odd'](float(i))
            if own:
                msgs['/prior'] = T['cvdsfm_ros/msg/CrossViewPrior'](
                    hdr, f'cam/{t}', 'cam', 0, True, '', 1.0 + i, 2.0, 0.3,
                    np.eye(3).ravel() * (i + 1), 0.9, 17 + i, 'test', [])
            for k, (topic, msg) in enumerate(msgs.items()):
                stamp = t + k * 1000  # distinct stamps keep the order unambiguous
                data = bytes(ts.serialize_cdr(msg, conns[topic].msgtype))
                bag.write(conns[topic], stamp, data)
                rows.append((topic, stamp, data))
    return rows


# ---------------------------------------------------------------------------------- core

def test_topic_filter_exact_and_regex() -> None:
    """Exact names match only themselves; regexes must match the whole name."""
    f = make_topic_filter(['/cam/image', r'/gps/.*'], ['/gps/bad'])
    assert f('/cam/image') and f('/gps/fix')
    assert not f('/cam/image/compressed') and not f('/gps/bad') and not f('/other')
    assert make_topic_filter()('/anything')
    assert not make_topic_filter([], [r'/cam/.*'])('/cam/x')
    with pytest.raises(BagError, match='invalid topic regex'):
        make_topic_filter(['/a/(b'])


def test_parse_remaps() -> None:
    """'old:=new' pairs parse; bad syntax and duplicates are rejected."""
    assert parse_remaps(['/a:=/b', ' /c := /d/e ']) == {'/a': '/b', '/c': '/d/e'}
    for bad in (['/a=/b'], ['/a:='], [':=/b'], ['/a:=/b c'], ['/a:=/b', '/a:=/c']):
        with pytest.raises(BagError):
            parse_remaps(bad)


def test_schedule_rate_offset_loop() -> None:
    """Wall time = (stamp - start - offset) / rate, plus whole periods per loop."""
    cfg = PlayConfig(rate=2.0, start_offset_s=1.0, loop=True, loop_pause_s=0.5)
    s = Schedule.for_bag(T0_NS, T0_NS + 5 * 10**9, cfg)
    assert s.first_ns == T0_NS + 10**9
    assert s.wall_s(T0_NS + 3 * 10**9) == pytest.approx(1.0)
    assert s.period_s == pytest.approx(4.0 / 2.0 + 0.5)
    assert s.wall_s(T0_NS + 3 * 10**9, iteration=2) == pytest.approx(1.0 + 2 * 2.5)
    assert s.bag_time_ns(1.0) == T0_NS + 3 * 10**9
    assert s.bag_time_ns(2.5 + 1.0) == T0_NS + 3 * 10**9  # second loop
    with pytest.raises(BagError, match='past the end'):
        Schedule.for_bag(T0_NS, T0_NS + 10**9, PlayConfig(start_offset_s=2.0))


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_reader_roundtrip(tmp_path: Path, storage: str) -> None:
    """Reading a bag back gives the written bytes in stamp order, per topic types intact."""
    rows = write_bag(tmp_path / 'bag', storage)
    with BagReader(tmp_path / 'bag') as r:
        got = [(m.topic, m.stamp_ns, m.data) for m in r.messages()]
        topics = {t.name: t.msgtype for t in r.topics}
        assert r.message_count == len(rows)
        assert r.start_ns == T0_NS and r.end_ns == rows[-1][1]
        later = list(r.messages(['/gps/fix'], start_ns=T0_NS + 3 * PERIOD_NS))
    assert got == rows
    assert topics['/prior'] == 'cvdsfm_ros/msg/CrossViewPrior'
    assert [m.stamp_ns for m in later] == [s for t, s, _ in rows
                                           if t == '/gps/fix' and s >= T0_NS + 3 * PERIOD_NS]


def test_reader_reports_latched_topics(tmp_path: Path) -> None:
    """A topic recorded with transient-local offered QoS is reported latched, others not."""
    write_bag(tmp_path / 'bag', 'mcap', n=1, own=False, latched=True)
    with BagReader(tmp_path / 'bag') as r:
        latched = {t.name: t.latched for t in r.topics}
    assert latched == {'/cam/image': False, '/cam/image/compressed': False, '/gps/fix': True}


class _Sink:
    """Collects what :func:`play` publishes, with wall times."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.msgs: List[Tuple[float, str, bytes]] = []
        self.clocks: List[int] = []
        self.stats: List[PlaybackStats] = []

    def publish(self, topic: str, msgtype: str, data: bytes) -> None:
        self.msgs.append((time.monotonic() - self.t0, topic, data))

    def clock(self, stamp_ns: int) -> None:
        self.clocks.append(stamp_ns)

    def progress(self, stats: PlaybackStats) -> None:
        self.stats.append(stats)


def test_play_timing_offset_filter_remap(tmp_path: Path) -> None:
    """Messages go out at their relative stamps / rate from the offset, filtered, renamed."""
    rows = write_bag(tmp_path / 'bag', 'mcap', n=8, own=False)
    cfg = PlayConfig(rate=2.0, start_offset_s=2 * PERIOD_NS / 1e9, topics=(r'/cam/.*',),
                     exclude=('/cam/image/compressed',), remap=('/cam/image:=/x/img',))
    sink = _Sink()
    with BagReader(tmp_path / 'bag') as r:
        stats = play(r, cfg, sink)
    first = T0_NS + 2 * PERIOD_NS
    want = [(s, d) for t, s, d in rows if t == '/cam/image' and s >= first]
    assert [d for _, _, d in sink.msgs] == [d for _, d in want]
    assert {t for _, t, _ in sink.msgs} == {'/x/img'}
    due = np.array([(s - first) / 1e9 / 2.0 for s, _ in want])
    late = np.array([w for w, _, _ in sink.msgs]) - due
    # never early; on time within scheduler jitter (2 shared cores: allow a slow outlier)
    assert late.min() > -0.005 and np.median(late) < 0.03 and late.max() < 0.15, late
    assert stats.done and stats.messages == len(want) and sink.stats[-1].done
    assert sink.clocks == []


def test_play_loop_clock_and_stop(tmp_path: Path) -> None:
    """Loop repeats the bag; /clock stays inside the bag's time range; stop ends playback."""
    rows = write_bag(tmp_path / 'bag', 'sqlite3', n=4, own=False)
    cfg = PlayConfig(rate=4.0, loop=True, clock=True, clock_rate_hz=200.0,
                     topics=('/gps/fix',))
    sink = _Sink()
    stop = threading.Event()
    timer = threading.Timer(0.5, stop.set)  # one pass lasts 3 * 50 ms / 4 = 37.5 ms
    timer.start()
    with BagReader(tmp_path / 'bag') as r:
        stats = play(r, cfg, sink, stop)
    timer.cancel()
    fix = [d for t, _, d in rows if t == '/gps/fix']
    got = [d for _, _, d in sink.msgs]
    assert stats.iteration >= 3 and len(got) >= 3 * len(fix)
    assert got[:2 * len(fix)] == fix + fix
    assert len(sink.clocks) > 10
    assert min(sink.clocks) >= T0_NS and max(sink.clocks) <= rows[-1][1]


def _stamp_ns(data: bytes, msgtype: str) -> int:
    """Header stamp of a CDR message, in nanoseconds."""
    stamp = _typestore().deserialize_cdr(data, msgtype).header.stamp
    return stamp.sec * 10**9 + stamp.nanosec


def test_shift_header_stamp(tmp_path: Path) -> None:
    """Only the leading header's stamp moves, with nanosecond carry, in either byte order."""
    from cvdsfm_ros.nodes.bag_player import shift_header_stamp
    rows = write_bag(tmp_path / 'bag', 'mcap', n=2, own=False)
    data = [d for t, _, d in rows if t == '/cam/image'][1]
    before = _stamp_ns(data, 'sensor_msgs/msg/Image')
    for shift in (1, 999_999_999, 3 * 10**9 + 7, -before + 1):
        out = shift_header_stamp(data, shift)
        assert _stamp_ns(out, 'sensor_msgs/msg/Image') == before + shift
        assert out[:4] == data[:4] and out[12:] == data[12:]
    assert shift_header_stamp(data, 0) is data
    big = b'\x00\x00\x00\x00' + (5).to_bytes(4, 'big') + (999_999_999).to_bytes(4, 'big')
    assert shift_header_stamp(big, 2)[4:12] == (6).to_bytes(4, 'big') + (1).to_bytes(4, 'big')
    with pytest.raises(BagError, match='int32'):
        shift_header_stamp(data, 2**31 * 10**9)
    with pytest.raises(BagError, match='encapsulation'):
        shift_header_stamp(b'\x00\x03' + data[2:], 1)


def test_leads_with_header() -> None:
    """Image and NavSatFix start with a header; /clock's message does not."""
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image, NavSatFix

    from cvdsfm_ros.nodes.bag_player import leads_with_header
    assert leads_with_header(Image) and leads_with_header(NavSatFix)
    assert not leads_with_header(Clock)


def test_play_loop_shifts_stamps(tmp_path: Path) -> None:
    """Each pass moves header stamps one period further; record order and schedule unchanged."""
    from cvdsfm_ros.nodes.bag_player import LoopShiftingReader
    rows = write_bag(tmp_path / 'bag', 'mcap', n=4, own=False)
    gap_ns = 20_000_000
    cfg = PlayConfig(rate=4.0, loop=True, loop_pause_s=gap_ns / 1e9 / 4.0, clock=True,
                     clock_rate_hz=500.0)
    sink = _Sink()
    stop = threading.Event()
    with BagReader(tmp_path / 'bag') as r:
        period_ns = r.end_ns - r.start_ns + gap_ns
        shifting = LoopShiftingReader(r, period_ns, ['/cam/image', '/gps/fix'])
        sink.clock = lambda ns: sink.clocks.append(shifting.clock_ns(ns))
        timer = threading.Timer(0.35, stop.set)  # a pass: (150 ms + 20 ms) / 4 = 42.5 ms
        timer.start()
        stats = play(shifting, cfg, sink, stop)
        timer.cancel()
    assert stats.iteration >= 3 and shifting.passes == stats.iteration + 1
    n = len(rows)
    got = [d for _, _, d in sink.msgs]
    assert len(got) >= 3 * n
    types = {'/cam/image': 'sensor_msgs/msg/Image', '/gps/fix': 'sensor_msgs/msg/NavSatFix'}
    for k in range(3):
        for (topic, _, data), out in zip(rows, got[k * n:(k + 1) * n]):
            if topic in types:
                assert _stamp_ns(out, types[topic]) == _stamp_ns(data, types[topic]) + \
                    k * period_ns
            else:  # not selected: unchanged
                assert out == data
    clocks = sink.clocks
    assert len(clocks) > 10 and clocks == sorted(clocks)  # /clock never goes back
    assert clocks[0] == T0_NS and clocks[-1] > rows[-1][1] + 2 * period_ns


def test_cli_shift_stamps_needs_loop(tmp_path: Path) -> None:
    """--shift-stamps-per-loop without --loop is refused before any middleware starts."""
    import argparse

    from cvdsfm_ros.cli import CliError
    from cvdsfm_ros.cli import play as play_cli
    parser = argparse.ArgumentParser()
    play_cli.add_arguments(parser)
    with pytest.raises(CliError, match='needs --loop'):
        play_cli.run(parser.parse_args([str(tmp_path), '--shift-stamps-per-loop']))
    args = parser.parse_args([str(tmp_path), '--loop', '--shift-stamps-per-loop',
                              '--loop-gap', '0.5'])
    params = {p.name: p.value for p in play_cli.parameter_overrides(args)}
    assert params['shift_stamps_per_loop'] is True and params['loop_gap_s'] == 0.5
    assert params['max_message_bytes'] == 0  # 0: the Fast DDS profile's limit
    args = parser.parse_args([str(tmp_path), '--max-message-bytes', '1000'])
    assert {p.name: p.value for p in play_cli.parameter_overrides(args)}[
        'max_message_bytes'] == 1000
    with pytest.raises(CliError, match='max-message-bytes'):
        play_cli.run(parser.parse_args([str(tmp_path), '--max-message-bytes', '-1']))


PROFILE = ('<?xml version="1.0" encoding="UTF-8"?>\n'
           '<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"><profiles>'
           '<transport_descriptors>{}</transport_descriptors></profiles></dds>\n')


def test_max_message_bytes_from_the_profile(tmp_path: Path) -> None:
    """The limit is the profile's largest maxMessageSize; 16 MiB where it cannot be read."""
    from cvdsfm_ros.resources import DEFAULT_MAX_MESSAGE_BYTES, max_message_bytes
    assert DEFAULT_MAX_MESSAGE_BYTES == 16 * 1024 * 1024
    assert max_message_bytes(REPO / 'config' / 'fastdds.xml') == 16 * 1024 * 1024
    two = tmp_path / 'two.xml'
    two.write_text(PROFILE.format(
        '<transport_descriptor><maxMessageSize>65500</maxMessageSize></transport_descriptor>'
        '<transport_descriptor><maxMessageSize> 33554432 </maxMessageSize>'
        '</transport_descriptor>'))
    assert max_message_bytes(two) == 33554432
    assert max_message_bytes(env={'FASTRTPS_DEFAULT_PROFILES_FILE': str(two)}) == 33554432
    plain = tmp_path / 'plain.xml'  # no namespace
    plain.write_text('<dds><maxMessageSize>1000</maxMessageSize></dds>')
    assert max_message_bytes(plain) == 1000
    none = tmp_path / 'none.xml'
    none.write_text(PROFILE.format('<transport_descriptor><type>SHM</type>'
                                   '</transport_descriptor>'))
    garbled = tmp_path / 'garbled.xml'
    garbled.write_text('<dds><maxMessageSize>16')
    for path in (none, garbled, tmp_path / 'missing.xml'):
        assert max_message_bytes(path) == DEFAULT_MAX_MESSAGE_BYTES, path
    # unset: the package's own profile
    assert max_message_bytes(env={}) == 16 * 1024 * 1024


def test_size_gate_refuses_above_the_limit_and_warns_once_per_topic() -> None:
    """Up to the limit a message goes out; above it it is counted, one warning per topic."""
    from cvdsfm_ros.nodes.bag_player import SizeGate
    warnings: List[str] = []
    gate = SizeGate(100, warnings.append)
    assert gate.allows('/a', 100) and gate.allows('/a', 0)
    assert not gate.allows('/a', 101) and not gate.allows('/a', 5000)
    assert not gate.allows('/b', 200)
    assert gate.refused == {'/a': 2, '/b': 1} and gate.total == 3
    assert len(warnings) == 2
    assert '/a' in warnings[0] and '101-byte' in warnings[0] and '100-byte' in warnings[0]
    assert gate.summary() == ('refused 3 messages above the 100-byte transport limit '
                              '(/a: 2, /b: 1)')
    assert SizeGate(10, warnings.append).summary() == ''


def _corrupt(path: Path, how: str) -> Path:
    """Damage a fresh bag in ``path`` and return the path to hand to the reader."""
    if how.startswith('mcap'):
        write_bag(path, 'mcap', n=3, own=False)
        f = path / f'{path.name}.mcap'
    else:
        write_bag(path, 'sqlite3', n=3, own=False)
        f = path / f'{path.name}.db3'
    if how.endswith('truncated'):
        os.truncate(f, f.stat().st_size // 2)
    else:
        with open(f, 'r+b') as fh:
            fh.write(b'garbage!' * 8)
    return f if how.startswith('mcap_bare') else path


BAD_BAGS = ['mcap_truncated', 'mcap_bare_truncated', 'mcap_garbled', 'sqlite3_truncated',
            'sqlite3_garbled', 'missing', 'unknown_storage', 'dir_without_metadata']


def _bad_bag(tmp_path: Path, how: str) -> Path:
    """Make a bag path that cannot be played, of the kind ``how``."""
    if how == 'missing':
        return tmp_path / 'nope.mcap'
    if how == 'unknown_storage':
        p = tmp_path / 'bag.bag2'
        p.write_bytes(b'x' * 100)
        return p
    if how == 'dir_without_metadata':
        (tmp_path / 'empty').mkdir()
        return tmp_path / 'empty'
    return _corrupt(tmp_path / 'bag', how)


@pytest.mark.parametrize('how', BAD_BAGS)
def test_bad_bag_raises_bag_error(tmp_path: Path, how: str) -> None:
    """Every kind of unusable bag gives a BagError naming the bag, before or while reading."""
    path = _bad_bag(tmp_path, how)
    with pytest.raises(BagError) as info:
        with BagReader(path) as r:
            list(r.messages())
    assert str(path) in str(info.value) and '\n' not in str(info.value)


def test_truncated_index_count_detected(tmp_path: Path) -> None:
    """Fewer messages than the metadata announces is reported as a truncated bag."""
    import yaml
    write_bag(tmp_path / 'bag', 'sqlite3', n=3, own=False)
    meta_path = tmp_path / 'bag' / 'metadata.yaml'
    meta = yaml.safe_load(meta_path.read_text())
    info = meta['rosbag2_bagfile_information']
    info['topics_with_message_count'][0]['message_count'] += 2
    meta_path.write_text(yaml.safe_dump(meta))
    with BagReader(tmp_path / 'bag') as r, pytest.raises(BagError, match='truncated'):
        list(r.messages())


def test_writer_bare_mcap_with_own_type(tmp_path: Path) -> None:
    """Check that BagWriter writes one bare .mcap that reads back identical, own types too."""
    rows = write_bag(tmp_path / 'src', 'mcap', n=2)
    with BagReader(tmp_path / 'src') as r:
        types = {t.name: t.msgtype for t in r.topics}
    w = BagWriter(tmp_path / 'out.mcap', _typestore())
    for topic, msgtype in types.items():
        w.add_topic(topic, msgtype)
    for topic, stamp, data in rows:
        w.write(topic, stamp, data)
    assert w.close() == tmp_path / 'out.mcap'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out.mcap', 'src']
    with BagReader(tmp_path / 'out.mcap') as r:
        assert [(m.topic, m.stamp_ns, m.data) for m in r.messages()] == rows
    with pytest.raises(BagError, match='exists already'):
        BagWriter(tmp_path / 'out.mcap', _typestore())
    with pytest.raises(BagError, match='unknown'):
        BagWriter(tmp_path / 'o2.mcap', _typestore()).add_topic('/a', 'nopkg/msg/Nope')


# ----------------------------------------------------------------------------- ROS side

def dds_padded(data: bytes) -> bytes:
    """Return ``data`` as a subscriber receives it: Fast DDS rounds payloads up to 4 bytes.

    The transport appends zero bytes (the CDR encapsulation header is untouched); every CDR
    reader ignores them. Comparing against this keeps the check exact otherwise.
    """
    return data + b'\0' * (-len(data) % 4)


def _run_cli(args: List[str], timeout: float = 60.0) -> subprocess.Popen:
    """Start ``cvdsfm ARGS`` in a subprocess in this run's ROS environment."""
    return subprocess.Popen([sys.executable, '-c', CLI, *args], cwd=REPO, env=ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


class _RawListener:
    """Hold a node in the test process subscribing raw to topics (reliable, keep all)."""

    def __init__(self, topics: Dict[str, str]) -> None:
        import rclpy
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        from cvdsfm_ros.nodes.bag_player import resolve_msg_class

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node('test_listener', context=self.context)
        self.got: Dict[str, List[bytes]] = {t: [] for t in topics}
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.subs = [self.node.create_subscription(
            resolve_msg_class(typ), topic, lambda d, t=topic: self.got[t].append(d), qos,
            raw=True) for topic, typ in topics.items()]
        from rclpy.executors import SingleThreadedExecutor
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_while(self, busy, timeout: float) -> None:
        """Spin until ``busy()`` is false or ``timeout`` seconds have passed."""
        deadline = time.monotonic() + timeout
        while busy() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        """Tear the node and context down."""
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def _replay(bag: Path, listen: Dict[str, str], expect: Dict[str, List[bytes]],
            extra: List[str]) -> Tuple[Dict[str, List[bytes]], subprocess.CompletedProcess]:
    """Play ``bag`` with ``cvdsfm play`` into a raw listener; return what arrived."""
    listener = _RawListener(listen)
    try:
        proc = _run_cli(['play', str(bag), '--wait-for-subscribers', '20', '--quiet', *extra])
        complete = lambda: all(len(listener.got[t]) >= len(v) for t, v in expect.items())  # noqa
        listener.spin_while(lambda: proc.poll() is None or not complete(), timeout=60.0)
        listener.spin_while(lambda: True, timeout=0.3)  # anything that should not come
        out, err = proc.communicate(timeout=30)
        return listener.got, subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()


def test_own_interfaces_replayable() -> None:
    """Our generated interfaces import, so the replay test below covers CrossViewPrior."""
    if not _have_own_msgs():
        pytest.skip('cvdsfm_ros.msg is not built/importable yet: the replay test runs '
                    'without the CrossViewPrior topic')
    from cvdsfm_ros.nodes.bag_player import resolve_msg_class
    assert resolve_msg_class('cvdsfm_ros/msg/CrossViewPrior').__name__ == 'CrossViewPrior'


@pytest.mark.slow
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_cli_play_byte_identical_in_order(tmp_path: Path, storage: str) -> None:
    """Every message of every topic arrives once, byte-identical, in recorded order."""
    own = _have_own_msgs()
    rows = write_bag(tmp_path / 'bag', storage, own=own)
    with BagReader(tmp_path / 'bag') as r:
        types = {t.name: t.msgtype for t in r.topics}
    expect = {t: [dds_padded(d) for tt, _, d in rows if tt == t] for t in types}
    got, proc = _replay(tmp_path / 'bag', types, expect, ['--rate', '5'])
    assert proc.returncode == 0, proc.stderr
    assert 'Traceback' not in proc.stderr
    for topic, datas in expect.items():
        assert got[topic] == datas, topic


def test_cli_play_waits_for_the_named_nodes_only(tmp_path: Path) -> None:
    """A subscriber not among --wait-for-nodes does not start the playback; a named one does."""
    rows = write_bag(tmp_path / 'bag', 'mcap', own=False)
    with BagReader(tmp_path / 'bag') as r:
        types = {t.name: t.msgtype for t in r.topics}
    expect = {t: [dds_padded(d) for tt, _, d in rows if tt == t] for t in types}
    got, proc = _replay(tmp_path / 'bag', types, expect,
                        ['--rate', '5', '--wait-for-subscribers', '2',
                         '--wait-for-nodes', 'not_running_node'])
    assert proc.returncode == 0, proc.stderr
    assert 'playing without subscribers on' in proc.stderr
    assert 'node not_running_node' in proc.stderr
    got, proc = _replay(tmp_path / 'bag', types, expect,
                        ['--rate', '5', '--wait-for-nodes', 'test_listener'])
    assert proc.returncode == 0, proc.stderr
    assert 'playing without subscribers' not in proc.stderr
    for topic, datas in expect.items():
        assert got[topic] == datas, topic


@pytest.mark.slow
def test_cli_play_remap_include_exclude(tmp_path: Path) -> None:
    """Included topics come out renamed, excluded ones not at all, unknown types skipped."""
    rows = write_bag(tmp_path / 'bag', 'mcap', own=False, odd=True)
    listen = {'/renamed/image': 'sensor_msgs/msg/Image', '/gps/fix': 'sensor_msgs/msg/NavSatFix',
              '/cam/image': 'sensor_msgs/msg/Image',
              '/cam/image/compressed': 'sensor_msgs/msg/CompressedImage'}
    expect = {'/renamed/image': [dds_padded(d) for t, _, d in rows if t == '/cam/image'],
              '/gps/fix': [dds_padded(d) for t, _, d in rows if t == '/gps/fix']}
    got, proc = _replay(tmp_path / 'bag', listen, expect,
                        ['--rate', '5', '--topics', r'/cam/.*', '/gps/fix', '/odd',
                         '--exclude', '/cam/image/compressed',
                         '--remap', '/cam/image:=/renamed/image'])
    assert proc.returncode == 0, proc.stderr
    assert 'skipping /odd: type no_such_pkg/msg/Odd is not importable' in proc.stderr
    assert got['/renamed/image'] == expect['/renamed/image']
    assert got['/gps/fix'] == expect['/gps/fix']
    assert got['/cam/image'] == [] and got['/cam/image/compressed'] == []


@pytest.mark.slow
def test_cli_play_refuses_messages_above_the_limit(tmp_path: Path) -> None:
    """Images above --max-message-bytes stay home, named once, counted; the rest goes out."""
    rows = write_bag(tmp_path / 'bag', 'mcap', n=4, own=False)
    image = [d for t, _, d in rows if t == '/cam/image']
    limit = len(image[0]) - 1  # every image 1 byte over; fixes and compressed well under
    assert max(len(d) for t, _, d in rows if t != '/cam/image') < limit
    listen = {'/cam/image': 'sensor_msgs/msg/Image', '/gps/fix': 'sensor_msgs/msg/NavSatFix',
              '/cam/image/compressed': 'sensor_msgs/msg/CompressedImage'}
    expect = {t: [dds_padded(d) for tt, _, d in rows if tt == t] for t in listen
              if t != '/cam/image'}
    got, proc = _replay(tmp_path / 'bag', listen, expect,
                        ['--rate', '5', '--max-message-bytes', str(limit)])
    assert proc.returncode == 0, proc.stderr
    assert got['/cam/image'] == []
    for topic, datas in expect.items():
        assert got[topic] == datas, topic
    assert proc.stderr.count('refusing a') == 1, proc.stderr
    assert f'/cam/image: refusing a {len(image[0])}-byte message, above the {limit}-byte' \
        in proc.stderr
    assert f'refused 4 messages above the {limit}-byte transport limit (/cam/image: 4)' \
        in proc.stderr


@pytest.mark.slow
def test_cli_play_publishes_clock(tmp_path: Path) -> None:
    """With --clock, /clock (best effort) carries bag times within the played range."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    rows = write_bag(tmp_path / 'bag', 'mcap', n=10, own=False)
    listener = _RawListener({'/gps/fix': 'sensor_msgs/msg/NavSatFix'})
    clocks: List[int] = []
    listener.node.create_subscription(
        Clock, '/clock', lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec),
        QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    try:
        proc = _run_cli(['play', str(tmp_path / 'bag'), '--wait-for-subscribers', '20',
                         '--start-delay', '0.5', '--quiet', '--clock', '--topics', '/gps/fix'])
        listener.spin_while(lambda: proc.poll() is None, timeout=60.0)
        _, err = proc.communicate(timeout=30)
    finally:
        listener.close()
    assert proc.returncode == 0, err
    assert len(listener.got['/gps/fix']) == 10
    assert len(clocks) > 5, 'no /clock received'
    assert min(clocks) >= T0_NS and max(clocks) <= rows[-1][1]
    assert clocks == sorted(clocks)


@pytest.mark.parametrize('how', ['mcap_truncated', 'sqlite3_garbled', 'unknown_storage'])
def test_cli_play_bad_bag_one_line_error(tmp_path: Path, how: str) -> None:
    """A truncated / corrupt / unknown bag: exit != 0, one clear line, no traceback."""
    proc = _run_cli(['play', str(_bad_bag(tmp_path, how)), '--quiet'])
    _, err = proc.communicate(timeout=60)
    lines = [x for x in err.splitlines() if x.strip()]
    assert proc.returncode != 0
    assert 'Traceback' not in err
    assert len(lines) == 1 and lines[0].startswith('cvdsfm play: error:'), err


@pytest.mark.slow
def test_cli_record_roundtrip(tmp_path: Path) -> None:
    """Check that `cvdsfm record` writes what a live publisher sent to one MCAP file."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import NavSatFix

    out = tmp_path / 'rec.mcap'
    proc = _run_cli(['record', str(out), '--topics', '/rec/fix', '--duration', '6'])
    listener = _RawListener({})
    try:
        pub = listener.node.create_publisher(
            NavSatFix, '/rec/fix', QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
        listener.spin_while(lambda: pub.get_subscription_count() == 0, timeout=20.0)
        assert pub.get_subscription_count() > 0, 'recorder never subscribed'
        sent = []
        from rclpy.serialization import serialize_message
        for i in range(20):
            data = serialize_message(NavSatFix(latitude=52.0 + i, longitude=5.0, altitude=i))
            pub.publish(data)
            sent.append(data)
            listener.spin_while(lambda: True, timeout=0.01)
        o, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()
    assert proc.returncode == 0, err
    assert '/rec/fix: 20 messages' in o
    with BagReader(out) as r:
        assert [t.name for t in r.topics] == ['/rec/fix']
        assert [m.data for m in r.messages()] == [dds_padded(d) for d in sent]


@pytest.mark.slow
def test_cli_play_ctrl_c_stops_cleanly(tmp_path: Path) -> None:
    """SIGINT during a looping playback ends it at once, without a traceback."""
    import signal
    write_bag(tmp_path / 'bag', 'mcap', n=4, own=False)
    proc = _run_cli(['play', str(tmp_path / 'bag'), '--loop', '--clock'])
    time.sleep(2.0)
    assert proc.poll() is None, proc.communicate()[1]
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode in (0, 130), err
    assert 'Traceback' not in err
    assert 'loop' in err  # the progress line showed the bag being looped


@pytest.mark.slow
def test_node_main_with_ros_args(tmp_path: Path) -> None:
    """The node form takes its settings as ROS parameters and exits when done."""
    rows = write_bag(tmp_path / 'bag', 'sqlite3', n=3, own=False)
    listener = _RawListener({'/gps/fix': 'sensor_msgs/msg/NavSatFix'})
    try:
        proc = subprocess.Popen(
            [sys.executable, '-m', 'cvdsfm_ros.nodes.bag_player', '--ros-args',
             '-p', f'bag_path:={tmp_path / "bag"}', '-p', "topics:=['/gps/fix']",
             '-p', 'clock:=false', '-p', 'rate:=5.0', '-p', 'wait_for_subscribers_s:=20.0'],
            cwd=REPO, env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        listener.spin_while(lambda: proc.poll() is None or len(listener.got['/gps/fix']) < 3,
                            timeout=60.0)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()
    assert proc.returncode == 0, err
    assert listener.got['/gps/fix'] == [dds_padded(d) for t, _, d in rows if t == '/gps/fix']
    bad = subprocess.run([sys.executable, '-m', 'cvdsfm_ros.nodes.bag_player'], cwd=REPO,
                         env=ros_env(), capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and 'bag_path is empty' in bad.stderr
    assert 'Traceback' not in bad.stderr
