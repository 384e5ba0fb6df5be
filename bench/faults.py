"""Fault injection: bad sensor messages against the running graph, a clean run vs a faulted run.

The tiny synthetic world (seed 0) is rendered into ``--out`` (or reused when its world.json is
there), then the whole node graph (tile_server, cross_view_prior, feature_matcher, mapper, with
the parameters of ``cvdsfm demo``) runs twice while the world's bag is replayed in real time:

1. a clean run: the bag alone;
2. a faulted run: while the bag plays, this script publishes bad messages on the vehicles' real
   topics, one every ``--period-s`` cycling through the cases below, and in the middle of the
   replay a ``--flood-hz`` flood of valid 320x240 random rgb8 frames on /drone0/image for
   ``--flood-s`` seconds.

Cases (the reason each node should count it under, in /diagnostics ``rejected_by_reason``):

- Image with ``len(data) != height * step`` (``image: data length``), of zero size
  (``image: empty image``), with encoding ``yuv422_yuy2`` (``image: unsupported encoding``),
  with header stamp 0 (``image: zero stamp``) and with the stamp of the bag's first real image
  (``image: repeated stamp``; sent after that image went by);
- a 6000x4000 mono8 Image (24 MB): above the 16 MiB message limit of the project's Fast DDS
  profile, so it may vanish in transport; it is below ``vehicles.max_image_pixels``, so when it
  does arrive it is processed as a (blank) image, not rejected;
- NavSatFix with a NaN latitude (``fix: non-finite position``), STATUS_NO_FIX at (0, 0, 0)
  (``fix: no fix``), latitude 95 and longitude 200 (both ``fix: lat/lon out of range``) and
  1000 km off (datum latitude + 9 deg: ``fix: far from the datum``);
- CameraInfo on /ground0/camera_info with K all zero (``camera_info: focal not positive``) and
  with NaN in K (``camera_info: non-finite K``).

Bad images get stamps inside the bag's time span that never collide with a real image's (they
end in ...777 ns), except the deliberate repeat. Images alternate between /ground0/image and
/drone0/image, fixes between /ground0/fix and /drone0/fix. After each replay the graph gets
until no CameraPose came for ``--quiet-s`` (at most ``--settle-s``), then it is stopped.

Reading the output: progress lines start with ``[faults]``. The first table has a row per case:
``sent`` is what this script published; ``rejected`` is, per node that subscribes to the topic,
the rise of the case's reason counter from the clean to the faulted run over the number sent
to it (fm = feature_matcher, cvp = cross_view_prior; two cases sharing a reason show the shared
count); ``accepted`` is, for image cases, how many of the case's image ids came out as
ImageFeatures / CrossViewPrior / CameraPose (a rejected case shows 0/0/0); ``node deaths`` names
a node that died (exited before the stop, exited non-zero, or printed 'Traceback',
'terminate called' or 'stack trace') in the faulted run, on the row of the last case sent
before it was seen dead; ``good images processed`` is how many of the world's real images got a
CameraPose, clean run -> faulted run (registered = their newest pose is MODE_REGISTERED). The
second table has a row per node: exit status, rejected inputs by reason at the end of each run,
queue drops per stream and frames processed, from each node's last /diagnostics report.
An exit status of -2 (the SIGINT of the stop) counts as a clean stop. The lines after it give
the mapper's and feature_matcher's final status per run, how many published images each image
node saw at all (queued or rejected; the rest were lost before its callback, best effort with a
short queue, and appear in no counter), which good images the faulted run lost and where, and
what became of the flood frames. A case row whose sent column says "during the flood" had
messages sent while the flood ran: those may be lost the same way, so fewer counted is no miss.

    ROS_DOMAIN_ID=183 python bench/faults.py                       # world in a temp folder
    ROS_DOMAIN_ID=183 python bench/faults.py --out /tmp/faults     # keeps world and logs

Run it alone on the machine (one graph at a time) with a ROS_DOMAIN_ID of its own. Node logs:
``<out>/clean_nodes.log`` and ``<out>/faulted_nodes.log`` (player: ``*_player.log``).
"""

from __future__ import annotations

import argparse
import array
import csv
import json
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Set, Tuple

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cvdsfm_ros.cli.demo import ensure_world, graph_params  # noqa: E402
from cvdsfm_ros.launcher import GRAPH_NODES, Launcher  # noqa: E402
from cvdsfm_ros.resources import ros_environment  # noqa: E402

GROUND, DRONE = 'ground0', 'drone0'
DEATH_MARKERS = ('Traceback', 'terminate called', 'stack trace')
FAKE_NS = 777  # bad messages' stamps end in ...777 ns: no real stamp (multiples of 1 ms) does
SHORT = {'feature_matcher': 'fm', 'cross_view_prior': 'cvp', 'mapper': 'mapper'}
IMAGE_NODES = ('feature_matcher', 'cross_view_prior')
FIX_NODES = ('feature_matcher', 'cross_view_prior', 'mapper')


