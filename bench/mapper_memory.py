"""Memory of the core Mapper on a place revisited again and again (the soak run, without ROS).

A small synthetic world (test/test_mapping.make_problem: ground cameras on an arc, drones above)
is fed pass after pass with new image ids, as ``bench/soak.py`` loops the tiny world's bag with
shifted stamps: each copy of a frame is matched, like the feature_matcher's pair selection by
GPS distance, with its earlier copies first (the same image: every keypoint matches) and then
with its neighbours of the earlier passes, ``--k-max`` pairs in all. The mapper is driven as the
node drives it: ``--steps-per-image`` calls of step() per image (the node steps every 0.2 s),
poses() after every step, status() every 5 steps (the status timer and /diagnostics at 1 s) and
landmarks() every 10 (the point cloud at 2 s).

Every ``--every`` images a row gives the map's counts, the resident memory (VmRSS), its peak
since the last row (VmHWM: the transient work of the steps on top), the resident memory after
malloc_trim (what the allocator keeps, but holds free, is left out), the
Python heap (tracemalloc, with ``--tracemalloc``: slower), the bytes iSAM2's Bayes tree holds in
its landmark cliques, sum over landmarks of (6 k + 1)^2 x 8 with k the poses observing it (the
dense Cholesky factor each landmark's elimination leaves on its poses: 0.5 % off the measured
figure), and the growth per image since the last row::

    python bench/mapper_memory.py                    # 200 images, ~2-3 min on 2 shared cores
    python bench/mapper_memory.py --images 300 --every 100 --tracemalloc
    python bench/mapper_memory.py --set joint_marginals_max_poses=0

A place seen again on every pass gives every landmark one more observation per pass: k, and the
memory each new image costs, grow with the number of passes, so the total grows quadratically.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import gc
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / 'test')]

from cvdsfm_ros.core import config as cfgmod  # noqa: E402
from cvdsfm_ros.core.mapping import Mapper, MapperConfig  # noqa: E402
from test_mapping import make_problem  # noqa: E402

MB = 1024.0 * 1024.0


def rss_mb() -> float:
    """Return this process's VmRSS in MiB (NaN where /proc is missing)."""
    try:
        with open('/proc/self/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float('nan')


def peak_rss_mb(reset: bool = False) -> float:
    """Return VmHWM (peak RSS) in MiB; ``reset`` restarts it from the current RSS (Linux)."""
    peak = float('nan')
    try:
        with open('/proc/self/status') as f:
            for line in f:
                if line.startswith('VmHWM:'):
                    peak = int(line.split()[1]) / 1024.0
        if reset:
            with open('/proc/self/clear_refs', 'w') as f:
                f.write('5')
    except OSError:
        pass
    return peak


def trimmed_rss_mb() -> float:
    """Return VmRSS after a garbage collection and glibc's malloc_trim (plain RSS elsewhere)."""
    gc.collect()
    try:
        ctypes.CDLL('libc.so.6').malloc_trim(0)
    except (OSError, AttributeError):
        pass
    return rss_mb()


def isam2_landmark_bytes(m: Mapper) -> int:
    """Bytes of the dense factors iSAM2 caches per landmark clique: sum (6 k + 1)^2 x 8."""
    k = np.array([len(v) for v in m.landmarks_table().values()], dtype=np.int64)
    return int(((6 * k + 1) ** 2 * 8).sum())


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--images', type=int, default=200, help='images fed in all (default 200)')
    p.add_argument('--every', type=int, default=50, help='images per row (default 50)')
    p.add_argument('--ground', type=int, default=10, help='ground frames per pass (default 10)')
    p.add_argument('--aerial', type=int, default=10, help='aerial frames per pass (default 10)')
    p.add_argument('--points', type=int, default=800, help='world points (default 800)')
    p.add_argument('--k-max', type=int, default=10, help='pairs matched per image (default 10)')
    p.add_argument('--steps-per-image', type=int, default=3,
                   help='step() calls per image (default 3: 1.7 images/s at 5 Hz, the soak)')
    p.add_argument('--seed', type=int, default=0, help='world seed (default 0)')
    p.add_argument('--tracemalloc', action='store_true', help='also the Python heap (slower)')
    p.add_argument('--set', action='append', default=[], metavar='FIELD=VALUE',
                   help='override a MapperConfig field (repeatable)')
    return p.parse_args(argv)


def revisit_stream(prob, n_images: int, k_max: int):
    """Yield (image, prior, [(earlier id, new id, indices, inliers)]) pass after pass.

    Copy ``c`` of frame ``i`` is matched with the earlier copies of ``i`` (newest first, every
    keypoint) and then of its neighbours (the frame pair's matches), ``k_max`` pairs at most.
    """
    n = len(prob.images)
    pair: Dict[Tuple[int, int], Tuple[np.ndarray, np.ndarray]] = {}
    for a, b, idx, mask in prob.matches:
        pair[(a, b)] = (idx, mask)
        pair[(b, a)] = (idx[:, ::-1], mask)
    by_frame: Dict[int, List[int]] = {}  # frame -> [(shared matches, neighbour frame)]
    for (a, b), (idx, mask) in pair.items():
        by_frame.setdefault(b, []).append((int(mask.sum()), a))
    seen: List[Tuple[str, int]] = []  # (image id, frame), oldest first
    for c in range(n_images):
        loop, i = divmod(c, n)
        src = prob.images[i]
        iid = f'{src.vehicle}/{loop}/{i}'
        img = dataclasses.replace(src, image_id=iid, stamp_ns=src.stamp_ns + loop * 10**10,
                                  keypoints=np.array(src.keypoints))
        prior = dataclasses.replace(prob.priors[i], image_id=iid,
                                    covariance=np.array(prob.priors[i].covariance))
        same = [(sid, f) for sid, f in reversed(seen) if f == i]
        near = {f for _, f in sorted(by_frame.get(i, []), reverse=True)}
        others = [(sid, f) for sid, f in reversed(seen) if f != i and f in near]
        matches = []
        for sid, f in (same + others)[:k_max]:
            if f == i:
                q = np.arange(len(src.keypoints))
                matches.append((sid, iid, np.stack([q, q], 1), np.ones(len(q), bool)))
            else:  # pair (f, i): indices oriented earlier -> new
                idx, mask = pair[(f, i)]
                matches.append((sid, iid, idx, mask))
        seen.append((iid, i))
        yield img, prior, matches


def main(argv: Optional[List[str]] = None) -> int:
    """Run the stream, print one row per ``--every`` images."""
    args = parse_args(argv)
    try:
        overrides = cfgmod.parse_overrides(args.set, {'mapping': MapperConfig})['mapping']
    except cfgmod.ConfigError as e:
        raise SystemExit(f'--set: {e}') from None
    cfg = cfgmod.from_dict(MapperConfig, overrides)
    prob = make_problem(n_ground=args.ground, n_aerial=args.aerial, n_points=args.points,
                        seed=args.seed)
    m = Mapper(cfg)
    print(f'# {len(prob.images)} frames per pass, '
          f'{np.mean([len(i.keypoints) for i in prob.images]):.0f} keypoints per image, '
          f'{args.steps_per_image} steps per image; MiB', flush=True)
    print('| images | registered | localized | prior-only | waiting | landmarks | obs/landmark '
          '| factors | RSS | peak RSS | RSS trimmed | Python heap | iSAM2 landmark cliques '
          '| RSS trimmed per image (KiB) | s |')
    print('|' + '---|' * 15)
    if args.tracemalloc:
        tracemalloc.start(1)
    last_rss, last_n = trimmed_rss_mb(), 0
    peak_rss_mb(reset=True)
    t0 = time.perf_counter()
    steps = 0
    for n, (img, prior, matches) in enumerate(revisit_stream(prob, args.images, args.k_max), 1):
        m.add_image(img)
        m.add_prior(prior)
        for a, b, idx, mask in matches:
            m.add_matches(a, b, idx, mask)
        for _ in range(args.steps_per_image):
            m.step()
            m.poses()
            steps += 1
            if steps % 5 == 0:
                m.status()
                m.status()
            if steps % 10 == 0:
                m.landmarks()
        if n % args.every == 0 or n == args.images:
            st = m.status()
            k = [len(v) for v in m.landmarks_table().values()]
            rss = rss_mb()
            peak = peak_rss_mb()
            trimmed = trimmed_rss_mb()
            peak_rss_mb(reset=True)
            heap = f'{tracemalloc.get_traced_memory()[0] / MB:.1f}' if args.tracemalloc else '-'
            per = (trimmed - last_rss) * 1024.0 / max(n - last_n, 1)
            print(f"| {n} | {st['registered']} | {st['localized']} | {st['prior_only']} | "
                  f"{st['waiting']} | {st['landmarks']} | {np.mean(k) if k else 0:.1f} | "
                  f"{len(m.graph.specs)} | "
                  f'{rss:.0f} | {peak:.0f} | {trimmed:.0f} | {heap} | '
                  f'{isam2_landmark_bytes(m) / MB:.1f} | {per:.0f} | '
                  f'{time.perf_counter() - t0:.0f} |', flush=True)
            last_rss, last_n = trimmed, n
    return 0


if __name__ == '__main__':
    sys.exit(main())
