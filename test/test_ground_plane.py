"""Tests of the ground-plane (bird's-eye view) matching on a synthetic textured plane."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from cvdsfm_ros.core.features import FeatureConfig, get_pipeline
from cvdsfm_ros.core.features import ground_plane as gp
from cvdsfm_ros.core.frames import R_LINK_OPTICAL, rpy_matrix

TEX_M_PER_PX = 0.025
TEX_ORIGIN_M = (-5.0, 15.0)  # world (x, y) of the texture's pixel (0, 0); rows run along -y
TEX_SIZE_PX = 1200
K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def _texture(seed: int = 3) -> np.ndarray:
    """Multi-scale blob texture (RGB uint8) SIFT finds plenty of points on."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((TEX_SIZE_PX, TEX_SIZE_PX), np.float32)
    for sigma, weight in ((2.0, 1.0), (5.0, 2.0), (12.0, 3.0)):
        n = cv2.GaussianBlur(rng.standard_normal(acc.shape).astype(np.float32), (0, 0), sigma)
        acc += weight * n / n.std()
    grey = np.clip(128 + 20 * acc, 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)


def _tex_to_world() -> np.ndarray:
    s = TEX_M_PER_PX
    return np.array([[s, 0.0, TEX_ORIGIN_M[0]], [0.0, -s, TEX_ORIGIN_M[1]], [0.0, 0.0, 1.0]])


def _world_to_image(xy_m, height_m, pitch_rad, roll_rad, yaw_rad) -> np.ndarray:
    """Homography from world ground (x, y, z = 0) to pixels of a camera built independently."""
    r_map_cam = rpy_matrix(roll_rad, pitch_rad, yaw_rad) @ R_LINK_OPTICAL
    c = np.array([xy_m[0], xy_m[1], height_m])
    # X_cam = R^T (X - C) with X = (x, y, 0)
    m = np.stack([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], -c], axis=1)
    return K @ r_map_cam.T @ m


def _render(tex, w2i) -> np.ndarray:
    return cv2.warpPerspective(tex, w2i @ _tex_to_world(), SIZE, flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT)


@pytest.fixture(scope='module')
def scene():
    """Return a ground camera (2 m, 25 deg down) and a drone (8 m, 50 deg down, 120 deg yaw)."""
    tex = _texture()
    cam_a = dict(xy_m=(0.0, 0.0), height_m=2.0, pitch_rad=math.radians(25.0),
                 roll_rad=math.radians(2.0), yaw_rad=0.0)
    look = (4.3, 0.0)  # where camera a's optical axis meets the ground
    yaw_b = math.radians(120.0)
    d = 8.0 / math.tan(math.radians(50.0))
    cam_b = dict(xy_m=(look[0] - d * math.cos(yaw_b), look[1] - d * math.sin(yaw_b)),
                 height_m=8.0, pitch_rad=math.radians(50.0), roll_rad=math.radians(-3.0),
                 yaw_rad=yaw_b)
    wa, wb = _world_to_image(**cam_a), _world_to_image(**cam_b)
    return dict(img_a=_render(tex, wa), img_b=_render(tex, wb), h_ab=wb @ np.linalg.inv(wa),
                cam_a=gp.GroundCamera(K, cam_a['pitch_rad'], cam_a['roll_rad'], 2.0),
                cam_b=gp.GroundCamera(K, cam_b['pitch_rad'], cam_b['roll_rad'], 8.0))


def _transfer_px(h, pa, pb) -> np.ndarray:
    return np.linalg.norm(gp.apply_homography(h, pa) - pb, axis=1)


def test_tilt_of_rotation_inverts_the_convention():
    """tilt_of_rotation recovers pitch and roll of rpy_matrix @ R_LINK_OPTICAL, any yaw."""
    r = rpy_matrix(math.radians(-2.0), math.radians(30.0), math.radians(77.0)) @ R_LINK_OPTICAL
    pitch, roll = gp.tilt_of_rotation(r)
    assert math.degrees(pitch) == pytest.approx(30.0)
    assert math.degrees(roll) == pytest.approx(-2.0)


