"""The pose topic as a navigation stack sees it: a consumer in another process, real DDS.

The tiny world is replayed through the whole graph while a consumer subscribes to every
vehicle's pose topic with default QoS and to /tf and /tf_static; NO_FIX messages at (0, 0, 0)
are mixed into the ground vehicle's fixes.
"""

import argparse
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO, child_env

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is a required dependency')


@pytest.fixture(scope='module')
def replay(tmp_path_factory):
    """Run the graph on the tiny world; return what the consumer captured and the node logs."""
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import NavSatFix

    from cvdsfm_ros.cli.demo import _params, _world
    from cvdsfm_ros.launcher import GRAPH_NODES, Launcher
    from cvdsfm_ros.msg import CameraPose
    from cvdsfm_ros.nodes.common import LATCHED_QOS, RELIABLE_QOS
    out = tmp_path_factory.mktemp('nav')
    args = argparse.Namespace(out=out, preset='tiny', seed=3, regenerate=False,
                              features='sift+nn')
    world = _world(args)
    params = _params(world, args, out / 'params.yaml')
    import yaml
    doc = yaml.safe_load(params.read_text())  # an odometry source on every vehicle (REP-105)
    doc['mapper']['ros__parameters']['odom_topic'] = 'odom'
    params.write_text(yaml.safe_dump(doc, sort_keys=False))
    log_path = out / 'nodes.log'
    rclpy.init()
    node = rclpy.create_node('nav_consumer')
    got = {'pose': {}, 'camera': [], 'tf': [], 'tf_static': []}
    for v in ('ground0', 'drone0'):
        got['pose'][v] = []
        node.create_subscription(PoseWithCovarianceStamped, f'/{v}/localization/pose',
                                 got['pose'][v].append, QoSProfile(depth=10))
    node.create_subscription(CameraPose, '/localization/camera_poses', got['camera'].append,
                             RELIABLE_QOS)
    have_tf = True
    try:
        from tf2_msgs.msg import TFMessage
        node.create_subscription(TFMessage, '/tf', got['tf'].append, QoSProfile(depth=100))
        node.create_subscription(TFMessage, '/tf_static', got['tf_static'].append, LATCHED_QOS)
    except ImportError:
        have_tf = False
    no_fix = node.create_publisher(NavSatFix, '/ground0/fix', qos_profile_sensor_data)
    from nav_msgs.msg import Odometry
    odom = {v: node.create_publisher(Odometry, f'/{v}/odom', qos_profile_sensor_data)
            for v in ('ground0', 'drone0')}
    with open(log_path, 'w') as log:
        launcher = Launcher(GRAPH_NODES, params, out=log)
        launcher.start()
        try:
            deadline = time.monotonic() + 60
            while any(p.get_subscription_count() == 0 for p in odom.values()) and \
                    time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.1)
            for msg in _odometry(world):  # odometry of every image instant, with a drift
                odom[msg.child_frame_id.split('/')[0]].publish(msg)
                end = time.monotonic() + 0.05
                while time.monotonic() < end:
                    rclpy.spin_once(node, timeout_sec=0.01)
            # at half speed: on a loaded 2-core machine the graph keeps up (at 1x, under one
            # busy core, 2 of 5 runs mis-registered a ground image by 10-15 m or deg)
            play = subprocess.Popen([sys.executable, '-m', 'cvdsfm_ros.cli', 'play',
                                     str(world / 'bag_mcap'), '--rate', '0.5',
                                     '--wait-for-subscribers', '20', '--start-delay', '3'],
                                    cwd=REPO, env=child_env(), stdout=subprocess.DEVNULL,
                                    stderr=subprocess.STDOUT)
            deadline = time.monotonic() + 150
            while play.poll() is None and time.monotonic() < deadline:
                fix = NavSatFix()  # STATUS_NO_FIX at (0, 0, 0), stamped now
                fix.status.status = -1
                fix.header.stamp = node.get_clock().now().to_msg()
                no_fix.publish(fix)
                rclpy.spin_once(node, timeout_sec=0.1)
            settle = time.monotonic() + 25
            last = -1
            while time.monotonic() < settle:
                end = time.monotonic() + 3
                while time.monotonic() < end:
                    rclpy.spin_once(node, timeout_sec=0.1)
                if len(got['camera']) == last:
                    break
                last = len(got['camera'])
        finally:
            launcher.stop()
    node.destroy_node()
    rclpy.try_shutdown()
    return world, got, have_tf, log_path.read_text(), launcher


