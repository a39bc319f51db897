"""Saastamoinen and Klobuchar models: known values, limits, and RTKLIB's tropmodel()/ionmodel()."""

from __future__ import annotations

import numpy as np
import pytest

from fgo_nav.gnss.atmosphere import (KLOBUCHAR_DEFAULT_ALPHA, KLOBUCHAR_DEFAULT_BETA, iono_scale,
                                     klobuchar_l1_m, saastamoinen_m)
from fgo_nav.gnss.constants import C_MPS, FREQ_B1I, FREQ_L2, FREQ_L5
from fgo_nav.gnss import timesys

ALPHA = np.array([1.8626e-08, 2.2352e-08, -1.1921e-07, -5.9605e-08])     # matrtklib base.nav header
BETA = np.array([1.2902e05, 1.6384e05, -1.9661e05, -2.6214e05])


def test_saastamoinen_zenith_sea_level():
    # Dry (hydrostatic) zenith delay at 1013.25 hPa and 45 deg latitude: 2.2768 mm/hPa * P = 2.3070 m
    dry = saastamoinen_m(np.radians(45.0), 0.0, np.pi / 2, humidity=0.0)
    assert dry == pytest.approx(2.2768e-3 * 1013.25, abs=1e-6)
    total = saastamoinen_m(np.radians(45.0), 0.0, np.pi / 2)
    assert 2.3 < total < 2.5                     # + ~0.12 m wet delay at 15 degC, 70 % humidity
    # Standard atmosphere at 1000 m: p = 898.7 hPa, so the dry delay shrinks by that ratio
    dry_1km = saastamoinen_m(np.radians(45.0), 1000.0, np.pi / 2, humidity=0.0)
    assert dry_1km / dry == pytest.approx(898.75 / 1013.25 / (1 - 0.00028), rel=1e-3)


def test_saastamoinen_mapping_and_limits():
    el = np.radians([90.0, 30.0, 10.0, 0.0, -5.0])
    d = saastamoinen_m(np.radians(22.3), 5.0, el)
    assert d.shape == (5,)
    assert d[1] == pytest.approx(2.0 * d[0], rel=1e-12)          # 1 / cos(60 deg)
    assert d[2] == pytest.approx(d[0] / np.sin(np.radians(10.0)), rel=1e-12)
    assert d[3] == 0.0 and d[4] == 0.0
    assert saastamoinen_m(0.3, 2.0e4, 1.0) == 0.0                  # outside RTKLIB's height range
    assert saastamoinen_m(0.3, -50.0, 1.0) == saastamoinen_m(0.3, 0.0, 1.0)


def test_klobuchar_known_values():
    # With alpha = (A, 0, 0, 0), beta = (P, 0, 0, 0) the amplitude and period do not depend on the
    # pierce point, and at the zenith of (lat 0, lon 0) the local time equals GPS time of day.
    a, p = 20e-9, 100800.0
    alpha, beta = np.array([a, 0, 0, 0]), np.array([p, 0, 0, 0])
    slant_zenith = 1.0 + 16.0 * (0.53 - 0.5) ** 3
    t_day = timesys.week_tow_to_gps_s(2100, 2 * 86400.0)
    peak = klobuchar_l1_m(t_day + 50400.0, 0.0, 0.0, 0.0, np.pi / 2, alpha, beta)
    assert peak == pytest.approx(C_MPS * slant_zenith * (5e-9 + a), rel=1e-12)
    # x = 1 rad after the 14:00 peak: cosine approximation 1 - x^2/2 + x^4/24
    t1 = t_day + 50400.0 + p / (2 * np.pi)
    d1 = klobuchar_l1_m(t1, 0.0, 0.0, 0.0, np.pi / 2, alpha, beta)
    assert d1 == pytest.approx(C_MPS * slant_zenith * (5e-9 + a * (1 - 0.5 + 1 / 24)), rel=1e-9)
    # Night: the constant 5 ns
    night = klobuchar_l1_m(t_day + 3 * 3600.0, 0.0, 0.0, 0.0, np.pi / 2, alpha, beta)
    assert night == pytest.approx(C_MPS * 5e-9 * slant_zenith, rel=1e-12)
    # Low elevations: larger slant factor; below the horizon: 0
    el = np.radians([90.0, 20.0, 5.0, -1.0])
    d = klobuchar_l1_m(t_day + 3 * 3600.0, 0.0, 0.0, np.zeros(4), el, alpha, beta)
    assert d[0] < d[1] < d[2] and d[3] == 0.0
    assert d[2] / d[0] == pytest.approx((1 + 16 * (0.53 - 5 / 180) ** 3) / slant_zenith, rel=1e-12)


