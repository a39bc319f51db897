"""Delayed repair with the other steady reflections as extra displacement rows (``_delayed_record``).

In a canyon most channels are reflected and S holds only the 2-4 unsuspected phases: the displacement then
leans on the inertial prediction (3 cm per axis, a quarter of an L1 cycle), whose share of every interval
float the window cannot average down (its correlation across epochs is unknown). Inside a steady reflection
the excess path cancels in the time difference, so the phases of the other steady channels that did not jump
constrain the displacement like direct ones: with them as extra rows the window pins the slip. Without them
(the mutation) the same slip stays float.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
from fgo_nav.records import ARC_CONTINUE_FLOAT

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_delayed_repair import _repairs_of, run_reflected_street  # noqa: E402

CN0_REFL = 30.0


def _run(params: CycleSlipParams, *, seed: int, n_direct: int = 3, slip: float = 17.0, n_sats: int = 12,
         k_event: int = 16, n_epochs: int = 32, drift_cyc: float = 0.0, isolate: bool = False,
         cn0_step_db: float = 3.0):
    """All channels but ``n_direct`` (on the side opposite the candidate's) reflected from epoch 3 on at 30 dB-Hz;
    one reflected channel slips at ``k_event`` (:func:`test_delayed_repair.run_reflected_street`)."""
    return run_reflected_street(params, seed=seed, slip=slip, n_sats=n_sats, cn0_refl=CN0_REFL, k_event=k_event,
                                n_epochs=n_epochs, drift_cyc=drift_cyc, n_direct=n_direct, isolate=isolate,
                                cn0_step_db=cn0_step_db)


def test_extra_rows_fix_a_slip_the_prediction_share_kept_float():
    det, out, cand, t_slip, k = _run(CycleSlipParams(delayed_repair_s=10.0), seed=10)
    d = out[k - 1][(cand, "L1")]
    assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, d
    got = _repairs_of(det, cand)
    assert len(got) == 1, det.delayed_repairs
    r = got[0]
    assert r["integer"] == 17.0 and r["t_gps_s"] == t_slip
    assert r["single_sigma_cyc"] > 0.152 > r["sigma_cyc"], r        # 0.152: the 0.999 success-rate limit
    assert det.stats["delayed_fixed"] == 1
    # per-epoch decisions unchanged by the key
    det0, out0, *_ = _run(CycleSlipParams(), seed=10)
    assert out0 == out and det0.delayed_repairs == []


def test_drift_after_the_slip_is_not_fixed():
    det, out, cand, _t, k = _run(CycleSlipParams(delayed_repair_s=10.0), seed=10, drift_cyc=0.12)
    assert out[k - 1][(cand, "L1")].action == ARC_CONTINUE_FLOAT
    assert _repairs_of(det, cand) == [], det.delayed_repairs


def test_mutation_without_extra_rows_loses_the_fix(monkeypatch):
    """No steady channel as an extra displacement row: the prediction's share stays in every interval float
    and the window bound exceeds the success-rate limit - the first test fails without the extra rows."""
    monkeypatch.setattr(CycleSlipDetector, "_delayed_extra_rows",
                        staticmethod(lambda calm_steady, vouched, quiet: np.zeros_like(calm_steady)))
    det, _out, cand, _t, _k = _run(CycleSlipParams(delayed_repair_s=10.0), seed=10)
    assert _repairs_of(det, cand) == []


def test_window_weights_bound_is_never_above_the_single_interval():
    """``_delayed_window``: with prediction shares, the chosen weights' bound (phase part exact, prediction
    shares of any correlation across epochs) is at most that of the slip interval alone, and without them it
    is the best linear estimate (the generalised least-squares weights)."""
    rng = np.random.default_rng(3)
    det = CycleSlipDetector(CycleSlipParams(delayed_repair_s=10.0))
    for n in (3, 6, 11):
        # a differenced white phase (own noise) plus an independent part per interval
        own = rng.uniform(0.005, 0.02, n + 1)
        sk = np.diag(own[1:] + own[:-1] + rng.uniform(0.0, 0.01, n))
        for j in range(n - 1):
            sk[j, j + 1] = sk[j + 1, j] = -own[j + 1]
        kk = n // 2
        sd_p = rng.uniform(0.02, 0.12, n)
        w, _s, sd = det._delayed_window(np.zeros(n), sk, kk, sd_p)
        assert w[kk] == 1.0
        assert sd == pytest.approx(np.sqrt(w @ sk @ w + (np.abs(w) @ sd_p) ** 2))
        assert sd <= np.sqrt(sk[kk, kk] + sd_p[kk] ** 2) + 1e-12
        w0, _s0, sd0 = det._delayed_window(np.zeros(n), sk, kk, np.zeros(n))
        rest = [j for j in range(n) if j != kk]
        gls = -np.linalg.solve(sk[np.ix_(rest, rest)], sk[rest, kk])
        assert np.allclose(w0[rest], gls)
        assert sd0 == pytest.approx(np.sqrt(w0 @ sk @ w0))


def _street(alpha_deg, el_deg):
    """Unit vectors to satellites at azimuth ``alpha`` from the heading and elevation ``el`` for a vehicle at
    (R, 0, 0) ECEF driving along +y (10 m per epoch); and f = cos(el) |sin(alpha)|, c = d f / d psi."""
    up, u, w = np.eye(3)[0], np.eye(3)[1], np.eye(3)[2]       # u x w = up: sin(alpha) > 0 on the +w side
    al, el = np.radians(alpha_deg), np.radians(el_deg)
    e = (np.sin(el)[:, None] * up + (np.cos(el) * np.cos(al))[:, None] * u
         + (np.cos(el) * np.sin(al))[:, None] * w)
    f = np.cos(el) * np.abs(np.sin(al))
    c = -np.cos(el) * np.cos(al) * np.sign(np.sin(al))
    return e, f, c, np.array([6378137.0, 0.0, 0.0]), 10.0 * u


def test_two_witnesses_determine_the_side_only_with_exact_pair():
    """``_steady_reflection(exact_pair=True)`` (the delayed repair's windowed rule): two same-side witnesses
    without a jump determine the wall shift and heading term exactly; the candidate's predicted change and its
    variance are the 2x2 solution's, computed here independently. Per-epoch (default) three are required; a
    witness near the street axis is not accepted in a pair."""
    lam = np.full(4, 0.19029)
    e, f, c, x, dx = _street(np.array([60.0, 100.0, 140.0, -90.0]), np.array([40.0, 30.0, 55.0, 35.0]))
    dd, ddpsi = 0.004, 0.003                           # wall shift, setback x heading change [m]
    change = (2.0 * f * dd + 2.0 * c * ddpsi) / lam    # excess-path change [cycles]
    a = change.copy()
    a[0] += 23.0                                       # the candidate slipped
    a[3] = 0.01
    q = np.diag(np.full(4, 0.05**2))
    steady = np.ones(4, bool)
    det = CycleSlipDetector(CycleSlipParams())
    ok, corr, var = det._steady_reflection(steady, a, q, e, lam, dx, x, False)
    assert not ok[0]
    wts: dict = {}
    ok, corr, var = det._steady_reflection(steady, a, q, e, lam, dx, x, False, exact_pair=True, weights=wts)
    assert ok[0]
    g = np.column_stack([f[1:3], c[1:3]]) * (2.0 / lam[1:3])[:, None]
    h = np.array([f[0], c[0]]) * 2.0 / lam[0]
    b = h @ np.linalg.inv(g)
    assert corr[0] == pytest.approx(b @ a[1:3], abs=1e-9)
    assert corr[0] == pytest.approx(change[0], abs=1e-9)
    assert var[0] == pytest.approx(b @ q[1:3, 1:3] @ b, rel=1e-9)
    wit, bw = wts[0]
    assert list(wit) == [1, 2] and np.allclose(bw, b)
    # a witness near the street axis (|sin(alpha)| < 0.2): the pair does not vouch
    e2, *_ = _street(np.array([60.0, 100.0, 172.0, -90.0]), np.array([40.0, 30.0, 55.0, 35.0]))
    ok2, _c2, _v2 = det._steady_reflection(steady, a, q, e2, lam, dx, x, False, exact_pair=True)
    assert not ok2[0]


def test_slip_interval_alone_is_decided_not_cancelled():
    """The candidate's C/N0 differs before and after the slip's interval, so that interval is its only steady
    one: no window on either side. The pending slip is still decided (against the theta with the extra rows and
    the witnesses' own windows) instead of cancelled, and fixed to the right integer here."""
    det, out, cand, t_slip, k = _run(CycleSlipParams(delayed_repair_s=10.0), seed=35, isolate=True)
    assert out[k - 1][(cand, "L1")].action == ARC_CONTINUE_FLOAT
    got = _repairs_of(det, cand)
    assert len(got) == 1, det.delayed_repairs
    r = got[0]
    assert r["integer"] == 17.0 and r["t_gps_s"] == t_slip
    assert (r["n_before"], r["n_after"]) == (0, 0) and r["sigma_cyc"] < 0.152
    assert det.stats.get("delayed_cancelled", 0) == 0
