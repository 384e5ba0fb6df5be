"""Drone image -> satellite tile: features, RANSAC homography, pose of the camera.

The image is first de-rotated by the heading prior and rescaled to roughly the matching
resolution with the altitude and focal length (learned matchers fail at large rotations
otherwise), matched against the tile, and a ground-plane homography from original image
pixels to tile pixels is fitted. For a nadir camera the camera's ground point is the image of
the principal point and the yaw is that of the image's up direction; for a tilted camera the
pose comes from ground-plane PnP. The covariance propagates the inlier residuals through the
homography's Jacobian and is then calibrated (``covariance_scale`` and floors).
"""

from __future__ import annotations

import logging
import math
from typing import Callable, List, Optional, Tuple

import cv2
import numpy as np

from cvdsfm_ros.core.crossview.config import AerialConfig, GroundConfig
from cvdsfm_ros.core.crossview.ground import GroundBevEstimator
from cvdsfm_ros.core.crossview.types import CrossViewEstimate, CrossViewError, wrap_angle
from cvdsfm_ros.core.tiles import Tile
from cvdsfm_ros.core.types import Intrinsics, yaw_of_rotation

LOG = logging.getLogger(__name__)
NAME = 'aerial_homography'

# (image_a, image_b, mask_b) -> matched points (M, 2) in a and in b, and their feature counts.
Matcher = Callable[[np.ndarray, np.ndarray, Optional[np.ndarray]],
                   Tuple[np.ndarray, np.ndarray, int]]


class _LastB:
    """One-entry cache of the second image's features (the tile, reused across hypotheses)."""

    def __init__(self, extract: Callable) -> None:
        self.extract = extract
        self.key = None
        self.value = None

    def __call__(self, img_b, mask_b):
        if self.key is None or self.key[0] is not img_b or self.key[1] is not mask_b:
            self.value = self.extract(img_b, mask_b)
            self.key = (img_b, mask_b)  # holding references keeps the identities unique
        return self.value


def _cv2_sift_matcher(config: AerialConfig) -> Matcher:
    sift = cv2.SIFT_create(nfeatures=config.max_keypoints)
    tile_features = _LastB(lambda img, mask: sift.detectAndCompute(
        cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), mask))

    def match(img_a, img_b, mask_b=None):
        ga = cv2.cvtColor(img_a, cv2.COLOR_RGB2GRAY)
        ka, da = sift.detectAndCompute(ga, None)
        kb, db = tile_features(img_b, mask_b)
        if da is None or db is None or len(ka) < 2 or len(kb) < 2:
            return np.zeros((0, 2)), np.zeros((0, 2)), 0
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
        good = [p[0] for p in knn if len(p) == 2 and p[0].distance < config.sift_ratio
                * p[1].distance]
        pa = np.array([ka[m.queryIdx].pt for m in good]).reshape(-1, 2)
        pb = np.array([kb[m.trainIdx].pt for m in good]).reshape(-1, 2)
        return pa, pb, min(len(ka), len(kb))
    return match


def _frontend_matcher(name: str, config: AerialConfig) -> Matcher:
    from cvdsfm_ros.core.features import FeatureConfig, get_pipeline
    pipe = get_pipeline(name, FeatureConfig(max_keypoints=config.max_keypoints))
    tile_features = _LastB(lambda img, mask: pipe.extract(img))

    def match(img_a, img_b, mask_b=None):
        fa, fb = pipe.extract(img_a), tile_features(img_b, mask_b)
        m = pipe.match(fa, fb)
        idx = np.asarray(m.indices, int).reshape(-1, 2)
        pa = np.asarray(fa.keypoints, float)[idx[:, 0]]
        pb = np.asarray(fb.keypoints, float)[idx[:, 1]]
        if mask_b is not None and len(pb):
            u = np.clip(np.round(pb[:, 0]).astype(int), 0, mask_b.shape[1] - 1)
            v = np.clip(np.round(pb[:, 1]).astype(int), 0, mask_b.shape[0] - 1)
            keep = mask_b[v, u] > 0
            pa, pb = pa[keep], pb[keep]
        return pa, pb, min(len(fa.keypoints), len(fb.keypoints))
    return match


