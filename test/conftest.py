"""Test set-up: DDS traffic stays on this host, each run gets its own domain id."""

import contextlib
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / 'shared' / 'data'

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(101, 200)))
os.environ.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', str(REPO / 'config' / 'fastdds.xml'))
os.environ.setdefault('MPLBACKEND', 'Agg')
os.environ.setdefault('OMP_NUM_THREADS', '2')


def shared_data(name: str) -> Path:
    """Path of a real data set, or skip the test saying why."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f'real data set {name} not available ({path} is absent: it ships beside the '
                    'project checkout, not inside it)')
    return path


def child_env(**extra: str) -> dict:
    """Environment for subprocesses of a test: same domain, localhost only, source tree first."""
    env = dict(os.environ)
    paths = [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    env['PYTHONPATH'] = os.pathsep.join([str(REPO)] + paths)
    env.update(extra)
    return env


@contextlib.contextmanager
def running_node(module: str, *ros_args: str):
    """Run a node in a subprocess and rclpy here; stop it with SIGINT at the end.

    The dict yielded has the process ('proc'), then its log ('out') and exit status ('rc').
    """
    import rclpy
    proc = subprocess.Popen([sys.executable, '-m', module, '--ros-args', *ros_args], cwd=REPO,
                            env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    rclpy.init()
    log = {'proc': proc}
    failed = False
    try:
        yield log
    except BaseException:
        failed = True
        raise
    finally:
        rclpy.try_shutdown()
        proc.send_signal(signal.SIGINT)
        try:
            log['out'] = proc.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:
            proc.kill()
            log['out'] = proc.communicate()[0]
        log['rc'] = proc.returncode
        if failed:  # pytest shows this with the failure
            print(f'--- {module} (exit {proc.returncode}), last lines of its log:')
            print('\n'.join(log['out'].splitlines()[-80:]))
