"""Modes fixed-rtk / fixed-rtk-ins end to end (issue 9): simulated campaign -> graph -> integers, quality 1.

The simulator writes the true ambiguities (ambiguities.csv), so every accepted integer is checked against
them (``fgo_nav.estimators.fixing.truth_dd``), and the truth trajectory checks the fixed positions.
"""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest

from fgo_nav.config import load_config
from fgo_nav.errors import ConfigError
from fgo_nav.estimators import graph
from fgo_nav.estimators.fixing import load_truth_ambiguities, truth_dd
from fgo_nav.estimators.graph_fixing import GraphFixHook, default_fixer_params
from fgo_nav.evaluate import evaluate
from fgo_nav.pipeline import graph_params, load_campaign, solve
from fgo_nav.records import ARC_CONTINUE, SlipDecision


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from fgo_nav.sim.campaign import simulate_campaign

    d = tmp_path_factory.mktemp("fixsim")
    files = simulate_campaign(d, scenario="open-sky", seed=1, duration_s=90.0)
    cfg = load_config(files.config)
    camp = load_campaign(cfg, need_base=True, need_imu=True)
    return camp, load_truth_ambiguities(d / "ambiguities.csv"), files


def _wrong_integers(hook, truth) -> tuple[int, int]:
    n = bad = 0
    for t_s, ref, tgt, band, dd in hook.fix_log():
        tr = truth_dd(truth, ref, tgt, band, t_s)
        if tr is not None:
            n += 1
            bad += int(tr != dd)
    return n, bad


def _init(camp):
    from fgo_nav.estimators import spp
    from fgo_nav.pipeline import spp_params

    return spp.solve_dgnss(camp.epochs, spp_params(camp.cfg))


def _gps_galileo_params(camp, **kw):
    return dataclasses.replace(graph_params(camp.cfg), systems=("G", "E"), **kw)


@pytest.mark.parametrize("mode,solver", [("fixed-rtk", "isam2"), ("fixed-rtk", "fixed-lag"),
                                         ("fixed-rtk-ins", "isam2")])
def test_online_fixed_mode_true_integers_quality_1(sim, mode, solver):
    camp, truth, _ = sim
    hook = GraphFixHook()
    imu = camp.imu if mode.endswith("ins") else None
    sol = graph.solve_graph(camp.epochs, imu, _gps_galileo_params(camp), mode, solver, init=_init(camp),
                            fix_hook=hook)
    assert sol.mode == mode
    n, bad = _wrong_integers(hook, truth)
    assert n >= 10 and bad == 0
    q = sol.quality
    assert set(np.unique(q)) <= {1, 2}
    assert np.mean(q == 1) > 0.95
    m = evaluate(sol, camp.reference, max_dt_s=0.05)
    assert m["time_to_first_fix_s"] <= 5.0
    assert m["n_wrong_fix_3d"] == 0
    # fixed: below 2 cm horizontally (the float solution of the first epochs is decimetric)
    assert m["fixed_horizontal_error_m"]["p95"] < 0.02
    assert sol.stats["ambiguity_fixing"]["holds_in_force"] >= 10


def test_batch_carries_fixes_back_to_the_arc_start(sim):
    camp, truth, _ = sim
    params = _gps_galileo_params(camp)
    online = graph.solve_graph(camp.epochs, None, params, "fixed-rtk", "isam2", init=_init(camp))
    hook = GraphFixHook(keep_phase_factors=True)
    sol = graph.solve_graph(camp.epochs, None, params, "fixed-rtk", "batch", init=_init(camp), fix_hook=hook)
    # the first epochs are float online (confirmation) but fixed in batch: one variable per arc
    assert online.quality[0] == 2 and sol.quality[0] == 1
    assert np.mean(sol.quality == 1) >= np.mean(online.quality == 1)
    assert np.mean(sol.quality == 1) == 1.0
    assert sol.stats["batch_fixing"]["holds_final"] == len(hook.fixer.holds) > 0
    n, bad = _wrong_integers(hook, truth)
    assert n > 0 and bad == 0
    m = evaluate(sol, camp.reference, max_dt_s=0.05)
    assert m["fixed_horizontal_error_m"]["p95"] < 0.02


