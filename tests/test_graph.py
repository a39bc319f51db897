"""The factor-graph estimator end to end on small synthetic campaigns (tests/synthetic.py)."""

from __future__ import annotations

import numpy as np
import pytest

import synthetic as syn
from fgo_nav.errors import ConfigError
from fgo_nav.estimators import graph as G
from fgo_nav.records import ARC_CONTINUE, ARC_NEW, SlipDecision


def params(**kw) -> G.GraphParams:
    kw.setdefault("imu_earth_rotation", False)   # the generator has no Earth rate
    return G.GraphParams(**kw)


@pytest.fixture(scope="module")
def zero_noise():
    epochs, imu, truth = syn.generate(duration_s=25)
    return epochs, imu, truth, syn.noisy_init(truth, 1.0)


@pytest.mark.parametrize("solver", G.SOLVERS)
@pytest.mark.parametrize("mode", G.MODES)
def test_zero_noise_recovers_truth(zero_noise, mode, solver):
    epochs, imu, truth, init = zero_noise
    p = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))
    sol = G.solve_graph(epochs, imu, p, mode, solver, init=init)
    err = syn.enu_errors(sol, truth)
    assert np.abs(err).max() < 0.01, f"{mode}/{solver}: max error {np.abs(err).max():.4f} m"
    assert np.all(sol.quality == G.QUALITY[mode])
    assert np.all(sol.n_sats == 11)
    if solver == "batch":
        assert sol.stats["lm_iterations"] > 0           # pitfall 3: LM did iterate
        assert sol.epoch_latency_s is None
    else:
        assert np.all(np.isfinite(sol.epoch_latency_s))
        assert np.all(np.isfinite(sol.std_enu_m))
    if mode in ("gnss-ins", "float-rtk-ins", "standalone", "dgnss"):
        # IMU in the graph: attitude recovered (yaw from the initial velocity direction, then the graph)
        d = np.angle(np.exp(1j * (sol.rpy_rad - truth.rpy_rad)))
        assert np.abs(d).max() < np.deg2rad(0.5)
        v_err = sol.vel_enu_mps - truth.vel_enu_mps
        assert np.abs(v_err).max() < 0.5       # antenna vs IMU velocity differ by the lever-arm term only


def test_clock_is_sd_clock_in_metres(zero_noise):
    epochs, imu, truth, init = zero_noise
    sol = G.solve_graph(epochs, None, params(), "float-rtk", "batch", init=init)
    np.testing.assert_allclose(sol.clock_m, truth.sd_clock_s * 299792458.0, atol=0.01)


def test_no_init_solution_uses_internal_code_fix(zero_noise):
    epochs, imu, truth, _ = zero_noise
    sol = G.solve_graph(epochs, None, params(), "float-rtk", "isam2")
    assert np.abs(syn.enu_errors(sol, truth)).max() < 0.01


def test_online_callback_and_causality(zero_noise):
    epochs, imu, truth, init = zero_noise
    rows = []
    sol = G.solve_graph(epochs[:10], None, params(), "dgnss", "isam2", init=init,
                        on_epoch=lambda i, row: rows.append((i, row)))
    assert [i for i, _ in rows] == list(range(10))
    np.testing.assert_allclose(rows[5][1]["pos_ecef_m"], sol.pos_ecef_m[5])
    # causal: the estimate of epoch 5 does not depend on later data
    sol_short = G.solve_graph(epochs[:6], None, params(), "dgnss", "isam2", init=init)
    np.testing.assert_allclose(sol_short.pos_ecef_m[5], sol.pos_ecef_m[5], atol=1e-9)


def test_bad_mode_solver_and_missing_imu(zero_noise):
    epochs, imu, truth, init = zero_noise
    with pytest.raises(ConfigError):
        G.solve_graph(epochs, imu, params(), "fixed-rtk-magic", "batch", init=init)
    with pytest.raises(ConfigError):
        G.solve_graph(epochs, imu, params(), "float-rtk", "ekf-ish", init=init)
    with pytest.raises(ConfigError):
        G.solve_graph(epochs, None, params(), "float-rtk-ins", "batch", init=init)


