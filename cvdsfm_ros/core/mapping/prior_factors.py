"""The prior factors of an image (CVD-SfM Sec. III-C): what they say and how much they weigh.

- the weak kind-specific tilt / height prior (a ground camera's mounting height or a drone's
  AGL altitude above the terrain under it, or its relative altitude above its take-off point;
  its pitch from its mount or the kind's nominal one);
- the cross-view x / y / yaw prior, weighted by ``lambda_t`` and the image's matches to the
  map (``alpha``), left out once a strongly supported PnP pose overruled it;
- the GPS position;
- relative yaw and relative motion to registered neighbours that hold priors (``lambda_R``,
  ``lambda_m``, weighted by the matches between the two, ``beta``).

The factor math is in :mod:`.priors`.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np

from cvdsfm_ros.core.mapping import priors as pr
from cvdsfm_ros.core.mapping.factors import FactorSpec
from cvdsfm_ros.core.mapping.state import REGISTERED, ImageObservation, ImageRecord, MapState
from cvdsfm_ros.core.terrain import TerrainHeight
from cvdsfm_ros.core.types import AERIAL

# z sigma of the weak prior of an image whose own GPS altitude is the only height known: its
# GPS factor sets z alone (the weak prior keeps roll and pitch)
FREE_Z_SIGMA_M = 1e4
# x/y variance of the x/y/yaw factor of a prior that is the GPS fix itself: its GPS factor
# holds the position, this one only the heading
GPS_XY_FREE_VAR_M2 = 1e8


def over_takeoff(o: ImageObservation) -> bool:
    """Tell whether a drone reports its height over its take-off point (not over the ground)."""
    return o.kind == AERIAL and o.altitude_agl_m is None and o.altitude_takeoff_m is not None


def terrain_sample(s: MapState, img: ImageRecord) -> None:
    """Add a terrain height sample from the image's GPS altitude (ground camera or AGL)."""
    p, c = img.prior, s.cfg
    if p is None or p.gps_enu_m is None or p.gps_sigma_m is None:
        return
    g = np.asarray(p.gps_enu_m, float).reshape(-1)
    if len(g) < 3:
        return
    s_v = float(np.broadcast_to(np.asarray(p.gps_sigma_m, float), (3,))[2])
    if img.obs.kind == AERIAL:
        if img.obs.altitude_agl_m is None:
            if img.obs.altitude_takeoff_m is not None:  # of the take-off point, not the terrain
                s.takeoff.add_sample(img.obs.vehicle, img.obs.image_id,
                                     g[2] - float(img.obs.altitude_takeoff_m),
                                     float(np.hypot(s_v, c.aerial_relative_altitude_sigma_m)))
            return
        z, sig = g[2] - float(img.obs.altitude_agl_m), np.hypot(s_v, c.aerial_agl_sigma_m)
    else:
        z, sig = g[2] - c.ground_camera_height_m, np.hypot(s_v, c.terrain_floor_sigma_m)
    s.terrain.add_sample(img.obs.image_id, g[:2], z, sig)


