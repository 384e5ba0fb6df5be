"""The pitch and height a ground image's bird's-eye view is made with, offline and online.

Until this test the offline pipeline made every ground image's bird's-eye view level at the
configured 1.6 m (``crossview.ground.pitch_deg`` 0) whatever its gimbal, map pose or mount
said: on the real multi-altitude set, whose ground cameras look 15-25 deg down, it answered
for none of the 25 ground views.
"""

import dataclasses
import math

import numpy as np
import pytest

from conftest import shared_data
from cvdsfm_ros.core.crossview.ground import view_pitch_rad


def test_view_pitch_takes_the_measured_tilt_then_the_map_then_the_mount():
    """Check: the order of the sources, and None when nothing is known."""
    assert view_pitch_rad(-20.0, 0.3, 5.0) == pytest.approx(math.radians(20.0))
    assert view_pitch_rad(None, 0.3, 5.0) == pytest.approx(0.3)
    assert view_pitch_rad(None, None, 5.0) == pytest.approx(math.radians(5.0))
    assert view_pitch_rad(None, float('nan'), 5.0) == pytest.approx(math.radians(5.0))
    assert view_pitch_rad() is None


def test_map_pose_pitch_of_a_camera_looking_down():
    """Check: the pitch taken from a map pose, 30 deg below the horizon and straight down."""
    from cvdsfm_ros.core.features.ground_plane import tilt_of_rotation
    from cvdsfm_ros.core.synth.cameras import look_rotation
    assert tilt_of_rotation(look_rotation(0.7, math.radians(-30.0)))[0] == pytest.approx(
        math.radians(30.0))
    assert tilt_of_rotation(look_rotation(0.0, math.radians(-90.0)))[0] == pytest.approx(
        math.pi / 2)


class _Recorder:
    """A ground estimator that records what it was asked with."""

    name = 'ground_bev_correlation'

    def __init__(self):
        self.calls = []

    def estimate(self, image, intr, tile, kind, **kw):
        from cvdsfm_ros.core.crossview import CrossViewEstimate
        self.calls.append(kw)
        return CrossViewEstimate.invalid('recorder', self.name)


def test_pipeline_gives_the_ground_estimator_tilt_and_height():
    """Check: measured tilt and height go through; else the vehicle's map pose, then the mount."""
    from cvdsfm_ros.core.geodesy import Datum, LocalFrame
    from cvdsfm_ros.core.mapping.state import PoseResult, StepResult
    from cvdsfm_ros.core.pipeline import ImageInput, LocalizationPipeline, PipelineConfig
    from cvdsfm_ros.core.synth.cameras import look_rotation
    from cvdsfm_ros.core.tiles import Tile

    pipe = LocalizationPipeline(LocalFrame(Datum(50.0, 0.0)), None,
                                PipelineConfig(features='sift+nn'))
    rec = _Recorder()
    pipe.estimator = rec
    tile = Tile(np.zeros((64, 64, 3), np.uint8), np.ones((64, 64), bool), 'ENU',
                (-8.0, 0.25, 0.0, 8.0, 0.0, -0.25), 0.25, (0.0, 0.0))
    pipe.raster = type('R', (), {'m_per_px': 0.25, 'enu_bounds_m': (-8, -8, 8, 8),
                                 'crop': lambda self, c, size_px: tile})()
    img = np.zeros((48, 64, 3), np.uint8)

    def ask(**kw):
        pipe.cross_view(ImageInput(image_id='g', vehicle='ground0', kind='ground', stamp_ns=5,
                                   image=img, gps_enu_m=np.zeros(3), gps_sigma_m=3.0, **kw))
        return rec.calls[-1]

    got = ask(pitch_deg=-19.0, camera_height_m=1.75, mount_pitch_down_deg=5.0)
    assert got['pitch_rad'] == pytest.approx(math.radians(19.0)) and got['pitch_measured']
    assert got['altitude_m'] == pytest.approx(1.75)
    got = ask(mount_pitch_down_deg=5.0)
    assert got['pitch_rad'] == pytest.approx(math.radians(5.0)) and not got['pitch_measured']
    assert got['altitude_m'] == pytest.approx(pipe.mapper.cfg.ground_camera_height_m)
    # once the vehicle has a pose in the map, its pitch stands in for the mount's
    from cvdsfm_ros.core.mapping import ImageObservation
    pipe.mapper.add_image(ImageObservation('old', 'ground0', 'ground', 1, None, 64, 48,
                                           np.zeros((0, 2))))
    pose = np.eye(4)
    pose[:3, :3] = look_rotation(0.2, math.radians(-8.0))
    pipe.mapper.step = lambda: StepResult(changed={'old': PoseResult(pose, None, 'x', 0)})
    pipe._step()
    got = ask(mount_pitch_down_deg=5.0)
    assert got['pitch_rad'] == pytest.approx(math.radians(8.0))


