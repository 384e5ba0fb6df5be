"""Landmarks: new tracks triangulated, known ones extended, duplicates merged, outliers dropped.

(COLMAP's incremental triangulator.) A registered image's matched keypoints that no landmark
holds yet start a track: its union-find component among registered images (or, where that
component is inconsistent, the keypoint's direct matches) is triangulated by DLT and checked
(ray angle, depth, reprojection), then refined jointly by iSAM2. A track that already has a
landmark is extended by the observations that reproject within ``max_reproj_px``.

Observations beyond ``max_reproj_px`` are dropped after each registration (those it moved)
and after each global update (all); a landmark left with one observation is retired.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Set, Tuple

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping.factors import FactorSpec
from cvdsfm_ros.core.mapping.state import ImageRecord, MapState
from cvdsfm_ros.core.mapping.tracks import (feat, max_ray_angle_deg, project,
                                            projection_matrix, triangulate)


def check_point(s: MapState, Ps: np.ndarray, uv: np.ndarray, centers: np.ndarray,  # noqa
                min_angle_deg: Optional[float] = None) -> Optional[np.ndarray]:
    """DLT of one point from its views, None unless its rays, depths and errors pass."""
    c = s.cfg
    X = triangulate(Ps, uv)  # noqa: N806
    if not np.all(np.isfinite(X)):
        return None
    ang = c.init_min_tri_angle_deg if min_angle_deg is None else min_angle_deg
    if max_ray_angle_deg(centers, X) < ang:
        return None
    for P, u in zip(Ps, uv):  # noqa: N806
        p, z = project(P, X[None])
        if z[0] <= 0 or np.linalg.norm(p[0] - u) > c.max_reproj_px:
            return None
    return X


def reprojects(s: MapState, img: ImageRecord, T: np.ndarray, X: np.ndarray,  # noqa: N803
               kp: int, max_px: Optional[float] = None) -> bool:
    """Whether point X lies in front of img (at pose T) within max_px of keypoint kp.

    ``max_px`` defaults to ``max_reproj_px``.
    """
    p, z = project(projection_matrix(s.K(img), T), X[None])
    limit = s.cfg.max_reproj_px if max_px is None else max_px
    return bool(z[0] > 0 and np.linalg.norm(p[0] - img.obs.keypoints[kp]) <= limit)


def triangulate_new(s: MapState, img: ImageRecord, T: np.ndarray,  # noqa: N803
                    reg: Dict[int, ImageRecord], vals: dict) -> List[FactorSpec]:
    """Triangulate tracks through img's unassigned matched keypoints; extend known ones."""
    c, obs = s.cfg, s.obs
    specs: List[FactorSpec] = []
    cand = set()
    for other in s.tracks.neighbors.get(img.idx, {}):
        if other in reg:
            m = s.tracks.matches(img.idx, other)
            cand.update(m[obs.landmarks_of(other, m[:, 1]) < 0, 0].tolist())
    poses = {img.idx: T}

    def pose_of(i: int) -> np.ndarray:
        if i not in poses:
            poses[i] = s.current_T(s.by_idx[i])
        return poses[i]

    new: List[Tuple[np.ndarray, Dict[int, int]]] = []  # landmarks to create: (X, views)
    for kp in sorted(cand):
        if obs.lm_of[img.idx][kp] >= 0:
            continue
        tr = s.tracks.component(feat(img.idx, kp), c.max_track_len)
        if tr is None:
            tr = s.tracks.direct(img.idx, kp, reg)
        tr = {i: k for i, k in tr.items() if i in reg}
        known = {int(obs.lm_of[i][k]) for i, k in tr.items() if obs.lm_of[i][k] >= 0}
        free = {i: k for i, k in tr.items() if obs.lm_of[i][k] < 0}
        if len(known) == 1:  # the track already has a landmark: extend it
            lm = known.pop()
            if not obs.has(lm) or not s.graph.has(ga.landmark_key(lm)):
                continue
            X = s.graph.point(ga.landmark_key(lm))  # noqa: N806
            for i, k in free.items():
                if i not in obs.track(lm) and reprojects(s, s.by_idx[i], pose_of(i), X, k):
                    specs += s.observe(lm, s.by_idx[i], k)
            continue
        if known or len(free) < 2 or img.idx not in free:
            continue
        ids = sorted(free)
        Ps = np.stack([projection_matrix(s.K(s.by_idx[i]), pose_of(i)) for i in ids])  # noqa
        uv = np.stack([s.by_idx[i].obs.keypoints[free[i]] for i in ids])
        centers = np.stack([pose_of(i)[:3, 3] for i in ids])
        X = check_point(s, Ps, uv, centers, c.min_tri_angle_deg)  # noqa: N806
        if X is not None:
            new.append((X, free))
    cap = c.max_new_landmarks_per_image
    if cap and len(new) > cap:
        new = [new[i] for i in spread_over_image(
            img.obs.keypoints[[n[1][img.idx] for n in new]], [len(n[1]) for n in new],
            img.obs.width_px, img.obs.height_px, cap)]
    for X, free in new:  # noqa: N806
        if any(obs.lm_of[i][k] >= 0 for i, k in free.items()):  # taken by an earlier one
            continue
        lm = s.new_landmark(vals, X, specs)
        for i in sorted(free):
            specs += s.observe(lm, s.by_idx[i], free[i])
    return specs


