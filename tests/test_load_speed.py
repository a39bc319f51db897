"""The faster loading path gives the same results as the straightforward one.

* pairing (:func:`fgo_nav.gnss.pairing.build_epochs`: rough positions of all epochs solved by batched sweeps,
  batched geometry) against a plain per-epoch reference implementation kept here (the algorithm as it was
  before the speed work), on a simulated campaign with faults (blunders, power failure, base dropout, gap; all
  five constellations), on the same with no first fix, satellite-starved runs and unconvergeable epochs, and on
  real data. The fields that derive from the rover's rough position (satellite positions and velocities after
  the Sagnac rotation, elevation, azimuth, ionosphere, troposphere) come from a different but equivalent
  algorithm (batched Gauss-Newton, vectorised geodetic and ENU conversions), so they are compared to a
  physically meaningless tolerance (1e-6 m, 1e-9 m/s, 1e-9 rad); every other field, including which channels
  are usable, is compared to the last bit;
* the reference (truth) and IMU CSV readers' one-call numeric parse against their per-line path, values and
  error messages;
* the scalar helpers (geodetic conversion, NaN-median, row norms, memoised chi-square thresholds) and the
  DGNSS/standalone initialiser against the numpy/scipy functions they stand for.
"""

from __future__ import annotations

import gzip
import math
import warnings

import numpy as np
import pytest
from scipy import stats

from fgo_nav.config import ReferenceFormat
from fgo_nav.errors import InputFileError
from fgo_nav.gnss import atmosphere, ephemeris, pairing
from fgo_nav.gnss.constants import C_MPS, FREQ_L1
from fgo_nav.gnss.geodesy import ecef_to_geodetic, elevation_azimuth, sagnac_rotate
from fgo_nav.io import imu as imu_mod
from fgo_nav.io import reference as ref_mod
from fgo_nav.records import EPOCH_POWER_FAILURE, LLI_SLIP, GnssEpoch


# --------------------------------------------------------------------------------------------------
# reference implementation of the pairing: one epoch at a time, library functions only
def _ref_rough_position(sat_pos_ecef_m, code_corr_m, systems, x0=None, n_iter: int = 8):
    sat = np.asarray(sat_pos_ecef_m, float)
    pr = np.asarray(code_corr_m, float)
    good = np.all(np.isfinite(sat), axis=1) & np.isfinite(pr)
    sat, pr, systems = sat[good], pr[good], np.asarray(systems)[good]
    usys = sorted(set(systems.tolist()))
    if len(pr) < 3 + len(usys):
        return None, {}
    x = np.zeros(3) if x0 is None else np.array(x0, float)
    clk = np.zeros(len(usys))
    sidx = np.array([usys.index(s) for s in systems])
    for it in range(n_iter):
        tau = np.linalg.norm(sat - x, axis=1) / C_MPS
        srot = sagnac_rotate(sat, tau)
        d = srot - x
        rho = np.linalg.norm(d, axis=1)
        e = d / rho[:, None]
        res = pr - (rho + clk[sidx])
        if it >= 2 and np.linalg.norm(x) > 6.0e6:
            el, _ = elevation_azimuth(srot, x)
            w = np.where(el > np.radians(5.0), 1.0, 1e-3)
        else:
            w = np.ones(len(pr))
        h = np.zeros((len(pr), 3 + len(usys)))
        h[:, :3] = -e
        h[np.arange(len(pr)), 3 + sidx] = 1.0
        hw = h * w[:, None]
        try:
            dx = np.linalg.solve(hw.T @ h, hw.T @ res)
        except np.linalg.LinAlgError:
            return None, {}
        x = x + dx[:3]
        clk = clk + dx[3:]
        if np.linalg.norm(dx[:3]) < 1e-3:
            break
    if not (6.0e6 < np.linalg.norm(x) < 7.0e6):
        return None, {}
    return x, dict(zip(usys, clk))


def _ref_band_clock(states, systems, bands, lam):
    f = C_MPS / lam
    gamma = np.where(np.isin(systems, ["G", "J"]), (FREQ_L1 / f) ** 2, 1.0)
    return states.clk_s - gamma * states.tgd_s


