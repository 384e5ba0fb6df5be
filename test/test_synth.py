"""Tests of the synthetic world generator (tiny preset, rendered once per module)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio

from cvdsfm_ros.cli import main
from cvdsfm_ros.core.geodesy import LocalFrame, utm_epsg_for
from cvdsfm_ros.core.synth import gnss, materials, render, textures
from cvdsfm_ros.core.synth.cameras import all_samples
from cvdsfm_ros.core.synth.config import PRESETS, replace
from cvdsfm_ros.core.synth.satellite import render_ortho, write_geotiff
from cvdsfm_ros.core.synth.scene import BUILDING, TOP_FACE, build_scene
from cvdsfm_ros.core.synth.writer import FRAMES_COLUMNS, generate, load_scene, quat_wxyz
from cvdsfm_ros.core.types import yaw_of_rotation

SEED = 3


@pytest.fixture(scope='module')
def world(tmp_path_factory) -> Path:
    """Render the tiny world with both bags, once per module."""
    out = tmp_path_factory.mktemp('synth') / 'tiny'
    generate(out, PRESETS['tiny'], seed=SEED, preset='tiny', bags=True, progress=False)
    return out


def read_frames(world: Path) -> list:
    """frames.csv rows as dicts with numbers parsed."""
    with open(world / 'frames.csv') as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k, v in r.items():
            if k not in ('name', 'kind', 'vehicle'):
                r[k] = int(v) if k in ('stamp_ns', 'width_px', 'height_px') else float(v)
    return rows


def quat_to_R(qw, qx, qy, qz) -> np.ndarray:  # noqa: N802
    """Rotation matrix of a Hamilton quaternion (w, x, y, z)."""
    return np.array([
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
        [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])


def pose_of(row: dict) -> np.ndarray:
    """T_map_cam of a frames.csv row."""
    T = np.eye(4)  # noqa: N806
    T[:3, :3] = quat_to_R(row['gt_qw'], row['gt_qx'], row['gt_qy'], row['gt_qz'])
    T[:3, 3] = [row['gt_e_m'], row['gt_n_m'], row['gt_u_m']]
    return T


def read_rgb(path: Path) -> np.ndarray:
    """Read an image file as RGB uint8."""
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]


def test_folder_layout(world):
    """world.json, frames.csv and images follow the dataset format."""
    doc = json.loads((world / 'world.json').read_text())
    for key in ('name', 'datum', 'utm_epsg', 'preset', 'seed', 'satellite',
                'satellite_m_per_px', 'images_dir', 'ground_height_m'):
        assert key in doc
    assert doc['utm_epsg'] == utm_epsg_for(doc['datum']['lat_deg'], doc['datum']['lon_deg'])
    assert doc['seed'] == SEED and doc['preset'] == 'tiny'
    assert len(doc['scene']['buildings']) >= 5
    assert all(5.0 <= b['height_m'] <= 15.0 for b in doc['scene']['buildings'])
    with open(world / 'frames.csv') as f:
        assert tuple(next(csv.reader(f))) == FRAMES_COLUMNS
    rows = read_frames(world)
    assert sum(r['kind'] == 'ground' for r in rows) == 10
    assert sum(r['kind'] == 'aerial' for r in rows) == 10
    stamps = [r['stamp_ns'] for r in rows]
    assert stamps == sorted(stamps)
    assert rows[0]['vehicle'] != rows[1]['vehicle']  # the two streams are interleaved
    for r in rows:
        img = read_rgb(world / 'images' / r['name'])
        assert img.shape == (r['height_px'], r['width_px'], 3)
        if r['kind'] == 'ground':
            assert 1.5 <= r['altitude_agl_m'] <= 2.5
        else:
            assert 15.0 <= r['altitude_agl_m'] <= 120.0
        # Geodetic ground truth agrees with the ENU ground truth.
        frame = LocalFrame(_datum(doc))
        e, n, u = frame.lla_to_enu(r['gt_lat_deg'], r['gt_lon_deg'], r['gt_alt_m'])
        assert np.allclose([e, n, u], [r['gt_e_m'], r['gt_n_m'], r['gt_u_m']], atol=0.01)


def _datum(doc):
    """Return the Datum of a world.json."""
    from cvdsfm_ros.core.geodesy import Datum
    d = doc['datum']
    return Datum(d['lat_deg'], d['lon_deg'], d['alt_m'])


def _sample_surface_points(scene, rng, n_ground=400, n_wall=400):
    """Random points on the ground and on building faces, with their box and face ids."""
    h = scene.half_m
    g = np.column_stack([rng.uniform(-h, h, n_ground), rng.uniform(-h, h, n_ground),
                         np.zeros(n_ground)])
    bld = scene.boxes_of(BUILDING)
    b = rng.choice(bld, n_wall)
    face = rng.integers(0, 6, n_wall)
    face[face == 4] = TOP_FACE  # no bottoms
    lo, hi = scene.box_lo[b].astype(float), scene.box_hi[b].astype(float)
    p = lo + (hi - lo) * rng.uniform(0.02, 0.98, (n_wall, 3))
    axis = face // 2
    rows = np.arange(n_wall)
    p[rows, axis] = np.where((face % 2 == 0)[:, None], lo, hi)[rows, axis]
    pts = np.vstack([g, p])
    box = np.concatenate([np.full(n_ground, -1), b])
    faces = np.concatenate([np.full(n_ground, 6), face])
    return pts, box, faces


def _agreement(scene, rows, world, shift_m=0.0, seed=0):
    """Share of visible world points whose pixel has the colour of the surface there."""
    rng = np.random.default_rng(seed)
    pts, box, face = _sample_surface_points(scene, rng)
    pts_enu = scene.layout_to_enu(pts)
    agree = total = 0
    for r in rows:
        T = pose_of(r)  # noqa: N806
        T[0, 3] += shift_m
        img = read_rgb(world / 'images' / r['name']).astype(float) / 255
        R, c = T[:3, :3], T[:3, 3]  # noqa: N806
        pc = (pts_enu - c) @ R
        z = pc[:, 2]
        front = z > 0.5
        u = r['fx_px'] * pc[:, 0] / np.where(front, z, 1) + r['cx_px']
        v = r['fy_px'] * pc[:, 1] / np.where(front, z, 1) + r['cy_px']
        inside = front & (u > 1) & (v > 1) & (u < r['width_px'] - 2) & (v < r['height_px'] - 2)
        if not inside.any():
            continue
        # Visibility: the ray to the point must not hit anything earlier.
        c_lay = scene.enu_to_layout(c).astype(np.float32)
        d = (pts[inside] - c_lay).astype(np.float32)
        dist = np.linalg.norm(d, axis=1)
        d /= dist[:, None]
        t, _, _ = render.cast_block(scene, c_lay, d[None], [None] * len(scene.box_lo))
        vis = np.abs(t[0] - dist) < 0.02 + 1e-3 * dist
        idx = np.flatnonzero(inside)[vis]
        if len(idx) == 0:
            continue
        f = face[idx]
        w = render.footprint(scene, d[vis], dist[vis], f, z[idx] / dist[vis] / r['fx_px'])
        alb = materials.surface_albedo(scene, pts[idx].astype(np.float32), box[idx], f, w)
        want = materials.shade(scene, alb, f, np.ones(len(idx), np.float32))
        got = img[np.round(v[idx]).astype(int), np.round(u[idx]).astype(int)]
        agree += int((np.abs(got - want).mean(axis=1) < 0.08).sum())
        total += len(idx)
    return agree / max(total, 1), total


def test_rendered_pixels_show_the_surface_they_look_at(world):
    """World points projected with the written K and T_map_cam land on their own colour."""
    scene = load_scene(world)
    rows = read_frames(world)
    share, total = _agreement(scene, rows, world)
    assert total > 300
    assert share > 0.8, f'only {share:.2f} of {total} projected points match the render'
    # The check can fail: the same points with the poses off by two metres match far less.
    shifted, _ = _agreement(scene, rows, world, shift_m=2.0)
    assert shifted < share - 0.25


def test_bags_hold_the_folder(world):
    """Both bags hold exactly the folder's images, intrinsics, fixes and stamps."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    rows = read_frames(world)
    doc = json.loads((world / 'world.json').read_text())
    frame = LocalFrame(_datum(doc))
    for bag in ('bag_mcap', 'bag_sqlite3'):
        with Reader(world / bag) as reader:
            topics = {c.topic for c in reader.connections}
            assert topics == {f'/{v}/{t}' for v in ('ground0', 'drone0')
                              for t in ('image', 'camera_info', 'fix', 'heading', 'height')}
            images, infos, fixes, headings, heights, times = [], [], [], [], [], []
            for conn, stamp, raw in reader.messages():
                msg = ts.deserialize_cdr(raw, conn.msgtype)
                times.append(stamp)
                key = (conn.topic.split('/')[1], msg.header.stamp.sec * 10 ** 9
                       + msg.header.stamp.nanosec)
                assert key[1] == stamp
                if conn.topic.endswith('/image'):
                    images.append((key, msg))
                elif conn.topic.endswith('/camera_info'):
                    infos.append((key, msg))
                elif conn.topic.endswith('/heading'):
                    headings.append((key, msg))
                elif conn.topic.endswith('/height'):
                    heights.append((key, msg))
                else:
                    fixes.append((key, msg))
        assert times == sorted(times)
        assert [k for k, _ in images] == [(r['vehicle'], r['stamp_ns']) for r in rows]
        assert len(headings) == len(rows)
        # the camera's height above the ground, as frames.csv and cvdsfm run have it
        assert [k for k, _ in heights] == [(r['vehicle'], r['stamp_ns']) for r in rows]
        assert np.allclose([m.range for _, m in heights],
                           [float(r['altitude_agl_m']) for r in rows], atol=1e-3)
        for (key, img), (_, info), (_, fix), (_, imu), r in zip(images, infos, fixes,
                                                                headings, rows):
            q = imu.orientation  # a yaw-only body orientation: the compass heading
            assert abs(gnss.wrap_angle(2 * np.arctan2(q.z, q.w) - r['heading_rad'])) < 1e-6
            assert np.isclose(np.sqrt(imu.orientation_covariance[8]), r['heading_sigma_rad'])
            want = read_rgb(world / 'images' / r['name'])
            assert img.encoding == 'rgb8' and img.header.frame_id == f'{r["vehicle"]}' \
                '/camera_optical'
            got = np.asarray(img.data, np.uint8).reshape(img.height, img.width, 3)
            assert np.array_equal(got, want)
            assert np.allclose(info.k.reshape(3, 3), [[r['fx_px'], 0, r['cx_px']],
                                                      [0, r['fy_px'], r['cy_px']], [0, 0, 1]])
            e, n, u = frame.lla_to_enu(fix.latitude, fix.longitude, fix.altitude)
            assert np.allclose([e, n, u], [r['gps_e_m'], r['gps_n_m'], r['gps_u_m']],
                               atol=1e-3)
            assert fix.position_covariance_type == 2
            assert math.isclose(fix.position_covariance[0], r['gps_sigma_h_m'] ** 2)
            assert math.isclose(fix.position_covariance[8], r['gps_sigma_v_m'] ** 2)


