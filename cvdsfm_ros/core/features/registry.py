"""Named presets (extractor + matcher) and the :class:`Pipeline` that runs them."""

from __future__ import annotations

import logging
import threading
from typing import Callable, Dict, Optional, Tuple

import cv2
import numpy as np

from cvdsfm_ros.core.features import extractors as E
from cvdsfm_ros.core.features import matchers as M
from cvdsfm_ros.core.features.config import FeatureConfig
from cvdsfm_ros.core.features.imageio import to_rgb8
from cvdsfm_ros.core.features.types import FeatureError, Features, Matches
from cvdsfm_ros.core.features.verify import Verified, verify_matches

LOG = logging.getLogger(__name__)

EXTRACTORS: Dict[str, Callable[[FeatureConfig], E.Extractor]] = {
    'sift': E.SiftExtractor,
    'disk': E.DiskExtractor,
    'aliked': E.AlikedExtractor,
    'xfeat': E.XFeatExtractor,
}

MATCHERS: Dict[str, Callable[[FeatureConfig], M.Matcher]] = {
    'nn': M.MutualNNRatioMatcher,
    'lightglue-disk': M.DiskLightGlue,
    'lightglue-aliked': M.AlikedLightGlue,
    'lighterglue-xfeat': M.XFeatLighterGlue,
}

# preset -> (extractor, matcher)
PRESETS: Dict[str, Tuple[str, str]] = {
    'disk+lightglue': ('disk', 'lightglue-disk'),
    'aliked+lightglue': ('aliked', 'lightglue-aliked'),
    'sift+nn': ('sift', 'nn'),
    'xfeat+lighterglue': ('xfeat', 'lighterglue-xfeat'),
}
DEFAULT_PRESET = 'disk+lightglue'


class Pipeline:
    """One extractor and its matcher, sharing a :class:`FeatureConfig`.

    ``extract`` and ``match`` are serialised by a lock, so one pipeline may be shared by
    threads (torch modules are not re-entrant for our purposes).
    """

    def __init__(self, preset: str, config: FeatureConfig) -> None:
        """Build (and load the weights of) the extractor and matcher of ``preset``."""
        if preset not in PRESETS:
            raise FeatureError(f'unknown feature preset {preset!r}; known: {sorted(PRESETS)}')
        self.preset = preset
        self.config = config
        if config.num_threads > 0:
            import torch  # here, not at import: the package's light modules need no torch
            torch.set_num_threads(config.num_threads)
        if config.opencv_threads > 0:
            cv2.setNumThreads(config.opencv_threads)
        ext, mat = PRESETS[preset]
        self.extractor = EXTRACTORS[ext](config)
        self.matcher = MATCHERS[mat](config)
        self._lock = threading.Lock()

    def extract(self, image: np.ndarray, encoding: Optional[str] = None) -> Features:
        """Extract features from an HxW / HxWx3 uint8 or uint16 image (RGB, or ``encoding``)."""
        rgb = to_rgb8(image, encoding)
        with self._lock:
            kpts, scores, desc = self.extractor(rgb)
        h, w = rgb.shape[:2]
        return Features(kpts, scores, desc, (int(w), int(h)), self.preset)

    def match(self, a: Features, b: Features) -> Matches:
        """Tentative matches between two feature sets of this preset."""
        for f in (a, b):
            if f.preset != self.preset:
                raise FeatureError(f'features of preset {f.preset!r} given to a '
                                   f'{self.preset!r} pipeline')
        with self._lock:
            return self.matcher(a, b)

    def verify(self, a: Features, b: Features, matches: Matches,
               K_a: Optional[np.ndarray] = None, K_b: Optional[np.ndarray] = None,  # noqa: N803
               model: str = 'auto') -> Verified:
        """Geometric verification of ``matches`` with this pipeline's thresholds."""
        return self.verify_points(a.keypoints, b.keypoints, matches, K_a, K_b, model)

    def verify_points(self, kp_a: np.ndarray, kp_b: np.ndarray, matches: Matches,
                      K_a: Optional[np.ndarray] = None,  # noqa: N803
                      K_b: Optional[np.ndarray] = None,  # noqa: N803
                      model: str = 'auto') -> Verified:
        """Verify matches between two keypoint arrays with this pipeline's thresholds."""
        c = self.config
        return verify_matches(kp_a, kp_b, matches, K_a, K_b, model=model,
                              max_error_px=c.ransac_max_error_px, min_inliers=c.min_inliers,
                              confidence=c.ransac_confidence,
                              max_iterations=c.ransac_max_iterations,
                              method=c.ransac_method)


_CACHE: Dict[Tuple[str, FeatureConfig], Pipeline] = {}
_CACHE_LOCK = threading.Lock()


def get_pipeline(preset: str = DEFAULT_PRESET, config: Optional[FeatureConfig] = None,
                 cached: bool = True) -> Pipeline:
    """Return the pipeline of ``preset``; with ``cached`` one instance per (preset, config)."""
    config = config or FeatureConfig()
    if not cached:
        return Pipeline(preset, config)
    with _CACHE_LOCK:
        key = (preset, config)
        if key not in _CACHE:
            _CACHE[key] = Pipeline(preset, config)
        return _CACHE[key]
