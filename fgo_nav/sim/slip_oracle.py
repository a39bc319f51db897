"""What any estimator could repair: an oracle bound on exact cycle-slip repairs in a simulated campaign.

The acceptance of the cycle-slip repair counts the detected slips on epochs with >= 5 slip-free satellites that
are repaired to the exact integer. Inside a reflection the phase carries the reflected path's excess length
(:mod:`.environment`: ``2 d_opp cos(el) |sin(az - psi)|`` plus a constant), which steps when the vehicle passes a
block boundary of the opposite row or turns. A slip at such a step is the integer plus an unknown fraction of the
step; a slip at a reflection onset or end carries the whole unknown excess path. This module re-simulates a
campaign to recover the truth the files do not hold (the excess path per satellite and epoch) and classifies each
slip:

* ``direct``: line of sight at both epochs of the slip interval;
* ``onset/end``: reflected at one epoch only (the excess path appears or vanishes: not determinable);
* ``steady-nostep``: reflected at both epochs, excess path unchanged (< ``step_tol_cyc``);
* ``steady-step`` / ``steady-step-turn``: reflected at both epochs across a wall step (with a heading change of
  more than 1 deg for ``-turn``).

Its oracle is generous: it knows the receiver's geometry and clock exactly, the phase noise model of the simulator
(white plus Gauss-Markov multipath, both scaled with C/N0), where the excess path steps and the reflection law.
For a ``direct`` or ``steady-nostep`` slip it takes the longest window around the slip (at most ``max_half``
intervals each side) with no excess-path change, no other slip, no gap and the same reflection state, and computes
the generalised least-squares precision of the level change at the slip (:func:`level_change_sd`). For a step it
adds the same-side reflected witnesses (slip-free at the slip interval) and estimates the opposite setbacks before
and after with the slip (:func:`step_slip_sd`). A slip counts as repairable when that precision reaches the
detector's success-rate test (``2 Phi(0.5 / sd) - 1 >= min_success``): no estimator of the same validation standard
could decide more. :func:`budget_bound` relaxes the standard to the acceptance's own: the most exact repairs in
expectation when the wrong ones may reach 0.5 % of the slips. Used by ``benchmarks/bench_slip_bound.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import campaign as _campaign
from . import environment as _env

CLASSES = ("direct", "onset/end", "steady-nostep", "steady-step", "steady-step-turn")


def sd_for_success(min_success: float) -> float:
    """Largest float sigma [cycles] whose rounding success rate ``2 Phi(0.5 / sd) - 1`` reaches ``min_success``."""
    from scipy.stats import norm

    return 0.5 / float(norm.ppf(0.5 * (1.0 + min_success)))


def level_change_sd(sigma_white_cyc: np.ndarray, sigma_mp_cyc: np.ndarray, tau_epochs: float,
                    n_before: int) -> float:
    """Precision [cycles] of a level change in a phase series of white noise plus Gauss-Markov multipath.

    The series ``y_j = c + s [j >= n_before] + w_j + m_j`` (unknown level ``c`` and step ``s``; ``w`` white with
    sd ``sigma_white_cyc[j]``, ``m`` a unit Gauss-Markov process of correlation time ``tau_epochs`` scaled by
    ``sigma_mp_cyc[j]``) is solved by generalised least squares; returns the sd of ``s``.

    Args:
        sigma_white_cyc: (n,) white-noise sd per epoch [cycles].
        sigma_mp_cyc: (n,) multipath sd per epoch [cycles].
        tau_epochs: multipath correlation time [epochs].
        n_before: number of epochs before the step (1 <= n_before < n).
    """
    sw = np.asarray(sigma_white_cyc, float)
    sm = np.asarray(sigma_mp_cyc, float)
    n = sw.size
    if not 1 <= n_before < n:
        raise ValueError(f"n_before {n_before} outside 1..{n - 1}")
    j = np.arange(n)
    cov = _gm_cov(sw, sm, tau_epochs)
    x = np.column_stack([np.ones(n), (j >= n_before).astype(float)])
    info = x.T @ np.linalg.solve(cov, x)
    return float(math.sqrt(np.linalg.inv(info)[1, 1]))


def interval_slip_sd(cov_epoch_cyc2: np.ndarray, theta_var_cyc2: np.ndarray, k: int) -> float:
    """Precision [cycles] of a slip from a window of time-differenced phases with an imperfect displacement.

    The window's epoch noise has covariance ``cov_epoch_cyc2`` (n, n); its n - 1 interval floats are the epoch
    differences plus each interval's displacement error, independent across intervals with variance
    ``theta_var_cyc2`` (n - 1,) (the receiver's displacement and clock change, as seen along this satellite's line of
    sight). The slip sits in interval ``k`` (0-based, between epochs k and k + 1); returns the sd of its GLS
    estimate. With ``theta_var_cyc2 = 0`` this is :func:`level_change_sd`.
    """
    n = cov_epoch_cyc2.shape[0]
    d = np.zeros((n - 1, n))
    d[np.arange(n - 1), np.arange(n - 1)] = -1.0
    d[np.arange(n - 1), np.arange(1, n)] = 1.0
    cov = d @ cov_epoch_cyc2 @ d.T + np.diag(np.asarray(theta_var_cyc2, float))
    e = np.zeros(n - 1)
    e[k] = 1.0
    return float(1.0 / math.sqrt(e @ np.linalg.solve(cov, e)))


def _gm_cov(sw: np.ndarray, sm: np.ndarray, tau_epochs: float) -> np.ndarray:
    j = np.arange(sw.size)
    return np.diag(sw**2) + sm[:, None] * np.exp(-np.abs(j[:, None] - j[None]) / tau_epochs) * sm[None]


def step_slip_sd(own_sd: float, own_coef: np.ndarray, witness_sd: list, witness_coef: list) -> float:
    """Precision [cycles] of a slip at a wall step, with the step estimated from same-side witnesses.

    Each channel's jump at the interval is ``N [own] + coef . (d_before, d_after)`` plus its level-change noise;
    ``coef`` [cycles/m] is the reflection law's derivative (``+-2 cos(el) |sin(az - psi)| / lambda`` at either
    epoch). Returns ``inf`` when the witnesses do not determine both setbacks.
    """
    rows = [np.r_[1.0, own_coef]] + [np.r_[0.0, c] for c in witness_coef]
    w = np.array([own_sd] + list(witness_sd), float) ** -2
    x = np.array(rows)
    info = x.T @ (w[:, None] * x)
    if len(rows) < 3 or np.linalg.cond(info) > 1e12:
        return math.inf
    return float(math.sqrt(np.linalg.inv(info)[0, 0]))


@dataclass
class OracleTruth:
    """A re-simulated campaign with the rover's visibility (excess path per satellite and epoch)."""

    result: object              # campaign.CampaignResult
    nlos: np.ndarray            # (n_ep, n_sat)
    delay_m: np.ndarray         # (n_ep, n_sat) excess path of the reflection (0 in line of sight)
    el_rad: np.ndarray
    az_rad: np.ndarray
    heading_rad: np.ndarray     # (n_ep,)


