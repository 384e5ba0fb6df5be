"""The online incremental mapper (CVD-SfM Sec. III-C on iSAM2), free of ROS.

Feed it images (keypoints), cross-view priors and verified two-view matches in any order, call
:meth:`Mapper.step` whenever convenient. With priors as factors (the full system) the map is in
the geo (ENU) frame from the first pair on; without them (Variant A) a gauge-fixed local map is
built and mapped to the geo frame by a Sim(3) fitted to the priors/GPS once enough are known.

Per registration: next-best-view over waiting images (score = sum_j w_j visible_j - lambda Unc,
Unc = trace of the PnP position covariance), PnP + LO-RANSAC (pycolmap), checks (inliers, prior
Mahalanobis), DLT triangulation of new union-find tracks (refined jointly by iSAM2), Huber
reprojection factors, the paper's weighted x/y/yaw, relative-yaw and relative-motion priors,
weak kind-specific tilt/height priors, and a drop of observations beyond ``max_reproj_px``.

Also: further map pieces in the geo frame for images the map cannot take, merging of duplicate
landmarks where pieces meet, focal refinement for cameras without CameraInfo (batch LM with a
focal variable per camera) and, by default, deferred global updates: a registered image is
refined with the map held (bounded work, a covariance given the map) and iSAM2 takes the new
images' factors in one update once they reach ``global_update_fraction`` of its images, or at
an idle step (see :mod:`cvdsfm_ros.core.mapping.graph`).

Not done: landmarks are only re-checked when a pose that sees them is added.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Dict, Hashable, List, Optional, Set, Tuple

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.adapters import pycolmap_adapter as pc
from cvdsfm_ros.core.mapping import prior_only as po
from cvdsfm_ros.core.mapping import priors as pr
from cvdsfm_ros.core.mapping import revisits as rv
from cvdsfm_ros.core.mapping.config import MapperConfig
from cvdsfm_ros.core.mapping.graph import FactorBuilder, FactorSpec, Graph
from cvdsfm_ros.core.mapping.tracks import (Tracks, feat, max_ray_angle_deg, project,
                                            projection_matrix, triangulate)
from cvdsfm_ros.core.terrain import DemRaster, TerrainModel
from cvdsfm_ros.core.types import AERIAL, KINDS, Intrinsics

LOG = logging.getLogger(__name__)

WAITING, REGISTERED, PRIOR_ONLY = 'waiting', 'registered', 'prior_only'
LOCALIZED = rv.LOCALIZED  # a revisit: posed against the map without joining it

# z sigma of the weak prior of an image whose own GPS altitude is the only height known: its
# GPS factor sets z alone (the weak prior keeps roll and pitch)
_FREE_Z_SIGMA_M = 1e4


@dataclass
class ImageObservation:
    """An image's keypoints (original pixels) and camera."""

    image_id: Hashable
    vehicle: str
    kind: str
    stamp_ns: int
    intrinsics: Optional[Intrinsics]
    width_px: int
    height_px: int
    keypoints: np.ndarray
    altitude_agl_m: Optional[float] = None  # a drone's height above the ground under it
    # The camera's pitch below the horizon on its (level) vehicle, from its mount; None: the
    # kind's nominal pitch of the config. Sets the weak tilt prior and initial orientations.
    pitch_down_deg: Optional[float] = None


@dataclass
class PriorObservation:
    """Cross-view prior (x, y, yaw in the map frame, covariance of those) and optional GPS."""

    image_id: Hashable
    x_m: float
    y_m: float
    yaw_rad: float
    covariance: np.ndarray
    confidence: float = 1.0
    gps_enu_m: Optional[np.ndarray] = None
    gps_sigma_m: Optional[np.ndarray] = None


@dataclass
class PoseResult:
    """A pose estimate: T_map_cam, ROS-order 6x6 covariance in the map frame, mode."""

    T_map_cam: np.ndarray
    cov6: Optional[np.ndarray]
    mode: str
    num_observations: int


@dataclass
class StepResult:
    """What one :meth:`Mapper.step` changed."""

    changed: Dict[Hashable, PoseResult] = field(default_factory=dict)
    registered: List[Hashable] = field(default_factory=list)
    prior_only: List[Hashable] = field(default_factory=list)
    localized: List[Hashable] = field(default_factory=list)
    rejected: List[Hashable] = field(default_factory=list)
    duration_s: float = 0.0


@dataclass
class _Img:
    idx: int
    obs: ImageObservation
    cam_id: int
    prior: Optional[PriorObservation] = None
    state: str = WAITING
    slot: Optional[int] = None
    n_map_matches: int = 0
    steps_waited: int = 0
    failed_at: int = 0  # correspondences at the last failed PnP
    failed_reg: int = 0  # registrations in the map at the last failure
    prior_outlier: bool = False  # x/y/yaw prior overruled by a strongly supported PnP pose
    anchor: Optional[int] = None  # LOCALIZED: the registered image it revisits,
    T_rel: Optional[np.ndarray] = None  # noqa: N815 - its pose in the anchor's frame
    cov_rel: Optional[np.ndarray] = None  # and the PnP covariance of that (body frame)
    T_fixed: Optional[np.ndarray] = None  # noqa: N815 - PRIOR_ONLY (geo): solved alone
    cov_fixed: Optional[np.ndarray] = None  # its body-frame marginal


