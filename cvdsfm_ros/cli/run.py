"""``cvdsfm run``: the localization pipeline offline on a dataset folder, with a report.

Writes poses (CSV, TUM), the map as a COLMAP model, and the evaluation (Markdown, JSON, plot)
into the output folder. Which GPS the run used is stated in the report: the dataset's own (a
synthetic world's noisy GPS; none for a real set), none (``--no-gps``: images and satellite
raster only, the paper's setting), a separate file (``--gps FILE``) or the ground truth with
noise (``--gps-from-truth --gps-noise SIGMA --seed N``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from cvdsfm_ros.cli import CliError


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the GPS-input and image-selection options shared with ``cvdsfm compare``."""
    gps = parser.add_mutually_exclusive_group()
    gps.add_argument('--no-gps', action='store_true', help='use no GPS at all')
    gps.add_argument('--gps', type=Path, default=None, metavar='FILE',
                     help='GPS input from a CSV (image, lat, lon, alt), separate from the truth')
    gps.add_argument('--gps-from-truth', action='store_true',
                     help='use the ground truth positions as GPS input (add --gps-noise!)')
    parser.add_argument('--gps-noise', type=float, default=0.0, metavar='SIGMA_M',
                        help='perturb the GPS input by this Gaussian sigma per axis, metres')
    parser.add_argument('--gps-sigma', type=float, default=None, metavar='M',
                        help='GPS standard deviation to assume where the dataset has none')
    parser.add_argument('--seed', type=int, default=0, help='seed of the GPS perturbation')
    parser.add_argument('--max-images', type=int, default=0, help='use only the first N images')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm run``."""
    parser.add_argument('dataset', type=Path, help='synthetic world or real set folder')
    parser.add_argument('--out', type=Path, required=True, help='output folder')
    parser.add_argument('--features', default='disk+lightglue', help='feature preset')
    parser.add_argument('--no-prior', action='store_true',
                        help='no cross-view prior (the paper\'s Variant A)')
    add_input_arguments(parser)
    add_settings_argument(parser)
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def add_settings_argument(parser: argparse.ArgumentParser) -> None:
    """Declare ``--set``, shared with ``cvdsfm compare`` (its cvdsfm rows)."""
    parser.add_argument('--set', action='append', default=[], metavar='SECTION.FIELD=VALUE',
                        help='override a setting (repeatable); sections: '
                        + ', '.join(sorted(OVERRIDE_SECTIONS))
                        + ', e.g. mapping.global_update_fraction=0')


OVERRIDE_SECTIONS = ('mapping', 'features', 'pairs')  # the node parameters' prefixes


def component_configs(items) -> dict:
    """Build the mapper, feature and pair configs from ``--set`` items (CliError when bad)."""
    from cvdsfm_ros.core import config as cfgmod
    from cvdsfm_ros.core.features import FeatureConfig
    from cvdsfm_ros.core.features.config import PairConfig
    from cvdsfm_ros.core.mapping import MapperConfig
    classes = dict(zip(OVERRIDE_SECTIONS, (MapperConfig, FeatureConfig, PairConfig)))
    try:
        values = cfgmod.parse_overrides(items, classes)
        return {name: cls(**values[name]) for name, cls in classes.items()}
    except cfgmod.ConfigError as e:
        raise CliError(f'--set: {e}') from None


def _gps_source(args: argparse.Namespace):
    if args.no_gps:
        return None, 'none'
    if args.gps is not None:
        return args.gps, f'file {args.gps.name}'
    if args.gps_from_truth:
        return 'gt', 'ground truth'
    return 'dataset', 'the dataset\'s own'


def load_input(args: argparse.Namespace):
    """Load the dataset with the GPS input the options ask for.

    Return (dataset, frames in time order, cut to --max-images, a sentence naming the GPS).
    """
    from cvdsfm_ros.core.dataset_io import DatasetError, load_dataset
    gps, gps_text = _gps_source(args)
    try:
        ds = load_dataset(args.dataset, gps=gps, gps_noise_m=args.gps_noise, seed=args.seed)
    except (DatasetError, OSError) as e:
        raise CliError(str(e)) from None
    if args.gps_noise:
        gps_text += f' + {args.gps_noise:g} m noise (seed {args.seed})'
    frames = sorted(ds.frames, key=lambda f: f.stamp_ns)
    if args.max_images:
        frames = frames[:args.max_images]
    return ds, frames, gps_text


def run(args: argparse.Namespace) -> int:
    """Run the pipeline over the dataset in time order."""
    from tqdm import tqdm

    from cvdsfm_ros.core.pipeline import ImageInput, LocalizationPipeline, PipelineConfig
    configs = component_configs(args.set)
    ds, frames, gps_text = load_input(args)
    cfg = PipelineConfig(features=args.features, use_crossview_prior=not args.no_prior,
                         use_gps=not args.no_gps)
    raster = str(ds.ortho_path) if ds.ortho_path else None
    if raster is None and not args.no_prior:
        print('cvdsfm run: warning: the dataset has no satellite raster: no cross-view priors',
              file=sys.stderr)
    pipe = LocalizationPipeline(ds.frame, raster, cfg, feature_config=configs['features'],
                                pair_config=configs['pairs'], mapper_config=configs['mapping'])
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for f in tqdm(frames, desc='cvdsfm run', unit='img', file=sys.stderr,
                  disable=args.no_progress):
        bgr = cv2.imread(str(ds.image_path(f)), cv2.IMREAD_COLOR)
        if bgr is None:
            print(f'cvdsfm run: warning: cannot read {ds.image_path(f)}; skipped', file=sys.stderr)
            continue
        sigma = None
        if f.gps_sigma_m is not None:
            sigma = float(np.atleast_1d(f.gps_sigma_m)[0])
        elif f.gps_enu_m is not None:
            sigma = args.gps_sigma or max(args.gps_noise, 3.0)
        pipe.process(ImageInput(
            image_id=f.name, vehicle=f.vehicle, kind=f.kind, stamp_ns=f.stamp_ns,
            image=bgr[..., ::-1].copy(), intrinsics=f.intrinsics, gps_enu_m=f.gps_enu_m,
            gps_sigma_m=sigma, heading_rad=f.heading_rad, heading_sigma_rad=f.heading_sigma_rad,
            altitude_agl_m=f.altitude_agl_m))
    pipe.finish()
    seconds = time.perf_counter() - t0
    return _write_outputs(pipe, ds, frames, args.out, seconds, gps_text, args)


def _write_outputs(pipe, ds, frames, out: Path, seconds: float, gps_text: str, args) -> int:
    from cvdsfm_ros.core.evalplot import plot_top_view
    from cvdsfm_ros.core.evaluation import evaluate
    from cvdsfm_ros.core.poses_io import PoseEstimate, write_poses_csv, write_poses_tum
    by_name = {f.name: f for f in frames}
    estimates = []
    for name, p in pipe.mapper.poses().items():
        f = by_name.get(name)
        if f is None:
            continue
        cov = None if p.cov6 is None else np.asarray(p.cov6, float)
        estimates.append(PoseEstimate(
            name=name, kind=f.kind, vehicle=f.vehicle, stamp_ns=f.stamp_ns,
            position_m=np.asarray(p.T_map_cam, float)[:3, 3],
            R_map_cam=np.asarray(p.T_map_cam, float)[:3, :3], mode=p.mode,
            cov_xyz=None if cov is None else cov[:3, :3],
            var_yaw_rad2=None if cov is None else float(cov[5, 5])))
    write_poses_csv(estimates, out / 'poses.csv')
    write_poses_tum(estimates, out / 'poses.tum')
    try:
        pipe.mapper.save(out / 'model')
    except Exception as e:  # noqa: BLE001 - the poses are written already
        print(f'cvdsfm run: warning: saving the COLMAP model failed: {e}', file=sys.stderr)
    try:
        reproj = pipe.mapper.mean_reprojection_px()
    except Exception as e:  # noqa: BLE001 - report without it rather than lose the run
        print(f'cvdsfm run: warning: no reprojection error: {e}', file=sys.stderr)
        reproj = float('nan')
    report = evaluate(estimates, ds, reprojection_px=reproj if np.isfinite(reproj) else None)
    meta = {'method': 'cvdsfm' + (' (Variant A: no cross-view prior)' if args.no_prior else ''),
            'features': args.features, 'settings': list(args.set), 'gps_input': gps_text,
            'images': len(frames), 'runtime_s': round(seconds, 1),
            'seconds_per_image': {k: float(np.median(v)) if v else None
                                  for k, v in pipe.timings_s.items()}}
    result = json.loads(report.to_json())
    result['run'] = meta
    (out / 'report.json').write_text(json.dumps(result, indent=2))
    md = report.to_markdown()
    md += (f'\nmethod: {meta["method"]}; features: {args.features}; GPS input: {gps_text}; '
           f'runtime {seconds:.1f} s for {len(frames)} images\n')
    if args.set:
        md += f'settings: {", ".join(args.set)}\n'
    (out / 'report.md').write_text(md)
    plot_top_view(report, ds, out / 'top_view.png', title=f'{ds.name}: {meta["method"]}')
    print(md, end='')
    print(f'outputs in {out}: poses.csv, poses.tum, model/, report.md, report.json, top_view.png')
    return 0
