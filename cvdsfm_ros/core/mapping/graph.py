"""iSAM2 wrapper: factors kept as serializable specs, fault-tolerant updates, rebuilds.

Every factor lives as a :class:`~.factors.FactorSpec` (kind, keys, plain data) so the graph
can be rebuilt after a GTSAM exception, saved to JSON and refined in batch (:mod:`.batch`).
An update that throws
(IndeterminantLinearSystemException, cheirality) drops the new factors touching the variable
the exception names (or all new factors when it names none), rebuilds iSAM2 from the remaining
specs at the last estimate and carries on.

Local relinearization: each new prior moves the whole geo-anchored map a little (mostly a smooth
similarity, which barely changes the linearization), so with plain thresholds nearly every
variable passes them after every addition and each update re-eliminates most of the tree. With
``far_factor`` > 0 only the variables of the factors being added or removed are relinearized at
the iSAM2 thresholds; every other one is held (``noRelinKeys``) until its linear delta passes
the far thresholds (``far_factor`` times the rotation threshold, ``far_translation_m``). Since
the drift per image falls as the map grows, those wider relinearizations get rare; an idle
step (:meth:`Graph.settle`) relinearizes whatever is held.

Deferred updates: an exact iSAM2 update re-eliminates every clique between the new factors and
the root, and where drones see most of the scene that is most of the camera tree, so its cost
grows with the map. With ``defer`` set, :meth:`Graph.update` only records the factors and the
new variables; :meth:`Graph.refine_local` optimizes the new variables with everything else held
(a bounded problem, which also gives their covariance relative to the map) and
:meth:`Graph.flush` hands all recorded changes to iSAM2 in one update, whose cost is shared by
the images it carries.

Batch updates: GTSAM's Bayes tree detaches each clique an update re-eliminates with a scan of
the cliques orphaned so far (a list), and in an SfM tree, landmarks eliminated first, every
landmark's clique hangs under the cameras' clique: once that is detached, all n landmark
cliques are orphans. An update that re-eliminates m of them (those its factors touch and those
past the relinearization thresholds) costs about m (n - m / 2) list steps, 1.5-16 s (memory
order) for all 35,000 landmarks of a 190-camera map whose batch rebuild takes 2.4 s. With
``rebuild_above_landmarks`` > 0, an update for which m (1 - m / 2n) exceeds it is made as a
rebuild at the current estimate instead (every variable relinearized there: one Gauss-Newton
step, as the update with all variables relinearized).
"""

from __future__ import annotations

import logging
from typing import Dict, Iterable, List, Optional, Sequence, Set

import gtsam
import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping.factors import FactorBuilder, FactorSpec, FactorStore, drop_behind

LOG = logging.getLogger(__name__)


