"""``cvdsfm match``: extract and match features between two images, verify, optionally plot."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from cvdsfm_ros.cli import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``cvdsfm match``."""
    from cvdsfm_ros.core.features import DEFAULT_PRESET, PRESETS, FeatureConfig
    d = FeatureConfig()
    parser.add_argument('image_a', metavar='IMAGE_A', help='first image file')
    parser.add_argument('image_b', metavar='IMAGE_B', help='second image file')
    parser.add_argument('--features', default=DEFAULT_PRESET, choices=sorted(PRESETS),
                        help=f'extractor + matcher preset (default {DEFAULT_PRESET})')
    parser.add_argument('--max-keypoints', type=int, default=d.max_keypoints,
                        help=f'keypoints per image (default {d.max_keypoints})')
    parser.add_argument('--max-image-size', type=int, default=d.max_image_size_px,
                        help='longest side given to the network, px '
                             f'(default {d.max_image_size_px})')
    parser.add_argument('--model', default='auto',
                        choices=('auto', 'homography', 'essential', 'fundamental'),
                        help='verification model (default auto: fundamental without K)')
    parser.add_argument('--weights-dir', default=d.weights_dir, help='folder of the weights')
    parser.add_argument('--threads', type=int, default=d.num_threads, help='CPU threads')
    parser.add_argument('--plot', metavar='FILE', help='write a PNG with the inlier matches')
    parser.add_argument('--format', default='text', choices=('text', 'json'),
                        help='output format (default text)')


def plot_matches(img_a: np.ndarray, img_b: np.ndarray, kp_a: np.ndarray, kp_b: np.ndarray,
                 pairs: np.ndarray, path: str, title: str) -> None:
    """Draw the two images side by side with a line per match."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    h = max(img_a.shape[0], img_b.shape[0])
    canvas = np.zeros((h, img_a.shape[1] + img_b.shape[1], 3), np.uint8)
    canvas[:img_a.shape[0], :img_a.shape[1]] = img_a
    canvas[:img_b.shape[0], img_a.shape[1]:] = img_b
    fig, ax = plt.subplots(figsize=(12, 12 * h / canvas.shape[1] + 0.6))
    ax.imshow(canvas)
    off = img_a.shape[1]
    for i, j in pairs:
        ax.plot([kp_a[i, 0], kp_b[j, 0] + off], [kp_a[i, 1], kp_b[j, 1]], '-', lw=0.6,
                color='lime', alpha=0.7)
    ax.set_title(title)
    ax.axis('off')
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Run ``cvdsfm match``."""
    from cvdsfm_ros.core.features import FeatureConfig, FeatureError, get_pipeline
    from cvdsfm_ros.core.features.imageio import read_image
    images = []
    for p in (args.image_a, args.image_b):
        try:
            images.append(read_image(p))
        except FeatureError as e:
            raise CliError(str(e)) from None
    try:
        cfg = FeatureConfig(max_image_size_px=args.max_image_size,
                            max_keypoints=args.max_keypoints, weights_dir=args.weights_dir,
                            num_threads=args.threads)
        pipe = get_pipeline(args.features, cfg)
        t0 = time.perf_counter()
        fa, fb = pipe.extract(images[0]), pipe.extract(images[1])
        m = pipe.match(fa, fb)
        v = pipe.verify(fa, fb, m, model=args.model)
        seconds = time.perf_counter() - t0
    except FeatureError as e:
        raise CliError(str(e)) from None
    if args.plot:
        inl = m.indices[v.inliers]
        title = (f'{args.features}: {v.num_inliers} {v.geometry_type} inliers '
                 f'of {len(m)} matches')
        try:
            plot_matches(images[0], images[1], fa.keypoints, fb.keypoints, inl, args.plot, title)
        except OSError as e:
            raise CliError(f'cannot write plot {args.plot}: {e}') from None
    if args.format == 'json':
        print(json.dumps({'keypoints': [len(fa), len(fb)], 'matches': len(m),
                          'inliers': v.num_inliers, 'geometry': v.geometry_type,
                          'seconds': round(seconds, 3)}))
    else:
        print(f'{Path(args.image_a).name}: {len(fa)} keypoints')
        print(f'{Path(args.image_b).name}: {len(fb)} keypoints')
        print(f'tentative matches: {len(m)} ({args.features})')
        print(f'verified inliers: {v.num_inliers} ({v.geometry_type}, '
              f'best model {v.candidate_inliers})')
        print(f'time: {seconds:.2f} s')
    return 0
