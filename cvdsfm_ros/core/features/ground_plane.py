"""Matching across viewpoints by ground-plane rectification (bird's-eye views).

A camera whose tilt to gravity (pitch, roll) and height above a flat ground are known (IMU,
mount, terrain model) can be re-sampled onto the ground plane at a chosen ground sampling
distance (GSD): inverse perspective mapping. Two such views of the same ground differ only by
a 2-D rotation and translation (the yaw and the position are left unknown) at the same scale,
so a ground view at grazing incidence and a drone view from above become comparable. Features
are extracted on the rectified images, matched, verified with a 2-D similarity (RANSAC, scale
checked against 1) and mapped back to original pixels through the rectification homography.

Conventions: ``pitch_rad`` and ``roll_rad`` are those of :func:`cvdsfm_ros.core.frames.rpy_matrix`
applied to ``camera_link`` (x forward, y left, z up): positive pitch looks down, positive roll
turns the image clockwise as seen by the camera (its right side down). Pixel centres at
integers (OpenCV).

>>> cam = GroundCamera(K, pitch_rad=0.35, roll_rad=0.0, height_m=1.7)   # doctest: +SKIP
>>> rect = rectify(img, cam, gsd_m=0.05, range_m=(2.0, 15.0))           # doctest: +SKIP
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional, Tuple

import cv2
import numpy as np

from cvdsfm_ros.core.features.types import Features
from cvdsfm_ros.core.frames import R_LINK_OPTICAL, rpy_matrix, rpy_of_matrix

if TYPE_CHECKING:  # the registry imports torch: not for the nodes that only need the geometry
    from cvdsfm_ros.core.features.registry import Pipeline


@dataclass(frozen=True)
class GroundCamera:
    """What rectification needs of a camera: intrinsics, tilt to gravity, height above ground."""

    K: np.ndarray  # noqa: N815 - the conventional name of the matrix
    pitch_rad: float
    roll_rad: float
    height_m: float


@dataclass(frozen=True)
class Rectified:
    """A bird's-eye view: columns to the camera's right, rows backwards (forward is up).

    ``H_rect_to_orig`` maps rectified pixels to original pixels (homogeneous, 3x3); ``mask``
    is True where the view holds image content within the range.
    """

    image: np.ndarray
    mask: np.ndarray
    H_rect_to_orig: np.ndarray  # noqa: N815
    gsd_m: float


@dataclass(frozen=True)
class GroundPlaneMatches:
    """Matches of two rectified views.

    ``indices`` index the two rectified feature sets; ``pts_a`` / ``pts_b`` are the matched
    keypoints in ORIGINAL pixels; ``inliers`` marks those consistent with ``transform`` (2x3,
    rectified a -> rectified b, None when RANSAC failed or its scale was implausible).
    """

    indices: np.ndarray
    pts_a: np.ndarray
    pts_b: np.ndarray
    inliers: np.ndarray
    transform: Optional[np.ndarray]


def tilt_of_rotation(R_map_cam: np.ndarray) -> Tuple[float, float]:  # noqa: N803
    """Return (pitch_rad, roll_rad) of an optical-frame camera rotation (map z up).

    Looking straight up or down, roll and yaw are one rotation: roll is 0 there.
    """
    R_link = np.asarray(R_map_cam, float) @ R_LINK_OPTICAL.T  # noqa: N806
    roll, pitch, _ = rpy_of_matrix(R_link)
    if np.hypot(R_link[2, 1], R_link[2, 2]) < 1e-9:
        roll = 0.0
    return pitch, roll


def level_rotation(pitch_rad: float, roll_rad: float) -> np.ndarray:
    """Return R_level_cam: optical frame in the camera's level frame (x heading, z up)."""
    return rpy_matrix(roll_rad, pitch_rad, 0.0) @ R_LINK_OPTICAL


