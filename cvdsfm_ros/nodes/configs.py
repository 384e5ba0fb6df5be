"""Node-level configuration dataclasses (topics, queues, datum) of the graph's nodes.

Algorithm settings live in the core's own config classes; a node declares both, the core's
under a prefix (e.g. ``features.max_keypoints``). ``NODE_PARAMETERS`` lists, per node, the
(prefix, dataclass) pairs it declares: the README's parameter tables are generated from it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

from cvdsfm_ros.core.config import cfg_field


_f = cfg_field  # field with help text, range and choices metadata


@dataclass(frozen=True)
class DatumConfig:
    """Origin of the map frame (ENU), shared by every node."""

    lat_deg: float = _f(52.0907, 'datum latitude, WGS84 degrees', min=-90.0, max=90.0,
                        read_only=True)
    lon_deg: float = _f(5.1214, 'datum longitude, WGS84 degrees', min=-180.0, max=180.0,
                        read_only=True)
    alt_m: float = _f(0.0, 'datum ellipsoidal height, metres', min=-1000.0, max=10000.0,
                      read_only=True)
    map_frame: str = _f('map', 'frame id of the ENU map frame', read_only=True)


@dataclass(frozen=True)
class VehiclesConfig:
    """Which vehicles feed the graph, and what kind of camera each one carries."""

    names: Tuple[str, ...] = _f(('ground0', 'drone0'), 'vehicle namespaces', read_only=True)
    kinds: Tuple[str, ...] = _f(('ground', 'aerial'), 'camera kind per vehicle',
                                read_only=True)
    image_topic: str = _f('image', 'image topic under each namespace (raw Image)')
    compressed: bool = _f(False, 'subscribe to <image_topic>/compressed instead',
                          read_only=True)
    fix_topic: str = _f('fix', 'NavSatFix topic under each namespace')
    camera_info_topic: str = _f('camera_info', 'CameraInfo topic under each namespace')
    heading_topic: str = _f('heading', 'sensor_msgs/Imu under each namespace whose yaw is a '
                            'heading measurement (compass, dual-antenna GNSS) with its variance '
                            'in orientation_covariance[8]; empty: none', read_only=True)
    heading_max_age_s: float = _f(1.0, 'a heading (or height) this close in time to an image '
                                  'is its heading (height)', min=0.0, max=60.0)
    height_topic: str = _f('height', 'sensor_msgs/Range under each namespace: the camera\'s '
                           'height above the ground (a downward rangefinder, an altimeter over '
                           'the terrain); where one is near an image in time it is the height '
                           'of its bird\'s-eye views and cross-view prior, instead of '
                           'terrain.ground_camera_height_m or a drone\'s fix over the terrain; '
                           'empty: none', read_only=True)
    fix_max_distance_m: float = _f(50000.0, 'fixes farther than this from the datum are '
                                   'rejected as bad input', min=1.0, max=2.0e7)
    fix_default_sigma_m: float = _f(5.0, 'horizontal sigma of a fix whose covariance is '
                                    'unknown (COVARIANCE_TYPE_UNKNOWN)', min=0.01, max=1000.0)
    max_image_pixels: int = _f(50_000_000, 'images with more pixels are rejected as bad input',
                               min=1, max=1_000_000_000)
    base_frames: Tuple[str, ...] = _f((), 'body frame per vehicle (empty: <vehicle>/base_link)',
                                      read_only=True)
    camera_mount_xyz_m: Tuple[float, ...] = _f(
        (), 'camera position on the body, x y z per vehicle in base_frame (empty: 0 0 0)',
        read_only=True)
    camera_mount_rpy_deg: Tuple[float, ...] = _f(
        (), 'camera roll pitch yaw on the body per vehicle, REP-103 fixed axes (empty: 0 0 0, '
        'the camera looks along the body x axis; pitch 90 looks straight down)', read_only=True)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.kinds):
            raise ValueError('vehicles.names and vehicles.kinds must have the same length')
        if self.base_frames and len(self.base_frames) != len(self.names):
            raise ValueError('vehicles.base_frames: one frame per vehicle, or none')
        for name in ('camera_mount_xyz_m', 'camera_mount_rpy_deg'):
            n = len(getattr(self, name))
            if n not in (0, 3 * len(self.names)):
                raise ValueError(f'vehicles.{name}: 3 values per vehicle ({3 * len(self.names)}'
                                 f'), or none; got {n}')
        bad = [k for k in self.kinds if k not in ('ground', 'aerial')]
        if bad:
            raise ValueError(f'vehicles.kinds: {bad} not in (ground, aerial)')

    def kind_of(self) -> Dict[str, str]:
        """Map vehicle name -> camera kind."""
        return dict(zip(self.names, self.kinds))

    def base_frame(self, vehicle: str) -> str:
        """Return the body frame id of a vehicle."""
        if self.base_frames:
            return self.base_frames[self.names.index(vehicle)]
        return f'{vehicle.strip("/")}/base_link'

    def camera_frame(self, vehicle: str) -> str:
        """Return the optical frame id of a vehicle's camera."""
        return f'{vehicle.strip("/")}/camera_optical'

    def pitch_down_deg(self, vehicle: str) -> Optional[float]:
        """Return the camera's pitch below the horizon on a level body, None without mounts."""
        if not self.camera_mount_rpy_deg:
            return None
        import math
        from cvdsfm_ros.core.features.ground_plane import tilt_of_rotation
        return math.degrees(tilt_of_rotation(self.mount(vehicle)[:3, :3])[0])

    def mount(self, vehicle: str) -> Any:
        """Return ``T_base_optical`` (4x4) of a vehicle's camera."""
        import math
        from cvdsfm_ros.core.frames import mount_transform
        i = self.names.index(vehicle)
        xyz = self.camera_mount_xyz_m[3 * i:3 * i + 3] or (0.0, 0.0, 0.0)
        rpy = self.camera_mount_rpy_deg[3 * i:3 * i + 3] or (0.0, 0.0, 0.0)
        return mount_transform(xyz, [math.radians(v) for v in rpy])


