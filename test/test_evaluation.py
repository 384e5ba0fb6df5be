"""Tests of the evaluation (paper metrics and more), pose IO and ``cvdsfm eval``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cvdsfm_ros.cli import main
from cvdsfm_ros.core.dataset_io import write_frames_csv
from cvdsfm_ros.core.evaluation import (evaluate, render_markdown, sigma_fraction_expected,
                                        umeyama, wrap_angle_rad)
from cvdsfm_ros.core.geodesy import Datum
from cvdsfm_ros.core.poses_io import (PoseEstimate, PosesError, pose_typestore, quat_to_rot,
                                      read_colmap, read_estimates, read_mcap, rot_to_quat,
                                      write_poses_csv, write_poses_tum)
from cvdsfm_ros.core.types import AERIAL, GROUND, Dataset, Frame, yaw_of_rotation

R_GROUND_EAST = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_NADIR_NORTH_UP = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def rot_z(a: float) -> np.ndarray:
    """Rotation about the map's up axis."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Draw a random proper rotation."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def make_dataset(n_ground: int = 8, n_aerial: int = 6, seed: int = 0) -> Dataset:
    """Build an in-memory dataset with exact poses of both kinds."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n_ground + n_aerial):
        kind = GROUND if i < n_ground else AERIAL
        T = np.eye(4)  # noqa: N806
        base = R_GROUND_EAST if kind == GROUND else R_NADIR_NORTH_UP
        T[:3, :3] = rot_z(rng.uniform(-math.pi, math.pi)) @ base
        T[:3, 3] = [rng.uniform(-50, 50), rng.uniform(-50, 50),
                    1.6 if kind == GROUND else rng.uniform(30, 60)]
        frames.append(Frame(f'{kind}0_{i:06d}.png', kind, f'{kind}0', (i + 1) * 10 ** 9,
                            T_map_cam=T))
    return Dataset('mem', Path('/nonexistent'), Datum(40.0, -74.0, 0.0), frames)


def truth_estimates(ds: Dataset, **kw) -> list:
    """Ground truth turned into estimates."""
    return [PoseEstimate(f.name, f.kind, f.vehicle, f.stamp_ns, f.gt_enu_m.copy(),
                         f.T_map_cam[:3, :3].copy(), **kw) for f in ds.frames]


def test_truth_against_itself_is_perfect():
    """Ground truth scored against itself: zero error, full coverage."""
    ds = make_dataset()
    d = evaluate(truth_estimates(ds), ds, reprojection_px=0.5).to_dict()
    assert d['coverage'] == {AERIAL: 1.0, GROUND: 1.0, 'total': 1.0}
    assert d['registered'] == d['input'] == len(ds.frames)
    for key in ('min', 'mean', 'max', 'rmse'):
        assert d['aligned_error_m'][key] == pytest.approx(0.0, abs=1e-9)
    assert d['absolute_horizontal_m']['p95'] == pytest.approx(0.0, abs=1e-12)
    assert d['absolute_vertical_m']['median'] == pytest.approx(0.0, abs=1e-12)
    assert d['yaw_error_deg']['median'] == pytest.approx(0.0, abs=1e-6)
    assert d['reprojection_px'] == 0.5
    assert d['alignment']['scale'] == pytest.approx(1.0)
    assert d['per_kind'][AERIAL]['input'] == 6 and d['per_kind'][GROUND]['estimated'] == 8


def test_similarity_is_recovered():
    """A known Sim(3) of the truth: alignment undoes it; absolute error stays large."""
    ds = make_dataset()
    rng = np.random.default_rng(3)
    s, R, t = 2.5, random_rotation(rng), np.array([100.0, -40.0, 7.0])  # noqa: N806
    est = truth_estimates(ds)
    for e in est:
        e.position_m = s * R @ e.position_m + t
    rep = evaluate(est, ds)
    a = rep.alignment
    assert a.scale == pytest.approx(1.0 / s, rel=1e-9)
    np.testing.assert_allclose(a.R, R.T, atol=1e-9)
    np.testing.assert_allclose(a.t, -R.T @ t / s, atol=1e-7)
    d = rep.to_dict()
    assert d['aligned_error_m']['max'] < 1e-7
    assert d['absolute_horizontal_m']['median'] > 10.0
    # direct check of umeyama with noise: close to the true transform
    src = rng.normal(size=(50, 3)) * 20
    dst = s * src @ R.T + t + rng.normal(scale=0.01, size=src.shape)
    sim = umeyama(src, dst)
    assert sim.scale == pytest.approx(s, rel=1e-3)
    np.testing.assert_allclose(sim.R, R, atol=1e-3)


def test_partial_coverage_per_kind():
    """Coverage counts estimated / input per kind."""
    ds = make_dataset(n_ground=8, n_aerial=6)
    est = truth_estimates(ds)
    keep = [e for e in est if e.name.startswith('ground')][:2] + \
        [e for e in est if e.name.startswith('aerial')][:6]
    keep[-1].mode = 'prior_only'
    d = evaluate(keep, ds).to_dict()
    assert d['coverage'][GROUND] == pytest.approx(2 / 8)
    assert d['coverage'][AERIAL] == pytest.approx(6 / 6)
    assert d['coverage']['total'] == pytest.approx(8 / 14)
    assert d['estimated'] == 8 and d['registered'] == 7
    assert d['per_mode']['prior_only']['estimated'] == 1
    assert d['per_mode']['registered']['estimated'] == 7
    assert d['per_kind'][GROUND]['coverage'] == pytest.approx(0.25)


def test_yaw_wraps_around():
    """179 deg vs -179 deg is 2 degrees apart, for forward and nadir cameras."""
    assert abs(wrap_angle_rad(math.radians(358.0))) == pytest.approx(math.radians(2.0))
    ds = make_dataset(n_ground=1, n_aerial=1)
    for f, base in zip(ds.frames, (R_GROUND_EAST, R_NADIR_NORTH_UP)):
        f.T_map_cam[:3, :3] = rot_z(math.radians(179.0)) @ base
    est = truth_estimates(ds)
    for e, base in zip(est, (R_GROUND_EAST, R_NADIR_NORTH_UP)):
        e.R_map_cam = rot_z(math.radians(-179.0)) @ base
    d = evaluate(est, ds).to_dict()
    assert d['yaw_error_deg']['median'] == pytest.approx(2.0, abs=1e-6)
    assert d['yaw_error_deg']['max'] == pytest.approx(2.0, abs=1e-6)


def test_sigma_coverage_of_gaussian_errors():
    """Errors drawn from the reported covariance fall in 1/2/3 sigma ~39/86/99 % of times."""
    n = 3000
    rng = np.random.default_rng(11)
    frames = [Frame(f'g{i}.png', GROUND, 'g', i + 1, gt_enu_m=np.array([i * 0.1, 0.0, 0.0]))
              for i in range(n)]
    ds = Dataset('gauss', Path('/x'), Datum(0.0, 0.0), frames)
    est = []
    for f in frames:
        a = rng.uniform(0, math.pi)
        r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        c2 = r @ np.diag([rng.uniform(0.5, 4.0), rng.uniform(0.1, 1.0)]) ** 2 @ r.T
        cov = np.eye(3)
        cov[:2, :2] = c2
        d = np.r_[rng.multivariate_normal(np.zeros(2), c2), 0.0]
        est.append(PoseEstimate(f.name, '', '', -1, f.gt_enu_m + d, cov_xyz=cov))
    sc = evaluate(est, ds).to_dict()['sigma_coverage']
    assert sc['n'] == n
    for k, expected in ((1, 0.393), (2, 0.865), (3, 0.989)):
        assert sc['expected'][str(k)] == pytest.approx(expected, abs=1e-3)
        assert sc['fraction'][str(k)] == pytest.approx(sigma_fraction_expected(k), abs=0.03)
    # overconfident covariances (errors 3x larger) are caught
    for e in est:
        e.cov_xyz = e.cov_xyz / 9.0
    assert evaluate(est, ds).to_dict()['sigma_coverage']['fraction']['1'] < 0.1


def test_yaw_error_is_the_turn_about_the_vertical_at_any_tilt():
    """A tilt error of a near-nadir camera is no yaw error; a turn about the vertical is."""
    def rot(axis: np.ndarray, a: float) -> np.ndarray:
        k = np.asarray(axis, float) / np.linalg.norm(axis)
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx

    ds = make_dataset(n_ground=0, n_aerial=1)
    true = rot([1, 0, 0], math.radians(3.0)) @ R_NADIR_NORTH_UP  # 3 deg from nadir
    ds.frames[0].T_map_cam[:3, :3] = true
    est = truth_estimates(ds)
    est[0].R_map_cam = rot([0, 1, 0], math.radians(0.5)) @ true  # tilt error across it
    axis = np.degrees(wrap_angle_rad(yaw_of_rotation(est[0].R_map_cam) - yaw_of_rotation(true)))
    assert abs(axis) > 5.0  # the optical axis' azimuth swings
    assert evaluate(est, ds).to_dict()['yaw_error_deg']['max'] < 0.01
    est[0].R_map_cam = rot([0, 0, 1], math.radians(-1.5)) @ est[0].R_map_cam
    assert evaluate(est, ds).to_dict()['yaw_error_deg']['max'] == pytest.approx(1.5, abs=0.01)


def test_yaw_sigma_coverage_of_gaussian_yaw_errors():
    """Yaw errors drawn from the published yaw variance: ~68/95/99.7 % within 1/2/3 sigma."""
    n = 3000
    rng = np.random.default_rng(12)
    frames, est = [], []

    def rz(a: float) -> np.ndarray:
        return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                         [0.0, 0.0, 1.0]])

    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # axis along x
    for i in range(n):
        T = np.eye(4)  # noqa: N806
        T[:3, :3] = rz(rng.uniform(-math.pi, math.pi)) @ level
        T[:3, 3] = [i * 0.1, 0.0, 0.0]
        frames.append(Frame(f'g{i}.png', GROUND, 'g', i + 1, gt_enu_m=T[:3, 3].copy(),
                            T_map_cam=T))
        sigma = rng.uniform(0.005, 0.1)
        R = rz(rng.normal(0.0, sigma)) @ T[:3, :3]  # noqa: N806
        est.append(PoseEstimate(f'g{i}.png', '', '', -1, T[:3, 3].copy(), R_map_cam=R,
                                var_yaw_rad2=sigma ** 2))
    ds = Dataset('gauss', Path('/x'), Datum(0.0, 0.0), frames)
    d = evaluate(est, ds).to_dict()
    sc = d['yaw_sigma_coverage']
    assert sc['n'] == n
    for k, expected in ((1, 0.683), (2, 0.954), (3, 0.997)):
        assert sc['expected'][str(k)] == pytest.approx(expected, abs=1e-3)
        assert sc['fraction'][str(k)] == pytest.approx(expected, abs=0.03)
    assert 'yaw in 1/2/3 sigma' in render_markdown(d)
    for e in est:  # over-confident yaw sigmas (3x too small) are caught
        e.var_yaw_rad2 /= 9.0
    assert evaluate(est, ds).to_dict()['yaw_sigma_coverage']['fraction']['1'] < 0.35


def test_repeated_estimates_log_one_line(caplog):
    """A recording that republishes each image's refinements: the last counts, one log line."""
    ds = make_dataset()
    est = truth_estimates(ds)
    with caplog.at_level('INFO', logger='cvdsfm_ros'):
        d = evaluate(est * 5, ds).to_dict()
    assert d['estimated'] == len(est)
    lines = [r for r in caplog.records if 'more than once' in r.getMessage()]
    assert len(lines) == 1 and f'{len(est)} image(s)' in lines[0].getMessage()


