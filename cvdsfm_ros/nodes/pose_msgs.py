"""Builders of the mapper's output messages from 4x4 poses and covariances."""

from __future__ import annotations

from typing import Any

import numpy as np

from cvdsfm_ros.core.geodesy import LocalFrame
from cvdsfm_ros.core.rotations import quat_from_matrix


def matrix_to_pose(T: np.ndarray) -> Any:  # noqa: N803
    """Return the geometry_msgs/Pose of a 4x4 transform."""
    from geometry_msgs.msg import Pose
    T = np.asarray(T, float)  # noqa: N806
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    w, x, y, z = quat_from_matrix(T[:3, :3])
    p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z = (
        float(w), float(x), float(y), float(z))
    return p


def ros_covariance(cov6: Any) -> list:
    """Return a 6x6 covariance as ROS's row-major list; unknown: -1 on the diagonal.

    A pose whose marginal the optimizer could not give is still published, flagged as in
    sensor_msgs (a negative variance means "unknown"), never as a zero (= certain) matrix.
    """
    if cov6 is None or np.size(cov6) != 36 or not np.all(np.isfinite(cov6)):
        return [float(v) for v in -np.eye(6).reshape(36)]
    return [float(v) for v in np.asarray(cov6, float).reshape(36)]


def camera_fix(frame: LocalFrame, T_map_cam: np.ndarray, cov6: np.ndarray,  # noqa: N803
               stamp: Any, frame_id: str) -> Any:
    """Return the sensor_msgs/NavSatFix of the camera centre with its ENU position covariance."""
    from sensor_msgs.msg import NavSatFix, NavSatStatus
    e, n, u = (float(v) for v in np.asarray(T_map_cam)[:3, 3])
    lat, lon, alt = frame.enu_to_lla(e, n, u)
    fix = NavSatFix()
    fix.header.stamp, fix.header.frame_id = stamp, frame_id
    fix.status.status = NavSatStatus.STATUS_FIX
    fix.status.service = NavSatStatus.SERVICE_GPS
    fix.latitude, fix.longitude, fix.altitude = float(lat), float(lon), float(alt)
    cov = np.asarray(cov6, float).reshape(6, 6)[:3, :3]
    known = bool(np.isfinite(cov).all() and np.all(np.diag(cov) > 0.0))
    fix.position_covariance = [float(v) for v in cov.reshape(9)] if known else [0.0] * 9
    fix.position_covariance_type = (NavSatFix.COVARIANCE_TYPE_KNOWN if known else
                                    NavSatFix.COVARIANCE_TYPE_UNKNOWN)
    return fix


def points_to_cloud(points: np.ndarray, frame_id: str, stamp: Any) -> Any:
    """Return a sensor_msgs/PointCloud2 with float32 x, y, z fields."""
    from sensor_msgs.msg import PointCloud2, PointField
    pts = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
    msg = PointCloud2()
    msg.header.stamp, msg.header.frame_id = stamp, frame_id
    msg.height, msg.width = 1, int(len(pts))
    msg.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, n in enumerate('xyz')]
    msg.is_bigendian = False
    msg.point_step, msg.row_step = 12, 12 * int(len(pts))
    msg.is_dense = True
    msg.data = pts.tobytes()
    return msg


def static_datum_transform(frame: LocalFrame, earth_frame: str, map_frame: str,
                           stamp: Any) -> Any:
    """Return the TransformStamped earth (ECEF) -> map (ENU at the datum), for /tf_static."""
    from geometry_msgs.msg import TransformStamped
    R, t = frame.ecef_from_enu()  # noqa: N806
    tf = TransformStamped()
    tf.header.stamp, tf.header.frame_id = stamp, earth_frame
    tf.child_frame_id = map_frame
    tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = (
        float(v) for v in t)
    w, x, y, z = quat_from_matrix(R)
    tf.transform.rotation.w, tf.transform.rotation.x = float(w), float(x)
    tf.transform.rotation.y, tf.transform.rotation.z = float(y), float(z)
    return tf