def apply_homography(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map (N, 2) points through a 3x3 homography."""
    p = np.asarray(pts, float).reshape(-1, 2)
    q = np.hstack([p, np.ones((len(p), 1))]) @ np.asarray(h, float).T
    return q[:, :2] / q[:, 2:3]


def _ground_to_image(cam: GroundCamera) -> np.ndarray:
    """Homography from level-frame ground (x forward, y left) metres to original pixels."""
    r = level_rotation(cam.pitch_rad, cam.roll_rad)
    plane = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -cam.height_m]])
    return np.asarray(cam.K, float) @ r.T @ plane


def _visible(cam: GroundCamera, xy: np.ndarray, size: Tuple[int, int],
             range_m: Tuple[float, float]) -> np.ndarray:
    """Ground points (level frame) in front of the camera, in the image and within range."""
    g2i = _ground_to_image(cam)
    q = np.hstack([xy, np.ones((len(xy), 1))]) @ g2i.T
    w, h = size
    with np.errstate(divide='ignore', invalid='ignore'):
        u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    dist = np.hypot(xy[:, 0], xy[:, 1])
    return ((q[:, 2] > 1e-6) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
            & (dist >= range_m[0]) & (dist <= range_m[1]))


def rectify(image: np.ndarray, cam: GroundCamera, gsd_m: float,
            range_m: Tuple[float, float] = (2.0, 15.0), max_side_px: int = 2048) -> Rectified:
    """Project ``image`` onto the ground plane at ``gsd_m`` metres per pixel.

    Only ground between ``range_m`` (horizontal distance from the camera's nadir point,
    metres) is kept; the far limit shrinks until the view fits ``max_side_px``.
    Raises ValueError when no ground within range is visible.
    """
    if cam.height_m <= 0 or gsd_m <= 0:
        raise ValueError(f'height ({cam.height_m}) and GSD ({gsd_m}) must be positive')
    size = (image.shape[1], image.shape[0])
    near, far = float(range_m[0]), float(range_m[1])
    step = max(gsd_m, far / 200.0)
    ax = np.arange(-far, far + step, step)
    gx, gy = np.meshgrid(ax, ax)
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    while True:
        vis = grid[_visible(cam, grid, size, (near, far))]
        if len(vis) == 0:
            raise ValueError('no ground within range is visible (tilt / height / range?)')
        lo, hi = vis.min(axis=0) - step, vis.max(axis=0) + step
        hi = np.minimum(hi, far)
        lo = np.maximum(lo, -far)
        n_cols = int(math.ceil((hi[1] - lo[1]) / gsd_m)) + 1  # columns run along -y
        n_rows = int(math.ceil((hi[0] - lo[0]) / gsd_m)) + 1  # rows run along -x
        if max(n_cols, n_rows) <= max_side_px or far <= near + gsd_m:
            break
        far = near + 0.8 * (far - near)
    # rectified (u, v) -> level ground (x, y): x = hi_x - g v, y = hi_y - g u
    r2g = np.array([[0.0, -gsd_m, hi[0]], [-gsd_m, 0.0, hi[1]], [0.0, 0.0, 1.0]])
    h_rect_to_orig = _ground_to_image(cam) @ r2g
    h_rect_to_orig = h_rect_to_orig / h_rect_to_orig[2, 2]
    warped = cv2.warpPerspective(image, h_rect_to_orig, (n_cols, n_rows),
                                 flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT)
    uu, vv = np.meshgrid(np.arange(n_cols, dtype=float), np.arange(n_rows, dtype=float))
    ground = apply_homography(r2g, np.column_stack([uu.ravel(), vv.ravel()]))
    mask = _visible(cam, ground, size, (near, far)).reshape(n_rows, n_cols)
    warped[~mask] = 0
    return Rectified(warped, mask, h_rect_to_orig, float(gsd_m))


def rotate_rectified(rect: Rectified, quarter_turns: int) -> Rectified:
    """Return the view turned counter-clockwise by ``quarter_turns`` x 90 deg, H updated.

    For features that are not rotation invariant (DISK, ...): match against each turn.
    """
    k = quarter_turns % 4
    img, mask = rect.image, rect.mask
    h = np.asarray(rect.H_rect_to_orig, float)
    for _ in range(k):
        # np.rot90 once: new (u, v) = (v, W - 1 - u), so old (u, v) = (W - 1 - v, u).
        w = img.shape[1]
        h = h @ np.array([[0.0, -1.0, w - 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        img, mask = np.rot90(img), np.rot90(mask)
    return Rectified(np.ascontiguousarray(img), np.ascontiguousarray(mask), h, rect.gsd_m)


def extract_rectified(pipe: Pipeline, rect: Rectified, border_px: int = 4) -> Features:
    """Features of a rectified view, dropping those within ``border_px`` of its mask edge.

    Keypoints stay in RECTIFIED pixels (map them with ``rect.H_rect_to_orig``).
    """
    feats = pipe.extract(rect.image)
    m = rect.mask.astype(np.uint8)
    if border_px > 0:
        m = cv2.erode(m, np.ones((2 * border_px + 1, 2 * border_px + 1), np.uint8))
    k = np.round(feats.keypoints).astype(int)
    h, w = m.shape
    inside = (k[:, 0] >= 0) & (k[:, 0] < w) & (k[:, 1] >= 0) & (k[:, 1] < h)
    keep = np.zeros(len(k), bool)
    keep[inside] = m[k[inside, 1], k[inside, 0]] > 0
    return Features(feats.keypoints[keep], feats.scores[keep], feats.descriptors[keep],
                    feats.image_size, feats.preset)


def match_rectified(pipe: Pipeline, fa: Features, ra: Rectified, fb: Features, rb: Rectified,
                    ransac_px: float = 4.0, max_scale: float = 1.3,
                    min_inliers: int = 6) -> GroundPlaneMatches:
    """Match two rectified feature sets, verify with a 2-D similarity, map to original pixels.

    ``ransac_px`` is the RANSAC threshold in rectified pixels; a similarity whose scale is
    beyond ``max_scale`` (or its inverse), or with fewer than ``min_inliers`` inliers, marks
    no match as an inlier.
    """
    m = pipe.match(fa, fb)
    idx = np.asarray(m.indices, np.int64).reshape(-1, 2)
    qa = fa.keypoints[idx[:, 0]].astype(float)
    qb = fb.keypoints[idx[:, 1]].astype(float)
    inl = np.zeros(len(idx), bool)
    transform = None
    if len(idx) >= 3:
        t, mask = cv2.estimateAffinePartial2D(qa, qb, method=cv2.RANSAC,
                                              ransacReprojThreshold=ransac_px, maxIters=5000,
                                              confidence=0.999, refineIters=10)
        if t is not None:
            scale = math.sqrt(abs(float(np.linalg.det(t[:, :2]))))
            ok = mask.ravel().astype(bool)
            if 1.0 / max_scale <= scale <= max_scale and ok.sum() >= min_inliers:
                inl, transform = ok, t
    return GroundPlaneMatches(idx, apply_homography(ra.H_rect_to_orig, qa),
                              apply_homography(rb.H_rect_to_orig, qb), inl, transform)


def match_via_ground_plane(pipe: Pipeline, image_a: np.ndarray, cam_a: GroundCamera,
                           image_b: np.ndarray, cam_b: GroundCamera, gsd_m: float,
                           range_a_m: Tuple[float, float] = (2.0, 15.0),
                           range_b_m: Tuple[float, float] = (2.0, 15.0),
                           **match_kw) -> GroundPlaneMatches:
    """Rectify both images, extract, match and verify (see :func:`match_rectified`)."""
    ra = rectify(image_a, cam_a, gsd_m, range_a_m)
    rb = rectify(image_b, cam_b, gsd_m, range_b_m)
    return match_rectified(pipe, extract_rectified(pipe, ra), ra, extract_rectified(pipe, rb),
                           rb, **match_kw)


@dataclass(frozen=True)
class GroundView:
    """An image's bird's-eye view with its features (keypoints in rectified pixels)."""

    rect: Rectified
    features: Features

    def keypoints_in_image(self) -> np.ndarray:
        """Return the features' keypoints in the original image's pixels, (N, 2)."""
        return apply_homography(self.rect.H_rect_to_orig, self.features.keypoints)


def camera_from_attitude(K: np.ndarray, elevation_deg: float, roll_deg: float,  # noqa: N803
                         height_m: float) -> GroundCamera:
    """Return a GroundCamera from a gimbal attitude (optical-axis elevation, -90 = nadir)."""
    return GroundCamera(np.asarray(K, float), math.radians(-float(elevation_deg)),
                        math.radians(float(roll_deg)), float(height_m))


def ground_view(pipe: Pipeline, image: np.ndarray, cam: GroundCamera, gsd_m: float,
                range_m: Tuple[float, float], min_features: int = 8) -> Optional[GroundView]:
    """Rectify and extract; None when no ground is in range or too few features are found."""
    try:
        rect = rectify(image, cam, gsd_m, range_m)
    except ValueError:
        return None
    feats = extract_rectified(pipe, rect)
    if len(feats) < min_features:
        return None
    return GroundView(rect, feats)
