"""Pose covariances: marginals from iSAM2 (or a deferred pose's given the map), cached.

A marginal is asked for whenever a pose is published, and iSAM2 gives them one by one at a
cost that grows with the map; so they are cached per pose key and recomputed a few per step:
first the stale ones (touched by factors since), then the oldest; an idle step (which
relinearized everything held) marks them all stale. A rebuild drops them all.

In a map of up to ``dense_max_poses`` poses in iSAM2, the first marginal asked for after
iSAM2 changed computes every pose's at once (:func:`ga.pose_marginals` at iSAM2's
linearization point: the numbers iSAM2 gives); later ones read them. With deferred updates
iSAM2 changes once per global update, while asking it pose by pose costs more and more as the
map grows (at 500 images tens of ms a pose, most poses sharing the root clique).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Dict, Optional, Tuple

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga

if TYPE_CHECKING:  # pragma: no cover - typing only
    from cvdsfm_ros.core.mapping.graph import Graph

LOG = logging.getLogger(__name__)


def reference_pose(g: 'Graph', key: int) -> Optional[int]:
    """Return the pose in iSAM2 sharing the most landmarks with a deferred pose (or None)."""
    votes: Dict[int, int] = {}
    for i in g.specs_of(key):
        s = g.specs[i]
        if s.kind != 'proj':
            continue
        for j in g.specs_of(s.keys[1]):
            o = g.specs[j]
            if o.kind == 'proj' and o.keys[0] != key and not g.is_deferred(o.keys[0]):
                votes[o.keys[0]] = votes.get(o.keys[0], 0) + 1
    return max(votes, key=lambda k: (votes[k], -k)) if votes else None


class CovarianceCache:
    """Body-frame pose marginals by pose key, refreshed with bounded work per step."""

    def __init__(self, dense_max_poses: int = 0) -> None:
        """Create an empty cache; ``dense_max_poses`` > 0: all marginals in one pass up to it."""
        self.cache: Dict[int, Optional[np.ndarray]] = {}
        self.stale: Dict[int, None] = {}  # ordered set
        self._rebuilds_seen = 0
        self.dense_max_poses = dense_max_poses
        self._dense: Tuple[int, Optional[Dict[int, np.ndarray]]] = (-1, None)

    def joint_pose_marginal(self, g: 'Graph', key: int) -> Optional[np.ndarray]:
        """Return a pose's iSAM2 marginal from one pass over all poses (None: not available)."""
        if self.dense_max_poses <= 0 or g.is_deferred(key) or not ga.is_pose_key(key):
            return None
        if self._dense[0] != g.version:
            self._dense = (g.version, self._dense_marginals(g))
        return None if self._dense[1] is None else self._dense[1].get(key)

    def _dense_marginals(self, g: 'Graph') -> Optional[Dict[int, np.ndarray]]:
        theta = g.theta_view
        keys = [int(k) for k in theta.keys()]
        poses = [k for k in keys if ga.is_pose_key(k)]
        if not 0 < len(poses) <= self.dense_max_poses:
            return None
        try:
            return ga.pose_marginals(g.isam.getFactorsUnsafe(), theta, poses,
                                     [k for k in keys if not ga.is_pose_key(k)])
        except (np.linalg.LinAlgError, *ga.GTSAM_ERRORS) as e:
            LOG.warning('joint pose marginals failed (%s); asking iSAM2 pose by pose', e)
            return None

    def mark_stale(self, g: 'Graph') -> None:
        """Mark the marginals of poses that factors touched as stale (drop all on a rebuild)."""
        if g.num_rebuilds != self._rebuilds_seen:
            self._rebuilds_seen = g.num_rebuilds
            self.cache.clear()
            self.stale.clear()
        for k in g.touched:
            if k in self.cache:
                self.stale[k] = None
        g.touched.clear()

    def expire(self, g: 'Graph', idle: bool, per_step: int, per_idle_step: int) -> None:
        """Per step: drop a few stale (then old) marginals, more when idle (bounded work).

        A dropped marginal is recomputed when its pose is next asked for; an idle step marks
        every cached marginal stale.
        """
        self.mark_stale(g)
        if idle:
            for k in self.cache:
                self.stale[k] = None
        for _ in range(per_idle_step if idle else per_step):
            if self.stale:
                k = next(iter(self.stale))
                del self.stale[k]
            elif self.cache:
                k = next(iter(self.cache))
            else:
                break
            self.cache.pop(k, None)

    def forget_deferred(self, g: 'Graph') -> None:
        """Drop the local marginals of deferred poses (before they join iSAM2)."""
        for k in [k for k in self.cache if g.is_deferred(k)]:
            del self.cache[k]

    def marginal(self, g: 'Graph', key: int) -> Optional[np.ndarray]:
        """Body-frame marginal of a pose: iSAM2's, or for a deferred pose its local one.

        A deferred pose's covariance given the map is combined with the marginal of the pose
        in iSAM2 that shares most landmarks with it: ``Ad C_ref Ad^T + C_local``, Ad the
        adjoint of the inverse relative pose (first-order, the map moving rigidly with that
        pose).
        """
        joint = self.joint_pose_marginal(g, key)
        if joint is not None:
            return joint
        if key in self.cache:
            return self.cache[key]
        if not g.is_deferred(key):
            self.cache[key] = g.marginal(key)
            return self.cache[key]
        local = g.local_covariance(key)
        if local is None:
            return None
        ref = reference_pose(g, key)
        cov = local
        if ref is not None:
            c_ref = self.marginal(g, ref)
            if c_ref is None:
                return None
            Ad = ga.adjoint(np.linalg.inv(g.pose(key)) @ g.pose(ref))  # noqa: N806
            cov = local + Ad @ c_ref @ Ad.T
        self.cache[key] = cov
        return cov
