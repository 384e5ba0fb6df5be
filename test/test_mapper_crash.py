"""A crash-safe map: atomic saves that keep everything to continue, loads that fail loudly.

Core level: a save / load round trip keeps priors (GPS-only ones too), pending priors and
matches, flags and poses; a corrupt map names its file; a save cut off midway leaves the old
map whole. Node level: the mapper killed with SIGKILL mid-replay and restarted on its save
publishes the poses it had again and goes on registering; a corrupt save stops it (status 2).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import pytest

from conftest import REPO, child_env
from cvdsfm_ros.core.mapping import Mapper, MapperConfig, map_folder, persistence
from cvdsfm_ros.core.pipeline import gps_prior_observation
from test_mapping import Problem, feed, make_problem

N_FIRST = 14  # images fed before the save


def _digest(d: Path) -> Dict[str, str]:
    """Return relative path -> sha256 of every file under d."""
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob('*')) if p.is_file()}


def _prior_tuple(p) -> Optional[tuple]:
    if p is None:
        return None
    return (p.x_m, p.y_m, p.yaw_rad, np.round(np.asarray(p.covariance), 12).tolist(),
            p.confidence, None if p.gps_enu_m is None else np.asarray(p.gps_enu_m).tolist(),
            None if p.gps_sigma_m is None else np.asarray(p.gps_sigma_m).tolist(), p.from_gps)


@pytest.fixture(scope='module')
def saved(tmp_path_factory):
    """Feed a mapper 14 images, a GPS-only prior, a pending GPS prior and pending matches."""
    prob = make_problem(n_ground=20, n_aerial=6, n_points=2000, seed=5)
    m = Mapper(MapperConfig())
    first = Problem(prob.images[:N_FIRST], prob.priors,
                    [x for x in prob.matches if max(x[:2]) < N_FIRST], prob.T_gt, prob.points)
    feed(m, first)
    gps = prob.T_gt[3][:3, 3] + [0.4, -0.2, 0.1]
    assert m.add_prior(gps_prior_observation(3, gps, 2.0))  # replaces its cross-view prior
    pending_gps = gps_prior_observation(N_FIRST, prob.T_gt[N_FIRST][:3, 3], 3.0)
    assert m.add_prior(pending_gps)  # its image has not arrived
    for a, b, idx, mask in prob.matches:
        if max(a, b) == N_FIRST:
            m.add_matches(a, b, idx, mask)
    assert m.pending_matches and N_FIRST in m.pending_priors
    assert m.status()['registered'] >= 10
    d = tmp_path_factory.mktemp('crash') / 'map'
    extra = {'have_prior': ['x'], 'gps_fallback': [['y', 1.5, None]]}
    m.save(d, extra)
    return prob, m, d, extra


def test_round_trip_keeps_priors_matches_flags_and_poses(saved):
    """Everything to continue survives a save / load; a known image again is ignored."""
    prob, m, d, extra = saved
    assert sorted(p.name for p in d.iterdir()) == ['arrays.npz', 'colmap', 'extra.json',
                                                   'mapper.json']
    assert not list(d.parent.glob('.map.*')), 'a temporary folder was left'
    m2 = Mapper.load(d)
    assert persistence.load_extra(d) == extra
    assert list(m2.images) == list(m.images)
    for i, img in m.images.items():
        o = img.obs
        img2 = m2.images[i]
        assert _prior_tuple(img2.prior) == _prior_tuple(img.prior), i
        assert (img2.state, img2.prior_outlier, img2.n_map_matches, img2.steps_waited,
                img2.failed_at, img2.failed_reg, img2.anchor) == \
            (img.state, img.prior_outlier, img.n_map_matches, img.steps_waited, img.failed_at,
             img.failed_reg, img.anchor)
        assert (img2.obs.stamp_ns, img2.obs.vehicle) == (o.stamp_ns, o.vehicle)
    assert m2.images[3].prior.gps_enu_m is not None and m2.images[3].prior.confidence == 0.5
    assert {k: _prior_tuple(p) for k, p in m2.pending_priors.items()} == \
        {k: _prior_tuple(p) for k, p in m.pending_priors.items()}
    assert [(a, b, idx.tolist()) for a, b, idx in m2.pending_matches] == \
        [(a, b, idx.tolist()) for a, b, idx in m.pending_matches]
    assert sorted(m2.tracks.pairs) == sorted(m.tracks.pairs)
    s, s2 = m.state, m2.state
    assert (s2.num_pieces, s2.num_registrations, s2.init_tried, s2.num_merged,
            s2.num_rejected, s2.steps, s2.obs.next_lm, s2.graph.store.next_id) == \
        (s.num_pieces, s.num_registrations, s.init_tried, s.num_merged, s.num_rejected,
         s.steps, s.obs.next_lm, s.graph.store.next_id)
    assert s2.obs.tracks_of == s.obs.tracks_of
    assert all(np.array_equal(s2.obs.lm_of[i], s.obs.lm_of[i]) for i in s.obs.lm_of)
    assert not s2.obs.violations(s2.loc_kept)
    assert sorted(s2.graph.specs) == sorted(s.graph.specs)
    before, after = m.poses(with_covariance=False), m2.poses(with_covariance=False)
    assert set(after) == set(before)
    for i in before:  # one re-solve from the saved estimate (see test_mapping)
        assert np.allclose(after[i].T_map_cam, before[i].T_map_cam, atol=0.03)
        assert after[i].mode == before[i].mode
    m2.step()  # images still waiting may register now
    n_reg, state = m2.status()['registered'], m2.images[2].state
    assert not m2.add_image(prob.images[2])  # already in the map: ignored
    m2.step()
    assert m2.status()['received'] == N_FIRST and m2.images[2].state == state
    assert m2.status()['registered'] == n_reg
    rest = Problem(prob.images[N_FIRST:], prob.priors,
                   [x for x in prob.matches if max(x[:2]) > N_FIRST], prob.T_gt, prob.points)
    feed(m2, rest)
    assert not m2.pending_matches  # the pending ones joined their image when it arrived
    assert m2.status()['received'] == len(prob.images)
    assert m2.status()['registered'] >= max(n_reg + 1, 0.85 * len(prob.images))


@pytest.mark.parametrize('damage, name', [
    ('truncate_npz', 'arrays.npz'), ('missing_npz', 'arrays.npz'),
    ('bad_json', 'mapper.json'), ('missing_json', 'mapper.json'),
    ('inconsistent', 'mapper.json'), ('bad_extra', 'extra.json')])
def test_corrupt_map_names_the_file(saved, tmp_path, damage, name):
    """Each kind of damage raises MapFormatError whose message names the damaged file."""
    import shutil
    d = tmp_path / 'map'
    shutil.copytree(saved[2], d)
    if damage == 'truncate_npz':
        raw = (d / 'arrays.npz').read_bytes()
        (d / 'arrays.npz').write_bytes(raw[:len(raw) // 2])
    elif damage == 'missing_npz':
        (d / 'arrays.npz').unlink()
    elif damage == 'bad_json':
        (d / 'mapper.json').write_text('{"format": 1, "images": [')
    elif damage == 'missing_json':
        (d / 'mapper.json').unlink()
    elif damage == 'inconsistent':
        meta = json.loads((d / 'mapper.json').read_text())
        del meta['images'][0]['state']
        (d / 'mapper.json').write_text(json.dumps(meta))
    else:
        (d / 'extra.json').write_text('[1, 2')
    with pytest.raises(persistence.MapFormatError, match=name.replace('.', r'\.')) as e:
        Mapper.load(d)
        persistence.load_extra(d)
    assert str(d) in str(e.value)


@pytest.mark.parametrize('where', ['colmap', 'fsync', 'swap'])
def test_failed_save_leaves_the_old_map_whole(saved, tmp_path, monkeypatch, where):
    """A save that fails while writing, flushing or swapping leaves the old map and no debris."""
    import shutil
    prob, m, _, _ = saved
    d = tmp_path / 'map'
    small = Mapper(MapperConfig())
    feed(small, Problem(prob.images[:6], prob.priors,
                        [x for x in prob.matches if max(x[:2]) < 6], prob.T_gt, prob.points))
    small.save(d)
    old = _digest(d)

    def broken_colmap(*args):
        path = args[-1]
        path.mkdir()
        (path / 'cameras.bin').write_bytes(b'half')
        raise OSError(28, 'No space left on device')

    def broken(*_a, **_k):
        raise OSError(5, 'Input/output error')

    target = {'colmap': (persistence, '_write_colmap', broken_colmap),
              'fsync': (map_folder, '_fsync_tree', broken),
              'swap': (map_folder, '_exchange', broken)}[where]
    monkeypatch.setattr(*target)
    with pytest.raises(OSError):
        m.save(d)
    assert _digest(d) == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ['map']
    assert Mapper.load(d).status()['received'] == 6
    monkeypatch.undo()
    shutil.rmtree(d)


def test_save_without_an_exchange_and_recovery_between_renames(saved, tmp_path, monkeypatch):
    """Where names cannot be exchanged two renames replace it; a load repairs a cut between."""
    _, m, _, _ = saved
    d = tmp_path / 'map'
    m.save(d)
    monkeypatch.setattr(map_folder, '_exchange', lambda a, b: False)
    m.save(d, {'k': 1})
    assert persistence.load_extra(d) == {'k': 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ['map']
    d.rename(tmp_path / '.map.old')  # as if killed between the two renames
    assert Mapper.load(d).status()['received'] == N_FIRST
    assert sorted(p.name for p in tmp_path.iterdir()) == ['map']


def test_rotate_moves_a_map_aside_and_refuses_other_folders(saved, tmp_path):
    """A map moves to <name>.<UTC time>; a folder with other files is refused."""
    import shutil
    assert persistence.rotate(tmp_path / 'none') is None
    (tmp_path / 'empty').mkdir()
    assert persistence.rotate(tmp_path / 'empty') is None
    d = tmp_path / 'map'
    shutil.copytree(saved[2], d)
    moved = persistence.rotate(d)
    assert not d.exists() and moved.parent == tmp_path
    assert moved.name.startswith('map.') and moved.name.endswith('Z')
    assert persistence.holds_map(moved)
    shutil.copytree(saved[2], d)
    assert persistence.rotate(d) != moved  # same second: a suffix keeps both
    (tmp_path / 'other').mkdir()
    (tmp_path / 'other' / 'notes.txt').write_text('mine')
    with pytest.raises(persistence.MapFormatError, match='holds no map'):
        persistence.rotate(tmp_path / 'other')


# --- node level ------------------------------------------------------------------------------

rclpy = pytest.importorskip('rclpy', reason='rclpy (ros-jazzy-rclpy) is a required dependency')


@pytest.fixture(scope='module')
def tiny_world(tmp_path_factory):
    """Render the tiny world once for the module."""
    from cvdsfm_ros.core.synth.config import PRESETS
    from cvdsfm_ros.core.synth.writer import generate
    out = tmp_path_factory.mktemp('crash_graph') / 'world'
    generate(out, PRESETS['tiny'], seed=3, preset='tiny', progress=False)
    return out


def _params(world: Path, path: Path, save_dir: Path) -> Path:
    """Write the graph's parameter YAML (as ``cvdsfm demo`` does; the raster read directly)."""
    import csv
    import yaml
    meta = json.loads((world / 'world.json').read_text())
    with open(world / 'frames.csv', newline='') as f:
        vehicles = {r['vehicle']: r['kind'] for r in csv.DictReader(f)}
    d = meta['datum']
    raster = str((world / meta.get('satellite', 'satellite.tif')).resolve())
    doc = {
        '/**': {'ros__parameters': {
            'datum.lat_deg': float(d['lat_deg']), 'datum.lon_deg': float(d['lon_deg']),
            'datum.alt_m': float(d['alt_m']), 'vehicles.names': list(vehicles),
            'vehicles.kinds': list(vehicles.values())}},
        'cross_view_prior': {'ros__parameters': {'raster_path': raster, 'queue_size': 100}},
        'feature_matcher': {'ros__parameters': {'preset': 'sift+nn', 'queue_size': 1000,
                                                'drop_policy': 'drop_newest'}},
        'mapper': {'ros__parameters': {'save_dir': str(save_dir), 'save_period_s': 0.5}},
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


class _Graph:
    """Node subprocesses (logs to files) and the commands the test runs beside them."""

    def __init__(self, tmp: Path, params: Path) -> None:
        self.tmp, self.params = tmp, params
        self.procs: Dict[str, subprocess.Popen] = {}
        self.logs: List[Path] = []

    def start(self, node: str, *args: str, tag: str = '') -> subprocess.Popen:
        log = self.tmp / f'{node}{tag}.log'
        self.logs.append(log)
        cmd = [sys.executable, '-m', f'cvdsfm_ros.nodes.{node}', '--ros-args',
               '--params-file', str(self.params)]
        for a in args:
            cmd += ['-p', a]
        with open(log, 'w') as out:
            p = subprocess.Popen(cmd, cwd=REPO, env=child_env(), stdout=out,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.procs[node + tag] = p
        return p

    def play(self, bag: Path, *args: str) -> subprocess.Popen:
        log = self.tmp / f'play{len(self.logs)}.log'
        self.logs.append(log)
        with open(log, 'w') as out:
            p = subprocess.Popen([sys.executable, '-m', 'cvdsfm_ros.cli', 'play', str(bag),
                                  '--rate', '2', '--wait-for-subscribers', '20', '--quiet',
                                  *args], cwd=REPO, env=child_env(), stdout=out,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.procs[log.stem] = p
        return p

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 15
        for p in self.procs.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)

    def tail(self, n: int = 3000) -> str:
        return '\n'.join(f'--- {p.name}\n{p.read_text()[-n:]}' for p in self.logs if p.exists())


def _saved_states(save_dir: Path) -> Optional[Dict[str, str]]:
    """Return image id -> state of the map in save_dir (None while there is none)."""
    try:
        meta = json.loads((save_dir / 'mapper.json').read_text())
    except (OSError, ValueError):
        return None
    return {im['id']: im['state'] for im in meta['images']}


@pytest.mark.ros
@pytest.mark.slow
def test_mapper_killed_mid_replay_continues_from_its_save(tiny_world, tmp_path):
    """SIGKILL after a save, restart on it: its poses again, loaded status, new images register.

    The first replay carries the ground vehicle only, the second the whole bag: the drone
    images are new to the restarted mapper, every image it has already is ignored.
    """
    from cvdsfm_ros.msg import CameraPose, MapperStatus
    from cvdsfm_ros.nodes.common import POSE_QOS, RELIABLE_QOS
    from geometry_msgs.msg import PoseWithCovarianceStamped
    save_dir = tmp_path / 'map'
    graph = _Graph(tmp_path, _params(tiny_world, tmp_path / 'params.yaml', save_dir))
    bag = tiny_world / 'bag_mcap'
    rclpy.init()
    node = rclpy.create_node('mapper_crash_test')
    got: Dict[str, list] = {'status': [], 'poses': [], 'vehicle': []}
    node.create_subscription(MapperStatus, '/mapper/status', got['status'].append, RELIABLE_QOS)
    node.create_subscription(CameraPose, '/localization/camera_poses', got['poses'].append,
                             RELIABLE_QOS)
    node.create_subscription(PoseWithCovarianceStamped, '/ground0/localization/pose',
                             got['vehicle'].append, POSE_QOS)

    def spin_until(cond, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert time.monotonic() < deadline, f'{what} not within {timeout_s} s\n' + \
                graph.tail()
            assert graph.procs['mapper' + tag].poll() is None, 'mapper died\n' + graph.tail()
            rclpy.spin_once(node, timeout_sec=0.1)

    try:
        t0 = time.monotonic()
        tag = ''
        for name in ('cross_view_prior', 'feature_matcher', 'mapper'):
            graph.start(name)
        graph.play(bag, '--topics', '/ground0/.*')
        saved: Dict[str, str] = {}

        def saved_enough() -> bool:
            saved.clear()
            saved.update(_saved_states(save_dir) or {})
            return list(saved.values()).count('registered') >= 3

        spin_until(saved_enough, 90, 'a save with 3 registered images')
        graph.procs['mapper'].send_signal(signal.SIGKILL)
        graph.procs['mapper'].wait(10)
        t_kill = time.monotonic() - t0
        saved = _saved_states(save_dir)  # the last save before the kill
        registered = {i for i, s in saved.items() if s == 'registered'}
        assert len(registered) >= 3 and all(i.startswith('ground0/') for i in saved)
        # take every message the killed mapper sent before its end (one spin_once takes one
        # callback: what stayed queued came in after the restart, with the old stamps)
        drain_end = time.monotonic() + 2.0
        while time.monotonic() < drain_end:
            rclpy.spin_once(node, timeout_sec=0.1)
        for v in got.values():
            v.clear()

        tag = '_restarted'
        graph.start('mapper', f'load_dir:={save_dir}', tag=tag)
        again = {}

        def republished() -> bool:
            again.update({m.image_id: m.mode for m in got['poses']})
            return registered <= {i for i, m in again.items() if m == CameraPose.MODE_REGISTERED} \
                and any(s.images_registered >= len(registered) for s in got['status'])

        spin_until(republished, 60, 'the loaded poses published again')
        loaded = got['status'][-1]
        assert loaded.images_received == len(saved)
        assert 'Traceback' not in graph.logs[-1].read_text()

        graph.play(bag)  # everything again: the ground images it has are ignored
        spin_until(lambda: any(s.images_registered > loaded.images_registered and
                               any(m.vehicle == 'drone0' for m in got['poses'])
                               for s in got['status']),
                   90, 'new images registered after the restart')
        assert max(s.images_received for s in got['status']) <= 20  # no image twice
        # the replay over, the map settles (idle relinearization done, nothing queued)
        spin_until(lambda: got['status'] and got['status'][-1].settled, 60, 'a settled map')
        # the nav topic does not repeat the loaded images: it goes on after the newest of them
        newest = max(int(i.split('/')[1]) for i in saved if i.startswith('ground0/'))
        assert all(m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec > newest
                   for m in got['vehicle'])
        n_now = got['status'][-1].images_registered
        for log in graph.logs:
            assert 'Traceback' not in log.read_text(), graph.tail()
        restarted = graph.procs['mapper' + tag]
        restarted.send_signal(signal.SIGINT)  # saves at shutdown
        assert restarted.wait(20) == 0
        out = (tmp_path / f'mapper{tag}.log').read_text()
        assert 'loaded the map in' in out and 'poses of the loaded map again' in out
        final = _saved_states(save_dir)
        assert list(final.values()).count('registered') >= n_now
        assert registered <= {i for i, s in final.items() if s == 'registered'}

        tag = '_fresh'  # no load_dir: the map in save_dir is moved aside, not overwritten
        graph.start('mapper', tag=tag)
        spin_until(lambda: list(tmp_path.glob('map.*Z')), 30, 'the old map moved aside')
        moved = list(tmp_path.glob('map.*Z'))
        assert len(moved) == 1 and _saved_states(moved[0]) == final
        spin_until(lambda: 'moved it to' in (tmp_path / f'mapper{tag}.log').read_text(), 10,
                   'the log line of the move')
        print(f'killed after {t_kill:.1f} s with {len(registered)} of {len(saved)} registered; '
              f'restarted: {loaded.images_registered} loaded, then {n_now} registered '
              f'({time.monotonic() - t0:.1f} s)')
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        graph.stop()


@pytest.mark.ros
@pytest.mark.slow
def test_mapper_exits_on_a_corrupt_save(saved, tmp_path):
    """A truncated arrays.npz: exit status 2, a log line naming the file, the save untouched."""
    import shutil
    d = tmp_path / 'map'
    shutil.copytree(saved[2], d)
    raw = (d / 'arrays.npz').read_bytes()
    (d / 'arrays.npz').write_bytes(raw[:len(raw) // 3])
    before = _digest(d)
    proc = subprocess.run([sys.executable, '-m', 'cvdsfm_ros.nodes.mapper', '--ros-args',
                           '-p', f'load_dir:={d}', '-p', f'save_dir:={d}'], cwd=REPO,
                          env=child_env(), capture_output=True, text=True, timeout=60)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out[-3000:]
    line = next(x for x in out.splitlines() if 'cannot load the map' in x)
    assert 'FATAL' in line and str(d / 'arrays.npz') in line, line
    assert 'Traceback' not in out and _digest(d) == before


@contextlib.contextmanager
def _mapper_node(*params: str):
    """Yield a MapperNode built in this process with the given parameters."""
    from cvdsfm_ros.nodes.mapper import MapperNode
    args = ['--ros-args']
    for p in params:
        args += ['-p', p]
    rclpy.init(args=args)
    node = None
    try:
        node = MapperNode()
        yield node
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


@pytest.mark.ros
def test_node_state_goes_with_the_map(saved, tmp_path):
    """Pending GPS priors and which images have a cross-view prior come back; stamps too.

    A save_dir that is a folder of other files is refused (ConfigError: exit status 2).
    """
    from cvdsfm_ros.core.config import ConfigError
    prob = saved[0]
    d = tmp_path / 'map'
    prior = gps_prior_observation('ground0/7', np.array([3.0, 4.0, 1.5]), 2.5)
    with _mapper_node(f'save_dir:={d}') as node:
        o = dataclasses.replace(prob.images[0], image_id='ground0/7', vehicle='ground0',
                                kind='ground')
        node.mapper.add_image(o)
        node.gps_fallback['ground0/7'] = (time.monotonic() + 2.0, prior)
        node.have_prior.add('ground0/3')
        node.save()
        assert persistence.holds_map(d)
    with _mapper_node(f'save_dir:={d}', f'load_dir:={d}') as node:
        assert node.have_prior == {'ground0/3'}
        deadline, back = node.gps_fallback['ground0/7']
        assert 1.0 < deadline - time.monotonic() <= 2.0
        assert _prior_tuple(back) == _prior_tuple(prior)
        assert node.stamps == {'ground0/7': o.stamp_ns}
        assert node.vehicle_of == {'ground0/7': 'ground0'}
    (tmp_path / 'other').mkdir()
    (tmp_path / 'other' / 'notes.txt').write_text('mine')
    with pytest.raises(ConfigError, match='holds no map'):
        with _mapper_node(f'save_dir:={tmp_path / "other"}'):
            pass


def test_a_gps_fix_counts_once_in_a_prior_only_pose():
    """Check: an image placed from its GPS alone publishes the fix's sigma, not 1/sqrt(2) of it.

    The GPS fallback prior carried the fix in its x/y/yaw factor and again in the GPS factor:
    the published sigma was 3 / sqrt(2) = 2.12 m for a 3 m fix, over-confident by 41%.
    """
    from cvdsfm_ros.core.mapping import ImageObservation
    from cvdsfm_ros.core.types import Intrinsics
    m = Mapper(MapperConfig())
    intr = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
    m.add_image(ImageObservation('g', 'ground0', 'ground', 1, intr, 64, 48, np.zeros((0, 2))))
    m.add_prior(gps_prior_observation('g', np.array([10.0, -4.0, 2.0]), 3.0, 0.5, 0.1))
    for _ in range(MapperConfig().prior_only_after_steps + 1):
        m.step()
    assert m.state.geo
    pose = m.pose('g', with_covariance=True)
    assert pose is not None and pose.mode == 'prior_only'
    np.testing.assert_allclose(pose.T_map_cam[:2, 3], [10.0, -4.0], atol=1e-6)
    sigma = np.sqrt(np.diag(pose.cov6)[:2])
    np.testing.assert_allclose(sigma, 3.0, rtol=0.05)
    assert np.sqrt(pose.cov6[5, 5]) < 0.5  # the heading still holds the yaw (pi without it)
