r"""``cvdsfm export``: a dataset folder as a world the node graph can replay.

Any dataset ``cvdsfm run`` reads (a real set, or a synthetic world) is written out as a world
folder of this project's own format, with the same GPS input ``cvdsfm run`` would use (the same
``--gps-from-truth --gps-noise --seed`` options, the same noise):

- ``world.json``: datum, orthophoto and images (absolute paths into the dataset: nothing is
  copied), the vehicles and their kinds, ``"compressed": true``;
- ``frames.csv``: every image with its stamp in the bag, intrinsics, truth, GPS, heading and
  gimbal attitude (so ``cvdsfm run`` on the exported folder sees exactly what the graph sees);
- ``bag_mcap/``: per vehicle ``/<vehicle>/image/compressed`` (the image file's own bytes: JPEG
  or PNG), ``camera_info``, ``fix`` (NavSatFix with its sigma) and ``heading`` (sensor_msgs/Imu:
  the camera's yaw with its sigma, pi where the dataset states none, and its roll and pitch
  when the dataset has a gimbal attitude; the camera is mounted on ``base_link`` without
  rotation) and ``height`` (sensor_msgs/Range: the camera's height above the ground where the
  dataset gives it, a drone's relative altitude or a ground camera's height).

Real sets often have no common clock (rendered views without a time, photos from a flight
years apart): the images are re-timed in the dataset's time order, ``--period-s`` apart from
``--start-ns`` on. A truth-based evaluation of the graph's output on the exported folder uses
those stamps (``cvdsfm eval POSES EXPORTED``).

    cvdsfm export DATA/brighton_multialt_dev --out /tmp/dev_world --gps-from-truth \\
        --gps-noise 3 --seed 0
    cvdsfm launch --params <graph params> & cvdsfm play /tmp/dev_world/bag_mcap
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from cvdsfm_ros.cli import CliError

START_NS = 1_700_000_000_000_000_000
TILT_SIGMA_DEG = 0.5  # a gimbal's attitude, as the IMU topic states it
# A heading without a stated sigma (the offline run takes it as a direction to search, with no
# yaw prior): the IMU topic needs a variance, pi says "no yaw information" to the priors.
UNKNOWN_YAW_SIGMA_RAD = float(np.pi)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm export``."""
    from cvdsfm_ros.cli.run import add_input_arguments
    parser.add_argument('dataset', type=Path, help='synthetic world or real set folder')
    parser.add_argument('--out', type=Path, required=True, help='world folder to write (new)')
    add_input_arguments(parser)
    parser.add_argument('--period-s', type=float, default=1.0,
                        help='time between two images in the bag (default 1 s)')
    parser.add_argument('--start-ns', type=int, default=START_NS,
                        help='stamp of the first image')


def run(args: argparse.Namespace) -> int:
    """Write the world folder; exit 2 naming the problem when the input or output is bad."""
    from cvdsfm_ros.cli.run import load_input
    from cvdsfm_ros.core.dataset_io import write_frames_csv
    from cvdsfm_ros.core.synth.bagwriter import BagWriter
    if not args.period_s > 0:
        raise CliError(f'--period-s must be positive, got {args.period_s}')
    if args.out.exists() and any(args.out.iterdir()):
        raise CliError(f'{args.out} exists and is not empty: give a new folder')
    ds, frames, gps_text = load_input(args)
    if not frames:
        raise CliError(f'{args.dataset}: no images')
    frames = [dataclasses.replace(f, stamp_ns=args.start_ns + int(round(i * args.period_s * 1e9)))
              for i, f in enumerate(frames)]
    missing = [f.name for f in frames if not ds.image_path(f).is_file()]
    if missing:
        raise CliError(f'{len(missing)} image files missing, e.g. '
                       f'{ds.image_path(frames[0]).parent / missing[0]}')
    args.out.mkdir(parents=True, exist_ok=True)
    out = dataclasses.replace(ds, frames=frames)
    write_frames_csv(out, args.out / 'frames.csv')
    vehicles = {}
    for f in frames:
        vehicles.setdefault(f.vehicle, {'kind': f.kind, 'num_frames': 0,
                                        'camera_mount_rpy_deg': [0.0, 0.0, 0.0]})
        vehicles[f.vehicle]['num_frames'] += 1
    images_dir = ds.image_path(frames[0]).parent.resolve()
    doc = {'name': f'{ds.name}_export', 'datum': dataclasses.asdict(ds.datum),
           'satellite': str(ds.ortho_path.resolve()) if ds.ortho_path else 'satellite.tif',
           'images_dir': str(images_dir), 'vehicles': vehicles, 'compressed': True,
           'bags': {'mcap': 'bag_mcap'}, 'source': {'dataset': str(args.dataset),
                                                    'gps': gps_text,
                                                    'period_s': args.period_s}}
    (args.out / 'world.json').write_text(json.dumps(doc, indent=1))
    lf = ds.frame
    with BagWriter(args.out / 'bag_mcap', 'mcap', compressed=True) as bag:
        for f in frames:
            path = ds.image_path(f)
            data = path.read_bytes()
            shape = np.empty((f.intrinsics.height_px, f.intrinsics.width_px, 0)) \
                if f.intrinsics else np.empty((0, 0, 0))
            lla = None
            if f.gps_enu_m is not None:
                lla = tuple(float(v) for v in lf.enu_to_lla(*np.asarray(f.gps_enu_m, float)))
            sig = np.ravel(f.gps_sigma_m) if f.gps_sigma_m is not None else \
                np.full(3, args.gps_sigma or max(args.gps_noise, 3.0))
            tilt = None
            if f.pitch_deg is not None:  # the camera_link's roll and pitch (mount: none)
                tilt = (np.radians(f.roll_deg or 0.0), -np.radians(f.pitch_deg))
            bag.write_frame(f.vehicle, f.stamp_ns, f.intrinsics, shape, data, lla,
                            float(sig[0]), float(sig[-1]), f.heading_rad,
                            f.heading_sigma_rad or UNKNOWN_YAW_SIGMA_RAD,
                            image_format='jpeg' if path.suffix.lower() in ('.jpg', '.jpeg')
                            else 'png', tilt_rad=tilt,
                            tilt_sigma_rad=np.radians(TILT_SIGMA_DEG),
                            height_m=f.altitude_agl_m if f.kind == 'aerial'
                            else f.camera_height_m)
    print(f'{len(frames)} images of {len(vehicles)} vehicles ({", ".join(vehicles)}), '
          f'{args.period_s:g} s apart, GPS: {gps_text}; world in {args.out}')
    return 0
