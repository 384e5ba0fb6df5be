"""Baselines on the same images: COLMAP incremental SfM, with and without GPS pose priors.

``colmap`` is the paper's COLMAP row: SIFT, exhaustive matching with ratio test 0.8 and
cross-check, two-view verification, incremental mapping. Its poses are in an arbitrary frame,
so only the Sim(3)-aligned error means something. ``colmap_gps`` writes each image's GPS
position (map ENU, metres) into the database as a Cartesian pose prior and maps with
``use_prior_position``: COLMAP's bundle adjustment then pulls the model into the ENU frame.
One camera per vehicle: PINHOLE with the dataset's intrinsics when every image of the vehicle
has the same ones, else SIMPLE_RADIAL with COLMAP's own guess. The poses reported are those of
the largest model (``model='largest'``) or of every model (``model='all'``, only sensible when
the models share the prior frame).
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from cvdsfm_ros.core.poses_io import PoseEstimate
from cvdsfm_ros.core.types import Dataset, Frame

LOG = logging.getLogger(__name__)


class BaselineError(RuntimeError):
    """A baseline cannot run on the given input."""


@dataclass(frozen=True)
class ColmapConfig:
    """Settings of the COLMAP baselines (defaults: the paper's COLMAP row)."""

    max_ratio: float = field(default=0.8, metadata={
        'help': 'SIFT ratio test threshold', 'min': 0.1, 'max': 1.0})
    cross_check: bool = field(default=True, metadata={'help': 'mutual nearest neighbours only'})
    max_num_features: int = field(default=8192, metadata={
        'help': 'most SIFT features per image', 'min': 100})
    max_image_size_px: int = field(default=3200, metadata={
        'help': 'images are downscaled to this longest side for SIFT', 'min': 100})
    verify_max_error_px: float = field(default=4.0, metadata={
        'help': 'RANSAC threshold of the two-view verification', 'min': 0.1})
    min_num_inliers: int = field(default=15, metadata={
        'help': 'fewest verified matches of an image pair', 'min': 5})
    min_model_size: int = field(default=3, metadata={
        'help': 'smallest model COLMAP keeps (its default 10 drops small sets)', 'min': 2})
    model: str = field(default='largest', metadata={
        'help': 'poses of the largest model or of all models', 'choices': ('largest', 'all')})
    prior_sigma_h_m: float = field(default=3.0, metadata={
        'help': 'horizontal GPS sigma where the dataset gives none', 'min': 0.01})
    prior_sigma_v_m: float = field(default=5.0, metadata={
        'help': 'vertical GPS sigma where the dataset gives none', 'min': 0.01})
    georef_tolerance_sigmas: float = field(default=10.0, metadata={
        'help': 'a prior-based model whose median centre-to-prior distance exceeds this many '
                'sigmas is aligned to the priors by Sim(3) afterwards', 'min': 1.0})
    num_threads: int = field(default=2, metadata={'help': 'CPU threads', 'min': 1})
    seed: int = field(default=0, metadata={'help': 'random seed of RANSAC and the mapper'})
    quiet: bool = field(default=True, metadata={'help': 'COLMAP logs errors only'})


@dataclass
class BaselineResult:
    """What one baseline run gives back."""

    method: str
    estimates: List[PoseEstimate]
    runtime_s: float
    reprojection_px: Optional[float]
    georeferenced: bool
    num_models: int = 0
    registered_all_models: int = 0
    priors_written: int = 0
    model_dir: Optional[Path] = None
    notes: List[str] = field(default_factory=list)


def colmap_name(dataset: Dataset, frame: Frame) -> str:
    """Return the image name COLMAP uses (path relative to the images folder, '/')."""
    root = Path(dataset.images_dir or dataset.root)
    try:
        return dataset.image_path(frame).resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        raise BaselineError(f'image {dataset.image_path(frame)} is not under {root}') from None


def camera_groups(frames: Sequence[Frame]) -> Dict[str, Tuple[str, Optional[List[float]]]]:
    """Return vehicle -> (COLMAP camera model, params or None) for one camera per vehicle."""
    out: Dict[str, Tuple[str, Optional[List[float]]]] = {}
    for vehicle in sorted({f.vehicle for f in frames}):
        intr = {f.intrinsics for f in frames if f.vehicle == vehicle}
        if len(intr) == 1 and None not in intr:
            k = next(iter(intr))
            out[vehicle] = ('PINHOLE', [k.fx_px, k.fy_px, k.cx_px, k.cy_px])
        else:
            out[vehicle] = ('SIMPLE_RADIAL', None)
    return out


def gps_prior_of(frame: Frame, cfg: ColmapConfig) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """Return (position, 3x3 covariance) of a frame's GPS in map ENU, or None without GPS."""
    if frame.gps_enu_m is None or not np.all(np.isfinite(frame.gps_enu_m)):
        return None
    sh, sv = cfg.prior_sigma_h_m, cfg.prior_sigma_v_m
    if frame.gps_sigma_m is not None:
        s = np.atleast_1d(np.asarray(frame.gps_sigma_m, float))
        if s.size == 1:
            sh, sv = float(s[0]), 2.0 * float(s[0])
        elif s.size >= 2:
            sh, sv = float(s[0]), float(s[-1])
    cov = np.diag([sh * sh, sh * sh, sv * sv])
    return np.asarray(frame.gps_enu_m, float).reshape(3), cov


def run_colmap(dataset: Dataset, frames: Sequence[Frame], work_dir: Path,
               use_gps_priors: bool = False, config: ColmapConfig = ColmapConfig(),
               progress: Optional[Callable[[str], None]] = None) -> BaselineResult:
    """Run COLMAP on ``frames`` of ``dataset`` in ``work_dir`` (database + model folders)."""
    from cvdsfm_ros.core.adapters import pycolmap_sfm as sfm
    say = progress or (lambda text: LOG.info('%s', text))
    method = 'colmap_gps' if use_gps_priors else 'colmap'
    if not frames:
        raise BaselineError('no images to reconstruct')
    if config.quiet:
        sfm.quiet_logging(True)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    db = work_dir / 'database.db'
    if db.exists():
        db.unlink()
    sparse = work_dir / 'sparse'
    if sparse.exists():
        shutil.rmtree(sparse)
    image_dir = Path(dataset.images_dir or dataset.root)
    names = {f.name: colmap_name(dataset, f) for f in frames}
    notes: List[str] = []
    t0 = time.perf_counter()
    for vehicle, (model, params) in camera_groups(frames).items():
        group = [names[f.name] for f in frames if f.vehicle == vehicle]
        say(f'{method}: SIFT on {len(group)} images of {vehicle} ({model})')
        sfm.extract_sift(db, image_dir, group, model, params, config.max_num_features,
                         config.max_image_size_px, config.num_threads)
    priors: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}
    if use_gps_priors:
        for f in frames:
            p = gps_prior_of(f, config)
            if p is not None:
                priors[names[f.name]] = p
        if not priors:
            notes.append('no GPS in the input: mapped without priors, not georeferenced')
    written = 0
    if priors:
        written = sfm.write_position_priors(db, {n: p[0] for n, p in priors.items()},
                                            {n: p[1] for n, p in priors.items()})
        say(f'{method}: {written} position priors written (ENU, CARTESIAN)')
    say(f'{method}: exhaustive matching of {len(frames)} images')
    sfm.match_all_pairs(db, config.max_ratio, config.cross_check, config.verify_max_error_px,
                        config.min_num_inliers, config.num_threads, config.seed)
    say(f'{method}: incremental mapping')
    models = sfm.map_incremental(db, image_dir, sparse, bool(written), config.min_model_size,
                                 config.num_threads, config.seed)
    runtime = time.perf_counter() - t0
    georef = bool(written)
    chosen = models[:1] if config.model == 'largest' or not georef else models
    if georef and chosen:
        notes += _check_georeference(chosen, priors, config)
    estimates = _estimates(chosen, frames, names)
    reproj = _mean_reprojection(chosen)
    if len(models) > 1:
        notes.append(f'{len(models)} models; poses of '
                     f'{"the largest" if len(chosen) == 1 else "all"}')
    return BaselineResult(method, estimates, runtime, reproj, georef, len(models),
                          sum(m.num_registered for m in models), written, sparse, notes)


