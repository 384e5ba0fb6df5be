"""``cvdsfm demo``: the main job end to end on a synthetic world, through the running graph.

Renders (or reuses) a small synthetic multi-altitude world, starts the node graph, replays the
world's bag into it in real time, records the pose topic to MCAP, and at the end prints the
evaluation table and writes the top-view plot.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import yaml

from cvdsfm_ros.cli import CliError
from cvdsfm_ros.launcher import GRAPH_NODES, Launcher
from cvdsfm_ros.resources import ros_environment

RECORDED = ['/localization/camera_poses', '/cross_view/prior', '/mapper/status',
            '/feature_matcher/status']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm demo``."""
    parser.add_argument('--out', type=Path, default=Path('demo_out'),
                        help='output folder (default: ./demo_out)')
    parser.add_argument('--preset', default='tiny', help='synthetic world preset (default tiny)')
    parser.add_argument('--seed', type=int, default=0, help='world seed')
    parser.add_argument('--features', default='sift+nn',
                        help='feature preset of the graph (default sift+nn: fastest on CPU)')
    parser.add_argument('--rate', type=float, default=1.0, help='replay speed (1: real time)')
    parser.add_argument('--settle', type=float, default=60.0,
                        help='longest wait after the replay for the graph to finish, seconds')
    parser.add_argument('--regenerate', action='store_true', help='render the world again')


def _world(args: argparse.Namespace) -> Path:
    try:
        return ensure_world(args.out / f'world_{args.preset}_{args.seed}', args.preset,
                            args.seed, args.regenerate,
                            say=lambda t: print(f'[demo] {t}', flush=True), progress=True)
    except KeyError as e:
        raise CliError(str(e.args[0])) from None


def ensure_world(world: Path, preset: str, seed: int, regenerate: bool = False,
                 say: Callable[[str], None] = print, progress: bool = False) -> Path:
    """Return the synthetic world in ``world``, rendering it when missing, old or asked to.

    Raises KeyError naming the known presets for an unknown one.
    """
    from cvdsfm_ros.core.synth.config import PRESETS
    if (world / 'world.json').exists() and not regenerate:
        meta = json.loads((world / 'world.json').read_text())
        if all('heading' in v.get('topics', {}) for v in meta.get('vehicles', {}).values()):
            say(f'reusing the synthetic world in {world}')
            return world
        say('the world there was written by an older version (no heading topic): rendering '
            'it again')
    if preset not in PRESETS:
        raise KeyError(f'unknown preset {preset!r}; known: {sorted(PRESETS)}')
    from cvdsfm_ros.core.synth.writer import generate
    say(f'rendering the {preset!r} synthetic world (seed {seed}) into {world}')
    generate(world, PRESETS[preset], seed=seed, preset=preset, overwrite=True,
             progress=progress)
    return world


def _vehicles(world: Path) -> Dict[str, str]:
    with open(world / 'frames.csv', newline='') as f:
        return {r['vehicle']: r['kind'] for r in csv.DictReader(f)}


def _params(world: Path, args: argparse.Namespace, path: Path) -> Path:
    return graph_params(world, args.features, path,
                        {'mapper': {'save_dir': str((args.out / 'map').resolve())}})


def graph_params(world: Path, features: str, path: Path,
                 overrides: Optional[Dict[str, Dict[str, Any]]] = None) -> Path:
    """Write the graph's parameter YAML for a synthetic world; ``overrides`` per node name.

    ``overrides['/**']`` goes to every node (each takes the parameters it declares).

    Every image is processed (the feature_matcher queues up to 1000 per vehicle, refusing the
    newest beyond); the mapper saves no map unless an override gives it a ``save_dir``.
    """
    meta = json.loads((world / 'world.json').read_text())
    vehicles = _vehicles(world)
    datum = meta['datum']
    common = {'datum.lat_deg': float(datum['lat_deg']), 'datum.lon_deg': float(datum['lon_deg']),
              'datum.alt_m': float(datum['alt_m']),
              'vehicles.names': list(vehicles), 'vehicles.kinds': list(vehicles.values())}
    if meta.get('compressed'):  # images as the camera's own JPEG / PNG files
        common['vehicles.compressed'] = True
    mounts = [meta.get('vehicles', {}).get(v, {}).get('camera_mount_rpy_deg') for v in vehicles]
    if all(mounts):
        common['vehicles.camera_mount_rpy_deg'] = [float(x) for m in mounts for x in m]
    raster = str((world / meta.get('satellite', 'satellite.tif')).resolve())
    nodes: Dict[str, Dict[str, Any]] = {
        'tile_server': {'raster_path': raster},
        'cross_view_prior': {'raster_path': raster},
        'feature_matcher': {'preset': features, 'drop_policy': 'drop_newest',
                            'queue_size': 1000},
        'mapper': {'save_dir': ''},
    }
    for node, values in (overrides or {}).items():  # '/**': every node
        (common if node == '/**' else nodes.setdefault(node, {})).update(values)
    doc = {'/**': {'ros__parameters': common}}
    doc.update({n: {'ros__parameters': v} for n, v in nodes.items()})
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _cli(*words: str) -> List[str]:
    return [sys.executable, '-m', 'cvdsfm_ros.cli', *words]


