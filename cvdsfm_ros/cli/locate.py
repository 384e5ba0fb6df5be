"""``cvdsfm locate``: register one image against a satellite GeoTIFF (cross-view prior).

Headings are compass degrees (clockwise from north, 0 = north, 90 = east); they are
converted to ENU yaw (counter-clockwise from east). The reported yaw is a compass heading
too (yaw_deg), of the optical axis, or for a nadir image of the image's up direction.
Exit status 3: no confident estimate.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from cvdsfm_ros.cli import CliError

NO_ESTIMATE = 3


def _latlon(text: str, what: str) -> Tuple[float, float]:
    try:
        lat, lon = (float(v) for v in text.split(','))
    except ValueError:
        raise CliError(f'{what} must be LAT,LON in degrees, got {text!r}') from None
    return lat, lon


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm locate``."""
    parser.add_argument('image', type=Path, help='image file (PNG/JPEG)')
    parser.add_argument('--tile', type=Path, required=True, help='georeferenced GeoTIFF')
    parser.add_argument('--gps', help='coarse position LAT,LON (degrees); none: whole tile')
    parser.add_argument('--gps-sigma', type=float, default=10.0, help='GPS sigma, metres')
    parser.add_argument('--heading', type=float,
                        help='compass heading of the camera, degrees clockwise from north')
    parser.add_argument('--heading-sigma', type=float, default=20.0, help='degrees')
    parser.add_argument('--altitude', type=float,
                        help='camera height above ground, metres (drone AGL or ground camera)')
    parser.add_argument('--kind', choices=('ground', 'aerial'), default='aerial')
    parser.add_argument('--estimator', default=None,
                        help='registry name (default: the training-free one for --kind)')
    parser.add_argument('--focal-px', type=float, help='focal length in pixels (default: '
                        'from EXIF, else 1.2 * max(H, W))')
    parser.add_argument('--checkpoint', help="weights for --estimator learned")
    parser.add_argument('--datum', help='ENU origin LAT,LON (default: the tile centre)')
    parser.add_argument('--tile-size', type=int, default=1024, help='crop side limit, px')
    parser.add_argument('--plot', type=Path, help='PNG with the image footprint on the tile')
    parser.add_argument('--format', choices=('text', 'json'), default='text')


def _datum(raster_path: Path, datum_arg: Optional[str]):
    import rasterio
    from pyproj import Transformer

    from cvdsfm_ros.core.geodesy import Datum
    if datum_arg:
        lat, lon = _latlon(datum_arg, '--datum')
        return Datum(lat, lon, 0.0)
    try:
        with rasterio.open(raster_path) as ds:
            x, y = ds.xy(ds.height / 2, ds.width / 2)
            lon, lat = Transformer.from_crs(ds.crs, 'EPSG:4326', always_xy=True).transform(x, y)
    except Exception as e:  # noqa: BLE001 - any rasterio/pyproj failure is a bad input
        raise CliError(f'cannot read {raster_path}: {e}') from None
    return Datum(float(lat), float(lon), 0.0)


