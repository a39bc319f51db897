"""Broadcast satellite states: RTKLIB (pyrtklib) on the same files, physics checks, selection rules."""

from __future__ import annotations

import dataclasses
import gzip
import math

import numpy as np
import pytest

from fgo_nav.gnss import constants as k
from fgo_nav.gnss import timesys
from fgo_nav.gnss.ephemeris import (MAX_DTOE_S, SatStates, satellite_states, select_ephemeris,
                                    transmit_states, transmit_states_from_code)
from fgo_nav.gnss.geodesy import ecef_to_geodetic, geodetic_to_ecef, sagnac_rotate
from fgo_nav.io.rinex_nav import read_rinex_nav
from fgo_nav.records import NavData

HK_C = ("hksc155c.20n.gz", "hksc155c.20g.gz", "hksc155c.20l.gz", "hksc155c.20b.gz")


def _all_sats(nav: NavData) -> list[str]:
    return sorted(set(nav.kepler) | set(nav.glonass))


def _median_toe(nav: NavData) -> float:
    return float(np.median([r.toe_gps_s for v in list(nav.kepler.values()) + list(nav.glonass.values())
                            for r in v]))


@pytest.fixture
def matrtk_nav(matrtk_dir):
    return read_rinex_nav(matrtk_dir / "base.nav.gz")


@pytest.fixture
def hk_nav(hk_dir):
    return read_rinex_nav([hk_dir / f for f in HK_C])


# --------------------------------------------------------------------------------------------------
# RTKLIB's C core on the same files
def _rtklib_nav(pr, paths, tmp_path):
    nav = pr.nav_t()
    for i, p in enumerate(paths):
        plain = tmp_path / f"nav{i}.rnx"
        raw = p.read_bytes()
        plain.write_bytes(gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw)
        assert pr.readrnx(str(plain), 1, "", pr.obs_t(), nav, pr.sta_t()) == 1
    # No uniqnav(): it drops Galileo records that share an IODnav with a record of the other message
    # type (I/NAV vs F/NAV), whatever their toe. RTKLIB's own selection then differs from its own data.
    return nav


def _rtklib_satpos(pr, nav, sat, t_gps_s):
    week, tow = timesys.gps_s_to_week_tow(t_gps_s)
    gt = pr.gpst2time(week, tow)
    rs, dts = pr.Arr1Ddouble(6), pr.Arr1Ddouble(2)
    var, svh = pr.Arr1Ddouble(1), pr.Arr1Dint(1)
    ok = pr.satpos(gt, gt, pr.satid2no(sat), pr.EPHOPT_BRDC, nav, rs, dts, var, svh)
    return bool(ok), np.array(list(rs)), np.array(list(dts)), int(svh[0])


