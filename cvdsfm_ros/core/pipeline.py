"""The localization pipeline for one image at a time, shared by the offline run and the nodes.

Per image: features, candidate pairs by position and viewing direction, matching with geometric
verification, the cross-view prior against the satellite tile, and the incremental mapper. The
nodes run the same steps split over processes (feature_matcher, cross_view_prior, mapper) with
the functions below; ``cvdsfm run`` calls :class:`LocalizationPipeline` directly.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np

from cvdsfm_ros.core.geodesy import LocalFrame
from cvdsfm_ros.core.types import Intrinsics

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PipelineConfig:
    """What the offline pipeline uses; the component configs hold the algorithms' settings."""

    features: str = field(default='disk+lightglue', metadata={
        'help': 'feature preset', 'choices': ('disk+lightglue', 'aliked+lightglue', 'sift+nn',
                                              'xfeat+lighterglue')})
    use_crossview_prior: bool = field(default=True, metadata={
        'help': 'estimate cross-view priors (False: the paper\'s Variant A)'})
    use_gps: bool = field(default=True, metadata={
        'help': 'use GPS as coarse position (search windows, pair selection, fallback prior)'})
    crossview_estimator: str = field(default='auto', metadata={
        'help': 'cross-view estimator name (auto: by camera kind)'})
    tile_half_size_min_m: float = field(default=40.0, metadata={
        'help': 'smallest half-size of the satellite crop around the coarse position',
        'min': 5.0, 'max': 5000.0})
    tile_gps_sigmas: float = field(default=4.0, metadata={
        'help': 'crop half-size = this many GPS sigmas + the minimum', 'min': 0.0, 'max': 50.0})
    whole_tile_half_size_m: float = field(default=150.0, metadata={
        'help': 'largest half-size of the search crop when no coarse position is known (a '
                'smaller raster is searched whole)', 'min': 10.0, 'max': 10000.0})
    ground_search_without_position: bool = field(default=True, metadata={
        'help': 'search a ground image without GPS over that crop (seconds per image; False: '
                'no estimate)'})
    dem_path: str = field(default='', metadata={
        'help': 'optional DEM/DSM GeoTIFF of terrain heights (metres, ellipsoidal)'})
    dem_sigma_m: float = field(default=0.5, metadata={
        'help': 'standard deviation of the DEM heights', 'min': 0.01, 'max': 100.0})


@dataclass
class ImageInput:
    """One image with what is known about it when it arrives."""

    image_id: str
    vehicle: str
    kind: str
    stamp_ns: int
    image: np.ndarray
    intrinsics: Optional[Intrinsics] = None
    gps_enu_m: Optional[np.ndarray] = None
    gps_sigma_m: Optional[float] = None
    heading_rad: Optional[float] = None
    heading_sigma_rad: Optional[float] = None
    altitude_agl_m: Optional[float] = None
    altitude_takeoff_m: Optional[float] = None  # above the take-off point (barometric)
    pitch_deg: Optional[float] = None  # gimbal / IMU: optical-axis elevation (-90 = nadir)
    roll_deg: Optional[float] = None
    camera_height_m: Optional[float] = None  # above the ground under it (ground vehicles)
    mount_pitch_down_deg: Optional[float] = None  # the mount's nominal pitch (not measured)


def crop_request(centre_xy: Optional[np.ndarray], sigma_m: Optional[float], m_per_px: float,
                 cfg: PipelineConfig, bounds_enu_m: Optional[tuple] = None) -> tuple:
    """Return the (centre, size in px) of the satellite crop to search.

    Around the coarse position with a margin growing with its uncertainty, or without one the
    raster's centre and the whole raster (at most ``whole_tile_half_size_m`` each way).
    """
    if centre_xy is None:
        b = bounds_enu_m or (0.0, 0.0, 0.0, 0.0)
        centre = ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0)
        half = cfg.whole_tile_half_size_m
        if bounds_enu_m is not None:
            half = min(half, max(b[2] - b[0], b[3] - b[1]) / 2.0 + m_per_px)
    else:
        centre = (float(centre_xy[0]), float(centre_xy[1]))
        half = cfg.tile_half_size_min_m + cfg.tile_gps_sigmas * float(sigma_m or 0.0)
    return centre, int(np.clip(2.0 * half / m_per_px, 64, 4096))


