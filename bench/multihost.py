"""A fleet over three hosts: the same world through the graph on one host and split over three.

The world is a fleet (default: ``cvdsfm synth --preset tiny --ground-vehicles 2 --drones 2``
with 20 frames per vehicle, rendered into ``--out`` unless ``--world`` is given). Each run
starts the same processes:

- per vehicle group (the ground vehicles, the drones): a ``feature_matcher`` and a
  ``cross_view_prior`` serving that group only (``serve_vehicles``; node names ``fm_<group>``,
  ``cvp_<group>``, each with the orthophoto on board) and a ``cvdsfm play`` of that group's
  topics from the world's bag;
- on the station: the ``mapper``, ``cvdsfm record`` of /localization/camera_poses and a monitor
  (this script with ``--monitor``) that counts what reaches the station: features per image,
  each front end's FrontendStatus, the MapperStatus.

Runs (``--runs``, default all three):

- ``one``: every process on this host, the project's usual Fast DDS profile (shared memory);
- ``three``: hosts ``station``, ``ground`` and ``drones`` as Linux network namespaces on a
  bridge (``bench/hosts.py``), Fast DDS over UDP with ``config/fastdds_multihost.xml`` and
  ``ROS_STATIC_PEERS`` (unicast discovery; no multicast, nothing beyond the namespaces);
- ``outage``: as ``three``, and 8 s after the replays start (``--outage-at-s``) the drone
  host's interface goes down for ``--outage-s`` (10 s), then up again.

Each run ends once no CameraPose came for ``--quiet-s`` after both replays ended and the mapper
took in every image the front ends processed (at most ``--settle-s``). The newest pose per image
is scored by the project's evaluator. Printed per run: images posed / registered, aligned mean
and horizontal median, the 1/2/3-sigma shares of the position errors (a calibrated 2-D Gaussian:
39 / 86 / 99 %), images whose features the front ends published vs those that reached the
station and the mapper, images the mapper refused as repeated; for the split runs the bytes on
the wire (each vehicle host's interface, both directions): per image from the first image to
settled, and the same less the links' idle rate (DDS announcements and heartbeats, counted for
``--idle-s`` once settled), the discovery traffic before the first image and that idle rate;
for the outage run what happened during it. Then the comparison against the targets: registered and
aligned mean of ``three`` within 5 % of ``one``, nothing lost in ``outage``.

    sudo ROS_DOMAIN_ID=131 python bench/multihost.py --out /tmp/mh
    python bench/multihost.py --out /tmp/mh --runs one three --rate 0.5

Needs root for the namespaces (``one`` runs without). Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hosts import Hosts, unavailable  # noqa: E402
from online import evaluate_recording, get, num  # noqa: E402

from cvdsfm_ros.cli.demo import graph_params  # noqa: E402
from cvdsfm_ros.resources import config_file, ros_environment  # noqa: E402

POSE_TOPIC = '/localization/camera_poses'
HOSTS = ('station', 'ground', 'drones')
TARGET_SAME = 0.05


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--out', type=Path, required='--monitor' not in (argv or sys.argv),
                   help='folder of the world, runs and logs')
    p.add_argument('--world', type=Path, default=None,
                   help='fleet world to use (default: render one into OUT/world)')
    p.add_argument('--frames', type=int, default=20,
                   help='frames per vehicle of the rendered world (default 20)')
    p.add_argument('--features', default='sift+nn', help='feature preset (default sift+nn)')
    p.add_argument('--rate', type=float, default=0.5, help='replay speed (default 0.5)')
    p.add_argument('--runs', nargs='+', default=['one', 'three', 'outage'],
                   choices=('one', 'three', 'outage'), help='runs, in order (default all)')
    p.add_argument('--outage-at-s', type=float, default=8.0,
                   help='seconds after the replay starts that the drone host drops off (8)')
    p.add_argument('--outage-s', type=float, default=10.0,
                   help='how long the drone host stays off (default 10)')
    p.add_argument('--quiet-s', type=float, default=10.0,
                   help='after the replay, stop once no CameraPose came for this long (10)')
    p.add_argument('--settle-s', type=float, default=180.0,
                   help='longest wait after the replay (default 180)')
    p.add_argument('--idle-s', type=float, default=10.0,
                   help='split runs: seconds of counting the links\' idle traffic once settled')
    p.add_argument('--monitor', type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument('--status-topics', nargs='*', default=[], help=argparse.SUPPRESS)
    return p.parse_args(argv)


def log(text: str) -> None:
    """Print one progress line."""
    print(f'[multihost] {text}', flush=True)


def cli(*words: str) -> List[str]:
    """Return the command line of a ``cvdsfm`` subcommand."""
    return [sys.executable, '-m', 'cvdsfm_ros.cli', *words]


# ---------------------------------------------------------------------------------------------
# the monitor, run on the station


def monitor(path: Path, status_topics: List[str]) -> int:
    """Write what reaches the station as one JSON line a second to ``path`` until SIGINT."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    from diagnostic_msgs.msg import DiagnosticArray

    from cvdsfm_ros.msg import CameraPose, FrontendStatus, MapperStatus
    from cvdsfm_ros.nodes.common import RELIABLE_QOS
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('multihost_monitor')
    lock = threading.Lock()
    state: Dict[str, Any] = {'poses': 0, 'posed': set(), 'last_pose': 0.0, 'mapper': {},
                             'fm': {}, 'mapper_diag': {}}
    t0 = time.monotonic()

    def on_pose(msg: Any) -> None:
        with lock:
            state['poses'] += 1
            state['posed'].add(msg.image_id)
            state['last_pose'] = time.monotonic() - t0

    def on_mapper(msg: Any) -> None:
        keys = ('images_received', 'images_registered', 'images_prior_only', 'images_waiting',
                'images_rejected', 'inputs_rejected', 'errors')
        with lock:
            state['mapper'] = {k: int(getattr(msg, k)) for k in keys}

    def on_diag(msg: Any) -> None:
        with lock:
            for st in msg.status:
                if st.hardware_id == 'mapper':
                    state['mapper_diag'].update({kv.key: kv.value for kv in st.values})

    def on_fm(topic: str, msg: Any) -> None:
        keys = ('frames_received', 'frames_processed', 'frames_dropped', 'queue_depth')
        with lock:
            state['fm'][topic] = {k: int(getattr(msg, k)) for k in keys}

    node.create_subscription(CameraPose, POSE_TOPIC, on_pose, RELIABLE_QOS)
    node.create_subscription(MapperStatus, '/mapper/status', on_mapper, RELIABLE_QOS)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 50)
    for topic in status_topics:
        node.create_subscription(FrontendStatus, topic, lambda m, t=topic: on_fm(t, m),
                                 RELIABLE_QOS)
    stopping = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stopping.set())
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())

    def write() -> None:
        with lock:
            line = {'t': time.monotonic() - t0, 'poses': state['poses'],
                    'posed': len(state['posed']), 'last_pose': state['last_pose'],
                    'mapper': dict(state['mapper']),
                    'refused': state['mapper_diag'].get('rejected_by_reason', ''),
                    'fm': {k: dict(v) for k, v in state['fm'].items()}}
        with open(path, 'a') as f:
            f.write(json.dumps(line) + '\n')

    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    next_write = time.monotonic() + 1.0
    try:
        while not stopping.is_set():
            executor.spin_once(timeout_sec=0.1)
            if time.monotonic() >= next_write:
                write()
                next_write += 1.0
    except ExternalShutdownException:
        pass
    write()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def last_state(path: Path) -> Dict[str, Any]:
    """Return the monitor's newest line (empty before its first)."""
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return {}
    for line in reversed(lines):
        try:
            return json.loads(line)
        except json.JSONDecodeError:  # a line being written
            continue
    return {}


