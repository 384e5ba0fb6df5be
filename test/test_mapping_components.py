"""The mapper's components one by one: observation store, triangulation, prior gate, rekeying.

The behavioural tests (test_mapping, test_revisits, test_mapper_crash) drive the whole mapper;
these check each part's own contract on small inputs, and the invariants that tie the parts
together on a full run (the store and the graph's projection factors are one relation; pose
variables are the registered images).
"""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping import Mapper, MapperConfig, PriorObservation, StepResult
from cvdsfm_ros.core.mapping import prior_factors as pf
from cvdsfm_ros.core.mapping import priors as pr
from cvdsfm_ros.core.mapping import registration, triangulation, updates
from cvdsfm_ros.core.mapping.factors import FactorSpec
from cvdsfm_ros.core.mapping.observations import Observations
from cvdsfm_ros.core.mapping.state import (PRIOR_ONLY, REGISTERED, ImageObservation,
                                           ImageRecord, ImageState, MapState)
from cvdsfm_ros.core.mapping.tracks import projection_matrix
from cvdsfm_ros.core.types import AERIAL, GROUND
from test_mapping import feed, make_problem, position_errors


@pytest.fixture(scope='module')
def run():
    """Run the mapper on synthetic correspondences (26 images, ground and drones)."""
    prob = make_problem(n_ground=20, n_aerial=6, n_points=2000, seed=2)
    m = Mapper(MapperConfig())
    feed(m, prob)
    return prob, m


def test_an_update_re_eliminating_most_landmarks_is_a_batch_rebuild(run):
    """Past rebuild_above_landmarks iSAM2 is rebuilt instead of updated; the map agrees."""
    prob, m = run  # 2000 points: under twice the default bound, never a batch
    assert m.graph.num_batch_updates == 0
    batch = Mapper(MapperConfig(rebuild_above_landmarks=100))
    feed(batch, prob)
    g = batch.graph
    assert g.num_batch_updates > 0 and g.num_rebuilds >= g.num_batch_updates
    keys = {int(k) for k in g.theta_view.keys()}
    n = sum(1 for k in keys if ga.landmark_key_mask(np.array([k], np.uint64))[0])
    g.rebuild_above_landmarks = n // 2 - 1  # every landmark re-eliminated: n / 2 > the bound
    assert g._batch_cheaper(keys)
    assert not g._batch_cheaper(set())  # a converged map: hardly any past the thresholds
    g.rebuild_above_landmarks = n // 2 + 1
    assert not g._batch_cheaper(keys)
    # the same map: every image registered, positions as good as the incremental ones
    base, err = position_errors(m, prob), position_errors(batch, prob)
    assert set(err) == set(base)
    assert np.median(list(err.values())) <= 1.2 * np.median(list(base.values())) + 0.05
    factors = {(f.data['lm'], f.data['img'], f.data['kp']) for f in g.specs.values()
               if f.kind == 'proj'}
    stored = {(lm, i, kp) for lm, t in batch.state.obs.tracks_of.items() for i, kp in t.items()}
    assert factors == stored
    # cached marginals outlive a batch update (it stands for an update), not another rebuild
    covs, key = batch.state.covs, next(iter(batch.state.registered())).key
    covs.mark_stale(g)
    covs.cache[key] = np.eye(6)
    g._batch_update()
    covs.mark_stale(g)
    assert key in covs.cache
    g.rebuild()
    covs.mark_stale(g)
    assert key not in covs.cache


