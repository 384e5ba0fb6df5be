"""The node graph on the tiny synthetic world: services, topics, and offline = online."""

import json
import subprocess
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
