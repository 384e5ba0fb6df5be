"""The node graph on the tiny synthetic world: services, topics, and offline = online."""

import json
import subprocess
import time
import sys

import numpy as np
import pytest

from conftest import REPO, child_env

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
    proc = subprocess.Popen([sys.executable, '-m', 'cvdsfm_ros.nodes.tile_server', '--ros-args',
                             *params], cwd=REPO, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    try:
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
    finally:
        rclpy.try_shutdown()
        proc.terminate()
        out = proc.communicate(timeout=20)[0]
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
    proc = subprocess.Popen([sys.executable, '-m', 'cvdsfm_ros.nodes.feature_matcher',
                             '--ros-args', '-p', 'preset:=sift+nn', '-p',
                             'vehicles.names:=[ground0]', '-p', 'vehicles.kinds:=[ground]',
                             '-p', 'status_period_s:=0.2'],
                            cwd=REPO, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    try:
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
        assert proc.poll() is None, 'the node died'
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
        proc.terminate()
        out = proc.communicate(timeout=20)[0]
    assert 'dropped image ground0/1000000000' in out, out[-2000:]