# ---------------------------------------------------------------- observation store
def test_observation_store_keeps_its_two_indexes_in_step():
    """Observing, unobserving, retiring change both indexes; violations() finds a break."""
    obs = Observations()
    for i in range(3):
        obs.add_image(i, 5)
    a, b = obs.new_landmark(), obs.new_landmark()
    obs.observe(a, 0, 1)
    obs.observe(a, 1, 4)
    obs.observe(b, 2, 0)
    assert obs.track(a) == {0: 1, 1: 4} and obs.landmarks_of(1).tolist() == [-1] * 4 + [a]
    assert obs.violations() == []
    obs.unobserve(a, 0)
    assert obs.track(a) == {1: 4} and obs.lm_of[0][1] == -1 and obs.violations() == []
    obs.retire(a)
    assert not obs.has(a) and obs.lm_of[1][4] == -1 and len(obs) == 1
    obs.lm_of[0][2] = b  # a table entry the landmark does not list
    assert len(obs.violations()) == 1
    obs.lm_of[0][2] = -1
    # a localized image's lookup is one-sided by design; live() masks retired landmarks
    obs.set_lookup(1, np.array([0, 3]), np.array([b, a]))
    assert obs.violations(lookups=[1]) == [] and len(obs.violations()) == 2
    assert obs.live(obs.landmarks_of(1, np.array([0, 3]))).tolist() == [True, False]
    # after a rebuild: landmarks the graph lost go, and observations without a factor
    c = obs.new_landmark()
    obs.observe(c, 0, 0)
    obs.observe(c, 2, 3)
    obs.retire_missing(lambda lm: lm != b, kept={(c, 0)})
    assert not obs.has(b) and obs.track(c) == {0: 0} and obs.lm_of[2][3] == -1


def test_store_and_projection_factors_are_one_relation(run):
    """Every projection factor is an observation of the store and the other way round."""
    _, m = run
    s = m.state
    factors = {(f.data['lm'], f.data['img'], f.data['kp']) for f in s.graph.specs.values()
               if f.kind == 'proj'}
    stored = {(lm, i, kp) for lm, t in s.obs.tracks_of.items() for i, kp in t.items()}
    assert factors == stored and len(stored) > 1000
    assert s.obs.violations(s.loc_kept) == []
    for f in s.graph.specs.values():
        if f.kind == 'proj':
            assert f.keys == (s.by_idx[f.data['img']].key, ga.landmark_key(f.data['lm']))


def test_projection_table_and_bulk_values_match_the_specs(run):
    """The array view of the projection specs and of the estimate say what the specs say."""
    _, m = run
    s = m.state
    g = s.graph
    ids = g.store.proj.ids()
    want = sorted(i for i, f in g.specs.items() if f.kind == 'proj')
    assert ids.tolist() == want and len(want) > 1000
    t = g.store.proj
    for i in want[::97]:
        f = g.specs[i]
        assert (int(t.pose_key[i]), int(t.landmark_key[i])) == f.keys
        assert int(t.img[i]) == f.data['img'] and t.uv[i].tolist() == list(f.data['uv'])
    pkeys, poses, lkeys, points = ga.poses_and_points(g.estimate)
    assert len(pkeys) + len(lkeys) == g.estimate.size()
    for k, T in list(zip(pkeys, poses))[::5]:
        np.testing.assert_allclose(T, g.pose(int(k)), atol=1e-12)
    for k, X in list(zip(lkeys, points))[::101]:
        np.testing.assert_array_equal(X, g.point(int(k)))
    # the table's errors are those of each spec's own pose, landmark and camera
    errs = triangulation.reprojection_errors(s, ids)
    for k in range(0, len(ids), 211):
        f = g.specs[int(ids[k])]
        P = projection_matrix(s.K(s.by_idx[f.data['img']]), g.pose(f.keys[0]))  # noqa: N806
        x = P @ np.r_[g.point(f.keys[1]), 1.0]
        assert errs[k] == pytest.approx(np.linalg.norm(x[:2] / x[2] - f.data['uv']), abs=1e-9)
    with pytest.raises(KeyError):
        triangulation.reprojection_errors(s, [int(ids[-1]) + 10 ** 7])
    # removing a spec takes it out of the table, a rebuild (store cleared) keeps the rest
    store = type(g.store)()
    for i in want[:3]:
        store.put(i, g.specs[i], 0)
    store.remove([want[1]])
    assert store.proj.ids().tolist() == [want[0], want[2]]


def test_pose_variables_are_the_registered_images(run):
    """One stable key per image; no variable of an image that is not registered (no orphan)."""
    _, m = run
    s = m.state
    keys = {int(k) for k in s.graph.estimate.keys() if ga.is_pose_key(k)}
    assert keys == {img.key for img in s.by_idx if img.state == REGISTERED}
    assert any(img.state == PRIOR_ONLY for img in s.by_idx) or s.num_pieces >= 1
    assert len({img.key for img in s.by_idx}) == len(s.by_idx)