def test_lli_slip_opens_new_arc_and_truth_is_kept():
    epochs, imu, truth = syn.generate(duration_s=20, slips={(8, "G09"): 5, (12, "E05"): -3})
    init = syn.noisy_init(truth, 1.0)
    b = G.GraphBuilder(params(), "float-rtk", None, init)
    st = None
    n_new = []
    solver = G.Isam2Solver()
    for i, e in enumerate(epochs):
        inc = b.build_epoch(i, e, st)
        n_new.append(len(inc.new_amb_sigma))
        import gtsam
        g = gtsam.NonlinearFactorGraph(inc.factors)
        for r in inc.gnss:
            g.add(r.factor)
        solver.update(g, inc.values, inc.timestamps)
        st = G._read_state(solver, inc.keys, b)
        b.prev_state = st
    assert n_new[0] == 11 and n_new[8] == 1 and n_new[12] == 1 and sum(n_new) == 13
    sol = G.solve_graph(epochs, None, params(), "float-rtk", "batch", init=init)
    assert np.abs(syn.enu_errors(sol, truth)).max() < 0.01


def test_repaired_slip_from_slip_source_is_tied_not_reset():
    slips = {(8, "G09"): 5}
    epochs, imu, truth = syn.generate(duration_s=20, slips=slips, slip_lli=False)
    init = syn.noisy_init(truth, 1.0)
    calls = []

    def slip_source(epoch, prediction):
        k = int(round(epoch.t_gps_s - epochs[0].t_gps_s))
        calls.append(prediction)
        out = {}
        for sat in epoch.sats:
            if k == 0:
                out[(sat, "L1")] = SlipDecision(action=ARC_NEW)
            elif (k, sat) in slips:
                out[(sat, "L1")] = SlipDecision(action=ARC_CONTINUE, slip_cycles=float(slips[(k, sat)]),
                                                sigma2_cyc2=1e-8, detected=True, repaired_integer=True)
            else:
                out[(sat, "L1")] = SlipDecision()
        return out

    sol = G.solve_graph(epochs, None, params(fde=False), "float-rtk", "isam2", init=init, slip_source=slip_source)
    assert calls[0] is None and calls[1] is not None        # a motion prediction after the first epoch
    assert np.abs(syn.enu_errors(sol, truth)).max() < 0.01
    # the same with a WRONG repair (off by one cycle) is visibly wrong: the tie is really used
    slips_wrong = {(8, "G09"): 4}

    def wrong_source(epoch, prediction):
        out = slip_source(epoch, prediction)
        k = int(round(epoch.t_gps_s - epochs[0].t_gps_s))
        if k == 8:
            out[("G09", "L1")] = SlipDecision(action=ARC_CONTINUE, slip_cycles=4.0, sigma2_cyc2=1e-8)
        return out

    sol_w = G.solve_graph(epochs, None, params(fde=False), "float-rtk", "isam2", init=init, slip_source=wrong_source)
    assert np.abs(syn.enu_errors(sol_w, truth))[8:].max() > 0.005
    assert slips_wrong


def test_undetected_slip_caught_by_phase_innovation_test():
    epochs, imu, truth = syn.generate(duration_s=20, slips={(10, "G01"): 40}, slip_lli=False, code_sigma_m=0.3,
                                      phase_sigma_m=0.003, doppler_sigma_mps=0.05, seed=2)
    init = syn.noisy_init(truth, 1.0)
    p = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))
    sol = G.solve_graph(epochs, imu, p, "float-rtk-ins", "isam2", init=init)
    rej = sol.stats["fde_rejections"]
    assert sol.stats["outliers_rejected"]["phase"] >= 1
    assert any(r["kind"] == "phase" and r["t_gps_s"] == epochs[10].t_gps_s for r in rej)


