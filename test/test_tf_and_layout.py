"""TF types on every install, and the install layout that `ros2 run` / `ros2 launch` look up.

tf2_msgs has no pip wheel; `make install` generates the vendored interfaces/tf2_msgs into the
venv when no other tf2_msgs imports. Whichever tf2_msgs is found (the vendored one or a system
ROS 2's), /tf must carry ROS 2 Jazzy's type name and type hash.

ros2cli is not installable from the registries here, so the layout test checks what it relies
on: the ament index gives the prefix, `<prefix>/lib/cvdsfm_ros/<node>` are executables, and one
of them starts and stops cleanly. `ros2 run` itself is tried only where `ros2` is on PATH.
"""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import REPO

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is a required dependency')

from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from cvdsfm_ros.resources import ros_environment  # noqa: E402

NODES = ['tile_server', 'cross_view_prior', 'feature_matcher', 'mapper', 'bag_player']
PACKAGE = 'cvdsfm_ros'

# RIHS01 hashes of ROS 2 Jazzy's tf2_msgs. TFMessage's is the one advertised for /tf and
# /tf_static by a system ROS 2 (e.g. in rmw_zenoh liveliness tokens of static_transform_publisher
# and in published golden-hash tables); test_tfmessage_hash_from_first_principles re-derives
# it from geometry_msgs' own type description, so the pinned value is checked, not assumed.
TFMESSAGE_HASH = 'RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087'
TF2ERROR_HASH = 'RIHS01_db2485e7d6a0ec75bf087e058ee45df682acc3a621ca7780503d10aac141809a'
LOOKUP_TRANSFORM_HASH = 'RIHS01_0b8adf6bc0b5958879e3265b41a457e03558fe523890a81252c70eba97a82c5d'

# type_description_interfaces/msg/FieldType.msg
FIELD_TYPE_NESTED_TYPE_UNBOUNDED_SEQUENCE = 145


