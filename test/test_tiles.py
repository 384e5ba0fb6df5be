"""Tests of ENU-aligned satellite tiles (cvdsfm_ros.core.tiles)."""

from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

from cvdsfm_ros.core.geodesy import Datum, LocalFrame
from cvdsfm_ros.core.tiles import GeoRaster, OffRasterError, TileError

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
ORTHO = DATA / 'ci_brighton_small' / 'ortho' / 'laz_ortho_0.25m.tif'
DATUM = Datum(46.842656667, -91.994008025, 198.553)


def _pattern(h: int, w: int) -> np.ndarray:
    """RGB image whose red/green encode column/row (smooth, for exact lookups)."""
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing='ij')
    img = np.zeros((3, h, w), np.uint8)
    img[0] = (cc % 256).astype(np.uint8)
    img[1] = (rr % 256).astype(np.uint8)
    img[2] = 128
    return img


def _write(path, img, crs, transform, alpha=None):
    count = 4 if alpha is not None else 3
    with rasterio.open(path, 'w', driver='GTiff', width=img.shape[2], height=img.shape[1],
                       count=count, dtype='uint8', crs=crs, transform=transform) as ds:
        ds.write(img, [1, 2, 3])
        if alpha is not None:
            ds.write(alpha, 4)
            ds.colorinterp = [rasterio.enums.ColorInterp.red, rasterio.enums.ColorInterp.green,
                              rasterio.enums.ColorInterp.blue, rasterio.enums.ColorInterp.alpha]


@pytest.fixture
def frame():
    """Local frame at the Brighton datum (UTM 15N, convergence ~0.7 deg)."""
    return LocalFrame(DATUM)


@pytest.fixture
def utm_raster(tmp_path, frame):
    """Write a 0.5 m/px UTM raster of 200x200 px around the datum with an alpha hole."""
    e0, n0 = frame.lla_to_utm(DATUM.lat_deg, DATUM.lon_deg)
    transform = from_origin(float(e0) - 50.0, float(n0) + 50.0, 0.5, 0.5)
    alpha = np.full((200, 200), 255, np.uint8)
    alpha[:20, :20] = 0
    path = tmp_path / 'utm.tif'
    _write(path, _pattern(200, 200), f'EPSG:{frame.utm_epsg}', transform, alpha)
    return path, transform


def test_known_enu_point_lands_at_expected_pixel(utm_raster, frame):
    """Check: known enu point lands at expected pixel."""
    path, transform = utm_raster
    r = GeoRaster(path, frame)
    tile = r.crop((3.0, -7.0), (64, 48), m_per_px=0.5)
    assert tile.image.shape == (48, 64, 3)
    # ENU point -> tile pixel -> ENU round trip is exact.
    pts = np.array([[3.0, -7.0], [10.2, -1.3], [-5.5, -15.0]])
    assert np.allclose(tile.px_to_enu(tile.enu_to_px(pts)), pts, atol=1e-9)
    # The tile centre is pixel ((w-1)/2, (h-1)/2).
    assert np.allclose(tile.enu_to_px([3.0, -7.0]), [31.5, 23.5], atol=1e-9)
    # A tile pixel shows the raster pixel under its exact ENU position (through UTM).
    for u, v in [(10, 5), (50, 40), (33, 20)]:
        e, n = tile.px_to_enu([u, v])
        x, y = frame.enu_to_crs(f'EPSG:{frame.utm_epsg}', e, n)
        col, row = ~transform @ (float(x), float(y))
        expect_col, expect_row = col - 0.5, row - 0.5  # centre convention value encoded
        assert abs(tile.image[v, u, 0] - expect_col) < 0.6
        assert abs(tile.image[v, u, 1] - expect_row) < 0.6


def test_meridian_convergence_is_taken_into_account(utm_raster, frame):
    """Check: meridian convergence is taken into account."""
    path, _ = utm_raster
    tile = GeoRaster(path, frame).crop((0.0, 0.0), (150, 150), m_per_px=0.5)
    # Along a tile row (ENU east) the raster column changes by 1/px and the row drifts by
    # tan(convergence) per px: about 0.7 deg here, i.e. ~1.6 rows over 130 px.
    row_drift = float(tile.image[75, 140, 1]) - float(tile.image[75, 10, 1])
    expect = -np.tan(frame.grid_convergence_rad()) * 130
    assert abs(row_drift - expect) < 0.7
    assert abs(row_drift) > 1.0


def test_alpha_mask_and_off_raster(utm_raster, frame):
    """Check: alpha mask and off raster."""
    path, _ = utm_raster
    r = GeoRaster(path, frame)
    tile = r.crop((-45.0, 45.0), (20, 20), m_per_px=0.5)
    assert not tile.mask[10, 10] and (tile.image[10, 10] == 0).all()
    with pytest.raises(OffRasterError, match='off the raster.*E \\['):
        r.crop((500.0, 0.0), (20, 20))
    assert issubclass(OffRasterError, TileError)
    # The LRU cache returns the same tile object.
    assert r.crop((1.0, 1.0), (30, 30)) is r.crop((1.0, 1.0), (30, 30))