def test_fde_rejects_code_outliers_and_only_them():
    out = {(12, "G07"): 25.0, (16, "E05"): -40.0}
    epochs, imu, truth = syn.generate(duration_s=25, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                      seed=5, outliers=out)
    init = syn.noisy_init(truth, 1.0)
    p_on = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))
    p_off = params(lever_arm_body_m=tuple(truth.lever_arm_body_m), fde=False)
    for solver in ("batch", "fixed-lag"):
        on = G.solve_graph(epochs, imu, p_on, "gnss-ins", solver, init=init)
        off = G.solve_graph(epochs, imu, p_off, "gnss-ins", solver, init=init)
        got = {(int(round(r["t_gps_s"] - epochs[0].t_gps_s)), r["sat"]) for r in on.stats["fde_rejections"]}
        assert set(out) <= got
        assert on.stats["outliers_rejected"]["code"] == len(got) <= len(out) + 2
        h_on = np.hypot(*syn.enu_errors(on, truth)[:, :2].T)
        h_off = np.hypot(*syn.enu_errors(off, truth)[:, :2].T)
        assert np.percentile(h_on, 95) < 0.5 * np.percentile(h_off, 95)


def test_robust_kernel_option_runs_and_limits_outlier():
    out = {(12, "G07"): 30.0}
    epochs, imu, truth = syn.generate(duration_s=20, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                      seed=4, outliers=out)
    init = syn.noisy_init(truth, 1.0)
    plain = G.solve_graph(epochs, None, params(fde=False), "dgnss", "batch", init=init)
    hub = G.solve_graph(epochs, None, params(fde=False, robust="huber"), "dgnss", "batch", init=init)
    e_p = np.abs(syn.enu_errors(plain, truth))[12].max()
    e_h = np.abs(syn.enu_errors(hub, truth))[12].max()
    assert e_h < 0.5 * e_p


def test_gnss_outage_with_imu_does_not_crash_and_coasts():
    epochs, imu, truth = syn.generate(duration_s=30, outage=(14, 22))
    init = syn.noisy_init(truth, 1.0)
    p = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))
    for solver in ("isam2", "fixed-lag", "batch"):
        sol = G.solve_graph(epochs, imu, p, "float-rtk-ins", solver, init=init)
        assert np.all(sol.quality[14:23] == 6) and np.all(sol.quality[:14] == 2)
        err = np.abs(syn.enu_errors(sol, truth))
        assert err[:14].max() < 0.01 and err[23:].max() < 0.01
        assert err[14:23].max() < 0.5          # zero-noise IMU: only the bias uncertainty lets it wander


def test_gnss_outage_without_imu_is_determinate():
    epochs, imu, truth = syn.generate(duration_s=25, outage=(10, 13))
    init = syn.noisy_init(truth, 1.0)
    for solver in G.SOLVERS:
        sol = G.solve_graph(epochs, None, params(), "float-rtk", solver, init=init)
        assert np.all(np.isfinite(sol.pos_ecef_m))
        assert np.abs(syn.enu_errors(sol, truth))[14:].max() < 0.01


def test_few_satellites_and_lonely_constellation():
    epochs, imu, truth = syn.generate(duration_s=15)
    init = syn.noisy_init(truth, 1.0)
    keep = {"G01", "G03", "G09", "E02"}           # 3 GPS + a Galileo alone in its constellation
    for e in epochs:
        e.sat_ok = np.array([s in keep for s in e.sats])
    p = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))
    for solver in ("isam2", "batch"):
        sol = G.solve_graph(epochs, imu, p, "float-rtk-ins", solver, init=init)
        assert np.all(np.isfinite(sol.pos_ecef_m))
        assert np.all(sol.n_sats == 4)