def _ref_geometry(states, x, lam, t_gps_s, ion_a, ion_b):
    n = lam.size
    tau = np.linalg.norm(states.pos_ecef_m - x, axis=1) / C_MPS
    sat_pos = sagnac_rotate(states.pos_ecef_m, tau)
    sat_vel = sagnac_rotate(states.vel_ecef_mps, tau)
    el, az = elevation_azimuth(sat_pos, x)
    lat, lon, h = ecef_to_geodetic(x)
    el0 = np.maximum(np.nan_to_num(el, nan=0.0), 0.0)
    tropo = np.asarray(atmosphere.saastamoinen_m(lat, h, el0), float) * np.ones(n)
    if ion_a is not None and ion_b is not None:
        iono = np.asarray(atmosphere.klobuchar_l1_m(t_gps_s, lat, lon, az, el0, ion_a, ion_b), float)
    else:
        iono = np.zeros(n)
    iono = iono * (FREQ_L1 * lam / C_MPS) ** 2
    return sat_pos, sat_vel, el, az, iono, tropo


def _ref_screen_blunders(sat_pos, code_corr, systems, ok, x, clk_sys, thr_m, max_out=3):
    bad = np.zeros(len(ok), bool)
    for it in range(max_out):
        use = ok & ~bad & np.isfinite(code_corr)
        if use.sum() < 6:
            break
        if it == 0:
            x1, clk = x, clk_sys
        else:
            x1, clk = _ref_rough_position(np.where(use[:, None], sat_pos, np.nan), np.where(use, code_corr, np.nan),
                                          systems, x)
        if x1 is None:
            break
        tau = np.linalg.norm(sat_pos - x1, axis=1) / C_MPS
        rho = np.linalg.norm(sagnac_rotate(sat_pos, tau) - x1, axis=1)
        res = code_corr - rho - np.array([clk.get(s, np.nan) for s in systems])
        dev = np.where(use, np.abs(res - np.nanmedian(np.where(use, res, np.nan))), np.nan)
        if not np.isfinite(dev).any():
            break
        j = int(np.nanargmax(dev))
        if dev[j] <= max(thr_m, 10.0 * float(np.nanmedian(dev))):
            break
        bad[j] = True
    return bad


def _ref_attach_base(g, bep, base, nav, base_pos, blunder_m):
    idx = {s: i for i, s in enumerate(bep.sats)}
    bidx = {b: k for k, b in enumerate(base.bands)}
    n = g.n
    code, phase, cn0 = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    lli = np.zeros(n, np.int8)
    for r, (s, band) in enumerate(zip(g.sats, g.bands)):
        i, k = idx.get(s), bidx.get(band)
        if i is None or k is None:
            continue
        code[r] = bep.code_m[i, k]
        phase[r] = bep.phase_cyc[i, k]
        cn0[r] = bep.cn0_dbhz[i, k]
        lli[r] = bep.lli[i, k] | (LLI_SLIP if bep.flag == EPOCH_POWER_FAILURE else 0)
    have = np.isfinite(code)
    pos, clk = np.full((n, 3), np.nan), np.full(n, np.nan)
    iono, tropo = np.full(n, np.nan), np.full(n, np.nan)
    if np.any(have):
        sats_b = [s for s, h in zip(g.sats, have) if h]
        st, _ = ephemeris.transmit_states_from_code(nav, sats_b, bep.t_gps_s, code[have])
        ok = np.asarray(st.ok, bool)
        tau = np.linalg.norm(st.pos_ecef_m - base_pos, axis=1) / C_MPS
        p = sagnac_rotate(st.pos_ecef_m, tau)
        p[~ok] = np.nan
        pos[have] = p
        c = _ref_band_clock(st, g.systems[have], g.bands[have], g.wavelength_m[have])
        c[~ok] = np.nan
        clk[have] = c
        _, _, _, _, io, tr = _ref_geometry(st, base_pos, g.wavelength_m[have], bep.t_gps_s, nav.ion_alpha,
                                           nav.ion_beta)
        iono[have] = io
        tropo[have] = tr
        if blunder_m is not None and have.sum() >= 5:
            r = code + C_MPS * clk - np.linalg.norm(pos - base_pos, axis=1) - iono - tropo
            if np.isfinite(r).sum() >= 5:
                dev = np.abs(r - np.nanmedian(r))
                bad = np.isfinite(dev) & (dev > max(blunder_m, 10.0 * float(np.nanmedian(dev))))
                pos[bad] = np.nan
                clk[bad] = np.nan
    g.base_t_gps_s, g.base_age_s = bep.t_gps_s, g.t_gps_s - bep.t_gps_s
    g.base_code_m, g.base_phase_cyc, g.base_cn0_dbhz, g.base_lli = code, phase, cn0, lli
    g.base_sat_pos_ecef_m, g.base_sat_clk_s, g.base_pos_ecef_m = pos, clk, base_pos
    g.base_iono_m, g.base_tropo_m = iono, tropo


