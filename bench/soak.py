"""Soak run: loop the tiny synthetic world's bag through the running graph and watch memory.

The bag is replayed in real time with ``cvdsfm play --loop --shift-stamps-per-loop``: each pass
moves every header stamp past the previous pass, so the graph sees new images (new image ids)
and the map keeps growing, as on an endless mission over the same place. Every ``--every-s`` a
line gives the resident memory (VmRSS) of each node process and of the player, the mapper's
image counts and the drops per node; at the end a table gives per process the RSS at the start
and the end and its slope over the second half of the run (least squares, MB/min).

    python bench/soak.py                                  # 10 min, world in a temp folder
    python bench/soak.py --duration-s 240 --every-s 30 --out /tmp/soak   # reuses /tmp/soak
    python bench/soak.py --duration-s 240 --max-kept-images 150  # reach the cap sooner

The clock starts when the feature_matcher has received the first image.

Run it with ROS_DOMAIN_ID set to a domain of its own (ROS traffic stays on this host).

What levels off and what grows:

- feature_matcher: the features kept for pair selection are capped (``max_kept_images``,
  oldest forgotten first); the frame queue holds at most ``queue_size`` images per vehicle;
  the stamp gate remembers 10000 stamps per vehicle; fixes are a FixBuffer of 200 per vehicle.
  Its RSS levels off once ``max_kept_images`` images have been seen.
- cross_view_prior: a BoundedWorker queue (``queue_size`` per vehicle), FixBuffer (200 per
  vehicle), the newest map pose per vehicle, one estimator per vehicle: flat.
- tile_server: serves one raster: flat.
- mapper: a revisit (a PnP pose within ``mapping.revisit_radius_m`` / ``revisit_angle_deg``
  of a registered image of its camera) is localized against the map without joining it, and
  prior-only images are solved outside iSAM2: on a looped bag the map (poses, landmarks,
  factors, iSAM2's Bayes tree) stays the size of the first pass. What still grows per image:
  the keypoints and matches of the newest ``revisit_keep_images`` localized and
  ``prior_only_keep_images`` prior-only images (capped), and a record of a few KB per image
  (pose, prior, stamp, vehicle, path entry). Before, every pass added its poses and one
  observation per landmark, and iSAM2's dense (6 k + 1)^2 block per landmark seen by k poses
  grew quadratically with the passes (``bench/mapper_memory.py`` shows both without ROS).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cvdsfm_ros.cli.demo import ensure_world, graph_params  # noqa: E402
from cvdsfm_ros.launcher import GRAPH_NODES, Launcher  # noqa: E402
from cvdsfm_ros.resources import ros_environment  # noqa: E402

PLAYER = 'bag_player'


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--out', type=Path, default=None,
                   help='folder of the world and the logs, reused (default: a temp folder)')
    p.add_argument('--duration-s', type=float, default=600.0, help='replay time (default 600)')
    p.add_argument('--every-s', type=float, default=60.0, help='report period (default 60)')
    p.add_argument('--sample-s', type=float, default=5.0,
                   help='memory sampling period for the slopes (default 5)')
    p.add_argument('--features', default='sift+nn', help='feature preset (default sift+nn)')
    p.add_argument('--queue-size', type=int, default=8,
                   help='feature_matcher frames queued per vehicle (default 8, drop oldest)')
    p.add_argument('--max-kept-images', type=int, default=0,
                   help="feature_matcher's max_kept_images (default 0: the node's default)")
    p.add_argument('--param', action='append', default=[], metavar='NODE.PARAM=VALUE',
                   help='a node parameter (repeatable), e.g. '
                        'mapper.mapping.revisit_keep_images=50')
    p.add_argument('--loop-gap', type=float, default=1.0,
                   help='bag time between two passes, seconds (default 1)')
    p.add_argument('--startup-timeout-s', type=float, default=180.0,
                   help='longest wait for the nodes to report (default 180)')
    return p.parse_args(argv)


def world_dir(out: Path) -> Path:
    """Return the tiny world in ``out``, rendering it when it is not there yet."""
    return ensure_world(out / 'world_tiny_0', 'tiny', 0,
                        say=lambda t: print(f'[soak] {t}', flush=True))


def write_params(world: Path, out: Path, features: str, queue_size: int,
                 max_kept_images: int = 0, extra: Sequence[str] = ()) -> Path:
    """Write the graph's parameter file, with live-stream queueing and without map saving.

    ``extra``: ``NODE.PARAM=VALUE`` items (YAML values), e.g.
    ``mapper.mapping.revisit_keep_images=50``.
    """
    import yaml
    fm: Dict[str, Any] = {'queue_size': int(queue_size), 'drop_policy': 'drop_oldest'}
    if max_kept_images > 0:
        fm['max_kept_images'] = int(max_kept_images)
    overrides: Dict[str, Dict[str, Any]] = {'feature_matcher': fm}
    for item in extra:
        key, sep, value = item.partition('=')
        node, dot, name = key.partition('.')
        if not (sep and dot and node and name):
            raise SystemExit(f'--param {item!r}: expected NODE.PARAM=VALUE')
        overrides.setdefault(node, {})[name] = yaml.safe_load(value)
    return graph_params(world, features, out / 'soak_params.yaml', overrides)


def rss_mb(pid: int) -> float:
    """Return VmRSS of process ``pid`` in MB (NaN once it is gone)."""
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return float('nan')


@dataclass
class Watch:
    """The newest status values seen on the graph's status topics (filled by callbacks)."""

    mapper: Dict[str, int] = field(default_factory=dict)
    frontend: Dict[str, int] = field(default_factory=dict)
    drops: Dict[str, int] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_mapper(self, msg: object) -> None:
        """Keep the mapper's image counts."""
        keys = ('images_received', 'images_registered', 'images_localized', 'images_prior_only',
                'images_waiting', 'landmarks', 'errors')
        with self.lock:
            self.mapper = {k: int(getattr(msg, k)) for k in keys if hasattr(msg, k)}

    def on_frontend(self, msg: object) -> None:
        """Keep the feature_matcher's frame counts."""
        keys = ('frames_received', 'frames_processed', 'frames_dropped', 'frames_rejected')
        with self.lock:
            self.frontend = {k: int(getattr(msg, k)) for k in keys if hasattr(msg, k)}

    def on_diagnostics(self, msg: object) -> None:
        """Keep per node the sum of the integer counters named like drops."""
        for st in getattr(msg, 'status', ()):
            total = 0
            for kv in st.values:
                if 'drop' in kv.key and kv.value.strip().isdigit():
                    total += int(kv.value)
            with self.lock:
                self.drops[st.hardware_id] = total


