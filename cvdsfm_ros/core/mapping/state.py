"""The mapper's state: image records and :class:`MapState`, which every component works on.

An image has one id inside the mapper, its index ``idx`` (the order it arrived in); its pose
variable, while it is registered, is ``gtsam_adapter.pose_key(idx)``. The caller's own id
(``image_id``) maps to it through ``MapState.images``.

The landmark <-> keypoint relation lives in one store (:mod:`.observations`); the graph's
projection factors are made from it by :meth:`MapState.observe`, and :meth:`MapState.commit`
and :meth:`MapState.sync_if_rebuilt` keep the store in step with what iSAM2 accepted.
"""

from __future__ import annotations

import enum
import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Dict, Hashable, List, Optional, Tuple

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping.cameras import Cameras
from cvdsfm_ros.core.mapping.config import MapperConfig
from cvdsfm_ros.core.mapping.covariance import CovarianceCache
from cvdsfm_ros.core.mapping.factors import FactorBuilder, FactorSpec
from cvdsfm_ros.core.mapping.graph import Graph
from cvdsfm_ros.core.mapping.observations import Observations
from cvdsfm_ros.core.mapping.tracks import Tracks
from cvdsfm_ros.core.terrain import DemRaster, TakeoffHeights, TerrainModel
from cvdsfm_ros.core.types import Intrinsics

LOG = logging.getLogger(__name__)


class ImageState(str, enum.Enum):
    """Where an image stands (a str: compares equal to its value, as saved and published)."""

    WAITING = 'waiting'  # not posed yet
    REGISTERED = 'registered'  # a pose variable in the map, tied in by reprojection
    PRIOR_ONLY = 'prior_only'  # posed from its priors alone, outside the map
    LOCALIZED = 'localized'  # a revisit: posed against the map without joining it

    def __str__(self) -> str:  # noqa: D105
        return self.value


WAITING, REGISTERED, PRIOR_ONLY, LOCALIZED = (ImageState.WAITING, ImageState.REGISTERED,
                                              ImageState.PRIOR_ONLY, ImageState.LOCALIZED)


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
    # A measured attitude (gimbal / IMU): pitch_down_deg and roll_deg (about the optical axis)
    # are the camera's own, held by the tilt prior at measured_tilt_sigma_deg.
    roll_deg: Optional[float] = None
    attitude_measured: bool = False
    # A drone's height above its take-off point (barometric relative altitude), when that is
    # what it reports instead of its height above the ground under it.
    altitude_takeoff_m: Optional[float] = None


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
    # x/y are the GPS fix itself (no cross-view estimate): placed from its priors alone, the
    # image's position is then the GPS factor's, and the x/y/yaw factor holds only the heading
    from_gps: bool = False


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
    phases_s: Dict[str, float] = field(default_factory=dict)  # seconds per phase of the step
    idle: bool = False  # an idle step: flush, relinearize what was held, refresh marginals


@dataclass
class ImageRecord:
    """What the mapper knows of one image."""

    idx: int
    obs: ImageObservation
    cam_id: int
    prior: Optional[PriorObservation] = None
    state: ImageState = WAITING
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
    gps_outlier: bool = False  # its GPS fix disagrees with the map (held for its height only)

    @property
    def key(self) -> int:
        """The image's pose variable (in the graph while it is registered)."""
        return ga.pose_key(self.idx)


def _never() -> bool:
    return False


def _no_images() -> int:
    return 0


