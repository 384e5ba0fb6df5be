"""A node's vehicle inputs: the checks of :mod:`.inputs` with the fix and heading buffers."""

from __future__ import annotations

from typing import Any, Dict

from cvdsfm_ros.nodes.fixes import FixBuffer, HeadingBuffer
from cvdsfm_ros.nodes.inputs import (ErrorLog, RejectCounter, StampGate, camera_info_problem,
                                     image_input_problem)


class VehicleInputs:
    """A node's vehicle inputs: counters, calibrations, fixes, headings, image admission."""

    def __init__(self, logger: Any, vehicles: Any, frame: Any) -> None:
        self.rejects = RejectCounter(logger.warn)
        self.errors = ErrorLog(logger)
        self.stamps = StampGate()
        self.intrinsics: Dict[str, Any] = {}
        self.max_image_pixels = int(vehicles.max_image_pixels)
        self.fixes = FixBuffer.for_vehicles(frame, vehicles, self.rejects)
        self.headings = HeadingBuffer(vehicles, self.rejects)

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


def _image_id(vehicle: str, msg: Any) -> str:
    stamp = msg.header.stamp
    return f'{vehicle}/{int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)}'
