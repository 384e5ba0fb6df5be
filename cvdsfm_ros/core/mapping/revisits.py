"""Revisits: an image of a place a keyframe already covers is localized, not added to the map.

A vehicle that passes the same place again (a patrol loop, a replay, a stop at a crossing)
would otherwise add a pose to iSAM2 on every pass, and one more observation to each landmark it
sees: the dense block iSAM2 keeps per landmark grows with the square of its observations, so
the map's memory grows without bound on a place seen again and again. The classical keyframe
rule bounds it: an image whose PnP pose (against the map, passing the registration's checks)
lies within ``revisit_radius_m`` and ``revisit_angle_deg`` of a registered image of the same
camera (its *anchor*) is *localized*: its pose is kept relative to the
anchor, so it follows every later correction of the map, and its covariance is the anchor's
marginal carried over plus the PnP covariance of its own inliers (landmarks held). It adds no
variable, factor or observation.

Its keypoint -> landmark table stays for the ``revisit_keep_images`` newest localized images,
so the next pass, matched to it by the front end (the nearest images are its earlier copies),
finds its 2D-3D correspondences through it; older ones keep their pose only.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Optional

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping.state import LOCALIZED, ImageRecord, MapState, StepResult
from cvdsfm_ros.core.mapping.tracks import project, projection_matrix


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:  # noqa: N803
    """Angle of the rotation between two orientations, degrees."""
    c = 0.5 * (float(np.trace(Ra.T @ Rb)) - 1.0)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def anchor_for(m: MapState, img: ImageRecord,
               T: np.ndarray) -> Optional[ImageRecord]:  # noqa: N803
    """Return the registered image a PnP pose revisits (nearest of its camera), else None."""
    c = m.cfg
    if c.revisit_radius_m <= 0:
        return None
    best, best_d = None, np.inf
    for r in m.registered():
        if r.cam_id != img.cam_id or not m.graph.has(r.key):
            continue
        Tr = m.current_T(r)  # noqa: N806
        d = float(np.linalg.norm(Tr[:3, 3] - T[:3, 3]))
        if d <= c.revisit_radius_m and d < best_d and \
                rotation_angle_deg(Tr[:3, :3], T[:3, :3]) <= c.revisit_angle_deg:
            best, best_d = r, d
    return best


def pnp_covariance(K: np.ndarray, T: np.ndarray, uv: np.ndarray,  # noqa: N803
                   X: np.ndarray, sigma_px: float) -> Optional[np.ndarray]:  # noqa: N803
    """Body-frame covariance [rot, trans] of a pose from its 2D-3D inliers, points held.

    sigma^2 (J^T J)^-1 with J the reprojection Jacobian for T Exp(xi) (GTSAM's Pose3
    convention, as the mapper's marginals), by central differences.
    """
    if len(uv) < 3:
        return None
    h = 1e-6
    J = np.zeros((2 * len(uv), 6))  # noqa: N806
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = h
        p_plus, _ = project(projection_matrix(K, T @ ga.pose_exp(xi)), X)
        p_minus, _ = project(projection_matrix(K, T @ ga.pose_exp(-xi)), X)
        J[:, k] = ((p_plus - p_minus) / (2 * h)).reshape(-1)
    if not np.all(np.isfinite(J)):
        return None
    info = J.T @ J
    if np.linalg.cond(info) > 1e12:
        return None
    return sigma_px ** 2 * np.linalg.inv(info)


def localize(m: MapState, img: ImageRecord, T: np.ndarray, q: np.ndarray,  # noqa: N803
             lm: np.ndarray, anchor: ImageRecord, res: StepResult) -> bool:
    """Keep an image as localized against ``anchor``: its pose, covariance and inlier table."""
    Ta = m.current_T(anchor)  # noqa: N806
    X = np.stack([m.graph.point(ga.landmark_key(int(j))) for j in lm])  # noqa: N806
    img.cov_rel = pnp_covariance(m.K(img), T, img.obs.keypoints[q], X, m.cfg.pixel_sigma_px)
    img.T_rel = np.linalg.inv(Ta) @ T
    img.anchor = anchor.idx
    img.state = LOCALIZED
    img.n_map_matches = len(q)
    m.obs.set_lookup(img.idx, q, lm)
    m.loc_kept[img.idx] = None
    res.localized.append(img.obs.image_id)
    keep_newest(m, m.loc_kept, m.cfg.revisit_keep_images)
    return True


def keep_newest(m: MapState, kept: 'OrderedDict[int, None]', limit: int) -> None:
    """Drop the keypoints, matches and tables of the oldest images of ``kept`` beyond ``limit``.

    ``kept`` is an ordered set of image indices, oldest first; the images keep their poses.
    """
    while len(kept) > limit:
        idx, _ = kept.popitem(last=False)
        m.tracks.remove_image(idx)
        m.obs.drop_table(idx)
        m.by_idx[idx].obs.keypoints = np.zeros((0, 2))


def pose(m: MapState, img: ImageRecord, with_cov: bool):
    """(T_map_cam, body covariance or None) of a localized image; None when its anchor left."""
    anchor = m.by_idx[img.anchor]
    if not m.in_graph(anchor):
        return None
    Ta = m.current_T(anchor)  # noqa: N806
    T = Ta @ img.T_rel  # noqa: N806
    if not with_cov:
        return T, None
    c_anchor = m.covs.marginal(m.graph, anchor.key)
    if c_anchor is None or img.cov_rel is None:
        return T, None
    Ad = ga.adjoint(np.linalg.inv(img.T_rel))  # noqa: N806 - anchor body -> image body
    return T, Ad @ c_anchor @ Ad.T + img.cov_rel
