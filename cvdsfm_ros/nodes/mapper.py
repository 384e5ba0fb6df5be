"""mapper: incremental mapping on iSAM2; publishes every localized camera in the geo frame.

Inputs: ImageFeatures and ImageMatches from the feature_matcher, CrossViewPrior from the
cross_view_prior node. Outputs, stamped with the image's stamp: CameraPose (all cameras, with
how each was localized), per vehicle PoseWithCovarianceStamped / NavSatFix / Path, TF
map -> <vehicle>_camera_optical (or map -> odom), a static earth -> map datum, a throttled
latched PointCloud2 of the landmarks and a MapperStatus.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
from rclpy.node import Node

from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.pipeline import attach_gps, gps_prior_observation
from cvdsfm_ros.nodes.common import (LATCHED_QOS, POSE_QOS, RELIABLE_QOS, SENSOR_QOS,
                                     declare_config, ns_to_stamp, run_node, stamp_to_ns,
                                     vehicle_topic)
from cvdsfm_ros.nodes.configs import DatumConfig, MapperNodeConfig, VehiclesConfig
from cvdsfm_ros.nodes.fixes import FixBuffer
from cvdsfm_ros.nodes.pose_msgs import (camera_fix, matrix_to_pose, points_to_cloud,
                                        ros_covariance, static_datum_transform)


class MapperNode(Node):
    """ROS wrapper of the core Mapper."""

    def __init__(self) -> None:
        super().__init__('mapper')
        self.cfg = declare_config(self, MapperNodeConfig)
        self.datum = declare_config(self, DatumConfig, 'datum.')
        self.vehicles = declare_config(self, VehiclesConfig, 'vehicles.')
        self.frame = LocalFrame(Datum(self.datum.lat_deg, self.datum.lon_deg, self.datum.alt_m))
        self.kinds = self.vehicles.kind_of()
        from cvdsfm_ros.msg import CameraPose, CrossViewPrior, ImageFeatures, ImageMatches
        from cvdsfm_ros.msg import MapperStatus
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Path
        from sensor_msgs.msg import NavSatFix, PointCloud2
        self.camera_pose_pub = self.create_publisher(CameraPose, self.cfg.camera_poses_topic,
                                                     RELIABLE_QOS)
        self.pose_pubs, self.fix_pubs, self.path_pubs = {}, {}, {}
        for v in self.vehicles.names:
            self.pose_pubs[v] = self.create_publisher(
                PoseWithCovarianceStamped, vehicle_topic(v, self.cfg.pose_topic), POSE_QOS)
            self.fix_pubs[v] = self.create_publisher(
                NavSatFix, vehicle_topic(v, self.cfg.fix_out_topic), RELIABLE_QOS)
            self.path_pubs[v] = self.create_publisher(
                Path, vehicle_topic(v, self.cfg.path_topic), LATCHED_QOS)
        self.points_pub = self.create_publisher(PointCloud2, self.cfg.points_topic, LATCHED_QOS)
        self.status_pub = self.create_publisher(MapperStatus, self.cfg.status_topic, RELIABLE_QOS)
        self.tf_pub = None
        try:
            # tf2_msgs ships with every ROS 2 install but not as a pip wheel.
            from tf2_msgs.msg import TFMessage
            self.tf_pub = self.create_publisher(TFMessage, '/tf', 100)
            self.tf_static_pub = self.create_publisher(TFMessage, '/tf_static', LATCHED_QOS)
            self.tf_static_pub.publish(TFMessage(transforms=[static_datum_transform(
                self.frame, self.cfg.earth_frame, self.datum.map_frame,
                self.get_clock().now().to_msg())]))
        except ImportError:
            self.get_logger().warn('tf2_msgs is not installed: no TF output (poses, paths and '
                                   'fixes are still published)')
        self.lock = threading.Lock()
        self.stamps: Dict[str, int] = {}
        self.vehicle_of: Dict[str, str] = {}
        self.paths: Dict[str, List[Any]] = {v: [] for v in self.vehicles.names}
        self.last_points_s = 0.0
        self.dirty = False
        self.mapper = None
        try:
            from cvdsfm_ros.core.mapping import Mapper, MapperConfig
            self.mapper_cfg = declare_config(self, MapperConfig, 'mapping.')
            self.mapper = (Mapper.load(self.cfg.load_dir, self.mapper_cfg) if self.cfg.load_dir
                           else Mapper(self.mapper_cfg))
        except Exception as e:  # noqa: BLE001 - report and stay up, publishing nothing false
            self.mapper = None
            self.get_logger().error(f'mapping core unavailable ({e}): publishing nothing')
        self.create_subscription(ImageFeatures, self.cfg.features_topic, self._on_features,
                                 RELIABLE_QOS)
        self.create_subscription(ImageMatches, self.cfg.matches_topic, self._on_matches,
                                 RELIABLE_QOS)
        self.create_subscription(CrossViewPrior, self.cfg.prior_topic, self._on_prior,
                                 RELIABLE_QOS)
        self.fixes = FixBuffer(self.frame, self.vehicles.names)
        self.gps_fallback: Dict[str, Tuple[float, Any]] = {}
        self.have_prior: set = set()
        for v in self.vehicles.names:
            self.create_subscription(NavSatFix, vehicle_topic(v, self.vehicles.fix_topic),
                                     lambda m, v=v: self.fixes.add(v, m), SENSOR_QOS)
        self.create_timer(0.2, self._step)
        self.create_timer(1.0, self._publish_status)
        if self.cfg.save_period_s > 0 and self.cfg.save_dir:
            self.create_timer(self.cfg.save_period_s, self.save)
        self.get_logger().info(f'ready: vehicles {", ".join(self.vehicles.names)}, datum '
                               f'{self.datum.lat_deg:.6f}, {self.datum.lon_deg:.6f}')

    # --- inputs ---------------------------------------------------------------------------
    def _on_features(self, msg: Any) -> None:
        if self.mapper is None:
            return
        from cvdsfm_ros.core.mapping import ImageObservation
        try:
            kp = np.frombuffer(msg.keypoints, np.float32).reshape(-1, 2).astype(float)
            vehicle = msg.vehicle
            obs = ImageObservation(
                image_id=msg.image_id, vehicle=vehicle, kind=self.kinds.get(vehicle, 'ground'),
                stamp_ns=stamp_to_ns(msg.header.stamp), intrinsics=None,
                width_px=int(msg.image_width), height_px=int(msg.image_height), keypoints=kp)
        except (ValueError, TypeError) as e:
            self.get_logger().warn(f'dropped features of {msg.image_id}: {e}')
            return
        with self.lock:
            self.stamps[msg.image_id] = obs.stamp_ns
            self.vehicle_of[msg.image_id] = vehicle
            self.mapper.add_image(obs)
            self.dirty = True
            if self.cfg.use_gps and msg.image_id not in self.have_prior:
                gps, sigma = self._gps_of(vehicle, obs.stamp_ns)
                prior = gps_prior_observation(msg.image_id, gps, sigma)
                if prior is not None:
                    self.gps_fallback[msg.image_id] = (time.monotonic() +
                                                       self.cfg.prior_wait_s, prior)

    def _gps_of(self, vehicle: str, stamp_ns: int) -> Tuple[Optional[np.ndarray], Any]:
        """Return (ENU position, sigma) of the fix nearest an image in time, else (None, None)."""
        fix = self.fixes.nearest(vehicle, stamp_ns, self.cfg.fix_max_age_s)
        return (None, None) if fix is None else (fix.enu_m, fix.sigma_h_m)

    def _on_matches(self, msg: Any) -> None:
        if self.mapper is None:
            return
        a = np.frombuffer(msg.indices_a, np.uint32)
        b = np.frombuffer(msg.indices_b, np.uint32)
        inl = np.asarray(msg.inliers, bool)
        if not (len(a) == len(b) == len(inl)):
            self.get_logger().warn(f'dropped matches {msg.image_id_a}-{msg.image_id_b}: '
                                   'index and inlier arrays differ in length')
            return
        with self.lock:
            self.mapper.add_matches(msg.image_id_a, msg.image_id_b,
                                    np.stack([a, b], 1).astype(np.int64), inl)
            self.dirty = True

    def _on_prior(self, msg: Any) -> None:
        if self.mapper is None or not msg.valid:
            return
        from cvdsfm_ros.core.mapping import PriorObservation
        cov = np.asarray(msg.covariance, float).reshape(3, 3)
        if not np.isfinite(cov).all() or np.linalg.eigvalsh(cov).min() <= 0:
            self.get_logger().warn(f'dropped prior of {msg.image_id}: covariance not positive')
            return
        prior = PriorObservation(image_id=msg.image_id, x_m=msg.x_m, y_m=msg.y_m,
                                 yaw_rad=msg.yaw_rad, covariance=cov,
                                 confidence=float(msg.confidence))
        if self.cfg.use_gps:
            attach_gps(prior, *self._gps_of(msg.vehicle, stamp_to_ns(msg.header.stamp)))
        with self.lock:
            self.have_prior.add(msg.image_id)
            self.gps_fallback.pop(msg.image_id, None)
            self.mapper.add_prior(prior)
            self.dirty = True

    # --- optimization and outputs ---------------------------------------------------------
    def _step(self) -> None:
        if self.mapper is None:
            return
        now = time.monotonic()
        with self.lock:
            for iid, (deadline, prior) in list(self.gps_fallback.items()):
                if now >= deadline:
                    del self.gps_fallback[iid]
                    self.mapper.add_prior(prior)
                    self.dirty = True
        if not self.dirty:
            with self.lock:  # idle: flush deferred updates, relinearize held variables
                if not self.mapper.has_idle_work():
                    return
        with self.lock:
            self.dirty = False
            try:
                changed = self.mapper.step().changed
                poses = self.mapper.poses()
            except Exception as e:  # noqa: BLE001 - the node never dies on data
                self.get_logger().error(f'mapper step failed: {e}')
                return
        try:
            self._publish_poses(poses, changed)
        except Exception as e:  # noqa: BLE001 - the node never dies on data
            self.get_logger().error(f'publishing poses failed: {e}')
        now = time.monotonic()
        if now - self.last_points_s >= self.cfg.points_period_s:
            self.last_points_s = now
            try:
                with self.lock:
                    pts = self.mapper.landmarks()
            except Exception as e:  # noqa: BLE001
                self.get_logger().error(f'landmarks unavailable: {e}')
                return
            self.points_pub.publish(points_to_cloud(
                pts, self.datum.map_frame, self.get_clock().now().to_msg()))

    def _publish_poses(self, poses: Dict[str, Any], changed: Any) -> None:
        from cvdsfm_ros.msg import CameraPose
        from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
        from nav_msgs.msg import Path
        ids = list(changed) if changed else list(poses)
        latest: Dict[str, str] = {}
        tfs = []
        for iid in ids:
            p = poses.get(iid)
            if p is None or iid not in self.stamps:
                continue
            vehicle = self.vehicle_of.get(iid, '')
            stamp = ns_to_stamp(self.stamps[iid])
            pose = matrix_to_pose(p.T_map_cam)
            msg = CameraPose()
            msg.header.stamp, msg.header.frame_id = stamp, self.datum.map_frame
            msg.image_id, msg.vehicle = iid, vehicle
            msg.kind = 1 if self.kinds.get(vehicle) == 'aerial' else 0
            msg.mode = CameraPose.MODE_PRIOR_ONLY if p.mode == 'prior_only' else \
                CameraPose.MODE_REGISTERED
            msg.pose.pose = pose
            msg.pose.covariance = ros_covariance(p.cov6)
            msg.num_observations = int(p.num_observations)
            self.camera_pose_pub.publish(msg)
            if vehicle in self.pose_pubs:
                if vehicle not in latest or self.stamps[iid] > self.stamps[latest[vehicle]]:
                    latest[vehicle] = iid
        for vehicle, iid in latest.items():
            p = poses[iid]
            stamp = ns_to_stamp(self.stamps[iid])
            out = PoseWithCovarianceStamped()
            out.header.stamp, out.header.frame_id = stamp, self.datum.map_frame
            out.pose.pose = matrix_to_pose(p.T_map_cam)
            out.pose.covariance = ros_covariance(p.cov6)
            self.pose_pubs[vehicle].publish(out)
            self.fix_pubs[vehicle].publish(camera_fix(self.frame, p.T_map_cam,
                                                      np.reshape(ros_covariance(p.cov6), (6, 6)),
                                                      stamp, f'{vehicle}_camera_optical'))
            tf = TransformStamped()
            tf.header.stamp, tf.header.frame_id = stamp, self.datum.map_frame
            tf.child_frame_id = self.cfg.odom_frame or f'{vehicle}_camera_optical'
            q = out.pose.pose
            tf.transform.translation.x = q.position.x
            tf.transform.translation.y = q.position.y
            tf.transform.translation.z = q.position.z
            tf.transform.rotation = q.orientation
            tfs.append(tf)
        if tfs and self.tf_pub is not None:
            from tf2_msgs.msg import TFMessage
            self.tf_pub.publish(TFMessage(transforms=tfs))
        for vehicle in latest:
            mine = sorted((self.stamps[i], i) for i in poses
                          if self.vehicle_of.get(i) == vehicle and i in self.stamps)
            path = Path()
            path.header.frame_id = self.datum.map_frame
            path.header.stamp = ns_to_stamp(mine[-1][0])
            for ns, i in mine:
                ps = PoseStamped()
                ps.header.stamp, ps.header.frame_id = ns_to_stamp(ns), self.datum.map_frame
                ps.pose = matrix_to_pose(poses[i].T_map_cam)
                path.poses.append(ps)
            self.path_pubs[vehicle].publish(path)

    def _publish_status(self) -> None:
        from cvdsfm_ros.msg import MapperStatus
        s = MapperStatus()
        s.header.stamp = self.get_clock().now().to_msg()
        if self.mapper is None:
            s.state, s.message = 'not_built', 'mapping core not installed'
            s.mean_reprojection_error_px = float('nan')
        else:
            try:
                with self.lock:
                    st = dict(self.mapper.status())
            except Exception as e:  # noqa: BLE001 - the node never dies on data
                st = {'state': 'degraded', 'message': f'status unavailable: {e}'}
            s.images_received = int(st.get('received', 0))
            s.images_registered = int(st.get('registered', 0))
            s.images_prior_only = int(st.get('prior_only', 0))
            s.images_rejected = int(st.get('rejected', 0))
            s.images_waiting = int(st.get('waiting', 0))
            s.landmarks = int(st.get('landmarks', 0))
            s.mean_reprojection_error_px = float(st.get('mean_reprojection_px', float('nan')))
            s.last_update_s = float(st.get('last_update_s', 0.0))
            s.state = str(st.get('state', 'mapping'))
            s.message = str(st.get('message', ''))
        self.status_pub.publish(s)

    def save(self) -> None:
        """Save the map to save_dir (COLMAP model + graph)."""
        if self.mapper is None or not self.cfg.save_dir:
            return
        with self.lock:
            try:
                self.mapper.save(self.cfg.save_dir)
                self.get_logger().info(f'map saved to {self.cfg.save_dir}')
            except Exception as e:  # noqa: BLE001
                self.get_logger().error(f'saving the map failed: {e}')

    def close(self) -> None:
        """Save on shutdown when a save_dir is configured."""
        self.save()


def main(args: Optional[list] = None) -> int:
    """Run the mapper node."""
    return run_node(MapperNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
