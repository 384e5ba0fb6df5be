"""Locate the package's shared files (config/, launch/) in a source tree or an install tree."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Optional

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


DEFAULT_MAX_MESSAGE_BYTES = 16 * 1024 * 1024  # config/fastdds.xml's maxMessageSize


def fastdds_profile(env: dict | None = None) -> Optional[Path]:
    """Return the Fast DDS profile in use: FASTRTPS_DEFAULT_PROFILES_FILE, else the package's."""
    chosen = (os.environ if env is None else env).get('FASTRTPS_DEFAULT_PROFILES_FILE')
    if chosen:
        return Path(chosen)
    try:
        return config_file('fastdds.xml')
    except FileNotFoundError:
        return None


def max_message_bytes(profile: str | os.PathLike | None = None,
                      env: dict | None = None) -> int:
    """Return the largest message (serialized bytes) the Fast DDS transports carry.

    Reads every ``maxMessageSize`` of ``profile`` (default: :func:`fastdds_profile`) and
    returns the largest (a message above all of them cannot go out); falls back to
    :data:`DEFAULT_MAX_MESSAGE_BYTES` when the file is missing, unreadable or names none.
    """
    import xml.etree.ElementTree as ET  # noqa: N817
    path = Path(profile) if profile is not None else fastdds_profile(env)
    if path is None:
        return DEFAULT_MAX_MESSAGE_BYTES
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError):
        return DEFAULT_MAX_MESSAGE_BYTES
    sizes = []
    for el in root.iter():
        if isinstance(el.tag, str) and el.tag.rsplit('}', 1)[-1] == 'maxMessageSize':
            try:
                sizes.append(int((el.text or '').strip()))
            except ValueError:
                continue
    sizes = [s for s in sizes if s > 0]
    return max(sizes) if sizes else DEFAULT_MAX_MESSAGE_BYTES


def ros_environment(env: dict | None = None) -> dict:
    """Return the environment for child ROS processes, with the project's Fast DDS profile."""
    out = dict(os.environ if env is None else env)
    if not out.get('FASTRTPS_DEFAULT_PROFILES_FILE'):
        out['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(config_file('fastdds.xml'))
    out.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    out.setdefault('PYTHONUNBUFFERED', '1')
    return out
