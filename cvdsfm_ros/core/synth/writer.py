"""Generate a synthetic world and write it as a dataset folder (plus rosbag2 bags).

Layout (see the project brief): world.json, images/*.png, frames.csv, satellite.tif,
bag_mcap/ and bag_sqlite3/. :func:`generate` is the library entry point of ``cvdsfm synth``;
:func:`load_scene` rebuilds the exact scene of a written world from its world.json.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import shutil
import sys
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import cv2
import numpy as np
from tqdm import tqdm

from cvdsfm_ros.core.config import from_dict, to_dict
from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.rotations import quat_from_matrix
from cvdsfm_ros.core.synth import gnss
from cvdsfm_ros.core.synth.bagwriter import BagWriter, camera_frame_id
from cvdsfm_ros.core.synth.cameras import CameraSample, all_samples
from cvdsfm_ros.core.synth.config import SynthConfig
from cvdsfm_ros.core.synth.render import render_view
from cvdsfm_ros.core.synth.satellite import render_ortho, write_geotiff
from cvdsfm_ros.core.synth.scene import Scene, build_scene
from cvdsfm_ros.core.types import AERIAL, yaw_of_rotation

log = logging.getLogger(__name__)

FRAMES_COLUMNS = ('name', 'kind', 'vehicle', 'stamp_ns', 'width_px', 'height_px', 'fx_px',
                  'fy_px', 'cx_px', 'cy_px', 'gt_e_m', 'gt_n_m', 'gt_u_m', 'gt_qw', 'gt_qx',
                  'gt_qy', 'gt_qz', 'gt_lat_deg', 'gt_lon_deg', 'gt_alt_m', 'gps_e_m',
                  'gps_n_m', 'gps_u_m', 'gps_sigma_h_m', 'gps_sigma_v_m', 'heading_rad',
                  'heading_sigma_rad', 'altitude_agl_m')
GROUND_HEIGHT_M = 0.0
BAG_DIRS = {'mcap': 'bag_mcap', 'sqlite3': 'bag_sqlite3'}


class OutputExistsError(FileExistsError):
    """The output folder exists and is not empty."""


@dataclass
class GenerateResult:
    """What :func:`generate` wrote and how long it took."""

    out_dir: Path
    num_frames: int
    seconds: Dict[str, float] = field(default_factory=dict)
    bags: List[Path] = field(default_factory=list)


quat_wxyz = quat_from_matrix  # Hamilton (w, x, y, z), w >= 0


def noise_model(config: SynthConfig, kind: str) -> gnss.NoiseModel:
    """Return the GNSS/compass noise model of a vehicle kind."""
    if kind == AERIAL:
        return gnss.NoiseModel(config.drone_gps_sigma_h_m, config.drone_gps_sigma_v_m,
                               config.drone_gps_outlier_rate, config.drone_gps_outlier_m,
                               math.radians(config.drone_heading_sigma_deg),
                               config.gps_correlation_s)
    return gnss.NoiseModel(config.ground_gps_sigma_h_m, config.ground_gps_sigma_v_m,
                           config.ground_gps_outlier_rate, config.ground_gps_outlier_m,
                           math.radians(config.ground_heading_sigma_deg),
                           config.gps_correlation_s)


def simulate_fixes(config: SynthConfig, samples: List[CameraSample], seed: int
                   ) -> Dict[str, gnss.Fixes]:
    """Noisy fixes per vehicle (arrays in the vehicle's time order)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    out = {}
    for vehicle in sorted({s.vehicle for s in samples}):
        mine = [s for s in samples if s.vehicle == vehicle]
        out[vehicle] = gnss.simulate(
            rng, np.array([s.T_map_cam[:3, 3] for s in mine]),
            np.array([yaw_of_rotation(s.T_map_cam[:3, :3]) for s in mine]),
            np.array([s.stamp_ns for s in mine]), noise_model(config, mine[0].kind))
    return out


def _prepare_dir(out_dir: Path, overwrite: bool) -> None:
    """Create the output folder; refuse a non-empty one unless overwriting."""
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputExistsError(f'{out_dir} exists and is not a folder')
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not overwrite:
            raise OutputExistsError(f'{out_dir} is not empty (use --overwrite to replace it)')
        for name in ('images', *BAG_DIRS.values()):
            if (out_dir / name).is_dir():
                shutil.rmtree(out_dir / name)
    (out_dir / 'images').mkdir(parents=True, exist_ok=True)


def generate(out_dir: Path | str, config: SynthConfig, seed: int = 0, preset: str = '',
             bags: bool = True, compressed: bool = False, overwrite: bool = False,
             progress: bool = True) -> GenerateResult:
    """Build, render and write a synthetic world; return what was written."""
    out_dir = Path(out_dir)
    _prepare_dir(out_dir, overwrite)
    t_start = time.perf_counter()
    scene = build_scene(config, seed)
    samples = all_samples(scene, np.random.default_rng(np.random.SeedSequence([seed, 2])))
    fixes = simulate_fixes(config, samples, seed)
    result = GenerateResult(out_dir, len(samples))
    result.seconds['scene'] = time.perf_counter() - t_start

    t0 = time.perf_counter()
    ortho = render_ortho(scene)
    write_geotiff(out_dir / 'satellite.tif', ortho)
    result.seconds['satellite'] = time.perf_counter() - t0

    # The scene is built with its ground at u = 0; the outputs are in the ENU frame of a datum
    # `terrain_height_m` away from the ground (a site datum above the ground, as at a drone's
    # mean GPS position): positions shift by it and the datum's height by its negative.
    shift = np.array([0.0, 0.0, config.terrain_height_m])
    frame = output_frame(scene)
    for fx in fixes.values():
        fx.enu_m = fx.enu_m + shift
    index = {v: 0 for v in fixes}
    rows = []
    t0 = time.perf_counter()
    with ExitStack() as stack:
        writers = []
        if bags:
            for storage, name in BAG_DIRS.items():
                path = out_dir / name
                writers.append(stack.enter_context(BagWriter(path, storage, compressed)))
                result.bags.append(path)
        for s in tqdm(samples, desc='synth: rendering', unit='img', file=sys.stderr,
                      disable=not progress):
            fx = fixes[s.vehicle]
            k = index[s.vehicle]
            index[s.vehicle] += 1
            rgb = render_view(scene, s.intrinsics, s.T_map_cam)
            ok, buf = cv2.imencode('.png', rgb[..., ::-1],
                                   [cv2.IMWRITE_PNG_COMPRESSION, config.png_compression])
            png = buf.tobytes()
            (out_dir / 'images' / s.name).write_bytes(png)
            model = noise_model(config, s.kind)
            gps = fx.enu_m[k]
            lat, lon, alt = frame.enu_to_lla(*gps)
            for w in writers:
                w.write_frame(s.vehicle, s.stamp_ns, s.intrinsics, rgb, png,
                              (float(lat), float(lon), float(alt)), model.sigma_h_m,
                              model.sigma_v_m, float(fx.heading_rad[k]), model.heading_sigma_rad,
                              height_m=float(s.T_map_cam[2, 3]) - GROUND_HEIGHT_M)
            rows.append(_csv_row(frame, s, gps, fx.heading_rad[k], model, shift))
    result.seconds['render'] = time.perf_counter() - t0
    _write_csv(out_dir / 'frames.csv', rows)
    _write_world_json(out_dir, scene, samples, preset, bags, compressed, ortho.epsg)
    result.seconds['total'] = time.perf_counter() - t_start
    log.info('wrote %d frames to %s in %.1f s', len(samples), out_dir, result.seconds['total'])
    return result


def output_frame(scene: Scene) -> LocalFrame:
    """Return the ENU frame of the outputs: the scene's datum moved by -terrain_height_m."""
    d = scene.datum
    return LocalFrame(Datum(d.lat_deg, d.lon_deg, d.alt_m - scene.config.terrain_height_m))


def _csv_row(frame: LocalFrame, s: CameraSample, gps: np.ndarray, heading: float,
             model: gnss.NoiseModel, shift: np.ndarray) -> list:
    """One frames.csv row."""
    c = s.T_map_cam[:3, 3] + shift
    lat, lon, alt = frame.enu_to_lla(*c)
    q = quat_wxyz(s.T_map_cam[:3, :3])
    k = s.intrinsics
    return [s.name, s.kind, s.vehicle, s.stamp_ns, k.width_px, k.height_px, repr(k.fx_px),
            repr(k.fy_px), repr(k.cx_px), repr(k.cy_px), *(repr(float(v)) for v in c),
            *(repr(float(v)) for v in q), f'{float(lat):.10f}', f'{float(lon):.10f}',
            f'{float(alt):.4f}', *(f'{float(v):.4f}' for v in gps), model.sigma_h_m,
            model.sigma_v_m, f'{float(heading):.6f}', f'{model.heading_sigma_rad:.6f}',
            f'{float(s.T_map_cam[2, 3]) - GROUND_HEIGHT_M:.4f}']


def _write_csv(path: Path, rows: list) -> None:
    """Write frames.csv."""
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(FRAMES_COLUMNS)
        w.writerows(rows)


def _write_world_json(out_dir: Path, scene: Scene, samples: List[CameraSample], preset: str,
                      bags: bool, compressed: bool, epsg: int) -> None:
    """Write world.json: the brief's keys plus the scene and generator description."""
    cfg = scene.config
    vehicles = {}
    for s in samples:
        # The camera on the body (REP-103 roll, pitch, yaw): ground cameras are mounted at the
        # configured pitch; drone cameras hang on a gimbal, nominally straight down.
        rpy = [0.0, -cfg.ground_pitch_deg, 0.0] if s.kind == 'ground' else [0.0, 90.0, 0.0]
        v = vehicles.setdefault(s.vehicle, {'kind': s.kind, 'num_frames': 0,
                                            'frame_id': camera_frame_id(s.vehicle),
                                            'base_frame': f'{s.vehicle}/base_link',
                                            'camera_mount_rpy_deg': rpy,
                                            'topics': _topics(s.vehicle, compressed)})
        v['num_frames'] += 1
    doc = {
        'name': cfg.name,
        'datum': {'lat_deg': scene.datum.lat_deg, 'lon_deg': scene.datum.lon_deg,
                  'alt_m': output_frame(scene).datum.alt_m},
        'utm_epsg': epsg, 'preset': preset, 'seed': scene.seed,
        'satellite': 'satellite.tif', 'satellite_m_per_px': cfg.satellite_m_per_px,
        'satellite_appearance_change': cfg.satellite_appearance_change,
        'images_dir': 'images', 'frames': 'frames.csv',
        'ground_height_m': GROUND_HEIGHT_M + cfg.terrain_height_m,
        'bags': {k: v for k, v in BAG_DIRS.items()} if bags else {},
        'vehicles': vehicles, 'generator': 'cvdsfm synth', 'config': to_dict(cfg),
        'scene': scene.to_json(),
    }
    (out_dir / 'world.json').write_text(json.dumps(doc, indent=1))


def _topics(vehicle: str, compressed: bool) -> Dict[str, str]:
    """Bag topics of a vehicle."""
    image = f'/{vehicle}/image/compressed' if compressed else f'/{vehicle}/image'
    return {'image': image, 'camera_info': f'/{vehicle}/camera_info', 'fix': f'/{vehicle}/fix',
            'heading': f'/{vehicle}/heading'}


def load_scene(world_dir: Path | str, overrides: Optional[dict] = None) -> Scene:
    """Rebuild the exact scene of a written world from its world.json."""
    doc = json.loads((Path(world_dir) / 'world.json').read_text())
    values = dict(doc['config'])
    values.update(overrides or {})
    return build_scene(from_dict(SynthConfig, values), int(doc['seed']))