def test_crop_across_the_edge_is_clipped_and_masked(utm_raster, frame):
    """Check: a crop centred just beyond the raster's edge is clipped and masked.

    Data where it overlaps, masked elsewhere, never an exception (a drone whose GPS lies past
    the orthophoto's edge).
    """
    path, _ = utm_raster
    r = GeoRaster(path, frame)
    e0, n0, e1, n1 = r.enu_bounds_m
    centre = (e1 + 5.0, 0.5 * (n0 + n1))  # 5 m east of the edge
    assert not r.covers(centre)
    tile = r.crop(centre, (80, 80), m_per_px=0.5)  # 40 m wide: 15 m of it on the raster
    assert tile.size_px == (80, 80)
    assert 0.2 < tile.valid_fraction < 0.5
    east_of_edge = tile.px_to_enu(np.array([[79.0, 40.0]]))[0, 0]
    assert east_of_edge > e1 and not tile.mask[40, 79]
    assert tile.mask[40, 5] and (tile.image[~tile.mask] == 0).all()
    with pytest.raises(TileError, match='finite'):
        r.crop((float('nan'), 0.0), (20, 20))


def test_window_read_only(utm_raster, frame, monkeypatch):
    """Check: window read only."""
    path, _ = utm_raster
    r = GeoRaster(path, frame)
    windows = []
    orig = r._ds.read

    def spy(*a, **k):
        windows.append(k.get('window'))
        return orig(*a, **k)
    monkeypatch.setattr(r._ds, 'read', spy)
    r.crop((0.0, 0.0), (20, 20), m_per_px=0.5)
    assert windows and windows[0] is not None
    assert windows[0].width < 40 and windows[0].height < 40


def test_reprojection_from_epsg4326(tmp_path, frame):
    """Check: reprojection from epsg4326."""
    # A geographic raster; ~0.5 m cells.
    dlat, dlon = 0.5 / 111_200.0, 0.5 / (111_320.0 * np.cos(np.radians(DATUM.lat_deg)))
    transform = from_origin(DATUM.lon_deg - 100 * dlon, DATUM.lat_deg + 100 * dlat, dlon, dlat)
    path = tmp_path / 'wgs84.tif'
    _write(path, _pattern(200, 200), 'EPSG:4326', transform)
    r = GeoRaster(path, frame)
    assert abs(r.m_per_px - 0.5) < 0.01
    tile = r.crop((0.0, 0.0), (40, 40), m_per_px=0.5)
    for u, v in [(5, 5), (30, 12)]:
        e, n = tile.px_to_enu([u, v])
        lat, lon, _ = frame.enu_to_lla(e, n, 0.0)
        col, row = ~transform @ (float(lon), float(lat))
        assert abs(tile.image[v, u, 0] - (col - 0.5)) < 0.6
        assert abs(tile.image[v, u, 1] - (row - 0.5)) < 0.6


@pytest.mark.parametrize('crs', ['utm', 'EPSG:4326'])
def test_grid_projection_equals_every_pixel(tmp_path, frame, crs):
    """A tile's pixel -> raster map, exact at grid nodes and bilinear between, is the dense one."""
    if crs == 'utm':
        e0, n0 = frame.lla_to_utm(DATUM.lat_deg, DATUM.lon_deg)
        transform, crs = from_origin(float(e0) - 50.0, float(n0) + 50.0, 0.5, 0.5), \
            f'EPSG:{frame.utm_epsg}'
    else:
        dlat, dlon = 0.5 / 111_200.0, 0.5 / (111_320.0 * np.cos(np.radians(DATUM.lat_deg)))
        transform = from_origin(DATUM.lon_deg - 100 * dlon, DATUM.lat_deg + 100 * dlat, dlon,
                                dlat)
    path = tmp_path / 'r.tif'
    _write(path, _pattern(200, 200), crs, transform)
    r = GeoRaster(path, frame)
    for w, h, s in [(150, 97, 0.5), (512, 512, 0.3), (2, 300, 0.5)]:
        col, row = r._raster_px_of_grid(-30.0, 40.0, w, h, s)
        uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        want_c, want_r = r.enu_to_raster_px(-30.0 + (uu + 0.5) * s, 40.0 - (vv + 0.5) * s)
        assert col.shape == row.shape == (h, w)
        assert np.abs(col - want_c).max() < 1e-3 and np.abs(row - want_r).max() < 1e-3


def test_brighton_ortho():
    """Check: brighton ortho."""
    if not ORTHO.exists():
        pytest.skip(f'shared data absent: {ORTHO}')
    r = GeoRaster(ORTHO, LocalFrame(DATUM))
    assert abs(r.m_per_px - 0.25) < 0.005
    e0, n0, e1, n1 = r.enu_bounds_m
    assert e1 - e0 > 100 and n1 - n0 > 95
    tile = r.crop((10.0, -8.0), (200, 200), m_per_px=0.5)
    assert 0.2 < tile.mask.mean() < 0.9