CASES = {
    "ucr": ("ucr_dir", ("COM3_200712.nav.gz",), {"G", "E", "C"}),
    "matrtklib": ("matrtk_dir", ("base.nav.gz",), {"G", "E", "C", "J", "R"}),
    "hk": ("hk_dir", HK_C, {"G", "E", "C", "R"}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_against_rtklib(case, tmp_path, request):
    pr = pytest.importorskip("pyrtklib")
    fixture, files, systems = CASES[case]
    folder = request.getfixturevalue(fixture)
    paths = [folder / f for f in files]
    mine = read_rinex_nav(paths)
    rtk = _rtklib_nav(pr, paths, tmp_path)
    # This RTKLIB build's Galileo selection 0 keeps records with data-source bit 9 (I/NAV clock).
    pr.setseleph(pr.SYS_GAL, 0)
    sats = _all_sats(mine)
    t0 = _median_toe(mine)
    worst: dict[str, list[float]] = {}
    for dt in np.arange(-3600.0, 3601.0, 900.0) + 17.3:
        t = t0 + dt
        st = satellite_states(mine, sats, t)
        for i, sat in enumerate(sats):
            ok, rs, dts, svh = _rtklib_satpos(pr, rtk, sat, t)
            have = bool(np.isfinite(st.pos_ecef_m[i, 0]))
            if not ok:
                if have:   # we may fall back to F/NAV where RTKLIB (I/NAV only) has nothing
                    rec = select_ephemeris(mine, sat, t)
                    assert sat[0] == "E" and not rec.data_source & 512, (sat, dt)
                continue
            assert have, (sat, dt)
            h = svh & 0xFE if sat[0] == "J" else svh      # RTKLIB masks the QZSS L6 bit in satexclude()
            assert st.ok[i] == (h == 0), (sat, dt, svh)
            w = worst.setdefault(sat[0], [0.0, 0.0, 0.0, 0])
            w[0] = max(w[0], float(np.linalg.norm(st.pos_ecef_m[i] - rs[:3])))
            w[1] = max(w[1], abs(st.clk_s[i] - dts[0]))
            # RTKLIB differentiates forward over 1 ms: up to ~0.5e-3 m/s from the acceleration
            w[2] = max(w[2], float(np.linalg.norm(st.vel_ecef_mps[i] - rs[3:])))
            w[3] += 1
    assert set(worst) == systems
    for sys_, (dpos, dclk, dvel, n) in worst.items():
        assert n >= 20, (sys_, n)
        if sys_ == "R":
            assert dpos < 1.0, (sys_, dpos)
            assert dclk < 1e-9
        else:
            assert dpos < 0.05, (sys_, dpos)
            assert dclk < 0.3e-9, (sys_, dclk)
        assert dvel < 2e-3, (sys_, dvel)
    request.node.user_properties.append(("worst", {s: w[:3] for s, w in worst.items()}))


def test_transmit_from_code_against_rtklib_satposs(matrtk_nav, matrtk_dir, tmp_path):
    """Same transmit times and states as RTKLIB's satposs() for the same pseudoranges."""
    pr = pytest.importorskip("pyrtklib")
    rtk = _rtklib_nav(pr, [matrtk_dir / "base.nav.gz"], tmp_path)
    pr.setseleph(pr.SYS_GAL, 0)
    t_rx = _median_toe(matrtk_nav) + 234.5
    sats = [s for s in _all_sats(matrtk_nav) if select_ephemeris(matrtk_nav, s, t_rx) is not None]
    assert {s[0] for s in sats} == {"G", "E", "C", "J", "R"}
    n = len(sats)
    code = np.linspace(19.5e6, 38.3e6, n)
    week, tow = timesys.gps_s_to_week_tow(t_rx)
    trx = pr.gpst2time(week, tow)
    obs = pr.Arr1Dobsd_t(n)
    for i, sat in enumerate(sats):
        o = obs[i]
        o.time, o.sat = trx, pr.satid2no(sat)
        o.P[0] = code[i]
        obs[i] = o
    rs, dts = pr.Arr1Ddouble(6 * n), pr.Arr1Ddouble(2 * n)
    var, svh = pr.Arr1Ddouble(n), pr.Arr1Dint(n)
    pr.satposs(trx, obs.ptr, n, rtk, pr.EPHOPT_BRDC, rs, dts, var, svh)
    rs = np.array(list(rs)).reshape(n, 6)
    dts = np.array(list(dts)).reshape(n, 2)
    st, t_tx = transmit_states_from_code(matrtk_nav, sats, t_rx, code)
    assert np.all(np.isfinite(t_tx))
    np.testing.assert_allclose(st.pos_ecef_m, rs[:, :3], rtol=0, atol=1e-5)
    np.testing.assert_allclose(st.clk_s, dts[:, 0], rtol=0, atol=1e-15)
    # (velocity: RTKLIB's forward difference over 1 ms is off by ~a * 0.5 ms)
    np.testing.assert_allclose(st.vel_ecef_mps, rs[:, 3:], rtol=0, atol=2e-3)


# --------------------------------------------------------------------------------------------------
# Physics and geometry (no RTKLIB needed)
def test_velocity_and_drift_are_time_derivatives(matrtk_nav):
    nav = matrtk_nav
    sats = _all_sats(nav)
    t = _median_toe(nav) + 311.7
    h = 0.5
    st = satellite_states(nav, sats, t)
    sp = satellite_states(nav, sats, t + h)
    sm = satellite_states(nav, sats, t - h)
    have = np.isfinite(st.pos_ecef_m[:, 0])
    assert have.sum() >= 40
    vel_fd = (sp.pos_ecef_m - sm.pos_ecef_m) / (2 * h)
    drift_fd = (sp.clk_s - sm.clk_s) / (2 * h)
    dv = np.linalg.norm(st.vel_ecef_mps - vel_fd, axis=1)[have]
    assert np.max(dv) < 2e-5          # central difference error ~ |jerk| h^2 / 6
    assert np.max(np.abs(st.clk_drift_sps - drift_fd)[have]) < 1e-15


def test_orbit_radii_and_beidou_geo_longitudes(matrtk_nav, hk_nav):
    for nav in (matrtk_nav, hk_nav):
        sats = _all_sats(nav)
        st = satellite_states(nav, sats, _median_toe(nav))
        for i, s in enumerate(sats):
            if not np.isfinite(st.pos_ecef_m[i, 0]):
                continue
            r = np.linalg.norm(st.pos_ecef_m[i])
            expect = {"G": 26.56e6, "J": 42.16e6, "E": 29.60e6, "R": 25.51e6}.get(s[0])
            if s[0] == "J":
                assert 3.9e7 < r < 4.5e7, s      # QZSS IGSO (eccentric) and GEO
            elif s[0] == "C":
                assert 2.7e7 < r < 4.3e7, s
            elif s in ("E14", "E18"):                # Galileo 5/6 in their eccentric orbits (e = 0.16)
                assert 2.3e7 < r < 3.6e7, s
            else:
                tol = {"G": 0.8e6, "E": 0.1e6, "R": 0.1e6}[s[0]]   # a * e: GPS e < 0.03, others < 0.004
                assert abs(r - expect) < tol, (s, r)
    # BeiDou GEO satellites hover over their slots (C03 110.5E, C04 160E; C01 and C02 have been moved
    # between slots over the years), on the equator, at geostationary height. A wrong -5 deg rotation
    # would put them 5 deg off the equator and moving at ~270 m/s in ECEF.
    st = satellite_states(hk_nav, ["C01", "C02", "C03", "C04"], _median_toe(hk_nav))
    lat, lon, h = ecef_to_geodetic(st.pos_ecef_m).T
    np.testing.assert_allclose(np.degrees(lon[2:]), [110.5, 160.0], rtol=0, atol=0.5)
    assert np.all(np.abs(np.degrees(lat)) < 2.0)
    assert np.all(np.abs(h - 35.786e6) < 0.1e6)
    # geostationary: only the small inclination (~1 deg, z motion up to ~70 m/s) moves them in ECEF
    assert np.all(np.linalg.norm(st.vel_ecef_mps, axis=1) < 100.0)


def test_glonass_rk4_matches_high_accuracy_integration(hk_nav):
    from scipy.integrate import solve_ivp
    rec = hk_nav.glonass["R01"][0]
    acc = np.array(rec.acc_ecef_mps2)

    def rhs(_t, x):
        p, v = x[:3], x[3:]
        r = np.linalg.norm(p)
        mu, j2, ae, w = k.MU_GLO, k.GLO_J2, k.GLO_A_M, k.OMEGA_E_GLO
        zr2 = (p[2] / r) ** 2
        g = -mu / r ** 3 * p
        g_j2 = -1.5 * j2 * mu * ae ** 2 / r ** 5 * np.array([p[0] * (1 - 5 * zr2), p[1] * (1 - 5 * zr2),
                                                               p[2] * (3 - 5 * zr2)])
        cor = np.array([w * w * p[0] + 2 * w * v[1], w * w * p[1] - 2 * w * v[0], 0.0])
        return np.concatenate([v, g + g_j2 + cor + acc])

    x0 = np.concatenate([rec.pos_ecef_m, rec.vel_ecef_mps])
    for dt in (-1795.0, -610.3, 0.0, 59.99, 905.5, 1800.0):
        st = satellite_states(NavData(glonass={"R01": [rec]}), ["R01"], rec.toe_gps_s + dt)
        if dt == 0.0:
            np.testing.assert_array_equal(st.pos_ecef_m[0], rec.pos_ecef_m)
            continue
        sol = solve_ivp(rhs, (0.0, dt), x0, method="DOP853", rtol=1e-12, atol=1e-6)
        assert np.linalg.norm(st.pos_ecef_m[0] - sol.y[:3, -1]) < 0.01, dt
        assert np.linalg.norm(st.vel_ecef_mps[0] - sol.y[3:, -1]) < 1e-5, dt
        assert st.clk_s[0] == pytest.approx(-rec.tau_n_s + rec.gamma_n * dt, abs=1e-15)


def test_glonass_cache_order_independent(hk_nav):
    rec = hk_nav.glonass["R02"][0]
    times = rec.toe_gps_s + np.array([1700.0, -1750.0, 3.0, 600.0, -42.0, 1199.9])
    nav1 = NavData(glonass={"R02": [rec]})
    fresh = [satellite_states(NavData(glonass={"R02": [dataclasses.replace(rec)]}), ["R02"], t).pos_ecef_m[0]
             for t in times]
    cached = [satellite_states(nav1, ["R02"], t).pos_ecef_m[0] for t in times]
    np.testing.assert_array_equal(np.array(fresh), np.array(cached))
    # many satellites at once, per-satellite times
    sats = sorted(hk_nav.glonass)
    t = np.full(len(sats), _median_toe(hk_nav)) + np.linspace(-300, 300, len(sats))
    st_all = satellite_states(hk_nav, sats, t)
    for i, s in enumerate(sats):
        st1 = satellite_states(hk_nav, [s], t[i])
        np.testing.assert_array_equal(st_all.pos_ecef_m[i], st1.pos_ecef_m[0])


def test_transmit_states_light_time(hk_nav):
    rx = geodetic_to_ecef(np.radians(22.2999), np.radians(114.1777), 5.0)
    sats = _all_sats(hk_nav)
    t_rx = _median_toe(hk_nav) + 100.0
    st, tau = transmit_states(hk_nav, sats, t_rx, rx, rx_clock_s=1e-4)
    have = np.isfinite(tau)
    assert have.sum() > 40
    rng = np.linalg.norm(st.pos_ecef_m - rx, axis=1)
    np.testing.assert_allclose(rng[have], k.C_MPS * tau[have], rtol=0, atol=1e-5)
    raw = satellite_states(hk_nav, sats, t_rx - 1e-4 - tau)
    # raw is evaluated at a float64 time rounded to 2.4e-7 s (<= 0.5 mm of satellite motion)
    np.testing.assert_allclose(st.pos_ecef_m[have], sagnac_rotate(raw.pos_ecef_m, tau)[have], rtol=0, atol=1e-3)
    assert np.all((tau[have] > 0.06) & (tau[have] < 0.15))
    # Consistency with the code-based route: a noiseless pseudorange recovers the same transmit time
    code = k.C_MPS * (tau + 1e-4 - st.clk_s)
    st2, t_tx = transmit_states_from_code(hk_nav, sats, t_rx, code)
    dt_err = (t_tx - (t_rx - 1e-4 - tau))[have]
    # float64 resolution of t_gps_s in 2020 is 2.4e-7 s; the relativistic term adds < 50 ns
    assert np.max(np.abs(dt_err)) < 3e-7
    # states are computed from t_rx and the offset apart, so only the relativistic term (< 50 ns) differs
    unrotated = sagnac_rotate(st.pos_ecef_m, -tau)
    assert np.max(np.linalg.norm(st2.pos_ecef_m - unrotated, axis=1)[have]) < 2.5e-4


def test_missing_code_and_unknown_satellite(hk_nav):
    st, t_tx = transmit_states_from_code(hk_nav, ["G01", "G99", "X01"], _median_toe(hk_nav),
                                         np.array([np.nan, 2.2e7, 2.2e7]))
    assert not st.ok.any() and np.isnan(t_tx[0])
    st = satellite_states(hk_nav, [], 0.0)
    assert isinstance(st, SatStates) and st.pos_ecef_m.shape == (0, 3)


# --------------------------------------------------------------------------------------------------
# Selection rules
def _with(rec, **kw):
    return dataclasses.replace(rec, **kw)


def test_selection_nearest_toe_and_limits(hk_nav):
    base = hk_nav.kepler["G01"][0]
    a = _with(base, toe_gps_s=base.toe_gps_s, iode=1)
    b = _with(base, toe_gps_s=base.toe_gps_s + 7200.0, iode=2)
    nav = NavData(kepler={"G01": [a, b]})
    assert select_ephemeris(nav, "G01", a.toe_gps_s + 3599.0).iode == 1
    assert select_ephemeris(nav, "G01", a.toe_gps_s + 3600.0).iode == 2       # tie -> later record
    assert select_ephemeris(nav, "G01", a.toe_gps_s - 7200.0).iode == 1
    assert select_ephemeris(nav, "G01", a.toe_gps_s - MAX_DTOE_S["G"] - 0.5) is None
    assert select_ephemeris(nav, "G01", b.toe_gps_s + 7300.0) is None
    st = satellite_states(nav, ["G01", "G01", "G02"], np.array([a.toe_gps_s, a.toe_gps_s + 1e5, a.toe_gps_s]))
    assert st.ok.tolist() == [True, False, False]
    assert np.isnan(st.pos_ecef_m[1:]).all()


def test_selection_limits_per_system(hk_nav):
    for sat, lim in (("C06", 21600.0), ("R01", 1800.0)):
        rec = (hk_nav.glonass if sat[0] == "R" else hk_nav.kepler)[sat][0]
        nav = NavData(glonass={sat: [rec]}) if sat[0] == "R" else NavData(kepler={sat: [rec]})
        assert select_ephemeris(nav, sat, rec.toe_gps_s + lim - 1.0) is rec
        assert select_ephemeris(nav, sat, rec.toe_gps_s - lim + 1.0) is rec
        assert select_ephemeris(nav, sat, rec.toe_gps_s + lim + 2.0) is None


def test_unhealthy_not_ok(hk_nav):
    g = _with(hk_nav.kepler["G01"][0], health=1)
    r = _with(hk_nav.glonass["R01"][0], health=1)
    j = _with(hk_nav.kepler["G01"][0], sat="J02", health=1)   # QZSS L6 bit only: still usable
    nav = NavData(kepler={"G01": [g], "J02": [j]}, glonass={"R01": [r]})
    st = satellite_states(nav, ["G01", "R01", "J02"], np.array([g.toe_gps_s, r.toe_gps_s, j.toe_gps_s]))
    assert st.ok.tolist() == [False, False, True]
    assert np.isfinite(st.pos_ecef_m).all()       # position still given for diagnostics


def test_galileo_prefers_inav_and_uses_matching_bgd(hk_nav):
    recs = hk_nav.kepler["E03"]
    inav = next(r for r in recs if r.data_source & 1)
    fnav = next(r for r in recs if r.data_source & 2)
    t = inav.toe_gps_s + 60.0
    nav = NavData(kepler={"E03": sorted([fnav, inav], key=lambda r: r.data_source)})
    assert select_ephemeris(nav, "E03", t) is inav
    st = satellite_states(nav, ["E03"], t)
    assert st.tgd_s[0] == inav.tgd2_s                      # I/NAV clock: BGD E1-E5b
    only_f = NavData(kepler={"E03": [fnav]})
    assert select_ephemeris(only_f, "E03", t) is fnav
    assert satellite_states(only_f, ["E03"], t).tgd_s[0] == fnav.tgd_s   # F/NAV: BGD E1-E5a
    # Galileo records are used only after their toe (RTKLIB: age of data > 0)
    assert select_ephemeris(nav, "E03", inav.toe_gps_s - 60.0) is None
    assert select_ephemeris(nav, "E03", inav.toe_gps_s) is None


def test_tgd_per_system(hk_nav):
    sats = ["G01", "C06", "R01"]
    t = _median_toe(hk_nav)
    st = satellite_states(hk_nav, sats, t)
    assert st.tgd_s[0] == select_ephemeris(hk_nav, "G01", t).tgd_s
    assert st.tgd_s[1] == select_ephemeris(hk_nav, "C06", t).tgd_s       # BeiDou TGD1 (B1I)
    assert st.tgd_s[2] == 0.0


def test_kepler_clock_includes_relativity(hk_nav):
    rec = hk_nav.kepler["E14"][0] if "E14" in hk_nav.kepler else hk_nav.kepler["G01"][0]
    nav = NavData(kepler={rec.sat: [rec]})
    t = rec.toe_gps_s + 1000.0
    st = satellite_states(nav, [rec.sat], t)
    tc = t - rec.toc_gps_s
    poly = rec.af0 + rec.af1 * tc + rec.af2 * tc * tc
    # relativistic term = -2 r.v / c^2 (an identity of the Kepler orbit, computed from the states)
    rel = st.clk_s[0] - poly
    p_inertial = st.pos_ecef_m[0]
    v_inertial = st.vel_ecef_mps[0] + np.cross([0, 0, k.OMEGA_E_RADPS], p_inertial)
    assert rel == pytest.approx(-2.0 * p_inertial @ v_inertial / k.C_MPS ** 2, rel=2e-3, abs=2e-12)
    assert math.isfinite(rel)