# ---------------------------------------------------------------- triangulation
def test_triangulated_landmarks_reproject_and_bad_points_are_refused(run):
    """Landmarks of the map reproject in their images; check_point refuses a bad point."""
    _, m = run
    s = m.state
    errs = triangulation.reprojection_errors(
        s, [i for i, f in s.graph.specs.items() if f.kind == 'proj'])
    assert np.all(np.isfinite(errs)) and np.all(errs <= s.cfg.max_reproj_px + 1e-6)
    # a landmark seen three times: its exact pixels give it back; one view 25 px off, none
    lm = next(j for j, t in s.obs.tracks_of.items() if len(t) >= 3)
    views = [s.by_idx[i] for i in sorted(s.obs.track(lm))[:3]]
    X = s.graph.point(ga.landmark_key(lm))  # noqa: N806
    Ps = np.stack([projection_matrix(s.K(i), s.current_T(i)) for i in views])  # noqa: N806
    uv = np.array([(P @ np.r_[X, 1.0])[:2] / (P @ np.r_[X, 1.0])[2] for P in Ps])
    centers = np.stack([s.current_T(i)[:3, 3] for i in views])
    got = triangulation.check_point(s, Ps, uv, centers, 0.0)
    assert got is not None and np.allclose(got, X, atol=1e-6)
    assert triangulation.check_point(s, Ps, uv + [[0, 0], [0, 0], [25.0, 25.0]], centers,
                                     0.0) is None
    assert triangulation.check_point(s, Ps, uv, centers, 179.0) is None  # too small an angle


def test_new_landmarks_are_capped_and_spread_over_the_image():
    """A cap on the landmarks an image adds keeps them spread; the map stays accurate."""
    rng = np.random.default_rng(0)
    corner = rng.uniform(0, 80, (500, 2))  # one textured corner cell of 80 x 80 px
    spread = rng.uniform(0, 1, (100, 2)) * [640, 480]
    views = np.r_[np.full(500, 3), np.full(100, 2)]  # the corner's tracks are longer
    pick = triangulation.spread_over_image(np.r_[corner, spread], views, 640, 480, 100)
    assert len(pick) == 100 == len(set(pick))
    assert sum(i < 500 for i in pick) <= 10  # not every slot to the corner
    assert triangulation.spread_over_image(corner, np.full(500, 2), 640, 480, 50) == \
        list(range(50))  # one cell: keypoint order
    prob = make_problem(n_ground=16, n_aerial=4, n_points=2000, seed=1)
    runs = {}
    for cap in (0, 10):
        m = Mapper(MapperConfig(max_new_landmarks_per_image=cap))
        feed(m, prob)
        runs[cap] = m
    full, capped = runs[0].state, runs[10].state
    assert len(capped.obs.tracks_of) < 0.7 * len(full.obs.tracks_of)
    err = position_errors(runs[10], prob)
    assert len(err) >= len(position_errors(runs[0], prob)) >= 0.85 * len(prob.images)
    assert np.mean(list(err.values())) < 0.5


def test_a_mapper_behind_its_input_waits_longer_for_a_global_update():
    """Due at the fraction; while input waits, at global_update_behind_factor times it."""
    def state(n_new: int, waiting: bool, factor: float = 3.0):
        cfg = MapperConfig(global_update_fraction=0.05, global_update_behind_factor=factor)
        return SimpleNamespace(
            cfg=cfg, graph=SimpleNamespace(defer=True, num_deferred_poses=lambda: n_new),
            by_idx=[SimpleNamespace(state=REGISTERED)] * (100 + n_new),
            input_waiting=lambda: waiting)

    assert not updates.global_update_due(state(4, False))
    assert updates.global_update_due(state(5, False))
    assert not updates.global_update_due(state(5, True))
    assert not updates.global_update_due(state(14, True))
    assert updates.global_update_due(state(16, True))
    assert updates.global_update_due(state(5, True, factor=1.0))
    assert not updates.global_update_due(state(0, False))


