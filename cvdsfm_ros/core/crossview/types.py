"""Result record and helpers shared by the cross-view estimators."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np


class CrossViewError(ValueError):
    """Bad input to a cross-view estimator (image, intrinsics, tile or kind)."""


@dataclass
class CrossViewEstimate:
    """A 3-DoF prior (x, y, yaw) of one camera from its image against a satellite tile.

    ``x_m``, ``y_m``: ENU position of the camera centre (map frame), metres; ``yaw_rad``: ENU
    yaw of the optical axis (for nadir views: of the image's up direction), CCW from east.
    ``covariance``: 3x3 over (x, y, yaw) in m^2 / m rad / rad^2. When ``valid`` is False the
    numbers are undefined and ``reason`` says why there is no confident estimate.
    """

    valid: bool
    reason: str = ''
    x_m: float = float('nan')
    y_m: float = float('nan')
    yaw_rad: float = float('nan')
    covariance: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    confidence: float = 0.0
    num_inliers: int = 0
    estimator: str = ''
    extras: dict = field(default_factory=dict)

    @property
    def sigma_xy_m(self) -> np.ndarray:
        """Standard deviations of x and y, metres."""
        return np.sqrt(np.diag(self.covariance)[:2])

    @property
    def sigma_yaw_rad(self) -> float:
        """Standard deviation of yaw, radians."""
        return float(np.sqrt(self.covariance[2, 2]))

    @staticmethod
    def invalid(reason: str, estimator: str, num_inliers: int = 0,
                extras: Optional[dict] = None) -> 'CrossViewEstimate':
        """Return a 'no confident estimate' result with its reason."""
        return CrossViewEstimate(valid=False, reason=reason, num_inliers=int(num_inliers),
                                 estimator=estimator, extras=dict(extras or {}))


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = math.atan2(math.sin(a), math.cos(a))
    return math.pi if w == -math.pi else w


def compass_deg_to_enu_yaw(heading_deg: float) -> float:
    """Compass heading (deg, clockwise from north) to ENU yaw (rad, CCW from east)."""
    return wrap_angle(math.radians(90.0 - heading_deg))


def enu_yaw_to_compass_deg(yaw_rad: float) -> float:
    """ENU yaw (rad, CCW from east) to compass heading in [0, 360) degrees."""
    return (90.0 - math.degrees(yaw_rad)) % 360.0
