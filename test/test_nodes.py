"""Each node starts, declares typed parameters from its config dataclasses, rejects bad values."""

import dataclasses
import importlib
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, child_env

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is a required dependency')

from cvdsfm_ros.nodes.configs import is_live, node_parameters  # noqa: E402

NODE_CLASSES = {
    'tile_server': 'TileServer',
    'cross_view_prior': 'CrossViewPriorNode',
    'feature_matcher': 'FeatureMatcher',
    'mapper': 'MapperNode',
}


@pytest.fixture()
def ros_context():
    """Give each test a fresh rclpy context."""
    rclpy.init()
    yield
    rclpy.try_shutdown()


@pytest.mark.ros
@pytest.mark.parametrize('node_name', sorted(NODE_CLASSES))
def test_node_declares_its_config(ros_context, node_name):
    """Every field is a described parameter, read-only unless the node applies it at runtime.

    A live parameter off its range is refused, and so is any value of a read-only one.
    """
    module = importlib.import_module(f'cvdsfm_ros.nodes.{node_name}')
    node = getattr(module, NODE_CLASSES[node_name])()
    try:
        declared = {p for p in node._parameters}
        probe = fixed = None
        for prefix, cls in node_parameters()[node_name]:
            for f in dataclasses.fields(cls):
                name = prefix + f.name
                assert name in declared, name
                desc = node.describe_parameter(name)
                assert desc.description, f'{name} has no description'
                assert desc.read_only == (not is_live(node_name, prefix, f)), name
                lo, hi = f.metadata.get('min'), f.metadata.get('max')
                if (lo is not None or hi is not None) and probe is None and not desc.read_only:
                    bad = hi * 10 + 1 if hi is not None else lo - 10 * abs(lo) - 1
                    probe = (name, type(getattr(cls(), f.name))(bad))  # off its range
                if desc.read_only and fixed is None and isinstance(getattr(cls(), f.name), str):
                    fixed = (name, 'x')  # any value: read-only
        for name, bad in [p for p in (probe, fixed) if p is not None]:
            result = node.set_parameters([rclpy.parameter.Parameter(name, value=bad)])[0]
            assert not result.successful and result.reason, name
            assert node.get_parameter(name).value != bad
        assert fixed is not None
        if node_name in ('tile_server', 'feature_matcher', 'mapper'):
            assert probe is not None, 'expected a ranged parameter settable at runtime'
    finally:
        close = getattr(node, 'close', None)
        if close:
            close()
        node.destroy_node()


@pytest.mark.ros
def test_runtime_parameters_take_effect(ros_context):
    """A live parameter set on the running node changes what it does; a read-only one fails."""
    from rclpy.parameter import Parameter
    from cvdsfm_ros.nodes.mapper import MapperNode
    from cvdsfm_ros.nodes.tile_server import TileServer
    tiles = TileServer()
    mapper = MapperNode()
    try:
        assert tiles.set_parameters([Parameter('tile_width_px', value=64)])[0].successful
        assert tiles.cfg.tile_width_px == 64
        assert not tiles.set_parameters([Parameter('raster_path', value='/x.tif')])[0].successful
        assert mapper.mapper is not None
        ok = mapper.set_parameters([Parameter('mapping.max_prior_mahalanobis_sq', value=9)])[0]
        assert ok.successful and mapper.mapper.state.cfg.max_prior_mahalanobis_sq == 9.0
        refused = mapper.set_parameters([Parameter('mapping.pixel_sigma_px', value=2.0)])[0]
        assert not refused.successful and 'read-only' in refused.reason.lower()
        assert mapper.mapper.state.cfg.pixel_sigma_px == 1.0
    finally:
        for node in (tiles, mapper):
            close = getattr(node, 'close', None)
            if close:
                close()
            node.destroy_node()


