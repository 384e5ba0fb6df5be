"""Camera trajectories of the synthetic world: a car on the streets and a drone above.

Poses are T_map_cam (optical frame: z forward, x right, y down; map = ENU). The car drives on
the right-hand lane around a block of the street grid (or along one street and back) with a
forward-looking camera; the drone flies near-nadir lawnmower legs at several altitudes and an
oblique orbit around the scene centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, List

import numpy as np

from cvdsfm_ros.core.synth.config import SynthConfig
from cvdsfm_ros.core.synth.scene import Scene
from cvdsfm_ros.core.types import AERIAL, GROUND, Intrinsics

GROUND_VEHICLE = 'ground0'
DRONE_VEHICLE = 'drone0'
ROUTE_STEP_M = 0.1           # resolution of the densified street route
CORNER_SMOOTH_M = 9.0        # moving-average window that rounds the route's corners
ROUTE_END_MARGIN_M = 4.0     # where an open route turns back before the scene border
LAWNMOWER_MARGIN = 0.15      # share of the extent left free at the lawnmower's borders
ORBIT_RADIUS_SHARE = 0.35    # orbit radius as a share of the extent when pitch allows it


@dataclass
class CameraSample:
    """One frame to render: who, when, intrinsics and exact pose."""

    vehicle: str
    kind: str
    index: int
    stamp_ns: int
    intrinsics: Intrinsics
    T_map_cam: np.ndarray

    @property
    def name(self) -> str:
        """Image file name of the frame."""
        return f'{self.vehicle}_{self.index:06d}.png'


def look_rotation(yaw_rad: float, pitch_rad: float, roll_rad: float = 0.0) -> np.ndarray:
    """R_map_cam of an optical frame whose axis has ENU yaw (CCW from east) and pitch (up +)."""
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    z = np.array([cp * math.cos(yaw_rad), cp * math.sin(yaw_rad), sp])
    x = np.array([math.sin(yaw_rad), -math.cos(yaw_rad), 0.0])
    y = np.cross(z, x)
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    x, y = cr * x + sr * y, -sr * x + cr * y
    return np.stack([x, y, z], axis=1)


def _pose(R: np.ndarray, c: np.ndarray) -> np.ndarray:  # noqa: N803
    """4x4 pose from rotation and camera centre."""
    T = np.eye(4)  # noqa: N806
    T[:3, :3] = R
    T[:3, 3] = c
    return T


def intrinsics_of(width_px: int, height_px: int, focal_ratio: float) -> Intrinsics:
    """Square-pixel pinhole with centred principal point (pixel centres at integers)."""
    f = focal_ratio * width_px
    return Intrinsics(width_px, height_px, f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0)


def _densify(points: np.ndarray, closed: bool) -> np.ndarray:
    """Sample a polyline every ROUTE_STEP_M."""
    pts = np.vstack([points, points[:1]]) if closed else points
    out = []
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(np.linalg.norm(b - a) / ROUTE_STEP_M))
        out.append(a + (b - a) * (np.arange(n)[:, None] / n))
    out.append(pts[-1:])
    return np.vstack(out)[:-1] if closed else np.vstack(out)


def _smooth(points: np.ndarray, closed: bool) -> np.ndarray:
    """Round the corners of a dense polyline with a moving average."""
    k = max(1, int(CORNER_SMOOTH_M / ROUTE_STEP_M))
    pad = k
    if closed:
        ext = np.vstack([points[-pad:], points, points[:pad]])
    else:
        ext = np.vstack([np.repeat(points[:1], pad, 0), points, np.repeat(points[-1:], pad, 0)])
    kernel = np.ones(k) / k
    sm = np.stack([np.convolve(ext[:, i], kernel, mode='same') for i in range(2)], axis=1)
    return sm[pad:pad + len(points)]


def street_route(scene: Scene) -> tuple:
    """Centre-line route (layout xy, dense) and whether it is a closed loop."""
    lim = scene.half_m - ROUTE_END_MARGIN_M
    rx, ry = np.sort(scene.roads_x), np.sort(scene.roads_y)
    if len(rx) >= 2 and len(ry) >= 2:
        corners = np.array([[ry[0], rx[0]], [ry[1], rx[0]], [ry[1], rx[1]], [ry[0], rx[1]]])
        return _smooth(_densify(corners, True), True), True
    # One street each way: out along x, turn at the crossing, out along y, and back.
    y0, x0 = rx[0], ry[0]
    pts = np.array([[-lim, y0], [x0, y0], [x0, lim], [x0, -lim], [x0, y0], [lim, y0]])
    return _smooth(_densify(pts, False), False), False


def fleet_rng(rng: np.random.Generator, kind: str, k: int) -> np.random.Generator:
    """Return vehicle k's random generator.

    The first vehicle of a kind uses the world's own (so one-vehicle worlds stay as they
    were), the others an independent stream derived from its seed.
    """
    if k == 0:
        return rng
    seq = rng.bit_generator.seed_seq
    return np.random.default_rng(np.random.SeedSequence(
        entropy=seq.entropy, spawn_key=tuple(seq.spawn_key) + (7, int(kind == AERIAL), k)))


def _fleet(scene: Scene, rng: np.random.Generator, kind: str, count: int,
           one: Callable[[Scene, np.random.Generator, int], List[CameraSample]]
           ) -> List[CameraSample]:
    """Camera poses of ``count`` vehicles of a kind, vehicle k made by ``one(scene, rng, k)``."""
    out: List[CameraSample] = []
    for k in range(count):
        out += one(scene, fleet_rng(rng, kind, k), k)
    return out


def ground_samples(scene: Scene, rng: np.random.Generator) -> List[CameraSample]:
    """Camera poses of every ground vehicle (``ground_vehicles``), see :func:`_car`."""
    return _fleet(scene, rng, GROUND, scene.config.ground_vehicles, _car)


def _car(scene: Scene, rng: np.random.Generator, k: int) -> List[CameraSample]:
    """Camera poses of car k, one every ``ground_spacing_m`` along the route.

    Car k starts k / ground_vehicles of the route further on (odd cars drive a closed route
    the other way round), ``fleet_stagger_s`` later, with a focal 8% longer per k.
    """
    cfg: SynthConfig = scene.config
    n = cfg.ground_num_frames
    if n == 0:
        return []
    route, closed = street_route(scene)
    if closed and k % 2 == 1:
        route = route[::-1].copy()
    seg = np.linalg.norm(np.diff(route, axis=0, append=route[:1] if closed else route[-1:]),
                         axis=1)
    s_of = np.concatenate([[0.0], np.cumsum(seg)])
    length = s_of[-1] if closed else s_of[-2]
    pts = np.vstack([route, route[:1]]) if closed else np.vstack([route, route[-1:]])
    s_raw = np.arange(n) * cfg.ground_spacing_m + rng.uniform(0, 1) + \
        length * k / max(cfg.ground_vehicles, 1)
    # Open routes ping-pong, closed ones loop.
    s = np.mod(s_raw, length) if closed else length - np.abs(np.mod(s_raw, 2 * length) - length)
    xy = np.stack([np.interp(s, s_of, pts[:, i]) for i in range(2)], axis=1)
    ahead = np.stack([np.interp(np.minimum(s + 1.0, s_of[-1]), s_of, pts[:, i])
                      for i in range(2)], axis=1)
    behind = np.stack([np.interp(np.maximum(s - 1.0, 0), s_of, pts[:, i]) for i in range(2)],
                      axis=1)
    if not closed:  # on the way back the car faces the other way
        back = np.mod(s_raw, 2 * length) > length
        ahead, behind = (np.where(back[:, None], behind, ahead),
                         np.where(back[:, None], ahead, behind))
    tangent = ahead - behind
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    right = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    xy = xy + right * (cfg.road_width_m / 4)
    intr = intrinsics_of(cfg.ground_width_px, cfg.ground_height_px,
                         cfg.ground_focal_ratio * (1.0 + 0.08 * k))
    jitter = math.radians(cfg.ground_attitude_jitter_deg)
    out = []
    period = 1e9 / cfg.ground_rate_hz
    t0 = cfg.start_time_ns + round(k * cfg.fleet_stagger_s * 1e9)
    for i in range(n):
        c = scene.layout_to_enu(np.array([xy[i, 0], xy[i, 1],
                                          cfg.ground_camera_height_m + rng.normal(0, 0.03)]))
        yaw = math.atan2(tangent[i, 1], tangent[i, 0]) + scene.yaw_rad + rng.normal(0, jitter)
        pitch = math.radians(cfg.ground_pitch_deg) + rng.normal(0, jitter)
        R = look_rotation(yaw, pitch, rng.normal(0, jitter / 2))  # noqa: N806
        out.append(CameraSample(f'ground{k}', GROUND, i, int(t0 + round(i * period)), intr,
                                _pose(R, c)))
    return out


def _clear_altitude(scene: Scene, c_layout: np.ndarray) -> float:
    """Raise a drone position above any box it would be in or just above."""
    m = scene.config.drone_clearance_m
    inside = ((scene.box_lo[:, 0] - m <= c_layout[0]) & (c_layout[0] <= scene.box_hi[:, 0] + m)
              & (scene.box_lo[:, 1] - m <= c_layout[1])
              & (c_layout[1] <= scene.box_hi[:, 1] + m))
    top = float(scene.box_hi[inside, 2].max()) + m if inside.any() else 0.0
    return max(float(c_layout[2]), top)


def drone_samples(scene: Scene, rng: np.random.Generator) -> List[CameraSample]:
    """Camera poses of every drone (``drones``), see :func:`_drone`."""
    return _fleet(scene, rng, AERIAL, scene.config.drones, _drone)


def _drone(scene: Scene, rng: np.random.Generator, d: int) -> List[CameraSample]:
    """Camera poses of drone d: lawnmower legs and / or an oblique orbit.

    Odd drones fly their legs across the even ones' (x and y swapped), from low to high; the
    orbit starts d / drones of a turn further on; the focal is 6% shorter per d and the
    stream starts d x ``fleet_stagger_s`` later.
    """
    cfg = scene.config
    n = cfg.drone_num_frames
    if n == 0:
        return []
    n_lawn = {'lawnmower': n, 'orbit': 0, 'mixed': n // 2}[cfg.drone_path]
    a_min, a_max = cfg.drone_altitude_m
    poses = []  # (layout centre, yaw in layout, pitch)
    if n_lawn:
        legs = max(2, int(round(math.sqrt(n_lawn / 4))))
        lim = scene.half_m * (1 - 2 * LAWNMOWER_MARGIN)
        per_leg = int(math.ceil(n_lawn / legs))
        for k in range(legs):
            y = -lim + 2 * lim * k / max(legs - 1, 1)
            alt = a_max - (a_max - a_min) * k / max(legs - 1, 1)
            sign = 1.0 if k % 2 == 0 else -1.0
            if d % 2 == 1:
                alt = a_min + a_max - alt
            for x in np.linspace(-lim, lim, per_leg) * sign:
                if len(poses) < n_lawn:
                    pitch = math.radians(rng.uniform(*cfg.drone_lawnmower_pitch_deg))
                    yaw = 0.0 if sign > 0 else math.pi
                    if d % 2 == 1:  # across the even drones' legs
                        poses.append((np.array([y, x, alt]), yaw + math.pi / 2, pitch))
                    else:
                        poses.append((np.array([x, y, alt]), yaw, pitch))
    n_orbit = n - n_lawn
    for i_orbit in range(n_orbit):
        phi = 2 * math.pi * (i_orbit / n_orbit + d / max(cfg.drones, 1))
        pitch_deg = rng.uniform(*cfg.drone_orbit_pitch_deg)
        alt = rng.uniform(a_min, a_max) if n_orbit > 1 else (a_min + a_max) / 2
        radius = min(alt / math.tan(math.radians(-pitch_deg)),
                     ORBIT_RADIUS_SHARE * 2 * scene.half_m)
        c = np.array([radius * math.cos(phi), radius * math.sin(phi), alt])
        poses.append((c, phi + math.pi, math.radians(pitch_deg)))
    intr = intrinsics_of(cfg.drone_width_px, cfg.drone_height_px,
                         cfg.drone_focal_ratio * (1.0 - 0.06 * d))
    period = 1e9 / cfg.drone_rate_hz
    t0 = cfg.start_time_ns + round((cfg.stream_offset_s + d * cfg.fleet_stagger_s) * 1e9)
    out = []
    for i, (c, yaw, pitch) in enumerate(poses):
        c = c + np.array([rng.normal(0, 0.5), rng.normal(0, 0.5), rng.normal(0, 0.5)])
        c[2] = _clear_altitude(scene, c)
        R = look_rotation(yaw + scene.yaw_rad + rng.normal(0, 0.03), pitch,  # noqa: N806
                          rng.normal(0, 0.02))
        out.append(CameraSample(f'drone{d}', AERIAL, i, int(t0 + round(i * period)), intr,
                                _pose(R, scene.layout_to_enu(c))))
    return out


def all_samples(scene: Scene, rng: np.random.Generator) -> List[CameraSample]:
    """Every vehicle's stream, interleaved in time order."""
    samples = ground_samples(scene, rng) + drone_samples(scene, rng)
    return sorted(samples, key=lambda s: (s.stamp_ns, s.vehicle))
