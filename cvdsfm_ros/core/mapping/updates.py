"""Global updates: when the deferred factors go to iSAM2, and the landmark work after them.

With deferred updates (``global_update_fraction`` > 0) a registered image is refined with the
map held, and iSAM2 takes the new images' factors in one update once they reach
``global_update_fraction`` of its images, or at an idle step (see :mod:`.graph`). The map
moved then: every observation is checked again, images that failed against the old map get
another try and landmarks that only now reproject together (e.g. two pieces) may merge.

The extra iSAM2 steps after a global update (``global_update_post_updates``) run only in maps
of up to ``global_update_post_updates_max_poses`` poses: in the throughput bench they were more
than half of the global updates' time from 400 images on, and leaving them out there changed
the mean position error by 0.01 m at most (0.08-0.10 m either way); in small maps, where one global
update carries one or two images, they matter (without them the ``small`` world's aerial yaw
median rose from 1.1 to 5.5 deg).

They are also left out in maps of more than ``global_update_post_updates_behind_max_poses``
poses while more than ``global_update_post_updates_behind_images`` images wait for the mapper
(``MapState.images_waiting``, set by the live mapper node; offline nothing ever waits): a live
graph far behind spends its time on the new images, and the next idle step (no input for a
while) relinearizes every variable as iSAM2 would (:meth:`Graph.settle`). A few images behind
(a step's worth), the extra steps still run: without them a ground chain registers against
landmarks one Gauss-Newton step from where they converge, and starts new map pieces (default
world, 4 images behind, ``bench/behind.py``: 15 pieces instead of 11, aligned mean 1.18
instead of 0.72 m). In the ``default`` world (first 120 images) the extra steps were
60% of the global updates' time (one cost 1.2x the update before it, median; 0.4-2.3x). Each
relinearizes thousands of variables, as a relinearized pose takes in the landmarks it sees,
and GTSAM detaches each of their cliques with a scan of a list of all the others: an update
that re-eliminates enough of them is made as a batch rebuild (:mod:`.graph`, "Batch
updates").
"""

from __future__ import annotations

from cvdsfm_ros.core.mapping import triangulation as tri
from cvdsfm_ros.core.mapping.state import REGISTERED, MapState


def global_update_due(s: MapState) -> bool:
    """Deferred mode: whether the poses waiting for iSAM2 reach the set fraction.

    While new input waits for the mapper (a live node behind its input) the fraction is
    ``global_update_behind_factor`` times larger: the waiting images register first, each
    against the map as its last global update left it, and fewer global updates take more.
    """
    if not s.graph.defer:
        return False
    n_new = s.graph.num_deferred_poses()
    if n_new == 0:
        return False
    n_map = sum(1 for i in s.by_idx if i.state == REGISTERED) - n_new
    fraction = s.cfg.global_update_fraction
    if s.cfg.global_update_behind_factor > 1.0 and s.input_waiting():
        fraction *= s.cfg.global_update_behind_factor
    return n_new >= fraction * n_map


def flush(s: MapState) -> bool:
    """Hand the deferred factors to iSAM2, then check every observation; returns whether any.

    The check gives the mean reprojection error of the map (kept in ``s.reproj_cache``).
    """
    s.covs.forget_deferred(s.graph)
    post = s.cfg.global_update_post_updates
    n_poses = s.graph.num_isam_poses() if post else 0
    if n_poses > s.cfg.global_update_post_updates_max_poses:
        post = 0
    behind = bool(post) and n_poses > s.cfg.global_update_post_updates_behind_max_poses and \
        s.input_waiting() and \
        s.images_waiting() > s.cfg.global_update_post_updates_behind_images
    flushed = s.graph.flush(0 if behind else post)
    if flushed and behind:  # the next idle step relinearizes everything (Graph.settle)
        s.graph.held = True
        s.num_post_updates_left_out += 1
    s.sync_if_rebuilt()
    if flushed:
        s.reproj_cache = (s.reproj_state(), tri.filter_all_landmarks(s))
        for img in s.by_idx:
            if img.state != REGISTERED:
                img.failed_at = img.failed_reg = 0
        reg = {i.idx: i for i in s.registered()}
        for idx in s.merge_after_flush:
            if idx in reg:
                tri.merge_duplicates(s, reg[idx], reg)
    s.merge_after_flush = []
    return flushed