def _ament_env(env=None) -> dict:
    """Return ros_environment() with the venv prefix on AMENT_PREFIX_PATH, as ros2cli needs."""
    out = ros_environment(env)
    paths = [p for p in out.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    index = Path(sys.prefix) / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE
    if index.is_file() and sys.prefix not in paths:
        paths.insert(0, sys.prefix)
    out['AMENT_PREFIX_PATH'] = os.pathsep.join(paths)
    # The installed tree alone: no source checkout on the module path.
    python_path = [p for p in out.get('PYTHONPATH', '').split(os.pathsep)
                   if p and Path(p).resolve() != REPO]
    out['PYTHONPATH'] = os.pathsep.join(python_path)
    return out


@pytest.fixture()
def ament_env(monkeypatch):
    """Point ament_index_python at the install prefix in this process too."""
    env = _ament_env()
    monkeypatch.setenv('AMENT_PREFIX_PATH', env['AMENT_PREFIX_PATH'])
    return env


def _type_hashes(share: Path, rel: str) -> dict:
    data = json.loads((share / rel).read_text())
    return {h['type_name']: h['hash_string'] for h in data['type_hashes']}


def test_tf2_msgs_types_and_hashes(ament_env):
    """tf2_msgs imports, its type support loads, and its hashes are ROS 2 Jazzy's."""
    from ament_index_python.packages import get_package_share_directory
    from tf2_msgs.action import LookupTransform
    from tf2_msgs.msg import TF2Error, TFMessage
    from tf2_msgs.srv import FrameGraph

    from geometry_msgs.msg import TransformStamped

    for cls in (TFMessage, TF2Error, FrameGraph, LookupTransform):
        cls.__class__.__import_type_support__()
        assert cls.__class__._TYPE_SUPPORT is not None, cls
    msg = TFMessage(transforms=[TransformStamped(child_frame_id='a')])
    assert msg.transforms[0].child_frame_id == 'a'
    assert TF2Error.NO_ERROR == 0 and TF2Error.TRANSFORM_ERROR == 6
    assert 'frame_yaml' in FrameGraph.Response.get_fields_and_field_types()
    share = Path(get_package_share_directory('tf2_msgs'))
    assert _type_hashes(share, 'msg/TFMessage.json')['tf2_msgs/msg/TFMessage'] == TFMESSAGE_HASH
    assert _type_hashes(share, 'msg/TF2Error.json')['tf2_msgs/msg/TF2Error'] == TF2ERROR_HASH
    assert (_type_hashes(share, 'action/LookupTransform.json')
            ['tf2_msgs/action/LookupTransform'] == LOOKUP_TRANSFORM_HASH)


def test_tfmessage_hash_from_first_principles(ament_env):
    """Re-derive TFMessage's RIHS01 hash (REP-2016) without rosidl and without our .msg.

    The expected value is computed here from the upstream definition, written out by hand as
    its type description (`geometry_msgs/TransformStamped[] transforms`: one field, an
    unbounded sequence of a nested type), plus the type descriptions of TransformStamped and
    everything it references, read from geometry_msgs' installed TransformStamped.json (the
    geometry_msgs wheel's, i.e. upstream's). RIHS01 = sha256 of the JSON of the type
    description and its referenced types sorted by name, default values removed, with ', '
    and ': ' separators.
    """
    from ament_index_python.packages import get_package_share_directory

    geometry = Path(get_package_share_directory('geometry_msgs'))
    stamped = json.loads((geometry / 'msg' / 'TransformStamped.json').read_text())
    described = stamped['type_description_msg']
    referenced = [described['type_description']] + described['referenced_type_descriptions']
    referenced = sorted(referenced, key=lambda t: t['type_name'])
    own = {'type_name': 'tf2_msgs/msg/TFMessage', 'fields': [{
        'name': 'transforms',
        'type': {'type_id': FIELD_TYPE_NESTED_TYPE_UNBOUNDED_SEQUENCE, 'capacity': 0,
                 'string_capacity': 0,
                 'nested_type_name': 'geometry_msgs/msg/TransformStamped'}}]}

    def strip(td):
        return {'type_name': td['type_name'],
                'fields': [{'name': f['name'], 'type': f['type']} for f in td['fields']]}

    text = json.dumps({'type_description': own,
                       'referenced_type_descriptions': [strip(t) for t in referenced]},
                      separators=(', ', ': '), ensure_ascii=True)
    assert 'RIHS01_' + hashlib.sha256(text.encode()).hexdigest() == TFMESSAGE_HASH


_PUBLISHER = '''
import sys, time
import rclpy
from geometry_msgs.msg import TransformStamped
from tf2_msgs.msg import TFMessage
rclpy.init()
node = rclpy.create_node('cvdsfm_test_tf_publisher')
pub = node.create_publisher(TFMessage, '/tf', 10)
t = TransformStamped(child_frame_id=sys.argv[1])
t.header.frame_id = 'map'
t.transform.translation.x = 1.5
t.transform.rotation.w = 1.0
deadline = time.monotonic() + 60
while time.monotonic() < deadline:
    pub.publish(TFMessage(transforms=[t]))
    rclpy.spin_once(node, timeout_sec=0.1)
'''


@pytest.mark.ros
def test_tf_round_trip_between_processes(ament_env, tmp_path):
    """A TFMessage published on /tf by another process arrives here with the same type."""
    from tf2_msgs.msg import TFMessage
    token = f'cvdsfm_test_{os.getpid()}_{time.monotonic_ns()}'
    proc = subprocess.Popen([sys.executable, '-c', _PUBLISHER, token], env=ament_env,
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    context = rclpy.Context()
    rclpy.init(context=context)
    got = []
    try:
        node = rclpy.create_node('cvdsfm_test_tf_listener', context=context)
        node.create_subscription(
            TFMessage, '/tf',
            lambda m: got.extend(t for t in m.transforms if t.child_frame_id == token), 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 60
        while not got and time.monotonic() < deadline and proc.poll() is None:
            executor.spin_once(timeout_sec=0.1)
        # the publisher's node name comes with the ROS graph's discovery, which may trail its
        # first message (it reads _NODE_NAME_UNKNOWN_ until then): wait for it, bounded
        deadline = time.monotonic() + 20
        infos = node.get_publishers_info_by_topic('/tf')
        while got and time.monotonic() < deadline and not any(
                i.node_name == 'cvdsfm_test_tf_publisher' for i in infos):
            executor.spin_once(timeout_sec=0.1)
            infos = node.get_publishers_info_by_topic('/tf')
        executor.shutdown()
    finally:
        rclpy.try_shutdown(context=context)
        proc.kill()
        out = proc.communicate(timeout=30)[0].decode(errors='replace')
    assert got, 'no TFMessage came through: ' + out[-2000:]
    assert got[0].header.frame_id == 'map' and got[0].transform.translation.x == 1.5
    ours = [i for i in infos if i.node_name == 'cvdsfm_test_tf_publisher']
    assert ours, [(i.node_name, i.topic_type) for i in infos]
    assert ours[0].topic_type == 'tf2_msgs/msg/TFMessage'
    assert str(ours[0].topic_type_hash) == TFMESSAGE_HASH


class _Output:
    """Collect a child's output lines in a thread; wait for one of them."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines, self.cond = [], threading.Condition()
        self.thread = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self.thread.start()

    def _read(self, stream) -> None:
        for raw in iter(stream.readline, b''):
            with self.cond:
                self.lines.append(raw.decode(errors='replace'))
                self.cond.notify_all()

    def wait_for(self, text: str, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: any(text in ln for ln in self.lines), timeout_s)

    def text(self) -> str:
        self.thread.join(timeout=10)
        return ''.join(self.lines)


def _start_and_interrupt(cmd, env, cwd, ready_text='no raster_path set'):
    """Start cmd in its own session, wait for ready_text, SIGINT it; return (rc, output)."""
    proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    out = _Output(proc)
    try:
        ready = out.wait_for(ready_text, 90)
        if ready:
            os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(timeout=60 if ready else 1)
    except subprocess.TimeoutExpired:
        rc = None
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    return rc, out.text()


def _executables(prefix: Path) -> set:
    """List lib/<pkg>/ the way `ros2 pkg executables` does: executable plain files."""
    libexec = prefix / 'lib' / PACKAGE
    return {p.name for p in libexec.iterdir() if p.is_file() and os.access(p, os.X_OK)}


def test_ament_index_and_executables(ament_env):
    """The ament index gives the prefix; lib/cvdsfm_ros/ has an executable per node."""
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    prefix = Path(get_package_prefix(PACKAGE))
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    assert (Path(get_package_share_directory(PACKAGE)) / 'package.xml').is_file()
    assert set(NODES) | {'cvdsfm'} <= _executables(prefix), sorted(_executables(prefix))
    for node in NODES:
        exe = prefix / 'lib' / PACKAGE / node
        text = exe.read_text()
        first = text.splitlines()[0]
        assert first.startswith('#!'), (exe, first)
        if first == '#!/bin/sh':  # a Python path unfit for #!: exec'd through sh
            interpreter = text.splitlines()[1].split('"')[1]
        else:
            interpreter = first[2:].strip()
        assert os.access(interpreter, os.X_OK), (exe, interpreter)
        assert f'from cvdsfm_ros.nodes.{node} import main' in text, exe


@pytest.mark.ros
def test_installed_tile_server_starts_and_stops(ament_env, tmp_path):
    """<prefix>/lib/cvdsfm_ros/tile_server runs outside the checkout and exits 0 on SIGINT."""
    from ament_index_python.packages import get_package_prefix

    exe = Path(get_package_prefix(PACKAGE)) / 'lib' / PACKAGE / 'tile_server'
    rc, out = _start_and_interrupt([str(exe), '--ros-args', '-p', "raster_path:=''"],
                                   ament_env, tmp_path)
    assert rc == 0, out[-3000:]
    assert 'no raster_path set' in out and 'stopping on signal' in out, out[-3000:]
    assert str(REPO / 'cvdsfm_ros') not in out


@pytest.mark.ros
def test_installed_mapper_publishes_tf_types(ament_env, tmp_path):
    """The installed mapper finds tf2_msgs: it publishes /tf with TFMessage's type and hash."""
    from ament_index_python.packages import get_package_prefix

    exe = Path(get_package_prefix(PACKAGE)) / 'lib' / PACKAGE / 'mapper'
    proc = subprocess.Popen([str(exe)], env=ament_env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    out = _Output(proc)
    context = rclpy.Context()
    rclpy.init(context=context)
    found = []
    try:
        node = rclpy.create_node('cvdsfm_test_tf_probe', context=context)
        deadline = time.monotonic() + 90
        while not found and time.monotonic() < deadline and proc.poll() is None:
            found = [i for i in node.get_publishers_info_by_topic('/tf')
                     if i.node_name == 'mapper']
            time.sleep(0.2)
    finally:
        rclpy.try_shutdown(context=context)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        try:
            rc = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            rc = proc.wait(timeout=30)
    text = out.text()
    assert found, 'the mapper published no /tf: ' + text[-3000:]
    assert found[0].topic_type == 'tf2_msgs/msg/TFMessage'
    assert str(found[0].topic_type_hash) == TFMESSAGE_HASH
    assert 'tf2_msgs is not installed' not in text
    assert rc == 0, text[-3000:]


@pytest.mark.ros
@pytest.mark.skipif(shutil.which('ros2') is None,
                    reason='ros2cli is not installed (no wheel for it); the layout it reads '
                           'is checked by test_ament_index_and_executables')
def test_ros2_run_tile_server(ament_env, tmp_path):
    """`ros2 run cvdsfm_ros tile_server` starts the installed node and it stops on SIGINT."""
    listed = subprocess.run(['ros2', 'pkg', 'executables', PACKAGE], env=ament_env,
                            capture_output=True, text=True, timeout=120)
    assert listed.returncode == 0, listed.stderr
    for node in NODES:
        assert f'{PACKAGE} {node}' in listed.stdout, listed.stdout
    rc, out = _start_and_interrupt(['ros2', 'run', PACKAGE, 'tile_server', '--ros-args', '-p',
                                    "raster_path:=''"], ament_env, tmp_path)
    assert rc == 0, out[-3000:]
    assert 'no raster_path set' in out, out[-3000:]