@dataclass(frozen=True)
class TileServerConfig:
    """Parameters of the tile_server node."""

    raster_path: str = _f('', 'georeferenced satellite raster (GeoTIFF), any CRS',
                          read_only=True)
    tile_width_px: int = _f(512, 'width of served tiles', min=16, max=8192)
    tile_height_px: int = _f(512, 'height of served tiles', min=16, max=8192)
    meters_per_pixel: float = _f(0.0, 'ground sampling of served tiles (0: the raster own)',
                                 min=0.0, max=100.0)
    tile_topic: str = _f('satellite/tile', 'latched topic of the tile around the datum',
                         read_only=True)
    service_name: str = _f('satellite/get_tile', 'service answering GetTile requests',
                           read_only=True)


@dataclass(frozen=True)
class CrossViewNodeConfig:
    """Parameters of the cross_view_prior node."""

    raster_path: str = _f('', 'satellite raster read directly (empty: ask tile_server)',
                          read_only=True)
    tile_service: str = _f('satellite/get_tile', 'GetTile service of the tile_server')
    prior_topic: str = _f('cross_view/prior', 'output CrossViewPrior topic')
    search_radius_m: float = _f(150.0, 'crop half-size searched when an image has no GPS',
                                min=5.0, max=5000.0)
    ground_search_without_position: bool = _f(True, 'search a ground image with neither fix '
                                              'nor recent map pose over that crop, every yaw '
                                              '(seconds per image; false: no estimate)')
    tile_half_size_min_m: float = _f(40.0, 'smallest crop half-size around the GPS position',
                                     min=5.0, max=5000.0)
    tile_gps_sigmas: float = _f(4.0, 'crop half-size grows by this many GPS sigmas',
                                min=0.0, max=50.0)
    service_m_per_px: float = _f(0.3, 'ground sampling asked of the tile_server',
                                 min=0.01, max=100.0)
    fix_wait_s: float = _f(0.5, 'wait this long for the fix of an image\'s instant (not '
                           'once three of a vehicle\'s images found no fix of it at all)',
                           min=0.0, max=10.0)
    fix_max_age_s: float = _f(1.0, 'a fix this close in time to an image is its GPS',
                              min=0.0, max=60.0)
    map_pose_topic: str = _f('localization/camera_poses', 'the mapper\'s CameraPose topic: '
                             'a vehicle\'s newest camera pose is its coarse position when a '
                             'fix is missing (empty: not used)',
                             read_only=True)
    map_pose_max_age_s: float = _f(10.0, 'a mapper pose at most this old stands in for a fix',
                                   min=0.0, max=3600.0)
    map_pose_speed_mps: float = _f(10.0, 'position uncertainty growth per second since the '
                                   'mapper pose', min=0.0, max=500.0)
    map_pose_yaw_rate_deg_s: float = _f(20.0, 'yaw uncertainty growth per second since the '
                                        'mapper pose', min=0.0, max=720.0)
    pitch_from_map: bool = _f(True, 'ground camera pitch from the vehicle\'s newest mapper pose '
                              'when the IMU does not measure the tilt (else the mount\'s, else '
                              'crossview.ground.pitch_deg)')
    queue_size: int = _f(4, 'images waiting for estimation before the oldest is dropped',
                         min=1, max=1000)
    aerial_estimator: str = _f('aerial_homography', 'estimator for drone images',
                               read_only=True, choices=('aerial_homography', 'learned'))
    ground_estimator: str = _f('ground_bev_correlation', 'estimator for ground images',
                               read_only=True, choices=('ground_bev_correlation', 'learned'))
    serve_vehicles: Tuple[str, ...] = _f((), 'the vehicles whose images this instance '
                                         'estimates priors for (empty: all of vehicles.names; '
                                         'one instance per vehicle host: its own vehicles)',
                                         read_only=True)


