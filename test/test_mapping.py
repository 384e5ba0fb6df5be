"""Incremental mapper on synthetic correspondences (no rendering): geo frame, faults, I/O."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import gtsam
import numpy as np
import pytest

from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.mapping import (ImageObservation, Mapper, MapperConfig,
                                     PriorObservation, StepResult)
from cvdsfm_ros.core.mapping import batch, covariance
from cvdsfm_ros.core.mapping import priors as pr
from cvdsfm_ros.core.mapping.graph import FactorSpec
from cvdsfm_ros.core.mapping.mapper import phases_text
from cvdsfm_ros.core.types import AERIAL, GROUND, Intrinsics, yaw_of_rotation

W, H = 640, 480


@dataclass
class Problem:
    """Synthetic images, priors and matches with ground truth."""

    images: List[ImageObservation]
    priors: Dict[int, PriorObservation]
    matches: List[Tuple[int, int, np.ndarray, np.ndarray]]
    T_gt: Dict[int, np.ndarray]
    points: np.ndarray
    extra: dict = field(default_factory=dict)


def _project(T, K, X):
    R, t = T[:3, :3], T[:3, 3]
    Xc = (X - t) @ R
    z = Xc[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        uv = Xc[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, z


def make_problem(n_ground: int = 30, n_aerial: int = 12, n_points: int = 6000, seed: int = 0,
                 noise_px: float = 0.5, outlier_frac: float = 0.0, sigma_xy_m: float = 1.0,
                 sigma_yaw_rad: float = np.radians(2.0), max_pairs_per_image: int = 12,
                 min_shared: int = 30, radius_m: float = 30.0, focal_scale: float = 1.0,
                 intrinsics_every: int = 2) -> Problem:
    """Random points in 100 m x 100 m; ground cameras at 2 m (forward), aerial at 40-80 m.

    With ``radius_m`` > 35 the world grows for benchmarks: the ground loop has that radius,
    points fill a 100 m wide ring around it and the drones fly over the ring.
    """
    rng = np.random.default_rng(seed)
    big = radius_m > 35
    if big:
        ang = rng.uniform(0, 2 * np.pi, n_points)
        rad = radius_m + rng.uniform(-50, 50, n_points)
        X = np.column_stack([50 + rad * np.cos(ang), 50 + rad * np.sin(ang),
                             rng.exponential(2.0, n_points).clip(0, 15)])
    else:
        X = np.column_stack([rng.uniform(0, 100, n_points), rng.uniform(0, 100, n_points),
                             rng.exponential(2.0, n_points).clip(0, 15)])
    intr = Intrinsics.default_for(W, H)
    if focal_scale != 1.0:  # true focal differs from the mapper's f_init
        intr = Intrinsics(W, H, intr.fx_px * focal_scale, intr.fy_px * focal_scale, intr.cx_px,
                          intr.cy_px)
    K = intr.K
    ground, aerial = [], []
    for i in range(n_ground):  # forward along an arc, 2.5 m apart
        a = i * 2.5 / radius_m
        c = np.array([50 + radius_m * np.cos(a), 50 + radius_m * np.sin(a), 2.0])
        yaw = a + np.pi / 2 + 0.3 + rng.normal(0, 0.05)
        T = np.eye(4)
        T[:3, :3] = pr.nominal_rotation(yaw, np.radians(rng.normal(3, 2)))
        T[:3, 3] = c
        ground.append(T)
    for i in range(n_aerial):  # drones above the area, nadir to oblique
        if big:  # over the ring, following the ground loop
            a = 2 * np.pi * i / n_aerial + rng.normal(0, 0.02)
            r = radius_m + rng.normal(0, 10)
            c = np.array([50 + r * np.cos(a), 50 + r * np.sin(a), rng.uniform(40, 80)])
        else:
            c = np.array([rng.uniform(20, 80), rng.uniform(20, 80), rng.uniform(40, 80)])
        T = np.eye(4)
        T[:3, :3] = pr.nominal_rotation(rng.uniform(-np.pi, np.pi),
                                        np.radians(rng.uniform(60, 90)))
        T[:3, 3] = c
        aerial.append(T)
    # interleave the two streams by time
    T_gt, kinds = [], []
    ga_, aa = list(ground), list(aerial)
    every = max(1, int(round((n_ground + n_aerial) / max(n_aerial, 1))))
    k = 0
    while ga_ or aa:
        if aa and (k % every == every - 1 or not ga_):
            T_gt.append(aa.pop(0))
            kinds.append(AERIAL)
        else:
            T_gt.append(ga_.pop(0))
            kinds.append(GROUND)
        k += 1
    images, priors, vis = [], {}, []
    for i, (T, kind) in enumerate(zip(T_gt, kinds)):
        uv, z = _project(T, K, X)
        ok = (z > 0.5) & (z < 90) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & \
            (uv[:, 1] < H)
        ids = np.flatnonzero(ok)
        perm = rng.permutation(len(ids))
        ids = ids[perm]
        kp = uv[ids] + rng.normal(0, noise_px, (len(ids), 2))
        vis.append({int(p): j for j, p in enumerate(ids)})
        images.append(ImageObservation(i, 'car0' if kind == GROUND else 'drone0', kind,
                                       i * 100_000_000,
                                       intr if intrinsics_every and i % intrinsics_every == 0
                                       else None, W, H, kp))
        yaw = yaw_of_rotation(T[:3, :3])
        cov = np.diag([sigma_xy_m ** 2, sigma_xy_m ** 2, sigma_yaw_rad ** 2])
        noise = rng.multivariate_normal(np.zeros(3), cov)
        priors[i] = PriorObservation(i, T[0, 3] + noise[0], T[1, 3] + noise[1],
                                     yaw + noise[2], cov, 0.8)
    matches = []
    n = len(images)
    for i in range(n):
        shared = []
        for j in range(i):
            common = set(vis[i]) & set(vis[j])
            if len(common) >= min_shared:
                shared.append((len(common), j, common))
        shared.sort(key=lambda s: -s[0])
        for _, j, common in shared[:max_pairs_per_image]:
            pts = sorted(common)
            idx = np.array([[vis[j][p], vis[i][p]] for p in pts])
            n_out = int(round(outlier_frac * len(idx)))
            if n_out:
                bad = rng.choice(len(idx), n_out, replace=False)
                idx[bad, 1] = rng.integers(0, len(images[i].keypoints), n_out)
            matches.append((j, i, idx, np.ones(len(idx), bool)))
    return Problem(images, priors, matches, {i: T for i, T in enumerate(T_gt)}, X)


def feed(m: Mapper, prob: Problem, with_priors: bool = True, skip: Tuple[int, ...] = (),
         step_every: int = 1, final_steps: int = 2,
         on_step: Optional[Callable[[StepResult], None]] = None) -> None:
    """Online order: image i, its prior, its matches to earlier images, then step().

    ``final_steps`` idle steps follow the stream; ``on_step`` sees each step's result.
    """
    by_new: Dict[int, list] = {}
    for a, b, idx, mask in prob.matches:
        by_new.setdefault(max(a, b), []).append((a, b, idx, mask))
    for k, im in enumerate(prob.images):
        i = im.image_id
        m.add_image(im)
        if with_priors:
            m.add_prior(prob.priors[i])
        for a, b, idx, mask in by_new.get(i, []):
            if a in skip or b in skip:
                continue
            m.add_matches(a, b, idx, mask)
        if (k + 1) % step_every == 0:
            res = m.step()
            if on_step is not None:
                on_step(res)
    for _ in range(final_steps):
        m.step()
    # clean data: no step phase may have failed (a bug would show as fewer registrations)
    assert m.num_errors == 0, m.last_error


def position_errors(m: Mapper, prob: Problem, mode: Optional[str] = 'registered'):
    """Per-image position error (m) of the mapper's poses."""
    out = {}
    for i, r in m.poses(with_covariance=False).items():
        if mode is None or r.mode == mode:
            out[i] = float(np.linalg.norm(r.T_map_cam[:3, 3] - prob.T_gt[i][:3, 3]))
    return out