# ---------------------------------------------------------------- prior gate
def _gate_state(**config):
    s = MapState(MapperConfig(**{'trust_pnp_inliers': 40, 'trust_map_pnp_inliers': 40,
                                 **config}))
    o = ImageObservation('a', 'car0', GROUND, 1, None, 640, 480, np.zeros((0, 2)))
    img = ImageRecord(0, o, s.cameras.for_image(o))
    img.prior = PriorObservation('a', 10.0, 5.0, 0.3, np.diag([1.0, 1.0, np.radians(3) ** 2]),
                                 gps_enu_m=np.array([10.0, 5.0, 1.6]),
                                 gps_sigma_m=np.array([3.0, 3.0, 5.0]))
    return s, img


def _pose(x, y, yaw):
    T = np.eye(4)  # noqa: N806
    T[:3, :3] = pr.nominal_rotation(yaw, 0.0)
    T[:3, 3] = [x, y, 1.6]
    return T


def test_prior_gate_accepts_rejects_and_lets_pnp_with_gps_overrule():
    """d^2 within the gate: accepted; beyond it rejected, unless many inliers and GPS agree."""
    s, img = _gate_state()
    res = StepResult()
    assert pf.gate_d2(s, img, _pose(10.0, 5.0, 0.3)) == pytest.approx(0.0, abs=1e-9)
    assert registration.prior_agrees(s, img, _pose(11.0, 5.5, 0.32), 20, res)
    far = _pose(16.0, 5.0, 0.3)  # 6 sigma off the prior, 2 sigma off the GPS
    assert pf.gate_d2(s, img, far) == pytest.approx(36.0, rel=1e-6)
    assert s.cfg.max_prior_mahalanobis_sq < 36.0
    assert not registration.prior_agrees(s, img, far, 20, res)
    assert res.rejected == ['a'] and s.num_rejected == 1 and not img.prior_outlier
    assert registration.prior_agrees(s, img, far, 40, res)  # strong PnP that GPS backs
    assert img.prior_outlier and s.num_rejected == 1
    img.prior_outlier = False
    very_far = _pose(30.0, 5.0, 0.3)  # outside the GPS gate too: rejected however strong
    assert not registration.prior_agrees(s, img, very_far, 400, res) and s.num_rejected == 2


def test_a_strong_pnp_pose_overrules_a_fix_that_stands_out_of_its_neighbours_fixes():
    """A strong PnP pose 20 m off its prior and its GPS fix, which its neighbours' fixes place.

    Where the difference of the image's fix and each neighbour's fix disagrees with that of
    their map poses (a multipath fix), both the prior and the fix are left out, the fix kept
    for the height. A map off as a whole keeps the differences, and the pose is rejected; so
    it is with too few neighbours with a fix, too few inliers or the rule off.
    """
    s, img = _gate_state(trust_map_neighbors=2)
    poses = {}
    s.by_idx = [img]
    for idx, x in ((1, 26.0), (2, 28.0), (3, 32.0)):  # the image lies at x = 30 in the map
        o = ImageObservation(f'n{idx}', 'car0', GROUND, idx + 1, None, 640, 480,
                             np.zeros((0, 2)))
        nb = ImageRecord(idx, o, s.cameras.for_image(o), state=REGISTERED)
        nb.prior = PriorObservation(o.image_id, x, 5.0, 0.3,
                                    np.diag([9.0, 9.0, np.radians(3) ** 2]),
                                    gps_enu_m=np.array([x + 0.5, 5.0, 1.6]),
                                    gps_sigma_m=np.array([3.0, 3.0, 5.0]))
        s.by_idx.append(nb)
        poses[nb.key] = _pose(x + 1.0, 5.0, 0.3)
    s.graph = SimpleNamespace(has=lambda k: k in poses, pose=lambda k: poses[k])
    s.tracks.neighbors = {0: {1: 80, 2: 60, 3: 10}}
    far = _pose(30.0, 5.0, 0.3)  # its fix and prior say x = 10
    assert not registration.gps_agrees(s, img.prior, far)

    def verdict(pose=far, inliers=400):
        img.prior_outlier = img.gps_outlier = False
        return registration.prior_agrees(s, img, pose, inliers, StepResult())

    assert verdict() and img.prior_outlier and img.gps_outlier
    sig = {f.kind: f for f in pf.prior_specs(s, img, img.key, [])}['trans_prior'].data['sigmas']
    assert sig[0] == sig[1] == pytest.approx(np.sqrt(pf.GPS_XY_FREE_VAR_M2)) and sig[2] == 5.0
    assert not verdict(inliers=39)
    for nb in s.by_idx[1:]:  # the map off as a whole: every pose 20 m east of its fix
        nb.prior.gps_enu_m = nb.prior.gps_enu_m - [20.0, 0.0, 0.0]
    assert not verdict() and not img.prior_outlier
    for nb in s.by_idx[1:]:
        nb.prior.gps_enu_m = nb.prior.gps_enu_m + [20.0, 0.0, 0.0]
    s.by_idx[2].prior.gps_enu_m = None  # one neighbour without a fix: the next one counts
    assert verdict()
    del poses[s.by_idx[3].key]
    assert not verdict()  # one neighbour with a fix of the two wanted
    s.by_idx[2].prior.gps_enu_m = np.array([28.5, 5.0, 1.6])
    assert verdict()
    s.cfg = dataclasses.replace(s.cfg, trust_map_neighbors=0)
    assert not verdict()


