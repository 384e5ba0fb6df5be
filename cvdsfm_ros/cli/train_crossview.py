"""``cvdsfm train-crossview``: train the learned cross-view model on synthetic worlds."""

from __future__ import annotations

import argparse
from pathlib import Path

from cvdsfm_ros.cli import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm train-crossview``."""
    parser.add_argument('worlds', nargs='+', type=Path, metavar='WORLD_DIR',
                        help='synthetic worlds written by cvdsfm synth')
    parser.add_argument('--out', type=Path, required=True, help='checkpoint to write (.pt)')
    parser.add_argument('--epochs', type=int, default=5)
    parser.add_argument('--threads', type=int, default=2, help='torch CPU threads')


def run(args) -> int:
    """Run ``cvdsfm train-crossview``."""
    import torch

    from cvdsfm_ros.core.crossview.types import CrossViewError
    from cvdsfm_ros.core.crossview.train import train_on_worlds

    if args.epochs < 1:
        raise CliError('--epochs must be at least 1')
    for w in args.worlds:
        if not w.is_dir():
            raise CliError(f'no such world folder: {w}')
    torch.set_num_threads(max(1, args.threads))
    try:
        losses = train_on_worlds(args.worlds, args.out, epochs=args.epochs)
    except (CrossViewError, ValueError) as e:
        raise CliError(str(e)) from None
    print(f'wrote {args.out}: {len(losses)} steps, loss {losses[0]:.3f} -> {losses[-1]:.3f}')
    return 0
