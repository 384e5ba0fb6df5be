"""The geometry of a synthetic world: a street grid, box buildings, poles and trees.

Geometry lives in a *layout* frame, the ENU map frame rotated about the up axis by
``layout_yaw_deg`` so that streets and buildings are axis-aligned there (the ray caster's slab
test wants axis-aligned boxes) while they are not aligned with east and north in the map.
The ground is the plane u = 0 of ENU (and of the layout frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, List

import numpy as np

from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.synth.config import SynthConfig

F32 = np.float32

# Box kinds.
BUILDING, POLE, TRUNK, CROWN = 0, 1, 2, 3
KIND_NAMES = {BUILDING: 'building', POLE: 'pole', TRUNK: 'trunk', CROWN: 'crown'}

# Face ids of a box hit: -x, +x, -y, +y, -z, +z; the ground plane gets GROUND_FACE.
TOP_FACE = 5
GROUND_FACE = 6
FACE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1],
                         [0, 0, 1]], F32)

# Building style columns (per box, float32).
STYLE_COLUMNS = ('wall_r', 'wall_g', 'wall_b', 'roof_r', 'roof_g', 'roof_b', 'floor_m',
                 'win_period_m', 'win_width_m', 'win_height_m', 'repetitive', 'brick', 'salt')
STYLE = {name: i for i, name in enumerate(STYLE_COLUMNS)}

WALL_PALETTE = np.array([[0.72, 0.66, 0.58], [0.62, 0.36, 0.28], [0.80, 0.78, 0.72],
                         [0.48, 0.50, 0.54], [0.70, 0.58, 0.40], [0.55, 0.30, 0.22],
                         [0.86, 0.84, 0.80], [0.40, 0.44, 0.40]], F32)
ROOF_PALETTE = np.array([[0.30, 0.30, 0.32], [0.52, 0.26, 0.20], [0.62, 0.60, 0.56],
                         [0.24, 0.26, 0.24], [0.45, 0.42, 0.38]], F32)

# Clearances of the layout generator (m).
BUILDING_SETBACK_M = 1.5
BUILDING_GAP_M = 3.0
EDGE_MARGIN_M = 2.0
POLE_SIZE_M = (0.25, 6.0)
POLE_CURB_OFFSET_M = 0.6
TRUNK_SIZE_M = (0.4, 2.5, 4.0)
CROWN_SIZE_M = (2.5, 5.0)
PLACEMENT_TRIES = 4000


class SceneError(ValueError):
    """A world cannot be generated from the given configuration."""


def rot_z(yaw_rad: float) -> np.ndarray:
    """Return the 3x3 rotation about the up axis by ``yaw_rad`` (CCW)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Scene:
    """A generated world: everything the renderer needs, in the layout frame."""

    config: SynthConfig
    seed: int
    datum: Datum
    yaw_rad: float             # layout frame rotation from ENU (CCW about up)
    half_m: float              # the scene spans [-half, half]^2 in the layout frame
    roads_x: np.ndarray        # layout y of each road running along x
    roads_y: np.ndarray        # layout x of each road running along y
    box_lo: np.ndarray         # (B, 3) float32 lower corners, layout frame
    box_hi: np.ndarray         # (B, 3) float32 upper corners
    box_kind: np.ndarray       # (B,) int
    box_style: np.ndarray      # (B, len(STYLE_COLUMNS)) float32
    sun_layout: np.ndarray     # (3,) unit vector towards the sun, layout frame

    @property
    def R_map_layout(self) -> np.ndarray:  # noqa: N802
        """Rotation taking layout-frame vectors into the ENU map frame."""
        return rot_z(self.yaw_rad)

    @property
    def local_frame(self) -> LocalFrame:
        """Geodetic conversions about the scene's datum."""
        return LocalFrame(self.datum)

    def enu_to_layout(self, p_enu: np.ndarray) -> np.ndarray:
        """Rotate ENU points or vectors (..., 3) into the layout frame."""
        return np.asarray(p_enu, float) @ self.R_map_layout

    def layout_to_enu(self, p_layout: np.ndarray) -> np.ndarray:
        """Rotate layout-frame points or vectors (..., 3) into ENU."""
        return np.asarray(p_layout, float) @ self.R_map_layout.T

    @property
    def max_height_m(self) -> float:
        """Height of the tallest box."""
        return float(self.box_hi[:, 2].max()) if len(self.box_hi) else 0.0

    def boxes_of(self, kind: int) -> np.ndarray:
        """Return the indices of the boxes of one kind."""
        return np.flatnonzero(self.box_kind == kind)

    def to_json(self) -> Dict[str, Any]:
        """Describe the world (roads, buildings, poles, trees) in ENU for world.json."""
        cfg = self.config
        far = self.half_m
        roads: List[Dict[str, Any]] = []
        for axis, positions in (('x', self.roads_x), ('y', self.roads_y)):
            for p in positions:
                a = np.array([-far, p, 0.0]) if axis == 'x' else np.array([p, -far, 0.0])
                b = np.array([far, p, 0.0]) if axis == 'x' else np.array([p, far, 0.0])
                roads.append({'start_enu_m': _r(self.layout_to_enu(a)[:2]),
                              'end_enu_m': _r(self.layout_to_enu(b)[:2]),
                              'width_m': cfg.road_width_m,
                              'sidewalk_width_m': cfg.sidewalk_width_m})
        objects: Dict[str, List[Dict[str, Any]]] = {k: [] for k in KIND_NAMES.values()}
        for i in range(len(self.box_lo)):
            lo, hi = self.box_lo[i].astype(float), self.box_hi[i].astype(float)
            corners = np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0],
                                [lo[0], hi[1], 0]])
            item = {'id': i, 'footprint_enu_m': _r(self.layout_to_enu(corners)[:, :2]),
                    'centre_enu_m': _r(self.layout_to_enu((lo + hi) / 2)[:2]),
                    'base_m': round(float(lo[2]), 3), 'height_m': round(float(hi[2]), 3)}
            if self.box_kind[i] == BUILDING:
                st = self.box_style[i]
                item['repetitive_facade'] = bool(st[STYLE['repetitive']] > 0.5)
            objects[KIND_NAMES[int(self.box_kind[i])]].append(item)
        return {'layout_yaw_rad': self.yaw_rad, 'extent_m': 2 * self.half_m,
                'sun_enu': _r(self.layout_to_enu(self.sun_layout)), 'roads': roads,
                'buildings': objects['building'], 'poles': objects['pole'],
                'trees': [{'trunk': t, 'crown': c}
                          for t, c in zip(objects['trunk'], objects['crown'])]}