@dataclass(frozen=True)
class Case:
    """One class of bad input."""

    key: str
    label: str
    kind: str  # 'image', 'fix' or 'info'
    reason: str  # the rejected_by_reason key it should be counted under ('' when none)


CASES = (
    Case('img_len', 'Image: len(data) != height*step', 'image', 'image: data length'),
    Case('fix_nan', 'NavSatFix: NaN latitude', 'fix', 'fix: non-finite position'),
    Case('img_empty', 'Image: zero size (0x0)', 'image', 'image: empty image'),
    Case('info_zero', 'CameraInfo: K all zero', 'info', 'camera_info: focal not positive'),
    Case('fix_nofix', 'NavSatFix: STATUS_NO_FIX at (0, 0, 0)', 'fix', 'fix: no fix'),
    Case('img_yuv', "Image: encoding 'yuv422_yuy2'", 'image', 'image: unsupported encoding'),
    Case('fix_lat', 'NavSatFix: latitude 95', 'fix', 'fix: lat/lon out of range'),
    Case('img_huge', 'Image: 6000x4000 mono8, 24 MB (above the 16 MiB transport limit)',
         'image', ''),
    Case('info_nan', 'CameraInfo: NaN in K', 'info', 'camera_info: non-finite K'),
    Case('fix_lon', 'NavSatFix: longitude 200', 'fix', 'fix: lat/lon out of range'),
    Case('img_zero_stamp', 'Image: header stamp 0', 'image', 'image: zero stamp'),
    Case('fix_far', 'NavSatFix: 1000 km off (datum lat + 9 deg)', 'fix',
         'fix: far from the datum'),
    Case('img_repeat', 'Image: repeated stamp of a real image', 'image', 'image: repeated stamp'),
)
FLOOD = Case('flood', 'flood: 320x240 random rgb8 on /drone0/image', 'image', '')


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--out', type=Path, default=None,
                   help='folder of the world and the logs, reused (default: a temp folder, '
                   'removed at the end)')
    p.add_argument('--features', default='sift+nn', help='feature preset (default sift+nn)')
    p.add_argument('--period-s', type=float, default=0.3,
                   help='one bad message every this many seconds of the replay (default 0.3)')
    p.add_argument('--flood-hz', type=float, default=100.0, help='flood rate (default 100)')
    p.add_argument('--flood-s', type=float, default=5.0, help='flood length (default 5)')
    p.add_argument('--quiet-s', type=float, default=8.0,
                   help='after the replay, stop once no CameraPose came for this long (8)')
    p.add_argument('--settle-s', type=float, default=60.0,
                   help='longest wait after the replay (default 60)')
    p.add_argument('--startup-timeout-s', type=float, default=180.0,
                   help='longest wait for every node to report (default 180)')
    return p.parse_args(argv)


def world_dir(out: Path) -> Path:
    """Return the tiny world (seed 0) in ``out/world``, rendering it when it is not there."""
    return ensure_world(out / 'world', 'tiny', 0, say=lambda t: print(f'[faults] {t}',
                                                                      flush=True))


def write_params(world: Path, out: Path, features: str) -> Path:
    """Write the graph's parameter file (the demo's, without map saving)."""
    return graph_params(world, features, out / 'faults_params.yaml')


def real_frames(world: Path) -> List[Tuple[str, int]]:
    """Return (vehicle, stamp_ns) of every real image of the world, in stamp order."""
    with open(world / 'frames.csv', newline='') as f:
        rows = [(r['vehicle'], int(r['stamp_ns'])) for r in csv.DictReader(f)]
    return sorted(rows, key=lambda r: r[1])


def cdr_header_and_id(raw: bytes) -> Tuple[int, str]:
    """Return (header stamp ns, the string after the header) of a little-endian CDR message.

    Enough of Image (the string is the encoding's neighbour, unused), ImageFeatures and
    CrossViewPrior (the string is image_id) to avoid deserializing big messages in Python.
    """
    body = memoryview(raw)[4:]
    sec, nsec, n = struct.unpack_from('<iII', body, 0)
    off = 12 + n
    off += (-off) % 4
    if off + 4 > len(body):
        return sec * 1_000_000_000 + nsec, ''
    (m,) = struct.unpack_from('<I', body, off)
    text = bytes(body[off + 4:off + 4 + max(m - 1, 0)]).decode('utf-8', 'replace')
    return sec * 1_000_000_000 + nsec, text


@dataclass
class Snapshot:
    """What one run left: node exits, final status and diagnostics, ids seen per output."""

    deaths: Dict[str, str] = field(default_factory=dict)
    exit_codes: Dict[str, Optional[int]] = field(default_factory=dict)
    death_times: Dict[str, float] = field(default_factory=dict)
    poses: Dict[str, int] = field(default_factory=dict)  # image id -> newest mode
    features: Set[str] = field(default_factory=set)
    priors: Set[str] = field(default_factory=set)
    mapper: Dict[str, Any] = field(default_factory=dict)
    frontend: Dict[str, Any] = field(default_factory=dict)
    diag: Dict[str, Dict[str, str]] = field(default_factory=dict)
    player_rc: Optional[int] = None