def test_rectification_is_metric(scene):
    """Rectified pixels are gsd_m apart on the ground and map to where the camera sees them."""
    gsd = 0.04
    rect = gp.rectify(scene['img_a'], scene['cam_a'], gsd, (1.0, 10.0))
    assert rect.mask.mean() > 0.3
    # Camera a sits at the world origin with yaw 0: rectified (u, v) -> world (x, y) is
    # x = x_top - gsd v, y = y_left - gsd u; check it with the independently built camera.
    w2i = _world_to_image((0.0, 0.0), 2.0, math.radians(25.0), math.radians(2.0), 0.0)
    r2w = np.linalg.inv(w2i) @ rect.H_rect_to_orig
    uv = np.array([[50.0, 40.0], [51.0, 40.0], [50.0, 41.0]])
    xy = gp.apply_homography(r2w, uv)
    np.testing.assert_allclose(xy[1] - xy[0], [0.0, -gsd], atol=1e-6)
    np.testing.assert_allclose(xy[2] - xy[0], [-gsd, 0.0], atol=1e-6)


def test_rectified_matches_are_geometrically_correct(scene):
    """Ground-to-drone matches through the rectified views obey the true plane homography."""
    pipe = get_pipeline('sift+nn', FeatureConfig(max_image_size_px=0, max_keypoints=2048,
                                                 num_threads=1))
    m = gp.match_via_ground_plane(pipe, scene['img_a'], scene['cam_a'], scene['img_b'],
                                  scene['cam_b'], gsd_m=0.04, range_a_m=(1.0, 10.0),
                                  range_b_m=(0.0, 20.0))
    assert m.transform is not None
    scale = math.sqrt(abs(np.linalg.det(m.transform[:, :2])))
    assert scale == pytest.approx(1.0, abs=0.03)  # same GSD, true heights: no scale change
    n_in = int(m.inliers.sum())
    assert n_in >= 30
    err = _transfer_px(scene['h_ab'], m.pts_a[m.inliers], m.pts_b[m.inliers])
    assert np.median(err) < 1.5
    assert np.mean(err < 3.0) > 0.9
    # The plain images do not match at this change of viewpoint (the reason for the method).
    fa, fb = pipe.extract(scene['img_a']), pipe.extract(scene['img_b'])
    plain = pipe.match(fa, fb).indices
    plain_err = _transfer_px(scene['h_ab'], fa.keypoints[plain[:, 0]], fb.keypoints[plain[:, 1]])
    assert (plain_err < 3.0).sum() < n_in


def test_wrong_tilt_breaks_the_matches(scene):
    """A rectification with the wrong roll sign and pitch gives far fewer correct matches."""
    pipe = get_pipeline('sift+nn', FeatureConfig(max_image_size_px=0, max_keypoints=2048,
                                                 num_threads=1))
    good = scene['cam_a']
    bad = gp.GroundCamera(K, good.pitch_rad + math.radians(8.0), -good.roll_rad - 0.1,
                          good.height_m)
    counts = []
    for cam in (good, bad):
        m = gp.match_via_ground_plane(pipe, scene['img_a'], cam, scene['img_b'],
                                      scene['cam_b'], gsd_m=0.04, range_a_m=(1.0, 10.0),
                                      range_b_m=(0.0, 20.0))
        err = _transfer_px(scene['h_ab'], m.pts_a[m.inliers], m.pts_b[m.inliers])
        counts.append(int((err < 3.0).sum()))
    assert counts[1] < 0.5 * counts[0]


def test_rectify_rejects_a_camera_that_sees_no_ground():
    """Looking up at the sky: no ground within range, a ValueError says so."""
    cam = gp.GroundCamera(K, math.radians(-40.0), 0.0, 2.0)
    with pytest.raises(ValueError, match='no ground'):
        gp.rectify(np.zeros((480, 640, 3), np.uint8), cam, 0.05, (1.0, 10.0))


