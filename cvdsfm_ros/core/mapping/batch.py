"""Batch work on a graph: LM over deferred poses, over everything, with focal variables."""

from __future__ import annotations

import logging
from typing import Dict, Iterable

import gtsam
import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping.graph import Graph

LOG = logging.getLogger(__name__)


def refine_local(g: Graph, pose_keys: Iterable[int], max_iterations: int) -> None:
    """LM over deferred poses and the deferred landmarks they see, the rest held fixed.

    Also records each pose's covariance given the map (see :meth:`Graph.local_covariance`).
    """
    var = {k for k in pose_keys if g.is_deferred(k)}
    var |= {g.specs[i].keys[1] for k in list(var) for i in g.store.keys_of.get(k, ())
            if g.specs[i].kind == 'proj' and g.is_deferred(g.specs[i].keys[1])}
    if not var:
        return
    sids = sorted({i for k in var for i in g.store.keys_of.get(k, ())})
    factors = [g.builder.build(g.specs[i]) for i in sids]
    used = {k for i in sids for k in g.specs[i].keys}
    vals = gtsam.Values()
    for k in used:
        v = ga.value_of(g.estimate, k)
        vals.insert(k, v)
        if k not in var:  # held: a tight prior where it is
            factors.append(ga.pose_prior(k, ga.matrix(v), [1e-4] * 6) if ga.is_pose_key(k)
                           else ga.point_prior(k, v, 1e-4))
    fg = ga.graph(factors)
    try:
        result = ga.batch_lm(fg, vals, max_iterations, damped=var)
        marg = gtsam.Marginals(fg, result)
        for k in var:
            g.estimate.update(k, ga.value_of(result, k))
            if ga.is_pose_key(k):
                g.set_local_covariance(k, np.asarray(marg.marginalCovariance(k)))
    except ga.GTSAM_ERRORS as e:
        LOG.warning('local refinement failed (%s); initial values kept', ga.brief(e))


def batch_refine(g: Graph, max_iterations: int) -> float:
    """Full LM over all factors, then iSAM2 restarted there; returns the final error."""
    fg = full_graph(g)
    try:
        result = ga.batch_lm(fg, g.estimate, max_iterations)
    except ga.GTSAM_ERRORS as e:
        LOG.warning('batch refinement failed: %s', e)
        return float('nan')
    g.rebuild(result)
    return float(fg.error(result))


def refine_focals(g: Graph, cams: Dict[int, np.ndarray], max_iterations: int):
    """Batch LM with one focal variable per camera id in ``cams`` (id -> current K).

    Returns ({camera id: focal px}, the solution's Values) or None on failure; the graph
    itself is left as it is (rebuild it from the solution once the calibrations are set).
    """
    factors, vals, fkeys = [], gtsam.Values(g.estimate), {}
    for cam_id, K in cams.items():  # noqa: N806
        fkeys[cam_id] = ga.focal_key(cam_id)
        vals.insert(fkeys[cam_id], ga.focal_calibration(K))
        factors.append(ga.focal_prior(fkeys[cam_id], K, 0.5 * float(K[0, 0])))
    for s in g.specs.values():
        if s.kind == 'proj' and s.data['cam'] in fkeys:
            factors.append(ga.projection_factor_with_focal(
                np.array(s.data['uv']), g.builder.proj_noise, s.keys[0], s.keys[1],
                fkeys[s.data['cam']]))
        else:
            factors.append(g.builder.build(s))
    try:
        result = ga.batch_lm(ga.graph(factors), vals, max_iterations)
    except ga.GTSAM_ERRORS as e:
        LOG.warning('focal refinement failed: %s', ga.brief(e))
        return None
    return {cid: ga.focal_of(result, k) for cid, k in fkeys.items()}, result


def full_graph(g: Graph) -> gtsam.NonlinearFactorGraph:
    """All current factors as one NonlinearFactorGraph."""
    return ga.graph(g.builder.build(g.specs[i]) for i in sorted(g.specs))
