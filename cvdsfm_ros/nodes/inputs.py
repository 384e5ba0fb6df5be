"""Checks of incoming sensor messages, and the counter of what was rejected and why.

Every node runs the cheap checks in the subscription callback, before anything is queued: a
message that fails one is dropped with one log line (the first of each reason, then every
``log_every``-th) and counted per reason; the counts go to the node's status and /diagnostics.
What can only be found by decoding (a corrupt JPEG) is rejected the same way by the worker.

Policies (documented in the README):
- NavSatFix: ``STATUS_NO_FIX``, NaN/inf, |lat| > 90, |lon| > 180 or farther than
  ``fix_max_distance_m`` from the datum is rejected; with ``COVARIANCE_TYPE_UNKNOWN`` (or a
  non-finite or non-positive covariance) the fix gets ``fix_default_sigma_m``.
- Image: zero size, an unknown encoding, step shorter than a row, ``len(data) != height * step``
  or more than ``max_image_pixels`` is rejected; big-endian, 16-bit and Bayer images are decoded.
- CameraInfo: zero, negative or non-finite focal lengths or principal point, or zero size, is
  rejected and the vehicle keeps its previous calibration.
- Stamps: a zero stamp, or an image stamp a vehicle already had, is rejected; a stamp older
  than the vehicle's newest is accepted (a late image) and counted as ``late``.
"""

from __future__ import annotations

import collections
import math
import threading
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np

# NavSatStatus.STATUS_NO_FIX and NavSatFix.COVARIANCE_TYPE_UNKNOWN (sensor_msgs).
_STATUS_NO_FIX = -1
_COVARIANCE_TYPE_UNKNOWN = 0

# Why an input was refused: (reason, a short key the counts are kept under; detail, for the log).
Problem = Optional[Tuple[str, str]]


class RejectCounter:
    """Counts rejected inputs per reason; logs the first of each reason, then every n-th."""

    def __init__(self, log: Callable[[str], None], log_every: int = 100) -> None:
        self.log = log
        self.log_every = max(1, int(log_every))
        self.counts: Dict[str, int] = collections.Counter()
        self.lock = threading.Lock()
        self.last = ''

    def reject(self, reason: str, detail: str) -> None:
        """Count one rejected input under ``reason`` and maybe log ``detail``."""
        with self.lock:
            self.counts[reason] += 1
            n = self.counts[reason]
            self.last = f'{reason}: {detail}'
        if n == 1 or n % self.log_every == 0:
            more = '' if n == 1 else f' ({n} so far; logging every {self.log_every}th)'
            self.log(f'dropped {detail}{more}')

    def refuse(self, kind: str, what: str, problem: Tuple[str, str]) -> None:
        """Count ``what`` (an input of ``kind``) as refused for ``problem`` = (reason, detail)."""
        reason, detail = problem
        self.reject(f'{kind}: {reason}', f'{what}: {reason} ({detail})')

    @property
    def total(self) -> int:
        """Return the number of rejected inputs of every reason."""
        with self.lock:
            return int(sum(self.counts.values()))

    def snapshot(self) -> Dict[str, int]:
        """Return a copy of the counts per reason."""
        with self.lock:
            return dict(self.counts)


def fix_problem(msg: Any, frame: Any, max_distance_m: float) -> Problem:
    """Return why a NavSatFix cannot be used as a position, or None when it can."""
    if int(msg.status.status) <= _STATUS_NO_FIX:
        return 'no fix', 'status STATUS_NO_FIX'
    lla = [msg.latitude, msg.longitude, msg.altitude]
    if not np.isfinite(lla).all():
        return 'non-finite position', 'NaN or inf in latitude, longitude or altitude'
    if abs(msg.latitude) > 90.0 or abs(msg.longitude) > 180.0:
        return 'lat/lon out of range', '|latitude| > 90 or |longitude| > 180'
    e, n, u = frame.lla_to_enu(msg.latitude, msg.longitude, msg.altitude)
    d = math.hypot(e, n)
    if not math.isfinite(e + n + u) or d > max_distance_m:
        return 'far from the datum', (f'{d / 1000.0:.0f} km from the datum (limit '
                                      f'vehicles.fix_max_distance_m {max_distance_m:.0f} m)')
    return None


def fix_sigma_m(msg: Any, default_sigma_m: float) -> float:
    """Return a fix's horizontal standard deviation, honouring position_covariance_type."""
    if int(msg.position_covariance_type) == _COVARIANCE_TYPE_UNKNOWN:
        return float(default_sigma_m)
    cov = np.asarray(msg.position_covariance, float)
    var = max(cov[0], cov[4]) if cov.size == 9 else float('nan')
    if not np.isfinite(var) or var <= 0.0:
        return float(default_sigma_m)
    return float(np.sqrt(var))


def image_problem(msg: Any, max_pixels: int) -> Problem:
    """Return why a sensor_msgs/Image cannot be decoded, or None (cheap: no decoding)."""
    from cvdsfm_ros.core.features.imageio import bytes_per_pixel
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        return 'empty image', f'size {w}x{h}'
    bpp = bytes_per_pixel(msg.encoding)
    if bpp is None:
        return 'unsupported encoding', f'encoding {msg.encoding!r}'
    if h * w > max_pixels:
        return 'too many pixels', f'{w}x{h} above vehicles.max_image_pixels {max_pixels}'
    if step < w * bpp:
        return 'step too short', f'step {step} < {w * bpp} bytes of a {msg.encoding} row'
    if len(msg.data) != h * step:
        return 'data length', f'{len(msg.data)} data bytes, height * step = {h * step}'
    return None


