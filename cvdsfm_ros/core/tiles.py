"""Georeferenced satellite / orthophoto rasters cut into north-up ENU-aligned tiles.

A :class:`GeoRaster` opens a raster of any CRS with rasterio and serves :class:`Tile` crops
whose pixel grid is aligned with the local ENU map frame (columns run east, rows run south,
square pixels of ``m_per_px`` metres). Each output pixel is sampled at its exact ENU position
converted through :meth:`LocalFrame.enu_to_crs` into the raster's CRS, so the ENU <-> pixel
mapping of a tile is exact even where the raster's grid is rotated against ENU (UTM meridian
convergence) or is geographic (EPSG:4326): the per-pixel sampling *is* the reprojection.
Only the window of the raster under the crop is read.

Pixel convention: OpenCV's, pixel centres at integer ``(u, v)``; the GDAL geotransform of a
tile uses GDAL's corner convention (its pixel ``(col, row)`` = OpenCV ``(u + 0.5, v + 0.5)``).
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Tuple

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.windows import Window

from cvdsfm_ros.core.geodesy import LocalFrame

LOG = logging.getLogger(__name__)

# Samples per raster edge used to find its ENU bounding box.
_EDGE_SAMPLES = 33


class TileError(ValueError):
    """A crop was requested off the raster, or the raster cannot be read."""


class OffRasterError(TileError):
    """A crop that does not overlap the raster at all: "no estimate", not a failure."""


OFF_RASTER = 'off the raster'  # the phrase that names this case in messages (GetTile too)


@dataclass(frozen=True)
class Tile:
    """A north-up, ENU-aligned crop of a raster.

    ``image`` is HxWx3 RGB uint8, ``mask`` HxW bool (True where the raster has data).
    ``geotransform`` is the GDAL 6-tuple in ``crs`` units (metres of ENU at the datum).
    """

    image: np.ndarray
    mask: np.ndarray
    crs: str
    geotransform: Tuple[float, float, float, float, float, float]
    m_per_px: float
    center_enu_m: Tuple[float, float]

    @property
    def valid_fraction(self) -> float:
        """Share of the tile's pixels that hold raster data (0 when wholly off the raster)."""
        return float(np.count_nonzero(self.mask)) / max(self.mask.size, 1)

    @property
    def size_px(self) -> Tuple[int, int]:
        """(width, height) of the tile in pixels."""
        return int(self.image.shape[1]), int(self.image.shape[0])

    def px_to_enu(self, uv) -> np.ndarray:
        """Map OpenCV pixel coordinates (..., 2) to ENU (east, north) metres (..., 2)."""
        uv = np.asarray(uv, float)
        gt = self.geotransform
        e = gt[0] + (uv[..., 0] + 0.5) * gt[1]
        n = gt[3] + (uv[..., 1] + 0.5) * gt[5]
        return np.stack([e, n], axis=-1)

    def enu_to_px(self, xy) -> np.ndarray:
        """Map ENU (east, north) metres (..., 2) to OpenCV pixel coordinates (..., 2)."""
        xy = np.asarray(xy, float)
        gt = self.geotransform
        u = (xy[..., 0] - gt[0]) / gt[1] - 0.5
        v = (xy[..., 1] - gt[3]) / gt[5] - 0.5
        return np.stack([u, v], axis=-1)

    def contains_enu(self, xy) -> np.ndarray:
        """Whether ENU points fall inside the tile's pixel grid."""
        uv = self.enu_to_px(xy)
        w, h = self.size_px
        return ((uv[..., 0] >= -0.5) & (uv[..., 0] <= w - 0.5)
                & (uv[..., 1] >= -0.5) & (uv[..., 1] <= h - 0.5))


def open_georeferenced(path: Path, what: str, error: type) -> Any:
    """Open a raster with rasterio; ``error(message)`` when unreadable or without a CRS."""
    try:
        ds = rasterio.open(path)
    except (rasterio.errors.RasterioIOError, OSError) as e:
        raise error(f'cannot open {what} {path}: {e}') from None
    if ds.crs is None:
        ds.close()
        raise error(f'{what} {path} has no CRS (not georeferenced)')
    return ds


