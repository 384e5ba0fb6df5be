"""Surface colours of the synthetic world: ground, roads, facades, roofs, poles and trees.

Each function takes layout-frame coordinates of surface points and the filter width ``w`` (m)
and returns linear RGB albedo in [0, 1] (float32, shape (N, 3)), prefiltered to ``w``.
``surface_albedo`` dispatches on the hit box and face; ``shade`` adds sun lighting.
"""

from __future__ import annotations

import numpy as np

from cvdsfm_ros.core.synth import textures as tx
from cvdsfm_ros.core.synth.scene import (BUILDING, CROWN, FACE_NORMALS, GROUND_FACE, POLE,
                                         STYLE, TOP_FACE, TRUNK, Scene)

F32 = np.float32

GRASS = np.array([0.30, 0.42, 0.19], F32)
SOIL = np.array([0.46, 0.40, 0.29], F32)
PAVED = np.array([0.56, 0.54, 0.50], F32)
ASPHALT = np.array([0.20, 0.20, 0.21], F32)
SIDEWALK = np.array([0.62, 0.60, 0.56], F32)
PAINT = np.array([0.90, 0.90, 0.86], F32)
PATCH_PALETTE = np.array([[0.18, 0.16, 0.13], [0.70, 0.66, 0.58], [0.38, 0.48, 0.22],
                          [0.55, 0.35, 0.25], [0.25, 0.30, 0.35], [0.80, 0.72, 0.40]], F32)
GLASS = np.array([0.20, 0.25, 0.32], F32)
WINDOW_PALETTE = np.array([[0.16, 0.20, 0.28], [0.85, 0.75, 0.45], [0.75, 0.70, 0.60],
                           [0.45, 0.55, 0.65], [0.10, 0.10, 0.12], [0.60, 0.30, 0.25]], F32)
FRAME = np.array([0.88, 0.87, 0.84], F32)
METAL = np.array([0.50, 0.50, 0.53], F32)
BARK = np.array([0.32, 0.24, 0.16], F32)
LEAVES = np.array([0.20, 0.36, 0.14], F32)
SKY_HORIZON = np.array([0.80, 0.85, 0.92], F32)
SKY_ZENITH = np.array([0.42, 0.58, 0.85], F32)

LANE_LINE_HALF_M = 0.075
EDGE_LINE_INSET_M = 0.35
DASH_PERIOD_M, DASH_LENGTH_M = 6.0, 3.0
TILE_M, JOINT_M = 0.6, 0.025
CURB_M = 0.2
ZEBRA_PERIOD_M, ZEBRA_START_M, ZEBRA_LENGTH_M = 1.0, 1.0, 3.0
WINDOW_FRAME_M = 0.08
WINDOW_SILL_M = 0.9
PARAPET_M = 0.45
BRICK_H_M, BRICK_L_M, MORTAR_M = 0.25, 0.5, 0.025


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Blend colours (N, 3) or (3,) by weights t (N,)."""
    return a + (b - a) * t[:, None]


def _salt(scene: Scene, k: int) -> int:
    """Texture salt of layer k for the scene's seed."""
    return (scene.seed * 1009 + k * 7919) & 0x7FFFFFFF


