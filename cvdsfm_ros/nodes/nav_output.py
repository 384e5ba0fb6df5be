"""What goes to the navigation topics: each image once, stamps increasing; odometry for REP-105.

Contract of the mapper's outputs (README, "Pose outputs"):
- ``<vehicle>/localization/pose`` and ``.../fix`` carry each image's *body* pose once, when the
  image is first localized (registered or placed from its priors), stamped with the image's
  stamp; per vehicle the stamps strictly increase: an image that is localized after a newer one
  of its vehicle was published (a late image) is not published there (counted as ``late``).
- A pose must agree with the image's own GNSS fix: squared Mahalanobis distance of the
  horizontal difference (both covariances together) at most ``nav_gps_gate``. A first pose of
  a young map can be tens of metres off (its scale still settling) with a covariance that does
  not know it; such a pose goes out with its covariance scaled up until it agrees (counted as
  ``inflated``), or, with ``nav_hold_s`` > 0, first waits that long for a refinement that
  agrees (an image a newer one overtakes meanwhile is not published).
- Refinements of earlier poses go to the CameraPose topic (camera optical frame, every change)
  and to ``<vehicle>/localization/path``, republished whole.
"""

from __future__ import annotations

import bisect
import threading
from typing import Any, Callable, Dict, List, Optional, Set, Tuple

import numpy as np


class NavGate:
    """Decides which localized images go to the navigation topics (each once, in order)."""

    def __init__(self) -> None:
        self.published: Set[str] = set()
        self.last_ns: Dict[str, int] = {}
        self.late = 0
        self.holding: Dict[str, Tuple[Tuple[int, str, str], float]] = {}
        self.released = 0  # held until hold_s, then published (with an inflated covariance)

    def take(self, items: List[Tuple[int, str, str]],
             consistent: Optional[Callable[[str], bool]] = None,
             now_s: float = 0.0, hold_s: float = 0.0) -> List[Tuple[int, str, str]]:
        """Return the (stamp_ns, image_id, vehicle) to publish now, in stamp order.

        ``items`` are images localized or refined in this update (images held earlier are
        considered again by themselves); one already published, or older than its vehicle's
        newest published stamp, is left out (the latter counted as late). One for which
        ``consistent(image_id)`` is False is held back for up to ``hold_s`` from when it was
        first seen, waiting for a refinement that agrees; after that it goes out anyway.
        """
        todo = {iid: (ns, iid, vehicle) for ns, iid, vehicle in items}
        todo.update({iid: item for iid, (item, _) in self.holding.items() if iid not in todo})
        out = []
        for ns, iid, vehicle in sorted(todo.values()):
            if iid in self.published:
                continue
            if ns <= self.last_ns.get(vehicle, -1):
                self.published.add(iid)
                self.holding.pop(iid, None)
                self.late += 1
                continue
            if consistent is not None and not consistent(iid):
                first = self.holding.setdefault(iid, ((ns, iid, vehicle), now_s))[1]
                if now_s - first < hold_s:
                    continue
                self.released += 1
            self.holding.pop(iid, None)
            self.published.add(iid)
            self.last_ns[vehicle] = ns
            out.append((ns, iid, vehicle))
        return out

    def held(self) -> List[str]:
        """Return the images held back now (they are considered again at each take)."""
        return list(self.holding)

    def mark_published(self, items: List[Tuple[int, str, str]]) -> None:
        """Treat these images as published (a map loaded from disk: resume after them)."""
        for ns, iid, vehicle in items:
            self.published.add(iid)
            self.last_ns[vehicle] = max(ns, self.last_ns.get(vehicle, -1))


class OdomBuffer:
    """Recent nav_msgs/Odometry of each vehicle: T_odom_base at an image stamp (thread-safe)."""

    def __init__(self, maxlen: int = 2000) -> None:
        self.stamps: Dict[str, List[int]] = {}
        self.poses: Dict[str, List[Tuple[np.ndarray, str]]] = {}
        self.maxlen = int(maxlen)
        self.lock = threading.Lock()

    def add(self, vehicle: str, stamp_ns: int, T_odom_base: np.ndarray,  # noqa: N803
            odom_frame: str) -> None:
        """Store one odometry pose (kept sorted by stamp, bounded)."""
        with self.lock:
            st = self.stamps.setdefault(vehicle, [])
            ps = self.poses.setdefault(vehicle, [])
            i = bisect.bisect(st, stamp_ns)
            st.insert(i, stamp_ns)
            ps.insert(i, (np.asarray(T_odom_base, float), odom_frame))
            if len(st) > self.maxlen:
                del st[0], ps[0]

    def at(self, vehicle: str, stamp_ns: int,
           max_gap_s: float) -> Optional[Tuple[np.ndarray, str]]:
        """Return (T_odom_base, odom frame) nearest ``stamp_ns`` within ``max_gap_s``, or None."""
        with self.lock:
            st = self.stamps.get(vehicle) or []
            if not st:
                return None
            i = bisect.bisect(st, stamp_ns)
            best = min((j for j in (i - 1, i) if 0 <= j < len(st)),
                       key=lambda j: abs(st[j] - stamp_ns))
            if abs(st[best] - stamp_ns) > max_gap_s * 1e9:
                return None
            return self.poses[vehicle][best]


def odometry_matrix(msg: Any) -> np.ndarray:
    """Return T_odom_base (4x4) of a nav_msgs/Odometry."""
    from cvdsfm_ros.core.rotations import matrix_from_quat
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    T = np.eye(4)  # noqa: N806
    T[:3, :3] = matrix_from_quat(np.array([q.w, q.x, q.y, q.z], float))
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def transform_msg(T: np.ndarray, stamp: Any, parent: str, child: str) -> Any:  # noqa: N803
    """Return the geometry_msgs/TransformStamped parent -> child of a 4x4 transform."""
    from geometry_msgs.msg import TransformStamped
    from cvdsfm_ros.nodes.pose_msgs import matrix_to_pose
    pose = matrix_to_pose(T)
    tf = TransformStamped()
    tf.header.stamp, tf.header.frame_id, tf.child_frame_id = stamp, parent, child
    tf.transform.translation.x = pose.position.x
    tf.transform.translation.y = pose.position.y
    tf.transform.translation.z = pose.position.z
    tf.transform.rotation = pose.orientation
    return tf


def inflation_to_gate(d: np.ndarray, cov: np.ndarray, fix_cov: np.ndarray,
                      gate: float) -> float:
    """Return the smallest k >= 1 with ``d^T (k cov + fix_cov)^-1 d <= gate`` (at most 1e6).

    The distance falls as k grows, so a bisection on log k finds it.
    """
    def d2(k: float) -> float:
        return float(d @ np.linalg.solve(k * cov + fix_cov, d))

    if d2(1.0) <= gate:
        return 1.0
    lo, hi = 0.0, 6.0 * np.log(10.0)
    if d2(float(np.exp(hi))) > gate:
        return float(np.exp(hi))
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if d2(float(np.exp(mid))) > gate else (lo, mid)
    return float(np.exp(hi))