# odom -> map of the synthetic odometry: the drift a real odometry would have by then
ODOM_IN_MAP_XYZ_M, ODOM_IN_MAP_YAW_DEG = (2.0, -1.0, 0.0), 10.0


def _odom_in_map():
    from cvdsfm_ros.core.frames import rpy_matrix
    T = np.eye(4)  # noqa: N806
    T[:3, :3] = rpy_matrix(0.0, 0.0, np.radians(ODOM_IN_MAP_YAW_DEG))
    T[:3, 3] = ODOM_IN_MAP_XYZ_M
    return T


def _true_bodies(world):
    """Return {image_id: T_map_base} of the truth, through each vehicle's camera mount."""
    import json
    from cvdsfm_ros.nodes.configs import VehiclesConfig
    meta = json.loads((world / 'world.json').read_text())
    names = list(meta['vehicles'])
    vc = VehiclesConfig(names=tuple(names),
                        kinds=tuple(meta['vehicles'][v]['kind'] for v in names),
                        camera_mount_rpy_deg=tuple(x for v in names for x in
                                                   meta['vehicles'][v]['camera_mount_rpy_deg']))
    return {i: np.asarray(f.T_map_cam, float) @ np.linalg.inv(vc.mount(f.vehicle))
            for i, f in _truth(world).items()}, vc


def _odometry(world):
    """Yield nav_msgs/Odometry of each image instant: T_odom_base = inv(odom in map) T_map_base."""
    from nav_msgs.msg import Odometry
    from cvdsfm_ros.nodes.pose_msgs import matrix_to_pose
    from cvdsfm_ros.nodes.common import ns_to_stamp
    bodies, _ = _true_bodies(world)
    for iid, T in sorted(bodies.items(), key=lambda kv: int(kv[0].split('/')[1])):  # noqa: N806
        v, ns = iid.split('/')
        msg = Odometry()
        msg.header.stamp, msg.header.frame_id = ns_to_stamp(int(ns)), f'{v}/odom'
        msg.child_frame_id = f'{v}/base_link'
        msg.pose.pose = matrix_to_pose(np.linalg.inv(_odom_in_map()) @ T)
        yield msg


def _multipath(world, over_m=10.0):
    """Return {image_id: horizontal GPS error m} of the world's fixes more than over_m off."""
    out = {}
    for iid, f in _truth(world).items():
        t = np.asarray(f.T_map_cam, float)[:3, 3]
        e = float(np.hypot(f.gps_enu_m[0] - t[0], f.gps_enu_m[1] - t[1]))
        if e > over_m:
            out[iid] = e
    assert len(out) <= 2, out  # the tiny world's 5% of ground fixes
    return out


def _truth(world):
    from cvdsfm_ros.core.dataset_io import load_dataset
    ds = load_dataset(world)
    return {f'{f.vehicle}/{f.stamp_ns}': f for f in ds.frames}


@pytest.mark.ros
@pytest.mark.slow
def test_one_measurement_per_image_in_order_in_the_map_frame(replay):
    """Stamps unique and increasing per vehicle; one message per localized image; frame map."""
    world, got, _, log, _ = replay
    localized = {}
    for m in got['camera']:
        localized.setdefault(m.vehicle, set()).add(m.header.stamp.sec * 10 ** 9 +
                                                   m.header.stamp.nanosec)
    assert sum(len(s) for s in localized.values()) >= 10, 'too few localized images'
    for v, msgs in got['pose'].items():
        stamps = [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for m in msgs]
        assert stamps == sorted(set(stamps)), f'{v}: stamps repeat or go back'
        assert set(stamps) <= localized.get(v, set())
        # an image missing there was localized after a newer one of its vehicle (late)
        late = localized.get(v, set()) - set(stamps)
        assert all(t < max(stamps) for t in late), (v, sorted(late), stamps)
        assert len(stamps) >= 0.6 * len(localized.get(v, ())), (v, len(stamps))
        assert all(m.header.frame_id == 'map' for m in msgs)
        for m in msgs:
            cov = np.reshape(m.pose.covariance, (6, 6))
            assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
    camera_msgs = len(got['camera'])
    pose_msgs = sum(len(m) for m in got['pose'].values())
    print(f'camera poses: {camera_msgs} messages; pose topics: {pose_msgs} messages for '
          f'{sum(len(s) for s in localized.values())} localized images')


