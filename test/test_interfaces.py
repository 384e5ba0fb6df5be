"""Every project message type round-trips between two processes over DDS, field for field."""

import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO, child_env

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is a required dependency')
msgs = pytest.importorskip('cvdsfm_ros.msg', reason='interfaces not built: run make install')

TYPES = [n for n in dir(msgs) if n[0].isupper() and not n.startswith('Metaclass')]
EXPECTED = {'CameraPose', 'CrossViewPrior', 'FrontendStatus', 'ImageFeatures', 'ImageMatches',
            'MapperStatus', 'SatelliteTile'}


def _value(ftype: str, rng: np.random.Generator):
    scalar = {'double': lambda: float(rng.normal()), 'float': lambda: float(np.float32(
        rng.normal())), 'string': lambda: f's{rng.integers(1e6)}', 'boolean': lambda: True,
        'octet': lambda: int(rng.integers(256)), 'uint8': lambda: int(rng.integers(256)),
        'uint32': lambda: int(rng.integers(1 << 31)), 'int32': lambda: int(rng.integers(1e6)),
        'uint16': lambda: int(rng.integers(1 << 15)), 'int8': lambda: int(rng.integers(100)),
        'uint64': lambda: int(rng.integers(1 << 40)), 'int64': lambda: int(rng.integers(1e9)),
        'int16': lambda: int(rng.integers(1000))}
    if ftype.startswith('sequence<'):
        inner, *bound = ftype[len('sequence<'):-1].split(',')
        n = int(bound[0]) if bound else int(rng.integers(1, 40))
        return [_element(inner.strip(), rng) for _ in range(n)]
    if '[' in ftype:
        inner, n = ftype[:-1].split('[')
        return [_element(inner, rng) for _ in range(int(n))]
    if ftype in scalar:
        return scalar[ftype]()
    return None  # a nested message: filled recursively by the caller


def _element(ftype: str, rng: np.random.Generator):
    """One element of an array: a value, or a filled nested message (``pkg/Type``)."""
    value = _value(ftype, rng)
    if value is None:
        import importlib
        package, name = ftype.split('/')
        value = fill(getattr(importlib.import_module(f'{package}.msg'), name)(), rng)
    return value


def fill(msg, rng: np.random.Generator):
    """Give every field of a message (recursively) a non-default random value."""
    for name, ftype in msg.get_fields_and_field_types().items():
        value = _value(ftype, rng)
        if value is None:
            fill(getattr(msg, name), rng)
        else:
            setattr(msg, name, value)
    return msg


def test_all_expected_types_exist():
    """The package defines the interfaces the documentation promises."""
    assert EXPECTED <= set(TYPES)
    from cvdsfm_ros.srv import GetTile  # noqa: F401


@pytest.mark.ros
def test_round_trip_between_processes():
    """Messages sent to an echo process come back equal to what was sent."""
    proc = subprocess.Popen([sys.executable, str(REPO / 'test' / 'ros_echo.py')],
                            env=child_env(), stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == 'ready'
        rclpy.init()
        node = rclpy.create_node('cvdsfm_roundtrip_test')
        from ros_echo import QOS
        rng = np.random.default_rng(0)
        sent, got, pubs = {}, {}, {}
        for name in TYPES:
            cls = getattr(msgs, name)
            sent[name] = fill(cls(), rng)
            pubs[name] = node.create_publisher(cls, f'/rt_in/{name}', QOS)
            node.create_subscription(cls, f'/rt_out/{name}',
                                     lambda m, n=name: got.setdefault(n, m), QOS)
        deadline = time.monotonic() + 30.0
        while len(got) < len(TYPES) and time.monotonic() < deadline:
            for name in TYPES:
                if name not in got:
                    pubs[name].publish(sent[name])
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
        assert set(got) == set(TYPES), f'no echo for {set(TYPES) - set(got)}'
        for name in TYPES:
            assert got[name] == sent[name], name
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
        proc.terminate()
        proc.wait(10)
