"""Per-vehicle buffers of coarse positions: NavSatFix in the map frame, the mapper's poses."""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Deque, Dict, Iterable, Optional

import numpy as np

from cvdsfm_ros.core.geodesy import LocalFrame
from cvdsfm_ros.nodes.common import stamp_to_ns
from cvdsfm_ros.nodes.inputs import RejectCounter, fix_problem, fix_sigma_m


@dataclass(frozen=True)
class Fix:
    """One GNSS fix: its stamp, ENU position and horizontal standard deviation."""

    stamp_ns: int
    enu_m: np.ndarray
    sigma_h_m: float
    msg: Any = field(default=None, compare=False, repr=False)  # the NavSatFix it came from


def insert_in_order(buf: Deque[Any], item: Any) -> bool:
    """Put ``item`` into ``buf`` by ``stamp_ns`` (a late one goes before newer ones).

    Returns False, changing nothing, when an item of that stamp is there already (the same
    measurement again: from the sensor topic and from a front end's message).
    """
    i = len(buf)
    while i > 0 and buf[i - 1].stamp_ns > item.stamp_ns:
        i -= 1
    if i > 0 and buf[i - 1].stamp_ns == item.stamp_ns:
        return False
    if i == len(buf):
        buf.append(item)  # the usual case; a full deque drops its oldest
    elif len(buf) == buf.maxlen:
        if i == 0:
            return False  # older than everything kept
        buf.popleft()
        buf.insert(i - 1, item)
    else:
        buf.insert(i, item)
    return True


# Waits for a fix that ended with none of the vehicle at all, after which its images stop
# waiting for one (a vehicle without GPS would otherwise pay the wait on every image).
FIXLESS_WAITS = 3


class FixBuffer:
    """Recent fixes of each vehicle, converted to ENU once when they arrive (thread-safe).

    A fix that is no position (see :func:`cvdsfm_ros.nodes.inputs.fix_problem`) is refused and
    counted in ``rejects``; one with an unknown covariance gets ``default_sigma_m``.
    """

    def __init__(self, frame: LocalFrame, vehicles: Iterable[str], maxlen: int = 200,
                 max_distance_m: float = 50000.0, default_sigma_m: float = 5.0,
                 rejects: Optional[RejectCounter] = None) -> None:
        self.frame = frame
        self.fixes: Dict[str, Deque[Fix]] = {v: collections.deque(maxlen=maxlen)
                                             for v in vehicles}
        self.max_distance_m = float(max_distance_m)
        self.default_sigma_m = float(default_sigma_m)
        self.rejects = rejects if rejects is not None else RejectCounter(lambda _: None)
        self.cond = threading.Condition()
        # per vehicle: waits that ended without any fix of it (see nearest)
        self.fixless_waits: Dict[str, int] = collections.defaultdict(int)

    @classmethod
    def for_vehicles(cls, frame: LocalFrame, vehicles: Any,
                     rejects: Optional[RejectCounter] = None) -> 'FixBuffer':
        """Build the buffer of a node from its VehiclesConfig."""
        return cls(frame, vehicles.names, max_distance_m=vehicles.fix_max_distance_m,
                   default_sigma_m=vehicles.fix_default_sigma_m, rejects=rejects)

    def add(self, vehicle: str, msg: Any) -> bool:
        """Store a sensor_msgs/NavSatFix; return False (and count why) when it is refused."""
        if vehicle not in self.fixes:
            return False
        problem = fix_problem(msg, self.frame, self.max_distance_m)
        if problem is not None:
            self.rejects.refuse('fix', f'fix of {vehicle} at ({msg.latitude}, {msg.longitude}, '
                                f'{msg.altitude})', problem)
            return False
        e, n, u = self.frame.lla_to_enu(msg.latitude, msg.longitude, msg.altitude)
        fix = Fix(stamp_to_ns(msg.header.stamp), np.array([float(e), float(n), float(u)]),
                  fix_sigma_m(msg, self.default_sigma_m), msg)
        with self.cond:
            insert_in_order(self.fixes[vehicle], fix)
            self.cond.notify_all()
        return True

    def latest(self, vehicle: str) -> Optional[Fix]:
        """Return the newest fix of a vehicle, whatever its age."""
        with self.cond:
            buf = self.fixes.get(vehicle)
            return buf[-1] if buf else None

    def nearest(self, vehicle: str, stamp_ns: int, max_age_s: float,
                wait_s: float = 0.0) -> Optional[Fix]:
        """Return the fix nearest in time to ``stamp_ns`` if within ``max_age_s``, else None.

        With ``wait_s`` > 0 (call it off the executor thread) it first waits that long for a
        fix at or after the stamp, since a fix and an image of one instant may come in either
        order. A vehicle that has sent no fix through ``FIXLESS_WAITS`` such waits has no GPS
        (or none yet) as far as its images go: they no longer wait until its first fix came.
        """
        deadline = time.monotonic() + wait_s
        with self.cond:
            buf = self.fixes.get(vehicle, collections.deque())
            if not buf and self.fixless_waits[vehicle] >= FIXLESS_WAITS:
                return None
            while (not buf or buf[-1].stamp_ns < stamp_ns) and time.monotonic() < deadline:
                self.cond.wait(0.05)
            if not buf and wait_s > 0:
                self.fixless_waits[vehicle] += 1
            best = min(buf, key=lambda f: abs(f.stamp_ns - stamp_ns), default=None)
        if best is None or abs(best.stamp_ns - stamp_ns) > max_age_s * 1e9:
            return None
        return best


