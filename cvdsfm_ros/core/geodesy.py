"""WGS84 <-> UTM <-> local ENU conversions about a configurable datum (pyproj).

The map frame of the project is the local East-North-Up tangent frame at the datum
(REP-103/105). It is a true topocentric frame, not "UTM minus an offset": UTM grid north
differs from true north by the meridian convergence (up to a few degrees) and UTM distances
carry the 0.9996 scale factor, which would put metres of error into a map a few hundred
metres wide.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Tuple

import numpy as np
from pyproj import CRS, Transformer

WGS84_GEODETIC = 'EPSG:4979'  # lat, lon, ellipsoidal height


@dataclass(frozen=True)
class Datum:
    """Origin of the local ENU map frame."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f'datum latitude {self.lat_deg} outside [-90, 90] degrees')
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f'datum longitude {self.lon_deg} outside [-180, 180] degrees')


def utm_epsg_for(lat_deg: float, lon_deg: float) -> int:
    """Return the EPSG code of the WGS84 UTM zone that contains a point."""
    zone = int((lon_deg + 180.0) // 6.0) % 60 + 1
    # Norway and Svalbard exceptions of the UTM grid.
    if 56.0 <= lat_deg < 64.0 and 3.0 <= lon_deg < 12.0:
        zone = 32
    if 72.0 <= lat_deg < 84.0 and lon_deg >= 0.0:
        if lon_deg < 9.0:
            zone = 31
        elif lon_deg < 21.0:
            zone = 33
        elif lon_deg < 33.0:
            zone = 35
        elif lon_deg < 42.0:
            zone = 37
    return (32600 if lat_deg >= 0.0 else 32700) + zone


class LocalFrame:
    """Conversions between WGS84, a UTM zone (or any projected CRS) and ENU at a datum.

    All array methods are vectorized: they take arrays of any shape and return arrays of the
    same shape.
    """

    def __init__(self, datum: Datum, utm_epsg: int | None = None) -> None:
        self.datum = datum
        self.utm_epsg = utm_epsg or utm_epsg_for(datum.lat_deg, datum.lon_deg)
        enu = (
            '+proj=pipeline +step +proj=axisswap +order=2,1 '
            '+step +proj=unitconvert +xy_in=deg +xy_out=rad '
            '+step +proj=cart +ellps=WGS84 '
            f'+step +proj=topocentric +ellps=WGS84 +lat_0={datum.lat_deg!r} '
            f'+lon_0={datum.lon_deg!r} +h_0={datum.alt_m!r}'
        )
        self._lla_to_enu = Transformer.from_pipeline(enu)
        self._lla_to_utm = Transformer.from_crs(
            CRS(WGS84_GEODETIC), CRS.from_epsg(self.utm_epsg), always_xy=False)

    @cached_property
    def utm_crs(self) -> CRS:
        """Return the projected CRS of the frame's UTM zone."""
        return CRS.from_epsg(self.utm_epsg)

    def lla_to_enu(self, lat_deg, lon_deg, alt_m) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Convert WGS84 latitude, longitude (deg) and ellipsoidal height (m) to ENU metres."""
        e, n, u = self._lla_to_enu.transform(
            np.asarray(lat_deg, float), np.asarray(lon_deg, float), np.asarray(alt_m, float))
        return np.asarray(e), np.asarray(n), np.asarray(u)

    def enu_to_lla(self, e_m, n_m, u_m) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Convert ENU metres to WGS84 latitude, longitude (deg) and ellipsoidal height (m)."""
        lat, lon, alt = self._lla_to_enu.transform(
            np.asarray(e_m, float), np.asarray(n_m, float), np.asarray(u_m, float),
            direction='INVERSE')
        return np.asarray(lat), np.asarray(lon), np.asarray(alt)

    def lla_to_utm(self, lat_deg, lon_deg) -> Tuple[np.ndarray, np.ndarray]:
        """Convert WGS84 latitude and longitude (deg) to UTM easting and northing (m)."""
        x, y = self._lla_to_utm.transform(np.asarray(lat_deg, float), np.asarray(lon_deg, float))
        return np.asarray(x), np.asarray(y)

    def utm_to_lla(self, easting_m, northing_m) -> Tuple[np.ndarray, np.ndarray]:
        """Convert UTM easting and northing (m) to WGS84 latitude and longitude (deg)."""
        lat, lon = self._lla_to_utm.transform(
            np.asarray(easting_m, float), np.asarray(northing_m, float), direction='INVERSE')
        return np.asarray(lat), np.asarray(lon)

    def utm_to_enu(self, easting_m, northing_m, alt_m=None) -> Tuple[np.ndarray, ...]:
        """Convert UTM coordinates (and ellipsoidal height, default the datum's) to ENU."""
        lat, lon = self.utm_to_lla(easting_m, northing_m)
        alt = np.full_like(lat, self.datum.alt_m) if alt_m is None else alt_m
        return self.lla_to_enu(lat, lon, alt)

    def enu_to_utm(self, e_m, n_m, u_m=None) -> Tuple[np.ndarray, np.ndarray]:
        """Convert ENU metres to UTM easting and northing."""
        u = np.zeros_like(np.asarray(e_m, float)) if u_m is None else u_m
        lat, lon, _ = self.enu_to_lla(e_m, n_m, u)
        return self.lla_to_utm(lat, lon)

    def crs_to_enu(self, crs: CRS | str, x, y, alt_m=None) -> Tuple[np.ndarray, ...]:
        """Convert coordinates of any 2-D CRS (e.g. a raster's) to ENU."""
        to_lla = Transformer.from_crs(CRS(crs), CRS('EPSG:4326'), always_xy=True)
        lon, lat = to_lla.transform(np.asarray(x, float), np.asarray(y, float))
        alt = np.full_like(np.asarray(lat), self.datum.alt_m) if alt_m is None else alt_m
        return self.lla_to_enu(lat, lon, alt)

    def enu_to_crs(self, crs: CRS | str, e_m, n_m, u_m=None) -> Tuple[np.ndarray, np.ndarray]:
        """Convert ENU metres to coordinates of any 2-D CRS."""
        u = np.zeros_like(np.asarray(e_m, float)) if u_m is None else u_m
        lat, lon, _ = self.enu_to_lla(e_m, n_m, u)
        to_crs = Transformer.from_crs(CRS('EPSG:4326'), CRS(crs), always_xy=True)
        x, y = to_crs.transform(lon, lat)
        return np.asarray(x), np.asarray(y)

    def grid_convergence_rad(self) -> float:
        """Return the angle from true north to UTM grid north at the datum (grid east: > 0)."""
        e0, n0 = self.lla_to_utm(self.datum.lat_deg, self.datum.lon_deg)
        lat1, lon1 = self.utm_to_lla(e0, n0 + 100.0)
        e, n, _ = self.lla_to_enu(lat1, lon1, self.datum.alt_m)
        return float(np.arctan2(e, n))

    def ecef_from_enu(self) -> Tuple[np.ndarray, np.ndarray]:
        """Return R, t of the ENU frame in ECEF: p_ecef = R @ p_enu + t."""
        lat, lon = np.radians(self.datum.lat_deg), np.radians(self.datum.lon_deg)
        sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
        R = np.array([[-so, -sl * co, cl * co],  # noqa: N806 - rotation matrix
                      [co, -sl * so, cl * so],
                      [0.0, cl, sl]])
        to_ecef = Transformer.from_crs(CRS(WGS84_GEODETIC), CRS('EPSG:4978'), always_xy=False)
        x, y, z = to_ecef.transform(self.datum.lat_deg, self.datum.lon_deg, self.datum.alt_m)
        return R, np.array([x, y, z], float)
