"""Save / load a map: a COLMAP model (pycolmap) plus what rebuilds the iSAM2 graph.

Layout of the directory::

    colmap/          cameras.bin, images.bin, points3D.bin (registered images, landmarks)
    mapper.json      images, priors, image states, cameras, landmark tables, factor specs,
                     pending priors and matches (of images not received yet), counters
    arrays.npz       keypoints, matches, pending matches, variable values (poses 4x4,
                     landmarks xyz)
    extra.json       the caller's own state (optional; the mapper node: pending GPS priors)

A save is atomic: everything is written to the hidden sibling ``.<name>.tmp`` and flushed to
disk, then that folder takes the place of the old one in one step (an exchange of the two
names where the system has one, else two renames; a load finds a map left between those two
under ``.<name>.old``). The folder under the final name is always a whole map, the old one
until the new one is complete.
"""

from __future__ import annotations

import ctypes
import errno
import json
import logging
import os
import shutil
import time
import zipfile
import zlib
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import gtsam
import numpy as np

from cvdsfm_ros.core import config as cfgmod
from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.adapters import pycolmap_adapter as pc
from cvdsfm_ros.core.mapping.config import MapperConfig
from cvdsfm_ros.core.mapping.graph import FactorSpec
from cvdsfm_ros.core.types import Intrinsics

LOG = logging.getLogger(__name__)

FORMAT = 1
META, ARRAYS, EXTRA = 'mapper.json', 'arrays.npz', 'extra.json'


class MapFormatError(ValueError):
    """A saved map is missing files, unreadable or has an unknown format (names the file)."""


def prior_to_json(p) -> Optional[dict]:
    """Return the JSON form of a PriorObservation (None stays None)."""
    if p is None:
        return None
    return {'x': p.x_m, 'y': p.y_m, 'yaw': p.yaw_rad, 'cov': np.asarray(p.covariance).tolist(),
            'confidence': p.confidence,
            'gps': None if p.gps_enu_m is None else np.asarray(p.gps_enu_m, float).tolist(),
            'gps_sigma': None if p.gps_sigma_m is None else
            np.atleast_1d(np.asarray(p.gps_sigma_m, float)).tolist()}


def prior_from_json(image_id, d: Optional[dict]):
    """Inverse of :func:`prior_to_json`."""
    from cvdsfm_ros.core.mapping.incremental import PriorObservation
    if d is None:
        return None
    return PriorObservation(image_id, d['x'], d['y'], d['yaw'], np.array(d['cov'], float),
                            d['confidence'],
                            None if d['gps'] is None else np.array(d['gps'], float),
                            None if d['gps_sigma'] is None else np.array(d['gps_sigma'], float))


