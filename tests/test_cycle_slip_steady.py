"""Integer repair of slips inside a steady reflection (issue 6: most urban-canyon slips are on reflected phases).

A reflected phase carries an excess path ``2 d cos(el) |sin(az - psi)|`` + const (a vertical wall at distance
``d`` across the street): between two epochs of the same reflection it does not change unless the wall, the
heading or the street side changes, so a slip there is ``integer + 0`` and can be repaired. A new wall moves the
excess path of every channel reflected on that side at once (``shift * 2 cos(el) |sin(az - psi)|``); the
detector must then leave the jump float. These tests drive straight, reflect the channels of one side of the
street (C/N0 9 dB below their direct level, a constant non-integer excess) and check both cases, with the rule
switched off as the control.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
from fgo_nav.records import ARC_CONTINUE, ARC_CONTINUE_FLOAT, LLI_SLIP, MotionPrediction

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_cycle_slip import SlipSim  # noqa: E402


class StraightSim(SlipSim):
    """SlipSim driving a straight line at constant speed (no yaw: no turn-induced excess-path change)."""

    def advance(self, dt: float, h: float = 0.01):
        self.x = self.x + self._vel() * dt
        self.clk_r += self.drift_r * dt
        self.clk_b += self.drift_b * dt
        self.t += dt


def _side_factor(sim: SlipSim, ep):
    """Side of the street (+1/-1) and cos(el) |sin(az - psi)| of each satellite, from the true velocity."""
    up = sim.x / np.linalg.norm(sim.x)
    v = sim._vel()
    v = v - (v @ up) * up
    v /= np.linalg.norm(v)
    d = ep.sat_pos_ecef_m - sim.x
    e = d / np.linalg.norm(d, axis=1)[:, None]
    cr = np.cross(v[None, :], e) @ up
    e_h = np.linalg.norm(e - (e @ up)[:, None] * up[None, :], axis=1)
    return np.sign(cr), np.abs(cr), np.abs(cr) / e_h


def _run(params: CycleSlipParams, *, cand_change_cyc: float = 0.0, slip: float = 23.0, seed: int = 11,
         n_sats: int = 14, k_event: int = 12):
    """Reflect one side from epoch 3 on; at ``k_event`` one reflected channel slips (LLI set) and, with
    ``cand_change_cyc``, the wall of that side moves by the amount that changes the slipped channel's excess
    path by exactly that many cycles (the others by other, non-integer amounts). Returns the decisions per
    epoch, the reflected channels and the slipped one."""
    sim = StraightSim(seed, n_sats=n_sats)
    rng = np.random.default_rng(seed + 5)
    det = CycleSlipDetector(params)
    z, zi = np.zeros(n_sats), np.zeros(n_sats, int)
    ep = sim.observe(z, z, zi, zi)
    side, _f, sin_a = _side_factor(sim, ep)
    # reflect the side with more satellites; the slipping channel is one clearly off the street axis
    s0 = 1.0 if np.sum(side > 0) >= np.sum(side < 0) else -1.0
    refl = np.flatnonzero(side == s0)
    cand = int(refl[np.argmax(sin_a[refl])])
    excess = rng.uniform(20.0, 60.0, n_sats) + 0.37     # constant excess path [cycles], not an integer
    det.process(ep, None, sim.x)
    out = []
    for k in range(1, 20):
        x0 = sim.x.copy()
        sim.advance(1.0)
        rs = np.zeros(n_sats)
        lli = np.zeros(n_sats, int)
        if k == k_event:
            rs[cand] = slip
            lli[cand] = LLI_SLIP
        ep = sim.observe(rs, z, lli, zi)
        if k >= 3:
            ex = excess.copy()
            if k >= k_event:
                _s, f_now, _sa = _side_factor(sim, ep)
                wall_shift_m = cand_change_cyc * sim.lam[cand] / (2.0 * f_now[cand])
                ex = ex + wall_shift_m * 2.0 * f_now / sim.lam
            ep.phase_cyc = ep.phase_cyc.copy()
            ep.phase_cyc[refl] += ex[refl]
            ep.code_m = ep.code_m.copy()
            ep.code_m[refl] += ex[refl] * sim.lam[refl]
            ep.cn0_dbhz = ep.cn0_dbhz.copy()
            ep.cn0_dbhz[refl] = 36.0
        pred = MotionPrediction(sim.x - x0 + rng.normal(0, 0.03, 3), np.eye(3) * 0.03**2)
        out.append(det.process(ep, pred, sim.x + rng.normal(0, 1.0, 3)))
    return out, [sim.sats[j] for j in refl], sim.sats[cand], k_event


def test_slip_inside_steady_reflection_is_repaired_exactly():
    out, refl, cand, k = _run(CycleSlipParams())
    assert len(refl) >= 4, refl
    d = out[k - 1][(cand, "L1")]
    assert d.action == ARC_CONTINUE and d.repaired_integer and d.slip_cycles == 23.0, d
    # the other reflected channels continue slip-free inside the reflection (after the onset's float tie)
    for kk in range(4, 19):
        for s in refl:
            dd = out[kk - 1][(s, "L1")]
            if s != cand or kk != k:
                assert dd.action == ARC_CONTINUE and dd.slip_cycles == 0.0, (kk, s, dd)
    # the onset itself (C/N0 step, excess path appears) is never integer-fixed
    for s in refl:
        assert out[2][(s, "L1")].action == ARC_CONTINUE_FLOAT, s


def test_rule_off_leaves_the_steady_slip_float():
    """The control: with ``nlos_steady_cn0_db=None`` (last session's screen) the same slip stays float."""
    out, _refl, cand, k = _run(CycleSlipParams(nlos_steady_cn0_db=None))
    d = out[k - 1][(cand, "L1")]
    assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, d


def test_wall_change_with_slip_is_not_integer_fixed():
    """A new wall moves the excess path of the whole side at the slip epoch, here by exactly 3 cycles on the
    slipped channel: its jump (26) is a whole number, so no test of that channel alone can tell it from a
    slip; the other channels of that side move by non-integer amounts and must keep it float. No reflected
    channel gets a tight nonzero tie."""
    out, refl, cand, k = _run(CycleSlipParams(), cand_change_cyc=3.0)
    d = out[k - 1][(cand, "L1")]
    assert d.action == ARC_CONTINUE_FLOAT and not d.repaired_integer, d
    for kk, dec in enumerate(out, start=1):
        for s in refl:
            dd = dec[(s, "L1")]
            assert not (dd.action == ARC_CONTINUE and dd.slip_cycles != 0.0), (kk, s, dd)


def test_small_wall_change_is_caught_by_the_witnesses():
    """A wall shift of one cycle on the slipped channel (a few cm: a fraction of a cycle on the others,
    within their own zero tests) is still seen by the other channels of that side together."""
    out, _refl, cand, k = _run(CycleSlipParams(), cand_change_cyc=1.0)
    d = out[k - 1][(cand, "L1")]
    assert not (d.action == ARC_CONTINUE and d.repaired_integer), d


def test_wall_checks_are_what_keep_the_integer_out(monkeypatch):
    """The control for the two tests above: a rule that trusts every steady channel ties 26 and 24."""

    def trusting(self, steady, a, q, *args):
        return steady.copy(), np.zeros(a.size), np.zeros(a.size)

    monkeypatch.setattr(CycleSlipDetector, "_steady_reflection", trusting)
    got = []
    for change in (3.0, 1.0):
        out, _refl, cand, k = _run(CycleSlipParams(), cand_change_cyc=change)
        got.append(out[k - 1][(cand, "L1")])
    assert [(d.action, d.slip_cycles) for d in got] == [(ARC_CONTINUE, 26.0), (ARC_CONTINUE, 24.0)], got


def test_steady_rule_parameters_are_checked():
    import pytest

    from fgo_nav.errors import ConfigError

    with pytest.raises(ConfigError, match="nlos_steady_cn0_db"):
        CycleSlipParams(nlos_steady_cn0_db=0.0)
    with pytest.raises(ConfigError, match="nlos_steady_witnesses"):
        CycleSlipParams(nlos_steady_witnesses=0)


def test_report_scores_steady_and_transition_slips_apart(tmp_path):
    """``ge5_steady_*`` (slip inside one reflected run), ``ge5_transition_*`` (a reflection starting or
    ending between the epochs) and the per-slip ``details`` of :func:`evaluate_against_events`."""
    from test_cycle_slip import _write_events

    from fgo_nav.records import SlipDecision
    from fgo_nav.slip_report import evaluate_against_events

    ev = tmp_path / "events.csv"
    _write_events(ev, [
        ("nlos", "100.0000", "110.0000", "G01", "rover", "", 0, 0),
        ("nlos", "103.0000", "110.0000", "G02", "rover", "", 0, 0),
        ("slip", "105.0000", "105.0000", "G01", "rover", "L1", 7, 1),
        ("slip", "103.0000", "103.0000", "G02", "rover", "L1", -4, 1),
        ("slip", "105.0000", "105.0000", "G03", "rover", "L1", 12, 0),
    ])
    C, F = ARC_CONTINUE, ARC_CONTINUE_FLOAT
    sats = [f"G{i:02d}" for i in range(1, 9)]
    log = []
    for t in np.arange(100.0, 108.0):
        d = {(s, "L1"): SlipDecision() for s in sats}
        if t == 103.0:
            d[("G02", "L1")] = SlipDecision(F, 31.6, 900.0, detected=True)           # onset: slip + excess path
        if t == 105.0:
            d[("G01", "L1")] = SlipDecision(C, 7.0, detected=True, repaired_integer=True)
            d[("G03", "L1")] = SlipDecision(C, 12.0, detected=True, repaired_integer=True)
        log.append((float(t), d))
    details = []
    rep = evaluate_against_events(log, ev, details=details)
    assert (rep["ge5_detected"], rep["ge5_repaired_exact"], rep["ge5_repaired_wrong"]) == (3, 2, 0)
    assert (rep["ge5_los_detected"], rep["ge5_los_repaired_exact"]) == (1, 1)
    assert (rep["ge5_steady_detected"], rep["ge5_steady_repaired_exact"], rep["ge5_steady_repaired_wrong"]) == (1, 1, 0)
    assert (rep["ge5_transition_detected"], rep["ge5_transition_repaired_exact"]) == (1, 0)
    got = {(r["key"][0], r["t"]): (r["reflection"], r["truth"]) for r in details}
    assert got == {("G01", 105.0): ("steady", 7), ("G02", 103.0): ("onset", -4), ("G03", 105.0): ("direct", 12)}
