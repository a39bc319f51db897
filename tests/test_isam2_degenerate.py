"""Indeterminant systems and degenerate geometry in the online solvers (issue 4 item 6, issue 10 item 3).

* The rebuild paths of :class:`Isam2Solver` / :class:`FixedLagSolver` (QR, then regularising priors) on a
  genuinely rank-deficient update: no exception, and the observed quantities are unchanged.
* Arcs across a gap (the urban-canyon divergence of ``isam2``): a satellite that disappears for longer than
  ``ISAM2_MAX_ARC_GAP_S`` and comes back with an unflagged slip starts a new ambiguity.
* GTSAM's Cholesky check fires on the simulated urban canyon's first epochs: both factorisations give the same
  estimates, and no error reaches the user.
* A short simulated campaign with every degenerate-geometry fault switch (0, 1 and 3 satellites, a single
  satellite in its constellation, a narrow street) through every solver: it finishes, rides through on the
  IMU and the constraints, and recovers. The full mode x solver matrix is ``-m slow``.
"""

from __future__ import annotations

import functools
import logging

import gtsam
import numpy as np
import pytest

import synthetic as syn
from fgo_nav import evaluate
from fgo_nav.config import load_config
from fgo_nav.estimators import graph as G
from fgo_nav.estimators import solvers as S
from fgo_nav.pipeline import load_campaign, solve
from fgo_nav.sim.campaign import simulate_campaign


N = lambda k: gtsam.symbol("N", k)  # noqa: E731


