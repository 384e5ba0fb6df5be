"""COLMAP's own SfM pipeline through pycolmap (4.x): database, SIFT, matching, mapping.

Used by the baselines (:mod:`cvdsfm_ros.core.baselines`). Every pycolmap call sits in one
small function here so an API change touches this file only. Results come back as plain
Python / numpy: camera centres and ``R_world_cam`` per image name, the mean reprojection
error, the number of registered images.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np
import pycolmap

LOG = logging.getLogger(__name__)


@dataclass
class ModelPoses:
    """One reconstructed model: registered images and their poses in the model's frame."""

    centres_m: Dict[str, np.ndarray] = field(default_factory=dict)  # name -> (3,)
    R_world_cam: Dict[str, np.ndarray] = field(default_factory=dict)  # noqa: N815
    mean_reprojection_px: Optional[float] = None
    num_points3d: int = 0

    @property
    def num_registered(self) -> int:
        """Number of registered images."""
        return len(self.centres_m)


def quiet_logging(quiet: bool = True) -> None:
    """Silence (or restore) COLMAP's per-image INFO log lines on stderr."""
    try:
        pycolmap.logging.minloglevel = 2 if quiet else 0
    except AttributeError:  # logging module layout differs between versions
        LOG.debug('cannot set pycolmap log level')


def extract_sift(database_path: Path, image_dir: Path, image_names: Sequence[str],
                 camera_model: str, camera_params: Optional[Sequence[float]],
                 max_num_features: int, max_image_size_px: int, num_threads: int) -> None:
    """Extract SIFT features of some images that share one camera into the database.

    ``camera_params`` None lets COLMAP guess them (focal from EXIF or 1.2 x the larger side).
    Each call creates one new camera shared by all ``image_names``.
    """
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    if camera_params is not None:
        reader.camera_params = ','.join(f'{float(p):.6f}' for p in camera_params)
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = int(num_threads)
    opts.use_gpu = False
    opts.max_image_size = int(max_image_size_px)
    opts.sift.max_num_features = int(max_num_features)
    pycolmap.extract_features(str(database_path), str(image_dir), image_names=list(image_names),
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=opts, device=pycolmap.Device.cpu)


def image_ids(database_path: Path) -> Dict[str, int]:
    """Return image name -> image id of a database."""
    db = pycolmap.Database.open(str(database_path))
    try:
        return {str(im.name): int(im.image_id) for im in db.read_all_images()}
    finally:
        db.close()


def write_position_priors(database_path: Path, positions_m: Mapping[str, np.ndarray],
                          covariances_m2: Mapping[str, np.ndarray]) -> int:
    """Write Cartesian position priors (map ENU, metres) for images by name; return the count.

    A prior is attached to the image's data id (camera sensor + image id), as COLMAP 4 does.
    Priors already there are removed first: the feature extraction writes WGS84 priors from
    EXIF GPS, which on a real set is the ground truth itself.
    """
    db = pycolmap.Database.open(str(database_path))
    n = 0
    try:
        old = int(db.num_pose_priors())
        if old:
            LOG.info('replacing %d pose priors (from EXIF) in %s', old, database_path)
            db.clear_pose_priors()
        by_name = {str(im.name): im for im in db.read_all_images()}
        for name, pos in positions_m.items():
            im = by_name.get(name)
            if im is None:
                LOG.warning('no image %s in the database: prior skipped', name)
                continue
            prior = pycolmap.PosePrior()
            prior.corr_data_id = im.data_id
            prior.position = np.asarray(pos, float).reshape(3)
            prior.position_covariance = np.asarray(covariances_m2[name], float).reshape(3, 3)
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            db.write_pose_prior(prior)
            n += 1
    finally:
        db.close()
    return n


def match_all_pairs(database_path: Path, max_ratio: float, cross_check: bool,
                    max_error_px: float, min_num_inliers: int, num_threads: int,
                    seed: int) -> None:
    """Exhaustive SIFT matching (ratio test, cross-check) with two-view verification."""
    opts = pycolmap.FeatureMatchingOptions()
    opts.use_gpu = False
    opts.num_threads = int(num_threads)
    opts.sift.max_ratio = float(max_ratio)
    opts.sift.cross_check = bool(cross_check)
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.max_error = float(max_error_px)
    verify.ransac.random_seed = int(seed)
    verify.min_num_inliers = int(min_num_inliers)
    pycolmap.match_exhaustive(str(database_path), matching_options=opts,
                              verification_options=verify, device=pycolmap.Device.cpu)


def map_incremental(database_path: Path, image_dir: Path, output_dir: Path,
                    use_prior_position: bool, min_model_size: int, num_threads: int,
                    seed: int, max_runtime_s: float = -1.0) -> List[ModelPoses]:
    """Run COLMAP's incremental mapper; return its models, largest first.

    With ``use_prior_position`` the bundle adjustment includes the database's position priors
    (and the models come out in their frame).
    """
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = int(num_threads)
    opts.random_seed = int(seed)
    opts.min_model_size = int(min_model_size)
    opts.use_prior_position = bool(use_prior_position)
    if max_runtime_s and max_runtime_s > 0:
        opts.max_runtime_seconds = float(max_runtime_s)
    output_dir.mkdir(parents=True, exist_ok=True)
    recs = pycolmap.incremental_mapping(str(database_path), str(image_dir), str(output_dir),
                                        options=opts)
    models = [model_poses(r) for r in recs.values()]
    return sorted(models, key=lambda m: -m.num_registered)


def model_poses(rec: 'pycolmap.Reconstruction') -> ModelPoses:
    """Read camera centres, rotations and the reprojection error of one reconstruction."""
    out = ModelPoses(num_points3d=int(rec.num_points3D()))
    for image in rec.images.values():
        if not image.has_pose:
            continue
        m = np.asarray(image.cam_from_world().matrix(), float)
        R_cam_world, t = m[:, :3], m[:, 3]  # noqa: N806
        out.centres_m[str(image.name)] = -R_cam_world.T @ t
        out.R_world_cam[str(image.name)] = R_cam_world.T.copy()
    err = float(rec.compute_mean_reprojection_error())
    out.mean_reprojection_px = err if np.isfinite(err) and err > 0 else None
    return out


def read_position_priors(database_path: Path) -> Dict[str, np.ndarray]:
    """Return image name -> prior position of the database's pose priors (for checks)."""
    db = pycolmap.Database.open(str(database_path))
    try:
        names = {int(im.image_id): str(im.name) for im in db.read_all_images()}
        return {names[int(p.corr_data_id.id)]: np.asarray(p.position, float)
                for p in db.read_all_pose_priors() if int(p.corr_data_id.id) in names}
    finally:
        db.close()