def run(args) -> int:
    """Run ``cvdsfm locate``."""
    import cv2

    from cvdsfm_ros.core.crossview import compass_deg_to_enu_yaw, get_estimator
    from cvdsfm_ros.core.crossview import enu_yaw_to_compass_deg
    from cvdsfm_ros.core.crossview.config import LearnedConfig
    from cvdsfm_ros.core.geodesy import LocalFrame
    from cvdsfm_ros.core.tiles import GeoRaster, TileError
    from cvdsfm_ros.core.types import Intrinsics

    img = cv2.imread(str(args.image), cv2.IMREAD_COLOR)
    if img is None:
        raise CliError(f'cannot read image {args.image}')
    img = np.ascontiguousarray(img[..., ::-1])
    if not args.tile.is_file():
        raise CliError(f'no such GeoTIFF: {args.tile}')
    frame = LocalFrame(_datum(args.tile, args.datum))
    try:
        raster = GeoRaster(args.tile, frame)
    except TileError as e:
        raise CliError(str(e)) from None
    gps_xy = None
    if args.gps:
        lat, lon = _latlon(args.gps, '--gps')
        e, n, _ = frame.lla_to_enu(lat, lon, frame.datum.alt_m)
        gps_xy = (float(e), float(n))
        center = gps_xy
    else:
        b = raster.enu_bounds_m
        center = (0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3]))
    b = raster.enu_bounds_m
    side = int(min(args.tile_size, math.ceil(max(b[2] - b[0], b[3] - b[1]) / raster.m_per_px)
                   + 16))
    try:
        tile = raster.crop(center, (side, side))
    except TileError as e:
        raise CliError(str(e)) from None
    h, w = img.shape[:2]
    focal, focal_source = args.focal_px, '--focal-px'
    if not focal:
        from cvdsfm_ros.core.exif import focal_px_from_exif
        focal, focal_source = focal_px_from_exif(args.image, w)
    if focal:
        intr = Intrinsics(w, h, focal, focal, w / 2, h / 2)
    else:
        intr = Intrinsics.default_for(w, h)
        focal_source += ': f = 1.2 max(W, H)'
    print(f'focal {intr.fx_px:.1f} px from {focal_source}', file=sys.stderr)
    name = args.estimator or ('aerial_homography' if args.kind == 'aerial'
                              else 'ground_bev_correlation')
    config = LearnedConfig(checkpoint_path=args.checkpoint) if name == 'learned' else None
    est = get_estimator(name, config)
    heading = compass_deg_to_enu_yaw(args.heading) if args.heading is not None else None
    res = est.estimate(img, intr, tile, args.kind, gps_xy_m=gps_xy,
                       gps_sigma_m=args.gps_sigma if gps_xy else None, heading_rad=heading,
                       heading_sigma_rad=math.radians(args.heading_sigma),
                       altitude_m=args.altitude)
    if args.plot:
        _plot(args.plot, tile, img, intr, res, args)
    if not res.valid:
        if args.format == 'json':
            print(json.dumps({'error': res.reason}))
        else:
            print(f'no confident estimate: {res.reason}')
        return NO_ESTIMATE
    lat, lon, _ = frame.enu_to_lla(res.x_m, res.y_m, 0.0)
    sx, sy = (float(v) for v in res.sigma_xy_m)
    out = {'lat': float(lat), 'lon': float(lon), 'x_m': res.x_m, 'y_m': res.y_m,
           'yaw_deg': enu_yaw_to_compass_deg(res.yaw_rad), 'sigma_x_m': sx, 'sigma_y_m': sy,
           'sigma_yaw_deg': math.degrees(res.sigma_yaw_rad), 'confidence': res.confidence}
    if args.format == 'json':
        print(json.dumps(out))
    else:
        print(f'lat {out["lat"]:.7f}  lon {out["lon"]:.7f}\n'
              f'ENU x {res.x_m:.2f} m (+- {sx:.2f})  y {res.y_m:.2f} m (+- {sy:.2f})\n'
              f'heading {out["yaw_deg"]:.1f} deg compass (+- {out["sigma_yaw_deg"]:.1f})  '
              f'confidence {res.confidence:.2f}  inliers {res.num_inliers}  '
              f'[{res.estimator}]')
    return 0


def _plot(path: Path, tile, img, intr, res, args) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(tile.image)
    hm = res.extras.get('H_image_to_tile')
    if res.valid and hm is not None:
        w, h = intr.width_px, intr.height_px
        c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1], [0, 0, 1]], float)
        q = c @ np.asarray(hm).T
        q = q[:, :2] / q[:, 2:3]
        ax.plot(q[:, 0], q[:, 1], 'r-', lw=2, label='image footprint')
    if res.valid:
        u, v = tile.enu_to_px([res.x_m, res.y_m])
        L = 8.0 / tile.m_per_px
        ax.arrow(u, v, L * math.cos(res.yaw_rad), -L * math.sin(res.yaw_rad), color='yellow',
                 width=1.0, head_width=6)
        sig = max(float(np.max(res.sigma_xy_m)), 0.1) / tile.m_per_px
        ax.add_patch(plt.Circle((u, v), sig, fill=False, color='cyan', label='1 sigma'))
        ax.set_title(f'{Path(args.image).name}: {res.estimator}, conf {res.confidence:.2f}')
        ax.legend(loc='lower right')
    else:
        ax.set_title(f'no confident estimate: {res.reason}')
    fig.savefig(path, dpi=100, bbox_inches='tight')
    plt.close(fig)
