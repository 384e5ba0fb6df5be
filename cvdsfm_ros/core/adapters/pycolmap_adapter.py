"""Everything the package needs from pycolmap (4.x API), in one module.

Geometry estimators return plain numpy: ``T_cam_world`` 4x4 for absolute poses,
``T_cam2_cam1`` 4x4 with a unit baseline for relative poses. cv2 serves as fallback.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np
import pycolmap

LOG = logging.getLogger(__name__)


def camera(cam_id: int, K: np.ndarray, width_px: int, height_px: int) -> pycolmap.Camera:  # noqa
    """Create a PINHOLE camera."""
    return pycolmap.Camera(model='PINHOLE', width=int(width_px), height=int(height_px),
                           params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=int(cam_id))


def _to4(rigid) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = np.asarray(rigid.matrix())
    return T


def relative_pose(uv1: np.ndarray, uv2: np.ndarray, cam1: pycolmap.Camera,
                  cam2: pycolmap.Camera, max_error_px: float, seed: int
                  ) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """Essential matrix (LO-RANSAC) + cheirality decomposition -> (T_cam2_cam1, inliers)."""
    opts = pycolmap.RANSACOptions()
    opts.max_error = float(max_error_px)
    opts.random_seed = int(seed)
    try:
        r = pycolmap.estimate_essential_matrix(uv1, uv2, cam1, cam2, opts)
    except (RuntimeError, ValueError) as e:
        LOG.debug('pycolmap essential failed: %s', e)
        r = None
    if r is None:
        return None
    return _to4(r['cam2_from_cam1']), np.asarray(r['inlier_mask'], dtype=bool)


def absolute_pose(uv: np.ndarray, xyz: np.ndarray, cam: pycolmap.Camera, max_error_px: float,
                  seed: int) -> Optional[Dict[str, np.ndarray]]:
    """Estimate an absolute pose (PnP) with LO-RANSAC and refinement.

    Returns {'T_cam_world', 'inliers', 'cov6'} (cov6: [rot, trans] of cam_from_world, may be
    None), or None when no pose was found.
    """
    eo = pycolmap.AbsolutePoseEstimationOptions()
    eo.ransac.max_error = float(max_error_px)
    eo.ransac.random_seed = int(seed)
    try:
        r = pycolmap.estimate_and_refine_absolute_pose(
            np.ascontiguousarray(uv, dtype=float), np.ascontiguousarray(xyz, dtype=float), cam,
            eo, pycolmap.AbsolutePoseRefinementOptions(), True)
    except (RuntimeError, ValueError) as e:
        LOG.debug('pycolmap PnP failed (%s), trying cv2', e)
        return _cv2_pnp(uv, xyz, cam, max_error_px)
    if r is None:
        return None
    cov = r.get('covariance')
    return {'T_cam_world': _to4(r['cam_from_world']),
            'inliers': np.asarray(r['inlier_mask'], dtype=bool),
            'cov6': None if cov is None else np.asarray(cov)}


def refine_focal(uv: np.ndarray, xyz: np.ndarray, cam: pycolmap.Camera, max_error_px: float,
                 seed: int) -> Optional[float]:
    """Focal length (px, mean of fx and fy) that PnP + refinement finds for these points.

    For a camera without a calibration: the points should be inliers of an earlier PnP.
    Returns None when no pose was found.
    """
    cam = pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height,
                          params=np.array(cam.params), camera_id=cam.camera_id)
    eo = pycolmap.AbsolutePoseEstimationOptions()
    eo.ransac.max_error = float(max_error_px)
    eo.ransac.random_seed = int(seed)
    ro = pycolmap.AbsolutePoseRefinementOptions()
    ro.refine_focal_length = True
    try:
        r = pycolmap.estimate_and_refine_absolute_pose(
            np.ascontiguousarray(uv, dtype=float), np.ascontiguousarray(xyz, dtype=float), cam,
            eo, ro, False)
    except (RuntimeError, ValueError) as e:
        LOG.debug('pycolmap focal refinement failed: %s', e)
        return None
    if r is None:
        return None
    return float(np.mean(np.asarray(cam.params)[:2]))


def _cv2_pnp(uv, xyz, cam, max_error_px) -> Optional[Dict[str, np.ndarray]]:
    K = cam.calibration_matrix()
    ok, rvec, tvec, inl = cv2.solvePnPRansac(xyz.astype(np.float64), uv.astype(np.float64), K,
                                             None, reprojectionError=max_error_px)
    if not ok or inl is None:
        return None
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    mask = np.zeros(len(uv), bool)
    mask[inl.ravel()] = True
    return {'T_cam_world': T, 'inliers': mask, 'cov6': None}


def write_model(path: Path, cameras: Sequence[Tuple[int, np.ndarray, int, int]],
                images: Sequence[Tuple[int, str, int, np.ndarray, np.ndarray]],
                points: Sequence[Tuple[np.ndarray, List[Tuple[int, int]]]]) -> None:
    """Write a COLMAP model (binary) to ``path``.

    cameras: (cam_id, K, width, height); images: (image_id, name, cam_id, T_cam_world,
    keypoints (N,2)); points: (xyz, [(image_id, keypoint index), ...]).
    """
    rec = pycolmap.Reconstruction()
    for cam_id, K, w, h in cameras:
        rec.add_camera_with_trivial_rig(camera(cam_id, K, w, h))
    for image_id, name, cam_id, T_cw, kps in images:
        im = pycolmap.Image(name=name, keypoints=np.asarray(kps, dtype=float),
                            camera_id=int(cam_id), image_id=int(image_id))
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(np.asarray(T_cw)[:3, :4]))
    for xyz, obs in points:
        track = pycolmap.Track()
        for image_id, kp in obs:
            track.add_element(int(image_id), int(kp))
        rec.add_point3D(np.asarray(xyz, dtype=float), track)
    path.mkdir(parents=True, exist_ok=True)
    rec.write(str(path))


def read_model(path: Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model."""
    return pycolmap.Reconstruction(str(path))