def test_edge_cases_do_not_crash(caplog):
    """<3 estimates, NaNs and unknown names give nulls and warnings, not exceptions."""
    ds = make_dataset()
    est = truth_estimates(ds)[:2]
    est.append(PoseEstimate('not_in_dataset.png', '', '', -1, np.zeros(3)))
    est.append(PoseEstimate(ds.frames[5].name, '', '', -1, np.array([np.nan, 0.0, 0.0])))
    rep = evaluate(est, ds)
    d = json.loads(rep.to_json())
    assert d['alignment'] is None
    assert d['aligned_error_m'] == {'min': None, 'mean': None, 'max': None, 'rmse': None}
    assert d['estimated'] == 2
    assert d['absolute_horizontal_m']['median'] == pytest.approx(0.0)
    assert set(d['ignored']) == {'not_in_dataset.png', ds.frames[5].name}
    assert 'ignored' in caplog.text
    assert '| **total** |' in rep.to_markdown()
    empty = evaluate([], ds).to_dict()
    assert empty['coverage']['total'] == 0.0 and empty['sigma_coverage']['n'] == 0
    none = evaluate([], Dataset('e', Path('/x'), Datum(0, 0), [])).to_dict()
    assert none['coverage']['total'] is None


def test_match_by_stamp_and_image_id():
    """Unnamed estimates match by stamp (within tolerance), "<vehicle>/<stamp>" ids exactly."""
    ds = make_dataset(n_ground=3, n_aerial=3)
    est = truth_estimates(ds)
    est[0].name = ''
    est[0].stamp_ns += 500  # 0.5 us off: still matched
    est[1].name = f'{ds.frames[1].vehicle}/{ds.frames[1].stamp_ns}'
    est[2].name, est[2].stamp_ns = '', 123  # far from every stamp: ignored
    d = evaluate(est, ds).to_dict()
    assert d['estimated'] == 5 and len(d['ignored']) == 1


