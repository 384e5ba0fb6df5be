"""Terrain height under a horizontal position, from the data rather than from the datum.

Nothing in the project assumes the ground at the datum's height: a site's datum is often a
drone's mean GPS position, tens of metres above the ground. :class:`TerrainModel` answers "how
high is the terrain at (x, y), and how well is that known" from, in order:

1. a DEM/DSM GeoTIFF (:class:`DemRaster`), where it covers the position;
2. height samples from the data: a ground camera's GPS altitude minus its mounting height, a
   drone's GPS altitude minus its altitude above ground (AGL), registered ground cameras;
   combined by a distance-weighted, inverse-variance mean of the samples near the position;
3. the configured default height, only where nothing above is known.

Heights are ENU up (metres) in the map frame.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Hashable, Optional

import numpy as np

from cvdsfm_ros.core.geodesy import LocalFrame

LOG = logging.getLogger(__name__)

SOURCE_DEM, SOURCE_DATA, SOURCE_DEFAULT = 'dem', 'data', 'default'


class TerrainError(ValueError):
    """A DEM that cannot be opened or read."""


@dataclass(frozen=True)
class TerrainHeight:
    """Terrain height (ENU up, m), its standard deviation (m) and where it came from."""

    height_m: float
    sigma_m: float
    source: str


class DemRaster:
    """A georeferenced elevation raster (band 1, metres above the ellipsoid), any CRS.

    Heights are sampled bilinearly at ENU positions and returned as ENU up; no-data cells give
    NaN. ``vertical_offset_m`` is added to every DEM value first (e.g. a geoid undulation for a
    DEM in orthometric heights).
    """

    def __init__(self, path: Path | str, frame: LocalFrame, sigma_m: float = 0.5,
                 vertical_offset_m: float = 0.0) -> None:
        from cvdsfm_ros.core.tiles import open_georeferenced
        self.path = Path(path)
        self.frame = frame
        self.sigma_m = float(sigma_m)
        self.offset_m = float(vertical_offset_m)
        self._ds = open_georeferenced(self.path, 'DEM', TerrainError)
        self.crs = self._ds.crs.to_string()
        self._data = self._ds.read(1, masked=True).astype(np.float64).filled(np.nan)
        self._inv = ~self._ds.transform

    def close(self) -> None:
        """Close the underlying dataset."""
        self._ds.close()

    def heights_m(self, e_m, n_m) -> np.ndarray:
        """ENU-up terrain heights at ENU positions (NaN off the DEM or on no-data)."""
        e = np.atleast_1d(np.asarray(e_m, float))
        n = np.atleast_1d(np.asarray(n_m, float))
        x, y = self.frame.enu_to_crs(self.crs, e, n)
        a = self._inv
        col = a.c + np.asarray(x) * a.a + np.asarray(y) * a.b - 0.5  # cell centres at integers
        row = a.f + np.asarray(x) * a.d + np.asarray(y) * a.e - 0.5
        h, w = self._data.shape
        out = np.full(e.shape, np.nan)
        ok = (col >= 0) & (row >= 0) & (col <= w - 1) & (row <= h - 1)
        if ok.any():
            c, r = col[ok], row[ok]
            c0 = np.clip(np.floor(c).astype(int), 0, max(w - 2, 0))
            r0 = np.clip(np.floor(r).astype(int), 0, max(h - 2, 0))
            c1, r1 = np.minimum(c0 + 1, w - 1), np.minimum(r0 + 1, h - 1)
            fc, fr = c - c0, r - r0
            d = self._data
            z = ((d[r0, c0] * (1 - fc) + d[r0, c1] * fc) * (1 - fr)
                 + (d[r1, c0] * (1 - fc) + d[r1, c1] * fc) * fr)
            out[ok] = z + self.offset_m
        lat, lon, _ = self.frame.enu_to_lla(e, n, np.zeros_like(e))
        good = np.isfinite(out)
        if good.any():
            out[good] = np.asarray(self.frame.lla_to_enu(np.asarray(lat)[good],
                                                         np.asarray(lon)[good],
                                                         out[good])[2], float)
        return out

    def height(self, xy) -> Optional[TerrainHeight]:
        """Terrain at one ENU position, or None off the DEM."""
        z = float(self.heights_m(float(xy[0]), float(xy[1]))[0])
        if not math.isfinite(z):
            return None
        return TerrainHeight(z, self.sigma_m, SOURCE_DEM)


class TerrainModel:
    """Terrain height at a horizontal position from a DEM, the data, or a default.

    ``radius_m``: samples weigh in by exp(-d^2 / 2 r^2); ``floor_sigma_m``: the least
    uncertainty a data-derived height is given (slopes, mounting heights); ``default_sigma_m``
    goes with the default height. Samples are keyed (one per key, e.g. per image), so that an
    image's own sample can be left out of the terrain used for its own prior.
    """

    def __init__(self, default_height_m: float = 0.0, default_sigma_m: float = 0.0,
                 dem: Optional[DemRaster] = None, radius_m: float = 30.0,
                 floor_sigma_m: float = 0.5) -> None:
        self.default = TerrainHeight(float(default_height_m), float(default_sigma_m),
                                     SOURCE_DEFAULT)
        self.dem = dem
        self.radius_m = float(radius_m)
        self.floor_sigma_m = float(floor_sigma_m)
        self._samples: Dict[Hashable, tuple] = {}  # key -> (x, y, z, sigma)

    def __len__(self) -> int:
        """Return the number of height samples from the data."""
        return len(self._samples)

    def add_sample(self, key: Hashable, xy, height_m: float, sigma_m: float) -> bool:
        """Add (or replace) a terrain height sample; non-finite values are refused."""
        x, y, z, s = float(xy[0]), float(xy[1]), float(height_m), float(sigma_m)
        if not all(math.isfinite(v) for v in (x, y, z, s)) or s <= 0:
            return False
        self._samples[key] = (x, y, z, s)
        return True

    def has_data(self, exclude: Optional[Hashable] = None) -> bool:
        """Tell whether a DEM or any sample (other than ``exclude``'s) is known."""
        return self.dem is not None or any(k != exclude for k in self._samples)

    def height(self, xy, exclude: Optional[Hashable] = None,
               use_default: bool = True) -> Optional[TerrainHeight]:
        """Terrain height at ``xy``; without a DEM cell or samples: the default (or None)."""
        if self.dem is not None:
            h = self.dem.height(xy)
            if h is not None:
                return h
        est = self._from_samples(float(xy[0]), float(xy[1]), exclude)
        if est is not None:
            return est
        return self.default if use_default else None

    def height_above(self, enu_m) -> Optional[float]:
        """Height of an ENU position above the terrain under it (None when not above it)."""
        h = float(enu_m[2]) - self.height((float(enu_m[0]), float(enu_m[1]))).height_m
        return h if h > 0 else None

    def _from_samples(self, x: float, y: float,
                      exclude: Optional[Hashable]) -> Optional[TerrainHeight]:
        vals = [v for k, v in self._samples.items() if k != exclude]
        if not vals:
            return None
        a = np.array(vals, float)
        d2 = (a[:, 0] - x) ** 2 + (a[:, 1] - y) ** 2
        k = np.exp(-0.5 * d2 / self.radius_m ** 2)
        if k.max() < 1e-6:  # nothing near: the nearest samples, with their distance as doubt
            k = np.exp(-0.5 * (d2 - d2.min()) / self.radius_m ** 2)
        w = k / a[:, 3] ** 2
        z = float((w * a[:, 2]).sum() / w.sum())
        # the mean's own uncertainty: the samples' sigmas, less trusted the farther they lie
        var = 1.0 / float(w.sum()) / float(k.max())
        spread = float(np.sqrt((k * (a[:, 2] - z) ** 2).sum() / k.sum())) if len(a) > 1 else 0.0
        n_eff = float(k.sum() ** 2 / (k ** 2).sum())
        sigma = math.sqrt(var + spread ** 2 / max(n_eff, 1.0) + self.floor_sigma_m ** 2)
        return TerrainHeight(z, sigma, SOURCE_DATA)


class TakeoffHeights:
    """The height of each drone's take-off point, from its images' GPS altitudes.

    A barometric relative altitude (DJI's XMP ``RelativeAltitude``) is the height above the
    point the drone took off from, not above the ground under it: on a real flight the two
    differ by the take-off point's height against the mapped ground (on the Brighton set,
    about 3 m). Each image with a GPS altitude and such a relative altitude gives one sample
    of its vehicle's take-off height (GPS altitude minus relative altitude); an image's own
    sample can be left out of the estimate used for its own prior, as with the terrain.
    """

    def __init__(self) -> None:
        self._samples: Dict[str, Dict[Hashable, tuple]] = {}  # vehicle -> key -> (z, sigma)

    def add_sample(self, vehicle: str, key: Hashable, height_m: float, sigma_m: float) -> bool:
        """Add (or replace) a take-off height sample; non-finite values are refused."""
        z, s = float(height_m), float(sigma_m)
        if not (math.isfinite(z) and math.isfinite(s)) or s <= 0:
            return False
        self._samples.setdefault(vehicle, {})[key] = (z, s)
        return True

    def height(self, vehicle: str, exclude: Optional[Hashable] = None,
               prior: Optional[TerrainHeight] = None) -> Optional[TerrainHeight]:
        """Return the vehicle's take-off height: inverse-variance mean of its samples.

        ``prior`` (e.g. the terrain near the camera) joins them as one more sample.
        """
        vals = [v for k, v in self._samples.get(vehicle, {}).items() if k != exclude]
        if prior is not None:
            vals.append((prior.height_m, prior.sigma_m))
        if not vals:
            return None
        a = np.array(vals, float)
        w = 1.0 / a[:, 1] ** 2
        z = float((w * a[:, 0]).sum() / w.sum())
        return TerrainHeight(z, float(np.sqrt(1.0 / w.sum())), SOURCE_DATA)
