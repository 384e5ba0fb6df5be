"""A per-vehicle buffer of NavSatFix messages in the map frame, shared by the nodes."""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any, Deque, Dict, Iterable, Optional

import numpy as np

from cvdsfm_ros.core.geodesy import LocalFrame
from cvdsfm_ros.nodes.common import stamp_to_ns


@dataclass(frozen=True)
class Fix:
    """One GNSS fix: its stamp, ENU position and horizontal standard deviation (or None)."""

    stamp_ns: int
    enu_m: np.ndarray
    sigma_h_m: Optional[float]


class FixBuffer:
    """Recent fixes of each vehicle, converted to ENU once when they arrive (thread-safe)."""

    def __init__(self, frame: LocalFrame, vehicles: Iterable[str], maxlen: int = 200) -> None:
        self.frame = frame
        self.fixes: Dict[str, Deque[Fix]] = {v: collections.deque(maxlen=maxlen)
                                             for v in vehicles}
        self.cond = threading.Condition()

    def add(self, vehicle: str, msg: Any) -> None:
        """Store a sensor_msgs/NavSatFix; a fix without finite coordinates is ignored."""
        if vehicle not in self.fixes or \
                not np.isfinite([msg.latitude, msg.longitude, msg.altitude]).all():
            return
        e, n, u = self.frame.lla_to_enu(msg.latitude, msg.longitude, msg.altitude)
        var = float(max(msg.position_covariance[0], msg.position_covariance[4]))
        fix = Fix(stamp_to_ns(msg.header.stamp), np.array([float(e), float(n), float(u)]),
                  float(np.sqrt(var)) if var > 0 else None)
        with self.cond:
            self.fixes[vehicle].append(fix)
            self.cond.notify_all()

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
        order.
        """
        deadline = time.monotonic() + wait_s
        with self.cond:
            buf = self.fixes.get(vehicle, collections.deque())
            while (not buf or buf[-1].stamp_ns < stamp_ns) and time.monotonic() < deadline:
                self.cond.wait(0.05)
            best = min(buf, key=lambda f: abs(f.stamp_ns - stamp_ns), default=None)
        if best is None or abs(best.stamp_ns - stamp_ns) > max_age_s * 1e9:
            return None
        return best
