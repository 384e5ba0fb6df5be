"""Image decoding and normalisation: ROS encodings, compressed bytes, Bayer, 16 bit.

Everything ends as an RGB uint8 ``(H, W, 3)`` array; anything else raises
:class:`ImageFormatError` naming the problem.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

import cv2
import numpy as np

from cvdsfm_ros.core.features.types import ImageFormatError

# Bayer encodings (ROS sensor_msgs/image_encodings names) -> OpenCV demosaicing code. The
# *RGGB*-style names of OpenCV >= 4.x describe the pattern as it lies in memory.
BAYER_CODES: Dict[str, int] = {
    'rggb': cv2.COLOR_BAYER_RGGB2RGB,
    'bggr': cv2.COLOR_BAYER_BGGR2RGB,
    'gbrg': cv2.COLOR_BAYER_GBRG2RGB,
    'grbg': cv2.COLOR_BAYER_GRBG2RGB,
}

# ROS encoding -> (channels, numpy dtype, conversion to RGB or None)
_PLAIN: Dict[str, Tuple[int, str, Optional[int]]] = {
    'rgb8': (3, 'u1', None), 'bgr8': (3, 'u1', cv2.COLOR_BGR2RGB),
    'rgba8': (4, 'u1', cv2.COLOR_RGBA2RGB), 'bgra8': (4, 'u1', cv2.COLOR_BGRA2RGB),
    'mono8': (1, 'u1', cv2.COLOR_GRAY2RGB), '8UC1': (1, 'u1', cv2.COLOR_GRAY2RGB),
    '8UC3': (3, 'u1', None),
    'rgb16': (3, 'u2', None), 'bgr16': (3, 'u2', cv2.COLOR_BGR2RGB),
    'rgba16': (4, 'u2', cv2.COLOR_RGBA2RGB), 'bgra16': (4, 'u2', cv2.COLOR_BGRA2RGB),
    'mono16': (1, 'u2', cv2.COLOR_GRAY2RGB), '16UC1': (1, 'u2', cv2.COLOR_GRAY2RGB),
}

ENCODINGS = tuple(sorted(list(_PLAIN) + [f'bayer_{p}{b}' for p in BAYER_CODES for b in (8, 16)]))


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Scale a uint16 image to uint8 (full range), pass uint8 through, reject other dtypes."""
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        return (image >> 8).astype(np.uint8)
    raise ImageFormatError(f'unsupported image dtype {image.dtype}; expected uint8 or uint16')


def demosaic(image: np.ndarray, encoding: str) -> np.ndarray:
    """Demosaic a single-channel Bayer image given a ROS encoding such as 'bayer_rggb8'."""
    pattern = encoding.lower().replace('bayer_', '').rstrip('0123456789')
    if pattern not in BAYER_CODES:
        raise ImageFormatError(f'unsupported Bayer encoding {encoding!r}; known: {ENCODINGS}')
    if image.ndim != 2:
        raise ImageFormatError(f'Bayer image ({encoding}) must be 2-D, got shape {image.shape}')
    if image.dtype not in (np.uint8, np.uint16):
        raise ImageFormatError(f'Bayer image ({encoding}) has dtype {image.dtype}')
    return to_uint8(cv2.cvtColor(np.ascontiguousarray(image), BAYER_CODES[pattern]))


def to_rgb8(image: np.ndarray, encoding: Optional[str] = None) -> np.ndarray:
    """Return ``image`` as RGB uint8 ``(H, W, 3)``.

    Without ``encoding``: ``(H, W)`` grey, ``(H, W, 1)``, ``(H, W, 3)`` RGB or ``(H, W, 4)`` RGBA,
    uint8 or uint16. With a ROS ``encoding`` (e.g. 'bgr8', 'mono16', 'bayer_rggb8'), the array
    is interpreted accordingly.
    """
    if not isinstance(image, np.ndarray):
        raise ImageFormatError(f'expected a numpy array, got {type(image).__name__}')
    if encoding is not None and encoding.lower().startswith('bayer_'):
        return demosaic(image, encoding)
    if encoding is not None:
        if encoding not in _PLAIN:
            raise ImageFormatError(f'unsupported image encoding {encoding!r}; known: {ENCODINGS}')
        channels, _, code = _PLAIN[encoding]
        got = 1 if image.ndim == 2 else image.shape[2] if image.ndim == 3 else -1
        if got != channels:
            raise ImageFormatError(f'{encoding} image must have {channels} channel(s), '
                                   f'got shape {image.shape}')
        img = to_uint8(image)
        if image.ndim == 3 and channels == 1:
            img = img[..., 0]
        return np.ascontiguousarray(cv2.cvtColor(img, code) if code is not None else img)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 2:
        return cv2.cvtColor(to_uint8(image), cv2.COLOR_GRAY2RGB)
    if image.ndim == 3 and image.shape[2] == 3:
        return np.ascontiguousarray(to_uint8(image))
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(to_uint8(image), cv2.COLOR_RGBA2RGB)
    raise ImageFormatError(f'unsupported image shape {image.shape}; expected HxW or HxWx{{1,3,4}}')


