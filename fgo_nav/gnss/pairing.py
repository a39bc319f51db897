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
import math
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
from .constants import C_MPS, FREQ_L1, WGS84_A_M, WGS84_E2, carrier_frequency_hz
from .geodesy import ecef_to_enu_rotation, ecef_to_geodetic, sagnac_rotate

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


def _channel_table(ep: ObsEpoch, bands: tuple[str, ...], systems: tuple[str, ...], nav: NavData, slots, signals,
                   lam_cache: dict | None = None):
    """Rows (sat index, band index) with a finite code, plus system letters, wavelengths and GLONASS k.

    ``lam_cache``: (system, band, k) -> wavelength (None: no carrier), shared over the epochs by the caller.
    """
    rows_sat, rows_band, lam, kk = [], [], [], []
    cache = {} if lam_cache is None else lam_cache
    finite = np.isfinite(ep.code_m).tolist()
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
        fin = finite[i]
        for b, band in enumerate(bands):
            if not fin[b]:
                continue
            key = (sys_, band, k)
            if key not in cache:
                try:
                    cache[key] = C_MPS / carrier_frequency_hz(sys_, band, k, signals.get((sys_, band)))
                except (ValueError, KeyError):
                    cache[key] = None
            wl = cache[key]
            if wl is None:
                continue
            rows_sat.append(i)
            rows_band.append(b)
            lam.append(wl)
            kk.append(k)
    return (np.array(rows_sat, int), np.array(rows_band, int), np.array(lam, float), np.array(kk, int))


_FIVE_DEG_RAD = np.radians(5.0)


def _row_norm(a: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(a, axis=1)`` without its argument handling (numpy computes exactly this)."""
    return np.sqrt(np.add.reduce(a * a, axis=1))


def _nanmedian(a: np.ndarray) -> float:
    """``np.nanmedian`` of a 1-D array, the same value (median of the finite part: the middle element or the
    mean of the two middle ones), without its ~40 us of overhead; NaN (no warning) when all are NaN."""
    v = np.sort(a[~np.isnan(a)])
    m = v.size
    if m == 0:
        return np.nan
    k = m // 2
    return v[k] if m % 2 else np.mean(v[k - 1:k + 1])


def _band_clock(states: ephemeris.SatStates, systems: np.ndarray, bands: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Satellite clock for the single-frequency user of each band: TGD scaled by (f_L1/f)^2 (GPS/QZSS convention)."""
    f = C_MPS / lam
    gamma = np.where((systems == "G") | (systems == "J"), (FREQ_L1 / f) ** 2, 1.0)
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
    sys_list = systems.tolist()
    usys = sorted(set(sys_list))
    if len(pr) < 3 + len(usys):
        return None, {}
    x = np.zeros(3) if x0 is None else np.array(x0, float)
    clk = np.zeros(len(usys))
    sidx = np.array([usys.index(s) for s in sys_list])
    n = len(pr)
    h_clk = np.zeros((n, 3 + len(usys)))       # the clock columns do not change over the iterations
    h_clk[np.arange(n), 3 + sidx] = 1.0
    ones = np.ones(n)
    for it in range(n_iter):
        tau = _row_norm(sat - x) / C_MPS
        srot = sagnac_rotate(sat, tau)
        d = srot - x
        rho = _row_norm(d)
        e = d / rho[:, None]
        res = pr - (rho + clk[sidx])
        if it >= 2 and np.linalg.norm(x) > 6.0e6:
            el, _ = _elevation_azimuth(srot, _Site(x))
            w = np.where(el > _FIVE_DEG_RAD, 1.0, 1e-3)
        else:
            w = ones
        h = h_clk.copy()
        h[:, :3] = -e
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


_SIN, _COS, _ATAN2, _HYPOT = np.sin, np.cos, np.arctan2, np.hypot


def _geodetic_point(x: float, y: float, z: float) -> tuple[float, float, float]:
    """:func:`fgo_nav.gnss.geodesy.ecef_to_geodetic` of one point, ~8x faster and equal to the last bit: the
    same operations in the same order, the transcendental ones by the same numpy ufuncs (on floats rather than
    0-d arrays), the rest IEEE arithmetic, which is correctly rounded either way (pairing calls it ~10 times an
    epoch, on the rough positions)."""
    r_xy = float(_HYPOT(x, y))
    lon = float(_ATAN2(y, x))
    lat = float(_ATAN2(z, r_xy * (1.0 - WGS84_E2)))
    h = 0.0
    for _ in range(6):
        sl = float(_SIN(lat))
        n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sl * sl)
        cl = float(_COS(lat))
        h = r_xy / max(cl, 1e-12) - n if abs(cl) > 1e-9 else abs(z) - n * (1 - WGS84_E2)
        lat = float(_ATAN2(z, r_xy * (1.0 - WGS84_E2 * n / (n + h))))
    return lat, lon, h


