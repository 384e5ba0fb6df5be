"""Tests of the cross-view estimators, the learned model and ``cvdsfm locate``."""

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cvdsfm_ros.core.crossview import CrossViewError, compass_deg_to_enu_yaw, get_estimator
from cvdsfm_ros.core.crossview.config import AerialConfig, GroundConfig, LearnedConfig
from cvdsfm_ros.core.crossview.learned import CrossViewNet, loss_fn, load_checkpoint
from cvdsfm_ros.core.crossview.learned import save_checkpoint
from cvdsfm_ros.core.crossview.train import Sample, train
from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.tiles import GeoRaster
from cvdsfm_ros.core.types import Intrinsics

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
SET = DATA / 'ci_brighton_small'
ORTHO = SET / 'ortho' / 'laz_ortho_0.25m.tif'
DATUM = Datum(46.842656667, -91.994008025, 198.553)
torch.set_num_threads(1)


def _angle_diff(a, b):
    return abs(math.atan2(math.sin(a - b), math.cos(a - b)))


@pytest.fixture(scope='module')
def ortho_tile():
    """Return a 0.25 m/px crop of the Brighton ortho (skip when the shared data is absent)."""
    if not ORTHO.exists():
        pytest.skip(f'shared data absent: {ORTHO}')
    return GeoRaster(ORTHO, LocalFrame(DATUM)).crop((10.0, -8.0), (440, 400))


def render_nadir(tile, x, y, psi_up, alt, intr):
    """Nadir drone view of the tile: camera over (x, y), image up at ENU yaw psi_up."""
    u, v = np.meshgrid(np.arange(intr.width_px, dtype=float),
                       np.arange(intr.height_px, dtype=float))
    gsd = alt / intr.fx_px
    du, dv = (u - intr.cx_px) * gsd, (v - intr.cy_px) * gsd
    s, c = math.sin(psi_up), math.cos(psi_up)
    e = x + du * s - dv * c
    n = y - du * c - dv * s
    uv = tile.enu_to_px(np.stack([e, n], -1)).astype(np.float32)
    return cv2.remap(tile.image, uv[..., 0], uv[..., 1], cv2.INTER_CUBIC)


def render_ground(tile, x, y, yaw, height, pitch, intr, sky=(120, 160, 200)):
    """Ground-level view of the flat tile (pinhole, pitched down by ``pitch``)."""
    u, v = np.meshgrid(np.arange(intr.width_px, dtype=float),
                       np.arange(intr.height_px, dtype=float))
    xc, yc = (u - intr.cx_px) / intr.fx_px, (v - intr.cy_px) / intr.fy_px
    cp, sp = math.cos(pitch), math.sin(pitch)
    down, fwd = yc * cp + sp, -yc * sp + cp
    t = np.where(down > 1e-3, height / np.maximum(down, 1e-3), np.nan)
    f, r = fwd * t, xc * t
    e = x + f * math.cos(yaw) + r * math.sin(yaw)
    n = y + f * math.sin(yaw) - r * math.cos(yaw)
    uv = np.nan_to_num(tile.enu_to_px(np.stack([e, n], -1)), nan=-1e4).astype(np.float32)
    img = cv2.remap(tile.image, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR, borderValue=sky)
    img[~np.isfinite(t) | (t > 200)] = sky
    return img


# -- aerial ---------------------------------------------------------------------------------
AERIAL_CFG = AerialConfig(feature_pipeline='cv2_sift', max_keypoints=4000)
NADIR_K = Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0)


@pytest.mark.parametrize('heading_error_deg', [None, 10.0])
def test_aerial_recovers_synthetic_nadir_pose(ortho_tile, heading_error_deg):
    """Check: aerial recovers synthetic nadir pose."""
    x, y, psi = 8.0, -10.0, math.radians(130.0)
    img = render_nadir(ortho_tile, x, y, psi, 40.0, NADIR_K)
    est = get_estimator('aerial_homography', AERIAL_CFG)
    heading = None if heading_error_deg is None else psi + math.radians(heading_error_deg)
    r = est.estimate(img, NADIR_K, ortho_tile, 'aerial', heading_rad=heading, altitude_m=40.0)
    assert r.valid, r.reason
    assert math.hypot(r.x_m - x, r.y_m - y) < 0.5
    assert _angle_diff(r.yaw_rad, psi) < math.radians(1.5)
    assert r.num_inliers >= 30 and 0 < r.confidence <= 1
    assert np.all(np.linalg.eigvalsh(r.covariance) > 0)


