"""Online vs offline: the live node graph against ``cvdsfm run`` on the same world, with latency.

For each preset (``--presets``, default ``tiny small``) a synthetic world is rendered with
``--seed`` into ``--out`` (reused when its world.json is there), then:

1. offline: ``cvdsfm run WORLD --out <preset dir>/offline --features sift+nn`` (reused when its
   report.json was made with the same features and settings; ``--rerun-offline`` runs it
   again); its report.json is the offline figure;
2. online, once per ``--rates`` value (default 1): the graph (tile_server, cross_view_prior,
   feature_matcher, mapper) starts with ``cvdsfm demo``'s parameters (``demo._params``: the
   feature_matcher queues 1000 frames per vehicle and drops the newest when full, so that every
   image of the replay is processed; cross_view_prior keeps its default queue), the world's bag
   is replayed with ``cvdsfm play --rate R``, and the graph gets until no CameraPose came for
   ``--quiet-s`` (8 s) while the feature_matcher has nothing queued, the mapper has taken in
   every image it processed, has none waiting and says its map is settled (MapperStatus
   ``settled``: its idle relinearization done; at most ``--settle-s``, 120 s) before it is
   stopped. Meanwhile
   ``cvdsfm record`` records /localization/camera_poses to MCAP; the newest CameraPose per
   image of that recording is written to ``poses_final.csv`` and scored by the project's
   evaluator (``cvdsfm_ros.core.evaluation.evaluate``), the same one ``cvdsfm run`` uses.

Latency: this script subscribes in-process to every vehicle's ``/<vehicle>/image`` (sensor data
QoS) and to /localization/camera_poses, and notes ``time.monotonic()`` when each arrives here.
An image's latency to first pose is the arrival of its first CameraPose (any mode) minus the
arrival of the image; latency to registration uses its first CameraPose with MODE_REGISTERED.
Both clocks are this process's, so the figure includes the image's transport to the graph and
the pose's transport back, and any delay of this process's own spin thread (small: the images
are taken raw, only their header stamp is read). Images this script did not see (best effort)
or that never got such a pose are left out of the percentiles and counted apart.

Reading the output: progress lines start with ``[online]``. Per preset and rate a table:

- images: images of the world (ground + aerial);
- registered: images whose newest pose is MODE_REGISTERED (tied into the map by reprojection
  factors), online vs offline and online / offline;
- aligned mean: mean position error after the evaluator's Sim(3) alignment, all images with a
  pose (registered or prior only), online vs offline, metres;
- ground yaw median: median yaw error of the ground camera poses, degrees;
- latency to first pose / to registration: p50 / p95 over images, seconds (n = images counted);
- never localized online: images without any CameraPose at the end;
- drops: feature_matcher ``frames_dropped`` (FrontendStatus) and cross_view_prior's
  ``dropped_by_stream`` (its /diagnostics), with each node's queue capacity per vehicle and
  drop policy from /diagnostics.

Below each table the targets (stated, not asserted): registered online >= 95 % of offline,
aligned mean online within 10 % of offline, latency to first pose p50 <= 1 s and p95 <= 3 s at
rate 1. A final table repeats every row. Per run folder (``<out>/<preset>_<seed>/online_r<R>``):
params.yaml, nodes.log, player.log, record.log, poses.mcap, poses_final.csv, report.json
(evaluator), latency.csv (per image: arrival times and latencies).

    ROS_DOMAIN_ID=197 python bench/online.py                        # tiny and small, rate 1
    ROS_DOMAIN_ID=197 python bench/online.py --presets tiny --rates 1 2 --out /tmp/online

Run it alone on the machine (one graph at a time) with a ROS_DOMAIN_ID of its own.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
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
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cvdsfm_ros.cli.demo import ensure_world, graph_params  # noqa: E402
from cvdsfm_ros.launcher import GRAPH_NODES, Launcher  # noqa: E402
from cvdsfm_ros.resources import ros_environment  # noqa: E402

POSE_TOPIC = '/localization/camera_poses'
TARGET_REGISTERED = 0.95
TARGET_ALIGNED = 0.10
TARGET_P50_S, TARGET_P95_S = 1.0, 3.0


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--worlds', nargs='+', type=Path, default=[],
                   help='world folders to run as they are (e.g. a real set written by cvdsfm '
                   'export), after the presets')
    p.add_argument('--presets', nargs='*', default=['tiny', 'small'],
                   help='synthetic world presets (default: tiny small)')
    p.add_argument('--seed', type=int, default=0, help='world seed (default 0)')
    p.add_argument('--rates', nargs='+', type=float, default=[1.0],
                   help='replay speeds of the online runs (default: 1)')
    p.add_argument('--out', type=Path, default=None,
                   help='folder of the worlds, runs and logs, reused (default: a temp folder, '
                   'removed at the end when all went well)')
    p.add_argument('--features', default='sift+nn', help='feature preset (default sift+nn)')
    p.add_argument('--set', action='append', default=[], metavar='NAME=VALUE',
                   help='a parameter for both runs, as cvdsfm run --set takes it (e.g. '
                   'features.ransac_method=lo_ransac): offline with --set, online for every '
                   'node that declares it (repeatable; runs in folders of their own)')
    p.add_argument('--rerun-offline', action='store_true',
                   help='run cvdsfm run again even when its report.json is there')
    p.add_argument('--quiet-s', type=float, default=8.0,
                   help='after the replay, stop once no CameraPose came for this long (8)')
    p.add_argument('--settle-s', type=float, default=120.0,
                   help='longest wait after the replay (default 120: on default the '
                        "mapper's idle relinearization took 15-41 s)")
    p.add_argument('--startup-timeout-s', type=float, default=180.0,
                   help='longest wait for every node to report (default 180)')
    args = p.parse_args(argv)
    try:  # a bad --set stops here, not after the offline run
        args.set_values = parse_sets(args.set)
    except ValueError as e:
        p.error(str(e))
    return args


def log(text: str) -> None:
    """Print one progress line."""
    print(f'[online] {text}', flush=True)


def cli(*words: str) -> List[str]:
    """Return the command line of a ``cvdsfm`` subcommand."""
    return [sys.executable, '-m', 'cvdsfm_ros.cli', *words]


# ---------------------------------------------------------------------------------------------
# world and offline run

def world_dir(base: Path, preset: str, seed: int) -> Path:
    """Return the world of ``preset`` / ``seed`` in ``base``, rendering it when it is missing."""
    t0 = time.monotonic()
    try:
        world = ensure_world(base / 'world', preset, seed, say=log)
    except KeyError as e:
        raise RuntimeError(str(e.args[0])) from None
    log(f'world ready in {time.monotonic() - t0:.0f} s')
    return world


@dataclass
class Frames:
    """The world's images: ids ``<vehicle>/<stamp ns>``, kinds and vehicles."""

    ids: List[str]
    kind: Dict[str, str]
    vehicles: List[str]
    span_s: float