def _check_georeference(models: List, priors: Dict[str, Tuple[np.ndarray, np.ndarray]],
                        cfg: ColmapConfig) -> List[str]:
    """Align a model to its priors by Sim(3) if the mapper left it in another frame."""
    from cvdsfm_ros.core.evaluation import umeyama
    notes = []
    for i, m in enumerate(models):
        common = [n for n in m.centres_m if n in priors]
        if len(common) < 3:
            continue
        c = np.array([m.centres_m[n] for n in common])
        p = np.array([priors[n][0] for n in common])
        sigma = float(np.sqrt(np.median([priors[n][1][0, 0] for n in common])))
        dist = float(np.median(np.linalg.norm(c - p, axis=1)))
        if dist <= cfg.georef_tolerance_sigmas * sigma:
            continue
        sim = umeyama(c, p)
        if sim is None:
            continue
        for n in list(m.centres_m):
            m.centres_m[n] = sim.apply(m.centres_m[n][None])[0]
            m.R_world_cam[n] = sim.R @ m.R_world_cam[n]
        notes.append(f'model {i} was {dist:.1f} m from its priors: Sim(3)-aligned to them')
    return notes


def _estimates(models: List, frames: Sequence[Frame], names: Dict[str, str]
               ) -> List[PoseEstimate]:
    by_colmap = {names[f.name]: f for f in frames}
    out: Dict[str, PoseEstimate] = {}
    for m in reversed(models):  # the largest model wins where models overlap
        for cname, centre in m.centres_m.items():
            f = by_colmap.get(cname)
            if f is None:
                continue
            out[f.name] = PoseEstimate(
                name=f.name, kind=f.kind, vehicle=f.vehicle, stamp_ns=f.stamp_ns,
                position_m=np.asarray(centre, float), R_map_cam=m.R_world_cam[cname],
                mode='registered')
    order = {f.name: i for i, f in enumerate(frames)}
    return sorted(out.values(), key=lambda e: order[e.name])


def _mean_reprojection(models: List) -> Optional[float]:
    vals = [(m.mean_reprojection_px, m.num_registered) for m in models
            if m.mean_reprojection_px is not None]
    if not vals:
        return None
    return float(sum(v * n for v, n in vals) / max(sum(n for _, n in vals), 1))