def make_matcher(config: AerialConfig) -> Tuple[Matcher, str]:
    """Return the feature front end (core.features when present, else OpenCV SIFT)."""
    name = config.feature_pipeline
    if name == 'cv2_sift':
        return _cv2_sift_matcher(config), 'cv2_sift'
    if name == 'auto':
        try:
            return _frontend_matcher('sift+nn', config), 'sift+nn'
        except ImportError:
            return _cv2_sift_matcher(config), 'cv2_sift'
    try:
        return _frontend_matcher(name, config), name
    except ImportError as e:
        raise CrossViewError(f'feature pipeline {name!r} unavailable: {e}') from None


def camera_rotation(psi_rad: float, tilt_rad: float) -> np.ndarray:
    """R_map_cam of a camera tilted ``tilt_rad`` from nadir towards ENU heading ``psi_rad``.

    ``psi_rad`` is the yaw of the image's up direction (that of the optical axis when tilted);
    no roll.
    """
    cp, sp, ct, st = math.cos(psi_rad), math.sin(psi_rad), math.cos(tilt_rad), math.sin(tilt_rad)
    z = np.array([cp * st, sp * st, -ct])
    y = -np.array([cp * ct, sp * ct, st])
    return np.stack([np.cross(y, z), y, z], axis=1)


