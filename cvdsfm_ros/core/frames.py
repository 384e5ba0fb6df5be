"""Body and camera frames: the camera mount, body poses from camera poses, their covariances.

Conventions (REP-103 / REP-105):
- ``<vehicle>/base_link``: x forward, y left, z up.
- ``<vehicle>/camera_link``: placed on the body by the mount (translation, roll/pitch/yaw about
  fixed axes, radians internally), axes like the body's (x along the view).
- ``<vehicle>/camera_optical``: z along the view, x right, y down; a fixed rotation of
  camera_link. The mapper estimates ``T_map_optical``.

Pose covariances are ROS-ordered 6x6 (x, y, z, then rotation about the map's x, y, z axes).
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import numpy as np

# Columns: the optical frame's axes expressed in camera_link (z_opt = x_link, x_opt = -y_link).
R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rpy_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Return R = Rz(yaw) Ry(pitch) Rx(roll), ROS's fixed-axis roll, pitch, yaw."""
    cr, sr, cp, sp = np.cos(roll_rad), np.sin(roll_rad), np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rpy_of_matrix(R: np.ndarray) -> Tuple[float, float, float]:  # noqa: N803
    """Return (roll, pitch, yaw) in radians of a rotation (inverse of :func:`rpy_matrix`)."""
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def mount_transform(xyz_m: Sequence[float], rpy_rad: Sequence[float]) -> np.ndarray:
    """Return ``T_base_optical``: camera_link at ``xyz_m``, ``rpy_rad`` on the body, optical."""
    T = np.eye(4)  # noqa: N806
    T[:3, :3] = rpy_matrix(*rpy_rad) @ R_LINK_OPTICAL
    T[:3, 3] = np.asarray(xyz_m, float)
    return T


def body_pose(T_map_optical: np.ndarray, cov6: Optional[np.ndarray],  # noqa: N803
              T_base_optical: np.ndarray) -> Tuple[np.ndarray, Optional[np.ndarray]]:  # noqa: N803
    """Return ``(T_map_base, cov6_base)`` from the camera's pose and its mount.

    With rotation errors about the map axes (``R' = exp(dtheta) R``) the body shares the
    camera's rotation error and its position error gains ``-[R t]x dtheta``, ``t`` being the
    body origin seen from the camera: ``cov_base = J cov J^T`` with ``J = [[I, -[a]x], [0, I]]``,
    ``a = R_map_optical t_optical_base``. An unknown covariance (None) stays unknown.
    """
    T_optical_base = np.linalg.inv(np.asarray(T_base_optical, float))  # noqa: N806
    T = np.asarray(T_map_optical, float) @ T_optical_base  # noqa: N806
    if cov6 is None:
        return T, None
    a = np.asarray(T_map_optical, float)[:3, :3] @ T_optical_base[:3, 3]
    skew = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    J = np.eye(6)  # noqa: N806
    J[:3, 3:] = -skew
    cov = J @ np.asarray(cov6, float) @ J.T
    return T, 0.5 * (cov + cov.T)
