"""Pairing/geometry and the epoch-wise standalone and DGNSS solutions."""

from __future__ import annotations

import numpy as np
import pytest

from fgo_nav.errors import DataMismatchError
from fgo_nav.estimators.spp import SppParams, dgnss_epoch, solve_dgnss, standalone_epoch
from fgo_nav.gnss.constants import C_MPS
from fgo_nav.gnss.geodesy import elevation_azimuth, geodetic_to_ecef
from fgo_nav.gnss.pairing import _nearest_base, rough_position
from fgo_nav.records import GnssEpoch

RX = geodetic_to_ecef(np.radians(33.98), np.radians(-117.33), 300.0)
BASE = geodetic_to_ecef(np.radians(33.975), np.radians(-117.3258), 312.0)


def _sky(n=10, seed=1):
    """Satellites on a 26,560 km sphere, above 15 deg at RX."""
    rng = np.random.default_rng(seed)
    up = RX / np.linalg.norm(RX)
    sats = []
    while len(sats) < n:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        # point on the orbit sphere along direction d from Earth centre
        p = d * 26_560e3
        el, _ = elevation_azimuth(p[None], RX)
        if el[0] > np.radians(15):
            sats.append(p)
    return np.array(sats)


def _epoch(sat_pos, rx, clock_m=1234.5, base=True, systems=None) -> GnssEpoch:
    n = len(sat_pos)
    rho = np.linalg.norm(sat_pos - rx, axis=1)
    el, az = elevation_azimuth(sat_pos, rx)
    systems = np.array(systems if systems is not None else ["G"] * n)
    sat_clk = np.linspace(-1e-4, 1e-4, n)
    g = GnssEpoch(
        t_gps_s=1e9, sats=[f"{s}{i + 1:02d}" for i, s in enumerate(systems)], systems=systems,
        bands=np.array(["L1"] * n), wavelength_m=np.full(n, C_MPS / 1575.42e6), glo_freq_num=np.zeros(n, int),
        code_m=rho + clock_m - C_MPS * sat_clk, phase_cyc=np.full(n, np.nan), doppler_hz=np.full(n, np.nan),
        cn0_dbhz=np.full(n, 45.0), lli=np.zeros(n, np.int8), sat_pos_ecef_m=sat_pos,
        sat_vel_ecef_mps=np.zeros((n, 3)), sat_clk_s=sat_clk, sat_clk_drift_sps=np.zeros(n), el_rad=el, az_rad=az,
        iono_m=np.zeros(n), tropo_m=np.zeros(n), sat_ok=np.ones(n, bool))
    if base:
        rho_b = np.linalg.norm(sat_pos - BASE, axis=1)
        g.base_code_m = rho_b + 77.0 - C_MPS * sat_clk
        g.base_phase_cyc = np.full(n, np.nan)
        g.base_cn0_dbhz = np.full(n, 45.0)
        g.base_lli = np.zeros(n, np.int8)
        g.base_sat_pos_ecef_m = sat_pos
        g.base_sat_clk_s = sat_clk
        g.base_pos_ecef_m = BASE
        g.base_t_gps_s = g.t_gps_s
        g.base_age_s = 0.0
    return g


def test_rough_position_exact_with_two_systems():
    sats = _sky(9)
    systems = np.array(["G"] * 5 + ["E"] * 4)
    pr = np.linalg.norm(sats - RX, axis=1) + np.where(systems == "G", 100.0, 130.0)
    # rough_position applies the Sagnac rotation itself; feed it unrotated positions consistent with that
    from fgo_nav.gnss.geodesy import sagnac_rotate

    # find unrotated positions whose rotation gives `sats` (invert the small rotation)
    tau = np.linalg.norm(sats - RX, axis=1) / C_MPS
    unrot = sagnac_rotate(sats, -tau)
    x, clk = rough_position(unrot, pr, systems)
    assert np.linalg.norm(x - RX) < 0.05
    assert clk["E"] - clk["G"] == pytest.approx(30.0, abs=0.05)


