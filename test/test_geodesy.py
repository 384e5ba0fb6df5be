"""Geodesy against independently known coordinates."""

import csv

import numpy as np
import pytest

from conftest import shared_data
from cvdsfm_ros.core.geodesy import Datum, LocalFrame, utm_epsg_for


def test_utm_on_central_meridian_at_equator():
    """On a zone's central meridian at the equator UTM is (500000, 0) by definition."""
    f = LocalFrame(Datum(0.0, 3.0))
    e, n = f.lla_to_utm(0.0, 3.0)
    assert f.utm_epsg == 32631
    assert e == pytest.approx(500000.0, abs=1e-6) and n == pytest.approx(0.0, abs=1e-6)


def test_utm_zone_selection():
    """Zones, hemispheres and the Norway exception."""
    assert utm_epsg_for(52.09, 5.12) == 32631
    assert utm_epsg_for(-33.9, 18.4) == 32734
    assert utm_epsg_for(60.0, 5.0) == 32632
    assert utm_epsg_for(40.7, -74.0) == 32618


def test_ecef_of_datum_on_equator():
    """The ENU origin at (0, 0, 0) sits at the semi-major axis on the ECEF x axis."""
    R, t = LocalFrame(Datum(0.0, 0.0, 0.0)).ecef_from_enu()
    np.testing.assert_allclose(t, [6378137.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # up = +x
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # east = +y


def test_enu_small_offsets_match_meridian_and_parallel_arcs():
    """0.001 deg at the equator: 110.574 m north (meridian arc), 111.319 m east."""
    f = LocalFrame(Datum(0.0, 0.0, 0.0))
    e, n, u = f.lla_to_enu(0.001, 0.0, 0.0)
    assert n == pytest.approx(110.574, abs=0.002) and abs(e) < 1e-6
    e, n, u = f.lla_to_enu(0.0, 0.001, 0.0)
    assert e == pytest.approx(111.319, abs=0.002) and abs(n) < 1e-6
    assert u == pytest.approx(-(111.319 ** 2) / (2 * 6378137.0), abs=1e-4)  # Earth curvature


def test_round_trips():
    """WGS84 -> ENU -> WGS84 and UTM -> ENU -> UTM are identities."""
    f = LocalFrame(Datum(52.0907, 5.1214, 12.0))
    lat = 52.0907 + np.linspace(-0.01, 0.01, 7)
    lon = 5.1214 + np.linspace(0.01, -0.01, 7)
    alt = np.linspace(0, 300, 7)
    e, n, u = f.lla_to_enu(lat, lon, alt)
    lat2, lon2, alt2 = f.enu_to_lla(e, n, u)
    np.testing.assert_allclose(lat2, lat, atol=1e-10)
    np.testing.assert_allclose(lon2, lon, atol=1e-10)
    np.testing.assert_allclose(alt2, alt, atol=1e-6)
    x, y = f.enu_to_utm(e, n, u)
    e2, n2, _ = f.utm_to_enu(x, y, alt)
    np.testing.assert_allclose(e2, e, atol=1e-6)
    np.testing.assert_allclose(n2, n, atol=1e-6)


def test_meridian_convergence_is_not_ignored():
    """ENU differs from 'UTM minus origin' by the grid convergence, away from the meridian."""
    f = LocalFrame(Datum(52.0907, 5.1214))
    gamma = np.degrees(f.grid_convergence_rad())
    # gamma ~ (lon - lon0) * sin(lat) = (5.1214 - 3) * sin(52.09 deg) = 1.673 deg
    assert gamma == pytest.approx(1.673, abs=0.01)


@pytest.mark.parametrize('name', ['opensfm_lund', 'ci_brighton_small'])
def test_against_published_utm_and_enu_of_real_sets(name):
    """The real sets list UTM and ENU per image computed by their producer; we agree."""
    path = shared_data(name) / 'gt_gps.csv'
    lines = path.read_text().splitlines()
    comments = [ln for ln in lines if ln.startswith('#')]
    rows = list(csv.DictReader([ln for ln in lines if not ln.startswith('#')]))
    epsg = int(next(c for c in comments if 'EPSG' in c).split('EPSG:')[1].split()[0].strip(',;)'))
    first = rows[0]
    lat = np.array([float(r['lat']) for r in rows])
    lon = np.array([float(r['lon']) for r in rows])
    f = LocalFrame(Datum(float(first['lat']), float(first['lon'])), utm_epsg=epsg)
    e, n = f.lla_to_utm(lat, lon)
    np.testing.assert_allclose(e, [float(r['utm_e']) for r in rows], atol=0.01)
    np.testing.assert_allclose(n, [float(r['utm_n']) for r in rows], atol=0.01)
    assert comments, 'gt_gps.csv should document its frames in comment lines'


@pytest.mark.parametrize('name', ['opensfm_lund', 'ci_brighton_small'])
def test_against_published_enu_of_real_sets(name):
    """Their ENU columns (tangent plane at a documented origin) match ours to 1 mm."""
    import re
    path = shared_data(name) / 'gt_gps.csv'
    lines = path.read_text().splitlines()
    comment = ' '.join(ln for ln in lines if ln.startswith('#'))
    lat0, lon0, h0 = (float(re.search(k + r'=([-\d.]+)', comment).group(1))
                      for k in ('lat0', 'lon0', 'h0'))
    rows = list(csv.DictReader([ln for ln in lines if not ln.startswith('#')]))
    f = LocalFrame(Datum(lat0, lon0, h0))
    e, n, u = f.lla_to_enu([float(r['lat']) for r in rows], [float(r['lon']) for r in rows],
                           [float(r['alt']) for r in rows])
    for ours, col in ((e, 'enu_e'), (n, 'enu_n'), (u, 'enu_u')):
        np.testing.assert_allclose(ours, [float(r[col]) for r in rows], atol=0.002)