def kind_nominal(s: MapState, img: ImageRecord, xy=None,
                 in_map: bool = False) -> Tuple[float, float, float, float]:
    """(pitch_down_rad, tilt_sigma_rad, z_m, z_sigma_m) of the image's camera kind.

    z is the terrain height under the camera (``xy``, else its prior's position; see
    :class:`~cvdsfm_ros.core.terrain.TerrainModel`, the image's own GPS left out) plus the
    camera's height above it: a ground camera's mounting height, a drone's AGL altitude or
    the nominal flight height. A drone that reports its height above its take-off point gets
    that height over its take-off point instead (:func:`takeoff_height`; ``in_map``: for a
    factor of the map, which holds the flight's GPS factors and ties its images' heights by
    :func:`takeoff_specs`, over the terrain alone). An image whose own GPS altitude is all
    that is known of heights gets a free z here (its GPS factor sets it).
    """
    c, p = s.cfg, img.prior
    if xy is None and p is not None:
        xy = (p.x_m, p.y_m)
    own_z = p is not None and p.gps_enu_m is not None and p.gps_sigma_m is not None \
        and np.asarray(p.gps_enu_m).size >= 3
    if xy is None:
        terrain = None if own_z else s.terrain.default
    else:
        terrain = s.terrain.height(xy, exclude=img.obs.image_id, use_default=not own_z)
    if img.obs.kind == AERIAL:
        pitch, tilt = np.radians(c.aerial_pitch_deg), np.radians(c.aerial_tilt_sigma_deg)
        if img.obs.altitude_agl_m is not None:
            above, s_above = float(img.obs.altitude_agl_m), c.aerial_agl_sigma_m
        elif img.obs.altitude_takeoff_m is not None:
            terrain = takeoff_height(s, img, terrain, in_map)
            above, s_above = float(img.obs.altitude_takeoff_m), \
                c.aerial_relative_altitude_sigma_m
        else:
            above, s_above = c.aerial_altitude_m, c.aerial_z_sigma_m
    else:
        pitch, tilt = np.radians(c.ground_pitch_deg), np.radians(c.ground_tilt_sigma_deg)
        above, s_above = c.ground_camera_height_m, c.ground_z_sigma_m
    if img.obs.pitch_down_deg is not None:
        pitch = np.radians(float(img.obs.pitch_down_deg))
    if img.obs.attitude_measured:
        tilt = np.radians(c.measured_tilt_sigma_deg)
    if terrain is None:
        return pitch, tilt, float(np.asarray(p.gps_enu_m, float)[2]), FREE_Z_SIGMA_M
    return pitch, tilt, terrain.height_m + above, float(np.hypot(s_above, terrain.sigma_m))


def takeoff_height(s: MapState, img: ImageRecord, terrain: Optional[TerrainHeight],
                   in_map: bool = False) -> Optional[TerrainHeight]:
    """Return the height of a drone's take-off point, for its height above it.

    From the GPS altitudes of the flight's other images (:class:`TakeoffHeights`; not
    ``in_map``, where their GPS factors say it), joined by the assumption that it took off
    near the ground under the camera (``terrain``, doubted by ``aerial_takeoff_sigma_m``);
    either alone where the other is unknown.
    """
    near = None
    if terrain is not None:
        sigma = float(np.hypot(terrain.sigma_m, s.cfg.aerial_takeoff_sigma_m))
        near = TerrainHeight(terrain.height_m, sigma, terrain.source)
    if in_map:
        return near
    return s.takeoff.height(img.obs.vehicle, exclude=img.obs.image_id, prior=near)


def roll_of(img: ImageRecord) -> float:
    """Return the camera's roll in radians: measured, else 0."""
    r = img.obs.roll_deg if img.obs.attitude_measured else None
    return 0.0 if r is None else float(np.radians(r))


def prior_pose(s: MapState, img: ImageRecord) -> np.ndarray:
    """Return the pose from an image's priors alone: x/y/yaw, its tilt, GPS/nominal z."""
    p = img.prior
    pitch, _, z, _ = kind_nominal(s, img)
    T = np.eye(4)
    T[:3, :3] = pr.nominal_rotation(p.yaw_rad, pitch, roll_of(img))
    T[:3, 3] = [p.x_m, p.y_m, z]
    if p.gps_enu_m is not None:
        T[2, 3] = float(np.asarray(p.gps_enu_m)[2])
    return T


def weak_specs(s: MapState, img: ImageRecord, key: int, xy=None,
               in_map: bool = True) -> List[FactorSpec]:
    """Kind-specific weak roll/pitch and height prior (geo frame only).

    ``in_map``: a factor of the map (else of the image's own problem, see
    :func:`kind_nominal`); the map's gets the take-off height term of the image too.
    """
    pitch, tilt_sigma, z, z_sigma = kind_nominal(s, img, xy, in_map)
    g = pr.gravity_in_camera(pitch, roll_of(img))
    specs = [FactorSpec('tilt_z', (key,), {'g': g.tolist(), 'z': z, 'tilt_sigma': tilt_sigma,
                                           'z_sigma': z_sigma})]
    return specs + (takeoff_specs(s, img, key) if in_map else [])


