"""Typed records shared by every stage of the pipeline.

Frames and units are in the names. Camera poses use the OpenCV/ROS optical convention
(z forward, x right, y down). ``T_a_b`` maps points from frame b into frame a, so
``T_map_cam @ p_cam = p_map``. The map frame is ENU at the dataset's datum. Yaw is the
heading of the camera's viewing direction projected on the horizontal plane, measured in the
ENU frame counter-clockwise from east (REP-103), in radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import numpy as np

from cvdsfm_ros.core.geodesy import Datum, LocalFrame

GROUND = 'ground'
AERIAL = 'aerial'
KINDS = (GROUND, AERIAL)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an undistorted camera, in pixels."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name of the matrix
        """Return the 3x3 calibration matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px],
                         [0.0, self.fy_px, self.cy_px],
                         [0.0, 0.0, 1.0]])

    @staticmethod
    def default_for(width_px: int, height_px: int) -> 'Intrinsics':
        """Guess intrinsics without calibration: f = 1.2 max(H, W), centred principal point."""
        f = 1.2 * max(width_px, height_px)
        return Intrinsics(width_px, height_px, f, f, width_px / 2.0, height_px / 2.0)


def yaw_of_rotation(R_map_cam: np.ndarray) -> float:  # noqa: N803
    """Return the ENU yaw (rad, CCW from east) of the camera's optical axis, from its rotation."""
    z = R_map_cam[:, 2]
    if np.hypot(z[0], z[1]) < 1e-6:  # looking straight down: use the image's up direction
        up = -R_map_cam[:, 1]
        return float(np.arctan2(up[1], up[0]))
    return float(np.arctan2(z[1], z[0]))


@dataclass
class Frame:
    """One image of a dataset with what is known about it.

    ``T_map_cam`` is ground truth when the dataset has it (synthetic worlds), else None.
    ``gps_enu_m`` is the noisy GNSS position in the map frame, ``heading_rad`` a noisy compass
    yaw of the optical axis; both may be None.
    """

    name: str
    kind: str
    vehicle: str
    stamp_ns: int
    intrinsics: Optional[Intrinsics] = None
    T_map_cam: Optional[np.ndarray] = None
    gt_enu_m: Optional[np.ndarray] = None
    gps_enu_m: Optional[np.ndarray] = None
    gps_sigma_m: Optional[np.ndarray] = None
    heading_rad: Optional[float] = None
    heading_sigma_rad: Optional[float] = None
    altitude_agl_m: Optional[float] = None
    # A drone's height above its take-off point (barometric relative altitude), where that is
    # what it reports rather than its height above the ground under it.
    altitude_takeoff_m: Optional[float] = None
    # Camera attitude to gravity from a gimbal / IMU (optical-axis elevation, -90 = nadir;
    # roll about it) and the camera's height above the ground under it; None: unknown.
    pitch_deg: Optional[float] = None
    roll_deg: Optional[float] = None
    camera_height_m: Optional[float] = None
    # The camera mount's nominal pitch below the horizon on a level body (not a measurement).
    mount_pitch_down_deg: Optional[float] = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f'frame {self.name}: kind {self.kind!r} is not one of {KINDS}')
        if self.T_map_cam is not None and self.gt_enu_m is None:
            self.gt_enu_m = np.asarray(self.T_map_cam)[:3, 3].copy()


@dataclass
class Dataset:
    """Images with metadata, synthetic or real, in one type so every tool works on both."""

    name: str
    root: Path
    datum: Datum
    frames: List[Frame] = field(default_factory=list)
    images_dir: Optional[Path] = None
    ortho_path: Optional[Path] = None

    @property
    def frame(self) -> LocalFrame:
        """Return geodetic conversions about the dataset's datum."""
        return LocalFrame(self.datum)

    def image_path(self, frame: Frame) -> Path:
        """Return the path of a frame's image file."""
        return (self.images_dir or self.root / 'images') / frame.name

    def by_name(self, name: str) -> Frame:
        """Return the frame of an image name, or raise KeyError naming it."""
        for f in self.frames:
            if f.name == name:
                return f
        raise KeyError(f'dataset {self.name} has no image {name!r}')
