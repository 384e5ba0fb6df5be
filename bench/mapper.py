"""Benchmark the incremental mapper: per-image update time vs. one batch LM, and accuracy.

Synthetic correspondences (no rendering), from test/test_mapping.make_problem: ground cameras
at 2 m along a loop, drones at 40-80 m, 0.5 px noise, priors with 1 m / 2 deg noise.

    python bench/mapper.py                     # sizes 50 200 500 (~7 min, 2 shared cores)
    python bench/mapper.py --sizes 50 100 200  # a shorter run
    python bench/mapper.py --sizes 50 --set far_relinearize_factor=0  # plain iSAM2 relin.
    python bench/mapper.py --set global_update_fraction=0  # iSAM2 updated after every image

The step() time is averaged over the last max(10, size / 5) images: with deferred global
updates (the default) that window holds about four of them, so the mean is the amortized
cost per image; the median is the latency of a typical image.

``--set`` overrides MapperConfig fields (the timing world and the accuracy table use them).

``--world DATASET`` (repeatable) also runs the full system and Variant A on a rendered world or
a real set, images to poses through ``cvdsfm compare`` (features, cross-view priors, mapper),
and prints its table: coverage per kind, registered, aligned min / mean / max, absolute
horizontal median, reprojection error, runtime. For a real set whose GPS is its ground truth
add ``--gps-noise 3`` (GPS input = truth + 3 m noise, seed 0)::

    python bench/mapper.py --skip-synthetic --world W                      # ~40 min, default
    python bench/mapper.py --skip-synthetic --world DATA/ci_brighton_small --gps-noise 3
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / 'test')]

from cvdsfm_ros.core import config as cfgmod  # noqa: E402
from cvdsfm_ros.core.adapters import gtsam_adapter as ga  # noqa: E402
from cvdsfm_ros.core.mapping import Mapper, MapperConfig  # noqa: E402
from cvdsfm_ros.core.mapping import batch  # noqa: E402
from cvdsfm_ros.core.mapping import priors as pr  # noqa: E402
from test_mapping import feed, make_problem, position_errors  # noqa: E402


def batch_time(m: Mapper, seed: int = 0, max_iterations: int = 10):
    """Time one full LM bundle adjustment of the current problem from a perturbed start."""
    import gtsam
    rng = np.random.default_rng(seed)
    g = batch.full_graph(m.graph)
    init = gtsam.Values()
    est = m.graph.estimate
    for k in est.keys():
        if ga.is_pose_key(k):
            xi = np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.3, 3)]
            init.insert(k, est.atPose3(k).retract(xi))
        else:
            init.insert(k, np.asarray(est.atPoint3(k)) + rng.normal(0, 0.3, 3))
    info: dict = {}
    t0 = time.perf_counter()
    ga.batch_lm(g, init, max_iterations, info=info)
    return time.perf_counter() - t0, info['iterations'], g.size()


def _print_row(r: dict) -> None:
    print(f"| {r['size']} | {r['window']} | {r['step_ms']:.0f} | {r['step_median_ms']:.0f} | "
          f"{r['step_max_ms']:.0f} | {r['global_updates']} | "
          f"{r['batch_s']:.2f} ({r['batch_iters']}) | {r['factors']} | {r['landmarks']} | "
          f"{r['mean_err_m']:.3f} |", flush=True)


def timing(sizes, n_points: int, seed: int, overrides: Optional[dict] = None) -> list:
    """Feed one growing problem, time step() per image around each size, batch LM there."""
    n_total = int(1.1 * max(sizes))  # a few images never register: room to reach each size
    n_aerial = max(n_total // 5, 1)
    n_ground = n_total - n_aerial
    radius = max(30.0, 2.5 * n_ground / (2 * np.pi) * 0.8)
    prob = make_problem(n_ground=n_ground, n_aerial=n_aerial, n_points=n_points, seed=seed,
                        radius_m=radius, max_pairs_per_image=8)
    m = Mapper(cfgmod.from_dict(MapperConfig, overrides or {}))
    by_new = {}
    for a, b, idx, mask in prob.matches:
        by_new.setdefault(max(a, b), []).append((a, b, idx, mask))
    rows, times, flushes = [], [], []
    todo = sorted(sizes)
    for im in prob.images:
        i = im.image_id
        m.add_image(im)
        m.add_prior(prob.priors[i])
        for a, b, idx, mask in by_new.get(i, []):
            m.add_matches(a, b, idx, mask)
        t0 = time.perf_counter()
        m.step()
        times.append(time.perf_counter() - t0)
        flushes.append(m.graph.num_flushes)
        n_reg = m.status()['registered']
        if todo and n_reg >= todo[0]:
            size = todo.pop(0)
            # the window spans several deferred global updates at the default fraction (printed)
            n_win = max(10, size // 5)
            window = np.array(times[-n_win:])
            bt, iters, nf = batch_time(m)
            err = position_errors(m, prob)
            st = m.status()
            rows.append({'size': size, 'window': len(window), 'step_ms': 1e3 * window.mean(),
                         'step_median_ms': 1e3 * np.median(window),
                         'step_max_ms': 1e3 * window.max(),
                         'global_updates': flushes[-1] - flushes[-len(window) - 1]
                         if len(flushes) > len(window) else flushes[-1], 'batch_s': bt,
                         'batch_iters': iters, 'factors': nf, 'landmarks': st['landmarks'],
                         'mean_err_m': float(np.mean(list(err.values())))})
            _print_row(rows[-1])
    if todo:
        print(f'| (sizes {todo} not reached: {m.status()["registered"]} registered of '
              f'{len(prob.images)}) |', flush=True)
    return rows


def accuracy(seed: int, overrides: Optional[dict] = None) -> list:
    """Full system and Variant A on the 40-image test world."""
    prob = make_problem(n_ground=30, n_aerial=10, n_points=2500, seed=seed)
    out = []
    ov = dict(overrides or {})
    full = cfgmod.from_dict(MapperConfig, ov)
    ov['use_prior_factors'] = False
    for name, cfg in (('full (priors as factors)', full),
                      ('Variant A (no prior factors)', cfgmod.from_dict(MapperConfig, ov))):
        m = Mapper(cfg)
        t0 = time.perf_counter()
        feed(m, prob)
        dt = time.perf_counter() - t0
        err = np.array(list(position_errors(m, prob).values()))
        poses = m.poses(with_covariance=False)
        ids = sorted(i for i, r in poses.items() if r.mode == 'registered')
        src = np.array([poses[i].T_map_cam[:3, 3] for i in ids])
        dst = np.array([prob.T_gt[i][:3, 3] for i in ids])
        s, R, t = pr.umeyama(src, dst)
        al = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
        st = m.status()
        out.append({'name': name, 'registered': f"{st['registered']}/{st['received']}",
                    'mean': err.mean(), 'max': err.max(), 'sim3_mean': al.mean(),
                    'reproj': st['mean_reprojection_px'], 'time_s': dt})
    return out


def _overrides(items) -> dict:
    """Parse FIELD=VALUE strings into typed MapperConfig values."""
    try:
        return cfgmod.parse_overrides(items, {'mapping': MapperConfig})['mapping']
    except cfgmod.ConfigError as e:
        raise SystemExit(f'--set: {e}') from None


def world_tables(worlds, features: str, gps_noise_m: Optional[float], items, out_root: Path):
    """Full system and Variant A on each dataset through ``cvdsfm compare`` (prints tables)."""
    from cvdsfm_ros.cli import main as cli_main
    settings = []
    for item in items:  # bench --set takes bare MapperConfig fields; compare wants sections
        key = item.partition('=')[0]
        settings += ['--set', item if '.' in key else 'mapping.' + item]
    for world in worlds:
        out = out_root / Path(world).name
        argv = ['compare', str(world), '--out', str(out), '--methods', 'cvdsfm', 'gps_priors',
                'variant_a', '--features', features, '--no-progress'] + settings
        if gps_noise_m is not None:
            argv += ['--gps-from-truth', '--gps-noise', str(gps_noise_m), '--seed', '0']
        print(f'\n## {world}: full system, GPS priors only, Variant A (cvdsfm compare)',
              flush=True)
        rc = cli_main(argv)
        if rc:
            raise SystemExit(f'cvdsfm compare failed on {world} (exit {rc})')


def main(argv=None) -> int:
    """Run the benchmark and print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--sizes', type=int, nargs='+', default=[50, 200, 500])
    ap.add_argument('--points', type=int, default=0,
                    help='3D points of the timing world (default: 25 per image)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--set', action='append', default=[], metavar='FIELD=VALUE',
                    help='override a MapperConfig field (repeatable)')
    ap.add_argument('--world', type=Path, action='append', default=[], metavar='DATASET',
                    help='also run both systems on this synthetic world or real set (repeatable)')
    ap.add_argument('--features', default='sift+nn', help='feature preset of the --world runs')
    ap.add_argument('--gps-noise', type=float, default=None, metavar='SIGMA_M',
                    help='--world GPS input: the ground truth + this noise (real sets)')
    ap.add_argument('--out', type=Path, default=None,
                    help='folder for the --world outputs (default: a new temporary folder)')
    ap.add_argument('--skip-synthetic', action='store_true',
                    help='only the --world tables (no accuracy / timing on correspondences)')
    args = ap.parse_args(argv)
    overrides = _overrides(args.set)
    if args.world:
        out_root = args.out or Path(tempfile.mkdtemp(prefix='cvdsfm_bench_'))
        world_tables(args.world, args.features, args.gps_noise, args.set, out_root)
        print(f'\n--world outputs (poses, reports, plots) in {out_root}', flush=True)
    if args.skip_synthetic:
        return 0
    print('## Accuracy (40 images: 30 ground + 10 aerial, priors 1 m / 2 deg)')
    print('| system | registered | mean err m | max err m | err after Sim(3) to GT m '
          '| reproj px | time s |')
    print('|---|---|---|---|---|---|---|', flush=True)
    for r in accuracy(args.seed, overrides):
        print(f"| {r['name']} | {r['registered']} | {r['mean']:.3f} | {r['max']:.3f} | "
              f"{r['sim3_mean']:.3f} | {r['reproj']:.3f} | {r['time_s']:.1f} |", flush=True)
    n_points = args.points or 25 * max(args.sizes)
    print(f'\n## Per-image update time vs one batch LM ({n_points} points)')
    print('| registered | window (last images) | step() mean ms | median ms | max ms '
          '| global updates in window | batch LM s (iters) | factors | landmarks | mean err m |')
    print('|---|---|---|---|---|---|---|---|---|---|', flush=True)
    timing(args.sizes, n_points, args.seed, overrides)
    return 0


if __name__ == '__main__':
    sys.exit(main())