def render_tilted(tile, x, y, psi, tilt, alt, intr, sky=(120, 160, 200)):
    """Drone view tilted ``tilt`` rad from nadir towards ENU yaw ``psi`` (no roll)."""
    from cvdsfm_ros.core.crossview.aerial import camera_rotation
    r = camera_rotation(psi, tilt)
    u, v = np.meshgrid(np.arange(intr.width_px, dtype=float),
                       np.arange(intr.height_px, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(intr.K).T @ r.T
    t = np.where(rays[..., 2] < -1e-3, alt / np.maximum(-rays[..., 2], 1e-3), np.nan)
    xy = np.stack([x + rays[..., 0] * t, y + rays[..., 1] * t], -1)
    uv = np.nan_to_num(tile.enu_to_px(xy), nan=-1e4).astype(np.float32)
    return cv2.remap(tile.image, uv[..., 0], uv[..., 1], cv2.INTER_CUBIC, borderValue=sky)


def test_aerial_recovers_synthetic_oblique_pose(ortho_tile):
    """Check: a 40 deg oblique view is located by ground-plane PnP."""
    x, y, psi, tilt = -5.0, -25.0, math.radians(60.0), math.radians(40.0)
    img = render_tilted(ortho_tile, x, y, psi, tilt, 30.0, NADIR_K)
    r = get_estimator('aerial_homography', AERIAL_CFG).estimate(
        img, NADIR_K, ortho_tile, 'aerial', heading_rad=psi + 0.1, altitude_m=30.0)
    assert r.valid, r.reason
    assert r.extras['pose_model'] == 'ground_plane_pnp'
    assert abs(r.extras['tilt_deg'] - 40.0) < 3.0
    assert math.hypot(r.x_m - x, r.y_m - y) < 1.0
    assert _angle_diff(r.yaw_rad, psi) < math.radians(2.0)


def test_aerial_rejects_unrelated_image(ortho_tile):
    """Check: aerial rejects unrelated image."""
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((480, 640, 3)) * 255).astype(np.uint8), (5, 5), 1.5)
    r = get_estimator('aerial_homography', AERIAL_CFG).estimate(
        img, NADIR_K, ortho_tile, 'aerial', heading_rad=0.3, altitude_m=40.0)
    assert not r.valid and r.reason
    assert math.isnan(r.x_m)


def test_aerial_real_brighton_image_near_exif_gps(ortho_tile):
    """Check: aerial real brighton image near exif gps."""
    import csv
    rows = {r['image']: r for r in csv.DictReader(
        ln for ln in open(SET / 'gt_gps.csv') if not ln.startswith('#'))}
    r0 = rows['DJI_0030.JPG']
    img = cv2.imread(str(SET / 'images' / 'DJI_0030.JPG'))[..., ::-1].copy()
    f = float(r0['focal35_mm']) / 36.0 * img.shape[1]
    intr = Intrinsics(img.shape[1], img.shape[0], f, f, img.shape[1] / 2, img.shape[0] / 2)
    gps = (float(r0['enu_e']), float(r0['enu_n']))
    res = get_estimator('aerial_homography', AERIAL_CFG).estimate(
        img, intr, ortho_tile, 'aerial', gps_xy_m=gps, gps_sigma_m=3.0,
        heading_rad=compass_deg_to_enu_yaw(float(r0['xmp_GimbalYawDegree'])),
        altitude_m=float(r0['xmp_RelativeAltitude']))
    assert res.valid, res.reason
    assert math.hypot(res.x_m - gps[0], res.y_m - gps[1]) < 4.0


# -- ground ---------------------------------------------------------------------------------
GROUND_K = Intrinsics(640, 480, 400.0, 400.0, 320.0, 240.0)
GROUND_CFG = GroundConfig(camera_height_m=2.0, pitch_deg=15.0)


@pytest.fixture(scope='module')
def raster():
    """Return the Brighton ortho raster."""
    if not ORTHO.exists():
        pytest.skip(f'shared data absent: {ORTHO}')
    return GeoRaster(ORTHO, LocalFrame(DATUM))


def test_ground_recovers_synthetic_pose(raster):
    """Check: ground recovers synthetic pose."""
    hi = raster.crop((5.0, -5.0), (400, 400), m_per_px=0.25)
    x, y, yaw = 5.0, -5.0, math.radians(30.0)
    img = render_ground(hi, x, y, yaw, 2.0, math.radians(15.0), GROUND_K)
    tile = raster.crop((5.0, -5.0), (200, 200), m_per_px=0.5)
    est = get_estimator('ground_bev_correlation', GROUND_CFG)
    r = est.estimate(img, GROUND_K, tile, 'ground', gps_xy_m=(8.0, -3.0), gps_sigma_m=4.0,
                     heading_rad=yaw + math.radians(8.0), heading_sigma_rad=math.radians(10))
    assert r.valid, r.reason
    err = math.hypot(r.x_m - x, r.y_m - y)
    assert err < 1.0
    assert _angle_diff(r.yaw_rad, yaw) < math.radians(3.0)
    assert err < 3 * math.sqrt(r.covariance[0, 0] + r.covariance[1, 1])


