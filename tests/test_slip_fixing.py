"""Graph-level slip repair (fgo_nav/estimators/slip_fixing.py) and its scoring (slip_report.evaluate_graph_repairs).

The hook is exercised on small factor graphs whose answer is known: two ambiguity variables of one channel tied
by the detector's 30-cycle float tie, with independent information on each that fixes their difference to a
chosen value (an integer, a non-integer, or an imprecise one)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from fgo_nav.estimators.graph import N, _Arc
from fgo_nav.estimators.slip_fixing import SlipFixHook, SlipFixParams
from fgo_nav.estimators.solvers import FixedLagSolver, Isam2Solver, batch_optimize
from fgo_nav.records import ARC_CONTINUE, ARC_CONTINUE_FLOAT, SlipDecision

CH = ("G05", "L1")


def _epoch(sats=("G05",)):
    return SimpleNamespace(n=len(sats), sats=list(sats), bands=["L1"] * len(sats))


def _register(hook, tie_sigma=30.0, slip_source=None, metres=False, t1=1.0):
    """Epoch 0 opens N0, epoch ``t1`` ties N1 to it (the builder's bookkeeping as GraphBuilder leaves it)."""
    b = SimpleNamespace(arcs={CH: _Arc(N(0), 0.0, metres, 0.0)}, slip_source=slip_source)
    hook.after_build(b, SimpleNamespace(t_gps_s=0.0, new_amb_sigma={N(0): (None, 20.0)}), _epoch())
    b.arcs = {CH: _Arc(N(1), t1, metres, t1)}
    hook.after_build(b, SimpleNamespace(t_gps_s=t1, new_amb_sigma={N(1): (N(0), tie_sigma)}), _epoch())


def _graph(diff: float, sigma1: float, slip_float: float = 5.6):
    """N0 = 100.2 (+-0.01), N1 = N0 + diff (+-sigma1), and the detector's float tie N1 - N0 = slip_float +- 30."""
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorDouble(N(0), 100.2, gtsam.noiseModel.Isotropic.Sigma(1, 0.01)))
    g.add(gtsam.PriorFactorDouble(N(1), 100.2 + diff, gtsam.noiseModel.Isotropic.Sigma(1, sigma1)))
    g.add(gtsam.BetweenFactorDouble(N(0), N(1), slip_float, gtsam.noiseModel.Isotropic.Sigma(1, 30.0)))
    v = gtsam.Values()
    v.insert(N(0), 100.0)
    v.insert(N(1), 106.0)
    return g, v


def _batch(diff, sigma1):
    hook = SlipFixHook(SlipFixParams(), online=False)
    _register(hook)
    g, v = _graph(diff, sigma1)
    res, _ = batch_optimize(g, v)
    out, info = hook.after_batch(g, res)
    return hook, out, info


def test_batch_fixes_a_precise_integer_difference():
    hook, out, info = _batch(7.0 + 0.004, 0.02)
    assert info["ties_added"] == 1
    assert out.atDouble(N(1)) - out.atDouble(N(0)) == pytest.approx(7.0, abs=1e-5)
    (r,) = hook.report()["repairs"]
    assert r["accepted"] and r["integer"] == 7.0 and r["kind"] == "float" and (r["sat"], r["band"]) == CH
    assert r["sigma_cyc"] == pytest.approx(math.hypot(0.01, 0.02), rel=1e-3)
    assert r["t_before_s"] == 0.0 and r["t_gps_s"] == 1.0


@pytest.mark.parametrize("diff, sigma1, why", [(7.4, 0.02, "non-integer"), (7.0, 0.3, "imprecise"),
                                               (7.22, 0.09, "offset")])
def test_batch_refuses_non_integer_or_imprecise_differences(diff, sigma1, why):
    hook, out, info = _batch(diff, sigma1)
    assert info["ties_added"] == 0, why
    assert out.atDouble(N(1)) - out.atDouble(N(0)) == pytest.approx(diff, abs=2e-3)
    (r,) = hook.report()["repairs"]
    assert not r["accepted"] and r["reason"]


def test_only_float_ties_and_phase_cycle_arcs_become_pairs():
    for kw in ({"tie_sigma": 1e-4}, {"metres": True}):
        hook = SlipFixHook(SlipFixParams(), online=False)
        _register(hook, **kw)
        assert hook.stats["pairs"] == 0 and not hook.pending, kw
    hook = SlipFixHook(SlipFixParams(), online=False)
    _register(hook)
    assert hook.stats["pairs_float"] == 1


def test_new_arc_pairs_respect_the_gap():
    def run(t1):
        hook = SlipFixHook(SlipFixParams(new_arc_max_gap_s=10.0), online=False)
        b = SimpleNamespace(arcs={CH: _Arc(N(0), 0.0, False, 0.0)}, slip_source=None)
        hook.after_build(b, SimpleNamespace(t_gps_s=0.0, new_amb_sigma={N(0): (None, 20.0)}), _epoch())
        b.arcs = {CH: _Arc(N(1), t1, False, t1)}
        hook.after_build(b, SimpleNamespace(t_gps_s=t1, new_amb_sigma={N(1): (None, 20.0)}), _epoch())
        return hook.stats["pairs_new_arc"]
    assert run(4.0) == 1 and run(12.0) == 0


def test_reflection_suspects_are_left_out():
    det = SimpleNamespace(reflection_suspects=np.array([True]))
    src = SimpleNamespace(__self__=det)
    hook = SlipFixHook(SlipFixParams(), online=False)
    _register(hook, slip_source=src)
    g, v = _graph(7.0, 0.02)
    res, _ = batch_optimize(g, v)
    _, info = hook.after_batch(g, res)
    assert info["ties_added"] == 0 and hook.stats["skipped_suspect"] == 1
    assert hook.report()["repairs"][0]["reason"] == "reflection suspect"


