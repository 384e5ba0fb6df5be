"""Typed records and errors of the feature front end."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np


class FeatureError(RuntimeError):
    """Base class of the errors raised by the feature front end."""


class ImageFormatError(FeatureError, ValueError):
    """An image has an unsupported encoding, dtype or shape, or its bytes are corrupt."""


class WeightsError(FeatureError):
    """A pretrained weights file is missing or does not have its expected sha256."""


@dataclass(frozen=True)
class Features:
    """Local features of one image.

    ``keypoints`` are (x, y) in the pixels of the ORIGINAL image (pixel centres at integers),
    whatever size the network saw; ``image_size`` is the original (width, height).
    """

    keypoints: np.ndarray      # (N, 2) float32, original pixels
    scores: np.ndarray         # (N,) float32, detector response
    descriptors: np.ndarray    # (N, D) float32
    image_size: Tuple[int, int]  # (width, height) of the original image
    preset: str

    def __len__(self) -> int:
        """Return the number of keypoints."""
        return int(self.keypoints.shape[0])


@dataclass(frozen=True)
class Matches:
    """Tentative correspondences between two :class:`Features`."""

    indices: np.ndarray  # (M, 2) int64: rows (index in a, index in b)
    scores: np.ndarray   # (M,) float32 in [0, 1], higher is better

    def __len__(self) -> int:
        """Return the number of matches."""
        return int(self.indices.shape[0])


def empty_matches() -> Matches:
    """Return a :class:`Matches` with no rows."""
    return Matches(np.zeros((0, 2), np.int64), np.zeros((0,), np.float32))
