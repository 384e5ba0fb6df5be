"""rosbag2 output of a synthetic world (rosbags library, MCAP and sqlite3 storage).

Per vehicle namespace ``/<vehicle>``: ``image`` (sensor_msgs/Image rgb8) or
``image/compressed`` (sensor_msgs/CompressedImage, png), ``camera_info``, ``fix``
(sensor_msgs/NavSatFix, ENU diagonal covariance in m^2) and ``heading`` (sensor_msgs/Imu of the
compass: the body's orientation with yaw = heading, its variance in orientation_covariance[8],
roll and pitch not measured; no rates or accelerations) and, where a frame's height above the
ground is known, ``height`` (sensor_msgs/Range). Messages are written in stamp order as
frames arrive; header stamps are the frames' stamps.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from cvdsfm_ros.core.types import Intrinsics

BAG_VERSION = 9
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
IMAGE_T = 'sensor_msgs/msg/Image'
COMPRESSED_T = 'sensor_msgs/msg/CompressedImage'
INFO_T = 'sensor_msgs/msg/CameraInfo'
FIX_T = 'sensor_msgs/msg/NavSatFix'
IMU_T = 'sensor_msgs/msg/Imu'
RANGE_T = 'sensor_msgs/msg/Range'


def camera_frame_id(vehicle: str) -> str:
    """TF frame of a vehicle's camera (optical convention), as the mapper's TF names it."""
    return f'{vehicle}/camera_optical'


class BagWriter:
    """Write frames of several vehicles into one rosbag2 (use as a context manager)."""

    def __init__(self, path: Path | str, storage: str, compressed: bool = False) -> None:
        if storage not in STORAGES:
            raise ValueError(f'unknown bag storage {storage!r}; known: {sorted(STORAGES)}')
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.compressed = compressed
        self._writer = Writer(Path(path), version=BAG_VERSION, storage_plugin=STORAGES[storage])
        self._conns: Dict[Tuple[str, str], object] = {}

    def __enter__(self) -> 'BagWriter':
        """Open the bag."""
        self._writer.open()
        return self

    def __exit__(self, *exc) -> None:
        """Close the bag (writes its metadata)."""
        self._writer.close()

    def _conn(self, topic: str, msgtype: str):
        """Return the connection of a topic, created on first use."""
        key = (topic, msgtype)
        if key not in self._conns:
            self._conns[key] = self._writer.add_connection(topic, msgtype, typestore=self.ts)
        return self._conns[key]

    def _header(self, stamp_ns: int, frame_id: str):
        """Build a std_msgs/Header."""
        t = self.ts.types
        stamp = t['builtin_interfaces/msg/Time'](sec=int(stamp_ns // 1_000_000_000),
                                                 nanosec=int(stamp_ns % 1_000_000_000))
        return t['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id)

    def _write(self, topic: str, msgtype: str, stamp_ns: int, msg) -> None:
        """Serialize and write one message."""
        self._writer.write(self._conn(topic, msgtype), stamp_ns,
                           self.ts.serialize_cdr(msg, msgtype))

    def write_frame(self, vehicle: str, stamp_ns: int, intrinsics: Optional[Intrinsics],
                    rgb: np.ndarray, png: bytes, lla: Optional[Tuple[float, float, float]],
                    sigma_h_m: float, sigma_v_m: float, heading_rad: Optional[float] = None,
                    heading_sigma_rad: Optional[float] = None,
                    image_format: str = 'rgb8; png compressed bgr8',
                    tilt_rad: Optional[Tuple[float, float]] = None,
                    tilt_sigma_rad: float = 0.01, height_m: Optional[float] = None) -> None:
        """Write a frame's image, camera info, GNSS fix and compass heading at its stamp.

        With ``height_m`` (the camera's height above the ground) also a sensor_msgs/Range.

        ``rgb`` may be just its shape's carrier when the bag is compressed: ``png`` holds the
        encoded image (``image_format`` names it, e.g. ``jpeg`` for a camera's own file).
        Without ``intrinsics`` no camera info, without ``lla`` no fix is written. With
        ``tilt_rad`` = (roll, pitch) of the body (ROS RPY) the Imu's orientation carries them
        with ``tilt_sigma_rad``; else roll and pitch are "not measured".
        """
        t = self.ts.types
        ns = f'/{vehicle}'
        header = self._header(stamp_ns, camera_frame_id(vehicle))
        h, w = rgb.shape[:2]
        if self.compressed:
            msg = t[COMPRESSED_T](header=header, format=image_format,
                                  data=np.frombuffer(png, np.uint8))
            self._write(f'{ns}/image/compressed', COMPRESSED_T, stamp_ns, msg)
        else:
            msg = t[IMAGE_T](header=header, height=h, width=w, encoding='rgb8', is_bigendian=0,
                             step=3 * w, data=np.ascontiguousarray(rgb).reshape(-1))
            self._write(f'{ns}/image', IMAGE_T, stamp_ns, msg)
        if intrinsics is not None:
            k = intrinsics.K
            p = np.zeros((3, 4))
            p[:, :3] = k
            roi = t['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0,
                                                        do_rectify=False)
            info = t[INFO_T](header=header, height=h, width=w, distortion_model='plumb_bob',
                             d=np.zeros(5), k=k.reshape(-1), r=np.eye(3).reshape(-1),
                             p=p.reshape(-1), binning_x=0, binning_y=0, roi=roi)
            self._write(f'{ns}/camera_info', INFO_T, stamp_ns, info)
        if lla is not None:
            fix_t = t[FIX_T]
            status = t['sensor_msgs/msg/NavSatStatus'](
                status=t['sensor_msgs/msg/NavSatStatus'].STATUS_FIX,
                service=t['sensor_msgs/msg/NavSatStatus'].SERVICE_GPS)
            cov = np.diag([sigma_h_m ** 2, sigma_h_m ** 2, sigma_v_m ** 2]).reshape(-1)
            fix = fix_t(header=header, status=status, latitude=float(lla[0]),
                        longitude=float(lla[1]), altitude=float(lla[2]), position_covariance=cov,
                        position_covariance_type=fix_t.COVARIANCE_TYPE_DIAGONAL_KNOWN)
            self._write(f'{ns}/fix', FIX_T, stamp_ns, fix)
        if heading_rad is not None and heading_sigma_rad is not None:
            roll, pitch = tilt_rad if tilt_rad is not None else (0.0, 0.0)
            tilt_var = tilt_sigma_rad ** 2 if tilt_rad is not None else 1e6
            cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
            cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
            cy, sy = np.cos(0.5 * float(heading_rad)), np.sin(0.5 * float(heading_rad))
            q = t['geometry_msgs/msg/Quaternion'](  # of Rz(yaw) Ry(pitch) Rx(roll)
                x=float(sr * cp * cy - cr * sp * sy), y=float(cr * sp * cy + sr * cp * sy),
                z=float(cr * cp * sy - sr * sp * cy), w=float(cr * cp * cy + sr * sp * sy))
            zero = t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)
            unknown = np.zeros(9)
            unknown[0] = -1.0  # sensor_msgs/Imu: this quantity is not provided
            imu = t[IMU_T](header=self._header(stamp_ns, f'{vehicle}/base_link'), orientation=q,
                           orientation_covariance=np.diag(
                               [tilt_var, tilt_var, heading_sigma_rad ** 2]).reshape(-1),
                           angular_velocity=zero, angular_velocity_covariance=unknown,
                           linear_acceleration=zero, linear_acceleration_covariance=unknown)
            self._write(f'{ns}/heading', IMU_T, stamp_ns, imu)
        if height_m is not None and np.isfinite(height_m) and height_m > 0:
            rng = t[RANGE_T](header=header, radiation_type=t[RANGE_T].INFRARED,
                             field_of_view=0.05, min_range=0.0, max_range=0.0,
                             range=float(height_m), variance=0.0)
            self._write(f'{ns}/height', RANGE_T, stamp_ns, rng)
