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

``--ground-plane GSD_M ...`` adds the ground-plane method (core.features.ground_plane) on the
same pairs: each image is rectified onto the ground at that GSD with its tilt (pitch, roll)
and height above ground (the truth plus ``--gp-noise TILT_DEG:HEIGHT_M`` Gaussian noise, one
draw per image), features of ``--gp-preset`` are matched on the rectified views, verified with
a 2-D similarity and mapped back to original pixels; its rows count the correct RANSAC inliers.
Heights come from the set's gt_gps.csv (``xmp_RelativeAltitude``) or the frame's altitude.

    python bench/matches_by_kind.py DATA/brighton_multialt_dev --presets sift+nn
        --ground-plane 0.03 0.05 0.08 --gp-noise 0:0 1:0.2      (one command line)
"""

from __future__ import annotations

import argparse
import csv
import itertools
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cvdsfm_ros.core.dataset_io import load_dataset  # noqa: E402
from cvdsfm_ros.core.features import FeatureConfig, get_pipeline  # noqa: E402
from cvdsfm_ros.core.features import ground_plane as gp  # noqa: E402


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


def _heights(ds, frames) -> dict:
    """Camera height above the ground per image name: gt_gps.csv, else the frame's altitude."""
    out = {f.name: f.altitude_agl_m for f in frames if f.altitude_agl_m}
    path = Path(ds.root) / 'gt_gps.csv'
    if path.exists():
        with open(path, newline='') as fh:
            for r in csv.DictReader(line for line in fh if not line.startswith('#')):
                try:
                    out[r['image']] = float(r['xmp_RelativeAltitude'])
                except (KeyError, TypeError, ValueError):
                    pass
    return out


def _load_rgb(ds, f) -> np.ndarray:
    return cv2.imread(str(ds.image_path(f)), cv2.IMREAD_COLOR)[..., ::-1].copy()


def _row(name, key, correct, total, times) -> tuple:
    prec = [c / t for c, t in zip(correct, total) if t > 0]
    return (name, key, len(correct), float(np.median(correct)),
            float(np.percentile(correct, 90)), float(np.median(total)),
            float(np.mean(np.array(correct) >= 15)),
            float(np.median(prec)) if prec else float('nan'), float(np.mean(times)))


def ground_plane_rows(ds, frames, pairs, args) -> list:
    """Rows of the ground-plane method for every (GSD, noise) asked for."""
    heights = _heights(ds, frames)
    pipe = get_pipeline(args.gp_preset, FeatureConfig(max_image_size_px=0,
                                                      max_keypoints=args.gp_keypoints))
    needed = sorted({f.name for v in pairs.values() for p in v for f in p})
    by_name = {f.name: f for f in frames}
    images = {n: _load_rgb(ds, by_name[n]) for n in needed}
    rows = []
    for noise in args.gp_noise:
        tilt_deg, height_m = (float(x) for x in noise.split(':'))
        rng = np.random.default_rng(args.seed + 1)
        cams = {}
        for n in needed:
            f = by_name[n]
            pitch, roll = gp.tilt_of_rotation(f.T_map_cam[:3, :3])
            dp, dr = np.radians(tilt_deg) * rng.standard_normal(2)
            h = heights.get(n)
            dh = height_m * rng.standard_normal()
            if h is not None:
                cams[n] = gp.GroundCamera(f.intrinsics.K, pitch + dp, roll + dr,
                                          max(0.1, h + dh))
        for gsd in args.ground_plane:
            label = (f'ground-plane {args.gp_preset} {100 * gsd:g} cm/px, noise '
                     f'{tilt_deg:g} deg / {height_m:g} m'
                     + (f', {args.gp_rotations} turns' if args.gp_rotations > 1 else ''))
            rects, feats, t_ext = {}, {}, {}
            for n in needed:
                if n not in cams:
                    continue
                rng_m = args.gp_range_ground if by_name[n].kind == 'ground' else \
                    args.gp_range_aerial
                t0 = time.perf_counter()
                try:
                    rects[n] = gp.rectify(images[n], cams[n], gsd, tuple(rng_m))
                except ValueError as e:
                    print(f'{n}: {e}', file=sys.stderr)
                    continue
                rects[n] = [gp.rotate_rectified(rects[n], k) for k in range(args.gp_rotations)]
                feats[n] = [gp.extract_rectified(pipe, r) for r in rects[n]]
                t_ext[n] = time.perf_counter() - t0
            print(f'{label}: {len(feats)} images rectified, '
                  f'{np.mean(list(t_ext.values())):.2f} s/image', file=sys.stderr)
            for key, plist in pairs.items():
                correct, total, times = [], [], []
                for a, b in plist:
                    if a.name not in feats or b.name not in feats:
                        correct.append(0)
                        total.append(0)
                        times.append(0.0)
                        continue
                    t0 = time.perf_counter()
                    m = max((gp.match_rectified(pipe, feats[a.name][0], rects[a.name][0], fb, rb,
                                                ransac_px=args.gp_ransac_px)
                             for fb, rb in zip(feats[b.name], rects[b.name])),
                            key=lambda x: int(x.inliers.sum()))
                    times.append(time.perf_counter() - t0 + t_ext[a.name] + t_ext[b.name])
                    d = _epipolar_px(_fundamental(a, b), m.pts_a[m.inliers], m.pts_b[m.inliers])
                    correct.append(int((d < args.px).sum()))
                    total.append(int(m.inliers.sum()))
                if plist:
                    rows.append(_row(label, key, correct, total, times))
    return rows


