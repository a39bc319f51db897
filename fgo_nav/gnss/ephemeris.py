"""Satellite positions, velocities and clocks from broadcast ephemerides (RTKLIB conventions).

* GPS, QZSS, Galileo, BeiDou MEO/IGSO: ICD Kepler model with each system's mu and Earth rotation rate;
  BeiDou GEO (PRN 1-5, 59-63) through the ICD's inertial frame and the -5 deg rotation. Velocities and
  clock drifts are the analytic time derivatives of the same model.
* GLONASS: RK4 integration of the PZ-90 equations of motion (J2, Earth rotation, broadcast lunisolar
  acceleration) from the ephemeris state, in 60 s steps exactly as RTKLIB's ``geph2pos`` does; the
  states at the 60 s grid points are cached per record, so a call integrates one partial step only.
  No PZ-90 -> WGS-84 transformation (as RTKLIB).
* Clocks: ``clk_s`` = polynomial + relativistic term ``-2 sqrt(mu a) e sin(E) / c^2`` (GLONASS
  ``-tau_n + gamma_n (t - toe)``), without group delay; ``tgd_s`` is the group delay an L1-band
  single-frequency user subtracts (RTKLIB's ``P - c*TGD`` convention: the corrected satellite clock is
  ``clk_s - tgd_s``).

Ephemeris selection follows RTKLIB's ``seleph``/``selgeph``: the record with the nearest ``toe`` within
``MAX_DTOE_S`` of the selection time (ties go to the later record). Galileo: I/NAV records (the E1
user's message) are used whenever one is valid, F/NAV ones only otherwise (RTKLIB with its I/NAV
selection has no fallback), and, as in RTKLIB, only records with ``toe`` before the selection time
(age of data > 0). Health is not a selection criterion: the nearest record's health decides ``ok``.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from fgo_nav.gnss import constants as k
from fgo_nav.gnss.geodesy import sagnac_rotate
from fgo_nav.records import GlonassEphemeris, KeplerEphemeris, NavData

# Maximum |t - toe| [s] for a record to be used. RTKLIB's MAXDTOE values, with the +1 s tolerance its
# seleph() adds for GPS, QZSS and BeiDou (not Galileo, nor GLONASS in selgeph()).
MAX_DTOE_S = {"G": 7201.0, "J": 7201.0, "E": 14400.0, "C": 21601.0, "R": 1800.0}

GLONASS_STEP_S = 60.0
_KEPLER_TOL_RAD = 1e-13
_KEPLER_MAX_ITER = 30
_SIN_M5 = math.sin(math.radians(-5.0))
_COS_M5 = math.cos(math.radians(-5.0))
_C2 = k.C_MPS ** 2


@dataclass
class SatStates:
    """Satellite states at given (transmit) times.

    Attributes:
        pos_ecef_m: (n, 3) position [m], ECEF of the evaluation instant unless stated otherwise.
        vel_ecef_mps: (n, 3) velocity [m/s] (ECEF, i.e. relative to the rotating Earth).
        clk_s: (n,) satellite clock offset incl. relativistic correction, without group delay [s].
        clk_drift_sps: (n,) clock drift [s/s].
        tgd_s: (n,) broadcast group delay for the L1-band single-frequency user [s] (GPS/QZSS TGD,
            Galileo BGD E1-E5a for F/NAV or E1-E5b for I/NAV records, BeiDou TGD1, GLONASS 0).
        ok: (n,) a valid ephemeris was found and the satellite is healthy.
    """

    pos_ecef_m: np.ndarray
    vel_ecef_mps: np.ndarray
    clk_s: np.ndarray
    clk_drift_sps: np.ndarray
    tgd_s: np.ndarray
    ok: np.ndarray

    @classmethod
    def empty(cls, n: int) -> "SatStates":
        return cls(np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full(n, np.nan), np.full(n, np.nan),
                   np.zeros(n), np.zeros(n, bool))


# --------------------------------------------------------------------------------------------------
# Selection
def _is_inav(rec: KeplerEphemeris) -> bool:
    # Data-source bits: 0 I/NAV E1-B, 2 I/NAV E5b-I, 9 clock for E5b,E1 (I/NAV); 1, 8 are F/NAV.
    return bool(rec.data_source & (1 | 4 | 512))


def _galileo_tgd(rec: KeplerEphemeris) -> float:
    ds = rec.data_source
    if ds & 512:
        return rec.tgd2_s
    if ds & 256:
        return rec.tgd_s
    if ds & 5:
        return rec.tgd2_s
    return rec.tgd_s


class _SatIndex:
    """Per satellite record list: sorted toe values (and Galileo I/NAV / F/NAV sublists)."""

    __slots__ = ("records", "length", "toes", "groups")

    def __init__(self, records: list, galileo: bool):
        self.records = records
        self.length = len(records)
        if galileo:
            inav = [r for r in records if _is_inav(r)]
            fnav = [r for r in records if not _is_inav(r)]
            self.groups = [(g, [r.toe_gps_s for r in g]) for g in (inav, fnav) if g]
        else:
            self.groups = [(records, [r.toe_gps_s for r in records])]


_INDEX_CACHE: dict[int, _SatIndex] = {}


def _index(records: list, galileo: bool) -> _SatIndex:
    key = id(records)
    idx = _INDEX_CACHE.get(key)
    if idx is None or idx.records is not records or idx.length != len(records):
        if len(_INDEX_CACHE) > 4096:
            _INDEX_CACHE.clear()
        idx = _SatIndex(records, galileo)
        _INDEX_CACHE[key] = idx
    return idx


def _nearest(records: list, toes: list, t: float, tmax: float, before_only: bool):
    j = bisect.bisect_right(toes, t)          # toes[:j] <= t < toes[j:]
    best = None
    best_dt = tmax
    # Candidates: the last record at or before t (and, unless before_only, the first one after t).
    # Equal distances go to the later record, as RTKLIB's "t <= tmin" over records sorted by toe.
    if j > 0:
        i = j - 1
        if before_only:
            while i >= 0 and toes[i] >= t:    # strictly before t (RTKLIB: AOD > 0)
                i -= 1
        if i >= 0:
            # the last of equal-toe duplicates is at i already (bisect_right)
            dt = t - toes[i]
            if dt <= best_dt:
                best, best_dt = records[i], dt
    if not before_only and j < len(toes):
        dt = toes[j] - t
        # for equal toe values take the last of the run
        jj = j
        while jj + 1 < len(toes) and toes[jj + 1] == toes[j]:
            jj += 1
        if dt <= best_dt:
            best, best_dt = records[jj], dt
    return best


def select_ephemeris(nav: NavData, sat: str, t_gps_s: float):
    """The broadcast record to use for ``sat`` at ``t_gps_s`` (GPST), or None.

    Nearest ``toe`` within :data:`MAX_DTOE_S`; Galileo: I/NAV before F/NAV, ``toe < t`` only.
    Returns a :class:`KeplerEphemeris` or :class:`GlonassEphemeris` (health not checked).
    """
    sys_ = sat[:1]
    t = float(t_gps_s)
    if sys_ == "R":
        recs = nav.glonass.get(sat)
    else:
        recs = nav.kepler.get(sat)
    if not recs or sys_ not in MAX_DTOE_S:
        return None
    idx = _index(recs, sys_ == "E")
    tmax = MAX_DTOE_S[sys_]
    for group, toes in idx.groups:
        rec = _nearest(group, toes, t, tmax, before_only=(sys_ == "E"))
        if rec is not None:
            return rec
    return None


def _healthy(rec) -> bool:
    if isinstance(rec, GlonassEphemeris):
        return rec.health == 0 and abs(rec.tau_n_s) < 1.0
    h = rec.health
    if rec.sat[0] == "J":
        h &= 0xFE   # QZSS: bit 0 is the L6 (LEX) signal health, irrelevant here (RTKLIB masks it too)
    return h == 0


# --------------------------------------------------------------------------------------------------
# Kepler model (vectorised)
_KEP_FIELDS = ("toe_gps_s", "toc_gps_s", "af0", "af1", "af2", "crs", "delta_n", "m0", "cuc", "e", "cus",
               "sqrt_a", "cic", "omega0", "cis", "i0", "crc", "omega", "omega_dot", "idot")
_KEP_ROWS: dict[int, tuple] = {}


def _kepler_row(rec: KeplerEphemeris) -> np.ndarray:
    hit = _KEP_ROWS.get(id(rec))
    if hit is not None and hit[0] is rec:
        return hit[1]
    sys_ = rec.sat[0]
    prn = int(rec.sat[1:])
    if sys_ == "E":
        mu, omge, tgd = k.MU_GAL, k.OMEGA_E_RADPS, _galileo_tgd(rec)
    elif sys_ == "C":
        mu, omge, tgd = k.MU_BDS, k.OMEGA_E_BDS, rec.tgd_s
    else:
        mu, omge, tgd = k.MU_GPS, k.OMEGA_E_RADPS, rec.tgd_s
    # Time of ephemeris in the system's own week (BDT for BeiDou), which the right ascension refers to.
    toe_sys = rec.toe_gps_s - (14.0 if sys_ == "C" else 0.0)
    toes = toe_sys - math.floor(toe_sys / 604800.0) * 604800.0
    geo = 1.0 if (sys_ == "C" and (prn <= 5 or prn >= 59)) else 0.0
    row = np.array([getattr(rec, f) for f in _KEP_FIELDS] + [mu, omge, toes, geo, tgd, float(_healthy(rec))])
    if len(_KEP_ROWS) > 20000:
        _KEP_ROWS.clear()
    _KEP_ROWS[id(rec)] = (rec, row)
    return row


def _kepler_states(rows: np.ndarray, t_ref: np.ndarray, dt: np.ndarray, group_counts=None):
    """Positions, velocities, clocks, drifts of Kepler records ``rows`` (m, 26) at GPST ``t_ref + dt``.

    The time is split so that ``t - toe`` keeps full precision when ``dt`` is a small offset (a float64
    GPS time alone resolves only 2.4e-7 s, i.e. 1 mm of satellite motion).

    ``group_counts`` (positive ints summing to m): the rows are consecutive groups, each of which gets the
    Kepler iterations it would get alone (the iteration stops when all rows of a call have converged, so
    a row's last bits depend on its companions); every other operation is elementwise, so each group's
    values equal those of a call with that group only, to the last bit.
    """
    (toe, toc, af0, af1, af2, crs, dn, m0, cuc, e, cus, sqrt_a, cic, omega0, cis, i0, crc, omega, omega_dot,
     idot, mu, omge, toes, geo, _tgd, _ok) = rows.T
    a = sqrt_a * sqrt_a
    tk = (t_ref - toe) + dt
    n_mean = np.sqrt(mu / (a * a * a)) + dn
    m = m0 + n_mean * tk
    ecc = e
    ea = m.copy()
    if group_counts is None or len(group_counts) <= 1:
        for _ in range(_KEPLER_MAX_ITER):
            d = (ea - ecc * np.sin(ea) - m) / (1.0 - ecc * np.cos(ea))
            ea -= d
            if np.all(np.abs(d) <= _KEPLER_TOL_RAD):
                break
    else:
        counts = np.asarray(group_counts, np.intp)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        active = np.ones(counts.size, bool)
        live = slice(None)          # rows still iterating: all, then an index array
        for _ in range(_KEPLER_MAX_ITER):
            e_l, m_l, a_l = ecc[live], m[live], ea[live]
            d = (a_l - e_l * np.sin(a_l) - m_l) / (1.0 - e_l * np.cos(a_l))
            ea[live] = a_l - d
            conv = np.ones(m.size, bool)
            conv[live] = np.abs(d) <= _KEPLER_TOL_RAD
            done = np.logical_and.reduceat(conv, starts) & active
            if done.any():
                active &= ~done
                if not active.any():
                    break
                live = np.flatnonzero(np.repeat(active, counts))
    sin_e, cos_e = np.sin(ea), np.cos(ea)
    one_m_ecos = 1.0 - ecc * cos_e
    ea_dot = n_mean / one_m_ecos
    sq1e2 = np.sqrt(1.0 - ecc * ecc)
    phi = np.arctan2(sq1e2 * sin_e, cos_e - ecc) + omega
    nu_dot = ea_dot * sq1e2 / one_m_ecos
    s2, c2 = np.sin(2.0 * phi), np.cos(2.0 * phi)
    u = phi + cus * s2 + cuc * c2
    r = a * one_m_ecos + crs * s2 + crc * c2
    inc = i0 + idot * tk + cis * s2 + cic * c2
    u_dot = nu_dot * (1.0 + 2.0 * (cus * c2 - cuc * s2))
    r_dot = a * ecc * sin_e * ea_dot + 2.0 * nu_dot * (crs * c2 - crc * s2)
    inc_dot = idot + 2.0 * nu_dot * (cis * c2 - cic * s2)
    cu, su = np.cos(u), np.sin(u)
    xp, yp = r * cu, r * su
    xp_dot = r_dot * cu - r * u_dot * su
    yp_dot = r_dot * su + r * u_dot * cu
    is_geo = geo > 0.5
    # BeiDou GEO: the right ascension is inertial (no -omge tk); the result is rotated afterwards.
    om_rate = np.where(is_geo, omega_dot, omega_dot - omge)
    om = omega0 + om_rate * tk - omge * toes
    co, so = np.cos(om), np.sin(om)
    ci, si = np.cos(inc), np.sin(inc)
    x = xp * co - yp * ci * so
    y = xp * so + yp * ci * co
    z = yp * si
    x_dot = xp_dot * co - yp_dot * ci * so + yp * si * so * inc_dot - y * om_rate
    y_dot = xp_dot * so + yp_dot * ci * co - yp * si * co * inc_dot + x * om_rate
    z_dot = yp_dot * si + yp * ci * inc_dot
    pos = np.stack([x, y, z], -1)
    vel = np.stack([x_dot, y_dot, z_dot], -1)
    if np.any(is_geo):
        g = np.nonzero(is_geo)[0]
        th = omge[g] * tk[g]
        sth, cth = np.sin(th), np.cos(th)
        xg, yg, zg = x[g], y[g], z[g]
        vxg, vyg, vzg = x_dot[g], y_dot[g], z_dot[g]
        # p = Rz(th) Rx(-5 deg) pg, with Rx(-5) pg = (xg, yg c5 + zg s5, -yg s5 + zg c5)
        y5 = yg * _COS_M5 + zg * _SIN_M5
        z5 = -yg * _SIN_M5 + zg * _COS_M5
        vy5 = vyg * _COS_M5 + vzg * _SIN_M5
        vz5 = -vyg * _SIN_M5 + vzg * _COS_M5
        w = omge[g]
        pos[g, 0] = xg * cth + y5 * sth
        pos[g, 1] = -xg * sth + y5 * cth
        pos[g, 2] = z5
        vel[g, 0] = vxg * cth + vy5 * sth + w * (-xg * sth + y5 * cth)
        vel[g, 1] = -vxg * sth + vy5 * cth + w * (-xg * cth - y5 * sth)
        vel[g, 2] = vz5
    tc = (t_ref - toc) + dt
    rel_coef = -2.0 * np.sqrt(mu * a) * ecc / _C2
    clk = af0 + af1 * tc + af2 * tc * tc + rel_coef * sin_e
    drift = af1 + 2.0 * af2 * tc + rel_coef * cos_e * ea_dot
    return pos, vel, clk, drift


# --------------------------------------------------------------------------------------------------
# GLONASS (RK4, cached grid)
def _glo_deriv(x, acc):
    px, py, pz, vx, vy, vz = x
    r2 = px * px + py * py + pz * pz
    r3 = r2 * math.sqrt(r2)
    a = 1.5 * k.GLO_J2 * k.MU_GLO * k.GLO_A_M ** 2 / r2 / r3
    b = 5.0 * pz * pz / r2
    c = -k.MU_GLO / r3 - a * (1.0 - b)
    w = k.OMEGA_E_GLO
    w2 = w * w
    return (vx, vy, vz,
            (c + w2) * px + 2.0 * w * vy + acc[0],
            (c + w2) * py - 2.0 * w * vx + acc[1],
            (c - 2.0 * a) * pz + acc[2])


def _glo_step(x, h, acc):
    k1 = _glo_deriv(x, acc)
    k2 = _glo_deriv(tuple(xi + ki * h / 2.0 for xi, ki in zip(x, k1)), acc)
    k3 = _glo_deriv(tuple(xi + ki * h / 2.0 for xi, ki in zip(x, k2)), acc)
    k4 = _glo_deriv(tuple(xi + ki * h for xi, ki in zip(x, k3)), acc)
    return tuple(xi + (a1 + 2.0 * a2 + 2.0 * a3 + a4) * h / 6.0 for xi, a1, a2, a3, a4 in zip(x, k1, k2, k3, k4))


def _glo_step_vec(x: np.ndarray, h: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """One RK4 step for many states x (m, 6) of step h (m,) [s]."""

    def f(s):
        p, v = s[:, :3], s[:, 3:]
        r2 = np.einsum("ij,ij->i", p, p)
        r3 = r2 * np.sqrt(r2)
        a = 1.5 * k.GLO_J2 * k.MU_GLO * k.GLO_A_M ** 2 / r2 / r3
        b = 5.0 * p[:, 2] ** 2 / r2
        c = -k.MU_GLO / r3 - a * (1.0 - b)
        w = k.OMEGA_E_GLO
        out = np.empty_like(s)
        out[:, :3] = v
        out[:, 3] = (c + w * w) * p[:, 0] + 2.0 * w * v[:, 1] + acc[:, 0]
        out[:, 4] = (c + w * w) * p[:, 1] - 2.0 * w * v[:, 0] + acc[:, 1]
        out[:, 5] = (c - 2.0 * a) * p[:, 2] + acc[:, 2]
        return out

    hh = h[:, None]
    k1 = f(x)
    k2 = f(x + k1 * hh / 2.0)
    k3 = f(x + k2 * hh / 2.0)
    k4 = f(x + k3 * hh)
    return x + (k1 + 2.0 * k2 + 2.0 * k3 + k4) * hh / 6.0


class _GloGrid:
    """States of one GLONASS record at toe + i * 60 s, extended on demand in both directions."""

    __slots__ = ("rec", "fwd", "bwd")

    def __init__(self, rec: GlonassEphemeris):
        self.rec = rec
        x0 = tuple(rec.pos_ecef_m) + tuple(rec.vel_ecef_mps)
        self.fwd = [x0]     # fwd[i] at +i*60 s
        self.bwd = [x0]     # bwd[i] at -i*60 s

    def at(self, i: int):
        lst, h = (self.fwd, GLONASS_STEP_S) if i >= 0 else (self.bwd, -GLONASS_STEP_S)
        n = abs(i)
        acc = self.rec.acc_ecef_mps2
        while len(lst) <= n:
            lst.append(_glo_step(lst[-1], h, acc))
        return lst[n]


_GLO_GRIDS: dict[int, _GloGrid] = {}


def _glo_grid(rec: GlonassEphemeris) -> _GloGrid:
    g = _GLO_GRIDS.get(id(rec))
    if g is None or g.rec is not rec:
        if len(_GLO_GRIDS) > 4096:
            _GLO_GRIDS.clear()
        g = _GloGrid(rec)
        _GLO_GRIDS[id(rec)] = g
    return g


def _glonass_states(recs: list[GlonassEphemeris], t_ref: np.ndarray, dt_off: np.ndarray):
    m = len(recs)
    start = np.empty((m, 6))
    h = np.empty(m)
    acc = np.empty((m, 3))
    t_k = np.empty(m)
    tau = np.empty(m)
    gam = np.empty(m)
    for j, rec in enumerate(recs):
        dt = (float(t_ref[j]) - rec.toe_gps_s) + float(dt_off[j])
        t_k[j] = dt
        # Full 60 s steps towards t, then one partial step: the same sequence as RTKLIB's geph2pos.
        i = int(dt / GLONASS_STEP_S)
        start[j] = _glo_grid(rec).at(i)
        rem = dt - i * GLONASS_STEP_S
        h[j] = rem if abs(rem) > 1e-9 else 0.0
        acc[j] = rec.acc_ecef_mps2
        tau[j], gam[j] = rec.tau_n_s, rec.gamma_n
    x = _glo_step_vec(start, h, acc) if np.any(h != 0.0) else start
    clk = -tau + gam * t_k
    return x[:, :3], x[:, 3:], clk, gam


# --------------------------------------------------------------------------------------------------
# Public API
def satellite_states(nav: NavData, sats: Sequence[str], t_tx_gps_s, *, t_eph_gps_s=None) -> SatStates:
    """Satellite position, velocity and clock at transmit times.

    Args:
        nav: broadcast navigation data.
        sats: satellite ids (``"G05"``, ``"R12"``, ...).
        t_tx_gps_s: evaluation (transmit) time [s GPST], scalar or (n,).
        t_eph_gps_s: time used to select the ephemeris record, scalar or (n,) (default: the transmit time;
            RTKLIB selects by the reception time).

    Returns:
        SatStates in the ECEF frame of the evaluation instant (no Earth-rotation correction).
    """
    sats = list(sats)
    n = len(sats)
    t = np.broadcast_to(np.asarray(t_tx_gps_s, float), (n,)).astype(float)
    t_sel = t if t_eph_gps_s is None else np.broadcast_to(np.asarray(t_eph_gps_s, float), (n,))
    return _states(nav, sats, t, np.zeros(n), t_sel)


def _states(nav: NavData, sats: list[str], t_ref: np.ndarray, dt: np.ndarray, t_sel: np.ndarray) -> SatStates:
    """States at ``t_ref + dt`` (kept split for precision), records selected at ``t_sel``."""
    n = len(sats)
    out = SatStates.empty(n)
    if n == 0:
        return out
    t = t_ref + dt
    kep_i, kep_rows, glo_i, glo_recs = [], [], [], []
    for i, sat in enumerate(sats):
        ti = t[i]
        if not math.isfinite(ti):
            continue
        rec = select_ephemeris(nav, sat, t_sel[i])
        if rec is None:
            continue
        if sat[0] == "R":
            glo_i.append(i)
            glo_recs.append(rec)
        else:
            kep_i.append(i)
            kep_rows.append(_kepler_row(rec))
    if kep_i:
        idx = np.array(kep_i)
        rows = np.array(kep_rows)
        pos, vel, clk, drift = _kepler_states(rows, t_ref[idx], dt[idx])
        out.pos_ecef_m[idx] = pos
        out.vel_ecef_mps[idx] = vel
        out.clk_s[idx] = clk
        out.clk_drift_sps[idx] = drift
        out.tgd_s[idx] = rows[:, 24]
        out.ok[idx] = rows[:, 25] > 0.5
    if glo_i:
        idx = np.array(glo_i)
        pos, vel, clk, drift = _glonass_states(glo_recs, t_ref[idx], dt[idx])
        out.pos_ecef_m[idx] = pos
        out.vel_ecef_mps[idx] = vel
        out.clk_s[idx] = clk
        out.clk_drift_sps[idx] = drift
        out.ok[idx] = [_healthy(r) for r in glo_recs]
    return out


def transmit_states_from_code(nav: NavData, sats: Sequence[str], t_rx_gps_s: float,
                              code_m: np.ndarray) -> tuple[SatStates, np.ndarray]:
    """Satellite states at the transmit time implied by the pseudoranges (RTKLIB ``satposs``).

    ``t_tx = t_rx - P/c - dt_sv(t_rx - P/c)`` with the broadcast clock polynomial (no relativity), the
    ephemeris selected at the reception time. States are NOT rotated for Earth rotation: the caller
    does that once it knows the receiver position.

    Args:
        nav: broadcast navigation data.
        sats: satellite ids.
        t_rx_gps_s: reception time by the receiver clock [s GPST].
        code_m: (n,) pseudoranges [m] (NaN: not available -> ok False).

    Returns:
        (states at t_tx, t_tx [s GPST] per satellite (NaN where unavailable)). The states are computed
        from ``t_rx`` and the offset separately, so they do not suffer the 2.4e-7 s resolution of the
        returned float64 ``t_tx``.
    """
    sats = list(sats)
    return transmit_states_from_code_many(nav, [sats], [float(t_rx_gps_s)], [code_m])[0]


def _select_rows(nav: NavData, sats: list[str], t: np.ndarray) -> list:
    """:func:`select_ephemeris` of every (sats[i], t[i]), the same records: per satellite, the nearest-toe
    search of :func:`_nearest` for all its times at once (searchsorted on the sorted toe lists; the same
    float subtractions and comparisons)."""
    out: list = [None] * len(sats)
    by_sat: dict[str, list[int]] = {}
    for i, sat in enumerate(sats):
        by_sat.setdefault(sat, []).append(i)
    for sat, rows in by_sat.items():
        sys_ = sat[:1]
        recs = nav.glonass.get(sat) if sys_ == "R" else nav.kepler.get(sat)
        if not recs or sys_ not in MAX_DTOE_S:
            continue
        idx = _index(recs, sys_ == "E")
        tmax = MAX_DTOE_S[sys_]
        rows_a = np.array(rows, np.intp)
        tt = t[rows_a]
        pick = np.full(rows_a.size, -1, np.intp)
        pick_group = np.full(rows_a.size, -1, np.intp)
        unsorted = False
        for gi, (group, toes) in enumerate(idx.groups):
            todo = pick < 0
            if not todo.any():
                break
            toe_a = np.array(toes, float)
            if toe_a.size > 1 and not np.all(toe_a[1:] >= toe_a[:-1]):
                unsorted = True     # hand-made NavData: the binary searches may differ, select one by one
                break
            tq = tt[todo]
            best = np.full(tq.size, -1, np.intp)
            if sys_ == "E":
                # the last record strictly before t (bisect_right, then back over toes equal to t)
                i = np.searchsorted(toe_a, tq, side="left") - 1
                ic = np.maximum(i, 0)
                hit = (i >= 0) & ((tq - toe_a[ic]) <= tmax)
                best[hit] = i[hit]
            else:
                j = np.searchsorted(toe_a, tq, side="right")
                i = j - 1
                ic = np.maximum(i, 0)
                dt_b = tq - toe_a[ic]
                hit_b = (i >= 0) & (dt_b <= tmax)
                best[hit_b] = i[hit_b]
                best_dt = np.where(hit_b, dt_b, tmax)
                jc = np.minimum(j, toe_a.size - 1)
                dt_a = toe_a[jc] - tq
                # the last of a run of equal toe values after t
                last = np.searchsorted(toe_a, toe_a[jc], side="right") - 1
                hit_a = (j < toe_a.size) & (dt_a <= best_dt)
                best[hit_a] = last[hit_a]
            sel = np.flatnonzero(todo)
            found = best >= 0
            pick[sel[found]] = best[found]
            pick_group[sel[found]] = gi
        if unsorted:
            for r in rows:
                out[r] = select_ephemeris(nav, sat, t[r])
            continue
        for r, p_, g_ in zip(rows, pick.tolist(), pick_group.tolist()):
            if p_ >= 0:
                out[r] = idx.groups[g_][0][p_]
    return out


def transmit_states_from_code_many(nav: NavData, sats_list: Sequence[Sequence[str]], t_rx_list: Sequence[float],
                                   code_list: Sequence[np.ndarray]) -> list[tuple[SatStates, np.ndarray]]:
    """:func:`transmit_states_from_code` of many epochs at once, the same values to the last bit.

    The ephemeris is selected once per satellite and epoch (not twice per channel), the clock polynomial
    and the Kepler model run over all epochs together (elementwise operations; each epoch keeps its own
    Kepler iteration count, see :func:`_kepler_states`), GLONASS states one epoch at a time as before.

    Args:
        nav: broadcast navigation data.
        sats_list: satellite ids per epoch.
        t_rx_list: reception time per epoch by the receiver clock [s GPST].
        code_list: (n_j,) pseudoranges [m] per epoch.

    Returns:
        One (states, t_tx) per epoch, as :func:`transmit_states_from_code` returns them.
    """
    n_groups = len(sats_list)
    counts = np.fromiter((len(s) for s in sats_list), np.intp, n_groups)
    total = int(counts.sum())
    t_rx_g = np.fromiter((float(t) for t in t_rx_list), float, n_groups)
    t_rx = np.repeat(t_rx_g, counts)
    code = (np.concatenate([np.asarray(c, float).reshape(len(s)) for c, s in zip(code_list, sats_list)])
            if n_groups else np.zeros(0))
    dt_sv = -code / k.C_MPS
    sats_all: list = []
    for sats in sats_list:
        sats_all.extend(sats)
    recs = _select_rows(nav, sats_all, t_rx)
    kep_i = [i for i, r in enumerate(recs) if r is not None and not isinstance(r, GlonassEphemeris)]
    glo_i = [i for i, r in enumerate(recs) if isinstance(r, GlonassEphemeris)]
    # Broadcast clock polynomial without relativity, RTKLIB eph2clk/geph2clk with their two fixed-point
    # iterations: the same IEEE operations in the same order as the scalar form, elementwise.
    poly = np.full(total, np.nan)
    kep_rows = None
    if kep_i:
        ki = np.array(kep_i, np.intp)
        kep_rows = np.array([_kepler_row(recs[i]) for i in kep_i])
        toc, af0, af1, af2 = kep_rows[:, 1], kep_rows[:, 2], kep_rows[:, 3], kep_rows[:, 4]
        ts = tt = (t_rx[ki] - toc) + dt_sv[ki]
        for _ in range(2):
            tt = ts - (af0 + af1 * tt + af2 * tt * tt)
        poly[ki] = af0 + af1 * tt + af2 * tt * tt
    if glo_i:
        gi = np.array(glo_i, np.intp)
        toe = np.array([recs[i].toe_gps_s for i in glo_i], float)
        tau = np.array([recs[i].tau_n_s for i in glo_i], float)
        gam = np.array([recs[i].gamma_n for i in glo_i], float)
        ts = tt = (t_rx[gi] - toe) + dt_sv[gi]
        for _ in range(2):
            tt = ts - (-tau + gam * tt)
        poly[gi] = -tau + gam * tt
    dt_tx = dt_sv - poly
    # satellite states at t_rx + dt_tx (channels with a non-finite time or no record stay empty)
    out = SatStates.empty(total)
    fin = np.isfinite(t_rx + dt_tx)
    if kep_i:
        use = fin[ki]
        idx = ki[use]
        if idx.size:
            rows = kep_rows[use]
            grp = np.repeat(np.arange(n_groups), counts)[idx]
            g_counts = np.bincount(grp, minlength=n_groups)
            pos, vel, clk, drift = _kepler_states(rows, t_rx[idx], dt_tx[idx], g_counts[g_counts > 0])
            out.pos_ecef_m[idx] = pos
            out.vel_ecef_mps[idx] = vel
            out.clk_s[idx] = clk
            out.clk_drift_sps[idx] = drift
            out.tgd_s[idx] = rows[:, 24]
            out.ok[idx] = rows[:, 25] > 0.5
    if glo_i:
        bounds = np.concatenate([[0], np.cumsum(counts)])
        gsel = gi[fin[gi]]
        grp = np.searchsorted(bounds, gsel, side="right") - 1
        for g in np.unique(grp).tolist():
            idx = gsel[grp == g]
            g_recs = [recs[i] for i in idx.tolist()]
            pos, vel, clk, drift = _glonass_states(g_recs, t_rx[idx], dt_tx[idx])
            out.pos_ecef_m[idx] = pos
            out.vel_ecef_mps[idx] = vel
            out.clk_s[idx] = clk
            out.clk_drift_sps[idx] = drift
            out.ok[idx] = [_healthy(r) for r in g_recs]
    out.ok &= np.isfinite(dt_tx)
    t_tx = t_rx + dt_tx
    res = []
    a = 0
    for n in counts.tolist():
        b = a + n
        res.append((SatStates(out.pos_ecef_m[a:b].copy(), out.vel_ecef_mps[a:b].copy(), out.clk_s[a:b].copy(),
                              out.clk_drift_sps[a:b].copy(), out.tgd_s[a:b].copy(), out.ok[a:b].copy()),
                    t_tx[a:b].copy()))
        a = b
    return res


def transmit_states(nav: NavData, sats: Sequence[str], t_rx_gps_s: float, rx_pos_ecef_m,
                    rx_clock_s: float = 0.0) -> tuple[SatStates, np.ndarray]:
    """Satellite states for signals received at ``t_rx_gps_s`` by a receiver at a known position.

    Light-time iteration (no pseudorange needed, e.g. for simulation): the true reception time is
    ``t_rx - rx_clock_s``; the travel time tau solves ``tau = |R(tau) x_sat(t_rx_true - tau) - x_rx| / c``
    with R the Earth rotation during travel. Positions and velocities are returned rotated into the
    ECEF frame of the reception time.

    Args:
        nav: broadcast navigation data.
        sats: satellite ids.
        t_rx_gps_s: reception time by the receiver clock [s GPST].
        rx_pos_ecef_m: (3,) receiver position [m].
        rx_clock_s: receiver clock offset [s] (receiver time minus GPST).

    Returns:
        (states at the transmit time in the reception-time ECEF frame, travel time [s] per satellite).
    """
    sats = list(sats)
    n = len(sats)
    rx = np.asarray(rx_pos_ecef_m, float).reshape(3)
    t_ref = np.full(n, float(t_rx_gps_s))
    t_sel = t_ref - float(rx_clock_s)
    tau = np.full(n, 0.075)
    for _ in range(10):
        states = _states(nav, sats, t_ref, -float(rx_clock_s) - tau, t_sel)
        rot = sagnac_rotate(states.pos_ecef_m, tau)
        new_tau = np.linalg.norm(rot - rx, axis=1) / k.C_MPS
        done = np.all(~np.isfinite(new_tau) | (np.abs(new_tau - tau) < 1e-13))
        tau = np.where(np.isfinite(new_tau), new_tau, tau)
        if done:
            break
    states = _states(nav, sats, t_ref, -float(rx_clock_s) - tau, t_sel)
    states.pos_ecef_m = sagnac_rotate(states.pos_ecef_m, tau)
    states.vel_ecef_mps = sagnac_rotate(states.vel_ecef_mps, tau)
    tau = np.where(np.isfinite(states.pos_ecef_m[:, 0]), tau, np.nan)
    return states, tau
