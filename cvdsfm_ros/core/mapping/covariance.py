"""Pose covariances: marginals from iSAM2 (or a deferred pose's given the map), cached.

A marginal is asked for whenever a pose is published, and iSAM2 gives them one by one at a
cost that grows with the map; so they are cached per pose key and recomputed a few per step:
first the stale ones (touched by factors since), then the oldest; an idle step (which
relinearized everything held) marks them all stale. A rebuild drops them all, except one
that stands for an update (:attr:`Graph.num_restarts`).

In a map of up to ``dense_max_poses`` poses in iSAM2, one pass computes every pose's marginal
at once (:func:`ga.pose_marginals` at iSAM2's linearization point: the numbers iSAM2 gives);
asking iSAM2 pose by pose costs more and more as the map grows (at 500 images tens of ms a
pose, most poses sharing the root clique). The pass itself is cubic in the poses (a dense
(6 n)^2 inverse, seconds at 1000 poses), so it runs at the first marginal asked for after
iSAM2 changed only while the map is small (``dense_every_update_max_poses``), after such a
rebuild, or once the poses in iSAM2 grew by ``dense_growth`` since the last pass. Between
passes a pose keeps the marginal of the last one, and a pose that joined iSAM2 since keeps
the covariance it was published with while deferred (given the map, plus the map's own
there): both only shrink as the map gains images, so the published covariance errs on the
large side until the next pass. Once the map outgrows ``dense_max_poses`` the last pass
stays: its poses keep their marginals and the poses that joined since keep their deferred
covariances (again on the large side); only a pose with neither is asked of iSAM2. Dropping
them all at that point had every pose asked of iSAM2 one by one, seconds per global update.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Dict, List, Optional, Tuple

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

    def __init__(self, dense_max_poses: int = 0, dense_growth: float = 0.0,
                 dense_every_update_max_poses: int = 0) -> None:
        """Create an empty cache; ``dense_max_poses`` > 0: all marginals in one pass up to it.

        ``dense_growth`` (0: at every iSAM2 change) and ``dense_every_update_max_poses`` set
        when the pass runs again (see the module docstring).
        """
        self.cache: Dict[int, Optional[np.ndarray]] = {}
        self.stale: Dict[int, None] = {}  # ordered set
        self._rebuilds_seen = 0
        self.dense_max_poses = dense_max_poses
        self.dense_growth = dense_growth
        self.dense_every_update_max_poses = dense_every_update_max_poses
        # (iSAM2 version, rebuilds, poses) of the last pass, and its marginals
        self._dense: Tuple[Tuple[int, int, int], Optional[Dict[int, np.ndarray]]] = \
            ((-1, -1, 0), None)
        self.carried: Dict[int, np.ndarray] = {}  # deferred covariances kept past a flush
        self.num_dense_passes = 0
        self._not_due = -1  # the iSAM2 version at which a pass was found not due
        self._refs: Dict[int, Optional[int]] = {}  # deferred pose -> its reference pose

    def joint_pose_marginal(self, g: 'Graph', key: int) -> Optional[np.ndarray]:
        """Return a pose's marginal from the last pass over all poses (None: not available).

        A pose that joined iSAM2 after that pass gets its carried deferred covariance.
        """
        if self.dense_max_poses <= 0 or g.is_deferred(key) or not ga.is_pose_key(key):
            return None
        if self._dense_due(g):
            theta = g.theta_view
            keys = [int(k) for k in theta.keys()]
            poses = [k for k in keys if ga.is_pose_key(k)]
            values = self._dense_marginals(g, keys, poses)
            if values is not None:
                self.carried.clear()
                self.num_dense_passes += 1
            elif self._dense[1] is not None:  # too many poses, or it failed: the last one stays
                values = self._dense[1]
            self._dense = ((g.version, g.num_restarts, len(poses)), values)
        if self._dense[1] is not None and key in self._dense[1]:
            return self._dense[1][key]
        return self.carried.get(key)

    def _dense_due(self, g: 'Graph') -> bool:
        (version, rebuilds, n_last), values = self._dense
        if version == g.version or self._not_due == g.version:
            return False
        if values is None or rebuilds != g.num_restarts:
            return True
        n = g.num_isam_poses()
        due = n <= self.dense_every_update_max_poses or n >= (1 + self.dense_growth) * n_last
        if not due:
            self._not_due = g.version  # checked once per iSAM2 change
        return due

    def _dense_marginals(self, g: 'Graph', keys: List[int],
                         poses: List[int]) -> Optional[Dict[int, np.ndarray]]:
        theta = g.theta_view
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
        if g.num_restarts != self._rebuilds_seen:
            self._rebuilds_seen = g.num_restarts
            self.cache.clear()
            self.stale.clear()
            self._refs.clear()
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
        """Drop the local marginals of deferred poses (before they join iSAM2).

        With the joint pass on they are carried until the next pass (module docstring).
        """
        carry = self.dense_max_poses > 0
        for k in [k for k in self.cache if g.is_deferred(k)]:
            cov = self.cache.pop(k)
            if carry and cov is not None:
                self.carried[k] = cov
        if carry:
            for k in g.deferred_keys():  # also those never asked for (registered, flushed)
                if ga.is_pose_key(k) and k not in self.carried:
                    cov = self._deferred_marginal(g, k, compute=False)
                    if cov is not None:
                        self.carried[k] = cov
        self._refs.clear()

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
        cov = self._deferred_marginal(g, key, compute=True)
        if cov is not None:
            self.cache[key] = cov
        return cov

    def _deferred_marginal(self, g: 'Graph', key: int, compute: bool) -> Optional[np.ndarray]:
        """``Ad C_ref Ad^T + C_local`` of a deferred pose (see :meth:`marginal`).

        Without ``compute`` only a reference marginal already known is used (no pass, no
        iSAM2 query); None where there is none.
        """
        local = g.local_covariance(key)
        if local is None:
            return None
        if key not in self._refs:  # a walk over its observations: once per deferred pose
            self._refs[key] = reference_pose(g, key)
        ref = self._refs[key]
        if ref is None:
            return local
        if compute:
            c_ref = self.marginal(g, ref)
        else:
            dense = self._dense[1] or {}
            c_ref = dense.get(ref, self.carried.get(ref, self.cache.get(ref)))
        if c_ref is None:
            return None
        Ad = ga.adjoint(np.linalg.inv(g.pose(key)) @ g.pose(ref))  # noqa: N806
        return local + Ad @ c_ref @ Ad.T
