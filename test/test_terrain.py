"""Tests of the terrain model: heights from a DEM, from the data, or the default."""

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.terrain import (DemRaster, SOURCE_DATA, SOURCE_DEFAULT, SOURCE_DEM,
                                     TerrainError, TerrainModel)

DATUM = Datum(46.842656667, -91.994008025, 198.553)  # a site datum 35 m above its ground


@pytest.fixture(scope='module')
def frame():
    """Local frame of the test site."""
    return LocalFrame(DATUM, 32615)


def _sloped_dem(path, frame, slope=0.05, base_alt_m=163.5):
    """Write a UTM DEM of a plane rising east by ``slope`` from ``base_alt_m`` at the datum."""
    e0, n0 = frame.lla_to_utm(DATUM.lat_deg, DATUM.lon_deg)
    e0, n0 = float(e0), float(n0)
    cell = 1.0
    xs = e0 - 100 + cell * (np.arange(200) + 0.5)
    heights = np.tile(base_alt_m + slope * (xs - e0), (200, 1)).astype(np.float32)
    heights[:5, :5] = -9999.0  # no-data corner
    with rasterio.open(path, 'w', driver='GTiff', width=200, height=200, count=1,
                       dtype='float32', crs='EPSG:32615', nodata=-9999.0,
                       transform=from_origin(e0 - 100, n0 + 100, cell, cell)) as ds:
        ds.write(heights, 1)
    return path


def test_dem_heights_in_enu_up(tmp_path, frame):
    """Check: DEM heights come back as ENU up, bilinear, NaN off the DEM and on no-data."""
    dem = DemRaster(_sloped_dem(tmp_path / 'dem.tif', frame), frame, sigma_m=0.3)
    h = dem.heights_m([0.0, 20.0, -40.0, 500.0], [0.0, 0.0, 10.0, 0.0])
    # 163.5 m at the datum, 35.053 m below its 198.553 m; the grid is rotated by the meridian
    # convergence against ENU, so 20 m east is 20 cos(conv) m along the UTM x axis
    assert h[0] == pytest.approx(163.5 - 198.553, abs=0.02)
    assert h[1] - h[0] == pytest.approx(0.05 * 20.0 * np.cos(frame.grid_convergence_rad()),
                                        abs=0.02)
    assert h[2] - h[0] == pytest.approx(-2.0, abs=0.1)
    assert np.isnan(h[3])
    corner = dem.heights_m(-98.0, 98.0)
    assert np.isnan(corner[0])
    got = dem.height((0.0, 0.0))
    assert got.source == SOURCE_DEM and got.sigma_m == 0.3
    with pytest.raises(TerrainError, match='cannot open DEM'):
        DemRaster(tmp_path / 'none.tif', frame)


def test_terrain_from_samples_default_and_exclusion(tmp_path, frame):
    """Check: samples near a position decide its height; the own sample can be left out."""
    t = TerrainModel(default_height_m=0.0, default_sigma_m=0.0, radius_m=20.0)
    assert t.height((0.0, 0.0)).source == SOURCE_DEFAULT
    assert t.height((0.0, 0.0), use_default=False) is None
    assert not t.add_sample('bad', (0.0, np.nan), -35.0, 1.0)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-50, 50, (40, 2))
    truth = -35.0 + 0.04 * xy[:, 0]  # a slope of 4% toward the east
    for i, (p, z) in enumerate(zip(xy, truth + rng.normal(0, 3.0, 40))):
        assert t.add_sample(i, p, z, 3.0)
    assert len(t) == 40 and t.has_data() and not TerrainModel().has_data()
    errs = []
    for x in (-30.0, 0.0, 30.0):
        h = t.height((x, 0.0))
        assert h.source == SOURCE_DATA
        errs.append(abs(h.height_m - (-35.0 + 0.04 * x)))
        assert h.sigma_m < 3.0  # better than one GPS altitude
        assert errs[-1] < 3.0 * h.sigma_m
    # the own sample left out: a single sample alone says nothing about itself
    one = TerrainModel()
    one.add_sample('a', (0.0, 0.0), -35.0, 3.0)
    assert one.height((0.0, 0.0), exclude='a').source == SOURCE_DEFAULT
    assert not one.has_data(exclude='a')
    # far from every sample the height is still theirs, with a larger doubt
    near, far = t.height((0.0, 0.0)), t.height((2000.0, 0.0))
    assert far.source == SOURCE_DATA and far.sigma_m > near.sigma_m


def test_dem_wins_over_samples(tmp_path, frame):
    """Check: where the DEM covers a position it decides; elsewhere the samples do."""
    dem = DemRaster(_sloped_dem(tmp_path / 'dem.tif', frame), frame)
    t = TerrainModel(dem=dem)
    t.add_sample('x', (0.0, 0.0), -20.0, 1.0)
    assert t.height((0.0, 0.0)).height_m == pytest.approx(163.5 - 198.553, abs=0.02)
    assert t.height((800.0, 0.0)).height_m == pytest.approx(-20.0, abs=0.01)