class _Site:
    """A receiver position with its geodetic coordinates and ENU rotation, computed once (the base's serve
    every epoch)."""

    __slots__ = ("enu_R_ecef", "h", "lat", "lon", "x")

    def __init__(self, x):
        self.x = np.asarray(x, float)
        if self.x.shape == (3,) and np.isfinite(self.x).all():
            self.lat, self.lon, self.h = (np.float64(v) for v in _geodetic_point(*self.x.tolist()))
        else:
            self.lat, self.lon, self.h = ecef_to_geodetic(self.x)
        self.enu_R_ecef = ecef_to_enu_rotation(self.lat, self.lon)


def _elevation_azimuth(sat_pos, site: _Site):
    """:func:`fgo_nav.gnss.geodesy.elevation_azimuth` with the site's rotation already made (the same
    operations, so the same values to the last bit)."""
    enu = (np.asarray(sat_pos, float) - site.x) @ site.enu_R_ecef.T
    horiz = np.hypot(enu[..., 0], enu[..., 1])
    el = np.arctan2(enu[..., 2], horiz)
    az = np.mod(np.arctan2(enu[..., 0], enu[..., 1]), 2 * np.pi)
    return el, az


def _geometry(states, x, lam, t_gps_s, ion_a, ion_b, with_velocity: bool = True):
    """Rotated satellite states, elevation/azimuth, band-scaled ionosphere and troposphere seen from x (a
    position (3,) or a :class:`_Site`); ``with_velocity`` False leaves the velocities None."""
    site = x if isinstance(x, _Site) else _Site(x)
    x = site.x
    n = lam.size
    tau = _row_norm(states.pos_ecef_m - x) / C_MPS
    sat_pos = sagnac_rotate(states.pos_ecef_m, tau)
    sat_vel = sagnac_rotate(states.vel_ecef_mps, tau) if with_velocity else None
    el, az = _elevation_azimuth(sat_pos, site)
    lat, lon, h = site.lat, site.lon, site.h
    el0 = np.maximum(np.where(np.isnan(el), 0.0, el), 0.0)    # nan_to_num's value: el is never infinite
    tropo = np.asarray(atmosphere.saastamoinen_m(lat, h, el0), float) * np.ones(n)
    if ion_a is not None and ion_b is not None:
        iono = np.asarray(atmosphere.klobuchar_l1_m(t_gps_s, lat, lon, az, el0, ion_a, ion_b), float)
    else:
        iono = np.zeros(n)
    iono = iono * (FREQ_L1 * lam / C_MPS) ** 2
    return sat_pos, sat_vel, el, az, iono, tropo