def enu_crs_string(frame: LocalFrame) -> str:
    """PROJ string of the ENU plane at the datum (orthographic on WGS84, exact on the surface)."""
    d = frame.datum
    return f'+proj=ortho +lat_0={d.lat_deg!r} +lon_0={d.lon_deg!r} +ellps=WGS84 +units=m'


class GeoRaster:
    """A georeferenced raster that serves ENU-aligned :class:`Tile` crops (LRU-cached)."""

    def __init__(self, path: Path | str, local_frame: LocalFrame, cache_size: int = 32) -> None:
        self.path = Path(path)
        self.frame = local_frame
        self.cache_size = int(cache_size)
        self._cache: 'OrderedDict[tuple, Tile]' = OrderedDict()
        self._ds = open_georeferenced(self.path, 'raster', TileError)
        self.crs = self._ds.crs.to_string()
        self._inv = ~self._ds.transform
        self._bands = self._rgb_bands()
        self.enu_bounds_m = self._enu_bounds()
        self.m_per_px = self._native_m_per_px()
        LOG.debug('raster %s: %s, %.3f m/px, ENU bounds %s', self.path, self.crs,
                  self.m_per_px, self.enu_bounds_m)

    def close(self) -> None:
        """Close the underlying rasterio dataset."""
        self._ds.close()

    def __enter__(self) -> 'GeoRaster':
        """Context manager entry."""
        return self

    def __exit__(self, *exc) -> None:
        """Context manager exit: close the dataset."""
        self.close()

    # -- geometry of the raster ------------------------------------------------------------
    def _rgb_bands(self) -> Tuple[int, int, int]:
        n = self._ds.count
        if n >= 3:
            return (1, 2, 3)
        return (1, 1, 1)

    def _edge_pixels(self) -> np.ndarray:
        w, h = self._ds.width, self._ds.height
        t = np.linspace(0.0, 1.0, _EDGE_SAMPLES)
        cols = np.concatenate([t * w, np.full_like(t, w), t * w, np.zeros_like(t)])
        rows = np.concatenate([np.zeros_like(t), t * h, np.full_like(t, h), t * h])
        return np.stack([cols, rows], axis=1)

    def _pixel_to_crs(self, cols, rows) -> Tuple[np.ndarray, np.ndarray]:
        a = self._ds.transform
        x = a.c + cols * a.a + rows * a.b
        y = a.f + cols * a.d + rows * a.e
        return x, y

    def _enu_bounds(self) -> Tuple[float, float, float, float]:
        cr = self._edge_pixels()
        x, y = self._pixel_to_crs(cr[:, 0], cr[:, 1])
        e, n, _ = self.frame.crs_to_enu(self.crs, x, y)
        return float(e.min()), float(n.min()), float(e.max()), float(n.max())

    def _native_m_per_px(self) -> float:
        w, h = self._ds.width, self._ds.height
        cols = np.array([w / 2, w / 2 + 1, w / 2])
        rows = np.array([h / 2, h / 2, h / 2 + 1])
        x, y = self._pixel_to_crs(cols, rows)
        e, n, _ = self.frame.crs_to_enu(self.crs, x, y)
        du = np.hypot(e[1] - e[0], n[1] - n[0])
        dv = np.hypot(e[2] - e[0], n[2] - n[0])
        return float(np.sqrt(du * dv))

    def enu_to_raster_px(self, e_m, n_m) -> Tuple[np.ndarray, np.ndarray]:
        """ENU metres to the raster's own (GDAL corner convention) column, row."""
        x, y = self.frame.enu_to_crs(self.crs, e_m, n_m)
        a = self._inv
        col = a.c + x * a.a + y * a.b
        row = a.f + x * a.d + y * a.e
        return np.asarray(col), np.asarray(row)

    def covers(self, center_enu_xy_m) -> bool:
        """Whether an ENU position falls on the raster."""
        c, r = self.enu_to_raster_px(float(center_enu_xy_m[0]), float(center_enu_xy_m[1]))
        return bool(0 <= c < self._ds.width and 0 <= r < self._ds.height)

    def _bounds_text(self) -> str:
        e0, n0, e1, n1 = self.enu_bounds_m
        return f'E [{e0:.1f}, {e1:.1f}] m, N [{n0:.1f}, {n1:.1f}] m'

    # -- crops ------------------------------------------------------------------------------
    def overlaps(self, center_enu_xy_m, half_size_m: Tuple[float, float]) -> bool:
        """Whether an ENU-aligned rectangle (centre, half width/height) overlaps the raster."""
        cx, cy = float(center_enu_xy_m[0]), float(center_enu_xy_m[1])
        hx, hy = float(half_size_m[0]), float(half_size_m[1])
        t = np.linspace(-1.0, 1.0, 9)
        e = np.concatenate([cx + hx * t, np.full_like(t, cx + hx), cx + hx * t,
                            np.full_like(t, cx - hx)])
        n = np.concatenate([np.full_like(t, cy + hy), cy + hy * t, np.full_like(t, cy - hy),
                            cy + hy * t])
        col, row = self.enu_to_raster_px(e, n)
        return bool(col.max() > 0 and col.min() < self._ds.width
                    and row.max() > 0 and row.min() < self._ds.height)

    def crop(self, center_enu_xy_m, size_px: Tuple[int, int] = (512, 512),
             m_per_px: Optional[float] = None) -> Tile:
        """Cut a north-up ENU-aligned tile of ``size_px`` = (w, h) around an ENU position.

        ``m_per_px`` defaults to the raster's native resolution. A crop reaching beyond the
        raster's edge (or into its no-data parts) is returned whole with those pixels masked
        (``Tile.mask`` False, image black); the centre itself may lie off the raster. Raises
        :class:`OffRasterError` only when the crop does not overlap the raster at all, and
        :class:`TileError` for invalid arguments.
        """
        w, h = int(size_px[0]), int(size_px[1])
        if w <= 0 or h <= 0:
            raise TileError(f'tile size must be positive, got {size_px}')
        s = float(m_per_px or self.m_per_px)
        if not s > 0 or not np.isfinite(s):
            raise TileError(f'm_per_px must be positive, got {m_per_px}')
        cx, cy = float(center_enu_xy_m[0]), float(center_enu_xy_m[1])
        if not (np.isfinite(cx) and np.isfinite(cy)):
            raise TileError(f'crop centre must be finite, got ({cx}, {cy})')
        if not self.overlaps((cx, cy), (0.5 * w * s, 0.5 * h * s)):
            raise OffRasterError(f'crop of {w * s:.0f} x {h * s:.0f} m at E {cx:.1f} m, '
                                 f'N {cy:.1f} m is {OFF_RASTER} {self.path.name} '
                                 f'({self._bounds_text()})')
        key = (round(cx, 4), round(cy, 4), w, h, round(s, 6))
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        tile = self._make_tile(cx, cy, w, h, s)
        self._cache[key] = tile
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return tile

    def _make_tile(self, cx: float, cy: float, w: int, h: int, s: float) -> Tile:
        e0, n0 = cx - 0.5 * w * s, cy + 0.5 * h * s
        gt = (e0, s, 0.0, n0, 0.0, -s)
        col, row = self._raster_px_of_grid(e0, n0, w, h, s)
        image, mask = self._sample(col, row, s)
        return Tile(image=image, mask=mask, crs=enu_crs_string(self.frame), geotransform=gt,
                    m_per_px=s, center_enu_m=(cx, cy))

    def _raster_px_of_grid(self, e0: float, n0: float, w: int, h: int, s: float,
                           step_px: int = 32,
                           tol_px: float = 1e-3) -> Tuple[np.ndarray, np.ndarray]:
        """Raster column, row of every tile pixel centre, shape (h, w) each.

        The projection is exact at nodes every ``step_px`` pixels and bilinear between them
        (a map projection is smooth over a tile: the error, checked at the cell centres, is
        far below ``tol_px``; where it is not, every pixel is projected, as for tiny tiles).
        """
        def exact(u: np.ndarray, v: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
            return self.enu_to_raster_px(e0 + (u + 0.5) * s, n0 - (v + 0.5) * s)

        us = np.unique(np.r_[np.arange(0, w, step_px), w - 1]).astype(float)
        vs = np.unique(np.r_[np.arange(0, h, step_px), h - 1]).astype(float)
        if len(us) < 3 or len(vs) < 3:
            uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
            col, row = exact(uu.ravel(), vv.ravel())
            return col.reshape(h, w), row.reshape(h, w)
        gu, gv = np.meshgrid(us, vs)
        nodes = [c.reshape(gu.shape) for c in exact(gu.ravel(), gv.ravel())]
        mu, mv = np.meshgrid(0.5 * (us[1:] + us[:-1]), 0.5 * (vs[1:] + vs[:-1]))
        check = exact(mu.ravel(), mv.ravel())
        for grid, want in zip(nodes, check):
            got = _bilinear(grid, us, vs, mu[0], mv[:, 0]).ravel()
            if np.abs(got - want).max() > tol_px:
                uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
                col, row = exact(uu.ravel(), vv.ravel())
                return col.reshape(h, w), row.reshape(h, w)
        u, v = np.arange(w, dtype=float), np.arange(h, dtype=float)
        return _bilinear(nodes[0], us, vs, u, v), _bilinear(nodes[1], us, vs, u, v)

    def _sample(self, col: np.ndarray, row: np.ndarray, s: float):
        """Sample the raster at (corner-convention) pixel positions through a window read."""
        ds = self._ds
        h, w = col.shape
        margin = 2
        c0 = int(np.floor(np.nanmin(col))) - margin
        r0 = int(np.floor(np.nanmin(row))) - margin
        c1 = int(np.ceil(np.nanmax(col))) + margin
        r1 = int(np.ceil(np.nanmax(row))) + margin
        c0, r0 = max(c0, 0), max(r0, 0)
        c1, r1 = min(c1, ds.width), min(r1, ds.height)
        if c1 <= c0 or r1 <= r0:
            raise OffRasterError(f'tile is {OFF_RASTER} {self.path.name}')
        window = Window(c0, r0, c1 - c0, r1 - r0)
        # Read decimated when the tile is much coarser than the raster (anti-aliasing).
        factor = max(1, int(np.floor(s / self.m_per_px)))
        out_w = max(1, int(np.ceil((c1 - c0) / factor)))
        out_h = max(1, int(np.ceil((r1 - r0) / factor)))
        shape = (out_h, out_w)
        rgb = ds.read(self._bands, window=window, out_shape=(3,) + shape,
                      resampling=Resampling.average if factor > 1 else Resampling.nearest)
        valid = ds.dataset_mask(window=window, out_shape=shape,
                                resampling=Resampling.nearest) > 0
        sx, sy = (c1 - c0) / out_w, (r1 - r0) / out_h
        # Corner-convention raster coordinates -> OpenCV centre convention of the window.
        map_x = ((col - c0) / sx - 0.5).astype(np.float32)
        map_y = ((row - r0) / sy - 0.5).astype(np.float32)
        img = np.ascontiguousarray(np.moveaxis(rgb, 0, -1))
        if img.dtype != np.uint8:
            img = _to_uint8(img)
        out = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=(0, 0, 0))
        m = cv2.remap(valid.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
        out[~m] = 0
        return out.reshape(h, w, 3), m.reshape(h, w)


def _bilinear(grid: np.ndarray, us: np.ndarray, vs: np.ndarray, u: np.ndarray,
              v: np.ndarray) -> np.ndarray:
    """Interpolate values at nodes (vs x us) bilinearly at every (v, u), shape (len v, len u)."""
    iu = np.clip(np.searchsorted(us, u, side='right') - 1, 0, len(us) - 2)
    iv = np.clip(np.searchsorted(vs, v, side='right') - 1, 0, len(vs) - 2)
    tu = (u - us[iu]) / (us[iu + 1] - us[iu])
    tv = ((v - vs[iv]) / (vs[iv + 1] - vs[iv]))[:, None]
    along = grid[:, iu] * (1.0 - tu) + grid[:, iu + 1] * tu
    return along[iv] * (1.0 - tv) + along[iv + 1] * tv


def _to_uint8(img: np.ndarray) -> np.ndarray:
    """Stretch a non-uint8 raster to uint8 (2nd-98th percentile)."""
    f = img.astype(np.float32)
    lo, hi = np.percentile(f, 2), np.percentile(f, 98)
    return np.clip((f - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(np.uint8)