def test_standalone_and_dgnss_exact_on_consistent_data():
    g = _epoch(_sky(10), RX)
    p = SppParams()
    fix = standalone_epoch(g, RX + 500.0, p)
    assert np.linalg.norm(fix.pos_ecef_m - RX) < 1e-4
    assert fix.clocks_m["G"] == pytest.approx(1234.5, abs=1e-4)
    fix = dgnss_epoch(g, RX + 500.0, p)
    assert np.linalg.norm(fix.pos_ecef_m - RX) < 1e-4
    assert fix.clocks_m["G"] == pytest.approx(1234.5 - 77.0, abs=1e-4)


def test_outlier_rejected():
    g = _epoch(_sky(10, seed=3), RX)
    rng = np.random.default_rng(0)
    g.code_m = g.code_m + rng.normal(0, 0.3, g.n)
    g.code_m[4] += 60.0
    fix = standalone_epoch(g, RX, SppParams(code_sigma_m=0.3))
    assert fix.rejected == 1
    assert fix.n_used == 9
    assert np.linalg.norm(fix.pos_ecef_m - RX) < 3.0


def test_too_few_satellites_gives_no_fix_not_error():
    g = _epoch(_sky(3), RX)
    assert standalone_epoch(g, RX, SppParams()) is None
    sol = solve_dgnss([g, _epoch(_sky(8), RX)], SppParams())
    assert np.isnan(sol.pos_ecef_m[0]).all()
    assert np.linalg.norm(sol.pos_ecef_m[1] - RX) < 1e-3
    assert sol.quality.tolist() == [0, 4]


def test_nearest_base_respects_age():
    bt = np.array([0.0, 1.0, 2.0, 3.0])
    assert _nearest_base(bt, 1.2, 30.0) == 1
    assert _nearest_base(bt, 1.6, 30.0) == 2
    assert _nearest_base(bt, 40.0, 30.0) is None
    assert _nearest_base(bt, 33.0, 30.0) == 3


def _ucr_campaign(n_epochs):
    from fgo_nav.gnss.pairing import PairingParams, build_epochs
    from fgo_nav.io.rinex_nav import read_rinex_nav
    from fgo_nav.io.rinex_obs import read_rinex_obs

    from conftest import shared_path

    d = shared_path("ucr_riverside_rtk")
    rover = read_rinex_obs(d / "COM3_200712.obs.gz")
    rover.epochs = rover.epochs[:n_epochs]
    base = read_rinex_obs(d / "rbst0711base.obs.gz")
    nav = read_rinex_nav(d / "COM3_200712.nav.gz")
    bpos = np.array([-2430697.636, -4704189.056, 3544329.070])
    return build_epochs(rover, nav, base, bpos, PairingParams(systems=("G", "E", "C"))), d


def test_no_common_time_is_a_clear_error(ucr_dir):
    from fgo_nav.gnss.pairing import build_epochs
    from fgo_nav.io.rinex_nav import read_rinex_nav
    from fgo_nav.io.rinex_obs import read_rinex_obs

    rover = read_rinex_obs(ucr_dir / "COM3_200712.obs.gz")
    base = read_rinex_obs(ucr_dir / "rbst0711base.obs.gz")
    for e in base.epochs:
        e.t_gps_s += 86400.0
    with pytest.raises(DataMismatchError, match="no common time"):
        build_epochs(rover, read_rinex_nav(ucr_dir / "COM3_200712.nav.gz"), base, None)


def test_ucr_dgnss_meter_level_and_base_age(ucr_dir):
    from fgo_nav.evaluate import evaluate
    from fgo_nav.io.reference import read_reference

    epochs, d = _ucr_campaign(400)
    assert all(g.has_base and abs(g.base_age_s) < 0.6 for g in epochs)
    sol = solve_dgnss(epochs, SppParams())
    ref = read_reference(d / "groundtruth.csv.gz", t_ref_gps_s=epochs[0].t_gps_s)
    keep = ref.t_gps_s <= epochs[-1].t_gps_s
    ref.t_gps_s, ref.pos_ecef_m = ref.t_gps_s[keep], ref.pos_ecef_m[keep]
    m = evaluate(sol, ref)
    assert m["horizontal_error_m"]["p68"] < 1.0
    assert m["availability"] > 0.95
