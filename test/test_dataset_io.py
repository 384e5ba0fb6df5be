"""Tests of cvdsfm_ros.core.dataset_io: synthetic worlds, real sets, GPS options, errors."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from cvdsfm_ros.core.dataset_io import (FRAMES_COLUMNS, DatasetError, RealSetConfig,
                                        dji_yaw_to_enu_rad, load_dataset, parse_header_comments,
                                        write_frames_csv)
from cvdsfm_ros.core.geodesy import LocalFrame
from cvdsfm_ros.core.types import AERIAL, GROUND, yaw_of_rotation

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
DATUM = {'lat_deg': 40.7450, 'lon_deg': -74.0250, 'alt_m': 10.0}


def rot_z(a: float) -> np.ndarray:
    """Rotation about the map's up axis."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Optical frame (x right, y down, z forward) of a camera looking east, level, and looking down.
R_GROUND_EAST = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_NADIR_NORTH_UP = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def quat_wxyz(R: np.ndarray) -> list:  # noqa: N803
    """Hamilton quaternion of a rotation via its 4x4 symmetric form (not the code under test)."""
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = R
    k = np.array([[xx + yy + zz, zy - yz, xz - zx, yx - xy],
                  [zy - yz, xx - yy - zz, xy + yx, xz + zx],
                  [xz - zx, xy + yx, yy - xx - zz, yz + zy],
                  [yx - xy, xz + zx, yz + zy, zz - xx - yy]]) / 3.0
    vals, vecs = np.linalg.eigh(k)
    return list(vecs[:, int(np.argmax(vals))])