def compressed_problem(msg: Any) -> Problem:
    """Return why a CompressedImage cannot be decoded, or None (cheap: no decoding)."""
    return ('empty image', 'no compressed bytes') if len(msg.data) == 0 else None


def camera_info_problem(msg: Any) -> Problem:
    """Return why a CameraInfo is no calibration, or None."""
    k = np.asarray(msg.k, float)
    if k.size != 9 or not np.isfinite(k).all():
        return 'non-finite K', 'NaN or inf in K'
    fx, fy, cx, cy = k[0], k[4], k[2], k[5]
    if fx <= 0.0 or fy <= 0.0:
        return 'focal not positive', f'focal lengths ({fx:g}, {fy:g})'
    if int(msg.width) <= 0 or int(msg.height) <= 0:
        return 'empty image', f'size {msg.width}x{msg.height}'
    if cx < 0.0 or cy < 0.0:
        return 'principal point negative', f'principal point ({cx:g}, {cy:g})'
    return None


class StampGate:
    """Per vehicle: refuses zero and repeated image stamps, counts late (older) ones."""

    def __init__(self, remember: int = 10000) -> None:
        self.seen: Dict[str, set] = collections.defaultdict(set)
        self.order: Dict[str, collections.deque] = collections.defaultdict(collections.deque)
        self.newest: Dict[str, int] = {}
        self.late = 0
        self.remember = int(remember)
        self.lock = threading.Lock()

    def check(self, vehicle: str, stamp_ns: int) -> Problem:
        """Return why an image stamp is refused, or None (then it is remembered)."""
        if stamp_ns <= 0:
            return 'zero stamp', 'header stamp 0'
        with self.lock:
            if stamp_ns in self.seen[vehicle]:
                return 'repeated stamp', f'{vehicle} already had an image at {stamp_ns} ns'
            self.seen[vehicle].add(stamp_ns)
            order = self.order[vehicle]
            order.append(stamp_ns)
            if len(order) > self.remember:  # bounded memory on endless streams
                self.seen[vehicle].discard(order.popleft())
            if stamp_ns < self.newest.get(vehicle, 0):
                self.late += 1
            else:
                self.newest[vehicle] = stamp_ns
        return None


def image_input_problem(msg: Any, max_pixels: int, stamps: StampGate,
                        vehicle: str) -> Problem:
    """Return why an Image or CompressedImage is refused (content, then stamp), or None."""
    problem = image_problem(msg, max_pixels) if hasattr(msg, 'encoding') else \
        compressed_problem(msg)
    if problem is None:
        problem = stamps.check(vehicle, int(msg.header.stamp.sec) * 1_000_000_000 +
                               int(msg.header.stamp.nanosec))
    return problem


class ErrorLog:
    """Unexpected internal errors: counted per kind, each kind logged with its traceback once.

    Bad input is not an error (see :class:`RejectCounter`); this is for what should not happen
    on any input: a programming error or a library failing. Later errors of a kind are logged
    as one line every ``log_every``-th time.
    """

    def __init__(self, logger: Any, log_every: int = 100) -> None:
        self.logger = logger
        self.log_every = max(1, int(log_every))
        self.counts: Dict[str, int] = collections.Counter()
        self.last = ''
        self.lock = threading.Lock()

    def record(self, error: BaseException, context: str) -> None:
        """Count ``error`` (raised while doing ``context``) and log it as described."""
        import traceback
        kind = f'{type(error).__name__} in {context.split(" ")[0]}'
        with self.lock:
            self.counts[kind] += 1
            n = self.counts[kind]
            self.last = f'{context}: {type(error).__name__}: {error}'
        if n == 1:
            tb = ''.join(traceback.format_exception(type(error), error, error.__traceback__))
            self.logger.error(f'{context} failed (first of its kind, counted in the status and '
                              f'/diagnostics):\n{tb.rstrip()}')
        elif n % self.log_every == 0:
            self.logger.error(f'{context} failed again ({n} times): {error}')

    def guarded(self, fn: Callable[[], None], context: str) -> Callable[[], None]:
        """Return ``fn`` for a timer: an exception it raises is recorded, not raised.

        An exception out of a timer callback ends rclpy's spin, and with it the node.
        """
        def call() -> None:
            try:
                fn()
            except Exception as e:  # noqa: BLE001 - a timer must never take the node down
                self.record(e, context)
        return call

    @property
    def total(self) -> int:
        """Return the number of errors of every kind."""
        with self.lock:
            return int(sum(self.counts.values()))


def features_problem(msg: Any, keypoints: np.ndarray, kinds: Dict[str, str]) -> Problem:
    """Return why an ImageFeatures message cannot enter the map, or None."""
    if msg.vehicle not in kinds:
        return 'unknown vehicle', f'vehicle {msg.vehicle!r} is not in vehicles.names'
    if int(msg.image_width) <= 0 or int(msg.image_height) <= 0:
        return 'empty image', f'size {msg.image_width}x{msg.image_height}'
    if int(msg.header.stamp.sec) == 0 and int(msg.header.stamp.nanosec) == 0:
        return 'zero stamp', 'header stamp 0'
    if not np.isfinite(keypoints).all():
        return 'non-finite keypoints', 'NaN or inf keypoints'
    return None
