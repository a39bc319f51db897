"""Rover-base pairing and satellite geometry: ``ObsData`` + ``NavData`` -> a list of :class:`GnssEpoch`.

For every rover epoch this module
1. forms the channels (satellite, band) that have a rover pseudorange,
2. computes satellite states at the signal transmit time from the code (RTKLIB's method: the tagged reception time
   and the pseudorange share the receiver clock error, so ``t_tx = t_rx - P/c - dt_sat`` is exact up to noise),
3. finds a rough receiver position (a few Gauss-Newton iterations) and rotates the satellite positions into the ECEF
   frame of the reception time with the geometric travel time,
4. models elevation/azimuth, Klobuchar ionosphere (scaled to the band) and Saastamoinen troposphere,
5. pairs the nearest base epoch within ``max_base_age_s`` and computes the base's satellite states likewise.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import DataMismatchError
from ..records import (
    EPOCH_POWER_FAILURE,
    LLI_SLIP,
    GnssEpoch,
    NavData,
    ObsData,
    ObsEpoch,
)
from . import atmosphere, ephemeris
from .constants import C_MPS, FREQ_L1, carrier_frequency_hz
from .geodesy import ecef_to_geodetic, elevation_azimuth, sagnac_rotate

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PairingParams:
    """Args:
        systems: constellations kept.
        max_base_age_s: largest |rover time - base time| accepted for a pair.
        approx_rover_pos_ecef_m: starting point of the rough position (else the header's, else Earth's centre).
        repair_clock_jumps: detect millisecond receiver-clock jumps of rover and base and remove them from tags,
            code and phase (:mod:`fgo_nav.gnss.clock_jump`).
        blunder_m: a satellite whose code residual from the rough position exceeds this (and 10 times the
            median residual) is marked unusable at that epoch (a broken orbit or clock in the broadcast
            ephemeris, which no weighting handles) [m]; None disables the check.
    """

    systems: tuple[str, ...] = ("G", "E", "C", "R", "J")
    max_base_age_s: float = 30.0
    approx_rover_pos_ecef_m: tuple[float, float, float] | None = None
    repair_clock_jumps: bool = True
    blunder_m: float | None = 500.0


def _glo_freq_num(sat: str, nav: NavData, slots: dict[str, int]) -> int | None:
    if sat in nav.glonass_freq_num:
        return nav.glonass_freq_num[sat]
    return slots.get(sat)


def _channel_table(ep: ObsEpoch, bands: tuple[str, ...], systems: tuple[str, ...], nav: NavData, slots, signals):
    """Rows (sat index, band index) with a finite code, plus system letters, wavelengths and GLONASS k."""
    rows_sat, rows_band, lam, kk = [], [], [], []
    for i, sat in enumerate(ep.sats):
        sys_ = sat[0]
        if sys_ not in systems:
            continue
        k = 0
        if sys_ == "R":
            kn = _glo_freq_num(sat, nav, slots)
            if kn is None:
                continue  # no frequency number: no wavelength
            k = kn
        for b, band in enumerate(bands):
            if not np.isfinite(ep.code_m[i, b]):
                continue
            try:
                f = carrier_frequency_hz(sys_, band, k, signals.get((sys_, band)))
            except (ValueError, KeyError):
                continue
            rows_sat.append(i)
            rows_band.append(b)
            lam.append(C_MPS / f)
            kk.append(k)
    return (np.array(rows_sat, int), np.array(rows_band, int), np.array(lam, float), np.array(kk, int))


def _band_clock(states: ephemeris.SatStates, systems: np.ndarray, bands: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Satellite clock for the single-frequency user of each band: TGD scaled by (f_L1/f)^2 (GPS/QZSS convention)."""
    f = C_MPS / lam
    gamma = np.where(np.isin(systems, ["G", "J"]), (FREQ_L1 / f) ** 2, 1.0)
    return states.clk_s - gamma * states.tgd_s


