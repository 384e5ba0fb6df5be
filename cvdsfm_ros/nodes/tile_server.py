"""tile_server: serves georeferenced crops of a satellite raster (topic and service)."""

from __future__ import annotations

from typing import Any, List, Optional

from rclpy.node import Node

from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.nodes.common import LATCHED_QOS, declare_config, run_node
from cvdsfm_ros.nodes.configs import DatumConfig, TileServerConfig
from cvdsfm_ros.nodes.conversions import tile_image_to_msg
from cvdsfm_ros.nodes.health import Diagnostics, Report


class TileServer(Node):
    """Load a GeoTIFF (read by window) and serve crops around positions in the map frame."""

    def __init__(self) -> None:
        super().__init__('tile_server')
        self.cfg = declare_config(self, TileServerConfig, on_change=self._set_cfg)
        self.datum_cfg = declare_config(self, DatumConfig, 'datum.')
        from cvdsfm_ros.msg import SatelliteTile
        from cvdsfm_ros.srv import GetTile
        self.frame = LocalFrame(Datum(self.datum_cfg.lat_deg, self.datum_cfg.lon_deg,
                                      self.datum_cfg.alt_m))
        self.tile_pub = self.create_publisher(SatelliteTile, self.cfg.tile_topic, LATCHED_QOS)
        self.srv = self.create_service(GetTile, self.cfg.service_name, self._on_request)
        self.served = self.off_raster = self.failed = 0
        self.last_error = ''
        self.raster = self._open_raster()
        self.diagnostics = Diagnostics(self, 1.0, self._health)
        if self.raster is not None:
            from cvdsfm_ros.core.tiles import TileError
            try:
                tile = self._crop(0.0, 0.0, 0, 0, 0.0)
            except TileError as e:  # a datum off the raster: serve requests, latch nothing
                tile = None
                self.get_logger().warn(f'no tile at the datum: {e}')
            if tile is not None:
                self.tile_pub.publish(self._to_msg(tile))
                self.get_logger().info(
                    f'serving {self.cfg.raster_path}; published the tile at the datum on '
                    f'{self.tile_pub.topic_name}')

    def _set_cfg(self, cfg: TileServerConfig) -> None:
        """Apply tile size and sampling set at runtime (to the next request)."""
        self.cfg = cfg
        self.get_logger().info(f'tiles now {cfg.tile_width_px}x{cfg.tile_height_px} px, '
                               f'{cfg.meters_per_pixel or "raster"} m/px')

    def _open_raster(self) -> Optional[Any]:
        if not self.cfg.raster_path:
            self.get_logger().warn('no raster_path set: the service answers every request '
                                   'with an error until one is configured')
            return None
        try:
            from cvdsfm_ros.core.tiles import GeoRaster
        except ImportError as e:
            self.get_logger().error(f'tile core not built yet ({e}); serving nothing')
            return None
        try:
            return GeoRaster(self.cfg.raster_path, self.frame)
        except Exception as e:  # noqa: BLE001 - a bad raster must not kill the node
            self.get_logger().error(f'cannot open raster {self.cfg.raster_path}: {e}')
            return None

    def _crop(self, x_m: float, y_m: float, w: int, h: int, mpp: float) -> Optional[Any]:
        size = (w or self.cfg.tile_width_px, h or self.cfg.tile_height_px)
        return self.raster.crop((x_m, y_m), size_px=size,
                                m_per_px=(mpp or self.cfg.meters_per_pixel or None))

    def _to_msg(self, tile: Any) -> Any:
        from cvdsfm_ros.msg import SatelliteTile
        msg = SatelliteTile()
        stamp = self.get_clock().now().to_msg()
        msg.header.stamp = stamp
        msg.header.frame_id = self.datum_cfg.map_frame
        msg.image = tile_image_to_msg(tile, stamp, self.datum_cfg.map_frame)
        msg.crs = str(tile.crs)
        msg.geotransform = [float(v) for v in tile.geotransform]
        msg.meters_per_pixel = float(tile.m_per_px)
        msg.center_x_m, msg.center_y_m = (float(v) for v in tile.center_enu_m[:2])
        msg.column_axis_yaw_rad = 0.0  # crops are cut on ENU-aligned grids
        return msg

    def _on_request(self, request: Any, response: Any) -> Any:
        if self.raster is None:
            response.success = False
            response.message = 'no raster loaded (set raster_path)'
            return response
        try:
            tile = self._crop(request.center_x_m, request.center_y_m, request.width_px,
                              request.height_px, request.meters_per_pixel)
            response.tile = self._to_msg(tile)
            response.success = True
            self.served += 1
        except Exception as e:  # noqa: BLE001 - answer the client, keep serving
            response.success = False
            response.message = str(e)
            from cvdsfm_ros.core.tiles import OffRasterError
            if isinstance(e, OffRasterError):  # a normal answer: the client says "no estimate"
                self.off_raster += 1
                self.get_logger().debug(f'tile request: {e}')
                return response
            self.failed += 1
            self.last_error = str(e)
            self.get_logger().warn(f'tile request ({request.center_x_m:.1f}, '
                                   f'{request.center_y_m:.1f}) failed: {e}')
        return response

    def _health(self) -> List[Report]:
        values = {'raster': self.cfg.raster_path or 'none', 'tiles_served': self.served,
                  'off_raster_requests': self.off_raster, 'last_error': self.last_error or 'none'}
        fatal = '' if self.raster is not None else 'no raster loaded'
        return [('tiles', values, {'failed_requests': self.failed}, fatal)]


def main(args: Optional[list] = None) -> int:
    """Run the tile_server node."""
    return run_node(TileServer, args)


if __name__ == '__main__':
    raise SystemExit(main())