def _ref_build_epochs(rover, nav, base, base_pos, params):
    from fgo_nav.gnss.clock_jump import repair_clock_jumps

    glo = dict(nav.glonass_freq_num)
    rover, _ = repair_clock_jumps(rover, glo)
    if base is not None:
        base, _ = repair_clock_jumps(base, glo)
        base_pos = np.asarray(base.header.approx_pos_ecef_m if base_pos is None else base_pos, float)
    bands = rover.bands
    slots = dict(rover.header.glonass_slots)
    if base is not None:
        slots.update({k: v for k, v in base.header.glonass_slots.items() if k not in slots})
    base_times = base.times_gps_s if base is not None else np.zeros(0)
    x0 = params.approx_rover_pos_ecef_m
    if x0 is None and rover.header.approx_pos_ecef_m is not None:
        x0 = rover.header.approx_pos_ecef_m
    x_prev = None if x0 is None else np.asarray(x0, float)
    ion_a, ion_b = nav.ion_alpha, nav.ion_beta
    out = []
    for ep in rover.epochs:
        si, bi, lam, kk = pairing._channel_table(ep, bands, tuple(params.systems), nav, slots, rover.signals)
        if si.size == 0:
            continue
        sats = [ep.sats[i] for i in si]
        sys_arr = np.array([s[0] for s in sats])
        band_arr = np.array([bands[b] for b in bi])
        code = ep.code_m[si, bi]
        states, _ = ephemeris.transmit_states_from_code(nav, sats, ep.t_gps_s, code)
        ok = np.asarray(states.ok, bool) & np.all(np.isfinite(states.pos_ecef_m), axis=1)
        clk = _ref_band_clock(states, sys_arr, band_arr, lam)
        code_corr = np.where(ok, code + C_MPS * clk, np.nan)
        x, clk_sys = _ref_rough_position(np.where(ok[:, None], states.pos_ecef_m, np.nan), code_corr, sys_arr,
                                         x_prev)
        if x is not None and params.blunder_m is not None:
            bad = _ref_screen_blunders(states.pos_ecef_m, code_corr, sys_arr, ok, x, clk_sys, params.blunder_m)
            if bad.any():
                ok = ok & ~bad
                code_corr = np.where(ok, code_corr, np.nan)
                x, _ = _ref_rough_position(np.where(ok[:, None], states.pos_ecef_m, np.nan), code_corr, sys_arr, x)
        if x is None:
            x = x_prev
        if x is None:
            continue
        for _ in range(2):
            _, _, _, _, iono, tropo = _ref_geometry(states, x, lam, ep.t_gps_s, ion_a, ion_b)
            x2, _ = _ref_rough_position(np.where(ok[:, None], states.pos_ecef_m, np.nan), code_corr - iono - tropo,
                                        sys_arr, x)
            if x2 is None:
                break
            x = x2
        x_prev = x
        sat_pos, sat_vel, el, az, iono, tropo = _ref_geometry(states, x, lam, ep.t_gps_s, ion_a, ion_b)
        lli = np.asarray(ep.lli)[si, bi].astype(np.int8)
        if ep.flag == EPOCH_POWER_FAILURE:
            lli |= LLI_SLIP
        g = GnssEpoch(t_gps_s=ep.t_gps_s, sats=sats, systems=sys_arr, bands=band_arr, wavelength_m=lam,
                      glo_freq_num=kk, code_m=code, phase_cyc=ep.phase_cyc[si, bi], doppler_hz=ep.doppler_hz[si, bi],
                      cn0_dbhz=ep.cn0_dbhz[si, bi], lli=lli, sat_pos_ecef_m=sat_pos, sat_vel_ecef_mps=sat_vel,
                      sat_clk_s=clk, sat_clk_drift_sps=np.asarray(states.clk_drift_sps, float), el_rad=el,
                      az_rad=az, iono_m=iono, tropo_m=tropo, sat_ok=ok, flag=ep.flag)
        j = pairing._nearest_base(base_times, ep.t_gps_s, params.max_base_age_s) if base is not None else None
        if j is not None:
            _ref_attach_base(g, base.epochs[j], base, nav, base_pos, params.blunder_m)
        out.append(g)
    return out


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


# fields computed from the rover's rough position, and how close to the reference they must be [m, m/s, rad]
_ROUGH_GEOMETRY_TOL = {"sat_pos_ecef_m": 1e-6, "sat_vel_ecef_mps": 1e-9, "el_rad": 1e-9, "az_rad": 1e-9,
                       "iono_m": 1e-6, "tropo_m": 1e-6}


def _close(a, b, tol: float, angle: bool = False) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
        return False
    d = np.abs(a - b)
    if angle:   # azimuths: 0 and 2 pi are the same direction
        d = np.minimum(d, 2 * np.pi - d)
    return bool(np.all(d[~np.isnan(d)] <= tol))


