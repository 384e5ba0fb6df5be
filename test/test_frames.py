"""Camera mount and body poses (REP-103 axes), with covariances checked by sampling."""

import time

import numpy as np

from cvdsfm_ros.core.frames import (R_LINK_OPTICAL, body_pose, mount_transform, rpy_matrix,
                                    rpy_of_matrix)


def _exp(w):
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])  # noqa: N806
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def test_mount_pitch_down_looks_down_and_body_comes_back_level():
    """A camera pitched 5 deg down on a level car heading 30 deg: body RPY (0, 0, 30) deg."""
    mount = mount_transform([1.5, 0.0, 1.2], np.radians([0.0, 5.0, 0.0]))
    view = mount[:3, :3][:, 2]  # optical axis in the body
    assert view[0] > 0.99 and view[2] < -0.08  # forward and down
    T_map_base = np.eye(4)  # noqa: N806
    T_map_base[:3, :3] = rpy_matrix(0.0, 0.0, np.radians(30.0))
    T_map_base[:3, 3] = [10.0, -4.0, 50.0]
    T_map_opt = T_map_base @ mount  # noqa: N806
    T, cov = body_pose(T_map_opt, None, mount)  # noqa: N806
    assert cov is None
    np.testing.assert_allclose(T, T_map_base, atol=1e-12)
    np.testing.assert_allclose(np.degrees(rpy_of_matrix(T[:3, :3])), [0.0, 0.0, 30.0],
                               atol=1e-9)
    # the identity mount: optical = camera_link rotated, at the body origin
    np.testing.assert_allclose(mount_transform([0, 0, 0], [0, 0, 0])[:3, :3], R_LINK_OPTICAL)


def test_body_covariance_matches_sampling():
    """Position and rotation noise of the camera, carried to a body 2 m away, by sampling."""
    rng = np.random.default_rng(0)
    mount = mount_transform([2.0, 0.5, 1.0], np.radians([3.0, 10.0, -20.0]))
    T_map_opt = np.eye(4)  # noqa: N806
    T_map_opt[:3, :3] = rpy_matrix(0.1, -0.2, 1.0) @ R_LINK_OPTICAL
    T_map_opt[:3, 3] = [5.0, 6.0, 7.0]
    A = rng.normal(size=(6, 6)) * 0.02  # noqa: N806
    cov = A @ A.T + np.diag([0.01, 0.02, 0.03, 1e-4, 2e-4, 3e-4])
    T0, cov_b = body_pose(T_map_opt, cov, mount)  # noqa: N806
    samples = rng.multivariate_normal(np.zeros(6), cov, 20000)
    errs = []
    for s in samples:
        T = T_map_opt.copy()  # noqa: N806
        T[:3, 3] += s[:3]
        T[:3, :3] = _exp(s[3:]) @ T[:3, :3]
        Tb, _ = body_pose(T, None, mount)  # noqa: N806
        dR = Tb[:3, :3] @ T0[:3, :3].T  # noqa: N806
        w = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
        errs.append(np.r_[Tb[:3, 3] - T0[:3, 3], w])
    emp = np.cov(np.array(errs).T)
    assert np.allclose(cov_b, emp, atol=0.05 * np.abs(cov_b).max())
    assert not np.allclose(cov, emp, atol=0.05 * np.abs(cov_b).max())  # the lever arm matters


def test_nav_covariance_inflation_reaches_the_gate_and_no_further():
    """A pose 40 m from its fix with a 2 m sigma: scaled until d^2 = gate; an agreeing one: 1."""
    from cvdsfm_ros.nodes.nav_output import inflation_to_gate
    d, cov, fix = np.array([40.0, 0.0]), np.eye(2) * 4.0, np.eye(2) * 9.0
    k = inflation_to_gate(d, cov, fix, 13.8)
    assert k > 1.0
    assert np.isclose(d @ np.linalg.solve(k * cov + fix, d), 13.8, rtol=1e-4)
    assert inflation_to_gate(np.array([1.0, 1.0]), cov, fix, 13.8) == 1.0