def test_geotiff_pixels_map_to_their_nadir_colour(world, tmp_path):
    """A GeoTIFF pixel, through its geotransform and the LocalFrame, shows its ENU point."""
    scene = load_scene(world)
    doc = json.loads((world / 'world.json').read_text())
    frame = LocalFrame(_datum(doc))
    with rasterio.open(world / 'satellite.tif') as ds:
        assert ds.crs.to_epsg() == doc['utm_epsg'] and ds.count == 3
        assert math.isclose(ds.res[0], doc['satellite_m_per_px'])
        written = np.moveaxis(ds.read(), 0, -1)
        x, y = frame.enu_to_utm(np.array([-30.0, 30.0]), np.array([-30.0, 30.0]))
        assert ds.bounds.left < x[0] and ds.bounds.right > x[1]
        assert ds.bounds.bottom < y[0] and ds.bounds.top > y[1]
    # Without appearance change the raster is the nadir render at its pixels' ENU points.
    path = tmp_path / 'clean.tif'
    write_geotiff(path, render_ortho(scene, m_per_px=0.3, change=0.0))
    rng = np.random.default_rng(0)
    with rasterio.open(path) as ds:
        clean = np.moveaxis(ds.read(), 0, -1)
        rows, cols = rng.integers(0, ds.height, 300), rng.integers(0, ds.width, 300)
        xs, ys = rasterio.transform.xy(ds.transform, rows, cols, offset='center')
    e, n, _ = frame.utm_to_enu(np.asarray(xs), np.asarray(ys))
    want = render.render_nadir(scene, np.asarray(e)[None], np.asarray(n)[None], 0.3)[0]
    got = clean[rows, cols].astype(float) / 255
    assert np.abs(got - want).max() < 2.5 / 255
    # A roof centre is roof-coloured, not ground-coloured, in the raster.
    b = doc['scene']['buildings'][0]
    xb, yb = frame.enu_to_utm(*np.array(b['centre_enu_m']))
    with rasterio.open(path) as ds:
        rr, cc = rasterio.transform.rowcol(ds.transform, float(xb), float(yb))
    lay = scene.enu_to_layout(np.array([*b['centre_enu_m'], 0.0]))
    roof = materials.roof_albedo(scene, np.array([b['id']]), np.array([lay[0]], np.float32),
                                 np.array([lay[1]], np.float32), np.array([0.3], np.float32))
    assert np.abs(clean[rr, cc] / 255 - roof[0]).mean() < 0.15
    # The written orthophoto differs from the clean one, but is still the same place.
    diff = np.abs(written.astype(float) - clean.astype(float)).mean()
    corr = np.corrcoef(written.mean(-1).ravel(), clean.mean(-1).ravel())[0, 1]
    assert diff > 3 and corr > 0.6


