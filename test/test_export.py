"""``cvdsfm export``: a real set as a world the graph replays, with what ``cvdsfm run`` sees."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace as NS

import numpy as np
import pytest

from conftest import child_env, shared_data


def _export(src, out, *extra):
    return subprocess.run([sys.executable, '-m', 'cvdsfm_ros.cli', 'export', str(src), '--out',
                           str(out), *extra], env=child_env(), capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope='module')
def exported(tmp_path_factory):
    """Export the dev set with truth + 3 m GPS noise, seed 0."""
    src = shared_data('brighton_multialt_dev')
    out = tmp_path_factory.mktemp('export') / 'world'
    proc = _export(src, out, '--gps-from-truth', '--gps-noise', '3', '--seed', '0')
    assert proc.returncode == 0, proc.stderr
    return src, out


def test_export_carries_the_run_inputs_into_the_bag(exported):
    """Every image, its GPS (the run's noise) and its gimbal attitude come back from the bag."""
    from cvdsfm_ros.core.bag import BagReader, load_typestore
    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.frames import mount_transform
    from cvdsfm_ros.nodes.fixes import HeadingBuffer, HeightBuffer
    src, out = exported
    ds = load_dataset(out)
    ref = {f.name: f for f in load_dataset(src, gps='gt', gps_noise_m=3.0, seed=0).frames}
    assert len(ds.frames) == len(ref) == 63
    by_stamp = {(f.vehicle, f.stamp_ns): f for f in ds.frames}
    vehicles = NS(names=sorted({f.vehicle for f in ds.frames}), heading_max_age_s=0.5,
                  mount=lambda v: mount_transform([0, 0, 0], [0, 0, 0]))
    headings, heights = HeadingBuffer(vehicles), HeightBuffer(vehicles)
    store = load_typestore()
    counts: dict = {}
    with BagReader(out / 'bag_mcap') as bag:
        for m in bag.messages():
            kind = m.topic.rsplit('/', 1)[-1]
            counts[kind] = counts.get(kind, 0) + 1
            msg = store.deserialize_cdr(m.data, m.msgtype)
            vehicle = m.topic.split('/')[1]
            stamp = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec
            f = by_stamp[(vehicle, stamp)]
            if kind == 'compressed':
                assert bytes(msg.data) == ds.image_path(f).read_bytes()
            elif kind == 'fix':
                e, n, u = ds.frame.lla_to_enu(msg.latitude, msg.longitude, msg.altitude)
                assert np.allclose([e, n, u], ref[f.name].gps_enu_m, atol=1e-3)
            elif kind == 'heading':
                assert headings.add(vehicle, msg)
                h = headings.nearest(vehicle, stamp)
                dyaw = np.angle(np.exp(1j * (h.yaw_rad - f.heading_rad)))
                assert abs(np.degrees(dyaw)) < 0.01
                assert h.elevation_deg == pytest.approx(f.pitch_deg, abs=0.01)
                assert h.roll_deg == pytest.approx(f.roll_deg or 0.0, abs=0.01)
            elif kind == 'height':  # what cvdsfm run takes as the camera's height
                assert heights.add(vehicle, msg)
                want = f.altitude_agl_m if f.kind == 'aerial' else f.camera_height_m
                assert heights.nearest(vehicle, stamp) == pytest.approx(want, abs=1e-5)  # float32
    # a Range is the height over the ground: the real drones' heights over their take-off
    # point (DJI's RelativeAltitude) are not one, and stay in frames.csv
    with_height = [f for f in ref.values()
                   if (f.altitude_agl_m if f.kind == 'aerial' else f.camera_height_m) is not None]
    assert len(with_height) == 45 and all(f.name.startswith('DJI') == (f.altitude_takeoff_m
                                                                       is not None)
                                          for f in ref.values())
    assert counts == {'compressed': 63, 'camera_info': 63, 'fix': 63, 'heading': 63,
                      'height': len(with_height)}
    for f in ds.frames:  # frames.csv holds the attitude the run gives the mapper
        assert f.pitch_deg == pytest.approx(ref[f.name].pitch_deg)
        assert f.camera_height_m == pytest.approx(ref[f.name].camera_height_m)
        assert f.altitude_takeoff_m == ref[f.name].altitude_takeoff_m


def test_height_buffer_takes_ranges_and_refuses_what_is_no_height():
    """A Range is a height within its limits near an image in time; others are counted."""
    from cvdsfm_ros.nodes.fixes import HeightBuffer
    from cvdsfm_ros.nodes.inputs import RejectCounter
    rejects = RejectCounter(lambda _: None)
    buf = HeightBuffer(NS(names=['g'], heading_max_age_s=0.5), rejects)

    def rng(sec, r, lo=0.0, hi=0.0):
        return NS(header=NS(stamp=NS(sec=sec, nanosec=0)), range=r, min_range=lo,
                  max_range=hi)

    assert buf.add('g', rng(10, 1.8)) and buf.add('g', rng(12, 2.2, 0.1, 5.0))
    assert buf.nearest('g', 10 * 10 ** 9 + 4 * 10 ** 8) == pytest.approx(1.8)
    assert buf.nearest('g', 11 * 10 ** 9) is None  # nothing within 0.5 s
    for bad in (rng(13, float('nan')), rng(14, -1.0), rng(15, 6.0, 0.1, 5.0)):
        assert not buf.add('g', bad)
    assert not buf.add('other', rng(16, 1.0))  # not a vehicle of the graph
    assert buf.nearest('g', 15 * 10 ** 9) is None
    assert rejects.snapshot() == {'height: no height': 2, 'height: out of range': 1}
    assert buf.nearest('g', 12 * 10 ** 9) == pytest.approx(2.2)


def test_export_refuses_a_folder_in_use(exported, tmp_path):
    """A non-empty output folder is refused with a message naming it; nothing is written."""
    src, _ = exported
    out = tmp_path / 'used'
    out.mkdir()
    (out / 'keep.txt').write_text('mine')
    proc = _export(src, out)
    assert proc.returncode == 2 and 'not empty' in proc.stderr
    assert [p.name for p in out.iterdir()] == ['keep.txt']
