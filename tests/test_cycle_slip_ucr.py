"""Float ties of precisely measured non-integer jumps (issue 6: csdr against lli-only on the real ucr drive).

On the real UC Riverside u-blox drive (float-rtk batch, no IMU) csdr was 2.5 cm worse than lli-only at p95.
The reference trajectory gives the between-epoch single-difference jump of every channel (phase minus the
reference geometry, common clock removed), and against it csdr's decisions are the better ones (23 wrong
continuations against lli-only's 41, which include missed 6-11 cycle slips). The cost was the 531 float ties
(30-cycle sigma), 365 of them within 0.15 cycle of a (half-)integer jump: replacing only those by the
reference's integer took p95 from 0.070 to 0.033 m. ``CycleSlipParams.float_tie_from_estimate`` ties such
floats with their own estimate's variance instead (0.070 -> 0.051 m); it is off by default because with an
inertial prediction it made ucr float-rtk-ins and the simulated urban canyon worse (see its docstring).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
from fgo_nav.records import ARC_CONTINUE, ARC_CONTINUE_FLOAT, MotionPrediction

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_cycle_slip import SlipSim  # noqa: E402

STEP_CYC = 0.3


def _step_run(params: CycleSlipParams, *, weak: bool = False, seed: int = 5, n_sats: int = 12, k_step: int = 15,
              n_epochs: int = 18, step_cyc: float = STEP_CYC):
    """Drive; from ``k_step`` on, rover channel 4 carries a constant extra ``step_cyc`` (a non-integer phase
    step, no LLI). With ``weak`` that channel is 9 dB weaker from epoch 3 on (the reflection screen suspects it).
    Returns the decisions of the step epoch, of the epoch after, and the channel."""
    sim = SlipSim(seed, n_sats=n_sats)
    rng = np.random.default_rng(seed + 11)
    det = CycleSlipDetector(params)
    z, zi = np.zeros(n_sats), np.zeros(n_sats, int)
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    out = {}
    for k in range(1, n_epochs + 1):
        x0, c0 = sim.x.copy(), sim.clk_r
        sim.advance(1.0)
        ep = sim.observe(z, z, zi, zi)
        if k >= k_step:
            ep.phase_cyc = ep.phase_cyc.copy()
            ep.phase_cyc[4] += step_cyc
        if weak and k >= 3:
            ep.cn0_dbhz = ep.cn0_dbhz.copy()
            ep.cn0_dbhz[4] = 36.0
        pred = MotionPrediction(sim.x - x0 + rng.normal(0, 0.03, 3), np.eye(3) * 0.03**2,
                                sim.clk_r - c0 + rng.normal(0, 0.1), 0.01)
        out[k] = det.process(ep, pred, sim.x + rng.normal(0, 1.0, 3))
    key = (sim.sats[4], "L1")
    return out[k_step][key], out[k_step + 1][key], det


def test_non_integer_step_is_tied_with_its_precision():
    d, after, _ = _step_run(CycleSlipParams(float_tie_from_estimate=True))
    assert d.action == ARC_CONTINUE_FLOAT
    sd = np.sqrt(d.sigma2_cyc2)
    # the estimate's own precision (5 mm phases: a few hundredths of a cycle), not the paper's 30 cycles
    assert sd < 0.1
    assert abs(d.slip_cycles - STEP_CYC) < max(5.0 * sd, 0.05)
    # the step is a constant offset: the next interval is slip-free
    assert after.action == ARC_CONTINUE and after.slip_cycles == 0.0


def test_paper_tie_by_default_and_for_suspects():
    d, _, _ = _step_run(CycleSlipParams())
    assert d.action == ARC_CONTINUE_FLOAT
    assert d.sigma2_cyc2 >= 900.0
    assert abs(d.slip_cycles - STEP_CYC) < 0.1
    # a suspected reflection's jump may be the excess path's: the paper's tie even with the option (a weak
    # channel's jump below its precision and half a cycle continues slip-free, hence the larger step)
    d, _, _ = _step_run(CycleSlipParams(float_tie_from_estimate=True), weak=True, step_cyc=0.7)
    assert d.action == ARC_CONTINUE_FLOAT
    assert abs(d.slip_cycles - 0.7) < 0.2
    assert d.sigma2_cyc2 >= 900.0
    d, _, _ = _step_run(CycleSlipParams(float_tie_from_estimate=True), step_cyc=0.7)
    assert d.action == ARC_CONTINUE_FLOAT and d.sigma2_cyc2 < 0.01


def test_option_changes_only_float_tie_variances():
    from test_cycle_slip import run_campaign

    on, _ = run_campaign(3, 150, True, params=CycleSlipParams(inertial_aiding=True, float_tie_from_estimate=True))
    off, _ = run_campaign(3, 150, True, params=CycleSlipParams(inertial_aiding=True))
    assert len(on) == len(off)
    for a, b in zip(on, off):
        da, db = a[4], b[4]
        # the option changes float-tie variances only: actions, slips and the other ties are the same
        assert (da.action, da.slip_cycles, da.detected) == (db.action, db.slip_cycles, db.detected)
        if da.action != ARC_CONTINUE_FLOAT:
            assert da.sigma2_cyc2 == db.sigma2_cyc2
        else:
            assert db.sigma2_cyc2 >= 900.0


@pytest.mark.slow
def test_ucr_float_rtk_batch_with_estimate_ties(ucr_dir, tmp_path):
    """Real ucr drive, float-rtk batch (~25 s CPU per run): the option against the default."""
    import dataclasses

    from fgo_nav import evaluate, pipeline
    from fgo_nav.config import load_config

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_accuracy as ba

    p = tmp_path / "ucr.toml"
    p.write_text(ba.UCR_TOML.format(d=ucr_dir, gnss_extra="", slip="csdr",
                                    off=", ".join(map(str, ba.UCR_OFFSET_ENU_M))))
    cfg = load_config(p)
    camp0 = pipeline.load_campaign(cfg, need_base=True)
    p95 = {}
    for on in (False, True):
        c = dataclasses.replace(cfg, cycle_slip=dataclasses.replace(cfg.cycle_slip, float_tie_from_estimate=on))
        sol = pipeline.solve(dataclasses.replace(camp0, cfg=c), "float-rtk", "batch")
        h = evaluate.horizontal_errors(sol, camp0.reference, offset_enu_m=ba.UCR_OFFSET_ENU_M).horizontal_m
        p95[on] = float(np.percentile(h, 95))
    # measured: 0.070 -> 0.051 m (batch_workers 1)
    assert p95[True] < 0.058 < p95[False]