def _assert_epochs_equal(new, ref):
    """Same epochs and fields; bit-identical except the rough-position geometry, within _ROUGH_GEOMETRY_TOL."""
    assert len(new) == len(ref)
    assert len(ref) > 0
    for g, r in zip(new, ref):
        assert set(vars(g)) == set(vars(r))
        diff = [k for k in vars(r) if k not in _ROUGH_GEOMETRY_TOL and not _same(getattr(g, k), getattr(r, k))]
        diff += [k for k, tol in _ROUGH_GEOMETRY_TOL.items()
                 if not _close(getattr(g, k), getattr(r, k), tol, angle=k == "az_rad")]
        assert not diff, f"t={r.t_gps_s}: {diff} differ"


@pytest.fixture(scope="module")
def faulty_campaign(tmp_path_factory):
    """120 s suburban campaign, all constellations, with an orbit blunder, a power failure, a 45-s base dropout and a
    rover gap."""
    from fgo_nav.io.rinex_nav import read_rinex_nav
    from fgo_nav.io.rinex_obs import read_rinex_obs
    from fgo_nav.sim.campaign import simulate_campaign

    d = tmp_path_factory.mktemp("load_speed_sim")
    files = simulate_campaign(d, scenario="suburban", seed=5, duration_s=120.0,
                              faults=["orbit-blunder", "power-failure:t=50", "base-dropout:t=55,duration=45",
                                      "gap:t=90,duration=8"])
    rover = read_rinex_obs(files.rover_obs)
    base = read_rinex_obs(files.base_obs)
    nav = read_rinex_nav([files.nav])
    return rover, base, nav


def test_pairing_equals_reference_on_faulty_campaign(faulty_campaign):
    rover, base, nav = faulty_campaign
    params = pairing.PairingParams(max_base_age_s=10.0)     # the middle of the base dropout stays unpaired
    new = pairing.build_epochs(rover, nav, base, None, params)
    ref = _ref_build_epochs(rover, nav, base, None, params)
    _assert_epochs_equal(new, ref)
    # the faults are really exercised: epochs with and without base measurements, a power-failure epoch,
    # excluded satellites
    n_base = [int(np.isfinite(g.base_code_m).sum()) if g.has_base else 0 for g in new]
    assert min(n_base) == 0 and max(n_base) > 4
    assert any(g.flag == EPOCH_POWER_FAILURE for g in new)
    assert sum(int((~g.sat_ok).sum()) for g in new) > 0


def test_pairing_equals_reference_without_base_or_ionosphere(faulty_campaign):
    rover, _, nav = faulty_campaign
    from dataclasses import replace

    nav0 = replace(nav, ion_alpha=None, ion_beta=None)
    params = pairing.PairingParams(systems=("G", "E"), blunder_m=None)
    _assert_epochs_equal(pairing.build_epochs(rover, nav0, None, None, params),
                             _ref_build_epochs(rover, nav0, None, None, params))


def test_pairing_equals_reference_on_real_data(ucr_dir):
    """UCR Riverside (GPS, GLONASS, Galileo, BeiDou; real receiver), its first 150 rover epochs."""
    from fgo_nav.io.rinex_nav import read_rinex_nav
    from fgo_nav.io.rinex_obs import read_rinex_obs

    rover = read_rinex_obs(ucr_dir / "COM3_200712.obs.gz")
    base = read_rinex_obs(ucr_dir / "rbst0711base.obs.gz")
    nav = read_rinex_nav([ucr_dir / "COM3_200712.nav.gz"])
    rover.epochs = rover.epochs[:150]
    t0, t1 = rover.epochs[0].t_gps_s - 60.0, rover.epochs[-1].t_gps_s + 60.0
    base.epochs = [e for e in base.epochs if t0 <= e.t_gps_s <= t1]
    params = pairing.PairingParams()
    new = pairing.build_epochs(rover, nav, base, None, params)
    _assert_epochs_equal(new, _ref_build_epochs(rover, nav, base, None, params))
    assert any(g.has_base for g in new)


def _starved(rover):
    """A copy of ``rover`` without a header position and with: no usable epoch at the start (3 satellites), a
    run of 3-satellite epochs in the middle, and two epochs whose codes cannot give a position (rough_position
    fails: the solution lands far inside the Earth)."""
    import copy
    from dataclasses import replace

    rv = copy.deepcopy(rover)
    rv.header = replace(rv.header, approx_pos_ecef_m=None)
    for k in list(range(4)) + list(range(30, 38)):
        rv.epochs[k].code_m[3:, :] = np.nan
    for k in (60, 61):
        c = rv.epochs[k].code_m
        c[np.isfinite(c)] = 1.0e3
    return rv


