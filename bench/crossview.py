"""Benchmark of the cross-view estimators: real Brighton drone images and synthetic worlds.

Usage: python bench/crossview.py [--real DIR | --no-real] [--world DIR ...] [--gps-noise 3]
                                [--json FILE]
Prints, per image set and kind: median / p90 horizontal error (m), median yaw error (deg),
share < 5 m, share without estimate, time per image, the GPS-only prior's errors, the
share of errors within the 1/2/3-sigma ellipses next to the 2-D Gaussian 39/86/99 %, and the
factor on the reported sigmas that would put the median error at the Gaussian's median.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Dict, List

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the source tree, not an installed copy

from cvdsfm_ros.core.crossview import get_estimator  # noqa: E402
from cvdsfm_ros.core.crossview.config import GroundConfig  # noqa: E402
from cvdsfm_ros.core.dataset_io import load_dataset  # noqa: E402
from cvdsfm_ros.core.tiles import GeoRaster, TileError  # noqa: E402
from cvdsfm_ros.core.types import AERIAL, GROUND, yaw_of_rotation  # noqa: E402

DEFAULT_REAL = ROOT.parent / 'shared' / 'data' / 'ci_brighton_small'
GAUSS_2D = [1 - math.exp(-k * k / 2) for k in (1, 2, 3)]
RAYLEIGH_MEDIAN = math.sqrt(2 * math.log(2))  # median Mahalanobis distance of a 2-D Gaussian


def _angle(a: float) -> float:
    return abs(math.degrees(math.atan2(math.sin(a), math.cos(a))))


def run_set(ds, kind: str, gps_noise_m: float, seed: int, ground_cfg=None) -> Dict:
    """Estimate every frame of a kind; returns per-frame records."""
    raster = GeoRaster(ds.ortho_path or ds.root / 'satellite.tif', ds.frame)
    rng = np.random.default_rng(seed)
    est = get_estimator('aerial_homography' if kind == AERIAL else 'ground_bev_correlation',
                        None if kind == AERIAL else ground_cfg)
    recs: List[Dict] = []
    for f in ds.frames:
        if f.kind != kind:
            continue
        gt = np.asarray(f.gt_enu_m[:2], float)
        if f.gps_enu_m is not None:
            gps = np.asarray(f.gps_enu_m[:2], float)
            sg = float(np.max(f.gps_sigma_m)) if f.gps_sigma_m is not None else gps_noise_m
        else:
            gps = gt + rng.normal(0.0, gps_noise_m, 2)
            sg = gps_noise_m
        img = cv2.imread(str(ds.image_path(f)), cv2.IMREAD_COLOR)[..., ::-1].copy()
        size = int(2 * (60.0 + 3 * sg) / raster.m_per_px) if kind == AERIAL else \
            int(2 * (40.0 + 3 * sg) / raster.m_per_px)
        try:
            tile = raster.crop(gps, (size, size))
        except TileError:
            continue
        t0 = time.perf_counter()
        measured = f.pitch_deg is not None  # the gimbal / IMU tilt, as the pipeline takes it
        r = est.estimate(img, f.intrinsics, tile, kind, gps_xy_m=gps, gps_sigma_m=sg,
                         heading_rad=f.heading_rad, heading_sigma_rad=f.heading_sigma_rad
                         or math.radians(20), altitude_m=_height(ds, f),
                         pitch_rad=math.radians(-f.pitch_deg) if measured else None,
                         pitch_measured=measured)
        dt = time.perf_counter() - t0
        yaw_gt = yaw_of_rotation(f.T_map_cam[:3, :3]) if f.T_map_cam is not None \
            else f.heading_rad
        rec = {'name': f.name, 'valid': r.valid, 'time_s': dt, 'gps_err': float(
            np.hypot(*(gps - gt))), 'reason': r.reason}
        if r.valid:
            d = np.array([r.x_m, r.y_m]) - gt
            rec['err'] = float(np.hypot(*d))
            rec['maha'] = float(math.sqrt(d @ np.linalg.solve(r.covariance[:2, :2], d)))
            rec['yaw_err'] = _angle(r.yaw_rad - yaw_gt) if yaw_gt is not None else float('nan')
            rec.update(inliers=r.num_inliers, confidence=r.confidence,
                       sigma_m=float(np.sqrt(np.trace(r.covariance[:2, :2]) / 2)),
                       extras={k: v for k, v in r.extras.items()
                               if isinstance(v, (int, float, str))})
        recs.append(rec)
    return {'records': recs}


def _height(ds, f):
    if f.kind == AERIAL:
        return f.altitude_agl_m
    if f.camera_height_m is not None:
        return f.camera_height_m
    if f.T_map_cam is not None:
        return float(f.T_map_cam[2, 3]) - float(getattr(ds, 'ground_height_m', 0.0) or 0.0)
    return None


def ground_config_for(ds) -> GroundConfig:
    """Ground estimator config with the rig's pitch (median over the ground frames)."""
    pitches = [math.degrees(math.asin(-float(f.T_map_cam[2, 2]))) for f in ds.frames
               if f.kind == GROUND and f.T_map_cam is not None]
    return GroundConfig(pitch_deg=float(np.median(pitches)) if pitches else 0.0)