def test_same_seed_same_world(world, tmp_path):
    """The same seed reproduces the images and metadata; another seed does not."""
    again = tmp_path / 'again'
    assert main(['synth', str(again), '--preset', 'tiny', '--seed', str(SEED), '--no-bag',
                 '--no-progress']) == 0
    assert (world / 'frames.csv').read_text() == (again / 'frames.csv').read_text()
    for r in read_frames(world):
        assert (world / 'images' / r['name']).read_bytes() == \
            (again / 'images' / r['name']).read_bytes()
    other = build_scene(PRESETS['tiny'], SEED + 1)
    assert not np.array_equal(other.box_lo, load_scene(world).box_lo)


def test_gnss_noise_statistics():
    """Simulated fixes have the configured sigmas, outlier rate and heading noise."""
    rng = np.random.default_rng(0)
    n = 20000
    model = gnss.NoiseModel(3.0, 5.0, 0.05, (10.0, 20.0), math.radians(5.0))
    truth = np.zeros((n, 3))
    fx = gnss.simulate(rng, truth, np.zeros(n), np.arange(n) * 500_000_000, model)
    err = fx.enu_m - truth
    inl = ~fx.outlier
    assert abs(fx.outlier.mean() - 0.05) < 0.01
    assert np.allclose(err[inl, :2].std(axis=0), 3.0, rtol=0.05)
    assert math.isclose(err[:, 2].std(), 5.0, rel_tol=0.05)
    assert math.isclose(np.degrees(fx.heading_rad.std()), 5.0, rel_tol=0.05)
    big = np.hypot(err[fx.outlier, 0], err[fx.outlier, 1])
    assert big.min() > 10.0 - 4 * 3.0 and np.median(big) > 12.0
    # Gauss-Markov errors keep the sigma and are correlated over the time constant.
    model_c = gnss.NoiseModel(1.0, 2.0, 0.0, (5.0, 10.0), 0.1, correlation_s=10.0)
    fc = gnss.simulate(rng, truth, np.zeros(n), np.arange(n) * 500_000_000, model_c)
    e = fc.enu_m[:, 0]
    assert math.isclose(e.std(), 1.0, rel_tol=0.15)
    assert math.isclose(np.corrcoef(e[:-1], e[1:])[0, 1], math.exp(-0.05), abs_tol=0.02)