class Graph:
    """iSAM2 over a set of factor specs, with fault recovery."""

    def __init__(self, builder: FactorBuilder, relinearize_threshold: float,
                 relinearize_skip: int, max_rebuilds: int = 3, post_updates: int = 1,
                 landmark_threshold: Optional[float] = None, far_factor: float = 0.0,
                 far_translation_m: float = 1.0,
                 translation_threshold: Optional[float] = None,
                 rebuild_above_landmarks: int = 0) -> None:
        """Create an empty graph; ``post_updates`` extra iSAM2 steps follow each addition.

        ``far_factor`` > 0 turns on local relinearization (see the module docstring): a held
        pose is released when its rotation delta passes ``far_factor`` thresholds or its
        translation delta ``far_translation_m``, a held landmark at ``far_translation_m``
        (a shift shared by a camera and its points leaves the linearization exact).
        ``translation_threshold`` (default: ``relinearize_threshold``) is the iSAM2 threshold of
        pose translations, for the same reason looser than that of rotations.
        ``rebuild_above_landmarks`` > 0 turns on batch updates (see the module docstring).
        """
        self.builder = builder
        self._relin = (relinearize_threshold, relinearize_skip, landmark_threshold,
                       translation_threshold)
        self._far = None
        if far_factor > 0:
            rot = far_factor * relinearize_threshold
            self._far = (np.r_[[rot] * 3, [far_translation_m] * 3], np.full(3, far_translation_m))
        self.touched: Set[int] = set()  # keys of factors added / removed (cleared by the user)
        self.held = False  # some variable was held at a stale linearization point
        self.num_held = 0  # keys held, summed over updates
        self.version = 0  # counts iSAM2 changes (updates, rebuilds)
        self.isam = ga.isam2(*self._relin)
        self.store = FactorStore()
        self.estimate = gtsam.Values()
        self.max_rebuilds = max_rebuilds
        self.num_failures = 0
        self.num_rebuilds = 0
        self.rebuild_above_landmarks = rebuild_above_landmarks
        self.num_batch_updates = 0  # updates made as rebuilds (counted in num_rebuilds too)
        self.post_updates = post_updates
        self.pose_last = False
        self._pose_keys: Set[int] = set()
        self.defer = False  # record updates until flush() (see the module docstring)
        self._deferred: Dict[int, None] = {}  # spec ids not yet in iSAM2 (ordered set)
        self._deferred_keys: Dict[int, None] = {}  # variables not yet in iSAM2
        self._remove_slots: List[int] = []  # iSAM2 factor slots to remove at the flush
        self._remove_keys: Set[int] = set()
        self._local_cov: Dict[int, np.ndarray] = {}  # deferred pose -> cov given the map
        self.num_flushes = 0
        self._isam_poses = (-1, 0)  # (version, pose variables in iSAM2 then)

    @property
    def isam(self) -> gtsam.ISAM2:
        """The iSAM2 instance (replaced by :meth:`rebuild`)."""
        return self._isam

    @isam.setter
    def isam(self, isam: gtsam.ISAM2) -> None:
        self._isam = isam
        self.version += 1
        # keeps CustomFactor linearizations from copying all variables (see the adapter)
        self.theta_view = ga.linearization_point_view(isam)

    @property
    def specs(self) -> Dict[int, FactorSpec]:
        """Return the current factors by spec id."""
        return self.store.specs

    # ---- queries
    def has(self, key: int) -> bool:
        """Whether a variable is in the graph."""
        return self.estimate.exists(key)

    def pose(self, key: int) -> np.ndarray:
        """4x4 estimate of a pose key."""
        return ga.matrix(self.estimate.atPose3(key))

    def point(self, key: int) -> np.ndarray:
        """(3,) estimate of a landmark key."""
        return np.asarray(self.estimate.atPoint3(key))

    def is_deferred(self, key: int) -> bool:
        """Whether a variable waits for the next :meth:`flush` (not yet in iSAM2)."""
        return key in self._deferred_keys

    def has_idle_work(self) -> bool:
        """Whether :meth:`settle` would do something (deferred changes, held variables)."""
        return bool(self._deferred or self._remove_slots or self.held)

    def num_deferred_poses(self) -> int:
        """Return the number of pose variables waiting for the next :meth:`flush`."""
        return sum(1 for k in self._deferred_keys if ga.is_pose_key(k))

    @property
    def num_restarts(self) -> int:
        """Return the rebuilds that were not batch updates (faults, batch refinements, loads).

        A batch update changes the marginals as the update it stands for would; after another
        rebuild cached marginals are dropped.
        """
        return self.num_rebuilds - self.num_batch_updates

    def num_isam_poses(self) -> int:
        """Return the number of pose variables in iSAM2 (not the deferred ones)."""
        if self._isam_poses[0] != self.version:
            keys = np.array([int(k) for k in self.theta_view.keys()], dtype=np.uint64)
            self._isam_poses = (self.version, int(ga.pose_key_mask(keys).sum()))
        return self._isam_poses[1]

    def local_covariance(self, key: int) -> Optional[np.ndarray]:
        """Body-frame covariance of a deferred pose given the map (see batch.refine_local)."""
        return self._local_cov.get(key)

    def set_local_covariance(self, key: int, cov: np.ndarray) -> None:
        """Record a deferred pose's covariance given the map (until the next flush)."""
        self._local_cov[key] = cov

    def deferred_keys(self) -> List[int]:
        """Return the variables waiting for the next :meth:`flush`."""
        return list(self._deferred_keys)

    def marginal(self, key: int) -> Optional[np.ndarray]:
        """Marginal covariance of a variable in iSAM2, None when GTSAM cannot give it."""
        if key in self._deferred_keys:
            return None
        try:
            return np.asarray(self.isam.marginalCovariance(key))
        except ga.GTSAM_ERRORS as e:
            LOG.warning('marginal of %s failed: %s', ga.key_name(key), e)
            return None

    def num_proj_of(self, key: int) -> int:
        """Return the number of projection factors on a pose key."""
        return self.store.num_proj.get(key, 0)

    def specs_of(self, key: int) -> List[int]:
        """Spec ids of the factors touching a key."""
        return self.store.of(key)

    # ---- updates
    def update(self, new_specs: Sequence[FactorSpec], new_values: Dict[int, object],
               remove_ids: Iterable[int] = (), post: bool = True) -> List[Optional[int]]:
        """Add specs (with initial values of new keys), remove spec ids.

        Returns one entry per new spec: its id, or None where it was dropped. Never raises
        on GTSAM errors: offending new factors are dropped and iSAM2 rebuilt. With ``defer``
        set the change is only recorded (ids stay valid through the flush).
        """
        if self.defer:
            return self._record(new_specs, new_values, remove_ids)
        self.flush()
        todo = list(enumerate(new_specs))
        new_values = dict(new_values)
        remove_ids = [i for i in remove_ids if i in self.specs]
        out: List[Optional[int]] = [None] * len(todo)
        for _ in range(self.max_rebuilds + 1):
            try:
                ids = self._update([s for _, s in todo], new_values, remove_ids, post)
                for (j, _), i in zip(todo, ids):
                    out[j] = i
                return out
            except ga.GTSAM_ERRORS as e:
                self.num_failures += 1
                bad = ga.nearby_key(e)
                LOG.warning('iSAM2 update failed (%s); dropping factors near %s',
                            ga.brief(e),
                            ga.key_name(bad) if bad is not None else 'all new keys')
                if bad is not None and any(bad in s.keys for _, s in todo):
                    todo = [(j, s) for j, s in todo if bad not in s.keys]
                else:
                    todo = []
                used = {k for _, s in todo for k in s.keys}
                new_values = {k: v for k, v in new_values.items() if k in used}
                self.store.remove(remove_ids)
                remove_ids = []
                try:
                    self.rebuild()
                except ga.GTSAM_ERRORS:
                    return out
        return out

    def _record(self, new_specs, new_values, remove_ids) -> List[Optional[int]]:
        """Deferred form of :meth:`update`: bookkeeping now, iSAM2 at :meth:`flush`."""
        for i in remove_ids:
            if i not in self.specs:
                continue
            if i in self._deferred:
                del self._deferred[i]
            else:
                self._remove_slots.append(self.store.slot_of[i])
                self._remove_keys.update(self.specs[i].keys)
            self.touched.update(self.specs[i].keys)
        self.store.remove(remove_ids)
        for k, v in new_values.items():
            v = v if isinstance(v, gtsam.Pose3) else np.asarray(v, dtype=float)
            if self.estimate.exists(k):
                self.estimate.update(k, v)
            else:
                self.estimate.insert(k, v)
            if not self.isam.valueExists(k):
                self._deferred_keys[k] = None
        ids = []
        for s in new_specs:
            if all(self.estimate.exists(k) for k in s.keys):
                ids.append(self.store.add(s, -1))
                self._deferred[ids[-1]] = None
                self.touched.update(s.keys)
            else:
                ids.append(None)
        return ids

    def flush(self, iterations: int = 0) -> bool:
        """Hand the recorded factors, variables and removals to iSAM2; returns whether any.

        ``iterations`` extra iSAM2 steps follow when factors were added.

        On a GTSAM error the recorded factors near the variable it names (all when it names
        none) are dropped and iSAM2 is rebuilt from the rest.
        """
        if not (self._deferred or self._remove_slots):
            return False
        self.num_flushes += 1
        ids = list(self._deferred)
        used = {k for i in ids for k in self.specs[i].keys}
        for k in [k for k in self._deferred_keys if k not in used]:
            self.estimate.erase(k)  # a new variable whose factors were all removed again
            del self._deferred_keys[k]
        vals = {k: ga.value_of(self.estimate, k) for k in self._deferred_keys}
        local = used | self._remove_keys
        if self._batch_cheaper(local):
            self._batch_update()
            if ids:
                self.iterate(iterations, local)
            return True
        try:
            self.version += 1
            res = self.isam.update(ga.graph(self.builder.build(self.specs[i]) for i in ids),
                                   ga.values(vals), self._remove_slots,
                                   self._constraints(vals), self._hold(local))
        except ga.GTSAM_ERRORS as e:
            self.num_failures += 1
            bad = ga.nearby_key(e)
            drop = [i for i in ids if bad is None or bad in self.specs[i].keys]
            LOG.warning('iSAM2 update failed (%s); dropping %d new factors and rebuilding',
                        ga.brief(e), len(drop))
            self.store.remove(drop)
            self.rebuild()
            return True
        for i, slot in zip(ids, res.getNewFactorsIndices()):
            self.store.slot_of[i] = int(slot)
        self._clear_deferred()
        self.estimate = self.isam.calculateEstimate()
        if ids:
            self.iterate(iterations, local)
        return True

    def _clear_deferred(self) -> None:
        self._deferred.clear()
        self._deferred_keys.clear()
        self._remove_slots = []
        self._remove_keys = set()
        self._local_cov.clear()

    def _update(self, new_specs, new_values, remove_ids, post: bool = True) -> List[int]:
        factors = [self.builder.build(s) for s in new_specs]
        slots = [self.store.slot_of[i] for i in remove_ids]
        local = {k for s in new_specs for k in s.keys}
        local.update(k for i in remove_ids for k in self.specs[i].keys)
        self.touched |= local
        self.version += 1
        res = self.isam.update(ga.graph(factors), ga.values(new_values), slots,
                               self._constraints(new_values), self._hold(local))
        self.store.remove(remove_ids)
        ids = []
        for s, slot in zip(new_specs, res.getNewFactorsIndices()):
            ids.append(self.store.add(s, int(slot)))
        self.estimate = self.isam.calculateEstimate()
        # new factors were linearized at the old linearization point of existing variables;
        # more steps relinearize them consistently
        if post and new_specs:
            self.iterate(self.post_updates, local)
        return ids

    def _hold(self, local: Set[int]) -> Optional[gtsam.KeyList]:
        """Keys iSAM2 must not relinearize: outside ``local`` and within the far thresholds."""
        if self._far is None or self.estimate.size() == 0:
            return None
        keys = np.array([k for k in self.estimate.keys() if k not in self._deferred_keys],
                        dtype=np.uint64)
        if keys.size == 0:
            return None
        is_pose = ga.pose_key_mask(keys)
        try:
            delta = self.isam.getDelta()
            delta.vector([int(keys[0])])
        except ga.GTSAM_ERRORS as e:  # estimate and iSAM2 disagree: relinearize as usual
            LOG.warning('iSAM2 delta unavailable (%s); full relinearization check', ga.brief(e))
            return None
        held = []
        for mask, dim, th in ((is_pose, 6, self._far[0]), (~is_pose, 3, self._far[1])):
            ks = [int(k) for k in keys[mask]]
            if not ks:
                continue
            small = np.all(np.abs(np.asarray(delta.vector(ks)).reshape(-1, dim)) <= th, axis=1)
            held += [k for k, ok in zip(ks, small) if ok and k not in local]
            LOG.debug('relinearization: %d %s keys over the far threshold, %d local',
                      int((~small).sum()), 'pose' if dim == 6 else 'landmark', len(local))
        out = gtsam.KeyList()
        for k in held:
            out.push_back(k)
        self.held = self.held or bool(held)
        self.num_held += len(held)
        return out

    def settle(self, n: int) -> bool:
        """If variables were held, run n updates that relinearize everything as iSAM2 would.

        Meant for idle time (a step that added nothing); returns whether it ran. Deferred
        changes are flushed first.
        """
        self.flush()
        if not self.held:
            return False
        self.held = False
        self.iterate(max(n, 1))
        return True

    def _constraints(self, new_values: Dict[int, object]):
        """Eliminate landmarks before poses (SfM's Schur order, no landmark fill-in)."""
        if not self.pose_last:
            return None
        self._pose_keys.update(k for k in new_values if ga.is_pose_key(k))
        return ga.key_groups({k: 1 for k in self._pose_keys})

    def iterate(self, n: int, local: Optional[Set[int]] = None) -> None:
        """Run n extra iSAM2 updates (each one more Gauss-Newton step).

        With local relinearization on, ``local`` (default: all) are the keys that may be
        relinearized at the normal thresholds.
        """
        if n <= 0:
            return
        for _ in range(n):
            if self._batch_cheaper(local):
                self._batch_update()
                continue
            self.version += 1
            try:
                if local is None:
                    self.isam.update()
                else:
                    self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None,
                                     self._hold(local))
            except ga.GTSAM_ERRORS as e:
                self.num_failures += 1
                LOG.warning('extra iSAM2 update failed (%s); rebuilding', ga.brief(e))
                self.rebuild()
                return
        self._set_estimate()

    def _batch_cheaper(self, local: Optional[Set[int]]) -> bool:
        """Whether iSAM2's next update costs more than a rebuild (see the module docstring).

        ``local``: the keys of the factors the update adds or removes, whose landmarks it
        re-eliminates; None for an update without local relinearization (each variable at the
        iSAM2 thresholds), else the others only once past the far thresholds.
        """
        limit = self.rebuild_above_landmarks
        if limit <= 0 or self.estimate.size() == 0:
            return False
        keys = np.array([int(k) for k in self.theta_view.keys()], dtype=np.uint64)
        lms = keys[ga.landmark_key_mask(keys)]
        n = int(lms.size)
        if n < 2 * limit:  # m (1 - m / 2n) is at most n / 2
            return False
        try:
            delta = np.abs(np.asarray(self.isam.getDelta().vector([int(k) for k in lms])))
        except ga.GTSAM_ERRORS:
            return False
        threshold = self._relin[2] if self._relin[2] is not None else self._relin[0]
        if local is not None and self._far is not None:
            threshold = max(threshold, float(self._far[1][0]))
        marked = np.any(delta.reshape(-1, 3) > threshold, axis=1)
        if local:
            marked |= np.isin(lms, np.fromiter(local, dtype=np.uint64, count=len(local)))
        m = int(np.count_nonzero(marked))
        return m * (1.0 - 0.5 * m / n) > limit

    def _batch_update(self) -> None:
        """Make the update as a rebuild at the estimate (deferred changes included)."""
        self.num_batch_updates += 1
        LOG.debug('iSAM2 update made as a batch rebuild (%d so far)', self.num_batch_updates)
        self.rebuild()

    def _set_estimate(self) -> None:
        """Take the iSAM2 estimate, with the deferred variables at their recorded values."""
        est = self.isam.calculateEstimate()
        for k in self._deferred_keys:
            est.insert(k, ga.value_of(self.estimate, k))
        self.estimate = est

    def rebuild(self, init: Optional[gtsam.Values] = None) -> None:
        """Recreate iSAM2 from all specs at ``init`` (default: the last estimate).

        Specs whose variables have no value, projections of points behind their camera at
        ``init`` (with the landmarks they leave under-constrained) and, on failure, the specs
        touching the variable GTSAM names are dropped until the system solves.
        """
        self.num_rebuilds += 1
        init = self.estimate if init is None else init
        specs = {i: s for i, s in self.specs.items() if all(init.exists(k) for k in s.keys)}
        specs = drop_behind(specs, init)
        for _ in range(self.max_rebuilds + 2):
            ids = sorted(specs)
            used = {k for i in ids for k in specs[i].keys}
            vals = gtsam.Values()
            for k in used:
                vals.insert(k, ga.value_of(init, k))
            self.isam = ga.isam2(*self._relin)
            try:
                res = self.isam.update(ga.graph(self.builder.build(specs[i]) for i in ids),
                                       vals)
            except ga.GTSAM_ERRORS as e:
                bad = ga.nearby_key(e)
                LOG.error('iSAM2 rebuild failed (%s); dropping %s', ga.brief(e),
                          ga.key_name(bad) if bad is not None else 'nothing')
                if bad is None:
                    raise
                specs = {i: s for i, s in specs.items() if bad not in s.keys}
                continue
            self.store.clear()
            for i, slot in zip(ids, res.getNewFactorsIndices()):
                self.store.put(i, specs[i], int(slot))
            self._clear_deferred()
            self.estimate = self.isam.calculateEstimate()
            self.held = False
            return
        raise RuntimeError('iSAM2 rebuild did not converge to a solvable system')