def subscribe(node: object, watch: Watch) -> None:
    """Subscribe ``watch`` to /mapper/status, /feature_matcher/status and /diagnostics."""
    from cvdsfm_ros.msg import FrontendStatus, MapperStatus
    from cvdsfm_ros.nodes.common import RELIABLE_QOS
    node.create_subscription(MapperStatus, '/mapper/status', watch.on_mapper, RELIABLE_QOS)
    node.create_subscription(FrontendStatus, '/feature_matcher/status', watch.on_frontend,
                             RELIABLE_QOS)
    try:
        from diagnostic_msgs.msg import DiagnosticArray
    except ImportError:
        return
    node.create_subscription(DiagnosticArray, '/diagnostics', watch.on_diagnostics, 10)


def slope_mb_per_min(samples: List[Tuple[float, float]]) -> float:
    """Least-squares slope (MB/min) of (seconds, MB) samples over the second half of the run."""
    pts = [(t, v) for t, v in samples if np.isfinite(v)]
    if len(pts) < 2:
        return float('nan')
    end = pts[-1][0]
    half = [(t, v) for t, v in pts if t >= end / 2.0]
    if len(half) < 2:
        half = pts[-2:]
    t, v = np.array(half).T
    return float(np.polyfit(t / 60.0, v, 1)[0])


def report_line(elapsed: float, rss: Dict[str, float], watch: Watch) -> str:
    """Format one progress line."""
    with watch.lock:
        mapper, frontend, drops = dict(watch.mapper), dict(watch.frontend), dict(watch.drops)
    mem = '  '.join(f'{n} {v:.0f}' for n, v in rss.items())
    m = ' '.join(f'{k.replace("images_", "")} {v}' for k, v in mapper.items())
    f = ' '.join(f'{k.replace("frames_", "")} {v}' for k, v in frontend.items())
    d = ' '.join(f'{n} {v}' for n, v in sorted(drops.items()))
    return (f'[soak] t={elapsed:6.0f} s | RSS MB: {mem} | mapper: {m or "-"} | '
            f'feature_matcher frames: {f or "-"} | drops: {d or "-"}')


def stop_player(player: Optional[subprocess.Popen]) -> None:
    """Stop the replay: SIGINT, then SIGKILL after 10 s."""
    if player is None or player.poll() is not None:
        return
    player.send_signal(signal.SIGINT)
    try:
        player.wait(10.0)
    except subprocess.TimeoutExpired:
        player.kill()
        player.wait(5.0)


