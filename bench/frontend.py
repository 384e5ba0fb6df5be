"""Benchmark the feature front end: speed per preset and size, and match quality.

Prints a Markdown table. Speed: median of ``--runs`` runs of one extraction (per image) and one
match (per pair) on real images of ../shared/data. Quality: verified inliers on real
overlapping pairs (consecutive Brighton drone images, consecutive Lund ground photos), and the
share of tentative matches within 2 px of the true position on synthetic pairs made by warping
a real image with a known homography. With ``--world`` (a ``cvdsfm synth`` folder), also
ground-to-aerial pairs: the share of matches within 2 px of the true epipolar line.

Usage: python bench/frontend.py [--threads 2] [--runs 3] [--world WORLD]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import cv2
import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout
from cvdsfm_ros.core.features import PRESETS, FeatureConfig, WeightsError, get_pipeline  # noqa: E402,E501
from cvdsfm_ros.core.features.imageio import read_image  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
WITHIN_PX = 2.0


def median_time(fn, runs: int) -> Tuple[float, object]:
    """Median wall time of ``fn()`` over ``runs`` calls, after one warm-up call."""
    out = fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def homography_pair(image: np.ndarray, seed: int) -> Tuple[np.ndarray, np.ndarray]:
    """Warp ``image`` by a random rotation (10-30 deg), scale and perspective."""
    rng = np.random.default_rng(seed)
    h, w = image.shape[:2]
    c = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    a = np.radians(rng.uniform(10, 30)) * rng.choice([-1, 1])
    s = rng.uniform(0.8, 1.0)
    p = rng.uniform(-2e-4, 2e-4, 2) * 1000 / max(h, w)
    A = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0],
                  [p[0], p[1], 1.0]])
    H = np.linalg.inv(c) @ A @ c
    return cv2.warpPerspective(image, H, (w, h)), H


def sampson_px(pa: np.ndarray, pb: np.ndarray, F: np.ndarray) -> np.ndarray:  # noqa: N803
    """Sampson distance (px) of correspondences to fundamental matrix ``F`` (b^T F a = 0)."""
    ha, hb = np.c_[pa, np.ones(len(pa))], np.c_[pb, np.ones(len(pb))]
    fa, fb = ha @ F.T, hb @ F
    num = np.sum(hb * fa, axis=1) ** 2
    den = fa[:, 0] ** 2 + fa[:, 1] ** 2 + fb[:, 0] ** 2 + fb[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def fundamental_from_poses(fr_a, fr_b) -> np.ndarray:
    """F mapping pixels of a to epipolar lines in b from ground-truth T_map_cam."""
    T_ab = np.linalg.inv(fr_b.T_map_cam) @ fr_a.T_map_cam  # a -> b camera
    R, t = T_ab[:3, :3], T_ab[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ka, Kb = fr_a.intrinsics.K, fr_b.intrinsics.K
    return np.linalg.inv(Kb).T @ tx @ R @ np.linalg.inv(Ka)


def ground_points(fr, height_m: float, step_px: int = 16) -> np.ndarray:
    """Points of the plane u = ``height_m`` seen by a camera (a grid of its pixels cast)."""
    K, T = fr.intrinsics.K, fr.T_map_cam
    w, h = fr.intrinsics.width_px, fr.intrinsics.height_px
    u, v = np.meshgrid(np.arange(0, w, step_px), np.arange(0, h, step_px))
    rays = np.c_[u.ravel(), v.ravel(), np.ones(u.size)] @ np.linalg.inv(K).T @ T[:3, :3].T
    ok = rays[:, 2] < -1e-6
    t = (height_m - T[2, 3]) / rays[ok, 2]
    return T[:3, 3] + rays[ok] * t[:, None]


def visible_share(fr, pts: np.ndarray) -> float:
    """Share of map points in front of camera ``fr`` and inside its image."""
    if len(pts) == 0:
        return 0.0
    T_cam_map = np.linalg.inv(fr.T_map_cam)
    pc = pts @ T_cam_map[:3, :3].T + T_cam_map[:3, 3]
    front = pc[:, 2] > 0.1
    x = pc[front] @ fr.intrinsics.K.T
    x = x[:, :2] / x[:, 2:]
    w, h = fr.intrinsics.width_px, fr.intrinsics.height_px
    inside = (x[:, 0] >= 0) & (x[:, 0] < w) & (x[:, 1] >= 0) & (x[:, 1] < h)
    return float(inside.sum()) / len(pts)


def world_pairs(world: Path, n_pairs: int) -> List[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Ground-to-aerial pairs (ground image, most co-visible aerial image, GT F) of a world.

    Co-visibility: the share of the ground plane seen by the ground camera that lies inside
    the aerial image (buildings are ignored, so it is an upper bound on the overlap).
    """
    import json
    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.types import AERIAL, GROUND
    ds = load_dataset(world)
    height_m = float(json.loads((Path(world) / 'world.json').read_text())
                     .get('ground_height_m', 0.0))
    frames = [f for f in ds.frames if f.T_map_cam is not None and f.intrinsics is not None]
    ground = [f for f in frames if f.kind == GROUND]
    aerial = [f for f in frames if f.kind == AERIAL]
    if not ground or not aerial:
        return []
    images_dir = Path(world) / 'images'
    step = max(1, len(ground) // n_pairs)
    out = []
    for g in ground[::step][:n_pairs]:
        pts = ground_points(g, height_m)
        # most co-visible, then nearest (shares saturate at 1 for high drones)
        a = max(aerial, key=lambda f: (round(visible_share(f, pts), 1),
                                       -np.linalg.norm(f.T_map_cam[:3, 3] - g.T_map_cam[:3, 3])))
        out.append((read_image(str(images_dir / g.name)), read_image(str(images_dir / a.name)),
                    fundamental_from_poses(g, a)))
    return out


def bench_config(preset: str, size_px: int, kpts: int, args, real, synth, g2a) -> Dict:
    """Measure one (preset, size, keypoints) configuration."""
    cfg = FeatureConfig(max_image_size_px=size_px, max_keypoints=kpts,
                        num_threads=args.threads, allow_download=False)
    pipe = get_pipeline(preset, cfg, cached=False)
    row: Dict = {'preset': preset, 'size': size_px, 'kpts': kpts}
    (ba, bb), (la, lb) = real
    t_ext, fa = median_time(lambda: pipe.extract(ba), args.runs)
    fb = pipe.extract(bb)
    t_match, m = median_time(lambda: pipe.match(fa, fb), args.runs)
    row.update(extract_s=t_ext, match_s=t_match, found=(len(fa) + len(fb)) / 2)
    row['brighton'] = (len(m), pipe.verify(fa, fb, m).num_inliers)
    fla, flb = pipe.extract(la), pipe.extract(lb)
    ml = pipe.match(fla, flb)
    row['lund'] = (len(ml), pipe.verify(fla, flb, ml).num_inliers)
    good = total = 0
    for img, warped, H in synth:
        f1, f2 = pipe.extract(img), pipe.extract(warped)
        ms = pipe.match(f1, f2)
        if len(ms):
            proj = cv2.perspectiveTransform(
                f1.keypoints[ms.indices[:, 0]].astype(np.float64)[None], H)[0]
            err = np.linalg.norm(proj - f2.keypoints[ms.indices[:, 1]], axis=1)
            good += int(np.sum(err < WITHIN_PX))
            total += len(ms)
    row['synth_share'] = good / total if total else float('nan')
    row['synth_correct'] = good / max(len(synth), 1)
    if g2a:
        good = total = 0
        for g, a, F in g2a:
            f1, f2 = pipe.extract(g), pipe.extract(a)
            ms = pipe.match(f1, f2)
            if len(ms):
                e = sampson_px(f1.keypoints[ms.indices[:, 0]].astype(np.float64),
                               f2.keypoints[ms.indices[:, 1]].astype(np.float64), F)
                good += int(np.sum(e < WITHIN_PX))
                total += len(ms)
        row['g2a'] = (good / total if total else float('nan'), good / len(g2a))
    return row


def main(argv: Optional[List[str]] = None) -> int:
    """Run the benchmark and print the Markdown table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--presets', nargs='+', default=list(PRESETS), choices=list(PRESETS))
    p.add_argument('--sizes', nargs='+', type=int, default=[640, 1024])
    p.add_argument('--keypoints', nargs='+', type=int, default=[1024, 2048])
    p.add_argument('--runs', type=int, default=3)
    p.add_argument('--threads', type=int, default=2)
    p.add_argument('--synthetic-pairs', type=int, default=2)
    p.add_argument('--world', type=Path, help='a cvdsfm synth world for ground-to-aerial pairs')
    p.add_argument('--data', type=Path, default=DATA)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    brighton = sorted((args.data / 'ci_brighton_small' / 'images').glob('*.JPG'))
    lund = sorted((args.data / 'opensfm_lund' / 'images').glob('*.jpg'))
    if len(brighton) < 2 or len(lund) < 2:
        print(f'real data not found under {args.data}', file=sys.stderr)
        return 2
    real = [(read_image(str(brighton[0])), read_image(str(brighton[1]))),
            (read_image(str(lund[0])), read_image(str(lund[1])))]
    sources = [read_image(str(brighton[5])), read_image(str(lund[5]))]
    synth = []
    for i in range(args.synthetic_pairs):
        img = sources[i % len(sources)]
        synth.append((img,) + homography_pair(img, seed=i))
    g2a = world_pairs(args.world, 3) if args.world else []
    rows = []
    jobs = [(pr, s, k) for pr in args.presets for s in args.sizes for k in args.keypoints]
    for pr, s, k in tqdm(jobs, desc='configs', file=sys.stderr):
        try:
            rows.append(bench_config(pr, s, k, args, real, synth, g2a))
        except WeightsError as e:
            print(f'skipping {pr}: {e}', file=sys.stderr)
    info = (f'{torch.get_num_threads()} torch threads, CPU, median of {args.runs}; '
            f'images: {brighton[0].name}/{brighton[1].name} (960x540), '
            f'{lund[0].name}/{lund[1].name} (1024x768)')
    print(f'\nFeature front end ({info})\n')
    head = ('| preset | px | kpts | extract s/img | match s/pair | kpts found | brighton '
            'matches/inliers | lund matches/inliers | synth-H share <2px | synth-H correct/pair |')
    if g2a:
        head += ' g2a share <2px | g2a correct/pair |'
    print(head)
    print('|' + '---|' * (head.count('|') - 1))
    for r in rows:
        line = (f"| {r['preset']} | {r['size']} | {r['kpts']} | {r['extract_s']:.3f} | "
                f"{r['match_s']:.3f} | {r['found']:.0f} | {r['brighton'][0]}/{r['brighton'][1]} | "
                f"{r['lund'][0]}/{r['lund'][1]} | {r['synth_share']:.3f} | "
                f"{r['synth_correct']:.0f} |")
        if g2a:
            line += f" {r['g2a'][0]:.3f} | {r['g2a'][1]:.0f} |"
        print(line)
    if not g2a:
        print('\nGround-to-aerial pairs: not measured (no --world synthetic world given).')
    return 0


if __name__ == '__main__':
    sys.exit(main())
