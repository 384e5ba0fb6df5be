"""The satellite orthophoto of a synthetic world: a nadir render on the UTM grid, as GeoTIFF.

Every UTM pixel centre is taken to ENU through the datum's LocalFrame and the scene is cast
straight down there, so the geotransform is exact by construction. The appearance then differs
from the cameras' by ``satellite_appearance_change`` in [0, 1]: cast sun shadows, a colour /
gamma shift, low-frequency 'different date' tint, cars that are not in the camera world,
blur and sensor noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Tuple

import cv2
import numpy as np
import rasterio
from rasterio.transform import Affine

from cvdsfm_ros.core.synth import textures as tx
from cvdsfm_ros.core.synth.render import render_nadir
from cvdsfm_ros.core.synth.scene import Scene

F32 = np.float32
SHADOW_GAIN = 1.4            # shadow strength per unit of appearance change (clipped at 1)
GAIN_SPREAD = 0.15           # per-channel gain change at full appearance change
GAMMA_SPREAD = 0.25
TINT_AMPLITUDE = 0.25
TINT_WAVELENGTH_M = 30.0
BLUR_PX = 1.5
NOISE_STD = 0.012
CAR_AREA_M2 = 600.0          # one car per this much area at full change
CAR_SIZE_M = (1.8, 4.5)
CAR_PALETTE = np.array([[0.92, 0.92, 0.92], [0.08, 0.08, 0.09], [0.55, 0.56, 0.58],
                        [0.72, 0.73, 0.75], [0.60, 0.10, 0.08], [0.12, 0.20, 0.45],
                        [0.30, 0.32, 0.30]], F32)


@dataclass
class Ortho:
    """An orthophoto raster with its georeference."""

    rgb: np.ndarray            # (h, w, 3) uint8
    transform: Affine          # pixel (col, row) -> UTM (x, y), corner convention
    epsg: int
    e_m: np.ndarray            # (h, w) ENU east of every pixel centre
    n_m: np.ndarray            # (h, w) ENU north of every pixel centre


def utm_grid(scene: Scene, m_per_px: float, margin_m: float) -> Tuple[Affine, int, int]:
    """Geotransform and size of a UTM-aligned raster covering the scene plus a margin."""
    frame = scene.local_frame
    h = scene.half_m
    corners = scene.layout_to_enu(np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]]))
    e0, n0 = corners[:, :2].min(axis=0) - margin_m
    e1, n1 = corners[:, :2].max(axis=0) + margin_m
    x, y = frame.enu_to_utm(np.array([e0, e1, e1, e0]), np.array([n0, n0, n1, n1]))
    x0 = math.floor(x.min() / m_per_px) * m_per_px
    y1 = math.ceil(y.max() / m_per_px) * m_per_px
    width = int(math.ceil((x.max() - x0) / m_per_px))
    height = int(math.ceil((y1 - y.min()) / m_per_px))
    return Affine.translation(x0, y1) @ Affine.scale(m_per_px, -m_per_px), width, height


def pixel_centres_enu(scene: Scene, transform: Affine, width: int, height: int
                      ) -> Tuple[np.ndarray, np.ndarray]:
    """ENU east and north (h, w) of every raster pixel centre."""
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    x = transform.c + transform.a * cols + transform.b * rows
    y = transform.f + transform.d * cols + transform.e * rows
    e, n, _ = scene.local_frame.utm_to_enu(x, y)
    return np.asarray(e), np.asarray(n)


def render_ortho(scene: Scene, m_per_px: float | None = None,
                 change: float | None = None) -> Ortho:
    """Render the orthophoto of a scene (defaults from its config)."""
    cfg = scene.config
    res = cfg.satellite_m_per_px if m_per_px is None else m_per_px
    amount = cfg.satellite_appearance_change if change is None else change
    transform, width, height = utm_grid(scene, res, cfg.satellite_margin_m)
    e, n = pixel_centres_enu(scene, transform, width, height)
    rgb = render_nadir(scene, e, n, res, shadows=min(1.0, SHADOW_GAIN * amount))
    if amount > 0:
        rgb = change_appearance(scene, rgb, e, n, res, amount)
    out = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return Ortho(out, transform, scene.local_frame.utm_epsg, e, n)


def change_appearance(scene: Scene, rgb: np.ndarray, e: np.ndarray, n: np.ndarray,
                      m_per_px: float, amount: float) -> np.ndarray:
    """Make the orthophoto look taken on another day by another sensor."""
    rng = np.random.default_rng(np.random.SeedSequence([scene.seed, 7]))
    lay = scene.enu_to_layout(np.stack([e, n, np.zeros_like(e)], axis=-1)).astype(F32)
    x, y = lay[..., 0].ravel(), lay[..., 1].ravel()
    out = rgb.reshape(-1, 3).copy()
    # Cars parked on the roads' lanes (not in the camera world).
    cfg = scene.config
    n_cars = int(amount * (2 * scene.half_m) ** 2 / CAR_AREA_M2)
    roads = [(0, p) for p in scene.roads_x] + [(1, p) for p in scene.roads_y]
    cw, cl = CAR_SIZE_M
    for _ in range(n_cars):
        axis, p = roads[rng.integers(len(roads))]
        along = rng.uniform(-scene.half_m, scene.half_m)
        side = p + rng.choice([-1, 1]) * (cfg.road_width_m / 2 - 1.2)
        u, v = (x - along, y - side) if axis == 0 else (y - along, x - side)
        inside = (np.abs(u) < cl / 2) & (np.abs(v) < cw / 2)
        out[inside] = CAR_PALETTE[rng.integers(len(CAR_PALETTE))] * rng.uniform(0.9, 1.1)
    # Low-frequency tint (season, haze), global colour and gamma shift.
    w = np.full(x.shape, F32(m_per_px))
    for c in range(3):
        tint = tx.fbm(x, y, w, TINT_WAVELENGTH_M, TINT_WAVELENGTH_M / 4, scene.seed * 31 + c)
        out[:, c] *= 1 + 2 * TINT_AMPLITUDE * amount * tint
    gain = 1 + amount * rng.uniform(-GAIN_SPREAD, GAIN_SPREAD, 3)
    gamma = 1 + amount * rng.uniform(-GAMMA_SPREAD, GAMMA_SPREAD)
    out = np.clip(out * gain, 0, 1) ** gamma
    img = out.reshape(rgb.shape).astype(F32)
    sigma = BLUR_PX * amount
    if sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img = img + rng.normal(0, NOISE_STD * amount, img.shape).astype(F32)
    return np.clip(img, 0, 1)


def write_geotiff(path: Path | str, ortho: Ortho) -> None:
    """Write an orthophoto as an RGB uint8 GeoTIFF in its UTM CRS."""
    h, w = ortho.rgb.shape[:2]
    with rasterio.open(Path(path), 'w', driver='GTiff', width=w, height=h, count=3,
                       dtype='uint8', crs=rasterio.crs.CRS.from_epsg(ortho.epsg),
                       transform=ortho.transform, compress='deflate',
                       photometric='RGB') as dst:
        dst.write(np.moveaxis(ortho.rgb, -1, 0))