def read_frames(world: Path) -> Frames:
    """Read frames.csv of a world."""
    with open(world / 'frames.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    rows.sort(key=lambda r: int(r['stamp_ns']))
    ids = [f'{r["vehicle"]}/{int(r["stamp_ns"])}' for r in rows]
    stamps = [int(r['stamp_ns']) for r in rows]
    vehicles = list(dict.fromkeys(r['vehicle'] for r in rows))
    return Frames(ids, {i: r['kind'] for i, r in zip(ids, rows)}, vehicles,
                  (stamps[-1] - stamps[0]) / 1e9 if stamps else 0.0)


def settings_suffix(sets: List[str]) -> str:
    """Return the folder suffix of a run with ``--set`` values ('' without)."""
    if not sets:
        return ''
    return '_set' + hashlib.sha1('\n'.join(sets).encode()).hexdigest()[:8]


def parse_sets(sets: List[str]) -> Dict[str, Any]:
    """Return the ``--set`` values as typed ROS parameters (YAML scalars; ValueError)."""
    out = {}
    for item in sets:
        name, sep, value = item.partition('=')
        if not sep or not name.strip():
            raise ValueError(f'--set {item!r}: expected NAME=VALUE')
        out[name.strip()] = yaml.safe_load(value)
    return out


def offline(world: Path, out: Path, features: str, rerun: bool,
            sets: Sequence[str] = ()) -> Tuple[dict, float]:
    """Run (or reuse) ``cvdsfm run`` on the world; return its report.json and its runtime."""
    report = out / 'report.json'
    if report.exists() and not rerun:
        d = json.loads(report.read_text())
        run = d.get('run', {})
        if run.get('features') == features and not run.get('interrupted') and \
                list(run.get('settings') or []) == list(sets):
            log(f'reusing the offline run in {out} ({run.get("runtime_s", "?")} s when it ran)')
            return d, float(run.get('runtime_s') or float('nan'))
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    log(f'offline: cvdsfm run {world} --features {features} (log {out / "run.log"})')
    t0 = time.monotonic()
    with open(out / 'run.log', 'w') as f:
        extra = [w for item in sets for w in ('--set', item)]
        rc = subprocess.run(cli('run', str(world), '--out', str(out), '--features', features,
                                '--no-progress', *extra),
                            env=dict(os.environ), stdout=f, stderr=subprocess.STDOUT).returncode
    seconds = time.monotonic() - t0
    if rc != 0 or not report.exists():
        raise RuntimeError(f'cvdsfm run failed with status {rc}; see {out / "run.log"}')
    d = json.loads(report.read_text())
    log(f'offline done in {seconds:.0f} s: {d.get("registered")} of {d.get("input")} images '
        f'registered, {d.get("estimated")} with a pose')
    return d, seconds


# ---------------------------------------------------------------------------------------------
# online run

def stamp_of_raw(raw: bytes) -> int:
    """Return the header stamp (ns) of a little-endian CDR message that starts with a Header."""
    sec, nsec = struct.unpack_from('<iI', raw, 4)
    return sec * 1_000_000_000 + nsec


def id_of_raw(raw: bytes) -> str:
    """Return the string after the Header of a little-endian CDR message (the image_id).

    Enough of ImageFeatures and CrossViewPrior to skip deserializing them in Python.
    """
    (n,) = struct.unpack_from('<I', raw, 12)  # frame_id length, after the 4 + 8 bytes
    off = 16 + n
    off += (-(off - 4)) % 4  # CDR aligns to 4 from the end of the encapsulation header
    (m,) = struct.unpack_from('<I', raw, off)
    return bytes(raw[off + 4:off + 4 + max(m - 1, 0)]).decode('utf-8', 'replace')


@dataclass
class Seen:
    """What one online run delivered to this process (filled by the callbacks)."""

    image_t: Dict[str, float] = field(default_factory=dict)
    pose_t: Dict[str, float] = field(default_factory=dict)
    reg_t: Dict[str, float] = field(default_factory=dict)
    features_t: Dict[str, float] = field(default_factory=dict)
    prior_t: Dict[str, float] = field(default_factory=dict)
    last_mode: Dict[str, int] = field(default_factory=dict)
    pose_msgs: int = 0
    last_pose_t: float = 0.0
    frontend: Dict[str, Any] = field(default_factory=dict)
    mapper: Dict[str, Any] = field(default_factory=dict)
    diag: Dict[str, Dict[str, str]] = field(default_factory=dict)


class Monitor:
    """In-process subscriber of the images, the camera poses and the status topics."""

    def __init__(self, node: Any) -> None:
        from cvdsfm_ros.msg import (CameraPose, CrossViewPrior, FrontendStatus, ImageFeatures,
                                    MapperStatus)
        from cvdsfm_ros.nodes.common import RELIABLE_QOS
        from diagnostic_msgs.msg import DiagnosticArray
        self.node = node
        self.lock = threading.Lock()
        self.seen = Seen()
        self.registered = CameraPose.MODE_REGISTERED
        self.image_subs: List[Any] = []
        self.vehicles: Any = None
        node.create_subscription(CameraPose, POSE_TOPIC, self._on_pose, RELIABLE_QOS)
        node.create_subscription(FrontendStatus, '/feature_matcher/status', self._on_frontend,
                                 RELIABLE_QOS)
        node.create_subscription(MapperStatus, '/mapper/status', self._on_mapper, RELIABLE_QOS)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 50)
        node.create_subscription(ImageFeatures, '/features',
                                 lambda raw: self._on_stage('features_t', raw), RELIABLE_QOS,
                                 raw=True)
        node.create_subscription(CrossViewPrior, '/cross_view/prior',
                                 lambda raw: self._on_stage('prior_t', raw), RELIABLE_QOS,
                                 raw=True)

    def watch_images(self, vehicles: Sequence[str], compressed: bool = False) -> None:
        """Subscribe (raw, sensor data QoS) to the image topic of each vehicle."""
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import CompressedImage, Image
        key = (list(vehicles), compressed)
        if key == self.vehicles:
            return
        self.vehicles = key
        for sub in self.image_subs:
            self.node.destroy_subscription(sub)
        self.image_subs = []
        for v in vehicles:
            self.image_subs.append(self.node.create_subscription(
                CompressedImage if compressed else Image,
                f'/{v}/image/compressed' if compressed else f'/{v}/image',
                lambda raw, v=v: self._on_image(v, raw), qos_profile_sensor_data, raw=True))

    def reset(self) -> None:
        """Forget everything seen (before a run)."""
        with self.lock:
            self.seen = Seen()

    def _on_image(self, vehicle: str, raw: bytes) -> None:
        t = time.monotonic()
        iid = f'{vehicle}/{stamp_of_raw(raw)}'
        with self.lock:
            self.seen.image_t.setdefault(iid, t)

    def _on_stage(self, which: str, raw: bytes) -> None:
        t = time.monotonic()
        iid = id_of_raw(raw)
        with self.lock:
            getattr(self.seen, which).setdefault(iid, t)

    def _on_pose(self, msg: Any) -> None:
        t = time.monotonic()
        with self.lock:
            s = self.seen
            s.pose_t.setdefault(msg.image_id, t)
            if int(msg.mode) == self.registered:
                s.reg_t.setdefault(msg.image_id, t)
            s.last_mode[msg.image_id] = int(msg.mode)
            s.pose_msgs += 1
            s.last_pose_t = t

    def _on_frontend(self, msg: Any) -> None:
        keys = ('frames_received', 'frames_processed', 'frames_dropped', 'frames_rejected',
                'queue_depth', 'queue_capacity')
        with self.lock:
            self.seen.frontend = {k: int(getattr(msg, k)) for k in keys}
            self.seen.frontend['drop_policy'] = str(msg.drop_policy)
            self.seen.frontend['median_frame_s'] = float(msg.median_frame_s)

    def _on_mapper(self, msg: Any) -> None:
        keys = ('images_received', 'images_registered', 'images_prior_only', 'images_waiting',
                'errors', 'settled')
        with self.lock:
            self.seen.mapper = {k: int(getattr(msg, k)) for k in keys if hasattr(msg, k)}

    def _on_diag(self, msg: Any) -> None:
        with self.lock:
            for st in msg.status:  # a node reports several components: keep every key
                self.seen.diag.setdefault(st.hardware_id, {}).update(
                    {kv.key: kv.value for kv in st.values})

    def snapshot(self) -> Seen:
        """Return a copy of what was seen."""
        with self.lock:
            s = self.seen
            return Seen(dict(s.image_t), dict(s.pose_t), dict(s.reg_t), dict(s.features_t),
                        dict(s.prior_t), dict(s.last_mode), s.pose_msgs, s.last_pose_t,
                        dict(s.frontend), dict(s.mapper),
                        {k: dict(v) for k, v in s.diag.items()})