@dataclass(frozen=True)
class FeatureMatcherNodeConfig:
    """Parameters of the feature_matcher node."""

    preset: str = _f('disk+lightglue', 'feature preset (extractor + matcher)', read_only=True,
                     choices=('disk+lightglue', 'aliked+lightglue', 'sift+nn',
                              'xfeat+lighterglue'))
    features_topic: str = _f('features', 'output ImageFeatures topic, for the mapper: keypoints '
                             'and scores, no descriptors (descriptor_dim 0)')
    peer_features_topic: str = _f('features/peers', 'ImageFeatures with descriptors, for the '
                                  'other instances (serve_vehicles); published only while one '
                                  'subscribes', read_only=True)
    matches_topic: str = _f('matches', 'output ImageMatches topic')
    status_topic: str = _f('feature_matcher/status', 'output FrontendStatus topic')
    queue_size: int = _f(8, 'frames waiting for extraction', min=1, max=1000)
    drop_policy: str = _f('drop_oldest', 'what to drop when the queue is full',
                          choices=('drop_oldest', 'drop_newest'))
    status_period_s: float = _f(1.0, 'status publishing period', min=0.05, max=60.0)
    max_kept_images: int = _f(500, 'earlier images kept for pair selection (the oldest are '
                              'forgotten)', min=1, max=1000000)
    serve_vehicles: Tuple[str, ...] = _f((), 'the vehicles whose images this instance extracts '
                                         'and matches (empty: all of vehicles.names); the other '
                                         'vehicles\' images are matched through their features, '
                                         'which their own instances publish on '
                                         'peer_features_topic',
                                         read_only=True)
    descriptor_wire: str = _f('compact', 'descriptors on peer_features_topic: compact (SIFT '
                              'as uint8, exactly; learned float descriptors as float16) or '
                              'float32 as extracted', choices=('compact', 'float32'))


@dataclass(frozen=True)
class TerrainConfig:
    """The terrain under the vehicles (``terrain.*``): a drone's height above ground from it."""

    dem_path: str = _f('', 'optional DEM/DSM GeoTIFF (ellipsoidal metres): the terrain under a '
                       'drone, whose fix altitude minus it is its height above ground')
    ground_height_m: float = _f(0.0, 'terrain height (map frame, up) where neither the DEM nor '
                                'ground vehicles\' fixes (altitude minus camera height) say',
                                min=-1e4, max=1e4)
    ground_camera_height_m: float = _f(2.0, 'ground cameras\' height above the terrain',
                                       min=0.0, max=100.0)