def test_prior_factors_weigh_by_matches_and_skip_an_overruled_prior():
    """The paper's w = 1 / (1 + alpha N): a well-matched image leans less on its prior."""
    s, img = _gate_state()
    img.n_map_matches = 0
    few = {f.kind: f for f in pf.prior_specs(s, img, img.key, [])}
    img.n_map_matches = 200
    many = {f.kind: f for f in pf.prior_specs(s, img, img.key, [])}
    assert set(few) == {'xy_yaw', 'trans_prior'}
    ratio = np.trace(many['xy_yaw'].data['cov']) / np.trace(few['xy_yaw'].data['cov'])
    assert ratio == pytest.approx(1.0 + s.cfg.alpha * 200)
    img.prior_outlier = True
    assert {f.kind for f in pf.prior_specs(s, img, img.key, [])} == {'trans_prior'}


# ---------------------------------------------------------------- persistence
def test_save_load_round_trip_keeps_every_image_field(run, tmp_path):
    """Every field of every image record survives a save / load, and the store with it."""
    _, m = run
    m.save(tmp_path / 'map')
    m2 = Mapper.load(tmp_path / 'map')
    for a, b in zip(m.state.by_idx, m2.state.by_idx):
        for f in dataclasses.fields(ImageRecord):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            if f.name == 'obs':
                for g in dataclasses.fields(ImageObservation):
                    x, y = getattr(va, g.name), getattr(vb, g.name)
                    assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y
            elif f.name == 'prior':
                assert (va is None) == (vb is None)
            elif isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
                assert np.allclose(va, vb), f.name
            else:
                assert va == vb, (f.name, va, vb)
    assert m2.state.obs.tracks_of == m.state.obs.tracks_of
    assert isinstance(m2.state.by_idx[0].state, ImageState)


def test_a_format_1_map_is_renumbered_by_image(run, tmp_path):
    """A map saved when pose variables were numbered by slot loads with the same poses."""
    _, m = run
    d = tmp_path / 'map'
    m.save(d)
    meta = json.loads((d / 'mapper.json').read_text())
    reg = [n for n, im in enumerate(meta['images']) if im['state'] == 'registered']
    slot = {n: len(reg) - 1 - r for r, n in enumerate(reg)}  # another numbering than idx
    old_key = {ga.pose_key(n): ga.pose_key(slot[n]) for n in reg}
    for n, im in enumerate(meta['images']):
        im['slot'] = slot.get(n)
    for _, js in meta['specs']:
        js['keys'] = [old_key.get(k, k) for k in js['keys']]
    meta['format'] = 1
    (d / 'mapper.json').write_text(json.dumps(meta))
    with np.load(d / 'arrays.npz') as z:
        arrays = {k: z[k] for k in z.files}
    arrays['pose_keys'] = np.array([old_key.get(int(k), int(k)) for k in arrays['pose_keys']],
                                   dtype=np.uint64)
    with open(d / 'arrays.npz', 'wb') as f:
        np.savez_compressed(f, **arrays)
    m2 = Mapper.load(d)
    before, after = m.poses(with_covariance=False), m2.poses(with_covariance=False)
    assert set(after) == set(before)
    for i in before:
        assert np.allclose(after[i].T_map_cam, before[i].T_map_cam, atol=0.03), i
    assert m2.state.obs.violations(m2.state.loc_kept) == []