def _r(a: np.ndarray) -> Any:
    """Round an array for JSON."""
    return np.round(np.asarray(a, float), 4).tolist()


def _road_positions(rng: np.random.Generator, count: int, half: float) -> np.ndarray:
    """Evenly spread road offsets across the scene with some jitter."""
    if count == 1:
        return np.array([rng.uniform(-0.1, 0.1) * half])
    base = np.linspace(-half, half, count + 2)[1:-1] * (1.0 if count > 2 else 0.9)
    step = 2 * half / (count + 1)
    return base + rng.uniform(-0.12, 0.12, count) * step


def _overlaps(lo: np.ndarray, hi: np.ndarray, los: List, his: List, gap: float) -> bool:
    """Whether the 2-D rectangle [lo, hi] comes closer than gap to any placed one."""
    for a, b in zip(los, his):
        if lo[0] < b[0] + gap and hi[0] > a[0] - gap and lo[1] < b[1] + gap \
                and hi[1] > a[1] - gap:
            return True
    return False


def _on_road(lo: np.ndarray, hi: np.ndarray, roads_x: np.ndarray, roads_y: np.ndarray,
             clearance: float) -> bool:
    """Whether a rectangle intrudes on a road corridor of half-width ``clearance``."""
    return bool(np.any((lo[1] < roads_x + clearance) & (hi[1] > roads_x - clearance))
                or np.any((lo[0] < roads_y + clearance) & (hi[0] > roads_y - clearance)))


