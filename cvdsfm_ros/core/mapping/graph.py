"""iSAM2 wrapper: factors kept as serializable specs, fault-tolerant updates, rebuilds.

Every factor lives as a :class:`FactorSpec` (kind, keys, plain data) so the graph can be
rebuilt after a GTSAM exception, saved to JSON and refined in batch. An update that throws
(IndeterminantLinearSystemException, cheirality) drops the new factors touching the variable
the exception names (or all new factors when it names none), rebuilds iSAM2 from the remaining
specs at the last estimate and carries on.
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
                 landmark_threshold: Optional[float] = None) -> None:
        """Create an empty graph; ``post_updates`` extra iSAM2 steps follow each addition."""
        self.builder = builder
        self._relin = (relinearize_threshold, relinearize_skip, landmark_threshold)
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

    def marginal(self, key: int) -> Optional[np.ndarray]:
        """Marginal covariance of a variable, None when GTSAM cannot give it."""
        try:
            return np.asarray(self.isam.marginalCovariance(key))
        except ga.GTSAM_ERRORS as e:
            LOG.warning('marginal of %s failed: %s', ga.key_name(key), e)
            return None

    def specs_of(self, key: int) -> List[int]:
        """Spec ids of the factors touching a key."""
        return sorted(self.keys_of.get(key, ()))

    # ---- updates
    def update(self, new_specs: Sequence[FactorSpec], new_values: Dict[int, object],
               remove_ids: Iterable[int] = (), post: bool = True) -> List[Optional[int]]:
        """Add specs (with initial values of new keys), remove spec ids.

        Returns one entry per new spec: its id, or None where it was dropped. Never raises
        on GTSAM errors: offending new factors are dropped and iSAM2 rebuilt.
        """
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

    def _update(self, new_specs, new_values, remove_ids, post: bool = True) -> List[int]:
        factors = [self.builder.build(s) for s in new_specs]
        slots = [self.slot_of[i] for i in remove_ids]
        res = self.isam.update(ga.graph(factors), ga.values(new_values), slots,
                               self._constraints(new_values))
        self._apply_removals(remove_ids)
        ids = []
        for s, slot in zip(new_specs, res.getNewFactorsIndices()):
            ids.append(self._register(s, int(slot)))
        self.estimate = self.isam.calculateEstimate()
        # new factors were linearized at the old linearization point of existing variables;
        # more steps relinearize them consistently
        if post and new_specs:
            self.iterate(self.post_updates)
        return ids

    def _constraints(self, new_values: Dict[int, object]):
        """Eliminate landmarks before poses (SfM's Schur order, no landmark fill-in)."""
        if not self.pose_last:
            return None
        self._pose_keys.update(k for k in new_values if ga.is_pose_key(k))
        return ga.key_groups({k: 1 for k in self._pose_keys})

    def _register(self, s: FactorSpec, slot: int) -> int:
        i = self._next
        self._next += 1
        self.specs[i] = s
        self.slot_of[i] = slot
        for k in s.keys:
            self.keys_of.setdefault(k, set()).add(i)
        return i

    def _apply_removals(self, ids: Iterable[int]) -> None:
        for i in ids:
            s = self.specs.pop(i, None)
            self.slot_of.pop(i, None)
            if s is not None:
                for k in s.keys:
                    self.keys_of.get(k, set()).discard(i)

    def iterate(self, n: int) -> None:
        """Run n extra iSAM2 updates (each one more Gauss-Newton step)."""
        if n <= 0:
            return
        for _ in range(n):
            try:
                self.isam.update()
            except ga.GTSAM_ERRORS as e:
                self.num_failures += 1
                LOG.warning('extra iSAM2 update failed (%s); rebuilding', ga.brief(e))
                self.rebuild()
                return
        self.estimate = self.isam.calculateEstimate()

    def rebuild(self, init: Optional[gtsam.Values] = None) -> None:
        """Recreate iSAM2 from all specs at ``init`` (default: the last estimate).

        Specs whose variables have no value, and (on failure) the specs touching the variable
        GTSAM names, are dropped until the system solves.
        """
        self.num_rebuilds += 1
        init = self.estimate if init is None else init
        specs = {i: s for i, s in self.specs.items() if all(init.exists(k) for k in s.keys)}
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
            self.specs, self.slot_of, self.keys_of = {}, {}, {}
            for i, slot in zip(ids, res.getNewFactorsIndices()):
                self.specs[i] = specs[i]
                self.slot_of[i] = int(slot)
                for k in specs[i].keys:
                    self.keys_of.setdefault(k, set()).add(i)
            self.estimate = self.isam.calculateEstimate()
            return
        raise RuntimeError('iSAM2 rebuild did not converge to a solvable system')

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

    def full_graph(self) -> gtsam.NonlinearFactorGraph:
        """All current factors as one NonlinearFactorGraph."""
        return ga.graph(self.builder.build(self.specs[i]) for i in sorted(self.specs))
