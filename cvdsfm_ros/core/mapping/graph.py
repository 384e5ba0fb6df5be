"""iSAM2 wrapper: factors kept as serializable specs, fault-tolerant updates, rebuilds.

Every factor lives as a :class:`FactorSpec` (kind, keys, plain data) so the graph can be
rebuilt after a GTSAM exception, saved to JSON and refined in batch. An update that throws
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
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Sequence, Set, Tuple

import gtsam
import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping import priors as pr

LOG = logging.getLogger(__name__)


@dataclass
class FactorSpec:
    """A factor as plain data: ``kind`` in :data:`KINDS`, gtsam keys and parameters."""

    kind: str
    keys: Tuple[int, ...]
    data: dict

    def to_json(self) -> dict:
        """JSON-able form."""
        return {'kind': self.kind, 'keys': [int(k) for k in self.keys], 'data': self.data}

    @staticmethod
    def from_json(d: dict) -> 'FactorSpec':
        """Inverse of :meth:`to_json`."""
        return FactorSpec(d['kind'], tuple(int(k) for k in d['keys']), dict(d['data']))


KINDS = ('proj', 'xy_yaw', 'tilt_z', 'rel_yaw', 'rel_xy', 'pose_prior', 'trans_prior',
         'point_prior')


class FactorBuilder:
    """Turns specs into gtsam factors (needs the calibrations and the robust-noise settings)."""

    def __init__(self, pixel_sigma_px: float, huber_k: float) -> None:
        """Create a builder; calibrations are registered with :meth:`set_camera`."""
        self.cals: Dict[int, gtsam.Cal3_S2] = {}
        self.proj_noise = ga.huber(pixel_sigma_px, 2, huber_k)

    def set_camera(self, cam_id: int, K: np.ndarray) -> None:  # noqa: N803
        """Register the calibration of a camera id."""
        self.cals[cam_id] = ga.calibration(K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    def build(self, s: FactorSpec):
        """Build the gtsam factor of a spec."""
        d = s.data
        if s.kind == 'proj':
            return ga.projection_factor(np.array(d['uv']), self.proj_noise, s.keys[0],
                                        s.keys[1], self.cals[d['cam']])
        if s.kind == 'xy_yaw':
            return pr.xy_yaw_factor(s.keys[0], d['x'], d['y'], d['yaw'], np.array(d['cov']))
        if s.kind == 'tilt_z':
            return pr.tilt_z_factor(s.keys[0], d['g'], d['z'], d['tilt_sigma'], d['z_sigma'])
        if s.kind == 'rel_yaw':
            return pr.rel_yaw_factor(s.keys[0], s.keys[1], d['dyaw'], d['sigma'])
        if s.kind == 'rel_xy':
            return pr.rel_xy_factor(s.keys[0], s.keys[1], d['dxy'], np.array(d['cov']))
        if s.kind == 'pose_prior':
            return ga.pose_prior(s.keys[0], np.array(d['T']), d['sigmas'])
        if s.kind == 'trans_prior':
            return ga.translation_prior(s.keys[0], np.array(d['xyz']), d['sigmas'])
        if s.kind == 'point_prior':
            return ga.point_prior(s.keys[0], np.array(d['xyz']), d['sigma'])
        raise ValueError(f'unknown factor kind {s.kind!r}')


class Graph:
    """iSAM2 over a set of factor specs, with fault recovery."""

    def __init__(self, builder: FactorBuilder, relinearize_threshold: float,
                 relinearize_skip: int, max_rebuilds: int = 3, post_updates: int = 1,
                 landmark_threshold: Optional[float] = None, far_factor: float = 0.0,
                 far_translation_m: float = 1.0,
                 translation_threshold: Optional[float] = None) -> None:
        """Create an empty graph; ``post_updates`` extra iSAM2 steps follow each addition.

        ``far_factor`` > 0 turns on local relinearization (see the module docstring): a held
        pose is released when its rotation delta passes ``far_factor`` thresholds or its
        translation delta ``far_translation_m``, a held landmark at ``far_translation_m``
        (a shift shared by a camera and its points leaves the linearization exact).
        ``translation_threshold`` (default: ``relinearize_threshold``) is the iSAM2 threshold of
        pose translations, for the same reason looser than that of rotations.
        """
        self.builder = builder
        self._relin = (relinearize_threshold, relinearize_skip, landmark_threshold,
                       translation_threshold)
        self._far = None
        if far_factor > 0:
            rot = far_factor * relinearize_threshold
            self._far = (np.r_[[rot] * 3, [far_translation_m] * 3], np.full(3, far_translation_m))
        self.num_proj: Dict[int, int] = {}  # pose key -> number of projection specs
        self.touched: Set[int] = set()  # keys of factors added / removed (cleared by the user)
        self.held = False  # some variable was held at a stale linearization point
        self.num_held = 0  # keys held, summed over updates
        self.version = 0  # counts iSAM2 changes (updates, rebuilds)
        self.isam = ga.isam2(*self._relin)
        self.specs: Dict[int, FactorSpec] = {}
        self.slot_of: Dict[int, int] = {}  # spec id -> iSAM2 factor index
        self.keys_of: Dict[int, Set[int]] = {}  # key -> spec ids
        self._next = 0
        self.estimate = gtsam.Values()
        self.max_rebuilds = max_rebuilds
        self.num_failures = 0
        self.num_rebuilds = 0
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
        self.dense_marginals_max_poses = 0  # > 0: all pose marginals in one pass up to this
        self._dense: Tuple[int, Optional[Dict[int, np.ndarray]]] = (-1, None)

    @property
    def isam(self) -> gtsam.ISAM2:
        """The iSAM2 instance (replaced by :meth:`rebuild`)."""
        return self._isam

    @isam.setter
    def isam(self, isam: gtsam.ISAM2) -> None:
        self._isam = isam
        self.version += 1
        # keeps CustomFactor linearizations from copying all variables (see the adapter)
        self._theta_view = ga.linearization_point_view(isam)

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

    def local_covariance(self, key: int) -> Optional[np.ndarray]:
        """Body-frame covariance of a deferred pose given the map (from :meth:`refine_local`)."""
        return self._local_cov.get(key)

    def reference_pose(self, key: int) -> Optional[int]:
        """Return the pose in iSAM2 sharing the most landmarks with a deferred pose (or None)."""
        votes: Dict[int, int] = {}
        for i in self.keys_of.get(key, ()):
            s = self.specs[i]
            if s.kind != 'proj':
                continue
            for j in self.keys_of.get(s.keys[1], ()):
                o = self.specs[j]
                if o.kind == 'proj' and o.keys[0] != key and o.keys[0] not in self._deferred_keys:
                    votes[o.keys[0]] = votes.get(o.keys[0], 0) + 1
        return max(votes, key=lambda k: (votes[k], -k)) if votes else None

    def joint_pose_marginal(self, key: int) -> Optional[np.ndarray]:
        """Marginal of a pose in iSAM2 from one pass over all poses (None where not available).

        With ``dense_marginals_max_poses`` set and at most that many poses in iSAM2, the first
        call after iSAM2 changed computes every pose's marginal at once
        (:func:`ga.pose_marginals` at iSAM2's linearization point: the numbers iSAM2 gives);
        later calls read them. With deferred updates iSAM2 changes once per global update,
        while asking it pose by pose costs more and more as the map grows (at 500 images
        tens of ms a pose, most poses sharing the root clique).
        """
        if self.dense_marginals_max_poses <= 0 or key in self._deferred_keys or \
                not ga.is_pose_key(key):
            return None
        dense = self._dense_marginals()
        return None if dense is None else dense.get(key)

    def marginal(self, key: int) -> Optional[np.ndarray]:
        """Marginal covariance of a variable in iSAM2, None when GTSAM cannot give it."""
        if key in self._deferred_keys:
            return None
        try:
            return np.asarray(self.isam.marginalCovariance(key))
        except ga.GTSAM_ERRORS as e:
            LOG.warning('marginal of %s failed: %s', ga.key_name(key), e)
            return None

    def _dense_marginals(self) -> Optional[Dict[int, np.ndarray]]:
        if self._dense[0] == self.version:
            return self._dense[1]
        theta = self._theta_view
        keys = [int(k) for k in theta.keys()]
        poses = [k for k in keys if ga.is_pose_key(k)]
        out = None
        if 0 < len(poses) <= self.dense_marginals_max_poses:
            try:
                out = ga.pose_marginals(self.isam.getFactorsUnsafe(), theta, poses,
                                        [k for k in keys if not ga.is_pose_key(k)])
            except (np.linalg.LinAlgError, *ga.GTSAM_ERRORS) as e:
                LOG.warning('joint pose marginals failed (%s); asking iSAM2 pose by pose', e)
        self._dense = (self.version, out)
        return out

    def num_proj_of(self, key: int) -> int:
        """Return the number of projection factors on a pose key."""
        return self.num_proj.get(key, 0)

    def specs_of(self, key: int) -> List[int]:
        """Spec ids of the factors touching a key."""
        return sorted(self.keys_of.get(key, ()))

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
                self._apply_removals(remove_ids)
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
                self._remove_slots.append(self.slot_of[i])
                self._remove_keys.update(self.specs[i].keys)
            self.touched.update(self.specs[i].keys)
        self._apply_removals(remove_ids)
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
                ids.append(self._register(s, -1))
                self._deferred[ids[-1]] = None
                self.touched.update(s.keys)
            else:
                ids.append(None)
        return ids

    def refine_local(self, pose_keys: Iterable[int], max_iterations: int) -> None:
        """LM over deferred poses and the deferred landmarks they see, the rest held fixed.

        Also records each pose's covariance given the map (see :meth:`local_covariance`).
        """
        var = {k for k in pose_keys if k in self._deferred_keys}
        var |= {self.specs[i].keys[1] for k in list(var) for i in self.keys_of.get(k, ())
                if self.specs[i].kind == 'proj' and self.specs[i].keys[1] in self._deferred_keys}
        if not var:
            return
        sids = sorted({i for k in var for i in self.keys_of.get(k, ())})
        factors = [self.builder.build(self.specs[i]) for i in sids]
        used = {k for i in sids for k in self.specs[i].keys}
        vals = gtsam.Values()
        for k in used:
            v = ga.value_of(self.estimate, k)
            vals.insert(k, v)
            if k not in var:  # held: a tight prior where it is
                factors.append(ga.pose_prior(k, ga.matrix(v), [1e-4] * 6) if ga.is_pose_key(k)
                               else ga.point_prior(k, v, 1e-4))
        g = ga.graph(factors)
        try:
            result = ga.batch_lm(g, vals, max_iterations)
            marg = gtsam.Marginals(g, result)
            for k in var:
                self.estimate.update(k, ga.value_of(result, k))
                if ga.is_pose_key(k):
                    self._local_cov[k] = np.asarray(marg.marginalCovariance(k))
        except ga.GTSAM_ERRORS as e:
            LOG.warning('local refinement failed (%s); initial values kept', ga.brief(e))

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
            self._apply_removals(drop)
            self.rebuild()
            return True
        for i, slot in zip(ids, res.getNewFactorsIndices()):
            self.slot_of[i] = int(slot)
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
        slots = [self.slot_of[i] for i in remove_ids]
        local = {k for s in new_specs for k in s.keys}
        local.update(k for i in remove_ids for k in self.specs[i].keys)
        self.touched |= local
        self.version += 1
        res = self.isam.update(ga.graph(factors), ga.values(new_values), slots,
                               self._constraints(new_values), self._hold(local))
        self._apply_removals(remove_ids)
        ids = []
        for s, slot in zip(new_specs, res.getNewFactorsIndices()):
            ids.append(self._register(s, int(slot)))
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
        is_pose = (keys >> np.uint64(56)) == np.uint64(ord('x'))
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

    def _register(self, s: FactorSpec, slot: int) -> int:
        i = self._next
        self._next += 1
        return self._register_as(i, s, slot)

    def _register_as(self, i: int, s: FactorSpec, slot: int) -> int:
        self.specs[i] = s
        self.slot_of[i] = slot
        for k in s.keys:
            self.keys_of.setdefault(k, set()).add(i)
        if s.kind == 'proj':
            self.num_proj[s.keys[0]] = self.num_proj.get(s.keys[0], 0) + 1
        return i

    def _apply_removals(self, ids: Iterable[int]) -> None:
        for i in ids:
            s = self.specs.pop(i, None)
            self.slot_of.pop(i, None)
            if s is not None:
                for k in s.keys:
                    self.keys_of.get(k, set()).discard(i)
                if s.kind == 'proj':
                    self.num_proj[s.keys[0]] = self.num_proj.get(s.keys[0], 1) - 1

    def iterate(self, n: int, local: Optional[Set[int]] = None) -> None:
        """Run n extra iSAM2 updates (each one more Gauss-Newton step).

        With local relinearization on, ``local`` (default: all) are the keys that may be
        relinearized at the normal thresholds.
        """
        if n <= 0:
            return
        for _ in range(n):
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
        specs = self._drop_behind(specs, init)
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
            self.specs, self.slot_of, self.keys_of, self.num_proj = {}, {}, {}, {}
            for i, slot in zip(ids, res.getNewFactorsIndices()):
                self._next = max(self._next, i + 1)
                self._register_as(i, specs[i], int(slot))
            self._clear_deferred()
            self.estimate = self.isam.calculateEstimate()
            self.held = False
            return
        raise RuntimeError('iSAM2 rebuild did not converge to a solvable system')

    @staticmethod
    def _drop_behind(specs: Dict[int, FactorSpec], init: gtsam.Values) -> Dict[int, FactorSpec]:
        """Without projections of points behind the camera (GTSAM gives them no Jacobian).

        A landmark left with fewer than two projections and no point prior goes entirely.
        """
        proj = [i for i, s in specs.items() if s.kind == 'proj']
        if not proj:
            return specs
        poses: Dict[int, np.ndarray] = {}
        for i in proj:
            k = specs[i].keys[0]
            if k not in poses:
                poses[k] = ga.matrix(init.atPose3(k))
        T = np.stack([poses[specs[i].keys[0]] for i in proj])
        X = np.stack([np.asarray(init.atPoint3(specs[i].keys[1])) for i in proj])
        z = np.einsum('ni,ni->n', T[:, :3, 2], X - T[:, :3, 3])
        behind = {i for i, zi in zip(proj, z) if not zi > 0}
        if not behind:
            return specs
        n_obs: Dict[int, int] = {}
        for i in proj:
            if i not in behind:
                n_obs[specs[i].keys[1]] = n_obs.get(specs[i].keys[1], 0) + 1
        anchored = {s.keys[0] for s in specs.values() if s.kind == 'point_prior'}
        gone = {specs[i].keys[1] for i in behind}
        gone = {k for k in gone if n_obs.get(k, 0) < 2 and k not in anchored}
        LOG.warning('rebuild: %d projections behind their camera dropped, %d landmarks with '
                    'them', len(behind), len(gone))
        return {i: s for i, s in specs.items()
                if i not in behind and not any(k in gone for k in s.keys)}

    def batch_refine(self, max_iterations: int) -> float:
        """Full LM over all factors, then iSAM2 restarted there; returns the final error."""
        g = ga.graph(self.builder.build(self.specs[i]) for i in sorted(self.specs))
        try:
            result = ga.batch_lm(g, self.estimate, max_iterations)
        except ga.GTSAM_ERRORS as e:
            LOG.warning('batch refinement failed: %s', e)
            return float('nan')
        self.rebuild(result)
        return float(g.error(result))

    def refine_focals(self, cams: Dict[int, np.ndarray], max_iterations: int):
        """Batch LM with one focal variable per camera id in ``cams`` (id -> current K).

        Returns ({camera id: focal px}, the solution's Values) or None on failure; the graph
        itself is left as it is (rebuild it from the solution once the calibrations are set).
        """
        factors, vals, fkeys = [], gtsam.Values(self.estimate), {}
        for cam_id, K in cams.items():  # noqa: N806
            fkeys[cam_id] = ga.focal_key(cam_id)
            vals.insert(fkeys[cam_id], ga.focal_calibration(K))
            factors.append(ga.focal_prior(fkeys[cam_id], K, 0.5 * float(K[0, 0])))
        for s in self.specs.values():
            if s.kind == 'proj' and s.data['cam'] in fkeys:
                factors.append(ga.projection_factor_with_focal(
                    np.array(s.data['uv']), self.builder.proj_noise, s.keys[0], s.keys[1],
                    fkeys[s.data['cam']]))
            else:
                factors.append(self.builder.build(s))
        try:
            result = ga.batch_lm(ga.graph(factors), vals, max_iterations)
        except ga.GTSAM_ERRORS as e:
            LOG.warning('focal refinement failed: %s', ga.brief(e))
            return None
        return {cid: ga.focal_of(result, k) for cid, k in fkeys.items()}, result

    def full_graph(self) -> gtsam.NonlinearFactorGraph:
        """All current factors as one NonlinearFactorGraph."""
        return ga.graph(self.builder.build(self.specs[i]) for i in sorted(self.specs))