def crop_for(raster: Any, centre_xy: Optional[np.ndarray], sigma_m: Optional[float],
             cfg: PipelineConfig) -> Any:
    """Cut the satellite crop to search in from a local raster (see crop_request)."""
    centre, size = crop_request(centre_xy, sigma_m, raster.m_per_px, cfg, raster.enu_bounds_m)
    return raster.crop(centre, size_px=(size, size))


def estimate_prior(estimator: Any, get_tile: Any, image: np.ndarray,
                   intrinsics: Optional[Intrinsics], kind: str,
                   gps_xy_m: Optional[np.ndarray], gps_sigma_m: Optional[float],
                   heading_rad: Optional[float] = None,
                   heading_sigma_rad: Optional[float] = None,
                   altitude_m: Optional[float] = None,
                   pitch_rad: Optional[float] = None,
                   min_tile_valid_fraction: float = 0.02, pitch_measured: bool = False,
                   ground_search_without_position: bool = True) -> Any:
    """Run a cross-view estimator on one image; ``get_tile(centre_xy, sigma)`` cuts the crop.

    A crop wholly off the raster (:class:`~cvdsfm_ros.core.tiles.OffRasterError`) or with less
    than ``min_tile_valid_fraction`` of raster data in it gives "no estimate: off the raster".

    A ground image without a coarse position is searched over the whole crop, every yaw (as
    the paper does; seconds per image), unless ``ground_search_without_position`` is False:
    then it gets no estimate.
    """
    from cvdsfm_ros.core.crossview import DEFAULT_FOR_KIND, CrossViewEstimate
    if kind == 'ground' and gps_xy_m is None and not ground_search_without_position:
        return CrossViewEstimate.invalid('ground image without a coarse position (GPS)',
                                         'ground_bev_correlation')
    from cvdsfm_ros.core.tiles import OFF_RASTER, OffRasterError
    name = getattr(estimator, 'name', None) or DEFAULT_FOR_KIND.get(kind, '')
    try:
        tile = get_tile(gps_xy_m, gps_sigma_m)
    except OffRasterError as e:
        return CrossViewEstimate.invalid(f'no estimate: {OFF_RASTER} ({e})', name)
    if tile.valid_fraction < min_tile_valid_fraction:
        return CrossViewEstimate.invalid(
            f'no estimate: {OFF_RASTER} (the crop holds {100 * tile.valid_fraction:.1f}% '
            f'raster data)', name)
    h, w = image.shape[:2]
    intr = intrinsics or Intrinsics.default_for(w, h)
    return estimator.estimate(image, intr, tile, kind, gps_xy_m=gps_xy_m,
                              gps_sigma_m=gps_sigma_m, heading_rad=heading_rad,
                              heading_sigma_rad=heading_sigma_rad, altitude_m=altitude_m,
                              pitch_rad=pitch_rad, pitch_measured=pitch_measured)


def prior_observation(image_id: str, estimate: Any) -> Optional[Any]:
    """Return the mapper's PriorObservation of a valid cross-view estimate, else None."""
    from cvdsfm_ros.core.mapping import PriorObservation
    if estimate is None or not estimate.valid:
        return None
    cov = np.asarray(estimate.covariance, float).reshape(3, 3)
    if not np.isfinite(cov).all() or np.linalg.eigvalsh(cov).min() <= 0.0:
        return None
    return PriorObservation(image_id=image_id, x_m=float(estimate.x_m), y_m=float(estimate.y_m),
                            yaw_rad=float(estimate.yaw_rad), covariance=cov,
                            confidence=float(estimate.confidence))


