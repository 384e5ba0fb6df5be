"""Locate the package's shared files (config/, launch/) in a source tree or an install tree."""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = 'cvdsfm_ros'


def share_dir() -> Path:
    """Return the share directory: source tree, else the ament index, else the venv prefix."""
    source = Path(__file__).resolve().parents[1]
    if (source / 'package.xml').exists() and (source / 'config').is_dir():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(PACKAGE))
    except Exception:  # noqa: BLE001 - the index is unset for pip installs
        pass
    for prefix in (sys.prefix, os.environ.get('VIRTUAL_ENV', '')):
        candidate = Path(prefix) / 'share' / PACKAGE
        if (candidate / 'config').is_dir():
            return candidate
    raise FileNotFoundError(f'cannot find the share directory of {PACKAGE}')


def msg_dir() -> Path:
    """Return the folder of the package's .msg definitions (source tree or share/)."""
    for candidate in (share_dir() / 'msg', Path(sys.prefix) / 'share' / PACKAGE / 'msg'):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f'cannot find the msg/ folder of {PACKAGE}')


def config_file(name: str) -> Path:
    """Return the path of a file in the package's config/ directory."""
    path = share_dir() / 'config' / name
    if not path.exists():
        raise FileNotFoundError(f'{PACKAGE} has no config file {name} (looked in {path.parent})')
    return path


def ros_environment(env: dict | None = None) -> dict:
    """Return the environment for child ROS processes, with the project's Fast DDS profile."""
    out = dict(os.environ if env is None else env)
    if not out.get('FASTRTPS_DEFAULT_PROFILES_FILE'):
        out['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(config_file('fastdds.xml'))
    out.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    out.setdefault('PYTHONUNBUFFERED', '1')
    return out