@pytest.mark.ros
@pytest.mark.slow
def test_launch_starts_graph_and_stops_cleanly():
    """`cvdsfm launch` runs every node, prefixes their output and exits 0 after --duration."""
    proc = subprocess.run([sys.executable, '-m', 'cvdsfm_ros.cli', 'launch', '--duration', '12'],
                          cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in NODE_CLASSES:
        assert f'[{name}' in proc.stdout, f'no prefixed output of {name}'


@pytest.mark.ros
def test_launch_names_the_node_that_dies():
    """A node refusing a bad parameter exits; the launcher stops the rest and names it."""
    proc = subprocess.run([sys.executable, '-m', 'cvdsfm_ros.cli', 'launch', '--duration', '30',
                           '--nodes', 'tile_server', 'mapper',
                           '--set', 'mapper:points_period_s=-5.0'],
                          cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert 'node mapper exited' in proc.stdout


def test_feature_matcher_keeps_a_bounded_number_of_images():
    """The earlier images for pair selection are capped; the oldest go first, reported once."""
    from cvdsfm_ros.core.features.frontend import FrontImage
    from cvdsfm_ros.nodes.feature_matcher import _SeenImages
    seen = _SeenImages(3)
    first = [seen.add(FrontImage(f'v/{i}', 'v', 'ground', None, None, None, None))
             for i in range(6)]
    assert first == [False, False, False, True, False, False]
    assert [s.image_id for s in seen.snapshot()] == ['v/3', 'v/4', 'v/5']
    assert len(seen) == 3 and seen.forgotten == 3


def _features_at_datum_time(node):
    """Return an ImageFeatures of the mapper's first vehicle with 100 keypoints."""
    from cvdsfm_ros.msg import ImageFeatures
    vehicle = node.vehicles.names[0]
    msg = ImageFeatures()
    msg.header.stamp.sec = 1_700_000_000
    msg.image_id, msg.vehicle = f'{vehicle}/1700000000000000000', vehicle
    msg.image_width, msg.image_height = 640, 480
    msg.keypoints = np.random.default_rng(0).uniform(0, 400, 200).astype(np.float32).tolist()
    return msg


def _fix_at_datum(node, stamp):
    """Return a NavSatFix 2 m above the mapper's datum, sigma 3 m across and 5 m up."""
    from sensor_msgs.msg import NavSatFix
    fix = NavSatFix()
    fix.header.stamp = stamp
    fix.latitude, fix.longitude, fix.altitude = (node.datum.lat_deg, node.datum.lon_deg,
                                                 node.datum.alt_m + 2.0)
    fix.position_covariance = [9.0, 0, 0, 0, 9.0, 0, 0, 0, 25.0]
    fix.position_covariance_type = NavSatFix.COVARIANCE_TYPE_DIAGONAL_KNOWN
    fix.status.status = 0  # STATUS_FIX
    return fix


def _waits_for_a_prior(node, image_id, deadline):
    """Return whether the mapper put ``image_id`` among the images waiting for a prior."""
    import time
    while image_id not in node.gps_fallback and time.monotonic() < deadline:
        time.sleep(0.05)
    return image_id in node.gps_fallback


def _placed_from_gps(node, image_id, deadline):
    """End the mapper's wait for a prior of ``image_id``; return the image once it has one."""
    import time
    with node.lock:
        node.gps_fallback[image_id] = (0.0, None)  # the wait for a prior is over
    img = None
    while time.monotonic() < deadline:
        with node.lock:
            img = node.mapper.images.get(image_id)
            if img is not None and img.prior is not None:
                break
        time.sleep(0.1)
    return img


@pytest.mark.ros
def test_mapper_falls_back_to_a_fix_that_came_after_the_features(ros_context):
    """An image without a cross-view prior is placed from the fix at its stamp, even a late one."""
    import time
    from cvdsfm_ros.nodes.mapper import MapperNode
    node = MapperNode()
    try:
        msg = _features_at_datum_time(node)
        node._on_features(msg)  # no fix yet: the GPS prior can only be made later
        deadline = time.monotonic() + 20.0
        assert _waits_for_a_prior(node, msg.image_id, deadline)
        assert node.fixes.add(msg.vehicle, _fix_at_datum(node, msg.header.stamp))
        img = _placed_from_gps(node, msg.image_id, deadline)
        assert img is not None and img.prior is not None
        assert abs(img.prior.x_m) < 1.0 and abs(img.prior.y_m) < 1.0
    finally:
        node.close()
        node.destroy_node()


@pytest.mark.ros
def test_mapper_takes_a_drones_height_from_the_height_topic(ros_context):
    """A Range near a drone image's stamp is its height above the ground (its z prior)."""
    import time
    from sensor_msgs.msg import Range
    from cvdsfm_ros.nodes.mapper import MapperNode
    node = MapperNode()
    try:
        drone = next(v for v in node.vehicles.names if node.kinds[v] == 'aerial')
        got = {}
        for vehicle, height in ((drone, 37.5), (drone, None)):
            msg = _features_at_datum_time(node)
            msg.vehicle = vehicle
            msg.header.stamp.sec += len(got) * 10
            msg.image_id = f'{vehicle}/{msg.header.stamp.sec}'
            if height is not None:
                rng = Range(range=height)
                rng.header.stamp = msg.header.stamp
                assert node.inputs.heights.add(vehicle, rng)
            node._on_features(msg)
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and msg.image_id not in got:
                with node.lock:
                    img = node.mapper.images.get(msg.image_id)
                    if img is not None:
                        got[msg.image_id] = img.obs.altitude_agl_m
                time.sleep(0.05)
        assert list(got.values()) == [pytest.approx(37.5), None]  # none near the second
    finally:
        node.close()
        node.destroy_node()


@pytest.mark.ros
def test_mapper_places_from_gps_at_once_after_no_estimate(ros_context):
    """A "no estimate" answer of cross_view_prior ends the wait for a prior, in either order.

    Before, the mapper dropped invalid CrossViewPriors and waited prior_wait_s (3 s) from the
    features for a prior that would not come: on the tiny world every drone image without a
    cross-view estimate got its first pose 3.2 s after its arrival.
    """
    import time

    from cvdsfm_ros.msg import CrossViewPrior
    from cvdsfm_ros.nodes.mapper import MapperNode
    node = MapperNode()
    node.cfg = dataclasses.replace(node.cfg, prior_wait_s=600.0)
    try:
        for order, sec in (('features first', 0), ('no estimate first', 1)):
            msg = _features_at_datum_time(node)
            msg.header.stamp.sec += sec
            msg.image_id = f'{msg.vehicle}/{order}'
            node.fixes.add(msg.vehicle, _fix_at_datum(node, msg.header.stamp))
            refusal = CrossViewPrior(image_id=msg.image_id, vehicle=msg.vehicle, valid=False,
                                     reason='correlation peak not distinct')
            refusal.header.stamp = msg.header.stamp
            first, then = ((node._on_features, msg), (node._on_prior, refusal))
            if sec:
                first, then = then, first
            first[0](first[1])
            then[0](then[1])
            deadline = time.monotonic() + 20.0
            img = None
            while time.monotonic() < deadline:  # no one ends the 600 s wait but the refusal
                with node.lock:
                    img = node.mapper.images.get(msg.image_id)
                    if img is not None and img.prior is not None:
                        break
                time.sleep(0.05)
            assert img is not None and img.prior is not None, order
            assert img.prior.from_gps and abs(img.prior.x_m) < 1.0, order
        assert not node.no_estimate
    finally:
        node.close()
        node.destroy_node()


@pytest.mark.ros
def test_mapper_takes_the_fix_a_front_end_sent_with_the_features(ros_context):
    """No fix on the sensor topic (another host, a link outage): the one in the message places it.

    The feature_matcher puts the image's fix and heading into its ImageFeatures; a fix the
    mapper has already (the same stamp) is not stored twice.
    """
    import time
    from sensor_msgs.msg import Imu

    from cvdsfm_ros.nodes.mapper import MapperNode
    node = MapperNode()
    try:
        msg = _features_at_datum_time(node)
        vehicle = msg.vehicle
        fix = _fix_at_datum(node, msg.header.stamp)
        heading = Imu()
        heading.header.stamp = msg.header.stamp
        heading.orientation.w = 1.0
        heading.orientation_covariance = [1e3, 0, 0, 0, 1e3, 0, 0, 0, 0.01]
        msg.fix, msg.heading = [fix], [heading]
        node._on_features(msg)
        assert len(node.fixes.fixes[vehicle]) == 1 and node.headings.nearest(
            vehicle, 1_700_000_000 * 10**9) is not None
        node._take_sensors(vehicle, [fix], [heading])  # the same again: kept once
        assert len(node.fixes.fixes[vehicle]) == 1 and len(node.headings.buf[vehicle]) == 1
        deadline = time.monotonic() + 20.0
        assert _waits_for_a_prior(node, msg.image_id, deadline)
        img = _placed_from_gps(node, msg.image_id, deadline)
        assert img is not None and img.prior is not None
        assert abs(img.prior.x_m) < 1.0 and abs(img.prior.y_m) < 1.0
    finally:
        node.close()
        node.destroy_node()


@pytest.mark.ros
def test_cross_view_prior_serves_only_its_vehicles(ros_context):
    """serve_vehicles picks the images an instance estimates; an unknown vehicle is refused."""
    from rclpy.parameter import Parameter

    from cvdsfm_ros.core.config import ConfigError
    from cvdsfm_ros.nodes.cross_view_prior import CrossViewPriorNode
    node = CrossViewPriorNode(parameter_overrides=[Parameter('serve_vehicles',
                                                             value=['drone0'])])
    try:
        assert node.served == {'drone0'}
        topics = {name for name, _ in node.get_topic_names_and_types()}
        subscribed = {s.topic_name for s in node.subscriptions}
        assert '/drone0/image' in subscribed and '/ground0/image' not in subscribed, topics
        assert '/ground0/fix' in subscribed  # the others' sensors still come
    finally:
        node.close()
        node.destroy_node()
    with pytest.raises(ConfigError, match='serve_vehicles: uav7'):
        CrossViewPriorNode(parameter_overrides=[Parameter('serve_vehicles', value=['uav7'])])


@pytest.mark.ros
def test_feature_matcher_per_vehicle_matches_the_other_instances_features(ros_context):
    """An instance serving ground0 pairs its images with drone0's, known from features only."""
    from pathlib import Path

    from rclpy.parameter import Parameter
    from cvdsfm_ros.msg import ImageFeatures
    from cvdsfm_ros.nodes.feature_matcher import FeatureMatcher
    lund = Path(__file__).resolve().parents[1].parent / 'shared' / 'data' / 'opensfm_lund'
    if not (lund / 'images').is_dir():
        pytest.skip(f'real images not available ({lund} is absent: it ships beside the '
                    'project checkout)')
    from cvdsfm_ros.core.features.imageio import read_image
    paths = sorted((lund / 'images').iterdir())[:2]
    node = FeatureMatcher(parameter_overrides=[
        Parameter('preset', value='sift+nn'), Parameter('serve_vehicles', value=['ground0'])])
    try:
        assert node.served == {'ground0'} and node.front is not None
        other = node.front.image('drone0/1', 'drone0', 'aerial', read_image(paths[0]), None,
                                 None, None)
        msg = node._features_msg(ImageFeatures().header, other)
        assert msg.descriptor_dtype == 'uint8'  # SIFT's integer values, 4x fewer bytes
        assert len(msg.fix) == 0 and len(msg.heading) == 0  # none known for it
        msg.image_id = 'drone0/1'
        node._on_other_features(msg)
        (kept,) = node.seen.snapshot()
        assert kept.image_id == 'drone0/1' and kept.vehicle == 'drone0'
        assert np.array_equal(kept.features.descriptors, other.features.descriptors)
        assert np.array_equal(kept.features.keypoints, other.features.keypoints)
        mine = node.front.image('ground0/2', 'ground0', 'ground', read_image(paths[1]), None,
                                None, None)
        (pair,) = node.front.match(mine, node.seen.snapshot())
        assert pair.other == 'drone0/1' and pair.verification.num_inliers >= 15
        msg.vehicle = 'ground0'  # its own vehicle's features are its own business
        node._on_other_features(msg)
        assert len(node.seen) == 1
        # a bird's-eye view's keypoints follow the image's own, without descriptors here
        msg.vehicle, msg.image_id = 'drone0', 'drone0/3'
        msg.keypoints = list(msg.keypoints) + [5.0, 6.0] * 10
        node._on_other_features(msg)
        kept = node.seen.snapshot()[-1]
        assert kept.image_id == 'drone0/3' and len(node.seen) == 2
        assert np.array_equal(kept.features.keypoints, other.features.keypoints)
        # the mapper's topic carries no descriptors; the instances' own topic does
        assert {s.topic_name for s in node.subscriptions} >= {'/features/peers'}
        out = node._features_msg(ImageFeatures().header, mine)
        n_desc = len(out.descriptors)
        node._publish_features(out)
        assert n_desc == 128 * len(out.scores) and out.descriptor_dim == 0
        assert len(out.descriptors) == 0 and len(out.keypoints) >= 2 * len(out.scores)
    finally:
        node.close()
        node.destroy_node()


@pytest.mark.ros
def test_nav_topics_hold_an_image_for_an_older_one_without_a_pose(ros_context):
    """A newer image waits for an older unposed one of its vehicle, not past the wait."""
    import time
    from cvdsfm_ros.nodes.mapper import MapperNode
    node = MapperNode()
    try:
        now = time.monotonic()
        for iid, ns, v in (('a', 1, 'ground0'), ('b', 2, 'ground0'), ('c', 3, 'drone0')):
            node.stamps[iid], node.vehicle_of[iid] = ns, v
        node._unposed = {'a': now}
        poses = {'b': object(), 'c': object()}
        assert node._in_order(['b', 'c'], poses) == ['c']  # b waits for a; c is another's
        assert node._order_held == {'b'}
        node._unposed = {'a': now - node.cfg.nav_order_wait_s - 1.0}  # a's wait is over
        assert node._in_order([], poses) == ['b'] and not node._order_held
        node._unposed, node._order_held = {'a': now}, {'b'}
        poses['a'] = object()  # a posed: both go, in the order the gate sorts them
        assert sorted(node._in_order(['a'], poses)) == ['a', 'b']
    finally:
        node.close()
        node.destroy_node()
