#!/usr/bin/env python3
"""Correct matches per kind pair (ground-ground, ground-aerial, aerial-aerial) on a real set.

On a set with exact poses (``poses.json`` entries whose ``pose_source`` says "exact", e.g.
brighton_multialt_dev's rendered ground and low-drone views) it picks image pairs whose
cameras look at common ground (camera centres within ``--max-distance`` m and the points 10 m
ahead of each on the ground within that distance too), matches them with each feature preset
and counts the matches consistent with the true two-view geometry: symmetric epipolar
distance under ``--px`` pixels with the true fundamental matrix. (An epipolar check cannot
catch a match that slides along its epipolar line, so this is an upper bound on the correct
matches; pairs with wide baselines make such slips rare.)

    python bench/matches_by_kind.py DATA/brighton_multialt_dev --presets sift+nn disk+lightglue
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cvdsfm_ros.core.dataset_io import load_dataset  # noqa: E402
from cvdsfm_ros.core.features import FeatureConfig, get_pipeline  # noqa: E402


def _fundamental(fa, fb) -> np.ndarray:
    """Return the true F with x_b^T F x_a = 0 from two frames' T_map_cam and intrinsics."""
    Ta, Tb = fa.T_map_cam, fb.T_map_cam  # noqa: N806
    R = Tb[:3, :3].T @ Ta[:3, :3]  # noqa: N806  cam a -> cam b
    t = Tb[:3, :3].T @ (Ta[:3, 3] - Tb[:3, 3])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ka, Kb = fa.intrinsics.K, fb.intrinsics.K  # noqa: N806
    return np.linalg.inv(Kb).T @ tx @ R @ np.linalg.inv(Ka)


def _epipolar_px(F, pa, pb) -> np.ndarray:  # noqa: N803
    """Symmetric point-to-epipolar-line distance of matched points, pixels."""
    ha = np.column_stack([pa, np.ones(len(pa))])
    hb = np.column_stack([pb, np.ones(len(pb))])
    la, lb = ha @ F.T, hb @ F  # lines in b, lines in a
    d_b = np.abs((la * hb).sum(1)) / np.hypot(la[:, 0], la[:, 1])
    d_a = np.abs((lb * ha).sum(1)) / np.hypot(lb[:, 0], lb[:, 1])
    return np.maximum(d_a, d_b)


def _ahead(f, dist_m: float = 10.0) -> np.ndarray:
    z = f.T_map_cam[:3, 2]
    h = np.array([z[0], z[1]])
    n = np.linalg.norm(h)
    return f.T_map_cam[:2, 3] + (dist_m * h / n if n > 0.2 else 0.0)


def select_pairs(frames, max_distance_m: float, per_kind: int, rng) -> dict:
    """Pairs per kind pair whose cameras and look-ahead points lie close."""
    out = {'ground-ground': [], 'ground-aerial': [], 'aerial-aerial': []}
    for a, b in itertools.combinations(frames, 2):
        key = '-'.join(sorted([a.kind, b.kind], key=lambda k: k != 'ground'))
        if np.linalg.norm(a.T_map_cam[:2, 3] - b.T_map_cam[:2, 3]) > max_distance_m:
            continue
        if np.linalg.norm(_ahead(a) - _ahead(b)) > max_distance_m:
            continue
        out[key].append((a, b))
    for k, v in out.items():
        if len(v) > per_kind:
            idx = rng.choice(len(v), per_kind, replace=False)
            out[k] = [v[i] for i in sorted(idx)]
    return out


def main(argv=None) -> int:
    """Print the correct-match table of each preset."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('dataset', type=Path)
    ap.add_argument('--presets', nargs='+', default=['sift+nn', 'disk+lightglue'])
    ap.add_argument('--pairs', type=int, default=20, help='pairs per kind pair (random)')
    ap.add_argument('--max-distance', type=float, default=25.0, metavar='M')
    ap.add_argument('--px', type=float, default=3.0, help='epipolar threshold, pixels')
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args(argv)
    ds = load_dataset(args.dataset)
    frames = [f for f in ds.frames if f.T_map_cam is not None and f.intrinsics is not None]
    if len(frames) < 2:
        print(f'{args.dataset}: fewer than two images with exact poses', file=sys.stderr)
        return 2
    pairs = select_pairs(frames, args.max_distance, args.pairs, np.random.default_rng(args.seed))
    needed = sorted({f.name for v in pairs.values() for p in v for f in p})
    print(f'{ds.name}: {len(frames)} images with exact poses; pairs: '
          + ', '.join(f'{k} {len(v)}' for k, v in pairs.items()), file=sys.stderr)
    rows = []
    for preset in args.presets:
        pipe = get_pipeline(preset, FeatureConfig())
        t0 = time.perf_counter()
        feats = {}
        for i, name in enumerate(needed):
            f = next(x for x in frames if x.name == name)
            img = cv2.imread(str(ds.image_path(f)), cv2.IMREAD_COLOR)[..., ::-1].copy()
            feats[name] = pipe.extract(img)
            print(f'\r{preset}: features {i + 1}/{len(needed)}', end='', file=sys.stderr)
        print(f' ({time.perf_counter() - t0:.0f} s)', file=sys.stderr)
        for key, plist in pairs.items():
            correct, total = [], []
            for a, b in plist:
                m = pipe.match(feats[a.name], feats[b.name])
                if len(m.indices) == 0:
                    correct.append(0)
                    total.append(0)
                    continue
                pa = feats[a.name].keypoints[m.indices[:, 0]]
                pb = feats[b.name].keypoints[m.indices[:, 1]]
                d = _epipolar_px(_fundamental(a, b), pa, pb)
                correct.append(int((d < args.px).sum()))
                total.append(len(d))
            if plist:
                rows.append((preset, key, len(plist), float(np.median(correct)),
                             float(np.percentile(correct, 90)), float(np.median(total)),
                             float(np.mean(np.array(correct) >= 15))))
    print('\n| preset | kind pair | pairs | correct matches median / p90 | matches median '
          '| pairs with >= 15 correct |\n|---|---|---:|---:|---:|---:|')
    for preset, key, n, med, p90, tot, share in rows:
        print(f'| {preset} | {key} | {n} | {med:.0f} / {p90:.0f} | {tot:.0f} | '
              f'{100 * share:.0f}% |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