def save(m, directory, extra: Optional[Mapping[str, Any]] = None) -> None:
    """Write mapper ``m`` to ``directory`` atomically; ``extra`` (JSON-able) goes to extra.json.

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
        _write(m, tmp, extra)
        _fsync_tree(tmp)
        _replace(tmp, d)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _sibling(d: Path, what: str) -> Path:
    return d.parent / f'.{d.name}.{what}'


def _write(m, d: Path, extra: Optional[Mapping[str, Any]]) -> None:
    arrays = {}
    images = []
    for img in m.by_idx:
        o = img.obs
        arrays[f'kp_{img.idx}'] = o.keypoints
        intr = o.intrinsics
        images.append({'id': o.image_id, 'vehicle': o.vehicle, 'kind': o.kind,
                       'stamp_ns': int(o.stamp_ns), 'width': o.width_px, 'height': o.height_px,
                       'altitude_agl_m': None if o.altitude_agl_m is None
                       else float(o.altitude_agl_m),
                       'pitch_down_deg': None if o.pitch_down_deg is None
                       else float(o.pitch_down_deg),
                       'intrinsics': None if intr is None else
                       [intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px],
                       'prior': prior_to_json(img.prior), 'state': img.state,
                       'slot': img.slot, 'n_map_matches': img.n_map_matches,
                       'steps_waited': img.steps_waited, 'prior_outlier': img.prior_outlier,
                       'anchor': img.anchor,
                       'T_rel': None if img.T_rel is None else np.asarray(img.T_rel).tolist(),
                       'cov_rel': None if img.cov_rel is None
                       else np.asarray(img.cov_rel).tolist(),
                       'T_fixed': None if img.T_fixed is None
                       else np.asarray(img.T_fixed).tolist(),
                       'cov_fixed': None if img.cov_fixed is None
                       else np.asarray(img.cov_fixed).tolist()})
    for idx in m._loc_data:  # the kept keypoint -> landmark tables of localized images
        t = m.tracks.feat_lm[idx]
        kp = np.flatnonzero(t >= 0)
        arrays[f'loc_{idx}'] = np.column_stack([kp, t[kp]]).astype(np.int64)
    pairs = sorted(m.tracks.pairs)
    for n, (a, b) in enumerate(pairs):
        arrays[f'm_{n}'] = m.tracks.pairs[(a, b)]
    pending = []
    for n, (a, b, idx) in enumerate(m.pending_matches):
        arrays[f'pm_{n}'] = np.asarray(idx, np.int64).reshape(-1, 2)
        pending.append([a, b])
    keys, poses, pkeys, points = [], [], [], []
    est = m.graph.estimate
    for k in est.keys():
        if ga.is_pose_key(k):
            keys.append(k)
            poses.append(ga.matrix(est.atPose3(k)))
        else:
            pkeys.append(k)
            points.append(np.asarray(est.atPoint3(k)))
    arrays['pose_keys'] = np.array(keys, dtype=np.uint64)
    arrays['poses'] = np.array(poses).reshape(-1, 4, 4)
    arrays['point_keys'] = np.array(pkeys, dtype=np.uint64)
    arrays['points'] = np.array(points).reshape(-1, 3)
    with open(d / ARRAYS, 'wb') as f:
        np.savez_compressed(f, **arrays)
    meta = {'format': FORMAT, 'config': cfgmod.to_dict(m.cfg), 'images': images,
            'pairs': [[a, b] for a, b in pairs], 'initialized': m.initialized,
            'alignment': None if m.alignment is None else
            [m.alignment[0], m.alignment[1].tolist(), m.alignment[2].tolist()],
            'next_slot': m.next_slot, 'next_lm': m.next_lm, 'num_rejected': m.num_rejected,
            'num_registrations': m.num_registrations,
            'localized_tables': list(m._loc_data), 'prior_only_kept': list(m._prior_only_data),
            'num_pieces': m.num_pieces, 'num_merged': m.num_merged,
            'init_tried': [[a, b, n] for (a, b), n in m._init_tried.items()],
            'focal_next': dict(m._focal_next),
            'landmarks': {str(lm): {str(i): kp for i, kp in obs.items()}
                          for lm, obs in m._lm_table.items()},
            'specs': [[i, s.to_json()] for i, s in sorted(m.graph.specs.items())],
            'pending_priors': [[k, prior_to_json(p)] for k, p in m.pending_priors.items()],
            'pending_matches': pending,
            'cameras': {v: {'K': np.asarray(K).tolist(), 'calibrated': m.calibrated[v]}
                        for v, (_, K, _, _) in m.cameras.items()}}
    (d / META).write_text(json.dumps(meta))
    if extra is not None:
        (d / EXTRA).write_text(json.dumps(dict(extra)))
    _write_colmap(m, d / 'colmap')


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


def _write_colmap(m, path: Path) -> None:
    cams = [(cid, K, w, h) for cid, K, w, h in m.cameras.values()]
    images, points = [], []
    poses = m.poses(with_covariance=False)
    for img in m.by_idx:
        r = poses.get(img.obs.image_id)
        if r is None or r.mode != 'registered':
            continue
        images.append((img.idx + 1, str(img.obs.image_id), img.cam_id,
                       np.linalg.inv(r.T_map_cam), img.obs.keypoints))
    reg = {i for i, *_ in images}
    X = m.landmarks()
    for (lm, obs), xyz in zip(m._lm_table.items(), X):
        track = [(i + 1, kp) for i, kp in obs.items() if i + 1 in reg]
        if len(track) >= 2:
            points.append((xyz, track))
    pc.write_model(path, cams, images, points)


class _Arrays:
    """The arrays of arrays.npz; a missing one raises MapFormatError naming the file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            with np.load(path, allow_pickle=False) as z:
                self.data = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise MapFormatError(f'{path}: unreadable ({type(e).__name__}: {e})') from None

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.data:
            raise MapFormatError(f'{self.path}: array {key!r} missing')
        return self.data[key]


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise MapFormatError(f'{path} is missing') from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise MapFormatError(f'{path}: unreadable ({type(e).__name__}: {e})') from None


def _recover(d: Path) -> None:
    """Put back a map that a save cut off between its two renames left under .<name>.old."""
    old = _sibling(d, 'old')
    if not d.exists() and holds_map(old):
        LOG.warning('%s is missing; restoring the map an interrupted save left in %s', d, old)
        os.replace(old, d)


def load_extra(directory) -> Dict[str, Any]:
    """Return what :func:`save` got as ``extra`` ({} when it got none)."""
    path = Path(directory) / EXTRA
    if not path.exists():
        return {}
    out = _read_json(path)
    if not isinstance(out, dict):
        raise MapFormatError(f'{path}: not a JSON object')
    return out


def load(directory, config: Optional[MapperConfig] = None):
    """Read a map written by :func:`save`; returns a Mapper ready to continue.

    Raises MapFormatError, naming the file, for a missing, unreadable or inconsistent one.
    """
    d = Path(directory)
    _recover(d)
    if not d.is_dir():
        raise MapFormatError(f'{d}: no such map folder')
    meta_path = d / META
    meta = _read_json(meta_path)
    if not isinstance(meta, dict) or meta.get('format') != FORMAT:
        got = meta.get('format') if isinstance(meta, dict) else None
        raise MapFormatError(f'{meta_path}: unknown map format {got!r}')
    if not (d / ARRAYS).is_file():
        raise MapFormatError(f'{d / ARRAYS} is missing')
    arr = _Arrays(d / ARRAYS)
    try:
        return _build(meta, arr, config)
    except (KeyError, IndexError, TypeError, ValueError, AttributeError) as e:
        if isinstance(e, MapFormatError):
            raise
        raise MapFormatError(f'{meta_path}: bad or inconsistent with {ARRAYS} '
                             f'({type(e).__name__}: {e})') from None