def run(args: argparse.Namespace) -> int:
    """Run the demo."""
    t0 = time.monotonic()
    args.out.mkdir(parents=True, exist_ok=True)
    world = _world(args)
    params = _params(world, args, args.out / 'demo_params.yaml')
    log_path = args.out / 'nodes.log'
    recording = args.out / 'recording.mcap'
    recording.unlink(missing_ok=True)
    env = ros_environment()
    print(f'[demo] starting the graph ({", ".join(GRAPH_NODES)}); node logs: {log_path}',
          flush=True)
    with open(log_path, 'w') as log:
        launcher = Launcher(GRAPH_NODES, params, out=log)
        launcher.start()
        topics = RECORDED + [f'/{v}/localization/pose' for v in _vehicles(world)]
        recorder = subprocess.Popen(_cli('record', str(recording), '--topics', *topics),
                                    env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            print('[demo] replaying the world bag in real time', flush=True)
            play = subprocess.run(_cli('play', str(world / 'bag_mcap'), '--rate', str(args.rate),
                                       '--wait-for-subscribers', '20', '--wait-for-nodes',
                                       'feature_matcher', 'cross_view_prior', 'mapper',
                                       '--start-delay', '3'),
                                  env=env)
            if play.returncode != 0:
                raise CliError(f'replay failed with status {play.returncode}')
            dead = [p.name for p in launcher.procs if p.popen.poll() is not None]
            if dead:
                raise CliError(f'nodes died during the replay: {", ".join(dead)}; see {log_path}')
            print(f'[demo] replay done; letting the graph finish (at most {args.settle:.0f} s)',
                  flush=True)
            _settle(recording, args.settle)
        finally:
            recorder.send_signal(2)
            try:
                recorder.wait(20)
            except subprocess.TimeoutExpired:
                recorder.kill()
            launcher.stop()
    return _report(world, recording, args.out, time.monotonic() - t0)


def _settle(recording: Path, limit_s: float) -> None:
    """Wait while the graph is still producing poses (the recording keeps growing)."""
    last, still = -1, 0
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline and still < 8:
        time.sleep(1.0)
        size = recording.stat().st_size if recording.exists() else 0
        still = still + 1 if size == last else 0
        last = size


def _report(world: Path, recording: Path, out: Path, seconds: float) -> int:
    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.evalplot import plot_top_view
    from cvdsfm_ros.core.evaluation import evaluate
    from cvdsfm_ros.core.poses_io import PosesError, read_estimates
    try:
        estimates = read_estimates(recording)
    except (PosesError, OSError) as e:
        raise CliError(f'no poses were recorded ({e}); see {out / "nodes.log"}') from None
    dataset = load_dataset(world)
    nav = _nav_counts(recording)
    report = evaluate(estimates, dataset)
    (out / 'report.md').write_text(report.to_markdown())
    (out / 'report.json').write_text(report.to_json())
    plot = plot_top_view(report, dataset, out / 'demo_top_view.png',
                         title='cvdsfm demo: estimates vs ground truth')
    print(report.to_markdown(), end='')
    localized = len({e.name for e in estimates})
    print(f'[demo] {len(estimates)} camera poses (with refinements) of {localized} of '
          f'{len(dataset.frames)} images in {seconds:.0f} s; pose topics: {nav[0]} messages '
          f'({nav[1]} stamps) for {localized} localized images')
    print(f'[demo] outputs: {out / "report.md"}, {out / "report.json"}, {plot}, {recording}, '
          f'{out / "map"}')
    return 0


def _nav_counts(recording: Path) -> tuple:
    """Return (messages, distinct stamps) on the vehicles' pose topics of the recording."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from geometry_msgs.msg import PoseWithCovarianceStamped
    n, stamps = 0, set()
    with open(recording, 'rb') as f:
        for _, channel, message in make_reader(f).iter_messages():
            if not channel.topic.endswith('/localization/pose'):
                continue
            msg = deserialize_message(message.data, PoseWithCovarianceStamped)
            n += 1
            stamps.add((channel.topic, msg.header.stamp.sec, msg.header.stamp.nanosec))
    return n, len(stamps)
