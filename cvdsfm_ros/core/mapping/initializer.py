"""Starting the map, or in the geo frame another piece of it, from the best image pair.

Candidates: pairs with ``init_min_inliers`` matches or more, neither image registered, and in
the geo frame both with priors whose baseline stands out of their noise
(``init_min_baseline_sigmas``). The relative pose (essential matrix, pycolmap) is scaled and
turned into the geo frame by the two priors (or a unit local frame without prior factors);
the second pose must agree with its own prior. A pair that failed is tried again only once it
has more matches. Another piece starts only from images the map cannot take (too few 2D-3D
matches) and with a height reference (a ground camera or a GPS altitude).
"""

from __future__ import annotations

import logging
from typing import List, Tuple

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.adapters import pycolmap_adapter as pc
from cvdsfm_ros.core.mapping import prior_factors as pf
from cvdsfm_ros.core.mapping import prior_only as po
from cvdsfm_ros.core.mapping import priors as pr
from cvdsfm_ros.core.mapping import updates
from cvdsfm_ros.core.mapping.factors import FactorSpec
from cvdsfm_ros.core.mapping.registration import correspondences
from cvdsfm_ros.core.mapping.state import (REGISTERED, WAITING, ImageRecord, MapState,
                                           StepResult)
from cvdsfm_ros.core.mapping.tracks import projection_matrix
from cvdsfm_ros.core.mapping.triangulation import check_point
from cvdsfm_ros.core.types import AERIAL

LOG = logging.getLogger(__name__)


def candidates(s: MapState) -> List[Tuple[int, ImageRecord, ImageRecord]]:
    """Return (matches, image a, image b) of the pairs that may start a piece, best first."""
    c = s.cfg
    out = []
    for (a, b), m in s.tracks.pairs.items():
        ia, ib = s.by_idx[a], s.by_idx[b]
        if len(m) < c.init_min_inliers or REGISTERED in (ia.state, ib.state) or \
                len(m) <= s.init_tried.get((a, b), -1):
            continue
        if s.geo:
            if ia.prior is None or ib.prior is None:
                continue
            # The priors set the pair's scale: their baseline must stand out of their noise.
            pa, pb = ia.prior, ib.prior
            sigma = np.sqrt((np.trace(pa.covariance[:2, :2]) +
                             np.trace(pb.covariance[:2, :2])) / 2.0)
            if np.hypot(pb.x_m - pa.x_m, pb.y_m - pa.y_m) < c.init_min_baseline_sigmas * sigma:
                continue
        out.append((len(m), ia, ib))
    out.sort(key=lambda x: (-x[0], x[1].idx, x[2].idx))
    return out[:c.init_max_pairs]


def try_initialize(s: MapState, res: StepResult) -> bool:
    """Start the map (or, in the geo frame, another piece of it) from the best pair."""
    c = s.cfg
    reg = {i.idx: i for i in s.registered()} if s.initialized else {}
    for _, ia, ib in candidates(s):
        if REGISTERED in (ia.state, ib.state):  # joined by an earlier pair of this call
            continue
        # another piece only from images the map cannot take (too few 2D-3D matches)
        # and with a height reference (a ground camera or a GPS altitude): a drone-only
        # piece without one could sit anywhere in z
        if reg and (any(len(correspondences(s, i, reg)[0]) >= c.min_correspondences
                        for i in (ia, ib)) or
                    not any(i.obs.kind != AERIAL or i.prior.gps_enu_m is not None
                            for i in (ia, ib))):
            continue
        m = s.tracks.matches(ia.idx, ib.idx)
        s.init_tried[(ia.idx, ib.idx)] = len(m)
        uva, uvb = ia.obs.keypoints[m[:, 0]], ib.obs.keypoints[m[:, 1]]
        cama = pc.camera(ia.cam_id, s.K(ia), ia.obs.width_px, ia.obs.height_px)
        camb = pc.camera(ib.cam_id, s.K(ib), ib.obs.width_px, ib.obs.height_px)
        rel = pc.relative_pose(uva, uvb, cama, camb, c.essential_max_error_px, c.seed)
        if rel is None or rel[1].sum() < c.init_min_inliers:
            continue
        T_b_a, inl = rel  # noqa: N806
        T_map_a, T_map_b = place_pair(s, ia, ib, T_b_a)  # noqa: N806
        if s.geo and not seed_agrees(s, ib, T_map_b):
            continue
        if init_with(s, ia, ib, T_map_a, T_map_b, m[inl], res):
            return True
    return False


def seed_agrees(s: MapState, img: ImageRecord, T: np.ndarray) -> bool:  # noqa: N803
    """Whether the second pose of an initial pair agrees with that image's own prior."""
    d2 = pf.gate_d2(s, img, T)
    if d2 <= s.cfg.max_prior_mahalanobis_sq:
        return True
    LOG.info('initial pair with %s: pose disagrees with its prior (d^2 = %.1f)',
             img.obs.image_id, d2)
    return False


