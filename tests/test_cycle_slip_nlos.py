"""Reflected (NLOS) phase jumps must never get a tight integer tie (issue 6, suburban seed-1 divergence).

A reflection adds an excess path to code and phase alike, with a C/N0 loss of 8-18 dB: the phase jumps by a
non-integer amount at the onset and back at the end, which an integer repair with a precision of ~0.1 cycle
cannot tell from a slip. Last session a 4-s loss-of-lock repair came out 13 cycles wrong after a chain of such
ties and the fixed-lag float-rtk-ins run of the simulated suburban seed 1 diverged (p95 9.63 m). These tests
inject reflections whose jumps are exact integers (the worst case for the old detector, which fixed them)
into the synthetic epochs of ``test_cycle_slip`` and check the C/N0 reflection screen of the detector; the
campaign tests score the detector against a simulation's ambiguity truth.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.config import CycleSlipConfig, load_config
from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
from fgo_nav.errors import ConfigError
from fgo_nav.records import ARC_CONTINUE, ARC_CONTINUE_FLOAT, LLI_SLIP, MotionPrediction

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_cycle_slip import SlipSim  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCREEN_OFF = dict(nlos_cn0_drop_db=None, nlos_envelope_drop_db=None, nlos_base_drop_db=None, suspect_in_s=True)


def _run_with_reflection(params: CycleSlipParams, *, onset: int = 10, end: int = 18, excess_cyc: float = 150.0,
                         step_cyc: float = 7.0, genuine_slip: float = 37.0, seed: int = 3, n_sats: int = 12):
    """Synthetic campaign: channel 3 is received by reflection on epochs [onset, end) (C/N0 45 -> 31 dB-Hz,
    phase and code + ``excess_cyc`` wavelengths, + ``step_cyc`` more from onset + 4); channel 5 slips by
    ``genuine_slip`` cycles at the onset (LLI set). Returns the rover decisions per epoch and the truth."""
    sim = SlipSim(seed, n_sats=n_sats)
    rng = np.random.default_rng(seed + 7)
    det = CycleSlipDetector(params)
    n = n_sats
    z, zi = np.zeros(n), np.zeros(n, int)
    out = []
    ep = sim.observe(z, z, zi, zi)
    det.process(ep, None, sim.x)
    for k in range(1, 30):
        x0 = sim.x.copy()
        sim.advance(1.0)
        rs = np.zeros(n)
        lli = np.zeros(n, int)
        if k == onset:
            rs[5] = genuine_slip
            lli[5] = LLI_SLIP
        ep = sim.observe(rs, z, lli, zi)
        excess = 0.0
        if onset <= k < end:
            excess = excess_cyc + (step_cyc if k >= onset + 4 else 0.0)
            ep.phase_cyc = ep.phase_cyc.copy()
            ep.phase_cyc[3] += excess
            ep.code_m = ep.code_m.copy()
            ep.code_m[3] += excess * sim.lam[3]
            ep.cn0_dbhz = ep.cn0_dbhz.copy()
            ep.cn0_dbhz[3] = 31.0
        pred = MotionPrediction(sim.x - x0 + rng.normal(0, 0.03, 3), np.eye(3) * 0.03**2)
        d = det.process(ep, pred, sim.x + rng.normal(0, 1.0, 3))
        out.append((k, d, ep.sats))
    return out, det


def _decision(out, k, j):
    for kk, d, sats in out:
        if kk == k:
            return d[(sats[j], "L1")]
    raise KeyError(k)


def test_reflection_jumps_are_never_integer_fixed():
    out, det = _run_with_reflection(CycleSlipParams())
    # onset, the excess-path step inside the reflection and its end: float ties, never a tight integer
    for k in (10, 14, 18):
        d = _decision(out, k, 3)
        assert d.action == ARC_CONTINUE_FLOAT, (k, d)
        assert not d.repaired_integer
    # no tight tie with a nonzero slip on the reflected channel at any epoch
    for k, d, sats in out:
        dd = d[(sats[3], "L1")]
        assert not (dd.action == ARC_CONTINUE and dd.slip_cycles != 0.0), (k, dd)
    # inside the reflection with a constant excess the arc continues slip-free (no float tie every epoch)
    for k in (11, 12, 13, 15, 16, 17):
        d = _decision(out, k, 3)
        assert d.action == ARC_CONTINUE and d.slip_cycles == 0.0 and not d.detected, (k, d)
    # the genuine slip on a direct channel at the same epoch is still repaired exactly
    d5 = _decision(out, 10, 5)
    assert d5.action == ARC_CONTINUE and d5.repaired_integer and d5.slip_cycles == 37.0


def test_old_behaviour_fixed_the_reflection_jumps():
    """The control: without the screen the same integer-sized reflection jumps get tight integer ties."""
    out, _ = _run_with_reflection(CycleSlipParams(**SCREEN_OFF))
    tight = [k for k in (10, 14, 18) if _decision(out, k, 3).action == ARC_CONTINUE
             and _decision(out, k, 3).slip_cycles != 0.0]
    assert len(tight) >= 2, tight


def test_satellite_first_seen_by_reflection_is_suspect_from_the_base_and_envelope():
    """A channel weak from its first epoch has no direct C/N0 of its own; the base's C/N0 for the same
    satellite (direct) and the elevation envelope of the other channels still mark it."""
    # base rule alone, envelope rule alone; the unscreened control repairs the (here genuine) 20-cycle slip:
    # the screen trades such repairs on weak channels for safety
    for kw, screened in ((dict(nlos_envelope_drop_db=None), True), (dict(nlos_base_drop_db=None), True),
                         (SCREEN_OFF, False)):
        sim = SlipSim(5, n_sats=12)
        det = CycleSlipDetector(CycleSlipParams(**kw))
        n = 12
        z, zi = np.zeros(n), np.zeros(n, int)
        j = None
        got = []
        for k in range(20):
            x0 = sim.x.copy()
            if k:
                sim.advance(1.0)
            rs = np.zeros(n)
            lli = np.zeros(n, int)
            if k == 12:
                rs[j] = 20.0
                lli[j] = LLI_SLIP
            ep = sim.observe(rs, z, lli, zi)
            if j is None:
                j = int(np.argsort(ep.el_rad)[6])     # a middle elevation: lower channels bound its envelope
            ep.cn0_dbhz = ep.cn0_dbhz.copy()
            ep.cn0_dbhz[j] = 31.0
            pred = MotionPrediction(sim.x - x0, np.eye(3) * 0.03**2) if k else None
            got.append(det.process(ep, pred, sim.x))
        d = got[12][(sim.sats[j], "L1")]
        if screened:
            assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, (kw, d)
            # before and after the slip the weak channel continues slip-free
            assert all(g[(sim.sats[j], "L1")].action == ARC_CONTINUE for g in got[1:12]), kw
        else:
            assert d.action == ARC_CONTINUE and d.repaired_integer and d.slip_cycles == 20.0, d


def test_reflection_screen_costs_little_on_direct_signals():
    """Direct channels at a steady C/N0 (45 dB-Hz) with slips: nothing is suspected, every slip repaired."""
    from test_cycle_slip import run_campaign

    from test_cycle_slip import score

    recs, det = run_campaign(11, 150, True)
    recs_off, _ = run_campaign(11, 150, True, params=CycleSlipParams(**SCREEN_OFF))
    s, s_off = score(recs), score(recs_off)
    assert s["injected"] > 50
    assert s["exact"] == s_off["exact"] and s["false_alarms"] == s_off["false_alarms"]
    assert s["detected"] == s_off["detected"] == s["injected"]
    assert det.stats.get("s_with_suspects", 0) == 0


def test_cycle_slip_config_keys_reach_the_detector(tmp_path):
    cs = CycleSlipConfig(nlos_cn0_drop_db=0.0, nonint_hold_s=5.0, repair_variance_bounds=(0.2, 3.0),
                         pfa_step2_recover=0.0, max_cn0_jump_db=12.0)
    p = cs.to_params()
    assert p.nlos_cn0_drop_db is None and p.pfa_step2_recover is None and p.max_cn0_jump_db == 12.0
    assert p.nonint_hold_s == 5.0 and p.repair_variance_bounds == (0.2, 3.0)
    assert p.nlos_envelope_drop_db == 10.0 and p.nlos_base_drop_db == 8.0
    # every detector parameter has a config key of the same name
    import dataclasses

    assert {f.name for f in dataclasses.fields(CycleSlipParams)} <= {f.name for f in dataclasses.fields(CycleSlipConfig)}


@pytest.mark.parametrize("text,key", [("nlos_cn0_dorp_db = 5.0", "nlos_cn0_dorp_db"),
                                      ("pfa_step1 = 1.5", "pfa_step1"),
                                      ("repair_variance_bounds = [4.0, 1.0]", "repair_variance_bounds"),
                                      ("weighting = \"snr\"", "weighting"),
                                      ("nlos_base_drop_db = -1.0", "nlos_base_drop_db")])
def test_cycle_slip_config_errors_name_the_key(tmp_path, text, key):
    obs = tmp_path / "r.obs"
    obs.write_text("x")
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[inputs]\nrover_obs = "{obs}"\n[cycle_slip]\n{text}\n')
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    assert err.value.key == key and err.value.section == "cycle_slip"
    assert str(cfg) in str(err.value)


def _simulate(tmp_path, scenario, seed, duration):
    from fgo_nav.sim.campaign import simulate_campaign

    d = tmp_path / f"{scenario}_{seed}"
    simulate_campaign(d, scenario=scenario, seed=seed, duration_s=duration)
    return d


def test_simulated_urban_canyon_excerpt_reflections_not_tied(tmp_path):
    """120 s of the simulated urban canyon (seed 0): scored against events.csv / the ambiguity truth."""
    from fgo_nav.slip_report import run_on_simulation

    d = _simulate(tmp_path, "urban-canyon", 0, 120.0)
    r, st = run_on_simulation(d, aided=True)
    off, _ = run_on_simulation(d, aided=True, params=CycleSlipParams(**SCREEN_OFF))
    # last session's detector: 42 integer ties of reflected phases, 11 wrong re-acquisitions, and 10 direct
    # channel-epochs carrying a wrong integer on this excerpt
    assert off["nlos_repaired_wrong"] >= 30 and off["chain_los_wrong"] > 0
    assert r["nlos_repaired_wrong"] <= 2
    assert r["relocks_wrong"] == 0
    assert r["chain_los_wrong"] == 0 and r["chain_los_epochs"] > 500
    assert r["detected"] == r["injected"]
    assert r["ge5_los_repaired_exact"] == r["ge5_los_detected"] > 0
    los_clean = r["satellite_epochs"] - r["injected"] - r["nlos_satellite_epochs"]
    assert (r["false_alarms"] - r["nlos_false_alarms"]) / los_clean <= 0.005


@pytest.mark.slow
def test_suburban_seed1_fixed_lag_does_not_diverge(tmp_path):
    """The run that diverged (p95 9.63 m); lli-only gives 0.221 m: within 20 % of it."""
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    d = tmp_path / "s1"
    subprocess.run([sys.executable, "-m", "fgo_nav.cli", "simulate", "--scenario", "suburban", "--seed", "1",
                    "--duration", "90", "--out", str(d)], check=True, env=env, capture_output=True)
    out = tmp_path / "r1"
    subprocess.run([sys.executable, "-m", "fgo_nav.cli", "run", str(d / "config.toml"), "--mode", "float-rtk-ins",
                    "--solver", "fixed-lag", "--out", str(out)], check=True, env=env, capture_output=True)
    m = json.loads((out / "metrics.json").read_text())
    assert m["horizontal_error_m"]["p95"] <= 1.2 * 0.221


def test_chain_metric_counts_integer_errors_carried_onto_direct_signals(tmp_path):
    """``chain_los_wrong``: a wrong tight tie counts on every later direct epoch of its chain until a float
    tie cuts it; inside a reflection (G02) a tie pair that cancels leaves the direct epochs after it right."""
    from fgo_nav.records import SlipDecision
    from fgo_nav.slip_report import evaluate_against_events
    from test_cycle_slip import _write_events

    ev = tmp_path / "events.csv"
    _write_events(ev, [
        ("slip", "102.0000", "102.0000", "G01", "rover", "L1", 5, 1),
        ("nlos", "102.0000", "103.0000", "G02", "rover", "", 0, 0),
    ])
    C, F = ARC_CONTINUE, ARC_CONTINUE_FLOAT
    plain = SlipDecision()
    log = []
    for t in (100.0, 101.0, 102.0, 103.0, 104.0, 105.0, 106.0):
        d = {("G01", "L1"): plain, ("G02", "L1"): plain}
        if t == 102.0:
            d[("G01", "L1")] = SlipDecision(C, 4.0, detected=True, repaired_integer=True)   # one cycle off
            d[("G02", "L1")] = SlipDecision(C, 150.0, detected=True, repaired_integer=True)  # reflection onset
        if t == 104.0:
            d[("G02", "L1")] = SlipDecision(C, -150.0, detected=True, repaired_integer=True)  # and its end
        if t == 105.0:
            d[("G01", "L1")] = SlipDecision(F, 0.2, 900.0, detected=True)
        log.append((t, d))
    rep = evaluate_against_events(log, ev)
    # G01: tight at 101, 102 (wrong), 103 (wrong), 104 (wrong), float at 105, 106 right -> 3 wrong of 5
    # G02: direct and tight at 101, 104 (sum 0: right), 105, 106 -> 0 wrong of 4
    assert rep["chain_los_epochs"] == 5 + 4
    assert rep["chain_los_wrong"] == 3
    assert rep["nlos_repaired_wrong"] == 2          # onset and end ties both count as wrong integers