class Monitor:
    """In-process rclpy subscriber of the graph's outputs (callbacks run on a spin thread)."""

    def __init__(self, node: Any, real: Set[int]) -> None:
        from cvdsfm_ros.msg import CameraPose, FrontendStatus, MapperStatus
        from cvdsfm_ros.nodes.common import RELIABLE_QOS, SENSOR_QOS
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import Image
        self.real = real
        self.lock = threading.Lock()
        self.reset()
        node.create_subscription(FrontendStatus, '/feature_matcher/status', self._on_frontend,
                                 RELIABLE_QOS)
        node.create_subscription(MapperStatus, '/mapper/status', self._on_mapper, RELIABLE_QOS)
        node.create_subscription(CameraPose, '/localization/camera_poses', self._on_pose,
                                 RELIABLE_QOS)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 50)
        from cvdsfm_ros.msg import CrossViewPrior, ImageFeatures
        node.create_subscription(ImageFeatures, '/features', self._on_features, RELIABLE_QOS,
                                 raw=True)
        node.create_subscription(CrossViewPrior, '/cross_view/prior', self._on_prior,
                                 RELIABLE_QOS, raw=True)
        for v in (GROUND, DRONE):
            node.create_subscription(Image, f'/{v}/image', self._on_image, SENSOR_QOS, raw=True)

    def reset(self) -> None:
        """Forget everything seen (before a run)."""
        with self.lock:
            self.poses: Dict[str, int] = {}
            self.features: Set[str] = set()
            self.priors: Set[str] = set()
            self.mapper: Dict[str, Any] = {}
            self.frontend: Dict[str, Any] = {}
            self.diag: Dict[str, Dict[str, str]] = {}
            self.real_seen: Set[int] = set()
            self.last_pose_t = 0.0
            self.pose_msgs = 0

    def _on_frontend(self, msg: Any) -> None:
        keys = ('frames_received', 'frames_processed', 'frames_dropped', 'frames_rejected',
                'inputs_rejected', 'queue_depth')
        with self.lock:
            self.frontend = {k: int(getattr(msg, k)) for k in keys}

    def _on_mapper(self, msg: Any) -> None:
        keys = ('images_received', 'images_registered', 'images_prior_only', 'images_rejected',
                'images_waiting', 'inputs_rejected', 'errors')
        with self.lock:
            self.mapper = {k: int(getattr(msg, k)) for k in keys}
            self.mapper['last_error'] = str(msg.last_error)
            self.mapper['state'] = str(msg.state)

    def _on_pose(self, msg: Any) -> None:
        with self.lock:
            self.poses[msg.image_id] = int(msg.mode)
            self.last_pose_t = time.monotonic()
            self.pose_msgs += 1

    def _on_diag(self, msg: Any) -> None:
        with self.lock:
            for st in msg.status:
                self.diag[st.hardware_id] = {kv.key: kv.value for kv in st.values}

    def _on_features(self, raw: bytes) -> None:
        _, iid = cdr_header_and_id(raw)
        with self.lock:
            self.features.add(iid)

    def _on_prior(self, raw: bytes) -> None:
        _, iid = cdr_header_and_id(raw)
        with self.lock:
            self.priors.add(iid)

    def _on_image(self, raw: bytes) -> None:
        stamp, _ = cdr_header_and_id(raw)
        if stamp in self.real:
            with self.lock:
                self.real_seen.add(stamp)

    def snapshot(self) -> Snapshot:
        """Return a copy of what was seen."""
        with self.lock:
            return Snapshot(poses=dict(self.poses), features=set(self.features),
                            priors=set(self.priors), mapper=dict(self.mapper),
                            frontend=dict(self.frontend),
                            diag={k: dict(v) for k, v in self.diag.items()})