def write_params(world: Path, run_dir: Path, features: str,
                 values: Optional[Dict[str, Any]] = None) -> Path:
    """Write ``cvdsfm demo``'s parameter file for the run, without map saving.

    ``values`` (the parsed ``--set``) go to every node (``/**``); a node takes those it
    declares.
    """
    return graph_params(world, features, run_dir / 'params.yaml',
                        {'/**': values} if values else None)


def wait_for_graph(launcher: Launcher, monitor: Monitor, timeout_s: float) -> None:
    """Wait until every node has sent /diagnostics and both status topics came."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = monitor.snapshot()
        if s.frontend and s.mapper and all(n in s.diag for n in GRAPH_NODES):
            return
        dead = [p.name for p in launcher.procs if p.popen.poll() is not None]
        if dead:
            raise RuntimeError(f'nodes exited while starting: {", ".join(dead)}')
        time.sleep(0.2)
    raise RuntimeError(f'the nodes did not all report within {timeout_s:.0f} s')


def stop(proc: Optional[subprocess.Popen], wait_s: float) -> Optional[int]:
    """Stop a child: SIGINT, then SIGKILL after ``wait_s``; return its exit status."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    return proc.returncode


def progress(label: str, t: float, monitor: Monitor, n_images: int) -> None:
    """Print one progress line of an online run."""
    s = monitor.snapshot()
    f, m = s.frontend, s.mapper
    log(f'{label} t={t:5.1f} s | images seen here {len(s.image_t)}/{n_images} | fm recv '
        f'{f.get("frames_received", "-")} proc {f.get("frames_processed", "-")} queue '
        f'{f.get("queue_depth", "-")} dropped {f.get("frames_dropped", "-")} | mapper recv '
        f'{m.get("images_received", "-")} reg {m.get("images_registered", "-")} | CameraPose '
        f'msgs {s.pose_msgs}, images with a pose {len(s.pose_t)}, registered {len(s.reg_t)}')