def test_ground_pitch_argument_overrides_the_config(raster):
    """A 30 deg pitch: wrong in the config, right when passed as pitch_rad (from gravity)."""
    hi = raster.crop((5.0, -5.0), (400, 400), m_per_px=0.25)
    x, y, yaw = 5.0, -5.0, math.radians(30.0)
    img = render_ground(hi, x, y, yaw, 2.0, math.radians(30.0), GROUND_K)
    tile = raster.crop((5.0, -5.0), (200, 200), m_per_px=0.5)
    est = get_estimator('ground_bev_correlation', GROUND_CFG)  # config says 15 deg
    kw = dict(gps_xy_m=(8.0, -3.0), gps_sigma_m=4.0, heading_rad=yaw + math.radians(8.0),
              heading_sigma_rad=math.radians(10))
    right = est.estimate(img, GROUND_K, tile, 'ground', pitch_rad=math.radians(30.0), **kw)
    wrong = est.estimate(img, GROUND_K, tile, 'ground', **kw)
    assert right.valid, right.reason
    assert math.hypot(right.x_m - x, right.y_m - y) < 1.0
    assert right.extras['peak_ncc'] > wrong.extras['peak_ncc'] + 0.05


@pytest.mark.parametrize('case', ['noise', 'wrong_place'])
def test_ground_unrelated_content_is_no_estimate(raster, case):
    """Check: an image of noise, or a window that misses the camera, is no estimate.

    Noise correlates nowhere better than the GPS window already says (its spread is as wide
    as the window). A window that misses the camera can hold a look-alike: it is refused
    where a distinct peak is asked for within GPS windows too (``window_min_peak_margin``;
    off by default, as on the real dev set that refused half the right answers).
    """
    hi = raster.crop((5.0, -5.0), (400, 400), m_per_px=0.25)
    img = render_ground(hi, 5.0, -5.0, math.radians(30.0), 2.0, math.radians(15.0), GROUND_K)
    gps = (5.0, -5.0)
    cfg = GROUND_CFG
    if case == 'noise':
        img = (np.random.default_rng(1).random(img.shape) * 255).astype(np.uint8)
    else:
        gps = (-20.0, -30.0)  # the true position lies far outside the search window
        cfg = dataclasses.replace(GROUND_CFG, window_min_peak_margin=0.08)
    tile = raster.crop(gps, (200, 200), m_per_px=0.5)
    r = get_estimator('ground_bev_correlation', cfg).estimate(
        img, GROUND_K, tile, 'ground', gps_xy_m=gps, gps_sigma_m=3.0,
        heading_rad=math.radians(40.0), heading_sigma_rad=math.radians(10.0))
    assert not r.valid
    assert ('no narrower than the GPS' if case == 'noise' else 'not distinct') in r.reason


def test_registry_errors():
    """Check: registry errors."""
    with pytest.raises(CrossViewError, match='unknown'):
        get_estimator('nope')
    with pytest.raises(CrossViewError, match='checkpoint'):
        get_estimator('learned', LearnedConfig())


# -- learned --------------------------------------------------------------------------------
TINY = LearnedConfig(feature_channels=8, ground_size_px=64, sat_size_px=64, sat_m_per_px=0.5,
                     bev_cells=16, attention_heads=2, learning_rate=3e-3, batch_size=4)


def _tiny_samples(n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    k = torch.tensor([[40.0, 0, 32], [0, 40.0, 16], [0, 0, 1]])
    out = []
    for i in range(n):
        out.append(Sample(torch.rand(3, 32, 64, generator=g), torch.rand(3, 64, 64, generator=g),
                          k, 1.6, 0.3 * i, 0.3 * i + 0.1, torch.tensor([2.0 * i - 3, 1.0])))
    return out


def test_learned_shapes_and_backward():
    """Check: learned shapes and backward."""
    torch.manual_seed(0)
    net = CrossViewNet(TINY)
    s = _tiny_samples(2)
    from cvdsfm_ros.core.crossview.train import collate
    g, sat, k, h, yp, yg, xy = collate(s)
    out = net(g, sat, k, h, yp)
    assert out['yaw'].shape == (2,)
    assert out['logits'].shape == (2, 16, 16) and out['xy'].shape == (2, 2)
    assert torch.allclose(out['prob'].flatten(1).sum(-1), torch.ones(2))
    loss = loss_fn(out, yg, xy, net.cell_m)
    loss.backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(q).all() for q in grads)
    assert any(float(q.abs().sum()) > 0 for q in grads)