class Faulter:
    """Publishes the bad messages and the flood on the vehicles' real topics."""

    def __init__(self, node: Any, datum: Dict[str, float], first: Tuple[str, int]) -> None:
        from cvdsfm_ros.nodes.common import SENSOR_QOS
        from sensor_msgs.msg import CameraInfo, Image, NavSatFix
        self.datum = datum
        self.first_vehicle, self.first_stamp = first
        self.img = {v: node.create_publisher(Image, f'/{v}/image', SENSOR_QOS)
                    for v in (GROUND, DRONE)}
        self.fix = {v: node.create_publisher(NavSatFix, f'/{v}/fix', SENSOR_QOS)
                    for v in (GROUND, DRONE)}
        self.info = node.create_publisher(CameraInfo, f'/{GROUND}/camera_info', SENSOR_QOS)
        rng = np.random.default_rng(0)
        self.noise = [array.array('B', rng.integers(0, 256, 320 * 240 * 3, np.uint8).tobytes())
                      for _ in range(8)]
        self.huge = array.array('B', bytes(6000 * 4000))
        self.last_stamp = 0
        self.sent: Dict[str, int] = {c.key: 0 for c in CASES + (FLOOD,)}
        self.sent_to: Dict[str, Dict[str, int]] = {c.key: {} for c in CASES + (FLOOD,)}
        self.ids: Dict[str, Set[str]] = {c.key: set() for c in CASES + (FLOOD,)}
        self.last_sent_t: Dict[str, float] = {}
        self.in_flood: Dict[str, int] = {c.key: 0 for c in CASES + (FLOOD,)}
        self.flood_window = (math.inf, math.inf)
        self.turn = 0

    def stamp(self, elapsed_s: float) -> int:
        """Return a fresh fake stamp ``elapsed_s`` into the bag, ending in ...777 ns."""
        ns = self.first_stamp + int(elapsed_s * 1e6) * 1000 + FAKE_NS
        if ns <= self.last_stamp:
            ns = self.last_stamp + 1000
        self.last_stamp = ns
        return ns

    @staticmethod
    def _header(msg: Any, stamp_ns: int, frame_id: str) -> None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        msg.header.frame_id = frame_id

    def _image(self, vehicle: str, stamp_ns: int, width: int, height: int, encoding: str,
               step: int, data: array.array) -> Any:
        from sensor_msgs.msg import Image
        msg = Image(height=height, width=width, encoding=encoding, is_bigendian=0, step=step)
        self._header(msg, stamp_ns, f'{vehicle}_camera_optical')
        msg.data = data
        return msg

    def send(self, case: Case, elapsed_s: float) -> None:
        """Publish one message of ``case``."""
        from sensor_msgs.msg import CameraInfo, NavSatFix, NavSatStatus
        self.turn += 1
        vehicle = GROUND if self.turn % 2 else DRONE
        stamp = self.stamp(elapsed_s)
        noise = self.noise[self.turn % len(self.noise)]
        if case.kind == 'image':
            if case.key == 'img_len':
                msg = self._image(vehicle, stamp, 320, 240, 'rgb8', 960, noise[:960 * 240 - 100])
            elif case.key == 'img_empty':
                msg = self._image(vehicle, stamp, 0, 0, 'rgb8', 0, array.array('B'))
            elif case.key == 'img_yuv':
                msg = self._image(vehicle, stamp, 320, 240, 'yuv422_yuy2', 640,
                                  noise[:640 * 240])
            elif case.key == 'img_huge':
                msg = self._image(vehicle, stamp, 6000, 4000, 'mono8', 6000, self.huge)
            elif case.key == 'img_zero_stamp':
                stamp = 0
                msg = self._image(vehicle, 0, 320, 240, 'rgb8', 960, noise)
            elif case.key == 'img_repeat':
                vehicle, stamp = self.first_vehicle, self.first_stamp
                msg = self._image(vehicle, stamp, 320, 240, 'rgb8', 960, noise)
            else:  # the flood
                vehicle = DRONE
                msg = self._image(vehicle, stamp, 320, 240, 'rgb8', 960, noise)
            self.img[vehicle].publish(msg)
            self.ids[case.key].add(f'{vehicle}/{stamp}')
        elif case.kind == 'fix':
            lat, lon = self.datum['lat_deg'], self.datum['lon_deg']
            msg = NavSatFix(latitude=lat, longitude=lon, altitude=float(self.datum['alt_m']),
                            position_covariance_type=NavSatFix.COVARIANCE_TYPE_UNKNOWN)
            msg.status.status = NavSatStatus.STATUS_FIX
            msg.status.service = NavSatStatus.SERVICE_GPS
            if case.key == 'fix_nan':
                msg.latitude = math.nan
            elif case.key == 'fix_nofix':
                msg.status.status = NavSatStatus.STATUS_NO_FIX
                msg.latitude = msg.longitude = msg.altitude = 0.0
            elif case.key == 'fix_lat':
                msg.latitude = 95.0
            elif case.key == 'fix_lon':
                msg.longitude = 200.0
            elif case.key == 'fix_far':
                msg.latitude = lat + 9.0
            self._header(msg, stamp, f'{vehicle}_gps')
            self.fix[vehicle].publish(msg)
        else:
            vehicle = GROUND
            msg = CameraInfo(width=320, height=240, distortion_model='plumb_bob')
            msg.d = [0.0] * 5
            if case.key == 'info_zero':
                msg.k = [0.0] * 9
            else:
                msg.k = [math.nan, 0.0, 159.5, 0.0, math.nan, 119.5, 0.0, 0.0, 1.0]
            msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
            msg.p = [256.0, 0.0, 159.5, 0.0, 0.0, 256.0, 119.5, 0.0, 0.0, 0.0, 1.0, 0.0]
            self._header(msg, stamp, f'{vehicle}_camera_optical')
            self.info.publish(msg)
        self.sent[case.key] += 1
        if self.flood_window[0] <= elapsed_s < self.flood_window[1]:
            self.in_flood[case.key] += 1
        self.sent_to[case.key][vehicle] = self.sent_to[case.key].get(vehicle, 0) + 1
        self.last_sent_t[case.key] = time.monotonic()