def test_pairing_equals_reference_without_first_fix_and_with_starved_or_failed_epochs(faulty_campaign, caplog):
    import logging

    rover, base, nav = faulty_campaign
    rv = _starved(rover)
    params = pairing.PairingParams(max_base_age_s=10.0)
    with caplog.at_level(logging.DEBUG, logger="fgo_nav.gnss.pairing"):
        new = pairing.build_epochs(rv, nav, base, None, params)
    ref = _ref_build_epochs(rv, nav, base, None, params)
    _assert_epochs_equal(new, ref)
    t_out = {g.t_gps_s for g in new}
    # no position before the first 4-satellite epoch: those epochs are dropped; later failures keep the
    # previous position (so the starved run's epochs are all there)
    assert all(rv.epochs[k].t_gps_s not in t_out for k in range(4))
    assert all(rv.epochs[k].t_gps_s in t_out for k in list(range(30, 38)) + [60, 61])
    # a starved run hands its start down one epoch per sweep: the sweeps really iterated
    sweeps = [int(r.getMessage().split(" in ")[1].split()[0]) for r in caplog.records
              if r.getMessage().startswith("rough positions of")]
    assert sweeps and sweeps[0] > 8


def test_pairing_equals_reference_starved_without_blunder_screen(faulty_campaign):
    rover, _, nav = faulty_campaign
    rv = _starved(rover)
    params = pairing.PairingParams(systems=("G", "R", "C"), blunder_m=None, approx_rover_pos_ecef_m=(1e3, 0.0, 0.0))
    _assert_epochs_equal(pairing.build_epochs(rv, nav, None, None, params),
                         _ref_build_epochs(rv, nav, None, None, params))


def test_pairing_errors_for_bad_input(faulty_campaign):
    from dataclasses import replace

    from fgo_nav.errors import DataMismatchError

    rover, base, nav = faulty_campaign
    with pytest.raises(DataMismatchError, match="no observed satellite has a valid ephemeris"):
        pairing.build_epochs(rover, nav, base, None, pairing.PairingParams(systems=("X",)))
    import copy

    rv = copy.deepcopy(rover)
    rv.header = replace(rv.header, approx_pos_ecef_m=None)
    for ep in rv.epochs:
        ep.code_m[3:, :] = np.nan
    with pytest.raises(DataMismatchError, match="no epoch could be positioned"):
        pairing.build_epochs(rv, nav, None, None, pairing.PairingParams())


def _random_epochs(rng, n_ep: int, m: int):
    """Padded (n_ep, m) rough-position problems: 1-3 of 4 systems, a few unusable rows and padding (so some
    epochs are under-determined), receivers on the Earth's surface, satellites down to about -3 deg, codes
    with clocks and 3-m noise."""
    sys_letters = np.array(["C", "E", "G", "R"])
    sat = np.full((n_ep, m, 3), np.nan)
    pr = np.full((n_ep, m), np.nan)
    sidx = np.zeros((n_ep, m), np.intp)
    rx = rng.normal(size=(n_ep, 3))
    rx *= (6.371e6 / np.linalg.norm(rx, axis=1))[:, None]
    for k in range(n_ep):
        n = int(rng.integers(3, m + 1))
        d = rng.normal(size=(4 * m, 3))
        d /= np.linalg.norm(d, axis=1)[:, None]
        p = d * 26.56e6
        up = rx[k] / np.linalg.norm(rx[k])
        p = p[(p - rx[k]) @ up > -0.05 * np.linalg.norm(p - rx[k], axis=1)][:n]
        n = len(p)
        s = rng.choice(rng.permutation(4)[:int(rng.integers(1, 4))], n)
        rho = np.linalg.norm(sagnac_rotate(p, np.linalg.norm(p - rx[k], axis=1) / C_MPS) - rx[k], axis=1)
        clk = np.array([1e3, -2e4, 50.0, 7e5])[s]
        sat[k, :n], pr[k, :n], sidx[k, :n] = p, rho + clk + rng.normal(0, 3.0, n), s
        pr[k, :n][rng.random(n) < 0.1] = np.nan
    return sat, pr, sidx, sys_letters, rx


def _dop(sat, pr, systems, x) -> float:
    """sqrt(trace((H^T H)^-1)) of the unweighted rough-position problem at x (position and clocks)."""
    good = np.isfinite(pr) & np.isfinite(sat).all(axis=1)
    e = sat[good] - x
    e /= np.linalg.norm(e, axis=1)[:, None]
    us = sorted(set(systems[good].tolist()))
    h = np.hstack([-e, (systems[good][:, None] == np.array(us)).astype(float)])
    return float(np.sqrt(np.trace(np.linalg.inv(h.T @ h))))


