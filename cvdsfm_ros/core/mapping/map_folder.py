"""A map folder saved atomically: written to a hidden sibling, then put in place in one step.

Everything is written to the hidden sibling ``.<name>.tmp`` and flushed to disk, then that
folder takes the place of the old one in one step (an exchange of the two names where the
system has one, else two renames; a load finds a map left between those two under
``.<name>.old``). The folder under the final name is always a whole map, the old one until the
new one is complete.
"""

from __future__ import annotations

import ctypes
import errno
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Optional

LOG = logging.getLogger(__name__)

META, ARRAYS, EXTRA = 'mapper.json', 'arrays.npz', 'extra.json'


class MapFormatError(ValueError):
    """A saved map is missing files, unreadable or has an unknown format (names the file)."""


def write_atomic(directory, write: Callable[[Path], None]) -> None:
    """Let ``write`` fill a fresh folder, then put it in the place of ``directory`` whole.

    On any error the folder under ``directory`` is left as it was (and the exception raised).
    """
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise MapFormatError(f'{d} is a file, not a map folder')
    d.parent.mkdir(parents=True, exist_ok=True)
    tmp = _sibling(d, 'tmp')
    if tmp.exists():
        shutil.rmtree(tmp)  # left by a save that was cut off
    tmp.mkdir()
    try:
        write(tmp)
        _fsync_tree(tmp)
        _replace(tmp, d)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _sibling(d: Path, what: str) -> Path:
    return d.parent / f'.{d.name}.{what}'


def _fsync_tree(root: Path) -> None:
    """Flush every file and folder under ``root`` (itself included) to disk."""
    for dirpath, _, files in os.walk(root, topdown=False):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(Path(dirpath))


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # a system that cannot open folders (Windows)
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


_AT_FDCWD, _RENAME_EXCHANGE = -100, 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap the names of two paths in one step (Linux renameat2); False where unsupported."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    if fn(_AT_FDCWD, os.fsencode(str(a)), _AT_FDCWD, os.fsencode(str(b)),
          _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _replace(tmp: Path, d: Path) -> None:
    """Put the finished folder ``tmp`` in the place of ``d`` (whole old map or whole new)."""
    if not d.exists() or (d.is_dir() and not any(d.iterdir())):
        os.replace(tmp, d)
    elif _exchange(tmp, d):
        shutil.rmtree(tmp)  # now the old map
    else:
        old = _sibling(d, 'old')
        if old.exists():
            shutil.rmtree(old)
        os.replace(d, old)
        os.replace(tmp, d)
        shutil.rmtree(old)
    _fsync_dir(d.parent)


def holds_map(directory) -> bool:
    """Whether ``directory`` holds a saved map (its mapper.json)."""
    return (Path(directory) / META).is_file()


def rotate(directory) -> Optional[Path]:
    """Move a map saved in ``directory`` aside to ``<directory>.<UTC time>``; return that path.

    Returns None when there is nothing to move (no folder, or an empty one). Raises
    MapFormatError when ``directory`` is a file or a non-empty folder that holds no map (a
    save would replace it whole).
    """
    d = Path(directory)
    if not d.exists():
        return None
    if not d.is_dir():
        raise MapFormatError(f'{d} is a file, not a map folder')
    if not holds_map(d):
        if any(d.iterdir()):
            raise MapFormatError(f'{d} is not empty and holds no map ({META} missing): a save '
                                 'would replace it; choose another folder')
        return None
    stamp = time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())
    target = d.with_name(f'{d.name}.{stamp}')
    n = 1
    while target.exists():
        target = d.with_name(f'{d.name}.{stamp}.{n}')
        n += 1
    os.replace(d, target)
    _fsync_dir(d.parent)
    return target


def read_json(path: Path) -> Any:
    """Parse a JSON file; MapFormatError, naming it, when it is missing or unreadable."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise MapFormatError(f'{path} is missing') from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise MapFormatError(f'{path}: unreadable ({type(e).__name__}: {e})') from None


def recover(d: Path) -> None:
    """Put back a map that a save cut off between its two renames left under .<name>.old."""
    old = _sibling(d, 'old')
    if not d.exists() and holds_map(old):
        LOG.warning('%s is missing; restoring the map an interrupted save left in %s', d, old)
        os.replace(old, d)