@dataclass(frozen=True)
class Heading:
    """One heading measurement of a camera: stamp, ENU yaw of its optical axis and its sigma.

    The yaw follows :func:`cvdsfm_ros.core.types.yaw_of_rotation` (the image's up direction for
    a camera looking straight down), the convention of the cross-view priors and datasets.
    """

    stamp_ns: int
    yaw_rad: float
    sigma_rad: float
    # The optical axis' elevation (-90 = nadir) and the roll about it, when the IMU measured
    # its tilt (roll and pitch variances under 0.1 rad^2); else None.
    elevation_deg: Optional[float] = None
    roll_deg: Optional[float] = None
    msg: Any = field(default=None, compare=False, repr=False)  # the Imu it came from


class _StampedBuffer:
    """Per-vehicle measurements in stamp order, the one nearest an image's stamp (thread-safe).

    Nearest within ``vehicles.heading_max_age_s``; refused inputs are counted in ``rejects``.
    """

    def __init__(self, vehicles: Any, rejects: Optional[RejectCounter] = None,
                 maxlen: int = 200) -> None:
        self.max_age_s = float(vehicles.heading_max_age_s)
        self.buf: Dict[str, Deque[Any]] = {v: collections.deque(maxlen=maxlen)
                                           for v in vehicles.names}
        self.rejects = rejects if rejects is not None else RejectCounter(lambda _: None)
        self.lock = threading.Lock()

    def _insert(self, vehicle: str, item: Any) -> None:
        with self.lock:
            insert_in_order(self.buf[vehicle], item)

    def _nearest(self, vehicle: str, stamp_ns: int) -> Optional[Any]:
        with self.lock:
            best = min(self.buf.get(vehicle, ()), key=lambda h: abs(h.stamp_ns - stamp_ns),
                       default=None)
        if best is None or abs(best.stamp_ns - stamp_ns) > self.max_age_s * 1e9:
            return None
        return best


