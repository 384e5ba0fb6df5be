"""Nodes survive their inputs, and stop cleanly on SIGINT and SIGTERM.

Each class of bad message is sent to a running node between good images: the good ones are
still processed, the bad ones counted per reason in /diagnostics.
"""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO, child_env, running_node

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is a required dependency')

NATIVE_CRASH = ('terminate called', 'Aborted at', 'stack trace', 'Traceback', 'core dumped')


@pytest.fixture(scope='module')
def world(tmp_path_factory):
    """Render the tiny world once for the module."""
    from cvdsfm_ros.core.synth.config import PRESETS
    from cvdsfm_ros.core.synth.writer import generate
    out = tmp_path_factory.mktemp('faults') / 'world'
    generate(out, PRESETS['tiny'], seed=3, preset='tiny', progress=False)
    return out


def _datum_args(world):
    d = json.loads((world / 'world.json').read_text())['datum']
    return ['-p', f'datum.lat_deg:={d["lat_deg"]}', '-p', f'datum.lon_deg:={d["lon_deg"]}',
            '-p', f'datum.alt_m:={d.get("alt_m", 0.0)}'], d


class Diag:
    """The latest /diagnostics values of one node."""

    def __init__(self, node, name):
        from diagnostic_msgs.msg import DiagnosticArray
        self.values, self.levels = {}, []
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on, 10)
        self.name = name

    def _on(self, msg):
        for st in msg.status:
            if st.hardware_id == self.name:
                self.values = {kv.key: kv.value for kv in st.values}
                self.levels.append(st.level[0] if isinstance(st.level, bytes) else st.level)


def _spin(node, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.02)


def _fix(lat, lon, alt, sec, status=0, cov_type=2):
    from sensor_msgs.msg import NavSatFix
    fix = NavSatFix(latitude=float(lat), longitude=float(lon), altitude=float(alt))
    fix.header.stamp.sec = sec
    fix.status.status = status
    fix.position_covariance = [4.0, 0.0, 0.0, 0.0, 4.0, 0.0, 0.0, 0.0, 16.0]
    fix.position_covariance_type = cov_type
    return fix


def _image(arr, encoding, sec, bigendian=False):
    from sensor_msgs.msg import Image
    arr = np.ascontiguousarray(arr)
    msg = Image(height=arr.shape[0], width=arr.shape[1], encoding=encoding,
                is_bigendian=bigendian, step=int(arr.strides[0]))
    msg.header.stamp.sec = sec
    msg.data = arr.tobytes()
    return msg


