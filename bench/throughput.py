"""Benchmark the mapper's sustained throughput as the map grows, and where its time goes.

The same synthetic correspondences as ``bench/mapper.py`` (no rendering, no ROS): ground
cameras 2.5 m apart along a loop, drones over it (one in five images), 25 points per image,
0.5 px noise, priors 1 m / 2 deg. Images arrive one by one, each followed by one
:meth:`Mapper.step` (what the mapper node does under a steady stream); per window of
``--window`` images it prints the mean step() time, the images per second that rate
sustains, and the share of that time in registration (PnP, triangulation, local refinement),
global updates (iSAM2 and the check of every observation after it), the pass over all pose
marginals, the pose output (what moved, their covariances) and the idle steps' relinearization
(each phase without the others inside it; the rest is bookkeeping), and the mean position
error of the registered images against the truth; then the map size at
which the step time passes ``1 / --arrival-hz``.

    python bench/throughput.py                       # to 1000 images (~15 min on 2 cores)
    python bench/throughput.py --images 300 --window 50
    python bench/throughput.py --set joint_marginals_growth=0   # a marginal pass per update
    python bench/throughput.py --plot curve.png      # also the curve as a plot

One BLAS thread (as in the nodes) unless OPENBLAS_NUM_THREADS says otherwise.
"""

from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable, Dict, List  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / 'test')]

from cvdsfm_ros.core import config as cfgmod  # noqa: E402
from cvdsfm_ros.core.mapping import Mapper, MapperConfig  # noqa: E402
from cvdsfm_ros.core.mapping import covariance, registration, updates  # noqa: E402
from cvdsfm_ros.core.mapping.graph import Graph  # noqa: E402
from test_mapping import make_problem, position_errors  # noqa: E402

PHASES = ('registration', 'global updates', 'marginal pass', 'pose output', 'idle settle')


def _timed(owner, name: str, phase: str, spent: Dict[str, float], stack: List[list]) -> None:
    """Wrap ``owner.name``: its time, less that of timed calls inside it, adds to its phase."""
    inner: Callable = getattr(owner, name)

    def wrapper(*args, **kwargs):
        stack.append([phase, 0.0])
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            dt = time.perf_counter() - t0
            _, nested = stack.pop()
            if not any(p == phase for p, _ in stack):  # recursion counts once
                spent[phase] += dt - nested
                if stack:
                    stack[-1][1] += dt
    setattr(owner, name, wrapper)


def instrument() -> Dict[str, float]:
    """Time the mapper's phases, each without the timed phases inside it."""
    spent: Dict[str, float] = defaultdict(float)
    stack: List[list] = []
    _timed(registration, 'register_next', 'registration', spent, stack)
    _timed(updates, 'flush', 'global updates', spent, stack)
    _timed(covariance.CovarianceCache, '_dense_marginals', 'marginal pass', spent, stack)
    _timed(Mapper, '_changed_poses', 'pose output', spent, stack)
    _timed(Graph, 'settle', 'idle settle', spent, stack)
    return spent