def synthetic_poses(n_ground: int = 6, n_aerial: int = 4, seed: int = 0):
    """(name, kind, vehicle, stamp_ns, position, R_map_cam) of a small two-vehicle world."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_ground):
        yaw = rng.uniform(-math.pi, math.pi)
        out.append((f'ground0_{i:06d}.png', GROUND, 'ground0', 1_000_000_000 * (i + 1),
                    np.array([5.0 * i, rng.uniform(-5, 5), 1.6]), rot_z(yaw) @ R_GROUND_EAST))
    for i in range(n_aerial):
        yaw = rng.uniform(-math.pi, math.pi)
        out.append((f'aerial0_{i:06d}.png', AERIAL, 'aerial0', 1_000_000_000 * (i + 1) + 5,
                    np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), 40.0 + i]),
                    rot_z(yaw) @ R_NADIR_NORTH_UP))
    return out


def write_world(root: Path, poses=None, gps_noise_m: float = 2.0, seed: int = 1) -> Path:
    """Write a minimal synthetic world folder in the documented format."""
    root.mkdir(parents=True, exist_ok=True)
    (root / 'images').mkdir(exist_ok=True)
    (root / 'world.json').write_text(json.dumps({
        'name': 'fixture', 'datum': DATUM, 'utm_epsg': 32618, 'preset': 'test', 'seed': seed,
        'satellite': 'satellite.tif', 'satellite_m_per_px': 0.5, 'images_dir': 'images',
        'ground_height_m': 0.0}))
    rng = np.random.default_rng(seed)
    with (root / 'frames.csv').open('w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(FRAMES_COLUMNS)
        for name, kind, vehicle, stamp, p, R in poses or synthetic_poses():  # noqa: N806
            gps = p + rng.normal(0.0, gps_noise_m, 3)
            w.writerow([name, kind, vehicle, stamp, 640, 480, 500.0, 500.0, 320.0, 240.0,
                        *p, *quat_wxyz(R), 40.745, -74.025, 10.0, *gps, gps_noise_m,
                        2 * gps_noise_m, yaw_of_rotation(R), 0.1,
                        p[2] if kind == AERIAL else ''])
    return root


def test_synthetic_world_loads(tmp_path):
    """A synthetic world folder loads with poses, GPS and intrinsics."""
    poses = synthetic_poses()
    ds = load_dataset(write_world(tmp_path / 'w', poses))
    assert ds.name == 'fixture'
    assert ds.datum.lat_deg == pytest.approx(DATUM['lat_deg'])
    assert len(ds.frames) == len(poses)
    assert sum(f.kind == AERIAL for f in ds.frames) == 4
    assert ds.ortho_path is None  # satellite.tif not written
    assert ds.images_dir == tmp_path / 'w' / 'images'
    for f, (name, kind, vehicle, stamp, p, R) in zip(ds.frames, poses):  # noqa: N806
        assert (f.name, f.kind, f.vehicle, f.stamp_ns) == (name, kind, vehicle, stamp)
        np.testing.assert_allclose(f.T_map_cam[:3, :3], R, atol=1e-9)
        np.testing.assert_allclose(f.gt_enu_m, p, atol=1e-9)
        assert np.linalg.norm(f.gps_enu_m - p) > 0.0
        assert f.gps_sigma_m[0] == pytest.approx(2.0) and f.gps_sigma_m[-1] == pytest.approx(4.0)
        assert f.intrinsics.fx_px == 500.0 and f.intrinsics.width_px == 640
        assert f.heading_rad == pytest.approx(yaw_of_rotation(R))
    assert ds.frames[-1].altitude_agl_m == pytest.approx(43.0)
    assert ds.frames[0].altitude_agl_m is None


def test_write_frames_csv_round_trip(tmp_path):
    """write_frames_csv writes what load_dataset reads back."""
    ds = load_dataset(write_world(tmp_path / 'w'))
    out = tmp_path / 'copy'
    out.mkdir()
    (out / 'world.json').write_text((tmp_path / 'w' / 'world.json').read_text())
    write_frames_csv(ds, out / 'frames.csv')
    ds2 = load_dataset(out)
    assert [f.name for f in ds2.frames] == [f.name for f in ds.frames]
    for a, b in zip(ds.frames, ds2.frames):
        np.testing.assert_allclose(a.T_map_cam, b.T_map_cam, atol=1e-9)
        np.testing.assert_allclose(a.gps_enu_m, b.gps_enu_m, atol=1e-9)
        assert a.intrinsics == b.intrinsics and a.kind == b.kind
        assert a.heading_rad == pytest.approx(b.heading_rad)
    with (out / 'frames.csv').open() as fh:
        row = next(csv.DictReader(fh))
    lat, lon, alt = ds.frame.enu_to_lla(*ds.frames[0].gt_enu_m)
    assert float(row['gt_lat_deg']) == pytest.approx(float(lat), abs=1e-9)


def test_gps_options(tmp_path):
    """gps=None / 'gt' / noise / CSV path behave as documented."""
    root = write_world(tmp_path / 'w')
    none = load_dataset(root, gps=None)
    assert all(f.gps_enu_m is None for f in none.frames)
    gt = load_dataset(root, gps='gt')
    assert all(np.array_equal(f.gps_enu_m, f.gt_enu_m) for f in gt.frames)
    noisy_a = load_dataset(root, gps='gt', gps_noise_m=3.0, seed=7)
    noisy_b = load_dataset(root, gps='gt', gps_noise_m=3.0, seed=7)
    noisy_c = load_dataset(root, gps='gt', gps_noise_m=3.0, seed=8)
    d = np.array([f.gps_enu_m - f.gt_enu_m for f in noisy_a.frames])
    assert 0.5 < d.std() < 6.0
    assert all(np.array_equal(a.gps_enu_m, b.gps_enu_m)
               for a, b in zip(noisy_a.frames, noisy_b.frames))
    assert not np.array_equal(noisy_a.frames[0].gps_enu_m, noisy_c.frames[0].gps_enu_m)
    assert noisy_a.frames[0].gps_sigma_m[0] == pytest.approx(3.0)
    # a separate GPS file: lat/lon/alt -> ENU at the datum
    f0 = gt.frames[0]
    lat, lon, alt = gt.frame.enu_to_lla(f0.gt_enu_m[0] + 1.0, f0.gt_enu_m[1], f0.gt_enu_m[2])
    (tmp_path / 'gps.csv').write_text(f'image,lat,lon,alt\n{f0.name},{float(lat)!r},'
                                      f'{float(lon)!r},{float(alt)!r}\nunknown.png,0,0,0\n')
    ext = load_dataset(root, gps=tmp_path / 'gps.csv')
    np.testing.assert_allclose(ext.frames[0].gps_enu_m - f0.gt_enu_m, [1.0, 0.0, 0.0],
                               atol=1e-6)
    assert ext.frames[1].gps_enu_m is None
    with pytest.raises(DatasetError, match='gps_noise_m'):
        load_dataset(root, gps='gt', gps_noise_m=-1.0)


def test_errors_name_the_problem(tmp_path):
    """Missing files, columns and bad numbers raise DatasetError naming them."""
    with pytest.raises(DatasetError, match='no such dataset folder'):
        load_dataset(tmp_path / 'missing')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(DatasetError, match='gt_gps.csv'):
        load_dataset(tmp_path / 'empty')
    root = write_world(tmp_path / 'w')
    (root / 'frames.csv').unlink()
    with pytest.raises(DatasetError, match='frames.csv'):
        load_dataset(root)
    bad = tmp_path / 'real'
    bad.mkdir()
    (bad / 'gt_gps.csv').write_text('# lat0=1 lon0=2 h0=3\nimage,lat,alt\na.jpg,1,2\n')
    with pytest.raises(DatasetError, match='lon'):
        load_dataset(bad)
    (bad / 'gt_gps.csv').write_text('image,lat,lon,alt\na.jpg,1,x,2\n')
    with pytest.raises(DatasetError, match='column lon of image a.jpg'):
        load_dataset(bad)


def test_header_comment_parsing():
    """EPSG and ENU origin are found in varied comment spellings."""
    h = parse_header_comments(['# utm = EPSG:32615; enu = local tangent plane at '
                               'lat0=46.842656667 lon0=-91.994008025 h0=198.553 (WGS84)'])
    assert h == {'epsg': 32615, 'lat0': 46.842656667, 'lon0': -91.994008025, 'h0': 198.553}
    h = parse_header_comments(['#EPSG 32633', '# lat_0: -1.5e1, lon_0 = 13.2 alt0=7'])
    assert h == {'epsg': 32633, 'lat0': -15.0, 'lon0': 13.2, 'h0': 7.0}
    assert parse_header_comments(['# nothing here']) == {}


def test_real_set_without_origin_uses_first_image(tmp_path):
    """Without an origin comment the first image is the datum."""
    root = tmp_path / 'real'
    (root / 'images').mkdir(parents=True)
    (root / 'gt_gps.csv').write_text('image,lat,lon,alt,datetime\n'
                                     'a.jpg,10.0,20.0,5,2020:01:01 00:00:00\n'
                                     'b.jpg,10.0001,20.0,5,2020:01:01 00:00:00\n')
    ds = load_dataset(root)
    assert (ds.datum.lat_deg, ds.datum.lon_deg) == (10.0, 20.0)
    np.testing.assert_allclose(ds.frames[0].gt_enu_m, 0.0, atol=1e-6)
    assert ds.frames[1].gt_enu_m[1] == pytest.approx(11.06, abs=0.05)
    assert ds.frames[0].stamp_ns == 1577836800 * 10 ** 9
    assert ds.frames[1].stamp_ns == ds.frames[0].stamp_ns + 1  # same second, kept distinct
    assert all(f.kind == GROUND and f.intrinsics is None for f in ds.frames)


def test_relative_altitude_is_over_the_take_off_point_unless_rendered(tmp_path):
    """A camera's RelativeAltitude is over its take-off point; a rendered row's over the ground."""
    root = tmp_path / 'real'
    (root / 'images').mkdir(parents=True)
    (root / 'gt_gps.csv').write_text(
        'image,lat,lon,alt,make,xmp_RelativeAltitude\n'
        'a.jpg,10.0,20.0,40,DJI,+40.0\n'
        'b.jpg,10.0001,20.0,12,synthetic,+12.0\n'
        'c.jpg,10.0002,20.0,2,synthetic,+1.8\n')
    a, b, c = load_dataset(root).frames
    assert (a.kind, a.altitude_takeoff_m, a.altitude_agl_m) == (AERIAL, 40.0, None)
    assert (b.kind, b.altitude_takeoff_m, b.altitude_agl_m) == (AERIAL, None, 12.0)
    assert (c.kind, c.altitude_takeoff_m, c.altitude_agl_m) == (GROUND, None, None)
    a, b, _ = load_dataset(root, config=RealSetConfig(relative_altitude_above='ground')).frames
    assert (a.altitude_takeoff_m, a.altitude_agl_m) == (None, 40.0)
    a, b, _ = load_dataset(root, config=RealSetConfig(relative_altitude_above='takeoff')).frames
    assert (b.altitude_takeoff_m, b.altitude_agl_m) == (12.0, None)


def test_dji_yaw_convention():
    """Compass yaw (CW from north, deg) maps to ENU yaw of the image top."""
    assert dji_yaw_to_enu_rad(0.0) == pytest.approx(math.pi / 2)   # north
    assert dji_yaw_to_enu_rad(90.0) == pytest.approx(0.0)         # east
    assert dji_yaw_to_enu_rad(-90.0) == pytest.approx(math.pi)    # west
    assert dji_yaw_to_enu_rad(45.0) == pytest.approx(math.pi / 4)
    # a nadir camera whose image top points along compass 30 deg has that yaw
    yaw = dji_yaw_to_enu_rad(30.0)
    R = rot_z(yaw - math.pi / 2) @ R_NADIR_NORTH_UP  # noqa: N806
    assert yaw_of_rotation(R) == pytest.approx(yaw, abs=1e-9)


def _shared(name: str) -> Path:
    path = DATA / name
    if not (path / 'gt_gps.csv').is_file():
        pytest.skip(f'shared data {path} not present (beside the checkout)')
    return path


def test_real_set_brighton():
    """The DJI set: 18 aerial frames, datum from the comment, ENU consistent."""
    path = _shared('ci_brighton_small')
    ds = load_dataset(path)
    assert len(ds.frames) == 18
    assert all(f.kind == AERIAL for f in ds.frames)
    assert ds.datum.lat_deg == pytest.approx(46.842656667)
    assert ds.datum.lon_deg == pytest.approx(-91.994008025)
    assert ds.datum.alt_m == pytest.approx(198.553)
    assert ds.ortho_path is not None and ds.ortho_path.suffix == '.tif'
    with (path / 'gt_gps.csv').open() as fh:
        rows = list(csv.DictReader(line for line in fh if not line.startswith('#')))
    lf = LocalFrame(ds.datum)
    for f, r in zip(ds.frames, rows):
        e, n, u = lf.lla_to_enu(float(r['lat']), float(r['lon']), float(r['alt']))
        assert np.linalg.norm(f.gt_enu_m - [float(e), float(n), float(u)]) < 0.5
        assert f.gps_enu_m is None
        assert f.intrinsics.fx_px == pytest.approx(20.0 / 36.0 * 960)
        # DJI's RelativeAltitude is over the take-off point, not over the ground under it
        assert f.altitude_takeoff_m > 30.0 and f.altitude_agl_m is None
        assert ds.image_path(f).is_file()
    # DJI_0018: GimbalYaw +45 deg (north-east) -> ENU yaw 45 deg
    assert ds.frames[0].heading_rad == pytest.approx(math.radians(45.0))
    stamps = [f.stamp_ns for f in ds.frames]
    assert len(set(stamps)) == 18 and stamps == sorted(stamps)
    gps = load_dataset(path, gps='gt')
    assert all(np.array_equal(f.gps_enu_m, f.gt_enu_m) for f in gps.frames)


def test_real_set_lund():
    """The phone set: 29 ground frames, no heading, no ortho."""
    ds = load_dataset(_shared('opensfm_lund'))
    assert len(ds.frames) == 29
    assert all(f.kind == GROUND and f.heading_rad is None for f in ds.frames)
    assert ds.ortho_path is None
    assert len({f.stamp_ns for f in ds.frames}) == 29