@pytest.mark.ros
@pytest.mark.slow
def test_feature_matcher_survives_every_bad_input_class(world):
    """Bad images, infos, fixes, stamps and a flood on another vehicle: good images all go on."""
    import cv2
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image, NavSatFix

    from cvdsfm_ros.msg import FrontendStatus, ImageFeatures
    from cvdsfm_ros.nodes.common import RELIABLE_QOS
    datum_args, d = _datum_args(world)
    args = ['-p', 'preset:=sift+nn', '-p', 'vehicles.names:=[ground0,drone0]',
            '-p', 'vehicles.kinds:=[ground,aerial]', '-p', 'queue_size:=5',
            '-p', 'status_period_s:=0.5']
    with running_node('cvdsfm_ros.nodes.feature_matcher', *datum_args, *args) as log:
        node = rclpy.create_node('faults_test')
        feats, status = [], []
        node.create_subscription(ImageFeatures, 'features', feats.append, RELIABLE_QOS)
        node.create_subscription(FrontendStatus, 'feature_matcher/status', status.append,
                                 RELIABLE_QOS)
        diag = Diag(node, 'feature_matcher')
        img_pub = node.create_publisher(Image, '/ground0/image', qos_profile_sensor_data)
        flood_pub = node.create_publisher(Image, '/drone0/image', qos_profile_sensor_data)
        info_pub = node.create_publisher(CameraInfo, '/ground0/camera_info',
                                         qos_profile_sensor_data)
        fix_pub = node.create_publisher(NavSatFix, '/ground0/fix', qos_profile_sensor_data)
        deadline = time.monotonic() + 60
        while (img_pub.get_subscription_count() == 0 or flood_pub.get_subscription_count() == 0
               ) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        paths = sorted((world / 'images').glob('ground0_*.png'))
        rgb = [cv2.imread(str(p))[..., ::-1] for p in paths[:4]]
        grey = cv2.cvtColor(rgb[0], cv2.COLOR_RGB2GRAY)
        good, bad = {}, {}  # stamp (s) -> message
        sec = iter(range(100, 1000))

        def send_good(msg):
            good[msg.header.stamp.sec] = msg
            img_pub.publish(msg)
            _spin(node, 0.4)

        def send_bad(reason, msg, pub=img_pub):
            bad.setdefault(reason, 0)
            bad[reason] += 1
            pub.publish(msg)
            _spin(node, 0.15)

        send_good(_image(rgb[0], 'rgb8', next(sec)))
        short = _image(rgb[1], 'rgb8', next(sec))
        short.data = short.data[:100]
        send_bad('image: data length', short)
        send_good(_image(rgb[1], 'rgb8', next(sec)))
        send_bad('image: empty image', _image(np.zeros((0, 0), np.uint8), 'mono8', next(sec)))
        send_bad('image: unsupported encoding', _image(rgb[2], 'yuv422_yuy2', next(sec)))
        # decodable but unusual: big-endian 16 bit, 16-bit colour, Bayer: processed
        send_good(_image((grey.astype('>u2') * 257), 'mono16', next(sec), bigendian=True))
        send_good(_image(rgb[2].astype('<u2') * 257, 'rgb16', next(sec)))
        bayer = np.zeros(grey.shape, np.uint8)
        bayer[0::2, 0::2] = rgb[3][0::2, 0::2, 0]
        bayer[0::2, 1::2] = rgb[3][0::2, 1::2, 1]
        bayer[1::2, 0::2] = rgb[3][1::2, 0::2, 1]
        bayer[1::2, 1::2] = rgb[3][1::2, 1::2, 2]
        send_good(_image(bayer, 'bayer_rggb8', next(sec)))
        send_good(_image(rgb[3], 'rgb8', next(sec)))
        # camera infos without a calibration
        info = CameraInfo(width=320, height=240)
        send_bad('camera_info: focal not positive', info, info_pub)
        info = CameraInfo(width=320, height=240)
        info.k = [float('nan')] * 9
        send_bad('camera_info: non-finite K', info, info_pub)
        # fixes that are no position
        lat, lon = d['lat_deg'], d['lon_deg']
        send_bad('fix: non-finite position', _fix(float('nan'), lon, 0.0, 110), fix_pub)
        send_bad('fix: no fix', _fix(0.0, 0.0, 0.0, 111, status=-1), fix_pub)
        send_bad('fix: lat/lon out of range', _fix(95.0, lon, 0.0, 112), fix_pub)
        send_bad('fix: lat/lon out of range', _fix(lat, 200.0, 0.0, 113), fix_pub)
        send_bad('fix: far from the datum', _fix(lat + 9.0, lon, 0.0, 114), fix_pub)
        # stamps: zero and repeated refused; older (late) accepted
        send_bad('image: zero stamp', _image(rgb[0], 'rgb8', 0))
        send_bad('image: repeated stamp', _image(rgb[1], 'rgb8', min(good)))
        send_good(_image(rgb[1], 'rgb8', 50))  # older than all: a late image
        # a flood of noise on the other vehicle, bursts of 4 frames, while good images keep
        # coming: for 4 s at least, and on until the flooded stream's queue overflowed (how
        # fast that comes depends on the machine and on what the transport loses)
        rng = np.random.default_rng(0)
        noise = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(4)]
        flood_sec = iter(range(5000, 10000))
        last_good = start = time.monotonic()
        k = 0

        def flooded():
            return 'drone0' in diag.values.get('dropped_by_stream', '')

        while time.monotonic() < start + 4.0 or \
                (not flooded() and time.monotonic() < start + 30.0):
            for frame in noise:
                flood_pub.publish(_image(frame, 'rgb8', next(flood_sec)))
            if time.monotonic() - last_good > 1.0:
                m = _image(rgb[k % 4], 'rgb8', next(sec))
                good[m.header.stamp.sec] = m
                img_pub.publish(m)
                k += 1
                last_good = time.monotonic()
            _spin(node, 0.01)
        want = {f'ground0/{s * 10 ** 9}' for s in good}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and \
                not want <= {f.image_id for f in feats}:
            _spin(node, 0.2)
        got = {f.image_id for f in feats}
        last = status[-1] if status else None
        # best effort: the transport may lose an image on the way (a clean-clone run lost a
        # 460 KB rgb16 frame the node never saw); the node itself drops none (checked below)
        assert len(want - got) <= 1, (f'good images not processed: {sorted(want - got)}; '
                                      f'status {last}; diagnostics {diag.values}')
        assert not {f'ground0/{s * 10 ** 9}' for s in (0,)} & got
        _spin(node, 1.5)
        counts = diag.values.get('rejected_by_reason', '')
        for reason, n in bad.items():
            assert f'{reason}: {n}' in counts, (reason, counts)
        dropped = diag.values.get('dropped_by_stream', '')
        assert 'drone0' in dropped and 'ground0' not in dropped, dropped
        assert diag.values.get('errors') == '0', diag.values
        assert int(diag.values['late_images']) >= 1
        assert 1 in diag.levels  # WARN in the periods with rejections
        assert status[-1].frames_dropped > 0 and status[-1].frames_rejected >= 5
        assert status[-1].inputs_rejected >= 7
        # last, a 6000x4000 frame (24 MB): over the shared-memory transport's message limit,
        # it comes in UDP fragments or not at all, and while in flight it can hold up the
        # node's other inputs for a while (so not amid the counted ones); the node goes on
        img_pub.publish(_image(np.zeros((4000, 6000), np.uint8), 'mono8', next(sec)))
        _spin(node, 3.0)
        after = _image(rgb[0], 'rgb8', next(sec))
        img_pub.publish(after)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and \
                f'ground0/{after.header.stamp.sec * 10 ** 9}' not in {f.image_id for f in feats}:
            _spin(node, 0.2)
        assert f'ground0/{after.header.stamp.sec * 10 ** 9}' in {f.image_id for f in feats}
        assert log['proc'].poll() is None, 'the node died'
        node.destroy_node()
    assert log['rc'] == 0, log['out'][-3000:]
    assert not [c for c in NATIVE_CRASH if c in log['out']], log['out'][-3000:]
    assert log['out'].count('dropped fix of ground0') == 4  # one line per reason


