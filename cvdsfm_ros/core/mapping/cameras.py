"""Cameras: one per vehicle, from CameraInfo where it came, else a focal refined in batch.

A vehicle's first image sets its camera: its CameraInfo intrinsics, or ``f_init`` from the
image size. A CameraInfo that arrives later replaces ``f_init`` at the next step
(:func:`apply_pending`). Cameras without one get their focal re-estimated by a batch
adjustment over the whole graph with one focal variable per camera (:func:`refine_focals`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Dict, Iterator

import numpy as np

from cvdsfm_ros.core.mapping import batch
from cvdsfm_ros.core.types import Intrinsics

if TYPE_CHECKING:  # pragma: no cover - typing only
    from cvdsfm_ros.core.mapping.factors import FactorBuilder
    from cvdsfm_ros.core.mapping.state import ImageObservation, MapState

LOG = logging.getLogger(__name__)


@dataclass
class Camera:
    """A vehicle's camera: id in the factors, matrix, image size, from CameraInfo or not."""

    cam_id: int
    K: np.ndarray  # noqa: N815
    width_px: int
    height_px: int
    calibrated: bool


class Cameras:
    """The vehicles' cameras; the factor builder always has their current matrices."""

    def __init__(self, builder: 'FactorBuilder') -> None:
        """Create an empty set that registers calibrations with ``builder``."""
        self.builder = builder
        self.by_vehicle: Dict[str, Camera] = {}
        self.pending_K: Dict[str, np.ndarray] = {}  # noqa: N815 - applied at the next step
        self.focal_next: Dict[str, int] = {}  # registered images at the next refinement

    def __getitem__(self, vehicle: str) -> Camera:
        """Return a vehicle's camera."""
        return self.by_vehicle[vehicle]

    def __contains__(self, vehicle: str) -> bool:
        """Whether a vehicle has a camera."""
        return vehicle in self.by_vehicle

    def __iter__(self) -> Iterator[str]:
        """Iterate over the vehicles."""
        return iter(self.by_vehicle)

    def values(self):
        """Return the cameras."""
        return self.by_vehicle.values()

    def items(self):
        """Return (vehicle, camera) pairs."""
        return self.by_vehicle.items()

    def all_calibrated(self) -> bool:
        """Whether every camera has its CameraInfo."""
        return all(c.calibrated for c in self.by_vehicle.values())

    def for_image(self, o: 'ImageObservation') -> int:
        """Return the vehicle's camera id; its first calibration (CameraInfo) replaces f_init."""
        cam = self.by_vehicle.get(o.vehicle)
        if cam is None:
            intr = o.intrinsics or Intrinsics.default_for(o.width_px, o.height_px)
            cam = Camera(len(self.by_vehicle) + 1, intr.K, o.width_px, o.height_px,
                         o.intrinsics is not None)
            self.by_vehicle[o.vehicle] = cam
            self.builder.set_camera(cam.cam_id, cam.K)
        elif o.intrinsics is not None and not cam.calibrated:
            cam.calibrated = True
            if not np.allclose(o.intrinsics.K, cam.K):
                self.pending_K[o.vehicle] = o.intrinsics.K
        return cam.cam_id

    def use_K(self, vehicle: str, K: np.ndarray) -> int:  # noqa: N802, N803
        """Record a vehicle's camera matrix for new factors (existing ones keep theirs)."""
        cam = self.by_vehicle[vehicle]
        cam.K = np.asarray(K, float)
        self.builder.set_camera(cam.cam_id, cam.K)
        return cam.cam_id


def set_camera_matrix(s: 'MapState', vehicle: str, K: np.ndarray) -> None:  # noqa: N803
    """Use a new camera matrix for a vehicle; factors are rebuilt with it if any exist."""
    cam_id = s.cameras.use_K(vehicle, K)
    if any(f.kind == 'proj' and f.data['cam'] == cam_id for f in s.graph.specs.values()):
        s.graph.rebuild()
        s.sync_if_rebuilt()


def apply_pending(s: 'MapState') -> None:
    """Take the CameraInfo matrices that arrived since the last step."""
    for vehicle, K in list(s.cameras.pending_K.items()):  # noqa: N806
        del s.cameras.pending_K[vehicle]
        LOG.info('camera of %s: fx %.1f -> %.1f px', vehicle, s.cameras[vehicle].K[0, 0],
                 K[0, 0])
        set_camera_matrix(s, vehicle, K)


def refine_focals(s: 'MapState') -> None:
    """Re-estimate the focal of cameras without CameraInfo once they have enough images.

    A batch adjustment over the whole graph with one focal variable per such camera (the
    geo priors on the camera positions make it observable; PnP against the map alone is
    not: the map absorbs a wrong focal). Runs when a camera's registered images reach
    ``focal_first_at_images``, then at each doubling; a change beyond
    ``focal_update_ratio`` rebuilds the factors with the new focal.
    """
    c, cams = s.cfg, s.cameras
    if not c.refine_focal or cams.all_calibrated():
        return
    counts: Dict[str, int] = {}
    for img in s.registered():
        counts[img.obs.vehicle] = counts.get(img.obs.vehicle, 0) + 1
    due = [v for v, cam in cams.items() if not cam.calibrated and
           counts.get(v, 0) >= cams.focal_next.get(v, c.focal_first_at_images)]
    if not due:
        return
    for v in due:
        cams.focal_next[v] = 2 * counts[v]
    out = batch.refine_focals(s.graph, {cams[v].cam_id: cams[v].K for v in due},
                              c.batch_max_iterations)
    if out is None:
        return
    focals, solution = out
    changed = False
    for v in due:
        K = cams[v].K  # noqa: N806
        f_new = focals.get(cams[v].cam_id)
        if f_new is None or not np.isfinite(f_new) or f_new <= 0 or \
                abs(f_new / (0.5 * (K[0, 0] + K[1, 1])) - 1.0) <= c.focal_update_ratio:
            continue
        LOG.info('camera of %s: focal %.1f -> %.1f px (batch adjustment)', v, K[0, 0], f_new)
        K = K.copy()  # noqa: N806
        K[0, 0] = K[1, 1] = f_new
        cams.use_K(v, K)
        changed = True
    if changed:  # factors again, from the solution that goes with the new focals
        s.graph.rebuild(solution)
        s.sync_if_rebuilt()