def node_logs(log_path: Path) -> Dict[str, List[str]]:
    """Split the launcher's log into the lines of each node (prefix ``[name  ] ``)."""
    lines: Dict[str, List[str]] = {n: [] for n in GRAPH_NODES}
    width = max(len(n) for n in GRAPH_NODES)
    for line in log_path.read_text(errors='replace').splitlines():
        name = line[1:1 + width].strip() if line.startswith('[') else ''
        if name in lines:
            lines[name].append(line[width + 3:])
    return lines


def judge_deaths(launcher: Launcher, early: Dict[str, float], log_path: Path,
                 snap: Snapshot) -> None:
    """Fill the exit codes and the deaths (with why) of a stopped run into ``snap``."""
    logs = node_logs(log_path)
    for p in launcher.procs:
        rc = p.popen.returncode
        snap.exit_codes[p.name] = rc
        why = []
        if p.name in early:
            why.append(f'exited before the stop (status {rc})')
        elif rc not in (0, -signal.SIGINT):
            why.append(f'exit status {rc}')
        for marker in DEATH_MARKERS:
            n = sum(marker in line for line in logs.get(p.name, []))
            if n:
                why.append(f"{n}x '{marker}' in its log")
        if why:
            snap.deaths[p.name] = '; '.join(why)
    snap.death_times = dict(early)