def test_quaternion_helpers():
    """rot_to_quat and quat_to_rot invert each other, also at 180 degrees."""
    rng = np.random.default_rng(0)
    for R in [random_rotation(rng) for _ in range(20)] + [R_NADIR_NORTH_UP, np.eye(3)]:  # noqa
        q = rot_to_quat(R)
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(quat_to_rot(*q), R, atol=1e-12)


def test_csv_and_tum_round_trip(tmp_path):
    """poses.csv keeps every field; TUM keeps stamps exactly, positions and rotations."""
    ds = make_dataset(n_ground=3, n_aerial=2)
    est = truth_estimates(ds, mode='prior_only')
    est[0].cov_xyz = np.array([[4.0, 0.5, 0.0], [0.5, 2.0, 0.0], [0.0, 0.0, 9.0]])
    est[0].var_yaw_rad2 = 0.01
    est[1].R_map_cam = None
    write_poses_csv(est, tmp_path / 'poses.csv')
    back = read_estimates(tmp_path / 'poses.csv')
    assert [b.name for b in back] == [e.name for e in est]
    for a, b in zip(est, back):
        assert (a.kind, a.vehicle, a.stamp_ns, a.mode) == (b.kind, b.vehicle, b.stamp_ns, b.mode)
        np.testing.assert_allclose(a.position_m, b.position_m, atol=1e-12)
    np.testing.assert_allclose(back[0].cov_xyz, est[0].cov_xyz)
    assert back[0].var_yaw_rad2 == 0.01 and back[2].cov_xyz is None
    assert back[1].R_map_cam is None
    np.testing.assert_allclose(back[2].R_map_cam, est[2].R_map_cam, atol=1e-12)
    write_poses_tum(est, tmp_path / 'poses.tum')
    tum = read_estimates(tmp_path / 'poses.tum')
    assert [t.stamp_ns for t in tum] == [e.stamp_ns for e in est]
    np.testing.assert_allclose(tum[3].position_m, est[3].position_m, atol=1e-12)
    np.testing.assert_allclose(tum[3].R_map_cam, est[3].R_map_cam, atol=1e-12)
    d = evaluate(tum, ds).to_dict()  # matched by stamp
    assert d['coverage']['total'] == 1.0 and d['aligned_error_m']['max'] < 1e-6
    # a run folder with poses.csv inside
    run = tmp_path / 'run'
    (run / 'out').mkdir(parents=True)
    write_poses_csv(est, run / 'out' / 'poses.csv')
    assert len(read_estimates(run)) == len(est)
    (tmp_path / 'bad.tum').write_text('1.0 2 3\n')
    with pytest.raises(PosesError, match='expected 8 values'):
        read_estimates(tmp_path / 'bad.tum')
    with pytest.raises(PosesError, match='unknown pose format'):
        read_estimates(_touch(tmp_path / 'x.json'))