def run(args: argparse.Namespace) -> int:
    """Run the soak; return 0 when every process lived to the end."""
    temp = args.out is None
    out = Path(tempfile.mkdtemp(prefix='cvdsfm_soak_')) if temp else args.out
    out.mkdir(parents=True, exist_ok=True)
    os.environ.update(ros_environment())
    os.environ['PYTHONPATH'] = os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p])
    world = world_dir(out)
    params = write_params(world, out, args.features, args.queue_size, args.max_kept_images,
                          args.param)
    log_path = out / 'soak_nodes.log'
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init(args=[])
    node = rclpy.create_node('soak_monitor')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    watch = Watch()
    subscribe(node, watch)
    samples: Dict[str, List[Tuple[float, float]]] = {}
    status, player, launcher = 0, None, None
    log = open(log_path, 'w')
    try:
        launcher = Launcher(GRAPH_NODES, params, out=log)
        launcher.start()
        print(f'[soak] graph started ({", ".join(GRAPH_NODES)}); node logs: {log_path}',
              flush=True)
        deadline = time.monotonic() + args.startup_timeout_s
        while time.monotonic() < deadline and not (watch.mapper and watch.frontend):
            executor.spin_once(timeout_sec=0.2)
            if any(p.popen.poll() is not None for p in launcher.procs):
                break
        if not (watch.mapper and watch.frontend):
            raise RuntimeError('the nodes did not report within the startup timeout')
        player = subprocess.Popen(
            [sys.executable, '-m', 'cvdsfm_ros.cli', 'play', str(world / 'bag_mcap'), '--loop',
             '--shift-stamps-per-loop', '--loop-gap', str(args.loop_gap), '--quiet',
             '--wait-for-subscribers', '20'],
            env=dict(os.environ), stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and player.poll() is None and \
                watch.frontend.get('frames_received', 0) == 0:
            executor.spin_once(timeout_sec=0.2)
        if watch.frontend.get('frames_received', 0) == 0:
            raise RuntimeError('no image reached the feature_matcher within 60 s')
        pids = {p.name: p.popen.pid for p in launcher.procs}
        pids[PLAYER] = player.pid
        samples = {name: [] for name in pids}
        print(f'[soak] looping {world / "bag_mcap"} for {args.duration_s:.0f} s', flush=True)
        t0 = time.monotonic()
        next_sample = next_report = 0.0
        while True:
            elapsed = time.monotonic() - t0
            if elapsed >= next_sample or elapsed >= args.duration_s:
                rss = {name: rss_mb(pid) for name, pid in pids.items()}
                for name, v in rss.items():
                    samples[name].append((elapsed, v))
                next_sample += args.sample_s
                if elapsed >= next_report or elapsed >= args.duration_s:
                    print(report_line(elapsed, rss, watch), flush=True)
                    next_report += args.every_s
            if elapsed >= args.duration_s:
                break
            dead = [p.name for p in launcher.procs if p.popen.poll() is not None]
            if player.poll() is not None:
                dead.append(PLAYER)
            if dead:
                print(f'[soak] stopped early: {", ".join(dead)} exited; see {log_path}',
                      flush=True)
                status = 1
                break
            executor.spin_once(timeout_sec=min(0.2, max(next_sample - elapsed, 0.01)))
    except (RuntimeError, OSError) as e:
        print(f'[soak] failed: {e}; see {log_path}', flush=True)
        status = 1
    except KeyboardInterrupt:
        status = 130
    finally:
        stop_player(player)
        if launcher is not None:
            launcher.stop()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        log.close()
    print_table(samples, watch)
    if temp and status == 0:
        shutil.rmtree(out, ignore_errors=True)
    return status


def print_table(samples: Dict[str, List[Tuple[float, float]]], watch: Watch) -> None:
    """Print the per-process memory table and the image counts."""
    if not any(samples.values()):
        return
    duration = max(s[-1][0] for s in samples.values() if s)
    print(f'\nsoak of {duration:.0f} s: RSS per process, slope over the second half\n')
    print('| node | RSS start MB | RSS end MB | slope MB/min |')
    print('|---|---|---|---|')
    for name, s in samples.items():
        if s:
            print(f'| {name} | {s[0][1]:.0f} | {s[-1][1]:.0f} | {slope_mb_per_min(s):+.2f} |')
    with watch.lock:
        m, f = dict(watch.mapper), dict(watch.frontend)
    print(f'\nimages: feature_matcher received {f.get("frames_received", "?")}, processed '
          f'{f.get("frames_processed", "?")}, dropped {f.get("frames_dropped", "?")}; mapper '
          f'received {m.get("images_received", "?")}, registered '
          f'{m.get("images_registered", "?")}, localized {m.get("images_localized", "?")}, '
          f'prior only {m.get("images_prior_only", "?")}, '
          f'waiting {m.get("images_waiting", "?")}', flush=True)


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point."""
    return run(parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
