"""Save / load a map: a COLMAP model (pycolmap) plus what rebuilds the iSAM2 graph.

Layout of the directory::

    colmap/          cameras.bin, images.bin, points3D.bin (registered images, landmarks)
    mapper.json      images, priors, image states, cameras, landmark tables, factor specs
    arrays.npz       keypoints, matches, variable values (poses 4x4, landmarks xyz)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import gtsam
import numpy as np

from cvdsfm_ros.core import config as cfgmod
from cvdsfm_ros.core.adapters import gtsam_adapter as ga
from cvdsfm_ros.core.adapters import pycolmap_adapter as pc
from cvdsfm_ros.core.mapping.config import MapperConfig
from cvdsfm_ros.core.mapping.graph import FactorSpec
from cvdsfm_ros.core.types import Intrinsics

FORMAT = 1


class MapFormatError(ValueError):
    """A saved map is missing files or has an unknown format."""


def _prior_to_json(p) -> Optional[dict]:
    if p is None:
        return None
    return {'x': p.x_m, 'y': p.y_m, 'yaw': p.yaw_rad, 'cov': np.asarray(p.covariance).tolist(),
            'confidence': p.confidence,
            'gps': None if p.gps_enu_m is None else np.asarray(p.gps_enu_m, float).tolist(),
            'gps_sigma': None if p.gps_sigma_m is None else
            np.atleast_1d(np.asarray(p.gps_sigma_m, float)).tolist()}


def save(m, directory) -> None:
    """Write mapper ``m`` to ``directory`` (created)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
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
                       'intrinsics': None if intr is None else
                       [intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px],
                       'prior': _prior_to_json(img.prior), 'state': img.state,
                       'slot': img.slot, 'n_map_matches': img.n_map_matches,
                       'steps_waited': img.steps_waited, 'prior_outlier': img.prior_outlier})
    pairs = sorted(m.tracks.pairs)
    for n, (a, b) in enumerate(pairs):
        arrays[f'm_{n}'] = m.tracks.pairs[(a, b)]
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
    np.savez_compressed(d / 'arrays.npz', **arrays)
    meta = {'format': FORMAT, 'config': cfgmod.to_dict(m.cfg), 'images': images,
            'pairs': [[a, b] for a, b in pairs], 'initialized': m.initialized,
            'alignment': None if m.alignment is None else
            [m.alignment[0], m.alignment[1].tolist(), m.alignment[2].tolist()],
            'next_slot': m.next_slot, 'next_lm': m.next_lm, 'num_rejected': m.num_rejected,
            'num_registrations': m.num_registrations,
            'landmarks': {str(lm): {str(i): kp for i, kp in obs.items()}
                          for lm, obs in m._lm_table.items()},
            'specs': [[i, s.to_json()] for i, s in sorted(m.graph.specs.items())],
            'pending_priors': [[k, _prior_to_json(p)] for k, p in m.pending_priors.items()],
            'cameras': {v: {'K': np.asarray(K).tolist(), 'calibrated': m.calibrated[v]}
                        for v, (_, K, _, _) in m.cameras.items()}}
    (d / 'mapper.json').write_text(json.dumps(meta))
    _write_colmap(m, d / 'colmap')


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


def _prior_from_json(image_id, d):
    from cvdsfm_ros.core.mapping.incremental import PriorObservation
    if d is None:
        return None
    return PriorObservation(image_id, d['x'], d['y'], d['yaw'], np.array(d['cov']),
                            d['confidence'], None if d['gps'] is None else np.array(d['gps']),
                            None if d['gps_sigma'] is None else np.array(d['gps_sigma']))


def load(directory, config: Optional[MapperConfig] = None):
    """Read a map written by :func:`save`; returns a Mapper ready to continue."""
    from cvdsfm_ros.core.mapping.incremental import ImageObservation, Mapper, _Img
    d = Path(directory)
    if not (d / 'mapper.json').is_file() or not (d / 'arrays.npz').is_file():
        raise MapFormatError(f'{d} holds no saved map (mapper.json / arrays.npz missing)')
    meta = json.loads((d / 'mapper.json').read_text())
    if meta.get('format') != FORMAT:
        raise MapFormatError(f'{d}: unknown map format {meta.get("format")!r}')
    arr = np.load(d / 'arrays.npz')
    cfg = config or cfgmod.from_dict(MapperConfig, meta['config'])
    m = Mapper(cfg)
    for n, im in enumerate(meta['images']):
        intr = None
        if im['intrinsics'] is not None:
            fx, fy, cx, cy = im['intrinsics']
            intr = Intrinsics(im['width'], im['height'], fx, fy, cx, cy)
        o = ImageObservation(im['id'], im['vehicle'], im['kind'], im['stamp_ns'], intr,
                             im['width'], im['height'], arr[f'kp_{n}'],
                             im.get('altitude_agl_m'))  # absent in older maps
        cam_id = m._camera_for(o)
        img = _Img(n, o, cam_id, _prior_from_json(im['id'], im['prior']), im['state'],
                   im['slot'], im['n_map_matches'], im['steps_waited'])
        img.prior_outlier = bool(im.get('prior_outlier', False))  # absent in older maps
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
    m.pending_priors = {k: _prior_from_json(k, p) for k, p in meta['pending_priors']}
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
