"""Descriptor matchers: mutual nearest neighbour with Lowe's ratio, and LightGlue."""

from __future__ import annotations

import cv2
import numpy as np

from cvdsfm_ros.core.adapters import kornia_adapter as KA
from cvdsfm_ros.core.features.config import FeatureConfig
from cvdsfm_ros.core.features.types import Features, Matches, empty_matches


class Matcher:
    """Base class of matchers: ``matcher(a, b) -> Matches``."""

    name = 'base'

    def __init__(self, config: FeatureConfig) -> None:
        """Keep the config; subclasses load their model here."""
        self.config = config

    def __call__(self, a: Features, b: Features) -> Matches:
        """Match ``a`` against ``b``."""
        raise NotImplementedError


class MutualNNRatioMatcher(Matcher):
    """Mutual nearest neighbours (L2) passing Lowe's ratio test a -> b (SIFT baseline)."""

    name = 'nn'

    def __call__(self, a: Features, b: Features) -> Matches:
        """Return mutual NN matches with ratio < ``sift_ratio``; score = 1 - ratio."""
        if len(a) < 2 or len(b) < 2:
            return empty_matches()
        bf = cv2.BFMatcher(cv2.NORM_L2)
        da = np.ascontiguousarray(a.descriptors, np.float32)
        db = np.ascontiguousarray(b.descriptors, np.float32)
        knn = bf.knnMatch(da, db, k=2)
        back = bf.match(db, da)
        best_ba = np.full(len(b), -1, np.int64)
        for m in back:
            best_ba[m.queryIdx] = m.trainIdx
        rows, scores = [], []
        for pair in knn:
            if len(pair) < 2:
                continue
            m1, m2 = pair
            ratio = m1.distance / max(m2.distance, 1e-12)
            if ratio < self.config.sift_ratio and best_ba[m1.trainIdx] == m1.queryIdx:
                rows.append((m1.queryIdx, m1.trainIdx))
                scores.append(1.0 - ratio)
        if not rows:
            return empty_matches()
        return Matches(np.array(rows, np.int64), np.array(scores, np.float32))


class LightGlueMatcher(Matcher):
    """kornia LightGlue with the weights trained for one feature type."""

    features = 'disk'
    name = 'lightglue'

    def __init__(self, config: FeatureConfig) -> None:
        """Load LightGlue for :attr:`features`."""
        super().__init__(config)
        self.model = KA.load_lightglue(
            self.features, config.lightglue_filter_threshold, config.lightglue_depth_confidence,
            config.lightglue_width_confidence, config.weights_dir or None,
            config.allow_download, config.device)

    def __call__(self, a: Features, b: Features) -> Matches:
        """Match with LightGlue; keypoints are normalised by each original image size."""
        if len(a) == 0 or len(b) == 0:
            return empty_matches()
        idx, scores = KA.run_lightglue(self.model, a.keypoints, a.descriptors, a.image_size,
                                       b.keypoints, b.descriptors, b.image_size,
                                       self.config.device)
        return Matches(idx.reshape(-1, 2), scores.astype(np.float32))


class DiskLightGlue(LightGlueMatcher):
    """LightGlue for DISK."""

    features = 'disk'


class AlikedLightGlue(LightGlueMatcher):
    """LightGlue for ALIKED."""

    features = 'aliked'


class XFeatLighterGlue(LightGlueMatcher):
    """LighterGlue for XFeat."""

    features = 'xfeat'
