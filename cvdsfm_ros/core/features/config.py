"""Configuration of the feature front end (extraction, matching, verification, pairs)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class FeatureConfig:
    """Settings of one extraction + matching pipeline; units are in the field names."""

    max_image_size_px: int = field(default=1024, metadata={
        'help': 'longest image side given to the network (0 keeps the original size)',
        'min': 0, 'max': 8192})
    max_keypoints: int = field(default=2048, metadata={
        'help': 'keypoints kept per image (strongest first)', 'min': 16, 'max': 65536})
    device: str = field(default='cpu', metadata={
        'help': 'torch device of the networks', 'choices': ('cpu', 'cuda')})
    num_threads: int = field(default=2, metadata={
        'help': 'CPU threads of torch (the learned features; 0 leaves the library default)',
        'min': 0, 'max': 256})
    opencv_threads: int = field(default=1, metadata={
        'help': "threads of OpenCV's own parallel loops (SIFT, warps, RANSAC), set for the "
                'process; 0 leaves the library default (all cores). On 2 cores SIFT on a '
                '960x540 image took as long with 2 threads as with 1, for 1.4-1.5x the CPU',
        'min': 0, 'max': 256})
    weights_dir: str = field(default='', metadata={
        'help': 'folder holding the pretrained weights (flat or $TORCH_HOME layout); '
                'empty: the torch hub cache, then the scm_* wheels, then a download'})
    allow_download: bool = field(default=True, metadata={
        'help': 'download missing weights with kornia (needs internet)'})
    sift_ratio: float = field(default=0.8, metadata={
        'help': 'Lowe ratio of the SIFT mutual nearest-neighbour matcher', 'min': 0.1, 'max': 1.0})
    sift_contrast_threshold: float = field(default=0.02, metadata={
        'help': 'OpenCV SIFT contrast threshold', 'min': 0.0, 'max': 1.0})
    disk_nms_window_px: int = field(default=5, metadata={
        'help': 'DISK non-maximum suppression window', 'min': 1, 'max': 31})
    aliked_model: str = field(default='aliked-n16', metadata={
        'help': 'ALIKED backbone',
        'choices': ('aliked-n16', 'aliked-n16rot', 'aliked-n32', 'aliked-t16')})
    aliked_detection_threshold: float = field(default=0.0, metadata={
        'help': 'ALIKED score threshold; <= 0 keeps the max_keypoints strongest maxima',
        'min': -1.0, 'max': 1.0})
    lightglue_filter_threshold: float = field(default=0.1, metadata={
        'help': 'LightGlue match confidence threshold', 'min': 0.0, 'max': 1.0})
    lightglue_depth_confidence: float = field(default=0.95, metadata={
        'help': 'LightGlue early stopping (-1 disables)', 'min': -1.0, 'max': 1.0})
    lightglue_width_confidence: float = field(default=0.99, metadata={
        'help': 'LightGlue point pruning (-1 disables)', 'min': -1.0, 'max': 1.0})
    ransac_method: str = field(default='magsac', metadata={
        'help': "USAC variant of the two-view check: 'magsac' (MAGSAC++) or 'lo_ransac' "
                "(OpenCV USAC_DEFAULT: 1.7x faster on the default world, which it placed less "
                "well, aligned mean 1.25 instead of 0.96 m; it accepts more weak pairs)",
        'choices': ('magsac', 'lo_ransac')})
    ransac_max_error_px: float = field(default=2.0, metadata={
        'help': 'USAC inlier threshold (epipolar distance or transfer error)',
        'min': 0.1, 'max': 50.0})
    ransac_confidence: float = field(default=0.9999, metadata={
        'help': 'USAC confidence', 'min': 0.5, 'max': 0.999999})
    ransac_max_iterations: int = field(default=10000, metadata={
        'help': 'USAC iteration cap', 'min': 10, 'max': 1000000})
    min_inliers: int = field(default=15, metadata={
        'help': 'fewer verified inliers than this reject the pair', 'min': 0, 'max': 100000})


@dataclass(frozen=True)
class PairConfig:
    """Settings of the candidate pair selection for a newly arrived image."""

    k_max: int = field(default=10, metadata={
        'help': 'candidate images matched against each new image', 'min': 1, 'max': 1000})
    max_distance_m: float = field(default=150.0, metadata={
        'help': 'largest prior/GPS distance between camera centres', 'min': 0.0})
    max_view_angle_deg: float = field(default=100.0, metadata={
        'help': 'largest angle between viewing directions (ground-to-aerial is ~90)',
        'min': 0.0, 'max': 180.0})
    ground_plane_gsd_m: float = field(default=0.05, metadata={
        'help': 'also match bird\'s-eye views (images rectified onto the ground plane by their '
                'gimbal/IMU tilt and height) at this ground sampling distance, SIFT; '
                '0 = off', 'min': 0.0, 'max': 1.0, 'read_only': True})
    ground_plane_min_tilt_deg: float = field(default=20.0, metadata={
        'help': 'bird\'s-eye views are matched for pairs in which one camera looks this far '
                'or more from nadir (nadir pairs match well as they are)',
        'min': 0.0, 'max': 90.0})
    ground_plane_near_m: float = field(default=2.0, metadata={
        'help': 'bird\'s-eye views: nearest ground kept, from the nadir point', 'min': 0.0})
    ground_plane_far_m: float = field(default=15.0, metadata={
        'help': 'bird\'s-eye views of ground cameras: farthest ground kept', 'min': 0.1})
    ground_plane_aerial_far_m: float = field(default=30.0, metadata={
        'help': 'bird\'s-eye views of aerial cameras: farthest ground kept', 'min': 0.1})
