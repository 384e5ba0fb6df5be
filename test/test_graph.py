"""The node graph on the tiny synthetic world: services, topics, and offline = online."""

import json
import time

import numpy as np
import pytest

from conftest import running_node

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is a required dependency')


@pytest.fixture(scope='module')
def tiny_world(tmp_path_factory):
    """Render the tiny world once for the module."""
    from cvdsfm_ros.core.synth.config import PRESETS
    from cvdsfm_ros.core.synth.writer import generate
    out = tmp_path_factory.mktemp('graph') / 'world'
    generate(out, PRESETS['tiny'], seed=3, preset='tiny', progress=False)
    return out


@pytest.mark.ros
@pytest.mark.slow
def test_tile_server_answers_requests_and_refuses_off_raster(tiny_world, tmp_path):
    """A GetTile request returns the crop whose centre pixel maps back to the asked point."""
    meta = json.loads((tiny_world / 'world.json').read_text())
    d = meta['datum']
    params = ['-p', f'raster_path:={tiny_world / "satellite.tif"}',
              '-p', f'datum.lat_deg:={d["lat_deg"]}', '-p', f'datum.lon_deg:={d["lon_deg"]}']
    with running_node('cvdsfm_ros.nodes.tile_server', *params) as log:
        from cvdsfm_ros.nodes.conversions import tile_from_msg
        from cvdsfm_ros.srv import GetTile
        node = rclpy.create_node('tile_client_test')
        client = node.create_client(GetTile, 'satellite/get_tile')
        assert client.wait_for_service(timeout_sec=30.0), 'tile_server did not come up'

        def call(**kw):
            future = client.call_async(GetTile.Request(**kw))
            rclpy.spin_until_future_complete(node, future, timeout_sec=30.0)
            return future.result()

        res = call(center_x_m=5.0, center_y_m=-7.0, width_px=101, height_px=81,
                   meters_per_pixel=0.5)
        assert res.success, res.message
        tile = tile_from_msg(res.tile)
        assert tile.image.shape == (81, 101, 3)
        assert res.tile.meters_per_pixel == pytest.approx(0.5)
        np.testing.assert_allclose(tile.px_to_enu(np.array([50.0, 40.0])), [5.0, -7.0],
                                   atol=1e-6)
        far = call(center_x_m=1e6, center_y_m=0.0, width_px=64, height_px=64)
        assert not far.success and far.message
        node.destroy_node()
    out = log['out']
    assert 'Traceback' not in out, out


@pytest.mark.ros
@pytest.mark.slow
def test_feature_matcher_survives_a_corrupt_image(tiny_world):
    """A bad frame is logged and counted; the next good frames still give features, matches."""
    import cv2
    from rclpy.qos import qos_profile_sensor_data
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import Image

    from cvdsfm_ros.msg import FrontendStatus, ImageFeatures, ImageMatches
    from cvdsfm_ros.nodes.common import RELIABLE_QOS
    from cvdsfm_ros.nodes.conversions import image_to_msg
    with running_node('cvdsfm_ros.nodes.feature_matcher', '-p', 'preset:=sift+nn',
                      '-p', 'vehicles.names:=[ground0]', '-p', 'vehicles.kinds:=[ground]',
                      '-p', 'status_period_s:=0.2') as log:
        node = rclpy.create_node('feature_matcher_test')
        got = {'features': [], 'matches': [], 'status': []}
        node.create_subscription(ImageFeatures, 'features',
                                 lambda m: got['features'].append(m), RELIABLE_QOS)
        node.create_subscription(ImageMatches, 'matches',
                                 lambda m: got['matches'].append(m), RELIABLE_QOS)
        node.create_subscription(FrontendStatus, 'feature_matcher/status',
                                 lambda m: got['status'].append(m), RELIABLE_QOS)
        pub = node.create_publisher(Image, '/ground0/image', qos_profile_sensor_data)
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        names = sorted(p.name for p in (tiny_world / 'images').glob('ground0_*.png'))[:2]
        bad = Image(height=240, width=320, encoding='rgb8', step=960, data=b'\x00' * 100)
        bad.header.stamp.sec = 1
        msgs = [bad]
        for i, name in enumerate(names):
            rgb = cv2.imread(str(tiny_world / 'images' / name))[..., ::-1]
            m = image_to_msg(rgb, Time(sec=2 + i), 'cam')
            msgs.append(m)
        for m in msgs:
            pub.publish(m)
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
        while (len(got['features']) < 2 or not got['matches'] or not got['status'] or
               got['status'][-1].frames_rejected < 1) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        assert len(got['features']) == 2
        f = got['features'][0]
        assert f.extractor == 'sift+nn' and f.image_width == 320 and len(f.keypoints) > 20
        assert got['matches'] and got['matches'][0].num_inliers > 0
        assert got['status'][-1].frames_rejected >= 1
        assert log['proc'].poll() is None, 'the node died'
        node.destroy_node()
    out = log['out']
    assert 'dropped image ground0/1000000000' in out, out[-2000:]