@dataclass(frozen=True)
class MapperNodeConfig:
    """Parameters of the mapper node."""

    features_topic: str = _f('features', 'input ImageFeatures topic')
    matches_topic: str = _f('matches', 'input ImageMatches topic')
    prior_topic: str = _f('cross_view/prior', 'input CrossViewPrior topic')
    camera_poses_topic: str = _f('localization/camera_poses', 'output CameraPose topic')
    pose_topic: str = _f('localization/pose', 'per-vehicle PoseWithCovarianceStamped topic')
    fix_out_topic: str = _f('localization/fix', 'per-vehicle NavSatFix of the camera')
    path_topic: str = _f('localization/path', 'per-vehicle nav_msgs/Path topic')
    points_topic: str = _f('map/points', 'latched PointCloud2 of the landmarks')
    status_topic: str = _f('mapper/status', 'output MapperStatus topic')
    points_period_s: float = _f(2.0, 'minimum period between point cloud updates',
                                min=0.1, max=3600.0)
    odom_topic: str = _f('', 'nav_msgs/Odometry under each namespace (e.g. odom): when set, TF '
                         'gets map -> <odometry frame> (REP-105) instead of map -> base_frame',
                         read_only=True)
    nav_gps_gate: float = _f(13.8, 'largest squared Mahalanobis distance (2-D, both '
                             'covariances) between a nav pose and the image\'s GNSS fix '
                             '(13.8: 99.9%; 0: no check)', min=0.0, max=1.0e6)
    nav_hold_s: float = _f(0.0, 'a pose that disagrees with its fix waits this long for a '
                           'refinement that agrees, then is published with its covariance '
                           'scaled up to the gate (0: at once; waiting trades measurements, '
                           'which a newer image may overtake, for accuracy)',
                           min=0.0, max=600.0)
    nav_order_wait_s: float = _f(3.0, 'a localized image waits on the nav topics at most this '
                                 'long (from the arrival of the older one) for older images of '
                                 'its vehicle that have no pose yet, so that they go out first '
                                 'instead of late (0: at once, older ones may then be dropped '
                                 'as late)', min=0.0, max=600.0)
    odom_max_gap_s: float = _f(0.1, 'largest time between an image and the odometry used for '
                               'its map -> odom', min=0.0, max=10.0)
    earth_frame: str = _f('earth', 'frame id of the ECEF frame for the static datum TF')
    save_dir: str = _f('', 'folder the map is saved to, replaced whole by each save (empty: '
                       'never save); a map found there at start that is not load_dir is moved '
                       'to <save_dir>.<UTC time>, a non-empty folder without a map is refused',
                       read_only=True)
    save_period_s: float = _f(5.0, 'save the map at most this often, when it changed since the '
                              'last save (so within this period of each global update; also at '
                              'shutdown; 0: only at shutdown)', min=0.0, max=86400.0)
    load_dir: str = _f('', 'map folder to load at start and continue from (the node exits '
                       'with status 2 when it cannot be read)', read_only=True)
    republish_wait_s: float = _f(5.0, 'after loading a map, its poses are published again a '
                                 'second after CameraPose has a subscriber, or after this wait',
                                 min=0.0, max=600.0)
    use_gps: bool = _f(True, 'use NavSatFix as a weak prior where no cross-view prior arrives')
    prior_wait_s: float = _f(3.0, 'how long to wait for a cross-view prior before using GPS '
                             '(not once cross_view_prior has answered "no estimate")',
                             min=0.0, max=600.0)
    fix_max_age_s: float = _f(0.6, 'a fix this close in time to an image is its GPS',
                              min=0.0, max=60.0)
    step_gather_s: float = _f(0.03, 'after the first input of a burst (an image\'s features '
                              'and its matches), wait this long for the rest before a step',
                              min=0.0, max=5.0, read_only=True)
    idle_step_after_s: float = _f(0.2, 'a step without new input (deferred updates flushed, held '
                                  'variables relinearized, marginals refreshed, GPS fallbacks '
                                  'due) runs after this long without one', min=0.01, max=60.0,
                                  read_only=True)
    slow_step_log_s: float = _f(2.0, 'a mapper step that takes longer than this is logged with '
                                'the time of each of its phases (0: never)', min=0.0, max=3600.0)


