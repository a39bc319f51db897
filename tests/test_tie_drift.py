"""Variance of the graph-level slip-repair ties (issue #6): the unmodelled differential atmosphere between arcs.

The tie ``N_after - N_before = k`` of :class:`fgo_nav.estimators.slip_fixing.SlipFixHook` is exact in cycles but
each arc's float ambiguity holds the arc's mean of the slowly varying residual atmosphere; the tie must carry
the variance of the change of that mean (:func:`fgo_nav.estimators.slip_fixing.tie_drift_var_m2`).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from fgo_nav.estimators.graph import N, _Arc
from fgo_nav.estimators.slip_fixing import (
    TIGHT_SIGMA_CYC,
    SlipFixHook,
    SlipFixParams,
    tie_drift_var_m2,
)
from fgo_nav.estimators.solvers import batch_optimize

LAM = 0.190293673


def _gm_mean_difference_var(sigma: float, tau: float, l1: float, gap: float, l2: float, dt: float = 1.0) -> float:
    """Exact variance of mean(x over arc 2) - mean(x over arc 1) of a Gauss-Markov process sampled every dt."""
    t1 = np.linspace(0.0, l1, round(l1 / dt) + 1)
    t2 = l1 + gap + np.linspace(0.0, l2, round(l2 / dt) + 1)
    t = np.concatenate([t1, t2])
    w = np.concatenate([-np.ones(len(t1)) / len(t1), np.ones(len(t2)) / len(t2)])
    cov = sigma ** 2 * np.exp(-np.abs(t[:, None] - t[None, :]) / tau)
    return float(w @ cov @ w)


@pytest.mark.parametrize("l1, gap, l2", [(40, 8, 20), (10, 5, 4), (120, 6, 60)])
def test_drift_variance_matches_the_exact_gauss_markov_mean_difference(l1, gap, l2):
    bl_km, mm_per_km, tau, m, m_ref = 3.0, 1.1, 600.0, 2.9, 1.05
    sig_j = 1e-3 * mm_per_km * bl_km * m
    sig_r = 1e-3 * mm_per_km * bl_km * m_ref
    # the DD: satellite and reference are independent processes
    exact = _gm_mean_difference_var(sig_j, tau, l1, gap, l2) + _gm_mean_difference_var(sig_r, tau, l1, gap, l2)
    got = tie_drift_var_m2(mm_per_km, tau, bl_km, m, m_ref, gap, l1, l2)
    assert got == pytest.approx(exact, rel=0.06)
    # the arcs' lengths matter, not only the gap (a gap-only variance is several times too small here)
    assert tie_drift_var_m2(mm_per_km, tau, bl_km, m, m_ref, gap, 0.0, 0.0) < 0.7 * exact


def test_no_baseline_or_no_atmosphere_means_an_exact_tie():
    assert tie_drift_var_m2(0.0, 600.0, 3.0, 2.0, 1.0, 5.0, 40.0, 20.0) == 0.0
    assert tie_drift_var_m2(1.1, 600.0, 0.0, 2.0, 1.0, 5.0, 40.0, 20.0) == 0.0


CH = ("G05", "L1")
EL_DEG = 20.0
BASE = np.array([6378137.0, 0.0, 0.0])
ROVER = BASE + np.array([0.0, 3000.0, 0.0])


def _epoch():
    return SimpleNamespace(n=2, sats=["G05", "G07"], bands=["L1", "L1"], systems=np.array(["G", "G"]),
                           wavelength_m=np.array([LAM, LAM]), el_rad=np.radians([EL_DEG, 90.0]),
                           base_pos_ecef_m=BASE)


def _register(hook):
    """N0 used from 0 to 40 s, N1 a new arc of the same channel from 45 to 65 s (a re-acquisition)."""
    b = SimpleNamespace(arcs={}, slip_source=None, origin=ROVER, refs={("G", "L1"): "G07"})
    for t in (0.0, 20.0, 40.0):
        b.arcs = {CH: _Arc(N(0), t, False, 0.0)}
        hook.after_build(b, SimpleNamespace(t_gps_s=t, new_amb_sigma={N(0): (None, 20.0)} if t == 0 else {}),
                         _epoch())
    for t in (45.0, 55.0, 65.0):
        b.arcs = {CH: _Arc(N(1), t, False, 45.0)}
        hook.after_build(b, SimpleNamespace(t_gps_s=t, new_amb_sigma={N(1): (None, 20.0)} if t == 45 else {}),
                         _epoch())


def test_batch_tie_carries_the_drift_variance():
    hook = SlipFixHook(SlipFixParams(), online=False)
    _register(hook)
    assert hook.stats["pairs_new_arc"] == 1
    # float arcs: N1 - N0 = 7.01 with sigma sqrt(2) * 0.01 cycles
    sa = 0.01
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorDouble(N(0), 100.2, gtsam.noiseModel.Isotropic.Sigma(1, sa)))
    g.add(gtsam.PriorFactorDouble(N(1), 107.21, gtsam.noiseModel.Isotropic.Sigma(1, sa)))
    v = gtsam.Values()
    v.insert(N(0), 100.0)
    v.insert(N(1), 107.0)
    res, _ = batch_optimize(g, v)
    out, info = hook.after_batch(g, res)
    assert info["ties_added"] == 1
    # independent: GM drift of sat (20 deg) and reference (zenith) over gap 5 s, arcs 40 s and 20 s
    sig_j = 1.1e-3 * 3.0 / math.sin(math.radians(EL_DEG))
    var_m2 = sum(_gm_mean_difference_var(sg, 600.0, 40.0, 5.0, 20.0, dt=0.05) for sg in (sig_j, 1.1e-3 * 3.0))
    var_cyc2 = var_m2 / LAM ** 2
    s2 = TIGHT_SIGMA_CYC ** 2 + var_cyc2
    (r,) = hook.report()["repairs"]
    assert r["accepted"] and r["integer"] == 7.0
    assert r["tie_sigma_cyc"] == pytest.approx(math.sqrt(s2), rel=2e-3)
    assert r["sigma_cyc"] == pytest.approx(math.sqrt(2 * sa ** 2 + var_cyc2), rel=1e-3)
    # the re-solved difference is the weighted mean of the float (7.01) and the tie (7)
    want = 7.0 + 0.01 * s2 / (s2 + 2 * sa ** 2)
    assert out.atDouble(N(1)) - out.atDouble(N(0)) == pytest.approx(want, abs=5e-5)
    assert want - 7.0 > 1e-3       # far from the exact tie the old model imposed


def test_zero_atmosphere_restores_the_exact_tie():
    hook = SlipFixHook(SlipFixParams(atmo_mm_per_km=0.0), online=False)
    _register(hook)
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorDouble(N(0), 100.2, gtsam.noiseModel.Isotropic.Sigma(1, 0.01)))
    g.add(gtsam.PriorFactorDouble(N(1), 107.21, gtsam.noiseModel.Isotropic.Sigma(1, 0.01)))
    v = gtsam.Values()
    v.insert(N(0), 100.0)
    v.insert(N(1), 107.0)
    res, _ = batch_optimize(g, v)
    out, _ = hook.after_batch(g, res)
    assert out.atDouble(N(1)) - out.atDouble(N(0)) == pytest.approx(7.0, abs=1e-5)


def test_second_round_uses_the_first_rounds_ties():
    """Pair B is too imprecise until pair A is tied (round 2 re-uses the round-1 elimination with A's tie)."""
    ch_a, ch_b = ("G05", "L1"), ("G07", "L1")
    hook = SlipFixHook(SlipFixParams(atmo_mm_per_km=0.0), online=False)
    b = SimpleNamespace(arcs={}, slip_source=None)
    ep = SimpleNamespace(n=2, sats=["G05", "G07"], bands=["L1", "L1"])
    b.arcs = {ch_a: _Arc(N(0), 0.0, False, 0.0)}
    hook.after_build(b, SimpleNamespace(t_gps_s=0.0, new_amb_sigma={N(0): (None, 20.0)}), ep)
    b.arcs = {ch_a: _Arc(N(1), 1.0, False, 1.0)}
    hook.after_build(b, SimpleNamespace(t_gps_s=1.0, new_amb_sigma={N(1): (N(0), 30.0)}), ep)
    b.arcs = {ch_b: _Arc(N(2), 100.0, False, 100.0)}
    hook.after_build(b, SimpleNamespace(t_gps_s=100.0, new_amb_sigma={N(2): (None, 20.0)}), ep)
    b.arcs = {ch_b: _Arc(N(3), 101.0, False, 101.0)}
    hook.after_build(b, SimpleNamespace(t_gps_s=101.0, new_amb_sigma={N(3): (N(2), 30.0)}), ep)
    assert hook.stats["pairs_float"] == 2
    iso = gtsam.noiseModel.Isotropic.Sigma
    sig_a, sig_link = 0.09, 0.05
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorDouble(N(0), 100.2, iso(1, 1e-3)))
    g.add(gtsam.PriorFactorDouble(N(1), 107.21, iso(1, sig_a)))
    g.add(gtsam.PriorFactorDouble(N(2), 50.0, iso(1, 1e-3)))
    g.add(gtsam.BetweenFactorDouble(N(0), N(1), 5.6, iso(1, 30.0)))
    g.add(gtsam.BetweenFactorDouble(N(2), N(3), 0.0, iso(1, 30.0)))
    g.add(gtsam.PriorFactorDouble(N(3), 50.0 + 3.01, iso(1, 1e3)))
    v = gtsam.Values()
    for k, x in enumerate((100.0, 107.0, 50.0, 53.0)):
        v.insert(N(k), x)
    # N3 tied to N1: B = N3 - N2 follows A = N1 - N0 (a DD-like link), B = A - 4 +- sig_link
    g.add(gtsam.BetweenFactorDouble(N(1), N(3), 50.0 + 3.01 - 107.21, iso(1, sig_link)))
    res, _ = batch_optimize(g, v)
    out, info = hook.after_batch(g, res)
    recs = {r["sat"]: r for r in hook.report()["repairs"]}
    assert recs["G05"]["accepted"] and recs["G05"]["integer"] == 7.0
    # round 1: B's difference carries A's uncertainty too (sqrt(0.09^2 + 0.05^2) > max_sigma 0.1); round 2: A tied
    assert recs["G07"]["accepted"] and recs["G07"]["integer"] == 3.0
    assert recs["G07"]["sigma_cyc"] == pytest.approx(math.hypot(sig_link, 1e-3), rel=0.05)
    assert hook.stats["rounds"] == 2 and info["ties_added"] == 2
    assert out.atDouble(N(3)) - out.atDouble(N(2)) == pytest.approx(3.0, abs=1e-5)