def test_world_fixes_and_headings_are_near_truth(world):
    """The written GPS and headings deviate from the truth by plausible amounts."""
    rows = read_frames(world)
    for r in rows:
        err = math.hypot(r['gps_e_m'] - r['gt_e_m'], r['gps_n_m'] - r['gt_n_m'])
        assert err < 5 * r['gps_sigma_h_m'] + 20.0
        yaw = yaw_of_rotation(pose_of(r)[:3, :3])
        d = gnss.wrap_angle(r['heading_rad'] - yaw)
        assert abs(d) < 5 * r['heading_sigma_rad']


def test_camera_geometry():
    """Poses are rotations, cameras look where configured, quaternions round-trip."""
    cfg = PRESETS['tiny']
    scene = build_scene(cfg, 0)
    for s in all_samples(scene, np.random.default_rng(0)):
        R = s.T_map_cam[:3, :3]  # noqa: N806
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert np.allclose(quat_to_R(*quat_wxyz(R)), R, atol=1e-9)
        pitch = math.degrees(math.asin(R[2, 2]))
        if s.kind == 'ground':
            assert -12 < pitch < 2
        else:
            assert -91 < pitch < -25


def test_prefiltered_primitives_average_out():
    """Wide filters give the mean of stripes and noise instead of aliased samples."""
    x = np.linspace(0, 50, 5001).astype(np.float32)
    fine = textures.pulse_train(x, 1.0, 0.3, np.full_like(x, 1e-4))
    assert math.isclose(fine.mean(), 0.3, abs_tol=0.01)
    coarse = textures.pulse_train(x, 1.0, 0.3, np.full_like(x, 10.0))
    assert np.allclose(coarse, 0.3, atol=0.01)
    w_fine, w_coarse = np.full_like(x, 0.001), np.full_like(x, 8.0)
    n_fine = textures.fbm(x, x * 0.3, w_fine, 4.0, 0.05, 1)
    n_coarse = textures.fbm(x, x * 0.3, w_coarse, 4.0, 0.05, 1)
    assert n_fine.std() > 0.05 and n_coarse.std() < 1e-6


