"""New-arc ambiguity priors at an epoch whose initial value the 30-m reset moved (weak, often interrupted arcs).

A new SD ambiguity arc gets a prior centred on ``geo0`` (this epoch's SD phase minus the geometry and the code
clock at the epoch's linearisation point) with ``amb_prior_sigma_cyc`` (20 cycles). When the 30-m reset
(``GraphParams.init_reset_m``) has moved that point to the initialiser's fix, a bad canyon DGNSS fix puts every
new arc's prior centre off by the fix error projected on its line of sight (urban seed 0 at 531 s: a fix 1.6 km
off, BeiDou priors 6000 cycles off at 20-cycle sigma; with the carrier-phase mask at 30 dB-Hz the weak channels
restart arcs every few epochs and the batch ended 89 m off). When no code fix replaced the reset value, the
prior is widened by the disagreement between the motion model and the reset value, so the arcs started there
follow their data, not the bad fix.
"""

from __future__ import annotations

import numpy as np
import pytest

import synthetic as syn
from fgo_nav.estimators import graph as G
from fgo_nav.records import ARC_NEW, SlipDecision

BAD = 8                 # epoch whose initial solution is far off
OFFSET_M = 1500.0       # >> init_reset_m (30 m), and beyond the code fix's acceptance radius (10 x 30 m)


def _run(epochs, imu, truth, offset_m, record=None):
    init = syn.noisy_init(truth, 0.3)
    init.pos_ecef_m = init.pos_ecef_m.copy()
    init.pos_ecef_m[BAD] += np.array([offset_m, -0.6 * offset_m, 0.3 * offset_m])
    # every second satellite (never the DD reference: the highest in the first epoch) starts a new arc at BAD,
    # as the weak, often interrupted channels of the canyon do
    e0 = epochs[0]
    ref = {s: e0.sats[max((j for j in range(e0.n) if e0.systems[j] == s), key=lambda j: e0.el_rad[j])]
           for s in set(e0.systems)}
    restart = [s for k, s in enumerate(e0.sats) if k % 2 == 1 and s not in ref.values()]

    def slip_source(epoch, prediction):
        k = int(round(epoch.t_gps_s - epochs[0].t_gps_s))
        return {(s, "L1"): SlipDecision(action=ARC_NEW) if k == 0 or (k == BAD and s in restart) else SlipDecision()
                for s in epoch.sats}

    p = G.GraphParams(imu_earth_rotation=False, lever_arm_body_m=tuple(truth.lever_arm_body_m), fde=False)
    if record is not None:
        orig = G.GraphBuilder._ambiguity

        def spy(self, ch, t, dec, *a, **k):
            n0 = self.n_amb
            key = orig(self, ch, t, dec, *a, **k)
            if self.n_amb > n0 and int(round(t - epochs[0].t_gps_s)) == BAD:
                record.append(ch[0])
            return key
        G.GraphBuilder._ambiguity = spy
    try:
        sol = G.solve_graph(epochs, imu, p, "float-rtk-ins", "batch", init=init, slip_source=slip_source)
    finally:
        if record is not None:
            G.GraphBuilder._ambiguity = orig
    return sol, restart


@pytest.fixture(scope="module")
def campaign():
    return syn.generate(duration_s=14, code_sigma_m=0.3, phase_sigma_m=0.003, seed=3)


@pytest.mark.parametrize("offset_m", [300.0, OFFSET_M])
def test_bad_reset_fix_does_not_drag_new_arcs(campaign, offset_m):
    epochs, imu, truth = campaign
    got = []
    sol_bad, restart = _run(epochs, imu, truth, offset_m, record=got)
    sol_ok, _ = _run(epochs, imu, truth, 0.0)
    # the scenario is what the test means: new arcs were started at the reset epoch
    assert sorted(set(got)) == sorted(restart) and len(restart) >= 2
    err_bad = np.linalg.norm(sol_bad.pos_ecef_m - truth.pos_ecef_m, axis=1)
    err_ok = np.linalg.norm(sol_ok.pos_ecef_m - truth.pos_ecef_m, axis=1)
    # a bad initial value must not change the (batch) estimate: the reset epoch's fix is only a starting point.
    # Measured: 0.005 / 0.024 m (300 / 1500 m off); with the 20-cycle prior at the bad centre 0.64 / 3.49 m
    # (the remaining cm: the code clock's own prior at the same bad point)
    assert np.max(np.abs(err_bad[BAD:] - err_ok[BAD:])) < 0.1, (err_bad[BAD:], err_ok[BAD:])
    assert np.max(err_bad) < 0.3, err_bad


def test_prior_sigma_widened_only_by_a_reset():
    b = G.GraphBuilder.__new__(G.GraphBuilder)
    b.p = G.GraphParams()
    b.arcs, b.n_amb, b.max_key_age_s, b.rekey_s, b.estimate_fn = {}, 0, np.inf, None, None
    import gtsam
    for doubt, want in ((0.0, 20.0), (1500.0 / 0.19, np.hypot(20.0, 1500.0 / 0.19))):
        vals, facs = gtsam.Values(), gtsam.NonlinearFactorGraph()
        key = b._ambiguity(("G01", "L1"), 0.0, None, False, 1.0, 3.0, vals, facs, {}, prior_doubt_cyc=doubt)
        f = facs.at(facs.size() - 1)
        assert isinstance(f, gtsam.PriorFactorDouble) and f.keys()[0] == key
        assert f.noiseModel().sigmas()[0] == pytest.approx(want, rel=1e-12)
        b.arcs.clear()
