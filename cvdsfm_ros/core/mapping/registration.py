"""Registering the next image: next-best view, PnP + LO-RANSAC, the prior gate, the factors.

Per registration: next-best view over the waiting images that see the map (score
sum_j w_j visible_j - lambda Unc, w_j the landmark's track length capped, Unc the trace of the
PnP position covariance) among the best ``nbv_num_candidates`` by visible landmarks; PnP with
LO-RANSAC (pycolmap); the checks (inliers, inlier ratio, prior Mahalanobis distance); then
the image's reprojection factors, new tracks (:mod:`.triangulation`), its prior factors
(:mod:`.prior_factors`) and, with deferred global updates, a local refinement with the map
held. An image whose pose revisits a registered one is localized instead (:mod:`.revisits`).
"""

from __future__ import annotations

import logging
from typing import Dict, List, Optional, Tuple

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.adapters import pycolmap_adapter as pc
from cvdsfm_ros.core.mapping import batch
from cvdsfm_ros.core.mapping import prior_factors as pf
from cvdsfm_ros.core.mapping import prior_only as po
from cvdsfm_ros.core.mapping import revisits as rv
from cvdsfm_ros.core.mapping import triangulation as tri
from cvdsfm_ros.core.mapping.factors import FactorSpec
from cvdsfm_ros.core.mapping.state import (LOCALIZED, REGISTERED, WAITING, ImageRecord,
                                           MapState, PriorObservation, StepResult)

LOG = logging.getLogger(__name__)


def correspondences(s: MapState, img: ImageRecord,
                    reg: Dict[int, ImageRecord]) -> Tuple[np.ndarray, np.ndarray]:
    """Return the (keypoint, landmark) pairs of an image, found through its matches.

    Through registered images, and localized ones whose keypoint tables are kept.
    """
    qs, lms = [], []
    for other in s.tracks.neighbors.get(img.idx, {}):
        if other not in reg and other not in s.loc_kept:
            continue
        m = s.tracks.matches(img.idx, other)
        lm = s.obs.landmarks_of(other, m[:, 1])
        ok = lm >= 0
        if other not in reg:  # a localized image's table: its landmarks may have gone
            ok &= s.obs.live(lm)
        qs.append(m[ok, 0])
        lms.append(lm[ok])
    if not qs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    q, lm = np.concatenate(qs), np.concatenate(lms)
    _, first = np.unique(q, return_index=True)
    q, lm = q[first], lm[first]
    _, first = np.unique(lm, return_index=True)
    return q[first], lm[first]


def _weights(s: MapState, lms: np.ndarray) -> np.ndarray:
    cap = s.cfg.nbv_track_len_cap
    return np.array([min(s.obs.track_length(lm), cap) / cap for lm in lms])


def register_next(s: MapState, res: StepResult) -> bool:
    """Next-best-view: score = sum_j w_j visible_j - lambda Unc, among PnP successes."""
    c = s.cfg
    reg = {i.idx: i for i in s.registered()}
    cands = []
    for img in s.by_idx:
        if img.state in (REGISTERED, LOCALIZED) or not any(
                o in reg or o in s.loc_kept for o in s.tracks.neighbors.get(img.idx, {})):
            continue
        q, lm = correspondences(s, img, reg)
        if len(q) < c.min_correspondences or (
                len(q) < 1.2 * img.failed_at and
                s.num_registrations < img.failed_reg + c.retry_after_registrations):
            continue
        cands.append((float(_weights(s, lm).sum()), img, q, lm))
    if not cands:
        return False
    cands.sort(key=lambda x: (-x[0], x[1].idx))
    best = None
    for _, img, q, lm in cands[:c.nbv_num_candidates]:
        r = pnp(s, img, q, lm)
        if r is None:
            img.failed_at, img.failed_reg = len(q), s.num_registrations
            continue
        T, inl, unc = r  # noqa: N806
        if not prior_agrees(s, img, T, int(inl.sum()), res):
            img.failed_at, img.failed_reg = len(q), s.num_registrations
            continue
        score = float(_weights(s, lm[inl]).sum()) - c.nbv_lambda * unc
        if best is None or score > best[0]:
            best = (score, img, T, q[inl], lm[inl])
    if best is None:
        return False
    _, img, T, q, lm = best  # noqa: N806
    anchor = rv.anchor_for(s, img, T)
    if anchor is not None and img.state == WAITING:
        return rv.localize(s, img, T, q, lm, anchor, res)
    return register(s, img, T, q, lm, reg, res)


