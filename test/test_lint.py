"""Lint as ROS's ament_lint does: flake8 at 99 columns with pep257 docstrings."""

import subprocess
import sys

from conftest import REPO


def test_flake8_clean():
    """Every Python file of the package, tests, benchmarks and launch files passes flake8."""
    targets = [p for p in ('cvdsfm_ros', 'test', 'bench', 'launch', 'setup.py')
               if (REPO / p).exists()]
    proc = subprocess.run([sys.executable, '-m', 'flake8', *targets], cwd=REPO,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
