"""Rover-base pairing and satellite geometry: ``ObsData`` + ``NavData`` -> a list of :class:`GnssEpoch`.

For every rover epoch this module
1. forms the channels (satellite, band) that have a rover pseudorange,
2. computes satellite states at the signal transmit time from the code (RTKLIB's method: the tagged reception time
   and the pseudorange share the receiver clock error, so ``t_tx = t_rx - P/c - dt_sat`` is exact up to noise),
3. finds a rough receiver position (a few Gauss-Newton iterations) and rotates the satellite positions into the ECEF
   frame of the reception time with the geometric travel time,
4. models elevation/azimuth, Klobuchar ionosphere (scaled to the band) and Saastamoinen troposphere,
5. pairs the nearest base epoch within ``max_base_age_s`` and computes the base's satellite states likewise.

Every step runs over all epochs at once (numpy arrays of epochs x channels). Step 3 is a chain (each epoch's
rough position starts from the previous epoch's), solved by sweeps that recompute only the epochs whose start
moved (:func:`_rough_chain`); its results equal the epoch-by-epoch computation's to rounding (~1e-12 m on a
1-h campaign). The base side keeps the per-epoch operations, so its values are those to the last bit.
"""

from __future__ import annotations

import itertools
import logging
import math
import warnings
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
    return _band_clock_arrays(states.clk_s, states.tgd_s, systems, lam)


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


def _base_geometry(pos, site: _Site, counts, lam, t_rows, ion_a, ion_b):
    """Rotated satellite positions, band-scaled ionosphere and troposphere seen from the base ``site`` for the
    satellite states ``pos`` (N, 3) of consecutive epochs with ``counts`` rows each (wavelengths and epoch
    times per row), with the per-epoch computation's operations, so its values to the last bit: elementwise
    numpy operations give the same value whatever the array length; the 3x3 rotation (a BLAS product) stays
    per epoch, and the troposphere takes the site's scalar height as before (numpy evaluates the power of a
    scalar and of an array differently)."""
    tau = _row_norm(pos - site.x) / C_MPS
    sat_pos = sagnac_rotate(pos, tau)
    enu = np.empty_like(sat_pos)
    bounds = np.concatenate([[0], np.cumsum(counts)]).tolist()
    rot_t = site.enu_R_ecef.T
    for a, b in itertools.pairwise(bounds):
        enu[a:b] = (sat_pos[a:b] - site.x) @ rot_t
    horiz = np.hypot(enu[..., 0], enu[..., 1])
    el = np.arctan2(enu[..., 2], horiz)
    az = np.mod(np.arctan2(enu[..., 0], enu[..., 1]), 2 * np.pi)
    el0 = np.maximum(np.where(np.isnan(el), 0.0, el), 0.0)
    tropo = np.asarray(atmosphere.saastamoinen_m(site.lat, site.h, el0), float) * np.ones(el.size)
    if ion_a is not None and ion_b is not None:
        iono = np.asarray(atmosphere.klobuchar_l1_m(t_rows, np.full(el.size, site.lat), np.full(el.size, site.lon),
                                                    az, el0, ion_a, ion_b), float)
    else:
        iono = np.zeros(el.size)
    iono = iono * (FREQ_L1 * lam / C_MPS) ** 2
    return sat_pos, iono, tropo


