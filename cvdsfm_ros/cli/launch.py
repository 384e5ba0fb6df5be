"""``cvdsfm launch``: start every node of the graph as its own process (no ROS launch needed)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Dict, List

from cvdsfm_ros.cli import CliError
from cvdsfm_ros.launcher import GRAPH_NODES, Launcher
from cvdsfm_ros.resources import config_file


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``cvdsfm launch``."""
    parser.add_argument('--config', type=Path, default=None,
                        help='ROS 2 parameter YAML (default: the package config/cvdsfm.yaml)')
    parser.add_argument('--nodes', nargs='+', default=list(GRAPH_NODES), choices=GRAPH_NODES,
                        metavar='NODE', help=f'nodes to start (default: {" ".join(GRAPH_NODES)})')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='NODE:PARAM=VALUE', help='override one parameter of one node')
    parser.add_argument('--duration', type=float, default=None,
                        help='stop after this many seconds (default: run until Ctrl-C)')


def parse_overrides(items: List[str]) -> Dict[str, List[str]]:
    """Turn ['mapper:save_dir=/tmp/m'] into {'mapper': ['save_dir:=/tmp/m']}."""
    out: Dict[str, List[str]] = {}
    for item in items:
        node, sep, assignment = item.partition(':')
        if not sep or '=' not in assignment or node not in GRAPH_NODES:
            raise CliError(f'--set {item!r}: expected NODE:PARAM=VALUE with NODE one of '
                           f'{", ".join(GRAPH_NODES)}')
        name, _, value = assignment.partition('=')
        out.setdefault(node, []).append(f'{name}:={value}')
    return out


def run(args: argparse.Namespace) -> int:
    """Start the graph and wait."""
    params = args.config or config_file('cvdsfm.yaml')
    if not Path(params).is_file():
        raise CliError(f'parameter file {params} does not exist')
    launcher = Launcher(args.nodes, Path(params), parse_overrides(args.overrides))
    launcher.start()
    return launcher.wait(args.duration)
