"""Revisits localized without growing the map; prior-only images kept out of iSAM2."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cvdsfm_ros.core.adapters import gtsam_adapter as ga  # noqa: E402
from cvdsfm_ros.core.mapping import Mapper, MapperConfig  # noqa: E402
from cvdsfm_ros.core.mapping.tracks import Tracks  # noqa: E402
from test_mapping import feed, make_problem  # noqa: E402


def second_pass(m: Mapper, prob, tag: str = 'again', steps: int = 2) -> dict:
    """Feed every frame again under a new id, matched with its first copy (all keypoints).

    Returns new id -> first id.
    """
    ids = {}
    for im in prob.images:
        new = f'{im.image_id}/{tag}'
        m.add_image(dataclasses.replace(im, image_id=new, stamp_ns=im.stamp_ns + 10 ** 10,
                                        keypoints=np.array(im.keypoints)))
        p = prob.priors[im.image_id]
        m.add_prior(dataclasses.replace(p, image_id=new, covariance=np.array(p.covariance)))
        q = np.arange(len(im.keypoints))
        m.add_matches(im.image_id, new, np.stack([q, q], 1))
        m.step()
        ids[new] = im.image_id
    for _ in range(steps):
        m.step()
    return ids


def pose_variables(m: Mapper) -> int:
    """Return the number of pose variables in iSAM2."""
    return sum(1 for k in m.graph.estimate.keys() if ga.is_pose_key(k))


@pytest.fixture(scope='module')
def revisited():
    """Return a mapper fed a world, then the same world again (new ids), and its counts."""
    prob = make_problem(n_ground=12, n_aerial=4, n_points=1500, seed=3)
    m = Mapper(MapperConfig())
    feed(m, prob)
    first = m.poses()
    n_factors, n_vars = len(m.graph.specs), pose_variables(m)
    obs = sum(len(v) for v in m.landmarks_table().values())
    ids = second_pass(m, prob)
    return m, prob, first, ids, n_factors, n_vars, obs


def test_a_revisit_is_localized_and_adds_nothing_to_the_map(revisited):
    """Second-pass copies are localized at their first copy; no factor, variable, observation."""
    m, prob, first, ids, n_factors, n_vars, obs = revisited
    poses = m.poses()
    reg_first = {i for i, r in first.items() if r.mode == 'registered'}
    assert len(reg_first) >= 10
    loc = {n for n, o in ids.items() if o in reg_first and poses[n].mode == 'localized'}
    assert len(loc) >= 0.9 * len(reg_first)
    assert m.status()['localized'] == len([r for r in poses.values() if r.mode == 'localized'])
    assert len(m.graph.specs) == n_factors and pose_variables(m) == n_vars
    assert sum(len(v) for v in m.landmarks_table().values()) == obs
    for n in loc:
        r, r0 = poses[n], m.poses()[ids[n]]
        # the same image localized against the map: where its first copy is
        assert np.linalg.norm(r.T_map_cam[:3, 3] - r0.T_map_cam[:3, 3]) < 0.05
        assert r.num_observations >= m.cfg.min_pnp_inliers
        assert r.cov6 is not None and np.all(np.linalg.eigvalsh(r.cov6) > 0)
        # the anchor's uncertainty plus its own: never more confident than the anchor
        assert np.trace(r.cov6[:3, :3]) >= np.trace(r0.cov6[:3, :3])


def test_a_third_pass_localizes_through_the_second(revisited):
    """Matched only with second-pass copies (the front end's nearest), it still localizes."""
    m, prob, first, ids, n_factors, n_vars, _ = revisited
    copies = {o: n for n, o in ids.items()}
    for im in prob.images:
        src = copies[im.image_id]
        new = f'{im.image_id}/third'
        m.add_image(dataclasses.replace(im, image_id=new, stamp_ns=im.stamp_ns + 2 * 10 ** 10,
                                        keypoints=np.array(im.keypoints)))
        q = np.arange(len(im.keypoints))
        m.add_matches(src, new, np.stack([q, q], 1))
        m.step()
    m.step()
    poses = m.poses()
    third = [n for n in poses if str(n).endswith('/third') and poses[n].mode == 'localized']
    assert len(third) >= 0.9 * sum(1 for n, o in ids.items() if poses[n].mode == 'localized')
    assert len(m.graph.specs) == n_factors and pose_variables(m) == n_vars


def test_without_the_rule_a_revisit_joins_the_map():
    """revisit_radius_m = 0: every copy registers and adds its pose variable."""
    prob = make_problem(n_ground=12, n_aerial=4, n_points=1500, seed=3)
    m = Mapper(MapperConfig(revisit_radius_m=0.0))
    feed(m, prob)
    n_vars = pose_variables(m)
    second_pass(m, prob)
    assert m.status()['localized'] == 0
    assert pose_variables(m) > 1.5 * n_vars


def test_old_localized_tables_are_dropped_and_tracks_stay_consistent():
    """Only the newest revisit_keep_images localized images keep keypoints and matches."""
    prob = make_problem(n_ground=12, n_aerial=4, n_points=1500, seed=3)
    m = Mapper(MapperConfig(revisit_keep_images=3))
    feed(m, prob)
    second_pass(m, prob)
    loc = [i for i in m.state.by_idx if i.state == 'localized']
    assert len(loc) > 3 and len(m.state.loc_kept) == 3
    for img in loc:
        kept = img.idx in m.state.loc_kept
        assert (len(img.obs.keypoints) > 0) == kept
        assert bool(m.tracks.neighbors.get(img.idx)) == kept
    poses = m.poses()
    assert all(poses[i.obs.image_id].mode == 'localized' for i in loc)  # poses stay
    t = m.tracks  # the union-find holds features of live images only after a rebuild
    t._rebuild_components()
    live = {a for a, b in t.pairs} | {b for a, b in t.pairs}
    assert all((f >> 24) in live for f in t.parent)


def test_tracks_remove_image_rebuilds_components():
    """A removed image leaves its pairs, and the tracks it joined split again."""
    t = Tracks()
    for i in range(3):
        t.add_image(i)
    t.add_matches(0, 1, np.array([[0, 0], [1, 1]]))
    t.add_matches(1, 2, np.array([[0, 3]]))
    assert t.component((0 << 24) | 0, 10) == {0: 0, 1: 0, 2: 3}
    t.remove_image(1)
    t._rebuild_components()
    assert t.component((0 << 24) | 0, 10) == {0: 0}
    assert t.matches(0, 1).shape == (0, 2) and 1 not in t.neighbors[0]


def test_prior_only_images_stay_out_of_the_map_and_join_it_once():
    """The orphan case: a prior-only image that registers later has one pose variable."""
    prob = make_problem(n_ground=14, n_aerial=4, n_points=2000, seed=4)
    late = prob.images[6].image_id
    m = Mapper(MapperConfig())
    feed(m, prob, skip=(late,))
    r = m.poses()[late]
    assert r.mode == 'prior_only' and r.cov6 is not None
    p = prob.priors[late]
    assert np.allclose(r.T_map_cam[:2, 3], [p.x_m, p.y_m], atol=0.5)
    n_reg = m.status()['registered']
    assert pose_variables(m) == n_reg  # no variable for it
    for a, b, idx, mask in prob.matches:
        if late in (a, b):
            m.add_matches(a, b, idx, mask)
    for _ in range(3):
        m.step()
    assert m.poses()[late].mode == 'registered'
    assert pose_variables(m) == m.status()['registered'] == n_reg + 1


def test_save_load_keeps_localized_and_prior_only(revisited, tmp_path):
    """Modes, poses and the kept tables of localized images survive save/load."""
    m = revisited[0]
    m.save(tmp_path / 'map')
    m2 = Mapper.load(tmp_path / 'map')
    a, b = m.poses(), m2.poses()
    assert set(a) == set(b)
    for i in a:
        assert a[i].mode == b[i].mode
        assert np.allclose(a[i].T_map_cam, b[i].T_map_cam, atol=0.03)
    assert m2.status()['localized'] == m.status()['localized']
    assert list(m2.state.loc_kept) == list(m.state.loc_kept)
    for idx in m.state.loc_kept:
        assert np.array_equal(m2.state.obs.lm_of[idx], m.state.obs.lm_of[idx])


def test_old_prior_only_images_drop_their_features():
    """Only the newest prior_only_keep_images prior-only images keep their features."""
    prob = make_problem(n_ground=14, n_aerial=4, n_points=2000, seed=4)
    lonely = tuple(prob.images[k].image_id for k in (5, 8, 11))
    m = Mapper(MapperConfig(prior_only_keep_images=1))
    feed(m, prob, skip=lonely)
    imgs = [m.images[i] for i in lonely]
    assert all(i.state == 'prior_only' for i in imgs)
    assert len(m.state.prior_only_kept) == 1
    for i in m.state.by_idx:
        if i.state == 'prior_only':
            assert (len(i.obs.keypoints) > 0) == (i.idx in m.state.prior_only_kept)
    assert sum(len(i.obs.keypoints) == 0 for i in imgs) >= 2
    assert all(m.poses()[i].mode == 'prior_only' for i in lonely)