def takeoff_specs(s: MapState, img: ImageRecord, key: int) -> List[FactorSpec]:
    """Tie a drone's height to its flight's nearest image in the map, by their altitudes.

    Two heights above one take-off point differ by what the two relative altitudes differ
    by, whatever the take-off point's own height: a chain of these terms holds the flight's
    heights as one, and its GPS altitudes (each once, in its own factor) and the map's
    geometry set that one height together.
    """
    o = img.obs
    if not over_takeoff(o):
        return []
    best = None
    for other in s.images.values():
        q = other.obs
        if other is img or other.state != REGISTERED or q.vehicle != o.vehicle or \
                not over_takeoff(q) or not s.graph.has(other.key):
            continue
        dt = abs(int(q.stamp_ns) - int(o.stamp_ns))
        if best is None or dt < best[0]:
            best = (dt, other)
    if best is None:
        return []
    nb = best[1]
    return [FactorSpec('rel_z', (key, nb.key),
                       {'dz': float(o.altitude_takeoff_m) - float(nb.obs.altitude_takeoff_m),
                        'sigma': float(np.sqrt(2.0) * s.cfg.aerial_relative_altitude_sigma_m)})]


def prior_specs(s: MapState, img: ImageRecord, key: int, neighbors: List[ImageRecord],
                alone: bool = False) -> List[FactorSpec]:
    """x/y/yaw prior (weighted), GPS, relative yaw and motion to prior-holding neighbours.

    ``alone``: the image's own problem (a prior-only image). A GPS fallback prior then counts
    its fix once, in the GPS factor, and its x/y/yaw factor holds only the heading. In the map
    the fix stays in both (the x/y/yaw factor down-weighted by the image's matches): with it
    once there, ground-only map pieces drifted in scale along the road (small world online:
    one piece's images 9 m behind to 20 m ahead; default world offline 1.32 m against 0.96 m
    aligned mean), as the GPS alone did not pull them back.
    """
    c, p = s.cfg, img.prior
    specs: List[FactorSpec] = []
    if p is None:
        return specs
    w = pr.prior_weight(c.alpha, img.n_map_matches)
    if c.lambda_t > 0 and not img.prior_outlier:
        cov = p.covariance / (c.lambda_t * w)
        if alone and p.from_gps and p.gps_enu_m is not None and p.gps_sigma_m is not None:
            cov = np.diag([GPS_XY_FREE_VAR_M2, GPS_XY_FREE_VAR_M2, cov[2, 2]])
        specs.append(FactorSpec('xy_yaw', (key,), {'x': p.x_m, 'y': p.y_m, 'yaw': p.yaw_rad,
                                                   'cov': cov.tolist()}))
    if p.gps_enu_m is not None and p.gps_sigma_m is not None:
        sig = np.broadcast_to(np.asarray(p.gps_sigma_m, dtype=float), (3,))
        if img.gps_outlier:  # a multipath fix: its altitude only
            sig = np.array([np.sqrt(GPS_XY_FREE_VAR_M2)] * 2 + [sig[2]])
        specs.append(FactorSpec('trans_prior', (key,),
                                {'xyz': np.asarray(p.gps_enu_m, float).tolist(),
                                 'sigmas': sig.tolist()}))
    for nb in neighbors:
        q = nb.prior
        if q is None or nb.state != REGISTERED or img.prior_outlier or nb.prior_outlier:
            continue
        wij = pr.prior_weight(c.beta, s.tracks.num_matches(img.idx, nb.idx))
        if c.lambda_R > 0:
            sig = np.sqrt((p.covariance[2, 2] + q.covariance[2, 2]) / (c.lambda_R * wij))
            specs.append(FactorSpec('rel_yaw', (nb.key, key),
                                    {'dyaw': pr.wrap(p.yaw_rad - q.yaw_rad),
                                     'sigma': float(sig)}))
        if c.lambda_m > 0:
            cov2 = (p.covariance[:2, :2] + q.covariance[:2, :2]) / c.lambda_m
            specs.append(FactorSpec('rel_xy', (key, nb.key),
                                    {'dxy': [p.x_m - q.x_m, p.y_m - q.y_m],
                                     'cov': cov2.tolist()}))
    return specs


def gate_d2(s: MapState, img: ImageRecord, T: np.ndarray) -> float:  # noqa: N803
    """Squared Mahalanobis distance of a pose's x/y/yaw to the image's prior (0: none)."""
    p = img.prior
    if p is None or not s.geo:
        return 0.0
    e, _ = pr.xy_yaw_error(T, p.x_m, p.y_m, p.yaw_rad)
    return float(e @ np.linalg.solve(p.covariance, e))