@pytest.mark.parametrize("start", ["none", "near", "far", "one-iteration"])
def test_rough_position_many_equals_rough_position(start):
    """The batched Gauss-Newton against rough_position, epoch by epoch: the same failures, the same solutions
    up to rounding (which the geometry amplifies: ~3e-9 m per unit of DOP, so 1e-6 m plus 1e-8 m x DOP)."""
    rng = np.random.default_rng({"none": 1, "near": 2, "far": 3, "one-iteration": 4}[start])
    n_ep, m = 300, 10
    sat, pr, sidx, letters, rx = _random_epochs(rng, n_ep, m)
    if start == "near":
        x0 = rx + rng.normal(0, 30.0, rx.shape)
    elif start == "far":
        x0 = rx + rng.normal(0, 3e5, rx.shape)
    else:
        x0 = np.zeros((n_ep, 3))
    n_iter = 1 if start == "one-iteration" else 8
    x, clk, solved, present = pairing._rough_position_many(sat, pr, sidx, 4, x0, n_iter=n_iter)
    n_solved = 0
    for k in range(n_ep):
        sys_k = letters[sidx[k]]
        xr, cr = pairing.rough_position(sat[k], pr[k], sys_k, None if start in ("none", "one-iteration") else x0[k],
                                        n_iter=n_iter)
        assert (xr is not None) == bool(solved[k]), k
        if xr is None:
            continue
        n_solved += 1
        tol = 1e-6 + 1e-8 * _dop(sat[k], pr[k], sys_k, xr)
        assert np.max(np.abs(x[k] - xr)) < tol, k
        assert sorted(cr) == sorted(letters[present[k]].tolist())
        for c, s in enumerate(letters):
            if s in cr:
                assert abs(clk[k, c] - cr[s]) < tol, k
    assert 0 < n_solved < n_ep      # both outcomes exercised


def test_solve_many_reports_singular_matrices():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 4, 4))
    a[2] = 0.0
    a[4, :, 1] = 0.0
    b = rng.normal(size=(5, 4))
    x, sing = pairing._solve_many(a, b)
    assert sing.tolist() == [False, False, True, False, True]
    for k in (0, 1, 3):
        assert np.allclose(a[k] @ x[k], b[k], rtol=0, atol=1e-12)
    x2, sing2 = pairing._solve_many(a[[0, 1, 3]], b[[0, 1, 3]])
    assert not sing2.any() and np.allclose(x2, x[[0, 1, 3]])


def test_rough_chain_equals_its_step_applied_epoch_after_epoch(faulty_campaign, monkeypatch):
    """The sweeps give what the chain step gives applied sequentially (each epoch from its predecessor), and
    so do sweeps in small chunks of epochs."""
    rover, _, nav = faulty_campaign
    rv = _starved(rover)
    cap = {}

    class Spy(pairing._Channels):
        def __init__(self, *a):
            super().__init__(*a)
            cap["ch"] = self

    orig = pairing._Channels
    pairing._Channels = Spy
    try:
        pairing.build_epochs(rv, nav, None, None, pairing.PairingParams())
    finally:
        pairing._Channels = orig
    ch = cap["ch"]
    x, positioned, ok, excluded = pairing._rough_chain(ch, None, 500.0)
    prev, prev_none = np.zeros(3), True
    for k in range(ch.n_ep):
        xs, ps, oks, exc = pairing._chain_step(ch, np.array([k]), prev[None], np.array([prev_none]), 500.0)
        assert bool(ps[0]) == bool(positioned[k])
        assert np.array_equal(oks[0], ok[k])
        assert exc == ({k: excluded[k]} if k in excluded else {})
        if ps[0]:
            assert np.max(np.abs(xs[0] - x[k])) < 1e-6
            prev, prev_none = xs[0], False
    assert not positioned[:4].any() and positioned[4:].all()
    assert excluded     # the orbit blunder went through the scalar screen
    monkeypatch.setattr(pairing, "_CHUNK_EPOCHS", 7)
    x7, positioned7, ok7, excluded7 = pairing._rough_chain(ch, None, 500.0)
    assert np.array_equal(positioned7, positioned) and np.array_equal(ok7, ok) and excluded7 == excluded
    assert np.max(np.abs(x7 - x)[positioned]) < 1e-6