def _pick_slip_sat(camp, k0: int) -> str:
    """A GPS satellite tracked on every epoch with a low (not the reference) elevation."""
    common = None
    for e in camp.epochs:
        s = {str(x) for x, sys_ in zip(e.sats, e.systems) if sys_ == "G" and np.isfinite(e.phase_cyc[list(e.sats).index(x)])}
        common = s if common is None else common & s
    e = camp.epochs[k0]
    el = {str(s): float(e.el_rad[j]) for j, s in enumerate(e.sats)}
    cands = sorted((el[s], s) for s in common if el[s] > np.radians(25.0))
    return cands[0][1]


def _inject(camp, sat: str, k0: int, cycles: float, lli: bool):
    epochs = copy.deepcopy(camp.epochs)
    for k, e in enumerate(epochs):
        if k < k0:
            continue
        j = list(e.sats).index(sat)
        e.phase_cyc[j] = e.phase_cyc[j] + cycles
        if lli and k == k0:
            e.lli[j] = int(e.lli[j]) | 1
    return epochs


def _held_dd(hook, sat: str) -> dict:
    return {h.tgt_key: h for h in hook.fixer.holds.values() if h.tgt_sat == sat}


def test_flagged_slip_opens_a_new_arc_and_is_refixed(sim):
    camp, truth, _ = sim
    k0 = 40
    sat = _pick_slip_sat(camp, k0)
    epochs = _inject(camp, sat, k0, 7.0, lli=True)
    hook = GraphFixHook()
    sol = graph.solve_graph(epochs, None, _gps_galileo_params(camp), "fixed-rtk", "isam2", init=_init(camp),
                            fix_hook=hook)
    holds = sorted(_held_dd(hook, sat).values(), key=lambda h: h.t_fixed_s)
    # the hold of the old arc covers the epochs before the slip, the new arc is fixed again, 7 cycles apart
    assert len(holds) == 2
    assert holds[1].t_fixed_s >= epochs[k0].t_gps_s
    assert holds[1].dd_cyc - holds[0].dd_cyc == 7
    assert abs(holds[0].t_fixed_s - epochs[0].t_gps_s) < 5.0
    assert np.mean(sol.quality[k0:] == 1) > 0.9
    m = evaluate(sol, camp.reference, max_dt_s=0.05)
    assert m["n_wrong_fix_3d"] == 0 and m["fixed_horizontal_error_m"]["p95"] < 0.02


class _NoSlips:
    """A slip source that never sees anything (an undetected slip)."""

    def __call__(self, epoch, prediction=None):
        return {(s, str(b)): SlipDecision(action=ARC_CONTINUE) for s, b in zip(epoch.sats, epoch.bands)}


def test_undetected_slip_fails_residual_test_and_releases_the_hold(sim):
    camp, truth, _ = sim
    k0 = 40
    sat = _pick_slip_sat(camp, k0)
    epochs = _inject(camp, sat, k0, 3.0, lli=False)
    params = _gps_galileo_params(camp, fde=False)        # no FDE: the holds' residual test must see it
    hook = GraphFixHook()
    sol = graph.solve_graph(epochs, None, params, "fixed-rtk", "isam2", init=_init(camp), slip_source=_NoSlips(),
                            fix_hook=hook)
    # released at the slip epoch, the spoiled arc restarted as a new variable
    assert hook.stats["released_residual"] >= 1 and hook.stats["arcs_restarted"] >= 1
    t_k0 = epochs[k0].t_gps_s
    rel_t = [r["t_s"] for r in hook.fixer.log if r["accepted"]]
    fixes = [(r["t_s"], dd) for r in hook.fixer.log if r["accepted"] for (ref, tgt, band, dd) in r["fixed"] if tgt == sat]
    assert len(fixes) == 2 and fixes[0][0] < t_k0 <= fixes[1][0] and rel_t
    # re-fixed with the slipped integer: 3 cycles more than before
    assert fixes[1][1] - fixes[0][1] == 3
    (h,) = _held_dd(hook, sat).values()
    assert h.dd_cyc == fixes[0][1] + 3
    # the first epoch after the release is float on that satellite, the campaign ends fixed
    assert sol.quality[-1] == 1
    m = evaluate(sol, camp.reference, max_dt_s=0.05)
    assert m["n_wrong_fix_3d"] == 0