def _touch(path: Path) -> Path:
    path.write_text('{}')
    return path


def test_colmap_model_is_read(tmp_path):
    """A COLMAP text model: camera centres and R_map_cam from cam_from_world."""
    rng = np.random.default_rng(5)
    model = tmp_path / 'sparse'
    model.mkdir()
    (model / 'cameras.txt').write_text('1 PINHOLE 640 480 500 500 320 240\n')
    truth, lines = {}, []
    for i in range(4):
        R_cw = random_rotation(rng)  # noqa: N806
        c = rng.normal(size=3) * 10
        t = -R_cw @ c
        vals = ' '.join(repr(float(v)) for v in (*rot_to_quat(R_cw), *t))
        lines += [f'{i + 1} {vals} 1 im{i}.png', '']
        truth[f'im{i}.png'] = (c, R_cw.T)
    (model / 'images.txt').write_text('\n'.join(lines) + '\n')
    (model / 'points3D.txt').write_text('')
    est = read_estimates(model)
    assert sorted(e.name for e in est) == sorted(truth)
    for e in est:
        c, R = truth[e.name]  # noqa: N806
        np.testing.assert_allclose(e.position_m, c, atol=1e-6)
        np.testing.assert_allclose(e.R_map_cam, R, atol=1e-6)
    assert len(read_colmap(model)) == 4
    with pytest.raises(PosesError):
        read_colmap(tmp_path / 'nothing')


