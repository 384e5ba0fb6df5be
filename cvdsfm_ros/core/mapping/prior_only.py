"""Images placed from their priors alone, solved on their own outside iSAM2.

A prior-only image has no landmark observation and no relative factor (those need a
registered neighbour), so in the map its pose variable would be an island held by unary
factors only: the weak tilt/height prior, the weighted x/y/yaw prior and the GPS. It is solved
alone by Levenberg-Marquardt instead, which gives the optimum and marginal iSAM2 would give
it, and stays out of the map: images that never register (or that revisit such a place on
every pass) cost the map and its updates nothing, and one that registers later joins the map
with its first and only variable.

Its keypoints and matches stay, for that later registration, for the
``prior_only_keep_images`` newest prior-only images; older ones keep their pose only (a
vehicle passing again and again where nothing registers would otherwise grow the tracks by
one image's matches per pass).
"""

from __future__ import annotations

import logging

import numpy as np

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping import prior_factors as pf
from cvdsfm_ros.core.mapping.revisits import keep_newest
from cvdsfm_ros.core.mapping.state import PRIOR_ONLY, WAITING, ImageRecord, MapState, StepResult

LOG = logging.getLogger(__name__)

_KEY = ga.pose_key(0)  # the one variable of the image's own problem


def place_waiting(m: MapState, res: StepResult) -> None:
    """Place the images that waited ``prior_only_after_steps`` steps from their priors alone.

    In the geo frame each is solved on its own, outside the map (see the module docstring).
    """
    for img in m.by_idx:
        if img.state != WAITING:
            continue
        img.steps_waited += 1
        if img.prior is None or img.steps_waited <= m.cfg.prior_only_after_steps:
            continue
        img.state = PRIOR_ONLY
        img.n_map_matches = 0
        res.prior_only.append(img.obs.image_id)
        keep(m, img)
        if m.geo:
            place(m, img)


def place(m: MapState, img: ImageRecord) -> bool:
    """Solve an image's pose from its priors: ``img.T_fixed`` and ``img.cov_fixed`` (body)."""
    specs = pf.weak_specs(m, img, _KEY, in_map=False) + \
        pf.prior_specs(m, img, _KEY, [], alone=True)
    factors = ga.graph(m.builder.build(s) for s in specs)
    try:
        x = ga.batch_lm(factors, ga.values({_KEY: ga.pose3(pf.prior_pose(m, img))}),
                        m.cfg.batch_max_iterations)
        img.T_fixed = ga.matrix(ga.value_of(x, _KEY))
    except ga.GTSAM_ERRORS as e:
        LOG.warning('image %s: its priors gave no pose (%s); placed at the prior',
                    img.obs.image_id, ga.brief(e))
        img.T_fixed = pf.prior_pose(m, img)
        x = ga.values({_KEY: ga.pose3(img.T_fixed)})
    try:
        img.cov_fixed = ga.marginal_of(factors, x, _KEY)
    except ga.GTSAM_ERRORS + (np.linalg.LinAlgError,):
        img.cov_fixed = None  # published as unknown
    return True


def keep(m: MapState, img: ImageRecord) -> None:
    """Count a new prior-only image among those whose features stay; drop the oldest's."""
    m.prior_only_kept[img.idx] = None
    keep_newest(m, m.prior_only_kept, m.cfg.prior_only_keep_images)


def joined(m: MapState, img: ImageRecord) -> None:
    """Stop counting a prior-only image that registered."""
    m.prior_only_kept.pop(img.idx, None)
