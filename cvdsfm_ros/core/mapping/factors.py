"""Factors as plain data (:class:`FactorSpec`), built into gtsam factors, and their store.

Every factor of the map lives as a spec (kind, keys, plain data) so the graph can be rebuilt
after a GTSAM exception, saved to JSON and refined in batch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Dict, List, Set, Tuple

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


KINDS = ('proj', 'xy_yaw', 'tilt_z', 'rel_yaw', 'rel_xy', 'rel_z', 'pose_prior', 'trans_prior',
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
        if s.kind == 'rel_z':
            return pr.rel_z_factor(s.keys[0], s.keys[1], d['dz'], d['sigma'])
        if s.kind == 'pose_prior':
            return ga.pose_prior(s.keys[0], np.array(d['T']), d['sigmas'])
        if s.kind == 'trans_prior':
            return ga.translation_prior(s.keys[0], np.array(d['xyz']), d['sigmas'])
        if s.kind == 'point_prior':
            return ga.point_prior(s.keys[0], np.array(d['xyz']), d['sigma'])
        raise ValueError(f'unknown factor kind {s.kind!r}')


class ProjectionTable:
    """The projection specs' keys, images and pixels as arrays indexed by spec id.

    A map-wide check (every observation after a global update) reads them as arrays instead
    of walking the specs one by one.
    """

    def __init__(self) -> None:
        """Create an empty table."""
        self.pose_key = np.zeros(0, np.uint64)
        self.landmark_key = np.zeros(0, np.uint64)
        self.img = np.zeros(0, np.int64)
        self.uv = np.zeros((0, 2))
        self.alive = np.zeros(0, bool)

    def put(self, i: int, s: FactorSpec) -> None:
        """Record projection spec ``i``."""
        if i >= len(self.alive):
            n = max(2 * len(self.alive), i + 1, 1024)
            for name in ('pose_key', 'landmark_key', 'img', 'uv', 'alive'):
                old = getattr(self, name)
                new = np.zeros((n,) + old.shape[1:], old.dtype)
                new[:len(old)] = old
                setattr(self, name, new)
        self.pose_key[i], self.landmark_key[i] = s.keys[0], s.keys[1]
        self.img[i] = s.data['img']
        self.uv[i] = s.data['uv']
        self.alive[i] = True

    def drop(self, i: int) -> None:
        """Forget spec ``i``."""
        if i < len(self.alive):
            self.alive[i] = False

    def ids(self) -> np.ndarray:
        """Return the ids of the projection specs held, ascending."""
        return np.flatnonzero(self.alive)


class FactorStore:
    """The specs of a graph by id, with the keys they touch and their iSAM2 factor slots."""

    def __init__(self) -> None:
        """Create an empty store."""
        self.specs: Dict[int, FactorSpec] = {}
        self.slot_of: Dict[int, int] = {}  # spec id -> iSAM2 factor index (-1: deferred)
        self.keys_of: Dict[int, Set[int]] = {}  # key -> spec ids
        self.num_proj: Dict[int, int] = {}  # pose key -> number of projection specs
        self.proj = ProjectionTable()
        self.next_id = 0

    def add(self, s: FactorSpec, slot: int) -> int:
        """Store a new spec; returns its id."""
        i = self.next_id
        self.next_id += 1
        return self.put(i, s, slot)

    def put(self, i: int, s: FactorSpec, slot: int) -> int:
        """Store a spec under a given id."""
        self.specs[i] = s
        self.slot_of[i] = slot
        self.next_id = max(self.next_id, i + 1)
        for k in s.keys:
            self.keys_of.setdefault(k, set()).add(i)
        if s.kind == 'proj':
            self.num_proj[s.keys[0]] = self.num_proj.get(s.keys[0], 0) + 1
            self.proj.put(i, s)
        return i

    def remove(self, ids) -> None:
        """Forget specs (unknown ids are ignored)."""
        for i in ids:
            s = self.specs.pop(i, None)
            self.slot_of.pop(i, None)
            if s is not None:
                for k in s.keys:
                    self.keys_of.get(k, set()).discard(i)
                if s.kind == 'proj':
                    self.num_proj[s.keys[0]] = self.num_proj.get(s.keys[0], 1) - 1
                    self.proj.drop(i)

    def clear(self) -> None:
        """Forget every spec (ids keep counting up)."""
        self.specs, self.slot_of, self.keys_of, self.num_proj = {}, {}, {}, {}
        self.proj = ProjectionTable()

    def of(self, key: int) -> List[int]:
        """Spec ids of the factors touching a key, sorted."""
        return sorted(self.keys_of.get(key, ()))


def drop_behind(specs: Dict[int, FactorSpec], init: gtsam.Values) -> Dict[int, FactorSpec]:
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