@dataclass(frozen=True)
class BagPlayerNodeConfig:
    """Parameters of the bag_player node."""

    bag_path: str = _f('', 'rosbag2 folder or .mcap / .db3 file', read_only=True)
    rate: float = _f(1.0, 'playback speed factor', min=0.01, max=1000.0)
    loop: bool = _f(False, 'restart at the end')
    start_offset_s: float = _f(0.0, 'skip this much of the bag', min=0.0, max=1e9)
    topics: Tuple[str, ...] = _f((), 'topics to play (empty: all)')
    exclude: Tuple[str, ...] = _f((), 'topics not to play')
    remap: Tuple[str, ...] = _f((), "remappings 'old:=new'")
    clock: bool = _f(True, 'publish /clock for use_sim_time')
    wait_for_subscribers_s: float = _f(0.0, 'wait this long for subscribers before playing',
                                       min=0.0, max=600.0)
    wait_for_nodes: Tuple[str, ...] = _f((), 'while waiting, count only subscriptions of these '
                                             'nodes (names; empty: any subscriber), and wait '
                                             'until each of them subscribes to a played topic')


@dataclass(frozen=True)
class BagPlayerOptions:
    """Publishing and lifetime options of the bag_player node (besides BagPlayerNodeConfig)."""

    qos_depth: int = _f(100, 'publisher queue depth', min=1, max=100000)
    best_effort: bool = _f(False, 'publish best effort (sensor data) instead of reliable')
    clock_rate_hz: float = _f(100.0, '/clock rate between messages', min=1.0, max=10000.0)
    start_delay_s: float = _f(0.0, 'wait this long after creating publishers', min=0.0,
                              max=600.0)
    exit_when_done: bool = _f(True, 'shut the node down when playback ends')
    progress: bool = _f(False, 'print a progress line on stderr')
    shift_stamps_per_loop: bool = _f(False, 'with loop: move header stamps and /clock past the '
                                     'previous pass on every pass')
    loop_gap_s: float = _f(1.0, 'with shift_stamps_per_loop: bag time between two passes',
                           min=0.001, max=3600.0)
    max_message_bytes: int = _f(0, 'refuse (skip, count) messages above this serialized size; '
                                '0: the largest maxMessageSize of the Fast DDS profile in use',
                                min=0)


# Core configs that nodes declare under a prefix: (prefix, module, class name).
CORE_CONFIGS = {
    'feature_matcher': [('features.', 'cvdsfm_ros.core.features.config', 'FeatureConfig'),
                        ('pairs.', 'cvdsfm_ros.core.features.config', 'PairConfig')],
    'cross_view_prior': [
        ('crossview.aerial.', 'cvdsfm_ros.core.crossview.config', 'AerialConfig'),
        ('crossview.ground.', 'cvdsfm_ros.core.crossview.config', 'GroundConfig')],
    'mapper': [('mapping.', 'cvdsfm_ros.core.mapping', 'MapperConfig')],
}


# The configs a node applies when they are set at runtime (node -> prefixes); every other
# parameter, and a field marked read_only, is declared read-only (it is read at start-up).
LIVE_CONFIGS: Dict[str, Tuple[str, ...]] = {
    'tile_server': ('',),
    'feature_matcher': ('pairs.',),
    'mapper': ('mapping.',),
}


def is_live(node: str, prefix: str, f: Any) -> bool:
    """Whether a node applies parameter ``prefix + f.name`` when it is set at runtime."""
    return prefix in LIVE_CONFIGS.get(node, ()) and not f.metadata.get('read_only', False)


def node_parameters() -> Dict[str, List[Tuple[str, type]]]:
    """Return per node the (prefix, config class) pairs it declares, core configs included."""
    out: Dict[str, List[Tuple[str, type]]] = {
        'tile_server': [('', TileServerConfig), ('datum.', DatumConfig)],
        'cross_view_prior': [('', CrossViewNodeConfig), ('datum.', DatumConfig),
                             ('vehicles.', VehiclesConfig), ('terrain.', TerrainConfig)],
        'feature_matcher': [('', FeatureMatcherNodeConfig), ('vehicles.', VehiclesConfig),
                            ('datum.', DatumConfig), ('terrain.', TerrainConfig)],
        'mapper': [('', MapperNodeConfig), ('datum.', DatumConfig),
                   ('vehicles.', VehiclesConfig)],
        'bag_player': [('', BagPlayerNodeConfig)],
    }
    out['bag_player'].append(('', BagPlayerOptions))
    for node, entries in CORE_CONFIGS.items():
        for prefix, module, name in entries:
            try:
                cls = getattr(importlib.import_module(module), name)
            except (ImportError, AttributeError):
                continue  # that part of the core is not installed
            out[node].append((prefix, cls))
    return out