def test_padded_nanmedian_equals_nanmedian():
    rng = np.random.default_rng(5)
    counts = rng.integers(1, 12, 400)
    group = np.repeat(np.arange(counts.size), counts)
    slot = np.arange(group.size) - np.repeat(np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    v = rng.normal(size=group.size) * 1e3
    v[rng.random(group.size) < 0.3] = np.nan
    med, n_fin = pairing._padded_nanmedian(v, group, slot, counts.size, int(counts.max()))
    for k in range(counts.size):
        want = pairing._nanmedian(v[group == k])
        assert (np.isnan(want) and np.isnan(med[k])) or med[k] == want
        assert n_fin[k] == np.isfinite(v[group == k]).sum()


# --------------------------------------------------------------------------------------------------
# scalar helpers
def test_geodetic_point_equals_geodesy_to_the_bit():
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(5000, 3))
    pts *= (rng.uniform(6.30e6, 6.45e6, 5000) / np.linalg.norm(pts, axis=1))[:, None]
    pts = np.vstack([pts, [[0.0, 0.0, 6.36e6], [0.0, 0.0, -6.36e6], [6.378e6, 0.0, 0.0], [1e-3, 0.0, 6.35e6]]])
    for p in pts:
        assert pairing._geodetic_point(*p.tolist()) == tuple(ecef_to_geodetic(p).tolist())


def test_nanmedian_and_row_norm_equal_numpy():
    rng = np.random.default_rng(3)
    for _ in range(2000):
        n = int(rng.integers(1, 30))
        a = rng.normal(size=n) * rng.choice([1.0, 1e3, 1e7])
        a[rng.random(n) < 0.3] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)      # all-NaN slices
            want = np.nanmedian(a)
        got = pairing._nanmedian(a)
        assert (np.isnan(want) and np.isnan(got)) or got == want
        b = rng.normal(size=(n, 3)) * 2e7
        assert np.array_equal(pairing._row_norm(b), np.linalg.norm(b, axis=1))


def test_initialiser_unchanged_by_memoised_threshold_and_geodetic(faulty_campaign, monkeypatch):
    from fgo_nav.estimators import spp

    rover, base, nav = faulty_campaign
    epochs = pairing.build_epochs(rover, nav, base, None, pairing.PairingParams())
    p = spp.SppParams(pfa_global=0.05)
    fast = [spp.solve_dgnss(epochs, p), spp.solve_standalone(epochs, p)]
    for pfa, dof in ((0.05, 3), (0.01, 11), (0.2, 1)):
        assert spp._chi2_threshold(pfa, dof) == stats.chi2.ppf(1.0 - pfa, dof)
    monkeypatch.setattr(spp, "_chi2_threshold", lambda pfa, dof: stats.chi2.ppf(1.0 - pfa, dof))
    monkeypatch.setattr(spp, "_geodetic", ecef_to_geodetic)
    slow = [spp.solve_dgnss(epochs, p), spp.solve_standalone(epochs, p)]
    for a, b in zip(fast, slow):
        for k in ("t_gps_s", "pos_ecef_m", "vel_enu_mps", "std_enu_m", "clock_m", "n_sats", "quality"):
            assert _same(getattr(a, k), getattr(b, k)), k
        assert a.stats == b.stats
    assert np.isfinite(fast[0].pos_ecef_m).all(axis=1).sum() > 100


# --------------------------------------------------------------------------------------------------
# readers: the one-call numeric parse against the per-line path
_REF_HEADER = "t_gps_s,x_ecef_m,y_ecef_m,z_ecef_m,vel_e_mps,vel_n_mps,vel_u_mps,roll_deg,pitch_deg,yaw_deg,note"


def _ref_csv(n: int, rng, note: str = "a") -> str:
    lines = [_REF_HEADER]
    for i in range(n):
        x = -3811175.58 + rng.normal() * 10
        lines.append(f"{1403251800 + 0.01 * i:.4f}, {x!r},3566434.55438,{3653329.96522 + i * 1e-3:.5f},"
                     f"{rng.normal():.6f},{rng.normal():.6f},0,{rng.normal():.3f},0.5,{rng.uniform(0, 360):.3f},{note}")
    return "\n".join(lines) + "\n"


def _read_ref_both(path, fmt=None, monkeypatch=None):
    fast = ref_mod.read_reference(path, fmt, t_ref_gps_s=1403251800.0)
    monkeypatch.setattr(ref_mod, "_numeric_columns", lambda *a, **k: None)
    slow = ref_mod.read_reference(path, fmt, t_ref_gps_s=1403251800.0)
    monkeypatch.undo()
    return fast, slow


