"""cross_view_prior: registers each ground or drone image against the satellite tile.

For every image with a coarse position (its NavSatFix, else a search over the whole tile) it
estimates the camera's (x, y, yaw) in the map frame with a covariance and a confidence, and
publishes a CrossViewPrior with the image's stamp; or one with ``valid = false`` and the reason
when there is no confident estimate.
"""

from __future__ import annotations

import threading
from typing import Any, Dict, Optional

import numpy as np
from rclpy.node import Node

from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.types import Intrinsics
from cvdsfm_ros.nodes.common import (RELIABLE_QOS, SENSOR_QOS, declare_config, image_id,
                                     run_node, stamp_to_ns, vehicle_topic)
from cvdsfm_ros.nodes.configs import CrossViewNodeConfig, DatumConfig, VehiclesConfig
from cvdsfm_ros.nodes.conversions import camera_info_to_intrinsics, covariance3_to_list
from cvdsfm_ros.nodes.worker import BoundedWorker


class CrossViewPriorNode(Node):
    """Images + NavSatFix in, CrossViewPrior out."""

    def __init__(self) -> None:
        super().__init__('cross_view_prior')
        self.cfg = declare_config(self, CrossViewNodeConfig)
        self.datum = declare_config(self, DatumConfig, 'datum.')
        self.vehicles = declare_config(self, VehiclesConfig, 'vehicles.')
        self.frame = LocalFrame(Datum(self.datum.lat_deg, self.datum.lon_deg, self.datum.alt_m))
        from cvdsfm_ros.msg import CrossViewPrior
        from cvdsfm_ros.srv import GetTile
        self.prior_pub = self.create_publisher(CrossViewPrior, self.cfg.prior_topic,
                                               RELIABLE_QOS)
        self.tile_client = self.create_client(GetTile, self.cfg.tile_service)
        self.kinds = self.vehicles.kind_of()
        self.intrinsics: Dict[str, Optional[Intrinsics]] = {}
        self.fix: Dict[str, Any] = {}
        self.raster = None
        self.estimators: Dict[str, Any] = {}
        self._load_core()
        self.worker = BoundedWorker(self._process, self.cfg.queue_size, 'drop_oldest',
                                    on_error=self._on_error)
        self._subscribe()
        self.get_logger().info(f'ready: vehicles {", ".join(self.vehicles.names)}, tiles from '
                               f'{self.cfg.raster_path or self.cfg.tile_service}')

    def _load_core(self) -> None:
        try:
            from cvdsfm_ros.core.crossview import CrossViewConfig, get_estimator
            self.cv_cfg = declare_config(self, CrossViewConfig, 'crossview.')
            self.estimators = {
                'aerial': get_estimator(self.cv_cfg.aerial_estimator, self.cv_cfg),
                'ground': get_estimator(self.cv_cfg.ground_estimator, self.cv_cfg),
            }
            if self.cfg.raster_path:
                from cvdsfm_ros.core.tiles import GeoRaster
                self.raster = GeoRaster(self.cfg.raster_path, self.frame)
        except Exception as e:  # noqa: BLE001 - report and stay up, publishing nothing false
            self.estimators = {}
            self.get_logger().error(f'cross-view estimation unavailable ({e}): '
                                    'publishing nothing')

    def _subscribe(self) -> None:
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image, NavSatFix
        for vehicle in self.vehicles.names:
            topic = vehicle_topic(vehicle, self.vehicles.image_topic)
            if self.vehicles.compressed:
                self.create_subscription(CompressedImage, topic + '/compressed',
                                         lambda m, v=vehicle: self._on_image(v, m), SENSOR_QOS)
            else:
                self.create_subscription(Image, topic, lambda m, v=vehicle: self._on_image(v, m),
                                         SENSOR_QOS)
            self.create_subscription(
                CameraInfo, vehicle_topic(vehicle, self.vehicles.camera_info_topic),
                lambda m, v=vehicle: self.intrinsics.__setitem__(v, camera_info_to_intrinsics(m)),
                SENSOR_QOS)
            self.create_subscription(
                NavSatFix, vehicle_topic(vehicle, self.vehicles.fix_topic),
                lambda m, v=vehicle: self.fix.__setitem__(v, m), SENSOR_QOS)

    def _on_image(self, vehicle: str, msg: Any) -> None:
        if not self.estimators:
            return
        self.worker.put((vehicle, msg, self.fix.get(vehicle)))

    def _on_error(self, item: Any, error: BaseException) -> None:
        vehicle, msg, _ = item
        self.get_logger().warn(
            f'dropped image {image_id(vehicle, stamp_to_ns(msg.header.stamp))}: {error}')

    def _tile(self, x_m: float, y_m: float, half_size_m: float) -> Any:
        """Return a crop around (x, y) from the local raster or the tile_server."""
        if self.raster is not None:
            mpp = self.raster.m_per_px
            size = int(np.clip(2.0 * half_size_m / mpp, 64, 4096))
            return self.raster.crop((x_m, y_m), size_px=(size, size))
        from cvdsfm_ros.core.tiles import Tile
        from cvdsfm_ros.srv import GetTile
        if not self.tile_client.wait_for_service(timeout_sec=5.0):
            raise RuntimeError(f'no tile service {self.cfg.tile_service}')
        req = GetTile.Request(center_x_m=float(x_m), center_y_m=float(y_m))
        done = threading.Event()
        future = self.tile_client.call_async(req)
        future.add_done_callback(lambda _: done.set())
        if not done.wait(10.0) or future.result() is None:
            raise RuntimeError('tile request timed out')
        res = future.result()
        if not res.success:
            raise RuntimeError(f'tile_server: {res.message}')
        return Tile.from_msg(res.tile, self.frame)

    def _process(self, item: Any) -> None:
        from cvdsfm_ros.core.features.imageio import decode_compressed, decode_ros_image
        from cvdsfm_ros.msg import CrossViewPrior
        vehicle, msg, fix = item
        kind = self.kinds.get(vehicle, 'ground')
        if hasattr(msg, 'encoding'):
            image = decode_ros_image(msg.encoding, msg.height, msg.width, msg.step,
                                     bytes(msg.data))
        else:
            image = decode_compressed(bytes(msg.data), msg.format)
        h, w = image.shape[:2]
        intr = self.intrinsics.get(vehicle) or Intrinsics.default_for(w, h)
        gps_xy, sigma, altitude = None, None, None
        if fix is not None and np.isfinite([fix.latitude, fix.longitude]).all():
            e, n, u = self.frame.lla_to_enu(fix.latitude, fix.longitude, fix.altitude)
            gps_xy = np.array([float(e), float(n)])
            var = float(max(fix.position_covariance[0], fix.position_covariance[4]))
            sigma = float(np.sqrt(var)) if var > 0 else None
            altitude = float(u) if kind == 'aerial' else None
        centre = gps_xy if gps_xy is not None else np.zeros(2)
        half = self.cfg.search_radius_m if sigma is None else max(40.0, 4.0 * sigma + 30.0)
        tile = self._tile(centre[0], centre[1], half)
        est = self.estimators[kind].estimate(image, intr, tile, kind, gps_xy_m=gps_xy,
                                             gps_sigma_m=sigma, altitude_m=altitude)
        out = CrossViewPrior()
        out.header.stamp = msg.header.stamp
        out.header.frame_id = self.datum.map_frame
        out.image_id = image_id(vehicle, stamp_to_ns(msg.header.stamp))
        out.vehicle = vehicle
        out.kind = CrossViewPrior.KIND_AERIAL if kind == 'aerial' else CrossViewPrior.KIND_GROUND
        out.valid = bool(est.valid)
        out.reason = est.reason or ''
        out.estimator = est.estimator
        if est.valid:
            out.x_m, out.y_m, out.yaw_rad = float(est.x_m), float(est.y_m), float(est.yaw_rad)
            out.covariance = covariance3_to_list(est.covariance)
            out.confidence = float(est.confidence)
            out.num_inliers = int(est.num_inliers)
        self.prior_pub.publish(out)

    def close(self) -> None:
        """Stop the worker thread."""
        self.worker.stop()


def main(args: Optional[list] = None) -> int:
    """Run the cross_view_prior node."""
    return run_node(CrossViewPriorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
