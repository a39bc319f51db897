"""Campaign simulator: files, exact zero-noise model, statistics and scenario acceptance figures."""

from __future__ import annotations

import csv
from collections import defaultdict

import numpy as np
import pytest

from fgo_nav.config import load_config
from fgo_nav.errors import ConfigError
from fgo_nav.frames import rpy_to_nav_R_body
from fgo_nav.gnss import ephemeris
from fgo_nav.gnss.atmosphere import klobuchar_l1_m, saastamoinen_m
from fgo_nav.gnss.constants import C_MPS, FREQ_L1, carrier_frequency_hz
from fgo_nav.gnss.geodesy import ecef_to_geodetic, elevation_azimuth
from fgo_nav.gnss.timesys import datetime_to_gps_s
from fgo_nav.io.rinex_nav import read_rinex_nav
from fgo_nav.io.rinex_obs import read_rinex_obs
from fgo_nav.sim.campaign import (
    DEFAULT_START_GPS_S,
    SIM_SIGNALS,
    file_digest,
    run_campaign,
    simulate_campaign,
    write_campaign,
)


def _table(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def _cols(path):
    with open(path) as fh:
        names = fh.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {n: data[:, i] for i, n in enumerate(names)}


def _interp_rows(t_query, t, cols):
    """Linear interpolation of several columns at sorted query times (vectorised)."""
    return np.column_stack([np.interp(t_query, t, c) for c in cols])


@pytest.fixture(scope="module")
def urban(tmp_path_factory):
    out = tmp_path_factory.mktemp("urban")
    res = run_campaign("urban-canyon", seed=11, duration_s=600.0)
    files = write_campaign(res, out)
    return res, files


@pytest.fixture(scope="module")
def zero(tmp_path_factory):
    out = tmp_path_factory.mktemp("zero")
    # start off the Galileo/GLONASS record boundaries so an independent transmit_states() (which selects the
    # record at the true reception time, not at the tag) picks the same records
    files = simulate_campaign(out, "urban-canyon", seed=5, duration_s=60.0, zero_noise=True,
                              start_gps_s=datetime_to_gps_s(2024, 6, 24, 8, 11, 0.0))
    return files


def test_files_written_and_config_loads(urban):
    _res, files = urban
    for name in ("rover_obs", "base_obs", "nav", "imu", "truth", "truth_gnss", "ambiguities", "events", "config"):
        assert getattr(files, name).exists(), name
    cfg = load_config(files.config)
    assert cfg.inputs.rover_obs == files.rover_obs.resolve()
    assert cfg.inputs.reference == files.truth.resolve()
    assert cfg.solver.mode == "float-rtk-ins" and cfg.solver.kind == "batch"
    assert cfg.imu.accel_noise_density == pytest.approx((8e-4, 7.8e-4, 1e-3))
    assert cfg.imu.lever_arm_body_m == pytest.approx((0.5, 0.0, -1.2))
    assert cfg.simulation["scenario"] == "urban-canyon"
    header = files.imu.read_text().splitlines()[0]
    assert header == "t_gps_s,ax_mps2,ay_mps2,az_mps2,gx_radps,gy_radps,gz_radps"
    obs = read_rinex_obs(files.rover_obs)
    assert obs.header.obs_types["C"][:4] == ("C2I", "L2I", "D2I", "S2I")
    assert obs.header.obs_types["G"][:4] == ("C1C", "L1C", "D1C", "S1C")
    assert len(obs.header.glonass_slots) >= 5


def test_same_seed_byte_identical(tmp_path):
    a = simulate_campaign(tmp_path / "a", "suburban", seed=7, duration_s=30.0)
    b = simulate_campaign(tmp_path / "b", "suburban", seed=7, duration_s=30.0)
    c = simulate_campaign(tmp_path / "c", "suburban", seed=8, duration_s=30.0)
    names = ["rover_obs", "base_obs", "imu", "truth", "truth_gnss", "ambiguities", "events", "config"]
    da = file_digest([getattr(a, n) for n in names])
    db = file_digest([getattr(b, n) for n in names])
    dc = file_digest([getattr(c, n) for n in names])
    assert da == db
    assert da["rover.obs"] != dc["rover.obs"] and da["imu.csv"] != dc["imu.csv"]


def _ambiguity_lookup(path):
    amb = defaultdict(list)
    for r in _table(path):
        amb[(r["sat"], r["receiver"], r["band"])].append(
            (float(r["arc_start_gps_s"]), float(r["arc_end_gps_s"]), int(r["N_cycles"])))
    return amb


def _n_at(amb, key, t):
    for a, b, n in amb[key]:
        if a - 1e-6 <= t <= b + 1e-6:
            return n
    raise AssertionError(f"no ambiguity for {key} at {t}")


def test_zero_noise_observations_match_model(zero):
    """Each RINEX phase = (rho + c(dt_r - dt_s) - I + T) / lambda + N_true to 1e-3 cycles; code to 1e-3 m.

    Recomputed independently: satellite states from ``ephemeris.transmit_states`` (its own light-time
    iteration), receiver positions interpolated from truth.csv at the true reception time, clocks from
    truth_gnss.csv, ambiguities from ambiguities.csv.
    """
    files = zero
    nav = read_rinex_nav(files.nav)
    truth = _cols(files.truth)
    tg = _cols(files.truth_gnss)
    amb = _ambiguity_lookup(files.ambiguities)
    base_pos = np.array(load_config(files.config).inputs.base_position_ecef_m)
    n_checked = 0
    max_dc = max_dp = 0.0
    for rx_name, path, clk_col in (("rover", files.rover_obs, "rover_clock_m"), ("base", files.base_obs,
                                                                                 "base_clock_m")):
        obs = read_rinex_obs(path)
        for ep in obs.epochs[::3]:
            i = int(np.argmin(np.abs(tg["t_gps_s"] - ep.t_gps_s)))
            clock_s = tg[clk_col][i] / C_MPS
            t_true = ep.t_gps_s - clock_s
            if rx_name == "rover":
                rx = np.array([np.interp(t_true, truth["t_gps_s"], truth[c]) for c in ("x_ecef_m", "y_ecef_m",
                                                                                     "z_ecef_m")])
            else:
                rx = base_pos
            st, _tau = ephemeris.transmit_states(nav, ep.sats, ep.t_gps_s, rx, rx_clock_s=clock_s)
            rho = np.linalg.norm(st.pos_ecef_m - rx, axis=1)
            el, az = elevation_azimuth(st.pos_ecef_m, rx)
            lat, lon, h = ecef_to_geodetic(rx)
            for j, sat in enumerate(ep.sats):
                k = nav.glonass_freq_num.get(sat) if sat[0] == "R" else None
                f = carrier_frequency_hz(sat[0], "L1", k, SIM_SIGNALS[sat[0]]["L1"])
                lam = C_MPS / f
                gamma = (FREQ_L1 / f) ** 2 if sat[0] in "GJ" else 1.0
                dts = st.clk_s[j] - gamma * st.tgd_s[j]
                iono = klobuchar_l1_m(t_true, lat, lon, az[j], el[j], nav.ion_alpha, nav.ion_beta) * (FREQ_L1 / f) ** 2
                trop = saastamoinen_m(lat, h, el[j])
                geo = rho[j] + C_MPS * (clock_s - dts)
                code_model = geo + iono + trop
                n_true = _n_at(amb, (sat, rx_name, "L1"), ep.t_gps_s)
                phase_model = (geo - iono + trop) / lam + n_true
                dc = abs(ep.code_m[j, 0] - code_model)
                dp = abs(ep.phase_cyc[j, 0] - phase_model)
                max_dc, max_dp = max(max_dc, dc), max(max_dp, dp)
                n_checked += 1
    assert n_checked > 500
    assert max_dc < 1e-3, max_dc
    assert max_dp < 1e-3, max_dp


def test_code_noise_matches_configured_model(tmp_path):
    """Code minus the noise-free model, normalised by sigma_45 * 10^(-(cn0 - 45)/20), has unit std (10 %)."""
    res = run_campaign("open-sky", seed=2, duration_s=120.0, multipath_code_m=0.0, iono_residual_mm_per_km=0.0,
                       tropo_residual_mm_per_km=0.0)
    files = write_campaign(res, tmp_path)
    obs = read_rinex_obs(files.rover_obs)
    rv = res.rover
    sat_index = {s: j for j, s in enumerate(rv.sats)}
    z = []
    for ep in obs.epochs:
        i = int(np.argmin(np.abs(rv.t_tag_gps_s - ep.t_gps_s)))
        for j, sat in enumerate(ep.sats):
            model = rv.code_model_m[i, sat_index[sat], 0]
            sigma = res.params.rover_code_sigma_m * 10 ** (-(ep.cn0_dbhz[j, 0] - 45.0) / 20.0)
            z.append((ep.code_m[j, 0] - model) / sigma)
    z = np.array(z)
    assert len(z) > 3000
    assert abs(np.mean(z)) < 0.05
    assert 0.9 < np.std(z) < 1.1, np.std(z)


def _usable_from_files(files, nav):
    """Per rover epoch: satellites with el > 10 deg and S >= 35 dB-Hz, recounted from the RINEX file."""
    obs = read_rinex_obs(files.rover_obs)
    truth = _cols(files.truth)
    sats, t_all, rx_all, cn0_all, ep_idx = [], [], [], [], []
    rx_ep = _interp_rows(obs.times_gps_s, truth["t_gps_s"], [truth[c] for c in ("x_ecef_m", "y_ecef_m", "z_ecef_m")])
    for i, ep in enumerate(obs.epochs):
        rx = rx_ep[i]
        sats += ep.sats
        t_all += [ep.t_gps_s] * len(ep.sats)
        rx_all.append(np.repeat(rx[None], len(ep.sats), axis=0))
        cn0_all.append(ep.cn0_dbhz[:, 0])
        ep_idx += [i] * len(ep.sats)
    t_all = np.array(t_all)
    st = ephemeris.satellite_states(nav, sats, t_all - 0.075, t_eph_gps_s=t_all)
    rx_all = np.vstack(rx_all)
    el = _geodetic_elevation(st.pos_ecef_m, rx_all)
    good = (el > np.radians(10.0)) & (np.concatenate(cn0_all) >= 35.0)
    counts = np.bincount(np.array(ep_idx), weights=good, minlength=len(obs.epochs))
    return {round(ep.t_gps_s, 3): int(counts[i]) for i, ep in enumerate(obs.epochs)}


def _geodetic_elevation(sat_pos, rx_pos):
    llh = ecef_to_geodetic(rx_pos)
    sl, cl = np.sin(llh[:, 0]), np.cos(llh[:, 0])
    so, co = np.sin(llh[:, 1]), np.cos(llh[:, 1])
    up = np.column_stack([cl * co, cl * so, sl])
    los = sat_pos - rx_pos
    return np.arcsin(np.sum(los * up, axis=1) / np.linalg.norm(los, axis=1))


def test_urban_canyon_acceptance(urban):
    _res, files = urban
    nav = read_rinex_nav(files.nav)
    tg = _cols(files.truth_gnss)
    counts = _usable_from_files(files, nav)
    recount = np.array([counts.get(round(t, 3), 0) for t in tg["t_gps_s"]])  # epochs absent = outage = 0
    # the file's n_usable agrees with the recount (elevation from an approximate transmit time: allow 1)
    assert np.mean(np.abs(recount - tg["n_usable"]) <= 1) > 0.99
    frac = np.mean(recount < 7)
    assert frac >= 0.20, frac
    events = _table(files.events)
    slips = [e for e in events if e["type"] == "slip" and e["receiver"] == "rover"]
    assert len(slips) >= 50
    sizes = np.abs([int(e["size_cycles"]) for e in slips])
    assert sizes.min() >= 1 and sizes.max() <= 100
    flagged = np.array([int(e["lli_flagged"]) for e in slips])
    assert 0 < flagged.mean() < 1  # some flagged by the LLI, some not
    assert any(e["type"] == "nlos" for e in events)
    assert any(e["type"] == "loss_of_lock" for e in events)


def test_open_sky_more_than_10_satellites_every_epoch(tmp_path):
    files = simulate_campaign(tmp_path, "open-sky", seed=4, duration_s=200.0)
    nav = read_rinex_nav(files.nav)
    counts = _usable_from_files(files, nav)
    tg = _cols(files.truth_gnss)
    assert len(counts) == len(tg["t_gps_s"])
    assert min(counts.values()) > 10
    assert tg["n_usable"].min() > 10


def test_events_consistent_with_lli(urban):
    """LLI set exactly at arc starts (new ambiguity) and at the slips flagged in events.csv."""
    _res, files = urban
    obs = read_rinex_obs(files.rover_obs)
    lli_set = set()
    seen = set()
    for ep in obs.epochs:
        for j, sat in enumerate(ep.sats):
            if np.isfinite(ep.phase_cyc[j, 0]) and ep.lli[j, 0] & 1:
                lli_set.add((sat, round(ep.t_gps_s, 3)))
            seen.add((sat, round(ep.t_gps_s, 3)))
    events = [e for e in _table(files.events) if e["receiver"] == "rover"]
    flagged = {(e["sat"], round(float(e["t_start_gps_s"]), 3)) for e in events if e["type"] == "slip"
               and e["lli_flagged"] == "1"}
    silent = {(e["sat"], round(float(e["t_start_gps_s"]), 3)) for e in events if e["type"] == "slip"
              and e["lli_flagged"] == "0"}
    relock = {(e["sat"], round(float(e["t_end_gps_s"]), 3)) for e in events if e["type"] == "loss_of_lock"}
    # arc starts: a satellite tracked at an epoch and not at the nominal epoch before (1 s interval; epochs
    # without any satellite, in tunnels, are not in the file)
    arc_starts = {(s, t) for s, t in seen if (s, round(t - 1.0, 3)) not in seen}
    assert flagged and silent and relock
    assert flagged <= lli_set
    assert not (silent & lli_set)
    assert relock <= arc_starts
    assert lli_set == arc_starts | flagged
    # every change of the true ambiguity inside an arc is a slip event
    amb = _table(files.ambiguities)
    n_segments = sum(1 for r in amb if r["receiver"] == "rover")
    n_arcs = len(arc_starts)
    assert n_segments == n_arcs + len(flagged) + len(silent)


def test_trajectory_truth_stops_and_nhc(urban):
    _res, files = urban
    tr = _cols(files.truth)
    v = np.column_stack([tr["imu_vel_e_mps"], tr["imu_vel_n_mps"], tr["imu_vel_u_mps"]])
    speed = np.linalg.norm(v, axis=1)
    # stops of 10 to 60 s
    still = speed < 1e-6
    edges = np.diff(np.concatenate([[0], still.astype(int), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    durations = (ends - starts) / 100.0
    assert np.any((durations >= 10.0) & (durations <= 60.5))
    assert speed.max() <= 15.0 + 1e-6 and speed.max() > 5.0
    # non-holonomic constraint: body-frame velocity of the IMU has no lateral / vertical component
    k = np.arange(0, len(speed), 37)
    vb = np.array([rpy_to_nav_R_body(*np.radians([tr["roll_deg"][i], tr["pitch_deg"][i], tr["yaw_deg"][i]])).T @ v[i]
                   for i in k])
    moving = speed[k] > 1.0
    assert np.max(np.abs(vb[moving, 1])) < 2e-3 and np.max(np.abs(vb[moving, 2])) < 2e-3
    assert np.all(vb[moving, 0] > 0)
    # antenna = IMU + R lever
    ant = np.column_stack([tr["x_ecef_m"], tr["y_ecef_m"], tr["z_ecef_m"]])
    imu = np.column_stack([tr["imu_x_ecef_m"], tr["imu_y_ecef_m"], tr["imu_z_ecef_m"]])
    d = np.linalg.norm(ant - imu, axis=1)
    assert np.allclose(d, np.linalg.norm([0.5, 0.0, -1.2]), atol=2e-4)


def test_truth_gnss_stationary_flag_marks_the_stops(tmp_path):
    """truth_gnss.csv flags an epoch stationary exactly when the trajectory is at rest. Suburban seed 7 has stops
    whose speed integrates to ~1e-15 m/s instead of 0: an exact comparison with 0 missed most of them."""
    res = run_campaign("suburban", seed=7, duration_s=300.0)
    files = write_campaign(res, tmp_path)
    tr = _cols(files.truth)
    tg = _cols(files.truth_gnss)
    v = np.column_stack([tr["imu_vel_e_mps"], tr["imu_vel_n_mps"], tr["imu_vel_u_mps"]])
    speed = _interp_rows(tg["t_gps_s"], tr["t_gps_s"], [np.linalg.norm(v, axis=1)])[:, 0]
    flag = tg["stationary"].astype(bool)
    at_rest = speed < 1e-6
    assert at_rest.sum() >= 20                   # the campaign has stops
    # the truth file's speed is rounded to its print format: allow the epochs at a stop's first/last instant
    assert np.sum(flag != at_rest) <= 2 * max(1, np.sum(np.diff(at_rest.astype(int)) != 0))
    assert np.all(speed[flag] < 1e-3)


def test_static_scenario_at_rest(tmp_path):
    res = run_campaign("static", seed=1, duration_s=60.0)
    assert np.all(res.traj.speed_mps == 0.0)
    assert np.all(res.traj.omega_nb_body_radps == 0.0)
    assert res.rover.usable.sum(1).min() > 10
    # gyro reads the Earth rate: |w| = 7.29e-5 rad/s
    assert np.allclose(np.linalg.norm(res.traj.gyro_body_radps, axis=1), 7.2921151467e-5, rtol=1e-9)
    assert np.allclose(np.linalg.norm(res.traj.specific_force_body_mps2, axis=1), res.traj.gravity_mps2, rtol=1e-9)


def test_default_start_inside_nav_validity():
    nav = read_rinex_nav(__import__("fgo_nav.sim.campaign", fromlist=["BUNDLED_NAV"]).BUNDLED_NAV)
    for t in (DEFAULT_START_GPS_S, DEFAULT_START_GPS_S + 3600.0):
        n_ok = sum(ephemeris.select_ephemeris(nav, s, t) is not None for s in list(nav.kepler) + list(nav.glonass))
        assert n_ok >= 60


def test_bad_parameters_rejected():
    with pytest.raises(ConfigError, match="unknown simulation parameter"):
        run_campaign("open-sky", duration_s=10.0, not_a_field=1)
    with pytest.raises(ConfigError, match="unknown scenario"):
        run_campaign("moon", duration_s=10.0)
    with pytest.raises(ConfigError, match="duration"):
        run_campaign("open-sky", duration_s=0.5)


def test_doppler_is_minus_phase_rate():
    """Zero noise, receivers at rest: Doppler [Hz] equals minus the carrier-phase rate (RINEX sign).

    Central differences over +-1 s; epochs where the broadcast record changes are skipped (the simulated
    orbit, like an estimator's, jumps by centimetres there, identically for rover and base).
    """
    res = run_campaign("static", seed=9, duration_s=40.0, zero_noise=True, slips=False)
    t = res.rover.t_tag_gps_s
    for rs in (res.rover, res.base):
        ph = rs.phase_cyc[:, :, 0]
        same_arc = np.isfinite(ph[2:]) & np.isfinite(ph[:-2]) & (rs.amb_cyc[2:, :, 0] == rs.amb_cyc[:-2, :, 0])
        same_rec = np.array([[ephemeris.select_ephemeris(res.nav, s, t[k]) is
                              ephemeris.select_ephemeris(res.nav, s, t[k + 2]) for s in rs.sats]
                             for k in range(len(t) - 2)])
        lam = rs.wavelength_m[:, 0]
        # the receiver clock drift is a random walk (TCXO: ~0.2 m/s per step), so the mean rate over +-1 s
        # differs from the instantaneous one: take the receiver-clock terms out of both (truth clocks)
        rate = (ph[2:] - ph[:-2]) / 2.0 - C_MPS * (rs.clock_s[2:] - rs.clock_s[:-2])[:, None] / 2.0 / lam
        d = rs.doppler_hz[1:-1, :, 0] + C_MPS * rs.clock_drift_sps[1:-1, None] / lam
        ok = same_arc & same_rec & np.isfinite(d)
        assert ok.sum() > 500
        # iono/tropo rates and the range curvature over +-1 s stay far below 0.02 Hz (4 mm/s)
        assert np.max(np.abs(d[ok] + rate[ok])) < 0.02
        assert np.max(np.abs(d[ok])) > 100.0


def test_selection_matches_estimator_inside_validity_and_relaxes_outside():
    from fgo_nav.sim.campaign import _selection_times, load_bundled_nav

    nav = load_bundled_nav()
    sats = sorted(list(nav.kepler) + list(nav.glonass))
    t = DEFAULT_START_GPS_S + np.arange(0.0, 4 * 3600.0, 97.0)
    sel = _selection_times(nav, sats, t)
    for j, s in enumerate(sats):
        for i in range(len(t)):
            valid = ephemeris.select_ephemeris(nav, s, t[i]) is not None
            assert valid == (sel[i, j] == t[i])
            assert ephemeris.select_ephemeris(nav, s, sel[i, j]) is not None