def test_pipeline_and_cli_accept_the_fixed_modes(sim, tmp_path):
    from fgo_nav.cli import EXIT_USER_ERROR, main

    camp, truth, files = sim
    out = tmp_path / "out"
    rc = main(["run", str(files.config), "--mode", "fixed-rtk", "--solver", "isam2", "--out", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    for key in ("fix_rate", "wrong_fix_rate", "time_to_first_fix_s", "n_wrong_fix_3d", "horizontal_error_m"):
        assert key in m
    assert m["fix_rate"] > 0.9 and m["wrong_fix_rate"] == 0.0
    af = m["ambiguity_fixing"]
    assert af["n_integers_checked"] > 10 and af["n_wrong_integers"] == 0
    # solution.pos carries Q=1 on fixed epochs (RTKLIB convention)
    rows = [ln.split() for ln in (out / "solution.pos").read_text().splitlines() if ln and not ln.startswith("%")]
    q = np.array([int(r[5]) for r in rows])
    assert np.mean(q == 1) > 0.9 and set(np.unique(q)) <= {1, 2}
    # the EKF does not resolve integers: a clear configuration error, exit status 2
    with pytest.raises(ConfigError, match="ekf: not supported"):
        solve(camp, "fixed-rtk", "ekf")
    assert main(["run", str(files.config), "--mode", "fixed-rtk", "--solver", "ekf",
                 "--out", str(tmp_path / "e")]) == EXIT_USER_ERROR


@pytest.fixture(scope="module")
def sim_clean(tmp_path_factory):
    """Zero-noise, slip-free campaign: the smoothed float is then exact up to linearisation."""
    from fgo_nav.sim.campaign import simulate_campaign

    d = tmp_path_factory.mktemp("fixsim0")
    files = simulate_campaign(d, scenario="open-sky", seed=2, duration_s=40.0, zero_noise=True, slips=False)
    camp = load_campaign(load_config(files.config), need_base=True)
    return camp, load_truth_ambiguities(d / "ambiguities.csv"), files


def test_batch_smoothed_search_fixes_what_the_forward_pass_did_not(sim_clean):
    camp, truth, _ = sim_clean
    # a confirmation count the forward pass never reaches: no online hold at all
    fp = dataclasses.replace(default_fixer_params(), confirm_calls=10 ** 6)
    hook = GraphFixHook(fp, keep_phase_factors=True)
    sol = graph.solve_graph(camp.epochs, None, _gps_galileo_params(camp), "fixed-rtk", "batch", init=_init(camp),
                            fix_hook=hook)
    info = sol.stats["batch_fixing"]
    assert info["holds_forward"] == 0 and info["refix_holds"] > 0
    # one search per distinct set of float arcs, not per epoch
    assert info["refix_searches"] < len(camp.epochs) / 4
    assert np.mean(sol.quality == 1) > 0.95
    n, bad = _wrong_integers(hook, truth)
    assert n >= 10 and bad == 0
    m = evaluate(sol, camp.reference, max_dt_s=0.05)
    assert m["n_wrong_fix_3d"] == 0 and m["fixed_horizontal_error_m"]["p95"] < 0.02
