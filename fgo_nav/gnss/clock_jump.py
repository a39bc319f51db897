"""Millisecond receiver-clock jumps: detection and repair (rover and base alike).

Receivers that do not steer their clock continuously (u-blox and other low-cost ones) let the clock bias grow
to about 1 ms and then step it back by exactly 1 ms. The time tags stay on the grid; the pseudoranges jump by
``c * 1 ms`` (about 300 km) at once, and the carrier phase either jumps with them or (common) does not. A
jump of the code alone is harmless to an estimator that breaks its clock chain (the code stays consistent
with the tag), but it makes code and phase disagree by 300 km: GLONASS single-difference phase, code-phase
slip checks and a clock state shared by code and phase all break.

Detection, between consecutive epochs (``dt`` up to ``max_gap_s``) and per satellite of the first band, by
code-Doppler consistency: ``r = dP - (-lambda (D_prev + D_now) / 2 dt)`` (the Doppler trapezoid predicts the
range-plus-clock change, including the clock drift), or, without Doppler, the second difference of the code.
A jump is declared when the median of ``r`` lies within ``tol_ms`` of a non-zero whole number of milliseconds
and at least ``min_agree`` of the satellites agree with it (a blunder on one satellite is not a clock jump).
Whether the phase jumped too is told by ``median(lambda dPhi - dP)``: about 0 when it jumped with the code,
about ``-c J`` when it did not.

Repair (:func:`repair_clock_jumps`), exact: after a jump ``J`` (cumulative over the jumps so far) the receiver
clock is ``dt + J`` and the tag, in receiver time, is ``t_true + dt + J``. Subtracting ``J`` from the tag,
``c J`` from every code and (where the phase jumped too) ``f J`` cycles from every phase gives observations
exactly as if the clock had not jumped: ``t_tag - P / c`` is still the true transmit time, so the satellite
states computed from the code do not move, and code and phase share one continuous clock. (Removing ``c J`` from
the code alone, keeping the tag, would move that transmit time by ``J``: metres of satellite motion.) The
price: repaired tags lie ``J`` (a few ms) off the epoch grid, which the pairing (nearest base epoch) and the
IMU interpolation do not mind. Estimators still break their clock chain on an undetected jump
(``GraphParams.clock_jump_m``, the EKF's clock restart).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from ..records import LLI_SLIP, ObsData
from .constants import C_MPS, carrier_frequency_hz

log = logging.getLogger(__name__)

MS_M = C_MPS * 1e-3


@dataclass(frozen=True)
class ClockJump:
    """A receiver clock jump between two epochs.

    Attributes:
        t_gps_s: first epoch after the jump [s].
        jump_ms: code jump in whole milliseconds (positive: the pseudoranges grew).
        phase_jumped: the carrier phase jumped with the code.
        n_sats: satellites that agreed.
    """

    t_gps_s: float
    jump_ms: int
    phase_jumped: bool
    n_sats: int


def _wavelengths(obs: ObsData, sats, band_index: int, glo_k: dict, cache: dict | None = None) -> np.ndarray:
    band = obs.bands[band_index]
    out = np.full(len(sats), np.nan)
    cache = {} if cache is None else cache
    for i, s in enumerate(sats):
        lam = cache.get((s, band_index))
        if lam is None:
            lam = np.nan
            try:
                k = glo_k.get(s) if s[0] == "R" else None
                if s[0] != "R" or k is not None:
                    lam = C_MPS / carrier_frequency_hz(s[0], band, k, obs.signals.get((s[0], band)))
            except (KeyError, ValueError):
                pass
            cache[(s, band_index)] = lam
        out[i] = lam
    return out


def _strictly_sorted(key: tuple, cache: dict) -> bool:
    hit = cache.get(key)
    if hit is None:
        hit = cache[key] = all(a < b for a, b in zip(key, key[1:]))
        if len(cache) > 4096:
            cache.clear()
    return hit


def _intersect(a_key: tuple, a: np.ndarray, b_key: tuple, b: np.ndarray, cache: dict):
    """``np.intersect1d(a, b, return_indices=True)``, the same arrays, without sorting when both are strictly
    sorted (sorted unique ids, as the readers give them): then the common ids are b's members of a, in b's
    order, each at its only index in a and in b."""
    if not (_strictly_sorted(a_key, cache) and _strictly_sorted(b_key, cache)):
        return np.intersect1d(a, b, return_indices=True)
    if a_key == b_key:
        idx = np.arange(len(b_key), dtype=np.intp)
        return b, idx, idx.copy()
    pos = {s: i for i, s in enumerate(a_key)}
    ib = [j for j, s in enumerate(b_key) if s in pos]
    ia = [pos[b_key[j]] for j in ib]
    ib_a = np.array(ib, np.intp)
    return b[ib_a], np.array(ia, np.intp), ib_a


def _median(v: np.ndarray) -> float:
    """``np.median`` of a 1-D array without NaN: the middle element or the mean of the two middle ones (the
    same order statistics, summed and halved as np.median does), without its overhead."""
    w = np.sort(v)
    m = w.size
    h = m // 2
    return float(w[h] if m % 2 else np.mean(w[h - 1:h + 1]))


def detect_clock_jumps(obs: ObsData, glo_k: dict | None = None, tol_ms: float = 0.05, min_agree: float = 0.75,
                       max_gap_s: float = 300.0) -> list[ClockJump]:
    """Millisecond clock jumps of one receiver (see the module docstring).

    Args:
        obs: observations of one receiver (epochs in time order).
        glo_k: GLONASS frequency numbers (satellite -> k); GLONASS satellites without one are not used.
        tol_ms: largest distance of the median code residual from a whole millisecond [ms].
        min_agree: share of the satellites whose residual must lie within ``tol_ms`` of the jump.
        max_gap_s: epochs farther apart are not compared.
    """
    glo_k = dict(obs.header.glonass_slots) | dict(glo_k or {})
    out: list[ClockJump] = []
    prev = None          # (sats array, code, phase, doppler, lli, t)
    prev_rate = None     # (sats, code rate) for the second-difference fallback
    tol_m = tol_ms * MS_M
    lam_cache: dict = {}
    sorted_cache: dict = {}
    lam_last: tuple = ((), None)
    for ep in obs.epochs:
        key = tuple(ep.sats)
        sats = np.asarray(ep.sats)
        code = np.asarray(ep.code_m, float)[:, 0]
        cur = (sats, code, np.asarray(ep.phase_cyc, float)[:, 0], np.asarray(ep.doppler_hz, float)[:, 0],
               np.asarray(ep.lli)[:, 0], float(ep.t_gps_s), key)
        if prev is None or not (0.0 < cur[5] - prev[5] <= max_gap_s):
            prev, prev_rate = cur, None
            continue
        dt = cur[5] - prev[5]
        common, ia, ib = _intersect(prev[6], prev[0], key, sats, sorted_cache)
        common_key = key if common is sats else tuple(common.tolist())
        if lam_last[0] != common_key:
            lam_last = (common_key, _wavelengths(obs, common, 0, glo_k, lam_cache))
        lam = lam_last[1]
        d_p = cur[1][ib] - prev[1][ia]
        pred = -lam * 0.5 * (prev[3][ia] + cur[3][ib]) * dt
        if prev_rate is not None:
            # fallback without Doppler: the previous code rate (second difference of the code)
            _, ja, jb = _intersect(prev_rate[2], prev_rate[0], common_key, common, sorted_cache)
            alt = np.full(common.size, np.nan)
            alt[jb] = prev_rate[1][ja] * dt
            pred = np.where(np.isfinite(pred), pred, alt)
        r = d_p - pred
        ok = np.isfinite(r)
        jumped = None
        if ok.sum() >= 2:
            med = _median(r[ok])
            j_ms = round(med / MS_M)
            if j_ms != 0 and abs(med - j_ms * MS_M) < tol_m:
                agree = np.abs(r[ok] - j_ms * MS_M) < tol_m
                if agree.mean() >= min_agree:
                    jumped = (j_ms, int(agree.sum()))
        if jumped is not None:
            j_ms, n_ag = jumped
            ph_ok = (np.isfinite(prev[2][ia]) & np.isfinite(cur[2][ib]) & np.isfinite(lam) & np.isfinite(d_p)
                     & ((cur[4][ib] & LLI_SLIP) == 0))
            phase_jumped = True
            if ph_ok.any():
                q = _median(lam[ph_ok] * (cur[2][ib][ph_ok] - prev[2][ia][ph_ok]) - d_p[ph_ok])
                phase_jumped = abs(q) < abs(q + j_ms * MS_M)
            out.append(ClockJump(cur[5], j_ms, phase_jumped, n_ag))
            # the code rate across the jump is meaningless: restart the second-difference fallback
            prev, prev_rate = cur, None
            continue
        prev_rate = (common, d_p / dt, common_key)
        prev = cur
    return out


def repair_clock_jumps(obs: ObsData, glo_k: dict | None = None, **detect_kw) -> tuple[ObsData, list[ClockJump]]:
    """Detect the clock jumps of ``obs`` and remove them exactly (tag, code and, where it jumped, phase; see the
    module docstring).

    Returns:
        (observations, jumps): a new :class:`ObsData` (epochs after a jump are new objects with new arrays;
        the others are shared with ``obs``) with a warning per jump, and the jumps found. ``obs`` itself is
        not modified.
    """
    jumps = detect_clock_jumps(obs, glo_k, **detect_kw)
    if not jumps:
        return obs, jumps
    glo_all = dict(obs.header.glonass_slots) | dict(glo_k or {})
    warnings = list(obs.warnings)
    for j in jumps:
        warnings.append(f"{obs.header.path}: receiver clock jump of {j.jump_ms:+d} ms at t={j.t_gps_s:.3f} "
                        f"({j.n_sats} satellites, phase {'jumped too' if j.phase_jumped else 'did not jump'}): "
                        "removed from tags, code and phase")
    log.warning("%s: %d receiver clock jump(s) of whole milliseconds detected and removed (%d with the phase not "
                "following); the repaired epoch tags lie the cumulative jump off the grid", obs.header.path,
                len(jumps), sum(not j.phase_jumped for j in jumps))
    t_j = np.array([j.t_gps_s for j in jumps])
    code_ms = np.cumsum([j.jump_ms for j in jumps])
    phase_ms = np.cumsum([j.jump_ms if j.phase_jumped else 0 for j in jumps])
    epochs = []
    lam_cache: dict = {}
    lam_sat: dict = {}
    for ep in obs.epochs:
        k = int(np.searchsorted(t_j, ep.t_gps_s, side="right")) - 1
        if k < 0:
            epochs.append(ep)
            continue
        code = np.asarray(ep.code_m, float) - code_ms[k] * MS_M
        phase = np.asarray(ep.phase_cyc, float)
        if phase_ms[k]:
            key = tuple(ep.sats)
            lam = lam_cache.get(key)
            if lam is None:
                lam = np.column_stack([_wavelengths(obs, ep.sats, b, glo_all, lam_sat)
                                       for b in range(len(obs.bands))])
                lam_cache = {key: lam}
            phase = phase - phase_ms[k] * MS_M / lam
        epochs.append(dataclasses.replace(ep, t_gps_s=float(ep.t_gps_s) - code_ms[k] * 1e-3, code_m=code,
                                          phase_cyc=phase))
    return dataclasses.replace(obs, epochs=epochs, warnings=warnings), jumps


__all__ = ["ClockJump", "detect_clock_jumps", "repair_clock_jumps"]