@dataclass
class Online:
    """Result of one online run."""

    seen: Seen
    report: Optional[dict]
    final_modes: Dict[str, str]
    recorded_msgs: int
    exit_codes: Dict[str, Optional[int]]
    seconds: float
    settled: str
    cpu_s: Dict[str, float] = field(default_factory=dict)


def cpu_seconds(pid: int) -> float:
    """Return the CPU seconds (user + system) of a process and its live descendants so far."""
    tick = os.sysconf('SC_CLK_TCK')
    parent: Dict[int, int] = {}
    used: Dict[int, float] = {}
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            text = stat.read_text()
        except OSError:
            continue
        fields = text[text.rindex(')') + 2:].split()
        me = int(stat.parent.name)
        parent[me] = int(fields[1])
        used[me] = (int(fields[11]) + int(fields[12])) / tick
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += used.get(p, 0.0)
        todo.extend(c for c, pp in parent.items() if pp == p)
    return total


def online(label: str, world: Path, frames: Frames, run_dir: Path, rate: float,
           args: argparse.Namespace, monitor: Monitor) -> Online:
    """Run the graph once with the replay at ``rate``; evaluate the newest poses."""
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    params = write_params(world, run_dir, args.features, args.set_values)
    recording = run_dir / 'poses.mcap'
    monitor.reset()
    monitor.watch_images(frames.vehicles, bool(json.loads(
        (world / 'world.json').read_text()).get('compressed')))
    node_log = open(run_dir / 'nodes.log', 'w')
    player_log = open(run_dir / 'player.log', 'w')
    record_log = open(run_dir / 'record.log', 'w')
    launcher = Launcher(GRAPH_NODES, params, out=node_log)
    recorder = player = None
    t_start = time.monotonic()
    settled = 'not reached'
    try:
        launcher.start()
        log(f'{label}: graph started; node logs {run_dir / "nodes.log"}')
        wait_for_graph(launcher, monitor, args.startup_timeout_s)
        recorder = subprocess.Popen(cli('record', str(recording), '--topics', POSE_TOPIC),
                                    env=dict(os.environ), stdout=record_log,
                                    stderr=subprocess.STDOUT)
        log(f'{label}: every node reports after {time.monotonic() - t_start:.0f} s; replaying '
            f'{world / "bag_mcap"} at rate {rate:g}')
        player = subprocess.Popen(
            cli('play', str(world / 'bag_mcap'), '--rate', str(rate),
                '--wait-for-subscribers', '20', '--start-delay', '3'),
            env=dict(os.environ), stdout=player_log, stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        limit = t0 + 60.0 + frames.span_s / rate * 2.0 + 30.0
        next_line = t0 + 5.0
        while player.poll() is None and time.monotonic() < limit:
            time.sleep(0.1)
            dead = [p.name for p in launcher.procs if p.popen.poll() is not None]
            if dead:
                raise RuntimeError(f'nodes died during the replay: {", ".join(dead)}')
            if time.monotonic() >= next_line:
                progress(label, time.monotonic() - t0, monitor, len(frames.ids))
                next_line += 5.0
        if player.poll() is None:
            log(f'{label}: the player did not finish in time; stopping it')
            stop(player, 10.0)
        elif player.returncode != 0:
            raise RuntimeError(f'the replay failed with status {player.returncode}; see '
                               f'{run_dir / "player.log"}')
        log(f'{label}: replay done; settling until the map is settled and no CameraPose came '
            f'for {args.quiet_s:g} s (at '
            f'most {args.settle_s:g} s)')
        t_end = time.monotonic()
        next_line = t_end + 5.0
        while True:
            time.sleep(0.2)
            now = time.monotonic()
            snap = monitor.snapshot()
            last = max(snap.last_pose_t, t_end)
            fm = snap.frontend
            busy = fm.get('queue_depth', 0) > 0 or \
                fm.get('frames_processed', 0) < fm.get('frames_received', 0) or \
                snap.mapper.get('images_received', 0) < fm.get('frames_processed', 0) or \
                snap.mapper.get('images_waiting', 0) > 0 or \
                not snap.mapper.get('settled', 1)
            if now - last >= args.quiet_s and not busy:
                settled = f'quiet for {args.quiet_s:g} s after {now - t_end:.0f} s'
                break
            if now - t_end >= args.settle_s:
                settled = f'still posing after {args.settle_s:g} s (cut off)'
                break
            if now >= next_line:
                progress(label, now - t0, monitor, len(frames.ids))
                next_line += 5.0
        progress(label, time.monotonic() - t0, monitor, len(frames.ids))
    finally:
        stop(player, 10.0)
        stop(recorder, 20.0)
        seen = monitor.snapshot()
        cpu = {p.name: cpu_seconds(p.popen.pid) for p in launcher.procs
               if p.popen.poll() is None}
        launcher.stop()
        for f in (node_log, player_log, record_log):
            f.close()
    codes = {p.name: p.popen.returncode for p in launcher.procs}
    seconds = time.monotonic() - t_start
    report, modes, n_rec = evaluate_recording(recording, world, run_dir)
    log(f'{label}: done in {seconds:.0f} s ({settled}); exit codes '
        + ', '.join(f'{n} {c}' for n, c in codes.items()))
    write_latency(run_dir / 'latency.csv', frames, seen)
    return Online(seen, report, modes, n_rec, codes, seconds, settled, cpu)


def evaluate_recording(recording: Path, world: Path,
                       run_dir: Path) -> Tuple[Optional[dict], Dict[str, str], int]:
    """Score the newest pose per image of the recording; return (report, modes, messages)."""
    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.evaluation import evaluate
    from cvdsfm_ros.core.poses_io import PosesError, read_estimates, write_poses_csv
    try:
        estimates = read_estimates(recording)
    except (PosesError, OSError) as e:
        log(f'no poses in the recording ({e}); see {run_dir / "record.log"}')
        return None, {}, 0
    newest = {}
    for e in estimates:  # in arrival order: the last one per image wins
        newest[e.name] = e
    final = run_dir / 'poses_final.csv'
    write_poses_csv(newest.values(), final)
    report = json.loads(evaluate(read_estimates(final), load_dataset(world)).to_json())
    (run_dir / 'report.json').write_text(json.dumps(report, indent=2))
    return report, {n: e.mode for n, e in newest.items()}, len(estimates)


def write_latency(path: Path, frames: Frames, seen: Seen) -> None:
    """Write per image: kind, arrival times (s after the first image) and latencies."""
    t0 = min(seen.image_t.values(), default=0.0)

    def rel(t: Optional[float]) -> str:
        return '' if t is None else f'{t - t0:.3f}'

    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['image_id', 'kind', 'image_s', 'features_s', 'prior_s', 'first_pose_s',
                    'registered_s', 'latency_first_pose_s', 'latency_registration_s',
                    'final_mode'])
        for iid in frames.ids:
            ti, tp, tr = seen.image_t.get(iid), seen.pose_t.get(iid), seen.reg_t.get(iid)
            lp = '' if ti is None or tp is None else f'{tp - ti:.3f}'
            lr = '' if ti is None or tr is None else f'{tr - ti:.3f}'
            w.writerow([iid, frames.kind[iid], rel(ti), rel(seen.features_t.get(iid)),
                        rel(seen.prior_t.get(iid)), rel(tp), rel(tr), lp, lr,
                        seen.last_mode.get(iid, '')])