def main(argv=None) -> int:
    """Print the correct-match table of each preset."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('dataset', type=Path)
    ap.add_argument('--presets', nargs='+', default=['sift+nn', 'disk+lightglue'])
    ap.add_argument('--pairs', type=int, default=20, help='pairs per kind pair (random)')
    ap.add_argument('--max-distance', type=float, default=25.0, metavar='M')
    ap.add_argument('--px', type=float, default=3.0, help='epipolar threshold, pixels')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--ground-plane', type=float, nargs='*', default=[], metavar='GSD_M',
                    help='also measure the ground-plane method at these GSDs (m/px)')
    ap.add_argument('--gp-preset', default='sift+nn', help='features of the rectified views')
    ap.add_argument('--gp-keypoints', type=int, default=4096)
    ap.add_argument('--gp-noise', nargs='+', default=['0:0'], metavar='TILT_DEG:HEIGHT_M',
                    help='Gaussian noise (sigma) on pitch and roll, and on the height')
    ap.add_argument('--gp-range-ground', type=float, nargs=2, default=[2.0, 15.0],
                    metavar=('NEAR', 'FAR'), help='ground range of ground cameras, m')
    ap.add_argument('--gp-range-aerial', type=float, nargs=2, default=[0.0, 30.0],
                    metavar=('NEAR', 'FAR'), help='ground range of aerial cameras, m')
    ap.add_argument('--gp-rotations', type=int, default=1, choices=(1, 2, 4),
                    help='match against this many quarter turns of the second view (for '
                    'features that are not rotation invariant, e.g. 4 with disk+lightglue)')
    ap.add_argument('--kinds', nargs='+', default=None, metavar='KIND_PAIR',
                    help='only these kind pairs (ground-ground ground-aerial aerial-aerial)')
    ap.add_argument('--gp-ransac-px', type=float, default=4.0,
                    help='2-D similarity RANSAC threshold, rectified pixels')
    args = ap.parse_args(argv)
    ds = load_dataset(args.dataset)
    frames = [f for f in ds.frames if f.T_map_cam is not None and f.intrinsics is not None]
    if len(frames) < 2:
        print(f'{args.dataset}: fewer than two images with exact poses', file=sys.stderr)
        return 2
    pairs = select_pairs(frames, args.max_distance, args.pairs, np.random.default_rng(args.seed))
    if args.kinds:
        pairs = {k: v for k, v in pairs.items() if k in args.kinds}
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
        t_img = (time.perf_counter() - t0) / max(len(needed), 1)
        for key, plist in pairs.items():
            correct, total, times = [], [], []
            for a, b in plist:
                t1 = time.perf_counter()
                m = pipe.match(feats[a.name], feats[b.name])
                times.append(time.perf_counter() - t1 + 2 * t_img)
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
                rows.append(_row(preset, key, correct, total, times))
    if args.ground_plane:
        rows += ground_plane_rows(ds, frames, pairs, args)
    print('\n| preset | kind pair | pairs | correct matches median / p90 | matches median '
          '| pairs with >= 15 correct | correct share median | s / pair |\n'
          '|---|---|---:|---:|---:|---:|---:|---:|')
    for preset, key, n, med, p90, tot, share, prec, sec in rows:
        print(f'| {preset} | {key} | {n} | {med:.0f} / {p90:.0f} | {tot:.0f} | '
              f'{100 * share:.0f}% | {prec:.2f} | {sec:.2f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