def resimulate(campaign_dir) -> OracleTruth:
    """Re-run the simulation of a ``fgo-nav simulate`` folder and recover the rover's visibility.

    Raises:
        ValueError: the folder has no ``[simulation]`` scenario/seed, or the re-simulated slips differ from its
            events.csv (a different simulator version or parameters).
    """
    from fgo_nav.config import load_config
    from fgo_nav.slip_report import read_events

    d = Path(campaign_dir)
    cfg = load_config(d / "config.toml")
    sim = cfg.simulation or {}
    if "scenario" not in sim or "seed" not in sim:
        raise ValueError(f"{d / 'config.toml'}: no [simulation] scenario/seed: not a simulated campaign")
    with open(d / "truth_gnss.csv") as fh:
        n_ep = sum(1 for _ in fh) - 1
    dt = float(sim.get("epoch_interval_s", 1.0))
    rec = {}
    orig = _env.evaluate_visibility

    def capture(el, az, heading, s_route, buildings, *args, **kw):
        vis = orig(el, az, heading, s_route, buildings, *args, **kw)
        rec.setdefault("rover", (vis, el, az, heading))   # the rover is simulated first
        return vis

    _env.evaluate_visibility = capture
    try:
        res = _campaign.run_campaign(str(sim["scenario"]), int(sim["seed"]), (n_ep - 1) * dt)
    finally:
        _env.evaluate_visibility = orig
    vis, el, az, heading = rec["rover"]
    rv = res.rover
    got = sorted((round(float(rv.t_tag_gps_s[k]), 3), rv.sats[ch], int(size)) for ch, k, size, _f in rv.arcs[0].slips)
    want = sorted((round(ev["t_start"], 3), ev["sat"], int(ev["size"])) for ev in read_events(d / "events.csv")
                  if ev["type"] == "slip" and ev["receiver"] == "rover" and ev["band"] == _first_band(res))
    if got != want:
        raise ValueError(f"{d}: re-simulated rover slips differ from events.csv ({len(got)} vs {len(want)}): "
                         "simulated with another version or parameters")
    return OracleTruth(res, np.asarray(vis.nlos), np.asarray(vis.nlos_delay_m), el, az, np.asarray(heading))