# ---------------------------------------------------------------------------------------------
# table

def latencies(frames: Frames, seen: Seen, arrived: Dict[str, float],
              kind: Optional[str] = None) -> np.ndarray:
    """Return per image of the world the time from its arrival to its time in ``arrived``."""
    out = [arrived[i] - seen.image_t[i] for i in frames.ids
           if i in arrived and i in seen.image_t and (kind is None or frames.kind[i] == kind)]
    return np.asarray(out, float)


def pct_text(x: np.ndarray) -> str:
    """Format p50 / p95 of latencies."""
    if x.size == 0:
        return '- (n 0)'
    return f'{np.percentile(x, 50):.2f} / {np.percentile(x, 95):.2f} (n {x.size})'


def num(v: Optional[float], digits: int = 2) -> str:
    """Format a number, '-' when missing."""
    return '-' if v is None or not np.isfinite(v) else f'{v:.{digits}f}'


def get(d: Optional[dict], *keys: str) -> Optional[float]:
    """Return ``d[k1][k2]...`` or None."""
    for k in keys:
        if not isinstance(d, dict) or d.get(k) is None:
            return None
        d = d[k]
    return d


def ratio(a: Optional[float], b: Optional[float]) -> Optional[float]:
    """Return a / b, None when undefined."""
    return None if a is None or b is None or not b else a / b