class Mapper:
    """Incremental SfM with cross-view priors on GTSAM iSAM2 (see the module docstring)."""

    def __init__(self, config: Optional[MapperConfig] = None,
                 dem: Optional[DemRaster] = None) -> None:
        """Create an empty map; terrain heights from ``dem`` first, where it covers."""
        self.cfg = config or MapperConfig()
        c = self.cfg
        self.terrain = TerrainModel(c.ground_height_m, 0.0, dem, c.terrain_radius_m,
                                    c.terrain_floor_sigma_m)
        self.builder = FactorBuilder(c.pixel_sigma_px, c.huber_k)
        self.graph = Graph(self.builder, c.relinearize_threshold, c.relinearize_skip,
                           c.max_rebuilds_per_step, c.post_updates,
                           c.landmark_relinearize_threshold_m or None,
                           c.far_relinearize_factor, c.far_relinearize_translation_m,
                           c.relinearize_translation_m or None)
        self.graph.pose_last = c.landmarks_before_poses
        self.graph.defer = c.global_update_fraction > 0
        self.graph.dense_marginals_max_poses = c.joint_marginals_max_poses if self.graph.defer \
            else 0
        self.tracks = Tracks()
        self.images: Dict[Hashable, _Img] = {}
        self.by_idx: List[_Img] = []
        self.cameras: Dict[str, Tuple[int, np.ndarray, int, int]] = {}
        self.calibrated: Dict[str, bool] = {}  # K from CameraInfo (else f_init, refined)
        self._pending_K: Dict[str, np.ndarray] = {}  # noqa: N815 - applied at the next step
        self._focal_next: Dict[str, int] = {}  # registered images at the next refinement
        self._lm_table: Dict[int, Dict[int, int]] = {}  # lm -> {img idx: kp}
        self.pending_priors: Dict[Hashable, PriorObservation] = {}
        self.pending_matches: List[Tuple[Hashable, Hashable, np.ndarray]] = []
        self.initialized = False
        self.num_pieces = 0  # initial pairs the map grew from (several in the geo frame)
        self._init_tried: Dict[Tuple[int, int], int] = {}  # pair -> matches when it failed
        self.geo = c.use_prior_factors
        self.alignment: Optional[Tuple[float, np.ndarray, np.ndarray]] = None
        self.next_slot = 0
        self.next_lm = 0
        self.num_rejected = 0
        self.num_merged = 0  # duplicate landmarks merged into another
        self.num_registrations = 0
        # localized / prior-only images whose keypoint tables are kept (ordered sets, oldest
        # first; see revisits and prior_only)
        self._loc_data: 'OrderedDict[int, None]' = OrderedDict()
        self._prior_only_data: 'OrderedDict[int, None]' = OrderedDict()
        self.last_update_s = 0.0
        self._reported: Dict[Hashable, np.ndarray] = {}
        # pose key -> body-frame marginal, recomputed a few per step: first the stale ones
        # (touched by factors since), then the oldest; idle steps drop them all
        self._cov_cache: Dict[int, Optional[np.ndarray]] = {}
        self._cov_stale: Dict[int, None] = {}  # ordered set
        self._rebuilds_seen = 0
        self._rebuilds_synced = 0
        self._steps = 0
        # Unexpected exceptions of step(), per kind (type and where): never on clean data.
        self.errors: Dict[str, int] = {}
        self.last_error = ''
        self._merge_after_flush: List[int] = []  # images registered since the last flush
        self._reproj_cache: Optional[Tuple[tuple, float]] = None

    # ------------------------------------------------------------------ inputs
    def add_image(self, o: ImageObservation) -> bool:
        """Add an image; returns False (and logs why) when it cannot be used."""
        kps = np.asarray(o.keypoints, dtype=float).reshape(-1, 2) if o.keypoints is not None \
            else np.zeros((0, 2))
        if o.image_id in self.images:
            LOG.warning('image %s added twice; ignored', o.image_id)
            return False
        if o.kind not in KINDS or o.width_px <= 0 or o.height_px <= 0:
            LOG.warning('image %s: bad kind %r or size %sx%s; ignored', o.image_id, o.kind,
                        o.width_px, o.height_px)
            return False
        o.keypoints = kps
        cam_id = self._camera_for(o)
        img = _Img(len(self.by_idx), o, cam_id)
        self.images[o.image_id] = img
        self.by_idx.append(img)
        self.tracks.add_image(img.idx, len(kps))
        if o.image_id in self.pending_priors:
            img.prior = self.pending_priors.pop(o.image_id)
            self._terrain_sample(img)
        self._flush_matches()
        return True

    def _terrain_sample(self, img: _Img) -> None:
        """Add a terrain height sample from the image's GPS altitude (ground camera or AGL)."""
        p, c = img.prior, self.cfg
        if p is None or p.gps_enu_m is None or p.gps_sigma_m is None:
            return
        g = np.asarray(p.gps_enu_m, float).reshape(-1)
        if len(g) < 3:
            return
        s_v = float(np.broadcast_to(np.asarray(p.gps_sigma_m, float), (3,))[2])
        if img.obs.kind == AERIAL:
            if img.obs.altitude_agl_m is None:
                return
            z, s = g[2] - float(img.obs.altitude_agl_m), np.hypot(s_v, c.aerial_agl_sigma_m)
        else:
            z, s = g[2] - c.ground_camera_height_m, np.hypot(s_v, c.terrain_floor_sigma_m)
        self.terrain.add_sample(img.obs.image_id, g[:2], z, s)

    def _camera_for(self, o: ImageObservation) -> int:
        """Return the vehicle's camera id; its first calibration (CameraInfo) replaces f_init."""
        if o.vehicle not in self.cameras:
            intr = o.intrinsics or Intrinsics.default_for(o.width_px, o.height_px)
            cam_id = len(self.cameras) + 1
            self.cameras[o.vehicle] = (cam_id, intr.K, o.width_px, o.height_px)
            self.builder.set_camera(cam_id, intr.K)
            self.calibrated[o.vehicle] = o.intrinsics is not None
        elif o.intrinsics is not None and not self.calibrated[o.vehicle]:
            self.calibrated[o.vehicle] = True
            if not np.allclose(o.intrinsics.K, self.cameras[o.vehicle][1]):
                self._pending_K[o.vehicle] = o.intrinsics.K
        return self.cameras[o.vehicle][0]

    def set_camera_matrix(self, vehicle: str, K: np.ndarray) -> None:  # noqa: N803
        """Use a new camera matrix for a vehicle; factors are rebuilt with it if any exist."""
        cam_id = self._use_K(vehicle, K)
        if any(s.kind == 'proj' and s.data['cam'] == cam_id for s in self.graph.specs.values()):
            self.graph.rebuild()
            self._sync_if_rebuilt()

    def _use_K(self, vehicle: str, K: np.ndarray) -> int:  # noqa: N802, N803
        """Record a vehicle's camera matrix for new factors (existing ones keep theirs)."""
        cam_id, _, w, h = self.cameras[vehicle]
        self.cameras[vehicle] = (cam_id, np.asarray(K, float), w, h)
        self.builder.set_camera(cam_id, np.asarray(K, float))
        return cam_id

    def _apply_pending_cameras(self) -> None:
        for vehicle, K in list(self._pending_K.items()):  # noqa: N806
            del self._pending_K[vehicle]
            LOG.info('camera of %s: fx %.1f -> %.1f px', vehicle, self.cameras[vehicle][1][0, 0],
                     K[0, 0])
            self.set_camera_matrix(vehicle, K)

    def _refine_focals(self) -> None:
        """Re-estimate the focal of cameras without CameraInfo once they have enough images.

        A batch adjustment over the whole graph with one focal variable per such camera (the
        geo priors on the camera positions make it observable; PnP against the map alone is
        not: the map absorbs a wrong focal). Runs when a camera's registered images reach
        ``focal_first_at_images``, then at each doubling; a change beyond
        ``focal_update_ratio`` rebuilds the factors with the new focal.
        """
        c = self.cfg
        if not c.refine_focal or all(self.calibrated.values()):
            return
        counts: Dict[str, int] = {}
        for img in self.by_idx:
            if img.state == REGISTERED:
                counts[img.obs.vehicle] = counts.get(img.obs.vehicle, 0) + 1
        due = [v for v, ok in self.calibrated.items() if not ok and
               counts.get(v, 0) >= self._focal_next.get(v, c.focal_first_at_images)]
        if not due:
            return
        for v in due:
            self._focal_next[v] = 2 * counts[v]
        out = self.graph.refine_focals({self.cameras[v][0]: self.cameras[v][1] for v in due},
                                       c.batch_max_iterations)
        if out is None:
            return
        focals, solution = out
        changed = False
        for v in due:
            cam_id, K, _, _ = self.cameras[v]  # noqa: N806
            f_new = focals.get(cam_id)
            if f_new is None or not np.isfinite(f_new) or f_new <= 0 or \
                    abs(f_new / (0.5 * (K[0, 0] + K[1, 1])) - 1.0) <= c.focal_update_ratio:
                continue
            LOG.info('camera of %s: focal %.1f -> %.1f px (batch adjustment)', v, K[0, 0], f_new)
            K = K.copy()  # noqa: N806
            K[0, 0] = K[1, 1] = f_new
            self._use_K(v, K)
            changed = True
        if changed:  # factors again, from the solution that goes with the new focals
            self.graph.rebuild(solution)
            self._sync_if_rebuilt()

    def add_prior(self, p: PriorObservation) -> bool:
        """Add (or replace) the prior of an image; the image may arrive later."""
        cov = np.asarray(p.covariance, dtype=float)
        if cov.shape != (3, 3) or not np.all(np.isfinite(cov)) or \
                np.any(np.linalg.eigvalsh(0.5 * (cov + cov.T)) <= 0) or \
                not np.all(np.isfinite([p.x_m, p.y_m, p.yaw_rad])):
            LOG.warning('prior of %s: bad values or covariance; ignored', p.image_id)
            return False
        if p.confidence < self.cfg.min_prior_confidence:
            LOG.info('prior of %s: confidence %.2f too low; ignored', p.image_id, p.confidence)
            return False
        p.covariance = 0.5 * (cov + cov.T)
        img = self.images.get(p.image_id)
        if img is None:
            self.pending_priors[p.image_id] = p
            return True
        had = img.prior is not None
        img.prior = p
        self._terrain_sample(img)
        if self.geo and img.state == PRIOR_ONLY and img.slot is None:
            po.place(self, img)  # placed again from the new prior
        elif self.geo and img.slot is not None and not had:
            self._add_prior_factors(img, self._pose_key(img), [])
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
        return True

    def _flush_matches(self) -> None:
        keep = []
        for a, b, idx in self.pending_matches:
            ia, ib = self.images.get(a), self.images.get(b)
            if ia is None or ib is None:
                keep.append((a, b, idx))
                continue
            ok = (idx[:, 0] >= 0) & (idx[:, 0] < len(ia.obs.keypoints)) & \
                (idx[:, 1] >= 0) & (idx[:, 1] < len(ib.obs.keypoints))
            if len(idx[ok]):
                self.tracks.add_matches(ia.idx, ib.idx, idx[ok])
        self.pending_matches = keep

    # ------------------------------------------------------------------ helpers
    def _K(self, img: _Img) -> np.ndarray:  # noqa: N802
        return self.cameras[img.obs.vehicle][1]

    def _pose_key(self, img: _Img) -> int:
        return ga.pose_key(img.slot)

    def _new_slot(self, img: _Img) -> int:
        img.slot = self.next_slot
        self.next_slot += 1
        return ga.pose_key(img.slot)

    def _kind_nominal(self, img: _Img, xy=None) -> Tuple[float, float, float, float]:
        """(pitch_down_rad, tilt_sigma_rad, z_m, z_sigma_m) of the image's camera kind.

        z is the terrain height under the camera (``xy``, else its prior's position; see
        :class:`~cvdsfm_ros.core.terrain.TerrainModel`, the image's own GPS left out) plus the
        camera's height above it: a ground camera's mounting height, a drone's AGL altitude or
        the nominal flight height. An image whose own GPS altitude is all that is known of
        heights gets a free z here (its GPS factor sets it).
        """
        c, p = self.cfg, img.prior
        if xy is None and p is not None:
            xy = (p.x_m, p.y_m)
        own_z = p is not None and p.gps_enu_m is not None and p.gps_sigma_m is not None \
            and np.asarray(p.gps_enu_m).size >= 3
        if xy is None:
            terrain = None if own_z else self.terrain.default
        else:
            terrain = self.terrain.height(xy, exclude=img.obs.image_id, use_default=not own_z)
        if img.obs.kind == AERIAL:
            pitch, tilt = np.radians(c.aerial_pitch_deg), np.radians(c.aerial_tilt_sigma_deg)
            if img.obs.altitude_agl_m is not None:
                above, s_above = float(img.obs.altitude_agl_m), c.aerial_agl_sigma_m
            else:
                above, s_above = c.aerial_altitude_m, c.aerial_z_sigma_m
        else:
            pitch, tilt = np.radians(c.ground_pitch_deg), np.radians(c.ground_tilt_sigma_deg)
            above, s_above = c.ground_camera_height_m, c.ground_z_sigma_m
        if img.obs.pitch_down_deg is not None:
            pitch = np.radians(float(img.obs.pitch_down_deg))
        if terrain is None:
            return pitch, tilt, float(np.asarray(p.gps_enu_m, float)[2]), _FREE_Z_SIGMA_M
        return pitch, tilt, terrain.height_m + above, float(np.hypot(s_above, terrain.sigma_m))

    def _prior_pose(self, img: _Img) -> np.ndarray:
        p = img.prior
        pitch, _, z, _ = self._kind_nominal(img)
        T = np.eye(4)
        T[:3, :3] = pr.nominal_rotation(p.yaw_rad, pitch)
        T[:3, 3] = [p.x_m, p.y_m, z]
        if p.gps_enu_m is not None:
            T[2, 3] = float(np.asarray(p.gps_enu_m)[2])
        return T

    def _current_T(self, img: _Img) -> np.ndarray:
        return self.graph.pose(self._pose_key(img))

    def _registered(self) -> List[_Img]:
        return [i for i in self.by_idx if i.state == REGISTERED]

    def _weak_specs(self, img: _Img, key: int, xy=None) -> List[FactorSpec]:
        """Kind-specific weak roll/pitch and height prior (geo frame only)."""
        pitch, tilt_sigma, z, z_sigma = self._kind_nominal(img, xy)
        g = pr.gravity_in_camera(pitch)
        return [FactorSpec('tilt_z', (key,), {'g': g.tolist(), 'z': z, 'tilt_sigma': tilt_sigma,
                                              'z_sigma': z_sigma})]

    def _add_prior_factors(self, img: _Img, key: int, neighbors: List[_Img],
                           apply: bool = True) -> List[FactorSpec]:
        """x/y/yaw prior (weighted), GPS, relative yaw and motion to prior-holding neighbours."""
        c, p = self.cfg, img.prior
        specs: List[FactorSpec] = []
        if p is None:
            return specs
        w = pr.prior_weight(c.alpha, img.n_map_matches)
        if c.lambda_t > 0 and not img.prior_outlier:
            cov = p.covariance / (c.lambda_t * w)
            specs.append(FactorSpec('xy_yaw', (key,), {'x': p.x_m, 'y': p.y_m, 'yaw': p.yaw_rad,
                                                       'cov': cov.tolist()}))
        if p.gps_enu_m is not None and p.gps_sigma_m is not None:
            sig = np.broadcast_to(np.asarray(p.gps_sigma_m, dtype=float), (3,))
            specs.append(FactorSpec('trans_prior', (key,),
                                    {'xyz': np.asarray(p.gps_enu_m, float).tolist(),
                                     'sigmas': sig.tolist()}))
        for nb in neighbors:
            q = nb.prior
            if q is None or nb.slot is None or img.prior_outlier or nb.prior_outlier:
                continue
            n_ij = self.tracks.num_matches(img.idx, nb.idx)
            wij = pr.prior_weight(c.beta, n_ij)
            nkey = self._pose_key(nb)
            if c.lambda_R > 0:
                sig = np.sqrt((p.covariance[2, 2] + q.covariance[2, 2]) / (c.lambda_R * wij))
                specs.append(FactorSpec('rel_yaw', (nkey, key),
                                        {'dyaw': pr.wrap(p.yaw_rad - q.yaw_rad),
                                         'sigma': float(sig)}))
            if c.lambda_m > 0:
                cov2 = (p.covariance[:2, :2] + q.covariance[:2, :2]) / c.lambda_m
                specs.append(FactorSpec('rel_xy', (key, nkey),
                                        {'dxy': [p.x_m - q.x_m, p.y_m - q.y_m],
                                         'cov': cov2.tolist()}))
        if apply:
            self.graph.update(specs, {})
        return specs

    # ------------------------------------------------------------------ step
    def step(self) -> StepResult:
        """Register what can be registered, place prior-only images, optimize."""
        t0 = time.perf_counter()
        res = StepResult()
        self._steps += 1
        try:
            self._step(res)
        except Exception as e:  # noqa: BLE001 - the mapper must survive any data
            self._record_error(e)
        res.duration_s = time.perf_counter() - t0
        self.last_update_s = res.duration_s
        res.changed = self._changed_poses()
        return res

    def _record_error(self, error: BaseException) -> None:
        """Count an unexpected step error; log its traceback the first time of its kind."""
        import traceback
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
        """Return how many step() calls ended in an unexpected exception."""
        return int(sum(self.errors.values()))

    def _step(self, res: StepResult) -> None:
        c = self.cfg
        self._sync_if_rebuilt()
        self._apply_pending_cameras()
        if not self.initialized:
            self._try_initialize(res)
        if self.initialized:
            self._register_all(res)
            if self.geo and c.seed_new_maps and self._try_initialize(res):
                self._register_all(res)
        self._place_prior_only(res)
        idle = not (res.registered or res.prior_only)
        if not idle:
            if self._global_update_due():
                self._flush()
            self.graph.iterate(c.extra_updates)
        else:  # idle time: flush, relinearize the held variables, refresh the marginals
            self._flush()
            self.graph.settle(c.post_updates + 1)
        self._sync_if_rebuilt()
        self._expire_covariances(idle)
        if c.batch_every_n_images and res.registered and \
                self.num_registrations // c.batch_every_n_images != \
                (self.num_registrations - len(res.registered)) // c.batch_every_n_images:
            self.graph.batch_refine(c.batch_max_iterations)
            self._sync_if_rebuilt()
        if res.registered and self.geo:
            self._refine_focals()
        if not self.geo:
            self._update_alignment()

    def has_idle_work(self) -> bool:
        """Whether a step without new input would do something (flush, relinearize)."""
        return self.graph.has_idle_work()

    def _global_update_due(self) -> bool:
        """Deferred mode: whether the poses waiting for iSAM2 reach the set fraction."""
        if not self.graph.defer:
            return False
        n_new = self.graph.num_deferred_poses()
        n_map = sum(1 for i in self.by_idx if i.slot is not None) - n_new
        return n_new > 0 and n_new >= self.cfg.global_update_fraction * n_map

    def _flush(self) -> None:
        """Hand the deferred factors to iSAM2 (their poses get iSAM2 marginals from now on)."""
        self._forget_local_covariances()
        flushed = self.graph.flush(self.cfg.global_update_post_updates)
        self._sync_if_rebuilt()
        if flushed:
            self._filter_all_landmarks()
            # the map moved: images that failed against the old one get another try, and
            # landmarks that only now reproject together (e.g. two pieces) can merge
            for img in self.by_idx:
                if img.state != REGISTERED:
                    img.failed_at = img.failed_reg = 0
            reg = {i.idx: i for i in self._registered()}
            for idx in self._merge_after_flush:
                if idx in reg:
                    self._merge_duplicates(reg[idx], reg)
        self._merge_after_flush = []

    def _forget_local_covariances(self) -> None:
        for k in [k for k in self._cov_cache if self.graph.is_deferred(k)]:
            del self._cov_cache[k]

    def _register_all(self, res: StepResult) -> None:
        """Register images one by one; a global update falls due between two of them.

        Flushing as soon as it is due (not at the end of the step) lets the next PnP see the
        optimized map: in a small map (under 1 / global_update_fraction images) every
        registration is followed by one, as with iSAM2 updated after every image.
        """
        for _ in range(self.cfg.max_registrations_per_step - len(res.registered)):
            if not self._register_next(res):
                break
            if self._global_update_due():
                self._flush()

    def _mark_stale_covariances(self) -> None:
        """Mark the marginals of poses that factors touched as stale (drop all on a rebuild)."""
        g = self.graph
        if g.num_rebuilds != self._rebuilds_seen:
            self._rebuilds_seen = g.num_rebuilds
            self._cov_cache.clear()
            self._cov_stale.clear()
        for k in g.touched:
            if k in self._cov_cache:
                self._cov_stale[k] = None
        g.touched.clear()

    def _expire_covariances(self, idle: bool) -> None:
        """Per step: drop a few stale (then old) marginals, more when idle (bounded work).

        A dropped marginal is recomputed when its pose is next asked for; an idle step
        (which relinearized everything held) marks every cached marginal stale.
        """
        self._mark_stale_covariances()
        c = self.cfg
        if idle:
            for k in self._cov_cache:
                self._cov_stale[k] = None
        for _ in range(c.covariance_refresh_idle if idle else c.covariance_refresh_per_step):
            if self._cov_stale:
                k = next(iter(self._cov_stale))
                del self._cov_stale[k]
            elif self._cov_cache:
                k = next(iter(self._cov_cache))
            else:
                break
            self._cov_cache.pop(k, None)

    # ------------------------------------------------------------------ initialization
    def _init_candidates(self) -> List[Tuple[int, _Img, _Img]]:
        c = self.cfg
        out = []
        for (a, b), m in self.tracks.pairs.items():
            ia, ib = self.by_idx[a], self.by_idx[b]
            if len(m) < c.init_min_inliers or REGISTERED in (ia.state, ib.state) or \
                    len(m) <= self._init_tried.get((a, b), -1):
                continue
            if self.geo:
                if ia.prior is None or ib.prior is None:
                    continue
                # The priors set the pair's scale: their baseline must stand out of their noise.
                pa, pb = ia.prior, ib.prior
                sigma = np.sqrt((np.trace(pa.covariance[:2, :2]) +
                                 np.trace(pb.covariance[:2, :2])) / 2.0)
                if np.hypot(pb.x_m - pa.x_m, pb.y_m - pa.y_m) < c.init_min_baseline_sigmas * sigma:
                    continue
            out.append((len(m), ia, ib))
        out.sort(key=lambda x: (-x[0], x[1].idx, x[2].idx))
        return out[:c.init_max_pairs]

    def _try_initialize(self, res: StepResult) -> bool:
        """Start the map (or, in the geo frame, another piece of it) from the best pair.

        A pair that failed is tried again only once it has more matches.
        """
        c = self.cfg
        reg = {i.idx: i for i in self._registered()} if self.initialized else {}
        for _, ia, ib in self._init_candidates():
            if REGISTERED in (ia.state, ib.state):  # joined by an earlier pair of this call
                continue
            # another piece only from images the map cannot take (too few 2D-3D matches)
            # and with a height reference (a ground camera or a GPS altitude): a drone-only
            # piece without one could sit anywhere in z
            if reg and (any(len(self._correspondences(i, reg)[0]) >= c.min_correspondences
                            for i in (ia, ib)) or
                        not any(i.obs.kind != AERIAL or i.prior.gps_enu_m is not None
                                for i in (ia, ib))):
                continue
            m = self.tracks.matches(ia.idx, ib.idx)
            self._init_tried[(ia.idx, ib.idx)] = len(m)
            uva, uvb = ia.obs.keypoints[m[:, 0]], ib.obs.keypoints[m[:, 1]]
            cama = pc.camera(ia.cam_id, self._K(ia), ia.obs.width_px, ia.obs.height_px)
            camb = pc.camera(ib.cam_id, self._K(ib), ib.obs.width_px, ib.obs.height_px)
            rel = pc.relative_pose(uva, uvb, cama, camb, c.essential_max_error_px, c.seed)
            if rel is None or rel[1].sum() < c.init_min_inliers:
                continue
            T_b_a, inl = rel
            T_map_a, T_map_b = self._place_pair(ia, ib, T_b_a)
            if self.geo and not self._seed_agrees(ib, T_map_b):
                continue
            if self._init_with(ia, ib, T_map_a, T_map_b, m[inl], res):
                return True
        return False

    def _seed_agrees(self, img: _Img, T: np.ndarray) -> bool:  # noqa: N803
        """Whether the second pose of an initial pair agrees with that image's own prior."""
        p = img.prior
        e, _ = pr.xy_yaw_error(T, p.x_m, p.y_m, p.yaw_rad)
        d2 = float(e @ np.linalg.solve(p.covariance, e))
        if d2 <= self.cfg.max_prior_mahalanobis_sq:
            return True
        LOG.info('initial pair with %s: pose disagrees with its prior (d^2 = %.1f)',
                 img.obs.image_id, d2)
        return False

    def _place_pair(self, ia: _Img, ib: _Img, T_b_a: np.ndarray):  # noqa: N803
        """Poses of the initial pair: geo frame from both priors, else a local frame."""
        R_ba, t_ba = T_b_a[:3, :3], T_b_a[:3, 3]
        C_b_in_a = -R_ba.T @ t_ba  # unit baseline
        pitch_a, _, z_a, _ = self._kind_nominal(ia)
        if not self.geo:
            yaw = ia.prior.yaw_rad if ia.prior is not None else 0.0
            Ra, Ca, s = pr.nominal_rotation(yaw, pitch_a), np.zeros(3), 1.0
        else:
            pa, pb = ia.prior, ib.prior
            Ra = pr.nominal_rotation(pa.yaw_rad, pitch_a)
            Ca = self._prior_pose(ia)[:3, 3]
            d = Ra @ C_b_in_a
            dxy = np.array([pb.x_m - pa.x_m, pb.y_m - pa.y_m])
            n_d, n_p = np.linalg.norm(d[:2]), np.linalg.norm(dxy)
            if n_d > 0.3 and n_p > 1e-3:
                s = n_p / n_d
                # rotate about z towards the prior baseline, weighted by the yaw and
                # baseline-direction variances
                delta = pr.wrap(np.arctan2(dxy[1], dxy[0]) - np.arctan2(d[1], d[0]))
                var_dir = (np.trace(pa.covariance[:2, :2]) + np.trace(pb.covariance[:2, :2])) \
                    / (2 * n_p ** 2)
                var_yaw = pa.covariance[2, 2]
                delta *= var_yaw / (var_yaw + var_dir)
                cz, sz = np.cos(delta), np.sin(delta)
                Ra = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]]) @ Ra
            else:
                zb = self._prior_pose(ib)[2, 3]
                s = max(np.linalg.norm(np.r_[dxy, zb - Ca[2]]), 1e-3)
        T_map_a = np.eye(4)
        T_map_a[:3, :3], T_map_a[:3, 3] = Ra, Ca
        T_map_b = np.eye(4)
        T_map_b[:3, :3] = Ra @ R_ba.T
        T_map_b[:3, 3] = Ca + s * Ra @ C_b_in_a
        return T_map_a, T_map_b

    def _init_with(self, ia, ib, T_map_a, T_map_b, m, res) -> bool:  # noqa: N803
        c = self.cfg
        Pa = projection_matrix(self._K(ia), T_map_a)
        Pb = projection_matrix(self._K(ib), T_map_b)
        centers = np.stack([T_map_a[:3, 3], T_map_b[:3, 3]])
        pts = []
        for qa, qb in m:
            uv = np.stack([ia.obs.keypoints[qa], ib.obs.keypoints[qb]])
            X = self._check_point(np.stack([Pa, Pb]), uv, centers)
            if X is not None:
                pts.append((qa, qb, X))
        if len(pts) < c.init_min_inliers:
            LOG.info('initial pair %s-%s: %d good points only', ia.obs.image_id,
                     ib.obs.image_id, len(pts))
            return False
        ka, kb = self._new_slot(ia), self._new_slot(ib)
        specs, vals = [], {ka: ga.pose3(T_map_a), kb: ga.pose3(T_map_b)}
        for qa, qb, X in pts:
            lm = self._new_landmark(vals, X, specs)
            specs += self._observe(lm, ia, qa, ka) + self._observe(lm, ib, qb, kb)
        ia.n_map_matches = ib.n_map_matches = len(pts)
        if self.geo:
            specs += self._weak_specs(ia, ka, T_map_a[:2, 3]) + \
                self._weak_specs(ib, kb, T_map_b[:2, 3])
            specs += self._add_prior_factors(ia, ka, [], apply=False)
            ib.state = REGISTERED  # so that the relative terms see a
            ia.state = REGISTERED
            specs += self._add_prior_factors(ib, kb, [ia], apply=False)
        else:
            sig = c.gauge_sigma
            specs.append(FactorSpec('pose_prior', (ka,), {'T': T_map_a.tolist(),
                                                          'sigmas': [sig] * 6}))
            specs.append(FactorSpec('trans_prior', (kb,), {'xyz': T_map_b[:3, 3].tolist(),
                                                           'sigmas': [sig] * 3}))
        ok = self._commit(specs, vals)
        if self.graph.defer:  # a new piece: straight into iSAM2
            self._flush()
        if not (self.graph.has(ka) and self.graph.has(kb)) or not ok:
            LOG.warning('initial pair %s-%s rejected by the optimizer', ia.obs.image_id,
                        ib.obs.image_id)
            for img in (ia, ib):
                img.state, img.slot = WAITING, None
            return False
        for img in (ia, ib):
            img.state = REGISTERED
            res.registered.append(img.obs.image_id)
        self.num_registrations += 2
        self.initialized = True
        self.num_pieces += 1
        LOG.info('initialized from %s-%s with %d landmarks (%s frame)', ia.obs.image_id,
                 ib.obs.image_id, len(pts), 'geo' if self.geo else 'local')
        return True

    # ------------------------------------------------------------------ landmarks
    def _new_landmark(self, vals: dict, X: np.ndarray, specs: List[FactorSpec]) -> int:
        """Create a landmark at X with a very weak prior there (see landmark_prior_sigma_m)."""
        lm = self.next_lm
        self.next_lm += 1
        self._lm_table[lm] = {}
        vals[ga.landmark_key(lm)] = np.asarray(X, dtype=float)
        if self.cfg.landmark_prior_sigma_m > 0:
            specs.append(FactorSpec('point_prior', (ga.landmark_key(lm),),
                                    {'xyz': np.asarray(X, float).tolist(),
                                     'sigma': self.cfg.landmark_prior_sigma_m}))
        return lm

    def _observe(self, lm: int, img: _Img, kp: int, pkey: int) -> List[FactorSpec]:
        """Record that img's keypoint kp sees landmark lm; returns its reprojection factor."""
        self._lm_table[lm][img.idx] = int(kp)
        self.tracks.feat_lm[img.idx][kp] = lm
        uv = img.obs.keypoints[kp]
        return [FactorSpec('proj', (pkey, ga.landmark_key(lm)),
                           {'uv': [float(uv[0]), float(uv[1])], 'cam': img.cam_id,
                            'img': img.idx, 'kp': int(kp), 'lm': int(lm)})]

    def _unobserve(self, lm: int, img_idx: int) -> None:
        kp = self._lm_table.get(lm, {}).pop(img_idx, None)
        if kp is not None and self.tracks.feat_lm[img_idx][kp] == lm:
            self.tracks.feat_lm[img_idx][kp] = -1

    def _check_point(self, Ps: np.ndarray, uv: np.ndarray, centers: np.ndarray,  # noqa: N803
                     min_angle_deg: Optional[float] = None) -> Optional[np.ndarray]:
        c = self.cfg
        X = triangulate(Ps, uv)
        if not np.all(np.isfinite(X)):
            return None
        ang = c.init_min_tri_angle_deg if min_angle_deg is None else min_angle_deg
        if max_ray_angle_deg(centers, X) < ang:
            return None
        for P, u in zip(Ps, uv):
            p, z = project(P, X[None])
            if z[0] <= 0 or np.linalg.norm(p[0] - u) > c.max_reproj_px:
                return None
        return X

    def _commit(self, specs: List[FactorSpec], vals: dict, remove=(), post: bool = True) -> bool:
        """Send factors to iSAM2 and undo the bookkeeping of the ones it dropped."""
        ids = self.graph.update(specs, vals, remove, post)
        dropped = [s for s, i in zip(specs, ids) if i is None]
        self._sync_if_rebuilt()
        if not dropped:
            return True
        for s in dropped:
            if s.kind == 'proj':
                self._unobserve(s.data['lm'], s.data['img'])
        for lm in [lm for lm in self._lm_table
                   if not self.graph.has(ga.landmark_key(lm))]:
            for i in list(self._lm_table[lm]):
                self._unobserve(lm, i)
            del self._lm_table[lm]
        return False

    def _sync_if_rebuilt(self) -> None:
        """Catch up with a rebuild (any graph call may have done one after a GTSAM error)."""
        if self.graph.num_rebuilds != self._rebuilds_synced:
            self._rebuilds_synced = self.graph.num_rebuilds
            self._sync_with_graph()

    def _sync_with_graph(self) -> None:
        """After a rebuild dropped variables: forget images and landmarks that are gone."""
        for img in self.by_idx:
            if img.slot is not None and not self.graph.has(self._pose_key(img)):
                LOG.warning('image %s lost from the graph; waiting again', img.obs.image_id)
                img.state, img.slot = WAITING, None
        kept = {(s.data['lm'], s.data['img']) for s in self.graph.specs.values()
                if s.kind == 'proj'}
        for lm in list(self._lm_table):
            if not self.graph.has(ga.landmark_key(lm)):
                for i in list(self._lm_table[lm]):
                    self._unobserve(lm, i)
                del self._lm_table[lm]
                continue
            for i in [i for i in self._lm_table[lm] if (lm, i) not in kept]:
                self._unobserve(lm, i)

    # ------------------------------------------------------------------ registration
    def _correspondences(self, img: _Img, reg: Dict[int, _Img]) -> Tuple[np.ndarray, np.ndarray]:
        """2D-3D correspondences (keypoint, landmark) of an image through its matches."""
        qs, lms = [], []
        for other in self.tracks.neighbors.get(img.idx, {}):
            if other not in reg and other not in self._loc_data:
                continue
            m = self.tracks.matches(img.idx, other)
            lm = self.tracks.feat_lm[other][m[:, 1]]
            ok = lm >= 0
            if other not in reg:  # a localized image's table: its landmarks may have gone
                ok &= np.fromiter((j in self._lm_table for j in lm), bool, len(lm))
            qs.append(m[ok, 0])
            lms.append(lm[ok])
        if not qs:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        q, lm = np.concatenate(qs), np.concatenate(lms)
        _, first = np.unique(q, return_index=True)
        q, lm = q[first], lm[first]
        _, first = np.unique(lm, return_index=True)
        return q[first], lm[first]

    def _weights(self, lms: np.ndarray) -> np.ndarray:
        cap = self.cfg.nbv_track_len_cap
        return np.array([min(len(self._lm_table[lm]), cap) / cap for lm in lms])

    def _register_next(self, res: StepResult) -> bool:
        """Next-best-view: score = sum_j w_j visible_j - lambda Unc, among PnP successes."""
        c = self.cfg
        reg = {i.idx: i for i in self._registered()}
        cands = []
        for img in self.by_idx:
            if img.state in (REGISTERED, LOCALIZED) or not any(
                    o in reg or o in self._loc_data
                    for o in self.tracks.neighbors.get(img.idx, {})):
                continue
            q, lm = self._correspondences(img, reg)
            if len(q) < c.min_correspondences or (
                    len(q) < 1.2 * img.failed_at and
                    self.num_registrations < img.failed_reg + c.retry_after_registrations):
                continue
            cands.append((float(self._weights(lm).sum()), img, q, lm))
        if not cands:
            return False
        cands.sort(key=lambda x: (-x[0], x[1].idx))
        best = None
        for _, img, q, lm in cands[:c.nbv_num_candidates]:
            r = self._pnp(img, q, lm)
            if r is None:
                img.failed_at, img.failed_reg = len(q), self.num_registrations
                continue
            T, inl, unc = r
            if not self._prior_agrees(img, T, int(inl.sum()), res):
                img.failed_at, img.failed_reg = len(q), self.num_registrations
                continue
            score = float(self._weights(lm[inl]).sum()) - c.nbv_lambda * unc
            if best is None or score > best[0]:
                best = (score, img, T, q[inl], lm[inl])
        if best is None:
            return False
        _, img, T, q, lm = best
        anchor = rv.anchor_for(self, img, T)
        if anchor is not None and img.state == WAITING:
            return rv.localize(self, img, T, q, lm, anchor, res)
        return self._register(img, T, q, lm, reg, res)

    def _pnp(self, img: _Img, q: np.ndarray, lm: np.ndarray):
        """Run PnP + RANSAC: (T_map_cam, inlier mask, Unc), None if it fails the checks."""
        c = self.cfg
        xyz = np.stack([self.graph.point(ga.landmark_key(j)) for j in lm])
        cam = pc.camera(img.cam_id, self._K(img), img.obs.width_px, img.obs.height_px)
        r = pc.absolute_pose(img.obs.keypoints[q], xyz, cam, c.pnp_max_error_px, c.seed)
        if r is None:
            return None
        inl = r['inliers']
        n = int(inl.sum())
        if n < c.min_pnp_inliers or n < c.min_pnp_inlier_ratio * len(q):
            LOG.debug('image %s: PnP %d/%d inliers', img.obs.image_id, n, len(q))
            return None
        T = np.linalg.inv(r['T_cam_world'])
        cov = r['cov6']
        unc = float(np.trace(cov[3:, 3:])) if cov is not None else 1.0 / n
        return T, inl, unc

    def _prior_agrees(self, img: _Img, T: np.ndarray, n_inliers: int,  # noqa: N803
                      res: StepResult) -> bool:
        """Gate a PnP pose by the image's prior; PnP and GPS together overrule it.

        A pose with ``trust_pnp_inliers`` inliers or more that agrees with the image's GPS
        registers, and its x/y/yaw prior (then the outlier) is left out; otherwise the
        registration is rejected. (PnP alone does not overrule: where the map itself is off,
        every prior would disagree and the map would lose its anchor.)
        """
        d2 = self._prior_d2(img, T)
        if d2 <= self.cfg.max_prior_mahalanobis_sq:
            return True
        if self.cfg.trust_pnp_inliers and n_inliers >= self.cfg.trust_pnp_inliers and \
                self._gps_agrees(img.prior, T):
            LOG.info('image %s: prior disagrees with a PnP pose of %d inliers (d^2 = %.1f); '
                     'prior left out', img.obs.image_id, n_inliers, d2)
            img.prior_outlier = True
            return True
        LOG.info('image %s: PnP pose of %d inliers disagrees with the prior (d^2 = %.1f); '
                 'rejected', img.obs.image_id, n_inliers, d2)
        self.num_rejected += 1
        res.rejected.append(img.obs.image_id)
        return False

    def _prior_d2(self, img: _Img, T: np.ndarray) -> float:  # noqa: N803
        """Squared Mahalanobis distance of a pose's x/y/yaw to the image's prior (0: none)."""
        p = img.prior
        if p is None or not self.geo:
            return 0.0
        e, _ = pr.xy_yaw_error(T, p.x_m, p.y_m, p.yaw_rad)
        return float(e @ np.linalg.solve(p.covariance, e))

    def _gps_agrees(self, p: PriorObservation, T: np.ndarray) -> bool:  # noqa: N803
        """Whether a camera position lies within the gate of the prior's GPS (if it has one)."""
        if p.gps_enu_m is None or p.gps_sigma_m is None:
            return False
        sig = np.broadcast_to(np.asarray(p.gps_sigma_m, dtype=float), (3,))[:2]
        d = (T[:2, 3] - np.asarray(p.gps_enu_m, float)[:2]) / sig
        return float(d @ d) <= self.cfg.max_prior_mahalanobis_sq

    def _register(self, img: _Img, T: np.ndarray, q: np.ndarray, lm: np.ndarray,  # noqa
                  reg: Dict[int, _Img], res: StepResult) -> bool:
        was = img.state
        old_slot = img.slot
        key = self._new_slot(img)
        vals = {key: ga.pose3(T)}
        specs: List[FactorSpec] = []
        for kp, j in zip(q, lm):
            specs += self._observe(int(j), img, int(kp), key)
        img.n_map_matches = len(q)
        img.state = REGISTERED
        reg = dict(reg)
        reg[img.idx] = img
        specs += self._triangulate_new(img, T, reg, vals)
        if self.geo:
            specs += self._weak_specs(img, key, T[:2, 3])
            nbs = [reg[o] for o in self.tracks.neighbors.get(img.idx, {})
                   if o in reg and o != img.idx]
            specs += self._add_prior_factors(img, key, nbs, apply=False)
        self._commit(specs, vals)
        if not self.graph.has(key):
            LOG.warning('image %s: registration dropped by the optimizer', img.obs.image_id)
            for j in list(self._lm_table):
                self._unobserve(j, img.idx)
            img.state, img.slot = was, old_slot
            img.failed_at = len(q)
            return False
        if self.graph.defer:
            self.graph.refine_local([key], self.cfg.local_refine_iterations)
        self.num_registrations += 1
        img.T_fixed = img.cov_fixed = None  # a prior-only image joined the map
        po.joined(self, img)
        res.registered.append(img.obs.image_id)
        self._filter_landmarks(key)
        if self.cfg.merge_landmarks:
            self._merge_duplicates(img, reg)
            if self.graph.defer:
                self._merge_after_flush.append(img.idx)
        return True

    def _merge_duplicates(self, img: _Img, reg: Dict[int, _Img]) -> None:
        """Merge landmarks that img's matches show to be one point (e.g. where pieces meet).

        A match between a keypoint of img on landmark A and a neighbour's keypoint on landmark
        B != A proposes A = B; B's observations move to A when each of them reprojects within
        ``max_reproj_px`` at A's position. B is retired like a landmark left with one view.
        """
        c = self.cfg
        table = self.tracks.feat_lm
        votes: Dict[Tuple[int, int], int] = {}
        for other in self.tracks.neighbors.get(img.idx, {}):
            if other not in reg or other == img.idx:
                continue
            m = self.tracks.matches(img.idx, other)
            la, lb = table[img.idx][m[:, 0]], table[other][m[:, 1]]
            two = (la >= 0) & (lb >= 0) & (la != lb)  # two landmarks for one match
            for a, b in zip(la[two], lb[two]):
                pair = (int(min(a, b)), int(max(a, b)))
                votes[pair] = votes.get(pair, 0) + 1
        add: List[FactorSpec] = []
        remove: List[int] = []
        gone: Set[int] = set()
        for a, b in sorted(votes):
            if a in gone or b in gone or a not in self._lm_table or b not in self._lm_table:
                continue
            keep, drop = (a, b) if len(self._lm_table[a]) >= len(self._lm_table[b]) else (b, a)
            kkey, dkey = ga.landmark_key(keep), ga.landmark_key(drop)
            if not (self.graph.has(kkey) and self.graph.has(dkey)):
                continue
            X = self.graph.point(kkey)
            moves = [(i, kp) for i, kp in self._lm_table[drop].items()
                     if i not in self._lm_table[keep]]
            ok = True
            for i, kp in moves:
                o = self.by_idx[i]
                if o.slot is None or not self.graph.has(self._pose_key(o)):
                    ok = False
                    break
                p, z = project(projection_matrix(self._K(o), self._current_T(o)), X[None])
                if not (z[0] > 0 and np.linalg.norm(p[0] - o.obs.keypoints[kp]) <=
                        c.max_reproj_px):
                    ok = False
                    break
            if not ok:
                continue
            remove += self.graph.specs_of(dkey)
            for i in list(self._lm_table[drop]):
                self._unobserve(drop, i)
            for i, kp in moves:
                o = self.by_idx[i]
                add += self._observe(keep, o, kp, self._pose_key(o))
            add.append(FactorSpec('point_prior', (dkey,),
                                  {'xyz': self.graph.point(dkey).tolist(), 'sigma': 1e3}))
            del self._lm_table[drop]
            gone.add(drop)
        if gone:
            self.num_merged += len(gone)
            self._commit(add, {}, sorted(set(remove)), post=False)

    def _triangulate_new(self, img: _Img, T: np.ndarray, reg: Dict[int, _Img],  # noqa: N803
                         vals: dict) -> List[FactorSpec]:
        """Triangulate tracks through img's unassigned matched keypoints; extend known ones."""
        c = self.cfg
        specs: List[FactorSpec] = []
        table = self.tracks.feat_lm
        cand = set()
        for other in self.tracks.neighbors.get(img.idx, {}):
            if other in reg:
                m = self.tracks.matches(img.idx, other)
                cand.update(m[table[other][m[:, 1]] < 0, 0].tolist())
        poses = {img.idx: T}

        def pose_of(i: int) -> np.ndarray:
            if i not in poses:
                poses[i] = self._current_T(self.by_idx[i])
            return poses[i]

        def key_of(i: int) -> int:
            return ga.pose_key(self.by_idx[i].slot)

        for kp in sorted(cand):
            if table[img.idx][kp] >= 0:
                continue
            tr = self.tracks.component(feat(img.idx, kp), c.max_track_len)
            if tr is None:
                tr = self.tracks.direct(img.idx, kp, reg)
            tr = {i: k for i, k in tr.items() if i in reg}
            known = {int(table[i][k]) for i, k in tr.items() if table[i][k] >= 0}
            free = {i: k for i, k in tr.items() if table[i][k] < 0}
            if len(known) == 1:  # the track already has a landmark: extend it
                lm = known.pop()
                if lm not in self._lm_table:
                    continue
                X = self.graph.point(ga.landmark_key(lm)) if self.graph.has(
                    ga.landmark_key(lm)) else None
                if X is None:
                    continue
                for i, k in free.items():
                    if i in self._lm_table[lm]:
                        continue
                    o = self.by_idx[i]
                    P = projection_matrix(self._K(o), pose_of(i))
                    p, z = project(P, X[None])
                    if z[0] > 0 and np.linalg.norm(p[0] - o.obs.keypoints[k]) <= c.max_reproj_px:
                        specs += self._observe(lm, o, k, key_of(i))
                continue
            if known or len(free) < 2 or img.idx not in free:
                continue
            ids = sorted(free)
            Ps = np.stack([projection_matrix(self._K(self.by_idx[i]), pose_of(i)) for i in ids])
            uv = np.stack([self.by_idx[i].obs.keypoints[free[i]] for i in ids])
            centers = np.stack([pose_of(i)[:3, 3] for i in ids])
            X = self._check_point(Ps, uv, centers, c.min_tri_angle_deg)
            if X is None:
                continue
            lm = self._new_landmark(vals, X, specs)
            for i in ids:
                specs += self._observe(lm, self.by_idx[i], free[i], key_of(i))
        return specs

    def _filter_landmarks(self, key: int) -> None:
        """Drop observations of landmarks seen by pose ``key`` with a large reprojection error.

        Checked: every observation of those landmarks, or with deferred global updates only
        the ones the local refinement moved (this pose's, and all of its new landmarks'; the
        rest were checked after the last global update and have not moved since).
        """
        g = self.graph
        sids = []
        for sid in g.specs_of(key):
            s = g.specs[sid]
            if s.kind != 'proj':
                continue
            if g.defer and not g.is_deferred(s.keys[1]):
                sids.append(sid)
            else:
                sids += [i for i in g.specs_of(s.keys[1]) if g.specs[i].kind == 'proj']
        self._filter_observations(sids)

    def _filter_all_landmarks(self) -> None:
        """Check every observation (after a global update moved the whole map).

        The errors of the observations kept give the status's mean reprojection error.
        """
        sids = [i for i, s in self.graph.specs.items() if s.kind == 'proj']
        errs, removed = self._filter_observations(sids)
        kept = np.array([e for i, e in zip(sids, errs) if i not in removed])
        kept = kept[np.isfinite(kept)]
        self._reproj_cache = (self._reproj_state(), float(np.mean(kept)) if len(kept)
                              else float('nan'))

    def _filter_observations(self, sids: List[int]) -> Tuple[np.ndarray, Set[int]]:
        """Drop those of the projection specs ``sids`` with a large reprojection error.

        A pose keeps at least ``min_pnp_inliers // 2`` observations; a landmark left with fewer
        than two observations is retired (its factors replaced by a weak point prior).
        Returns the errors of ``sids`` and the spec ids removed.
        """
        c = self.cfg
        bad: Dict[int, List[int]] = {}  # lm -> bad spec ids
        errs = self._reproj_errors(sids)
        for sid, e in zip(sids, errs):
            if e > c.max_reproj_px:
                bad.setdefault(self.graph.specs[sid].data['lm'], []).append(sid)
        if not bad:
            return errs, set()
        n_pose: Dict[int, int] = {}
        add, remove = [], []
        keep_min = max(c.min_pnp_inliers // 2, 3)
        for lm, sids in bad.items():
            lkey = ga.landmark_key(lm)
            proj = [i for i in self.graph.specs_of(lkey) if self.graph.specs[i].kind == 'proj']
            dying = len(proj) - len(sids) < 2
            drop = proj if dying else sids
            pkeys = [self.graph.specs[i].keys[0] for i in drop]
            for pk in pkeys:
                n_pose.setdefault(pk, self._num_proj(pk))
            if any(n_pose[pk] - 1 < keep_min for pk in pkeys):
                continue
            for pk in pkeys:
                n_pose[pk] -= 1
            remove += drop
            for i in drop:
                self._unobserve(lm, self.graph.specs[i].data['img'])
            if dying:
                remove += [i for i in self.graph.specs_of(lkey) if i not in drop]
                add.append(FactorSpec('point_prior', (lkey,),
                                      {'xyz': self.graph.point(lkey).tolist(), 'sigma': 1e3}))
                self._lm_table.pop(lm, None)
        if remove:
            self._commit(add, {}, sorted(set(remove)), post=False)
        return errs, set(remove)

    def _num_proj(self, pkey: int) -> int:
        return self.graph.num_proj_of(pkey)

    def _reproj_errors(self, sids: List[int]) -> np.ndarray:
        """Reprojection errors (px) of projection specs, vectorized (inf behind the camera)."""
        if not sids:
            return np.zeros(0)
        specs = [self.graph.specs[i] for i in sids]
        pkeys = sorted({s.keys[0] for s in specs})
        lkeys = sorted({s.keys[1] for s in specs})
        imgs = sorted({s.data['img'] for s in specs})
        prow = {k: r for r, k in enumerate(pkeys)}
        lrow = {k: r for r, k in enumerate(lkeys)}
        irow = {k: r for r, k in enumerate(imgs)}
        T = np.stack([self.graph.pose(k) for k in pkeys])[[prow[s.keys[0]] for s in specs]]
        X = np.stack([self.graph.point(k) for k in lkeys])[[lrow[s.keys[1]] for s in specs]]
        K = np.stack([self._K(self.by_idx[i]) for i in imgs])[[irow[s.data['img']]
                                                               for s in specs]]
        uv = np.array([s.data['uv'] for s in specs], dtype=float).reshape(-1, 2)
        Xc = np.einsum('nji,nj->ni', T[:, :3, :3], X - T[:, :3, 3])
        z = Xc[:, 2]
        with np.errstate(divide='ignore', invalid='ignore'):
            p = np.stack([K[:, 0, 0] * Xc[:, 0] / z + K[:, 0, 2],
                          K[:, 1, 1] * Xc[:, 1] / z + K[:, 1, 2]], axis=1)
        e = np.linalg.norm(p - uv, axis=1)
        e[~(z > 0)] = np.inf
        return e

    # ------------------------------------------------------------------ prior-only
    def _place_prior_only(self, res: StepResult) -> None:
        """Images that could not register but have a prior are placed from it alone.

        In the geo frame each is solved on its own, outside the map (see prior_only).
        """
        for img in self.by_idx:
            if img.state != WAITING:
                continue
            img.steps_waited += 1
            if img.prior is None or img.steps_waited <= self.cfg.prior_only_after_steps:
                continue
            img.state = PRIOR_ONLY
            img.n_map_matches = 0
            res.prior_only.append(img.obs.image_id)
            po.keep(self, img)
            if self.geo:
                po.place(self, img)

    # ------------------------------------------------------------------ Variant A alignment
    def _update_alignment(self) -> None:
        """Fit the local map to the priors/GPS by a similarity (Variant A)."""
        c = self.cfg
        src, dst, dst3, imgs = [], [], [], []
        for img in self._registered():
            p = img.prior
            if p is None:
                continue
            imgs.append(img)
            src.append(self._current_T(img)[:3, 3])
            dst.append([p.x_m, p.y_m])
            dst3.append(None if p.gps_enu_m is None else np.asarray(p.gps_enu_m, float))
        if len(src) < c.align_min_priors:
            return
        src, dst = np.array(src), np.array(dst)
        if np.sqrt(((dst - dst.mean(0)) ** 2).sum(1).mean()) < c.align_min_spread_m:
            return
        if all(d is not None for d in dst3):
            self.alignment = pr.umeyama(src, np.array(dst3))
            return
        # without GPS heights: ground cameras sit at a known height above the terrain, so
        # they give 3D targets; the similarity from them is applied to the whole map
        ground = [n for n, i in enumerate(imgs) if i.obs.kind != AERIAL]
        if len(ground) >= c.align_min_priors:
            z_nom = np.array([self._kind_nominal(imgs[n])[2] for n in ground])
            tgt = np.column_stack([dst[ground], z_nom])
            if np.linalg.matrix_rank(tgt - tgt.mean(0), tol=1.0) >= 2:
                self.alignment = pr.umeyama(src[ground], tgt)
                return
        # horizontal similarity (the local map is levelled by its nominal first pose); the
        # height offset comes from the kinds' nominal heights
        s, R2, t2 = pr.umeyama(src[:, :2], dst)
        R = np.eye(3)
        R[:2, :2] = R2
        z_nom = np.array([self._kind_nominal(i)[2] for i in imgs])
        tz = float(np.mean(z_nom - s * src[:, 2]))
        self.alignment = (s, R, np.r_[t2, tz])

    # ------------------------------------------------------------------ outputs
    def _pose_of(self, img: _Img, with_cov: bool) -> Optional[PoseResult]:
        if img.state == PRIOR_ONLY and not self.geo:
            T = self._prior_pose(img)
            cov = None
            if with_cov:
                _, tilt, _, zs = self._kind_nominal(img)
                pc3 = img.prior.covariance
                cov = np.diag([0, 0, zs ** 2, tilt ** 2, tilt ** 2, 0.0])
                cov[np.ix_([0, 1, 5], [0, 1, 5])] = pc3
            return PoseResult(T, cov, PRIOR_ONLY, 0)
        if img.state == PRIOR_ONLY and img.T_fixed is not None:
            cov = None
            if with_cov and img.cov_fixed is not None:
                cov = ga.pose_cov_to_ros(img.cov_fixed, img.T_fixed[:3, :3])
            return PoseResult(img.T_fixed, cov, PRIOR_ONLY, 0)
        if img.state == LOCALIZED:
            r = rv.pose(self, img, with_cov)
            if r is None:
                return None
            T, m = r
            n_obs = img.n_map_matches
        else:
            if img.slot is None or img.state not in (REGISTERED, PRIOR_ONLY):
                return None
            key = self._pose_key(img)
            if not self.graph.has(key):
                return None
            T = self._current_T(img)
            m = self._marginal(key) if with_cov else None
            n_obs = self._num_proj(key)
        cov = None if m is None else ga.pose_cov_to_ros(m, T[:3, :3])
        if not self.geo and self.alignment is not None:
            s, R, t = self.alignment
            T2 = np.eye(4)
            T2[:3, :3] = R @ T[:3, :3]
            T2[:3, 3] = s * R @ T[:3, 3] + t
            if cov is not None:
                A = np.zeros((6, 6))
                A[:3, :3], A[3:, 3:] = s * R, R
                cov = A @ cov @ A.T
            T = T2
        return PoseResult(T, cov, img.state, n_obs)

    def _marginal(self, key: int) -> Optional[np.ndarray]:
        """Body-frame marginal of a pose (cached): iSAM2's, or for a deferred pose its local one.

        A deferred pose's covariance given the map is combined with the marginal of the pose in
        iSAM2 that shares most landmarks with it: ``Ad C_ref Ad^T + C_local``, Ad the adjoint of
        the inverse relative pose (first-order, the map moving rigidly with that pose).
        """
        g = self.graph
        joint = g.joint_pose_marginal(key)
        if joint is not None:
            return joint
        if key in self._cov_cache:
            return self._cov_cache[key]
        if not g.is_deferred(key):
            self._cov_cache[key] = g.marginal(key)
            return self._cov_cache[key]
        local = g.local_covariance(key)
        if local is None:
            return None
        ref = g.reference_pose(key)
        cov = local
        if ref is not None:
            c_ref = self._marginal(ref)
            if c_ref is None:
                return None
            Ad = ga.adjoint(np.linalg.inv(g.pose(key)) @ g.pose(ref))  # noqa: N806
            cov = local + Ad @ c_ref @ Ad.T
        self._cov_cache[key] = cov
        return cov

    def poses(self, with_covariance: Optional[bool] = None) -> Dict[Hashable, PoseResult]:
        """Every placed image's pose (map frame; local frame in Variant A until aligned)."""
        wc = self.cfg.compute_covariance if with_covariance is None else with_covariance
        self._mark_stale_covariances()
        out = {}
        for img in self.by_idx:
            r = self._pose_of(img, wc)
            if r is not None:
                out[img.obs.image_id] = r
        return out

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
        if not self.landmarks_table():
            return np.zeros((0, 3))
        X = np.stack([self.graph.point(ga.landmark_key(lm)) for lm in self.landmarks_table()])
        if not self.geo and self.alignment is not None:
            s, R, t = self.alignment
            X = s * X @ R.T + t
        return X

    def landmarks_table(self) -> Dict[int, Dict[int, int]]:
        """Landmark id -> {image index: keypoint index}."""
        return self._lm_table

    def _reproj_state(self) -> tuple:
        g = self.graph
        if g.defer:
            return (g.num_flushes, g.num_rebuilds)
        return (self._steps, len(g.specs), g.num_rebuilds, g.num_flushes)

    def mean_reprojection_px(self) -> float:
        """Mean reprojection error over all observations (px).

        Computed once per step, or with deferred updates once per global update (by the
        check of every observation that follows it; a pass over every observation).
        """
        state = self._reproj_state()
        if self._reproj_cache is not None and self._reproj_cache[0] == state:
            return self._reproj_cache[1]
        errs = self._reproj_errors([i for i, s in self.graph.specs.items() if s.kind == 'proj'])
        errs = errs[np.isfinite(errs)]
        value = float(np.mean(errs)) if len(errs) else float('nan')
        self._reproj_cache = (state, value)
        return value

    def status(self) -> Dict[str, object]:
        """Return counts and state for the MapperStatus message."""
        states = [i.state for i in self.by_idx]
        n_deferred = self.graph.num_deferred_poses()
        if not self.initialized:
            state = 'waiting_for_init'
        elif self.geo:
            state = 'mapping_geo'
        else:
            state = 'mapping_aligned' if self.alignment is not None else 'mapping_local'
        return {'received': len(self.by_idx), 'registered': states.count(REGISTERED),
                'prior_only': states.count(PRIOR_ONLY), 'localized': states.count(LOCALIZED),
                'rejected': self.num_rejected,
                'waiting': states.count(WAITING), 'landmarks': len(self._lm_table),
                'mean_reprojection_px': self.mean_reprojection_px(),
                'last_update_s': self.last_update_s, 'state': state,
                'gtsam_failures': self.graph.num_failures, 'pieces': self.num_pieces,
                'merged_landmarks': self.num_merged, 'global_updates': self.graph.num_flushes,
                'deferred_images': n_deferred, 'errors': self.num_errors,
                'last_error': self.last_error,
                'message': f'{self.num_pieces} map pieces, {states.count(LOCALIZED)} revisits '
                           f'localized' + (f', {n_deferred} images refined locally, waiting '
                                           f'for the next global update' if n_deferred else '')}

    def observations(self) -> Dict[Hashable, ImageObservation]:
        """Return every image received so far: image id -> its observation."""
        return {i: img.obs for i, img in self.images.items()}

    def revision(self) -> tuple:
        """Return a cheap value that differs whenever the map or its inputs may have changed.

        It changes with each step, image, pending prior or pending match (a prior replaced or
        matches added between two steps show at the next step).
        """
        g = self.graph
        return (self._steps, len(self.by_idx), len(self.pending_priors),
                len(self.pending_matches), len(self.tracks.pairs), g.num_flushes,
                g.num_rebuilds)

    def save(self, directory, extra: Optional[Dict[str, object]] = None) -> None:
        """Save atomically as a COLMAP model plus what rebuilds the graph (see persistence).

        ``extra`` (JSON-able) is saved with it; :func:`persistence.load_extra` reads it back.
        """
        from cvdsfm_ros.core.mapping import persistence
        persistence.save(self, directory, extra)

    @staticmethod
    def load(directory, config: Optional[MapperConfig] = None) -> 'Mapper':
        """Load a map saved by :meth:`save`; mapping can continue.

        Raises persistence.MapFormatError, naming the file, for a missing or corrupt map.
        """
        from cvdsfm_ros.core.mapping import persistence
        return persistence.load(directory, config)