def _pose_msg(T, sigma_m, sigma_yaw_rad, stamp):  # noqa: N803
    """Build the PoseWithCovarianceStamped of a camera pose as the mapper publishes it."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from cvdsfm_ros.nodes.pose_msgs import matrix_to_pose
    msg = PoseWithCovarianceStamped()
    msg.header.stamp, msg.header.frame_id = stamp, 'map'
    msg.pose.pose = matrix_to_pose(T)
    msg.pose.covariance = [float(v) for v in np.diag(
        [sigma_m ** 2] * 3 + [sigma_yaw_rad ** 2] * 3).reshape(36)]
    return msg


def test_map_pose_buffer_grows_uncertainty_with_age():
    """The mapper pose stands in for a fix with sigma + speed * dt; too old or unknown: none."""
    from builtin_interfaces.msg import Time
    from cvdsfm_ros.core.types import yaw_of_rotation
    from cvdsfm_ros.nodes.fixes import MapPoseBuffer
    from cvdsfm_ros.core.rotations import rot_z
    T = np.eye(4)
    T[:3, :3] = rot_z(0.7) @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    T[:3, 3] = [12.0, -3.0, 1.6]
    buf = MapPoseBuffer(['ground0'], speed_mps=5.0, yaw_rate_rad_s=0.1)
    buf.add('ground0', _pose_msg(T, 0.5, 0.02, Time(sec=10)))
    buf.add('other', _pose_msg(T, 0.5, 0.02, Time(sec=10)))  # not a configured vehicle
    c = buf.coarse('ground0', 12 * 10 ** 9, max_age_s=5.0)
    assert c is not None
    np.testing.assert_allclose(c.enu_m, [12.0, -3.0, 1.6])
    assert c.sigma_h_m == pytest.approx(0.5 + 5.0 * 2.0)
    assert c.yaw_rad == pytest.approx(yaw_of_rotation(T[:3, :3]), abs=1e-9)
    assert c.sigma_yaw_rad == pytest.approx(0.02 + 0.1 * 2.0)
    assert c.pitch_rad == pytest.approx(0.0, abs=1e-9)  # a level camera
    assert buf.pitch('ground0') == pytest.approx(0.0, abs=1e-9)
    down = T.copy()
    a = -0.2  # about the camera x axis (right): the optical axis turns towards y (down)
    down[:3, :3] = T[:3, :3] @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)],
                                         [0, np.sin(a), np.cos(a)]])
    buf.add('ground0', _pose_msg(down, 0.5, 0.02, Time(sec=10, nanosec=1)))
    assert buf.pitch('ground0') == pytest.approx(0.2, abs=1e-9)
    assert buf.coarse('ground0', 16 * 10 ** 9, max_age_s=5.0) is None
    assert buf.coarse('other', 10 * 10 ** 9, max_age_s=5.0) is None
    unknown = _pose_msg(T, 0.5, 0.02, Time(sec=11))
    unknown.pose.covariance = [float(v) for v in -np.eye(6).reshape(36)]
    buf.add('ground0', unknown)
    assert buf.coarse('ground0', 11 * 10 ** 9, max_age_s=5.0) is None


@pytest.mark.ros
@pytest.mark.slow
def test_cross_view_prior_falls_back_to_the_map_pose(tiny_world):
    """No fix and no whole-raster search: a ground image gets no estimate; with the map pose, one.

    A drone image without a fix is located from the drone's (noisy) map pose to within metres.
    """
    import cv2
    from rclpy.qos import qos_profile_sensor_data
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import CameraInfo, Image

    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.msg import CameraPose, CrossViewPrior
    from cvdsfm_ros.nodes.common import RELIABLE_QOS
    from cvdsfm_ros.nodes.conversions import image_to_msg
    ds = load_dataset(tiny_world)
    d = json.loads((tiny_world / 'world.json').read_text())['datum']
    ground = next(f for f in ds.frames if f.kind == 'ground')
    drone = next(f for f in ds.frames if f.kind == 'aerial')
    with running_node('cvdsfm_ros.nodes.cross_view_prior',
                      '-p', f'raster_path:={tiny_world / "satellite.tif"}',
                      '-p', f'datum.lat_deg:={d["lat_deg"]}',
                      '-p', f'datum.lon_deg:={d["lon_deg"]}',
                      '-p', f'datum.alt_m:={d.get("alt_m", 0.0)}',
                      '-p', f'vehicles.names:=[{ground.vehicle},{drone.vehicle}]',
                      '-p', 'vehicles.kinds:=[ground,aerial]', '-p', 'fix_wait_s:=0.0',
                      '-p', 'ground_search_without_position:=false',
                      '-p', 'map_pose_speed_mps:=0.0') as log:
        node = rclpy.create_node('cross_view_prior_test')
        got = []
        node.create_subscription(CrossViewPrior, 'cross_view/prior', got.append, RELIABLE_QOS)
        pubs, infos = {}, {}
        cam_poses = node.create_publisher(CameraPose, 'localization/camera_poses', RELIABLE_QOS)
        for f in (ground, drone):
            v = f.vehicle
            pubs[v] = node.create_publisher(Image, f'/{v}/image', qos_profile_sensor_data)
            infos[v] = node.create_publisher(CameraInfo, f'/{v}/camera_info',
                                             qos_profile_sensor_data)
        deadline = time.monotonic() + 60
        while any(p.get_subscription_count() == 0 for p in (*pubs.values(), cam_poses)) and \
                time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)

        def send(f, sec):
            k = f.intrinsics
            info = CameraInfo(width=k.width_px, height=k.height_px)
            info.k = [k.fx_px, 0.0, k.cx_px, 0.0, k.fy_px, k.cy_px, 0.0, 0.0, 1.0]
            infos[f.vehicle].publish(info)
            rclpy.spin_once(node, timeout_sec=0.2)
            rgb = cv2.imread(str(ds.image_path(f)))[..., ::-1]
            n = len(got)
            pubs[f.vehicle].publish(image_to_msg(rgb, Time(sec=sec), 'cam'))
            end = time.monotonic() + 90
            while len(got) == n and time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.1)
            assert len(got) > n, 'no CrossViewPrior came back'
            return got[-1]

        first = send(ground, 100)
        assert not first.valid and 'coarse position' in first.reason
        rng = np.random.default_rng(0)
        for f, sec in ((ground, 101), (drone, 102)):
            T = np.array(f.T_map_cam, float)
            T[:2, 3] += rng.normal(0.0, 2.0, 2)
            cam_pose = CameraPose(vehicle=f.vehicle, image_id=f'{f.vehicle}/{sec}')
            m = _pose_msg(T, 2.0, 0.05, Time(sec=sec))
            cam_pose.header, cam_pose.pose = m.header, m.pose
            cam_poses.publish(cam_pose)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        second = send(ground, 101)
        assert 'coarse position' not in second.reason
        aerial = send(drone, 102)
        assert aerial.valid, aerial.reason
        err = np.hypot(aerial.x_m - drone.T_map_cam[0, 3], aerial.y_m - drone.T_map_cam[1, 3])
        assert err < 3.0
        assert log['proc'].poll() is None, 'the node died'
        node.destroy_node()
    out = log['out']
    assert 'Traceback' not in out, out[-3000:]