def test_short_training_lowers_loss(tmp_path):
    """Check: short training lowers loss."""
    net = CrossViewNet(TINY)
    losses = train(net, _tiny_samples(4), steps=40, progress=False)
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])
    ck = tmp_path / 'm.pt'
    save_checkpoint(net, ck)
    net2 = load_checkpoint(ck)
    assert net2.config.bev_cells == 16
    # The registry's 'learned' estimator runs on a tile with that checkpoint.
    from cvdsfm_ros.core.tiles import Tile
    rng = np.random.default_rng(0)
    tile = Tile(image=(rng.random((80, 80, 3)) * 255).astype(np.uint8),
                mask=np.ones((80, 80), bool), crs='', geotransform=(-20.0, 0.5, 0, 20.0, 0, -0.5),
                m_per_px=0.5, center_enu_m=(0.0, 0.0))
    est = get_estimator('learned', LearnedConfig(checkpoint_path=str(ck), min_confidence=0.0))
    img = (rng.random((48, 96, 3)) * 255).astype(np.uint8)
    r = est.estimate(img, None, tile, 'ground', gps_xy_m=(1.0, -1.0), heading_rad=0.5)
    assert r.valid, r.reason
    assert np.isfinite([r.x_m, r.y_m, r.yaw_rad]).all()
    assert abs(r.x_m - 1.0) <= 16 and abs(r.y_m + 1.0) <= 16  # inside the 32 m crop
    assert np.all(np.linalg.eigvalsh(r.covariance) > 0)


# -- CLI ------------------------------------------------------------------------------------
def test_cli_locate_json_and_exit_3(ortho_tile, tmp_path, capsys):
    """Check: cli locate json and exit 3."""
    from cvdsfm_ros.cli import main
    img = render_nadir(ortho_tile, 8.0, -10.0, math.radians(130.0), 40.0, NADIR_K)
    p = tmp_path / 'nadir.png'
    cv2.imwrite(str(p), img[..., ::-1])
    rc = main(['locate', str(p), '--tile', str(ORTHO), '--altitude', '40', '--focal-px',
               '500', '--heading', str(90 - 130), '--datum',
               f'{DATUM.lat_deg},{DATUM.lon_deg}', '--format', 'json',
               '--plot', str(tmp_path / 'plot.png')])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, out
    assert math.hypot(out['x_m'] - 8.0, out['y_m'] + 10.0) < 0.6
    assert abs((out['yaw_deg'] - (90 - 130)) % 360) < 2 or abs(
        (out['yaw_deg'] - (90 - 130)) % 360 - 360) < 2
    assert (tmp_path / 'plot.png').stat().st_size > 1000
    noise = (np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8)
    q = tmp_path / 'noise.png'
    cv2.imwrite(str(q), noise)
    rc = main(['locate', str(q), '--tile', str(ORTHO), '--altitude', '40', '--focal-px', '500',
               '--format', 'json'])
    out = json.loads(capsys.readouterr().out)
    assert rc == 3 and 'error' in out


def test_cli_locate_takes_the_focal_from_exif(capsys):
    """Check: a real DJI photo without --focal-px is located with its EXIF focal.

    Measured before: refused, "homography scale 1.96x the altitude/focal prediction" (the
    default f = 1.2 max(W, H) is twice the camera's). Its EXIF GPS lies 1-2 m from the
    orthophoto's georeference (the data's README).
    """
    from cvdsfm_ros.cli import main
    from cvdsfm_ros.core.exif import focal_px_from_exif
    image = SET / 'images' / 'DJI_0025.JPG'
    if not image.exists():
        pytest.skip(f'shared data absent: {image}')
    fx, source = focal_px_from_exif(image, 960)
    assert source == 'EXIF FocalLengthIn35mmFilm' and fx == pytest.approx(20 / 36 * 960)
    rc = main(['locate', str(image), '--tile', str(ORTHO), '--gps', '46.842774,-91.993826',
               '--altitude', '40', '--datum', f'{DATUM.lat_deg},{DATUM.lon_deg}',
               '--format', 'json'])
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert rc == 0, out
    assert 'from EXIF FocalLengthIn35mmFilm' in captured.err
    e, n, _ = LocalFrame(DATUM).lla_to_enu(46.842773861, -91.993825944, 198.509)
    assert math.hypot(out['x_m'] - float(e), out['y_m'] - float(n)) < 4.0
    assert focal_px_from_exif(Path(__file__), 100) == (None, 'no EXIF (UnidentifiedImageError)')
