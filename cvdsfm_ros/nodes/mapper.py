"""mapper: incremental mapping on iSAM2; publishes every localized camera in the geo frame.

Inputs: ImageFeatures and ImageMatches from the feature_matcher, CrossViewPrior from the
cross_view_prior node, NavSatFix (and Odometry when ``odom_topic`` is set) per vehicle.
Outputs, stamped with the image's stamp: CameraPose (camera optical frame, every refinement),
per vehicle the body pose as PoseWithCovarianceStamped and NavSatFix (each image once, see
:mod:`cvdsfm_ros.nodes.nav_output`) and a Path; TF map -> <vehicle>/base_link (or map -> odom,
REP-105), static earth -> map and <vehicle>/base_link -> <vehicle>/camera_optical; a throttled
latched PointCloud2 of the landmarks, a MapperStatus and /diagnostics.
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
import time
from typing import Any, Callable, Deque, Dict, List, Optional, Tuple

import numpy as np
from rclpy.node import Node

from cvdsfm_ros.core.config import ConfigError
from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.pipeline import attach_gps, gps_prior_observation
from cvdsfm_ros.nodes.common import (FEATURES_QOS, LATCHED_QOS, MATCHES_QOS, NAV_QOS,
                                     PRIORS_QOS, RELIABLE_QOS, SENSOR_QOS, declare_config,
                                     image_id, ns_to_stamp, run_node, stamp_to_ns,
                                     subscribe_vehicle_sensors, vehicle_topic)
from cvdsfm_ros.nodes.configs import DatumConfig, MapperNodeConfig, VehiclesConfig
from cvdsfm_ros.nodes.health import Diagnostics, Latency, Report
from cvdsfm_ros.nodes.inputs import features_problem
from cvdsfm_ros.nodes.vehicle_inputs import VehicleInputs
from cvdsfm_ros.nodes.nav_output import (NavGate, OdomBuffer, inflation_to_gate, odometry_matrix,
                                         transform_msg)
from cvdsfm_ros.nodes.pose_msgs import (camera_fix, matrix_to_pose, points_to_cloud,
                                        ros_covariance, static_datum_transform)

# After loading a map: how long after the first CameraPose subscriber matched the loaded poses
# go out, so that the subscribers starting with it match too (within republish_wait_s).
REPUBLISH_GRACE_S = 1.0
_MAX_NO_ESTIMATE = 1000  # "no estimate" answers kept for features still to come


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
                PoseWithCovarianceStamped, vehicle_topic(v, self.cfg.pose_topic), NAV_QOS)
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
            now = self.get_clock().now().to_msg()
            mounts = [transform_msg(self.vehicles.mount(v), now, self.vehicles.base_frame(v),
                                    self.vehicles.camera_frame(v)) for v in self.vehicles.names]
            self.tf_static_pub.publish(TFMessage(transforms=[static_datum_transform(
                self.frame, self.cfg.earth_frame, self.datum.map_frame, now)] + mounts))
        except ImportError:
            self.get_logger().warn('tf2_msgs is not installed: no TF output (poses, paths and '
                                   'fixes are still published)')
        # The mapper is touched by the step thread only, under this lock: the callbacks queue
        # what they received (self._inbox) and the step thread takes it in before each step.
        self.lock = threading.Lock()
        self._inbox: Deque[Callable[[], None]] = collections.deque()
        # images' features among the queued inputs (callbacks add, the step thread takes)
        self._images_queued = 0
        self._queued_lock = threading.Lock()
        self._wake = threading.Event()
        self._status: Dict[str, Any] = {}  # the mapper's status after the newest step
        self._save_due = False
        self.stamps: Dict[str, int] = {}
        self.vehicle_of: Dict[str, str] = {}
        self.nav_gate = NavGate()
        self._unposed: Dict[str, float] = {}  # images without a pose yet: arrival (monotonic)
        self._order_held: set = set()  # posed, waiting on the nav topics for older ones
        self.latency = Latency()
        self.image_fix: Dict[str, Any] = {}  # each image's GNSS fix, for the nav gate
        self.odom = OdomBuffer()
        self.nav_no_odom = 0
        self.nav_inflated = 0
        self.last_points_s = 0.0
        self.dirty = False
        self.mapper = None
        restored: Dict[str, Any] = {}
        try:
            from cvdsfm_ros.core.mapping import Mapper, MapperConfig
            self.mapper_cfg = declare_config(self, MapperConfig, 'mapping.',
                                             on_change=self._set_mapping)
            if not self.cfg.load_dir:
                self.mapper = Mapper(self.mapper_cfg)
        except ConfigError:  # a bad parameter value: the node refuses to start
            raise
        except Exception as e:  # noqa: BLE001 - report and stay up, publishing nothing false
            self.mapper = None
            self.get_logger().error(f'mapping core unavailable ({e}): publishing nothing')
        else:
            if self.cfg.load_dir:  # a map that cannot be read stops the node (ConfigError)
                restored = self._load_map(Mapper)
            self._rotate_save_dir()
            # behind the input, global updates wait longer; far behind, they leave their
            # extra iSAM2 steps to idle time
            self.mapper.state.input_waiting = self._input_waiting
            self.mapper.state.images_waiting = self._images_waiting
            # a registered image goes out at once, before a global update that may follow
            self.mapper.on_registered = self._publish_registered
        self.create_subscription(ImageFeatures, self.cfg.features_topic, self._on_features,
                                 FEATURES_QOS)
        self.create_subscription(ImageMatches, self.cfg.matches_topic, self._on_matches,
                                 MATCHES_QOS)
        self.create_subscription(CrossViewPrior, self.cfg.prior_topic, self._on_prior,
                                 PRIORS_QOS)
        self.inputs = VehicleInputs(self.get_logger(), self.vehicles, self.frame)
        self.rejects, self.errors = self.inputs.rejects, self.inputs.errors
        self.fixes, self.headings = self.inputs.fixes, self.inputs.headings
        self.gps_fallback: Dict[str, Tuple[float, Any]] = {}
        self.have_prior: set = set()
        # images cross_view_prior said "no estimate" for before their features came (an
        # ordered set: the oldest go first when it is full)
        self.no_estimate: Dict[str, bool] = {}
        subscribe_vehicle_sensors(self, self.vehicles, self.fixes, self.headings, self._on_info,
                                  heights=self.inputs.heights)
        for v in self.vehicles.names:
            if self.cfg.odom_topic:
                from nav_msgs.msg import Odometry
                self.create_subscription(Odometry, vehicle_topic(v, self.cfg.odom_topic),
                                         lambda m, v=v: self._on_odom(v, m), SENSOR_QOS)
        # Mapping steps run on a thread of their own: the executor keeps taking messages,
        # service and parameter requests while an update runs.
        self._stop_steps = threading.Event()
        self._step_thread = threading.Thread(target=self._step_loop, name='mapper_steps',
                                             daemon=True)
        self.create_timer(1.0, self.errors.guarded(self._publish_status, 'publishing the status'))
        self.diagnostics = Diagnostics(self, 1.0, self._health)
        self.gps_fallback.update(restored.get('gps_fallback', {}))
        self.have_prior.update(restored.get('have_prior', ()))
        # a map loaded from save_dir is on disk already; one loaded elsewhere is copied there
        same = bool(self.cfg.load_dir) and bool(self.cfg.save_dir) and \
            os.path.realpath(self.cfg.load_dir) == os.path.realpath(self.cfg.save_dir)
        self._saved_revision = self.mapper.revision() \
            if self.mapper is not None and (same or not self.cfg.load_dir) else None
        self._republish_timer = None
        if self.cfg.load_dir and self.mapper is not None:
            self._republish_deadline = time.monotonic() + self.cfg.republish_wait_s
            self._first_matched = None  # when the first CameraPose subscriber matched
            self._republish_timer = self.create_timer(
                0.2, self.errors.guarded(self._republish_loaded, 'republishing the loaded map'))
        if self.cfg.save_period_s > 0 and self.cfg.save_dir:
            self.create_timer(self.cfg.save_period_s, self._request_save)
        self._refresh_status()
        self._step_thread.start()
        self.get_logger().info(f'ready: vehicles {", ".join(self.vehicles.names)}, datum '
                               f'{self.datum.lat_deg:.6f}, {self.datum.lon_deg:.6f}')

    # --- inputs ---------------------------------------------------------------------------
    def _post(self, apply: Callable[[], None]) -> None:
        """Queue an input for the step thread and wake it (callbacks never take the lock)."""
        self._inbox.append(apply)
        self._wake.set()

    def _input_waiting(self) -> bool:
        """Whether inputs came while a step runs (read by the mapper in its step)."""
        return bool(self._inbox)

    def _images_waiting(self) -> int:
        """Return how many images' features wait among the queued inputs."""
        return self._images_queued

    def _count_image(self, delta: int) -> None:
        with self._queued_lock:
            self._images_queued += delta

    def _take_inputs(self) -> None:
        """Apply the queued inputs to the mapper (step thread, under the lock)."""
        while self._inbox:
            apply = self._inbox.popleft()
            try:
                apply()
            except Exception as e:  # noqa: BLE001 - one bad input must not stop the others
                self.errors.record(e, 'taking in an input')

    def _on_features(self, msg: Any) -> None:
        if self.mapper is None:
            return
        from cvdsfm_ros.core.mapping import ImageObservation
        arrived_s = time.monotonic()
        vehicle = msg.vehicle
        self._take_sensors(vehicle, msg.fix, msg.heading)
        try:
            kp = np.frombuffer(msg.keypoints, np.float32).reshape(-1, 2).astype(float)
            problem = features_problem(msg, kp, self.kinds)
            if problem is None:
                intr = self.inputs.intrinsics.get(vehicle)
                if intr is not None and (intr.width_px, intr.height_px) != (
                        int(msg.image_width), int(msg.image_height)):
                    intr = None  # the calibration is of another image size
                stamp_ns = stamp_to_ns(msg.header.stamp)
                h = self.headings.nearest(vehicle, stamp_ns)
                measured = h is not None and h.elevation_deg is not None  # the IMU's tilt
                kind = self.kinds[vehicle]  # a drone's height above the ground, where measured
                agl = self.inputs.heights.nearest(vehicle, stamp_ns) if kind == 'aerial' else None
                obs = ImageObservation(
                    image_id=msg.image_id, vehicle=vehicle, kind=kind,
                    stamp_ns=stamp_ns, intrinsics=intr,
                    width_px=int(msg.image_width), height_px=int(msg.image_height),
                    keypoints=kp, pitch_down_deg=-h.elevation_deg if measured else
                    self.vehicles.pitch_down_deg(vehicle),
                    roll_deg=h.roll_deg if measured else None, attitude_measured=measured,
                    altitude_agl_m=agl)
        except (ValueError, TypeError) as e:
            problem = ('malformed', str(e))
        if problem is not None:
            self.rejects.refuse('features', f'features of {msg.image_id}', problem)
            return
        fix = self.fixes.nearest(vehicle, obs.stamp_ns, self.cfg.fix_max_age_s)
        self._count_image(1)
        self._post(lambda: self._add_image(obs, fix, arrived_s))

    def _take_sensors(self, vehicle: str, fixes: Any, headings: Any) -> None:
        """Buffer the fix and heading a front end sent with an image (unless known already).

        On one host they are the copies of what came on the sensor topics; from another host
        they are what those best-effort topics may have lost on the way (a link outage).
        """
        if vehicle not in self.kinds:
            return
        for f in fixes:
            self.fixes.add(vehicle, f)
        for h in headings:
            self.headings.add(vehicle, h)

    def _gps_prior(self, iid: str) -> Any:
        """Return the GPS prior of an image from the fix nearest its stamp (None: no fix)."""
        vehicle, stamp_ns = self.vehicle_of[iid], self.stamps[iid]
        position, sigma = self._gps_of(vehicle, stamp_ns)
        h = self.headings.nearest(vehicle, stamp_ns)
        return gps_prior_observation(iid, position, sigma, None if h is None else h.yaw_rad,
                                     None if h is None else h.sigma_rad)

    def _add_image(self, obs: Any, fix: Any, arrived_s: float) -> None:
        self._count_image(-1)
        iid = obs.image_id
        if iid in self.stamps:
            self.rejects.refuse('features', f'features of {iid}',
                                ('repeated image', 'the image is in the map already'))
            return
        self.stamps[iid] = obs.stamp_ns
        self.vehicle_of[iid] = obs.vehicle
        self.latency.arrived(iid, obs.stamp_ns, arrived_s)
        self._unposed[iid] = arrived_s
        self.mapper.add_image(obs)
        self.dirty = True
        if fix is not None:
            self.image_fix[iid] = fix
        if self.cfg.use_gps and iid not in self.have_prior:
            # the GPS prior is made when the wait is over: the fix may come after the features;
            # no wait where cross_view_prior has said "no estimate" already
            wait = 0.0 if self.no_estimate.pop(iid, False) else self.cfg.prior_wait_s
            self.gps_fallback[iid] = (arrived_s + wait, None)

    def _on_info(self, vehicle: str, msg: Any) -> None:
        self.inputs.camera_info(vehicle, msg)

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
            self.rejects.reject('matches: array lengths differ',
                                f'matches {msg.image_id_a}-{msg.image_id_b}: index and inlier '
                                'arrays differ in length')
            return
        pairs = np.stack([a, b], 1).astype(np.int64)
        self._post(lambda: self._add_matches(msg.image_id_a, msg.image_id_b, pairs, inl))

    def _add_matches(self, id_a: str, id_b: str, pairs: np.ndarray, inl: np.ndarray) -> None:
        try:
            self.mapper.add_matches(id_a, id_b, pairs, inl)
        except (KeyError, ValueError, IndexError) as e:
            self.rejects.reject('matches: inconsistent', f'matches {id_a}-{id_b}: {e}')
            return
        self.dirty = True

    def _on_prior(self, msg: Any) -> None:
        if self.mapper is None:
            return
        if not msg.valid:  # "no estimate": the image's GPS fallback need not wait any longer
            self._take_sensors(msg.vehicle, msg.fix, ())
            iid = msg.image_id
            self._post(lambda: self._no_estimate(iid, time.monotonic()))
            return
        from cvdsfm_ros.core.mapping import PriorObservation
        cov = np.asarray(msg.covariance, float).reshape(3, 3)
        if not np.isfinite([msg.x_m, msg.y_m, msg.yaw_rad, msg.confidence]).all() or \
                not np.isfinite(cov).all() or np.linalg.eigvalsh(cov).min() <= 0:
            self.rejects.reject('prior: not finite or covariance not positive',
                                f'prior of {msg.image_id}: non-finite values or a covariance '
                                'that is not positive definite')
            return
        prior = PriorObservation(image_id=msg.image_id, x_m=msg.x_m, y_m=msg.y_m,
                                 yaw_rad=msg.yaw_rad, covariance=cov,
                                 confidence=float(msg.confidence))
        self._take_sensors(msg.vehicle, msg.fix, ())
        if self.cfg.use_gps:
            attach_gps(prior, *self._gps_of(msg.vehicle, stamp_to_ns(msg.header.stamp)))
        self._post(lambda: self._add_prior(prior))

    def _no_estimate(self, iid: str, now: float) -> None:
        """Make an image's GPS fallback due now: cross_view_prior had no estimate for it."""
        if iid in self.have_prior:
            return
        if iid in self.gps_fallback:
            deadline, prior = self.gps_fallback[iid]
            self.gps_fallback[iid] = (min(deadline, now), prior)
        elif iid not in self.stamps:  # its features are still to come
            self.no_estimate[iid] = True
            while len(self.no_estimate) > _MAX_NO_ESTIMATE:  # features that never came
                del self.no_estimate[next(iter(self.no_estimate))]

    def _add_prior(self, prior: Any) -> None:
        self.have_prior.add(prior.image_id)
        self.gps_fallback.pop(prior.image_id, None)
        self.mapper.add_prior(prior)
        self.dirty = True

    # --- optimization and outputs ---------------------------------------------------------
    def _set_mapping(self, cfg: Any) -> None:
        """Apply mapping.* set at runtime: thresholds and weights read at each use.

        The fields that shape the map's structures (read_only) cannot be set. The config is
        swapped without the step lock, so a parameter request never waits for a global update;
        a step under way may see the new values from its next read on.
        """
        self.mapper_cfg = cfg
        mapper = self.mapper
        if mapper is not None:
            mapper.state.cfg = cfg
        self.get_logger().info('mapping parameters changed at runtime')

    def _step_loop(self) -> None:
        """Step when inputs come (a burst at a time), and after idle_step_after_s without.

        Saves run here too, between two steps: a save requested while a global update runs
        waits for it without blocking the executor.
        """
        while not self._stop_steps.is_set():
            if self._wake.wait(self.cfg.idle_step_after_s) and self.cfg.step_gather_s > 0:
                self._stop_steps.wait(self.cfg.step_gather_s)  # the rest of the burst
            self._wake.clear()
            if self._stop_steps.is_set():
                break
            try:
                self._step()
            except Exception as e:  # noqa: BLE001 - the step thread must not die
                self.errors.record(e, 'mapper step loop')
            if self._save_due:
                self._save_due = False
                self.save()

    def _request_save(self) -> None:
        """Ask the step thread for a save (the timer never waits for a step)."""
        self._save_due = True
        self._wake.set()

    def _refresh_status(self) -> None:
        """Keep the mapper's status for the timers (call with the lock or before any step)."""
        if self.mapper is None:
            return
        try:
            st = dict(self.mapper.status())
        except Exception as e:  # noqa: BLE001 - the node never dies on data
            st = {'state': 'degraded', 'message': f'status unavailable: {e}'}
        st['gps_fallbacks_waiting'] = len(self.gps_fallback)
        # final for its input: nothing for an idle step to do, no input or fallback waiting
        st['settled'] = bool(st.get('settled')) and not self._inbox and not self.gps_fallback
        self._status = st

    def _step(self) -> None:
        if self.mapper is None:
            return
        now = time.monotonic()
        with self.lock:
            self._take_inputs()
            for iid, (deadline, prior) in list(self.gps_fallback.items()):
                if now >= deadline:
                    del self.gps_fallback[iid]
                    prior = prior or self._gps_prior(iid)
                    if prior is None:  # no fix near its stamp: nothing to place it with
                        self.rejects.refuse('features', f'GPS fallback of {iid}',
                                            ('no fix', 'no cross-view prior and no fix within '
                                             'fix_max_age_s of the image'))
                        continue
                    self.mapper.add_prior(prior)
                    self.dirty = True
            if not self.dirty and not self.mapper.has_idle_work():
                # idle, nothing deferred to flush or relinearize: only the nav topics' held
                # images may be due (their older ones' wait is over)
                poses = {i: self.mapper.pose(i, with_covariance=False)
                         for i in self._order_held}
                poses = {i: p for i, p in poses.items() if p is not None}
                if not poses:
                    return
                changed = {}
            else:
                poses = None
        if poses is not None:
            try:
                self._publish_poses(poses, changed)
            except Exception as e:  # noqa: BLE001 - the node never dies on data
                self.errors.record(e, 'publishing poses')
            return
        with self.lock:
            self.dirty = False
            try:
                res = self.mapper.step()
                self._log_if_slow(res)
                changed = res.changed
                poses = self.mapper.poses(with_covariance=False)
                poses.update(changed)
                held = {i: self.mapper.pose(i) for i in self.nav_gate.held()
                        if i in poses and i not in changed}
                poses.update({i: p for i, p in held.items() if p is not None})
            except Exception as e:  # noqa: BLE001 - the node never dies on data
                self.errors.record(e, 'mapper step')
                return
            finally:
                self._refresh_status()
        try:
            self._publish_poses(poses, changed)
        except Exception as e:  # noqa: BLE001 - the node never dies on data
            self.errors.record(e, 'publishing poses')
        now = time.monotonic()
        if now - self.last_points_s >= self.cfg.points_period_s:
            self.last_points_s = now
            try:
                with self.lock:
                    pts = self.mapper.landmarks()
            except Exception as e:  # noqa: BLE001
                self.errors.record(e, 'landmarks')
                return
            self.points_pub.publish(points_to_cloud(
                pts, self.datum.map_frame, self.get_clock().now().to_msg()))

    def _log_if_slow(self, res: Any) -> None:
        """Log a step slower than slow_step_log_s with its phases (the node stalls that long)."""
        if not self.cfg.slow_step_log_s or res.duration_s < self.cfg.slow_step_log_s:
            return
        from cvdsfm_ros.core.mapping.mapper import phases_text
        phases = phases_text(res.phases_s)
        self.get_logger().info(
            f'slow {"idle " if res.idle else ""}step: {res.duration_s:.2f} s, '
            f'{len(res.registered)} registered, {self.mapper.state.graph.num_isam_poses()} '
            f'poses in iSAM2, {len(self._inbox)} inputs waiting; s: {phases}')

    def _publish_registered(self, iid: str, p: Any) -> None:
        """Publish an image the step has just registered (step thread, the lock held).

        Its CameraPose and, once its vehicle's older images have a pose, its nav messages go
        out now; the rest of the step (a global update may follow) publishes what moved.
        """
        try:
            self._publish_poses({iid: p}, {iid: p}, locked=True)
        except Exception as e:  # noqa: BLE001 - the node never dies on data
            self.errors.record(e, 'publishing poses')

    def _publish_poses(self, poses: Dict[str, Any], changed: Any, locked: bool = False) -> None:
        """Publish what changed: camera poses and paths always, new images on the nav topics.

        See :mod:`cvdsfm_ros.nodes.nav_output` for the contract of each topic. ``locked``:
        the caller holds the step lock (and ``poses`` may be some images only: no paths).
        """
        from cvdsfm_ros.msg import CameraPose
        ids = [i for i in (list(poses) if changed is None else list(changed))
               if poses.get(i) is not None and i in self.stamps]
        now_s, ros_now_ns = time.monotonic(), self.get_clock().now().nanoseconds
        for iid in ids:
            self.latency.posed(iid, now_s, ros_now_ns)
            p = poses[iid]
            vehicle = self.vehicle_of.get(iid, '')
            msg = CameraPose()
            msg.header.stamp = ns_to_stamp(self.stamps[iid])
            msg.header.frame_id = self.datum.map_frame
            msg.image_id, msg.vehicle = iid, vehicle
            msg.kind = 1 if self.kinds.get(vehicle) == 'aerial' else 0
            msg.mode = {'prior_only': CameraPose.MODE_PRIOR_ONLY,
                        'localized': CameraPose.MODE_LOCALIZED}.get(p.mode,
                                                                    CameraPose.MODE_REGISTERED)
            msg.pose.pose = matrix_to_pose(p.T_map_cam)
            msg.pose.covariance = ros_covariance(p.cov6)
            msg.num_observations = int(p.num_observations)
            self.camera_pose_pub.publish(msg)
        new = self.nav_gate.take([(self.stamps[i], i, self.vehicle_of.get(i, ''))
                                  for i in self._in_order(ids, poses, partial=locked)
                                  if self.vehicle_of.get(i) in self.pose_pubs],
                                 lambda i: i in poses and self._fix_inflation(i, poses[i]) == 1.0,
                                 time.monotonic(), self.cfg.nav_hold_s)
        tfs = []
        for ns, iid, vehicle in new:
            if iid not in poses:
                continue
            p = poses[iid]
            if p.cov6 is None:  # held on the nav topics since its last change: its marginal now
                with contextlib.nullcontext() if locked else self.lock:
                    p = self.mapper.pose(iid) or p
            tf = self._publish_nav(vehicle, ns, p)
            if tf is not None:
                tfs.append(tf)
        if tfs and self.tf_pub is not None:
            from tf2_msgs.msg import TFMessage
            self.tf_pub.publish(TFMessage(transforms=tfs))
        if locked:
            return
        for vehicle in sorted({self.vehicle_of.get(i) for i in ids} & set(self.path_pubs)):
            self._publish_path(vehicle, poses)

    def _in_order(self, ids: List[str], poses: Dict[str, Any],
                  partial: bool = False) -> List[str]:
        """Return the posed images the nav topics may take now, holding the rest.

        An image waits while an older image of its vehicle has no pose yet, for at most
        nav_order_wait_s from that one's arrival: the nav topics take each vehicle's images in
        stamp order, so one that went out first would make the older one late (dropped).
        With ``partial`` (``poses`` holds some images only) the held images not among them stay
        held; otherwise a held image without a pose is let go, as before.
        """
        now = time.monotonic()
        for iid in [i for i in self._unposed if i in poses or
                    now - self._unposed[i] > self.cfg.nav_order_wait_s]:
            del self._unposed[iid]
        oldest: Dict[str, int] = {}
        for iid in self._unposed:
            v = self.vehicle_of.get(iid, '')
            oldest[v] = min(oldest.get(v, self.stamps[iid]), self.stamps[iid])
        out, held = [], set()
        for iid in dict.fromkeys(list(ids) + sorted(self._order_held)):
            if iid not in poses:  # ``partial``: some images only, the others stay held
                if partial and iid in self._order_held:
                    held.add(iid)
                continue
            v = self.vehicle_of.get(iid, '')
            (held.add if v in oldest and self.stamps[iid] > oldest[v] else out.append)(iid)
        self._order_held = held
        return out

    def _fix_inflation(self, iid: str, p: Any) -> float:
        """Return the factor (>= 1) the pose covariance needs to agree with the image's fix.

        The squared Mahalanobis distance of the horizontal difference between pose and GNSS
        fix, both covariances together, must be at most nav_gps_gate; when it is not, the pose
        covariance is scaled up until it is (without a fix or a known covariance: 1).
        """
        if self.cfg.nav_gps_gate <= 0:
            return 1.0
        fix = self.image_fix.get(iid) or self.fixes.nearest(
            self.vehicle_of.get(iid, ''), self.stamps[iid], self.cfg.fix_max_age_s)
        cov = np.reshape(ros_covariance(p.cov6), (6, 6))[:2, :2]
        if fix is None or not np.all(np.diag(cov) > 0):
            return 1.0
        self.image_fix[iid] = fix
        d = np.asarray(p.T_map_cam, float)[:2, 3] - fix.enu_m[:2]
        fix_cov = np.eye(2) * fix.sigma_h_m ** 2
        return inflation_to_gate(d, cov, fix_cov, self.cfg.nav_gps_gate)

    def _body(self, vehicle: str, p: Any) -> Any:
        """Return (T_map_base, ROS 6x6 covariance list) of a camera pose."""
        from cvdsfm_ros.core.frames import body_pose
        cov = np.reshape(ros_covariance(p.cov6), (6, 6))
        known = bool(np.all(np.diag(cov) > 0))
        T, cov_b = body_pose(p.T_map_cam, cov if known else None,  # noqa: N806
                             self.vehicles.mount(vehicle))
        return T, ros_covariance(cov_b)

    def _publish_nav(self, vehicle: str, stamp_ns: int, p: Any) -> Optional[Any]:
        """Publish one image's body pose and fix; return its TF (map -> base or map -> odom)."""
        from geometry_msgs.msg import PoseWithCovarianceStamped
        stamp = ns_to_stamp(stamp_ns)
        T, cov = self._body(vehicle, p)  # noqa: N806
        k = self._fix_inflation(image_id(vehicle, stamp_ns), p)
        if k > 1.0:
            self.nav_inflated += 1
            cov = [float(v) * k for v in cov]
        out = PoseWithCovarianceStamped()
        out.header.stamp, out.header.frame_id = stamp, self.datum.map_frame
        out.pose.pose = matrix_to_pose(T)
        out.pose.covariance = cov
        self.pose_pubs[vehicle].publish(out)
        base = self.vehicles.base_frame(vehicle)
        self.fix_pubs[vehicle].publish(camera_fix(self.frame, T, np.reshape(cov, (6, 6)),
                                                  stamp, base))
        if not self.cfg.odom_topic:
            return transform_msg(T, stamp, self.datum.map_frame, base)
        odom = self.odom.at(vehicle, stamp_ns, self.cfg.odom_max_gap_s)
        if odom is None:  # no odometry at that instant: no map -> odom for this image
            self.nav_no_odom += 1
            return None
        T_odom_base, odom_frame = odom  # noqa: N806
        return transform_msg(T @ np.linalg.inv(T_odom_base), stamp, self.datum.map_frame,
                             odom_frame)

    def _publish_path(self, vehicle: str, poses: Dict[str, Any]) -> None:
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path
        mine = sorted((self.stamps[i], i) for i in poses
                      if self.vehicle_of.get(i) == vehicle and i in self.stamps)
        if not mine:
            return
        path = Path()
        path.header.frame_id = self.datum.map_frame
        path.header.stamp = ns_to_stamp(mine[-1][0])
        for ns, i in mine:
            ps = PoseStamped()
            ps.header.stamp, ps.header.frame_id = ns_to_stamp(ns), self.datum.map_frame
            ps.pose = matrix_to_pose(self._body(vehicle, poses[i])[0])
            path.poses.append(ps)
        self.path_pubs[vehicle].publish(path)

    def _on_odom(self, vehicle: str, msg: Any) -> None:
        T = odometry_matrix(msg)  # noqa: N806
        if not np.isfinite(T).all():
            self.rejects.refuse('odom', f'odometry of {vehicle}', ('non-finite', 'NaN or inf'))
            return
        self.odom.add(vehicle, stamp_to_ns(msg.header.stamp), T,
                      msg.header.frame_id or f'{vehicle}/odom')

    def _publish_status(self) -> None:
        from cvdsfm_ros.msg import MapperStatus
        s = MapperStatus()
        s.header.stamp = self.get_clock().now().to_msg()
        if self.mapper is None:
            s.state, s.message = 'not_built', 'mapping core not installed'
            s.mean_reprojection_error_px = float('nan')
        else:
            st = self._status  # as of the newest step: never waits for one
            s.images_received = int(st.get('received', 0))
            s.images_registered = int(st.get('registered', 0))
            s.images_prior_only = int(st.get('prior_only', 0))
            s.images_localized = int(st.get('localized', 0))
            lat = self.latency.summary()
            s.latency_p50_s, s.latency_p95_s = lat['latency_p50_s'], lat['latency_p95_s']
            s.images_rejected = int(st.get('rejected', 0))
            s.images_waiting = int(st.get('waiting', 0))
            s.landmarks = int(st.get('landmarks', 0))
            s.mean_reprojection_error_px = float(st.get('mean_reprojection_px', float('nan')))
            s.last_update_s = float(st.get('last_update_s', 0.0))
            s.settled = bool(st.get('settled', False))
            s.state = str(st.get('state', 'mapping'))
            s.message = str(st.get('message', ''))
            s.errors = int(st.get('errors', 0)) + self.errors.total
            s.last_error = self.errors.last or str(st.get('last_error', ''))
        s.inputs_rejected = self.rejects.total
        self.status_pub.publish(s)

    def _health(self) -> List[Report]:
        if self.mapper is None:
            return [('mapping', {}, {}, 'mapping core unavailable')]
        from cvdsfm_ros.core.mapping.mapper import phases_text
        st = self._status  # as of the newest step: never waits for one
        values = {k: st.get(k) for k in ('received', 'registered', 'prior_only', 'localized',
                                         'waiting', 'landmarks', 'pieces', 'global_updates',
                                         'global_updates_behind_input', 'batch_updates',
                                         'priors_overruled', 'gps_outliers', 'state',
                                         'gps_fallbacks_waiting')}
        values.update(step_s=float(st.get('last_update_s', 0.0)),
                      inputs_queued=len(self._inbox), nav_late=self.nav_gate.late,
                      nav_covariance_inflated=self.nav_inflated,
                      nav_without_odometry=self.nav_no_odom,
                      rejected_by_reason=self.rejects.snapshot(),
                      last_error=self.errors.last or st.get('last_error') or 'none',
                      seconds_in_phases=phases_text(st.get('phase_totals_s') or {}),
                      **self.latency.summary())
        rising = {'rejected': self.rejects.total,
                  'errors': int(st.get('errors', 0)) + self.errors.total,
                  'gtsam_failures': int(st.get('gtsam_failures', 0))}
        return [('mapping', values, rising, '')]

    def save(self) -> None:
        """Save the map to save_dir atomically if it changed since the last save.

        With it goes what the node needs to continue: which images have a cross-view prior and
        the GPS priors still waiting for one (image stamps and vehicles are in the map).
        """
        if self.mapper is None or not self.cfg.save_dir:
            return
        t0 = time.monotonic()
        with self.lock:
            revision = self.mapper.revision()
            if revision == self._saved_revision:
                return
            try:
                self.mapper.save(self.cfg.save_dir, self._node_state())
            except Exception as e:  # noqa: BLE001 - keep mapping; the last save stays whole
                self.get_logger().error(f'saving the map to {self.cfg.save_dir} failed (the '
                                        f'previous save is kept): {e}')
                return
            self._saved_revision = revision
            st = self.mapper.status()
        self.get_logger().info(f'map saved to {self.cfg.save_dir} ({st["received"]} images, '
                               f'{st["registered"]} registered, '
                               f'{time.monotonic() - t0:.2f} s)')

    def close(self) -> None:
        """Stop the mapping steps (the one running finishes), take the inputs, then save."""
        self._stop_steps.set()
        self._wake.set()
        self._step_thread.join(60.0)
        if self.mapper is not None:
            with self.lock:
                self._take_inputs()
        self.save()

    def _node_state(self) -> Dict[str, Any]:
        """Return the node's own state saved with the map (JSON-able)."""
        from cvdsfm_ros.core.mapping.persistence import prior_to_json
        now = time.monotonic()
        fallback = [(iid, deadline, p or self._gps_prior(iid))
                    for iid, (deadline, p) in self.gps_fallback.items()]
        return {'have_prior': sorted(self.have_prior),
                'gps_fallback': [[iid, max(0.0, deadline - now), prior_to_json(p)]
                                 for iid, deadline, p in fallback if p is not None]}

    def _load_map(self, mapper_cls: Any) -> Dict[str, Any]:
        """Load load_dir into self.mapper; return the node state saved with it.

        Raises ConfigError (the node exits with status 2) naming the file that is missing or
        corrupt.
        """
        from cvdsfm_ros.core.config import ConfigError
        from cvdsfm_ros.core.mapping import persistence
        d = self.cfg.load_dir
        try:
            self.mapper = mapper_cls.load(d, self.mapper_cfg)
            extra = persistence.load_extra(d)
        except persistence.MapFormatError as e:
            raise ConfigError(f'cannot load the map: {e}') from None
        except Exception as e:  # noqa: BLE001 - any failure to read it is fatal
            raise ConfigError(f'cannot load the map in {d}: {type(e).__name__}: {e}') from None
        now = time.monotonic()
        try:
            fallback = {str(iid): (now + float(wait), persistence.prior_from_json(iid, p))
                        for iid, wait, p in extra.get('gps_fallback', [])}
            have = {str(i) for i in extra.get('have_prior', [])}
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f'cannot load the map: {os.path.join(d, persistence.EXTRA)}: bad '
                              f'content ({type(e).__name__}: {e})') from None
        for iid, o in self.mapper.observations().items():
            self.stamps[iid] = int(o.stamp_ns)
            self.vehicle_of[iid] = o.vehicle
        # Those images were measurements already: the nav topics go on after the newest of them
        # (their poses are published again on CameraPose and the paths, see _republish_loaded).
        self.nav_gate.mark_published([(self.stamps[i], i, self.vehicle_of[i])
                                      for i in self.stamps])
        st = self.mapper.status()
        self.get_logger().info(f'loaded the map in {d}: {st["received"]} images, '
                               f'{st["registered"]} registered, {len(fallback)} GPS priors '
                               'waiting')
        return {'gps_fallback': fallback, 'have_prior': have}

    def _rotate_save_dir(self) -> None:
        """Move a map already in save_dir to <save_dir>.<UTC time>, unless it was loaded."""
        from cvdsfm_ros.core.config import ConfigError
        from cvdsfm_ros.core.mapping import persistence
        save, load = self.cfg.save_dir, self.cfg.load_dir
        if not save or (load and os.path.realpath(save) == os.path.realpath(load)):
            return
        try:
            moved = persistence.rotate(save)
        except (persistence.MapFormatError, OSError) as e:
            raise ConfigError(f'save_dir: {e}') from None
        if moved is not None:
            self.get_logger().warn(f'save_dir {save} held a map: moved it to {moved}')

    def _republish_loaded(self) -> None:
        """Publish every pose of the loaded map once CameraPose has subscribers (or in time).

        The first subscriber to match is often one of the graph's own nodes (the
        cross_view_prior's map poses); the others that start with it match within a moment,
        so the poses go out ``REPUBLISH_GRACE_S`` after the first one matched.
        """
        if self._republish_timer is None:
            return
        now = time.monotonic()
        if self.camera_pose_pub.get_subscription_count() > 0 and self._first_matched is None:
            self._first_matched = now
        if now < self._republish_deadline and (
                self._first_matched is None or now - self._first_matched < REPUBLISH_GRACE_S):
            return
        self.destroy_timer(self._republish_timer)
        self._republish_timer = None
        try:
            with self.lock:
                poses = self.mapper.poses()
            self._publish_poses(poses, None)
        except Exception as e:  # noqa: BLE001 - the node never dies on data
            self.get_logger().error(f'publishing the loaded poses failed: {e}')
            return
        self.get_logger().info(f'published the {len(poses)} poses of the loaded map again')


def main(args: Optional[list] = None) -> int:
    """Run the mapper node."""
    return run_node(MapperNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