def queue_text(diag: Dict[str, str]) -> str:
    """Return '(queue <capacity>/vehicle, <policy>)' from a node's diagnostics."""
    return (f'(queue {diag.get("queue_capacity_per_stream", "?")}/vehicle, '
            f'{diag.get("drop_policy", "?")})')


def drops_text(s: Seen) -> str:
    """Return the drops of feature_matcher and cross_view_prior with their queue settings."""
    fm, cvp = s.diag.get('feature_matcher', {}), s.diag.get('cross_view_prior', {})
    by_vehicle = fm.get('dropped_by_stream', '?')
    return (f'fm {s.frontend.get("frames_dropped", "?")} ({by_vehicle}) {queue_text(fm)}; '
            f'cvp {cvp.get("dropped_by_stream", "?")} {queue_text(cvp)}')


def verdict(ok: Optional[bool]) -> str:
    """Return 'met', 'MISSED' or 'n/a'."""
    return 'n/a' if ok is None else ('met' if ok else 'MISSED')


def at_most(x: Optional[float], limit: float) -> Optional[bool]:
    """Return x <= limit, None when x is undefined."""
    return None if x is None else x <= limit


HEADER = ('| preset | rate | images | registered online / offline (ratio) | aligned mean '
          'online / offline m | ground yaw median online / offline deg | latency to first pose '
          'p50 / p95 s | latency to registration p50 / p95 s | never localized online | drops: '
          'feature_matcher; cross_view_prior |')
