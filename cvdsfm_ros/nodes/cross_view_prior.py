"""cross_view_prior: registers each ground or drone image against the satellite tile.

For every image with a coarse position (its NavSatFix, else the mapper's latest pose of that
vehicle with an uncertainty grown by the time since, else a search over the whole tile) it
estimates the camera's (x, y, yaw) in the map frame with a covariance and a confidence, and
publishes a CrossViewPrior with the image's stamp; or one with ``valid = false`` and the reason
when there is no confident estimate.
"""

from __future__ import annotations

import math
import threading
from typing import Any, Dict, List, Optional

import numpy as np
from rclpy.node import Node

from cvdsfm_ros.core.config import ConfigError
from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.pipeline import PipelineConfig, estimate_prior
from cvdsfm_ros.nodes.common import (PRIORS_QOS, RELIABLE_QOS, declare_config, image_id,
                                     run_node, served_vehicles, stamp_to_ns,
                                     subscribe_vehicle_sensors)
from cvdsfm_ros.nodes.configs import (CrossViewNodeConfig, DatumConfig, TerrainConfig,
                                      VehiclesConfig)
from cvdsfm_ros.nodes.conversions import covariance3_to_list, tile_from_msg
from cvdsfm_ros.nodes.fixes import MapPoseBuffer
from cvdsfm_ros.nodes.health import Diagnostics, Report, worker_values
from cvdsfm_ros.nodes.vehicle_inputs import NodeTerrain, VehicleInputs
from cvdsfm_ros.nodes.worker import BoundedWorker


