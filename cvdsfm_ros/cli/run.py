"""``cvdsfm run``: the localization pipeline offline on a dataset folder, with a report.

Writes poses (CSV, TUM), the map as a COLMAP model, and the evaluation (Markdown, JSON, plot)
into the output folder. Which GPS the run used is stated in the report: the dataset's own (a
synthetic world's noisy GPS; none for a real set), none (``--no-gps``: images and satellite
raster only, the paper's setting), a separate file (``--gps FILE``) or the ground truth with
noise (``--gps-from-truth --gps-noise SIGMA --seed N``).

The run survives its data: an image that cannot be read or processed is logged once with its
name, counted in the report, and the run goes on. Poses and progress are checkpointed
atomically as it goes (see :mod:`cvdsfm_ros.core.runstore`); Ctrl-C or SIGTERM stop it after
the current image with every output written for the images so far (exit status 130), and
``cvdsfm run --resume OUT`` continues a stopped or killed run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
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
    parser.add_argument('dataset', type=Path, nargs='?', default=None,
                        help='synthetic world or real set folder (not with --resume)')
    parser.add_argument('--out', type=Path, default=None, help='output folder')
    parser.add_argument('--resume', type=Path, default=None, metavar='OUT',
                        help='continue the stopped run in this folder, with its options')
    parser.add_argument('--dem', type=Path, default=None, metavar='TIF',
                        help='DEM/DSM GeoTIFF of terrain heights (ellipsoidal metres)')
    parser.add_argument('--checkpoint-every', type=int, default=10, metavar='N',
                        help='write poses and progress every N images (and at any stop)')
    parser.add_argument('--features', default='disk+lightglue', help='feature preset')
    parser.add_argument('--no-prior', action='store_true',
                        help='no cross-view prior (the GPS factors stay)')
    parser.add_argument('--variant-a', action='store_true',
                        help='the paper\'s Variant A: no prior factors of any kind (a local '
                        'map, Sim(3)-aligned to the priors / GPS for output)')
    add_input_arguments(parser)
    add_settings_argument(parser)
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def add_settings_argument(parser: argparse.ArgumentParser) -> None:
    """Declare ``--set``, shared with ``cvdsfm compare`` (its cvdsfm rows)."""
    parser.add_argument('--set', action='append', default=[], metavar='SECTION.FIELD=VALUE',
                        help='override a setting (repeatable); sections: '
                        + ', '.join(sorted(OVERRIDE_SECTIONS))
                        + ', e.g. mapping.global_update_fraction=0')


# the node parameters' prefixes
OVERRIDE_SECTIONS = ('mapping', 'features', 'pairs', 'crossview.aerial', 'crossview.ground')


def component_configs(items) -> dict:
    """Build the mapper, feature, pair and cross-view configs from ``--set`` items.

    Raises CliError naming a bad item.
    """
    from cvdsfm_ros.core import config as cfgmod
    from cvdsfm_ros.core.crossview.config import AerialConfig, GroundConfig
    from cvdsfm_ros.core.features import FeatureConfig
    from cvdsfm_ros.core.features.config import PairConfig
    from cvdsfm_ros.core.mapping import MapperConfig
    classes = dict(zip(OVERRIDE_SECTIONS, (MapperConfig, FeatureConfig, PairConfig,
                                           AerialConfig, GroundConfig)))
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


# options written to progress.json and restored by --resume
_RESUMED = ('dataset', 'out', 'features', 'no_prior', 'variant_a', 'no_gps', 'gps',
            'gps_from_truth', 'gps_noise', 'gps_sigma', 'seed', 'max_images', 'set', 'dem')


def method_name(args: argparse.Namespace) -> str:
    """Name the method the options give (as in the reports)."""
    if getattr(args, 'variant_a', False):
        return 'cvdsfm Variant A (paper: no prior factors, Sim(3)-aligned)'
    return 'cvdsfm' + (' (GPS priors only: no cross-view prior)' if args.no_prior else '')


def _options(args: argparse.Namespace) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v)
            for k, v in ((k, getattr(args, k, None)) for k in _RESUMED)}


def _resume_args(args: argparse.Namespace) -> tuple:
    """Options of the run in --resume's folder (CliError when it is not one)."""
    from cvdsfm_ros.core.runstore import RunStore, RunStoreError
    if args.dataset is not None:
        raise CliError('--resume takes the dataset and options from the run folder; '
                       'give no dataset')
    if getattr(args, 'set', None):
        raise CliError('--resume continues the run with its own settings; --set '
                       f'{" ".join(args.set)} would not be taken: start a new run for it')
    try:
        progress = RunStore(args.resume).read_progress()
    except RunStoreError as e:
        raise CliError(str(e)) from None
    opts = progress['options']
    for k in _RESUMED:
        v = opts.get(k)
        setattr(args, k, Path(v) if k in ('dataset', 'out', 'gps', 'dem') and v else v)
    args.out = args.resume
    return args, progress