def test_cli_errors(world, tmp_path, capsys):
    """A non-empty output folder, a bad preset or a bad override exit 2 with one line."""
    assert main(['synth', str(world), '--preset', 'tiny']) == 2
    assert 'not empty' in capsys.readouterr().err
    assert main(['synth', str(tmp_path / 'x'), '--preset', 'huge']) == 2
    assert 'unknown preset' in capsys.readouterr().err
    assert main(['synth', str(tmp_path / 'y'), '--preset', 'tiny', '--set',
                 'satellite_m_per_px=2']) == 2
    assert 'satellite_m_per_px' in capsys.readouterr().err


def test_presets_are_selectable():
    """Every preset builds a scene; large and default keep the brief's building counts."""
    minimum = {'tiny': 5, 'tiny_high_datum': 5, 'small': 8}  # the small worlds fit fewer buildings
    for name, cfg in PRESETS.items():
        scene = build_scene(replace(cfg, ground_num_frames=0, drone_num_frames=0), 0)
        n = len(scene.boxes_of(BUILDING))
        assert n >= minimum.get(name, 15), name


def test_project_loader_reads_the_world(world):
    """cvdsfm_ros.core.dataset_io loads the folder with poses, intrinsics and GPS."""
    from cvdsfm_ros.core.dataset_io import load_dataset

    ds = load_dataset(world)
    rows = read_frames(world)
    assert [f.name for f in ds.frames] == [r['name'] for r in rows]
    assert ds.ortho_path is not None and ds.ortho_path.name == 'satellite.tif'
    for f, r in zip(ds.frames, rows):
        assert ds.image_path(f).is_file()
        assert np.allclose(f.T_map_cam, pose_of(r), atol=1e-9)
        assert np.allclose(f.gps_enu_m, [r['gps_e_m'], r['gps_n_m'], r['gps_u_m']])


