"""The online incremental mapper (CVD-SfM Sec. III-C on iSAM2), free of ROS: its facade.

Feed it images (keypoints), cross-view priors and verified two-view matches in any order, call
:meth:`Mapper.step` whenever convenient. With priors as factors (the full system) the map is in
the geo (ENU) frame from the first pair on; without them (the paper's Variant A) a gauge-fixed
local map is built and mapped to the geo frame by a Sim(3) fitted to the priors / GPS once
enough are known (:mod:`.alignment`).

One step, in order: new camera calibrations (:mod:`.cameras`); the first pair, or in the geo
frame another piece (:mod:`.initializer`); registrations one by one (:mod:`.registration`,
:mod:`.triangulation`, :mod:`.prior_factors`; revisits localized, :mod:`.revisits`), a global
update between two of them when one falls due (:mod:`.updates`); images that waited too long
placed from their priors alone (:mod:`.prior_only`); iSAM2 iterations, or at an idle step a
flush and a relinearization; the pose marginals refreshed with bounded work
(:mod:`.covariance`); periodic batch and focal refinement; the Sim(3) in Variant A.

The state every component works on is :class:`~.state.MapState`; the landmark <-> keypoint
relation is kept by :class:`~.observations.Observations` alone.
"""

from __future__ import annotations

import logging
import time
import traceback
from typing import Callable, Dict, Hashable, List, Optional, Tuple

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping import alignment as al
from cvdsfm_ros.core.mapping import batch
from cvdsfm_ros.core.mapping import cameras
from cvdsfm_ros.core.mapping import initializer as init
from cvdsfm_ros.core.mapping import persistence
from cvdsfm_ros.core.mapping import prior_factors as pf
from cvdsfm_ros.core.mapping import prior_only as po
from cvdsfm_ros.core.mapping import registration
from cvdsfm_ros.core.mapping import revisits as rv
from cvdsfm_ros.core.mapping import updates
from cvdsfm_ros.core.mapping.config import MapperConfig
from cvdsfm_ros.core.mapping.state import (LOCALIZED, PRIOR_ONLY, REGISTERED, WAITING,
                                           ImageObservation, ImageRecord, MapState, PoseResult,
                                           PriorObservation, StepResult)
from cvdsfm_ros.core.mapping.triangulation import reprojection_errors
from cvdsfm_ros.core.terrain import DemRaster
from cvdsfm_ros.core.types import KINDS

LOG = logging.getLogger(__name__)


def phases_text(totals: Dict[str, float], min_s: float = 0.01) -> str:
    """Return phase times as ``"step 12.3, register 8.1, ..."`` (largest first)."""
    return ', '.join(f'{k} {v:.2f}' for k, v in sorted(totals.items(), key=lambda kv: -kv[1])
                     if v >= min_s) or 'none'