RULE = '|' + '---|' * 10


def row(preset: str, rate: float, frames: Frames, off: dict, on: Online) -> Tuple[str, str]:
    """Return the table row of one online run and the line of its targets."""
    s = on.seen
    reg_on = get(on.report, 'registered')
    reg_off = get(off, 'registered')
    al_on, al_off = get(on.report, 'aligned_error_m', 'mean'), get(off, 'aligned_error_m', 'mean')
    yaw_on = get(on.report, 'per_kind', 'ground', 'yaw_error_deg', 'median')
    yaw_off = get(off, 'per_kind', 'ground', 'yaw_error_deg', 'median')
    first, reg = latencies(frames, s, s.pose_t), latencies(frames, s, s.reg_t)
    never = [i for i in frames.ids if i not in s.pose_t and i not in on.final_modes]
    r = ratio(reg_on, reg_off)
    line = (f'| {preset} | {rate:g} | {len(frames.ids)} | '
            f'{num(reg_on, 0)} / {num(reg_off, 0)} ({num(None if r is None else 100 * r, 0)} %) '
            f'| {num(al_on)} / {num(al_off)} | {num(yaw_on, 1)} / {num(yaw_off, 1)} | '
            f'{pct_text(first)} | {pct_text(reg)} | {len(never)} | {drops_text(s)} |')
    rel = ratio(al_on, al_off)
    at_1x = abs(rate - 1.0) < 1e-9
    p50 = float(np.percentile(first, 50)) if first.size and at_1x else None
    p95 = float(np.percentile(first, 95)) if first.size and at_1x else None
    reg_ok = None if r is None else r >= TARGET_REGISTERED
    al_ok = at_most(rel, 1.0 + TARGET_ALIGNED)
    al_pct = '' if rel is None else f' ({100 * (rel - 1):+.0f} %)'
    targets = (f'targets (not asserted): registered online >= {TARGET_REGISTERED:.0%} of offline: '
               f'{verdict(reg_ok)}; aligned mean within {TARGET_ALIGNED:.0%} of offline: '
               f'{verdict(al_ok)}{al_pct}; latency to first pose p50 <= {TARGET_P50_S:g} s: '
               f'{verdict(at_most(p50, TARGET_P50_S))}, p95 <= {TARGET_P95_S:g} s: '
               f'{verdict(at_most(p95, TARGET_P95_S))}'
               f'{"" if at_1x else " (the latency targets are for rate 1)"}')
    return line, targets


def shares(report: Optional[dict], kind: str, key: str) -> str:
    """Return 'a/b/c' percent of a kind's images within 1/2/3 sigma ('-' when unknown)."""
    fr = get(report, 'per_kind', kind, key, 'fraction')
    if not fr or any(v is None for v in fr.values()):
        return '-'
    return '/'.join(f'{100 * v:.0f}' for v in fr.values())


