"""``cvdsfm synth OUT_DIR``: render a synthetic multi-altitude world with exact ground truth."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from cvdsfm_ros.cli import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm synth``."""
    parser.add_argument('out_dir', metavar='OUT_DIR', type=Path, help='world folder to write')
    parser.add_argument('--preset', default='default',
                        help='named configuration: tiny, default or large')
    parser.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='KEY=VALUE',
                        help='override a config field (JSON value), e.g. --set '
                             'satellite_appearance_change=0.2; repeatable')
    parser.add_argument('--ground-vehicles', type=int, default=None, metavar='N',
                        help='ground vehicles in the world (the preset has 1), each its own '
                             'namespace ground0 ... with its own start and focal')
    parser.add_argument('--drones', type=int, default=None, metavar='M',
                        help='drones in the world (the preset has 1): drone0 ...')
    parser.add_argument('--overwrite', action='store_true', help='replace a non-empty OUT_DIR')
    parser.add_argument('--no-bag', action='store_true', help='do not write rosbag2 bags')
    parser.add_argument('--compressed', action='store_true',
                        help='bag images as sensor_msgs/CompressedImage (png)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def _config(preset: str, overrides: list):
    """Return the preset's config with --set overrides applied."""
    from cvdsfm_ros.core.config import ConfigError, from_dict, to_dict
    from cvdsfm_ros.core.synth.config import PRESETS, SynthConfig

    if preset not in PRESETS:
        raise CliError(f'unknown preset {preset!r}; choose one of {", ".join(PRESETS)}')
    values = to_dict(PRESETS[preset])
    for item in overrides:
        key, sep, raw = item.partition('=')
        if not sep:
            raise CliError(f'--set {item!r}: expected KEY=VALUE')
        try:
            values[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            values[key.strip()] = raw
    try:
        return from_dict(SynthConfig, values)
    except (ConfigError, ValueError, TypeError) as e:
        raise CliError(str(e).splitlines()[0]) from None


def run(args: argparse.Namespace) -> int:
    """Generate the world and report where it went."""
    from cvdsfm_ros.core.synth.scene import SceneError
    from cvdsfm_ros.core.synth.writer import OutputExistsError, generate

    fleet = [f'{k}={v}' for k, v in (('ground_vehicles', args.ground_vehicles),
                                     ('drones', args.drones)) if v is not None]
    config = _config(args.preset, fleet + args.overrides)
    t0 = time.perf_counter()
    try:
        result = generate(args.out_dir, config, seed=args.seed, preset=args.preset,
                          bags=not args.no_bag, compressed=args.compressed,
                          overwrite=args.overwrite, progress=not args.no_progress)
    except (OutputExistsError, SceneError) as e:
        raise CliError(str(e)) from None
    except OSError as e:
        raise CliError(f'cannot write {args.out_dir}: {e}') from None
    out = result.out_dir
    print(f'world       {out / "world.json"}  ({config.name}, seed {args.seed})')
    print(f'images      {out / "images"}  ({result.num_frames} frames)')
    print(f'frames      {out / "frames.csv"}')
    print(f'satellite   {out / "satellite.tif"}  ({config.satellite_m_per_px} m/px)')
    for bag in result.bags:
        print(f'bag         {bag}')
    sec = result.seconds
    print(f'time        {time.perf_counter() - t0:.1f} s (render {sec.get("render", 0):.1f} s, '
          f'satellite {sec.get("satellite", 0):.1f} s)')
    return 0
