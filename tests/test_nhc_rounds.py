"""The NHC outer loop of the batch (factors.vehicle.optimize_with_nhc) after a damped first LM solve.

GTSAM's Cholesky rejects the batch graphs at small damping (clocks in seconds next to metres and cycles), so the
first LM ends at a raised lambda. The later rounds used to be single LM iterations resumed at that lambda:
damped steps that contracted by ~2x a round (the bundled demo took 7 rounds). With ``qr_step`` the undamped
Gauss-Newton step is taken with QR, which has no such pivot check, and the rounds contract quadratically.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors import vehicle as fv


def _pose2_problem():
    """One Pose2 known to 1 mm in translation and 10 rad in heading: GTSAM's Cholesky rejects it (at small
    damping and undamped), QR solves it."""
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(1, gtsam.Pose2(1.0, 2.0, 0.3),
                                 gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 10.0]))))
    v = gtsam.Values()
    v.insert(1, gtsam.Pose2(-3.0, 5.0, 2.5))
    return g, v


def test_cholesky_rejects_the_toy_and_qr_solves_it():
    g, v = _pose2_problem()
    with pytest.raises(RuntimeError, match="ndetermina"):
        gtsam.GaussNewtonOptimizer(g, v, gtsam.GaussNewtonParams()).iterate()
    p = gtsam.GaussNewtonParams()
    p.setLinearSolverType("MULTIFRONTAL_QR")
    opt = gtsam.GaussNewtonOptimizer(g, v, p)
    opt.iterate()
    np.testing.assert_allclose(opt.values().atPose2(1).translation(), [1.0, 2.0], atol=1e-9)


@pytest.mark.parametrize("qr_step", [True, False])
def test_after_a_damped_lm_the_next_round_is_an_undamped_qr_step(monkeypatch, qr_step):
    g, v = _pose2_problem()
    lm_starts, gn_solvers = [], []
    real_lm, real_gn = gtsam.LevenbergMarquardtOptimizer, gtsam.GaussNewtonOptimizer

    def spy_lm(graph, values, prm):
        lm_starts.append(prm.getlambdaInitial())
        return real_lm(graph, values, prm)

    def spy_gn(graph, values, prm):
        gn_solvers.append(prm.getLinearSolverType())
        return real_gn(graph, values, prm)

    changes = iter([1.0, 0.0])      # force exactly a second round
    monkeypatch.setattr(gtsam, "LevenbergMarquardtOptimizer", spy_lm)
    monkeypatch.setattr(gtsam, "GaussNewtonOptimizer", spy_gn)
    monkeypatch.setattr(fv, "_values_change", lambda a, b, keys: next(changes))
    prm = gtsam.LevenbergMarquardtParams()
    prm.setlambdaInitial(1e-9)
    out, info = fv.optimize_with_nhc(g, v, fv.NhcSlots(g), prm, qr_step=qr_step)
    assert info.rounds == 2 and info.converged
    if qr_step:
        # round 1 ended damped: round 2 is one QR Gauss-Newton step, no second LM
        assert gn_solvers == ["MULTIFRONTAL_QR"] and len(lm_starts) == 1 and info.lm_iterations[1] == 1
    else:
        assert gn_solvers == [] and len(lm_starts) == 2
    np.testing.assert_allclose(out.atPose2(1).translation(), [1.0, 2.0], atol=1e-6)
    assert prm.getlambdaInitial() == 1e-9


def test_undamped_first_round_keeps_the_cholesky_step(monkeypatch):
    # a well-conditioned problem: round 1 needs no raised damping, so round 2's step stays Cholesky
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(1, gtsam.Pose2(1.0, 2.0, 0.3), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    v = gtsam.Values()
    v.insert(1, gtsam.Pose2(-1.0, 1.0, 1.5))
    gn_solvers = []
    real_gn = gtsam.GaussNewtonOptimizer

    def spy_gn(graph, values, prm):
        gn_solvers.append(prm.getLinearSolverType())
        return real_gn(graph, values, prm)

    changes = iter([1.0, 0.0])
    monkeypatch.setattr(gtsam, "GaussNewtonOptimizer", spy_gn)
    monkeypatch.setattr(fv, "_values_change", lambda a, b, keys: next(changes))
    fv.optimize_with_nhc(g, v, fv.NhcSlots(g), gtsam.LevenbergMarquardtParams())
    assert gn_solvers == ["MULTIFRONTAL_CHOLESKY"]


@pytest.fixture(scope="module")
def demo_batch_inputs():
    """The LM inputs of the bundled demo's batch solve (float-rtk-ins with vehicle constraints)."""
    from fgo_nav import pipeline
    from fgo_nav.config import load_config
    from fgo_nav.demo import demo_config_path

    cfg = load_config(demo_config_path())
    camp = pipeline.load_campaign(cfg, need_base=True, need_imu=True)
    cap = {}
    real = fv.optimize_with_nhc

    def capture(graph, initial, slots, lm, ordering=None, **kw):
        cap.update(graph=graph, initial=initial, slots=slots, lm=lm, ordering=ordering)
        return real(graph, initial, slots, lm, ordering=ordering, **kw)

    real_slots = fv.VehicleConstraintProvider.nhc_slots

    def both_slots(self, graph, candidates=None):
        # the driver passes the candidate indices; keep a full scan of the same graph to compare
        cap["full_scan"] = real_slots(self, graph)
        cap["candidates"] = candidates
        return real_slots(self, graph, candidates)

    mp = pytest.MonkeyPatch()
    mp.setattr(fv, "optimize_with_nhc", capture)
    mp.setattr(fv.VehicleConstraintProvider, "nhc_slots", both_slots)
    try:
        sol = pipeline.solve(camp, "float-rtk-ins", "batch")
    finally:
        mp.undo()
    return cap, sol