def test_klobuchar_broadcasts_over_receivers_and_times():
    t = timesys.week_tow_to_gps_s(2100, 40000.0) + np.array([0.0, 3600.0, 7200.0])
    lat, lon = np.array([0.1, 0.5, -0.7]), np.array([2.0, -1.0, 0.3])
    vec = klobuchar_l1_m(t, lat, lon, 1.0, 0.6, ALPHA, BETA)
    one = [klobuchar_l1_m(t[i], lat[i], lon[i], 1.0, 0.6, ALPHA, BETA) for i in range(3)]
    np.testing.assert_array_equal(vec, one)
    assert saastamoinen_m(lat[:, None], np.array([[0.0], [10.0], [500.0]]), np.full((3, 4), 0.5)).shape == (3, 4)


def test_klobuchar_default_coefficients():
    t = timesys.week_tow_to_gps_s(2100, 50400.0)
    d_none = klobuchar_l1_m(t, 0.5, 2.0, 1.0, 0.7)
    d_zero = klobuchar_l1_m(t, 0.5, 2.0, 1.0, 0.7, np.zeros(4), np.zeros(4))
    d_def = klobuchar_l1_m(t, 0.5, 2.0, 1.0, 0.7, KLOBUCHAR_DEFAULT_ALPHA, KLOBUCHAR_DEFAULT_BETA)
    assert d_none == d_zero == d_def > 0


def test_iono_scale():
    assert iono_scale(1575.42e6) == 1.0
    assert iono_scale(FREQ_L2) == pytest.approx((154 / 120) ** 2, rel=1e-12)
    assert iono_scale(FREQ_L5) == pytest.approx((154 / 115) ** 2, rel=1e-12)
    assert iono_scale(FREQ_B1I) == pytest.approx((1575.42 / 1561.098) ** 2, rel=1e-12)


def test_against_rtklib():
    pr = pytest.importorskip("pyrtklib")
    rng = np.random.default_rng(7)
    ion = pr.Arr1Ddouble(8)
    for i, v in enumerate(np.concatenate([ALPHA, BETA])):
        ion[i] = float(v)
    for _ in range(200):
        lat, lon = rng.uniform(-1.4, 1.4), rng.uniform(-np.pi, np.pi)
        h = rng.uniform(-50.0, 3000.0)
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(0.02, np.pi / 2)
        t = timesys.week_tow_to_gps_s(2320, rng.uniform(0, 604800.0))
        week, tow = timesys.gps_s_to_week_tow(t)
        gt = pr.gpst2time(week, tow)
        pos, azel = pr.Arr1Ddouble(3), pr.Arr1Ddouble(2)
        pos[0], pos[1], pos[2] = lat, lon, h
        azel[0], azel[1] = az, el
        assert saastamoinen_m(lat, h, el) == pytest.approx(pr.tropmodel(gt, pos, azel, 0.7), abs=1e-9)
        assert klobuchar_l1_m(t, lat, lon, az, el, ALPHA, BETA) == pytest.approx(
            pr.ionmodel(gt, ion, pos, azel), abs=1e-9)