def _first_band(res) -> str:
    return res.params.frequencies[0]


def bound(truth: OracleTruth, slips: list, *, min_success: float = 0.999, max_half: int = 30,
          step_tol_cyc: float = 0.05, pred_sigma_m: float | None = None) -> list:
    """Class and oracle precision of each slip.

    Args:
        truth: :func:`resimulate`'s result.
        slips: dicts with ``sat``, ``k`` (epoch index of the slip interval's end), ``k0`` (its start), on the
            first band.
        min_success: the success-rate standard of a repair.
        max_half: longest window on each side [intervals].
        step_tol_cyc: excess-path change below which an interval counts as step-free [cycles].
        pred_sigma_m: None: the oracle knows the receiver's displacement and clock change exactly. A value [m]:
            it estimates them per interval from the other channels whose phases are continuous in metres
            (line of sight at both epochs, or reflected without an excess-path change, and slip-free) plus an
            inertial prediction of that sd per axis, independent across intervals (the aiding of
            :func:`fgo_nav.slip_report.run_on_simulation`); the error of that estimate along the slip's line of
            sight enters each interval float.

    Returns:
        one dict per slip: ``cls``, ``sd_cyc`` (inf when not determinable), ``repairable`` (at ``min_success``),
        ``success`` (the rounding success rate at ``sd_cyc``).
    """
    rv, p = truth.result.rover, truth.result.params
    si = {s: i for i, s in enumerate(rv.sats)}
    lam = rv.wavelength_m[:, 0]
    cn0 = rv.cn0_dbhz[..., 0]
    ok = np.isfinite(rv.phase_cyc[..., 0])
    n_ep = ok.shape[0]
    nl, delay = truth.nlos, truth.delay_m
    slip_k: dict[int, set] = {}
    for ch, k, _size, _f in rv.arcs[0].slips:
        slip_k.setdefault(ch, set()).add(k)
    sd_max = sd_for_success(min_success)
    tau = p.multipath_tau_s / p.epoch_interval_s
    sc_all = 10.0 ** (-(np.nan_to_num(cn0, nan=0.0) - 45.0) / 20.0)
    sw_all = p.rover_phase_sigma_m * sc_all                    # [m]
    sm_all = p.multipath_phase_m * sc_all
    rho = math.exp(-1.0 / tau)
    ce, se = np.cos(truth.el_rad), np.sin(truth.el_rad)
    los_enu = np.stack([ce * np.sin(truth.az_rad), ce * np.cos(truth.az_rad), se], axis=-1)
    info_cache: dict[int, tuple] = {}

    def interval_info(j):
        """Normal matrix of the displacement/clock (E, N, U, clock [m]) at interval (j-1, j) from the continuous
        channels and the prediction; with each channel's own row, to take it out again."""
        if j not in info_cache:
            cont = (ok[j - 1] & ok[j] & (nl[j - 1] == nl[j])
                    & (np.abs(delay[j] - delay[j - 1]) / lam < step_tol_cyc))
            cont &= np.array([j not in slip_k.get(c, ()) for c in range(cont.size)])
            var = (sw_all[j - 1] ** 2 + sw_all[j] ** 2 + sm_all[j - 1] ** 2 + sm_all[j] ** 2
                   - 2.0 * rho * sm_all[j - 1] * sm_all[j])
            h = np.nan_to_num(np.concatenate([-los_enu[j], np.ones((lam.size, 1))], axis=1))
            w = np.where(cont, 1.0 / np.where(cont, var, 1.0), 0.0)
            m = (h * w[:, None]).T @ h + np.diag([pred_sigma_m**-2] * 3 + [0.0])
            info_cache[j] = (m, h, w)
        return info_cache[j]

    def theta_var_cyc2(ch, j):
        if pred_sigma_m is None:
            return 0.0
        m, h, w = interval_info(j)
        m = m - w[ch] * np.outer(h[ch], h[ch])
        if np.linalg.cond(m) > 1e12:
            return math.inf
        return float(h[ch] @ np.linalg.solve(m, h[ch])) / lam[ch] ** 2

    def window_sd(ch, k, allow_step):
        def good(j):
            return (ok[j - 1, ch] and ok[j, ch] and nl[j, ch] == nl[k, ch] and nl[j - 1, ch] == nl[k, ch]
                    and ((j == k and allow_step) or abs(delay[j, ch] - delay[j - 1, ch]) / lam[ch] < step_tol_cyc)
                    and (j == k or j not in slip_k.get(ch, ())))
        if not good(k):
            return None
        a = k - 1
        while a >= 1 and k - a < max_half and good(a):
            a -= 1
        b = k
        while b + 1 < n_ep and b + 1 - k < max_half and good(b + 1):
            b += 1
        idx = np.arange(a, b + 1)
        cov = _gm_cov(sw_all[idx, ch] / lam[ch], sm_all[idx, ch] / lam[ch], tau)
        tv = np.array([theta_var_cyc2(ch, int(j)) for j in idx[1:]])
        if not np.all(np.isfinite(tv)):
            return None
        return interval_slip_sd(cov, tv, k - a - 1)

    out = []
    for s in slips:
        i, k, k0 = si[s["sat"]], int(s["k"]), int(s["k0"])
        if not nl[k0, i] and not nl[k, i]:
            cls = "direct"
        elif nl[k0, i] != nl[k, i]:
            cls = "onset/end"
        elif abs(delay[k, i] - delay[k0, i]) / lam[i] < step_tol_cyc:
            cls = "steady-nostep"
        else:
            dpsi = abs(math.degrees(math.remainder(float(truth.heading_rad[k] - truth.heading_rad[k0]), 2 * math.pi)))
            cls = "steady-step-turn" if dpsi > 1.0 else "steady-step"
        sd = math.inf
        if cls in ("direct", "steady-nostep"):
            sd = window_sd(i, k, False) or math.inf
        elif cls.startswith("steady-step"):
            al0 = truth.az_rad[k0] - truth.heading_rad[k0]
            al1 = truth.az_rad[k] - truth.heading_rad[k]

            def coef(ch, k0=k0, k=k, al0=al0, al1=al1):
                return np.array([-2.0 * math.cos(truth.el_rad[k0, ch]) * abs(math.sin(al0[ch])),
                                 2.0 * math.cos(truth.el_rad[k, ch]) * abs(math.sin(al1[ch]))]) / lam[ch]
            own = window_sd(i, k, True)
            if own is not None:
                wsd, wco = [], []
                for j in range(len(rv.sats)):
                    if (j == i or not (nl[k0, j] and nl[k, j]) or np.sign(math.sin(al0[j])) != np.sign(math.sin(al0[i]))
                            or np.sign(math.sin(al1[j])) != np.sign(math.sin(al1[i])) or k in slip_k.get(j, ())):
                        continue
                    sj = window_sd(j, k, True)
                    if sj is not None:
                        wsd.append(sj)
                        wco.append(coef(j))
                sd = step_slip_sd(own, coef(i), wsd, wco)
        out.append({"cls": cls, "sd_cyc": sd, "repairable": sd <= sd_max, "success": success_rate(sd)})
    return out


def success_rate(sd_cyc: float) -> float:
    """Probability that rounding a float of sd ``sd_cyc`` [cycles] gives the right integer (0 for inf)."""
    return 0.0 if not math.isfinite(sd_cyc) else math.erf(0.5 / (sd_cyc * math.sqrt(2.0)))


def budget_bound(success: list, n: int, wrong_share: float = 0.005) -> float:
    """Largest expected number of exact repairs among ``n`` slips when the expected wrong integers may not exceed
    ``wrong_share * n``: the slips are repaired in order of decreasing success rate while the budget lasts."""
    total, wrong = 0.0, 0.0
    for p in sorted(success, reverse=True):
        if p <= 0.0 or wrong + (1.0 - p) > wrong_share * n:
            break
        total += p
        wrong += 1.0 - p
    return total