def summarize(label: str, res: Dict) -> None:
    """Print one table row and the calibration line."""
    recs = res['records']
    if not recs:
        print(f'{label:28s} no images')
        return
    ok = [r for r in recs if r['valid']]
    err = np.array([r['err'] for r in ok]) if ok else np.array([np.nan])
    yaw = np.array([r['yaw_err'] for r in ok]) if ok else np.array([np.nan])
    gps = np.array([r['gps_err'] for r in recs])
    print(f'{label:28s} n={len(recs):3d} med {np.median(err):6.2f} m  p90 '
          f'{np.percentile(err, 90):6.2f} m  yaw {np.nanmedian(yaw):6.2f} deg  <5m '
          f'{np.mean(err < 5) * len(ok) / len(recs):5.0%}  none {1 - len(ok) / len(recs):5.0%}'
          f'  {np.mean([r["time_s"] for r in recs]):5.2f} s/img | GPS-only med '
          f'{np.median(gps):5.2f} p90 {np.percentile(gps, 90):5.2f} m')
    if ok:
        m = np.array([r['maha'] for r in ok])
        within = [float(np.mean(m <= k)) for k in (1, 2, 3)]
        print(f'{"":28s} within 1/2/3 sigma: ' + ' / '.join(f'{w:.0%}' for w in within)
              + '  (2-D Gaussian ' + ' / '.join(f'{g:.0%}' for g in GAUSS_2D) + ')'
              + f'  median-fit sigma scale {np.median(m) / RAYLEIGH_MEDIAN:.2f}')
    reasons = sorted({r['reason'] for r in recs if not r['valid']})
    for why in reasons[:3]:
        print(f'{"":28s} no estimate: {why}')


def main() -> None:
    """Run the benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--real', type=Path, default=DEFAULT_REAL)
    ap.add_argument('--no-real', action='store_true', help='skip the real drone set')
    ap.add_argument('--world', type=Path, action='append', default=[])
    ap.add_argument('--gps-noise', type=float, default=3.0, help='GPS prior noise, m')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--json', type=Path, help='also write every per-image record here')
    args = ap.parse_args()
    cv2.setNumThreads(2)
    sets = {}
    if not args.no_real and args.real.exists():
        ds = load_dataset(args.real)
        sets[f'{ds.name} aerial'] = run_set(ds, AERIAL, args.gps_noise, args.seed)
        summarize(f'{ds.name} aerial', sets[f'{ds.name} aerial'])
    for w in args.world:
        ds = load_dataset(w)
        for kind, cfg in ((AERIAL, None), (GROUND, ground_config_for(ds))):
            label = f'{ds.name} {kind}'
            sets[label] = run_set(ds, kind, args.gps_noise, args.seed, cfg)
            summarize(label, sets[label])
    if args.json:
        args.json.write_text(json.dumps(sets, indent=1))


if __name__ == '__main__':
    main()