def _write_pose_bag(path: Path, ds: Dataset, cov: np.ndarray) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    store = pose_typestore()
    cp = store.types['cvdsfm_ros/msg/CameraPose']
    pwc = store.types['geometry_msgs/msg/PoseWithCovariance']
    pose_t = store.types['geometry_msgs/msg/Pose']
    point_t = store.types['geometry_msgs/msg/Point']
    quat_t = store.types['geometry_msgs/msg/Quaternion']
    header_t = store.types['std_msgs/msg/Header']
    time_t = store.types['builtin_interfaces/msg/Time']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/cvdsfm/camera_pose', 'cvdsfm_ros/msg/CameraPose',
                                     typestore=store)
        for i, f in enumerate(ds.frames):
            qw, qx, qy, qz = rot_to_quat(f.T_map_cam[:3, :3])
            p = f.gt_enu_m
            sec, ns = divmod(f.stamp_ns, 10 ** 9)
            msg = cp(header=header_t(stamp=time_t(sec=sec, nanosec=ns), frame_id='map'),
                     image_id=f'{f.vehicle}/{f.stamp_ns}' if i % 2 else f.name,
                     vehicle=f.vehicle, kind=1 if f.kind == AERIAL else 0, mode=i % 2,
                     pose=pwc(pose=pose_t(position=point_t(x=p[0], y=p[1], z=p[2]),
                                          orientation=quat_t(x=qx, y=qy, z=qz, w=qw)),
                              covariance=cov.reshape(-1)),
                     num_observations=10)
            writer.write(conn, f.stamp_ns, store.serialize_cdr(msg, conn.msgtype))