# ---------------------------------------------------------------------------------------------
# one run


def ensure_fleet_world(args: argparse.Namespace) -> Path:
    """Return the fleet world: ``--world`` or one rendered into OUT/world."""
    if args.world is not None:
        return args.world
    world = args.out / 'world'
    if not (world / 'world.json').is_file():
        log(f'rendering a fleet world (2 ground vehicles, 2 drones, {args.frames} frames '
            f'each) into {world}')
        subprocess.run(cli('synth', str(world), '--preset', 'tiny', '--ground-vehicles', '2',
                           '--drones', '2', '--set', f'ground_num_frames={args.frames}',
                           '--set', f'drone_num_frames={args.frames}', '--no-progress',
                           '--overwrite'), check=True, env=ros_environment())
    return world


def groups(world: Path) -> Dict[str, List[str]]:
    """Return the vehicles of each vehicle host: {'ground': [...], 'drones': [...]}."""
    meta = json.loads((world / 'world.json').read_text())
    kinds = {v: d.get('kind', 'ground') for v, d in meta['vehicles'].items()}
    out = {'ground': [v for v, k in kinds.items() if k != 'aerial'],
           'drones': [v for v, k in kinds.items() if k == 'aerial']}
    if not out['ground'] or not out['drones']:
        raise SystemExit(f'{world}: a fleet world needs ground vehicles and drones')
    return out