def _rank_deficient_update():
    """First update well posed (a prior on N0); second adds N1, N2 seen only through their difference."""
    g0 = gtsam.NonlinearFactorGraph()
    v0 = gtsam.Values()
    g0.add(gtsam.PriorFactorDouble(N(0), 1.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.5)))
    v0.insert(N(0), 0.0)
    g1 = gtsam.NonlinearFactorGraph()
    v1 = gtsam.Values()
    g1.add(gtsam.BetweenFactorDouble(N(0), N(1), 2.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    g1.add(gtsam.BetweenFactorDouble(N(2), N(3), 3.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    v1.insert(N(1), 0.5)
    v1.insert(N(2), 7.0)
    v1.insert(N(3), 8.0)
    return (g0, v0, {N(0): 0.0}), (g1, v1, {N(1): 1.0, N(2): 1.0, N(3): 1.0})


@pytest.mark.parametrize("make", [lambda: S.Isam2Solver(), lambda: S.Isam2Solver(factorization="CHOLESKY"),
                                  lambda: S.FixedLagSolver(10.0)], ids=["isam2-qr", "isam2-cholesky", "fixed-lag"])
def test_rank_deficient_update_is_regularised_not_raised(make):
    # the same update raises in plain GTSAM, whatever the factorisation
    (g0, v0, t0), (g1, v1, t1) = _rank_deficient_update()
    for fac in ("CHOLESKY", "QR"):
        p = S.isam2_params()
        p.setFactorization(fac)
        isam = gtsam.ISAM2(p)
        isam.update(g0, v0)
        with pytest.raises(RuntimeError, match="ndetermina"):
            isam.update(g1, v1)
    solver = make()
    solver.update(g0, v0, t0)
    assert solver.fallbacks == 0
    solver.update(g1, v1, t1)
    assert solver.fallbacks == 1 and solver.regularised == 1
    # observed quantities are those of the determinate part: N0 from its prior, N1 = N0 + 2 and N3 - N2 = 3;
    # the unobserved common level of N2/N3 stays where it was (7/8 -> 7 + 0.5 offset by the tie, within 1e-6)
    n0, n1 = solver.estimate(N(0), "double"), solver.estimate(N(1), "double")
    n2, n3 = solver.estimate(N(2), "double"), solver.estimate(N(3), "double")
    assert abs(n0 - 1.0) < 1e-9 and abs(n1 - 3.0) < 1e-9
    assert abs((n3 - n2) - 3.0) < 1e-9
    assert abs((n2 + n3) / 2 - 7.5) < 1e-6
    # and the solver keeps going: a later well-posed update is exact
    g2 = gtsam.NonlinearFactorGraph()
    v2 = gtsam.Values()
    g2.add(gtsam.BetweenFactorDouble(N(1), N(4), -1.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    v2.insert(N(4), 0.0)
    solver.update(g2, v2, {N(4): 2.0, N(0): 2.0, N(1): 2.0, N(2): 2.0, N(3): 2.0})
    assert abs(solver.estimate(N(4), "double") - 2.0) < 1e-9


def test_regularising_priors_are_negligible():
    """A prior on every variable at its value: the estimate of a well-posed problem moves by < 1e-9."""
    epochs, imu, truth = syn.generate(duration_s=8, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                      seed=2)
    p = G.GraphParams(lever_arm_body_m=tuple(truth.lever_arm_body_m), imu_earth_rotation=False, fde=False)
    full_g, full_v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    b = G.GraphBuilder(p, "float-rtk-ins", imu, syn.noisy_init(truth, 1.0), None, None)
    solver = S.Isam2Solver()
    b.max_key_age_s = solver.max_key_age_s
    state = None
    for i, e in enumerate(epochs):
        inc = b.build_epoch(i, e, state)
        g = gtsam.NonlinearFactorGraph(inc.factors)
        for row in inc.gnss:
            g.add(row.factor)
        solver.update(g, inc.values, inc.timestamps)
        state = G._read_state(solver, inc.keys, b)
        full_g.push_back(g)
        full_v.insert(inc.values)
    ref, _ = S.batch_optimize(full_g, full_v)
    reg_g = gtsam.NonlinearFactorGraph(full_g)
    reg_g.push_back(S.regularising_priors(ref))
    reg, _ = S.batch_optimize(reg_g, ref)
    for k in ref.keys():
        ch = chr(gtsam.Symbol(k).chr())
        if ch == "X":
            d = np.abs(ref.atPose3(k).localCoordinates(reg.atPose3(k))).max()
            assert d < 1e-7, (gtsam.DefaultKeyFormatter(k), d)
        elif ch in "CD":
            assert abs(ref.atDouble(k) - reg.atDouble(k)) * 3e8 < 1e-6
        elif ch == "N":
            assert abs(ref.atDouble(k) - reg.atDouble(k)) < 1e-6


# --------------------------------------------------------------------------------------------------
# Arcs across a gap: the cause of the float-rtk / float-rtk-ins isam2 divergence on the urban canyon
def _gap_campaign(gap=(10, 24), sat="G09", slip_cycles=7.0):
    epochs, imu, truth = syn.generate(duration_s=40, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                      seed=3)
    j = list(epochs[0].sats).index(sat)
    for k, e in enumerate(epochs):
        if gap[0] <= k <= gap[1]:
            e.sat_ok[j] = False
        elif k > gap[1]:
            e.phase_cyc[j] += slip_cycles      # lost in the gap, no LLI: the LLI rule says "continue"
    return epochs, imu, truth


def test_isam2_does_not_continue_an_arc_across_a_long_gap():
    assert S.Isam2Solver().max_key_age_s == S.ISAM2_MAX_ARC_GAP_S
    epochs, imu, truth = _gap_campaign()
    p = G.GraphParams(lever_arm_body_m=tuple(truth.lever_arm_body_m), imu_earth_rotation=False)
    init = syn.noisy_init(truth, 1.0)
    clean = G.solve_graph(_gap_campaign(slip_cycles=0.0)[0], imu, p, "float-rtk-ins", "isam2", init=init)
    sol = G.solve_graph(epochs, imu, p, "float-rtk-ins", "isam2", init=init)
    err = np.linalg.norm(syn.enu_errors(sol, truth)[:, :2], axis=1)
    err_clean = np.linalg.norm(syn.enu_errors(clean, truth)[:, :2], axis=1)
    # without the gap rule the stale arc is tied to the pre-gap ambiguity with the 7-cycle error (measured:
    # the FDE then throws the satellite out epoch after epoch, or the error leaks into the position)
    assert sol.stats["outliers_rejected"]["phase"] <= clean.stats["outliers_rejected"]["phase"] + 2
    assert np.percentile(err[26:], 95) < max(2 * np.percentile(err_clean[26:], 95), 0.05)


def test_isam2_gap_rule_matters():
    """The same campaign with the old unlimited arc age: the slip stays in the graph (the test above can fail)."""
    epochs, imu, truth = _gap_campaign()
    p = G.GraphParams(lever_arm_body_m=tuple(truth.lever_arm_body_m), imu_earth_rotation=False)
    init = syn.noisy_init(truth, 1.0)
    orig = S.Isam2Solver.__init__

    def unlimited(self, *a, **k):
        orig(self, *a, **k)
        self.max_key_age_s = np.inf

    try:
        S.Isam2Solver.__init__ = unlimited
        sol = G.solve_graph(epochs, imu, p, "float-rtk-ins", "isam2", init=init)
    finally:
        S.Isam2Solver.__init__ = orig
    fixed = G.solve_graph(epochs, imu, p, "float-rtk-ins", "isam2", init=init)
    err = np.linalg.norm(syn.enu_errors(sol, truth)[:, :2], axis=1)
    err_fixed = np.linalg.norm(syn.enu_errors(fixed, truth)[:, :2], axis=1)
    worse = np.percentile(err[26:], 95) > 1.5 * np.percentile(err_fixed[26:], 95)
    more_rejections = sol.stats["outliers_rejected"]["phase"] > fixed.stats["outliers_rejected"]["phase"] + 2
    assert worse or more_rejections


def _masked_slip_campaign(slip_cycles):
    epochs, imu, truth = syn.generate(duration_s=30, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                      seed=3, slips={(15, "G09"): slip_cycles})
    epochs[15].sat_ok[list(epochs[0].sats).index("G09")] = False
    return epochs, imu, truth


def test_arc_broken_while_masked_is_not_continued():
    """A slip flagged (LLI) at an epoch where the satellite is masked: the detector's "continue" at the next
    epoch is relative to the masked epoch, so the graph must not tie its old arc across the slip (before the
    fix the stale tie made the FDE reject that satellite's phase for the remaining 15 epochs)."""
    epochs, imu, truth = _masked_slip_campaign(7)
    clean_epochs = _masked_slip_campaign(0)[0]
    p = G.GraphParams(lever_arm_body_m=tuple(truth.lever_arm_body_m), imu_earth_rotation=False)
    init = syn.noisy_init(truth, 1.0)
    seen = {}

    def spy(i, t, keys, predicted, builder):
        arc = builder.arcs.get(("G09", "L1"))
        seen[i] = None if arc is None else arc.key
        return []

    for solver in ("isam2", "fixed-lag"):
        seen.clear()
        sol = G.solve_graph(epochs, imu, p, "float-rtk-ins", solver, init=init, providers=[spy])
        clean = G.solve_graph(clean_epochs, imu, p, "float-rtk-ins", solver, init=init)
        # the providers run before the phase of their epoch: seen[i] is the arc after epoch i - 1
        assert seen[15] is not None and seen[16] is None, (solver, seen[15], seen[16])
        assert seen[17] is not None and seen[17] != seen[15]
        assert sol.stats["outliers_rejected"]["phase"] == clean.stats["outliers_rejected"]["phase"]
        d = np.linalg.norm(sol.pos_ecef_m - clean.pos_ecef_m, axis=1)
        assert d.max() < 2e-3, (solver, d.max())


# --------------------------------------------------------------------------------------------------
# The urban canyon's first epochs: GTSAM's Cholesky check fires, nothing reaches the user
@pytest.fixture(scope="module")
def urban_start(tmp_path_factory):
    import dataclasses

    files = simulate_campaign(tmp_path_factory.mktemp("urban"), scenario="urban-canyon", seed=0, duration_s=20.0)
    cfg = load_config(files.config)
    # the code weights as measured when this case was found: with the reflection suspects' code de-weighted
    # ([gnss] nlos_code_sigma_factor, default 10) these 10 epochs no longer meet GTSAM's Cholesky check
    object.__setattr__(cfg, "gnss", dataclasses.replace(cfg.gnss, nlos_code_sigma_factor=1.0))
    camp = load_campaign(cfg, need_imu=True)
    camp.epochs = camp.epochs[:10]
    return camp


def test_urban_start_cholesky_and_qr_agree(urban_start, monkeypatch, caplog):
    import dataclasses

    import fgo_nav.pipeline as pipeline

    # the campaign as measured: its first epoch without a ZUPT (the stop detector now tests the log's first
    # epoch on the window after it, and that ZUPT alone keeps GTSAM's Cholesky check from firing here)
    orig = pipeline.vehicle_constraint_params

    def no_first_epoch_zupt(cfg):
        vp, imm = orig(cfg)
        return vp, dataclasses.replace(imm, start_forward_window=False)

    monkeypatch.setattr(pipeline, "vehicle_constraint_params", no_first_epoch_zupt)
    sols = {}
    for fac in ("QR", "CHOLESKY"):
        monkeypatch.setattr(G, "Isam2Solver", functools.partial(S.Isam2Solver, factorization=fac))
        with caplog.at_level(logging.WARNING, logger="fgo_nav.estimators.solvers"):
            sols[fac] = solve(urban_start, "float-rtk-ins", "isam2")
    assert sols["QR"].stats["solver_fallbacks"] == 0
    # the Cholesky path met GTSAM's check (measured on this campaign: one rebuild) and recovered
    assert sols["CHOLESKY"].stats["solver_fallbacks"] >= 1
    assert any("rebuilding with QR" in r.getMessage() for r in caplog.records)
    for s in sols.values():
        assert np.all(np.isfinite(s.pos_ecef_m))
    d = np.linalg.norm(sols["QR"].pos_ecef_m - sols["CHOLESKY"].pos_ecef_m, axis=1)
    assert d.max() < 1e-3, d


# --------------------------------------------------------------------------------------------------
# Degenerate geometry campaign: every fault switch of issue 10 item 3 in one short campaign
DEGENERATE = ["few-sats:t=12,duration=8,n=0", "few-sats:t=26,duration=6,n=1", "few-sats:t=38,duration=6,n=3",
              "single-sat-constellation:system=E", "narrow-street:t=50,duration=10"]
WINDOWS = [(12, 20), (26, 32), (38, 44), (50, 60)]


@pytest.fixture(scope="module")
def degenerate(tmp_path_factory):
    files = simulate_campaign(tmp_path_factory.mktemp("degenerate"), scenario="suburban", seed=5, duration_s=75.0,
                              faults=DEGENERATE)
    return load_campaign(load_config(files.config), need_imu=True)


def _h_err(sol, camp):
    m = evaluate.horizontal_errors(sol, camp.reference)
    return m.t_gps_s - camp.epochs[0].t_gps_s, m.horizontal_m


def _check_degenerate(camp, mode, solver):
    logging.getLogger("fgo_nav").setLevel(logging.ERROR)
    sol = solve(camp, mode, solver)
    assert np.all(np.isfinite(sol.pos_ecef_m)), f"{mode} {solver}: unsolved epochs"
    t, h = _h_err(sol, camp)
    gal = {s for g in camp.epochs for s in g.sats if s[0] == "E"}
    assert len(gal) == 1
    imu = mode in ("gnss-ins", "float-rtk-ins")
    # through the windows: the IMU (and constraints) carry it; without an IMU the code of the remaining
    # satellites (none in the 0-satellite window, where the epochs are left out)
    bound = 5.0 if imu else 25.0
    for lo, hi in WINDOWS:
        sel = (t >= lo) & (t <= hi + 1)
        assert sel.any() or lo == 12
        if sel.any():
            assert h[sel].max() < bound, f"{mode} {solver}: {h[sel].max():.2f} m in window {lo}-{hi}"
    # and it recovers: the end of the campaign is as good as the mode gets on a suburban sky
    tail = 1.0 if mode in ("float-rtk", "float-rtk-ins") else 3.0
    assert np.percentile(h[t >= 66], 95) < tail, f"{mode} {solver}: tail p95 {np.percentile(h[t >= 66], 95):.2f}"
    return sol


@pytest.mark.parametrize("solver", ["isam2", "fixed-lag", "batch", "ekf"])
def test_degenerate_geometry_float_rtk_ins(degenerate, solver):
    _check_degenerate(degenerate, "float-rtk-ins", solver)


@pytest.mark.parametrize("mode", ["float-rtk", "gnss-ins"])
def test_degenerate_geometry_isam2_other_modes(degenerate, mode):
    _check_degenerate(degenerate, mode, "isam2")


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["isam2", "fixed-lag", "batch", "ekf"])
@pytest.mark.parametrize("mode", ["float-rtk", "gnss-ins", "float-rtk-ins", "dgnss", "standalone"])
def test_degenerate_geometry_matrix(degenerate, mode, solver):
    _check_degenerate(degenerate, mode, solver)


@pytest.mark.parametrize("solver", ["batch", "isam2", "fixed-lag"])
def test_start_without_a_fix_is_skipped_not_fatal(solver):
    """The first epochs have 3 usable satellites and no initial solution: they stay unsolved, the graph starts at
    the first epoch that can be positioned (it used to raise and the run reported nothing solved)."""
    epochs, imu, truth = syn.generate(duration_s=20, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                      seed=3)
    n_blind = 3
    for e in epochs[:n_blind]:
        e.sat_ok[3:] = False
    p = G.GraphParams(lever_arm_body_m=tuple(truth.lever_arm_body_m), imu_earth_rotation=False)
    sol = G.solve_graph(epochs, imu, p, "float-rtk-ins", solver, init=None)
    assert sol.stats["unsolved_start_epochs"] == n_blind
    assert np.all(np.isnan(sol.pos_ecef_m[:n_blind])) and np.all(sol.quality[:n_blind] == 0)
    err = np.linalg.norm(syn.enu_errors(sol, truth)[n_blind:, :2], axis=1)
    assert np.all(np.isfinite(err)) and np.median(err) < 0.1


def test_no_epoch_with_a_fix_is_a_clear_error():
    epochs, imu, truth = syn.generate(duration_s=5, seed=3)
    for e in epochs:
        e.sat_ok[3:] = False
    p = G.GraphParams(lever_arm_body_m=tuple(truth.lever_arm_body_m), imu_earth_rotation=False)
    with pytest.raises(G.NoInitialFix, match="no epoch of the"):
        G.solve_graph(epochs, imu, p, "float-rtk-ins", "isam2", init=None)
