"""Frozen configuration dataclasses of the cross-view estimators (units in field names)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Tuple

from cvdsfm_ros.core.config import cfg_field


_f = cfg_field  # field with help text, range and choices metadata


@dataclass(frozen=True)
class AerialConfig:
    """Drone (nadir / oblique) image against a satellite tile: features + homography."""

    feature_pipeline: str = _f('auto', "'auto' (front end if present, else OpenCV SIFT), "
                               "'cv2_sift', or a cvdsfm_ros.core.features pipeline name")
    max_keypoints: int = _f(8000, 'features per image', 64, 65536)
    sift_ratio: float = _f(0.9, 'Lowe ratio of the built-in SIFT matcher', 0.1, 1.0)
    match_scale: float = _f(1.5, 'match at tile m/px divided by this (upsampled tile)',
                            1.0, 4.0)
    max_match_scale: float = _f(2.0, 'upper limit of the adaptive tile upsampling', 1.0, 8.0)
    min_canvas_px: int = _f(480, 'upsample the tile until the image footprint spans this',
                            64, 4096)
    ransac_reproj_px: float = _f(3.0, 'RANSAC threshold in tile pixels', 0.5, 20.0)
    ransac_iterations: int = _f(5000, 'RANSAC iterations', 100, 100000)
    min_inliers: int = _f(12, 'fewer homography inliers: no confident estimate', 4, 10000)
    min_inlier_ratio: float = _f(0.08, 'lower inlier share: no confident estimate', 0.0, 1.0)
    max_scale_error: float = _f(1.6, 'homography scale vs altitude/focal ratio allowed',
                                1.0, 10.0)
    oblique_threshold_deg: float = _f(5.0, 'tilt above which ground-plane PnP is used',
                                      0.0, 90.0)
    rotations_without_heading: int = _f(1, 'de-rotations tried without a heading (4 for '
                                        'rotation-variant features)', 1, 8)
    tilt_hypotheses_deg: Tuple[float, ...] = _f(
        (0.0, 45.0), 'camera tilts from nadir tried for the ortho rectification', 0.0, 80.0)
    enough_inliers: int = _f(50, 'stop trying hypotheses at this many inliers', 4, 100000)
    max_tilt_error_deg: float = _f(10.0, 'refuse a homography whose camera tilt is further '
                                   'from a measured one (gimbal, IMU); 0: off', 0.0, 90.0)
    refine_min_tilt_change_deg: float = _f(3.0, 're-rectify when the tilt found differs more',
                                           0.0, 90.0)
    up_yaw_below_tilt_deg: float = _f(20.0, 'below this tilt yaw is the image up direction',
                                      0.0, 90.0)
    refine_rectification: bool = field(default=True, metadata={
        'help': 're-rectify with the first pose and match again'})
    max_range_factor: float = _f(3.0, 'rectify ground up to this many altitudes away',
                                 0.5, 50.0)
    max_canvas_px: int = _f(1600, 'largest side of the rectified image', 64, 8192)
    gps_gate_sigmas: float = _f(5.0, 'reject estimates this many GPS sigmas away (0: off)',
                                0.0, 100.0)
    covariance_scale: float = _f(4.0, 'calibration factor on the propagated covariance',
                                 0.01, 1000.0)
    sigma_floor_xy_m: float = _f(0.5, 'added standard deviation of x and y, metres',
                                 0.0, 100.0)
    sigma_floor_yaw_rad: float = _f(0.01, 'added standard deviation of yaw, radians',
                                    0.0, 3.2)
    confidence_inliers: float = _f(40.0, 'inlier count giving confidence 1 - 1/e', 1.0, 1e4)
    default_altitude_m: float = _f(40.0, 'altitude above ground when none is given',
                                   1.0, 10000.0)
    bev_fallback_range_m: float = _f(30.0, 'an image the homography gives no estimate for, '
                                     'with a measured tilt and height above the ground, is '
                                     'correlated as a bird\'s-eye view (a ground view\'s '
                                     'estimator) out to this ground distance; 0: off',
                                     0.0, 500.0)


@dataclass(frozen=True)
class GroundConfig:
    """Ground image: bird's-eye view by ground-plane homography + dense correlation."""

    camera_height_m: float = _f(1.6, 'camera height above ground when none is given',
                                0.1, 100.0)
    pitch_deg: float = _f(0.0, 'camera pitch, positive looking down', -45.0, 89.0)
    bev_range_m: float = _f(20.0, 'farthest ground distance projected into the BEV',
                            2.0, 500.0)
    bev_short_range_m: float = _f(12.0, 'shorter BEV, tried beside bev_range_m (the smaller '
                                  'x/y covariance wins), alone when the pitch is not '
                                  'measured; 0: off',
                                  0.0, 500.0)
    bev_near_m: float = _f(2.0, 'nearest ground distance projected', 0.0, 100.0)
    yaw_step_deg: float = _f(2.0, 'yaw search step', 0.1, 45.0)
    yaw_search_sigmas: float = _f(3.0, 'yaw window = heading +- this many sigmas', 0.5, 10.0)
    default_heading_sigma_deg: float = _f(180.0, 'yaw uncertainty when none is given',
                                          1.0, 180.0)
    default_gps_sigma_m: float = _f(10.0, 'position uncertainty when none is given',
                                    0.1, 1000.0)
    search_sigmas: float = _f(3.0, 'translation window = gps +- this many sigmas', 0.5, 10.0)
    blur_px: float = _f(1.0, 'Gaussian blur before gradients, pixels', 0.0, 10.0)
    temperature: float = _f(0.03, 'softmax temperature on NCC scores', 1e-4, 1.0)
    min_peak_ncc: float = _f(0.4, 'lower best NCC: no confident estimate', -1.0, 1.0)
    min_peak_margin: float = _f(0.08, 'best minus best-elsewhere NCC needed by a search over the '
                                'whole raster (no position)', 0.0, 2.0)
    window_min_peak_margin: float = _f(0.0, 'the same within a GPS window, where the estimate is '
                                       'fused with the GPS: a repeated pattern widens its '
                                       'covariance instead', 0.0, 2.0)
    exclusion_radius_m: float = _f(3.0, 'second peak searched beyond this distance',
                                   0.1, 100.0)
    exclusion_yaw_deg: float = _f(20.0, '... or beyond this yaw difference', 1.0, 180.0)
    min_valid_fraction: float = _f(0.05, 'BEV share with satellite data needed', 0.0, 1.0)
    sigma_floor_xy_m: float = _f(0.5, 'added standard deviation of x and y', 0.0, 100.0)
    sigma_floor_yaw_rad: float = _f(0.02, 'added standard deviation of yaw', 0.0, 3.2)
    threads: int = _f(2, 'threads scoring the yaw hypotheses', 1, 64)