def wait_for_graph(launcher: Launcher, monitor: Monitor, timeout_s: float) -> None:
    """Wait until every node has sent /diagnostics and both status topics came."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with monitor.lock:
            ready = monitor.frontend and monitor.mapper and \
                all(n in monitor.diag for n in GRAPH_NODES)
        if ready:
            return
        dead = [p.name for p in launcher.procs if p.popen.poll() is not None]
        if dead:
            raise RuntimeError(f'nodes exited while starting: {", ".join(dead)}')
        time.sleep(0.2)
    raise RuntimeError(f'the nodes did not all report within {timeout_s:.0f} s')


def progress(label: str, t: float, monitor: Monitor, faulter: Optional[Faulter],
             real: Set[str]) -> None:
    """Print one progress line."""
    with monitor.lock:
        f, m = dict(monitor.frontend), dict(monitor.mapper)
        good = sum(1 for i in monitor.poses if i in real)
        n_pose = monitor.pose_msgs
    sent = ''
    if faulter is not None:
        bad = sum(v for k, v in faulter.sent.items() if k != 'flood')
        sent = f'sent {bad} bad + {faulter.sent["flood"]} flood | '
    print(f'[faults] {label} t={t:5.1f} s | {sent}fm recv {f.get("frames_received", "-")} '
          f'proc {f.get("frames_processed", "-")} queue {f.get("queue_depth", "-")} '
          f'rej {f.get("frames_rejected", "-")}+{f.get("inputs_rejected", "-")} | mapper recv '
          f'{m.get("images_received", "-")} reg {m.get("images_registered", "-")} | '
          f'CameraPose msgs {n_pose}, real images localized {good}/{len(real)}', flush=True)


def one_run(label: str, args: argparse.Namespace, out: Path, world: Path, params: Path,
            monitor: Monitor, faulter: Optional[Faulter],
            real_ids: Set[str], bag_s: float) -> Snapshot:
    """Run the graph once with the replay (and the faults when ``faulter`` is given)."""
    monitor.reset()
    log_path = out / f'{label}_nodes.log'
    player_log = open(out / f'{label}_player.log', 'w')
    log = open(log_path, 'w')
    launcher = Launcher(GRAPH_NODES, params, out=log)
    player = None
    early: Dict[str, float] = {}
    t_start = time.monotonic()

    def check_dead() -> None:
        for p in launcher.procs:
            if p.name not in early and p.popen.poll() is not None:
                early[p.name] = time.monotonic()
                print(f'[faults] {label}: {p.name} exited with status {p.popen.returncode} '
                      f'(see {log_path})', flush=True)

    try:
        launcher.start()
        print(f'[faults] {label} run: graph started; node logs {log_path}', flush=True)
        wait_for_graph(launcher, monitor, args.startup_timeout_s)
        print(f'[faults] {label}: every node reports after {time.monotonic() - t_start:.0f} s;'
              ' replaying the bag in real time', flush=True)
        player = subprocess.Popen(
            [sys.executable, '-m', 'cvdsfm_ros.cli', 'play', str(world / 'bag_mcap'),
             '--rate', '1', '--wait-for-subscribers', '20', '--start-delay', '3'],
            env=dict(os.environ), stdout=player_log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and player.poll() is None:
            with monitor.lock:
                if monitor.real_seen:
                    break
            time.sleep(0.01)
        with monitor.lock:
            started = bool(monitor.real_seen)
        if not started:
            raise RuntimeError('no real image of the bag was seen within 60 s')
        t0 = time.monotonic()
        if faulter is not None:
            inject(label, args, faulter, monitor, real_ids, bag_s, t0, check_dead)
        next_line = time.monotonic() + 2.0
        while player.poll() is None and time.monotonic() - t0 < bag_s + 60.0:
            time.sleep(0.1)
            check_dead()
            if time.monotonic() >= next_line:
                progress(label, time.monotonic() - t0, monitor, faulter, real_ids)
                next_line += 2.0
        if player.poll() is None:
            print(f'[faults] {label}: the player did not finish; stopping it', flush=True)
        else:
            print(f'[faults] {label}: replay done (player status {player.returncode}); '
                  f'settling until no CameraPose for {args.quiet_s:.0f} s (at most '
                  f'{args.settle_s:.0f} s)', flush=True)
        t_end = time.monotonic()
        next_line = t_end + 5.0
        while time.monotonic() - t_end < args.settle_s:
            time.sleep(0.2)
            check_dead()
            with monitor.lock:
                last = max(monitor.last_pose_t, t_end)
            if time.monotonic() - last >= args.quiet_s:
                break
            if time.monotonic() >= next_line:
                progress(label, time.monotonic() - t0, monitor, faulter, real_ids)
                next_line += 5.0
        progress(label, time.monotonic() - t0, monitor, faulter, real_ids)
        check_dead()
    finally:
        rc = None
        if player is not None:
            if player.poll() is None:
                player.send_signal(signal.SIGINT)
                try:
                    player.wait(10.0)
                except subprocess.TimeoutExpired:
                    player.kill()
                    player.wait(5.0)
            rc = player.returncode
        snap = monitor.snapshot()
        launcher.stop()
        log.close()
        player_log.close()
    snap.player_rc = rc
    judge_deaths(launcher, early, log_path, snap)
    print(f'[faults] {label} run done in {time.monotonic() - t_start:.0f} s; exit codes '
          + ', '.join(f'{n} {c}' for n, c in snap.exit_codes.items()), flush=True)
    return snap


def inject(label: str, args: argparse.Namespace, faulter: Faulter, monitor: Monitor,
           real_ids: Set[str], bag_s: float, t0: float, check_dead: Any) -> None:
    """Publish the cases (one per period, in turn) and the flood over the bag's duration."""
    flood_start = max(0.0, bag_s / 2.0 - args.flood_s / 2.0)
    flood_end = flood_start + args.flood_s
    flood_dt = 1.0 / args.flood_hz
    faulter.flood_window = (flood_start, flood_end)
    next_case, next_flood, next_line, turn = 0.15, flood_start, 2.0, 0
    print(f'[faults] {label}: first real image seen; one bad message every '
          f'{args.period_s:g} s for {bag_s:.1f} s, flood at {args.flood_hz:g} Hz from '
          f't={flood_start:.1f} to {flood_end:.1f} s', flush=True)
    while True:
        now = time.monotonic() - t0
        if now >= bag_s and now >= flood_end:
            break
        if now >= next_case and now < bag_s:
            case = CASES[turn % len(CASES)]
            turn += 1
            faulter.send(case, now)
            next_case += args.period_s
        if flood_start <= now < flood_end and now >= next_flood:
            faulter.send(FLOOD, now)
            next_flood = max(next_flood + flood_dt, now - 0.05)
        if now >= next_line:
            check_dead()
            progress(label, now, monitor, faulter, real_ids)
            next_line += 2.0
        upcoming = [next_case if next_case < bag_s else bag_s, next_line]
        if next_flood < flood_end:
            upcoming.append(max(next_flood, flood_start))
        time.sleep(max(0.0, min(upcoming) - (time.monotonic() - t0)))
    rate = faulter.sent['flood'] / args.flood_s
    print(f'[faults] {label}: injection done: {sum(faulter.sent.values())} messages, flood '
          f'{faulter.sent["flood"]} frames ({rate:.0f} Hz achieved)', flush=True)


def parse_counts(text: Optional[str]) -> Dict[str, int]:
    """Parse a diagnostics dict value ('a: 1, b: c: 2' or 'none') into {key: count}."""
    out: Dict[str, int] = {}
    if not text or text == 'none':
        return out
    for part in text.split(', '):
        key, _, value = part.rpartition(': ')
        if value.strip().lstrip('-').isdigit():
            out[key] = int(value)
    return out


def rejected(snap: Snapshot, node: str) -> Dict[str, int]:
    """Return the rejected_by_reason counts of ``node`` at the end of a run."""
    return parse_counts(snap.diag.get(node, {}).get('rejected_by_reason'))