def test_status_message_says_what_waits():
    """The status names a wait for a global update only while images wait for one."""
    prob = make_problem(n_ground=12, n_aerial=0, n_points=1500, seed=6)
    m = Mapper(MapperConfig(global_update_fraction=0.5))
    saw_waiting = False
    for k, im in enumerate(prob.images):
        m.add_image(im)
        m.add_prior(prob.priors[im.image_id])
        for a, b, idx, mask in prob.matches:
            if max(a, b) == k:
                m.add_matches(a, b, idx, mask)
        m.step()
        st = m.status()
        waiting = 'waiting for the next global update' in st['message']
        assert waiting == (st['deferred_images'] > 0), st
        saw_waiting |= waiting
    m.step()  # idle: the deferred images go to iSAM2
    st = m.status()
    assert saw_waiting and st['deferred_images'] == 0
    assert 'global update' not in st['message'] and 'map pieces' in st['message']


def test_a_measured_attitude_sets_the_tilt_of_a_prior_only_pose():
    """Gimbal pitch and roll reach the pose placed from the priors, held at their sigma."""
    from cvdsfm_ros.core.features.ground_plane import tilt_of_rotation
    from cvdsfm_ros.core.mapping import prior_only as po
    cfg = MapperConfig(measured_tilt_sigma_deg=2.0)
    s = MapState(cfg)
    s.geo = True
    for measured, want_pitch, want_roll, want_sigma in ((True, 19.0, -3.0, 2.0),
                                                        (False, cfg.ground_pitch_deg, 0.0,
                                                         cfg.ground_tilt_sigma_deg)):
        o = ImageObservation('a', 'car0', GROUND, 1, None, 640, 480, np.zeros((0, 2)),
                             pitch_down_deg=19.0 if measured else None,
                             roll_deg=-3.0 if measured else None, attitude_measured=measured)
        img = ImageRecord(0, o, s.cameras.for_image(o))
        img.prior = PriorObservation('a', 10.0, 5.0, 0.3,
                                     np.diag([1.0, 1.0, np.radians(3) ** 2]),
                                     gps_enu_m=np.array([10.0, 5.0, 1.6]),
                                     gps_sigma_m=np.array([3.0, 3.0, 5.0]))
        assert po.place(s, img)
        pitch, roll = np.degrees(tilt_of_rotation(img.T_fixed[:3, :3]))
        assert abs(pitch - want_pitch) < 0.5 and abs(roll - want_roll) < 0.5
        assert np.degrees(pf.kind_nominal(s, img)[1]) == pytest.approx(want_sigma)
        assert abs(np.degrees(pr.wrap(pr.camera_yaw(img.T_fixed[:3, :3]) - 0.3))) < 0.5


def _spy_global_flushes(monkeypatch) -> list:
    """Record (iSAM2 poses, extra iterations) of each Graph.flush made by a global update."""
    from cvdsfm_ros.core.mapping import updates
    from cvdsfm_ros.core.mapping.graph import Graph
    seen, inside = [], []
    graph_flush, global_flush = Graph.flush, updates.flush

    def graph_spy(self, iterations=0):
        if inside:
            seen.append((self.num_isam_poses(), iterations))
        return graph_flush(self, iterations)

    def global_spy(s):
        inside.append(1)
        try:
            return global_flush(s)
        finally:
            inside.pop()

    monkeypatch.setattr(Graph, 'flush', graph_spy)
    monkeypatch.setattr(updates, 'flush', global_spy)
    return seen


