"""The graph split over two "hosts": Linux network namespaces joined by a veth pair.

The vehicle host runs the front ends, the tile server and the bag replay (the images stay
there); the station host runs the mapper and records its poses. Fast DDS talks over the veth
only, with ``config/fastdds_multihost.xml`` (UDP, no shared memory) and ``ROS_STATIC_PEERS``
(unicast discovery to the other namespace's address; the discovery range stays LOCALHOST).
The namespaces, the veth pair and its addresses are the test's own and are removed at the end.
Needs root (CAP_NET_ADMIN) and ``ip``; skips saying which is missing.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO, child_env

pytestmark = [pytest.mark.slow, pytest.mark.ros]

VEHICLE_NODES = ('tile_server', 'cross_view_prior', 'feature_matcher')


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=20)


@pytest.fixture
def hosts():
    """Create two namespaces joined by a veth pair; yield (names, addresses); remove them."""
    if shutil.which('ip') is None:
        pytest.skip('the ip command (iproute2) is not installed')
    if os.geteuid() != 0:
        pytest.skip('network namespaces need root (CAP_NET_ADMIN)')
    tag = f'{os.getpid() % 100000}'
    names = (f'cvdsfm_veh_{tag}', f'cvdsfm_sta_{tag}')
    octet = 10 + os.getpid() % 200
    addrs = (f'10.231.{octet}.1', f'10.231.{octet}.2')
    made = []
    veth = (f'cvv{tag}', f'cvs{tag}')
    try:
        for n in names:
            r = _ip('netns', 'add', n)
            if r.returncode != 0:
                pytest.skip(f'cannot create a network namespace ({r.stderr.strip()}): needs '
                            'root / CAP_NET_ADMIN')
            made.append(n)
        steps = [('link', 'add', veth[0], 'type', 'veth', 'peer', 'name', veth[1])]
        for n, v, a in zip(names, veth, addrs):
            steps += [('link', 'set', v, 'netns', n),
                      ('-n', n, 'addr', 'add', f'{a}/24', 'dev', v),
                      ('-n', n, 'link', 'set', v, 'up'), ('-n', n, 'link', 'set', 'lo', 'up')]
        for s in steps:
            r = _ip(*s)
            if r.returncode != 0:
                pytest.skip(f'cannot set up the veth pair (ip {" ".join(s)}: '
                            f'{r.stderr.strip()})')
        yield names, addrs
    finally:
        for n in made:
            _ip('netns', 'delete', n)  # with the veth ends moved into it
        _ip('link', 'delete', veth[0])  # one left behind by a failed set-up


def _env(peer: str) -> dict:
    return child_env(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_STATIC_PEERS=peer,
                     FASTRTPS_DEFAULT_PROFILES_FILE=str(REPO / 'config' /
                                                        'fastdds_multihost.xml'),
                     PYTHONUNBUFFERED='1')


def _start(ns: str, peer: str, cmd: list, log: Path) -> subprocess.Popen:
    return subprocess.Popen(['ip', 'netns', 'exec', ns, *cmd], env=_env(peer),
                            stdout=open(log, 'w'), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _stop(procs: list) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
    deadline = time.monotonic() + 20
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


def test_graph_split_over_two_hosts_localizes_the_world(hosts, tmp_path):
    """Front ends on the vehicle host, the mapper on the station: every image gets a pose."""
    from cvdsfm_ros.cli.demo import ensure_world, graph_params
    from cvdsfm_ros.core.poses_io import read_estimates
    (veh, sta), (veh_ip, sta_ip) = hosts
    world = ensure_world(tmp_path / 'world', 'tiny', 0, say=lambda _: None)
    params = graph_params(world, 'sift+nn', tmp_path / 'params.yaml')
    py = [sys.executable, '-m']
    procs = []
    try:
        node_args = ['--ros-args', '--params-file', str(params)]
        procs.append(_start(sta, veh_ip, py + ['cvdsfm_ros.nodes.mapper', *node_args],
                            tmp_path / 'mapper.log'))
        for node in VEHICLE_NODES:
            procs.append(_start(veh, sta_ip, py + [f'cvdsfm_ros.nodes.{node}', *node_args],
                                tmp_path / f'{node}.log'))
        recording = tmp_path / 'poses.mcap'
        procs.append(_start(sta, veh_ip, py + ['cvdsfm_ros.cli', 'record', str(recording),
                                               '--topics', '/localization/camera_poses',
                                               '--quiet'], tmp_path / 'record.log'))
        play = subprocess.run(
            ['ip', 'netns', 'exec', veh, *py, 'cvdsfm_ros.cli', 'play',
             str(world / 'bag_mcap'), '--wait-for-subscribers', '60', '--wait-for-nodes',
             *VEHICLE_NODES[1:], 'mapper', '--start-delay', '2'],
            env=_env(sta_ip), capture_output=True, text=True, timeout=180)
        (tmp_path / 'play.log').write_text(play.stdout + play.stderr)
        assert play.returncode == 0, play.stdout[-2000:] + play.stderr[-2000:]
        time.sleep(15.0)  # the mapper finishes its last images
        dead = [p.args[3] for p in procs if p.poll() is not None]
        assert not dead, f'processes died: {dead}'
    finally:
        _stop(procs)
    logs = {p.name: p.read_text()[-1500:] for p in tmp_path.glob('*.log')}
    estimates = read_estimates(recording)
    posed = {e.name for e in estimates}
    registered = {e.name for e in estimates if e.mode == 'registered'}
    assert len(posed) >= 18, (len(posed), logs)  # of 20: the one-host demo poses all
    assert len(registered) >= 5, (len(registered), logs)
