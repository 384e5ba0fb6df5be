"""Score the GPS-only estimate of a dataset: every image placed at its (noisy) GPS fix.

Usage: python bench/gps_only.py WORLD_DIR [--out poses.csv] [--plot FILE]
Prints the evaluation table; this is the baseline every localization result must beat.
"""

import argparse
from pathlib import Path

import numpy as np

from cvdsfm_ros.core.dataset_io import load_dataset
from cvdsfm_ros.core.evalplot import plot_top_view
from cvdsfm_ros.core.evaluation import evaluate
from cvdsfm_ros.core.poses_io import PoseEstimate, write_poses_csv


def gps_estimates(dataset) -> list:
    """Return one PoseEstimate per frame with GPS, at the GPS position, without rotation."""
    out = []
    for f in dataset.frames:
        if f.gps_enu_m is None:
            continue
        sigma = np.atleast_1d(f.gps_sigma_m if f.gps_sigma_m is not None else np.nan)
        s_h = float(sigma[0])
        s_v = float(sigma[1]) if len(sigma) > 1 else 2.0 * s_h
        out.append(PoseEstimate(name=f.name, kind=f.kind, vehicle=f.vehicle,
                                stamp_ns=f.stamp_ns, position_m=np.asarray(f.gps_enu_m, float),
                                mode='gps', cov_xyz=np.diag([s_h ** 2, s_h ** 2, s_v ** 2])))
    return out


def main() -> None:
    """Evaluate the GPS-only estimate and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('world', type=Path)
    ap.add_argument('--out', type=Path, default=None, help='also write the estimate as CSV')
    ap.add_argument('--plot', type=Path, default=None, help='top-view plot (PNG)')
    args = ap.parse_args()
    ds = load_dataset(args.world)
    est = gps_estimates(ds)
    if args.out:
        write_poses_csv(est, args.out)
    report = evaluate(est, ds)
    if args.plot:
        plot_top_view(report, ds, args.plot, title=f'{ds.name}: GPS only')
    print(report.to_markdown(), end='')


if __name__ == '__main__':
    main()