def gps_prior_observation(image_id: str, gps_enu_m: Optional[np.ndarray],
                          gps_sigma_m: Optional[float], heading_rad: Optional[float] = None,
                          heading_sigma_rad: Optional[float] = None) -> Optional[Any]:
    """Return a weak prior from GPS (and heading) for an image without a cross-view estimate."""
    from cvdsfm_ros.core.mapping import PriorObservation
    if gps_enu_m is None or gps_sigma_m is None:
        return None
    s = float(gps_sigma_m)
    yaw = float(heading_rad) if heading_rad is not None else 0.0
    s_yaw = float(heading_sigma_rad) if heading_rad is not None and heading_sigma_rad else np.pi
    cov = np.diag([s * s, s * s, s_yaw ** 2])
    return PriorObservation(image_id=image_id, x_m=float(gps_enu_m[0]), y_m=float(gps_enu_m[1]),
                            yaw_rad=yaw, covariance=cov, confidence=0.5,
                            gps_enu_m=np.asarray(gps_enu_m, float),
                            gps_sigma_m=np.array([s, s, 2.0 * s]), from_gps=True)


def attach_gps(prior: Any, gps_enu_m: Optional[np.ndarray], gps_sigma_m: Optional[float]) -> Any:
    """Attach the GPS position to a cross-view prior (the mapper uses it for z and alignment)."""
    if prior is not None and gps_enu_m is not None:
        s = float(gps_sigma_m or 5.0)
        prior.gps_enu_m = np.asarray(gps_enu_m, float)
        prior.gps_sigma_m = np.array([s, s, 2.0 * s])
    return prior