class _Stop:
    """Turns SIGTERM into the same orderly stop as Ctrl-C (KeyboardInterrupt)."""

    def __enter__(self):
        self.previous = None
        try:
            self.previous = signal.signal(signal.SIGTERM, self._raise)
        except ValueError:  # not the main thread: signals stay as they are
            pass
        return self

    @staticmethod
    def _raise(signum, frame) -> None:
        raise KeyboardInterrupt(f'signal {signum}')

    def __exit__(self, *exc) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)


def run(args: argparse.Namespace) -> int:
    """Run the pipeline over the dataset in time order."""
    from tqdm import tqdm

    from cvdsfm_ros.core.pipeline import LocalizationPipeline, PipelineConfig
    from cvdsfm_ros.core.runstore import RunStore
    from cvdsfm_ros.core.terrain import TerrainError
    progress = None
    if getattr(args, 'resume', None) is not None:
        args, progress = _resume_args(args)
    elif args.dataset is None or args.out is None:
        raise CliError('give a dataset and --out (or --resume OUT)')
    configs = component_configs(args.set)
    if getattr(args, 'variant_a', False):
        configs['mapping'] = dataclasses.replace(configs['mapping'], use_prior_factors=False)
    ds, frames, gps_text = load_input(args)
    dem = getattr(args, 'dem', None)
    if dem is not None and not Path(dem).is_file():
        raise CliError(f'no such DEM: {dem}')
    cfg = PipelineConfig(features=args.features, use_crossview_prior=not args.no_prior,
                         use_gps=not args.no_gps, dem_path=str(dem or ''))
    raster = str(ds.ortho_path) if ds.ortho_path else None
    if raster is None and not args.no_prior:
        print('cvdsfm run: warning: the dataset has no satellite raster: no cross-view priors',
              file=sys.stderr)
    try:
        pipe = LocalizationPipeline(ds.frame, raster, cfg, feature_config=configs['features'],
                                    pair_config=configs['pairs'],
                                    mapper_config=configs['mapping'],
                                    crossview_config={'aerial': configs['crossview.aerial'],
                                                      'ground': configs['crossview.ground']})
    except TerrainError as e:
        raise CliError(str(e)) from None
    args.out.mkdir(parents=True, exist_ok=True)
    store = RunStore(args.out)
    failures = [] if progress is None else list(progress.get('failures', []))
    done = [] if progress is None else list(progress.get('done', []))
    # images that failed as a whole (not those that only lost their cross-view prior)
    failed_names = {f['image'] for f in failures if f['stage'] != 'crossview'}
    cached = 0
    every = max(1, int(getattr(args, 'checkpoint_every', 10) or 10))
    t0 = time.perf_counter()
    interrupted = None
    state = {'options': _options(args), 'images': len(frames), 'done': done,
             'failures': failures, 'finished': False}
    store.write_progress(state)
    with _Stop():
        try:
            bar = tqdm(frames, desc='cvdsfm run', unit='img', file=sys.stderr,
                       disable=args.no_progress)
            for n, f in enumerate(bar):
                if f.name in failed_names:  # failed before: fail the same way, without retry
                    continue
                front = store.load_frontend(f.name, args.features) if f.name in done else None
                cached += front is not None
                err = _process_one(pipe, ds, f, args, front)
                failures += [{'image': str(i), 'stage': s, 'error': m}
                             for i, s, m in pipe.failures]
                pipe.failures.clear()  # recorded with this image (and its checkpoint)
                if err is not None:
                    failures.append(err)
                    failed_names.add(f.name)
                else:
                    if front is None and pipe.last_frontend is not None:
                        store.save_frontend(f.name, *pipe.last_frontend)
                    if f.name not in done:
                        done.append(f.name)
                if (n + 1) % every == 0:
                    _checkpoint(pipe, frames, args.out, store, state)
            pipe.finish()
        except KeyboardInterrupt as e:
            interrupted = str(e) or 'Ctrl-C'
            print(f'cvdsfm run: interrupted ({interrupted}) after {len(done)} of {len(frames)} '
                  f'images; writing what there is (cvdsfm run --resume {args.out} continues)',
                  file=sys.stderr)
    seconds = time.perf_counter() - t0
    state['finished'] = interrupted is None
    rc = _write_outputs(pipe, ds, frames, args.out, seconds, gps_text, args,
                        failures=failures, cached=cached, interrupted=interrupted)
    store.write_progress(state)
    return 130 if interrupted else rc