def _geometry_many(pos, x_rows, sites, counts, lam, t_rows, ion_a, ion_b, vel=None):
    """:func:`_geometry` of many epochs at once: satellite states ``pos``/``vel`` (N, 3) of consecutive epochs
    with ``counts`` rows each, seen from ``sites`` (one :class:`_Site` per epoch; ``x_rows`` their positions
    repeated per row), wavelengths and epoch times per row. Elementwise numpy operations give the same value
    whatever the array length, so these are :func:`_geometry`'s values to the last bit; what is not elementwise
    is kept per epoch: the 3x3 rotation (a BLAS product) and the troposphere (a power of a scalar height,
    which numpy evaluates differently for scalars and arrays)."""
    tau = _row_norm(pos - x_rows) / C_MPS
    sat_pos = sagnac_rotate(pos, tau)
    sat_vel = sagnac_rotate(vel, tau) if vel is not None else None
    enu = np.empty_like(sat_pos)
    bounds = np.concatenate([[0], np.cumsum(counts)]).tolist()
    for k, site in enumerate(sites):
        a, b = bounds[k], bounds[k + 1]
        enu[a:b] = (sat_pos[a:b] - site.x) @ site.enu_R_ecef.T
    horiz = np.hypot(enu[..., 0], enu[..., 1])
    el = np.arctan2(enu[..., 2], horiz)
    az = np.mod(np.arctan2(enu[..., 0], enu[..., 1]), 2 * np.pi)
    el0 = np.maximum(np.where(np.isnan(el), 0.0, el), 0.0)
    tropo = np.empty_like(el)
    for k, site in enumerate(sites):
        a, b = bounds[k], bounds[k + 1]
        tropo[a:b] = np.asarray(atmosphere.saastamoinen_m(site.lat, site.h, el0[a:b]), float) * np.ones(b - a)
    if ion_a is not None and ion_b is not None:
        lat_rows = np.repeat(np.array([s.lat for s in sites], float), counts)
        lon_rows = np.repeat(np.array([s.lon for s in sites], float), counts)
        iono = np.asarray(atmosphere.klobuchar_l1_m(t_rows, lat_rows, lon_rows, az, el0, ion_a, ion_b), float)
    else:
        iono = np.zeros(el.size)
    iono = iono * (FREQ_L1 * lam / C_MPS) ** 2
    return sat_pos, sat_vel, el, az, iono, tropo, bounds


