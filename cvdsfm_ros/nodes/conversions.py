"""Conversions between ROS messages and the core's numpy records (no algorithm here)."""

from __future__ import annotations

import array
from typing import Any, Optional

import numpy as np

from cvdsfm_ros.core.types import Intrinsics


def image_to_msg(image: np.ndarray, stamp: Any, frame_id: str) -> Any:
    """Pack an HxW or HxWx3 uint8 array into sensor_msgs/Image (mono8 / rgb8)."""
    from sensor_msgs.msg import Image
    img = np.ascontiguousarray(image)
    msg = Image()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(img.shape[0]), int(img.shape[1])
    msg.encoding = 'rgb8' if img.ndim == 3 else 'mono8'
    msg.step = int(img.strides[0])
    # array.array is ~100x faster to assign than a numpy array (see rclpy's setter checks).
    msg.data = array.array('B', img.tobytes())
    return msg


def camera_info_to_intrinsics(msg: Any) -> Optional[Intrinsics]:
    """Intrinsics from a CameraInfo, or None when it carries no calibration (K all zero)."""
    k = np.asarray(msg.k, float).reshape(3, 3)
    if k[0, 0] <= 0.0 or k[1, 1] <= 0.0:
        return None
    return Intrinsics(int(msg.width), int(msg.height), float(k[0, 0]), float(k[1, 1]),
                      float(k[0, 2]), float(k[1, 2]))


def covariance3_to_list(cov: np.ndarray) -> list:
    """Row-major list of a 3x3 covariance."""
    return [float(v) for v in np.asarray(cov, float).reshape(9)]


def tile_image_to_msg(tile: Any, stamp: Any, frame_id: str) -> Any:
    """Pack a Tile's image as rgb8, or rgba8 with alpha = 0 where the raster has no data."""
    if tile.mask is not None and not np.all(tile.mask):
        rgba = np.dstack([tile.image, np.where(tile.mask, 255, 0).astype(np.uint8)])
        msg = image_to_msg(rgba, stamp, frame_id)
        msg.encoding = 'rgba8'
        return msg
    return image_to_msg(tile.image, stamp, frame_id)


def tile_from_msg(msg: Any) -> Any:
    """Rebuild the core's Tile from a SatelliteTile message."""
    from cvdsfm_ros.core.tiles import Tile
    img = msg.image
    channels = {'rgb8': 3, 'rgba8': 4, 'mono8': 1}.get(img.encoding)
    if channels is None:
        raise ValueError(f'satellite tile encoding {img.encoding!r} is not rgb8/rgba8/mono8')
    data = np.frombuffer(bytes(img.data), np.uint8).reshape(img.height, img.step)
    pixels = data[:, :img.width * channels].reshape(img.height, img.width, channels)
    if channels == 1:
        rgb, mask = np.repeat(pixels, 3, axis=2), np.ones(pixels.shape[:2], bool)
    else:
        rgb = np.ascontiguousarray(pixels[..., :3])
        mask = pixels[..., 3] > 0 if channels == 4 else np.ones(pixels.shape[:2], bool)
    return Tile(image=rgb, mask=mask, crs=msg.crs, geotransform=tuple(msg.geotransform),
                m_per_px=float(msg.meters_per_pixel),
                center_enu_m=(float(msg.center_x_m), float(msg.center_y_m)))
