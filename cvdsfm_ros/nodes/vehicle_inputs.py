"""A node's vehicle inputs: the checks of :mod:`.inputs` with fix, heading and height buffers."""

from __future__ import annotations

import threading
from typing import Any, Dict, Optional

import numpy as np

from cvdsfm_ros.nodes.fixes import FixBuffer, HeadingBuffer, HeightBuffer
from cvdsfm_ros.nodes.inputs import (ErrorLog, RejectCounter, StampGate, camera_info_problem,
                                     image_input_problem)


class VehicleInputs:
    """A node's vehicle inputs: counters, calibrations, fixes, headings, heights, admission."""

    def __init__(self, logger: Any, vehicles: Any, frame: Any) -> None:
        self.rejects = RejectCounter(logger.warn)
        self.errors = ErrorLog(logger)
        self.stamps = StampGate()
        self.intrinsics: Dict[str, Any] = {}
        self.max_image_pixels = int(vehicles.max_image_pixels)
        self.fixes = FixBuffer.for_vehicles(frame, vehicles, self.rejects)
        self.headings = HeadingBuffer(vehicles, self.rejects)
        self.heights = HeightBuffer(vehicles, self.rejects)

    def camera_info(self, vehicle: str, msg: Any) -> None:
        """Take a CameraInfo as the vehicle's calibration, or refuse it (keeping the old one)."""
        from cvdsfm_ros.nodes.conversions import camera_info_to_intrinsics
        problem = camera_info_problem(msg)
        if problem is not None:
            self.rejects.refuse('camera_info', f'camera info of {vehicle} (previous calibration '
                                'kept)', problem)
            return
        self.intrinsics[vehicle] = camera_info_to_intrinsics(msg)

    def admit_image(self, vehicle: str, msg: Any) -> bool:
        """Return True for an Image / CompressedImage to process; count and log a refused one."""
        problem = image_input_problem(msg, self.max_image_pixels, self.stamps, vehicle)
        if problem is not None:
            self.rejects.refuse('image', f'image {_image_id(vehicle, msg)}', problem)
        return problem is None

    def worker_error(self, vehicle: str, msg: Any, error: BaseException, doing: str) -> None:
        """Count a failure on an image: bad content as a rejected input, else as an error."""
        from cvdsfm_ros.core.features.types import ImageFormatError
        iid = _image_id(vehicle, msg)
        if isinstance(error, ImageFormatError):
            self.rejects.refuse('image', f'image {iid}', ('undecodable', str(error)))
        else:
            self.errors.record(error, f'{doing} {iid}')


class NodeTerrain:
    """The terrain as a node knows it: the DEM, ground vehicles' fixes, else a default height.

    Ground fixes add samples (altitude minus the camera's height, one per vehicle and 10 m
    cell: bounded by the area driven); a drone's height above ground is its altitude minus the
    terrain under it (:class:`cvdsfm_ros.core.terrain.TerrainModel`). Thread-safe.
    """

    def __init__(self, cfg: Any, frame: Any) -> None:
        from cvdsfm_ros.core.terrain import DemRaster, TerrainModel
        dem = DemRaster(cfg.dem_path, frame) if cfg.dem_path else None
        self.model = TerrainModel(cfg.ground_height_m, 0.0, dem)
        self.camera_height_m = float(cfg.ground_camera_height_m)
        self.lock = threading.Lock()

    def height_above(self, vehicle: str, kind: str, enu_m: np.ndarray, is_fix: bool,
                     sigma_m: float) -> Optional[float]:
        """Return a drone's height above the terrain under it (None for a ground camera)."""
        xy = np.asarray(enu_m[:2], float)
        with self.lock:
            if kind != 'aerial':
                if is_fix:
                    key = (vehicle, int(xy[0] // 10.0), int(xy[1] // 10.0))
                    self.model.add_sample(key, xy, float(enu_m[2]) - self.camera_height_m,
                                          2.0 * float(sigma_m))
                return None
            return self.model.height_above(enu_m)


def _image_id(vehicle: str, msg: Any) -> str:
    stamp = msg.header.stamp
    return f'{vehicle}/{int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)}'
