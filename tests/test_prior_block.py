"""Step 2's block test of the inertial prediction (``CycleSlipParams.prior_block_test``, issue 6).

The prediction rows are one observation (one integrated inertial error). A prediction 20 cm off that claims
3 cm conflicts with every phase at once; snooping then removes the precise, slip-free phases that disagree with it
and leaves them float (on the simulated urban canyon, seed 3, E11 at 303 s, the only direct phase). The block test
drops the prediction instead when the phases alone pass step 2 and the prediction is the more significant outlier;
when the phase-only S cannot be confirmed, the paper's snooping stands.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.config import CycleSlipConfig
from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
from fgo_nav.records import ARC_CONTINUE, LLI_SLIP, MotionPrediction

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_cycle_slip import SlipSim  # noqa: E402


def _run(on: bool, *, seed: int, n_sats: int, bias_m, k_event: int = 8, slip: tuple | None = None):
    """Honest predictions (1 cm) until ``k_event``, where the prediction is off by ``bias_m`` with a 3-cm
    covariance; ``slip = (channel, cycles)`` slips a rover channel at that epoch. Returns its decisions."""
    sim = SlipSim(seed, n_sats=n_sats, n_glonass=0)
    rng = np.random.default_rng(seed + 1)
    det = CycleSlipDetector(CycleSlipParams(prior_block_test=on))
    z, zi = np.zeros(n_sats), np.zeros(n_sats, int)
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    out = None
    for k in range(1, k_event + 1):
        x0 = sim.x.copy()
        sim.advance(1.0)
        rs, lli = np.zeros(n_sats), np.zeros(n_sats, int)
        if k == k_event and slip is not None:
            rs[slip[0]] = slip[1]
            lli[slip[0]] = LLI_SLIP
        ep = sim.observe(rs, z, lli, zi)
        dx = sim.x - x0 + rng.normal(0, 0.01, 3)
        if k == k_event:
            dx = dx + np.asarray(bias_m, float)
        out = det.process(ep, MotionPrediction(dx, np.eye(3) * 0.03**2), sim.x + rng.normal(0, 1.0, 3))
    return out, det, sim


def _not_plain(out):
    return sorted(k[0] for k, v in out.items() if not (v.action == ARC_CONTINUE and v.slip_cycles == 0.0))


@pytest.mark.parametrize("seed,n_sats,bias", [(0, 6, (0.2, 0, 0)), (3, 6, (0, 0.2, 0)), (4, 6, (0, 0, 0.2)),
                                              (1, 5, (0.15, 0.15, 0))])
def test_a_wrong_prediction_does_not_cost_slip_free_phases(seed, n_sats, bias):
    off, _d0, _s = _run(False, seed=seed, n_sats=n_sats, bias_m=bias)
    on, det, _s = _run(True, seed=seed, n_sats=n_sats, bias_m=bias)
    # the control: snooping against the wrong prediction takes slip-free phases out (false alarms)
    assert _not_plain(off), off
    # the block test drops the prediction: every channel continues slip-free
    assert _not_plain(on) == [], on
    assert det.stats.get("prior_block_rejected", 0) >= 1 and det.stats.get("prior_block_dropped", 0) >= 1


def test_an_honest_prediction_is_kept_and_decisions_are_unchanged():
    off, _d, _s = _run(False, seed=2, n_sats=8, bias_m=(0, 0, 0), slip=(3, -7.0))
    on, det, sim = _run(True, seed=2, n_sats=8, bias_m=(0, 0, 0), slip=(3, -7.0))
    assert det.stats.get("prior_block_rejected", 0) == 0
    assert {k: (v.action, v.slip_cycles) for k, v in on.items()} == {k: (v.action, v.slip_cycles) for k, v in off.items()}
    d = on[(sim.sats[3], "L1")]
    assert d.action == ARC_CONTINUE and d.slip_cycles == -7.0


def test_a_slip_under_a_wrong_prediction_is_still_repaired():
    on, _det, sim = _run(True, seed=0, n_sats=7, bias_m=(0.2, 0, 0), slip=(2, 5.0))
    d = on[(sim.sats[2], "L1")]
    assert d.action == ARC_CONTINUE and d.slip_cycles == 5.0, d
    assert _not_plain(on) == [sim.sats[2]]


def test_without_redundancy_the_papers_snooping_stands():
    """When the phase-only S cannot be confirmed, the result is the one without the block test."""
    off, _d, _s = _run(False, seed=5, n_sats=5, bias_m=(0.2, 0, 0))
    on, det, _s = _run(True, seed=5, n_sats=5, bias_m=(0.2, 0, 0))
    assert det.stats.get("prior_block_rejected", 0) >= 1 and det.stats.get("prior_block_dropped", 0) == 0
    assert {k: (v.action, v.slip_cycles) for k, v in on.items()} == {k: (v.action, v.slip_cycles) for k, v in off.items()}


def test_config_key_reaches_the_detector():
    assert CycleSlipConfig().prior_block_test is True
    assert CycleSlipConfig(prior_block_test=False).to_params(None).prior_block_test is False