class HeadingBuffer(_StampedBuffer):
    """Recent headings of each vehicle's camera, from sensor_msgs/Imu of the body (thread-safe).

    The body's orientation (yaw measured; roll and pitch as given, level when their variance
    says unknown) is carried to the camera through the vehicle's mount.
    """

    def __init__(self, vehicles: Any, rejects: Optional[RejectCounter] = None,
                 maxlen: int = 200) -> None:
        super().__init__(vehicles, rejects, maxlen)
        self.mounts = {v: vehicles.mount(v)[:3, :3] for v in vehicles.names}

    def add(self, vehicle: str, msg: Any) -> bool:
        """Store the heading of a sensor_msgs/Imu; return False (counted) when it has none."""
        from cvdsfm_ros.core.frames import rpy_matrix, rpy_of_matrix
        from cvdsfm_ros.core.rotations import matrix_from_quat
        from cvdsfm_ros.core.types import yaw_of_rotation
        if vehicle not in self.buf:
            return False
        q = msg.orientation
        quat = np.array([q.w, q.x, q.y, q.z], float)
        cov = np.asarray(msg.orientation_covariance, float)
        var = float(cov[8]) if cov.size == 9 else float('nan')
        if cov.size == 9 and cov[0] == -1.0:
            problem = ('no orientation', 'orientation_covariance[0] = -1')
        elif not np.isfinite(quat).all() or np.linalg.norm(quat) < 1e-9:
            problem = ('bad quaternion', 'non-finite or zero quaternion')
        elif not np.isfinite(var) or var <= 0.0:
            problem = ('unknown yaw variance', f'orientation_covariance[8] = {var}')
        else:
            problem = None
        if problem is not None:
            self.rejects.refuse('heading', f'heading of {vehicle}', problem)
            return False
        R_body = matrix_from_quat(quat / np.linalg.norm(quat))  # noqa: N806
        tilt_known = bool(cov[0] < 0.1 and cov[4] < 0.1)
        if not tilt_known:  # tilt not measured: take the body as level, with its yaw
            R_body = rpy_matrix(0.0, 0.0, rpy_of_matrix(R_body)[2])  # noqa: N806
        R_cam = R_body @ self.mounts[vehicle]  # noqa: N806
        elevation = roll_cam = None
        if tilt_known:
            from cvdsfm_ros.core.features.ground_plane import tilt_of_rotation
            down, about = tilt_of_rotation(R_cam)
            elevation, roll_cam = -float(np.degrees(down)), float(np.degrees(about))
        self._insert(vehicle, Heading(stamp_to_ns(msg.header.stamp), yaw_of_rotation(R_cam),
                                      float(np.sqrt(var)), elevation, roll_cam, msg))
        return True

    def nearest(self, vehicle: str, stamp_ns: int) -> Optional[Heading]:
        """Return the heading nearest ``stamp_ns`` within heading_max_age_s, else None."""
        return self._nearest(vehicle, stamp_ns)


@dataclass(frozen=True)
class Height:
    """One measurement of a camera's height above the ground under it."""

    stamp_ns: int
    height_m: float


class HeightBuffer(_StampedBuffer):
    """Recent heights of each vehicle's camera above the ground, from sensor_msgs/Range.

    A downward rangefinder, an altimeter over the terrain, or the known height of a mount: the
    height of the bird's-eye views and of the cross-view prior where one lies within
    ``heading_max_age_s`` of an image. A range that is not finite and positive, or outside
    [min_range, max_range] where the message sets them, is refused and counted. Thread-safe.
    """

    def add(self, vehicle: str, msg: Any) -> bool:
        """Store the range of a sensor_msgs/Range; return False (counted) when it is none."""
        if vehicle not in self.buf:
            return False
        r, lo, hi = float(msg.range), float(msg.min_range), float(msg.max_range)
        problem = None
        if not np.isfinite(r) or r <= 0.0:
            problem = ('no height', f'range {r} (not finite and positive)')
        elif (lo > 0.0 and r < lo) or (hi > 0.0 and r > hi):
            problem = ('out of range', f'range {r} outside [{lo}, {hi}]')
        if problem is not None:
            self.rejects.refuse('height', f'height of {vehicle}', problem)
            return False
        self._insert(vehicle, Height(stamp_to_ns(msg.header.stamp), r))
        return True

    def nearest(self, vehicle: str, stamp_ns: int) -> Optional[float]:
        """Return the height (m) nearest ``stamp_ns`` within heading_max_age_s, else None."""
        best = self._nearest(vehicle, stamp_ns)
        return None if best is None else best.height_m


