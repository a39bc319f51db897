"""Epoch-wise weighted least squares: ``standalone`` (code + Doppler, one clock per constellation) and ``dgnss``
(rover-base single-differenced code + rover Doppler). Also the initialiser of the later estimators.

Code model (standalone): P + c dt_sat - I - T = |r_sat - r| + c dt_sys. Single difference (dgnss):
(P_r + c dt_sat,r) - (P_b + c dt_sat,b) - |r_sat,b - r_b| = |r_sat,r - r| + c dt_rb,sys (atmosphere cancels over
the short baseline). Doppler: -lambda D + e.v_sat - c ddt_sat + Sagnac rate = e.v_r... solved for velocity and one
clock drift. Outliers: global chi-square test of the weighted residuals, then removal of the largest normalised
residual (w-test), repeated while the test fails.
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy import stats

from ..frames import ecef_R_enu
from ..gnss.constants import C_MPS, OMEGA_E_RADPS
from ..gnss.geodesy import ecef_to_enu_rotation, ecef_to_geodetic, elevation_azimuth
from ..gnss.weighting import measurement_sigma, usable_mask
from ..records import GnssEpoch, Solution

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SppParams:
    """Args:
        code_sigma_m: zenith, strong-signal code sigma (undifferenced) [m].
        doppler_sigma_mps: zenith, strong-signal Doppler sigma [m/s].
        elevation_mask_deg, cn0_mask_dbhz, t_elev_deg: the paper's masks and weighting.
        pfa_global: false-alarm probability of the residual chi-square test.
        max_rejections: cap on removed measurements per epoch.
        min_extra_dof: redundancy required before testing.
    """

    code_sigma_m: float = 1.0
    doppler_sigma_mps: float = 0.1
    elevation_mask_deg: float = 10.0
    cn0_mask_dbhz: float = 35.0
    t_elev_deg: float = 25.0
    cn0_ref_dbhz: float = 45.0
    pfa_global: float = 0.01
    max_rejections: int = 8
    max_iterations: int = 10
    glonass_icb_slope: bool = True


@dataclass
class EpochFix:
    pos_ecef_m: np.ndarray
    clocks_m: dict
    cov_pos_m2: np.ndarray
    vel_ecef_mps: np.ndarray | None
    drift_mps: float
    n_used: int
    rejected: int
    rejected_doppler: int


@functools.lru_cache(maxsize=4096)
def _chi2_threshold(pfa: float, dof: int) -> float:
    """``stats.chi2.ppf(1 - pfa, dof)``, memoised: scipy's ppf costs ~0.2 ms a call, two or more calls an
    epoch, over a handful of distinct (pfa, dof) pairs."""
    return float(stats.chi2.ppf(1.0 - pfa, dof))


def _wls(h, y, sigma):
    w = 1.0 / sigma
    hw = h * w[:, None]
    yw = y * w
    try:
        n_mat = hw.T @ hw
        cov = np.linalg.inv(n_mat)
    except np.linalg.LinAlgError:
        return None, None
    return cov @ (hw.T @ yw), cov


def _solve_position(sat_pos, meas, sigma, systems, x0, p: SppParams, glo_k=None):
    """Iterated WLS for position + per-system clocks with residual-based outlier rejection.

    ``meas`` is the corrected range measurement (what |sat - r| + c dt_sys should equal). With GLONASS frequency
    numbers ``glo_k`` and at least three distinct ones in use, a GLONASS code inter-channel-bias slope b_ICB [m per
    frequency number] is estimated as well (the paper's Eq. 7: b_r + k b_ICB, b_r riding on the GLONASS clock):
    low-cost receivers show metres of GLONASS code ICBs that otherwise bias the position.
    """
    keep = np.isfinite(meas) & np.all(np.isfinite(sat_pos), axis=1) & np.isfinite(sigma)
    rejected = 0
    while True:
        idx = np.flatnonzero(keep)
        usys = sorted(set(systems[idx].tolist()))
        kcol = None
        if glo_k is not None and p.glonass_icb_slope:
            glo = systems[idx] == "R"
            if len(set(glo_k[idx][glo].tolist())) >= 3:
                kcol = np.where(glo, glo_k[idx], 0).astype(float)
        m = 3 + len(usys) + (kcol is not None)
        if idx.size < m:
            return None, rejected
        sidx = np.array([usys.index(s) for s in systems[idx]])
        x = np.array(x0, float)
        clk = np.zeros(len(usys))
        icb = 0.0
        # initial clocks from the mean residual
        rho0 = np.linalg.norm(sat_pos[idx] - x, axis=1)
        for k in range(len(usys)):
            clk[k] = np.median((meas[idx] - rho0)[sidx == k])
        cov = None
        for _ in range(p.max_iterations):
            d = sat_pos[idx] - x
            rho = np.linalg.norm(d, axis=1)
            e = d / rho[:, None]
            res = meas[idx] - (rho + clk[sidx] + (icb * kcol if kcol is not None else 0.0))
            h = np.zeros((idx.size, m))
            h[:, :3] = -e
            h[np.arange(idx.size), 3 + sidx] = 1.0
            if kcol is not None:
                h[:, -1] = kcol
            dx, cov = _wls(h, res, sigma[idx])
            if dx is None:
                return None, rejected
            x = x + dx[:3]
            clk = clk + dx[3:3 + len(usys)]
            if kcol is not None:
                icb += dx[-1]
            if np.linalg.norm(dx[:3]) < 1e-4:
                break
        d = sat_pos[idx] - x
        rho = np.linalg.norm(d, axis=1)
        e = d / rho[:, None]
        res = meas[idx] - (rho + clk[sidx] + (icb * kcol if kcol is not None else 0.0))
        dof = idx.size - m
        if dof <= 0 or rejected >= p.max_rejections:
            break
        h = np.zeros((idx.size, m))
        h[:, :3] = -e
        h[np.arange(idx.size), 3 + sidx] = 1.0
        if kcol is not None:
            h[:, -1] = kcol
        sq = np.sum((res / sigma[idx]) ** 2)
        if sq <= _chi2_threshold(p.pfa_global, int(dof)):
            break
        # normalised residuals (w-test): r_i / sqrt(Q_rr,ii), Q_rr = R - H P H^T
        w = 1.0 / sigma[idx]
        hw = h * w[:, None]
        qrr = 1.0 - np.einsum("ij,jk,ik->i", hw, cov, hw)
        tw = np.abs(res * w) / np.sqrt(np.maximum(qrr, 1e-9))
        keep[idx[int(np.argmax(tw))]] = False
        rejected += 1
    return (x, dict(zip(usys, clk)), cov[:3, :3], idx), rejected


def _solve_velocity(g: GnssEpoch, x: np.ndarray, use: np.ndarray, p: SppParams):
    """Doppler WLS for the antenna's ECEF velocity and the rover clock drift [m/s]."""
    lam = g.wavelength_m
    dop = g.doppler_hz
    ok = use & np.isfinite(dop)
    if np.sum(ok) < 4:
        return None, 0.0, 0
    s = g.sat_pos_ecef_m[ok]
    vs = g.sat_vel_ecef_mps[ok]
    d = s - x
    e = d / np.linalg.norm(d, axis=1)[:, None]
    # measured range rate, satellite clock drift removed
    rr = -lam[ok] * dop[ok] + C_MPS * g.sat_clk_drift_sps[ok]
    # model: e.(vs - v) + Sagnac-rate + drift; Sagnac rate uses v in the small term (set v=0 there)
    sag = OMEGA_E_RADPS / C_MPS * (vs[:, 1] * x[0] - vs[:, 0] * x[1])
    y = rr - np.sum(e * vs, axis=1) - sag
    h = np.hstack([-e, np.ones((e.shape[0], 1))])
    sigma = measurement_sigma(p.doppler_sigma_mps, g.el_rad[ok], g.cn0_dbhz[ok], p.t_elev_deg, p.cn0_ref_dbhz)
    keep = np.ones(len(y), bool)
    rej = 0
    sol = None
    while np.sum(keep) >= 4:
        sol, cov = _wls(h[keep], y[keep], sigma[keep])
        if sol is None:
            return None, 0.0, rej
        res = y[keep] - h[keep] @ sol
        dof = int(np.sum(keep)) - 4
        if dof <= 0 or rej >= p.max_rejections:
            break
        if np.sum((res / sigma[keep]) ** 2) <= _chi2_threshold(p.pfa_global, dof):
            break
        kidx = np.flatnonzero(keep)
        keep[kidx[int(np.argmax(np.abs(res / sigma[keep])))]] = False
        rej += 1
    if sol is None:
        return None, 0.0, rej
    return sol[:3], float(sol[3]), rej


def _mask(g: GnssEpoch, p: SppParams) -> np.ndarray:
    return g.sat_ok & usable_mask(g.el_rad, g.cn0_dbhz, p.elevation_mask_deg, p.cn0_mask_dbhz)


def standalone_epoch(g: GnssEpoch, x0, p: SppParams) -> EpochFix | None:
    use = _mask(g, p)
    meas = g.code_m + C_MPS * g.sat_clk_s - g.iono_m - g.tropo_m
    meas = np.where(use, meas, np.nan)
    sigma = measurement_sigma(p.code_sigma_m, g.el_rad, g.cn0_dbhz, p.t_elev_deg, p.cn0_ref_dbhz)
    res, rej = _solve_position(g.sat_pos_ecef_m, meas, sigma, g.systems, x0, p, g.glo_freq_num)
    if res is None:
        return None
    x, clocks, cov, idx = res
    v, drift, rejd = _solve_velocity(g, x, use, p)
    return EpochFix(x, clocks, cov, v, drift, idx.size, rej, rejd)


def dgnss_epoch(g: GnssEpoch, x0, p: SppParams) -> EpochFix | None:
    if not g.has_base:
        return None
    use = _mask(g, p) & np.isfinite(g.base_code_m) & np.all(np.isfinite(g.base_sat_pos_ecef_m), axis=1)
    rho_b = np.linalg.norm(g.base_sat_pos_ecef_m - g.base_pos_ecef_m, axis=1)
    atm_r = g.iono_m + g.tropo_m
    atm_b = np.zeros(g.n) if g.base_tropo_m is None else g.base_iono_m + g.base_tropo_m
    sd = (g.code_m + C_MPS * g.sat_clk_s - atm_r) - (g.base_code_m + C_MPS * g.base_sat_clk_s - atm_b) + rho_b
    meas = np.where(use, sd, np.nan)
    sigma = np.sqrt(2.0) * measurement_sigma(p.code_sigma_m, g.el_rad, g.cn0_dbhz, p.t_elev_deg, p.cn0_ref_dbhz)
    res, rej = _solve_position(g.sat_pos_ecef_m, meas, sigma, g.systems, x0, p, g.glo_freq_num)
    if res is None:
        return None
    x, clocks, cov, idx = res
    v, drift, rejd = _solve_velocity(g, x, _mask(g, p), p)
    return EpochFix(x, clocks, cov, v, drift, idx.size, rej, rejd)


def _solve_all(epochs: list[GnssEpoch], p: SppParams, fn, mode: str, quality: int, fallback=None) -> Solution:
    t0 = time.perf_counter()
    n = len(epochs)
    sol = Solution.empty(n, mode=mode, solver="wls")
    x_prev = None
    rej_code = rej_dop = 0
    lat = []
    for k, g in enumerate(epochs):
        te = time.perf_counter()
        sol.t_gps_s[k] = g.t_gps_s
        x0 = x_prev
        if x0 is None:
            x0 = _seed_position(g)
        if x0 is None:
            continue
        fix = fn(g, x0, p)
        q = quality
        if fix is None and fallback is not None:
            fix = fallback(g, x0, p)
            q = 5
        lat.append(time.perf_counter() - te)
        if fix is None:
            continue
        x_prev = fix.pos_ecef_m
        sol.pos_ecef_m[k] = fix.pos_ecef_m
        lat_, lon_, _ = _geodetic(fix.pos_ecef_m)
        r = ecef_to_enu_rotation(lat_, lon_)
        if fix.vel_ecef_mps is not None:
            sol.vel_enu_mps[k] = r @ fix.vel_ecef_mps
        cov_enu = r @ fix.cov_pos_m2 @ r.T
        sol.std_enu_m[k] = np.sqrt(np.maximum(np.diag(cov_enu), 0.0))
        first = sorted(fix.clocks_m)[0] if fix.clocks_m else None
        sol.clock_m[k] = fix.clocks_m.get("G", fix.clocks_m.get(first, np.nan)) if first else np.nan
        sol.n_sats[k] = fix.n_used
        sol.quality[k] = q
        rej_code += fix.rejected
        rej_dop += fix.rejected_doppler
    sol.runtime_s = time.perf_counter() - t0
    sol.epoch_latency_s = np.array(lat) if lat else None
    sol.stats["outliers_rejected"] = {"code": rej_code, "phase": 0, "doppler": rej_dop}
    return sol


def _geodetic(pos_ecef_m):
    """:func:`ecef_to_geodetic` of one point (the same values, ~8x faster: pairing's scalar form)."""
    from ..gnss.pairing import _geodetic_point

    p = np.asarray(pos_ecef_m, float)
    if p.shape == (3,) and np.isfinite(p).all():
        return tuple(np.float64(v) for v in _geodetic_point(*p.tolist()))
    return ecef_to_geodetic(p)


def _seed_position(g: GnssEpoch):
    from ..gnss.pairing import rough_position

    meas = g.code_m + C_MPS * g.sat_clk_s
    x, _ = rough_position(np.where(g.sat_ok[:, None], g.sat_pos_ecef_m, np.nan), np.where(g.sat_ok, meas, np.nan),
                          g.systems)
    return x


def solve_standalone(epochs: list[GnssEpoch], params: SppParams = SppParams()) -> Solution:
    """Epoch-wise standalone solution (quality 5)."""
    return _solve_all(epochs, params, standalone_epoch, "standalone", 5)


def solve_dgnss(epochs: list[GnssEpoch], params: SppParams = SppParams()) -> Solution:
    """Epoch-wise DGNSS (quality 4); epochs without a usable base fall back to standalone (quality 5)."""
    return _solve_all(epochs, params, dgnss_epoch, "dgnss", 4, fallback=standalone_epoch)


def velocity_ecef_to_enu(pos_ecef_m, vel_ecef_mps):
    return (ecef_R_enu(pos_ecef_m).T @ vel_ecef_mps)


__all__ = ["SppParams", "solve_standalone", "solve_dgnss", "standalone_epoch", "dgnss_epoch", "elevation_azimuth"]
