"""Configuration of the incremental mapper (one frozen dataclass, units in field names)."""

from __future__ import annotations

from dataclasses import dataclass

from cvdsfm_ros.core.config import cfg_field


_f = cfg_field  # field with help text, range and choices metadata


@dataclass(frozen=True)
class MapperConfig:
    """Parameters of :class:`cvdsfm_ros.core.mapping.Mapper`."""

    use_prior_factors: bool = _f(True, 'priors as factors (full system); false = Variant A: '
                                       'local map, Sim(3)-aligned to the priors for output',
                                 read_only=True)
    # initialization
    init_min_inliers: int = _f(30, 'essential-matrix inliers needed by the initial pair', 8)
    init_min_baseline_sigmas: float = _f(2.0, 'prior baseline of the initial pair in prior sigmas '
                                         '(geo frame: the priors set its scale)', 0.0, 100.0)
    init_min_tri_angle_deg: float = _f(1.0, 'median triangulation angle of the initial pair',
                                       0.0, 30.0)
    init_max_pairs: int = _f(10, 'candidate initial pairs tried per step', 1)
    seed_new_maps: bool = _f(True, 'geo frame: when waiting images cannot join the map, start '
                                   'another piece from a fresh initial pair (pieces share the '
                                   'geo frame through their priors and join when matches '
                                   'connect them)')
    essential_max_error_px: float = _f(4.0, 'RANSAC threshold of the essential matrix', 0.1)
    # registration
    min_pnp_inliers: int = _f(15, 'PnP inliers needed to register an image', 6)
    min_pnp_inlier_ratio: float = _f(0.25, 'PnP inlier ratio needed to register', 0.0, 1.0)
    pnp_max_error_px: float = _f(4.0, 'RANSAC threshold of PnP', 0.1)
    min_prior_confidence: float = _f(0.0, 'priors with lower confidence are ignored', 0.0, 1.0)
    min_correspondences: int = _f(20, '2D-3D correspondences to try PnP', 6)
    max_prior_mahalanobis_sq: float = _f(25.0, 'reject a PnP pose whose x/y/yaw disagrees '
                                               'with the prior beyond this squared distance', 1.0)
    trust_pnp_inliers: int = _f(40, 'a PnP pose with this many inliers that agrees with the '
                                    'image GPS registers even when the cross-view prior '
                                    'disagrees; that prior is left out (0 = never)', 0)
    trust_map_neighbors: int = _f(3, 'a PnP pose with trust_map_pnp_inliers inliers also '
                                     'overrules a prior and a GPS fix that disagree with it '
                                     'where the fix stands out of the map (a multipath fix): '
                                     'compared with this many registered images that share '
                                     'most matches with it, the difference of their fixes '
                                     'disagrees with that of their poses (0 = never)', 0)
    trust_map_pnp_inliers: int = _f(100, 'PnP inliers needed to overrule a fix that stands '
                                         'out of the map (trust_map_neighbors; 0 = never)', 0)
    relative_gate_sq: float = _f(9.21, 'squared Mahalanobis distance (x/y, median over those '
                                       'images) beyond which a fix stands out (chi-square, '
                                       '2 DoF, 99%)', 0.0)
    revisit_radius_m: float = _f(0.5, 'an image whose PnP pose lies this close to a registered '
                                      'image of its camera (and within revisit_angle_deg) is '
                                      'localized against the map, not added: bounded memory '
                                      'on revisits (0 = every image joins the map)', 0.0)
    revisit_angle_deg: float = _f(10.0, 'orientation difference to that image, at most', 0.0,
                                  180.0)
    revisit_keep_images: int = _f(200, 'newest localized images whose keypoint-landmark table '
                                       'stays for later matches (older keep their pose)', 0)
    prior_only_keep_images: int = _f(500, 'newest prior-only images whose keypoints and '
                                          'matches stay so they can register later (older '
                                          'keep their prior-only pose)', 0)
    retry_after_registrations: int = _f(5, 'retry a failed image after this many new '
                                           'registrations (or 20% more correspondences)', 1)
    nbv_num_candidates: int = _f(3, 'candidates per step for which PnP (and Unc) is computed',
                                 1)
    nbv_lambda: float = _f(1.0, 'weight of Unc (trace of the PnP position covariance, m^2) '
                                'in the next-best-view score', 0.0)
    nbv_track_len_cap: int = _f(3, 'feature weight w_j = min(track length, cap) / cap', 1)
    max_registrations_per_step: int = _f(50, 'images registered per step() at most', 1)
    prior_only_after_steps: int = _f(1, 'steps an image with a prior waits for matches before '
                                        'it is placed from its prior alone', 0)
    refine_focal: bool = _f(True, 'geo frame: estimate the focal length of a camera without '
                                  'CameraInfo (f_init = 1.2 max(W, H)) by batch adjustment')
    focal_first_at_images: int = _f(10, 'registered images of such a camera before its first '
                                        'focal estimate (again at each doubling)', 2)
    focal_update_ratio: float = _f(0.02, 'relative focal change that rebuilds the factors',
                                   0.0, 1.0)
    # triangulation and outliers
    max_new_landmarks_per_image: int = _f(
        0, 'new landmarks a registered image adds at most, spread over the image, the longest '
        'tracks first (0 = all): fewer landmarks make every iSAM2 update cheaper (default '
        'world at 400: 0.87x the mapper time, same accuracy; at 250: 0.6x, aligned mean +10%; '
        'the real dev set at 400: GPS seeds 0 and 1 the same, seed 2 36 instead of 38 '
        'registered, 2.14 instead of 2.02 m)', 0)
    min_tri_angle_deg: float = _f(1.5, 'minimum triangulation angle of a new landmark', 0.0)
    max_reproj_px: float = _f(4.0, 'landmark observations with larger error are dropped', 0.5)
    merge_max_reproj_px: float = _f(4.0, 'two landmarks that matches show to be one merge where '
                                         'every observation of the one reprojects this close '
                                         'at the other (where two pieces meet they lie apart by '
                                         'their priors: on the test world 1 merge at 4 px, 214 '
                                         'at 8 and half the error; on the tiny world at 8 the '
                                         'ground horizontal median 0.73 instead of 0.45 m)', 0.5)
    landmark_prior_sigma_m: float = _f(1000.0, 'sigma of a weak prior holding each new '
                                               'landmark where it was triangulated, so that one '
                                               'left with degenerate views never makes the '
                                               'system indeterminate (0 = none); thousands of '
                                               'them at 100 m held a map piece at the scale it '
                                               'was first triangulated at (default world: '
                                               'aligned mean 0.96 m, at 1000 m 0.76 m)', 0.0)
    merge_landmarks: bool = _f(True, 'merge landmarks that new matches show to be one point '
                                     '(where map pieces meet)')
    max_track_len: int = _f(50, 'union-find tracks longer than this are split', 2)
    pixel_sigma_px: float = _f(1.0, 'reprojection noise sigma', 0.01, read_only=True)
    huber_k: float = _f(1.345, 'Huber threshold in sigmas for reprojection factors', 0.1,
                        read_only=True)
    # priors (paper's L_T)
    lambda_t: float = _f(1.0, 'scale of the x/y/yaw prior information', 0.0)
    lambda_R: float = _f(0.1, 'scale of the relative-yaw prior information', 0.0)  # noqa
    lambda_m: float = _f(0.1, 'scale of the relative-motion (x/y) prior information', 0.0)
    alpha: float = _f(0.01, 'w_i = 1 / (1 + alpha N_matches_i)', 0.0)
    beta: float = _f(0.01, 'w_ij = 1 / (1 + beta N_matches_ij)', 0.0)
    ground_height_m: float = _f(0.0, 'terrain height (ENU up) where neither a DEM nor the data '
                                     '(GPS altitudes of ground cameras, drone GPS minus AGL) '
                                     'say otherwise', -1e4, 1e4, read_only=True)
    terrain_radius_m: float = _f(30.0, 'terrain heights from the data: samples weigh in by '
                                       'exp(-d^2 / 2 r^2) of their horizontal distance', 1.0,
                                 read_only=True)
    terrain_floor_sigma_m: float = _f(0.5, 'least uncertainty of a terrain height from the '
                                           'data (slopes, mounting heights)', 0.01, read_only=True)
    ground_camera_height_m: float = _f(2.0, 'ground camera height above terrain', 0.0)
    ground_z_sigma_m: float = _f(2.0, 'weak z prior sigma, ground cameras', 0.01)
    ground_pitch_deg: float = _f(0.0, 'nominal pitch below horizon, ground cameras', -90, 90)
    ground_tilt_sigma_deg: float = _f(10.0, 'weak roll/pitch prior sigma, ground', 0.1)
    aerial_altitude_m: float = _f(60.0, 'nominal aerial camera height above terrain', 0.0)
    aerial_z_sigma_m: float = _f(50.0, 'weak z prior sigma, aerial cameras without an AGL '
                                       'altitude', 0.01)
    aerial_agl_sigma_m: float = _f(2.0, 'sigma of a drone\'s altitude above ground (AGL, e.g. '
                                        'a rangefinder) against the terrain', 0.01)
    aerial_relative_altitude_sigma_m: float = _f(
        1.0, 'sigma of a drone\'s altitude above its take-off point (barometric, e.g. DJI '
        'RelativeAltitude)', 0.01)
    aerial_takeoff_sigma_m: float = _f(
        5.0, 'sigma of a drone\'s take-off point height against the terrain under its camera '
        '(a weak prior; the flight\'s GPS and the map set it)', 0.01)
    aerial_pitch_deg: float = _f(90.0, 'nominal pitch below horizon, aerial (90 = nadir)',
                                 -90, 90)
    aerial_tilt_sigma_deg: float = _f(40.0, 'weak roll/pitch prior sigma, aerial', 0.1)
    measured_tilt_sigma_deg: float = _f(2.0, 'roll/pitch prior sigma of an image whose '
                                        'attitude was measured (gimbal or IMU), either kind',
                                        0.1)
    gauge_sigma: float = _f(1e-4, 'sigma of the gauge priors of a local (Variant A) map', 1e-9)
    align_min_priors: int = _f(3, 'priors/GPS needed for the Sim(3) alignment (Variant A)', 3)
    align_min_spread_m: float = _f(5.0, 'RMS spread of those positions needed', 0.0)
    # iSAM2
    relinearize_threshold: float = _f(0.01, 'iSAM2 relinearizeThreshold', 0.0, read_only=True)
    landmark_relinearize_threshold_m: float = _f(0.1, 'iSAM2 relinearize threshold of '
                                                      'landmarks (0 = same as poses)', 0.0,
                                                 read_only=True)
    relinearize_translation_m: float = _f(0.05, 'iSAM2 relinearize threshold of pose '
                                                'translations (0 = same as rotations)', 0.0,
                                          read_only=True)
    relinearize_skip: int = _f(1, 'iSAM2 relinearizeSkip', 1, read_only=True)
    landmarks_before_poses: bool = _f(True, 'iSAM2 ordering: landmarks eliminated before poses '
                                            '(Schur order; smaller root, cheaper marginals '
                                            'once loops close)', read_only=True)
    rebuild_above_landmarks: int = _f(3000, 'an iSAM2 update that would re-eliminate m of the '
                                            'map\'s n landmarks is made as a batch rebuild at '
                                            'the current estimate when m (1 - m / 2n) exceeds '
                                            'this (GTSAM detaches re-eliminated cliques in '
                                            'about m (n - m / 2) steps, a rebuild costs about '
                                            'n; 0 = never)', 0, read_only=True)
    extra_updates: int = _f(0, 'extra iSAM2 update() calls per step', 0)
    post_updates: int = _f(1, 'extra iSAM2 update() calls after each factor addition', 0,
                           read_only=True)
    far_relinearize_factor: float = _f(5.0, 'local relinearization: poses outside the new '
                                            'factors are relinearized only once their rotation '
                                            'delta passes this many thresholds (0 = off, '
                                            'plain iSAM2)', 0.0, read_only=True)
    far_relinearize_translation_m: float = _f(1.0, 'local relinearization: translation delta '
                                                   'that releases a held pose or landmark',
                                              0.0, read_only=True)
    global_update_fraction: float = _f(0.05, 'deferred iSAM2 updates: a registered image is '
                                             'refined locally (its pose and new landmarks, the '
                                             'map held) and the factors of new images go to '
                                             'iSAM2 together once they reach this fraction of '
                                             'the images in it, or at an idle step (0 = every '
                                             'image at once, plain iSAM2)', 0.0, 10.0,
                                       read_only=True)
    global_update_behind_factor: float = _f(
        3.0, 'while new input waits for the mapper (a live node behind its input), a global '
        'update waits for this many times global_update_fraction: the waiting images register '
        'first (1 = never wait; offline nothing waits)', 1.0, 100.0)
    local_refine_iterations: int = _f(5, 'LM iterations of that local refinement', 1)
    global_update_post_updates: int = _f(1, 'extra iSAM2 update() calls after a global update '
                                            '(the new variables arrive locally refined)', 0)
    global_update_post_updates_max_poses: int = _f(
        300, 'those extra calls run while iSAM2 holds up to this many poses; in a larger map '
             'a global update brings a few percent of it, locally refined, and they cost more '
             'than the update itself (idle steps still relinearize everything)', 0)
    global_update_post_updates_behind_max_poses: int = _f(
        50, 'the same bound while many images wait for the mapper (a live node far behind its '
            'input, see global_update_post_updates_behind_images): larger maps leave the '
            'extra calls to the next idle step', 0)
    global_update_post_updates_behind_images: int = _f(
        8, 'the extra calls are left out (past global_update_post_updates_behind_max_poses) '
           'only while more images than this wait for the mapper. Run 4 images behind its '
           'input (bench/behind.py) the default world placed 1.18 m off (aligned mean) when '
           'they were left out there, 0.72 m with them (offline 0.71), for 1.35x the mapper '
           'time; far behind, the time goes to the waiting images first', 0)
    settle_updates: int = _f(2, 'iSAM2 update() calls of an idle step that relinearizes the '
                                'held variables (each relinearizes every variable past the '
                                'iSAM2 thresholds: in a large map the costliest update there '
                                'is; 1 on the default world: 0.75x the time, 189 instead of 196 '
                                'registered, aligned mean 1.13 instead of 0.96 m)', 1)
    batch_every_n_images: int = _f(0, 'full LM refinement every n registrations (0 = never)', 0)
    batch_max_iterations: int = _f(20, 'iterations of the batch LM refinement', 1)
    compute_covariance: bool = _f(True, 'marginal covariances in poses()')
    anchor_sigma_m: float = _f(0.5, 'sigma of the map frame\'s anchoring common to every pose '
                                    '(a GNSS bias, the raster\'s georeferencing), which the '
                                    'marginals, with each fix and prior independent, leave out: '
                                    'added to each published position variance (x, y, z)', 0.0)
    joint_marginals_max_poses: int = _f(1000, 'with deferred updates: the marginals of all '
                                              'poses in one pass after each global update, up '
                                              'to this many poses (two dense (6 n)^2 '
                                              'matrices; beyond it the last pass stays and '
                                              'poses new since keep their deferred covariance; '
                                              '0: iSAM2 pose by pose, refreshed as below)', 0,
                                              read_only=True)
    joint_marginals_growth: float = _f(0.25, 'that pass runs again once the poses in iSAM2 grew '
                                             'by this fraction since the last one (or after a '
                                             'rebuild, not a batch update); between passes a '
                                             'pose keeps its last marginal, or the covariance '
                                             'it had before joining iSAM2 (both err on the '
                                             'large side; 0 = a pass after every iSAM2 '
                                             'change)', 0.0, read_only=True)
    joint_marginals_every_update_max_poses: int = _f(
        50, 'up to this many poses the pass runs after every iSAM2 change', 0, read_only=True)
    covariance_refresh_per_step: int = _f(2, 'cached marginals recomputed per step besides '
                                             'new poses: stale ones (touched by new factors) '
                                             'first, then the oldest', 0)
    covariance_refresh_idle: int = _f(20, 'cached marginals recomputed per idle step (one '
                                          'that added nothing)', 0)
    max_rebuilds_per_step: int = _f(3, 'iSAM2 rebuilds after exceptions per update', 1,
                                    read_only=True)
    seed: int = _f(0, 'RANSAC seed (deterministic runs)')