def rectification(intr: Intrinsics, psi_rad: float, tilt_rad: float, altitude_m: float,
                  m_per_px: float, max_range_m: float, max_side_px: int):
    """Homography (3x3) from image px to a north-up ortho canvas, and the canvas size.

    The canvas has ``m_per_px`` metres per pixel, columns east and rows south; the ground plane
    is ``altitude_m`` below the camera. Only ground within ``max_range_m`` of the nadir point
    is kept. For ``tilt_rad`` = 0 it is a rotation and scaling of the image.
    """
    r = camera_rotation(psi_rad, tilt_rad)
    k = intr.K
    c = np.array([0.0, 0.0, altitude_m])
    g2i = k @ r.T @ np.stack([[1.0, 0, 0], [0, 1.0, 0], -c], axis=1)
    # Where the image border meets the ground (clipped to the range).
    w, h = intr.width_px, intr.height_px
    t = np.linspace(0.0, 1.0, 17)
    border = np.concatenate([np.stack([t * w, 0 * t], 1), np.stack([w + 0 * t, t * h], 1),
                             np.stack([t * w, h + 0 * t], 1), np.stack([0 * t, t * h], 1)])
    rays = (r @ np.linalg.inv(k) @ np.hstack([border, np.ones((len(border), 1))]).T).T
    pts = []
    for d in rays:
        horiz = math.hypot(d[0], d[1])
        if d[2] < -1e-6 and altitude_m * horiz / -d[2] <= max_range_m:
            pts.append(c[:2] + d[:2] * altitude_m / -d[2])
        elif horiz > 1e-9:
            pts.append(d[:2] / horiz * max_range_m)
    pts = np.array(pts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    side = (hi - lo) / m_per_px
    s = m_per_px * max(1.0, float(side.max()) / max_side_px)
    # canvas (u, v) -> ground (e, n)
    c2g = np.array([[s, 0, lo[0] + 0.5 * s], [0, -s, hi[1] - 0.5 * s], [0, 0, 1.0]])
    size = (int(math.ceil((hi[0] - lo[0]) / s)), int(math.ceil((hi[1] - lo[1]) / s)))
    return np.linalg.inv(g2i @ c2g), (max(size[0], 1), max(size[1], 1)), s


def _apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.asarray(pts, float).reshape(-1, 2)
    q = np.hstack([p, np.ones((len(p), 1))]) @ h.T
    return q[:, :2] / q[:, 2:3]


def _normalizer(pts: np.ndarray) -> np.ndarray:
    c = pts.mean(axis=0)
    d = np.sqrt(((pts - c) ** 2).sum(axis=1)).mean() / math.sqrt(2.0)
    s = 1.0 / max(d, 1e-9)
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def nadir_pose_from_h(h: np.ndarray, cx: float, cy: float, tile: Tile):
    """ENU ground point of the principal point and yaw of the image's up direction."""
    p = _apply_h(h, np.array([[cx, cy], [cx, cy - 20.0]]))
    xy = tile.px_to_enu(p)
    d = xy[1] - xy[0]
    return float(xy[0, 0]), float(xy[0, 1]), math.atan2(d[1], d[0])


def pose_from_homography(h_img_to_tile: np.ndarray, k: np.ndarray, tile: Tile,
                         up_yaw_below_tilt_deg: float = 20.0):
    """Camera (x, y, yaw) and tilt from nadir (deg) from the image -> ground-plane homography.

    Ground-plane PnP in closed form: [r1 r2 t] ~ K^-1 H_ground_to_image (with the ground at
    u = 0). Yaw is that of the image's up direction below ``up_yaw_below_tilt_deg`` of tilt
    (the optical axis of a near-nadir camera has no stable heading), else of the optical axis.
    Returns (None, 0) when degenerate.
    """
    gt = tile.geotransform  # tile px (OpenCV) -> ENU
    t2e = np.array([[gt[1], 0, gt[0] + 0.5 * gt[1]], [0, gt[5], gt[3] + 0.5 * gt[5]], [0, 0, 1]])
    try:
        m = np.linalg.solve(k, np.linalg.inv(t2e @ h_img_to_tile))
    except np.linalg.LinAlgError:
        return None, 0.0
    lam = 2.0 / (np.linalg.norm(m[:, 0]) + np.linalg.norm(m[:, 1]))
    r1, r2, t = lam * m[:, 0], lam * m[:, 1], lam * m[:, 2]
    if t[2] < 0:  # the ground must be in front of the camera
        r1, r2, t = -r1, -r2, -t
    u, _, vt = np.linalg.svd(np.stack([r1, r2, np.cross(r1, r2)], axis=1))
    r_cam_map = u @ vt
    c = -r_cam_map.T @ t
    if c[2] <= 0:
        return None, 0.0
    r_map_cam = r_cam_map.T
    tilt = math.degrees(math.acos(float(np.clip(-r_map_cam[2, 2], -1.0, 1.0))))
    if tilt < up_yaw_below_tilt_deg:  # near nadir: the image's up direction
        up = -r_map_cam[:, 1]
        yaw = math.atan2(up[1], up[0])
    else:
        yaw = yaw_of_rotation(r_map_cam)
    return np.array([c[0], c[1], yaw]), tilt


def homography_covariance(h: np.ndarray, src: np.ndarray, dst: np.ndarray,
                          out_fn: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Covariance of ``out_fn(H)`` from the inlier residuals, through the Jacobian of H.

    Works in Hartley-normalized coordinates (8 parameters, h33 = 1) for conditioning.
    """
    ta, tb = _normalizer(src), _normalizer(dst)
    hn = tb @ h @ np.linalg.inv(ta)
    hn = hn / hn[2, 2]
    xs = _apply_h(ta, src)
    ys = _apply_h(tb, dst)
    x, y = xs[:, 0], xs[:, 1]
    w = hn[2, 0] * x + hn[2, 1] * y + 1.0
    u = (hn[0, 0] * x + hn[0, 1] * y + hn[0, 2]) / w
    v = (hn[1, 0] * x + hn[1, 1] * y + hn[1, 2]) / w
    n = len(x)
    j = np.zeros((2 * n, 8))
    one, zero = np.ones(n), np.zeros(n)
    j[0::2] = np.stack([x / w, y / w, one / w, zero, zero, zero, -u * x / w, -u * y / w], 1)
    j[1::2] = np.stack([zero, zero, zero, x / w, y / w, one / w, -v * x / w, -v * y / w], 1)
    r = np.concatenate([u - ys[:, 0], v - ys[:, 1]])
    dof = max(2 * n - 8, 1)
    sigma2 = float((r ** 2).sum() / dof)
    cov_h = sigma2 * np.linalg.pinv(j.T @ j)
    h0 = hn.ravel()[:8]

    def full(hv):
        hm = np.append(hv, 1.0).reshape(3, 3)
        return np.linalg.inv(tb) @ hm @ ta

    g0 = out_fn(full(h0))
    jg = np.zeros((len(g0), 8))
    for k in range(8):
        eps = 1e-6 * max(1.0, abs(h0[k]))
        hp = h0.copy()
        hp[k] += eps
        dg = out_fn(full(hp)) - g0
        if len(g0) > 2:
            dg[2] = wrap_angle(dg[2])
        jg[:, k] = dg / eps
    return jg @ cov_h @ jg.T


class AerialHomographyEstimator:
    """Training-free drone-image estimator (features + homography)."""

    name = NAME

    def __init__(self, config: Optional[AerialConfig] = None,
                 matcher: Optional[Matcher] = None) -> None:
        self.config = config or AerialConfig()
        if matcher is None:
            matcher, backend = make_matcher(self.config)
        else:
            backend = 'custom'
        self._match = matcher
        self._tile_cache = None
        self.backend = backend
        self._bev: Optional[GroundBevEstimator] = None  # the fallback, made when first needed

    def estimate(self, image: np.ndarray, intrinsics: Optional[Intrinsics], tile: Tile,
                 kind: str = 'aerial', gps_xy_m=None, gps_sigma_m: Optional[float] = None,
                 heading_rad: Optional[float] = None,
                 heading_sigma_rad: Optional[float] = None,
                 altitude_m: Optional[float] = None,
                 pitch_rad: Optional[float] = None,
                 pitch_measured: bool = True) -> CrossViewEstimate:
        """Register a drone image against the tile; see :class:`CrossViewEstimate`.

        A measured pitch (``pitch_rad`` below the horizon with ``pitch_measured``: gimbal,
        IMU) is the first rectification tilt tried, and a homography whose camera tilt is more
        than ``max_tilt_error_deg`` from it is refused; otherwise the tilt comes from the
        homography alone. Where the homography gives no estimate and the tilt and the height
        above the ground are measured, the image's bird's-eye view is correlated with the tile
        as a ground view's is (``bev_fallback_range_m``): within its GPS window, or without a
        position over the whole tile.
        """
        est = self._homography(image, intrinsics, tile, gps_xy_m, gps_sigma_m, heading_rad,
                               altitude_m, pitch_rad, pitch_measured)
        rng = self.config.bev_fallback_range_m
        if est.valid or rng <= 0 or not pitch_measured or pitch_rad is None or \
                not altitude_m or altitude_m <= 0:
            return est
        if self._bev is None:
            self._bev = GroundBevEstimator(GroundConfig(bev_range_m=rng, bev_short_range_m=0.0,
                                                        bev_near_m=0.0))
        bev = self._bev.estimate(image, intrinsics, tile, kind, gps_xy_m=gps_xy_m,
                                 gps_sigma_m=gps_sigma_m, heading_rad=heading_rad,
                                 heading_sigma_rad=heading_sigma_rad, altitude_m=altitude_m,
                                 pitch_rad=pitch_rad, pitch_measured=True)
        bev.extras['homography'] = est.reason
        if not bev.valid:
            bev.reason = f'{est.reason}; bird\'s-eye view: {bev.reason}'
        return bev

    def _homography(self, image, intrinsics, tile, gps_xy_m, gps_sigma_m, heading_rad,
                    altitude_m, pitch_rad, pitch_measured) -> CrossViewEstimate:
        cfg = self.config
        name = f'{NAME}/{self.backend}'
        if image is None or image.ndim != 3 or image.shape[2] != 3:
            raise CrossViewError('image must be HxWx3 RGB uint8')
        hgt, wid = image.shape[:2]
        intr = intrinsics or Intrinsics.default_for(wid, hgt)
        alt = float(altitude_m) if altitude_m else cfg.default_altitude_m
        if alt <= 0:
            raise CrossViewError(f'altitude above ground must be positive, got {alt}')
        f = 0.5 * (intr.fx_px + intr.fy_px)
        gsd = alt / f
        # Match finer than the tile when the image covers few tile pixels.
        footprint_m = gsd * max(wid, hgt)
        ms = max(cfg.match_scale, min(cfg.max_match_scale,
                                      tile.m_per_px * cfg.min_canvas_px / footprint_m))
        s_match = tile.m_per_px / ms
        k = gsd / s_match
        tile_img, tile_mask = self._matching_tile(tile, ms)
        # Tile-upsampled px -> tile px (OpenCV centre convention).
        s_up = np.array([[1 / ms, 0, 0.5 / ms - 0.5], [0, 1 / ms, 0.5 / ms - 0.5], [0, 0, 1]])
        if heading_rad is not None:
            psis: List[float] = [float(heading_rad)]
        else:
            n = cfg.rotations_without_heading
            psis = [math.pi / 2 + 2 * math.pi * i / n for i in range(n)]
        ctx = (image, intr, alt, s_match, ms, k, tile_img, tile_mask, s_up)
        tilt_meas = None
        tilts = list(cfg.tilt_hypotheses_deg)
        if pitch_measured and pitch_rad is not None and math.isfinite(pitch_rad):
            tilt_meas = float(np.clip(90.0 - math.degrees(pitch_rad), 0.0, 80.0))
            # first the configured tilt that is as good as the measured one, else the measured
            near = [t for t in tilts if abs(t - tilt_meas) <= cfg.refine_min_tilt_change_deg]
            first = near[0] if near else tilt_meas
            tilts = [first] + [t for t in tilts if t != first]
        best = None
        for psi, tilt in [(p, t) for t in tilts for p in psis]:
            cand = self._try(ctx, psi, tilt)
            if cand is not None and (best is None or cand[0] > best[0]):
                best = cand
            if best is not None and best[0] >= cfg.enough_inliers:
                break
        if best is not None and best[0] >= cfg.min_inliers and cfg.refine_rectification:
            # Re-rectify with the pose found (tilt and yaw from ground-plane PnP), re-match.
            pnp, tilt_est = pose_from_homography(best[4], intr.K, tile, 90.0)
            if pnp is not None and abs(tilt_est - best[6]) > cfg.refine_min_tilt_change_deg:
                cand = self._try(ctx, pnp[2], tilt_est)
                if cand is not None and cand[0] >= best[0]:
                    best = cand
        if best is None:
            return CrossViewEstimate.invalid('too few feature matches for a homography', name)
        n_in, n_match, src, dst, h_tot, det, tilt = best
        ratio = n_in / max(n_match, 1)
        scale = math.sqrt(abs(det))
        extras = {'num_matches': n_match, 'inlier_ratio': ratio, 'scale_vs_altitude': scale,
                  'tilt_hypothesis_deg': tilt, 'match_scale': ms}
        if n_in < cfg.min_inliers:
            return CrossViewEstimate.invalid(
                f'only {n_in} homography inliers (< {cfg.min_inliers})', name, n_in, extras)
        if ratio < cfg.min_inlier_ratio:
            return CrossViewEstimate.invalid(
                f'inlier ratio {ratio:.2f} < {cfg.min_inlier_ratio}', name, n_in, extras)
        if not (1 / cfg.max_scale_error <= scale <= cfg.max_scale_error):
            return CrossViewEstimate.invalid(
                f'homography scale {scale:.2f}x the altitude/focal prediction', name, n_in,
                extras)
        if det <= 0:
            return CrossViewEstimate.invalid('homography mirrors the image', name, n_in, extras)
        h_ref, _ = cv2.findHomography(src, dst, 0)
        if h_ref is not None:
            h_tot = h_ref
        return self._pose(h_tot, src, dst, intr, tile, gsd, n_in, ratio, name, extras,
                          gps_xy_m, gps_sigma_m, tilt_meas)

    def _matching_tile(self, tile: Tile, ms: float):
        """Tile upsampled by ``ms`` and its eroded mask, cached for the last tile."""
        c = self._tile_cache
        if c is not None and c[0] is tile and c[1] == ms:
            return c[2], c[3]
        tile_img = tile.image
        tile_mask = tile.mask.astype(np.uint8) * 255
        if ms != 1.0:
            tile_img = cv2.resize(tile_img, None, fx=ms, fy=ms, interpolation=cv2.INTER_CUBIC)
            tile_mask = cv2.resize(tile_mask, (tile_img.shape[1], tile_img.shape[0]),
                                   interpolation=cv2.INTER_NEAREST)
        tile_mask = cv2.erode(tile_mask, np.ones((5, 5), np.uint8))
        self._tile_cache = (tile, ms, tile_img, tile_mask)
        return tile_img, tile_mask

    def _try(self, ctx, psi: float, tilt: float):
        """Match the image rectified for one (yaw, tilt) hypothesis; best homography or None."""
        cfg = self.config
        image, intr, alt, s_match, ms, k, tile_img, tile_mask, s_up = ctx
        i2c, canvas, s_can = rectification(intr, psi, math.radians(tilt), alt, s_match,
                                           cfg.max_range_factor * alt, cfg.max_canvas_px)
        a3 = np.diag([s_can / s_match, s_can / s_match, 1.0])  # canvas -> match px
        warped = cv2.warpPerspective(image, i2c, canvas, flags=cv2.INTER_AREA
                                     if k < 1 else cv2.INTER_LINEAR)
        pa, pb, _ = self._match(warped, tile_img, tile_mask)
        pa = _apply_h(a3, pa)
        a3 = a3 @ i2c
        if len(pa) < 4:
            return None
        hm, inl = cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, cfg.ransac_reproj_px * ms,
                                     maxIters=cfg.ransac_iterations, confidence=0.999)
        if hm is None:
            return None
        inl = inl.ravel().astype(bool)
        src = _apply_h(np.linalg.inv(a3), pa[inl])
        dst = _apply_h(s_up, pb[inl])
        # In the rectified frame the homography is near a rotation: scale ~ 1.
        cm = np.median(pa[inl], axis=0)
        det = float(np.linalg.det(_local_jacobian(hm, cm[0], cm[1])))
        return (int(inl.sum()), len(pa), src, dst, s_up @ hm @ a3, det, tilt)

    def _pose(self, h, src, dst, intr, tile, gsd, n_in, ratio, name, extras, gps_xy_m,
              gps_sigma_m, tilt_meas: Optional[float] = None) -> CrossViewEstimate:
        cfg = self.config
        cx, cy = intr.cx_px, intr.cy_px
        extras['H_image_to_tile'] = h.tolist()

        def nadir(hm):
            return np.array(nadir_pose_from_h(hm, cx, cy, tile))

        def planar(hm):
            return pose_from_homography(hm, intr.K, tile, cfg.up_yaw_below_tilt_deg)[0]

        x, y, yaw = nadir(h)
        out_fn = nadir
        pose, tilt = pose_from_homography(h, intr.K, tile, cfg.up_yaw_below_tilt_deg)
        extras['tilt_deg'] = tilt
        if tilt_meas is not None and cfg.max_tilt_error_deg > 0 and (
                pose is None or abs(tilt - tilt_meas) > cfg.max_tilt_error_deg):
            shown = 'no camera pose' if pose is None else f'camera tilt {tilt:.1f} deg'
            return CrossViewEstimate.invalid(
                f'homography gives {shown}, the measured tilt is {tilt_meas:.1f} deg', name,
                n_in, extras)
        if pose is not None and tilt > cfg.oblique_threshold_deg:
            x, y, yaw = pose
            out_fn = planar
            extras['pose_model'] = 'ground_plane_pnp'
        else:
            extras['pose_model'] = 'nadir_principal_point'
        cov = homography_covariance(h, src, dst, out_fn)
        if not np.all(np.isfinite(cov)):
            return CrossViewEstimate.invalid('degenerate homography covariance', name, n_in,
                                             extras)
        cov = cfg.covariance_scale * cov
        if out_fn is nadir and pose is not None:
            # The nadir model ignores the small tilt the homography shows: its position is off
            # by up to the vector from the ground-plane PnP centre to the principal point's
            # ground point (altitude * tan(tilt)); that vector is added as one sigma.
            d = np.array([x - pose[0], y - pose[1]])
            cov[:2, :2] += np.outer(d, d)
            extras['nadir_offset_m'] = float(np.hypot(*d))
        cov = 0.5 * (cov + cov.T) + np.diag([cfg.sigma_floor_xy_m ** 2] * 2
                                            + [cfg.sigma_floor_yaw_rad ** 2])
        if gps_xy_m is not None and cfg.gps_gate_sigmas > 0:
            sg = float(gps_sigma_m or 0.0)
            d = math.hypot(x - float(gps_xy_m[0]), y - float(gps_xy_m[1]))
            gate = cfg.gps_gate_sigmas * math.sqrt(sg ** 2 + cov[0, 0] + cov[1, 1])
            if d > gate:
                return CrossViewEstimate.invalid(
                    f'estimate {d:.1f} m from the GPS prior (gate {gate:.1f} m)', name, n_in,
                    extras)
        conf = (1.0 - math.exp(-n_in / cfg.confidence_inliers)) * min(1.0, ratio / 0.3)
        return CrossViewEstimate(valid=True, x_m=float(x), y_m=float(y),
                                 yaw_rad=wrap_angle(float(yaw)), covariance=cov,
                                 confidence=float(conf), num_inliers=n_in, estimator=name,
                                 extras=extras)


def _local_jacobian(h: np.ndarray, u: float, v: float) -> np.ndarray:
    """2x2 Jacobian of the homography at an image point."""
    e = 1.0
    p = _apply_h(h, np.array([[u, v], [u + e, v], [u, v + e]]))
    return np.stack([(p[1] - p[0]) / e, (p[2] - p[0]) / e], axis=1)