def pnp(s: MapState, img: ImageRecord, q: np.ndarray, lm: np.ndarray):
    """Run PnP + RANSAC: (T_map_cam, inlier mask, Unc), None if it fails the checks."""
    c = s.cfg
    xyz = np.stack([s.graph.point(ga.landmark_key(j)) for j in lm])
    cam = pc.camera(img.cam_id, s.K(img), img.obs.width_px, img.obs.height_px)
    r = pc.absolute_pose(img.obs.keypoints[q], xyz, cam, c.pnp_max_error_px, c.seed)
    if r is None:
        return None
    inl = r['inliers']
    n = int(inl.sum())
    if n < c.min_pnp_inliers or n < c.min_pnp_inlier_ratio * len(q):
        LOG.debug('image %s: PnP %d/%d inliers', img.obs.image_id, n, len(q))
        return None
    T = np.linalg.inv(r['T_cam_world'])  # noqa: N806
    cov = r['cov6']
    unc = float(np.trace(cov[3:, 3:])) if cov is not None else 1.0 / n
    return T, inl, unc


def prior_agrees(s: MapState, img: ImageRecord, T: np.ndarray, n_inliers: int,  # noqa: N803
                 res: StepResult) -> bool:
    """Gate a PnP pose by the image's prior; PnP and GPS, or PnP and the map, overrule it.

    A pose with ``trust_pnp_inliers`` inliers or more registers, and its x/y/yaw prior (then
    the outlier) is left out, when it agrees with the image's GPS; one with
    ``trust_map_pnp_inliers`` when that GPS fix stands out of the map around the image
    (:func:`gps_stands_out`: a multipath fix, and a prior searched around it or made of it);
    the fix is then kept for the height only.
    Otherwise the registration is rejected. (PnP alone does not overrule: where the map
    itself is off, every prior would disagree and the map would lose its anchor. A young map
    can put one image's PnP pose metres from where its neighbours say, which a sound prior
    then contradicts; only a fix far beyond its sigma from its neighbours' counts.)
    """
    c = s.cfg
    d2 = pf.gate_d2(s, img, T)
    if d2 <= c.max_prior_mahalanobis_sq:
        return True
    if c.trust_pnp_inliers and n_inliers >= c.trust_pnp_inliers and \
            gps_agrees(s, img.prior, T):
        LOG.info('image %s: prior disagrees with a PnP pose of %d inliers (d^2 = %.1f); '
                 'prior left out', img.obs.image_id, n_inliers, d2)
        img.prior_outlier = True
        return True
    if c.trust_map_pnp_inliers and n_inliers >= c.trust_map_pnp_inliers and \
            gps_stands_out(s, img, T):
        LOG.info('image %s: prior and GPS disagree with a PnP pose of %d inliers '
                 '(d^2 = %.1f), the fix far from its neighbours\'; both left out',
                 img.obs.image_id, n_inliers, d2)
        img.prior_outlier = img.gps_outlier = True
        return True
    LOG.info('image %s: PnP pose of %d inliers disagrees with the prior (d^2 = %.1f); '
             'rejected', img.obs.image_id, n_inliers, d2)
    s.num_rejected += 1
    res.rejected.append(img.obs.image_id)
    return False