def case_row(case: Case, args: argparse.Namespace, faulter: Faulter, clean: Snapshot,
             faulted: Snapshot, death_case: Dict[str, List[str]]) -> str:
    """Format the table row of one case."""
    sent = faulter.sent[case.key]
    nodes = IMAGE_NODES if case.kind == 'image' else FIX_NODES
    if case.reason:
        # every node subscribes to the topics of both vehicles: each gets all that was sent
        shared = [c for c in CASES if c.reason == case.reason]
        expected = sum(faulter.sent[c.key] for c in shared)
        cells = []
        for n in nodes:
            rise = rejected(faulted, n).get(case.reason, 0) - \
                rejected(clean, n).get(case.reason, 0)
            cells.append(f'{SHORT[n]} {rise}/{expected}')
        others = [c.label.split(': ', 1)[1] for c in shared if c is not case]
        rej = ', '.join(cells) + f' (`{case.reason}`' + \
            (f'; shared with {", ".join(others)})' if others else ')')
    else:
        rej = 'not a reject case'
    if case.key == 'img_repeat':
        acc = '(same id as the real image)'
    elif case.kind == 'image':
        ids = faulter.ids[case.key]
        acc = (f'{len(ids & faulted.features)} / {len(ids & faulted.priors)} / '
               f'{len(ids & set(faulted.poses))}')
        if case.key == 'img_huge' and sent and not ids & (faulted.features | faulted.priors):
            rej += '; no output for it: it vanished in transport (or never left the queue)'
    else:
        acc = '-'
    label = case.label
    if case.key == 'flood':
        label += (f', {args.flood_s:g} s at {sent / args.flood_s:.0f} Hz achieved '
                  f'({args.flood_hz:g} asked)')
    deaths = ', '.join(death_case.get(case.key, [])) or 'none'
    during = faulter.in_flood[case.key]
    sent_text = f'{sent} ({during} during the flood)' if during and case is not FLOOD else \
        str(sent)
    return f'| {label} | {sent_text} | {rej} | {acc} | {deaths} | - |'


def good_images(snap: Snapshot, real: Set[str]) -> Tuple[int, int]:
    """Return (real images with a CameraPose, real images whose newest pose is registered)."""
    from cvdsfm_ros.msg import CameraPose
    localized = [i for i in snap.poses if i in real]
    registered = [i for i in localized if snap.poses[i] == CameraPose.MODE_REGISTERED]
    return len(localized), len(registered)


def deaths_text(snap: Snapshot) -> str:
    """Return the deaths of a run as text."""
    return '; '.join(f'{n}: {w}' for n, w in snap.deaths.items()) or 'none'