class CrossViewPriorNode(Node):
    """Images + NavSatFix in, CrossViewPrior out."""

    def __init__(self, **node_options: Any) -> None:
        super().__init__('cross_view_prior', **node_options)
        self.cfg = declare_config(self, CrossViewNodeConfig)
        self.datum = declare_config(self, DatumConfig, 'datum.')
        self.vehicles = declare_config(self, VehiclesConfig, 'vehicles.')
        self.frame = LocalFrame(Datum(self.datum.lat_deg, self.datum.lon_deg, self.datum.alt_m))
        self.pipeline_cfg = PipelineConfig(tile_half_size_min_m=self.cfg.tile_half_size_min_m,
                                           tile_gps_sigmas=self.cfg.tile_gps_sigmas,
                                           whole_tile_half_size_m=self.cfg.search_radius_m)
        from cvdsfm_ros.msg import CrossViewPrior
        from cvdsfm_ros.srv import GetTile
        self.prior_pub = self.create_publisher(CrossViewPrior, self.cfg.prior_topic,
                                               PRIORS_QOS)
        self.tile_client = self.create_client(GetTile, self.cfg.tile_service)
        self.kinds = self.vehicles.kind_of()
        self.served = served_vehicles(self.cfg.serve_vehicles, self.vehicles)
        self.inputs = VehicleInputs(self.get_logger(), self.vehicles, self.frame)
        self.rejects, self.errors = self.inputs.rejects, self.inputs.errors
        self.fixes, self.headings = self.inputs.fixes, self.inputs.headings
        self.priors_valid = self.priors_invalid = 0
        self.map_poses = MapPoseBuffer(self.vehicles.names, self.cfg.map_pose_speed_mps,
                                       math.radians(self.cfg.map_pose_yaw_rate_deg_s))
        self.raster = None
        self.terrain: Any = None
        self.estimators: Dict[str, Any] = {}
        self._load_core()
        self.worker = BoundedWorker(self._process, self.cfg.queue_size, 'drop_oldest',
                                    on_error=self._on_error)
        self._subscribe()
        self.diagnostics = Diagnostics(self, 1.0, self._health)
        self.get_logger().info(f'ready: vehicles {", ".join(sorted(self.served))}, tiles from '
                               f'{self.cfg.raster_path or self.cfg.tile_service}')

    def _load_core(self) -> None:
        try:
            from cvdsfm_ros.core.crossview import get_estimator
            from cvdsfm_ros.core.crossview.config import AerialConfig, GroundConfig
            aerial = declare_config(self, AerialConfig, 'crossview.aerial.')
            ground = declare_config(self, GroundConfig, 'crossview.ground.')
            self.estimators = {
                'aerial': get_estimator(self.cfg.aerial_estimator, aerial),
                'ground': get_estimator(self.cfg.ground_estimator, ground),
            }
            if self.cfg.raster_path:
                from cvdsfm_ros.core.tiles import GeoRaster
                self.raster = GeoRaster(self.cfg.raster_path, self.frame)
            self.terrain = NodeTerrain(declare_config(self, TerrainConfig, 'terrain.'),
                                       self.frame)
        except ConfigError:  # a bad parameter value: the node refuses to start
            raise
        except Exception as e:  # noqa: BLE001 - report and stay up, publishing nothing false
            self.estimators = {}
            self.get_logger().error(f'cross-view estimation unavailable ({e}): '
                                    'publishing nothing')

    def _subscribe(self) -> None:
        from cvdsfm_ros.msg import CameraPose
        if self.cfg.map_pose_topic:
            self.create_subscription(CameraPose, self.cfg.map_pose_topic,
                                     lambda m: self.map_poses.add(m.vehicle, m), RELIABLE_QOS)
        subscribe_vehicle_sensors(self, self.vehicles, self.fixes, self.headings, self._on_info,
                                  self._on_image, self.served, self.inputs.heights)

    def _on_info(self, vehicle: str, msg: Any) -> None:
        self.inputs.camera_info(vehicle, msg)

    def _on_image(self, vehicle: str, msg: Any) -> None:
        if self.estimators and self.inputs.admit_image(vehicle, msg):
            self.worker.put((vehicle, msg), vehicle)

    def _on_error(self, item: Any, error: BaseException) -> None:
        vehicle, msg = item
        self.inputs.worker_error(vehicle, msg, error, 'estimating the prior of')

    def _health(self) -> List[Report]:
        values = worker_values(self.worker)
        values.update(priors_valid=self.priors_valid, priors_invalid=self.priors_invalid,
                      late_images=self.inputs.stamps.late,
                      rejected_by_reason=self.rejects.snapshot(),
                      last_error=self.errors.last or 'none')
        rising = {'dropped': self.worker.dropped, 'rejected': self.rejects.total,
                  'errors': self.errors.total}
        fatal = '' if self.estimators else 'cross-view estimation unavailable'
        return [('cross-view prior', values, rising, fatal)]

    def _tile(self, centre_xy: Optional[np.ndarray], sigma_m: Optional[float]) -> Any:
        """Return the crop to search: from the local raster or from the tile_server."""
        from cvdsfm_ros.core.pipeline import crop_for, crop_request
        if self.raster is not None:
            return crop_for(self.raster, centre_xy, sigma_m, self.pipeline_cfg)
        from cvdsfm_ros.srv import GetTile
        if not self.tile_client.wait_for_service(timeout_sec=5.0):
            raise RuntimeError(f'no tile service {self.cfg.tile_service}')
        centre, size = crop_request(centre_xy, sigma_m, self.cfg.service_m_per_px,
                                    self.pipeline_cfg)
        req = GetTile.Request(center_x_m=float(centre[0]), center_y_m=float(centre[1]),
                              width_px=size, height_px=size,
                              meters_per_pixel=self.cfg.service_m_per_px)
        done = threading.Event()
        future = self.tile_client.call_async(req)
        future.add_done_callback(lambda _: done.set())
        if not done.wait(10.0) or future.result() is None:
            raise RuntimeError('tile request timed out')
        res = future.result()
        if not res.success:
            from cvdsfm_ros.core.tiles import OFF_RASTER, OffRasterError
            if OFF_RASTER in res.message:  # "no estimate", not a failure of this node
                raise OffRasterError(f'tile_server: {res.message}')
            raise RuntimeError(f'tile_server: {res.message}')
        return tile_from_msg(res.tile)

    def _process(self, item: Any) -> None:
        from cvdsfm_ros.core.crossview.ground import view_pitch_rad
        from cvdsfm_ros.core.features.imageio import decode_compressed, decode_ros_image
        from cvdsfm_ros.msg import CrossViewPrior
        vehicle, msg = item
        kind = self.kinds.get(vehicle, 'ground')
        if hasattr(msg, 'encoding'):
            image = decode_ros_image(msg.encoding, msg.height, msg.width, msg.step,
                                     bytes(msg.data), bool(msg.is_bigendian))
        else:
            image = decode_compressed(bytes(msg.data), msg.format)
        gps_xy, sigma, altitude, heading, heading_sigma = None, None, None, None, None
        stamp_ns = stamp_to_ns(msg.header.stamp)
        fix = self.fixes.nearest(vehicle, stamp_ns, self.cfg.fix_max_age_s, self.cfg.fix_wait_s)
        # no fix: the map's latest pose of this vehicle (which also knows the heading)
        coarse = fix if fix is not None else self.map_poses.coarse(
            vehicle, stamp_ns, self.cfg.map_pose_max_age_s)
        if coarse is not None:
            gps_xy, sigma = coarse.enu_m[:2], coarse.sigma_h_m
            altitude = self.terrain.height_above(vehicle, kind, coarse.enu_m, fix is not None,
                                                 coarse.sigma_h_m)
        compass = self.headings.nearest(vehicle, stamp_ns)
        if compass is not None:  # a heading measurement, as offline
            heading, heading_sigma = compass.yaw_rad, compass.sigma_rad
        elif fix is None and coarse is not None and np.isfinite(coarse.sigma_yaw_rad) and \
                coarse.sigma_yaw_rad < math.pi / 2:
            heading, heading_sigma = coarse.yaw_rad, coarse.sigma_yaw_rad
        if kind != 'aerial':  # the camera's height above the road, as the mapper takes it
            altitude = self.terrain.camera_height_m
        height_m = self.inputs.heights.nearest(vehicle, stamp_ns)
        if height_m is not None:  # the height topic: the camera's own height above the ground
            altitude = height_m
        pitch = view_pitch_rad(
            None if compass is None else compass.elevation_deg,
            self.map_poses.pitch(vehicle) if self.cfg.pitch_from_map else None,
            self.vehicles.pitch_down_deg(vehicle))
        measured = compass is not None and compass.elevation_deg is not None
        est = estimate_prior(self.estimators[kind], self._tile, image,
                             self.inputs.intrinsics.get(vehicle), kind, gps_xy, sigma,
                             heading_rad=heading, heading_sigma_rad=heading_sigma,
                             altitude_m=altitude, pitch_rad=pitch,
                             pitch_measured=measured,
                             ground_search_without_position=(
                                 self.cfg.ground_search_without_position))
        out = CrossViewPrior()
        out.header.stamp = msg.header.stamp
        out.header.frame_id = self.datum.map_frame
        out.image_id = image_id(vehicle, stamp_to_ns(msg.header.stamp))
        out.vehicle = vehicle
        out.kind = CrossViewPrior.KIND_AERIAL if kind == 'aerial' else CrossViewPrior.KIND_GROUND
        out.valid = bool(est.valid)
        out.reason = est.reason or ''
        out.estimator = est.estimator
        if fix is not None and fix.msg is not None:
            out.fix = [fix.msg]  # for a mapper that did not get it (another host)
        if est.valid:
            out.x_m, out.y_m, out.yaw_rad = float(est.x_m), float(est.y_m), float(est.yaw_rad)
            out.covariance = covariance3_to_list(est.covariance)
            out.confidence = float(est.confidence)
            out.num_inliers = int(est.num_inliers)
        self.prior_pub.publish(out)
        if est.valid:
            self.priors_valid += 1
        else:
            self.priors_invalid += 1

    def close(self) -> None:
        """Stop the worker thread."""
        self.worker.stop()


def main(args: Optional[list] = None) -> int:
    """Run the cross_view_prior node."""
    return run_node(CrossViewPriorNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
