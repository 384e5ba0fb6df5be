"""Partial pose priors as gtsam CustomFactors: x/y/yaw, tilt + z, relative yaw and motion.

gtsam's Python wrapper lacks PartialPriorFactorPose3, so these are written here with analytic
Jacobians (tangent of Pose3 is [w, v], perturbation T Exp(xi): R -> R Exp(w), t -> t + R v).

Yaw of a camera: heading of h = R (e_z - e_y), the optical axis plus the image-up direction.
For a camera without roll this equals :func:`cvdsfm_ros.core.types.yaw_of_rotation` at every
pitch (level to nadir) and, unlike the optical axis alone, stays defined looking straight down.
"""

from __future__ import annotations

from typing import List, Optional, Sequence

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga

_A = np.array([0.0, -1.0, 1.0])  # e_z - e_y in the camera frame
_DOWN = np.array([0.0, 0.0, -1.0])


def wrap(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix [v]_x."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def camera_yaw(R: np.ndarray) -> float:  # noqa: N803
    """Yaw (rad, CCW from east) of a camera rotation R_map_cam, see the module docstring."""
    h = R @ _A
    return float(np.arctan2(h[1], h[0]))


def _yaw_jac(R: np.ndarray) -> np.ndarray:  # noqa: N803
    """Return d yaw / d w (1x3) for the right perturbation R Exp(w)."""
    h = R @ _A
    n2 = max(h[0] ** 2 + h[1] ** 2, 1e-12)
    dyaw_dh = np.array([-h[1] / n2, h[0] / n2, 0.0])
    return dyaw_dh @ (-R @ skew(_A))


def _level_camera(pitch_down_rad: float, roll_rad: float) -> np.ndarray:
    """R of the optical frame in a level frame looking along x: Ry(pitch) Rx(roll) R_link."""
    cp, sp = np.cos(pitch_down_rad), np.sin(pitch_down_rad)
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    link_optical = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return ry @ rx @ link_optical


def nominal_rotation(yaw_rad: float, pitch_down_rad: float, roll_rad: float = 0.0) -> np.ndarray:
    """R_map_cam of a camera with the given yaw, pitch below the horizon and roll.

    Roll turns the camera about its optical axis, as ROS's roll of its camera_link (the
    convention of ``ground_plane.tilt_of_rotation`` and of the datasets' roll_deg).
    """
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])  # noqa: N806
    return Rz @ _level_camera(pitch_down_rad, roll_rad)


def gravity_in_camera(pitch_down_rad: float, roll_rad: float = 0.0) -> np.ndarray:
    """Down direction in the camera frame of a camera with that pitch and roll."""
    return _level_camera(pitch_down_rad, roll_rad).T @ np.array([0.0, 0.0, -1.0])


def xy_yaw_error(T: np.ndarray, x0: float, y0: float, yaw0: float,  # noqa: N803
                 want_jac: bool = False):
    """Error [x - x0, y - y0, wrap(yaw - yaw0)] of pose T and its 3x6 Jacobian."""
    R, t = T[:3, :3], T[:3, 3]
    e = np.array([t[0] - x0, t[1] - y0, wrap(camera_yaw(R) - yaw0)])
    if not want_jac:
        return e, None
    J = np.zeros((3, 6))
    J[0:2, 3:6] = R[0:2, :]
    J[2, 0:3] = _yaw_jac(R)
    return e, J


def xy_yaw_factor(key: int, x0: float, y0: float, yaw0: float, cov3: np.ndarray):
    """CustomFactor: x/y/yaw prior on a Pose3 (a true partial prior)."""
    def fn(this, values, jacobians: Optional[List[np.ndarray]]):
        T = values.atPose3(this.keys()[0]).matrix()
        e, J = xy_yaw_error(T, x0, y0, yaw0, jacobians is not None)
        if jacobians is not None:
            jacobians[0] = J
        return e
    return ga.custom_factor(ga.gaussian_cov(cov3), [key], fn)


def tilt_z_error(T: np.ndarray, g_cam0: np.ndarray, z0: float,  # noqa: N803
                 want_jac: bool = False):
    """Error [R^T down - g_cam0 (3), z - z0] and its 4x6 Jacobian."""
    R, t = T[:3, :3], T[:3, 3]
    u = R.T @ _DOWN
    e = np.concatenate([u - g_cam0, [t[2] - z0]])
    if not want_jac:
        return e, None
    J = np.zeros((4, 6))
    J[0:3, 0:3] = skew(u)
    J[3, 3:6] = R[2, :]
    return e, J