@pytest.mark.parametrize("variant", ["plain", "comments", "text-column", "underscore", "whitespace", "gzip"])
def test_reference_fast_parse_equals_per_line(tmp_path, monkeypatch, variant):
    rng = np.random.default_rng(11)
    text = _ref_csv(400, rng)
    name = "truth.csv"
    if variant == "comments":
        lines = text.splitlines()
        lines.insert(5, "# a comment")
        lines.insert(9, "")
        lines.insert(20, "% rtklib-style comment")
        text = "\n".join(lines) + "\n"
    elif variant == "text-column":
        text = text.replace(",a\n", ",walk\n", 3)
    elif variant == "underscore":   # Python's float reads 1_0; np.loadtxt does not: the per-line path decides
        text = text.replace(",0.5,", ",0_5,", 1)
    elif variant == "whitespace":
        text = text.replace(", ", ",").replace(",", " ")
    path = tmp_path / name
    if variant == "gzip":
        path = tmp_path / "truth.csv.gz"
        path.write_bytes(gzip.compress(text.encode()))
    else:
        path.write_text(text)
    fast, slow = _read_ref_both(path, None, monkeypatch)
    for k in ("t_gps_s", "pos_ecef_m", "vel_enu_mps", "rpy_rad", "quality", "std_enu_m"):
        assert _same(getattr(fast, k), getattr(slow, k)), k
    assert fast.t_gps_s.size == 400
    assert fast.t_gps_s.flags.c_contiguous and fast.pos_ecef_m.flags.c_contiguous


@pytest.mark.parametrize("damage", [("3566434.55438", "3566434.5x438", 7), ("0.5,", "0.5,,", 12),
                                    ("0.5,", "", 30), ("3566434.55438", "nan", 44), ("3566434.55438", "1e400", 3)])
def test_reference_errors_name_the_same_line(tmp_path, monkeypatch, damage):
    old, new, row = damage
    lines = _ref_csv(60, np.random.default_rng(2)).splitlines()
    lines[row] = lines[row].replace(old, new, 1)
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputFileError) as fast:
        ref_mod.read_reference(path, ReferenceFormat())
    monkeypatch.setattr(ref_mod, "_numeric_columns", lambda *a, **k: None)
    with pytest.raises(InputFileError) as slow:
        ref_mod.read_reference(path, ReferenceFormat())
    assert str(fast.value) == str(slow.value)
    assert f"line {row + 1}" in str(fast.value) or f":{row + 1}" in str(fast.value)


def _imu_csv(n: int) -> str:
    rng = np.random.default_rng(4)
    rows = ["t_gps_s,ax_mps2,ay_mps2,az_mps2,gx_radps,gy_radps,gz_radps"]
    for i in range(n):
        v = rng.normal(size=6)
        rows.append(f"{1403251800 + 0.01 * i:.3f}," + ",".join(repr(float(x)) for x in v))
    return "\n".join(rows) + "\n"


@pytest.mark.parametrize("variant", ["plain", "comments", "underscore", "pieces"])
def test_imu_fast_parse_equals_per_line(tmp_path, monkeypatch, variant):
    text = _imu_csv(3000)
    if variant == "comments":
        lines = text.splitlines()
        lines.insert(100, "# pause")
        lines.insert(200, "   ")
        text = "\n".join(lines) + "\n"
    elif variant == "underscore":
        text = text.replace("1403251800.050,", "1_403_251_800.050,", 1)
    if variant == "pieces":   # several text pieces, so the fast path runs on each
        monkeypatch.setattr(imu_mod, "_CHUNK_CHARS", 20_000)
    path = tmp_path / "imu.csv"
    path.write_text(text)
    fast = imu_mod.read_imu(path)
    monkeypatch.setattr(imu_mod, "_loadtxt_rows", lambda *a, **k: None)
    slow = imu_mod.read_imu(path)
    for k in ("t_gps_s", "accel_mps2", "gyro_radps"):
        assert np.array_equal(getattr(fast, k), getattr(slow, k)), k
    assert fast.t_gps_s.size == 3000


@pytest.mark.parametrize("damage", [(",", ",,", 500), ("e", "x", 1200), (",", ";", 2999)])
def test_imu_errors_name_the_same_line(tmp_path, monkeypatch, damage):
    old, new, row = damage
    lines = _imu_csv(3000).splitlines()
    lines[row] = lines[row].replace(old, new, 1) if old in lines[row] else lines[row] + new
    path = tmp_path / "imu.csv"
    path.write_text("\n".join(lines) + "\n")
    monkeypatch.setattr(imu_mod, "_CHUNK_CHARS", 30_000)
    with pytest.raises(InputFileError) as fast:
        imu_mod.read_imu(path)
    monkeypatch.setattr(imu_mod, "_loadtxt_rows", lambda *a, **k: None)
    with pytest.raises(InputFileError) as slow:
        imu_mod.read_imu(path)
    assert str(fast.value) == str(slow.value)