def _rover_epochs(pending: list[tuple], ion_a, ion_b) -> list[GnssEpoch]:
    """GnssEpochs of the positioned rover epochs (``pending`` rows of :func:`build_epochs`'s first pass)."""
    if not pending:
        return []
    counts = np.array([p[3].size for p in pending], int)
    sites = [p[12] for p in pending]
    pos = np.concatenate([p[9].pos_ecef_m for p in pending])
    vel = np.concatenate([p[9].vel_ecef_mps for p in pending])
    x_rows = np.repeat(np.stack([s.x for s in sites]), counts, axis=0)
    lam_all = np.concatenate([p[3] for p in pending])
    t_rows = np.repeat(np.array([p[0].t_gps_s for p in pending], float), counts)
    sat_pos, sat_vel, el, az, iono, tropo, bounds = _geometry_many(pos, x_rows, sites, counts, lam_all, t_rows,
                                                                   ion_a, ion_b, vel=vel)
    out = []
    for k, (ep, si, bi, lam, kk, sats, sys_arr, band_arr, code, states, ok, clk, _site) in enumerate(pending):
        a, b = bounds[k], bounds[k + 1]
        out.append(GnssEpoch(
            t_gps_s=ep.t_gps_s, sats=sats, systems=sys_arr, bands=band_arr, wavelength_m=lam, glo_freq_num=kk,
            code_m=code, phase_cyc=ep.phase_cyc[si, bi], doppler_hz=ep.doppler_hz[si, bi],
            cn0_dbhz=ep.cn0_dbhz[si, bi], lli=_epoch_lli(ep, si, bi),
            sat_pos_ecef_m=sat_pos[a:b].copy(), sat_vel_ecef_mps=sat_vel[a:b].copy(), sat_clk_s=clk,
            sat_clk_drift_sps=np.asarray(states.clk_drift_sps, float), el_rad=el[a:b].copy(),
            az_rad=az[a:b].copy(), iono_m=iono[a:b].copy(), tropo_m=tropo[a:b].copy(), sat_ok=ok, flag=ep.flag))
    return out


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
    base_site = _Site(base_pos_ecef_m) if base is not None else None
    base_bands = {b: k for k, b in enumerate(base.bands)} if base is not None else {}
    x0 = params.approx_rover_pos_ecef_m
    if x0 is None and rover.header.approx_pos_ecef_m is not None:
        x0 = rover.header.approx_pos_ecef_m
    x_prev = None if x0 is None else np.asarray(x0, float)
    ion_a, ion_b = nav.ion_alpha, nav.ion_beta
    # Two passes: the rough positions, a sequential chain (each epoch starts from the previous one), then the
    # geometry of all epochs at once, with the same operations per element, so the same values to the last bit.
    pending: list[tuple] = []
    lam_cache: dict = {}
    n_no_eph = 0
    n_ok = 0
    n_blunders = 0
    tables = []
    for ep in rover.epochs:
        si, bi, lam, kk = _channel_table(ep, bands, systems, nav, slots, rover.signals, lam_cache)
        if si.size:
            tables.append((ep, si, bi, lam, kk, [ep.sats[i] for i in si], ep.code_m[si, bi]))
    # the satellite states do not depend on the rough positions: all epochs at once (the same values)
    all_states = ephemeris.transmit_states_from_code_many(nav, [tb[5] for tb in tables],
                                                          [tb[0].t_gps_s for tb in tables], [tb[6] for tb in tables])
    for (ep, si, bi, lam, kk, sats, code), (states, _t_tx) in zip(tables, all_states):
        sys_arr = np.array([s[0] for s in sats])
        band_arr = np.array([bands[b] for b in bi])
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
            _, _, _, _, iono, tropo = _geometry(states, x, lam, ep.t_gps_s, ion_a, ion_b, with_velocity=False)
            x2, _ = rough_position(np.where(ok[:, None], states.pos_ecef_m, np.nan), code_corr - iono - tropo,
                                   sys_arr, x)
            if x2 is None:
                break
            x = x2
        x_prev = x
        pending.append((ep, si, bi, lam, kk, sats, sys_arr, band_arr, code, states, ok, clk, _Site(x)))
    if n_ok == 0:
        paths = ", ".join(nav.paths) or "the navigation files"
        raise DataMismatchError(
            f"{rover.header.path}: no observed satellite has a valid ephemeris in {paths} (wrong day or "
            f"constellation?); check [inputs] nav")
    if not pending:
        raise DataMismatchError(
            f"{rover.header.path}: no epoch could be positioned (no navigation data for its satellites "
            f"or fewer than 4 satellites); check [inputs] nav covers {rover.header.path}")
    out = _rover_epochs(pending, ion_a, ion_b)
    del pending
    if base is not None:
        pairs = [(g, base.epochs[j]) for g in out
                 if (j := _nearest_base(base_times, g.t_gps_s, params.max_base_age_s)) is not None]
        _attach_base_all(pairs, nav, base_site, params.blunder_m, base_bands)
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
        tau = _row_norm(sat_pos - x1) / C_MPS
        rho = _row_norm(sagnac_rotate(sat_pos, tau) - x1)
        res = code_corr - rho - np.array([clk.get(s, np.nan) for s in systems])
        dev = np.where(use, np.abs(res - _nanmedian(np.where(use, res, np.nan))), np.nan)
        if not np.isfinite(dev).any():
            break
        j = int(np.nanargmax(dev))
        if dev[j] <= max(thr_m, 10.0 * float(_nanmedian(dev))):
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


def _attach_base(g: GnssEpoch, bep: ObsEpoch, base: ObsData, nav: NavData, base_pos,
                 blunder_m: float | None = None, base_bands: dict | None = None) -> None:
    """Base measurements and satellite states for the rover channels of ``g`` (``base_pos``: (3,) or a
    :class:`_Site`; ``base_bands``: band -> column of the base arrays, made once by the caller)."""
    site = base_pos if isinstance(base_pos, _Site) else _Site(base_pos)
    bidx = base_bands if base_bands is not None else {b: k for k, b in enumerate(base.bands)}
    _attach_base_all([(g, bep)], nav, site, blunder_m, bidx)


