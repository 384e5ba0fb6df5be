"""Descriptor matchers: mutual nearest neighbour with Lowe's ratio, and LightGlue."""

from __future__ import annotations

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
        """Return mutual NN matches with ratio < ``sift_ratio``; score = 1 - ratio.

        One matrix of squared distances (a GEMM) serves both directions: the two nearest
        neighbours a -> b by row (a row minimum, then the minimum with it masked), and the
        nearest b -> a only in the columns of the matches that pass the ratio test. Reductions
        along the rows of the C-ordered matrix are several times faster than a partition of it
        or an argmin down all of its columns.
        """
        if len(a) < 2 or len(b) < 2:
            return empty_matches()
        da = np.ascontiguousarray(a.descriptors, np.float32)
        db = np.ascontiguousarray(b.descriptors, np.float32)
        d2 = da @ db.T
        d2 *= -2.0
        d2 += np.einsum('ij,ij->i', da, da)[:, None]
        d2 += np.einsum('ij,ij->i', db, db)[None, :]
        np.maximum(d2, 0.0, out=d2)
        rows = np.arange(len(da))
        best = d2.argmin(axis=1)
        first = d2[rows, best]
        d2[rows, best] = np.inf
        second = d2.min(axis=1)
        d2[rows, best] = first
        # two neighbours at the same distance (0 included) are ambiguous: ratio 1, no match
        ratio = np.sqrt(first) / np.sqrt(np.where(second > 0, second, 1.0))
        ratio[second <= 0] = 1.0
        ok = ratio < self.config.sift_ratio
        if not ok.any():
            return empty_matches()
        ia, ib = rows[ok], best[ok]
        mutual = d2.T[ib].argmin(axis=1) == ia  # each candidate's column, gathered as a row
        if not mutual.any():
            return empty_matches()
        return Matches(np.stack([ia[mutual], ib[mutual]], 1).astype(np.int64),
                       (1.0 - ratio[ok][mutual]).astype(np.float32))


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