def test_compressed_bag(tmp_path):
    """--compressed writes png CompressedImage messages that decode to the folder's images."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    out = tmp_path / 'c'
    assert main(['synth', str(out), '--preset', 'tiny', '--compressed', '--no-progress',
                 '--set', 'ground_num_frames=2', '--set', 'drone_num_frames=2',
                 '--set', 'satellite_m_per_px=0.5']) == 0
    ts = get_typestore(Stores.ROS2_JAZZY)
    names = sorted(p.name for p in (out / 'images').iterdir())
    with Reader(out / 'bag_mcap') as reader:
        conns = [c for c in reader.connections if c.topic.endswith('/image/compressed')]
        assert len(conns) == 2
        got = []
        for conn, _, raw in reader.messages(connections=conns):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            assert 'png' in msg.format
            rgb = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
            got.append(rgb)
    rows = read_frames(out)
    assert len(got) == len(rows) == len(names) == 4
    for rgb, r in zip(got, rows):
        assert np.array_equal(rgb, read_rgb(out / 'images' / r['name']))


def test_prefiltered_render_matches_supersampling():
    """One prefiltered ray per pixel is close to 9 rays per pixel and adds no aliasing."""
    cfg = PRESETS['tiny']
    out = {}
    for ss in (1, 3):
        scene = build_scene(replace(cfg, supersample=ss), 0)
        s = [s for s in all_samples(scene, np.random.default_rng(0)) if s.kind == 'ground'][3]
        out[ss] = render.render_view(scene, s.intrinsics, s.T_map_cam).astype(float) / 255
    assert np.abs(out[1] - out[3]).mean() < 0.025
    h = out[1].shape[0]
    far = slice(h // 2, h // 2 + 20)  # ground just below the horizon

    def detail(img):
        return np.abs(np.diff(img[far].mean(-1), axis=1)).mean()

    assert detail(out[1]) < 1.2 * detail(out[3])


def test_fleet_world(tmp_path):
    """Fleet worlds: a namespace, focal and start per vehicle; vehicle 0 flies as alone.

    ``--ground-vehicles`` / ``--drones`` add vehicles; the first of each kind has the poses it
    has in the one-vehicle world.
    """
    from rosbags.rosbag2 import Reader
    small = ['--preset', 'tiny', '--no-progress', '--seed', str(SEED), '--set',
             'ground_num_frames=3', '--set', 'drone_num_frames=3', '--set',
             'satellite_m_per_px=0.5']
    assert main(['synth', str(tmp_path / 'one'), '--no-bag', *small]) == 0
    assert main(['synth', str(tmp_path / 'fleet'), '--ground-vehicles', '2', '--drones', '2',
                 *small]) == 0
    rows = read_frames(tmp_path / 'fleet')
    vehicles = sorted({r['vehicle'] for r in rows})
    assert vehicles == ['drone0', 'drone1', 'ground0', 'ground1'] and len(rows) == 12
    world = json.loads((tmp_path / 'fleet' / 'world.json').read_text())
    assert sorted(world['vehicles']) == vehicles
    focal = {v: {r['fx_px'] for r in rows if r['vehicle'] == v} for v in vehicles}
    assert all(len(f) == 1 for f in focal.values())
    assert len({f.pop() for f in focal.values()}) == 4  # a camera model per vehicle
    first = {v: min(r['stamp_ns'] for r in rows if r['vehicle'] == v) for v in vehicles}
    last = {v: max(r['stamp_ns'] for r in rows if r['vehicle'] == v) for v in vehicles}
    assert first['ground1'] > first['ground0'] and first['drone1'] > first['drone0']
    assert max(first.values()) < min(last.values())  # the streams overlap in time
    one = {r['name']: r for r in read_frames(tmp_path / 'one')}
    for r in rows:
        if r['vehicle'] in ('ground0', 'drone0'):
            assert np.allclose(pose_of(r), pose_of(one[r['name']]))
    far = [np.linalg.norm(pose_of(r)[:3, 3] - pose_of(s)[:3, 3]) for r in rows for s in rows
           if r['vehicle'] == 'ground1' and s['vehicle'] == 'ground0'
           and r['name'][-10:] == s['name'][-10:]]
    assert min(far) > 1.0  # another start on the route
    with Reader(tmp_path / 'fleet' / 'bag_mcap') as reader:
        topics = {c.topic for c in reader.connections}
    assert {f'/{v}/image' for v in vehicles} <= topics
    assert {f'/{v}/fix' for v in vehicles} <= topics