def _padded_nanmedian(v: np.ndarray, group: np.ndarray, slot: np.ndarray, n_groups: int, width: int):
    """:func:`_nanmedian` of each group of the rows ``v`` (N,) (group and position in the group per row), the
    same values: a sort puts each group's NaNs last, then its middle element or the mean of the two middle
    ones (``(a + b) / 2``, which is what np.mean of two elements computes).

    Returns:
        (medians (n_groups,), finite count per group).
    """
    p = np.full((n_groups, width), np.nan)
    p[group, slot] = v
    p.sort(axis=1)
    c = np.isfinite(p).sum(axis=1)
    r = np.arange(n_groups)
    hi = p[r, np.minimum(c // 2, width - 1)]
    lo = p[r, np.maximum(c // 2 - 1, 0)]
    with np.errstate(invalid="ignore"):
        med = np.where(c % 2 == 1, hi, (lo + hi) / 2)
    return np.where(c > 0, med, np.nan), c


class _Channels:
    """The channels of all rover epochs that have one: flat rows (epoch after epoch, as :func:`_channel_table`
    orders them) and the same in padded (epoch, slot) arrays for the batched rough positions (padding: NaN
    positions and codes, not ok)."""

    def __init__(self, tables: list[tuple], states: list, ion_a, ion_b):
        cat = np.concatenate
        self.tables, self.states, self.ion_a, self.ion_b = tables, states, ion_a, ion_b
        self.n_ep = n_ep = len(tables)
        self.counts = counts = np.fromiter((tb[1].size for tb in tables), np.intp, n_ep)
        self.bounds = np.concatenate([[0], np.cumsum(counts)])
        self.ep_row = np.repeat(np.arange(n_ep), counts)
        self.slot_row = np.arange(self.bounds[-1]) - np.repeat(self.bounds[:-1], counts)
        self.t_ep = np.fromiter((tb[0].t_gps_s for tb in tables), float, n_ep)
        self.pos = cat([s.pos_ecef_m for s in states]).astype(float, copy=False)
        self.vel = cat([s.vel_ecef_mps for s in states]).astype(float, copy=False)
        self.lam = cat([tb[3] for tb in tables])
        self.sys_all = np.array([s[0] for tb in tables for s in tb[5]])
        self.sys_list, sidx = np.unique(self.sys_all, return_inverse=True)
        self.n_sys = self.sys_list.size
        self.ok = cat([np.asarray(s.ok, bool) for s in states]) & np.all(np.isfinite(self.pos), axis=1)
        # elementwise, so each epoch's values to the last bit
        self.clk = _band_clock_arrays(cat([s.clk_s for s in states]), cat([s.tgd_s for s in states]),
                                      self.sys_all, self.lam)
        code = cat([tb[6] for tb in tables])
        self.code_corr = np.where(self.ok, code + C_MPS * self.clk, np.nan)
        er, sr = self.ep_row, self.slot_row
        m = int(counts.max())

        def pad(a, fill, dtype=float):
            out = np.full((n_ep, m) + a.shape[1:], fill, dtype)
            out[er, sr] = a
            return out

        self.pos_p = pad(self.pos, np.nan)
        self.sat_p = pad(np.where(self.ok[:, None], self.pos, np.nan), np.nan)
        self.pr_p = pad(self.code_corr, np.nan)
        self.ok_p = pad(self.ok, False, bool)
        self.sidx_p = pad(sidx.reshape(-1), 0, np.intp)
        self.lam_p = pad(self.lam, np.nan)


def _band_clock_arrays(clk_s, tgd_s, systems: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """:func:`_band_clock` from the clock and group-delay arrays."""
    f = C_MPS / lam
    gamma = np.where((systems == "G") | (systems == "J"), (FREQ_L1 / f) ** 2, 1.0)
    return clk_s - gamma * tgd_s


def _enu_components(d, lat, lon):
    """East, north, up of ECEF vectors ``d`` (..., 3) at geodetic ``lat``/``lon`` (broadcast against
    ``d[..., 0]``): :func:`fgo_nav.gnss.geodesy.ecef_to_enu_rotation` applied row by row."""
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    return -so * dx + co * dy, -sl * co * dx - sl * so * dy + cl * dz, cl * co * dx + cl * so * dy + sl * dz


def _geometry_rows(pos, vel, x, lat, lon, h, lam, t_gps_s, ion_a, ion_b):
    """Satellite geometry of many receivers at once: satellite states ``pos``/``vel`` (..., 3) (``vel`` may be
    None) seen from ``x`` (broadcast against ``pos``) with its geodetic ``lat``/``lon``/``h`` and the epoch
    time (broadcast against ``pos[..., 0]``); wavelengths ``lam`` per row.

    Returns:
        Sagnac-rotated positions and velocities (None without ``vel``), elevation, azimuth [rad], band-scaled
        Klobuchar ionosphere (0 without both coefficient sets) and Saastamoinen troposphere [m].
    """
    d0 = pos - x
    tau = np.sqrt(np.add.reduce(d0 * d0, axis=-1)) / C_MPS
    sat_pos = sagnac_rotate(pos, tau)
    sat_vel = sagnac_rotate(vel, tau) if vel is not None else None
    e, n, u = _enu_components(sat_pos - x, lat, lon)
    el = np.arctan2(u, np.hypot(e, n))
    az = np.mod(np.arctan2(e, n), 2 * np.pi)
    el0 = np.maximum(np.where(np.isnan(el), 0.0, el), 0.0)
    tropo = np.broadcast_to(np.asarray(atmosphere.saastamoinen_m(lat, h, el0), float), el.shape)
    if ion_a is not None and ion_b is not None:
        iono = np.asarray(atmosphere.klobuchar_l1_m(t_gps_s, lat, lon, az, el0, ion_a, ion_b), float)
    else:
        iono = np.zeros(el.shape)
    iono = iono * (FREQ_L1 * lam / C_MPS) ** 2
    return sat_pos, sat_vel, el, az, iono, np.array(tropo)


def _solve_many(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solutions of the stacked systems ``a`` (k, p, p) x = ``b`` (k, p) and which matrices are singular
    (their rows of x are 0; ``np.linalg.solve`` raises for them)."""
    try:
        return np.linalg.solve(a, b[..., None])[..., 0], np.zeros(len(a), bool)
    except np.linalg.LinAlgError:
        x = np.zeros_like(b)
        sing = np.zeros(len(a), bool)
        for i in range(len(a)):
            try:
                x[i] = np.linalg.solve(a[i], b[i])
            except np.linalg.LinAlgError:
                sing[i] = True
        return x, sing


def _rough_position_many(sat, pr, sidx, n_sys: int, x0, n_iter: int = 8):
    """:func:`rough_position` of k epochs at once, each with its own iterations (the same steps, stops and
    failure cases; the values agree to rounding, ~1e-9 m).

    Args:
        sat: (k, m, 3) satellite positions [m] (non-finite rows are not used, nor rows with a non-finite code).
        pr: (k, m) corrected codes [m].
        sidx: (k, m) system column of each row, 0..n_sys-1 (ascending system letters: rough_position's order).
        n_sys: number of system columns.
        x0: (k, 3) starting points [m] (rough_position's None is zeros).

    Returns:
        (positions (k, 3), clocks (k, n_sys) [m], solved (k,) (False: rough_position's None), systems present
        (k, n_sys)).
    """
    k = pr.shape[0]
    good = np.all(np.isfinite(sat), axis=-1) & np.isfinite(pr)
    onehot = (sidx[..., None] == np.arange(n_sys)) & good[..., None]
    present = onehot.any(axis=1)
    solved = good.sum(axis=1) >= 3 + present.sum(axis=1)
    x = np.array(np.broadcast_to(x0, (k, 3)), float)
    clk = np.zeros((k, n_sys))
    gf = good.astype(float)
    sat0 = np.where(good[..., None], sat, 0.0)
    pr0 = np.where(good, pr, 0.0)
    h_clk = onehot.astype(float)
    # a system without satellites: its clock column is empty; a unit diagonal keeps its step 0 and leaves the
    # other unknowns exactly the solution of rough_position's smaller system
    absent = (~present).astype(float)
    diag = np.arange(3, 3 + n_sys)
    active = solved.copy()
    for it in range(n_iter):
        a = np.flatnonzero(active)
        if not a.size:
            break
        sa, xa, ga, wa = sat0[a], x[a][:, None, :], good[a], gf[a]
        d0 = sa - xa
        srot = sagnac_rotate(sa, np.sqrt(np.add.reduce(d0 * d0, axis=-1)) / C_MPS)
        d = srot - xa
        rho = np.sqrt(np.add.reduce(d * d, axis=-1))
        e = d / np.where(ga, rho, 1.0)[..., None]
        res = np.where(ga, pr0[a] - (rho + np.take_along_axis(clk[a], sidx[a], axis=1)), 0.0)
        w = wa
        if it >= 2:
            hi = np.sqrt(np.add.reduce(x[a] * x[a], axis=1)) > 6.0e6
            if hi.any():
                llh = ecef_to_geodetic(x[a][hi])
                east, north, up = _enu_components(srot[hi] - xa[hi], llh[:, :1], llh[:, 1:2])
                w = wa.copy()
                w[hi] = np.where(np.arctan2(up, np.hypot(east, north)) > _FIVE_DEG_RAD, 1.0, 1e-3) * wa[hi]
        h = np.concatenate([-e * wa[..., None], h_clk[a]], axis=-1)
        hw_t = (h * w[..., None]).transpose(0, 2, 1)
        nmat = hw_t @ h
        nmat[:, diag, diag] += absent[a]
        dx, sing = _solve_many(nmat, (hw_t @ res[..., None])[..., 0])
        if sing.any():
            solved[a[sing]] = False
        x[a] += dx[:, :3]
        clk[a] += dx[:, 3:]
        step = np.sqrt(np.add.reduce(dx[:, :3] * dx[:, :3], axis=1))
        active[a[(step < 1e-3) | sing]] = False
    r = np.sqrt(np.add.reduce(x * x, axis=1))
    solved &= (r > 6.0e6) & (r < 7.0e6)
    return x, clk, solved, present


def _blunder_suspects(pos, code_corr, sidx, ok, x, clk, solved, thr_m: float) -> np.ndarray:
    """The first test of :func:`_screen_blunders` for k epochs at once (padded (k, m) rows, their rough
    positions and clocks from :func:`_rough_position_many`): which epochs have a satellite to exclude. Those
    (rare) go through :func:`_screen_blunders` itself."""
    use = ok & np.isfinite(code_corr)
    c = np.flatnonzero(solved & (use.sum(axis=1) >= 6))
    out = np.zeros(len(ok), bool)
    if not c.size:
        return out
    p, xc, u = pos[c], x[c][:, None, :], use[c]
    d0 = p - xc
    d = sagnac_rotate(p, np.sqrt(np.add.reduce(d0 * d0, axis=-1)) / C_MPS) - xc
    res = code_corr[c] - np.sqrt(np.add.reduce(d * d, axis=-1)) - np.take_along_axis(clk[c], sidx[c], axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(np.where(u, res, np.nan), axis=1)
        dev = np.where(u, np.abs(res - med[:, None]), np.nan)
        out[c] = np.nanmax(dev, axis=1) > np.maximum(thr_m, 10.0 * np.nanmedian(dev, axis=1))
    return out


def _chain_step(ch: _Channels, idx: np.ndarray, start, start_none, blunder_m):
    """The per-epoch part of :func:`build_epochs`'s rough-position chain for epochs ``idx`` at once, each from
    its given start (``start_none``: no position yet, rough_position's None): rough position, blunder screen,
    then two refinements with the modelled atmosphere.

    Returns:
        (positions (k, 3) [m], positioned (k,), usable channels (k, m), {epoch: excluded rows}).
    """
    sat, pr, sidx = ch.sat_p[idx], ch.pr_p[idx], ch.sidx_p[idx]
    ok = ch.ok_p[idx]
    xa, clka, va, present = _rough_position_many(sat, pr, sidx, ch.n_sys, np.where(start_none[:, None], 0.0, start))
    excluded = {}
    if blunder_m is not None:
        for j in np.flatnonzero(_blunder_suspects(ch.pos_p[idx], pr, sidx, ok, xa, clka, va, blunder_m)).tolist():
            e = int(idx[j])
            a, b = int(ch.bounds[e]), int(ch.bounds[e + 1])
            clk_sys = {ch.sys_list[c]: clka[j, c] for c in np.flatnonzero(present[j])}
            sys_e, cc, ok_e = ch.sys_all[a:b], ch.code_corr[a:b], ch.ok[a:b]
            bad = _screen_blunders(ch.pos[a:b], cc, sys_e, ok_e, xa[j], clk_sys, blunder_m)
            if not bad.any():
                continue
            excluded[e] = np.flatnonzero(bad).tolist()
            ok_e = ok_e & ~bad
            cc = np.where(ok_e, cc, np.nan)
            ok[j, :b - a] = ok_e
            pr[j, :b - a] = cc
            sat[j, :b - a] = np.where(ok_e[:, None], ch.pos[a:b], np.nan)
            x1, _ = rough_position(sat[j, :b - a], cc, sys_e, xa[j])
            va[j] = x1 is not None
            if x1 is not None:
                xa[j] = x1
    positioned = va | ~start_none
    x = np.where(va[:, None], xa, start)
    # the models depend on the height (~0.3 mm of zenith troposphere per metre), so the geometry point must be
    # good to ~1 m, not only ~10 m: two more solutions with the modelled atmosphere
    act = np.flatnonzero(positioned)
    for _ in range(2):
        if not act.size:
            break
        e_idx = idx[act]
        xs = x[act]
        llh = ecef_to_geodetic(xs)
        _, _, _, _, iono, tropo = _geometry_rows(ch.pos_p[e_idx], None, xs[:, None, :], llh[:, :1], llh[:, 1:2],
                                                 llh[:, 2:3], ch.lam_p[e_idx], ch.t_ep[e_idx][:, None],
                                                 ch.ion_a, ch.ion_b)
        x2, _, v2, _ = _rough_position_many(sat[act], pr[act] - iono - tropo, sidx[act], ch.n_sys, xs)
        x[act[v2]] = x2[v2]
        act = act[v2]
    return x, positioned, ok, excluded


_START_TOL_M = 1e-6
# epochs per batched step: bounds the (epochs, channels, unknowns) temporaries of long campaigns (~25 MB here)
_CHUNK_EPOCHS = 4096


def _chunks(idx: np.ndarray):
    for a in range(0, idx.size, _CHUNK_EPOCHS):
        yield idx[a:a + _CHUNK_EPOCHS]


def _rough_chain(ch: _Channels, x0, blunder_m):
    """The rough positions of all epochs: each epoch's chain (:func:`_chain_step`) starts from the previous
    epoch's result, a sequential dependence that is solved by sweeps over all epochs at once.

    The first sweep starts each epoch from a guess of its predecessor's result (rough positions without
    atmosphere); later sweeps recompute just the epochs whose start (their predecessor's result) moved by
    more than ``_START_TOL_M`` since they were computed, until none did. Epoch 0's start is exact, so epoch
    k is final after at most k + 2 sweeps; in practice the result depends on its start only through the
    last Gauss-Newton step (~1e-12 m for starts metres apart), and the second sweep is the last full one.
    Every epoch's result is then its chain step from its predecessor's final result to within
    ``_START_TOL_M``, which is the sequential chain's result up to rounding.

    Returns:
        (positions (n, 3) [m], positioned (n,), usable channels (n, m), {epoch: excluded rows}).
    """
    n = ch.n_ep
    z = np.zeros(3) if x0 is None else np.asarray(x0, float)
    guess = np.zeros((n, 3))
    g_ok = np.zeros(n, bool)
    for c in _chunks(np.arange(n)):
        guess[c], _, g_ok[c], _ = _rough_position_many(ch.sat_p[c], ch.pr_p[c], ch.sidx_p[c], ch.n_sys, z)
    last = np.maximum.accumulate(np.where(g_ok, np.arange(n), -1))
    prev = np.concatenate([[-1], last[:-1]])
    start_none = (prev < 0) & (x0 is None)
    start = np.where((prev >= 0)[:, None], guess[np.maximum(prev, 0)], z)
    start[start_none] = 0.0
    x = np.zeros((n, 3))
    positioned = np.zeros(n, bool)
    ok = ch.ok_p.copy()
    excluded: dict = {}
    used, used_none = start.copy(), start_none.copy()
    todo = np.arange(n)
    n_sweeps = 0
    while todo.size:
        for e in todo.tolist():
            excluded.pop(e, None)
        for c in _chunks(todo):
            xs, ps, oks, exc = _chain_step(ch, c, start[c], start_none[c], blunder_m)
            x[c], positioned[c], ok[c] = xs, ps, oks
            excluded.update(exc)
        used[todo], used_none[todo] = start[todo], start_none[todo]
        start_none = np.concatenate([[x0 is None], ~positioned[:-1]])
        start = np.concatenate([z[None, :], x[:-1]])
        start[start_none] = 0.0
        moved = (start_none != used_none) | (np.abs(start - used).max(axis=1) > _START_TOL_M)
        todo = np.flatnonzero(moved)
        n_sweeps += 1
    log.debug("rough positions of %d epochs in %d sweeps", n, n_sweeps)
    return x, positioned, ok, excluded


def _rover_epochs(ch: _Channels, x, positioned, ok_p, bands) -> list[GnssEpoch]:
    """GnssEpochs of the positioned epochs: the final geometry from their rough positions, all at once."""
    sel = np.flatnonzero(positioned)
    rows = np.flatnonzero(positioned[ch.ep_row])
    er = ch.ep_row[rows]
    llh = ecef_to_geodetic(x[sel])
    inv = np.full(ch.n_ep, -1, np.intp)
    inv[sel] = np.arange(sel.size)
    g = inv[er]
    sat_pos, sat_vel, el, az, iono, tropo = _geometry_rows(
        ch.pos[rows], ch.vel[rows], x[er], llh[g, 0], llh[g, 1], llh[g, 2], ch.lam[rows], ch.t_ep[er],
        ch.ion_a, ch.ion_b)
    sat_ok = ok_p[er, ch.slot_row[rows]]
    clk = ch.clk[rows]
    bnd = np.concatenate([[0], np.cumsum(ch.counts[sel])]).tolist()
    out = []
    for k, e in enumerate(sel.tolist()):
        ep, si, bi, lam, kk, sats, code = ch.tables[e]
        states = ch.states[e]
        a, b = bnd[k], bnd[k + 1]
        out.append(GnssEpoch(
            t_gps_s=ep.t_gps_s, sats=sats, systems=np.array([s[0] for s in sats]),
            bands=np.array([bands[j] for j in bi]), wavelength_m=lam, glo_freq_num=kk,
            code_m=code, phase_cyc=ep.phase_cyc[si, bi], doppler_hz=ep.doppler_hz[si, bi],
            cn0_dbhz=ep.cn0_dbhz[si, bi], lli=_epoch_lli(ep, si, bi),
            sat_pos_ecef_m=sat_pos[a:b].copy(), sat_vel_ecef_mps=sat_vel[a:b].copy(), sat_clk_s=clk[a:b].copy(),
            sat_clk_drift_sps=np.asarray(states.clk_drift_sps, float), el_rad=el[a:b].copy(),
            az_rad=az[a:b].copy(), iono_m=iono[a:b].copy(), tropo_m=tropo[a:b].copy(), sat_ok=sat_ok[a:b].copy(),
            flag=ep.flag))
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
    lam_cache: dict = {}
    tables = []
    for ep in rover.epochs:
        si, bi, lam, kk = _channel_table(ep, bands, systems, nav, slots, rover.signals, lam_cache)
        if si.size:
            tables.append((ep, si, bi, lam, kk, [ep.sats[i] for i in si], ep.code_m[si, bi]))
    # the satellite states do not depend on the rough positions: all epochs at once (the same values)
    all_states = [st for st, _ in ephemeris.transmit_states_from_code_many(
        nav, [tb[5] for tb in tables], [tb[0].t_gps_s for tb in tables], [tb[6] for tb in tables])]
    ch = _Channels(tables, all_states, ion_a, ion_b) if tables else None
    n_ok = int(ch.ok.sum()) if ch is not None else 0
    if n_ok == 0:
        paths = ", ".join(nav.paths) or "the navigation files"
        raise DataMismatchError(
            f"{rover.header.path}: no observed satellite has a valid ephemeris in {paths} (wrong day or "
            f"constellation?); check [inputs] nav")
    n_no_eph = ch.ok.size - n_ok
    x_rx, positioned, ok_p, excluded = _rough_chain(ch, x_prev, params.blunder_m)
    if not positioned.any():
        raise DataMismatchError(
            f"{rover.header.path}: no epoch could be positioned (no navigation data for its satellites "
            f"or fewer than 4 satellites); check [inputs] nav covers {rover.header.path}")
    n_blunders = 0
    for e in sorted(excluded):
        sats = tables[e][5]
        log.info("t=%.1f: %s excluded (code residual beyond %.0f m: broken broadcast orbit or clock?)",
                 tables[e][0].t_gps_s, ", ".join(sats[j] for j in excluded[e]), params.blunder_m)
        n_blunders += len(excluded[e])
    out = _rover_epochs(ch, x_rx, positioned, ok_p, bands)
    del ch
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
    """:func:`_attach_base` of many (rover GnssEpoch, base ObsEpoch) pairs, all channels at once with the
    per-epoch computation's operations (the same values to the last bit): the base measurements of the rover
    channels, the base satellite states (transmit times from the base's own code) and their geometry (see
    :func:`_base_geometry`), then the blunder screen (medians per epoch)."""
    if not pairs:
        return
    base_pos = site.x
    n_p = len(pairs)
    gs = [g for g, _ in pairs]
    beps = [bep for _, bep in pairs]
    counts = np.fromiter((g.n for g in gs), np.intp, n_p)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    n_rows = int(bounds[-1])
    pair_row = np.repeat(np.arange(n_p), counts)
    slot_row = np.arange(n_rows) - np.repeat(bounds[:-1], counts)
    # rover channel -> row of the base epoch's arrays (stacked), column of its band
    b_off = 0
    rows_l: list = []
    for g, bep in pairs:
        idx = {s: i + b_off for i, s in enumerate(bep.sats)}
        rows_l.extend(idx.get(s, -1) for s in g.sats)
        b_off += len(bep.sats)
    rows = np.fromiter(rows_l, np.intp, n_rows)
    bands_all = [b for g in gs for b in g.bands.tolist()]
    cols = np.fromiter((bidx.get(b, -1) for b in bands_all), np.intp, n_rows)
    hit = (rows >= 0) & (cols >= 0)
    r_, c_ = rows[hit], cols[hit]
    code = np.full(n_rows, np.nan)
    phase = np.full(n_rows, np.nan)
    cn0 = np.full(n_rows, np.nan)
    lli = np.zeros(n_rows, np.int8)
    if hit.any():
        code[hit] = np.concatenate([bep.code_m for bep in beps])[r_, c_]
        phase[hit] = np.concatenate([bep.phase_cyc for bep in beps])[r_, c_]
        cn0[hit] = np.concatenate([bep.cn0_dbhz for bep in beps])[r_, c_]
        pf = np.fromiter((bep.flag == EPOCH_POWER_FAILURE for bep in beps), bool, n_p)
        lli[hit] = np.concatenate([np.asarray(bep.lli) for bep in beps])[r_, c_] | np.where(pf[pair_row[hit]],
                                                                                            LLI_SLIP, 0)
    have = np.isfinite(code)
    n_have = np.bincount(pair_row[have], minlength=n_p)
    pos = np.full((n_rows, 3), np.nan)
    clk = np.full(n_rows, np.nan)
    iono = np.full(n_rows, np.nan)
    tropo = np.full(n_rows, np.nan)
    want = np.flatnonzero(n_have > 0).tolist()
    if want:
        # base satellite states of all epochs at once (the same values as one call per epoch)
        hv = np.flatnonzero(have)
        sats_all = [s for g in gs for s in g.sats]
        hb = np.concatenate([[0], np.cumsum(n_have)]).tolist()
        hv_l = hv.tolist()
        states = ephemeris.transmit_states_from_code_many(
            nav, [[sats_all[i] for i in hv_l[hb[k]:hb[k + 1]]] for k in want], [beps[k].t_gps_s for k in want],
            [code[hv[hb[k]:hb[k + 1]]] for k in want])
        st_pos = np.concatenate([st.pos_ecef_m for st, _ in states])
        st_ok = np.concatenate([np.asarray(st.ok, bool) for st, _ in states])
        st_clk = np.concatenate([st.clk_s for st, _ in states])
        st_tgd = np.concatenate([st.tgd_s for st, _ in states])
        lam = np.concatenate([g.wavelength_m for g in gs])[hv]
        sys_h = np.concatenate([g.systems for g in gs])[hv]
        t_rows = np.repeat(np.array([beps[k].t_gps_s for k in want], float), n_have[want])
        sat_pos, io, tr = _base_geometry(st_pos, site, n_have[want], lam, t_rows, nav.ion_alpha, nav.ion_beta)
        sat_pos[~st_ok] = np.nan
        c = _band_clock_arrays(st_clk, st_tgd, sys_h, lam)
        c[~st_ok] = np.nan
        pos[hv] = sat_pos
        clk[hv] = c
        iono[hv] = io
        tropo[hv] = tr
        if blunder_m is not None:
            # the base position is known: a code far from the common clock is a broken broadcast orbit/clock
            width = int(counts.max())
            r = code + C_MPS * clk - _row_norm(pos - base_pos) - iono - tropo
            med, n_fin = _padded_nanmedian(r, pair_row, slot_row, n_p, width)
            dev = np.abs(r - med[pair_row])
            med_dev, _ = _padded_nanmedian(dev, pair_row, slot_row, n_p, width)
            screen = (n_have >= 5) & (n_fin >= 5)
            with np.errstate(invalid="ignore"):
                bad = screen[pair_row] & np.isfinite(dev) & (dev > np.maximum(blunder_m, 10.0 * med_dev)[pair_row])
            pos[bad] = np.nan
            clk[bad] = np.nan
    bl = bounds.tolist()
    for k, (g, bep) in enumerate(pairs):
        a, b = bl[k], bl[k + 1]
        g.base_t_gps_s = bep.t_gps_s
        g.base_age_s = g.t_gps_s - bep.t_gps_s
        g.base_code_m = code[a:b].copy()
        g.base_phase_cyc = phase[a:b].copy()
        g.base_cn0_dbhz = cn0[a:b].copy()
        g.base_lli = lli[a:b].copy()
        g.base_sat_pos_ecef_m = pos[a:b].copy()
        g.base_sat_clk_s = clk[a:b].copy()
        g.base_pos_ecef_m = base_pos
        g.base_iono_m = iono[a:b].copy()
        g.base_tropo_m = tropo[a:b].copy()
