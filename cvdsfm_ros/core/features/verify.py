"""Geometric verification of tentative matches with OpenCV USAC (MAGSAC++)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import cv2
import numpy as np

from cvdsfm_ros.core.features.config import FeatureConfig
from cvdsfm_ros.core.features.types import FeatureError, Matches

MODELS = ('auto', 'homography', 'essential', 'fundamental')
_DEFAULT = FeatureConfig()
# fewest correspondences each model needs
_MIN_POINTS = {'homography': 4, 'essential': 5, 'fundamental': 8}


@dataclass(frozen=True)
class Verified:
    """Result of :func:`verify_matches`.

    ``inliers`` is a mask over the matches, all False when fewer than ``min_inliers`` survive;
    ``candidate_inliers`` is the best model's count before that threshold.
    """

    inliers: np.ndarray          # (M,) bool
    geometry_type: str           # 'none' | 'homography' | 'essential' | 'fundamental'
    matrix: Optional[np.ndarray]  # (3, 3) or None
    num_inliers: int
    candidate_inliers: int = 0


def _rejected(m: int, candidate: int = 0) -> Verified:
    return Verified(np.zeros(m, bool), 'none', None, 0, candidate)


def _normalise(pts: np.ndarray, K: np.ndarray) -> np.ndarray:  # noqa: N803
    """Pixels -> normalised camera coordinates."""
    h = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(K).T
    return h[:, :2] / h[:, 2:]


def _prefiltered(pa: np.ndarray, pb: np.ndarray, max_error_px: float, confidence: float,
                 max_iterations: int) -> np.ndarray:
    """Return the indices of the matches a fundamental matrix or a homography accepts."""
    keep = np.zeros(len(pa), bool)
    for fit in (lambda: cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, max_error_px,
                                               confidence, max_iterations),
                lambda: cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, max_error_px,
                                           maxIters=max_iterations, confidence=confidence)):
        try:
            _, mask = fit()
        except cv2.error:
            continue
        if mask is not None:
            keep |= mask.ravel().astype(bool)
    return np.flatnonzero(keep)


def verify_matches(kp_a: np.ndarray, kp_b: np.ndarray,
                   matches: Union[Matches, np.ndarray],
                   K_a: Optional[np.ndarray] = None,  # noqa: N803
                   K_b: Optional[np.ndarray] = None,  # noqa: N803
                   model: str = 'auto', max_error_px: float = _DEFAULT.ransac_max_error_px,
                   min_inliers: int = _DEFAULT.min_inliers,
                   confidence: float = _DEFAULT.ransac_confidence,
                   max_iterations: int = _DEFAULT.ransac_max_iterations,
                   prefilter: bool = _DEFAULT.ransac_prefilter) -> Verified:
    """Fit a homography / essential / fundamental matrix to the matches with USAC MAGSAC++.

    'auto' picks 'essential' when both ``K_a`` and ``K_b`` are given, else 'fundamental'.
    The essential matrix is fitted on normalised coordinates with the pixel threshold divided
    by the mean focal length, so ``K_a`` and ``K_b`` may differ. With ``prefilter`` a pair is
    first checked by a fundamental matrix and a homography (cheap minimal solvers) at twice
    the threshold: when together they explain fewer than ``min_inliers`` matches, no essential
    matrix can, and the pair is rejected without the 5-point search, which on such pairs runs
    all its iterations (the homography covers planar scenes, where F is degenerate).
    """
    if model not in MODELS:
        raise FeatureError(f'unknown verification model {model!r}; known: {MODELS}')
    idx = matches.indices if isinstance(matches, Matches) else np.asarray(matches, np.int64)
    idx = idx.reshape(-1, 2)
    m = len(idx)
    if model == 'auto':
        model = 'essential' if K_a is not None and K_b is not None else 'fundamental'
    if model == 'essential' and (K_a is None or K_b is None):
        raise FeatureError('essential-matrix verification needs both K_a and K_b')
    if m < max(_MIN_POINTS[model], 1):
        return _rejected(m)
    pa = np.asarray(kp_a, np.float64)[idx[:, 0]]
    pb = np.asarray(kp_b, np.float64)[idx[:, 1]]
    try:
        if model == 'homography':
            mat, mask = cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, max_error_px,
                                           maxIters=max_iterations, confidence=confidence)
        elif model == 'fundamental':
            mat, mask = cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, max_error_px,
                                               confidence, max_iterations)
        else:
            K_a, K_b = np.asarray(K_a, np.float64), np.asarray(K_b, np.float64)  # noqa: N806
            f = 0.25 * (K_a[0, 0] + K_a[1, 1] + K_b[0, 0] + K_b[1, 1])
            if prefilter:
                # any set of matches that an essential matrix explains, a fundamental matrix
                # (or, for a plane, a homography) explains too: when those find too few at
                # twice the threshold, the slow 5-point search cannot succeed
                gate = _prefiltered(pa, pb, 2.0 * max_error_px, confidence, max_iterations)
                if len(gate) < max(min_inliers, _MIN_POINTS[model]):
                    return _rejected(m, len(gate))
            na, nb = _normalise(pa, K_a), _normalise(pb, K_b)
            mat, mask = cv2.findEssentialMat(na, nb, np.eye(3), cv2.USAC_MAGSAC, confidence,
                                             max_error_px / f, maxIters=max_iterations)
    except cv2.error:
        return _rejected(m)
    if mat is None or mask is None or mat.shape[0] < 3:
        return _rejected(m)
    mat = mat[:3].astype(np.float64)  # findEssentialMat may stack several solutions
    inl = mask.ravel().astype(bool)
    n = int(inl.sum())
    if n < max(min_inliers, _MIN_POINTS[model]):
        return _rejected(m, n)
    return Verified(inl, model, mat, n, n)