@pytest.mark.parametrize("solver", ["isam2", "fixed-lag"])
def test_online_waits_for_the_delay_then_ties(solver):
    online = Isam2Solver() if solver == "isam2" else FixedLagSolver(10.0)
    hook = SlipFixHook(SlipFixParams(delay_s=2.0), online=True)
    _register(hook)
    g, v = _graph(-3.0 + 0.01, 0.02)
    online.update(g, v, {N(0): 0.0, N(1): 1.0})
    assert hook.after_update(1, 1.0, online) is False and hook.stats["tests"] == 0
    assert hook.after_update(2, 3.0, online) is True
    d = online.estimate(N(1), "double") - online.estimate(N(0), "double")
    assert d == pytest.approx(-3.0, abs=1e-5)
    hook.finish()
    (r,) = hook.report()["repairs"]
    assert r["accepted"] and r["integer"] == -3.0 and r["tested_at_s"] == 3.0


def test_online_gives_up_after_max_wait():
    online = Isam2Solver()
    hook = SlipFixHook(SlipFixParams(delay_s=2.0, retry_s=2.0, max_wait_s=5.0), online=True)
    _register(hook)
    g, v = _graph(-3.45, 0.02)
    online.update(g, v, {N(0): 0.0, N(1): 1.0})
    for k, t in enumerate((3.0, 5.0, 7.0)):
        assert hook.after_update(k, t, online) is False
    assert not hook.pending and hook.stats["tests"] == 2
    hook.finish()
    (r,) = hook.report()["repairs"]
    assert not r["accepted"]


def _write_events(path, rows):
    with open(path, "w") as fh:
        fh.write("type,t_start_gps_s,t_end_gps_s,sat,receiver,band,size_cycles,lli_flagged\n")
        for r in rows:
            fh.write(",".join(str(v) for v in r) + "\n")


def test_report_combines_graph_and_detector_repairs(tmp_path):
    from fgo_nav.slip_report import evaluate_graph_repairs

    ev = tmp_path / "events.csv"
    _write_events(ev, [("slip", "105.0000", "105.0000", "G01", "rover", "L1", 7, 0),
                       ("slip", "105.0000", "105.0000", "G02", "rover", "L1", 3, 0),
                       ("slip", "105.0000", "105.0000", "G03", "base", "L1", 2, 0),
                       ("slip", "106.0000", "106.0000", "G04", "rover", "L1", -5, 0)])
    sats = [f"G{i:02d}" for i in range(1, 10)]
    log = []
    for t in np.arange(100.0, 110.0):
        d = {(s, "L1"): SlipDecision() for s in sats}
        if t == 105.0:
            d[("G01", "L1")] = SlipDecision(ARC_CONTINUE_FLOAT, 6.8, 900.0, detected=True)
            d[("G02", "L1")] = SlipDecision(ARC_CONTINUE, 3.0, detected=True, repaired_integer=True)
            d[("G03", "L1")] = SlipDecision(ARC_CONTINUE_FLOAT, -2.2, 900.0, detected=True)
        if t == 106.0:
            d[("G04", "L1")] = SlipDecision(ARC_CONTINUE_FLOAT, -5.3, 900.0, detected=True)
        log.append((float(t), d))
    reps = [
        # right (rover slip), wrong (base slip: the SD jump is -2), refused, and a tie on a slip-free channel
        {"t_gps_s": 105.0, "t_before_s": 104.0, "sat": "G01", "band": "L1", "integer": 7.0, "accepted": True},
        {"t_gps_s": 105.0, "t_before_s": 104.0, "sat": "G03", "band": "L1", "integer": 2.0, "accepted": True},
        {"t_gps_s": 106.0, "t_before_s": 105.0, "sat": "G04", "band": "L1", "integer": -5.0, "accepted": False},
        {"t_gps_s": 108.0, "t_before_s": 107.0, "sat": "G07", "band": "L1", "integer": 1.0, "accepted": True},
    ]
    r = evaluate_graph_repairs(log, reps, ev)
    assert r["ge5_detected"] == 4
    assert (r["ge5_detector_exact"], r["ge5_graph_exact"], r["ge5_graph_wrong"]) == (1, 1, 1)
    assert (r["ge5_combined_exact"], r["ge5_combined_wrong"]) == (2, 1)
    assert r["ge5_combined_exact_rate"] == pytest.approx(0.5)
    assert (r["graph_tested"], r["graph_accepted"], r["graph_exact"], r["graph_wrong"]) == (4, 3, 1, 2)
    assert r["graph_rejected_integer_right"] == 1
    assert [d["truth"] for d in r["details"]] == [7, -2, -5, 0]


def test_config_keys_switch_the_repair():
    from fgo_nav.config import config_from_dict
    from fgo_nav.errors import ConfigError
    from fgo_nav.pipeline import slip_repair_params

    base = {"inputs": {}}

    def config_from_dict(d, _f=config_from_dict):
        return _f(d, check_files=False, require_rover=False)

    cfg = config_from_dict(base)
    assert cfg.cycle_slip.graph_repair is False and slip_repair_params(cfg) is None
    cfg = config_from_dict({**base, "cycle_slip": {"graph_repair": True, "graph_repair_delay_s": 3.0}})
    p = slip_repair_params(cfg)
    assert isinstance(p, SlipFixParams) and p.delay_s == 3.0
    cfg.cycle_slip.to_params()      # the detector's parameters do not take the graph's keys
    cfg = config_from_dict({**base, "cycle_slip": {"graph_repair": True, "method": "reset"}})
    assert slip_repair_params(cfg) is None
    with pytest.raises(ConfigError):
        config_from_dict({**base, "cycle_slip": {"graph_repair_delay_s": -1.0}})
