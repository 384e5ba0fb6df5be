"""Save / load a map: a COLMAP model (pycolmap) plus what rebuilds the iSAM2 graph.

Layout of the directory (written atomically, see :mod:`.map_folder`)::

    colmap/          cameras.bin, images.bin, points3D.bin (registered images, landmarks)
    mapper.json      images (records), priors, cameras, landmark tables, factor specs,
                     pending priors and matches (of images not received yet), counters
    arrays.npz       keypoints, matches, pending matches, kept tables of localized images,
                     variable values (poses 4x4, landmarks xyz)
    extra.json       the caller's own state (optional; the mapper node: pending GPS priors)

Works on :class:`~.state.MapState`; the mapper's facade builds itself around what
:func:`read` and :func:`restore` give. Maps of format 1 (a pose variable per ``slot``, which
changed when an image registered again) load: their variables are renumbered by image.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Hashable, List, Mapping, Optional, Tuple

import gtsam
import numpy as np

from cvdsfm_ros.core import config as cfgmod
from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.adapters import pycolmap_adapter as pc
from cvdsfm_ros.core.mapping import prior_factors as pf
from cvdsfm_ros.core.mapping import prior_only as po
from cvdsfm_ros.core.mapping.config import MapperConfig
from cvdsfm_ros.core.mapping.factors import FactorSpec
from cvdsfm_ros.core.mapping.map_folder import (ARRAYS, EXTRA, META, MapFormatError,  # noqa
                                                holds_map, read_json, recover, rotate,
                                                write_atomic)
from cvdsfm_ros.core.mapping.state import (PRIOR_ONLY, REGISTERED, ImageObservation,
                                           ImageRecord, ImageState, MapState, PoseResult,
                                           PriorObservation)
from cvdsfm_ros.core.types import Intrinsics

FORMAT = 2
_READS = (1, 2)

Pending = Tuple[Dict[Hashable, PriorObservation], List[Tuple[Hashable, Hashable, np.ndarray]]]


def _arr(x) -> Optional[list]:
    return None if x is None else np.asarray(x, float).tolist()


def _from(x) -> Optional[np.ndarray]:
    return None if x is None else np.array(x, float)


def prior_to_json(p: Optional[PriorObservation]) -> Optional[dict]:
    """Return the JSON form of a PriorObservation (None stays None)."""
    if p is None:
        return None
    return {'x': p.x_m, 'y': p.y_m, 'yaw': p.yaw_rad, 'cov': np.asarray(p.covariance).tolist(),
            'confidence': p.confidence, 'gps': _arr(p.gps_enu_m), 'from_gps': p.from_gps,
            'gps_sigma': None if p.gps_sigma_m is None else
            np.atleast_1d(np.asarray(p.gps_sigma_m, float)).tolist()}


def prior_from_json(image_id, d: Optional[dict]) -> Optional[PriorObservation]:
    """Inverse of :func:`prior_to_json`."""
    if d is None:
        return None
    return PriorObservation(image_id, d['x'], d['y'], d['yaw'], np.array(d['cov'], float),
                            d['confidence'], _from(d['gps']), _from(d['gps_sigma']),
                            bool(d.get('from_gps', False)))


def save(s: MapState, pending_priors, pending_matches, poses: Dict[Hashable, PoseResult],
         landmarks: np.ndarray, directory, extra: Optional[Mapping[str, Any]] = None) -> None:
    """Write a map to ``directory`` atomically; ``extra`` (JSON-able) goes to extra.json.

    ``poses`` and ``landmarks`` (geo frame) make the COLMAP model. On any error the folder
    under ``directory`` is left as it was (and the exception raised).
    """
    def write(d: Path) -> None:
        _write(s, pending_priors, pending_matches, d, extra)
        _write_colmap(s, poses, landmarks, d / 'colmap')
    write_atomic(directory, write)


def _image_json(img: ImageRecord) -> dict:
    o, intr = img.obs, img.obs.intrinsics
    return {'id': o.image_id, 'vehicle': o.vehicle, 'kind': o.kind, 'stamp_ns': int(o.stamp_ns),
            'width': o.width_px, 'height': o.height_px,
            'altitude_agl_m': None if o.altitude_agl_m is None else float(o.altitude_agl_m),
            'pitch_down_deg': None if o.pitch_down_deg is None else float(o.pitch_down_deg),
            'roll_deg': None if o.roll_deg is None else float(o.roll_deg),
            'attitude_measured': bool(o.attitude_measured),
            'altitude_takeoff_m': None if o.altitude_takeoff_m is None
            else float(o.altitude_takeoff_m),
            'intrinsics': None if intr is None else
            [intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px],
            'prior': prior_to_json(img.prior), 'state': img.state.value,
            'n_map_matches': img.n_map_matches, 'steps_waited': img.steps_waited,
            'failed_at': img.failed_at, 'failed_reg': img.failed_reg,
            'prior_outlier': img.prior_outlier, 'gps_outlier': img.gps_outlier,
            'anchor': img.anchor,
            'T_rel': _arr(img.T_rel), 'cov_rel': _arr(img.cov_rel),
            'T_fixed': _arr(img.T_fixed), 'cov_fixed': _arr(img.cov_fixed)}


def _write(s: MapState, pending_priors, pending_matches, d: Path,
           extra: Optional[Mapping[str, Any]]) -> None:
    arrays = {f'kp_{img.idx}': img.obs.keypoints for img in s.by_idx}
    for idx in s.loc_kept:  # the kept keypoint -> landmark tables of localized images
        t = s.obs.landmarks_of(idx)
        kp = np.flatnonzero(t >= 0)
        arrays[f'loc_{idx}'] = np.column_stack([kp, t[kp]]).astype(np.int64)
    pairs = sorted(s.tracks.pairs)
    for n, (a, b) in enumerate(pairs):
        arrays[f'm_{n}'] = s.tracks.pairs[(a, b)]
    pending = []
    for n, (a, b, idx) in enumerate(pending_matches):
        arrays[f'pm_{n}'] = np.asarray(idx, np.int64).reshape(-1, 2)
        pending.append([a, b])
    keys, poses, pkeys, points = [], [], [], []
    est = s.graph.estimate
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
    cams = s.cameras
    meta = {'format': FORMAT, 'config': cfgmod.to_dict(s.cfg),
            'images': [_image_json(img) for img in s.by_idx],
            'pairs': [[a, b] for a, b in pairs], 'initialized': s.initialized,
            'alignment': None if s.alignment is None else
            [s.alignment[0], s.alignment[1].tolist(), s.alignment[2].tolist()],
            'next_lm': s.obs.next_lm, 'num_rejected': s.num_rejected,
            'num_registrations': s.num_registrations, 'steps': s.steps,
            'localized_tables': list(s.loc_kept), 'prior_only_kept': list(s.prior_only_kept),
            'num_pieces': s.num_pieces, 'num_merged': s.num_merged,
            'init_tried': [[a, b, n] for (a, b), n in s.init_tried.items()],
            'focal_next': dict(cams.focal_next),
            'pending_K': {v: np.asarray(K).tolist() for v, K in cams.pending_K.items()},
            'landmarks': {str(lm): {str(i): kp for i, kp in obs.items()}
                          for lm, obs in s.obs.tracks_of.items()},
            'specs': [[i, f.to_json()] for i, f in sorted(s.graph.specs.items())],
            'next_spec': s.graph.store.next_id,
            'pending_priors': [[k, prior_to_json(p)] for k, p in pending_priors.items()],
            'pending_matches': pending,
            'cameras': {v: {'K': np.asarray(cam.K).tolist(), 'calibrated': cam.calibrated}
                        for v, cam in cams.items()}}
    (d / META).write_text(json.dumps(meta))
    if extra is not None:
        (d / EXTRA).write_text(json.dumps(dict(extra)))


def _write_colmap(s: MapState, poses: Dict[Hashable, PoseResult], X: np.ndarray,  # noqa: N803
                  path: Path) -> None:
    cams = [(c.cam_id, c.K, c.width_px, c.height_px) for c in s.cameras.values()]
    images, points = [], []
    for img in s.by_idx:
        r = poses.get(img.obs.image_id)
        if r is None or r.mode != REGISTERED:
            continue
        images.append((img.idx + 1, str(img.obs.image_id), img.cam_id,
                       np.linalg.inv(r.T_map_cam), img.obs.keypoints))
    reg = {i for i, *_ in images}
    for obs, xyz in zip(s.obs.tracks_of.values(), X):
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


def load_extra(directory) -> Dict[str, Any]:
    """Return what :func:`save` got as ``extra`` ({} when it got none)."""
    path = Path(directory) / EXTRA
    if not path.exists():
        return {}
    out = read_json(path)
    if not isinstance(out, dict):
        raise MapFormatError(f'{path}: not a JSON object')
    return out


@dataclass
class SavedMap:
    """A map as read from its folder, before it is restored into a state."""

    path: Path
    meta: dict
    arrays: _Arrays
    config: MapperConfig


def read(directory, config: Optional[MapperConfig] = None) -> SavedMap:
    """Read a map folder written by :func:`save` (``config``: instead of the saved one).

    Raises MapFormatError, naming the file, for a missing, unreadable or unknown one.
    """
    d = Path(directory)
    recover(d)
    if not d.is_dir():
        raise MapFormatError(f'{d}: no such map folder')
    meta_path = d / META
    meta = read_json(meta_path)
    if not isinstance(meta, dict) or meta.get('format') not in _READS:
        got = meta.get('format') if isinstance(meta, dict) else None
        raise MapFormatError(f'{meta_path}: unknown map format {got!r}')
    if not (d / ARRAYS).is_file():
        raise MapFormatError(f'{d / ARRAYS} is missing')
    try:
        cfg = config or cfgmod.from_dict(MapperConfig, meta['config'])
    except (KeyError, TypeError, ValueError) as e:
        raise MapFormatError(f'{meta_path}: bad config ({type(e).__name__}: {e})') from None
    return SavedMap(d, meta, _Arrays(d / ARRAYS), cfg)


def restore(s: MapState, saved: SavedMap) -> Pending:
    """Fill an empty state from a saved map; returns its pending priors and matches.

    Raises MapFormatError, naming the file, where it is inconsistent.
    """
    try:
        return _restore(s, saved.meta, saved.arrays)
    except (KeyError, IndexError, TypeError, ValueError, AttributeError) as e:
        if isinstance(e, MapFormatError):
            raise
        raise MapFormatError(f'{saved.path / META}: bad or inconsistent with {ARRAYS} '
                             f'({type(e).__name__}: {e})') from None


def _restore_image(s: MapState, n: int, im: dict, arr: _Arrays) -> ImageRecord:
    intr = None
    if im['intrinsics'] is not None:
        fx, fy, cx, cy = im['intrinsics']
        intr = Intrinsics(im['width'], im['height'], fx, fy, cx, cy)
    o = ImageObservation(im['id'], im['vehicle'], im['kind'], im['stamp_ns'], intr,
                         im['width'], im['height'], arr[f'kp_{n}'],
                         im.get('altitude_agl_m'), im.get('pitch_down_deg'),
                         im.get('roll_deg'), bool(im.get('attitude_measured', False)),
                         im.get('altitude_takeoff_m'))
    img = ImageRecord(n, o, s.cameras.for_image(o), prior_from_json(im['id'], im['prior']),
                      ImageState(im['state']), im['n_map_matches'], im['steps_waited'],
                      int(im.get('failed_at', 0)), int(im.get('failed_reg', 0)),
                      bool(im.get('prior_outlier', False)), im.get('anchor'),
                      _from(im.get('T_rel')), _from(im.get('cov_rel')),
                      _from(im.get('T_fixed')), _from(im.get('cov_fixed')),
                      bool(im.get('gps_outlier', False)))
    pf.terrain_sample(s, img)
    s.images[o.image_id] = img
    s.by_idx.append(img)
    s.tracks.add_image(n)
    s.obs.add_image(n, len(o.keypoints))
    return img


def _restore(s: MapState, meta: dict, arr: _Arrays) -> Pending:
    for n, im in enumerate(meta['images']):
        _restore_image(s, n, im, arr)
    for v, cam in meta.get('cameras', {}).items():  # refined / adopted calibrations
        if v in s.cameras:
            s.cameras.use_K(v, np.array(cam['K'], float))
            s.cameras[v].calibrated = bool(cam['calibrated'])
    s.cameras.pending_K = {v: np.array(K, float) for v, K in meta.get('pending_K', {}).items()}
    s.cameras.focal_next = {str(v): int(n) for v, n in meta.get('focal_next', {}).items()}
    for n, (a, b) in enumerate(meta['pairs']):
        s.tracks.add_matches(a, b, arr[f'm_{n}'])
    for lm, obs in meta['landmarks'].items():
        s.obs.tracks_of[int(lm)] = {}
        for i, kp in obs.items():
            s.obs.observe(int(lm), int(i), kp)
    s.obs.next_lm = int(meta['next_lm'])
    s.initialized = meta['initialized']
    if meta['alignment'] is not None:
        scale, R, t = meta['alignment']  # noqa: N806
        s.alignment = (scale, np.array(R), np.array(t))
    s.num_rejected, s.num_registrations = meta['num_rejected'], meta['num_registrations']
    s.num_pieces, s.num_merged = int(meta.get('num_pieces', 0)), int(meta.get('num_merged', 0))
    s.steps = int(meta.get('steps', 0))
    for idx in meta.get('localized_tables', []):
        t = np.asarray(arr[f'loc_{idx}'], np.int64).reshape(-1, 2)
        s.obs.set_lookup(int(idx), t[:, 0], t[:, 1])
        s.loc_kept[int(idx)] = None
    for idx in meta.get('prior_only_kept', []):
        s.prior_only_kept[int(idx)] = None
    s.init_tried = {(int(a), int(b)): int(n) for a, b, n in meta.get('init_tried', [])}
    pending_priors = {k: prior_from_json(k, p) for k, p in meta['pending_priors']}
    pending_matches = [(a, b, np.asarray(arr[f'pm_{n}'], np.int64).reshape(-1, 2))
                       for n, (a, b) in enumerate(meta.get('pending_matches', []))]
    # format 1: pose variables by slot; renumbered by image (prior-only ones leave the map)
    rekey = {} if meta['format'] >= 2 else _rekey_format1(s, meta)
    vals = gtsam.Values()
    for k, T in zip(arr['pose_keys'], arr['poses']):  # noqa: N806
        k = rekey.get(int(k), int(k))
        if k is not None:
            vals.insert(k, ga.pose3(T))
    for k, X in zip(arr['point_keys'], arr['points']):  # noqa: N806
        vals.insert(int(k), np.asarray(X, float))
    g = s.graph
    for i, js in meta['specs']:
        f = FactorSpec.from_json(js)
        f.keys = tuple(rekey.get(k, k) for k in f.keys)
        if None not in f.keys:
            g.store.put(int(i), f, -1)
    g.store.next_id = max(int(meta.get('next_spec', 0)), g.store.next_id)
    if g.specs:
        g.rebuild(vals)
    s.sync_with_graph()
    return pending_priors, pending_matches


def _rekey_format1(s: MapState, meta: dict) -> Dict[int, Optional[int]]:
    """Old pose key -> the image's key (None: a prior-only image's variable, now solved alone)."""
    out: Dict[int, Optional[int]] = {}
    for img, im in zip(s.by_idx, meta['images']):
        if im.get('slot') is None:
            continue
        out[ga.pose_key(im['slot'])] = img.key if img.state == REGISTERED else None
        if img.state == PRIOR_ONLY and s.geo:
            po.place(s, img)
    return out
