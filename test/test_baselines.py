"""Tests of the COLMAP baselines, the comparison report and ``cvdsfm compare`` (tiny world)."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from cvdsfm_ros.core.baselines import (BaselineError, ColmapConfig, camera_groups, colmap_name,
                                       gps_prior_of, run_colmap)
from cvdsfm_ros.core.dataset_io import load_dataset
from cvdsfm_ros.core.evaluation import evaluate
from cvdsfm_ros.core.poses_io import PoseEstimate
from cvdsfm_ros.core.report import MethodRow, comparison_dict, render_html, render_markdown
from cvdsfm_ros.core.types import Intrinsics

CFG = ColmapConfig(num_threads=2, seed=0)


@pytest.fixture(scope='module')
def world(tmp_path_factory) -> Path:
    """Generate a tiny synthetic world once for this module: 20 images, 2 vehicles."""
    from cvdsfm_ros.core.synth.config import PRESETS
    from cvdsfm_ros.core.synth.writer import generate
    root = tmp_path_factory.mktemp('baselines') / 'w'
    generate(root, PRESETS['tiny'], seed=1, preset='tiny', bags=False, progress=False)
    return root


@pytest.fixture(scope='module')
def dataset(world):
    """Load the tiny world with its own (noisy) GPS."""
    return load_dataset(world)


def _frames(ds):
    return sorted(ds.frames, key=lambda f: f.stamp_ns)


def _check_eval(result, ds) -> dict:
    d = evaluate(result.estimates, ds, reprojection_px=result.reprojection_px).to_dict()
    for key in ('aerial', 'ground', 'total'):
        c = d['coverage'][key]
        assert c is None or 0.0 <= c <= 1.0
    assert d['estimated'] == len(result.estimates) <= len(ds.frames)
    if len(result.estimates) >= 3:
        assert math.isfinite(d['aligned_error_m']['mean'])
        assert d['aligned_error_m']['min'] <= d['aligned_error_m']['max']
    return d


def test_camera_groups_and_priors(dataset):
    """One PINHOLE camera per vehicle with known intrinsics; GPS priors carry the sigmas."""
    frames = _frames(dataset)
    groups = camera_groups(frames)
    assert set(groups) == {f.vehicle for f in frames}
    for vehicle, (model, params) in groups.items():
        k = next(f.intrinsics for f in frames if f.vehicle == vehicle)
        assert model == 'PINHOLE'
        np.testing.assert_allclose(params, [k.fx_px, k.fy_px, k.cx_px, k.cy_px])
    mixed = [dataclasses.replace(frames[0], vehicle='v'),
             dataclasses.replace(frames[1], vehicle='v', intrinsics=Intrinsics(
                 10, 10, 5.0, 5.0, 4.5, 4.5))]
    assert camera_groups(mixed)['v'] == ('SIMPLE_RADIAL', None)
    f = dataclasses.replace(frames[0], gps_enu_m=np.array([1.0, 2.0, 3.0]),
                            gps_sigma_m=np.array([2.0, 4.0]))
    pos, cov = gps_prior_of(f, CFG)
    np.testing.assert_allclose(pos, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(np.diag(cov), [4.0, 4.0, 16.0])
    assert gps_prior_of(dataclasses.replace(f, gps_enu_m=None), CFG) is None
    assert colmap_name(dataset, frames[0]) == dataset.image_path(frames[0]).name


@pytest.mark.slow
def test_colmap_baseline_runs_and_evaluates(dataset, tmp_path):
    """Plain COLMAP: estimates in its own frame, evaluated after Sim(3) alignment."""
    res = run_colmap(dataset, _frames(dataset), tmp_path / 'colmap', use_gps_priors=False,
                     config=CFG)
    assert res.method == 'colmap' and not res.georeferenced and res.priors_written == 0
    assert res.runtime_s > 0.0
    assert res.registered_all_models >= len(res.estimates)
    names = {f.name for f in dataset.frames}
    assert all(e.name in names and e.mode == 'registered' for e in res.estimates)
    if res.estimates:
        assert res.reprojection_px is not None and 0.0 < res.reprojection_px < 4.0
    _check_eval(res, dataset)


@pytest.mark.slow
def test_colmap_gps_writes_priors_and_is_georeferenced(dataset, tmp_path):
    """The GPS-prior variant writes one ENU prior per image and maps in the ENU frame."""
    from cvdsfm_ros.core.adapters.pycolmap_sfm import read_position_priors
    frames = _frames(dataset)
    with_gps = [f for f in frames if f.gps_enu_m is not None]
    assert with_gps, 'the tiny world should carry GPS'
    res = run_colmap(dataset, frames, tmp_path / 'gps', use_gps_priors=True, config=CFG)
    assert res.priors_written == len(with_gps) and res.georeferenced
    priors = read_position_priors(tmp_path / 'gps' / 'database.db')
    assert len(priors) == len(with_gps)
    f = with_gps[0]
    np.testing.assert_allclose(priors[colmap_name(dataset, f)], f.gps_enu_m, atol=1e-9)
    d = _check_eval(res, dataset)
    if len(res.estimates) >= 3:  # in the map frame: within a few GPS sigmas of the truth
        assert d['absolute_horizontal_m']['median'] < 10.0


def test_colmap_rejects_no_images(dataset, tmp_path):
    """No frames is a clear error, not a COLMAP crash."""
    with pytest.raises(BaselineError, match='no images'):
        run_colmap(dataset, [], tmp_path / 'x', config=CFG)


def _row(ds, method, estimates, georef, runtime, plot=None):
    d = evaluate(estimates, ds, reprojection_px=0.5).to_dict()
    return MethodRow(method, method.upper(), d, georef, runtime, plot, [f'note {method}'])


def test_report_renders_one_row_per_method(dataset, tmp_path):
    """Markdown, JSON and HTML hold one row per method; not georeferenced -> no abs. error."""
    rng = np.random.default_rng(0)
    truth = [f for f in dataset.frames if f.gt_enu_m is not None]
    good = [PoseEstimate(f.name, f.kind, f.vehicle, f.stamp_ns,
                         f.gt_enu_m + rng.normal(0, 0.5, 3)) for f in truth]
    shifted = [dataclasses.replace(e, position_m=2.0 * f.gt_enu_m + 100.0)
               for e, f in zip(good[:5], truth)]
    png = tmp_path / 'p.png'
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    plt.figure(figsize=(1, 1))
    plt.savefig(png)
    plt.close('all')
    rows = [_row(dataset, 'ours', good, True, 1.5, png),
            _row(dataset, 'sfm', shifted, False, 2.5), _row(dataset, 'none', [], False, 0.1)]
    meta = {'title': 'T', 'dataset': dataset.name, 'images': len(dataset.frames)}
    md = render_markdown(rows, meta)
    table = [ln for ln in md.splitlines() if ln.startswith('| ')]
    assert len(table) == 1 + len(rows)
    assert 'n/g' in table[2] and 'n/g' not in table[1]
    d = json.loads(json.dumps(comparison_dict(rows, meta), allow_nan=False))
    assert [m['method'] for m in d['methods']] == ['ours', 'sfm', 'none']
    ours, sfm, none = d['methods']
    assert ours['absolute_horizontal_median_m'] < 2.0
    assert sfm['absolute_horizontal_median_m'] is None
    assert sfm['aligned_error_m']['max'] < 1e-6  # exact similarity of the truth
    assert none['coverage']['total'] == 0.0 and none['aligned_error_m']['mean'] is None
    assert ours['coverage']['total'] == pytest.approx(len(truth) / len(dataset.frames))
    page = render_html(rows, meta)
    assert page.count('<tr>') == 1 + len(rows)
    assert page.count('data:image/png;base64,') == 1 and '(no plot)' in page


def test_cli_missing_dataset_fails_with_one_line(tmp_path, capsys):
    """A missing dataset folder exits non-zero with one error line."""
    from cvdsfm_ros.cli import main
    rc = main(['compare', str(tmp_path / 'nope'), '--out', str(tmp_path / 'o')])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and 'error' in err[0]
    rc = main(['compare', str(tmp_path / 'nope'), '--out', str(tmp_path / 'o'),
               '--set', 'mapping.nope=1'])  # a bad setting is named before anything runs
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and 'nope' in err[0] and 'MapperConfig' in err[0]


@pytest.mark.slow
def test_cli_compare_end_to_end(world, tmp_path, capsys):
    """All five methods on the same images: per-method outputs and the three reports."""
    from cvdsfm_ros.cli import main
    out = tmp_path / 'cmp'
    setting = 'mapping.global_update_fraction=0.05'  # the default: only the plumbing
    rc = main(['compare', str(world), '--out', str(out), '--features', 'sift+nn',
               '--max-images', '16', '--no-progress', '--set', setting])
    assert rc == 0
    for method in ('cvdsfm', 'gps_priors', 'variant_a'):
        run = json.loads((out / method / 'report.json').read_text())['run']
        assert run['settings'] == [setting]
    assert 'no prior factors' in json.loads(
        (out / 'variant_a' / 'report.json').read_text())['run']['method']
    printed = capsys.readouterr().out
    methods = ['cvdsfm', 'gps_priors', 'variant_a', 'colmap', 'colmap_gps']
    d = json.loads((out / 'report.json').read_text())
    assert [m['method'] for m in d['methods']] == methods and d['images'] == 16
    for m in d['methods']:
        assert m['input'] == 16 and 0.0 <= m['coverage']['total'] <= 1.0
        assert m['runtime_s'] is not None and m['runtime_s'] > 0.0
        assert (out / m['method'] / 'poses.csv').is_file()
    assert d['methods'][3]['absolute_horizontal_median_m'] is None  # plain COLMAP: own frame
    html = (out / 'report.html').read_text()
    assert html.count('<tr>') == 6
    assert (out / 'report.md').read_text().count('\n| ') == 6
    assert 'COLMAP (SIFT, ratio 0.8)' in printed
