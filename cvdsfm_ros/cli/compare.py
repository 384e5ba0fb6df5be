"""``cvdsfm compare``: this system and the COLMAP baselines on the same images, one table.

Methods: ``cvdsfm`` (``cvdsfm run``), ``gps_priors`` (``cvdsfm run --no-prior``: no
cross-view prior, the GPS factors stay), ``variant_a`` (``cvdsfm run --variant-a``: the
paper's Variant A, no prior factors of any kind; the map is aligned to the priors / GPS for
output only), ``colmap`` (COLMAP incremental SfM, SIFT, ratio 0.8, the paper's COLMAP row) and
``colmap_gps`` (COLMAP with the GPS as position priors). Every
method gets the same images (time order, ``--max-images``) and the same GPS input. Writes
OUT/<method>/ (poses.csv, poses.tum, model, report.md/json, top_view.png) and OUT/report.md,
report.json, report.html; prints the Markdown table; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any, Dict, List

from cvdsfm_ros.cli import CliError

METHODS = ('cvdsfm', 'gps_priors', 'variant_a', 'colmap', 'colmap_gps')
LABELS = {'cvdsfm': 'cvdsfm (ours)',
          'gps_priors': 'cvdsfm, GPS priors only (no cross-view prior)',
          'variant_a': 'Variant A (paper): no prior factors, Sim(3)-aligned',
          'colmap': 'COLMAP (SIFT, ratio 0.8)', 'colmap_gps': 'COLMAP + GPS pose priors'}
OURS = ('cvdsfm', 'gps_priors', 'variant_a')  # rows of ``cvdsfm run``


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm compare``."""
    from cvdsfm_ros.cli.run import add_input_arguments, add_settings_argument
    parser.add_argument('dataset', type=Path, help='synthetic world or real set folder')
    parser.add_argument('--out', type=Path, required=True, help='output folder')
    parser.add_argument('--features', default='disk+lightglue',
                        help='feature preset of the cvdsfm rows')
    parser.add_argument('--methods', nargs='+', choices=METHODS, default=list(METHODS),
                        help='methods to run, in this order')
    add_input_arguments(parser)
    add_settings_argument(parser)
    parser.add_argument('--threads', type=int, default=2, help='COLMAP CPU threads')
    parser.add_argument('--no-progress', action='store_true', help='no progress bars')


def _say(text: str) -> None:
    print(f'cvdsfm compare: {text}', file=sys.stderr, flush=True)


def _run_cvdsfm(method: str, args: argparse.Namespace, ds, out: Path):
    """Run ``cvdsfm run`` into ``out``; return (estimates, reprojection px, runtime s)."""
    from cvdsfm_ros.cli import run as run_cli
    from cvdsfm_ros.core.poses_io import read_poses_csv
    ns = argparse.Namespace(
        dataset=args.dataset, out=out, features=args.features, no_prior=method == 'gps_priors',
        variant_a=method == 'variant_a',
        no_gps=args.no_gps, gps=args.gps, gps_from_truth=args.gps_from_truth,
        gps_noise=args.gps_noise, gps_sigma=args.gps_sigma, seed=args.seed,
        max_images=args.max_images, set=args.set, no_progress=args.no_progress)
    with contextlib.redirect_stdout(sys.stderr):  # stdout carries the comparison table only
        run_cli.run(ns)
    result = json.loads((out / 'report.json').read_text())
    estimates = read_poses_csv(out / 'poses.csv')
    georef = (not args.no_gps and any(f.gps_enu_m is not None for f in ds.frames)) or (
        method == 'cvdsfm' and ds.ortho_path is not None)
    return estimates, result.get('reprojection_px'), result['run']['runtime_s'], georef, []