def place_pair(s: MapState, ia: ImageRecord, ib: ImageRecord, T_b_a: np.ndarray):  # noqa
    """Poses of the initial pair: geo frame from both priors, else a local frame."""
    R_ba, t_ba = T_b_a[:3, :3], T_b_a[:3, 3]  # noqa: N806
    C_b_in_a = -R_ba.T @ t_ba  # noqa: N806 - unit baseline
    pitch_a, _, z_a, _ = pf.kind_nominal(s, ia)
    if not s.geo:
        yaw = ia.prior.yaw_rad if ia.prior is not None else 0.0
        Ra = pr.nominal_rotation(yaw, pitch_a, pf.roll_of(ia))  # noqa: N806
        Ca, scale = np.zeros(3), 1.0  # noqa: N806
    else:
        pa, pb = ia.prior, ib.prior
        Ra = pr.nominal_rotation(pa.yaw_rad, pitch_a, pf.roll_of(ia))  # noqa: N806
        Ca = pf.prior_pose(s, ia)[:3, 3]  # noqa: N806
        d = Ra @ C_b_in_a
        dxy = np.array([pb.x_m - pa.x_m, pb.y_m - pa.y_m])
        n_d, n_p = np.linalg.norm(d[:2]), np.linalg.norm(dxy)
        if n_d > 0.3 and n_p > 1e-3:
            scale = n_p / n_d
            # rotate about z towards the prior baseline, weighted by the yaw and
            # baseline-direction variances
            delta = pr.wrap(np.arctan2(dxy[1], dxy[0]) - np.arctan2(d[1], d[0]))
            var_dir = (np.trace(pa.covariance[:2, :2]) + np.trace(pb.covariance[:2, :2])) \
                / (2 * n_p ** 2)
            var_yaw = pa.covariance[2, 2]
            delta *= var_yaw / (var_yaw + var_dir)
            cz, sz = np.cos(delta), np.sin(delta)
            Ra = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]]) @ Ra  # noqa: N806
        else:
            zb = pf.prior_pose(s, ib)[2, 3]
            scale = max(np.linalg.norm(np.r_[dxy, zb - Ca[2]]), 1e-3)
    T_map_a = np.eye(4)  # noqa: N806
    T_map_a[:3, :3], T_map_a[:3, 3] = Ra, Ca
    T_map_b = np.eye(4)  # noqa: N806
    T_map_b[:3, :3] = Ra @ R_ba.T
    T_map_b[:3, 3] = Ca + scale * Ra @ C_b_in_a
    return T_map_a, T_map_b


def init_with(s: MapState, ia: ImageRecord, ib: ImageRecord, T_map_a, T_map_b,  # noqa: N803
              m: np.ndarray, res: StepResult) -> bool:
    """Triangulate the pair's inliers and add both images as a new piece of the map."""
    c = s.cfg
    Ps = np.stack([projection_matrix(s.K(ia), T_map_a),  # noqa: N806
                   projection_matrix(s.K(ib), T_map_b)])
    centers = np.stack([T_map_a[:3, 3], T_map_b[:3, 3]])
    pts = []
    for qa, qb in m:
        X = check_point(s, Ps, np.stack([ia.obs.keypoints[qa], ib.obs.keypoints[qb]]),  # noqa
                        centers)
        if X is not None:
            pts.append((qa, qb, X))
    if len(pts) < c.init_min_inliers:
        LOG.info('initial pair %s-%s: %d good points only', ia.obs.image_id,
                 ib.obs.image_id, len(pts))
        return False
    ka, kb = ia.key, ib.key
    specs: List[FactorSpec] = []
    vals = {ka: ga.pose3(T_map_a), kb: ga.pose3(T_map_b)}
    for qa, qb, X in pts:  # noqa: N806
        lm = s.new_landmark(vals, X, specs)
        specs += s.observe(lm, ia, qa) + s.observe(lm, ib, qb)
    ia.n_map_matches = ib.n_map_matches = len(pts)
    if s.geo:
        specs += pf.weak_specs(s, ia, ka, T_map_a[:2, 3]) + pf.weak_specs(s, ib, kb,
                                                                          T_map_b[:2, 3])
        specs += pf.prior_specs(s, ia, ka, [])
        ia.state = ib.state = REGISTERED  # so that the relative terms see a
        specs += pf.prior_specs(s, ib, kb, [ia])
    else:
        sig = c.gauge_sigma
        specs.append(FactorSpec('pose_prior', (ka,), {'T': T_map_a.tolist(),
                                                      'sigmas': [sig] * 6}))
        specs.append(FactorSpec('trans_prior', (kb,), {'xyz': T_map_b[:3, 3].tolist(),
                                                       'sigmas': [sig] * 3}))
    ok = s.commit(specs, vals)
    if s.graph.defer:  # a new piece: straight into iSAM2
        updates.flush(s)
    if not (s.graph.has(ka) and s.graph.has(kb)) or not ok:
        LOG.warning('initial pair %s-%s rejected by the optimizer', ia.obs.image_id,
                    ib.obs.image_id)
        ia.state = ib.state = WAITING
        return False
    for img in (ia, ib):
        img.state = REGISTERED
        img.T_fixed = img.cov_fixed = None  # a prior-only image joined the map
        po.joined(s, img)
        res.registered.append(img.obs.image_id)
    s.num_registrations += 2
    s.initialized = True
    s.num_pieces += 1
    LOG.info('initialized from %s-%s with %d landmarks (%s frame)', ia.obs.image_id,
             ib.obs.image_id, len(pts), 'geo' if s.geo else 'local')
    return True
