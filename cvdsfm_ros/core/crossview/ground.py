"""Ground image -> satellite tile: bird's-eye view by ground-plane homography + dense NCC.

The training-free counterpart of the geometry-guided idea of Shi et al. (ICCV 2023): for each
yaw hypothesis within the heading uncertainty the ground image is projected onto the ground
plane (camera height and pitch known) as a north-up bird's-eye view (BEV) at the tile's
resolution, and its masked normalized cross-correlation (intensity and gradient magnitude)
with the satellite tile is computed over the translation window given by the GPS sigma. The
score volume becomes a distribution by a softmax with a temperature; its weighted moments
give mean and covariance. Searched over a whole raster (no position), a peak that is not
distinct (best minus the best score elsewhere below a margin) gives "no confident estimate"
rather than a Gaussian over scattered peaks. Within a GPS window the estimate is fused with
the GPS downstream, so a flat or repeated pattern (a road seen along its length) only widens
its covariance, along the road, and it still says where across the road the camera is.
"""

from __future__ import annotations

import logging
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Optional, Tuple

import cv2
import numpy as np

from cvdsfm_ros.core.crossview.config import GroundConfig
from cvdsfm_ros.core.crossview.types import CrossViewEstimate, CrossViewError, wrap_angle
from cvdsfm_ros.core.tiles import Tile
from cvdsfm_ros.core.types import Intrinsics

LOG = logging.getLogger(__name__)
NAME = 'ground_bev_correlation'
_EPS = 1e-6
# Feature standard deviation below which a window counts as flat (grey levels).
_MIN_STD = 0.5


def view_pitch_rad(measured_elevation_deg: Optional[float] = None,
                   map_pitch_down_rad: Optional[float] = None,
                   nominal_pitch_down_deg: Optional[float] = None) -> Optional[float]:
    """Return the pitch below the horizon a ground image's bird's-eye view is made with.

    In this order: the measured tilt (IMU, gimbal: the optical axis' elevation, -90 = nadir),
    the vehicle's newest pose in the map, the camera mount's nominal pitch; None (the
    estimator's ``pitch_deg``) when none is known. The offline pipeline and the
    ``cross_view_prior`` node both take it from here.
    """
    if measured_elevation_deg is not None and math.isfinite(measured_elevation_deg):
        return math.radians(-float(measured_elevation_deg))
    if map_pitch_down_rad is not None and math.isfinite(map_pitch_down_rad):
        return float(map_pitch_down_rad)
    if nominal_pitch_down_deg is not None and math.isfinite(nominal_pitch_down_deg):
        return math.radians(float(nominal_pitch_down_deg))
    return None


def ground_to_image(de_m: np.ndarray, dn_m: np.ndarray, yaw_rad: float, height_m: float,
                    pitch_rad: float, intr: Intrinsics) -> Tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]:
    """Project ground points (ENU offsets from the camera) into the image: u, v, depth."""
    fwd = de_m * math.cos(yaw_rad) + dn_m * math.sin(yaw_rad)
    right = de_m * math.sin(yaw_rad) - dn_m * math.cos(yaw_rad)
    down = np.full_like(fwd, height_m)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    xc = right
    yc = down * cp - fwd * sp
    zc = down * sp + fwd * cp
    zs = np.where(zc > _EPS, zc, np.nan)
    u = intr.fx_px * xc / zs + intr.cx_px
    v = intr.fy_px * yc / zs + intr.cy_px
    return u, v, zc


def render_bev(image: np.ndarray, intr: Intrinsics, yaw_rad: float, height_m: float,
               pitch_rad: float, m_per_px: float, range_m: float, near_m: float = 0.0):
    """North-up BEV of a ground image around the camera (camera at the centre pixel).

    Returns the BEV (same channels as ``image``) and its validity mask.
    """
    half = int(math.ceil(range_m / m_per_px))
    n = 2 * half + 1
    ax = (np.arange(n) - half) * m_per_px
    de, dn = np.meshgrid(ax, -ax)
    u, v, z = ground_to_image(de, dn, yaw_rad, height_m, pitch_rad, intr)
    dist = np.hypot(de, dn)
    fwd = de * math.cos(yaw_rad) + dn * math.sin(yaw_rad)
    h, w = image.shape[:2]
    ok = (np.isfinite(u) & (z > 0.1) & (dist <= range_m) & (fwd >= near_m)
          & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1))
    mx = np.where(ok, u, -1).astype(np.float32)
    my = np.where(ok, v, -1).astype(np.float32)
    bev = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return bev, ok