def run(n_images: int, window: int, seed: int, overrides: dict) -> List[dict]:
    """Feed a growing problem image by image; one row per ``window`` registered images."""
    n_aerial = max(n_images // 5, 1)
    n_ground = n_images - n_aerial
    radius = max(30.0, 2.5 * n_ground / (2 * np.pi) * 0.8)
    prob = make_problem(n_ground=n_ground, n_aerial=n_aerial, n_points=25 * n_images,
                        seed=seed, radius_m=radius, max_pairs_per_image=8)
    by_new: Dict[int, list] = {}
    for a, b, idx, mask in prob.matches:
        by_new.setdefault(max(a, b), []).append((a, b, idx, mask))
    m = Mapper(cfgmod.from_dict(MapperConfig, overrides))
    spent = instrument()
    rows: List[dict] = []
    t_win, n_win, start, mark = 0.0, 0, dict(spent), window
    for im in prob.images:
        m.add_image(im)
        m.add_prior(prob.priors[im.image_id])
        for a, b, idx, mask in by_new.get(im.image_id, []):
            m.add_matches(a, b, idx, mask)
        t0 = time.perf_counter()
        m.step()
        t_win += time.perf_counter() - t0
        n_win += 1
        st = m.status()
        if st['registered'] >= mark or im is prob.images[-1]:
            row = {'registered': st['registered'], 'received': st['received'], 'steps': n_win,
                   'step_s': t_win / n_win, 'images_per_s': n_win / t_win,
                   'global_updates': st['global_updates'],
                   'passes': getattr(m.state.covs, 'num_dense_passes', -1),
                   'mean_err_m': float(np.mean(list(position_errors(m, prob).values())))}
            for p in PHASES:
                row[p] = (spent[p] - start.get(p, 0.0)) / t_win
            rows.append(row)
            print(f"| {row['registered']} | {row['received']} | {1e3 * row['step_s']:.0f} | "
                  f"{row['images_per_s']:.2f} | " +
                  ' | '.join(f'{100 * row[p]:.0f}%' for p in PHASES) +
                  f" | {row['global_updates']} | {row['passes']} | {row['mean_err_m']:.3f} |",
                  flush=True)
            t_win, n_win, start = 0.0, 0, dict(spent)
            mark = st['registered'] + window
    return rows


def plot(rows: List[dict], arrival_hz: float, path: Path) -> None:
    """Seconds per image against images in the map, with the arrival rate's budget."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    if len(rows) > 1 and rows[-1]['steps'] < rows[0]['steps'] / 2:
        rows = rows[:-1]  # a short last window (the stream's tail)
    x = [r['registered'] for r in rows]
    fig, ax = plt.subplots(figsize=(9, 4))
    bottom = np.zeros(len(rows))
    for p in PHASES:
        v = np.array([r[p] * r['step_s'] for r in rows])
        ax.bar(x, v, bottom=bottom, width=0.6 * (x[1] - x[0] if len(x) > 1 else 50), label=p)
        bottom += v
    ax.plot(x, [r['step_s'] for r in rows], 'k.-', label='step() mean')
    ax.axhline(1.0 / arrival_hz, color='r', ls='--', label=f'{arrival_hz:g} images/s budget')
    ax.set_xlabel('images registered in the map')
    ax.set_ylabel('seconds per image')
    ax.legend(fontsize=8, loc='upper left', bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f'plot: {path}')


def main(argv=None) -> int:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--images', type=int, default=1000, help='images fed (about 97%% register)')
    ap.add_argument('--window', type=int, default=100, help='registered images per row')
    ap.add_argument('--arrival-hz', type=float, default=4.0,
                    help='arrival rate to compare with (4 vehicles at 1 Hz)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--set', action='append', default=[], metavar='FIELD=VALUE',
                    help='override a MapperConfig field (repeatable)')
    ap.add_argument('--plot', type=Path, default=None, help='write the curve to this PNG')
    args = ap.parse_args(argv)
    try:
        overrides = cfgmod.parse_overrides(args.set, {'mapping': MapperConfig})['mapping']
    except cfgmod.ConfigError as e:
        raise SystemExit(f'--set: {e}') from None
    print(f'## Mapper throughput: {args.images} images fed, a row per {args.window} '
          'registered (step() mean over the window; shares of that time)')
    print('| registered | received | step() mean ms | images/s | ' + ' | '.join(PHASES) +
          ' | global updates | marginal passes | mean position error m |')
    print('|---|---|---|---|' + '---|' * len(PHASES) + '---|---|---|', flush=True)
    rows = run(args.images, args.window, args.seed, overrides)
    slow = [r for r in rows if r['step_s'] > 1.0 / args.arrival_hz]
    if slow:
        print(f"\nstep() passes 1/{args.arrival_hz:g} s in the window ending at "
              f"{slow[0]['registered']} images")
    else:
        print(f'\nstep() stays under 1/{args.arrival_hz:g} s up to '
              f"{rows[-1]['registered']} images")
    if args.plot:
        plot(rows, args.arrival_hz, args.plot)
    return 0


if __name__ == '__main__':
    sys.exit(main())