def spread_over_image(uv: np.ndarray, views: Sequence[int], width_px: int, height_px: int,
                      n: int, cells: Tuple[int, int] = (8, 6)) -> List[int]:
    """Pick n of the points at pixels ``uv`` spread over the image; the most views first.

    The image is cut into ``cells`` (columns, rows); each round takes the best remaining point
    of every cell, so a textured corner cannot take every slot. Returns indices into ``uv``.
    """
    cx = np.clip((uv[:, 0] * cells[0] / max(width_px, 1)).astype(int), 0, cells[0] - 1)
    cy = np.clip((uv[:, 1] * cells[1] / max(height_px, 1)).astype(int), 0, cells[1] - 1)
    cell = cy * cells[0] + cx
    order = np.lexsort((np.arange(len(uv)), -np.asarray(views), cell))  # by cell, best first
    rank = np.empty(len(uv), int)
    starts = np.r_[0, np.flatnonzero(np.diff(cell[order])) + 1]
    for a, b in zip(starts, np.r_[starts[1:], len(order)]):
        rank[order[a:b]] = np.arange(b - a)
    pick = np.lexsort((np.arange(len(uv)), -np.asarray(views), rank))[:n]
    return sorted(int(i) for i in pick)


def merge_duplicates(s: MapState, img: ImageRecord, reg: Dict[int, ImageRecord]) -> None:
    """Merge landmarks that img's matches show to be one point (e.g. where pieces meet).

    A match between a keypoint of img on landmark A and a neighbour's keypoint on landmark
    B != A proposes A = B; B's observations move to A when each of them reprojects within
    ``merge_max_reproj_px`` at A's position. B is retired like a landmark left with one view.
    Where two pieces meet they lie apart by their priors' errors, so that bound is wider than
    ``max_reproj_px``; an observation that the optimized map does not bring within
    ``max_reproj_px`` is dropped by the next check as any other.
    """
    obs, g = s.obs, s.graph
    votes: Dict[Tuple[int, int], int] = {}
    for other in s.tracks.neighbors.get(img.idx, {}):
        if other not in reg or other == img.idx:
            continue
        m = s.tracks.matches(img.idx, other)
        la, lb = obs.landmarks_of(img.idx, m[:, 0]), obs.landmarks_of(other, m[:, 1])
        two = (la >= 0) & (lb >= 0) & (la != lb)  # two landmarks for one match
        for a, b in zip(la[two], lb[two]):
            pair = (int(min(a, b)), int(max(a, b)))
            votes[pair] = votes.get(pair, 0) + 1
    add: List[FactorSpec] = []
    remove: List[int] = []
    gone: Set[int] = set()
    for a, b in sorted(votes):
        if a in gone or b in gone or not obs.has(a) or not obs.has(b):
            continue
        keep, drop = (a, b) if obs.track_length(a) >= obs.track_length(b) else (b, a)
        kkey, dkey = ga.landmark_key(keep), ga.landmark_key(drop)
        if not (g.has(kkey) and g.has(dkey)):
            continue
        X = g.point(kkey)  # noqa: N806
        moves = [(i, kp) for i, kp in obs.track(drop).items() if i not in obs.track(keep)]
        if not all(s.in_graph(s.by_idx[i]) and
                   reprojects(s, s.by_idx[i], s.current_T(s.by_idx[i]), X, kp,
                              s.cfg.merge_max_reproj_px)
                   for i, kp in moves):
            continue
        remove += g.specs_of(dkey)
        obs.retire(drop)
        for i, kp in moves:
            add += s.observe(keep, s.by_idx[i], kp)
        add.append(s.retire_point_spec(drop))
        gone.add(drop)
    if gone:
        s.num_merged += len(gone)
        s.commit(add, {}, sorted(set(remove)), post=False)