def _run_colmap(method: str, args: argparse.Namespace, ds, frames, out: Path):
    """Run a COLMAP baseline into ``out``; write its poses; return like :func:`_run_cvdsfm`."""
    from cvdsfm_ros.core.baselines import ColmapConfig, run_colmap
    from cvdsfm_ros.core.poses_io import write_poses_csv, write_poses_tum
    cfg = ColmapConfig(num_threads=max(1, args.threads), seed=args.seed)
    if args.gps_sigma:
        cfg = dataclasses.replace(cfg, prior_sigma_h_m=args.gps_sigma,
                                  prior_sigma_v_m=2.0 * args.gps_sigma)
    elif args.gps_noise:
        cfg = dataclasses.replace(cfg, prior_sigma_h_m=max(args.gps_noise, 0.5),
                                  prior_sigma_v_m=max(args.gps_noise, 0.5))
    res = run_colmap(ds, frames, out, use_gps_priors=method == 'colmap_gps', config=cfg,
                     progress=_say)
    write_poses_csv(res.estimates, out / 'poses.csv')
    write_poses_tum(res.estimates, out / 'poses.tum')
    notes = list(res.notes)
    if res.priors_written:
        notes.append(f'{res.priors_written} GPS position priors')
    return res.estimates, res.reprojection_px, res.runtime_s, res.georeferenced, notes


def _evaluate_row(method: str, ds, estimates, reproj, runtime, georef, notes, out: Path):
    """Evaluate one method on the images used; COLMAP rows also get their report files."""
    from cvdsfm_ros.core.evalplot import plot_top_view
    from cvdsfm_ros.core.evaluation import evaluate
    from cvdsfm_ros.core.report import MethodRow
    report = evaluate(estimates, ds, reprojection_px=reproj)
    d = report.to_dict()
    plot = out / 'top_view.png'
    if method in OURS:  # ``cvdsfm run`` wrote its own report and plot
        return MethodRow(method, LABELS[method], d, georef, runtime,
                         plot if plot.is_file() else None, notes)
    (out / 'report.json').write_text(json.dumps({**json.loads(report.to_json()), 'run': {
        'method': method, 'runtime_s': runtime, 'georeferenced': georef}}, indent=2))
    (out / 'report.md').write_text(report.to_markdown())
    try:
        plot_top_view(report, ds, plot, title=f'{ds.name}: {LABELS[method]}')
    except Exception as e:  # noqa: BLE001 - a failed plot must not lose the numbers
        _say(f'warning: plot of {method} failed: {e}')
    return MethodRow(method, LABELS[method], d, georef, runtime,
                     plot if plot.is_file() else None, notes)


def run(args: argparse.Namespace) -> int:
    """Run every requested method on the same images and write the comparison."""
    from cvdsfm_ros.cli.run import component_configs, load_input
    from cvdsfm_ros.core.baselines import BaselineError
    from cvdsfm_ros.core.report import render_markdown, write_report
    component_configs(args.set)  # a bad --set stops here, before any method runs
    ds, frames, gps_text = load_input(args)
    ds = dataclasses.replace(ds, frames=frames)  # coverage counts the images used only
    methods = list(dict.fromkeys(args.methods))
    rows: List[Any] = []
    for i, method in enumerate(methods, 1):
        out = args.out / method
        out.mkdir(parents=True, exist_ok=True)
        _say(f'[{i}/{len(methods)}] {method} on {len(frames)} images of {ds.name}')
        try:
            if method in OURS:
                got = _run_cvdsfm(method, args, ds, out)
            else:
                got = _run_colmap(method, args, ds, frames, out)
        except (BaselineError, RuntimeError, ValueError) as e:
            raise CliError(f'{method} failed: {e}') from None
        rows.append(_evaluate_row(method, ds, *got, out))
    meta: Dict[str, Any] = {
        'title': f'Comparison on {ds.name}', 'dataset': ds.name, 'images': len(frames),
        'features': args.features if set(OURS) & set(methods) else None,
        'gps_input': gps_text, 'methods_run': methods}
    paths = write_report(rows, meta, args.out)
    print(render_markdown(rows, meta), end='')
    print(f'outputs in {args.out}: ' + ', '.join(p.name for p in paths.values()) +
          ', ' + ', '.join(f'{m}/' for m in methods))
    return 0