def test_mcap_camera_pose_round_trip(tmp_path):
    """Messages of type CameraPose written with rosbags to MCAP are read back and scored."""
    ds = make_dataset(n_ground=3, n_aerial=3)
    cov = np.diag([4.0, 1.0, 9.0, 0.01, 0.01, 0.04])
    bag = tmp_path / 'bag'
    _write_pose_bag(bag, ds, cov)
    est = read_estimates(bag)
    assert len(est) == 6
    assert [e.mode for e in est] == ['registered', 'prior_only'] * 3
    assert [e.kind for e in est] == [f.kind for f in ds.frames]
    np.testing.assert_allclose(est[0].cov_xyz, np.diag([4.0, 1.0, 9.0]))
    assert est[0].var_yaw_rad2 == pytest.approx(0.04)
    np.testing.assert_allclose(est[4].R_map_cam, ds.frames[4].T_map_cam[:3, :3], atol=1e-12)
    mcap_file = next(bag.glob('*.mcap'))
    assert len(read_estimates(mcap_file)) == 6
    d = evaluate(est, ds).to_dict()
    assert d['coverage']['total'] == 1.0 and d['absolute_horizontal_m']['max'] < 1e-9
    assert d['per_mode']['prior_only']['estimated'] == 3
    with pytest.raises(PosesError, match='no cvdsfm_ros/msg/CameraPose'):
        read_mcap(bag, topic='/other')
    bare = tmp_path / 'bare'
    bare.mkdir()
    (bare / 'poses.mcap').write_bytes(mcap_file.read_bytes())  # no metadata.yaml
    assert [e.name for e in read_estimates(bare / 'poses.mcap')] == [e.name for e in est]