def rough_position(sat_pos_ecef_m, code_corr_m, systems, x0=None, n_iter: int = 8):
    """Unweighted Gauss-Newton position + per-system clocks with Sagnac, for geometry only (~10 m).

    Returns:
        (position (3,), clock per system dict [m]) or (None, {}) when under-determined or diverged.
    """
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


def _geometry(states, x, lam, t_gps_s, ion_a, ion_b):
    """Rotated satellite states, elevation/azimuth, band-scaled ionosphere and troposphere seen from x."""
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


def _nearest_base(base_times: np.ndarray, t: float, max_age_s: float) -> int | None:
    if base_times.size == 0:
        return None
    j = int(np.searchsorted(base_times, t))
    cands = [c for c in (j - 1, j) if 0 <= c < base_times.size]
    best = min(cands, key=lambda c: abs(base_times[c] - t))
    return best if abs(base_times[best] - t) <= max_age_s + 1e-9 else None


def build_epochs(rover: ObsData, nav: NavData, base: ObsData | None = None, base_pos_ecef_m=None,
                 params: PairingParams = PairingParams()) -> list[GnssEpoch]:
    """Pair rover and base epochs and annotate them with satellite geometry (see the module docstring).

    Raises:
        DataMismatchError: no navigation data for any observed satellite, or rover and base without common time.
    """
    if params.repair_clock_jumps:
        from .clock_jump import repair_clock_jumps

        glo = dict(nav.glonass_freq_num)
        rover, _ = repair_clock_jumps(rover, glo)
        if base is not None:
            base, _ = repair_clock_jumps(base, glo)
    bands = rover.bands
    slots = dict(rover.header.glonass_slots)
    systems = tuple(s for s in params.systems)
    base_times = base.times_gps_s if base is not None else np.zeros(0)
    if base is not None:
        if base_pos_ecef_m is None:
            if base.header.approx_pos_ecef_m is None:
                raise DataMismatchError(f"{base.header.path}: no base position (set [inputs] base_position_ecef_m)")
            base_pos_ecef_m = base.header.approx_pos_ecef_m
        base_pos_ecef_m = np.asarray(base_pos_ecef_m, float)
        rt = rover.times_gps_s
        if rt.size and base_times.size and (base_times[-1] < rt[0] - params.max_base_age_s
                                            or base_times[0] > rt[-1] + params.max_base_age_s):
            raise DataMismatchError(
                f"rover {rover.header.path} and base {base.header.path} have no common time: rover "
                f"{rt[0]:.1f}-{rt[-1]:.1f} s, base {base_times[0]:.1f}-{base_times[-1]:.1f} s (GPST)")
        slots.update({k: v for k, v in base.header.glonass_slots.items() if k not in slots})
    x0 = params.approx_rover_pos_ecef_m
    if x0 is None and rover.header.approx_pos_ecef_m is not None:
        x0 = rover.header.approx_pos_ecef_m
    x_prev = None if x0 is None else np.asarray(x0, float)
    ion_a, ion_b = nav.ion_alpha, nav.ion_beta
    out: list[GnssEpoch] = []
    n_no_eph = 0
    n_ok = 0
    n_blunders = 0
    for ep in rover.epochs:
        si, bi, lam, kk = _channel_table(ep, bands, systems, nav, slots, rover.signals)
        n = si.size
        if n == 0:
            continue
        sats = [ep.sats[i] for i in si]
        sys_arr = np.array([s[0] for s in sats])
        band_arr = np.array([bands[b] for b in bi])
        code = ep.code_m[si, bi]
        states, _t_tx = ephemeris.transmit_states_from_code(nav, sats, ep.t_gps_s, code)
        ok = np.asarray(states.ok, bool) & np.all(np.isfinite(states.pos_ecef_m), axis=1)
        n_no_eph += int(np.sum(~ok))
        n_ok += int(np.sum(ok))
        clk = _band_clock(states, sys_arr, band_arr, lam)
        code_corr = np.where(ok, code + C_MPS * clk, np.nan)
        x, clk_sys = rough_position(np.where(ok[:, None], states.pos_ecef_m, np.nan), code_corr, sys_arr,
                                    x_prev if x_prev is not None else None)
        if x is not None and params.blunder_m is not None:
            bad = _screen_blunders(states.pos_ecef_m, code_corr, sys_arr, ok, x, clk_sys, params.blunder_m)
            if bad.any():
                log.info("t=%.1f: %s excluded (code residual beyond %.0f m: broken broadcast orbit or clock?)",
                         ep.t_gps_s, ", ".join(sats[j] for j in np.flatnonzero(bad)), params.blunder_m)
                n_blunders += int(bad.sum())
                ok = ok & ~bad
                code_corr = np.where(ok, code_corr, np.nan)
                x, _ = rough_position(np.where(ok[:, None], states.pos_ecef_m, np.nan), code_corr, sys_arr, x)
        if x is None:
            x = x_prev
        if x is None:
            continue  # no position yet: cannot form geometry
        # second pass with the modelled atmosphere: the models depend on the height (~0.3 mm of zenith
        # troposphere per metre), so the geometry point must be good to ~1 m, not only ~10 m
        for _ in range(2):
            sat_pos, sat_vel, el, az, iono, tropo = _geometry(states, x, lam, ep.t_gps_s, ion_a, ion_b)
            x2, _ = rough_position(np.where(ok[:, None], states.pos_ecef_m, np.nan), code_corr - iono - tropo,
                                   sys_arr, x)
            if x2 is None:
                break
            x = x2
        x_prev = x
        sat_pos, sat_vel, el, az, iono, tropo = _geometry(states, x, lam, ep.t_gps_s, ion_a, ion_b)
        g = GnssEpoch(
            t_gps_s=ep.t_gps_s, sats=sats, systems=sys_arr, bands=band_arr, wavelength_m=lam, glo_freq_num=kk,
            code_m=code, phase_cyc=ep.phase_cyc[si, bi], doppler_hz=ep.doppler_hz[si, bi],
            cn0_dbhz=ep.cn0_dbhz[si, bi], lli=_epoch_lli(ep, si, bi),
            sat_pos_ecef_m=sat_pos, sat_vel_ecef_mps=sat_vel, sat_clk_s=clk,
            sat_clk_drift_sps=np.asarray(states.clk_drift_sps, float), el_rad=el, az_rad=az,
            iono_m=iono, tropo_m=tropo, sat_ok=ok, flag=ep.flag)
        j = _nearest_base(base_times, ep.t_gps_s, params.max_base_age_s) if base is not None else None
        if j is not None:
            _attach_base(g, base.epochs[j], base, nav, base_pos_ecef_m, params.blunder_m)
        out.append(g)
    if n_ok == 0:
        paths = ", ".join(nav.paths) or "the navigation files"
        raise DataMismatchError(
            f"{rover.header.path}: no observed satellite has a valid ephemeris in {paths} (wrong day or "
            f"constellation?); check [inputs] nav")
    if not out:
        raise DataMismatchError(
            f"{rover.header.path}: no epoch could be positioned (no navigation data for its satellites "
            f"or fewer than 4 satellites); check [inputs] nav covers {rover.header.path}")
    if n_no_eph:
        log.info("%d satellite-epochs without a valid ephemeris were marked unusable", n_no_eph)
    if n_blunders:
        log.warning("%s: %d satellite-epoch(s) excluded for a code residual beyond %.0f m (broadcast ephemeris "
                    "blunder?)", rover.header.path, n_blunders, params.blunder_m)
    return out