@dataclass(frozen=True)
class MapPose:
    """A vehicle's latest camera pose from the mapper, reduced to what a coarse prior needs."""

    stamp_ns: int
    enu_m: np.ndarray
    sigma_h_m: float
    yaw_rad: float
    sigma_yaw_rad: float
    pitch_rad: float  # optical axis below the horizon (gravity as the map sees it)


class MapPoseBuffer:
    """The newest mapper pose of each vehicle: the coarse position when a fix is missing.

    The uncertainty handed on grows with the time between the pose and the image:
    ``sigma = sigma_pose + speed_mps * |dt|`` (and the same for yaw with ``yaw_rate_rad_s``),
    so a stale pose widens the search instead of pinning it.
    """

    def __init__(self, vehicles: Iterable[str], speed_mps: float,
                 yaw_rate_rad_s: float) -> None:
        self.poses: Dict[str, MapPose] = {}
        self.vehicles = set(vehicles)
        self.speed_mps = float(speed_mps)
        self.yaw_rate_rad_s = float(yaw_rate_rad_s)
        self.lock = threading.Lock()

    def add(self, vehicle: str, msg: Any) -> None:
        """Store a camera pose in the map frame (CameraPose or PoseWithCovarianceStamped)."""
        from cvdsfm_ros.core.features.ground_plane import tilt_of_rotation
        from cvdsfm_ros.core.rotations import matrix_from_quat
        from cvdsfm_ros.core.types import yaw_of_rotation
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        xyz = np.array([p.x, p.y, p.z], float)
        quat = np.array([q.w, q.x, q.y, q.z], float)
        if vehicle not in self.vehicles or not np.isfinite(xyz).all() or \
                not np.isfinite(quat).all() or np.linalg.norm(quat) < 1e-9:
            return
        cov = np.asarray(msg.pose.covariance, float).reshape(6, 6)
        var_h = max(cov[0, 0], cov[1, 1])
        var_yaw = cov[5, 5]
        R = matrix_from_quat(quat)  # noqa: N806
        pose = MapPose(stamp_to_ns(msg.header.stamp), xyz,
                       float(np.sqrt(var_h)) if var_h > 0 else float('inf'),
                       yaw_of_rotation(R),
                       float(np.sqrt(var_yaw)) if var_yaw > 0 else float('inf'),
                       tilt_of_rotation(R)[0])
        with self.lock:
            old = self.poses.get(vehicle)
            if old is None or pose.stamp_ns >= old.stamp_ns:
                self.poses[vehicle] = pose

    def coarse(self, vehicle: str, stamp_ns: int, max_age_s: float) -> Optional[MapPose]:
        """Return the pose with its uncertainty grown to ``stamp_ns``; None if none or too old.

        A pose whose covariance the mapper could not give (published as unknown) is not used.
        """
        with self.lock:
            pose = self.poses.get(vehicle)
        if pose is None or not np.isfinite(pose.sigma_h_m):
            return None
        dt = abs(stamp_ns - pose.stamp_ns) * 1e-9
        if dt > max_age_s:
            return None
        return MapPose(stamp_ns, pose.enu_m, pose.sigma_h_m + self.speed_mps * dt,
                       pose.yaw_rad, min(pose.sigma_yaw_rad + self.yaw_rate_rad_s * dt, np.pi),
                       pose.pitch_rad)

    def pitch(self, vehicle: str) -> Optional[float]:
        """Return the camera pitch of the vehicle's newest pose (a mount changes slowly)."""
        with self.lock:
            pose = self.poses.get(vehicle)
        return None if pose is None else pose.pitch_rad