def _layout(encoding: str) -> Optional[Tuple[int, str]]:
    """Return (channels, numpy dtype) of a ROS encoding, None when it is not supported."""
    enc = encoding.lower() if encoding.lower().startswith('bayer_') else encoding
    if enc.startswith('bayer_'):
        if enc.replace('bayer_', '').rstrip('0123456789') not in BAYER_CODES:
            return None
        return 1, 'u2' if enc.endswith('16') else 'u1'
    if enc in _PLAIN:
        return _PLAIN[enc][:2]
    return None


def bytes_per_pixel(encoding: str) -> Optional[int]:
    """Return the bytes per pixel of a supported ROS encoding, None for an unsupported one."""
    layout = _layout(encoding)
    return None if layout is None else layout[0] * np.dtype(layout[1]).itemsize


def decode_ros_image(encoding: str, height: int, width: int, step: int, data: bytes,
                     is_bigendian: bool = False) -> np.ndarray:
    """Decode the fields of a sensor_msgs/Image into RGB uint8 ``(height, width, 3)``."""
    layout = _layout(encoding)
    if layout is None:
        raise ImageFormatError(f'unsupported image encoding {encoding!r}; known: {ENCODINGS}')
    channels, dtype = layout
    enc = encoding.lower() if encoding.lower().startswith('bayer_') else encoding
    itemsize = np.dtype(dtype).itemsize
    row_bytes = width * channels * itemsize
    if height <= 0 or width <= 0 or step < row_bytes:
        raise ImageFormatError(f'{encoding} image {width}x{height}: step {step} < {row_bytes} '
                               'bytes per row or empty size')
    if len(data) < step * height:
        raise ImageFormatError(f'{encoding} image {width}x{height} needs {step * height} bytes, '
                               f'got {len(data)} (truncated or corrupt)')
    buf = np.frombuffer(data, np.uint8, count=step * height).reshape(height, step)[:, :row_bytes]
    order = '>' if is_bigendian else '<'
    arr = np.ascontiguousarray(buf).view(np.dtype(order + dtype)).astype(dtype)
    arr = arr.reshape(height, width, channels) if channels > 1 else arr.reshape(height, width)
    return to_rgb8(arr, enc)


def decode_compressed(data: bytes, format: str = '') -> np.ndarray:  # noqa: A002 - ROS field
    """Decode sensor_msgs/CompressedImage bytes (JPEG, PNG, ...) into RGB uint8.

    ``format`` is the message's format string (e.g. 'jpeg', 'bgr8; png compressed bgr8'); the
    codec is detected from the bytes, the string only names the data in errors.
    """
    if not data:
        raise ImageFormatError(f'empty compressed image (format {format!r})')
    arr = np.frombuffer(bytes(data), np.uint8)
    try:
        img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        raise ImageFormatError(
            f'cannot decode compressed image (format {format!r}): {e}') from None
    if img is None:
        raise ImageFormatError(f'cannot decode compressed image (format {format!r}): '
                               f'{len(data)} bytes are corrupt or of an unknown codec')
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return to_rgb8(img)


def read_image(path: str) -> np.ndarray:
    """Read an image file as RGB uint8; raise :class:`ImageFormatError` naming the file."""
    try:
        with open(path, 'rb') as f:
            data = f.read()
    except OSError as e:
        raise ImageFormatError(f'cannot read image {path}: {e.strerror}') from None
    try:
        return decode_compressed(data, format=str(path))
    except ImageFormatError as e:
        raise ImageFormatError(f'cannot read image {path}: {e}') from None


def resize_longest(image: np.ndarray, max_size_px: int) -> Tuple[np.ndarray, float, float]:
    """Shrink so the longest side is at most ``max_size_px`` (0: no limit).

    Returns the image and the (sx, sy) factors from network pixels to original pixels.
    """
    h, w = image.shape[:2]
    if max_size_px <= 0 or max(h, w) <= max_size_px:
        return image, 1.0, 1.0
    s = max_size_px / max(h, w)
    nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
    out = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, w / nw, h / nh


def to_original_px(kpts: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Map (x, y) from network pixels to original pixels (pixel centres at integers)."""
    out = np.asarray(kpts, np.float64).reshape(-1, 2).copy()
    out[:, 0] = (out[:, 0] + 0.5) * sx - 0.5
    out[:, 1] = (out[:, 1] + 0.5) * sy - 0.5
    return out.astype(np.float32)