def _features(gray: np.ndarray, mask: np.ndarray, blur_px: float):
    """Per-pixel feature channels (intensity, gradient magnitude) and an eroded mask."""
    g = gray.astype(np.float32)
    if blur_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur_px)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx * gx + gy * gy)
    m = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    return [g, mag], m


def masked_ncc(search: np.ndarray, templ: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Masked normalized cross-correlation of a template over every offset of a search image.

    Sums over the mask are computed with cv2.matchTemplate (TM_CCORR, DFT-based).
    """
    m = mask.astype(np.float32)
    n = max(float(m.sum()), 1.0)
    t = templ.astype(np.float32) * m
    st = float(t.sum())
    stt = float((t * t).sum())
    img = search.astype(np.float32)
    s_it = cv2.matchTemplate(img, t, cv2.TM_CCORR)
    s_i = cv2.matchTemplate(img, m, cv2.TM_CCORR)
    s_ii = cv2.matchTemplate(img * img, m, cv2.TM_CCORR)
    num = s_it - s_i * st / n
    var_t = max(stt - st * st / n, _EPS)
    var_i = s_ii - s_i * s_i / n
    # Flat windows (no-data fill, padding) carry no evidence: score 0, not a blow-up.
    flat = var_i < n * _MIN_STD ** 2
    ncc = num / np.sqrt(var_t * np.maximum(var_i, _EPS))
    ncc[flat] = 0.0
    return np.clip(ncc, -1.0, 1.0)


def _spread(est: CrossViewEstimate) -> float:
    """Return the determinant of an estimate's x/y covariance (smaller: it says more)."""
    return float(np.linalg.det(np.asarray(est.covariance, float)[:2, :2]))


class GroundBevEstimator:
    """Training-free ground-image estimator (BEV + dense correlation)."""

    name = NAME

    def __init__(self, config: Optional[GroundConfig] = None) -> None:
        self.config = config or GroundConfig()

    def estimate(self, image: np.ndarray, intrinsics: Optional[Intrinsics], tile: Tile,
                 kind: str = 'ground', gps_xy_m=None, gps_sigma_m: Optional[float] = None,
                 heading_rad: Optional[float] = None,
                 heading_sigma_rad: Optional[float] = None,
                 altitude_m: Optional[float] = None,
                 pitch_rad: Optional[float] = None,
                 pitch_measured: bool = True) -> CrossViewEstimate:
        """Register a ground image against the tile.

        ``altitude_m``: camera height above the ground; ``pitch_rad``: pitch below the horizon
        (from gravity or the map); each falls back to the config when not given.
        ``pitch_measured`` False (a nominal pitch, or another image's in the map): only the
        shorter view is made, as a pitch error moves far ground most.
        """
        if image is None or image.ndim != 3 or image.shape[2] != 3:
            raise CrossViewError('image must be HxWx3 RGB uint8')
        best = None
        measured = pitch_measured and pitch_rad is not None
        for range_m in self.ranges_m(measured):
            est = self._estimate_range(image, intrinsics, tile, range_m, gps_xy_m, gps_sigma_m,
                                       heading_rad, heading_sigma_rad, altitude_m, pitch_rad)
            if best is None or (est.valid and (not best.valid or
                                               _spread(est) < _spread(best))):
                best = est
        return best

    def ranges_m(self, pitch_measured: bool = True) -> Tuple[float, ...]:
        """Return the BEV ranges to try: both, or the shorter alone for an unmeasured pitch.

        Far ground is where a ground image is least faithful (low grazing angle, anything
        standing on the ground smeared along the ray); on real texture a shorter view is often
        the one that matches, on sharp texture the longer one finds more. A pitch error of
        ``d`` rad moves ground at distance ``r`` by about ``r^2 d / h``: 1 deg at 2 m height is
        1.3 m at 12 m and 3.5 m at 20 m.
        """
        cfg = self.config
        short = cfg.bev_short_range_m
        if 0.0 < short < cfg.bev_range_m:
            short = max(short, cfg.bev_near_m + 1.0)
            return (cfg.bev_range_m, short) if pitch_measured else (short,)
        return (cfg.bev_range_m,)

    def _estimate_range(self, image, intrinsics, tile, range_m, gps_xy_m, gps_sigma_m,
                        heading_rad, heading_sigma_rad, altitude_m,
                        pitch_rad) -> CrossViewEstimate:
        cfg = self.config
        h_img, w_img = image.shape[:2]
        intr = intrinsics or Intrinsics.default_for(w_img, h_img)
        cam_h = float(altitude_m) if altitude_m else cfg.camera_height_m
        pitch = float(pitch_rad) if pitch_rad is not None else math.radians(cfg.pitch_deg)
        s = tile.m_per_px
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        tile_gray = cv2.cvtColor(tile.image, cv2.COLOR_RGB2GRAY)
        # Translation window in tile pixels.
        half = int(math.ceil(range_m / s))
        if gps_xy_m is None:  # the whole tile: the box around its raster data
            rows, cols = np.nonzero(tile.mask)
            if not len(rows):
                return CrossViewEstimate.invalid('satellite tile has no data', NAME)
            center = np.array([(cols.min() + cols.max()) / 2.0, (rows.min() + rows.max()) / 2.0])
            rad = int(math.ceil(max(cols.max() - cols.min(), rows.max() - rows.min()) / 2.0))
        else:
            center = tile.enu_to_px(np.asarray(gps_xy_m, float)[:2])
            sg = float(gps_sigma_m or cfg.default_gps_sigma_m)
            rad = int(math.ceil(cfg.search_sigmas * sg / s))
        ci, cj = int(round(center[1])), int(round(center[0]))
        r0, c0 = ci - rad - half, cj - rad - half
        r1, c1 = ci + rad + half + 1, cj + rad + half + 1
        pad = max(0, -r0, -c0, r1 - tile_gray.shape[0], c1 - tile_gray.shape[1])
        tg = cv2.copyMakeBorder(tile_gray, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
        tm = cv2.copyMakeBorder(tile.mask.astype(np.uint8), pad, pad, pad, pad,
                                cv2.BORDER_CONSTANT, value=0)
        region = tg[r0 + pad:r1 + pad, c0 + pad:c1 + pad]
        region_mask = tm[r0 + pad:r1 + pad, c0 + pad:c1 + pad]
        if region_mask.mean() < cfg.min_valid_fraction:
            return CrossViewEstimate.invalid('satellite tile has no data in the search window',
                                             NAME)
        sat_feats, _ = _features(region, region_mask > 0, cfg.blur_px)
        # Fill no-data with the mean so it does not correlate.
        fill = region_mask == 0
        for f in sat_feats:
            f[fill] = float(f[~fill].mean()) if (~fill).any() else 0.0
        yaws = self._yaw_hypotheses(heading_rad, heading_sigma_rad)

        def score(yaw: float) -> Optional[np.ndarray]:
            bev, ok = render_bev(gray, intr, yaw, cam_h, pitch, s, range_m, cfg.bev_near_m)
            feats, m = _features(bev, ok, cfg.blur_px)
            if m.sum() < 50:
                return None
            return np.mean([masked_ncc(sf, tf, m) for sf, tf in zip(sat_feats, feats)], axis=0)

        # OpenCV releases the GIL: the yaw hypotheses are scored on parallel threads.
        with ThreadPoolExecutor(max(1, min(cfg.threads, len(yaws)))) as pool:
            scores = list(pool.map(score, yaws))
        if any(sc is None for sc in scores):
            return CrossViewEstimate.invalid('bird\'s-eye view is empty (camera height / '
                                             'pitch / intrinsics?)', NAME)
        vol = np.stack(scores)  # (yaw, dy, dx)
        est = self._summarize(vol, yaws, (r0, c0), half, tile,
                              sg if gps_xy_m is not None else None)
        est.extras['bev_range_m'] = float(range_m)
        return est

    def _yaw_hypotheses(self, heading_rad, heading_sigma_rad) -> np.ndarray:
        cfg = self.config
        step = math.radians(cfg.yaw_step_deg)
        if heading_rad is None:
            sig = math.radians(cfg.default_heading_sigma_deg)
            heading_rad = 0.0
        else:
            sig = float(heading_sigma_rad or math.radians(cfg.default_heading_sigma_deg))
        half_w = min(cfg.yaw_search_sigmas * sig, math.pi)
        if half_w >= math.pi - 1e-9:
            return np.arange(-math.pi, math.pi, step)
        n = int(math.ceil(half_w / step))
        return float(heading_rad) + step * np.arange(-n, n + 1)

    def _summarize(self, vol, yaws, origin, half, tile,
                   window_sigma_m: Optional[float]) -> CrossViewEstimate:
        """Turn the score volume into an estimate (``window_sigma_m``: the GPS window's)."""
        cfg = self.config
        s = tile.m_per_px
        k = int(np.argmax(vol))
        yi, dy, dx = np.unravel_index(k, vol.shape)
        best = float(vol[yi, dy, dx])
        # Camera pixel in the tile for every offset: origin + offset + half.
        yy, xx = np.ogrid[:vol.shape[1], :vol.shape[2]]
        dist_m = np.hypot(yy - dy, xx - dx) * s
        dyaw = np.abs(np.angle(np.exp(1j * (yaws - yaws[yi]))))
        far = (dist_m[None] > cfg.exclusion_radius_m) | (
            dyaw[:, None, None] > math.radians(cfg.exclusion_yaw_deg))
        second = float(vol[far].max()) if far.any() else -1.0
        margin = best - second
        extras = {'peak_ncc': best, 'second_ncc': second, 'margin': margin}
        if best < cfg.min_peak_ncc:
            return CrossViewEstimate.invalid(f'correlation peak {best:.2f} < '
                                             f'{cfg.min_peak_ncc}', NAME, extras=extras)
        windowed = window_sigma_m is not None
        need = cfg.window_min_peak_margin if windowed else cfg.min_peak_margin
        if margin < need:
            return CrossViewEstimate.invalid(f'correlation peak not distinct (margin '
                                             f'{margin:.3f} < {need})', NAME, extras=extras)
        w = np.exp((vol - best) / cfg.temperature)
        w /= w.sum()
        # East of every column and north of every row of the camera pixel in the tile
        # (origin + offset + half); the moments are sums over the yaw, row and column axes.
        cols = origin[1] + np.arange(vol.shape[2]) + half
        rows = origin[0] + np.arange(vol.shape[1]) + half
        east = tile.px_to_enu(np.stack([cols, np.zeros_like(cols)], -1))[:, 0]
        north = tile.px_to_enu(np.stack([np.zeros_like(rows), rows], -1))[:, 1]
        # Report the peak (MAP); the covariance is the softmax's second moment about it, so
        # it also covers the distance between the peak and the distribution's mean.
        mx, my, myaw = float(east[dx]), float(north[dy]), 0.0
        de, dn = east - mx, north - my
        rel_yaw = np.angle(np.exp(1j * (yaws - yaws[yi])))
        w_rc = w.sum(0)
        c_ee = float(w_rc.sum(0) @ (de * de))
        c_nn = float(w_rc.sum(1) @ (dn * dn))
        c_en = float(dn @ w_rc @ de)
        c_ey = float(rel_yaw @ (w.sum(1) @ de))
        c_ny = float(rel_yaw @ (w.sum(2) @ dn))
        c_yy = float(w.sum((1, 2)) @ (rel_yaw * rel_yaw))
        cov = np.array([[c_ee, c_en, c_ey], [c_en, c_nn, c_ny], [c_ey, c_ny, c_yy]])
        step = math.radians(cfg.yaw_step_deg)
        cov += np.diag([s * s / 12 + cfg.sigma_floor_xy_m ** 2] * 2
                       + [step * step / 12 + cfg.sigma_floor_yaw_rad ** 2])
        narrow_m = math.sqrt(max(float(np.linalg.eigvalsh(cov[:2, :2])[0]), 0.0))
        extras['narrowest_sigma_m'] = narrow_m
        if windowed and narrow_m >= window_sigma_m:
            return CrossViewEstimate.invalid(
                f'correlation no narrower than the GPS (sigma {narrow_m:.1f} m >= '
                f'{window_sigma_m:.1f} m in every direction)', NAME, extras=extras)
        peak_mass = float(w[~far].sum())
        conf = min(1.0, margin / max(2 * cfg.min_peak_margin, _EPS)) * peak_mass
        extras['peak_mass'] = peak_mass
        return CrossViewEstimate(valid=True, x_m=mx, y_m=my,
                                 yaw_rad=wrap_angle(float(yaws[yi]) + myaw), covariance=cov,
                                 confidence=float(conf), num_inliers=0, estimator=NAME,
                                 extras=extras)