@dataclass(frozen=True)
class LearnedConfig:
    """The compact geometry-guided cross-view network (after Shi et al., ICCV 2023)."""

    checkpoint_path: str = _f('', 'trained weights (.pt); required by the estimator')
    feature_channels: int = _f(32, 'backbone output channels', 4, 512)
    ground_size_px: int = _f(128, 'ground image resized to this width', 32, 1024)
    sat_size_px: int = _f(128, 'satellite crop side fed to the network', 32, 1024)
    sat_m_per_px: float = _f(0.5, 'metres per satellite input pixel', 0.01, 10.0)
    bev_cells: int = _f(32, 'overhead feature map side (cells)', 8, 256)
    attention_heads: int = _f(4, 'heads of the attention block', 1, 16)
    camera_height_m: float = _f(1.6, 'camera height when none is given', 0.1, 100.0)
    correlation_scale: float = _f(20.0, 'logit per unit of mean cosine correlation',
                                  0.1, 1000.0)
    min_confidence: float = _f(0.2, 'peak probability below which no estimate is given',
                               0.0, 1.0)
    learning_rate: float = _f(1e-3, 'Adam learning rate', 1e-6, 1.0)
    batch_size: int = _f(8, 'training batch size', 1, 256)
    seed: int = _f(0, 'training seed', 0, 2 ** 31 - 1)
