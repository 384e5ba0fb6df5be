"""Variant A's georeferencing: the local map fitted to the priors / GPS by a similarity.

Without prior factors the map is built in a gauge-fixed local frame; once ``align_min_priors``
registered images with priors spread over ``align_min_spread_m`` are known, a Sim(3) (Umeyama)
maps it to the geo frame: to the GPS positions where every one has them, else to the ground
cameras' prior positions at their known height above the terrain, else horizontally with the
height offset from the kinds' nominal heights.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from cvdsfm_ros.core.mapping import priors as pr
from cvdsfm_ros.core.mapping.prior_factors import kind_nominal
from cvdsfm_ros.core.mapping.state import MapState
from cvdsfm_ros.core.types import AERIAL

Similarity = Tuple[float, np.ndarray, np.ndarray]  # scale, R (3x3), t (3,)


def update_alignment(s: MapState) -> None:
    """Fit the local map to the priors/GPS by a similarity (``s.alignment``)."""
    c = s.cfg
    src, dst, dst3, imgs = [], [], [], []
    for img in s.registered():
        p = img.prior
        if p is None:
            continue
        imgs.append(img)
        src.append(s.current_T(img)[:3, 3])
        dst.append([p.x_m, p.y_m])
        dst3.append(None if p.gps_enu_m is None else np.asarray(p.gps_enu_m, float))
    if len(src) < c.align_min_priors:
        return
    src, dst = np.array(src), np.array(dst)
    if np.sqrt(((dst - dst.mean(0)) ** 2).sum(1).mean()) < c.align_min_spread_m:
        return
    if all(d is not None for d in dst3):
        s.alignment = pr.umeyama(src, np.array(dst3))
        return
    # without GPS heights: ground cameras sit at a known height above the terrain, so
    # they give 3D targets; the similarity from them is applied to the whole map
    ground = [n for n, i in enumerate(imgs) if i.obs.kind != AERIAL]
    if len(ground) >= c.align_min_priors:
        z_nom = np.array([kind_nominal(s, imgs[n])[2] for n in ground])
        tgt = np.column_stack([dst[ground], z_nom])
        if np.linalg.matrix_rank(tgt - tgt.mean(0), tol=1.0) >= 2:
            s.alignment = pr.umeyama(src[ground], tgt)
            return
    # horizontal similarity (the local map is levelled by its nominal first pose); the
    # height offset comes from the kinds' nominal heights
    scale, R2, t2 = pr.umeyama(src[:, :2], dst)  # noqa: N806
    R = np.eye(3)  # noqa: N806
    R[:2, :2] = R2
    z_nom = np.array([kind_nominal(s, i)[2] for i in imgs])
    tz = float(np.mean(z_nom - scale * src[:, 2]))
    s.alignment = (scale, R, np.r_[t2, tz])


def apply_to_pose(sim: Similarity, T: np.ndarray,  # noqa: N803
                  cov: Optional[np.ndarray]) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Return a pose and its ROS-order covariance (position first) in the geo frame."""
    scale, R, t = sim  # noqa: N806
    T2 = np.eye(4)  # noqa: N806
    T2[:3, :3] = R @ T[:3, :3]
    T2[:3, 3] = scale * R @ T[:3, 3] + t
    if cov is not None:
        A = np.zeros((6, 6))  # noqa: N806
        A[:3, :3], A[3:, 3:] = scale * R, R
        cov = A @ cov @ A.T
    return T2, cov


def apply_to_points(sim: Similarity, X: np.ndarray) -> np.ndarray:  # noqa: N803
    """Return points (n, 3) in the geo frame."""
    scale, R, t = sim  # noqa: N806
    return scale * X @ R.T + t
