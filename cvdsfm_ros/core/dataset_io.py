"""Load synthetic worlds and real image sets into :class:`cvdsfm_ros.core.types.Dataset`.

Two layouts are detected automatically:

- a synthetic world (``world.json`` + ``frames.csv``, written by ``cvdsfm synth``), whose
  frames carry exact ground-truth poses;
- a real set (``images/`` + ``gt_gps.csv``, see the data set's README), whose EXIF GPS is
  the ground truth. Its ``#`` comment lines name the UTM EPSG code and the ENU origin
  (``lat0=.. lon0=.. h0=..``), which becomes the datum. The CSV's ``enu_*`` columns agree with
  :class:`LocalFrame` at that origin to the CSV's rounding (1 mm on the shared sets); they are
  used when present and recomputed from lat/lon/alt otherwise, and a difference above
  ``enu_check_tolerance_m`` is logged as a warning.

A real set's GPS is also what a pipeline would use as input, so it is loaded as ground truth
only; ``gps='gt'`` copies it into ``gps_enu_m`` (optionally with noise) and ``gps=<csv>``
loads input GPS from another file with columns image, lat, lon, alt.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.types import AERIAL, GROUND, Dataset, Frame, Intrinsics

logger = logging.getLogger(__name__)

FRAMES_COLUMNS = (
    'name', 'kind', 'vehicle', 'stamp_ns', 'width_px', 'height_px', 'fx_px', 'fy_px', 'cx_px',
    'cy_px', 'gt_e_m', 'gt_n_m', 'gt_u_m', 'gt_qw', 'gt_qx', 'gt_qy', 'gt_qz', 'gt_lat_deg',
    'gt_lon_deg', 'gt_alt_m', 'gps_e_m', 'gps_n_m', 'gps_u_m', 'gps_sigma_h_m', 'gps_sigma_v_m',
    'heading_rad', 'heading_sigma_rad', 'altitude_agl_m', 'pitch_deg', 'roll_deg',
    'camera_height_m', 'altitude_takeoff_m')
REAL_REQUIRED = ('image', 'lat', 'lon', 'alt')
GpsSource = Union[str, Path, None]


class DatasetError(ValueError):
    """A dataset folder is missing a file or column, or holds malformed values."""


@dataclass(frozen=True)
class RealSetConfig:
    """How a real image set's metadata is interpreted."""

    aerial_min_agl_m: float = field(default=5.0, metadata={
        'help': 'RelativeAltitude above which an image counts as aerial', 'min': 0.0})
    film_width_mm: float = field(default=36.0, metadata={
        'help': 'width of the 35 mm film frame: fx = focal35 / film_width * image width',
        'min': 1.0})
    enu_check_tolerance_m: float = field(default=0.05, metadata={
        'help': 'warn when CSV ENU and LocalFrame(lat, lon, alt) differ by more', 'min': 0.0})
    aerial_vehicle: str = field(default='aerial0', metadata={'help': 'vehicle of aerial images'})
    relative_altitude_above: str = field(default='auto', metadata={
        'help': "what an aerial image's RelativeAltitude is measured from: 'takeoff' (a "
                "drone's barometric altitude, as DJI writes it), 'ground' (the ground under "
                "the camera) or 'auto' (ground for rendered rows, make 'synthetic'; else "
                "takeoff)", 'choices': ('auto', 'takeoff', 'ground')})
    ground_vehicle: str = field(default='ground0', metadata={'help': 'vehicle of ground images'})


# ---------------------------------------------------------------------------------------------

