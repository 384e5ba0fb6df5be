"""Cross-view prior estimation: an image against a satellite tile -> x, y, yaw + covariance.

Estimators are chosen by name from :data:`ESTIMATORS`; each has
``estimate(image, intrinsics, tile, kind, gps_xy_m=None, gps_sigma_m=None, heading_rad=None,
heading_sigma_rad=None, altitude_m=None, pitch_rad=None, pitch_measured=True) ->
CrossViewEstimate`` (``pitch_rad``: the camera's pitch below the horizon when known, e.g. from
gravity or the map, used by ground estimators in place of their configured pitch;
``pitch_measured`` False: it is a nominal value or the map's, not a measurement). The
training-free estimators are the defaults (:data:`DEFAULT_FOR_KIND`); 'auto' dispatches on the
image kind.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Optional

from cvdsfm_ros.core.crossview.types import (CrossViewError, CrossViewEstimate,
                                             compass_deg_to_enu_yaw, enu_yaw_to_compass_deg,
                                             wrap_angle)

__all__ = ['CrossViewError', 'CrossViewEstimate', 'ESTIMATORS', 'DEFAULT_FOR_KIND',
           'get_estimator', 'compass_deg_to_enu_yaw', 'enu_yaw_to_compass_deg', 'wrap_angle']


def _aerial(config: Any = None):
    from cvdsfm_ros.core.crossview.aerial import AerialHomographyEstimator
    return AerialHomographyEstimator(config)


def _ground(config: Any = None):
    from cvdsfm_ros.core.crossview.ground import GroundBevEstimator
    return GroundBevEstimator(config)


def _learned(config: Any = None):
    from cvdsfm_ros.core.crossview.learned import LearnedEstimator
    return LearnedEstimator(config)


def _auto(config: Any = None):
    return KindDispatchEstimator(config)


# name -> factory(config or None) -> estimator
ESTIMATORS: Dict[str, Callable[[Any], Any]] = {
    'aerial_homography': _aerial,
    'ground_bev_correlation': _ground,
    'learned': _learned,
    'auto': _auto,
}

DEFAULT_FOR_KIND = {'aerial': 'aerial_homography', 'ground': 'ground_bev_correlation'}


def get_estimator(name: str = 'auto', config: Any = None):
    """Build an estimator by registry name with its config (None: defaults)."""
    if name not in ESTIMATORS:
        raise CrossViewError(f'unknown cross-view estimator {name!r}; known: {sorted(ESTIMATORS)}')
    return ESTIMATORS[name](config)


class KindDispatchEstimator:
    """Use the default training-free estimator for each image kind.

    ``config`` may be a dict {'aerial': AerialConfig, 'ground': GroundConfig} or None.
    """

    name = 'auto'

    def __init__(self, config: Optional[dict] = None) -> None:
        self.configs = dict(config or {})
        self._built: Dict[str, Any] = {}

    def estimate(self, image, intrinsics, tile, kind: str, **kwargs) -> CrossViewEstimate:
        """Dispatch to the estimator of ``kind`` ('ground' or 'aerial')."""
        if kind not in DEFAULT_FOR_KIND:
            raise CrossViewError(f'kind must be one of {sorted(DEFAULT_FOR_KIND)}, got {kind!r}')
        if kind not in self._built:
            self._built[kind] = get_estimator(DEFAULT_FOR_KIND[kind], self.configs.get(kind))
        return self._built[kind].estimate(image, intrinsics, tile, kind, **kwargs)