def test_dev_set_ground_views_get_estimates_that_beat_gps():
    """Check: on the real set's 25 ground views, with GPS = truth + 3 m, through the pipeline.

    Each estimate is fused with its GPS as the mapper does (information-weighted); the fused
    positions must beat the GPS and lie within their fused ellipses. Measured with this
    version: 24 of 25 with an estimate, median error 1.39 m where their GPS is 3.89 m off;
    fused RMS 2.04 m against the GPS's 4.22 m, 96% within 3 sigma. The version before, which
    asked a distinct peak within the GPS window too: 13 of 25, median 1.3 m (the roads seen
    along their length had no distinct peak). The old level, 1.6 m bird's-eye view gave none.
    """
    import cv2

    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.pipeline import ImageInput, LocalizationPipeline, PipelineConfig

    ds = load_dataset(shared_data('brighton_multialt_dev'))
    pipe = LocalizationPipeline(ds.frame, str(ds.ortho_path), PipelineConfig(features='sift+nn'))
    rng = np.random.default_rng(0)
    err, gps_err, fused, gps_all, d2 = [], [], [], [], []
    for f in ds.frames:
        if f.kind != 'ground':
            continue
        gps = np.asarray(f.gt_enu_m, float) + rng.normal(0.0, 3.0, 3)
        img = cv2.imread(str(ds.image_path(f)))[..., ::-1].copy()
        est = pipe.cross_view(ImageInput(
            image_id=f.name, vehicle=f.vehicle, kind=f.kind, stamp_ns=f.stamp_ns, image=img,
            intrinsics=f.intrinsics, gps_enu_m=gps, gps_sigma_m=3.0, heading_rad=f.heading_rad,
            heading_sigma_rad=f.heading_sigma_rad, pitch_deg=f.pitch_deg, roll_deg=f.roll_deg,
            camera_height_m=f.camera_height_m))
        truth = np.asarray(f.gt_enu_m[:2], float)
        gps_all.append(float(np.hypot(*(gps[:2] - truth))))
        xy, cov = gps[:2], np.eye(2) * 9.0
        if est is not None and est.valid:
            err.append(float(np.hypot(est.x_m - truth[0], est.y_m - truth[1])))
            gps_err.append(gps_all[-1])
            info = np.linalg.inv(est.covariance[:2, :2])
            cov = np.linalg.inv(info + np.eye(2) / 9.0)
            xy = cov @ (info @ np.array([est.x_m, est.y_m]) + gps[:2] / 9.0)
        d = xy - truth
        fused.append(float(np.hypot(*d)))
        d2.append(float(d @ np.linalg.solve(cov, d)))
    assert len(gps_all) == 25
    assert len(err) >= 20, f'{len(err)} of 25 ground views with an estimate'
    assert np.median(err) <= 2.0 and np.median(err) < 0.75 * np.median(gps_err), (err, gps_err)
    rms = float(np.sqrt(np.mean(np.square(fused))))
    assert rms < 0.6 * float(np.sqrt(np.mean(np.square(gps_all)))), (fused, gps_all)
    assert np.mean(np.array(d2) < 11.8) >= 0.88, d2  # 3 sigma in 2-D: 98.9%