def test_imu_tilt_gives_the_camera_elevation_and_roll():
    """An IMU that measured tilt gives the optical axis' elevation; one that did not, none."""
    from types import SimpleNamespace as NS

    from cvdsfm_ros.core.rotations import quat_from_matrix
    from cvdsfm_ros.nodes.fixes import HeadingBuffer
    vehicles = NS(names=['drone0'], heading_max_age_s=1.0,
                  mount=lambda v: mount_transform([0, 0, 0], np.radians([0.0, 35.0, 0.0])))
    buf = HeadingBuffer(vehicles)
    for tilt_var in (0.01, 1e6):
        w, x, y, z = quat_from_matrix(rpy_matrix(np.radians(4.0), np.radians(10.0), 0.7))
        msg = NS(header=NS(stamp=NS(sec=int(tilt_var), nanosec=0)),
                 orientation=NS(w=w, x=x, y=y, z=z),
                 orientation_covariance=[tilt_var, 0, 0, 0, tilt_var, 0, 0, 0, 0.01])
        assert buf.add('drone0', msg)
    measured = buf.nearest('drone0', 0)
    # body pitched 10 deg nose down, camera 35 deg below the body's x axis: 45 deg down
    assert abs(measured.elevation_deg + 45.0) < 0.5 and abs(measured.roll_deg) < 6.0
    assert buf.nearest('drone0', int(1e6 * 1e9)).elevation_deg is None


def test_fix_buffer_takes_late_fixes_in_stamp_order_and_each_once():
    """A fix that comes late (from a front end's message) goes in by stamp; a repeat is skipped."""
    import collections
    from types import SimpleNamespace as NS

    from cvdsfm_ros.core.geodesy import Datum, LocalFrame
    from cvdsfm_ros.nodes.fixes import FixBuffer, insert_in_order
    frame = LocalFrame(Datum(52.0, 5.0, 0.0))
    buf = FixBuffer(frame, ['drone0'], maxlen=4)
    # a vehicle that never sent a fix: its first images wait, later ones do not
    from cvdsfm_ros.nodes.fixes import FIXLESS_WAITS
    t0 = time.monotonic()
    for _ in range(FIXLESS_WAITS):
        assert buf.nearest('drone0', 10**9, 1.0, wait_s=0.1) is None
    assert time.monotonic() - t0 >= 0.1 * FIXLESS_WAITS
    t0 = time.monotonic()
    assert buf.nearest('drone0', 10**9, 1.0, wait_s=30.0) is None
    assert time.monotonic() - t0 < 15.0

    def fix(sec: int, lat_offset: float = 0.0):
        return NS(header=NS(stamp=NS(sec=sec, nanosec=0)), status=NS(status=0),
                  latitude=52.0 + lat_offset, longitude=5.0, altitude=10.0,
                  position_covariance=[4.0, 0, 0, 0, 4.0, 0, 0, 0, 9.0],
                  position_covariance_type=2)

    for sec in (1, 2, 4):
        assert buf.add('drone0', fix(sec))
    assert buf.add('drone0', fix(3, 1e-4))  # late: between 2 and 4
    assert buf.add('drone0', fix(3, 5e-4))  # the same instant again: kept once, the first
    stamps = [f.stamp_ns // 10**9 for f in buf.fixes['drone0']]
    assert stamps == [1, 2, 3, 4]
    assert buf.latest('drone0').stamp_ns == 4 * 10**9
    assert abs(buf.nearest('drone0', 3 * 10**9, 0.1).enu_m[1] - 11.1) < 0.2  # 1e-4 deg north
    assert buf.nearest('drone0', 3 * 10**9, 0.1).msg.latitude == 52.0 + 1e-4
    assert buf.add('drone0', fix(5))  # full: the oldest goes
    assert [f.stamp_ns // 10**9 for f in buf.fixes['drone0']] == [2, 3, 4, 5]
    item = collections.namedtuple('Item', 'stamp_ns')
    full = collections.deque([item(2), item(3), item(5)], maxlen=3)
    assert insert_in_order(full, item(4)) and [i.stamp_ns for i in full] == [3, 4, 5]
    assert not insert_in_order(full, item(1))  # older than all a full buffer keeps