def _aligned_errors(m: Mapper, prob: Problem) -> np.ndarray:
    """Position errors after a similarity alignment of the registered poses to the truth."""
    poses = m.poses(with_covariance=False)
    ids = sorted(i for i, r in poses.items() if r.mode == 'registered')
    src = np.array([poses[i].T_map_cam[:3, 3] for i in ids])
    dst = np.array([prob.T_gt[i][:3, 3] for i in ids])
    s, R, t = pr.umeyama(src, dst)
    return np.linalg.norm(s * src @ R.T + t - dst, axis=1)


def _retract(T, xi):
    return (gtsam.Pose3(T) * gtsam.Pose3.Expmap(xi)).matrix()


def _num_jac(f, T, eps=1e-6):
    e0 = f(T)
    J = np.zeros((len(e0), 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        J[:, k] = (f(_retract(T, d)) - f(_retract(T, -d))) / (2 * eps)
    return J


def test_partial_prior_factor_error_and_jacobians():
    """x/y/yaw, tilt/z and relative-yaw errors match finite differences; yaw as in types."""
    rng = np.random.default_rng(3)
    for pitch in (0.0, 0.4, 1.2, np.pi / 2):
        T = np.eye(4)
        T[:3, :3] = pr.nominal_rotation(rng.uniform(-3, 3), pitch)
        T[:3, 3] = rng.normal(0, 10, 3)
        assert abs(pr.wrap(pr.camera_yaw(T[:3, :3]) - yaw_of_rotation(T[:3, :3]))) < 1e-6
        T = _retract(T, rng.normal(0, 0.05, 6))  # some roll too
        x0, y0, yaw0 = 1.0, -2.0, 0.3
        e, J = pr.xy_yaw_error(T, x0, y0, yaw0, True)
        assert np.allclose(e[:2], T[:2, 3] - [x0, y0])
        Jn = _num_jac(lambda A: pr.xy_yaw_error(A, x0, y0, yaw0)[0], T)
        assert np.allclose(J, Jn, atol=1e-5), (J, Jn)
        g0 = pr.gravity_in_camera(0.3)
        _, J = pr.tilt_z_error(T, g0, 2.0, True)
        assert np.allclose(J, _num_jac(lambda A: pr.tilt_z_error(A, g0, 2.0)[0], T), atol=1e-5)
        T2 = _retract(T, rng.normal(0, 0.3, 6))
        _, Ji, Jj = pr.rel_yaw_error(T, T2, 0.1, True)
        assert np.allclose(Ji, _num_jac(lambda A: pr.rel_yaw_error(A, T2, 0.1)[0], T),
                           atol=1e-5)
        assert np.allclose(Jj, _num_jac(lambda A: pr.rel_yaw_error(T, A, 0.1)[0], T2),
                           atol=1e-5)
    # the CustomFactor inside gtsam: whitened error and linearization agree with the above
    key = gtsam.symbol('x', 0)
    cov = np.diag([4.0, 1.0, 0.01])
    f = pr.xy_yaw_factor(key, 1.0, -2.0, 0.3, cov)
    v = gtsam.Values()
    v.insert(key, gtsam.Pose3(T))
    e, J = pr.xy_yaw_error(T, 1.0, -2.0, 0.3, True)
    assert f.error(v) == pytest.approx(0.5 * e @ np.linalg.solve(cov, e), rel=1e-9)
    A, b = f.linearize(v).jacobian()
    L = np.linalg.cholesky(np.linalg.inv(cov)).T
    assert np.allclose(np.abs(A), np.abs(L @ J), atol=1e-8)


def test_isam2_hands_custom_factors_its_values_without_copying():
    """With the linearization-point view held, prior factors see iSAM2's own Values object.

    Without it pybind11 copies every variable into each CustomFactor call, which made an
    iSAM2 update grow with (prior factors) x (variables); the Graph holds the view.
    """
    isam = ga.isam2(0.01, 1)
    view = ga.linearization_point_view(isam)
    same: List[bool] = []

    def fn(this, values, jacobians):
        same.append(values is view)
        e = np.asarray(values.atPose3(this.keys()[0]).translation()) - 1.0
        if jacobians is not None:
            jacobians[0] = np.c_[np.zeros((3, 3)), values.atPose3(this.keys()[0]).rotation()
                                 .matrix()]
        return e

    keys = [gtsam.symbol('x', i) for i in range(3)]
    factors = [ga.custom_factor(ga.gaussian([1.0] * 3), [k], fn) for k in keys]
    factors += [ga.pose_prior(k, np.eye(4), [0.1] * 6) for k in keys]
    isam.update(ga.graph(factors), ga.values({k: gtsam.Pose3() for k in keys}))
    assert len(same) >= len(keys) and all(same)
    assert view.size() == len(keys)  # a live view of the linearization point
    # the mapper's graph holds the view of each iSAM2 it creates, a rebuild's too
    g = Mapper(MapperConfig()).graph
    for _ in range(2):
        g.update([FactorSpec('pose_prior', (keys[0],), {'T': np.eye(4).tolist(),
                                                        'sigmas': [0.1] * 6})],
                 {keys[0]: gtsam.Pose3()})
        g.flush()
        assert g.theta_view.size() == g.isam.getLinearizationPoint().size() == 1
        assert g.theta_view.exists(keys[0])
        g.rebuild()


def test_covariance_conversion_matches_sampling():
    """Body [rot, trans] marginal -> ROS (x, y, z, rx, ry, rz) in the map frame."""
    rng = np.random.default_rng(1)
    T = _retract(np.eye(4), np.r_[0.3, -1.0, 2.0, 5.0, 1.0, -3.0])
    A = rng.normal(0, 1, (6, 6))
    cov_body = (A @ A.T + np.eye(6)) * 1e-5
    xi = rng.multivariate_normal(np.zeros(6), cov_body, 20000)
    samples = []
    for x in xi:
        Ts = _retract(T, x)
        rot = gtsam.Rot3.Logmap(gtsam.Rot3(Ts[:3, :3] @ T[:3, :3].T))  # map-frame rotation vector
        samples.append(np.r_[Ts[:3, 3] - T[:3, 3], rot])
    emp = np.cov(np.array(samples).T)
    conv = ga.pose_cov_to_ros(cov_body, T[:3, :3])
    assert np.allclose(conv, emp, atol=0.05 * np.abs(conv).max())
    # and a naive copy (no reorder) would be wrong
    assert not np.allclose(cov_body, emp, atol=0.05 * np.abs(conv).max())


@pytest.fixture(scope='module')
def full_run():
    """Run the full system on 30 ground + 10 aerial images plus one without matches."""
    prob = make_problem(n_ground=30, n_aerial=10, n_points=2500, seed=0)
    lonely = len(prob.images) - 5
    m = Mapper(MapperConfig())
    feed(m, prob, skip=(lonely,))
    return m, prob, lonely


def test_full_system_poses_in_geo_frame(full_run):
    """With priors the registered poses come out in the ENU frame, mean error < 0.5 m."""
    m, prob, lonely = full_run
    st = m.status()
    assert st['state'] == 'mapping_geo'
    assert st['registered'] >= 0.9 * (len(prob.images) - 1)
    err = position_errors(m, prob)
    assert np.mean(list(err.values())) < 0.5, err
    assert st['mean_reprojection_px'] < 1.0
    assert st['landmarks'] > 500 and len(m.landmarks()) == st['landmarks']
    # reported covariances are honest-ish: errors mostly within 3 sigma
    poses = m.poses()
    z = [err[i] / np.sqrt(np.trace(poses[i].cov6[:3, :3])) for i in err]
    assert np.mean(np.array(z) < 3.0) > 0.9


def test_published_covariance_carries_the_map_s_anchoring(full_run):
    """Each published position variance is the estimate's plus the anchoring's, x, y and z.

    The anchoring is what the marginals leave out when the map's fixes and priors share an
    error (a GNSS bias, the raster's georeferencing); the rotation block stays as it is.
    """
    m, prob, lonely = full_run
    sigma = m.state.cfg.anchor_sigma_m
    assert sigma > 0
    n = 0
    for i, r in m.poses().items():
        own = m._estimate_of(m.images[i], True)
        if own is None or own.cov6 is None:
            continue
        np.testing.assert_allclose(r.cov6[:3, :3] - sigma ** 2 * np.eye(3), own.cov6[:3, :3],
                                   rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(r.cov6[3:, :], own.cov6[3:, :], rtol=1e-9, atol=1e-15)
        n += 1
    assert n >= 0.9 * len(prob.images)


def test_phase_times_add_up_over_the_steps(full_run):
    """The status sums each phase over every step; the phases fit inside the steps' time."""
    m, _, _ = full_run
    totals = m.status()['phase_totals_s']
    assert totals['step'] > 0.0 and totals['register'] > 0.0
    top = ('sync_cameras', 'register', 'place_waiting', 'optimize', 'refine', 'changed_poses')
    assert sum(totals.get(k, 0.0) for k in top) <= totals['step']
    assert totals.get('global_update', 0.0) <= totals['register'] + totals.get('optimize', 0.0)
    text = phases_text(totals)
    assert text.startswith('step ') and 'register' in text


def test_image_without_matches_is_prior_only(full_run):
    """No matches -> placed from its prior, mode prior_only, larger covariance."""
    m, prob, lonely = full_run
    poses = m.poses()
    r = poses[lonely]
    assert r.mode == 'prior_only' and r.num_observations == 0
    p = prob.priors[lonely]
    assert np.allclose(r.T_map_cam[:2, 3], [p.x_m, p.y_m], atol=0.3)
    reg = [np.trace(q.cov6[:2, :2]) for q in poses.values() if q.mode == 'registered']
    assert np.trace(r.cov6[:2, :2]) > max(reg)
    assert np.all(np.linalg.eigvalsh(r.cov6) > 0)


def test_step_errors_are_counted_and_logged_once_per_kind(full_run, caplog):
    """Clean data: no errors. A fault inside step(): counted, traceback logged once, state kept."""
    m, prob, _ = full_run
    assert m.status()['errors'] == 0 and m.status()['last_error'] == ''
    before = dict(m.poses())

    def broken(res):
        raise RuntimeError('injected fault')

    m2 = Mapper(MapperConfig())
    feed(m2, Problem(prob.images[:8], prob.priors,
                     [x for x in prob.matches if max(x[:2]) < 8], prob.T_gt, prob.points))
    n = len(m2.poses())
    m2._refine = broken
    with caplog.at_level('ERROR', logger='cvdsfm_ros'):
        for _ in range(3):
            m2.step()
    st = m2.status()
    assert st['errors'] == 3 and 'injected fault' in st['last_error']
    assert 'broken' in st['last_error']  # where it happened
    logged = [r for r in caplog.records if 'first of its kind' in r.getMessage()]
    assert len(logged) == 1 and logged[0].exc_info is not None
    assert len(m2.poses()) == n
    assert m.poses().keys() == before.keys()


def test_a_failing_phase_does_not_stop_the_step(full_run):
    """Registration broken: each step counts the fault and still places prior-only images."""
    _, prob, _ = full_run
    m = Mapper(MapperConfig())

    def broken(res):
        raise ValueError('registration fault')

    m._register = broken
    sub = Problem(prob.images[:6], prob.priors, [x for x in prob.matches if max(x[:2]) < 6],
                  prob.T_gt, prob.points)
    with pytest.raises(AssertionError):  # feed() asserts a clean run
        feed(m, sub)
    st = m.status()
    assert st['errors'] == st['received'] + 2 and st['registered'] == 0
    assert st['prior_only'] == 6 and len(m.poses()) == 6


def test_variant_a_local_map_then_sim3():
    """Without prior factors: a local map, Sim(3)-aligned to the priors for output."""
    prob = make_problem(n_ground=20, n_aerial=6, n_points=2000, seed=1)
    m = Mapper(MapperConfig(use_prior_factors=False))
    feed(m, prob)
    assert m.status()['state'] == 'mapping_aligned'
    assert m.status()['registered'] >= 0.9 * len(prob.images)
    assert np.mean(_aligned_errors(m, prob)) < 0.2
    assert np.mean(list(position_errors(m, prob).values())) < 1.0  # own alignment to priors


def test_outlier_matches_do_not_break_it():
    """20% wrong matches marked as inliers: still registered, accurate."""
    prob = make_problem(n_ground=20, n_aerial=6, n_points=2000, seed=2, outlier_frac=0.2)
    m = Mapper(MapperConfig())
    feed(m, prob)
    st = m.status()
    assert st['registered'] >= 0.8 * len(prob.images)
    assert np.mean(list(position_errors(m, prob).values())) < 0.7
    assert np.median(_aligned_errors(m, prob)) < 0.2


@pytest.mark.parametrize('fraction', [0.0, 0.1])
def test_gtsam_exception_is_caught_and_mapping_continues(fraction):
    """A landmark seen once makes iSAM2 throw; its factors are dropped, mapping goes on.

    Plain iSAM2 (fraction 0) throws in the update; deferred, in the flush that follows.
    """
    prob = make_problem(n_ground=20, n_aerial=6, n_points=2000, seed=4)
    m = Mapper(MapperConfig(global_update_fraction=fraction))
    half = Problem(prob.images[:12], prob.priors, [x for x in prob.matches if max(x[:2]) < 12],
                   prob.T_gt, prob.points)
    feed(m, half)
    n0 = m.status()['registered']
    assert n0 >= 8
    img = m.images[0]
    bad = FactorSpec('proj', (img.key, ga.landmark_key(10 ** 6)),
                     {'uv': [320.0, 240.0], 'cam': img.cam_id, 'img': 0, 'kp': 0,
                      'lm': 10 ** 6})
    ids = m.graph.update([bad], {ga.landmark_key(10 ** 6): np.array([50.0, 50.0, 1.0])})
    if fraction:
        assert ids[0] is not None and m.graph.is_deferred(ga.landmark_key(10 ** 6))
        assert m.graph.flush()
        assert ids[0] not in m.graph.specs
    else:
        assert ids == [None]
    assert m.graph.num_failures >= 1
    assert not m.graph.has(ga.landmark_key(10 ** 6))
    rest = Problem(prob.images[12:], prob.priors, [x for x in prob.matches if max(x[:2]) >= 12],
                   prob.T_gt, prob.points)
    feed(m, rest)
    assert m.status()['registered'] > n0
    assert np.mean(list(position_errors(m, prob).values())) < 0.7


def test_save_load_round_trip_then_continue(tmp_path):
    """Save as COLMAP model + graph, load, same poses, keep registering."""
    from cvdsfm_ros.core.adapters import pycolmap_adapter as pc
    prob = make_problem(n_ground=20, n_aerial=6, n_points=2000, seed=5)
    m = Mapper(MapperConfig())
    first = Problem(prob.images[:14], prob.priors,
                    [x for x in prob.matches if max(x[:2]) < 14], prob.T_gt, prob.points)
    feed(m, first)
    before = m.poses(with_covariance=False)
    m.save(tmp_path / 'map')
    rec = pc.read_model(tmp_path / 'map' / 'colmap')
    assert rec.num_reg_images() == m.status()['registered']
    assert rec.num_points3D() > 100
    m2 = Mapper.load(tmp_path / 'map')
    after = m2.poses(with_covariance=False)
    assert set(after) == set(before)
    # loading re-solves once from the saved estimate: moves within the incremental solution's
    # gap to the optimum (1.4-2.1 cm measured here on drones 40-80 m up)
    for i in before:
        assert np.allclose(after[i].T_map_cam, before[i].T_map_cam, atol=0.03)
        assert after[i].mode == before[i].mode
    assert m2.status()['landmarks'] == m.status()['landmarks']
    rest = Problem(prob.images[14:], prob.priors,
                   [x for x in prob.matches if max(x[:2]) >= 14], prob.T_gt, prob.points)
    feed(m2, rest)
    assert m2.status()['registered'] >= 0.85 * len(prob.images)
    assert np.mean(list(position_errors(m2, prob).values())) < 0.7


def test_bad_input_is_refused_without_raising():
    """Wrong shapes, unknown images, bad covariances: logged and ignored; step never raises."""
    m = Mapper(MapperConfig())
    assert not m.add_image(ImageObservation(1, 'v', 'submarine', 0, None, 640, 480,
                                            np.zeros((3, 2))))
    assert m.add_image(ImageObservation(1, 'v', GROUND, 0, None, 640, 480, np.zeros((3, 2))))
    assert not m.add_image(ImageObservation(1, 'v', GROUND, 0, None, 640, 480,
                                            np.zeros((3, 2))))
    assert not m.add_prior(PriorObservation(1, 0.0, 0.0, 0.0, -np.eye(3)))
    assert not m.add_matches(1, 2, np.zeros((4, 2)), np.ones(3, bool))
    assert m.add_matches(1, 2, np.array([[0, 0], [99, 1]]))  # image 2 may come later
    r = m.step()
    assert r.registered == [] and m.status()['state'] == 'waiting_for_init'


def _gap_to_optimum(m: Mapper) -> float:
    """Largest camera position change when batch LM optimizes the mapper's own graph."""
    g = m.graph
    opt = ga.batch_lm(batch.full_graph(g), g.estimate, 30)
    return max(np.linalg.norm(ga.matrix(opt.atPose3(k))[:3, 3] - g.pose(k)[:3, 3])
               for k in g.estimate.keys() if ga.is_pose_key(k))


def test_local_relinearization_stays_at_the_optimum():
    """Far variables held at their linearization point: near the optimum, as accurate."""
    prob = make_problem(n_ground=16, n_aerial=4, n_points=1500, seed=6)
    plain = Mapper(MapperConfig(far_relinearize_factor=0.0, global_update_fraction=0.0))
    feed(plain, prob)
    local = Mapper(MapperConfig(global_update_fraction=0.0))
    feed(local, prob, final_steps=0)  # online, no idle step
    assert plain.graph.num_held == 0 and local.graph.num_held > 0 and local.graph.held
    gap_plain, gap_online = _gap_to_optimum(plain), _gap_to_optimum(local)
    local.step()  # idle: relinearizes what was held
    assert not local.graph.held
    gap_settled = _gap_to_optimum(local)
    # held variables cost little accuracy: measured 0.047 m online (0.070 m with the weak
    # landmark priors) against position errors of ~0.2 m; an idle step removes the gap
    assert gap_online < max(3 * gap_plain, 0.08)
    assert gap_settled < max(2 * gap_plain, 0.02)
    a, b = plain.poses(), local.poses()
    assert len(b) >= 0.9 * len(prob.images) and len(b) >= len(a) - 1
    ea = np.mean(list(position_errors(plain, prob).values()))
    eb = np.mean(list(position_errors(local, prob).values()))
    assert eb < ea + 0.03, (ea, eb)
    assert local.status()['mean_reprojection_px'] < 1.0
    for i in set(a) & set(b):
        ratio = np.trace(b[i].cov6[:3, :3]) / np.trace(a[i].cov6[:3, :3])
        assert 0.67 < ratio < 1.5


@pytest.mark.slow
def test_disconnected_streams_grow_separate_pieces_in_the_geo_frame():
    """No ground-aerial matches: each stream seeds its own piece; both come out geo-located.

    The drones carry a GPS altitude (a drone-only piece needs a height reference).
    """
    prob = make_problem(n_ground=24, n_aerial=12, n_points=3000, seed=4)
    kinds = {im.image_id: im.kind for im in prob.images}
    prob.matches[:] = [mt for mt in prob.matches if kinds[mt[0]] == kinds[mt[1]]]
    rng = np.random.default_rng(5)
    for i, p in prob.priors.items():
        if kinds[i] == AERIAL:
            p.gps_enu_m = prob.T_gt[i][:3, 3] + rng.normal(0.0, 1.0, 3)
            p.gps_sigma_m = np.full(3, 1.0)
    counts = {}
    for seed_new in (False, True):
        m = Mapper(MapperConfig(seed_new_maps=seed_new))
        feed(m, prob)
        poses = m.poses(with_covariance=False)
        counts[seed_new] = {k: sum(1 for i, r in poses.items()
                                   if r.mode == 'registered' and kinds[i] == k)
                            for k in (GROUND, AERIAL)}
        if seed_new:
            assert m.status()['pieces'] >= 2
            err = position_errors(m, prob)
            assert np.median(list(err.values())) < 1.0, err
    assert min(counts[False].values()) == 0  # one stream only without new pieces
    assert counts[True][GROUND] >= 20 and counts[True][AERIAL] >= 9, counts


@pytest.mark.slow
def test_strong_pnp_overrules_a_wrong_prior(tmp_path):
    """A prior 15 m off (1 m sigma): a strong PnP pose with the GPS overrules it.

    So does one whose GPS is 15 m off as well (multipath) where that fix stands out of its
    neighbours' fixes: both are left out, the fix kept for its height. Without GPS, or with
    the rules off, the registration is rejected: PnP alone must not overrule priors, or a
    map that is itself off would shed its anchors.
    """
    prob = make_problem(n_ground=20, n_aerial=6, n_points=4000, seed=7)
    k = 12
    rng = np.random.default_rng(3)
    for i, q in prob.priors.items():  # every image has a fix good to 1.5 m
        q.gps_enu_m = prob.T_gt[i][:3, 3] + rng.normal(0.0, 0.5, 3)
        q.gps_sigma_m = np.full(3, 1.5)
    p = prob.priors[k]
    p.x_m += 15.0
    good_gps = p.gps_enu_m.copy()
    bad_gps = good_gps + np.array([15.0, 0.0, 0.0])
    for trust, neighbors, gps, want_registered in ((100, 3, good_gps, True),
                                                   (0, 3, good_gps, False),
                                                   (100, 3, None, False),
                                                   (100, 3, bad_gps, True),
                                                   (100, 0, bad_gps, False)):
        p.gps_enu_m = gps
        p.gps_sigma_m = None if gps is None else np.full(3, 1.5)
        m = Mapper(MapperConfig(trust_pnp_inliers=trust, trust_map_pnp_inliers=trust,
                                trust_map_neighbors=neighbors))
        feed(m, prob)
        r = m.poses(with_covariance=False)[k]
        case = (trust, neighbors, None if gps is None else gps[0])
        assert (r.mode == 'registered') == want_registered, (case, r.mode)
        if want_registered:
            img = m.images[k]
            flags = (True, gps is bad_gps)
            assert (img.prior_outlier, img.gps_outlier) == flags, case
            st = m.status()  # counted for the status and /diagnostics
            assert st['priors_overruled'] >= 1 and st['gps_outliers'] == int(gps is bad_gps)
            assert np.linalg.norm(r.T_map_cam[:2, 3] - prob.T_gt[k][:2, 3]) < 1.0, case
            m.save(tmp_path / 'map')  # the flags persist: the prior stays out after a load
            loaded = Mapper.load(tmp_path / 'map').images[k]
            assert (loaded.prior_outlier, loaded.gps_outlier) == flags
        else:
            assert m.status()['rejected'] >= 1


@pytest.mark.slow
def test_duplicate_landmarks_merge_where_pieces_meet():
    """Even and odd ground images build two overlapping pieces; bridging images merge them.

    Where they meet the two pieces lie a few pixels apart, each on its own priors: with a
    merge bounded by the default 4 px (``merge_max_reproj_px``) 1 landmark merged here and
    the mean error was 0.43 m; at 8 px 214 merge, 0.24 m.
    """
    prob = make_problem(n_ground=30, n_aerial=0, n_points=3000, seed=8)
    n = len(prob.images)
    bridge = set(range(n - 6, n))

    def keep(a, b):
        return max(a, b) in bridge or (a % 2) == (b % 2)

    prob.matches[:] = [mt for mt in prob.matches if keep(mt[0], mt[1])]
    out, err = {}, {}
    for merge in (False, True):
        m = Mapper(MapperConfig(merge_landmarks=merge, merge_max_reproj_px=8.0))
        feed(m, prob)
        st = m.status()
        out[merge] = st
        err[merge] = np.mean(list(position_errors(m, prob).values()))
        assert st['pieces'] >= 2 and st['registered'] >= 0.9 * n
        assert st['mean_reprojection_px'] < 1.0
    assert out[False]['merged_landmarks'] == 0
    assert out[True]['merged_landmarks'] > 100
    assert out[True]['landmarks'] < out[False]['landmarks'] - 100
    assert err[True] < 0.8 * err[False] < 1.0  # measured 0.24 m merged, 0.52 m not


@pytest.mark.slow
def test_focal_of_an_uncalibrated_camera_is_refined():
    """No CameraInfo and a focal 20% off f_init: batch refinement finds it, ground improves."""
    prob = make_problem(n_ground=30, n_aerial=10, n_points=4000, seed=9, focal_scale=0.8,
                        intrinsics_every=0)
    f_true = Intrinsics.default_for(W, H).fx_px * 0.8
    kinds = {im.image_id: im.kind for im in prob.images}
    res = {}
    for refine in (False, True):
        m = Mapper(MapperConfig(refine_focal=refine))
        feed(m, prob)
        err = position_errors(m, prob)
        res[refine] = (np.mean([e for i, e in err.items() if kinds[i] == GROUND]),
                       m.status()['registered'], m.state.cameras['car0'].K[0, 0])
    assert res[False][2] == pytest.approx(f_true / 0.8)  # f_init kept without refinement
    assert res[True][2] == pytest.approx(f_true, rel=0.03)
    assert res[True][0] < 0.5 * res[False][0]  # measured 0.36 m against 1.29 m
    assert res[True][1] >= res[False][1]


def test_deferred_global_updates_match_plain_isam2():
    """Images refined locally, iSAM2 fed in batches: as accurate, honest covariances."""
    prob = make_problem(n_ground=30, n_aerial=10, n_points=2500, seed=1)
    plain = Mapper(MapperConfig(global_update_fraction=0.0))
    feed(plain, prob)
    deferred = Mapper(MapperConfig(global_update_fraction=0.25))
    g = deferred.graph
    seen_deferred = []

    def check(res: StepResult) -> None:
        for i in res.registered:
            key = deferred.images[i].key
            if not g.is_deferred(key) or covariance.reference_pose(g, key) is None:
                continue
            seen_deferred.append(i)
            # published before iSAM2 has it: the local covariance plus the map's
            cov = res.changed[i].cov6
            assert cov is not None and np.all(np.linalg.eigvalsh(cov) > 0)
            local = ga.pose_cov_to_ros(g.local_covariance(key), res.changed[i].T_map_cam[:3, :3])
            assert np.trace(cov[:3, :3]) > np.trace(local[:3, :3])

    feed(deferred, prob, final_steps=0, on_step=check)
    assert len(seen_deferred) >= 5
    assert deferred.has_idle_work() or deferred.status()['deferred_images'] == 0
    deferred.step()  # idle: everything goes to iSAM2
    assert not deferred.has_idle_work()
    st = deferred.status()
    assert st['registered'] >= plain.status()['registered'] - 2
    # batches: about ten scheduled at this fraction, two new pieces, and the early steps
    # (while the map has fewer than 1 / fraction images, every step updates)
    assert st['global_updates'] < 0.75 * st['registered'] and st['deferred_images'] == 0
    ea = np.mean(list(position_errors(plain, prob).values()))
    eb = np.mean(list(position_errors(deferred, prob).values()))
    assert eb < ea + 0.05, (ea, eb)
    a, b = plain.poses(), deferred.poses()
    common = [i for i in set(a) & set(b) if a[i].mode == b[i].mode == 'registered']
    ratios = [np.trace(b[i].cov6[:3, :3]) / np.trace(a[i].cov6[:3, :3]) for i in common]
    assert len(common) >= 0.8 * len(prob.images) and 0.67 < np.median(ratios) < 1.5
    # after the global update every pose's marginal came from one joint pass: iSAM2's numbers
    keys = [deferred.images[i].key for i in common]
    joint = [deferred.state.covs.joint_pose_marginal(g, k) for k in keys]
    assert all(j is not None for j in joint)
    for k, j in zip(keys, joint):
        m = g.marginal(k)
        assert np.allclose(j, m, rtol=1e-6, atol=1e-9 * np.abs(m).max())


def _published_over_isam2(m: Mapper, res: StepResult) -> list:
    """Trace ratios, published position covariance over iSAM2's marginal, of a step's poses."""
    g, out = m.graph, []
    for i, r in res.changed.items():
        key = m.images[i].key
        if r.mode != 'registered' or g.is_deferred(key) or r.cov6 is None:
            continue
        exact = ga.pose_cov_to_ros(g.marginal(key), r.T_map_cam[:3, :3])
        exact[:3, :3] += m.state.cfg.anchor_sigma_m ** 2 * np.eye(3)  # published with it
        out.append(np.trace(r.cov6[:3, :3]) / np.trace(exact[:3, :3]))
    return out


def test_joint_marginals_between_passes_err_on_the_large_side():
    """The marginal pass runs once the map grew by a fraction, not at every update.

    Between passes a pose's covariance is the last pass's or its deferred one carried over,
    never smaller than iSAM2's own marginal.
    """
    prob = make_problem(n_ground=45, n_aerial=12, n_points=3000, seed=3)
    m = Mapper(MapperConfig(global_update_fraction=0.1, joint_marginals_growth=0.5,
                            joint_marginals_every_update_max_poses=0))
    ratios = []

    def check(res: StepResult) -> None:
        ratios.extend(_published_over_isam2(m, res))

    feed(m, prob, on_step=check)
    st = m.status()
    assert st['registered'] >= 0.9 * len(prob.images)
    passes = m.state.covs.num_dense_passes
    # 1.5x growth from a handful of poses to ~57: about seven passes, far fewer than updates
    assert 2 <= passes < 0.6 * st['global_updates'], (passes, st['global_updates'])
    ratios = np.array(ratios)
    assert len(ratios) > 100
    assert np.mean(ratios >= 0.98) >= 0.95, np.sort(ratios)[:10]
    assert np.median(ratios) < 2.0


def test_past_the_joint_pass_limit_the_last_pass_stays(monkeypatch):
    """Once the map outgrows joint_marginals_max_poses, poses keep the last pass's marginals.

    Their covariances (or the deferred ones carried) still err on the large side, and iSAM2
    is asked pose by pose only for poses without either: a few, not every published pose.
    """
    from cvdsfm_ros.core.mapping.graph import Graph
    prob = make_problem(n_ground=45, n_aerial=12, n_points=3000, seed=3)
    m = Mapper(MapperConfig(global_update_fraction=0.1, joint_marginals_max_poses=20,
                            joint_marginals_every_update_max_poses=0))
    g = m.graph
    asked, ratios, checking = [], [], []
    marginal = Graph.marginal

    def counted(self, key):
        if not checking:
            asked.append(key)
        return marginal(self, key)

    def check(res: StepResult) -> None:
        checking.append(1)
        ratios.extend(_published_over_isam2(m, res))
        checking.pop()

    monkeypatch.setattr(Graph, 'marginal', counted)
    feed(m, prob, on_step=check)
    assert m.status()['registered'] >= 0.9 * len(prob.images)
    assert g.num_isam_poses() > 40 and m.state.covs.num_dense_passes >= 1
    ratios = np.array(ratios)
    assert len(ratios) > 100
    assert np.mean(ratios >= 0.98) >= 0.95, np.sort(ratios)[:10]
    assert len(set(asked)) <= 10, len(set(asked))


def test_steps_with_new_input_do_not_relinearize_everything(monkeypatch):
    """A step that placed nothing relinearizes everything (settle) only when idle.

    With new input it does so at most once per global-update interval.
    """
    from cvdsfm_ros.core.mapping.graph import Graph
    prob = make_problem(n_ground=20, n_aerial=6, n_points=1500, seed=4)
    m = Mapper(MapperConfig(global_update_fraction=0.25))
    feed(m, prob, final_steps=1)
    calls = []
    real = Graph.settle
    monkeypatch.setattr(Graph, 'settle', lambda self, n: calls.append(n) or real(self, n))
    lonely = ImageObservation('lonely', 'car0', GROUND, 10 ** 12, None, W, H,
                              np.random.default_rng(0).uniform(0, W, (50, 2)))
    assert m.add_image(lonely)  # no matches: it cannot register
    res = m.step()
    assert not res.registered and calls == []
    m.step()  # nothing new: idle
    assert len(calls) == 1
    assert not m.has_idle_work()


def test_setting_overrides_are_typed_and_checked(capsys):
    """``--set SECTION.FIELD=VALUE`` values are read as YAML and validated per field."""
    from cvdsfm_ros.cli import main
    from cvdsfm_ros.core.config import ConfigError, parse_overrides
    from cvdsfm_ros.core.features.config import PairConfig
    sections = {'mapping': MapperConfig, 'pairs': PairConfig}
    out = parse_overrides(['mapping.global_update_fraction=0', 'mapping.merge_landmarks=false',
                           'mapping.min_pnp_inliers=30'], sections)
    assert out['pairs'] == {}
    cfg = MapperConfig(**out['mapping'])
    assert cfg.global_update_fraction == 0.0 and isinstance(cfg.global_update_fraction, float)
    assert cfg.merge_landmarks is False and cfg.min_pnp_inliers == 30
    assert parse_overrides(['huber_k=2'], {'mapping': MapperConfig})['mapping'] == {'huber_k': 2.0}
    for bad, word in [('mapping.nope=1', 'nope'), ('mapping.min_pnp_inliers=2.5', 'integer'),
                      ('mapping.global_update_fraction=-1', 'outside'),
                      ('mapping.merge_landmarks=maybe', 'true or false'),
                      ('matcher.x=1', 'unknown section'), ('mapping.huber_k', 'expected')]:
        with pytest.raises(ConfigError, match=word):
            parse_overrides([bad], sections)
    # the CLI stops before loading anything, naming the setting
    assert main(['run', 'no_such_world', '--out', 'unused', '--set', 'mapping.nope=1']) == 2
    assert 'nope' in capsys.readouterr().err
    # the cross-view estimators' settings, under the node parameters' prefixes
    from cvdsfm_ros.cli.run import component_configs
    got = component_configs(['crossview.ground.window_min_peak_margin=0.05',
                             'crossview.aerial.min_inliers=30'])
    assert got['crossview.ground'].window_min_peak_margin == 0.05
    assert got['crossview.aerial'].min_inliers == 30
    assert main(['run', 'no_such_world', '--out', 'unused', '--set',
                 'crossview.ground.nope=1']) == 2
    assert 'nope' in capsys.readouterr().err


def test_joint_pose_marginals_landmarks_in_chunks(full_run):
    """Landmarks eliminated a few at a time (bounded memory) give the one-pass marginals."""
    g = full_run[0].graph
    theta = ga.linearization_point_view(g.isam)
    keys = [int(k) for k in theta.keys()]
    poses = [k for k in keys if ga.is_pose_key(k)]
    others = [k for k in keys if not ga.is_pose_key(k)]
    factors = g.isam.getFactorsUnsafe()
    whole = ga.pose_marginals(factors, theta, poses, others, chunk_bytes=1 << 40)
    for chunk in (None, 1, 200_000):  # automatic, one landmark per chunk, a few each
        part = ga.pose_marginals(factors, theta, poses, others, chunk_bytes=chunk)
        assert part.keys() == whole.keys()
        for k, c in whole.items():
            assert np.allclose(part[k], c, rtol=1e-8, atol=1e-10 * np.abs(c).max()), chunk
    assert any(np.allclose(whole[k], g.marginal(k), rtol=1e-6) for k in poses[:3])


def test_lower_triangular_inverse_by_blocks():
    """The blocked triangular inverse behind the joint pose marginals equals numpy's inverse."""
    rng = np.random.default_rng(3)
    for n, leaf in [(7, 384), (500, 64), (997, 100)]:
        low = np.tril(rng.normal(size=(n, n))) / np.sqrt(n) + 2 * np.eye(n)
        inv = ga.lower_triangular_inverse(low, leaf)
        assert np.allclose(inv, np.tril(inv)) and np.allclose(inv, np.linalg.inv(low))


def gps_priors(prob: Problem, sigma_m: float = 3.0, seed: int = 100) -> None:
    """Replace the problem's priors by GPS fallbacks: fix = truth + noise, heading 5 deg."""
    rng = np.random.default_rng(seed)
    for i, p in list(prob.priors.items()):
        gps = prob.T_gt[i][:3, 3] + rng.normal(0.0, sigma_m, 3) * [1.0, 1.0, 2.0]
        cov = np.diag([sigma_m ** 2, sigma_m ** 2, np.radians(5.0) ** 2])
        prob.priors[i] = PriorObservation(i, gps[0], gps[1], p.yaw_rad, cov, 0.5, gps_enu_m=gps,
                                          gps_sigma_m=np.array([sigma_m, sigma_m,
                                                                2.0 * sigma_m]),
                                          from_gps=True)


def test_a_ground_piece_takes_its_scale_from_its_gps_fixes():
    """A ground-only road map with 3 m GPS fixes and no cross-view prior: scale from the fixes.

    Its first pair's scale comes from a 2.5 m baseline between fixes good to 3 m; the fixes of
    the images that follow must be able to rescale it. With each landmark held at 100 m where
    it was triangulated (the old default) the landmarks, together, held the first scale: 8 of
    the 40 images registered, mean error 3.9 m. The landmark prior is now 1000 m.
    """
    prob = make_problem(n_ground=40, n_aerial=0, n_points=4000, seed=0, radius_m=30.0)
    gps_priors(prob)
    m = Mapper(MapperConfig())
    feed(m, prob)
    poses = m.poses()
    assert m.status()['registered'] >= 36
    err, within3 = [], []
    for i, r in poses.items():
        d = r.T_map_cam[:2, 3] - prob.T_gt[i][:2, 3]
        err.append(float(np.hypot(*d)))
        within3.append(float(d @ np.linalg.solve(r.cov6[:2, :2], d)) <= 9.0)
    assert np.mean(err) < 1.0, err
    assert np.mean(within3) >= 0.9
