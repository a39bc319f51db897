"""Direct-signal slips the detector left float (issue 6): suspected channels at rest, and the case-b clock.

The C/N0 screen cannot tell a reflection from a direct signal weakened near a building edge (diffraction, 2-8 dB
in the simulator): both are kept out of S and their jumps are integer-fixed only inside a steady reflection whose
geometry the other steady channels vouch for. At rest the geometry cannot change (the reflecting wall changes
only when the reflection point passes a building boundary), so a lone suspected channel needs no witness then;
on the simulated suburban campaigns (seeds 0-2) that was the reason 4 of the remaining direct-signal slips and 3
slips inside a steady reflection were left float. These tests stand the vehicle still, weaken one channel by
9 dB (a constant, non-integer excess path on it) and slip it, with the rule switched off as the control; the
same slip while driving, or with another steady channel showing a path change, must stay float.

When no S can be confirmed (case b) the clock comes from the Dopplers; a reflected Doppler carries its excess
path's rate, so the suspected channels' Dopplers are left out (the last test).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
from fgo_nav.errors import ConfigError
from fgo_nav.records import ARC_CONTINUE, ARC_CONTINUE_FLOAT, LLI_SLIP, MotionPrediction

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_cycle_slip import SlipSim  # noqa: E402


class ParkedSim(SlipSim):
    """SlipSim whose vehicle stands still (``speed_mps`` = 0) or drives straight at ``speed_mps``."""

    def __init__(self, seed: int, speed_mps: float = 0.0, **kw):
        super().__init__(seed, **kw)
        self.speed = speed_mps

    def advance(self, dt: float, h: float = 0.01):
        self.x = self.x + self._vel() * dt
        self.clk_r += self.drift_r * dt
        self.clk_b += self.drift_b * dt
        self.t += dt


def _run(params: CycleSlipParams, *, speed_mps: float = 0.0, slip: float = -6.0, seed: int = 3, n_sats: int = 12,
         k_event: int = 12, weak: tuple[int, ...] = (4,), other_change_cyc: float = 0.0):
    """Weaken the channels ``weak`` by 9 dB from epoch 3 on (a constant non-integer excess path on them); at
    ``k_event`` the first slips by ``slip`` cycles (LLI set) and, with ``other_change_cyc``, the excess path of
    the second changes by that much. Returns the decisions of the slip epoch and the slipped channel."""
    sim = ParkedSim(seed, speed_mps=speed_mps, n_sats=n_sats)
    rng = np.random.default_rng(seed + 7)
    det = CycleSlipDetector(params)
    z, zi = np.zeros(n_sats), np.zeros(n_sats, int)
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    excess = 7.37 + np.zeros(n_sats)        # [cycles]
    out = None
    for k in range(1, k_event + 1):
        x0 = sim.x.copy()
        sim.advance(1.0)
        rs, lli = np.zeros(n_sats), np.zeros(n_sats, int)
        if k == k_event:
            rs[weak[0]] = slip
            lli[weak[0]] = LLI_SLIP
            if len(weak) > 1:
                excess[weak[1]] += other_change_cyc
        ep = sim.observe(rs, z, lli, zi)
        if k >= 3:
            w = list(weak)
            ep.phase_cyc = ep.phase_cyc.copy()
            ep.phase_cyc[w] += excess[w]
            ep.cn0_dbhz = ep.cn0_dbhz.copy()
            ep.cn0_dbhz[w] = 36.0
        pred = MotionPrediction(sim.x - x0 + rng.normal(0, 0.03, 3), np.eye(3) * 0.03**2)
        out = det.process(ep, pred, sim.x + rng.normal(0, 1.0, 3))
    return out, sim.sats[weak[0]], det


def test_lone_suspect_slip_at_rest_is_repaired_exactly():
    out, sat, det = _run(CycleSlipParams())
    d = out[(sat, "L1")]
    assert d.action == ARC_CONTINUE and d.repaired_integer and d.slip_cycles == -6.0, d
    assert det.stats.get("steady_still", 0) >= 1
    # every other channel continues slip-free
    assert all(v.action == ARC_CONTINUE and v.slip_cycles == 0.0 for key, v in out.items() if key[0] != sat)


def test_rule_off_leaves_the_lone_suspect_slip_float():
    """The control: without the standstill rule the lone suspect has no witness and stays float."""
    out, sat, _det = _run(CycleSlipParams(nlos_steady_still_m=None))
    d = out[(sat, "L1")]
    assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, d
    assert abs(d.slip_cycles + 6.0) < 0.3, d


def test_the_same_slip_while_driving_stays_float():
    """Moving, the wall may change: a lone suspect (no witness on its side) is not vouched for."""
    out, sat, det = _run(CycleSlipParams(), speed_mps=10.0)
    d = out[(sat, "L1")]
    assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, d
    assert det.stats.get("steady_still", 0) == 0


def test_creeping_beyond_the_bound_stays_float():
    """0.12 m/s: below the standing speed of the witness rule (0.2 m per epoch), above the standstill bound
    (0.05 m)."""
    out, sat, det = _run(CycleSlipParams(), speed_mps=0.12)
    d = out[(sat, "L1")]
    assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, d
    assert det.stats.get("steady_still", 0) == 0


def test_a_path_change_on_another_steady_channel_still_vetoes():
    """At rest, a second weakened channel whose excess path jumps by 0.43 cycle at the slip epoch (something
    changed: a moving reflector) keeps the slip float, as the witness rule does."""
    out, sat, _det = _run(CycleSlipParams(), weak=(4, 7), other_change_cyc=0.43)
    d = out[(sat, "L1")]
    assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, d
    out, sat, _det = _run(CycleSlipParams(), weak=(4, 7), other_change_cyc=0.0)
    d = out[(sat, "L1")]
    assert d.action == ARC_CONTINUE and d.slip_cycles == -6.0, d


def test_non_integer_jump_at_rest_stays_float():
    out, sat, _det = _run(CycleSlipParams(), slip=-6.45)
    d = out[(sat, "L1")]
    assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, d


def _case_b_run(params: CycleSlipParams, *, seed: int = 5, n_sats: int = 12, n_sus: int = 5):
    """Every unsuspected channel slips at epoch 6 (distinct sizes, no LLI), and the last ``n_sus`` channels are
    reflections (C/N0 9 dB below the base's) whose excess paths grow at different rates (2-4.4 m/s), on phase
    and Doppler alike: no S can be confirmed (case b), and the reflected Dopplers carry their path rates.
    Returns the slip epoch's decisions, the true rover slips, the satellites and the detector."""
    sim = SlipSim(seed, n_sats=n_sats)
    rng = np.random.default_rng(seed + 3)
    det = CycleSlipDetector(params)
    z, zi = np.zeros(n_sats), np.zeros(n_sats, int)
    refl = np.arange(n_sats) >= n_sats - n_sus
    rates = np.where(refl, 2.0 * (1.0 + 0.3 * np.cumsum(refl)), 0.0)      # [m/s]
    excess = np.zeros(n_sats)
    for k in range(7):
        x0 = sim.x.copy()
        if k:
            sim.advance(1.0)
            excess += rates
        rs = np.zeros(n_sats)
        if k == 6:
            rs[~refl] = [3, -7, 11, 17, -23, 29, 41][: int(np.sum(~refl))]
        ep = sim.observe(rs, z, zi, zi)
        ep.phase_cyc = ep.phase_cyc + excess / sim.lam
        ep.doppler_hz = ep.doppler_hz - rates / sim.lam
        ep.cn0_dbhz = np.where(refl, 36.0, 45.0)
        pred = None if k == 0 else MotionPrediction(sim.x - x0 + rng.normal(0, 0.03, 3), np.eye(3) * 0.03**2)
        n_b = det.stats["case_b"]
        out = det.process(ep, pred, sim.x + rng.normal(0, 1.0, 3))
    assert det.stats["case_b"] == n_b + 1       # the slip epoch is a case b
    return out, rs, sim.sats, refl, det


def test_case_b_clock_from_unsuspected_dopplers():
    """Case b takes theta from the Dopplers: those of suspected channels (a reflection's Doppler follows its
    phase, excess-path rate included) shifted the clock, hence every float, by ~3 cycles here (on the simulated
    urban canyon, seed 0, a direct slip of -18 came out -15.94). Without them every unsuspected float is within
    0.5 cycle of its slip."""
    out, rs, sats, refl, det = _case_b_run(CycleSlipParams())
    err = np.array([out[(s, "L1")].slip_cycles - rs[i] for i, s in enumerate(sats) if not refl[i]])
    assert all(out[(s, "L1")].action == ARC_CONTINUE_FLOAT for i, s in enumerate(sats) if not refl[i])
    assert np.max(np.abs(err)) < 0.5, err
    assert det.stats.get("case_b_clean_doppler", 0) == 1
    # the control: every Doppler in the estimate (suspects allowed everywhere) shifts them all alike
    out, rs, sats, refl, det = _case_b_run(CycleSlipParams(suspect_in_s=True))
    assert det.stats.get("case_b_clean_doppler", 0) == 0
    err = np.array([out[(s, "L1")].slip_cycles - rs[i] for i, s in enumerate(sats) if not refl[i]])
    assert np.all(err < -1.5), err


def test_standstill_parameter_is_checked():
    with pytest.raises(ConfigError, match="nlos_steady_still_m"):
        CycleSlipParams(nlos_steady_still_m=0.0)
    with pytest.raises(ConfigError, match="nlos_steady_still_m"):
        CycleSlipParams(nlos_steady_still_m=float("nan"))
    CycleSlipParams(nlos_steady_still_m=None)
    # the config key: 0 switches the rule off
    from fgo_nav.config import CycleSlipConfig

    assert CycleSlipConfig(nlos_steady_still_m=0.0).to_params().nlos_steady_still_m is None
    assert CycleSlipConfig().to_params().nlos_steady_still_m == CycleSlipParams().nlos_steady_still_m == 0.05