def test_rotated_view_keeps_its_back_mapping(scene):
    """A quarter-turned rectified view maps its pixels to the same original pixels."""
    rect = gp.rectify(scene['img_a'], scene['cam_a'], 0.04, (1.0, 10.0))
    h, w = rect.mask.shape
    uv = np.array([[10.0, 20.0], [w - 5.0, h - 7.0]])
    ref = gp.apply_homography(rect.H_rect_to_orig, uv)
    for k in range(1, 4):
        rot = gp.rotate_rectified(rect, k)
        # where the pixel went: turn the coordinates k times like np.rot90
        q, wc = uv.copy(), w
        for i in range(k):
            q = np.column_stack([q[:, 1], wc - 1 - q[:, 0]])
            wc = h if i % 2 == 0 else w
        np.testing.assert_allclose(gp.apply_homography(rot.H_rect_to_orig, q), ref, atol=1e-6)
        np.testing.assert_array_equal(rot.image[int(q[0, 1]), int(q[0, 0])],
                                      rect.image[20, 10])


def test_pipeline_adds_the_birds_eye_matches_of_a_ground_aerial_pair(scene):
    """Through LocalizationPipeline: the pair's matches include bird's-eye ones, all correct.

    The two images reach the mapper with their own keypoints followed by their views'
    (mapped back to image pixels); a match into the second part must obey the true plane
    homography. Without attitudes (or with ground_plane_gsd_m = 0) no such match exists.
    """
    from cvdsfm_ros.core.features.config import PairConfig
    from cvdsfm_ros.core.geodesy import Datum, LocalFrame
    from cvdsfm_ros.core.pipeline import ImageInput, LocalizationPipeline, PipelineConfig
    from cvdsfm_ros.core.types import Intrinsics

    intr = Intrinsics(SIZE[0], SIZE[1], K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    def run(gsd_m: float, with_attitude: bool):
        pipe = LocalizationPipeline(LocalFrame(Datum(50.0, 0.0)), None,
                                    PipelineConfig(features='sift+nn'),
                                    pair_config=PairConfig(ground_plane_gsd_m=gsd_m))
        for n, (img, cam, kind, pitch, roll, h) in enumerate((
                (scene['img_a'], 'a', 'ground', -25.0, 2.0, 2.0),
                (scene['img_b'], 'b', 'aerial', -50.0, -3.0, 8.0))):
            pipe.process(ImageInput(
                image_id=cam, vehicle=kind, kind=kind, stamp_ns=n + 1, image=img,
                intrinsics=intr, altitude_agl_m=h if kind == 'aerial' else None,
                pitch_deg=pitch if with_attitude else None,
                roll_deg=roll if with_attitude else None,
                camera_height_m=h if kind == 'ground' else None), step=False)
        return pipe

    pipe = run(0.03, True)
    m = pipe.mapper
    fa, fb = pipe.front_images
    assert fa.ground is not None and fb.ground is not None
    n_a, n_b = fa.num_own, fb.num_own
    ia, ib = m.images['a'].idx, m.images['b'].idx
    idx = m.tracks.matches(ia, ib)
    bird = idx[(idx[:, 0] >= n_a) & (idx[:, 1] >= n_b)]
    assert len(bird) >= 20
    pa = m.images['a'].obs.keypoints[bird[:, 0]]
    pb = m.images['b'].obs.keypoints[bird[:, 1]]
    err = np.linalg.norm(gp.apply_homography(scene['h_ab'], pa) - pb, axis=1)
    assert np.median(err) < 1.5 and np.mean(err < 3.0) > 0.9
    for gsd, att in ((0.03, False), (0.0, True)):
        other = run(gsd, att)
        assert all(f.ground is None for f in other.front_images)
        assert len(other.mapper.images['a'].obs.keypoints) == len(
            other.front_images[0].features.keypoints)