def load_dataset(path: Union[str, Path], gps: GpsSource = 'dataset', gps_noise_m: float = 0.0,
                 seed: int = 0, config: RealSetConfig = RealSetConfig()) -> Dataset:
    """Load a synthetic world or a real set, auto-detecting the layout.

    ``gps``: 'dataset' keeps what the dataset provides (a synthetic world's noisy GPS, none for
    a real set), 'gt' copies the ground truth, None drops it, a path loads a CSV of image, lat,
    lon, alt. ``gps_noise_m`` adds seeded Gaussian noise (per axis) to whatever GPS results.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f'{root}: no such dataset folder')
    if (root / 'world.json').is_file() or (root / 'frames.csv').is_file():
        ds = _load_synthetic(root)
    elif (root / 'gt_gps.csv').is_file():
        ds = _load_real(root, config)
    else:
        raise DatasetError(f'{root}: neither world.json + frames.csv (synthetic world) nor '
                           'gt_gps.csv (real set) found')
    _apply_gps(ds, gps, gps_noise_m, seed)
    return ds


def _apply_gps(ds: Dataset, gps: GpsSource, noise_m: float, seed: int) -> None:
    if noise_m < 0:
        raise DatasetError(f'gps_noise_m must be >= 0, got {noise_m}')
    if gps is None:
        for f in ds.frames:
            f.gps_enu_m, f.gps_sigma_m = None, None
    elif isinstance(gps, str) and gps == 'gt':
        for f in ds.frames:
            f.gps_enu_m = None if f.gt_enu_m is None else np.array(f.gt_enu_m, float)
            f.gps_sigma_m = None
    elif isinstance(gps, str) and gps == 'dataset':
        pass
    else:
        _load_gps_csv(ds, Path(gps))
    if noise_m > 0:
        rng = np.random.default_rng(seed)
        for f in ds.frames:
            if f.gps_enu_m is not None:
                f.gps_enu_m = f.gps_enu_m + rng.normal(0.0, noise_m, 3)
                f.gps_sigma_m = np.full(3, float(noise_m))


def _load_gps_csv(ds: Dataset, path: Path) -> None:
    rows = _read_csv(path, REAL_REQUIRED)
    lf = ds.frame
    by_name = {r['image']: r for r in rows}
    for f in ds.frames:
        r = by_name.get(f.name)
        if r is None:
            f.gps_enu_m = None
            continue
        e, n, u = lf.lla_to_enu(_num(r, 'lat', path), _num(r, 'lon', path), _num(r, 'alt', path))
        f.gps_enu_m = np.array([float(e), float(n), float(u)])
    unknown = sorted(set(by_name) - {f.name for f in ds.frames})
    if unknown:
        logger.warning('%s: %d GPS rows name no image of the dataset (e.g. %s)',
                       path, len(unknown), unknown[0])


# ---------------------------------------------------------------------------------------------
# CSV helpers

def _read_csv(path: Path, required) -> List[Dict[str, str]]:
    if not path.is_file():
        raise DatasetError(f'{path}: file not found')
    text = path.read_text(encoding='utf-8-sig')
    reader = csv.DictReader(io.StringIO(
        ''.join(line for line in text.splitlines(True) if not line.lstrip().startswith('#'))))
    cols = reader.fieldnames or []
    missing = [c for c in required if c not in cols]
    if missing:
        raise DatasetError(f'{path}: missing column(s) {", ".join(missing)}')
    return [{k: (v or '').strip() for k, v in row.items() if k is not None} for row in reader]


def _num(row: Dict[str, str], key: str, path: Path) -> float:
    try:
        return float(row[key])
    except (KeyError, ValueError):
        raise DatasetError(f'{path}: column {key} of image {row.get("image") or row.get("name")}'
                           f' is {row.get(key)!r}, not a number') from None


def _opt(row: Dict[str, str], key: str) -> Optional[float]:
    v = row.get(key, '')
    try:
        return float(v) if v not in ('', None) else None
    except ValueError:
        return None


# ---------------------------------------------------------------------------------------------
# synthetic worlds

def _quat_rot(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    from cvdsfm_ros.core.poses_io import quat_to_rot
    return quat_to_rot(qw, qx, qy, qz)


def _load_synthetic(root: Path) -> Dataset:
    wj = root / 'world.json'
    if not wj.is_file():
        raise DatasetError(f'{wj}: file not found')
    try:
        world = json.loads(wj.read_text())
        d = world['datum']
        datum = Datum(float(d['lat_deg']), float(d['lon_deg']), float(d.get('alt_m', 0.0)))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise DatasetError(f'{wj}: no valid datum ({e})') from None
    rows = _read_csv(root / 'frames.csv', ('name', 'kind', 'vehicle', 'stamp_ns', 'gt_e_m',
                                           'gt_n_m', 'gt_u_m'))
    frames = [_synthetic_frame(r, root / 'frames.csv') for r in rows]
    _set_mount_pitch(frames, world.get('vehicles'), wj)
    sat = root / str(world.get('satellite', 'satellite.tif'))
    return Dataset(name=str(world.get('name', root.name)), root=root, datum=datum,
                   frames=frames, images_dir=root / str(world.get('images_dir', 'images')),
                   ortho_path=sat if sat.is_file() else None)


def _set_mount_pitch(frames: List[Frame], vehicles: Any, path: Path) -> None:
    """Give each frame its vehicle's nominal camera pitch from world.json's mounts."""
    from cvdsfm_ros.core.features.ground_plane import tilt_of_rotation
    from cvdsfm_ros.core.frames import mount_transform
    if not isinstance(vehicles, dict):
        return
    pitch: Dict[str, float] = {}
    for name, v in vehicles.items():
        rpy = v.get('camera_mount_rpy_deg') if isinstance(v, dict) else None
        if rpy is None:
            continue
        try:
            vals = [float(x) for x in rpy]
            if len(vals) != 3 or not all(math.isfinite(x) for x in vals):
                raise ValueError(f'{len(vals)} values')
        except (TypeError, ValueError) as e:
            raise DatasetError(f'{path}: vehicles.{name}.camera_mount_rpy_deg must be three '
                               f'finite angles ({e})') from None
        R_level_cam = mount_transform((0.0, 0.0, 0.0), np.radians(vals))[:3, :3]  # noqa: N806
        pitch[name] = math.degrees(tilt_of_rotation(R_level_cam)[0])
    for f in frames:
        f.mount_pitch_down_deg = pitch.get(f.vehicle)


def _synthetic_frame(r: Dict[str, str], path: Path) -> Frame:
    intr = None
    vals = [_opt(r, k) for k in ('width_px', 'height_px', 'fx_px', 'fy_px', 'cx_px', 'cy_px')]
    if None not in vals:
        intr = Intrinsics(int(vals[0]), int(vals[1]), *vals[2:])
    gt = np.array([_num(r, k, path) for k in ('gt_e_m', 'gt_n_m', 'gt_u_m')])
    quat = [_opt(r, k) for k in ('gt_qw', 'gt_qx', 'gt_qy', 'gt_qz')]
    T = None  # noqa: N806
    if None not in quat:
        T = np.eye(4)  # noqa: N806
        T[:3, :3] = _quat_rot(*quat)
        T[:3, 3] = gt
    gps = [_opt(r, k) for k in ('gps_e_m', 'gps_n_m', 'gps_u_m')]
    sh, sv = _opt(r, 'gps_sigma_h_m'), _opt(r, 'gps_sigma_v_m')
    try:
        return Frame(name=r['name'], kind=r['kind'], vehicle=r['vehicle'],
                     stamp_ns=int(r['stamp_ns']), intrinsics=intr, T_map_cam=T, gt_enu_m=gt,
                     gps_enu_m=None if None in gps else np.array(gps),
                     gps_sigma_m=None if sh is None else np.array([sh, sh, sv or sh]),
                     heading_rad=_opt(r, 'heading_rad'),
                     heading_sigma_rad=_opt(r, 'heading_sigma_rad'),
                     altitude_agl_m=_opt(r, 'altitude_agl_m'), pitch_deg=_opt(r, 'pitch_deg'),
                     roll_deg=_opt(r, 'roll_deg'), camera_height_m=_opt(r, 'camera_height_m'),
                     altitude_takeoff_m=_opt(r, 'altitude_takeoff_m'))
    except ValueError as e:
        raise DatasetError(f'{path}: {e}') from None


def write_frames_csv(dataset: Dataset, path: Union[str, Path]) -> None:
    """Write a dataset's frames in the synthetic ``frames.csv`` format."""
    lf = dataset.frame
    from cvdsfm_ros.core.poses_io import rot_to_quat

    def fmt(v) -> str:
        return '' if v is None or not np.isfinite(v) else repr(float(v))

    with Path(path).open('w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(FRAMES_COLUMNS)
        for f in dataset.frames:
            k = f.intrinsics
            intr = ([k.width_px, k.height_px] + [fmt(v) for v in (k.fx_px, k.fy_px, k.cx_px,
                                                                  k.cy_px)]
                    if k else [''] * 6)
            gt = [None] * 3 if f.gt_enu_m is None else list(f.gt_enu_m)
            q = ([None] * 4 if f.T_map_cam is None else
                 list(rot_to_quat(np.asarray(f.T_map_cam)[:3, :3])))
            lla = [None] * 3
            if f.gt_enu_m is not None:
                lla = [float(v) for v in lf.enu_to_lla(*f.gt_enu_m)]
            gps = [None] * 3 if f.gps_enu_m is None else list(f.gps_enu_m)
            sig = f.gps_sigma_m
            sig_hv = [None, None] if sig is None else [float(sig[0]), float(np.ravel(sig)[-1])]
            w.writerow([f.name, f.kind, f.vehicle, int(f.stamp_ns), *intr,
                        *(fmt(v) for v in gt + q + lla + gps + sig_hv),
                        fmt(f.heading_rad), fmt(f.heading_sigma_rad), fmt(f.altitude_agl_m),
                        fmt(f.pitch_deg), fmt(f.roll_deg), fmt(f.camera_height_m),
                        fmt(f.altitude_takeoff_m)])


# ---------------------------------------------------------------------------------------------
# real sets

_NUM = r'([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)'


def parse_header_comments(lines: List[str]) -> Dict[str, float]:
    """Pull ``epsg``, ``lat0``, ``lon0``, ``h0`` out of gt_gps.csv comment lines."""
    text = ' '.join(line.lstrip('#') for line in lines)
    out: Dict[str, float] = {}
    m = re.search(r'EPSG\s*[:=]?\s*(\d{4,5})', text, re.IGNORECASE)
    if m:
        out['epsg'] = int(m.group(1))
    for key, names in (('lat0', r'lat(?:itude)?_?0'), ('lon0', r'lon(?:gitude)?_?0'),
                       ('h0', r'(?:h|alt|height)_?0')):
        m = re.search(rf'\b{names}\s*[=:]\s*{_NUM}', text, re.IGNORECASE)
        if m:
            out[key] = float(m.group(1))
    return out


def _stamp_from_datetime(text: str) -> Optional[int]:
    for fmt in ('%Y:%m:%d %H:%M:%S', '%Y-%m-%d %H:%M:%S', '%Y-%m-%dT%H:%M:%S'):
        try:
            t = dt.datetime.strptime(text.strip(), fmt).replace(tzinfo=dt.timezone.utc)
        except ValueError:
            continue
        return int(t.timestamp()) * 1_000_000_000  # EXIF has no zone: taken as UTC
    return None


def dji_yaw_to_enu_rad(compass_deg: float) -> float:
    """ENU yaw (CCW from east, rad, in (-pi, pi]) of a DJI compass yaw (CW from north, deg).

    For a nadir gimbal this is the heading of the image's up direction, the convention of
    :func:`cvdsfm_ros.core.types.yaw_of_rotation`.
    """
    yaw = math.radians(90.0 - compass_deg)
    return math.atan2(math.sin(yaw), math.cos(yaw))


def _load_real(root: Path, cfg: RealSetConfig) -> Dataset:
    path = root / 'gt_gps.csv'
    raw_lines = path.read_text(encoding='utf-8-sig').splitlines()
    header = parse_header_comments([ln for ln in raw_lines if ln.lstrip().startswith('#')])
    rows = _read_csv(path, REAL_REQUIRED)
    if not rows:
        raise DatasetError(f'{path}: no image rows')
    lat = np.array([_num(r, 'lat', path) for r in rows])
    lon = np.array([_num(r, 'lon', path) for r in rows])
    alt = np.array([_num(r, 'alt', path) for r in rows])
    if {'lat0', 'lon0'} <= header.keys():
        datum = Datum(header['lat0'], header['lon0'], header.get('h0', 0.0))
    else:
        datum = Datum(float(lat[0]), float(lon[0]), float(alt[0]))
        logger.warning('%s: no ENU origin (lat0=, lon0=, h0=) in the comments; '
                       'using the first image as datum', path)
    lf = LocalFrame(datum, header.get('epsg'))
    enu = np.stack(lf.lla_to_enu(lat, lon, alt), axis=1)
    if all(c in rows[0] for c in ('enu_e', 'enu_n', 'enu_u')):
        csv_enu = np.array([[_num(r, c, path) for c in ('enu_e', 'enu_n', 'enu_u')]
                            for r in rows])
        diff = float(np.abs(csv_enu - enu).max())
        logger.debug('%s: CSV ENU vs LocalFrame(lat, lon, alt): max |diff| %.4f m', path, diff)
        if diff > cfg.enu_check_tolerance_m:
            logger.warning('%s: CSV ENU differs from LocalFrame(lat, lon, alt) by up to %.3f m',
                           path, diff)
        enu = csv_enu
    cameras = [intrinsics_of_row(r, cfg) for r in rows]
    frames = [_real_frame(i, r, enu[i], cameras[i][0], cfg) for i, r in enumerate(rows)]
    _say_intrinsics(path, [src for _, src in cameras])
    _exact_poses(root / 'poses.json', frames)
    used = set()
    for f in frames:  # EXIF time has 1 s resolution: keep stamps distinct, 1 ns apart
        while (f.vehicle, f.stamp_ns) in used:
            f.stamp_ns += 1
        used.add((f.vehicle, f.stamp_ns))
    ortho = sorted((root / 'ortho').glob('*.tif')) if (root / 'ortho').is_dir() else []
    return Dataset(name=root.name, root=root, datum=datum, frames=frames,
                   images_dir=root / 'images', ortho_path=ortho[0] if ortho else None)


def intrinsics_of_row(r: Dict[str, str], cfg: RealSetConfig = RealSetConfig()
                      ) -> Tuple[Optional[Intrinsics], str]:
    """Return a row's camera and its source: calibration columns, else the 35 mm focal.

    ``fx``/``fy`` (with ``cx``/``cy``, default the image centre) win; else ``focal35_mm``
    (EXIF FocalLengthIn35mmFilm) gives fx = focal35 / film width * image width; else none.
    """
    w, h = _opt(r, 'width'), _opt(r, 'height')
    if not (w and h and w > 0 and h > 0):
        return None, 'none (no image size)'
    fx, fy = _opt(r, 'fx'), _opt(r, 'fy')
    if fx and fx > 0:
        fy = fy if fy and fy > 0 else fx
        cx, cy = _opt(r, 'cx'), _opt(r, 'cy')
        return (Intrinsics(int(w), int(h), fx, fy, (w - 1) / 2.0 if cx is None else cx,
                           (h - 1) / 2.0 if cy is None else cy), 'fx/fy/cx/cy columns')
    f35 = _opt(r, 'focal35_mm')
    if f35 and f35 > 0:
        fx = f35 / cfg.film_width_mm * w
        return Intrinsics(int(w), int(h), fx, fx, w / 2.0, h / 2.0), 'focal35_mm (EXIF)'
    return None, 'none (f = 1.2 max(W, H), refined)'


def _say_intrinsics(path: Path, sources: List[str]) -> None:
    counts: Dict[str, int] = {}
    for src in sources:
        counts[src] = counts.get(src, 0) + 1
    logger.info('%s: camera intrinsics from %s', path.parent.name,
                ', '.join(f'{k} ({v} images)' for k, v in counts.items()))


def _exact_poses(path: Path, frames: List[Frame]) -> None:
    """Exact camera poses (rendered views) from an optional poses.json beside gt_gps.csv.

    Only entries whose ``pose_source`` says "exact" become ground-truth orientations; the
    others (EXIF GPS + gimbal angles) keep their position truth only.
    """
    if not path.is_file():
        return
    try:
        images = json.loads(path.read_text()).get('images', {})
    except (OSError, ValueError) as e:
        logger.warning('%s unreadable (%s); orientation truth not loaded', path, e)
        return
    n = 0
    for f in frames:
        e = images.get(f.name)
        if not isinstance(e, dict) or not str(e.get('pose_source', '')).startswith('exact'):
            continue
        try:
            R = np.asarray(e['R_c2w_enu'], float).reshape(3, 3)  # noqa: N806
            C = np.asarray(e['C_enu'], float).reshape(3)  # noqa: N806
        except (KeyError, ValueError, TypeError):
            continue
        T = np.eye(4)  # noqa: N806
        T[:3, :3], T[:3, 3] = R, C
        f.T_map_cam, f.gt_enu_m = T, C.copy()
        n += 1
    logger.debug('%s: exact poses of %d images', path, n)


def _real_frame(i: int, r: Dict[str, str], enu: np.ndarray, intr: Optional[Intrinsics],
                cfg: RealSetConfig) -> Frame:
    rel = _opt(r, 'xmp_RelativeAltitude')
    if rel is None:
        rel = _opt(r, 'RelativeAltitude')
    aerial = rel is not None and rel >= cfg.aerial_min_agl_m
    kind_col = (r.get('kind') or '').strip()
    if kind_col:  # the set names each image's platform: one vehicle (and camera) per kind
        aerial = kind_col != GROUND
    vehicle = cfg.aerial_vehicle if aerial else cfg.ground_vehicle
    if kind_col not in ('', GROUND, AERIAL, 'drone'):
        vehicle = f'{kind_col}0'
    yaw = None
    for key in ('xmp_GimbalYawDegree', 'xmp_FlightYawDegree', 'GimbalYawDegree',
                'FlightYawDegree'):
        v = _opt(r, key)
        if v is not None:
            yaw = dji_yaw_to_enu_rad(v)
            break
    stamp = _stamp_from_datetime(r.get('datetime', ''))
    stamp_ns = stamp if stamp is not None else i * 1_000_000_000
    # gimbal attitude (DJI convention: pitch -90 = nadir), the input a real gimbal/IMU gives
    pitch = _opt(r, 'xmp_GimbalPitchDegree')
    roll = _opt(r, 'xmp_GimbalRollDegree')
    above = cfg.relative_altitude_above
    if above == 'auto':
        above = 'ground' if (r.get('make') or '').strip().lower() == 'synthetic' else 'takeoff'
    agl = rel if aerial and above == 'ground' else None
    return Frame(name=r['image'], kind=AERIAL if aerial else GROUND, vehicle=vehicle,
                 stamp_ns=stamp_ns, intrinsics=intr, gt_enu_m=np.array(enu, float),
                 heading_rad=yaw, altitude_agl_m=agl,
                 altitude_takeoff_m=rel if aerial and above == 'takeoff' else None,
                 pitch_deg=pitch, roll_deg=roll if pitch is not None else None,
                 camera_height_m=rel)
