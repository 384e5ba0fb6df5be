# Parameters of the cvdsfm_ros node graph (ROS 2 parameter file).
# `cvdsfm launch --config FILE` and `ros2 launch cvdsfm_ros cvdsfm.launch.py config:=FILE`
# pass it to every node. The README lists every parameter with its unit and range.
/**:
  ros__parameters:
    datum.lat_deg: 52.0907
    datum.lon_deg: 5.1214
    datum.alt_m: 0.0
    datum.map_frame: map

tile_server:
  ros__parameters:
    raster_path: ''
    tile_width_px: 512
    tile_height_px: 512
    meters_per_pixel: 0.0

cross_view_prior:
  ros__parameters:
    vehicles.names: [ground0, drone0]
    vehicles.kinds: [ground, aerial]
    search_radius_m: 150.0
    queue_size: 4

feature_matcher:
  ros__parameters:
    vehicles.names: [ground0, drone0]
    vehicles.kinds: [ground, aerial]
    queue_size: 8
    drop_policy: drop_oldest

mapper:
  ros__parameters:
    vehicles.names: [ground0, drone0]
    vehicles.kinds: [ground, aerial]
    odom_frame: ''
    save_dir: ''
