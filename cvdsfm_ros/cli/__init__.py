"""The ``cvdsfm`` command line: one subcommand per module of this package.

Each subcommand module defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. Modules are imported only when their subcommand runs, so
``cvdsfm --help`` stays fast and a broken optional dependency only affects its command.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import List, Optional

# subcommand -> module under cvdsfm_ros.cli
COMMANDS = {
    'demo': 'demo',
    'launch': 'launch',
    'play': 'play',
    'record': 'record',
    'synth': 'synth',
    'eval': 'evaluate',
    'match': 'match',
    'locate': 'locate',
    'run': 'run',
    'export': 'export',
    'compare': 'compare',
    'train-crossview': 'train_crossview',
}

# One-line help, kept here so that `cvdsfm --help` imports nothing heavy.
HELP = {
    'demo': 'the main job end to end on a synthetic world, through the node graph',
    'launch': 'start every node of the graph as its own process',
    'play': 'replay a rosbag2 (sqlite3 or MCAP) into live topics',
    'record': 'record topics to an MCAP bag',
    'synth': 'render a synthetic multi-altitude world with exact ground truth',
    'eval': 'score estimated poses against ground truth (paper metrics and more)',
    'match': 'extract and match features between two images',
    'locate': 'register one image against a satellite GeoTIFF',
    'run': 'run the localization pipeline offline on a dataset',
    'export': 'write a dataset as a world the node graph replays (bag, frames, GPS)',
    'compare': 'run this system and the COLMAP baselines on one dataset: paper-style tables',
    'train-crossview': 'train the learned cross-view model on synthetic worlds',
}


class CliError(Exception):
    """An error to report to the user as one line, exit status 2 by default."""

    def __init__(self, message: str, status: int = 2) -> None:
        super().__init__(message)
        self.status = status


def available_commands() -> List[str]:
    """Return the subcommands whose module is present in this installation."""
    found = []
    for name, module in COMMANDS.items():
        if importlib.util.find_spec(f'{__name__}.{module}') is not None:
            found.append(name)
    return found


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of the ``cvdsfm`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog='cvdsfm', description=__doc__.splitlines()[0])
    parser.add_argument('-v', '--verbose', action='store_true', help='debug logging')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    commands = available_commands()
    for name in commands:
        sub.add_parser(name, help=HELP[name], add_help=False)
    # Parse only up to the subcommand, then let its own parser take the rest.
    head = []
    for i, a in enumerate(argv):
        head.append(a)
        if not a.startswith('-'):
            rest = argv[i + 1:]
            break
    else:
        rest = []
    ns = parser.parse_args(head)
    if ns.command is None:
        parser.print_help()
        return 2
    logging.basicConfig(level=logging.DEBUG if ns.verbose else logging.INFO,
                        format='[%(levelname)s] [%(name)s]: %(message)s')
    module = importlib.import_module(f'{__name__}.{COMMANDS[ns.command]}')
    sub_parser = argparse.ArgumentParser(prog=f'cvdsfm {ns.command}', description=HELP[ns.command])
    module.add_arguments(sub_parser)
    args = sub_parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except CliError as e:
        print(f'cvdsfm {ns.command}: error: {e}', file=sys.stderr)
        return e.status
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':
    sys.exit(main())