class Mapper:
    """Incremental SfM with cross-view priors on GTSAM iSAM2 (see the module docstring)."""

    def __init__(self, config: Optional[MapperConfig] = None,
                 dem: Optional[DemRaster] = None) -> None:
        """Create an empty map; terrain heights from ``dem`` first, where it covers."""
        self.state = MapState(config or MapperConfig(), dem)
        self.pending_priors: Dict[Hashable, PriorObservation] = {}  # of images not received
        self.pending_matches: List[Tuple[Hashable, Hashable, np.ndarray]] = []
        self.last_update_s = 0.0
        self._reported: Dict[Hashable, np.ndarray] = {}
        self._new_input = False  # an image, prior or matches came since the last step
        self._phases: Optional[Dict[str, float]] = None  # the running step's phase times
        self._settled_at = 0  # registrations at the last idle step
        # Seconds per phase summed over every step (phases nest: "register" holds the global
        # updates that fall due between two registrations), and the steps' own total.
        self.phase_totals_s: Dict[str, float] = {}
        # Called with (image id, pose) as each image registers or is localized, inside step()
        # and before the global update that may follow it: a live node publishes it at once.
        self.on_registered: Optional[Callable[[Hashable, PoseResult], None]] = None
        # Unexpected exceptions in step(), per kind (type and where): never on clean data.
        self.errors: Dict[str, int] = {}
        self.last_error = ''

    # the parts of the state callers read
    cfg = property(lambda self: self.state.cfg, doc='The configuration.')
    graph = property(lambda self: self.state.graph, doc='The factor graph (iSAM2).')
    tracks = property(lambda self: self.state.tracks, doc='Pairwise matches and tracks.')
    terrain = property(lambda self: self.state.terrain, doc='The terrain height model.')
    images = property(lambda self: self.state.images, doc='Image id -> record.')

    # ------------------------------------------------------------------ inputs
    def add_image(self, o: ImageObservation) -> bool:
        """Add an image; returns False (and logs why) when it cannot be used."""
        s = self.state
        kps = np.asarray(o.keypoints, dtype=float).reshape(-1, 2) if o.keypoints is not None \
            else np.zeros((0, 2))
        if o.image_id in s.images:
            LOG.warning('image %s added twice; ignored', o.image_id)
            return False
        if o.kind not in KINDS or o.width_px <= 0 or o.height_px <= 0:
            LOG.warning('image %s: bad kind %r or size %sx%s; ignored', o.image_id, o.kind,
                        o.width_px, o.height_px)
            return False
        o.keypoints = kps
        img = ImageRecord(len(s.by_idx), o, s.cameras.for_image(o))
        s.images[o.image_id] = img
        s.by_idx.append(img)
        s.tracks.add_image(img.idx)
        s.obs.add_image(img.idx, len(kps))
        if o.image_id in self.pending_priors:
            img.prior = self.pending_priors.pop(o.image_id)
            pf.terrain_sample(s, img)
        self._flush_matches()
        self._new_input = True
        return True

    def set_camera_matrix(self, vehicle: str, K: np.ndarray) -> None:  # noqa: N803
        """Use a new camera matrix for a vehicle; factors are rebuilt with it if any exist."""
        cameras.set_camera_matrix(self.state, vehicle, K)
        self._new_input = True

    def add_prior(self, p: PriorObservation) -> bool:
        """Add (or replace) the prior of an image; the image may arrive later."""
        s = self.state
        cov = np.asarray(p.covariance, dtype=float)
        if cov.shape != (3, 3) or not np.all(np.isfinite(cov)) or \
                np.any(np.linalg.eigvalsh(0.5 * (cov + cov.T)) <= 0) or \
                not np.all(np.isfinite([p.x_m, p.y_m, p.yaw_rad])):
            LOG.warning('prior of %s: bad values or covariance; ignored', p.image_id)
            return False
        if p.confidence < s.cfg.min_prior_confidence:
            LOG.info('prior of %s: confidence %.2f too low; ignored', p.image_id, p.confidence)
            return False
        p.covariance = 0.5 * (cov + cov.T)
        self._new_input = True
        img = s.images.get(p.image_id)
        if img is None:
            self.pending_priors[p.image_id] = p
            return True
        had = img.prior is not None
        img.prior = p
        pf.terrain_sample(s, img)
        if s.geo and img.state == PRIOR_ONLY:
            po.place(s, img)  # placed again from the new prior
        elif s.geo and img.state == REGISTERED and not had:
            s.graph.update(pf.prior_specs(s, img, img.key, []), {})
        return True

    def add_matches(self, a: Hashable, b: Hashable, indices: np.ndarray,
                    inliers: Optional[np.ndarray] = None) -> bool:
        """Add verified matches (M, 2) between images a and b (inlier mask (M,) optional)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1, 2)
        if inliers is not None:
            mask = np.asarray(inliers, dtype=bool).reshape(-1)
            if len(mask) != len(idx):
                LOG.warning('matches %s-%s: mask length %d != %d; ignored', a, b, len(mask),
                            len(idx))
                return False
            idx = idx[mask]
        if a == b:
            return False
        self.pending_matches.append((a, b, idx))
        self._flush_matches()
        self._new_input = True
        return True

    def _flush_matches(self) -> None:
        s, keep = self.state, []
        for a, b, idx in self.pending_matches:
            ia, ib = s.images.get(a), s.images.get(b)
            if ia is None or ib is None:
                keep.append((a, b, idx))
                continue
            ok = (idx[:, 0] >= 0) & (idx[:, 0] < len(ia.obs.keypoints)) & \
                (idx[:, 1] >= 0) & (idx[:, 1] < len(ib.obs.keypoints))
            if len(idx[ok]):
                s.tracks.add_matches(ia.idx, ib.idx, idx[ok])
        self.pending_matches = keep

    # ------------------------------------------------------------------ step
    def step(self) -> StepResult:
        """Register what can be registered, place prior-only images, optimize.

        A step that placed nothing is idle: it flushes the deferred factors and relinearizes
        what was held (a full iSAM2 pass in a large map). While inputs keep coming, such a
        step relinearizes at most once per global-update interval (``global_update_fraction``
        of the registered images since the last time), so a stream of images that do not
        register yet does not pay for one each, and never while more input waits
        (``MapState.input_waiting``: a live node behind its input).
        A phase that raises an unexpected exception is logged with its traceback and
        counted (:attr:`errors`, the status); the step goes on with the next phase.
        """
        t0 = time.perf_counter()
        res = StepResult()
        s = self.state
        s.steps += 1
        new_input, self._new_input = self._new_input, False
        self._phases = res.phases_s
        self._guarded(self._sync_cameras)
        self._guarded(self._register, res)
        self._guarded(po.place_waiting, s, res)
        # idle: nothing placed, and no new input or enough registrations since the last idle
        # step; never while more input waits (a live node behind it: that input comes first)
        idle = not (res.registered or res.prior_only) and (
            not new_input or s.num_registrations - self._settled_at >=
            max(1.0, s.cfg.global_update_fraction * s.num_registrations)) and \
            not s.input_waiting()
        if idle:
            self._settled_at = s.num_registrations
        res.idle = idle
        self._guarded(self._optimize, idle)
        self._guarded(self._refine, res)
        res.duration_s = time.perf_counter() - t0
        self.last_update_s = res.duration_s
        res.changed = self._guarded(self._changed_poses) or {}
        self._phases = None
        totals = self.phase_totals_s
        for name, sec in list(res.phases_s.items()) + [('step', time.perf_counter() - t0)]:
            totals[name] = totals.get(name, 0.0) + sec
        return res

    def _guarded(self, phase: Callable, *args):
        try:
            return self._timed(getattr(phase, '__name__', 'phase').lstrip('_'), phase, *args)
        except Exception as e:  # noqa: BLE001 - the mapper must survive any data
            self._record_error(e)
            return None

    def _add_phase(self, name: str, t0: float) -> None:
        if self._phases is not None:
            self._phases[name] = self._phases.get(name, 0.0) + time.perf_counter() - t0

    def _timed(self, name: str, fn: Callable, *args):
        """Run a phase, or a part of one, its time counted under ``name`` (parts nest)."""
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self._add_phase(name, t0)

    def _record_error(self, error: BaseException) -> None:
        """Count an unexpected step error; log its traceback the first time of its kind."""
        frames = traceback.extract_tb(error.__traceback__)
        where = f'{frames[-1].name}:{frames[-1].lineno}' if frames else '?'
        kind = f'{type(error).__name__} at {where}'
        self.errors[kind] = self.errors.get(kind, 0) + 1
        self.last_error = f'{kind}: {error}'
        if self.errors[kind] == 1:
            LOG.error('mapper step failed (state kept; first of its kind, counted in the '
                      'status)', exc_info=error)
        elif self.errors[kind] % 100 == 0:
            LOG.error('mapper step failed again (%d times): %s', self.errors[kind], error)

    @property
    def num_errors(self) -> int:
        """Return how many step phases ended in an unexpected exception."""
        return int(sum(self.errors.values()))

    def _sync_cameras(self) -> None:
        self.state.sync_if_rebuilt()
        cameras.apply_pending(self.state)

    def _register(self, res: StepResult) -> None:
        s = self.state
        if not s.initialized:
            self._initialize(res)
        if s.initialized:
            self._register_all(res)
            if s.geo and s.cfg.seed_new_maps and self._initialize(res):
                self._register_all(res)

    def _initialize(self, res: StepResult) -> bool:
        """Try to start a map (or a new piece); announce its first images."""
        n = len(res.registered)
        ok = self._timed('initialize', init.try_initialize, self.state, res)
        self._announce(res.registered[n:])
        return ok

    def _register_all(self, res: StepResult) -> None:
        """Register images one by one; a global update falls due between two of them.

        Flushing as soon as it is due (not at the end of the step) lets the next PnP see the
        optimized map: in a small map (under 1 / global_update_fraction images) every
        registration is followed by one, as with iSAM2 updated after every image.
        """
        s = self.state
        for _ in range(s.cfg.max_registrations_per_step - len(res.registered)):
            n_reg, n_loc = len(res.registered), len(res.localized)
            if not registration.register_next(s, res):
                break
            self._announce(res.registered[n_reg:] + res.localized[n_loc:])
            if updates.global_update_due(s):
                self._timed('global_update', updates.flush, s)

    def _announce(self, image_ids: List[Hashable]) -> None:
        """Hand newly placed images to :attr:`on_registered` (their pose as :meth:`pose` gives).

        The pose counts as reported: the step's ``changed`` holds it again only if it moved.
        """
        if self.on_registered is None:
            return
        for iid in image_ids:
            p = self.pose(iid)
            if p is None:
                continue
            self._reported[iid] = p.T_map_cam
            try:
                self.on_registered(iid, p)
            except Exception as e:  # noqa: BLE001 - the caller's hook must not stop a step
                LOG.warning('on_registered(%s) failed: %s', iid, e)

    def _optimize(self, idle: bool) -> None:
        s, c = self.state, self.state.cfg
        if not idle:
            if updates.global_update_due(s):
                self._timed('global_update', updates.flush, s)
            self._timed('iterate', s.graph.iterate, c.extra_updates)
        else:  # idle time: flush, relinearize the held variables, refresh the marginals
            self._timed('global_update', updates.flush, s)
            self._timed('settle', s.graph.settle, c.settle_updates)
        s.sync_if_rebuilt()
        self._timed('marginals', s.covs.expire, s.graph, idle, c.covariance_refresh_per_step,
                    c.covariance_refresh_idle)

    def _refine(self, res: StepResult) -> None:
        s, c = self.state, self.state.cfg
        n = c.batch_every_n_images
        if n and res.registered and \
                s.num_registrations // n != (s.num_registrations - len(res.registered)) // n:
            batch.batch_refine(s.graph, c.batch_max_iterations)
            s.sync_if_rebuilt()
        if res.registered and s.geo:
            cameras.refine_focals(s)
        if not s.geo:
            al.update_alignment(s)

    def has_idle_work(self) -> bool:
        """Whether a step without new input would do something (flush, relinearize).

        An image waiting with a prior is not such work: it waits ``prior_only_after_steps``
        steps of new input (the matches the next images bring), as it would offline, so that it
        can still start or join the map instead of being placed from its prior at once.
        """
        return self.state.graph.has_idle_work()

    # ------------------------------------------------------------------ outputs
    def _pose_of(self, img: ImageRecord, with_cov: bool) -> Optional[PoseResult]:
        s = self.state
        r = self._estimate_of(img, with_cov)
        geo = s.geo or s.alignment is not None  # the frame the anchoring is of
        if r is not None and r.cov6 is not None and geo and s.cfg.anchor_sigma_m > 0:
            cov = np.array(r.cov6, float)
            cov[0:3, 0:3] += s.cfg.anchor_sigma_m ** 2 * np.eye(3)
            r = PoseResult(r.T_map_cam, cov, r.mode, r.num_observations)
        return r

    def _estimate_of(self, img: ImageRecord, with_cov: bool) -> Optional[PoseResult]:
        s = self.state
        if img.state == PRIOR_ONLY and not s.geo:
            T = pf.prior_pose(s, img)  # noqa: N806
            cov = None
            if with_cov:
                _, tilt, _, zs = pf.kind_nominal(s, img)
                cov = np.diag([0, 0, zs ** 2, tilt ** 2, tilt ** 2, 0.0])
                cov[np.ix_([0, 1, 5], [0, 1, 5])] = img.prior.covariance
            return PoseResult(T, cov, PRIOR_ONLY.value, 0)
        if img.state == PRIOR_ONLY and img.T_fixed is not None:
            cov = None
            if with_cov and img.cov_fixed is not None:
                cov = ga.pose_cov_to_ros(img.cov_fixed, img.T_fixed[:3, :3])
            return PoseResult(img.T_fixed, cov, PRIOR_ONLY.value, 0)
        if img.state == LOCALIZED:
            r = rv.pose(s, img, with_cov)
            if r is None:
                return None
            T, m = r  # noqa: N806
            n_obs = img.n_map_matches
        else:
            if not s.in_graph(img):
                return None
            T = s.current_T(img)  # noqa: N806
            m = s.covs.marginal(s.graph, img.key) if with_cov else None
            n_obs = s.graph.num_proj_of(img.key)
        cov = None if m is None else ga.pose_cov_to_ros(m, T[:3, :3])
        if not s.geo and s.alignment is not None:
            T, cov = al.apply_to_pose(s.alignment, T, cov)  # noqa: N806
        return PoseResult(T, cov, img.state.value, n_obs)

    def poses(self, with_covariance: Optional[bool] = None) -> Dict[Hashable, PoseResult]:
        """Every placed image's pose (map frame; local frame in Variant A until aligned)."""
        s = self.state
        wc = s.cfg.compute_covariance if with_covariance is None else with_covariance
        s.covs.mark_stale(s.graph)
        out = {}
        for img in s.by_idx:
            r = self._pose_of(img, wc)
            if r is not None:
                out[img.obs.image_id] = r
        return out

    def pose(self, image_id: Hashable,
             with_covariance: Optional[bool] = None) -> Optional[PoseResult]:
        """One image's pose as :meth:`poses` gives it (None when it has none yet)."""
        img = self.images.get(image_id)
        if img is None:
            return None
        s = self.state
        wc = s.cfg.compute_covariance if with_covariance is None else with_covariance
        s.covs.mark_stale(s.graph)
        return self._pose_of(img, wc)

    def _changed_poses(self, tol_m: float = 1e-3) -> Dict[Hashable, PoseResult]:
        out = {}
        for img_id, r in self.poses(with_covariance=False).items():
            old = self._reported.get(img_id)
            if old is None or np.abs(old - r.T_map_cam).max() > tol_m:
                self._reported[img_id] = r.T_map_cam
                out[img_id] = r
        if self.cfg.compute_covariance:
            for img_id in out:
                full = self._pose_of(self.images[img_id], True)
                out[img_id] = full if full is not None else out[img_id]
        return out

    def landmarks(self) -> np.ndarray:
        """Return the active landmark positions, shape (P, 3), in the map frame."""
        s = self.state
        if not len(s.obs):
            return np.zeros((0, 3))
        X = np.stack([s.graph.point(ga.landmark_key(lm)) for lm in s.obs.tracks_of])  # noqa
        return X if s.geo or s.alignment is None else al.apply_to_points(s.alignment, X)

    def landmarks_table(self) -> Dict[int, Dict[int, int]]:
        """Landmark id -> {image index: keypoint index}."""
        return self.state.obs.tracks_of

    def mean_reprojection_px(self) -> float:
        """Mean reprojection error over all observations (px).

        Computed once per step, or with deferred updates once per global update (by the
        check of every observation that follows it; a pass over every observation).
        """
        s = self.state
        key = s.reproj_state()
        if s.reproj_cache is not None and s.reproj_cache[0] == key:
            return s.reproj_cache[1]
        errs = reprojection_errors(s, s.graph.store.proj.ids())
        errs = errs[np.isfinite(errs)]
        value = float(np.mean(errs)) if len(errs) else float('nan')
        s.reproj_cache = (key, value)
        return value

    def status(self) -> Dict[str, object]:
        """Return counts and state for the MapperStatus message."""
        s = self.state
        states = [i.state for i in s.by_idx]
        n_deferred = s.graph.num_deferred_poses()
        if not s.initialized:
            state = 'waiting_for_init'
        elif s.geo:
            state = 'mapping_geo'
        else:
            state = 'mapping_aligned' if s.alignment is not None else 'mapping_local'
        n_loc = states.count(LOCALIZED)
        message = f'{s.num_pieces} map pieces, {n_loc} revisits localized'
        if n_deferred:
            message += f', {n_deferred} images refined locally, waiting for the next global ' \
                'update'
        return {'received': len(s.by_idx), 'registered': states.count(REGISTERED),
                'prior_only': states.count(PRIOR_ONLY), 'localized': n_loc,
                'rejected': s.num_rejected, 'waiting': states.count(WAITING),
                'landmarks': len(s.obs), 'mean_reprojection_px': self.mean_reprojection_px(),
                'last_update_s': self.last_update_s, 'state': state,
                'gtsam_failures': s.graph.num_failures, 'pieces': s.num_pieces,
                'merged_landmarks': s.num_merged, 'global_updates': s.graph.num_flushes,
                'global_updates_behind_input': s.num_post_updates_left_out,
                'batch_updates': s.graph.num_batch_updates,
                'priors_overruled': sum(i.prior_outlier for i in s.by_idx),
                'gps_outliers': sum(i.gps_outlier for i in s.by_idx),
                'deferred_images': n_deferred, 'settled': not self.has_idle_work(),
                'errors': self.num_errors,
                'last_error': self.last_error, 'message': message,
                'phase_totals_s': dict(self.phase_totals_s)}

    def observations(self) -> Dict[Hashable, ImageObservation]:
        """Return every image received so far: image id -> its observation."""
        return {i: img.obs for i, img in self.state.images.items()}

    def revision(self) -> tuple:
        """Return a cheap value that differs whenever the map or its inputs may have changed.

        It changes with each step, image, pending prior or pending match (a prior replaced or
        matches added between two steps show at the next step).
        """
        s = self.state
        return (s.steps, len(s.by_idx), len(self.pending_priors), len(self.pending_matches),
                len(s.tracks.pairs), s.graph.num_flushes, s.graph.num_rebuilds)

    def save(self, directory, extra: Optional[Dict[str, object]] = None) -> None:
        """Save atomically as a COLMAP model plus what rebuilds the graph (see persistence).

        ``extra`` (JSON-able) is saved with it; :func:`persistence.load_extra` reads it back.
        """
        persistence.save(self.state, self.pending_priors, self.pending_matches,
                         self.poses(with_covariance=False), self.landmarks(), directory, extra)

    @staticmethod
    def load(directory, config: Optional[MapperConfig] = None) -> 'Mapper':
        """Load a map saved by :meth:`save`; mapping can continue.

        Raises persistence.MapFormatError, naming the file, for a missing or corrupt map.
        """
        saved = persistence.read(directory, config)
        m = Mapper(saved.config)
        m.pending_priors, m.pending_matches = persistence.restore(m.state, saved)
        return m