def test_each_registered_image_is_announced_before_the_global_update_after_it(monkeypatch):
    """on_registered gets every new image in its step, before a global update that follows."""
    from cvdsfm_ros.core.mapping import updates
    prob = make_problem(n_ground=20, n_aerial=6, n_points=2000, seed=2)
    events, steps = [], []
    global_flush, register = updates.flush, registration.register

    def flush_spy(s):
        events.append(('flush', None))
        return global_flush(s)

    def register_spy(s, img, *args):
        ok = register(s, img, *args)
        if ok:
            events.append(('registered', img.obs.image_id))
        return ok

    monkeypatch.setattr(updates, 'flush', flush_spy)
    monkeypatch.setattr(registration, 'register', register_spy)
    m = Mapper(MapperConfig(global_update_fraction=0.2))
    announced = {}

    def hook(iid, p):
        events.append(('announced', iid))
        announced[iid] = p

    m.on_registered = hook
    feed(m, prob, on_step=steps.append)
    registered = [iid for kind, iid in events if kind == 'registered']
    assert len(registered) >= 15 and events.count(('flush', None)) >= 3
    for k, (kind, iid) in enumerate(events):
        if kind == 'registered':  # announced next, before any global update
            assert events[k + 1] == ('announced', iid)
    # the images that started the map too
    assert set(announced) == {iid for r in steps for iid in r.registered + r.localized}
    for r in steps:  # the step's own output holds an announced image only where it moved
        for iid in set(r.changed) & set(r.registered) & set(announced):
            assert np.abs(r.changed[iid].T_map_cam - announced[iid].T_map_cam).max() > 1e-3
    assert all(p.cov6 is not None for p in announced.values())


def test_post_updates_after_a_global_update_only_in_small_maps(monkeypatch):
    """Past global_update_post_updates_max_poses a global update runs no extra iSAM2 steps."""
    prob = make_problem(n_ground=20, n_aerial=6, n_points=2000, seed=2)
    seen = _spy_global_flushes(monkeypatch)
    feed(Mapper(MapperConfig(global_update_post_updates_max_poses=10)), prob)
    assert {it for n, it in seen if n <= 10} == {1}
    assert {it for n, it in seen if n > 10} == {0}


def test_post_updates_wait_for_idle_time_while_input_waits(monkeypatch):
    """Far behind its input, a map past the bound leaves the extra steps to the idle step.

    A few images behind (global_update_post_updates_behind_images or fewer) it keeps them.
    """
    from cvdsfm_ros.core.mapping.graph import Graph
    prob = make_problem(n_ground=20, n_aerial=6, n_points=2000, seed=2)
    seen, settled = _spy_global_flushes(monkeypatch), []
    graph_settle = Graph.settle

    def settle_spy(self, n):
        settled.append(self.held)
        return graph_settle(self, n)

    monkeypatch.setattr(Graph, 'settle', settle_spy)
    cfg = MapperConfig(global_update_post_updates_behind_max_poses=10,
                       global_update_post_updates_behind_images=8)
    near = Mapper(cfg)
    near.state.input_waiting, near.state.images_waiting = (lambda: True), (lambda: 8)
    feed(near, prob, final_steps=0)
    assert seen and {it for _, it in seen} == {1}
    assert near.status()['global_updates_behind_input'] == 0
    seen.clear()
    m = Mapper(cfg)
    m.state.input_waiting, m.state.images_waiting = (lambda: True), (lambda: 9)
    feed(m, prob, final_steps=0)
    assert {it for n, it in seen if n <= 10} == {1}
    assert {it for n, it in seen if n > 10} == {0}
    assert not settled  # no idle step while input waits: that input comes first
    left_out = m.status()['global_updates_behind_input']
    assert left_out == sum(1 for n, _ in seen if n > 10) > 0
    m.state.input_waiting = lambda: False
    settled.clear()
    assert not m.status()['settled']  # held variables: an idle step has work
    m.step()  # idle: the held variables are relinearized
    assert settled and settled[0] and not m.graph.held
    assert m.status()['settled']
    offline = Mapper(MapperConfig(global_update_post_updates_behind_max_poses=10))
    seen.clear()
    feed(offline, prob)  # nothing ever waits offline: every global update has its extra step
    assert {it for _, it in seen} == {1} and offline.status()['global_updates_behind_input'] == 0