def write_params(world: Path, features: str, path: Path,
                 fleet: Dict[str, List[str]]) -> Path:
    """Write the graph's parameters with one front end pair per vehicle group."""
    graph_params(world, features, path)
    doc = yaml.safe_load(path.read_text())
    fm = doc.pop('feature_matcher')['ros__parameters']
    cvp = doc.pop('cross_view_prior')['ros__parameters']
    doc.pop('tile_server', None)  # each vehicle carries the orthophoto (raster_path)
    for group, vehicles in fleet.items():
        doc[f'fm_{group}'] = {'ros__parameters': {**fm, 'serve_vehicles': vehicles,
                                                  'status_topic': f'fm_{group}/status'}}
        doc[f'cvp_{group}'] = {'ros__parameters': {**cvp, 'serve_vehicles': vehicles}}

    class NoAliases(yaml.SafeDumper):
        def ignore_aliases(self, data: Any) -> bool:
            return True

    path.write_text(yaml.dump(doc, Dumper=NoAliases, sort_keys=False))  # rcl takes no aliases
    return path


@dataclass
class Run:
    """Result of one run."""

    name: str
    report: Optional[dict]
    state: Dict[str, Any]
    images: Dict[str, int]
    wire: Dict[str, Dict[str, int]] = field(default_factory=dict)
    outage: str = ''
    settled: str = ''
    seconds: float = 0.0
    dead: List[str] = field(default_factory=list)
    # per vehicle: nav measurements (PoseWithCovarianceStamped) and whether their stamps rise
    nav: Dict[str, Any] = field(default_factory=dict)
    # per vehicle host: bytes before the first image (discovery), bytes/s once the graph
    # settled (announcements, heartbeats), and the seconds from the first image to settled
    # (the span ``wire`` counts)
    startup: Dict[str, Dict[str, int]] = field(default_factory=dict)
    idle: Dict[str, Dict[str, float]] = field(default_factory=dict)
    wire_s: float = 0.0