def _process_one(pipe, ds, f, args, front) -> dict | None:
    """Take one image through the pipeline; return the failure record when it fails."""
    from cvdsfm_ros.core.pipeline import ImageInput
    path = ds.image_path(f)
    try:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR) if front is None else None
        if front is None and bgr is None:
            raise OSError(f'cannot read {path.name} (missing, unreadable or not an image)')
        sigma = None
        if f.gps_sigma_m is not None:
            sigma = float(np.atleast_1d(f.gps_sigma_m)[0])
        elif f.gps_enu_m is not None:
            sigma = args.gps_sigma or max(args.gps_noise, 3.0)
        image = bgr[..., ::-1].copy() if bgr is not None else None
        pipe.process(ImageInput(
            image_id=f.name, vehicle=f.vehicle, kind=f.kind, stamp_ns=f.stamp_ns,
            image=image, intrinsics=f.intrinsics, gps_enu_m=f.gps_enu_m,
            gps_sigma_m=sigma, heading_rad=f.heading_rad, heading_sigma_rad=f.heading_sigma_rad,
            altitude_agl_m=f.altitude_agl_m, altitude_takeoff_m=f.altitude_takeoff_m,
            pitch_deg=f.pitch_deg, roll_deg=f.roll_deg,
            camera_height_m=f.camera_height_m, mount_pitch_down_deg=f.mount_pitch_down_deg),
            features=None if front is None else front[0],
            estimate=None if front is None else front[1])
        return None
    except (KeyboardInterrupt, MemoryError):
        raise
    except Exception as e:  # noqa: BLE001 - one image's failure must not end the run
        stage = 'read' if isinstance(e, OSError) else 'pipeline'
        logging.getLogger('cvdsfm_ros.cli.run').warning(
            'image %s skipped (%s): %s: %s', f.name, stage, type(e).__name__, e,
            exc_info=stage != 'read')
        return {'image': f.name, 'stage': stage, 'error': f'{type(e).__name__}: {e}'}


def _estimates(pipe, frames, with_cov: bool | None = None) -> list:
    from cvdsfm_ros.core.poses_io import PoseEstimate
    by_name = {f.name: f for f in frames}
    estimates = []
    for name, p in pipe.mapper.poses(with_covariance=with_cov).items():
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
    return estimates