@pytest.mark.ros
@pytest.mark.slow
def test_cross_view_prior_survives_bad_compressed_images_and_fixes(world):
    """Random bytes and a misnamed format between good JPEGs; a NO_FIX at (0, 0, 0) is ignored."""
    import cv2
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, CompressedImage, NavSatFix

    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.geodesy import Datum, LocalFrame
    from cvdsfm_ros.msg import CrossViewPrior
    from cvdsfm_ros.nodes.common import RELIABLE_QOS
    datum_args, d = _datum_args(world)
    frame = LocalFrame(Datum(d['lat_deg'], d['lon_deg'], d.get('alt_m', 0.0)))
    ds = load_dataset(world)
    drones = [f for f in ds.frames if f.kind == 'aerial'][:3]
    args = ['-p', f'raster_path:={world / "satellite.tif"}', '-p', 'vehicles.names:=[drone0]',
            '-p', 'vehicles.kinds:=[aerial]', '-p', 'vehicles.compressed:=true',
            '-p', 'fix_wait_s:=0.0', '-p', 'queue_size:=20']  # nothing dropped for a full queue
    with running_node('cvdsfm_ros.nodes.cross_view_prior', *datum_args, *args) as log:
        node = rclpy.create_node('faults_cvp_test')
        priors = []
        node.create_subscription(CrossViewPrior, 'cross_view/prior', priors.append,
                                 RELIABLE_QOS)
        diag = Diag(node, 'cross_view_prior')
        pub = node.create_publisher(CompressedImage, '/drone0/image/compressed',
                                    qos_profile_sensor_data)
        fix_pub = node.create_publisher(NavSatFix, '/drone0/fix', qos_profile_sensor_data)
        info_pub = node.create_publisher(CameraInfo, '/drone0/camera_info',
                                         qos_profile_sensor_data)
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        k = drones[0].intrinsics
        info = CameraInfo(width=k.width_px, height=k.height_px)
        info.k = [k.fx_px, 0.0, k.cx_px, 0.0, k.fy_px, k.cy_px, 0.0, 0.0, 1.0]
        info_pub.publish(info)
        rng = np.random.default_rng(1)

        def compressed(data, fmt, sec):
            msg = CompressedImage(format=fmt)
            msg.header.stamp.sec = sec
            msg.data = bytes(data)
            return msg

        for i, f in enumerate(drones):
            sec = 200 + 10 * i
            e, n, u = (float(v) for v in f.T_map_cam[:3, 3])
            lat, lon, alt = frame.enu_to_lla(e + 1.0, n - 1.0, u)
            fix_pub.publish(_fix(lat, lon, alt, sec))
            fix_pub.publish(_fix(0.0, 0.0, 0.0, sec, status=-1))  # same instant, no fix
            _spin(node, 0.2)
            ok, jpg = cv2.imencode('.jpg', cv2.imread(str(ds.image_path(f))))
            pub.publish(compressed(jpg.tobytes(), 'png' if i == 1 else 'jpeg', sec))
            _spin(node, 0.2)
            pub.publish(compressed(rng.integers(0, 255, 5000, dtype=np.uint8), 'jpeg', sec + 1))
            _spin(node, 0.2)
        deadline = time.monotonic() + 120
        while len({p.image_id for p in priors}) < len(drones) and time.monotonic() < deadline:
            _spin(node, 0.2)
        _spin(node, 1.5)
        by_id = {p.image_id: p for p in priors}
        for i, f in enumerate(drones):
            p = by_id.get(f'drone0/{(200 + 10 * i) * 10 ** 9}')
            assert p is not None and p.valid, (i, p)
            err = np.hypot(p.x_m - f.T_map_cam[0, 3], p.y_m - f.T_map_cam[1, 3])
            assert err < 5.0, (i, err)  # located near its fix, not 5000 km away
        assert not any(p.image_id.endswith('1000000000') and p.valid for p in priors)
        counts = diag.values.get('rejected_by_reason', '')
        assert f'image: undecodable: {len(drones)}' in counts, counts
        assert f'fix: no fix: {len(drones)}' in counts, counts
        assert log['proc'].poll() is None, 'the node died'
        node.destroy_node()
    assert log['rc'] == 0, log['out'][-3000:]
    assert not [c for c in NATIVE_CRASH if c in log['out']], log['out'][-3000:]


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_every_node_stops_cleanly_on_a_signal(world, tmp_path, sig):
    """All four nodes exit 0 with no abort or native stack trace, saying why they stop."""
    datum_args, _ = _datum_args(world)
    raster = str(world / 'satellite.tif')
    nodes = {'tile_server': ['-p', f'raster_path:={raster}'],
             'cross_view_prior': ['-p', f'raster_path:={raster}'],
             'feature_matcher': ['-p', 'preset:=sift+nn'],
             'mapper': ['-p', f'save_dir:={tmp_path / "map"}']}
    procs = {n: subprocess.Popen([sys.executable, '-m', f'cvdsfm_ros.nodes.{n}', '--ros-args',
                                  *datum_args, *args], cwd=REPO, env=child_env(),
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for n, args in nodes.items()}
    try:
        deadline = time.monotonic() + 60
        # wait until each node has loaded its libraries (pycolmap, torch, gtsam) and is spinning
        ready = set()
        outs = {n: '' for n in procs}
        import os
        import selectors
        sel = selectors.DefaultSelector()
        for n, p in procs.items():
            os.set_blocking(p.stdout.fileno(), False)
            sel.register(p.stdout, selectors.EVENT_READ, n)
        while len(ready) < len(procs) and time.monotonic() < deadline:
            for key, _ in sel.select(timeout=0.5):
                chunk = key.fileobj.read() or ''
                outs[key.data] += chunk
                if 'ready' in outs[key.data] or 'serving' in outs[key.data]:
                    ready.add(key.data)
        assert ready == set(procs), f'not up: {set(procs) - ready}'
        time.sleep(1.0)
        for p in procs.values():
            p.send_signal(sig)
        for n, p in procs.items():
            os.set_blocking(p.stdout.fileno(), True)
            out, _ = p.communicate(timeout=30)
            outs[n] += out or ''
            assert p.returncode == 0, (n, p.returncode, outs[n][-2000:])
            assert not [c for c in NATIVE_CRASH if c in outs[n]], (n, outs[n][-3000:])
            assert 'stopping on signal' in outs[n], (n, outs[n][-2000:])
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.communicate()


def test_a_timer_callback_that_raises_is_counted_not_raised():
    """A status timer that raises (e.g. interfaces older than the code) cannot end the node.

    Seen once: a mapper whose MapperStatus lacked a field died in its status timer.
    """
    from types import SimpleNamespace

    from cvdsfm_ros.nodes.inputs import ErrorLog
    logged = []
    errors = ErrorLog(SimpleNamespace(error=logged.append))
    calls = []

    def publish_status():
        calls.append(1)
        raise AttributeError("'MapperStatus' object has no attribute 'settled'")

    tick = errors.guarded(publish_status, 'publishing the status')
    tick()
    tick()
    assert calls == [1, 1] and errors.total == 2
    assert errors.last.startswith('publishing the status: AttributeError')
    assert len(logged) == 1 and 'Traceback' in logged[0]  # the traceback once per kind