def _gps_xy(p: PriorObservation) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """Return a prior's GPS fix in x/y and its sigmas there, or None without a fix."""
    if p.gps_enu_m is None or p.gps_sigma_m is None:
        return None
    sig = np.broadcast_to(np.asarray(p.gps_sigma_m, dtype=float), (3,))[:2]
    return np.asarray(p.gps_enu_m, float)[:2], sig


def gps_stands_out(s: MapState, img: ImageRecord, T: np.ndarray) -> bool:  # noqa: N803
    """Whether the GPS fix of ``img`` disagrees with the map where ``img`` is.

    Against each of the ``trust_map_neighbors`` registered images sharing most matches with
    it (with a fix, their priors not overruled), the difference of the two fixes is compared
    with the difference of their positions in the map (PnP for ``img``): the fix stands out
    when the median squared Mahalanobis distance exceeds ``relative_gate_sq``. A map off as
    a whole (shifted, turned, scaled a little) keeps the differences between near images.
    """
    want = s.cfg.trust_map_neighbors
    mine = _gps_xy(img.prior)
    if want <= 0 or mine is None:
        return False
    nbs = sorted(s.tracks.neighbors.get(img.idx, {}).items(), key=lambda kv: (-kv[1], kv[0]))
    d2 = []
    for o, _ in nbs:
        nb = s.by_idx[o]
        if nb.state != REGISTERED or nb.prior is None or nb.prior_outlier or \
                not s.graph.has(nb.key):
            continue
        theirs = _gps_xy(nb.prior)
        if theirs is None:
            continue
        r = (mine[0] - theirs[0]) - (T[:2, 3] - s.graph.pose(nb.key)[:2, 3])
        d2.append(float(np.sum(r ** 2 / (mine[1] ** 2 + theirs[1] ** 2))))
        if len(d2) >= want:
            break
    return len(d2) >= want and float(np.median(d2)) > s.cfg.relative_gate_sq


def gps_agrees(s: MapState, p: PriorObservation, T: np.ndarray) -> bool:  # noqa: N803
    """Whether a camera position lies within the gate of the prior's GPS (if it has one)."""
    fix = _gps_xy(p)
    if fix is None:
        return False
    d = (T[:2, 3] - fix[0]) / fix[1]
    return float(d @ d) <= s.cfg.max_prior_mahalanobis_sq


def register(s: MapState, img: ImageRecord, T: np.ndarray, q: np.ndarray,  # noqa: N803
             lm: np.ndarray, reg: Dict[int, ImageRecord], res: StepResult) -> bool:
    """Add a posed image to the map: observations, new tracks, prior factors; then filter."""
    was = img.state
    key = img.key
    vals = {key: ga.pose3(T)}
    specs: List[FactorSpec] = []
    for kp, j in zip(q, lm):
        specs += s.observe(int(j), img, int(kp))
    img.n_map_matches = len(q)
    img.state = REGISTERED
    reg = dict(reg)
    reg[img.idx] = img
    specs += tri.triangulate_new(s, img, T, reg, vals)
    if s.geo:
        specs += pf.weak_specs(s, img, key, T[:2, 3])
        nbs = [reg[o] for o in s.tracks.neighbors.get(img.idx, {}) if o in reg and o != img.idx]
        specs += pf.prior_specs(s, img, key, nbs)
    s.commit(specs, vals)
    if not s.graph.has(key):
        LOG.warning('image %s: registration dropped by the optimizer', img.obs.image_id)
        s.obs.unobserve_image(img.idx)
        img.state = was
        img.failed_at = len(q)
        return False
    if s.graph.defer:
        batch.refine_local(s.graph, [key], s.cfg.local_refine_iterations)
    s.num_registrations += 1
    img.T_fixed = img.cov_fixed = None  # a prior-only image joined the map
    po.joined(s, img)
    res.registered.append(img.obs.image_id)
    tri.filter_landmarks(s, key)
    if s.cfg.merge_landmarks:
        tri.merge_duplicates(s, img, reg)
        if s.graph.defer:
            s.merge_after_flush.append(img.idx)
    return True
