"""Geometric verification of tentative matches with OpenCV USAC (LO-RANSAC or MAGSAC++)."""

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
# FeatureConfig.ransac_method -> OpenCV flag
METHODS = {'magsac': cv2.USAC_MAGSAC, 'lo_ransac': cv2.USAC_DEFAULT}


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


def _iterations_for(inliers: int, matches: int, sample: int, confidence: float) -> int:
    """Return the RANSAC iterations that draw an all-inlier sample with ``confidence``.

    That is for a model with ``inliers`` of ``matches``: a search that found no model with at
    least that many inliers after so many iterations has none with that confidence.
    """
    if inliers <= 0 or matches <= 0:
        return 2 ** 31 - 1
    p_all = min(1.0, inliers / matches) ** sample
    if p_all >= 1.0:
        return 1
    return int(np.ceil(np.log(1.0 - confidence) / np.log1p(-p_all)))


def verify_matches(kp_a: np.ndarray, kp_b: np.ndarray,
                   matches: Union[Matches, np.ndarray],
                   K_a: Optional[np.ndarray] = None,  # noqa: N803
                   K_b: Optional[np.ndarray] = None,  # noqa: N803
                   model: str = 'auto', max_error_px: float = _DEFAULT.ransac_max_error_px,
                   min_inliers: int = _DEFAULT.min_inliers,
                   confidence: float = _DEFAULT.ransac_confidence,
                   max_iterations: int = _DEFAULT.ransac_max_iterations,
                   method: str = _DEFAULT.ransac_method) -> Verified:
    """Fit a homography / essential / fundamental matrix to the matches with OpenCV USAC.

    ``method`` is a key of :data:`METHODS`: 'magsac' (MAGSAC++) or 'lo_ransac' (USAC_DEFAULT).

    'auto' picks 'essential' when both ``K_a`` and ``K_b`` are given, else 'fundamental'.
    The essential matrix is fitted on normalised coordinates with the pixel threshold divided
    by the mean focal length, so ``K_a`` and ``K_b`` may differ. The search stops after the
    iterations that find a model of ``min_inliers`` inliers with ``confidence`` (or
    ``max_iterations``, when fewer): on a pair without one, it would otherwise run them all.
    """
    if model not in MODELS:
        raise FeatureError(f'unknown verification model {model!r}; known: {MODELS}')
    if method not in METHODS:
        raise FeatureError(f'unknown verification method {method!r}; known: {tuple(METHODS)}')
    flag = METHODS[method]
    idx = matches.indices if isinstance(matches, Matches) else np.asarray(matches, np.int64)
    idx = idx.reshape(-1, 2)
    m = len(idx)
    if model == 'auto':
        model = 'essential' if K_a is not None and K_b is not None else 'fundamental'
    if model == 'essential' and (K_a is None or K_b is None):
        raise FeatureError('essential-matrix verification needs both K_a and K_b')
    if m < max(_MIN_POINTS[model], min_inliers, 1):
        return _rejected(m)  # too few to reach min_inliers: no model is fitted
    # Enough iterations to find a model of min_inliers inliers with this confidence: USAC
    # would otherwise search all max_iterations on a pair that has none (most rejected pairs).
    max_iterations = min(max_iterations, _iterations_for(min_inliers, m, _MIN_POINTS[model],
                                                         confidence))
    pa = np.asarray(kp_a, np.float64)[idx[:, 0]]
    pb = np.asarray(kp_b, np.float64)[idx[:, 1]]
    try:
        if model == 'homography':
            mat, mask = cv2.findHomography(pa, pb, flag, max_error_px,
                                           maxIters=max_iterations, confidence=confidence)
        elif model == 'fundamental':
            mat, mask = cv2.findFundamentalMat(pa, pb, flag, max_error_px,
                                               confidence, max_iterations)
        else:
            K_a, K_b = np.asarray(K_a, np.float64), np.asarray(K_b, np.float64)  # noqa: N806
            f = 0.25 * (K_a[0, 0] + K_a[1, 1] + K_b[0, 0] + K_b[1, 1])
            na, nb = _normalise(pa, K_a), _normalise(pb, K_b)
            mat, mask = cv2.findEssentialMat(na, nb, np.eye(3), flag, confidence,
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
