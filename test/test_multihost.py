"""A fleet's graph split over three "hosts": Linux network namespaces on a bridge.

The ground host runs the ground vehicles' front ends (feature_matcher, cross_view_prior, each
with ``serve_vehicles``) and their replay, the drone host the drones'; the station runs the
mapper and records its poses (``bench/multihost.py`` does the running, ``bench/hosts.py`` the
namespaces). Fast DDS talks over the bridge only, with ``config/fastdds_multihost.xml`` (UDP, no
shared memory) and ``ROS_STATIC_PEERS`` (unicast discovery to the other namespaces' addresses;
the discovery range stays LOCALHOST). The drone host's link goes down for 10 s mid-replay.
The namespaces, the bridge, the veth pairs and their addresses are the test's own and are
removed at the end. Needs root (CAP_NET_ADMIN) and ``ip``; skips saying which is missing.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from conftest import REPO, child_env

sys.path.insert(0, str(REPO / 'bench'))
import hosts as simulated  # noqa: E402
import multihost  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.ros]


@pytest.fixture
def three_hosts():
    """Make the station, ground and drone hosts; remove them at the end."""
    why = simulated.unavailable()
    if why:
        pytest.skip(why)
    try:
        made = simulated.Hosts(multihost.HOSTS)
    except simulated.HostsError as e:
        pytest.skip(f'cannot create the network namespaces here: {e}')
    try:
        yield made
    finally:
        made.close()
    left = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout
    assert made.tag not in left, left


def test_fleet_over_three_hosts_rides_out_a_link_outage(three_hosts, tmp_path):
    """Every image reaches the map once, none lost while the drone host was cut off."""
    world = tmp_path / 'world'
    subprocess.run([sys.executable, '-m', 'cvdsfm_ros.cli', 'synth', str(world), '--preset',
                    'tiny', '--ground-vehicles', '2', '--drones', '2', '--no-progress'],
                   check=True, env=child_env(), capture_output=True, timeout=300)
    fleet = multihost.groups(world)
    assert fleet == {'ground': ['ground0', 'ground1'], 'drones': ['drone0', 'drone1']}
    args = argparse.Namespace(out=tmp_path, features='sift+nn', rate=0.5, outage_at_s=4.0,
                              outage_s=10.0, quiet_s=8.0, settle_s=120.0, idle_s=2.0)
    run = multihost.run_once('outage', world, fleet, args, three_hosts)
    logs = {p.name: p.read_text()[-1500:] for p in (tmp_path / 'run_outage').glob('*.log')}
    assert not run.dead, (run.dead, logs)
    assert run.outage.startswith('drone host off'), logs
    fm = run.state['fm']
    published = sum(v['frames_processed'] for v in fm.values())
    assert len(fm) == 2 and published == 40, (fm, logs)  # 10 images of each of 4 vehicles
    assert run.state['mapper']['images_received'] == published, (run.state, logs)
    assert 'repeated' not in run.state.get('refused', ''), run.state['refused']
    assert run.report is not None and run.report['estimated'] >= 38, (run.report, logs)
    # 11-18 registered where counted (9 runs of this and the previous matcher): the live
    # graph is not deterministic, and the drone host's images arrive in one burst after the
    # outage; 15 failed 3 of 15 runs and 12 one. A third of the images still says the map
    # is built, which a broken path (none or a handful registered) would not
    assert run.report['registered'] >= 8, run.report['registered']
    # the nav topic carries each vehicle's poses in stamp order only: an image localized after
    # a newer one of its vehicle (late, e.g. across the outage) is left out there by design
    assert all(v['messages'] >= 6 and v['rising'] for v in run.nav.values()), run.nav
    # the features crossed: each vehicle host sent more while mapping than while idle
    for g in fleet:
        assert run.wire[g]['tx_bytes'] > run.idle[g]['tx_bytes'] * run.wire_s, (g, run.wire)