def _attach_base_all(pairs: list, nav: NavData, site: _Site, blunder_m: float | None, bidx: dict) -> None:
    """:func:`_attach_base` of many (rover GnssEpoch, base ObsEpoch) pairs: the base satellite states per epoch
    (transmit times from the base's own code), their geometry for all epochs at once (see
    :func:`_geometry_many`), then the blunder screen per epoch."""
    base_pos = site.x
    prep = []
    for g, bep in pairs:
        idx = {s: i for i, s in enumerate(bep.sats)}
        n = g.n
        rows = np.fromiter((idx.get(s, -1) for s in g.sats), np.intp, n)
        cols = np.fromiter((bidx.get(b, -1) for b in g.bands.tolist()), np.intp, n)
        hit = (rows >= 0) & (cols >= 0)
        r_, c_ = rows[hit], cols[hit]
        code = np.full(n, np.nan)
        phase = np.full(n, np.nan)
        cn0 = np.full(n, np.nan)
        lli = np.zeros(n, np.int8)
        code[hit] = bep.code_m[r_, c_]
        phase[hit] = bep.phase_cyc[r_, c_]
        cn0[hit] = bep.cn0_dbhz[r_, c_]
        lli[hit] = np.asarray(bep.lli)[r_, c_] | (LLI_SLIP if bep.flag == EPOCH_POWER_FAILURE else 0)
        have = np.isfinite(code)
        prep.append([g, bep, code, phase, cn0, lli, have, None])
    # base satellite states of all epochs at once (the same values as one call per epoch)
    want = [p for p in prep if np.any(p[6])]
    states = ephemeris.transmit_states_from_code_many(
        nav, [[s for s, h in zip(p[0].sats, p[6]) if h] for p in want], [p[1].t_gps_s for p in want],
        [p[2][p[6]] for p in want])
    for p, (st, _) in zip(want, states):
        p[7] = st
    geo = [p for p in prep if p[7] is not None]
    if geo:
        counts = np.array([int(p[6].sum()) for p in geo], int)
        pos_all = np.concatenate([p[7].pos_ecef_m for p in geo])
        lam_all = np.concatenate([p[0].wavelength_m[p[6]] for p in geo])
        t_rows = np.repeat(np.array([p[1].t_gps_s for p in geo], float), counts)
        x_rows = np.broadcast_to(base_pos, pos_all.shape)
        sat_pos, _, _, _, iono_all, tropo_all, bounds = _geometry_many(
            pos_all, x_rows, [site] * len(geo), counts, lam_all, t_rows, nav.ion_alpha, nav.ion_beta)
        geo_rows = {id(p): (bounds[k], bounds[k + 1]) for k, p in enumerate(geo)}
    for p in prep:
        g, bep, code, phase, cn0, lli, have, st = p
        n = g.n
        pos = np.full((n, 3), np.nan)
        clk = np.full(n, np.nan)
        iono = np.full(n, np.nan)
        tropo = np.full(n, np.nan)
        if st is not None:
            a, b = geo_rows[id(p)]
            ok = np.asarray(st.ok, bool)
            sp = sat_pos[a:b].copy()
            sp[~ok] = np.nan
            pos[have] = sp
            c = _band_clock(st, g.systems[have], g.bands[have], g.wavelength_m[have])
            c[~ok] = np.nan
            clk[have] = c
            iono[have] = iono_all[a:b]
            tropo[have] = tropo_all[a:b]
            if blunder_m is not None and have.sum() >= 5:
                # the base position is known: a code far from the common clock is a broken broadcast orbit/clock
                r = code + C_MPS * clk - _row_norm(pos - base_pos) - iono - tropo
                if np.isfinite(r).sum() >= 5:
                    dev = np.abs(r - _nanmedian(r))
                    bad = np.isfinite(dev) & (dev > max(blunder_m, 10.0 * float(_nanmedian(dev))))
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