def test_demo_rounds_contract_quadratically_with_the_qr_step(demo_batch_inputs):
    cap, sol = demo_batch_inputs
    assert sol.stats["nhc_rounds"] <= 4 and sol.stats["batch_converged"]
    g, x0, slots = cap["graph"], cap["initial"], cap["slots"]
    res = {}
    for qr_step in (False, True):
        out, info = fv.optimize_with_nhc(g, x0, slots, cap["lm"], ordering=cap["ordering"], qr_step=qr_step)
        res[qr_step] = (out, info, g.error(out))
    (o_old, i_old, e_old), (o_new, i_new, e_new) = res[False], res[True]
    # the resumed damped LM iterations crawl (~2x a round); the QR step gets below the tolerance at once
    assert i_new.converged and i_new.rounds <= 4 < i_old.rounds
    assert i_new.max_change_m[-1] < 1e-2 * i_new.max_change_m[-2]
    assert e_new <= e_old
    d = max(np.abs(o_new.atPose3(k).translation() - o_old.atPose3(k).translation()).max() for k in slots.x_keys)
    assert d < 1e-3


def test_driver_candidates_find_every_nhc_container(demo_batch_inputs):
    cap, _ = demo_batch_inputs
    full, got = cap["full_scan"], cap["slots"]
    assert cap["candidates"] is not None and len(cap["candidates"]) < cap["graph"].size() / 3
    assert len(got) > 100
    assert got.slots == full.slots and got.x_keys == full.x_keys and got.v_keys == full.v_keys
    assert got.b_keys == full.b_keys


def test_batch_lm_uses_the_adaptive_lambda_factor(demo_batch_inputs):
    # after an accepted step lambda shrinks by max(1/3, 1 - (2 rho - 1)^3), not by a fixed 10x: fewer rejected
    # small lambdas (solve_graph)
    cap, _ = demo_batch_inputs
    assert cap["lm"].getUseFixedLambdaFactor() is False