def test_rel_z_factor_error_and_jacobians():
    """The take-off height term differences two camera heights; its jacobians are right."""
    rng = np.random.default_rng(5)
    ki, kj = gtsam.symbol('x', 0), gtsam.symbol('x', 1)
    f = pr.rel_z_factor(ki, kj, 2.5, 0.5)
    for _ in range(3):
        Ti, Tj = (ga.pose_exp(rng.normal(0, [0.5, 0.5, 0.5, 10, 10, 10])) for _ in range(2))
        v = gtsam.Values()
        v.insert(ki, gtsam.Pose3(Ti))
        v.insert(kj, gtsam.Pose3(Tj))
        e = Ti[2, 3] - Tj[2, 3] - 2.5
        assert f.error(v) == pytest.approx(0.5 * (e / 0.5) ** 2, rel=1e-9)
        A, b = f.linearize(v).jacobian()
        for n, (key, T) in enumerate(((ki, Ti), (kj, Tj))):
            for c in range(6):
                d = np.zeros(6)
                d[c] = 1e-6
                w = gtsam.Values(v)
                w.update(key, gtsam.Pose3(T @ ga.pose_exp(d)))
                de = (w.atPose3(ki).translation()[2] - w.atPose3(kj).translation()[2]) - \
                    (Ti[2, 3] - Tj[2, 3])
                assert A[0, 6 * n + c] == pytest.approx(de / 1e-6 / 0.5, abs=1e-4)


def _drone(s, name, stamp, rel_m, gps_z):
    o = ImageObservation(name, 'drone0', AERIAL, stamp, None, 640, 480, np.zeros((0, 2)),
                         altitude_takeoff_m=rel_m)
    img = ImageRecord(len(s.by_idx), o, s.cameras.for_image(o))
    img.prior = PriorObservation(name, 0.0, 0.0, 0.0, np.diag([1.0, 1.0, 0.1]),
                                 gps_enu_m=np.array([0.0, 0.0, gps_z]),
                                 gps_sigma_m=np.array([3.0, 3.0, 3.0]))
    s.images[name] = img
    s.by_idx.append(img)
    pf.terrain_sample(s, img)
    return img


def test_a_height_above_the_take_off_point_is_over_the_flight_s_take_off_height():
    """A drone's relative altitude counts from where its flight's GPS puts its take-off point.

    The ground under the drones lies at -37 m (a ground camera's GPS says so), the drones
    took off 3 m lower and report 40 m over that point: their heights are near 0 m, not the
    3 m that "40 m over the ground" gives. The map's own term ties two of them by their
    altitudes' difference instead, whatever their take-off point's height.
    """
    s = MapState(MapperConfig())
    s.geo = True
    o = ImageObservation('car', 'car0', GROUND, 0, None, 640, 480, np.zeros((0, 2)))
    car = ImageRecord(0, o, s.cameras.for_image(o))
    car.prior = PriorObservation('car', 0.0, 0.0, 0.0, np.diag([1.0, 1.0, 0.1]),
                                 gps_enu_m=np.array([0.0, 0.0, -37.0 + 2.0]),
                                 gps_sigma_m=np.array([0.1, 0.1, 0.1]))
    s.images['car'] = car
    s.by_idx.append(car)
    pf.terrain_sample(s, car)
    drones = [_drone(s, f'd{i}', 10 + i, 40.0 + 0.5 * i, 0.5 * i + (-1) ** i * 0.5)
              for i in range(8)]
    assert len(s.terrain) == 1  # the drones say nothing of the ground under them
    t0 = s.takeoff.height('drone0', exclude='d3')
    assert t0.height_m == pytest.approx(-40.0, abs=0.7) and t0.sigma_m < 1.5
    _, _, z, z_sigma = pf.kind_nominal(s, drones[3])
    assert z == pytest.approx(1.5, abs=0.8) and z_sigma < 2.0
    # in the map the GPS factors hold the take-off height: the prior is the terrain's alone
    _, _, z_map, z_map_sigma = pf.kind_nominal(s, drones[3], in_map=True)
    assert z_map == pytest.approx(-37.0 + 41.5, abs=0.6) and z_map_sigma > 4.0
    assert pf.takeoff_specs(s, drones[3], drones[3].key) == []  # nothing registered yet
    for d in drones[:2] + drones[4:]:
        d.state = REGISTERED
        s.graph.update([FactorSpec('pose_prior', (d.key,), {'T': np.eye(4).tolist(),
                                                            'sigmas': [0.1] * 6})],
                       {d.key: ga.pose3(np.eye(4))})
    (link,) = pf.takeoff_specs(s, drones[3], drones[3].key)
    assert link.kind == 'rel_z' and link.keys == (drones[3].key, drones[4].key)
    assert link.data['dz'] == pytest.approx(-0.5)
