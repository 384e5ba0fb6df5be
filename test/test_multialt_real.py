"""A slice of the real multi-altitude set (brighton_multialt_dev) through ``cvdsfm run``.

Its datum is the drones' mean GPS position, 35 m above the ground, and its orthophoto does not
cover every camera. Measured on the whole set before the terrain model and finite rasters: the
run died at the raster's edge; with the raster padded, ground cameras were placed 32.9 m off in
height (median) with a published z sigma of 1.9 m. The slice keeps the drone whose camera
centre lies beyond the raster's north edge (DJI_0023).
"""

import csv
import json
import subprocess
import sys

import pytest

from conftest import REPO, child_env, shared_data
from cvdsfm_ros.core.poses_io import read_poses_csv

SLICE = ['ground_001.jpg', 'ground_004.jpg', 'ground_005.jpg', 'ground_008.jpg',
         'ground_011.jpg', 'ground_019.jpg', 'ground_021.jpg',
         'low_drone_000.jpg', 'low_drone_003.jpg', 'low_drone_012.jpg', 'low_drone_014.jpg',
         'low_drone_017.jpg', 'low_drone_019.jpg',
         'DJI_0021.JPG', 'DJI_0022.JPG', 'DJI_0023.JPG', 'DJI_0024.JPG', 'DJI_0025.JPG',
         'DJI_0026.JPG']
MAX_GROUND_VERTICAL_MEDIAN_M = 2.0  # the target on the whole set


@pytest.fixture(scope='module')
def dev_slice(tmp_path_factory):
    """Write a folder with the slice's rows (images and ortho linked, not copied)."""
    src = shared_data('brighton_multialt_dev')
    out = tmp_path_factory.mktemp('multialt') / 'slice'
    (out / 'images').mkdir(parents=True)
    (out / 'ortho').mkdir()
    lines = (src / 'gt_gps.csv').read_text().splitlines()
    comments = [ln for ln in lines if ln.startswith('#')]
    rows = list(csv.reader(ln for ln in lines if not ln.startswith('#')))
    header, body = rows[0], [r for r in rows[1:] if r and r[0] in SLICE]
    assert len(body) == len(SLICE)
    with open(out / 'gt_gps.csv', 'w', newline='') as f:
        f.write('\n'.join(comments) + '\n')
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(body)
    for name in SLICE:
        (out / 'images' / name).symlink_to(src / 'images' / name)
    for tif in (src / 'ortho').glob('*.tif'):
        (out / 'ortho' / tif.name).symlink_to(tif)
    (out / 'poses.json').symlink_to(src / 'poses.json')
    return out


@pytest.mark.slow
def test_multialt_slice_heights_and_edge(dev_slice, tmp_path):
    """Check: no crash at the raster's edge, every image placed, ground heights from the data."""
    out = tmp_path / 'run'
    proc = subprocess.run(
        [sys.executable, '-m', 'cvdsfm_ros.cli', 'run', str(dev_slice), '--out', str(out),
         '--features', 'sift+nn', '--gps-from-truth', '--gps-noise', '3', '--seed', '1',
         '--no-progress'], cwd=REPO, env=child_env(), capture_output=True, text=True,
        timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 'fx/fy/cx/cy columns' in proc.stderr  # the set's calibration, said in the log
    report = json.loads((out / 'report.json').read_text())
    assert report['run']['failures'] == []
    assert report['coverage']['total'] == 1.0, report['coverage']
    ground = report['per_kind']['ground']
    assert ground['absolute_vertical_m']['median'] <= MAX_GROUND_VERTICAL_MEDIAN_M, ground
    names = {e.name for e in read_poses_csv(out / 'poses.csv')}
    assert 'DJI_0023.JPG' in names
    # one camera per kind: the rendered views and the DJI photos have other focal lengths
    assert 'low_drone0' in {e.vehicle for e in read_poses_csv(out / 'poses.csv')}
