"""``cvdsfm eval ESTIMATE GROUND_TRUTH``: score estimated poses with the paper's metrics.

ESTIMATE is a poses.csv, a .tum trajectory, a COLMAP model folder, an MCAP / rosbag2
recording of the pose topic or a run output folder; GROUND_TRUTH is a dataset folder
(synthetic world or real set). Prints a markdown table (default) or one JSON object.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from cvdsfm_ros.cli import CliError

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cvdsfm eval``."""
    parser.add_argument('estimate', type=Path,
                        help='poses.csv, poses.tum, COLMAP model folder, .mcap / rosbag2 '
                             'recording or run output folder')
    parser.add_argument('ground_truth', type=Path, help='dataset folder')
    parser.add_argument('--plot', type=Path, default=None, metavar='FILE',
                        help='write a top-view PNG of truth vs estimates')
    parser.add_argument('--format', choices=('markdown', 'json'), default='markdown',
                        help='output format (default markdown)')
    parser.add_argument('--reprojection-px', type=float, default=None, metavar='X',
                        help='mean reprojection error to report (px); read from a COLMAP '
                             'model when not given')
    parser.add_argument('--images', action='store_true',
                        help='include per-image errors in the JSON output')


def run(args: argparse.Namespace) -> int:
    """Load, evaluate, print; errors become one-line CliErrors."""
    from cvdsfm_ros.core.dataset_io import DatasetError, load_dataset
    from cvdsfm_ros.core.evaluation import evaluate
    from cvdsfm_ros.core.poses_io import (PosesError, colmap_mean_reprojection_px,
                                          colmap_model_in, read_estimates)

    try:
        dataset = load_dataset(args.ground_truth)
    except (DatasetError, ValueError, OSError) as e:
        raise CliError(f'ground truth: {e}') from None
    try:
        estimates = read_estimates(args.estimate)
    except (PosesError, OSError, UnicodeDecodeError) as e:
        raise CliError(f'estimate: {e}') from None
    reproj = args.reprojection_px
    if reproj is None:
        model = colmap_model_in(args.estimate)
        if model is not None:
            reproj = colmap_mean_reprojection_px(model)
    report = evaluate(estimates, dataset, reprojection_px=reproj)
    if args.plot is not None:
        from cvdsfm_ros.core.evalplot import plot_top_view
        try:
            plot_top_view(report, dataset, args.plot)
        except (OSError, ValueError) as e:
            raise CliError(f'plot {args.plot}: {e}') from None
        logger.info('wrote %s', args.plot)
    if args.format == 'json':
        print(report.to_json(include_images=args.images))
    else:
        print(report.to_markdown(), end='')
    return 0
