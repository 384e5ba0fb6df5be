"""feature_matcher: extracts features of every vehicle's images and matches them to earlier ones.

Images come from ``/<vehicle>/<image_topic>`` (Image, or CompressedImage when configured).
Candidate pairs for a new image are chosen by position (GPS / cross-view prior) and viewing
direction, at most k per image; matches are verified geometrically before they are published,
with their inlier count, because the mapper's prior weights depend on it.
"""

from __future__ import annotations

import collections
import threading
from typing import Any, Deque, List, Optional, Tuple

import numpy as np
from rclpy.node import Node

from cvdsfm_ros.core.config import ConfigError
from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.nodes.common import (FEATURES_QOS, MATCHES_QOS, RELIABLE_QOS, declare_config,
                                     image_id, run_node, served_vehicles, stamp_to_ns,
                                     subscribe_vehicle_sensors)
from cvdsfm_ros.nodes.configs import (DatumConfig, FeatureMatcherNodeConfig, TerrainConfig,
                                      VehiclesConfig)
from cvdsfm_ros.nodes.health import Diagnostics, Report, worker_values
from cvdsfm_ros.nodes.vehicle_inputs import NodeTerrain, VehicleInputs
from cvdsfm_ros.nodes.worker import BoundedWorker

_GEOMETRY = {'none': 0, 'homography': 1, 'essential': 2, 'fundamental': 3}


def wire_descriptors(descriptors: np.ndarray, compact: bool = True) -> np.ndarray:
    """Return descriptors as they go on the wire.

    OpenCV's SIFT descriptors are integers 0-255 held as float32: as uint8 they are a quarter
    of the bytes (1300 keypoints: 666 -> 166 KB of descriptors per image), exactly. Other float
    descriptors (DISK, ALIKED, XFeat: unit vectors) go as float16 when ``compact``: half the
    bytes, each component within 2**-11 of its value relative to it, which leaves the matches
    of the receiving instance's matcher all but unchanged (see the feature tests). Without
    ``compact`` they go as given.
    """
    d = np.ascontiguousarray(descriptors)
    if d.dtype == np.float32 and d.size and d.min() >= 0.0 and d.max() <= 255.0 and \
            np.array_equal(d, np.round(d)):
        return d.astype(np.uint8)
    if compact and d.dtype == np.float32 and d.size and np.abs(d).max() < 6.0e4:
        return d.astype(np.float16)
    return d


class _SeenImages:
    """The earlier images candidate for pairs: at most ``capacity``, the oldest forgotten first.

    Forgetting the oldest keeps memory flat on endless streams; an image can then no longer
    pair with ones older than the last ``capacity`` images (with several vehicles, a place
    revisited after that long is matched through the mapper's own tracks only).
    """

    def __init__(self, capacity: int) -> None:
        self.items: Deque[Any] = collections.deque(maxlen=int(capacity))
        self.forgotten = 0

    def __len__(self) -> int:
        return len(self.items)

    def snapshot(self) -> List[Any]:
        """Return the kept images, oldest first."""
        return list(self.items)

    def add(self, seen: Any) -> bool:
        """Keep ``seen``, forgetting the oldest when full; True on the first image forgotten."""
        full = len(self.items) == self.items.maxlen
        self.items.append(seen)
        self.forgotten += int(full)
        return full and self.forgotten == 1


