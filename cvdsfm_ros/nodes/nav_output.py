"""What goes to the navigation topics: each image once, stamps increasing; odometry for REP-105.

Contract of the mapper's outputs (README, "Pose outputs"):
- ``<vehicle>/localization/pose`` and ``.../fix`` carry each image's *body* pose once, when the
  image is first localized (registered or placed from its priors) with a pose that agrees with
  the image's own GNSS fix (squared Mahalanobis distance of the horizontal difference, pose and
  fix covariances together, at most ``nav_gps_gate``; without a fix, no check), stamped with
  the image's stamp; per vehicle the stamps strictly increase: an image that is localized after
  a newer one of its vehicle was published (a late image) is not published there (``late``);
  one whose pose disagrees with its fix waits for a refinement that agrees (``held``).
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
        self.held = 0

    def take(self, items: List[Tuple[int, str, str]],
             consistent: Optional[Callable[[str], bool]] = None) -> List[Tuple[int, str, str]]:
        """Return the (stamp_ns, image_id, vehicle) to publish now, in stamp order.

        ``items`` are images localized or refined in this update; one already published, or
        older than its vehicle's newest published stamp, is left out (the latter counted as
        late). One for which ``consistent(image_id)`` is False is held back (counted): a later
        refinement may still publish it, unless a newer image of its vehicle goes first.
        """
        out = []
        for ns, iid, vehicle in sorted(items):
            if iid in self.published:
                continue
            if ns <= self.last_ns.get(vehicle, -1):
                self.published.add(iid)
                self.late += 1
                continue
            if consistent is not None and not consistent(iid):
                self.held += 1
                continue
            self.published.add(iid)
            self.last_ns[vehicle] = ns
            out.append((ns, iid, vehicle))
        return out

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
