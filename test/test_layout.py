"""The colcon route: the repository in a workspace's src/ builds an ament install tree.

ros2cli is not installable here, so the test checks what `ros2 run` and `ros2 launch` rely on:
lib/cvdsfm_ros/<exe> per node, the ament index entry, share/ files, and that the interfaces
and the nodes import from that tree alone.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO, child_env

NODES = ['tile_server', 'cross_view_prior', 'feature_matcher', 'mapper', 'bag_player']


def _project_files() -> list:
    out = subprocess.run(['git', 'ls-files', '-co', '--exclude-standard'], cwd=REPO,
                         capture_output=True, text=True, check=True).stdout.split()
    return [f for f in out if (REPO / f).is_file()]


@pytest.fixture(scope='module')
def install_tree(tmp_path_factory):
    """Build the package with colcon in a fresh workspace; return its install prefix."""
    if shutil.which('cmake') is None:
        pytest.fail('cmake is required to build the interfaces')
    ws = tmp_path_factory.mktemp('ws')
    src = ws / 'src' / 'cvdsfm_ros'
    for rel in _project_files():
        dst = src / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, dst)
    env = child_env()
    env.pop('PYTHONPATH')
    env['PATH'] = str(Path(sys.executable).parent) + os.pathsep + env['PATH']
    proc = subprocess.run(
        [sys.executable, '-m', 'colcon', 'build', '--base-paths', 'src',
         '--event-handlers', 'console_direct-',
         '--cmake-args', f'-DPython3_EXECUTABLE={sys.executable}', '-DBUILD_TESTING=OFF',
         '-GNinja'], cwd=ws, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return ws / 'install' / 'cvdsfm_ros'


@pytest.mark.slow
def test_executables_and_index(install_tree):
    """Every node is lib/cvdsfm_ros/<exe>; the package is in the ament index with its share."""
    for node in NODES + ['cvdsfm']:
        exe = install_tree / 'lib' / 'cvdsfm_ros' / node
        assert exe.is_file() and os.access(exe, os.X_OK), exe
    assert (install_tree / 'share' / 'ament_index' / 'resource_index' / 'packages' /
            'cvdsfm_ros').is_file()
    share = install_tree / 'share' / 'cvdsfm_ros'
    for rel in ('package.xml', 'launch/cvdsfm.launch.py', 'config/cvdsfm.yaml',
                'config/fastdds.xml', 'msg/CrossViewPrior.msg', 'srv/GetTile.srv'):
        assert (share / rel).is_file(), rel


@pytest.mark.slow
def test_interfaces_and_nodes_import_from_install_tree(install_tree, tmp_path):
    """With only the install tree on the paths, messages and nodes import from it."""
    site = next(install_tree.glob('lib/python3*/site-packages'))
    env = child_env()
    env['PYTHONPATH'] = str(site)
    env['LD_LIBRARY_PATH'] = str(install_tree / 'lib') + os.pathsep + env.get(
        'LD_LIBRARY_PATH', '')
    env['AMENT_PREFIX_PATH'] = str(install_tree) + os.pathsep + env.get('AMENT_PREFIX_PATH', '')
    code = ('import cvdsfm_ros.msg as m, cvdsfm_ros.srv as s, cvdsfm_ros.nodes.mapper as n;'
            'from cvdsfm_ros.resources import share_dir, msg_dir, config_file;'
            'from cvdsfm_ros.core.poses_io import pose_typestore; pose_typestore();'
            'print(m.CrossViewPrior.__module__, s.GetTile, n.__file__, share_dir(), msg_dir(),'
            ' config_file("fastdds.xml"))')
    proc = subprocess.run([sys.executable, '-c', code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert str(site) in proc.stdout and str(REPO / 'cvdsfm_ros') not in proc.stdout
    share = str(install_tree / 'share' / 'cvdsfm_ros')
    assert f'{share} {share}/msg {share}/config/fastdds.xml' in proc.stdout, proc.stdout
    help_run = subprocess.run([sys.executable, str(install_tree / 'lib' / 'cvdsfm_ros' /
                                                   'cvdsfm'), '--help'],
                              cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert help_run.returncode == 0 and 'launch' in help_run.stdout