class Placement:
    """Where processes run: all here (``one``) or in the namespaces of ``Hosts``."""

    def __init__(self, hosts: Optional[Hosts]) -> None:
        self.hosts = hosts
        self.procs: List[subprocess.Popen] = []
        self.names: List[str] = []

    def env(self, host: str) -> Dict[str, str]:
        """Return the environment of a process on ``host``."""
        env = ros_environment()
        env['PYTHONPATH'] = os.pathsep.join([str(REPO)] + [
            p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
        if self.hosts is not None:
            env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(config_file('fastdds_multihost.xml'))
            env['ROS_STATIC_PEERS'] = self.hosts.peers(host)
        return env

    def start(self, host: str, name: str, cmd: List[str], log_path: Path) -> subprocess.Popen:
        """Start a process on ``host``."""
        if self.hosts is not None:
            p = self.hosts.popen(host, cmd, self.env(host), log_path)
        else:
            p = subprocess.Popen(cmd, env=self.env(host), stdout=open(log_path, 'w'),
                                 stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        self.names.append(name)
        return p

    def dead(self, skip: tuple = ()) -> List[str]:
        """Return the names of processes that exited (other than ``skip``)."""
        return [n for n, p in zip(self.names, self.procs)
                if p.poll() is not None and n not in skip]

    def stop_all(self) -> None:
        """SIGINT every process group, SIGKILL what is left after 20 s."""
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 20.0
        for p in self.procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5.0)


def node_cmd(module: str, name: str, params: Path) -> List[str]:
    """Return the command line of a node under its own name."""
    return [sys.executable, '-m', f'cvdsfm_ros.nodes.{module}', '--ros-args', '-r',
            f'__node:={name}', '--params-file', str(params)]


def run_once(name: str, world: Path, fleet: Dict[str, List[str]], args: argparse.Namespace,
             hosts: Optional[Hosts]) -> Run:
    """Run the graph once (placement by ``hosts``); evaluate the newest poses."""
    import shutil
    run_dir = args.out / f'run_{name}'
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    params = write_params(world, args.features, run_dir / 'params.yaml', fleet)
    recording = run_dir / 'poses.mcap'
    state_path = run_dir / 'monitor.jsonl'
    place = Placement(hosts)
    t_start = time.monotonic()
    outage, settled = '', 'not reached'
    players: Dict[str, subprocess.Popen] = {}
    wire0: Dict[str, Dict[str, int]] = {}
    wire_play: Dict[str, Dict[str, int]] = {}
    wire: Dict[str, Dict[str, int]] = {}
    startup: Dict[str, Dict[str, int]] = {}
    idle: Dict[str, Dict[str, float]] = {}
    wire_s = 0.0
    try:
        place.start('station', 'mapper', node_cmd('mapper', 'mapper', params),
                    run_dir / 'mapper.log')
        for group in fleet:
            for module, short in (('feature_matcher', 'fm'), ('cross_view_prior', 'cvp')):
                place.start(group, f'{short}_{group}', node_cmd(module, f'{short}_{group}',
                                                                params),
                            run_dir / f'{short}_{group}.log')
        place.start('station', 'monitor', [
            sys.executable, str(Path(__file__).resolve()), '--monitor', str(state_path),
            '--status-topics', *[f'/fm_{g}/status' for g in fleet]], run_dir / 'monitor.log')
        nav = [f'/{v}/localization/pose' for vs in fleet.values() for v in vs]
        place.start('station', 'record', cli('record', str(recording), '--topics', POSE_TOPIC,
                                             *nav, '--quiet'), run_dir / 'record.log')
        if hosts is not None:
            wire0 = {g: hosts.counters(g) for g in fleet}
        log(f'{name}: nodes started; logs in {run_dir}')
        for group, vehicles in fleet.items():
            players[group] = place.start(group, f'play_{group}', cli(
                'play', str(world / 'bag_mcap'), '--rate', str(args.rate), '--topics',
                *[f'/{v}/.*' for v in vehicles], '--wait-for-subscribers', '120',
                '--wait-for-nodes', f'fm_{group}', f'cvp_{group}', 'mapper',
                '--start-delay', '3', '--quiet'), run_dir / f'play_{group}.log')
        t_play = time.monotonic()
        started = False
        down_at = up_at = None
        while any(p.poll() is None for p in players.values()):
            time.sleep(0.2)
            now = time.monotonic()
            dead = place.dead(skip=tuple(f'play_{g}' for g in fleet))
            if dead:
                raise RuntimeError(f'processes died: {", ".join(dead)}')
            s = last_state(state_path)
            if not started and any(v.get('frames_received', 0)
                                   for v in s.get('fm', {}).values()):
                started, t_play = True, now  # the first image reached a front end
                if hosts is not None:
                    wire_play = {g: hosts.counters(g) for g in fleet}
                    startup = {g: diff(wire_play[g], wire0[g]) for g in fleet}
                log(f'{name}: replay started {now - t_start:.0f} s after the nodes')
            if name == 'outage' and started and down_at is None and \
                    now - t_play >= args.outage_at_s:
                hosts.link('drones', up=False)
                down_at = now
                before = s.get('mapper', {}).get('images_received', 0)
                log(f'{name}: drone host link down at {now - t_play:.1f} s of the replay')
            if down_at is not None and up_at is None and now - down_at >= args.outage_s:
                hosts.link('drones', up=True)
                up_at = now
                during = last_state(state_path).get('mapper', {}).get(
                    'images_received', 0) - before
                outage = (f'drone host off {up_at - down_at:.1f} s from {down_at - t_play:.1f} s '
                          f'of the replay; the mapper took {during} images meanwhile (the '
                          'ground host\'s)')
                log(f'{name}: link up again; {outage}')
            if now - t_start > 600 + 4 * 20 / args.rate:
                raise RuntimeError('the replay did not end in time')
        if down_at is not None and up_at is None:
            hosts.link('drones', up=True)
        bad = {g: p.returncode for g, p in players.items() if p.returncode != 0}
        if bad:
            raise RuntimeError(f'replays failed: {bad}; see {run_dir}/play_*.log')
        t_end = time.monotonic()
        log(f'{name}: replays done after {t_end - t_play:.0f} s; settling')
        while True:
            time.sleep(1.0)
            s = last_state(state_path)
            m = s.get('mapper', {})
            processed = sum(v.get('frames_processed', 0) for v in s.get('fm', {}).values())
            busy = any(v.get('queue_depth', 0) for v in s.get('fm', {}).values()) or \
                m.get('images_received', 0) < processed or m.get('images_waiting', 0) > 0
            quiet = s.get('t', 0) - s.get('last_pose', 0)
            waited = time.monotonic() - t_end
            if quiet >= args.quiet_s and not busy and waited >= args.quiet_s:
                settled = f'quiet after {waited:.0f} s'
                break
            if waited >= args.settle_s:
                settled = f'cut off after {args.settle_s:.0f} s'
                break
        dead = place.dead(skip=tuple(f'play_{g}' for g in fleet))
        if hosts is not None and wire_play:
            c_end, wire_s = {g: hosts.counters(g) for g in fleet}, time.monotonic() - t_play
            wire = {g: diff(c_end[g], wire_play[g]) for g in fleet}
            time.sleep(args.idle_s)  # what the links carry with nothing to send
            c_idle = {g: hosts.counters(g) for g in fleet}
            idle = {g: {k: v / args.idle_s for k, v in diff(c_idle[g], c_end[g]).items()}
                    for g in fleet}
    finally:
        place.stop_all()
    report, _, _ = evaluate_recording(recording, world, run_dir)
    state = last_state(state_path)
    images = {g: sum(1 for line in (world / 'frames.csv').read_text().splitlines()[1:]
                     if line.split(',')[2] in vs) for g, vs in fleet.items()}
    r = Run(name, report, state, images, wire, outage, settled, time.monotonic() - t_start,
            dead, nav_order(recording, fleet), startup, idle, wire_s)
    (run_dir / 'summary.json').write_text(json.dumps(r.__dict__, indent=2, default=str))
    return r


def diff(a: Dict[str, int], b: Dict[str, int]) -> Dict[str, int]:
    """Return the counters ``a`` less ``b``."""
    return {k: a[k] - b.get(k, 0) for k in a}


def nav_order(recording: Path, fleet: Dict[str, List[str]]) -> Dict[str, Any]:
    """Return per vehicle its nav measurements and whether each came once, in stamp order."""
    from cvdsfm_ros.core.poses_io import PosesError, read_mcap
    out: Dict[str, Any] = {}
    for v in (v for vs in fleet.values() for v in vs):
        try:
            stamps = [e.stamp_ns for e in read_mcap(recording, f'/{v}/localization/pose')]
        except (PosesError, OSError):
            stamps = []
        out[v] = {'messages': len(stamps),
                  'rising': all(b > a for a, b in zip(stamps, stamps[1:]))}
    return out


# ---------------------------------------------------------------------------------------------
# output


def shares(report: Optional[dict]) -> str:
    """Return the 1/2/3-sigma shares of the position errors, percent."""
    f = get(report, 'sigma_coverage', 'fraction')
    return '-' if not f else ' / '.join(f'{100 * f[k]:.0f}' for k in ('1', '2', '3'))


def row(r: Run) -> str:
    """Return the table row of one run."""
    rep = r.report
    s = r.state
    m = s.get('mapper', {})
    published = sum(v.get('frames_processed', 0) for v in s.get('fm', {}).values())
    n = sum(r.images.values())
    wire = idle = '-'
    if r.wire and r.idle:
        def per_image(g: str, k: str, less_idle: bool) -> str:
            b = r.wire[g][k] - (r.idle[g][k] * r.wire_s if less_idle else 0.0)
            return f'{max(0.0, b) / max(1, r.images[g]) / 1024:.0f}'

        wire = ' / '.join(f'{per_image(g, "tx_bytes", False)}, {per_image(g, "rx_bytes", False)}'
                          f' ({per_image(g, "tx_bytes", True)}, {per_image(g, "rx_bytes", True)})'
                          for g in r.images)
        idle = ' / '.join(f'{r.startup[g]["tx_bytes"] / 1024:.0f}, '
                          f'{r.startup[g]["rx_bytes"] / 1024:.0f}; '
                          f'{r.idle[g]["tx_bytes"] / 1024:.1f}, {r.idle[g]["rx_bytes"] / 1024:.1f}'
                          for g in r.images)
    return (f'| {r.name} | {n} | {num(get(rep, "estimated"), 0)} | '
            f'{num(get(rep, "registered"), 0)} | {num(get(rep, "aligned_error_m", "mean"))} | '
            f'{num(get(rep, "absolute_horizontal_m", "median"))} | {shares(rep)} | '
            f'{published} / {m.get("images_received", "-")} | '
            f'{m.get("inputs_rejected", "-")} | {wire} | {idle} |')


HEADER = ('| run | images | posed | registered | aligned mean m | abs. horizontal median m | '
          'in 1/2/3 sigma % | images published by the front ends / taken by the mapper | '
          'inputs the mapper refused (repeated included) | KiB per image out, in (less the idle '
          'rate): ground host / drone host | KiB out, in at start-up; KiB/s out, in idle: '
          'ground / drone host |')


def verdicts(runs: Dict[str, Run]) -> List[str]:
    """Return the lines comparing the runs with the targets."""
    out = []
    one, three, cut = runs.get('one'), runs.get('three'), runs.get('outage')
    if one and three and one.report and three.report:
        for label, keys in (('registered', ('registered',)),
                            ('aligned mean', ('aligned_error_m', 'mean'))):
            a, b = get(one.report, *keys), get(three.report, *keys)
            if a and b is not None:
                diff = (b - a) / a
                ok = abs(diff) <= TARGET_SAME if label == 'registered' else diff <= TARGET_SAME
                out.append(f'- three hosts vs one, {label}: {b:.2f} vs {a:.2f} '
                           f'({100 * diff:+.1f} %; target within {100 * TARGET_SAME:.0f} %): '
                           f'{"met" if ok else "MISSED"}')
    for r in runs.values():
        if r.nav:
            n = sum(v['messages'] for v in r.nav.values())
            ok = all(v['rising'] for v in r.nav.values())
            out.append(f'- {r.name}: {n} nav measurements (/<vehicle>/localization/pose); each '
                       f'image once and in stamp order on every vehicle: {"yes" if ok else "NO"}')
    if cut:
        s = cut.state
        published = sum(v.get('frames_processed', 0) for v in s.get('fm', {}).values())
        got = s.get('mapper', {}).get('images_received', 0)
        lost = published - got
        refused = s.get('mapper', {}).get('inputs_rejected', 0)
        if refused:
            refused = f'{refused} ({s.get("refused") or "reasons not reported"})'
        out.append(f'- outage: {cut.outage or "no outage happened"}; features published '
                   f'{published}, taken by the mapper {got}: {max(0, lost)} lost '
                   f'({"met" if lost <= 0 and cut.outage else "MISSED"}); inputs the mapper '
                   f'refused (a repeated image among them): {refused}')
    return out


def run(args: argparse.Namespace) -> int:
    """Run the benchmark."""
    args.out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault('ROS_DOMAIN_ID', str(random.randint(101, 200)))
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    world = ensure_fleet_world(args)
    fleet = groups(world)
    log(f'world {world}: ' + '; '.join(f'{g} host: {", ".join(v)}' for g, v in fleet.items()))
    runs: Dict[str, Run] = {}
    for name in args.runs:
        if name == 'one':
            runs[name] = run_once(name, world, fleet, args, None)
        else:
            why = unavailable()
            if why:
                log(f'{name}: skipped ({why})')
                continue
            with Hosts(HOSTS) as hosts:
                runs[name] = run_once(name, world, fleet, args, hosts)
        r = runs[name]
        log(f'{name}: done in {r.seconds:.0f} s ({r.settled})'
            + (f'; processes that died: {r.dead}' if r.dead else ''))
    print()
    print(f'features {args.features}, replay rate {args.rate:g}, world {world.name} ('
          + ', '.join(f'{g}: {len(v)} vehicles, {n} images' for (g, v), n in
                      zip(fleet.items(), next(iter(runs.values())).images.values()))
          + ')' if runs else '')
    print(HEADER)
    print('|' + '---|' * 11)
    for r in runs.values():
        print(row(r))
    print('\nexpected sigma shares of a calibrated 2-D Gaussian: 39 / 86 / 99 %')
    for line in verdicts(runs):
        print(line)
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    """Run the benchmark, or the station monitor (``--monitor``)."""
    args = parse_args(argv)
    if args.monitor is not None:
        return monitor(args.monitor, args.status_topics)
    return run(args)


if __name__ == '__main__':
    raise SystemExit(main())