def tilt_z_factor(key: int, g_cam0: Sequence[float], z0: float, tilt_sigma_rad: float,
                  z_sigma_m: float):
    """CustomFactor: weak roll/pitch (gravity direction in the camera) and height prior."""
    g0 = np.asarray(g_cam0, dtype=float)

    def fn(this, values, jacobians):
        T = values.atPose3(this.keys()[0]).matrix()
        e, J = tilt_z_error(T, g0, z0, jacobians is not None)
        if jacobians is not None:
            jacobians[0] = J
        return e
    s = [tilt_sigma_rad] * 3 + [z_sigma_m]
    return ga.custom_factor(ga.gaussian(s), [key], fn)


def rel_yaw_error(Ti: np.ndarray, Tj: np.ndarray, dyaw0: float,  # noqa: N803
                  want_jac: bool = False):
    """Error wrap((yaw_j - yaw_i) - dyaw0) and its Jacobians (1x6 each)."""
    e = np.array([wrap(camera_yaw(Tj[:3, :3]) - camera_yaw(Ti[:3, :3]) - dyaw0)])
    if not want_jac:
        return e, None, None
    Ji, Jj = np.zeros((1, 6)), np.zeros((1, 6))
    Ji[0, 0:3] = -_yaw_jac(Ti[:3, :3])
    Jj[0, 0:3] = _yaw_jac(Tj[:3, :3])
    return e, Ji, Jj


def rel_yaw_factor(ki: int, kj: int, dyaw0: float, sigma_rad: float):
    """CustomFactor: relative yaw of two poses from their prior yaws (paper's R_ij term)."""
    def fn(this, values, jacobians):
        Ti = values.atPose3(this.keys()[0]).matrix()
        Tj = values.atPose3(this.keys()[1]).matrix()
        e, Ji, Jj = rel_yaw_error(Ti, Tj, dyaw0, jacobians is not None)
        if jacobians is not None:
            jacobians[0] = Ji
            jacobians[1] = Jj
        return e
    return ga.custom_factor(ga.gaussian([sigma_rad]), [ki, kj], fn)


def rel_xy_factor(ki: int, kj: int, dxy0: Sequence[float], cov2: np.ndarray):
    """CustomFactor: (xy_i - xy_j) - (xy0_i - xy0_j), the paper's relative-motion term."""
    d0 = np.asarray(dxy0, dtype=float)

    def fn(this, values, jacobians):
        Ti = values.atPose3(this.keys()[0]).matrix()
        Tj = values.atPose3(this.keys()[1]).matrix()
        e = (Ti[0:2, 3] - Tj[0:2, 3]) - d0
        if jacobians is not None:
            Ji, Jj = np.zeros((2, 6)), np.zeros((2, 6))
            Ji[:, 3:6] = Ti[0:2, 0:3]
            Jj[:, 3:6] = -Tj[0:2, 0:3]
            jacobians[0] = Ji
            jacobians[1] = Jj
        return e
    return ga.custom_factor(ga.gaussian_cov(cov2), [ki, kj], fn)


def rel_z_factor(ki: int, kj: int, dz0: float, sigma: float):
    """CustomFactor: (z_i - z_j) - dz0, two heights above one take-off point differenced."""
    d0 = float(dz0)

    def fn(this, values, jacobians):
        Ti = values.atPose3(this.keys()[0]).matrix()
        Tj = values.atPose3(this.keys()[1]).matrix()
        e = np.array([Ti[2, 3] - Tj[2, 3] - d0])
        if jacobians is not None:
            Ji, Jj = np.zeros((1, 6)), np.zeros((1, 6))
            Ji[0, 3:6] = Ti[2, 0:3]
            Jj[0, 3:6] = -Tj[2, 0:3]
            jacobians[0] = Ji
            jacobians[1] = Jj
        return e
    return ga.custom_factor(ga.gaussian([sigma]), [ki, kj], fn)


def prior_weight(coef: float, n_matches: int) -> float:
    """Paper's confidence weight w = 1 / (1 + coef N_matches)."""
    return 1.0 / (1.0 + coef * max(n_matches, 0))


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
    """Similarity (s, R, t) minimizing |dst - (s R src + t)|^2; src, dst (n, d)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(src.shape[1])
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[-1, -1] = -1
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale and var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s
