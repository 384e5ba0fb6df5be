"""``cvdsfm run`` survives its data and its stops, on a world whose datum is above the ground.

The world is the tiny preset with its datum 35 m above the ground (``tiny_high_datum``), so
heights must come from the data; one image is corrupt and one drone's GPS lies beyond the
orthophoto. Measured before this test existed: the corrupt image was skipped but the
off-raster GPS ended the run with a traceback, and on this world ground cameras came out
31.5 m off in height (median); now 0.8 m.
"""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import REPO, child_env
from cvdsfm_ros.core.poses_io import read_poses_csv

MAX_GROUND_VERTICAL_MEDIAN_M = 3.0


@pytest.fixture(scope='module')
def world(tmp_path_factory):
    """Render the tiny high-datum world with a corrupt image and a drone GPS off the raster."""
    from cvdsfm_ros.core.synth.config import PRESETS
    from cvdsfm_ros.core.synth.writer import generate
    out = tmp_path_factory.mktemp('faults') / 'world'
    generate(out, PRESETS['tiny_high_datum'], seed=0, preset='tiny_high_datum', bags=False,
             progress=False)
    rows = list(csv.DictReader(open(out / 'frames.csv')))
    ground = [r for r in rows if r['kind'] == 'ground']
    drones = [r for r in rows if r['kind'] == 'aerial']
    (out / 'images' / ground[3]['name']).write_bytes(os.urandom(2000))  # corrupt
    drones[2]['gps_e_m'] = str(float(drones[2]['gps_e_m']) + 300.0)  # far beyond the raster
    with open(out / 'frames.csv', 'w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return out, ground[3]['name'], drones[2]['name']


def _run(*args, timeout=600):
    return subprocess.run([sys.executable, '-m', 'cvdsfm_ros.cli', 'run', *map(str, args),
                           '--no-progress'], cwd=REPO, env=child_env(), capture_output=True,
                          text=True, timeout=timeout)


def _start(*args):
    return subprocess.Popen([sys.executable, '-m', 'cvdsfm_ros.cli', 'run', *map(str, args),
                             '--no-progress'], cwd=REPO, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_done(out, n, proc, timeout_s=300.0):
    """Wait until the run folder's progress names ``n`` images done (bounded)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        try:
            p = json.loads((out / 'progress.json').read_text())
            if len(p['done']) >= n and (out / 'poses.csv').is_file():
                return p
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    raise AssertionError(f'{n} images not done within {timeout_s} s')


@pytest.mark.slow
def test_run_survives_bad_images_and_off_raster_gps(world, tmp_path):
    """Check: the run goes on past a corrupt image and a GPS off the raster; heights right."""
    path, corrupt, off = world
    out = tmp_path / 'run'
    proc = _run(path, '--out', out, '--features', 'sift+nn')
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 'Traceback' not in proc.stderr
    report = json.loads((out / 'report.json').read_text())
    failures = report['run']['failures']
    assert [f['image'] for f in failures] == [corrupt] and failures[0]['stage'] == 'read'
    assert report['run']['failed_images'] == 1
    assert corrupt in (out / 'report.md').read_text()
    names = {e.name for e in read_poses_csv(out / 'poses.csv')}
    assert off in names and corrupt not in names
    assert len(names) >= 17  # 19 readable images; coverage of this world measured 100 %
    vertical = report['per_kind']['ground']['absolute_vertical_m']['median']
    assert vertical <= MAX_GROUND_VERTICAL_MEDIAN_M, vertical
    assert 'samples from GPS altitudes' in report['run']['terrain']


@pytest.mark.slow
@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGKILL], ids=['term', 'kill9'])
def test_run_stopped_keeps_results_and_resumes(world, tmp_path, sig):
    """Check: a stopped run leaves its poses so far; --resume finishes it from the cache."""
    path, corrupt, _ = world
    out = tmp_path / 'run'
    proc = _start(path, '--out', out, '--features', 'sift+nn', '--checkpoint-every', '2')
    done = _wait_done(out, 6, proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    if sig == signal.SIGTERM:
        assert proc.returncode == 130, err[-3000:]
        assert 'Traceback' not in err and 'interrupted' in err
        assert 'interrupted' in (out / 'report.md').read_text()
        assert json.loads((out / 'report.json').read_text())['run']['interrupted']
    else:
        assert proc.returncode == -signal.SIGKILL
    kept = read_poses_csv(out / 'poses.csv')  # whole: written atomically
    assert len(kept) >= 2
    assert len(done['done']) >= 6
    again = _run('--resume', out)
    assert again.returncode == 0, again.stderr[-3000:]
    report = json.loads((out / 'report.json').read_text())
    assert report['run']['front_end_from_cache'] >= 6
    assert not report['run']['interrupted']
    assert report['run']['failed_images'] == 1
    names = [e.name for e in read_poses_csv(out / 'poses.csv')]
    assert len(names) == len(set(names)) >= 17
    assert json.loads((out / 'progress.json').read_text())['finished']
    other = _run('--resume', out, '--set', 'mapping.seed=3')  # not taken silently
    assert other.returncode == 2 and '--set mapping.seed=3 would not be taken' in other.stderr
    bad = _run('--resume', tmp_path / 'nothing')
    assert bad.returncode == 2 and 'not a run folder' in bad.stderr


@pytest.mark.slow
def test_behind_bench_reruns_the_mapper_behind_its_input(world, tmp_path):
    """bench/behind.py: the run folder's front end, the mapper stepped in batches, a table.

    The source folder stays as it was; the copy's run takes the --set value and its cache.
    """
    path, _, _ = world
    src = tmp_path / 'run'
    first = _run(path, '--out', src, '--features', 'sift+nn')
    assert first.returncode == 0, first.stderr[-3000:]
    before = (src / 'report.json').read_text()
    out = tmp_path / 'behind'
    res = subprocess.run([sys.executable, str(REPO / 'bench' / 'behind.py'), str(src), '--out',
                          str(out), '--step-every', '3', '--set', 'mapping.seed=3'], cwd=REPO,
                         env=child_env(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (src / 'report.json').read_text() == before
    report = json.loads((out / 'report.json').read_text())
    assert report['run']['front_end_from_cache'] == \
        report['run']['images'] - report['run']['failed_images'] > 0
    assert 'mapping.seed=3' in json.dumps(report['run']['settings'])
    table = [ln for ln in res.stdout.splitlines() if ln.startswith('| behind |')]
    assert [ln.split(' | ')[1] for ln in table] == ['aerial', 'ground', 'all']
    assert report['registered'] >= 0.6 * json.loads(before)['registered']
    assert 'map pieces started: behind' in res.stdout
    bad = subprocess.run([sys.executable, str(REPO / 'bench' / 'behind.py'), str(tmp_path)],
                         cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and 'not a cvdsfm run folder' in bad.stderr