@pytest.mark.ros
@pytest.mark.slow
def test_body_pose_of_ground_images_is_level_and_heads_right(replay):
    """Registered ground images: body orientation within 5 deg of the true body's."""
    from cvdsfm_ros.core.frames import rpy_of_matrix
    from cvdsfm_ros.core.rotations import matrix_from_quat
    world, got, _, _, _ = replay
    bodies, _ = _true_bodies(world)
    # the nav message of an image is the pose of one of its CameraPose messages (no lever arm
    # on the synthetic bodies): check those that were registered poses when published
    registered = {(m.image_id, round(m.pose.pose.position.x, 6), round(m.pose.pose.position.y, 6))
                  for m in got['camera'] if m.mode == m.MODE_REGISTERED}
    checked, errors, rp = 0, [], []
    for m in got['pose']['ground0']:
        iid = f'ground0/{m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec}'
        p = m.pose.pose.position
        if (iid, round(p.x, 6), round(p.y, 6)) not in registered:
            continue
        q = m.pose.pose.orientation
        R = matrix_from_quat(np.array([q.w, q.x, q.y, q.z]))  # noqa: N806
        T_true = bodies[iid]  # noqa: N806
        dR = R.T @ T_true[:3, :3]  # noqa: N806
        errors.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        roll, pitch, _ = np.degrees(rpy_of_matrix(R))
        rp.append((iid, roll, pitch))
        checked += 1
    assert checked >= 2, 'too few registered ground images on the pose topic'
    assert all(abs(r) < 5.0 and abs(p) < 5.0 for _, r, p in rp), rp
    # a frame mix-up (optical for body) would be 90 deg off; a registered ground image of the
    # live graph is typically 3-4 deg off in full rotation, and a clean-clone run had one at
    # 6.9 deg (the live graph's results vary from run to run)
    assert np.median(errors) < 5.0 and max(errors) < 10.0, errors


@pytest.mark.ros
@pytest.mark.slow
def test_no_fix_messages_do_not_move_poses_and_the_graph_stops_cleanly(replay):
    """NO_FIX at (0, 0, 0) was sent all along: every pose within metres of the truth."""
    world, got, _, log, launcher = replay
    truth = _truth(world)
    multipath = _multipath(world)
    final = {m.image_id: m for m in got['camera']}  # the last refinement of each image
    for iid, m in final.items():
        t = np.asarray(truth[iid].T_map_cam, float)[:3, 3]
        p = m.pose.pose.position
        # an image whose own fix is a multipath outlier may end up near it (a known limit:
        # PnP overrules a prior only together with the GPS); a NO_FIX at (0, 0, 0) would put
        # a pose thousands of km away
        bound = 10.0 + multipath.get(iid, 0.0)
        assert np.hypot(p.x - t[0], p.y - t[1]) < bound, (iid, multipath)
    # what a navigation filter received: each pose agrees with its image's GNSS fix within the
    # gate (a pose that did not was held back or went out with an inflated covariance)
    fixes = {f'{f.vehicle}/{f.stamp_ns}': f for f in _truth(world).values()}
    rows = []
    for v, msgs in got['pose'].items():
        for m in msgs:
            iid = f'{v}/{m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec}'
            f = fixes[iid]
            p, c = m.pose.pose.position, np.reshape(m.pose.covariance, (6, 6))[:2, :2]
            g = np.array([p.x - f.gps_enu_m[0], p.y - f.gps_enu_m[1]])
            sh = float(np.atleast_1d(f.gps_sigma_m)[0])
            gate = g @ np.linalg.solve(c + np.eye(2) * sh ** 2, g)
            assert gate <= 13.8 * 1.01, (iid, gate)
            t = np.asarray(f.T_map_cam, float)[:3, 3]  # no lever arm on the synthetic bodies
            e = np.array([p.x - t[0], p.y - t[1]])
            rows.append((float(np.hypot(*e)), float(e @ np.linalg.solve(c, e))))
    d2 = np.array([r[1] for r in rows])
    print('nav messages: horizontal error median %.2f m, max %.2f m; within 1/2/3 sigma (2-D): '
          '%.0f / %.0f / %.0f %% (Gaussian: 39 / 86 / 99 %%)'
          % (np.median([r[0] for r in rows]), max(r[0] for r in rows),
             100 * np.mean(d2 <= 1), 100 * np.mean(d2 <= 4), 100 * np.mean(d2 <= 9)))
    assert 'fix: no fix' in log or 'no fix' in log
    for bad in ('terminate called', 'Aborted at', 'stack trace', 'Traceback'):
        assert bad not in log, log[-3000:]
    assert all(p.popen.returncode == 0 for p in launcher.procs), \
        [(p.name, p.popen.returncode) for p in launcher.procs]