def test_mcap_pose_with_covariance_matched_by_stamp(tmp_path):
    """Recordings of PoseWithCovarianceStamped: vehicle from the topic, names from stamps."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ds = make_dataset(n_ground=2, n_aerial=2)
    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types  # noqa: N806
    msgtype = 'geometry_msgs/msg/PoseWithCovarianceStamped'
    with Writer(tmp_path / 'bag', version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/drone1/pose', msgtype, typestore=store)
        for f in ds.frames:
            sec, ns = divmod(f.stamp_ns, 10 ** 9)
            p = f.gt_enu_m + 1.0
            msg = T[msgtype](
                header=T['std_msgs/msg/Header'](
                    stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=ns), frame_id='map'),
                pose=T['geometry_msgs/msg/PoseWithCovariance'](
                    pose=T['geometry_msgs/msg/Pose'](
                        position=T['geometry_msgs/msg/Point'](x=p[0], y=p[1], z=p[2]),
                        orientation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0,
                                                                      w=1.0)),
                    covariance=np.zeros(36)))
            writer.write(conn, f.stamp_ns, store.serialize_cdr(msg, msgtype))
    est = read_estimates(tmp_path / 'bag')
    assert [e.vehicle for e in est] == ['drone1'] * 4 and est[0].cov_xyz is None
    d = evaluate(est, ds).to_dict()
    assert d['estimated'] == 4
    assert d['absolute_vertical_m']['median'] == pytest.approx(1.0)
    assert d['aligned_error_m']['max'] < 1e-9


def _world_folder(tmp_path: Path, ds: Dataset) -> Path:
    root = tmp_path / 'world'
    root.mkdir()
    (root / 'world.json').write_text(json.dumps({
        'name': 'cli', 'datum': {'lat_deg': ds.datum.lat_deg, 'lon_deg': ds.datum.lon_deg,
                                 'alt_m': ds.datum.alt_m}, 'satellite': 'satellite.tif'}))
    write_frames_csv(ds, root / 'frames.csv')
    return root


def test_cli_json_markdown_and_plot(tmp_path, capsys):
    """The CLI with --format json prints one JSON object with the documented keys."""
    ds = make_dataset()
    root = _world_folder(tmp_path, ds)
    rng = np.random.default_rng(2)
    est = truth_estimates(ds)[:-3]
    for e in est:
        e.position_m = e.position_m + rng.normal(scale=1.0, size=3)
        e.cov_xyz = np.eye(3)
    write_poses_csv(est, tmp_path / 'poses.csv')
    assert main(['eval', str(tmp_path / 'poses.csv'), str(root), '--format', 'json',
                 '--reprojection-px', '0.8', '--plot', str(tmp_path / 'top.png')]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ('coverage', 'aligned_error_m', 'absolute_horizontal_m', 'absolute_vertical_m',
                'yaw_error_deg', 'registered', 'input', 'reprojection_px', 'per_kind',
                'per_mode', 'sigma_coverage'):
        assert key in out
    assert set(out['coverage']) == {AERIAL, GROUND, 'total'}
    assert out['input'] == 14 and out['registered'] == 11 and out['reprojection_px'] == 0.8
    assert 0.5 < out['aligned_error_m']['rmse'] < 3.0
    assert (tmp_path / 'top.png').stat().st_size > 10_000
    assert (tmp_path / 'top.png').read_bytes()[:4] == b'\x89PNG'
    assert main(['eval', str(tmp_path / 'poses.csv'), str(root)]) == 0
    md = capsys.readouterr().out
    assert '| aerial |' in md and '| ground |' in md and 'coverage' in md


def test_cli_errors_are_one_line(tmp_path, capsys):
    """Missing estimate or dataset: non-zero exit and a one-line message."""
    ds = make_dataset(n_ground=2, n_aerial=2)
    root = _world_folder(tmp_path, ds)
    assert main(['eval', str(tmp_path / 'missing.csv'), str(root)]) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'missing.csv' in err
    write_poses_csv(truth_estimates(ds), tmp_path / 'poses.csv')
    assert main(['eval', str(tmp_path / 'poses.csv'), str(tmp_path / 'no_world')]) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'no_world' in err
    (tmp_path / 'weird.xyz').write_text('?')
    assert main(['eval', str(tmp_path / 'weird.xyz'), str(root)]) != 0
    assert 'unknown pose format' in capsys.readouterr().err


def test_yaw_of_nadir_fixture():
    """The nadir fixture's rotation has its image top pointing north (yaw 90 deg)."""
    assert yaw_of_rotation(R_NADIR_NORTH_UP) == pytest.approx(math.pi / 2)


def test_real_set_eval_with_ortho_plot(tmp_path, capsys):
    """The DJI set scored against noisy copies of its GPS, plotted over its ortho raster."""
    data = Path(__file__).resolve().parents[1].parent / 'shared' / 'data' / 'ci_brighton_small'
    if not (data / 'gt_gps.csv').is_file():
        pytest.skip(f'shared data {data} not present (beside the checkout)')
    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.evalplot import plot_top_view
    ds = load_dataset(data)
    rng = np.random.default_rng(4)
    est = [PoseEstimate(f.name, '', '', -1, f.gt_enu_m + rng.normal(scale=0.5, size=3),
                        cov_xyz=np.eye(3) * 0.25) for f in ds.frames[:12]]
    rep = evaluate(est, ds)
    d = rep.to_dict()
    assert d['coverage'][AERIAL] == pytest.approx(12 / 18) and d['coverage'][GROUND] is None
    assert 0.1 < d['aligned_error_m']['mean'] < 1.5
    out = plot_top_view(rep, ds, tmp_path / 'brighton.png')
    assert out.stat().st_size > 50_000  # the raster background makes the PNG big
    write_poses_csv(est, tmp_path / 'poses.csv')
    assert main(['eval', str(tmp_path / 'poses.csv'), str(data), '--format', 'json']) == 0
    assert json.loads(capsys.readouterr().out)['input'] == 18