def _screen_blunders(sat_pos, code_corr, systems, ok, x, clk_sys: dict, thr_m: float, max_out: int = 3) -> np.ndarray:
    """Satellites whose code disagrees with all the others by more than ``thr_m`` (and 10 times the median
    deviation): one at a time, worst first, re-solving the rough position without it. The first test uses the
    rough position already solved with all satellites (``x``, ``clk_sys``), so a clean epoch costs one residual
    evaluation."""
    bad = np.zeros(len(ok), bool)
    for it in range(max_out):
        use = ok & ~bad & np.isfinite(code_corr)
        if use.sum() < 6:
            break
        if it == 0:
            x1, clk = x, clk_sys
        else:
            x1, clk = rough_position(np.where(use[:, None], sat_pos, np.nan), np.where(use, code_corr, np.nan),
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


def _epoch_lli(ep: ObsEpoch, si, bi) -> np.ndarray:
    """LLI of the channels; a power-failure epoch (flag 1) breaks every phase (RINEX: slips are possible on
    all satellites since the previous epoch)."""
    lli = np.asarray(ep.lli)[si, bi].astype(np.int8)
    if ep.flag == EPOCH_POWER_FAILURE:
        lli |= LLI_SLIP
    return lli


def _attach_base(g: GnssEpoch, bep: ObsEpoch, base: ObsData, nav: NavData, base_pos: np.ndarray,
                 blunder_m: float | None = None) -> None:
    idx = {s: i for i, s in enumerate(bep.sats)}
    bidx = {b: k for k, b in enumerate(base.bands)}
    n = g.n
    code = np.full(n, np.nan)
    phase = np.full(n, np.nan)
    cn0 = np.full(n, np.nan)
    lli = np.zeros(n, np.int8)
    for r, (s, band) in enumerate(zip(g.sats, g.bands)):
        i = idx.get(s)
        k = bidx.get(band)
        if i is None or k is None:
            continue
        code[r] = bep.code_m[i, k]
        phase[r] = bep.phase_cyc[i, k]
        cn0[r] = bep.cn0_dbhz[i, k]
        lli[r] = bep.lli[i, k] | (LLI_SLIP if bep.flag == EPOCH_POWER_FAILURE else 0)
    have = np.isfinite(code)
    pos = np.full((n, 3), np.nan)
    clk = np.full(n, np.nan)
    iono = np.full(n, np.nan)
    tropo = np.full(n, np.nan)
    if np.any(have):
        sats_b = [s for s, h in zip(g.sats, have) if h]
        st, _ = ephemeris.transmit_states_from_code(nav, sats_b, bep.t_gps_s, code[have])
        ok = np.asarray(st.ok, bool)
        tau = np.linalg.norm(st.pos_ecef_m - base_pos, axis=1) / C_MPS
        p = sagnac_rotate(st.pos_ecef_m, tau)
        p[~ok] = np.nan
        pos[have] = p
        c = _band_clock(st, g.systems[have], g.bands[have], g.wavelength_m[have])
        c[~ok] = np.nan
        clk[have] = c
        _, _, _, _, io, tr = _geometry(st, base_pos, g.wavelength_m[have], bep.t_gps_s, nav.ion_alpha, nav.ion_beta)
        iono[have] = io
        tropo[have] = tr
        if blunder_m is not None and have.sum() >= 5:
            # the base position is known: a code far from the common clock is a broken broadcast orbit/clock
            r = code + C_MPS * clk - np.linalg.norm(pos - base_pos, axis=1) - iono - tropo
            if np.isfinite(r).sum() >= 5:
                dev = np.abs(r - np.nanmedian(r))
                bad = np.isfinite(dev) & (dev > max(blunder_m, 10.0 * float(np.nanmedian(dev))))
                pos[bad] = np.nan
                clk[bad] = np.nan
    g.base_t_gps_s = bep.t_gps_s
    g.base_age_s = g.t_gps_s - bep.t_gps_s
    g.base_code_m = code
    g.base_phase_cyc = phase
    g.base_cn0_dbhz = cn0
    g.base_lli = lli
    g.base_sat_pos_ecef_m = pos
    g.base_sat_clk_s = clk
    g.base_pos_ecef_m = base_pos
    g.base_iono_m = iono
    g.base_tropo_m = tropo
