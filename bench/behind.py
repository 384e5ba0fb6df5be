"""The mapper as a live node behind its input, reproduced offline from a run folder's cache.

The live mapper node steps the mapper whenever its step thread is free; while a step runs
the next images, priors and matches queue up, and ``MapState.input_waiting`` says so (a global
update then waits for ``mapping.global_update_behind_factor`` times the usual share; with more
than ``mapping.global_update_post_updates_behind_images`` images waiting it also skips its extra
iSAM2 calls past ``mapping.global_update_post_updates_behind_max_poses`` poses). Here the
images of one batch are those said to wait.
``cvdsfm run`` steps after every image with nothing waiting. This script runs ``cvdsfm run
--resume`` on a copy of a run folder (its front end comes from the cache: features,
matches' inputs and cross-view estimates, so only the mapper runs) with the mapper stepped
after every ``--step-every`` images and input waiting meanwhile, as behind a live graph, and
prints its figures beside the run folder's own (the offline run). Deterministic, no ROS, a
few minutes on the default world: what the online bench shows through the noise of a shared
machine, this shows exactly, e.g. a parameter's effect on a mapper that falls behind.

    python bench/behind.py RUN                    # RUN: a `cvdsfm run` output folder
    python bench/behind.py RUN --step-every 8 --set mapping.global_update_behind_factor=1
    python bench/behind.py RUN --no-wait          # batches only, nothing said to wait

Prints per kind (aerial, ground, all): registered, aligned mean / RMSE, absolute horizontal
median, the share within the published 1 / 2 / 3-sigma ellipse (a calibrated 2-D Gaussian:
39 / 86 / 99%), then the map pieces started and the mapper's seconds per phase.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Dict, List

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the source tree, not an installed copy


def parse_args(argv: List[str]) -> argparse.Namespace:
    """Return the command line; ``--set`` values are checked against the configs here."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('run', type=Path, help='a `cvdsfm run` output folder (with its cache)')
    ap.add_argument('--out', type=Path, help='folder for the copy (default: a temporary one, '
                                             'removed afterwards)')
    ap.add_argument('--step-every', type=int, default=4,
                    help='images between two mapper steps (default 4)')
    ap.add_argument('--no-wait', action='store_true',
                    help='step in batches, but never say that input waits')
    ap.add_argument('--set', action='append', default=[], metavar='NAME=VALUE',
                    help='a parameter for this run (as cvdsfm run --set), repeatable')
    args = ap.parse_args(argv)
    if args.step_every < 1:
        ap.error('--step-every must be at least 1')
    from cvdsfm_ros.cli.run import component_configs
    try:
        component_configs(args.set)
    except Exception as e:  # noqa: BLE001 - any bad value is a usage error here
        ap.error(str(e))
    progress = args.run / 'progress.json'
    if not progress.is_file() or not (args.run / 'cache').is_dir():
        ap.error(f'{args.run} is not a cvdsfm run folder (no progress.json and cache/)')
    return args


def copy_run(src: Path, dst: Path, set_values: List[str]) -> None:
    """Copy a run folder's cache and progress, pointed at ``dst`` with ``set_values`` added."""
    dst.mkdir(parents=True, exist_ok=True)
    if (dst / 'cache').exists():
        shutil.rmtree(dst / 'cache')
    shutil.copytree(src / 'cache', dst / 'cache')
    state = json.loads((src / 'progress.json').read_text())
    state['options']['out'] = str(dst)
    state['options']['set'] = list(state['options'].get('set') or []) + list(set_values)
    (dst / 'progress.json').write_text(json.dumps(state))


def behind_pipeline(step_every: int, wait: bool, seen: Dict[str, object]) -> None:
    """Make LocalizationPipeline step every ``step_every`` images, input waiting meanwhile.

    ``seen`` receives the mapper's status at the end (its map pieces).
    """
    from cvdsfm_ros.core import pipeline
    cls = pipeline.LocalizationPipeline
    process, finish = cls.process, cls.finish
    count = [0]

    def behind_process(self, item, step=True, features=None, estimate=None):
        count[0] += 1
        if wait:  # the step's worth of images that arrive while it runs
            self.mapper.state.input_waiting = _always
            self.mapper.state.images_waiting = lambda: step_every
        return process(self, item, step=count[0] % step_every == 0, features=features,
                       estimate=estimate)

    def caught_up_finish(self, extra_steps=3):
        self.mapper.state.input_waiting = _never  # the input has stopped: idle steps follow
        self.mapper.state.images_waiting = _no_images
        out = finish(self, extra_steps)
        seen.update(self.mapper.status())
        return out

    cls.process, cls.finish = behind_process, caught_up_finish


def _always() -> bool:
    return True


def _never() -> bool:
    return False


def _no_images() -> int:
    return 0


def rows(report: dict) -> List[str]:
    """Table rows of a run report: per kind and all images."""
    out = []
    for kind, r in list(report.get('per_kind', {}).items()) + [('all', report)]:
        cov = r.get('sigma_coverage', {}).get('fraction', {})
        shares = ' / '.join(f'{100 * cov.get(k, float("nan")):.0f}' for k in ('1', '2', '3'))
        al, hz = r['aligned_error_m'], r['absolute_horizontal_m']
        out.append(f'{kind} | {r["registered"]} / {r["estimated"]} | {al["mean"]:.2f} / '
                   f'{al["rmse"]:.2f} | {hz["median"]:.2f} | {shares}%')
    return out


def main(argv: List[str]) -> int:
    """Run the mapper behind its input on a copy of RUN; print both runs' figures."""
    args = parse_args(argv)
    from cvdsfm_ros.cli import main as cli_main
    tmp = None
    out = args.out
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix='cvdsfm_behind_')
        out = Path(tmp.name)
    try:
        copy_run(args.run, out, args.set)
        status: Dict[str, object] = {}
        behind_pipeline(args.step_every, not args.no_wait, status)
        rc = cli_main(['run', '--resume', str(out), '--no-progress'])
        if rc != 0:
            print(f'behind: cvdsfm run --resume failed with status {rc}', file=sys.stderr)
            return rc
        report = json.loads((out / 'report.json').read_text())
        ref_path = args.run / 'report.json'
        ref = json.loads(ref_path.read_text()) if ref_path.is_file() else None
        how = f'stepped every {args.step_every} images' + (
            ', nothing said to wait' if args.no_wait else ', input waiting meanwhile')
        print(f'\n## behind its input: {args.run} ({how}; set: {", ".join(args.set) or "-"})\n')
        print('| run | kind | registered / placed | aligned mean / RMSE m | abs. horizontal '
              'median m | within 1 / 2 / 3 sigma |')
        print('|---|---|---|---|---|---|')
        for name, rep in (('behind', report), ('offline (the run folder)', ref)):
            if rep is None:
                continue
            for row in rows(rep):
                print(f'| {name} | {row} |')
        print(f'\nmap pieces started: behind {status.get("pieces")}')
        phases = report.get('run', {}).get('mapper_phases_s', {})
        ref_phases = (ref or {}).get('run', {}).get('mapper_phases_s', {})
        fmt = ', '.join(f'{k} {v:.1f}' for k, v in phases.items() if v >= 0.05)
        print(f'mapper seconds per phase: behind {fmt}')
        if ref_phases:
            fmt = ', '.join(f'{k} {v:.1f}' for k, v in ref_phases.items() if v >= 0.05)
            print(f'                          offline {fmt}')
        return 0
    finally:
        if tmp is not None:
            tmp.cleanup()


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
