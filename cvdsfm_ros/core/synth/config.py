"""Configuration of the synthetic world generator and its named presets.

One flat frozen dataclass so that ``cvdsfm_ros.core.config.from_dict`` / ``to_dict`` and the
command line's ``--set key=value`` work on every field. Units are in the field names.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, Tuple

from cvdsfm_ros.core.config import cfg_field


_f = cfg_field  # field with help text, range and choices metadata


@dataclass(frozen=True)
class SynthConfig:
    """Everything that defines a synthetic world; the seed is given separately."""

    name: str = _f('synth_default', 'name written into world.json')
    # --- geography
    datum_lat_deg: float = _f(52.0907, 'latitude of the scene centre (datum)', -80.0, 84.0)
    datum_lon_deg: float = _f(5.1214, 'longitude of the scene centre (datum)', -180.0, 180.0)
    datum_alt_m: float = _f(0.0, 'ellipsoidal height of the ground at the datum')
    terrain_height_m: float = _f(0.0, 'height of the ground in the output ENU frame: negative '
                                 'puts the datum (ENU origin) above the ground, as a site datum '
                                 'at a drone\'s mean GPS position', -1000.0, 1000.0)
    extent_m: float = _f(200.0, 'side of the square scene', 20.0, 2000.0)
    layout_yaw_deg: float = _f(17.0, 'rotation of the street grid from ENU east, CCW', -90.0, 90.0)
    # --- scene content
    num_roads_x: int = _f(2, 'roads along the layout x axis', 1, 10)
    num_roads_y: int = _f(2, 'roads along the layout y axis', 1, 10)
    road_width_m: float = _f(7.0, 'carriageway width of every road', 3.0, 20.0)
    sidewalk_width_m: float = _f(2.5, 'sidewalk band on each side of a road', 0.0, 10.0)
    num_buildings: int = _f(30, 'box buildings to place (fewer if they do not fit)', 0, 200)
    building_size_m: Tuple[float, float] = _f((10.0, 28.0), 'min, max footprint side')
    building_height_m: Tuple[float, float] = _f((5.0, 30.0), 'min, max building height')
    repetitive_facade_fraction: float = _f(0.4, 'share of buildings with identical windows',
                                           0.0, 1.0)
    pole_spacing_m: float = _f(22.0, 'distance between street poles along a sidewalk',
                               3.0, 500.0)
    num_trees: int = _f(14, 'trees (trunk + crown boxes) in open ground', 0, 500)
    sun_azimuth_deg: float = _f(150.0, 'sun azimuth, CW from north', 0.0, 360.0)
    sun_elevation_deg: float = _f(40.0, 'sun elevation above the horizon', 5.0, 90.0)
    ambient: float = _f(0.55, 'ambient share of the lighting', 0.0, 1.0)
    # --- rendering
    chunk_rays: int = _f(65536, 'rays cast per numpy chunk (bounds memory)', 1024, 4194304)
    supersample: int = _f(1, 'rays per pixel side (1 = prefiltered textures only)', 1, 4)
    footprint_anisotropy: float = _f(0.7, 'exponent of 1/cos(incidence) in the texture '
                                     'filter width (1 = no aliasing, 0 = sharpest)', 0.0, 1.0)
    camera_shadows: bool = _f(False, 'cast sun shadows in the camera images too')
    # --- fleet
    ground_vehicles: int = _f(1, 'ground vehicles (ground0, ground1, ...), each on the route '
                                 'from its own start, with its own focal', 0, 64)
    drones: int = _f(1, 'drones (drone0, drone1, ...), each with its own legs, orbit phase and '
                        'focal', 0, 64)
    fleet_stagger_s: float = _f(0.7, 'start of vehicle k\'s stream after vehicle 0\'s of its '
                                     'kind: k times this', 0.0, 3600.0)
    # --- ground vehicle
    ground_num_frames: int = _f(100, 'images of the ground vehicle', 0, 100000)
    ground_spacing_m: float = _f(2.5, 'distance driven between two ground images', 0.2, 50.0)
    ground_rate_hz: float = _f(2.0, 'ground camera frame rate', 0.01, 100.0)
    ground_width_px: int = _f(640, 'ground image width', 32, 4096)
    ground_height_px: int = _f(480, 'ground image height', 32, 4096)
    ground_focal_ratio: float = _f(0.8, 'fx = fy = ratio * width', 0.2, 5.0)
    ground_camera_height_m: float = _f(2.0, 'camera height above the road', 1.5, 2.5)
    ground_pitch_deg: float = _f(-5.0, 'camera pitch (negative: looking down)', -30.0, 10.0)
    ground_attitude_jitter_deg: float = _f(1.0, 'std of yaw/pitch/roll jitter', 0.0, 10.0)
    # --- drone
    drone_num_frames: int = _f(100, 'images of the drone', 0, 100000)
    drone_rate_hz: float = _f(1.0, 'drone camera frame rate', 0.01, 100.0)
    drone_width_px: int = _f(640, 'drone image width', 32, 4096)
    drone_height_px: int = _f(480, 'drone image height', 32, 4096)
    drone_focal_ratio: float = _f(0.9, 'fx = fy = ratio * width', 0.2, 5.0)
    drone_path: str = _f('mixed', 'lawnmower (near nadir), orbit (oblique) or both',
                         choices=('lawnmower', 'orbit', 'mixed'))
    drone_altitude_m: Tuple[float, float] = _f((40.0, 110.0), 'min, max flight altitude AGL')
    drone_lawnmower_pitch_deg: Tuple[float, float] = _f((-90.0, -70.0),
                                                        'pitch range on lawnmower legs')
    drone_orbit_pitch_deg: Tuple[float, float] = _f((-50.0, -30.0), 'pitch range on the orbit')
    drone_clearance_m: float = _f(6.0, 'minimum height above any roof', 1.0, 100.0)
    stream_offset_s: float = _f(0.25, 'drone stream start after the ground stream', 0.0, 10.0)
    start_time_ns: int = _f(1700000000000000000, 'stamp of the first ground image')
    # --- GPS / heading noise
    ground_gps_sigma_h_m: float = _f(3.0, 'ground GPS horizontal std per axis', 0.0, 100.0)
    ground_gps_sigma_v_m: float = _f(5.0, 'ground GPS vertical std', 0.0, 100.0)
    ground_gps_outlier_rate: float = _f(0.05, 'share of ground fixes with multipath error',
                                        0.0, 1.0)
    ground_gps_outlier_m: Tuple[float, float] = _f((10.0, 20.0), 'multipath error range')
    drone_gps_sigma_h_m: float = _f(1.0, 'drone GPS horizontal std per axis', 0.0, 100.0)
    drone_gps_sigma_v_m: float = _f(2.0, 'drone GPS vertical std', 0.0, 100.0)
    drone_gps_outlier_rate: float = _f(0.0, 'share of drone fixes with an outlier', 0.0, 1.0)
    drone_gps_outlier_m: Tuple[float, float] = _f((5.0, 10.0), 'drone outlier range')
    gps_correlation_s: float = _f(0.0, 'Gauss-Markov time constant of GPS errors (0 = white)',
                                  0.0, 3600.0)
    ground_heading_sigma_deg: float = _f(5.0, 'ground compass heading std', 0.0, 180.0)
    drone_heading_sigma_deg: float = _f(10.0, 'drone compass heading std', 0.0, 180.0)
    # --- satellite orthophoto
    satellite_m_per_px: float = _f(0.3, 'orthophoto resolution', 0.2, 0.5)
    satellite_margin_m: float = _f(20.0, 'orthophoto border beyond the scene extent',
                                   0.0, 500.0)
    satellite_appearance_change: float = _f(0.5, 'how much the orthophoto differs from the '
                                            'cameras (colour, blur, shadows, changes)', 0.0, 1.0)
    # --- output
    png_compression: int = _f(3, 'PNG compression level of the images', 0, 9)

    def __post_init__(self) -> None:
        for name in ('building_size_m', 'building_height_m', 'drone_altitude_m',
                     'ground_gps_outlier_m', 'drone_gps_outlier_m',
                     'drone_lawnmower_pitch_deg', 'drone_orbit_pitch_deg'):
            v = getattr(self, name)
            if len(v) != 2 or v[0] > v[1]:
                raise ValueError(f'SynthConfig.{name} = {v!r}: expected (min, max)')


def replace(config: SynthConfig, **changes) -> SynthConfig:
    """Return a copy of a config with some fields changed."""
    return dataclasses.replace(config, **changes)


DEFAULT = SynthConfig()

PRESETS: Dict[str, SynthConfig] = {
    'tiny': SynthConfig(
        name='synth_tiny', extent_m=60.0, num_roads_x=1, num_roads_y=1, num_buildings=8,
        building_size_m=(6.0, 12.0), building_height_m=(5.0, 15.0), num_trees=4,
        pole_spacing_m=15.0, ground_num_frames=10, drone_num_frames=10,
        ground_width_px=320, ground_height_px=240, drone_width_px=320, drone_height_px=240,
        drone_altitude_m=(25.0, 45.0), satellite_m_per_px=0.3, satellite_margin_m=10.0,
        chunk_rays=32768),
    # The demo's world: big enough to show both streams and the map, small enough that the
    # whole `make demo` (render, replay in real time, evaluate) takes a couple of minutes.
    'small': SynthConfig(
        name='synth_small', extent_m=100.0, num_roads_x=2, num_roads_y=1, num_buildings=14,
        building_height_m=(5.0, 20.0), num_trees=10, ground_num_frames=30,
        drone_num_frames=30, ground_width_px=480, ground_height_px=360, drone_width_px=480,
        drone_height_px=360, drone_altitude_m=(30.0, 60.0), satellite_m_per_px=0.3,
        satellite_margin_m=15.0),
    'default': DEFAULT,
    'large': SynthConfig(
        name='synth_large', extent_m=400.0, num_roads_x=3, num_roads_y=3, num_buildings=40,
        num_trees=40, ground_num_frames=300, drone_num_frames=300,
        drone_altitude_m=(40.0, 120.0)),
}

# The tiny world with its datum 35 m above the ground (real sites: a datum at the drones' mean
# GPS position): nothing may assume the ground at the datum's height.
PRESETS['tiny_high_datum'] = replace(PRESETS['tiny'], name='synth_tiny_high_datum',
                                     terrain_height_m=-35.0)