class FeatureMatcher(Node):
    """Extract, select pairs, match, verify, publish."""

    def __init__(self, **node_options: Any) -> None:
        super().__init__('feature_matcher', **node_options)
        self.cfg = declare_config(self, FeatureMatcherNodeConfig)
        self.vehicles = declare_config(self, VehiclesConfig, 'vehicles.')
        self.datum = declare_config(self, DatumConfig, 'datum.')
        self.frame = LocalFrame(Datum(self.datum.lat_deg, self.datum.lon_deg, self.datum.alt_m))
        self.terrain = NodeTerrain(declare_config(self, TerrainConfig, 'terrain.'), self.frame)
        from cvdsfm_ros.msg import FrontendStatus, ImageFeatures, ImageMatches
        self.features_pub = self.create_publisher(ImageFeatures, self.cfg.features_topic,
                                                  FEATURES_QOS)
        self.peer_features_pub = self.create_publisher(ImageFeatures,
                                                       self.cfg.peer_features_topic, FEATURES_QOS)
        self.matches_pub = self.create_publisher(ImageMatches, self.cfg.matches_topic,
                                                 MATCHES_QOS)
        self.status_pub = self.create_publisher(FrontendStatus, self.cfg.status_topic,
                                                RELIABLE_QOS)
        self.pipeline = None
        self.front = None  # the front end, when its pipeline loads
        self.feature_cfg = None
        self.lock = threading.Lock()
        self.seen = _SeenImages(self.cfg.max_kept_images)
        self.inputs = VehicleInputs(self.get_logger(), self.vehicles, self.frame)
        self.rejects, self.errors = self.inputs.rejects, self.inputs.errors
        self.fixes, self.headings = self.inputs.fixes, self.inputs.headings
        self.kinds = self.vehicles.kind_of()
        self.served = served_vehicles(self.cfg.serve_vehicles, self.vehicles)
        try:
            from cvdsfm_ros.core.features import FeatureConfig, get_pipeline
            from cvdsfm_ros.core.features.config import PairConfig
            self.feature_cfg = declare_config(self, FeatureConfig, 'features.')
            self.pair_cfg = declare_config(self, PairConfig, 'pairs.', on_change=self._set_pairs)
            self.pipeline = get_pipeline(self.cfg.preset, self.feature_cfg)
            from cvdsfm_ros.core.features.frontend import FrontEnd
            self.front = FrontEnd(self.pipeline, self.pair_cfg, self.feature_cfg)
        except ConfigError:  # a bad parameter value: the node refuses to start
            raise
        except Exception as e:  # noqa: BLE001 - report and stay up, publishing nothing false
            self.pipeline = None
            self.get_logger().error(f'feature front end unavailable ({e}): publishing nothing')
        self.worker = BoundedWorker(self._process, self.cfg.queue_size, self.cfg.drop_policy,
                                    on_error=self._on_error)
        self._subscribe()
        self.create_timer(self.cfg.status_period_s,
                          self.errors.guarded(self._publish_status, 'publishing the status'))
        self.diagnostics = Diagnostics(self, self.cfg.status_period_s, self._health)
        self.get_logger().info(f'ready: preset {self.cfg.preset}, vehicles '
                               f'{", ".join(self.vehicles.names)}')

    def _set_pairs(self, cfg: Any) -> None:
        """Apply pairs.* set at runtime: pair selection and matching of the next images."""
        self.pair_cfg = cfg
        if self.front is not None:
            self.front.cfg = cfg
        self.get_logger().info('pair parameters changed at runtime')

    def _subscribe(self) -> None:
        subscribe_vehicle_sensors(self, self.vehicles, self.fixes, self.headings, self._on_info,
                                  self._on_image, self.served, self.inputs.heights)
        if self.served != set(self.vehicles.names):  # the others' images come as features
            from cvdsfm_ros.msg import ImageFeatures
            self.create_subscription(ImageFeatures, self.cfg.peer_features_topic,
                                     self._on_other_features, FEATURES_QOS)

    def _on_info(self, vehicle: str, msg: Any) -> None:
        self.inputs.camera_info(vehicle, msg)

    def _on_image(self, vehicle: str, msg: Any) -> None:
        if self.pipeline is not None and self.inputs.admit_image(vehicle, msg):
            self.worker.put((vehicle, msg), vehicle)

    def _on_other_features(self, msg: Any) -> None:
        """Keep another instance's image (its features) as a pair candidate of ours."""
        vehicle = msg.vehicle
        if vehicle in self.served or self.front is None:
            return
        try:
            fi = self._front_image(msg)
        except (ValueError, TypeError) as e:
            self.rejects.refuse('features', f'features of {msg.image_id}', ('malformed', str(e)))
            return
        if fi is None:
            return
        with self.lock:
            self.seen.add(fi)

    def _front_image(self, msg: Any) -> Any:
        """Return the FrontImage of an ImageFeatures message (None: another preset's)."""
        from cvdsfm_ros.core.features.frontend import FrontImage, view_direction
        from cvdsfm_ros.core.features.types import Features
        if msg.extractor != self.cfg.preset or msg.vehicle not in self.kinds:
            self.rejects.refuse('features', f'features of {msg.image_id}',
                                ('other preset or vehicle', f'{msg.extractor} of {msg.vehicle}'))
            return None
        scores = np.frombuffer(msg.scores, np.float32)
        # the image's own keypoints come first; its bird's-eye view's follow, without
        # descriptors here (the view is matched by the instance that has the image)
        kp = np.frombuffer(msg.keypoints, np.float32).reshape(-1, 2)[:len(scores)]
        desc = np.frombuffer(msg.descriptors, np.dtype(msg.descriptor_dtype)).reshape(
            len(scores), int(msg.descriptor_dim)).astype(np.float32)
        feats = Features(kp, scores, desc, (int(msg.image_width), int(msg.image_height)),
                         msg.extractor)
        kind = self.kinds[msg.vehicle]
        # on the executor thread: no waiting for a fix (the features came after the image)
        stamp_ns = stamp_to_ns(msg.header.stamp)
        fix, heading, K = self._sensors_at(msg.vehicle, stamp_ns, 0.0)  # noqa: N806
        return FrontImage(msg.image_id, msg.vehicle, kind, feats, K,
                          None if fix is None else fix.enu_m,
                          view_direction(kind, None if heading is None else heading.yaw_rad))

    def _sensors_at(self, vehicle: str, stamp_ns: int, wait_s: float) -> Tuple[Any, Any, Any]:
        """Return the fix (else the latest), heading and camera matrix of an image's instant.

        ``wait_s``: how long to wait for a fix at or after the stamp (off the executor only).
        """
        fix = self.fixes.nearest(vehicle, stamp_ns, self.vehicles.heading_max_age_s, wait_s) or \
            self.fixes.latest(vehicle)
        intr = self.inputs.intrinsics.get(vehicle)
        return fix, self.headings.nearest(vehicle, stamp_ns), \
            intr.K if intr is not None else None

    def _on_error(self, item: Any, error: BaseException) -> None:
        vehicle, msg = item
        self.inputs.worker_error(vehicle, msg, error, 'processing image')

    def _decode(self, msg: Any) -> np.ndarray:
        from cvdsfm_ros.core.features.imageio import decode_compressed, decode_ros_image
        if hasattr(msg, 'encoding'):
            return decode_ros_image(msg.encoding, msg.height, msg.width, msg.step,
                                    bytes(msg.data), bool(msg.is_bigendian))
        return decode_compressed(bytes(msg.data), msg.format)

    def _process(self, item: Any) -> None:
        vehicle, msg = item
        image = self._decode(msg)
        stamp_ns = stamp_to_ns(msg.header.stamp)
        iid = image_id(vehicle, stamp_ns)
        # the fix and heading of the image's instant (they may arrive just after it)
        fix, heading, K = self._sensors_at(vehicle, stamp_ns, 0.2)  # noqa: N806
        kind = self.kinds.get(vehicle, 'ground')
        fi = self.front.image(iid, vehicle, kind, image, K, None if fix is None else fix.enu_m,
                              None if heading is None else heading.yaw_rad,
                              self._attitude(vehicle, kind, fix, heading,
                                             self.inputs.heights.nearest(vehicle, stamp_ns)))
        with self.lock:
            earlier = self.seen.snapshot()
        matched = self.front.match(fi, earlier)
        # the features and their matches go out together: the mapper steps once for both
        self._publish_features(self._features_msg(msg.header, fi, fix, heading))
        for pm in matched:
            self.matches_pub.publish(self._matches_msg(msg.header, pm.other, iid, pm.matches,
                                                       pm.verification))
        with self.lock:
            first_forgotten = self.seen.add(fi)
        if first_forgotten:
            self.get_logger().info(f'keeping the newest {self.cfg.max_kept_images} images for '
                                   'pair selection: older ones are forgotten from now on')

    def _attitude(self, vehicle: str, kind: str, fix: Any, heading: Any,
                  measured_height_m: Optional[float] = None) -> Any:
        """Return the camera's tilt and height above ground (bird's-eye views) where known.

        The tilt comes from the IMU when it measured it; the height is the measured one (the
        height topic) where there is one, else the configured camera height of a ground
        vehicle, or a drone's fix altitude above the terrain under it.
        """
        from cvdsfm_ros.core.features.frontend import Attitude
        height = None
        if fix is not None:
            height = self.terrain.height_above(vehicle, kind, fix.enu_m, True, fix.sigma_h_m)
        if kind != 'aerial':
            height = self.terrain.camera_height_m
        if measured_height_m is not None:
            height = measured_height_m
        if heading is None or heading.elevation_deg is None or not height or height <= 0:
            return None
        return Attitude(heading.elevation_deg, heading.roll_deg or 0.0, float(height))

    def _publish_features(self, msg: Any) -> None:
        """Publish an image's features, with descriptors only where they are needed.

        The other instances (if any listen) get them whole; the mapper, which needs the
        keypoints only, without descriptors (SIFT: a tenth of the bytes).
        """
        if self.peer_features_pub.get_subscription_count() > 0:
            self.peer_features_pub.publish(msg)
        msg.descriptor_dim, msg.descriptors = 0, b''
        self.features_pub.publish(msg)

    def _features_msg(self, header: Any, fi: Any, fix: Any = None, heading: Any = None) -> Any:
        from cvdsfm_ros.msg import ImageFeatures
        feats = fi.features
        out = ImageFeatures()
        out.header = header
        out.image_id = fi.image_id
        out.vehicle = fi.vehicle
        out.extractor = feats.preset
        out.image_width, out.image_height = (int(v) for v in feats.image_size)
        out.keypoints = np.asarray(fi.keypoints, np.float32).reshape(-1).tolist()
        out.scores = np.asarray(feats.scores, np.float32).tolist()
        desc = wire_descriptors(feats.descriptors, self.cfg.descriptor_wire == 'compact')
        out.descriptor_dim = int(desc.shape[1]) if desc.ndim == 2 else 0
        out.descriptor_dtype = str(desc.dtype)
        out.descriptors = desc.tobytes()
        # the image's own sensors, for a mapper that did not get them (another host)
        stamp_ns = stamp_to_ns(header.stamp)
        max_age_ns = self.vehicles.heading_max_age_s * 1e9
        if fix is not None and fix.msg is not None and abs(fix.stamp_ns - stamp_ns) <= max_age_ns:
            out.fix = [fix.msg]
        if heading is not None and heading.msg is not None:
            out.heading = [heading.msg]
        return out

    def _matches_msg(self, header: Any, id_a: str, id_b: str, m: Any, v: Any) -> Any:
        from cvdsfm_ros.msg import ImageMatches
        out = ImageMatches()
        out.header = header
        out.image_id_a, out.image_id_b = id_a, id_b
        out.matcher = self.cfg.preset
        idx = np.asarray(m.indices, np.int64).reshape(-1, 2)
        out.indices_a = idx[:, 0].astype(np.uint32).tolist()
        out.indices_b = idx[:, 1].astype(np.uint32).tolist()
        out.scores = np.asarray(m.scores, np.float32).tolist()
        out.inliers = [bool(b) for b in v.inliers]
        out.num_inliers = int(v.num_inliers)
        out.geometry_type = _GEOMETRY.get(v.geometry_type, 0)
        if v.matrix is not None:
            out.geometry = [float(x) for x in np.asarray(v.matrix, float).reshape(9)]
        return out

    def _publish_status(self) -> None:
        from cvdsfm_ros.msg import FrontendStatus
        s = FrontendStatus()
        s.header.stamp = self.get_clock().now().to_msg()
        s.preset = self.cfg.preset if self.pipeline is not None else 'not_built'
        w = self.worker
        s.frames_received, s.frames_processed = w.received, w.processed
        counts = self.rejects.snapshot()
        images = sum(n for k, n in counts.items() if k.startswith('image:'))
        s.frames_dropped, s.frames_rejected = w.dropped, images
        s.inputs_rejected = sum(counts.values()) - images
        s.queue_depth, s.queue_capacity = w.depth(), w.capacity
        s.drop_policy = w.drop_policy
        s.median_frame_s = float(w.median_duration_s())
        self.status_pub.publish(s)

    def _health(self) -> List[Report]:
        values = worker_values(self.worker)
        values.update(preset=self.cfg.preset, late_images=self.inputs.stamps.late,
                      rejected_by_reason=self.rejects.snapshot(),
                      last_error=self.errors.last or 'none')
        rising = {'dropped': self.worker.dropped, 'rejected': self.rejects.total,
                  'errors': self.errors.total}
        fatal = '' if self.pipeline is not None else 'feature front end unavailable'
        return [('front end', values, rising, fatal)]

    def close(self) -> None:
        """Stop the worker thread."""
        self.worker.stop()


def main(args: Optional[list] = None) -> int:
    """Run the feature_matcher node."""
    return run_node(FeatureMatcher, args)


if __name__ == '__main__':
    raise SystemExit(main())