def _write_poses(estimates, out: Path) -> None:
    """poses.csv and poses.tum, each replaced atomically."""
    from cvdsfm_ros.core.poses_io import write_poses_csv, write_poses_tum
    from cvdsfm_ros.core.runstore import atomic_path
    for name, writer in (('poses.csv', write_poses_csv), ('poses.tum', write_poses_tum)):
        with atomic_path(out / name) as tmp:
            writer(estimates, tmp)


def _checkpoint(pipe, frames, out: Path, store, state: dict) -> None:
    """Poses so far and progress, atomically (a kill leaves the last checkpoint whole)."""
    try:
        _write_poses(_estimates(pipe, frames, with_cov=False), out)
    except Exception as e:  # noqa: BLE001 - a checkpoint must not end the run
        print(f'cvdsfm run: warning: checkpoint failed: {e}', file=sys.stderr)
    store.write_progress(state)


def _write_outputs(pipe, ds, frames, out: Path, seconds: float, gps_text: str, args,
                   failures: list = (), cached: int = 0, interrupted: str | None = None) -> int:
    from cvdsfm_ros.core.evalplot import plot_top_view
    from cvdsfm_ros.core.evaluation import evaluate
    estimates = _estimates(pipe, frames)
    _write_poses(estimates, out)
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
    meta = {'method': method_name(args),
            'features': args.features, 'settings': list(args.set), 'gps_input': gps_text,
            'images': len(frames), 'runtime_s': round(seconds, 1),
            'seconds_per_image': {k: float(np.median(v)) if v else None
                                  for k, v in pipe.timings_s.items()},
            'seconds_total': {k: round(float(np.sum(v)), 2) for k, v in pipe.timings_s.items()},
            'mapper_phases_s': {k: round(v, 2) for k, v in sorted(
                pipe.mapper.phase_totals_s.items(), key=lambda kv: -kv[1])},
            'failed_images': len({f['image'] for f in failures}), 'failures': list(failures),
            'front_end_from_cache': int(cached), 'interrupted': interrupted,
            'latency_to_first_pose': pipe.latency_summary(),
            'terrain': _terrain_text(pipe)}
    result = json.loads(report.to_json())
    result['run'] = meta
    from cvdsfm_ros.core.runstore import write_atomic
    write_atomic(out / 'report.json', json.dumps(result, indent=2))
    md = report.to_markdown()
    md += (f'\nmethod: {meta["method"]}; features: {args.features}; GPS input: {gps_text}; '
           f'runtime {seconds:.1f} s for {len(frames)} images\n')
    if args.set:
        md += f'settings: {", ".join(args.set)}\n'
    md += f'terrain heights: {meta["terrain"]}\n'
    lat = meta['latency_to_first_pose']
    if lat['posed']:
        md += (f'latency from an image\'s arrival to its first pose: median {lat["p50_s"]:.2f} s, '
               f'p95 {lat["p95_s"]:.2f} s, max {lat["max_s"]:.2f} s ({lat["posed"]} posed)\n')
    if failures:
        md += f'\n{meta["failed_images"]} image(s) with errors (the run went on):\n'
        md += ''.join(f'- {f["image"]} ({f["stage"]}): {f["error"]}\n' for f in failures)
    if cached:
        md += f'resumed: the front end of {cached} image(s) came from the run folder\'s cache\n'
    if interrupted:
        md += (f'\n**interrupted** ({interrupted}): results of the images before the stop; '
               f'`cvdsfm run --resume {out}` continues\n')
    (out / 'report.md').write_text(md)
    plot_top_view(report, ds, out / 'top_view.png', title=f'{ds.name}: {meta["method"]}')
    print(md, end='')
    print(f'outputs in {out}: poses.csv, poses.tum, model/, report.md, report.json, top_view.png')
    return 0


def _terrain_text(pipe) -> str:
    """Where the run's terrain heights came from, in words."""
    t = pipe.terrain
    parts = []
    if t.dem is not None:
        parts.append(f'DEM {t.dem.path.name}')
    if len(t):
        parts.append(f'{len(t)} samples from GPS altitudes')
    parts.append(f'default {t.default.height_m:g} m where neither')
    return ', '.join(parts)
