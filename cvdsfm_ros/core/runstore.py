"""The run folder of ``cvdsfm run``: atomic writes, the front end's cache, progress for resume.

A run that stops for any reason (an error, Ctrl-C, SIGTERM, ``kill -9``) leaves a folder that
holds the poses of its last checkpoint (written atomically: write, then rename), a
``progress.json`` naming the options, the images done and the errors survived, and per image
the front end's results (features and cross-view estimate) in ``cache/``. ``cvdsfm run --resume
OUT`` takes the options from ``progress.json`` and goes through the images again, taking the
cached front end of those done (no extraction or cross-view estimation again) and computing
the rest.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Dict, Iterator, Optional, Tuple

import numpy as np

PROGRESS = 'progress.json'
CACHE = 'cache'
FORMAT = 1


class RunStoreError(ValueError):
    """A run folder that cannot be resumed (missing or corrupt progress file)."""


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` (synced).

    Readers see the old or the new file, never a part: whatever writes the yielded path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, 'rb+') as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write a file so that readers see the old or the new content, never a part."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)


def _safe(name: str) -> str:
    return ''.join(c if c.isalnum() or c in '-_.' else '_' for c in str(name))


class RunStore:
    """Progress and front-end cache of one run folder."""

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.cache_dir = self.out / CACHE

    # -- progress ---------------------------------------------------------------------------
    def write_progress(self, progress: Dict[str, Any]) -> None:
        """Write progress.json atomically."""
        write_atomic(self.out / PROGRESS, json.dumps(dict(progress, format=FORMAT), indent=1))

    def read_progress(self) -> Dict[str, Any]:
        """Read progress.json (RunStoreError when missing or unreadable)."""
        path = self.out / PROGRESS
        if not path.is_file():
            raise RunStoreError(f'{path} not found: not a run folder of cvdsfm run')
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise RunStoreError(f'{path} is unreadable: {e}') from None
        if not isinstance(data, dict) or data.get('format') != FORMAT or \
                not isinstance(data.get('options'), dict):
            raise RunStoreError(f'{path}: not a progress file of this version')
        return data

    # -- front-end cache --------------------------------------------------------------------
    def save_frontend(self, name: str, features: Any, estimate: Any) -> None:
        """Store one image's features and cross-view estimate (None: no estimator ran)."""
        arrays = {'keypoints': np.asarray(features.keypoints, np.float32),
                  'scores': np.asarray(features.scores, np.float32),
                  'descriptors': np.asarray(features.descriptors),
                  'image_size': np.asarray(features.image_size, np.int64)}
        meta = {'preset': features.preset, 'estimate': None}
        if estimate is not None:
            meta['estimate'] = {
                'valid': bool(estimate.valid), 'reason': str(estimate.reason),
                'x_m': float(estimate.x_m), 'y_m': float(estimate.y_m),
                'yaw_rad': float(estimate.yaw_rad),
                'covariance': np.asarray(estimate.covariance, float).tolist(),
                'confidence': float(estimate.confidence),
                'num_inliers': int(estimate.num_inliers), 'estimator': str(estimate.estimator)}
        arrays['meta'] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
        import io
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        write_atomic(self.cache_dir / f'{_safe(name)}.npz', buf.getvalue())

    def load_frontend(self, name: str, preset: str) -> Optional[Tuple[Any, Any]]:
        """Return (features, estimate or None) cached for an image, None if absent or stale."""
        from cvdsfm_ros.core.crossview import CrossViewEstimate
        from cvdsfm_ros.core.features.types import Features
        path = self.cache_dir / f'{_safe(name)}.npz'
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                meta = json.loads(bytes(z['meta']).decode())
                if meta.get('preset') != preset:
                    return None
                w, h = (int(v) for v in z['image_size'])
                feats = Features(z['keypoints'], z['scores'], z['descriptors'], (w, h), preset)
        except (OSError, ValueError, KeyError):
            return None  # a part-written or foreign file: compute again
        e = meta.get('estimate')
        est = None
        if e is not None:
            est = CrossViewEstimate(valid=e['valid'], reason=e['reason'], x_m=e['x_m'],
                                    y_m=e['y_m'], yaw_rad=e['yaw_rad'],
                                    covariance=np.asarray(e['covariance'], float),
                                    confidence=e['confidence'], num_inliers=e['num_inliers'],
                                    estimator=e['estimator'])
        return feats, est