def test_an_unmeasured_pitch_makes_only_the_shorter_view():
    """Check: both views for a measured pitch, the shorter alone for a nominal or map one."""
    from cvdsfm_ros.core.crossview.config import GroundConfig
    from cvdsfm_ros.core.crossview.ground import GroundBevEstimator
    est = GroundBevEstimator(GroundConfig(bev_range_m=20.0, bev_short_range_m=12.0))
    assert est.ranges_m(True) == (20.0, 12.0)
    assert est.ranges_m(False) == (12.0,)
    off = GroundBevEstimator(GroundConfig(bev_range_m=20.0, bev_short_range_m=0.0))
    assert off.ranges_m(False) == (20.0,)


def test_dev_set_ground_views_without_gps_are_searched_over_the_raster():
    """Check: without GPS a ground view is searched over the whole orthophoto, every yaw.

    Measured with this version on all 25: 9 answer, 0.2-2.3 m from the truth; on the first six
    (this test) ground_001 and ground_004, the others "not distinct". Before, no ground view
    without GPS got an estimate. ``ground_search_without_position`` False keeps the old
    "no estimate".
    """
    import cv2

    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.pipeline import ImageInput, LocalizationPipeline, PipelineConfig

    ds = load_dataset(shared_data('brighton_multialt_dev'), gps=None)
    pipe = LocalizationPipeline(ds.frame, str(ds.ortho_path),
                                PipelineConfig(features='sift+nn', use_gps=False))
    off = LocalizationPipeline(ds.frame, str(ds.ortho_path), PipelineConfig(
        features='sift+nn', use_gps=False, ground_search_without_position=False))
    answered = []
    for f in [f for f in ds.frames if f.kind == 'ground'][:6]:
        img = cv2.imread(str(ds.image_path(f)))[..., ::-1].copy()
        item = ImageInput(image_id=f.name, vehicle=f.vehicle, kind=f.kind, stamp_ns=f.stamp_ns,
                          image=img, intrinsics=f.intrinsics, heading_rad=f.heading_rad,
                          pitch_deg=f.pitch_deg, roll_deg=f.roll_deg,
                          camera_height_m=f.camera_height_m)
        est = pipe.cross_view(item)
        if est.valid:
            d = np.array([est.x_m, est.y_m]) - f.gt_enu_m[:2]
            m2 = float(d @ np.linalg.solve(est.covariance[:2, :2], d))
            answered.append((f.name, float(np.hypot(*d)), m2))
        if f.name == 'ground_001.jpg':  # one the search answers for
            refused = off.cross_view(item)
            assert not refused.valid and 'coarse position' in refused.reason
    assert len(answered) >= 2, answered
    assert all(e < 3.0 and m2 < 11.8 for _, e, m2 in answered), answered  # 3 sigma in 2-D


def test_dev_set_drone_estimates_agree_with_the_measured_tilt():
    """Check: the low drones' cross-view estimates (GPS truth + 3 m) stay within 3 sigma.

    The gimbal's tilt is the first rectification tried and a homography whose camera tilt is
    more than ``max_tilt_error_deg`` from it is refused. Before, low_drone_012 got a 13-inlier
    homography with no camera pose in it, 7.9 m off with a 0.51 m sigma, and low_drone_006 one
    tilted 13 deg from its gimbal, 4.9 m off; measured with this version: 16 of 20 answer, all
    within 2.2 m. (The homography alone: the bird's-eye fallback is the next test's.)
    """
    import cv2

    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.pipeline import ImageInput, LocalizationPipeline, PipelineConfig

    from cvdsfm_ros.core.crossview.config import AerialConfig

    ds = load_dataset(shared_data('brighton_multialt_dev'), gps='gt', gps_noise_m=3.0, seed=0)
    pipe = LocalizationPipeline(ds.frame, str(ds.ortho_path), PipelineConfig(features='sift+nn'),
                                crossview_config={'aerial': AerialConfig(bev_fallback_range_m=0)})
    got = {}
    for f in ds.frames:
        if not f.name.startswith('low_drone'):
            continue
        img = cv2.imread(str(ds.image_path(f)))[..., ::-1].copy()
        est = pipe.cross_view(ImageInput(
            image_id=f.name, vehicle=f.vehicle, kind=f.kind, stamp_ns=f.stamp_ns, image=img,
            intrinsics=f.intrinsics, gps_enu_m=f.gps_enu_m, gps_sigma_m=3.0,
            heading_rad=f.heading_rad, altitude_agl_m=f.altitude_agl_m, pitch_deg=f.pitch_deg,
            roll_deg=f.roll_deg))
        if est.valid:
            d = np.array([est.x_m, est.y_m]) - f.gt_enu_m[:2]
            got[f.name] = (float(np.hypot(*d)),
                           float(d @ np.linalg.solve(est.covariance[:2, :2], d)))
        else:
            got[f.name] = est.reason
    valid = {k: v for k, v in got.items() if isinstance(v, tuple)}
    assert len(valid) >= 14, got
    assert all(m2 < 11.8 and e < 3.0 for e, m2 in valid.values()), got  # 3 sigma in 2-D