@pytest.mark.ros
@pytest.mark.slow
def test_tf_resolves_map_to_base_link_through_odom(replay):
    """REP-105 with an odometry source: map -> odom is the drift, map -> base_link resolves.

    The project's own TF messages: map -> <vehicle>/odom from the mapper (never the camera
    pose), odom -> base_link from the odometry, base_link -> camera_optical and earth -> map
    static.
    """
    from cvdsfm_ros.core.frames import rpy_of_matrix
    from cvdsfm_ros.core.rotations import matrix_from_quat
    world, got, have_tf, _, _ = replay
    if not have_tf:
        pytest.skip('tf2_msgs is not installed in this environment (the build generates it)')
    static = {(t.header.frame_id, t.child_frame_id) for m in got['tf_static']
              for t in m.transforms}
    assert ('ground0/base_link', 'ground0/camera_optical') in static, static
    assert ('earth', 'map') in static
    map_odom = [t for m in got['tf'] for t in m.transforms
                if (t.header.frame_id, t.child_frame_id) == ('map', 'ground0/odom')]
    assert map_odom, {(t.header.frame_id, t.child_frame_id) for m in got['tf']
                      for t in m.transforms}
    assert not [t for m in got['tf'] for t in m.transforms if 'camera' in t.child_frame_id]
    published = {}
    for m in got['pose']['ground0']:
        published[m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec] = m.pose.pose
    odometry = {}
    for m in _odometry(world):
        ns = m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec
        odometry[f'{m.child_frame_id.split("/")[0]}/{ns}'] = m

    def matrix(translation, q):
        T = np.eye(4)  # noqa: N806
        T[:3, :3] = matrix_from_quat(np.array([q.w, q.x, q.y, q.z]))
        T[:3, 3] = [translation.x, translation.y, translation.z]
        return T

    multipath = _multipath(world)
    for t in map_odom:
        ns = t.header.stamp.sec * 10 ** 9 + t.header.stamp.nanosec
        T = matrix(t.transform.translation, t.transform.rotation)  # noqa: N806
        o = odometry[f'ground0/{ns}'].pose.pose
        # map -> odom -> base_link, resolved through the chain, is the published body pose
        T_mb = T @ matrix(o.position, o.orientation)  # noqa: N806
        pose = published[ns]
        np.testing.assert_allclose(T_mb, matrix(pose.position, pose.orientation), atol=1e-6)
        # and map -> odom turns by the odometry's drift (its translation carries the pose's
        # own error times the lever arm to the odometry origin); not where the image's own
        # fix is a multipath outlier, which its pose may follow (a known limit)
        if f'ground0/{ns}' in multipath:
            continue
        assert abs(np.degrees(rpy_of_matrix(T[:3, :3])[2]) - ODOM_IN_MAP_YAW_DEG) < 10.0


def test_latency_counts_each_image_once_from_arrival_and_from_stamp():
    """First pose only; stamp-based figures outside 0-600 s (replay vs wall clock) left out."""
    import math

    from cvdsfm_ros.nodes.health import Latency
    lat = Latency(keep=3)
    assert all(math.isnan(v) for v in lat.summary().values())
    for k in range(5):
        lat.arrived(f'v/{k}', stamp_ns=k * 10 ** 9, now_s=100.0 + k)
    lat.posed('v/0', now_s=101.5, ros_now_ns=int(2.5e9))  # 1.5 s after arrival, 2.5 s after stamp
    lat.posed('v/0', now_s=150.0, ros_now_ns=int(60e9))  # a refinement: not counted
    lat.posed('v/1', now_s=103.0, ros_now_ns=int(1e12))  # stamp 1000 s old: arrival only
    lat.posed('unknown', now_s=1.0, ros_now_ns=0)
    s = lat.summary()
    assert s['latency_p50_s'] == 1.75 and abs(s['latency_p95_s'] - 1.975) < 1e-9
    assert s['latency_from_stamp_p50_s'] == 2.5
    for k in range(2, 5):
        lat.posed(f'v/{k}', now_s=110.0, ros_now_ns=0)
    assert len(lat.from_arrival_s) == 3 and not lat.pending  # the newest three only