def filter_landmarks(s: MapState, key: int) -> None:
    """Drop observations of landmarks seen by pose ``key`` with a large reprojection error.

    Checked: every observation of those landmarks, or with deferred global updates only
    the ones the local refinement moved (this pose's, and all of its new landmarks'; the
    rest were checked after the last global update and have not moved since).
    """
    g = s.graph
    sids = []
    for sid in g.specs_of(key):
        f = g.specs[sid]
        if f.kind != 'proj':
            continue
        if g.defer and not g.is_deferred(f.keys[1]):
            sids.append(sid)
        else:
            sids += [i for i in g.specs_of(f.keys[1]) if g.specs[i].kind == 'proj']
    filter_observations(s, sids)


def filter_all_landmarks(s: MapState) -> float:
    """Check every observation (after a global update moved the whole map).

    Returns the mean reprojection error (px) of the observations kept.
    """
    sids = s.graph.store.proj.ids()
    errs, removed = filter_observations(s, sids)
    kept = errs[~np.isin(sids, np.fromiter(removed, np.int64, len(removed)))]
    kept = kept[np.isfinite(kept)]
    return float(np.mean(kept)) if len(kept) else float('nan')


def filter_observations(s: MapState, sids: Sequence[int]) -> Tuple[np.ndarray, Set[int]]:
    """Drop those of the projection specs ``sids`` with a large reprojection error.

    A pose keeps at least ``min_pnp_inliers // 2`` observations; a landmark left with fewer
    than two observations is retired (its factors replaced by a weak point prior).
    Returns the errors of ``sids`` and the spec ids removed.
    """
    c, g = s.cfg, s.graph
    bad: Dict[int, List[int]] = {}  # lm -> bad spec ids
    errs = reprojection_errors(s, sids)
    for k in np.flatnonzero(errs > c.max_reproj_px):
        sid = int(sids[k])
        bad.setdefault(g.specs[sid].data['lm'], []).append(sid)
    if not bad:
        return errs, set()
    n_pose: Dict[int, int] = {}
    add, remove = [], []
    keep_min = max(c.min_pnp_inliers // 2, 3)
    for lm, lm_sids in bad.items():
        lkey = ga.landmark_key(lm)
        proj = [i for i in g.specs_of(lkey) if g.specs[i].kind == 'proj']
        dying = len(proj) - len(lm_sids) < 2
        drop = proj if dying else lm_sids
        pkeys = [g.specs[i].keys[0] for i in drop]
        for pk in pkeys:
            n_pose.setdefault(pk, g.num_proj_of(pk))
        if any(n_pose[pk] - 1 < keep_min for pk in pkeys):
            continue
        for pk in pkeys:
            n_pose[pk] -= 1
        remove += drop
        for i in drop:
            s.obs.unobserve(lm, g.specs[i].data['img'])
        if dying:
            remove += [i for i in g.specs_of(lkey) if i not in drop]
            add.append(s.retire_point_spec(lm))
            s.obs.retire(lm)
    if remove:
        s.commit(add, {}, sorted(set(remove)), post=False)
    return errs, set(remove)


def reprojection_errors(s: MapState, sids: Sequence[int]) -> np.ndarray:
    """Reprojection errors (px) of projection specs, vectorized (inf behind the camera)."""
    if not len(sids):
        return np.zeros(0)
    g = s.graph
    table, ids = g.store.proj, np.asarray(sids, dtype=np.int64)
    if ids.max() >= len(table.alive) or not table.alive[ids].all():
        raise KeyError('reprojection_errors: not all of these are projection specs held')
    pk, lk = table.pose_key[ids], table.landmark_key[ids]
    im, uv = table.img[ids], table.uv[ids]
    pkeys, prow = np.unique(pk, return_inverse=True)
    lkeys, lrow = np.unique(lk, return_inverse=True)
    if 4 * (len(pkeys) + len(lkeys)) >= g.estimate.size():  # most of the map: one pass
        all_p, poses, all_l, points = ga.poses_and_points(g.estimate)
        poses, points = poses[np.searchsorted(all_p, pkeys)], points[np.searchsorted(all_l, lkeys)]
    else:
        poses = np.stack([g.pose(int(k)) for k in pkeys])
        points = np.stack([g.point(int(k)) for k in lkeys])
    T, X = poses[prow], points[lrow]  # noqa: N806
    imgs, inv = np.unique(im, return_inverse=True)
    K = np.stack([s.K(s.by_idx[int(i)]) for i in imgs])[inv]  # noqa: N806
    Xc = np.einsum('nji,nj->ni', T[:, :3, :3], X - T[:, :3, 3])  # noqa: N806
    z = Xc[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        p = np.stack([K[:, 0, 0] * Xc[:, 0] / z + K[:, 0, 2],
                      K[:, 1, 1] * Xc[:, 1] / z + K[:, 1, 2]], axis=1)
    e = np.linalg.norm(p - uv, axis=1)
    e[~(z > 0)] = np.inf
    return e
