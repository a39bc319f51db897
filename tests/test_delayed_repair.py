"""Delayed (multi-epoch) repair of a steady-reflection slip (``CycleSlipParams.delayed_repair_s``).

A weak reflected channel (27 dB-Hz, noise matching the C/N0 model) slips inside a steady reflection: its
single-epoch float is too imprecise for the 0.999 integer test (sd ~0.18 cycle), so the detector leaves it
float; the window of steady intervals around it pins the integer. A drift of the channel's excess path that
starts after the slip (0.12 cycle per epoch, below the per-interval jump test) must not be fixed. The
mutation checks show each test fails when the window logic is broken.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
from fgo_nav.errors import ConfigError
from fgo_nav.records import ARC_CONTINUE_FLOAT, LLI_SLIP, MotionPrediction

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_cycle_slip_steady import StraightSim, _side_factor  # noqa: E402

CN0_REFL = 27.0


def _run(params: CycleSlipParams, *, drift_cyc: float = 0.0, slip: float = 23.0, seed: int = 16, n_sats: int = 14,
         k_event: int = 16, n_epochs: int = 32):
    """One side of the street reflected from epoch 3 (constant non-integer excess path, C/N0 27 dB-Hz and phase
    noise of that C/N0); one reflected channel slips at ``k_event``; with ``drift_cyc`` its excess
    path then grows by that much per epoch from ``k_event + 3`` on. Returns the detector, the decisions, the
    candidate and the slip time."""
    return run_reflected_street(params, drift_cyc=drift_cyc, slip=slip, seed=seed, n_sats=n_sats, k_event=k_event,
                                n_epochs=n_epochs, cn0_refl=CN0_REFL)


def run_reflected_street(params: CycleSlipParams, *, seed: int, slip: float, n_sats: int, cn0_refl: float,
                         k_event: int = 16, n_epochs: int = 32, drift_cyc: float = 0.0, n_direct: int | None = None,
                         isolate: bool = False, cn0_step_db: float = 3.0):
    """The reflected street of these tests (also used by test_cycle_slip_witness.py).

    The channels on one side of the street are reflected from epoch 3 on (each with a constant non-integer excess
    path, C/N0 ``cn0_refl`` and the phase noise of that C/N0); with ``n_direct``, all channels but the
    ``n_direct`` most off-axis ones of the other side are. The slipping channel is the least off-axis one
    (|sin(az - psi)| >= 0.3) of the first side; it slips by ``slip`` at ``k_event``; with ``drift_cyc`` its excess
    path grows by that much per epoch from ``k_event + 3`` on; with ``isolate`` its C/N0 is ``cn0_step_db`` higher
    except at ``k_event - 1`` and ``k_event`` (the slip's interval is its only steady one).

    Returns:
        ``(detector, decisions per epoch, slipping satellite, slip time, k_event)``.
    """
    sim = StraightSim(seed, n_sats=n_sats)
    rng = np.random.default_rng(seed + 5)
    det = CycleSlipDetector(params)
    z, zi = np.zeros(n_sats), np.zeros(n_sats, int)
    ep = sim.observe(z, z, zi, zi)
    side, _f, sin_a = _side_factor(sim, ep)
    s0 = 1.0 if np.sum(side > 0) >= np.sum(side < 0) else -1.0
    if n_direct is None:
        refl = np.flatnonzero(side == s0)
    else:
        other = np.flatnonzero(side != s0)
        direct = other[np.argsort(-sin_a[other])][:n_direct]
        refl = np.setdiff1d(np.arange(n_sats), direct)
    same = refl[side[refl] == s0]
    # the slipping channel: off the street axis, but the least so (the most off-axis one has the largest
    # sensitivity to a wall shift, which the witnesses cannot pin to half a cycle at this C/N0)
    off = same[sin_a[same] >= 0.3]
    cand = int(off[np.argmin(sin_a[off])])
    excess = rng.uniform(20.0, 60.0, n_sats) + 0.37
    # the reflected phases' noise as the C/N0 model has it (3 mm at 45 dB-Hz in SlipSim)
    extra_sd_m = 0.003 * np.sqrt(10.0 ** ((45.0 - cn0_refl) / 10.0) - 1.0)
    det.process(ep, None, sim.x)
    out, t_slip = [], None
    for k in range(1, n_epochs):
        x0 = sim.x.copy()
        sim.advance(1.0)
        rs = np.zeros(n_sats)
        lli = np.zeros(n_sats, int)
        if k == k_event:
            rs[cand] = slip
            lli[cand] = LLI_SLIP
        ep = sim.observe(rs, z, lli, zi)
        if k == k_event:
            t_slip = float(ep.t_gps_s)
        if k >= 3:
            ex = excess.copy()
            if drift_cyc and k >= k_event + 3:
                ex[cand] += drift_cyc * (k - k_event - 2)
            ep.phase_cyc = ep.phase_cyc.copy()
            ep.phase_cyc[refl] += ex[refl] + rng.normal(0.0, extra_sd_m, refl.size) / sim.lam[refl]
            ep.code_m = ep.code_m.copy()
            ep.code_m[refl] += ex[refl] * sim.lam[refl]
            ep.cn0_dbhz = ep.cn0_dbhz.copy()
            ep.cn0_dbhz[refl] = cn0_refl
            if isolate and k not in (k_event - 1, k_event):
                ep.cn0_dbhz[cand] = cn0_refl + cn0_step_db
        pred = MotionPrediction(sim.x - x0 + rng.normal(0, 0.03, 3), np.eye(3) * 0.03**2)
        out.append(det.process(ep, pred, sim.x + rng.normal(0, 1.0, 3)))
    return det, out, sim.sats[cand], t_slip, k_event


def _repairs_of(det, sat):
    return [r for r in det.delayed_repairs if r["sat"] == sat]


def test_window_fixes_a_slip_the_single_epoch_leaves_float():
    det, out, cand, t_slip, k = _run(CycleSlipParams(delayed_repair_s=10.0))
    d = out[k - 1][(cand, "L1")]
    # the detector itself leaves it float: the single-epoch float is too imprecise
    assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, d
    got = _repairs_of(det, cand)
    assert len(got) == 1, det.delayed_repairs
    r = got[0]
    assert r["integer"] == 23.0 and r["t_gps_s"] == t_slip and r["key"] == (cand, "L1")
    assert r["single_sigma_cyc"] > 0.152 > r["sigma_cyc"], r        # 0.152: the 0.999 success-rate limit
    assert r["t_decided_gps_s"] == pytest.approx(t_slip + 10.0)
    assert r["n_before"] >= 5 and r["n_after"] == 10
    assert det.stats["delayed_fixed"] == 1
    # the per-epoch decisions are those of the detector without the delayed repair
    _det0, out0, *_ = _run(CycleSlipParams())
    assert out0 == out
    assert _det0.delayed_repairs == []


def test_path_change_in_the_window_is_not_fixed():
    det, out, cand, _t, k = _run(CycleSlipParams(delayed_repair_s=10.0), drift_cyc=0.12)
    assert out[k - 1][(cand, "L1")].action == ARC_CONTINUE_FLOAT
    assert _repairs_of(det, cand) == [], det.delayed_repairs


def test_mutation_independent_intervals_loses_the_fix(monkeypatch):
    """Broken covariance (the consecutive intervals' shared phases ignored, i.e. independence assumed): the
    other intervals then carry no information on the slip interval, the estimate is the single-epoch one and
    the fix is lost - the first test fails when this logic is broken."""
    orig = CycleSlipDetector._delayed_cov

    def independent(self, recs):
        return np.diag(np.diag(orig(self, recs)))

    monkeypatch.setattr(CycleSlipDetector, "_delayed_cov", independent)
    det, _out, cand, _t, _k = _run(CycleSlipParams(delayed_repair_s=10.0))
    assert _repairs_of(det, cand) == []


def test_mutation_without_window_tests_fixes_the_drift(monkeypatch):
    """Without the validation of the window estimate (its residual and per-value tests; only "nonzero" kept)
    the drifting channel is tied: the second test fails when the window checks are broken."""
    monkeypatch.setattr(CycleSlipDetector, "_delayed_precheck", lambda self, *args: True)
    monkeypatch.setattr(CycleSlipDetector, "_delayed_tests_ok", lambda self, s_hat, sd, z, *args: z != 0.0)
    det, _out, cand, _t, _k = _run(CycleSlipParams(delayed_repair_s=10.0), drift_cyc=0.12)
    assert len(_repairs_of(det, cand)) == 1


def test_delayed_repair_key_is_validated_and_reported():
    with pytest.raises(ConfigError):
        CycleSlipParams(delayed_repair_s=-1.0)
    det, _out, cand, _t, _k = _run(CycleSlipParams(delayed_repair_s=10.0))
    new = det.pop_delayed_repairs()
    assert [r["sat"] for r in new] == [cand]
    assert det.pop_delayed_repairs() == []


def test_report_counts_delayed_repairs_apart(tmp_path):
    """``evaluate_against_events(..., delayed_repairs=...)``: a delayed repair of a float slip counts in
    ``ge5_delayed_exact`` (or ``_wrong``) and in the combined figures; the per-epoch keys are unchanged; a
    delayed integer on a slip-free channel-epoch is wrong; one on a slip the detector already fixed is not
    counted twice."""
    from test_cycle_slip import _write_events

    from fgo_nav.records import ARC_CONTINUE, SlipDecision
    from fgo_nav.slip_report import evaluate_against_events

    ev = tmp_path / "events.csv"
    _write_events(ev, [
        ("nlos", "100.0000", "110.0000", "G01", "rover", "", 0, 0),
        ("nlos", "100.0000", "110.0000", "G02", "rover", "", 0, 0),
        ("slip", "104.0000", "104.0000", "G01", "rover", "L1", 7, 1),
        ("slip", "105.0000", "105.0000", "G02", "rover", "L1", -4, 1),
        ("slip", "105.0000", "105.0000", "G03", "rover", "L1", 12, 0),
    ])
    sats = [f"G{i:02d}" for i in range(1, 9)]
    log = []
    for t in np.arange(100.0, 108.0):
        d = {(s, "L1"): SlipDecision() for s in sats}
        if t == 104.0:
            d[("G01", "L1")] = SlipDecision(ARC_CONTINUE_FLOAT, 7.2, 900.0, detected=True)
        if t == 105.0:
            d[("G02", "L1")] = SlipDecision(ARC_CONTINUE_FLOAT, -3.8, 900.0, detected=True)
            d[("G03", "L1")] = SlipDecision(ARC_CONTINUE, 12.0, detected=True, repaired_integer=True)
        log.append((float(t), d))
    base = evaluate_against_events(log, ev)
    delayed = [dict(key=("G01", "L1"), t_gps_s=104.0, integer=7.0),      # exact
               dict(key=("G02", "L1"), t_gps_s=105.0, integer=-5.0),     # wrong
               dict(key=("G03", "L1"), t_gps_s=105.0, integer=12.0),     # the detector's own: not counted again
               dict(key=("G04", "L1"), t_gps_s=106.0, integer=2.0)]      # slip-free channel-epoch: wrong
    rep = evaluate_against_events(log, ev, delayed_repairs=delayed)
    for k, v in base.items():
        if not (k.startswith("ge5_delayed") or k.startswith("ge5_combined") or k.startswith("delayed")):
            assert rep[k] == v, k
    assert (rep["ge5_detected"], rep["ge5_repaired_exact"]) == (3, 1)
    assert (rep["ge5_delayed_exact"], rep["ge5_delayed_wrong"]) == (1, 1)
    assert (rep["ge5_delayed_steady_exact"], rep["ge5_delayed_steady_wrong"]) == (1, 1)
    assert (rep["ge5_combined_exact"], rep["ge5_combined_wrong"]) == (2, 1)
    assert rep["ge5_combined_exact_rate"] == pytest.approx(2 / 3)
    assert (rep["delayed_repairs"], rep["delayed_exact"], rep["delayed_wrong"]) == (4, 2, 2)
    assert (base["ge5_delayed_exact"], base["ge5_combined_exact"]) == (0, 1)