def test_glonass_sd_code_with_icb_and_sd_phase():
    epochs, imu, truth = syn.generate(duration_s=25, systems=("G", "E", "R"))
    init = syn.noisy_init(truth, 1.0)
    for mode, solver in (("float-rtk", "batch"), ("float-rtk", "isam2"), ("dgnss", "batch")):
        sol = G.solve_graph(epochs, None, params(), mode, solver, init=init)
        assert np.all(sol.n_sats == 13)
        assert np.abs(syn.enu_errors(sol, truth)).max() < 0.01, mode


def test_extra_factor_provider_hook(zero_noise):
    import gtsam
    epochs, imu, truth, init = zero_noise
    seen = []

    def provider(i, t, keys, predicted, builder):
        seen.append((i, keys.v, predicted.exists(keys.x)))
        if i == 5:
            # a (wrong) zero-velocity constraint, very tight: it must show up in the result
            return [gtsam.PriorFactorVector(keys.v, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1e-4))]
        return []

    p = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))
    sol = G.solve_graph(epochs, imu, p, "gnss-ins", "batch", init=init, providers=[provider])
    assert [s[0] for s in seen] == list(range(len(epochs)))
    assert all(s[2] for s in seen)
    assert np.linalg.norm(sol.vel_enu_mps[5]) < 0.05 < np.linalg.norm(truth.vel_enu_mps[5])


def test_innovation_test_single_and_double_blunder():
    from fgo_nav.estimators.fde import innovation_test
    rng = np.random.default_rng(0)
    a = rng.normal(size=(30, 4))
    p = np.eye(4) * 0.01
    r = 0.5 * rng.normal(size=30)
    assert innovation_test(a, r, p) == []           # consistent innovations pass the global test
    r1 = r.copy()
    r1[7] += 8.0
    assert innovation_test(a, r1, p) == [7]
    r2 = r1.copy()
    r2[19] -= 12.0
    assert sorted(innovation_test(a, r2, p)) == [7, 19]
    # no redundancy and a vague prediction: the blunder is absorbed by the state (C = A P A^T + I)
    r4 = r[:4].copy()
    r4[2] += 8.0
    assert innovation_test(a[:4], r4, p) == [2]
    assert innovation_test(a[:4], r4, np.eye(4) * 1e4) == []
    assert innovation_test(a, r1, p, min_keep=30) == []


# ------------------------------------------------------------------------------------------------
# Speed work (issue #4): the fast paths must give the same numbers as the plain GTSAM calls
def test_double_values_equal_plain_inserts():
    import gtsam
    from factors import motion as fm

    rng = np.random.default_rng(3)
    items = [(gtsam.symbol("C", k), float(x)) for k, x in enumerate(rng.normal(scale=1e-3, size=20))]
    items.append((gtsam.symbol("N", 7), -123456.789))
    v = fm.double_values(items)
    assert v.size() == len(items)
    for k, x in items:
        assert v.atDouble(k) == x                   # bit for bit (0.0 + x)
    w = gtsam.Values()
    w.insert(items[0][0], 5.0)
    fm.set_double(w, items[0][0], 2.5)
    fm.set_double(w, items[1][0], -1.0)
    assert w.atDouble(items[0][0]) == 2.5 and w.atDouble(items[1][0]) == -1.0 and w.size() == 2
    assert fm.double_values([]).size() == 0