def report(args: argparse.Namespace, faulter: Faulter, clean: Snapshot, faulted: Snapshot,
           real: Set[str]) -> None:
    """Print the case table and the node table."""
    # a death seen during the run goes to the case sent last before it; others to the run row
    death_case: Dict[str, List[str]] = {}
    for node, t in faulted.death_times.items():
        before = [(ts, k) for k, ts in faulter.last_sent_t.items() if ts <= t]
        key = max(before)[1] if before else ''
        death_case.setdefault(key, []).append(node)
    gc, rc_ = good_images(clean, real)
    gf, rf = good_images(faulted, real)
    n = len(real)
    total = sum(faulter.sent.values())
    print('\n## Bad inputs against the running graph (tiny world, seed 0)\n')
    print('| case | sent | rejected (node: rise clean->faulted / sent to it) | accepted: '
          'features / priors / poses of its ids | node deaths | good images processed '
          'before/after |')
    print('|---|---|---|---|---|---|')
    print(f'| none (clean run) | 0 | - | - | {deaths_text(clean)} | {gc}/{n} '
          f'(registered {rc_}) |')
    for case in CASES + (FLOOD,):
        print(case_row(case, args, faulter, clean, faulted, death_case))
    print(f'| all cases (faulted run) | {total} | - | - | {deaths_text(faulted)} | '
          f'{gc}/{n} -> {gf}/{n} (registered {rc_} -> {rf}) |')

    print('\n## Per node: clean run vs faulted run (from each node\'s last /diagnostics)\n')
    print('| node | exit clean / faulted | rejected by reason, faulted run | rejected clean | '
          'dropped by stream clean / faulted | frames processed clean / faulted | registered '
          'clean / faulted |')
    print('|---|---|---|---|---|---|---|')
    for node in GRAPH_NODES:
        dc, df = clean.diag.get(node, {}), faulted.diag.get(node, {})
        rej_f = ', '.join(f'{k}: {v}' for k, v in sorted(rejected(faulted, node).items()))
        rej_c = ', '.join(f'{k}: {v}' for k, v in sorted(rejected(clean, node).items()))
        drops = f'{dc.get("dropped_by_stream", "-")} / {df.get("dropped_by_stream", "-")}'
        proc = f'{dc.get("frames_processed", "-")} / {df.get("frames_processed", "-")}'
        reg = '-'
        if node == 'mapper':
            reg = (f'{clean.mapper.get("images_registered", "?")} / '
                   f'{faulted.mapper.get("images_registered", "?")}')
        print(f'| {node} | {clean.exit_codes.get(node)} / {faulted.exit_codes.get(node)} | '
              f'{rej_f or "none"} | {rej_c or "none"} | {drops} | {proc} | {reg} |')
    for name, s in (('clean', clean), ('faulted', faulted)):
        m, f = s.mapper, s.frontend
        bad = {i for k in faulter.ids for i in faulter.ids[k]} - real
        print(f'\n{name} run: mapper images received {m.get("images_received", "?")}, registered '
              f'{m.get("images_registered", "?")}, prior only {m.get("images_prior_only", "?")}, '
              f'waiting {m.get("images_waiting", "?")}, '
              f'inputs_rejected {m.get("inputs_rejected", "?")}, errors {m.get("errors", "?")}'
              f'{" (last: " + m["last_error"] + ")" if m.get("last_error") else ""}; '
              f'feature_matcher received {f.get("frames_received", "?")}, processed '
              f'{f.get("frames_processed", "?")}, dropped {f.get("frames_dropped", "?")}, '
              f'rejected frames {f.get("frames_rejected", "?")} + inputs '
              f'{f.get("inputs_rejected", "?")}; CameraPose for {len(s.poses)} ids '
              f'({len(set(s.poses) & real)} real, {len(set(s.poses) & bad)} injected); '
              f'player status {s.player_rc}', end='')
    print()
    image_cases = [c.key for c in CASES + (FLOOD,) if c.kind == 'image']
    on_wire = len(real) + sum(faulter.sent[k] for k in image_cases)
    for name, s in (('clean', clean), ('faulted', faulted)):
        wire = len(real) + (0 if s is clean else on_wire - len(real))
        seen = []
        for n in IMAGE_NODES:
            text = s.diag.get(n, {}).get('frames_received', '0')
            got = int(text) if text.isdigit() else 0
            got += sum(v for k, v in rejected(s, n).items() if k.startswith('image:'))
            seen.append(f'{n} {got} ({wire - got} never reached its callback)')
        print(f'{name} run: images published {wire} (real + injected); seen (queued or '
              f'rejected) by ' + ', '.join(seen))
    for name, s in (('clean', clean), ('faulted', faulted)):
        missing = sorted(i for i in real if i not in s.poses)
        print(f'{name} run: real images without any CameraPose: {", ".join(missing) or "none"}')
    lost = sorted(i for i in real if i in clean.poses and i not in faulted.poses)
    if lost:
        print('good images localized in the clean run but not in the faulted run: ' +
              ', '.join(f'{i} (ImageFeatures {"yes" if i in faulted.features else "no"}, '
                        f'CrossViewPrior {"yes" if i in faulted.priors else "no"})'
                        for i in lost))
    flood = faulter.ids['flood']
    print(f'flood frames: {faulter.sent["flood"]} sent, {len(flood & faulted.features)} got '
          f'features, {len(flood & faulted.priors)} got a cross-view prior, '
          f'{len(flood & set(faulted.poses))} got a CameraPose', flush=True)


def run(args: argparse.Namespace) -> int:
    """Run the clean and the faulted run and print the tables; 0 when both completed."""
    temp = args.out is None
    out = Path(tempfile.mkdtemp(prefix='cvdsfm_faults_')) if temp else args.out
    out.mkdir(parents=True, exist_ok=True)
    os.environ.update(ros_environment())
    os.environ['PYTHONPATH'] = os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p])
    if not os.environ.get('ROS_DOMAIN_ID'):
        print('[faults] warning: ROS_DOMAIN_ID is not set; other graphs on this host on '
              'domain 0 would mix in', flush=True)
    world = world_dir(out)
    params = write_params(world, out, args.features)
    frames = real_frames(world)
    real_ids = {f'{v}/{s}' for v, s in frames}
    bag_s = (frames[-1][1] - frames[0][1]) / 1e9 + 0.5
    datum = json.loads((world / 'world.json').read_text())['datum']
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    rclpy.init(args=[])
    node = rclpy.create_node('faults_bench')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    monitor = Monitor(node, {s for _, s in frames})
    faulter = Faulter(node, {k: float(datum[k]) for k in ('lat_deg', 'lon_deg', 'alt_m')},
                      frames[0])
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    status = 0
    try:
        clean = one_run('clean', args, out, world, params, monitor, None, real_ids, bag_s)
        faulted = one_run('faulted', args, out, world, params, monitor, faulter,
                          real_ids, bag_s)
        report(args, faulter, clean, faulted, real_ids)
    except RuntimeError as e:
        print(f'[faults] failed: {e}', flush=True)
        status = 1
    except KeyboardInterrupt:
        status = 130
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        spin.join(5.0)
    if temp and status == 0:
        shutil.rmtree(out, ignore_errors=True)
    else:
        print(f'[faults] world and logs in {out}', flush=True)
    return status


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point."""
    return run(parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