class MapState:
    """Everything the components of the mapper read and change."""

    def __init__(self, config: MapperConfig, dem: Optional[DemRaster] = None) -> None:
        """Create an empty state; terrain heights from ``dem`` first, where it covers."""
        self.cfg = c = config
        self.terrain = TerrainModel(c.ground_height_m, 0.0, dem, c.terrain_radius_m,
                                    c.terrain_floor_sigma_m)
        self.takeoff = TakeoffHeights()
        self.builder = FactorBuilder(c.pixel_sigma_px, c.huber_k)
        self.graph = Graph(self.builder, c.relinearize_threshold, c.relinearize_skip,
                           c.max_rebuilds_per_step, c.post_updates,
                           c.landmark_relinearize_threshold_m or None,
                           c.far_relinearize_factor, c.far_relinearize_translation_m,
                           c.relinearize_translation_m or None,
                           c.rebuild_above_landmarks)
        self.graph.pose_last = c.landmarks_before_poses
        self.graph.defer = c.global_update_fraction > 0
        self.geo = c.use_prior_factors  # the map in the geo frame (else aligned by Sim(3))
        self.tracks = Tracks()
        self.obs = Observations()
        self.cameras = Cameras(self.builder)
        self.covs = CovarianceCache(c.joint_marginals_max_poses if self.graph.defer else 0,
                                    c.joint_marginals_growth,
                                    c.joint_marginals_every_update_max_poses)
        self.images: Dict[Hashable, ImageRecord] = {}
        self.by_idx: List[ImageRecord] = []
        self.initialized = False
        self.alignment: Optional[Tuple[float, np.ndarray, np.ndarray]] = None
        self.num_pieces = 0  # initial pairs the map grew from (several in the geo frame)
        self.num_rejected = 0
        self.num_merged = 0  # duplicate landmarks merged into another
        self.num_registrations = 0
        self.init_tried: Dict[Tuple[int, int], int] = {}  # pair -> matches when it failed
        # localized / prior-only images whose keypoint tables are kept (ordered sets, oldest
        # first; see revisits and prior_only)
        self.loc_kept: 'OrderedDict[int, None]' = OrderedDict()
        self.prior_only_kept: 'OrderedDict[int, None]' = OrderedDict()
        self.merge_after_flush: List[int] = []  # images registered since the last flush
        self.steps = 0
        # whether new input waits for the mapper (a live node's queue; offline: never), and
        # how many images' features among it: while input waits, a global update waits longer,
        # and while many images wait it leaves out its extra iSAM2 steps (see updates)
        self.input_waiting: Callable[[], bool] = _never
        self.images_waiting: Callable[[], int] = _no_images
        self.num_post_updates_left_out = 0
        # (reproj_state() when computed, mean reprojection error px)
        self.reproj_cache: Optional[Tuple[tuple, float]] = None
        self._rebuilds_synced = 0

    # ---- reading
    def K(self, img: ImageRecord) -> np.ndarray:  # noqa: N802
        """Return the camera matrix of an image's camera."""
        return self.cameras[img.obs.vehicle].K

    def current_T(self, img: ImageRecord) -> np.ndarray:  # noqa: N802
        """Return the estimate of a registered image's pose, T_map_cam."""
        return self.graph.pose(img.key)

    def registered(self) -> List[ImageRecord]:
        """Return the registered images, in arrival order."""
        return [i for i in self.by_idx if i.state == REGISTERED]

    def reproj_state(self) -> tuple:
        """Return a value that changes when the mean reprojection error may have."""
        g = self.graph
        if g.defer:
            return (g.num_flushes, g.num_rebuilds)
        return (self.steps, len(g.specs), g.num_rebuilds, g.num_flushes)

    def in_graph(self, img: ImageRecord) -> bool:
        """Whether an image is registered and its pose variable is in the graph."""
        return img.state == REGISTERED and self.graph.has(img.key)

    # ---- observations and the factors made from them
    def new_landmark(self, vals: dict, X: np.ndarray, specs: List[FactorSpec]) -> int:  # noqa
        """Create a landmark at X with a very weak prior there (see landmark_prior_sigma_m)."""
        lm = self.obs.new_landmark()
        vals[ga.landmark_key(lm)] = np.asarray(X, dtype=float)
        if self.cfg.landmark_prior_sigma_m > 0:
            specs.append(FactorSpec('point_prior', (ga.landmark_key(lm),),
                                    {'xyz': np.asarray(X, float).tolist(),
                                     'sigma': self.cfg.landmark_prior_sigma_m}))
        return lm

    def observe(self, lm: int, img: ImageRecord, kp: int) -> List[FactorSpec]:
        """Record that img's keypoint kp sees landmark lm; returns its reprojection factor."""
        self.obs.observe(lm, img.idx, int(kp))
        uv = img.obs.keypoints[kp]
        return [FactorSpec('proj', (img.key, ga.landmark_key(lm)),
                           {'uv': [float(uv[0]), float(uv[1])], 'cam': img.cam_id,
                            'img': img.idx, 'kp': int(kp), 'lm': int(lm)})]

    def retire_point_spec(self, lm: int) -> FactorSpec:
        """Return the weak prior that holds a landmark whose observations all went."""
        key = ga.landmark_key(lm)
        return FactorSpec('point_prior', (key,), {'xyz': self.graph.point(key).tolist(),
                                                  'sigma': 1e3})

    def commit(self, specs: List[FactorSpec], vals: dict, remove=(), post: bool = True) -> bool:
        """Send factors to iSAM2 and take back the observations of the ones it dropped."""
        ids = self.graph.update(specs, vals, remove, post)
        dropped = [s for s, i in zip(specs, ids) if i is None]
        self.sync_if_rebuilt()
        if not dropped:
            return True
        for s in dropped:
            if s.kind == 'proj':
                self.obs.unobserve(s.data['lm'], s.data['img'])
        self.obs.retire_missing(lambda lm: self.graph.has(ga.landmark_key(lm)))
        return False

    def sync_if_rebuilt(self) -> None:
        """Catch up with a rebuild (any graph call may have done one after a GTSAM error)."""
        if self.graph.num_rebuilds != self._rebuilds_synced:
            self._rebuilds_synced = self.graph.num_rebuilds
            self.sync_with_graph()

    def sync_with_graph(self) -> None:
        """After a rebuild dropped variables: forget images and observations that are gone."""
        for img in self.by_idx:
            if img.state == REGISTERED and not self.graph.has(img.key):
                LOG.warning('image %s lost from the graph; waiting again', img.obs.image_id)
                img.state = WAITING
        kept = {(s.data['lm'], s.data['img']) for s in self.graph.specs.values()
                if s.kind == 'proj'}
        self.obs.retire_missing(lambda lm: self.graph.has(ga.landmark_key(lm)), kept)