def build_scene(config: SynthConfig, seed: int) -> Scene:
    """Generate the world of a configuration, deterministically from the seed."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    half = config.extent_m / 2
    roads_x = _road_positions(rng, config.num_roads_x, half)
    roads_y = _road_positions(rng, config.num_roads_y, half)
    corridor = config.road_width_m / 2 + config.sidewalk_width_m
    los, his, kinds, styles = [], [], [], []

    # Buildings: rejection sampling of footprints off the road corridors.
    placed_lo: List[np.ndarray] = []
    placed_hi: List[np.ndarray] = []
    lim = half - EDGE_MARGIN_M
    smin, smax = config.building_size_m
    for _ in range(PLACEMENT_TRIES):
        if len(placed_lo) >= config.num_buildings:
            break
        size = rng.uniform(smin, smax, 2)
        if size.max() > 2 * lim:
            continue
        lo = rng.uniform(-lim, lim - size)
        hi = lo + size
        if _on_road(lo, hi, roads_x, roads_y, corridor + BUILDING_SETBACK_M) \
                or _overlaps(lo, hi, placed_lo, placed_hi, BUILDING_GAP_M):
            continue
        placed_lo.append(lo)
        placed_hi.append(hi)
        height = rng.uniform(*config.building_height_m)
        los.append([lo[0], lo[1], 0.0])
        his.append([hi[0], hi[1], height])
        kinds.append(BUILDING)
        styles.append(_building_style(rng, config))
    if len(placed_lo) < min(config.num_buildings, 3):
        raise SceneError(f'only {len(placed_lo)} of {config.num_buildings} buildings fit '
                         f'into {config.extent_m} m with these roads; enlarge extent_m')

    # Poles along the sidewalks, skipping intersections.
    ps, ph = POLE_SIZE_M
    offset = config.road_width_m / 2 + POLE_CURB_OFFSET_M
    for axis, positions, crossing in ((0, roads_x, roads_y), (1, roads_y, roads_x)):
        for p in positions:
            for side in (-1.0, 1.0):
                phase = rng.uniform(0, config.pole_spacing_m)
                for a in np.arange(-lim + phase, lim, config.pole_spacing_m):
                    if np.any(np.abs(a - crossing) < corridor + 1.0):
                        continue
                    c = np.array([a, p + side * offset]) if axis == 0 else \
                        np.array([p + side * offset, a])
                    los.append([c[0] - ps / 2, c[1] - ps / 2, 0.0])
                    his.append([c[0] + ps / 2, c[1] + ps / 2, ph])
                    kinds.append(POLE)
                    styles.append(np.zeros(len(STYLE_COLUMNS), F32))

    # Trees: a trunk and a crown box in open ground.
    tw, th0, th1 = TRUNK_SIZE_M
    trees = 0
    for _ in range(PLACEMENT_TRIES):
        if trees >= config.num_trees:
            break
        cs = rng.uniform(*CROWN_SIZE_M)
        c = rng.uniform(-lim + cs / 2, lim - cs / 2, 2)
        lo, hi = c - cs / 2, c + cs / 2
        if _on_road(lo, hi, roads_x, roads_y, config.road_width_m / 2 + 0.5) \
                or _on_road(c - tw, c + tw, roads_x, roads_y, corridor) \
                or _overlaps(lo, hi, placed_lo, placed_hi, 1.0):
            continue
        placed_lo.append(lo)
        placed_hi.append(hi)
        trunk_h = rng.uniform(th0, th1)
        los += [[c[0] - tw / 2, c[1] - tw / 2, 0.0], [lo[0], lo[1], trunk_h - 0.3]]
        his += [[c[0] + tw / 2, c[1] + tw / 2, trunk_h], [hi[0], hi[1], trunk_h + 0.8 * cs]]
        kinds += [TRUNK, CROWN]
        styles += [np.zeros(len(STYLE_COLUMNS), F32)] * 2
        trees += 1

    az = math.radians(config.sun_azimuth_deg)
    el = math.radians(config.sun_elevation_deg)
    yaw = math.radians(config.layout_yaw_deg)
    sun_enu = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    datum = Datum(config.datum_lat_deg, config.datum_lon_deg, config.datum_alt_m)
    return Scene(config=config, seed=seed, datum=datum, yaw_rad=yaw, half_m=half,
                 roads_x=roads_x.astype(F32), roads_y=roads_y.astype(F32),
                 box_lo=np.array(los, F32).reshape(-1, 3),
                 box_hi=np.array(his, F32).reshape(-1, 3),
                 box_kind=np.array(kinds, int), box_style=np.array(styles, F32).reshape(
                     -1, len(STYLE_COLUMNS)),
                 sun_layout=(sun_enu @ rot_z(yaw)).astype(F32))


def _building_style(rng: np.random.Generator, config: SynthConfig) -> np.ndarray:
    """Draw the facade and roof look of one building."""
    wall = WALL_PALETTE[rng.integers(len(WALL_PALETTE))] * rng.uniform(0.85, 1.1, 3)
    roof = ROOF_PALETTE[rng.integers(len(ROOF_PALETTE))] * rng.uniform(0.85, 1.1, 3)
    period = rng.uniform(2.4, 4.2)
    st = np.zeros(len(STYLE_COLUMNS), F32)
    st[0:3] = np.clip(wall, 0, 1)
    st[3:6] = np.clip(roof, 0, 1)
    st[STYLE['floor_m']] = rng.uniform(2.9, 3.6)
    st[STYLE['win_period_m']] = period
    st[STYLE['win_width_m']] = period * rng.uniform(0.35, 0.7)
    st[STYLE['win_height_m']] = rng.uniform(1.2, 1.9)
    st[STYLE['repetitive']] = float(rng.uniform() < config.repetitive_facade_fraction)
    st[STYLE['brick']] = float(rng.uniform() < 0.35)
    st[STYLE['salt']] = float(rng.integers(1, 1 << 20))
    return st
