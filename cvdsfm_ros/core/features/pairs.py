"""Candidate image pairs for a newly arrived image: by prior distance and viewing direction."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable, List, Optional

import numpy as np

from cvdsfm_ros.core.features.config import PairConfig

_DEFAULT = PairConfig()


@dataclass(frozen=True)
class PairCandidate:
    """An image with its prior (GPS / cross-view) camera position and viewing direction."""

    image_id: Hashable
    position_m: Optional[np.ndarray] = None  # (3,) map ENU, m
    view_dir: Optional[np.ndarray] = None    # (3,) optical axis in map ENU (any length)


def view_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two viewing directions, degrees."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    c = float(a @ b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def select_pairs(new: PairCandidate, earlier: List[PairCandidate],
                 k_max: int = _DEFAULT.k_max, max_distance_m: float = _DEFAULT.max_distance_m,
                 max_view_angle_deg: float = _DEFAULT.max_view_angle_deg) -> List[Hashable]:
    """Return at most ``k_max`` image ids of ``earlier`` to match ``new`` against.

    Images with a known position within ``max_distance_m`` come first, nearest first. Where
    both viewing directions are known, pairs more than ``max_view_angle_deg`` apart are left
    out. Remaining slots go to the most recent images (``earlier`` is in arrival order) whose
    distance cannot be told because either position is unknown.
    """
    if k_max <= 0:
        return []
    close, unknown = [], []
    for order, c in enumerate(earlier):
        if c.image_id == new.image_id:
            continue
        if (new.view_dir is not None and c.view_dir is not None
                and view_angle_deg(new.view_dir, c.view_dir) > max_view_angle_deg):
            continue
        if new.position_m is None or c.position_m is None:
            unknown.append((-order, c.image_id))
            continue
        delta = np.asarray(c.position_m, float) - np.asarray(new.position_m, float)
        d = float(np.linalg.norm(delta))
        if d <= max_distance_m:
            close.append((d, -order, c.image_id))
    close.sort(key=lambda t: (t[0], t[1]))
    unknown.sort(key=lambda t: t[0])
    out = [t[2] for t in close[:k_max]]
    out += [t[1] for t in unknown[:k_max - len(out)]]
    return out