class LocalizationPipeline:
    """Register images one by one into a geo-referenced incremental map."""

    def __init__(self, frame: LocalFrame, raster_path: Optional[str],
                 config: PipelineConfig = PipelineConfig(), feature_config: Any = None,
                 pair_config: Any = None, crossview_config: Any = None,
                 mapper_config: Any = None) -> None:
        from cvdsfm_ros.core.features import FeatureConfig, get_pipeline
        from cvdsfm_ros.core.features.config import PairConfig
        from cvdsfm_ros.core.mapping import Mapper, MapperConfig
        self.cfg = config
        self.frame = frame
        self.features = get_pipeline(config.features, feature_config or FeatureConfig())
        self.pair_cfg = pair_config or PairConfig()
        from cvdsfm_ros.core.terrain import DemRaster
        dem = DemRaster(config.dem_path, frame, config.dem_sigma_m) if config.dem_path else None
        self.mapper = Mapper(mapper_config or MapperConfig(), dem)
        self.terrain = self.mapper.terrain  # the mapper's: GPS altitudes become its samples
        self.raster = None
        self.estimator = None
        if config.use_crossview_prior and raster_path:
            from cvdsfm_ros.core.crossview import get_estimator
            from cvdsfm_ros.core.tiles import GeoRaster
            self.raster = GeoRaster(raster_path, frame)
            self.estimator = get_estimator(config.crossview_estimator, crossview_config)
        from cvdsfm_ros.core.features.frontend import FrontEnd
        self.front = FrontEnd(self.features, self.pair_cfg, feature_config)
        self.front_images: List[Any] = []  # FrontImage of every image, arrival order
        self.priors: Dict[str, Any] = {}
        self.timings_s: Dict[str, List[float]] = {'features': [], 'matching': [],
                                                  'crossview': [], 'mapper': []}
        self.failures: List[tuple] = []  # (image id, stage, message) of errors survived
        # per image: seconds from the start of its processing to its first pose
        self.latency_s: Dict[Any, float] = {}
        self._arrived_s: Dict[Any, float] = {}
        self._map_pitch: Dict[str, tuple] = {}  # vehicle -> (stamp, pitch) of its newest pose
        self.last_frontend: Optional[tuple] = None  # (features, estimate) of the last image

    def cross_view(self, item: ImageInput) -> Any:
        """Estimate the cross-view prior of one image (None without raster or estimator).

        A ground image's bird's-eye view is made with its measured tilt, else the pitch of its
        vehicle's newest pose in the map, else its mount's (as the ``cross_view_prior`` node
        does), and with its camera height above the ground.
        """
        if self.estimator is None:
            return None
        from cvdsfm_ros.core.crossview.ground import view_pitch_rad
        use = self.cfg.use_gps and item.gps_enu_m is not None
        height = self._altitude_agl(item) if item.kind == 'aerial' else self._camera_height(item)
        pitch = view_pitch_rad(item.pitch_deg, self._map_pitch.get(item.vehicle, (0, None))[1],
                               item.mount_pitch_down_deg)
        return estimate_prior(
            self.estimator, lambda c, s: crop_for(self.raster, c, s, self.cfg), item.image,
            item.intrinsics, item.kind,
            np.asarray(item.gps_enu_m[:2], float) if use else None,
            item.gps_sigma_m if use else None, item.heading_rad, item.heading_sigma_rad,
            height, pitch, pitch_measured=item.pitch_deg is not None,
            ground_search_without_position=self.cfg.ground_search_without_position)

    def _camera_height(self, item: ImageInput) -> float:
        """Return a ground camera's height above the ground: given, else the configured one."""
        for h in (item.camera_height_m, item.altitude_agl_m):
            if h is not None and h > 0:
                return float(h)
        return float(self.mapper.cfg.ground_camera_height_m)

    def _altitude_agl(self, item: ImageInput) -> Optional[float]:
        """Return a drone's height above the terrain under it.

        Its own where given; else its height above its take-off point over the take-off
        height its flight's GPS altitudes give (that height itself where the terrain or the
        GPS is unknown: the drone took off near the ground it maps); else its used GPS over
        the terrain.
        """
        if item.altitude_agl_m is not None or item.kind != 'aerial':
            return item.altitude_agl_m
        gps = item.gps_enu_m
        has_gps = self.cfg.use_gps and gps is not None and len(gps) >= 3
        if item.altitude_takeoff_m is not None:
            rel = float(item.altitude_takeoff_m)
            if not has_gps or not self.terrain.has_data():
                return rel
            z0 = self.mapper.state.takeoff.height(item.vehicle, exclude=item.image_id)
            z = float(gps[2]) if z0 is None else z0.height_m + rel
            return self.terrain.height_above((gps[0], gps[1], z)) or rel
        if has_gps:
            return self.terrain.height_above(gps)
        return None

    def process(self, item: ImageInput, step: bool = True, features: Any = None,
                estimate: Any = None) -> Any:
        """Run every stage for one image; return the mapper's step result (or None).

        ``features`` / ``estimate``: the front end's results from an earlier run of the same
        image (``cvdsfm run --resume``), used instead of extracting and estimating again.
        An error of the cross-view estimator costs the image its cross-view prior only (it is
        recorded in :attr:`failures`); any other error propagates (the image is not added).
        """
        from cvdsfm_ros.core.mapping import ImageObservation
        t0 = time.perf_counter()
        self._arrived_s.setdefault(item.image_id, t0)
        K = item.intrinsics.K if item.intrinsics is not None else None  # noqa: N806
        fi = self.front.image(item.image_id, item.vehicle, item.kind, item.image, K, None,
                              item.heading_rad, self._attitude(item), features)
        feats = fi.features
        self.timings_s['features'].append(time.perf_counter() - t0)
        h, w = item.image.shape[:2] if item.image is not None else feats.image_size[::-1]
        self.mapper.add_image(ImageObservation(
            image_id=item.image_id, vehicle=item.vehicle, kind=item.kind,
            stamp_ns=item.stamp_ns, intrinsics=item.intrinsics, width_px=w, height_px=h,
            keypoints=fi.keypoints, altitude_agl_m=item.altitude_agl_m,
            pitch_down_deg=item.mount_pitch_down_deg if item.pitch_deg is None
            else -float(item.pitch_deg),
            roll_deg=item.roll_deg, attitude_measured=item.pitch_deg is not None,
            altitude_takeoff_m=item.altitude_takeoff_m))
        t0 = time.perf_counter()
        if estimate is None:
            try:
                estimate = self.cross_view(item)
            except Exception as e:  # noqa: BLE001 - the image goes on without the prior
                log.warning('image %s: cross-view estimator failed: %s: %s', item.image_id,
                            type(e).__name__, e)
                self.failures.append((item.image_id, 'crossview', f'{type(e).__name__}: {e}'))
                from cvdsfm_ros.core.crossview import CrossViewEstimate
                estimate = CrossViewEstimate.invalid(f'estimator error: {e}', 'error')
        self.timings_s['crossview'].append(time.perf_counter() - t0)
        self.last_frontend = (feats, estimate)
        prior = prior_observation(item.image_id, estimate)
        if prior is None and self.cfg.use_gps:
            prior = gps_prior_observation(item.image_id, item.gps_enu_m, item.gps_sigma_m,
                                          item.heading_rad, item.heading_sigma_rad)
        elif self.cfg.use_gps:
            attach_gps(prior, item.gps_enu_m, item.gps_sigma_m)
        if prior is not None:
            self.mapper.add_prior(prior)
            self.priors[item.image_id] = estimate
        t0 = time.perf_counter()
        if prior is not None:  # pairs by the prior's position (the cross-view estimate or GPS)
            fi.position_m = np.array([prior.x_m, prior.y_m, 0.0])
        for pm in self.front.match(fi, self.front_images):
            self.mapper.add_matches(pm.other, item.image_id, np.asarray(pm.matches.indices),
                                    np.asarray(pm.verification.inliers, bool))
        self.timings_s['matching'].append(time.perf_counter() - t0)
        self.front_images.append(fi)
        if not step:
            return None
        t0 = time.perf_counter()
        result = self._step()
        self.timings_s['mapper'].append(time.perf_counter() - t0)
        return result

    def _step(self) -> Any:
        from cvdsfm_ros.core.features.ground_plane import tilt_of_rotation
        result = self.mapper.step()
        now = time.perf_counter()
        for image_id, pose in result.changed.items():
            img = self.mapper.images.get(image_id)
            if img is not None and img.obs.stamp_ns >= self._map_pitch.get(
                    img.obs.vehicle, (-1, None))[0]:
                self._map_pitch[img.obs.vehicle] = (img.obs.stamp_ns,
                                                    tilt_of_rotation(pose.T_map_cam[:3, :3])[0])
            if image_id not in self.latency_s and image_id in self._arrived_s:
                self.latency_s[image_id] = now - self._arrived_s[image_id]
        return result

    def latency_summary(self) -> Dict[str, Any]:
        """Seconds from an image's arrival to its first pose: median, p95, max, count."""
        v = np.array(list(self.latency_s.values()), float)
        if not len(v):
            return {'p50_s': None, 'p95_s': None, 'max_s': None, 'posed': 0}
        return {'p50_s': round(float(np.median(v)), 3),
                'p95_s': round(float(np.percentile(v, 95)), 3),
                'max_s': round(float(v.max()), 3), 'posed': int(len(v))}

    def _attitude(self, item: ImageInput) -> Any:
        """Return the camera's tilt and height above the ground where known, else None."""
        from cvdsfm_ros.core.features.frontend import Attitude
        if item.pitch_deg is None:
            return None
        if item.kind == 'aerial':
            height = self._altitude_agl(item)
        else:
            height = self._camera_height(item)
        if height is None:
            return None
        return Attitude(float(item.pitch_deg), float(item.roll_deg or 0.0), float(height))

    def finish(self, extra_steps: int = 3) -> None:
        """Give waiting images more chances once everything has arrived."""
        for _ in range(extra_steps):
            self._step()
