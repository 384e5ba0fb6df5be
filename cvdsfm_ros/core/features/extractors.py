"""Local feature extractors: OpenCV SIFT and kornia DISK / ALIKED / XFeat.

Each extractor takes an RGB uint8 image in original resolution, resizes it for the network
(longest side ``max_image_size_px``) and returns keypoints in original pixels.
"""

from __future__ import annotations

import logging
from typing import Tuple

import cv2
import numpy as np

from cvdsfm_ros.core.adapters import kornia_adapter as KA
from cvdsfm_ros.core.features.config import FeatureConfig
from cvdsfm_ros.core.features.imageio import resize_longest, to_original_px

LOG = logging.getLogger(__name__)

Raw = Tuple[np.ndarray, np.ndarray, np.ndarray]  # keypoints (net px), scores, descriptors


class Extractor:
    """Base class: resize, run :meth:`detect` on the network image, map keypoints back."""

    name = 'base'

    def __init__(self, config: FeatureConfig) -> None:
        """Keep the config; subclasses load their model here."""
        self.config = config

    def detect(self, image_rgb8: np.ndarray) -> Raw:
        """Detect and describe on the (resized) image; keypoints in its pixels."""
        raise NotImplementedError

    def __call__(self, image_rgb8: np.ndarray) -> Raw:
        """Return keypoints in ORIGINAL pixels, scores and descriptors, strongest first."""
        small, sx, sy = resize_longest(image_rgb8, self.config.max_image_size_px)
        kpts, scores, desc = self.detect(small)
        order = np.argsort(-scores, kind='stable')[:self.config.max_keypoints]
        kpts = to_original_px(kpts[order], sx, sy)
        return kpts, scores[order].astype(np.float32), desc[order].astype(np.float32)


class SiftExtractor(Extractor):
    """OpenCV SIFT on the grey image (128-D float descriptors)."""

    name = 'sift'

    def __init__(self, config: FeatureConfig) -> None:
        """Create the OpenCV detector."""
        super().__init__(config)
        self.sift = cv2.SIFT_create(nfeatures=config.max_keypoints,
                                    contrastThreshold=config.sift_contrast_threshold)

    def detect(self, image_rgb8: np.ndarray) -> Raw:
        """Run SIFT; keypoint response is the score."""
        grey = cv2.cvtColor(image_rgb8, cv2.COLOR_RGB2GRAY)
        kps, desc = self.sift.detectAndCompute(grey, None)
        if desc is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 128),
                                                                                   np.float32)
        pts = np.array([k.pt for k in kps], np.float32)
        scores = np.array([k.response for k in kps], np.float32)
        return pts, scores, desc.astype(np.float32)


class DiskExtractor(Extractor):
    """DISK (depth checkpoint), input padded to multiples of 16."""

    name = 'disk'

    def __init__(self, config: FeatureConfig) -> None:
        """Load DISK."""
        super().__init__(config)
        self.model = KA.load_disk(config.weights_dir or None, config.allow_download, config.device)

    def detect(self, image_rgb8: np.ndarray) -> Raw:
        """Run DISK on the image tensor."""
        t = KA.image_tensor(image_rgb8, self.config.device)
        return KA.run_disk(self.model, t, self.config.max_keypoints,
                           self.config.disk_nms_window_px)


class AlikedExtractor(Extractor):
    """ALIKED (sub-pixel keypoints, 128-D descriptors)."""

    name = 'aliked'

    def __init__(self, config: FeatureConfig) -> None:
        """Load ALIKED."""
        super().__init__(config)
        self.model = KA.load_aliked(config.aliked_model, config.max_keypoints,
                                    config.aliked_detection_threshold,
                                    config.weights_dir or None, config.allow_download,
                                    config.device)

    def detect(self, image_rgb8: np.ndarray) -> Raw:
        """Run ALIKED on the image tensor."""
        return KA.run_aliked(self.model, KA.image_tensor(image_rgb8, self.config.device))


class XFeatExtractor(Extractor):
    """XFeat (64-D descriptors); kornia crops the input to multiples of 32 internally."""

    name = 'xfeat'

    def __init__(self, config: FeatureConfig) -> None:
        """Load XFeat."""
        super().__init__(config)
        self.model = KA.load_xfeat(config.max_keypoints, config.weights_dir or None,
                                   config.allow_download, config.device)

    def detect(self, image_rgb8: np.ndarray) -> Raw:
        """Run XFeat on the image tensor."""
        t = KA.image_tensor(image_rgb8, self.config.device)
        return KA.run_xfeat(self.model, t, self.config.max_keypoints)
