"""Each node starts, declares typed parameters from its config dataclasses, rejects bad values."""

import dataclasses
import importlib
import subprocess
import sys

import pytest

from conftest import REPO, child_env

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is a required dependency')

from cvdsfm_ros.nodes.configs import node_parameters  # noqa: E402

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
    """Every config field is a parameter with a description; a value off its range is refused."""
    module = importlib.import_module(f'cvdsfm_ros.nodes.{node_name}')
    node = getattr(module, NODE_CLASSES[node_name])()
    try:
        declared = {p for p in node._parameters}
        probe = None
        for prefix, cls in node_parameters()[node_name]:
            for f in dataclasses.fields(cls):
                name = prefix + f.name
                assert name in declared, name
                desc = node.describe_parameter(name)
                assert desc.description, f'{name} has no description'
                lo = f.metadata.get('min')
                if lo is not None and not f.metadata.get('read_only') and probe is None:
                    probe = (name, f.metadata['max'], lo)
        assert probe is not None, 'expected at least one ranged, writable parameter'
        name, hi, lo = probe
        bad = float(hi) * 10 + 1 if isinstance(hi, float) else int(hi) * 10 + 1
        result = node.set_parameters([rclpy.parameter.Parameter(name, value=bad)])[0]
        assert not result.successful
        assert node.get_parameter(name).value != bad
    finally:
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