def _palette(palette: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Pick palette colours by values u in [0, 1)."""
    return palette[np.minimum((u * len(palette)).astype(int), len(palette) - 1)]


def _nearest_road(coord: np.ndarray, roads: np.ndarray) -> tuple:
    """Signed offset from the nearest road centreline and that road's index."""
    d = coord[:, None] - roads[None, :]
    k = np.argmin(np.abs(d), axis=1)
    return d[np.arange(len(coord)), k], k


def ground_albedo(scene: Scene, x: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Colour of the ground: land cover, texture, patches, roads with markings, sidewalks."""
    cfg = scene.config
    s = lambda k: _salt(scene, k)  # noqa: E731 - local shorthand
    # Open ground: low-frequency land cover mix with multi-scale detail and patches.
    cover = tx.fbm(x, y, w, 48.0, 6.0, s(1))
    t_soil = np.clip(cover * 4 + 0.5, 0, 1)
    col = _mix(GRASS, SOIL, t_soil)
    t_paved = np.clip((tx.fbm(x + 311.0, y - 173.0, w, 64.0, 16.0, s(2)) - 0.12) * 6, 0, 1)
    col = _mix(col, PAVED, t_paved)
    detail = tx.fbm(x, y, w, 6.0, 0.015, s(3), gain=0.7)
    col = col * (1 + 1.3 * detail)[:, None]
    for k, (cell, dens) in enumerate(((7.0, 0.35), (1.7, 0.3), (0.45, 0.25))):
        a, u = tx.patches(x, y, w, cell, dens, s(10 + k))
        col = _mix(col, _palette(PATCH_PALETTE, u) * (0.8 + 0.4 * u[:, None]), 0.75 * a)

    half_road = cfg.road_width_m / 2
    dx, kx = _nearest_road(y, scene.roads_x)   # offset across roads along x
    dy, ky = _nearest_road(x, scene.roads_y)   # offset across roads along y
    cov_x = tx.box_coverage(dx, half_road, w)
    cov_y = tx.box_coverage(dy, half_road, w)
    walk_half = half_road + cfg.sidewalk_width_m
    walk = np.maximum(tx.box_coverage(dx, walk_half, w), tx.box_coverage(dy, walk_half, w))

    # Sidewalk: repetitive tiles with joints, a curb line.
    tiles = 1 - 0.45 * np.maximum(tx.pulse_train(x, TILE_M, JOINT_M, w),
                                  tx.pulse_train(y, TILE_M, JOINT_M, w))
    side = SIDEWALK * (tiles * (1 + 0.6 * tx.fbm(x, y, w, 3.0, 0.02, s(4))))[:, None]
    curb = np.maximum(tx.box_coverage(np.abs(dx) - half_road - CURB_M / 2, CURB_M / 2, w),
                      tx.box_coverage(np.abs(dy) - half_road - CURB_M / 2, CURB_M / 2, w))
    side = _mix(side, PAVED * 1.25, curb)
    col = _mix(col, side, walk)

    # Asphalt with wear patches, then the paint of each road, away from crossings.
    road = np.maximum(cov_x, cov_y)
    asph = ASPHALT * (1 + 0.9 * tx.fbm(x, y, w, 4.0, 0.05, s(5), gain=0.75)
                      + 0.9 * tx.fbm(x, y, w, 0.25, 0.006, s(7), gain=0.85))[:, None]
    for k, (cell, dens) in enumerate(((5.0, 0.3), (1.2, 0.3))):
        a, u = tx.patches(x, y, w, cell, dens, s(20 + k))
        asph = _mix(asph, ASPHALT * (0.6 + 0.8 * u[:, None]), 0.8 * a)
    paint = np.zeros_like(x)
    for d, along, cov_other, other_d in ((dx, x, cov_y, dy), (dy, y, cov_x, dx)):
        centre = tx.box_coverage(d, LANE_LINE_HALF_M, w) * tx.pulse_train(
            along, DASH_PERIOD_M, DASH_LENGTH_M, w)
        edge = tx.box_coverage(np.abs(d) - (half_road - EDGE_LINE_INSET_M),
                               LANE_LINE_HALF_M, w)
        # Zebra crossings just before each intersection: stripes across the lane direction.
        zone = np.abs(other_d) - walk_half - ZEBRA_START_M - ZEBRA_LENGTH_M / 2
        zebra = tx.box_coverage(zone, ZEBRA_LENGTH_M / 2, w) * tx.pulse_train(
            d + half_road, ZEBRA_PERIOD_M, ZEBRA_PERIOD_M / 2, w) * \
            tx.box_coverage(d, half_road - 0.5, w)
        paint = np.maximum(paint, np.maximum(centre + edge, zebra) * (1 - cov_other))
    asph = _mix(asph, PAINT * (0.9 + 0.2 * tx.fbm(x, y, w, 1.0, 0.02, s(6)))[:, None],
                np.clip(paint, 0, 1) * 0.9)
    return np.clip(_mix(col, asph, road), 0, 1)


def facade_albedo(scene: Scene, b: np.ndarray, face: np.ndarray, s: np.ndarray,
                  z: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Colour of building walls: plaster or brick, window grid with frames."""
    st = scene.box_style[b]
    salt = st[:, STYLE['salt']].astype(np.int64)
    height = scene.box_hi[b, 2]
    # Per building noise: shift the texture coordinates by the building's salt.
    off = (salt % 997).astype(F32) * 13.7 + face.astype(F32) * 101.0
    wall = st[:, 0:3] * (1 + 0.8 * tx.fbm(s + off, z, w, 5.0, 0.015, _salt(scene, 30)))[:, None]
    brick = st[:, STYLE['brick']] > 0.5
    row = tx.cell_index(z, BRICK_H_M)
    mortar = np.maximum(tx.pulse_train(z, BRICK_H_M, MORTAR_M, w),
                        tx.pulse_train(s + 0.5 * BRICK_L_M * (row % 2), BRICK_L_M, MORTAR_M, w))
    wall = np.where(brick[:, None], _mix(wall, FRAME * 0.8, 0.6 * mortar), wall)

    floor_m = st[:, STYLE['floor_m']]
    period = st[:, STYLE['win_period_m']]
    width = st[:, STYLE['win_width_m']]
    win_h = st[:, STYLE['win_height_m']]
    sx = s - 0.5 * (period - width)
    sz = z - WINDOW_SILL_M
    # pulse_train takes scalar periods: evaluate in units of each building's own grid.
    u, v = sx / period, sz / floor_m
    wu, wv = w / period, w / floor_m
    outer = _pulse_var(u, width / period, wu) * _pulse_var(v, win_h / floor_m, wv)
    inner = _pulse_var(u - WINDOW_FRAME_M / period, (width - 2 * WINDOW_FRAME_M) / period, wu) \
        * _pulse_var(v - WINDOW_FRAME_M / floor_m, (win_h - 2 * WINDOW_FRAME_M) / floor_m, wv)
    # Windows only between the sill of the ground floor and a band under the roof.
    top = height - PARAPET_M - 0.8
    inside = _box_var(z - (WINDOW_SILL_M + top) / 2, np.maximum(top - WINDOW_SILL_M, 0) / 2, w)
    col_i, row_i = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    pick = tx.hash01(col_i * 7 + face, row_i, _salt(scene, 31) + salt)
    varied = _palette(WINDOW_PALETTE, pick) * (0.85 + 0.3 * pick[:, None])
    repetitive = st[:, STYLE['repetitive']] > 0.5
    # Per-window colours fade to their mean where a pixel spans several windows.
    fade = np.clip(2 - 4 * w / np.minimum(period, floor_m), 0, 1)
    mean_window = WINDOW_PALETTE.mean(axis=0)
    varied = _mix(mean_window, varied, fade)
    glass = np.where(repetitive[:, None], GLASS, varied)
    glass = glass * (1 + 0.25 * tx.fbm(s, z, w, 0.8, 0.02, _salt(scene, 32)))[:, None]
    col = _mix(wall, FRAME, outer * inside)
    return np.clip(_mix(col, glass, inner * inside), 0, 1)


def _pulse_var(x: np.ndarray, duty: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Box-filtered unit-period pulse train with a per-point duty cycle."""
    w = np.maximum(w, F32(1e-6))

    def integral(t: np.ndarray) -> np.ndarray:
        k = np.floor(t)
        return k * duty + np.minimum(t - k, duty)

    return np.clip((integral(x + w / 2) - integral(x - w / 2)) / w, 0, 1)


def _box_var(d: np.ndarray, half: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Box-filtered indicator of |d| < half with a per-point half width."""
    w = np.maximum(w, F32(1e-6))
    lo = np.maximum(d - w / 2, -half)
    hi = np.minimum(d + w / 2, half)
    return np.clip((hi - lo) / w, 0, 1)


def roof_albedo(scene: Scene, b: np.ndarray, x: np.ndarray, y: np.ndarray,
                w: np.ndarray) -> np.ndarray:
    """Colour of flat roofs: gravel texture, roof units, a lighter parapet band."""
    st = scene.box_style[b]
    lo, hi = scene.box_lo[b], scene.box_hi[b]
    col = st[:, 3:6] * (1 + 0.9 * tx.fbm(x, y, w, 4.0, 0.015, _salt(scene, 40)))[:, None]
    for k, (cell, dens) in enumerate(((3.0, 0.45), (0.9, 0.3))):
        a, u = tx.patches(x, y, w, cell, dens, _salt(scene, 41 + k))
        col = _mix(col, _palette(PATCH_PALETTE, u) * 0.5 + 0.35, 0.85 * a)
    edge = np.minimum(np.minimum(x - lo[:, 0], hi[:, 0] - x),
                      np.minimum(y - lo[:, 1], hi[:, 1] - y))
    band = tx.box_coverage(edge, PARAPET_M, w)
    return np.clip(_mix(col, FRAME * 0.75, band), 0, 1)


def thin_albedo(scene: Scene, b: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                w: np.ndarray) -> np.ndarray:
    """Colour of poles, trunks and tree crowns."""
    kind = scene.box_kind[b]
    base = np.where((kind == POLE)[:, None], METAL, np.where((kind == TRUNK)[:, None], BARK,
                                                             LEAVES))
    leafy = (kind == CROWN).astype(F32)
    n = tx.fbm(x + z * 0.7, y - z * 0.9, w, 1.5, 0.02, _salt(scene, 50), gain=0.8)
    return np.clip(base * (1 + (0.4 + 1.6 * leafy) * n)[:, None], 0, 1)


def surface_albedo(scene: Scene, p: np.ndarray, box: np.ndarray, face: np.ndarray,
                   w: np.ndarray) -> np.ndarray:
    """Albedo at layout-frame points p (N, 3) on box ``box`` (-1: ground) and face ``face``."""
    out = np.zeros((len(p), 3), F32)
    x, y, z = (p[:, i].astype(F32) for i in range(3))
    w = w.astype(F32)
    ground = box < 0
    if ground.any():
        out[ground] = ground_albedo(scene, x[ground], y[ground], w[ground])
    kinds = np.where(ground, -1, scene.box_kind[np.maximum(box, 0)])
    roof = (kinds == BUILDING) & (face == TOP_FACE)
    if roof.any():
        out[roof] = roof_albedo(scene, box[roof], x[roof], y[roof], w[roof])
    wall = (kinds == BUILDING) & (face != TOP_FACE)
    if wall.any():
        b, f = box[wall], face[wall]
        along_y = f < 2
        lo = scene.box_lo[b]
        s = np.where(along_y, y[wall] - lo[:, 1], x[wall] - lo[:, 0])
        out[wall] = facade_albedo(scene, b, f, s, z[wall] - lo[:, 2], w[wall])
    thin = (kinds != BUILDING) & ~ground
    if thin.any():
        out[thin] = thin_albedo(scene, box[thin], x[thin], y[thin], z[thin], w[thin])
    return out


def shade(scene: Scene, albedo: np.ndarray, face: np.ndarray, lit: np.ndarray) -> np.ndarray:
    """Lambertian sun + ambient lighting; ``lit`` in [0, 1] is 0 in cast shadow."""
    amb = scene.config.ambient
    ndotl = np.maximum(FACE_NORMALS[face] @ scene.sun_layout, 0).astype(F32)
    flat = amb + (1 - amb) * max(float(scene.sun_layout[2]), 0.0)  # ground in full sun
    light = (amb + (1 - amb) * ndotl * lit) / flat
    return np.clip(albedo * light[:, None], 0, 1)


def sky(d: np.ndarray) -> np.ndarray:
    """Colour of rays (N, 3) that hit nothing: a smooth horizon-to-zenith gradient."""
    t = np.clip(d[:, 2], 0, 1).astype(F32) ** 0.6
    return _mix(SKY_HORIZON, SKY_ZENITH, t)


__all__ = ['GROUND_FACE', 'surface_albedo', 'shade', 'sky']