def details(frames: Frames, off: dict, on: Online) -> List[str]:
    """Return the lines under a table: per kind, counts, what never got a pose."""
    s = on.seen
    out = []
    for kind in ('ground', 'aerial'):
        reg_on = get(on.report, 'per_kind', kind, 'registered')
        out.append(f'{kind}: registered online {num(reg_on, 0)}'
                   f' / offline {num(get(off, "per_kind", kind, "registered"), 0)} of '
                   f'{sum(k == kind for k in frames.kind.values())}; aligned mean '
                   f'{num(get(on.report, "per_kind", kind, "aligned_error_m", "mean"))} / '
                   f'{num(get(off, "per_kind", kind, "aligned_error_m", "mean"))} m; latency to '
                   f'first pose {pct_text(latencies(frames, s, s.pose_t, kind))} s, to '
                   f'registration {pct_text(latencies(frames, s, s.reg_t, kind))} s; within '
                   f'1/2/3 published sigma, position {shares(on.report, kind, "sigma_coverage")}'
                   f' / {shares(off, kind, "sigma_coverage")} %, yaw '
                   f'{shares(on.report, kind, "yaw_sigma_coverage")} / '
                   f'{shares(off, kind, "yaw_sigma_coverage")} % (Gaussian: 39/86/99, '
                   f'yaw 68/95/99.7)')
    first = latencies(frames, s, s.pose_t)
    out.append(f'stages, p50 / p95 s after the image arrived here: ImageFeatures '
               f'{pct_text(latencies(frames, s, s.features_t))}, CrossViewPrior '
               f'{pct_text(latencies(frames, s, s.prior_t))}, first CameraPose '
               f'{pct_text(first)}')
    m, f = s.mapper, s.frontend
    out.append(f'online: {len(s.image_t)}/{len(frames.ids)} images seen by this script; '
               f'CameraPose messages {s.pose_msgs} here, {on.recorded_msgs} recorded; '
               f'with a pose {len(on.final_modes)} (newest mode: '
               f'{sum(v == "registered" for v in on.final_modes.values())} registered, '
               f'{sum(v == "prior_only" for v in on.final_modes.values())} prior only); '
               f'latency to first pose max {num(first.max() if first.size else None)} s; '
               f'mapper received {m.get("images_received", "?")} registered '
               f'{m.get("images_registered", "?")} prior only {m.get("images_prior_only", "?")} '
               f'waiting {m.get("images_waiting", "?")}; feature_matcher received '
               f'{f.get("frames_received", "?")} processed {f.get("frames_processed", "?")} '
               f'queue at the stop {f.get("queue_depth", "?")}, median '
               f'{num(f.get("median_frame_s"), 3)} s/frame; {on.settled}; run {on.seconds:.0f} s')
    never = [i for i in frames.ids if i not in s.pose_t and i not in on.final_modes]
    unseen = [i for i in frames.ids if i not in s.image_t]
    out.append('CPU seconds per node over the run (2 cores: the replay offers 2 x its span): '
               + ', '.join(f'{n} {c:.0f}' for n, c in on.cpu_s.items()) +
               f' (per image: {sum(on.cpu_s.values()) / max(1, len(frames.ids)):.2f} s)')
    out.append(f'never localized online: {", ".join(never) or "none"}; images this script did '
               f'not see (left out of the latencies): {", ".join(unseen) or "none"}')
    run = off.get('run', {})
    out.append(f'offline: {num(get(off, "estimated"), 0)} images with a pose, runtime '
               f'{run.get("runtime_s", "?")} s')
    from cvdsfm_ros.core.mapping.mapper import phases_text
    phases = run.get('mapper_phases_s')
    out.append(f'mapper seconds per phase, summed over its steps: online '
               f'{s.diag.get("mapper", {}).get("seconds_in_phases", "?")}; offline '
               f'{phases_text(phases) if phases else "not in its report"}')
    return out


# ---------------------------------------------------------------------------------------------

def run(args: argparse.Namespace) -> int:
    """Run every preset offline and online at every rate; print the tables."""
    temp = args.out is None
    out = Path(tempfile.mkdtemp(prefix='cvdsfm_online_')) if temp else args.out
    out.mkdir(parents=True, exist_ok=True)
    os.environ.update(ros_environment())
    os.environ['PYTHONPATH'] = os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p])
    if not os.environ.get('ROS_DOMAIN_ID'):
        log('warning: ROS_DOMAIN_ID is not set; other graphs on this host on domain 0 would '
            'mix in')
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    rclpy.init(args=[])
    node = rclpy.create_node('online_bench')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    monitor = Monitor(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    t_all = time.monotonic()
    rows: List[str] = []
    status = 0
    try:
        runs = [(p, None) for p in args.presets] + [(w.name, w) for w in args.worlds]
        for preset, given in runs:
            base = out / (f'{preset}_{args.seed}' if given is None else f'world_{preset}')
            base.mkdir(parents=True, exist_ok=True)
            world = world_dir(base, preset, args.seed) if given is None else given.resolve()
            frames = read_frames(world)
            suffix = settings_suffix(args.set)
            off, _ = offline(world, base / f'offline{suffix}', args.features, args.rerun_offline,
                             args.set)
            for rate in args.rates:
                label = f'{preset} rate {rate:g}'
                on = online(label, world, frames, base / f'online_r{rate:g}{suffix}', rate, args,
                            monitor)
                line, targets = row(preset, rate, frames, off, on)
                rows.append(line)
                print(f'\n## {preset} (seed {args.seed}), replay rate {rate:g}, features '
                      f'{args.features}{"; " + ", ".join(args.set) if args.set else ""}\n')
                print(HEADER)
                print(RULE)
                print(line)
                print()
                print(targets)
                for d in details(frames, off, on):
                    print(d)
                print(flush=True)
    except RuntimeError as e:
        log(f'failed: {e}')
        status = 1
    except KeyboardInterrupt:
        status = 130
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        spin.join(5.0)
    if len(rows) > 1:
        print('\n## All runs\n')
        print(HEADER)
        print(RULE)
        print('\n'.join(rows))
    log(f'total {time.monotonic() - t_all:.0f} s')
    if temp and status == 0:
        shutil.rmtree(out, ignore_errors=True)
    else:
        log(f'worlds, runs and logs in {out}')
    return status


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point."""
    return run(parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