def _build(meta: dict, arr: _Arrays, config: Optional[MapperConfig]):
    from cvdsfm_ros.core.mapping.incremental import ImageObservation, Mapper, _Img
    cfg = config or cfgmod.from_dict(MapperConfig, meta['config'])
    m = Mapper(cfg)
    for n, im in enumerate(meta['images']):
        intr = None
        if im['intrinsics'] is not None:
            fx, fy, cx, cy = im['intrinsics']
            intr = Intrinsics(im['width'], im['height'], fx, fy, cx, cy)
        o = ImageObservation(im['id'], im['vehicle'], im['kind'], im['stamp_ns'], intr,
                             im['width'], im['height'], arr[f'kp_{n}'],
                             im.get('altitude_agl_m'),  # absent in older maps
                             im.get('pitch_down_deg'))
        cam_id = m._camera_for(o)
        img = _Img(n, o, cam_id, prior_from_json(im['id'], im['prior']), im['state'],
                   im['slot'], im['n_map_matches'], im['steps_waited'])
        img.prior_outlier = bool(im.get('prior_outlier', False))  # absent in older maps
        img.anchor = im.get('anchor')
        img.T_rel = None if im.get('T_rel') is None else np.array(im['T_rel'], float)
        img.cov_rel = None if im.get('cov_rel') is None else np.array(im['cov_rel'], float)
        img.T_fixed = None if im.get('T_fixed') is None else np.array(im['T_fixed'], float)
        img.cov_fixed = None if im.get('cov_fixed') is None \
            else np.array(im['cov_fixed'], float)
        m._terrain_sample(img)
        m.images[o.image_id] = img
        m.by_idx.append(img)
        m.tracks.add_image(n, len(o.keypoints))
    for v, cam in meta.get('cameras', {}).items():  # refined / adopted calibrations
        if v in m.cameras:
            cam_id, _, w, h = m.cameras[v]
            m.cameras[v] = (cam_id, np.array(cam['K'], float), w, h)
            m.builder.set_camera(cam_id, np.array(cam['K'], float))
            m.calibrated[v] = bool(cam['calibrated'])
    m._pending_K.clear()
    for n, (a, b) in enumerate(meta['pairs']):
        m.tracks.add_matches(a, b, arr[f'm_{n}'])
    for lm, obs in meta['landmarks'].items():
        m._lm_table[int(lm)] = {}
        for i, kp in obs.items():
            m._lm_table[int(lm)][int(i)] = kp
            m.tracks.feat_lm[int(i)][kp] = int(lm)
    m.initialized = meta['initialized']
    if meta['alignment'] is not None:
        s, R, t = meta['alignment']
        m.alignment = (s, np.array(R), np.array(t))
    m.next_slot, m.next_lm = meta['next_slot'], meta['next_lm']
    m.num_rejected, m.num_registrations = meta['num_rejected'], meta['num_registrations']
    m.num_pieces = int(meta.get('num_pieces', 0))  # the rest: absent in older maps
    for idx in meta.get('localized_tables', []):
        t = np.asarray(arr[f'loc_{idx}'], np.int64).reshape(-1, 2)
        m.tracks.feat_lm[int(idx)][t[:, 0]] = t[:, 1]
        m._loc_data[int(idx)] = None
    for idx in meta.get('prior_only_kept', []):
        m._prior_only_data[int(idx)] = None
    m.num_merged = int(meta.get('num_merged', 0))
    m._init_tried = {(int(a), int(b)): int(n) for a, b, n in meta.get('init_tried', [])}
    m._focal_next = {str(v): int(n) for v, n in meta.get('focal_next', {}).items()}
    m.pending_priors = {k: prior_from_json(k, p) for k, p in meta['pending_priors']}
    m.pending_matches = [(a, b, np.asarray(arr[f'pm_{n}'], np.int64).reshape(-1, 2))
                         for n, (a, b) in enumerate(meta.get('pending_matches', []))]
    vals = gtsam.Values()
    for k, T in zip(arr['pose_keys'], arr['poses']):
        vals.insert(int(k), ga.pose3(T))
    for k, X in zip(arr['point_keys'], arr['points']):
        vals.insert(int(k), np.asarray(X, float))
    g = m.graph
    for i, js in meta['specs']:
        s = FactorSpec.from_json(js)
        g.specs[int(i)] = s
    g._next = max(g.specs, default=-1) + 1
    if g.specs:
        g.rebuild(vals)
    m._sync_with_graph()
    return m