def test_fast_estimate_matches_calculate_estimate(zero_noise):
    from fgo_nav.estimators import solvers as S

    epochs, imu, truth, init = zero_noise
    p = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))
    b = G.GraphBuilder(p, "float-rtk-ins", imu, init)
    solver = S.Isam2Solver(S.isam2_params(wildfire=G.ONLINE_WILDFIRE))
    st = None
    import gtsam
    for i, e in enumerate(epochs[:8]):
        inc = b.build_epoch(i, e, st)
        g = gtsam.NonlinearFactorGraph(inc.factors)
        for r in inc.gnss:
            g.add(r.factor)
        solver.update(g, inc.values, inc.timestamps)
        st = G._read_state(solver, inc.keys, b)
        b.prev_state = st
        k = inc.keys
        isam = solver.isam
        assert solver.estimate(k.c, "double") == isam.calculateEstimateDouble(k.c)
        assert np.array_equal(solver.estimate(k.x, "pose").matrix(), isam.calculateEstimatePose3(k.x).matrix())
        assert np.array_equal(solver.estimate(k.v, "vector"), isam.calculateEstimateVector(k.v))
        assert np.array_equal(solver.estimate(k.b, "bias").vector(), isam.calculateEstimateConstantBias(k.b).vector())


def test_preintegrate_vectorised_intervals_match_sample_loop():
    import gtsam
    from factors import motion as fm

    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.005, 0.015, 300))
    acc = rng.normal(size=(300, 3))
    gyr = 0.1 * rng.normal(size=(300, 3))
    prm = fm.imu_params(fm.ImuNoise(), np.array([4.0e6, 1.0e6, 4.8e6]))
    for t0, t1 in [(t[10], t[20]), (t[10] + 1e-3, t[20] - 2e-3), (t[0] - 1.0, t[5]), (t[290], t[-1] + 3.0)]:
        ref = gtsam.PreintegratedCombinedMeasurements(prm)
        n_ref = 0
        for j in range(len(t)):       # the sample-by-sample definition (zero-order hold, cut at t0 and t1)
            ta, tb = max(t[j], t0), min(t[j + 1] if j + 1 < len(t) else t1, t1)
            if tb - ta > 1e-9:
                ref.integrateMeasurement(acc[j], gyr[j], tb - ta)
                n_ref += 1
        pim = gtsam.PreintegratedCombinedMeasurements(prm)
        assert fm.preintegrate(pim, t, acc, gyr, t0, t1) == n_ref
        assert pim.deltaTij() == ref.deltaTij()
        assert np.array_equal(pim.deltaPij(), ref.deltaPij()) and np.array_equal(pim.preintMeasCov(), ref.preintMeasCov())


def test_isam2_rekeying_keeps_the_solution():
    """Re-keyed ambiguity arcs, O and ISB (exact ties) give the estimates of the single-variable model."""
    epochs, imu, truth = syn.generate(duration_s=20, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                      seed=4)
    init = syn.noisy_init(truth, 1.0)
    p0 = params(lever_arm_body_m=tuple(truth.lever_arm_body_m), isam2_rekey_s=None)
    p1 = params(lever_arm_body_m=tuple(truth.lever_arm_body_m), isam2_rekey_s=3.0)
    counts = {}

    def spy(i, t, keys, predicted, builder):
        counts["rekey"] = builder._n_rekey
        counts["o"] = builder.current_key(G.O_KEY)
        return []

    ref = G.solve_graph(epochs, imu, p0, "float-rtk-ins", "isam2", init=init)
    sol = G.solve_graph(epochs, imu, p1, "float-rtk-ins", "isam2", init=init, providers=[spy])
    assert counts["rekey"] >= 6 and counts["o"] != G.O_KEY        # O and the ISBs were re-keyed
    assert sol.stats["solver_fallbacks"] == 0
    d = np.linalg.norm(sol.pos_ecef_m - ref.pos_ecef_m, axis=1)
    assert d.max() < 2e-3, d.max()
    assert np.abs(sol.clock_m - ref.clock_m).max() < 0.02
    # zero noise: the re-keyed model still recovers the truth within 1 cm
    epochs, imu, truth = syn.generate(duration_s=20)
    init = syn.noisy_init(truth, 1.0)
    sol = G.solve_graph(epochs, imu, p1, "float-rtk-ins", "isam2", init=init)
    assert np.abs(syn.enu_errors(sol, truth)).max() < 0.01