def test_dev_set_drones_without_a_homography_get_a_birds_eye_estimate():
    """Check: a drone view the homography gives no estimate for is correlated as a BEV.

    Its gimbal tilt and height above the ground are measured (the rendered low drones), so
    its bird's-eye view is made as a ground view's and correlated within its GPS window.
    Measured with this version (GPS truth + 3 m, seed 0): of the six low drones without a
    homography estimate five answer, median 1.5 m where their GPS is 4.5 m off; one
    (low_drone_016) 4.5 m off at 5.7 sigma. Before, all six went on with their GPS. Without
    GPS such a view is searched over the whole raster (a distinct peak asked there).
    """
    import cv2

    from cvdsfm_ros.core.crossview.config import AerialConfig
    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.pipeline import ImageInput, LocalizationPipeline, PipelineConfig

    ds = load_dataset(shared_data('brighton_multialt_dev'), gps='gt', gps_noise_m=3.0, seed=0)
    pipe = LocalizationPipeline(ds.frame, str(ds.ortho_path), PipelineConfig(features='sift+nn'))
    off = LocalizationPipeline(ds.frame, str(ds.ortho_path), PipelineConfig(features='sift+nn'),
                               crossview_config={'aerial': AerialConfig(bev_fallback_range_m=0)})
    err, gps_err, d2, n = [], [], [], 0
    for f in ds.frames:
        if not f.name.startswith('low_drone'):
            continue
        img = cv2.imread(str(ds.image_path(f)))[..., ::-1].copy()
        item = ImageInput(
            image_id=f.name, vehicle=f.vehicle, kind=f.kind, stamp_ns=f.stamp_ns, image=img,
            intrinsics=f.intrinsics, gps_enu_m=f.gps_enu_m, gps_sigma_m=3.0,
            heading_rad=f.heading_rad, altitude_agl_m=f.altitude_agl_m, pitch_deg=f.pitch_deg,
            roll_deg=f.roll_deg)
        est = pipe.cross_view(item)
        if f.name == 'low_drone_011.jpg':
            truth_011 = f.gt_enu_m[:2]
        if 'homography' not in est.extras:  # the homography answered: the test above
            continue
        n += 1
        assert not off.cross_view(item).valid
        if est.valid:
            assert est.estimator == 'ground_bev_correlation'
            d = np.array([est.x_m, est.y_m]) - f.gt_enu_m[:2]
            err.append(float(np.hypot(*d)))
            gps_err.append(float(np.hypot(*(f.gps_enu_m[:2] - f.gt_enu_m[:2]))))
            d2.append(float(d @ np.linalg.solve(est.covariance[:2, :2], d)))
        else:
            assert 'bird\'s-eye view' in est.reason
        if f.name == 'low_drone_011.jpg':  # without GPS: searched over the whole raster
            alone = pipe.cross_view(dataclasses.replace(item, gps_enu_m=None, gps_sigma_m=None))
    assert n >= 4 and len(err) >= 4, (n, err)
    assert np.median(err) <= 2.0 and np.median(err) < 0.6 * np.median(gps_err), (err, gps_err)
    assert np.mean(np.array(d2) < 11.8) >= 0.75, d2  # 3 sigma in 2-D
    # measured: 0.7 m off without GPS (before, no estimate)
    assert alone.valid, alone.reason
    d = np.array([alone.x_m, alone.y_m]) - truth_011
    assert np.hypot(*d) < 2.0 and d @ np.linalg.solve(alone.covariance[:2, :2], d) < 11.8
