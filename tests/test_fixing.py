"""Fix-and-hold on a GTSAM graph (fgo_nav.estimators.fixing) with a small synthetic static campaign.

The scene: a static receiver and a base 1.7 km away, 9 GPS satellites on circular orbits (geometry changes
slowly), SD code (sigma 0.3 m per receiver) and DD phase (3 mm per receiver) with the factors of
factors/gnss.py, one static position variable, one SD clock per epoch, one SD ambiguity per arc.
"""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from factors import gnss as fg
from fgo_nav.ambiguity import ArParams
from fgo_nav.estimators import fixing as fx
from fgo_nav.estimators.solvers import isam2_params
from fgo_nav.gnss.constants import C_MPS
from fgo_nav.gnss.geodesy import (
    ecef_to_enu_rotation,
    elevation_azimuth,
    geodetic_to_ecef,
)
from fgo_nav.records import Solution, Trajectory

LAM_M = C_MPS / 1575.42e6
R_ORBIT_M = 26_560e3
W_ORBIT_RADPS = 2 * math.pi / 43_082.0
SKY = [(0, 85), (40, 35), (95, 55), (140, 25), (185, 60), (230, 30), (275, 45), (320, 20), (20, 50)]
P0 = gtsam.symbol("P", 0)


def N(j):
    return gtsam.symbol("N", j)


def C(k):
    return gtsam.symbol("C", k)


def make_scene(seed: int):
    rng = np.random.default_rng(seed)
    lat, lon = math.radians(35.0), math.radians(137.0)
    rx = geodetic_to_ecef(lat, lon, 50.0)
    rot = ecef_to_enu_rotation(lat, lon)
    base = rx + rot.T @ np.array([1500.0, -800.0, 5.0])
    sats = []
    for az_deg, el_deg in SKY:
        a, e = math.radians(az_deg), math.radians(el_deg)
        u = rot.T @ np.array([math.cos(e) * math.sin(a), math.cos(e) * math.cos(a), math.sin(e)])
        b = rx @ u
        s0 = rx + (-b + math.sqrt(b * b - rx @ rx + R_ORBIT_M ** 2)) * u
        v = np.cross(s0, rng.normal(size=3))
        axis = np.cross(s0, v / np.linalg.norm(v))
        sats.append((s0, axis / np.linalg.norm(axis)))
    n = len(sats)
    return SimpleNamespace(rx=rx, base=base, sats=sats, n_r=rng.integers(-10 ** 5, 10 ** 5, n).astype(float),
                           n_b=rng.integers(-10 ** 5, 10 ** 5, n).astype(float), rng=rng)


def sat_pos(s, t):
    return gtsam.Rot3.Rodrigues(s[1] * W_ORBIT_RADPS * t).matrix() @ s[0]


def run(scene, n_ep=40, dt=5.0, code_sigma=0.3, phase_sigma=0.003, bias_sat=None, slip=None, params=None,
        release_at=None, wrong_hold_at=None, residual_test=False):
    """Online (iSAM2) campaign with fix-and-hold after every epoch.

    slip: (epoch, satellite, cycles): the rover phase jumps and the channel gets a new arc variable.
    release_at: (epoch, satellite): release the holds of that satellite's arc at that epoch.
    wrong_hold_at: (epoch, satellite): replace that satellite's hold by one a cycle off (a wrong fix).
    residual_test: run ``AmbiguityFixer.check_residuals`` on the DD phase factors after every epoch.
    """
    rng = scene.rng
    rx, base = scene.rx, scene.base
    nsat = len(scene.sats)
    rx_apx = rx + np.array([3.0, -2.0, 4.0])
    # QR: the clock in seconds (Jacobian c) makes Cholesky of this tiny problem indeterminate
    isam = gtsam.ISAM2(isam2_params(qr=True))
    fixer = fx.AmbiguityFixer(params or fx.FixerParams())
    n_r = scene.n_r.copy()
    arc_key = {j: N(j) for j in range(nsat)}
    slip_t = {}
    true_sd = {}                 # key -> true SD ambiguity of the arc
    geom = fg.Geometry(None)
    ref = 0
    hist = []
    full = gtsam.NonlinearFactorGraph()
    full_values = gtsam.Values()
    for k in range(n_ep):
        t = k * dt
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        if slip is not None and k == slip[0]:
            j = slip[1]
            n_r[j] += slip[2]
            arc_key[j] = N(1000 + j)
            slip_t[j] = t
        sp = np.array([sat_pos(s, t) for s in scene.sats])
        rho_r = np.linalg.norm(sp - rx, axis=1)
        rho_b = np.linalg.norm(sp - base, axis=1)
        clk_r, clk_b = 1e-4 + 1e-8 * t, -2e-5
        code_r = rho_r + C_MPS * clk_r + rng.normal(0, code_sigma, nsat)
        code_b = rho_b + C_MPS * clk_b + rng.normal(0, code_sigma, nsat)
        ph_r = rho_r + C_MPS * clk_r + LAM_M * n_r + rng.normal(0, phase_sigma, nsat)
        ph_b = rho_b + C_MPS * clk_b + LAM_M * scene.n_b + rng.normal(0, phase_sigma, nsat)
        if bias_sat is not None:
            ph_r[bias_sat] += 0.5 * LAM_M
        meas = code_r - code_b + rho_b
        rho_apx = np.linalg.norm(sp - rx_apx, axis=1)
        clk0 = float(np.median(meas - rho_apx)) / C_MPS
        if k == 0:
            v.insert(P0, rx_apx)
            g.add(gtsam.PriorFactorPoint3(P0, rx_apx, gtsam.noiseModel.Isotropic.Sigma(3, 30.0)))
        for j in range(nsat):
            key = arc_key[j]
            true_sd[key] = n_r[j] - scene.n_b[j]
            if not (v.exists(key) or isam.valueExists(key)):
                geo0 = ((ph_r[j] - ph_b[j]) - (rho_apx[j] - rho_b[j]) - C_MPS * clk0) / LAM_M
                v.insert(key, geo0)
                g.add(gtsam.PriorFactorDouble(key, geo0, gtsam.noiseModel.Isotropic.Sigma(1, 20.0)))
        v.insert(C(k), clk0)
        g.add(gtsam.PriorFactorDouble(C(k), clk0, gtsam.noiseModel.Isotropic.Sigma(1, 30.0 / C_MPS)))
        for j in range(nsat):
            g.add(fg.code_factor(geom, P0, C(k), float(meas[j]), sp[j], rx_apx, code_sigma * math.sqrt(2)))
        dd_factors = []
        for j in range(nsat):
            if j != ref:
                dd_factors.append(fg.dd_phase_factor(geom, P0, arc_key[ref], arc_key[j], (ph_r[ref], ph_b[ref], ph_r[j], ph_b[j]),
                                         (sp[ref], sp[j], sp[ref], sp[j]), scene.base, rx_apx, LAM_M,
                                         2 * phase_sigma))
                g.add(dd_factors[-1])
        isam.update(g, v)
        full.push_back(g)
        full_values.insert(v)
        released = []
        if release_at is not None and k == release_at[0]:
            released = fixer.release([arc_key[release_at[1]]], t)
            idx = fixer.removal_indices(released)
            assert len(idx) == len(released)
            isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), idx)
        if wrong_hold_at is not None and k == wrong_hold_at[0]:
            key = arc_key[wrong_hold_at[1]]
            (good,) = fixer.release([key], t)
            dd = good.dd_cyc + 1
            f = gtsam.BetweenFactorDouble(good.ref_key, key, float(dd), gtsam.noiseModel.Isotropic.Sigma(1, 0.01))
            hg = gtsam.NonlinearFactorGraph()
            hg.add(f)
            r = isam.update(hg, gtsam.Values(), fixer.removal_indices([good]))
            bad = fx.Hold(good.ref_key, key, dd, good.ref_sat, good.tgt_sat, "G", "L1", t, f,
                          int(r.getNewFactorsIndices()[0]))
            fixer.holds[(good.ref_key, key)] = bad
            fixer._released_t.pop(key, None)
        est = isam.calculateEstimate()
        if residual_test:
            released += fixer.check_residuals(dd_factors, est, t)
            if released:
                isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), fixer.removal_indices(released))
                est = isam.calculateEstimate()
        el, _ = elevation_azimuth(sp, rx)
        arcs = [fx.ArcInfo(arc_key[j], f"G{j + 1:02d}", "G", "L1", j == ref, float(el[j]), slip_t.get(j, math.nan))
                for j in range(nsat)]
        res = fixer.try_fix(est, isam, arcs, t)
        if res.accepted:
            hg = gtsam.NonlinearFactorGraph()
            for f in res.factors:
                hg.add(f)
            r = isam.update(hg, gtsam.Values())
            fixer.set_factor_indices(res, r.getNewFactorsIndices())
            est = isam.calculateEstimate()
        pos = np.asarray(est.atPoint3(P0))
        hist.append(SimpleNamespace(t=t, err_m=float(np.linalg.norm(pos - rx)), n_held=len(fixer.holds), res=res,
                                    released=released))
    return SimpleNamespace(fixer=fixer, hist=hist, true_sd=true_sd, full=full, full_values=full_values,
                           arc_key=arc_key, scene=scene, ref_key=arc_key[ref])


def wrong_holds(out) -> list:
    return [h for h in out.fixer.holds.values()
            if h.dd_cyc != out.true_sd[h.tgt_key] - out.true_sd[h.ref_key]]


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_online_fix_and_hold_reaches_true_integers_and_mm(seed):
    out = run(make_scene(seed))
    first = next(h for h in out.hist if h.n_held > 0)
    assert first.t <= 30.0
    assert out.hist[-1].n_held == 8                    # every DD of the 9 satellites
    assert wrong_holds(out) == []
    # float before the fix was decimetres off; fixed it is mm-accurate
    assert out.hist[0].err_m > 0.05
    assert out.hist[-1].err_m < 0.005
    assert max(h.err_m for h in out.hist[-10:]) < 0.006
    acc = [r for r in out.fixer.log if r["accepted"]]
    assert all(r["success_rate"] >= 0.999 and r["ratio"] >= r["threshold"] for r in acc)


def test_confirmation_over_consecutive_calls_delays_the_hold():
    first = {}
    for n_confirm in (1, 3):
        out = run(make_scene(0), n_ep=20, params=fx.FixerParams(confirm_calls=n_confirm))
        first[n_confirm] = next(i for i, h in enumerate(out.hist) if h.n_held > 0)
        assert wrong_holds(out) == [] and out.hist[-1].n_held == 8
    assert first[3] == first[1] + 2
    waiting = [r for r in out.fixer.log if r["reason"].startswith("awaiting confirmation")]
    assert len(waiting) == 2


def test_half_cycle_biased_satellite_is_never_fixed():
    for seed in (0, 3):
        out = run(make_scene(seed), bias_sat=3)
        biased = out.arc_key[3]
        assert not out.fixer.is_held(biased)
        assert all(biased not in (h.ref_key, h.tgt_key) for r in out.hist for h in r.res.holds)
        assert wrong_holds(out) == []
        # the whole set was rejected by the ratio test while it contained the biased satellite
        full_tries = [r for r in out.fixer.log if r["n_candidates"] == 8 and r["success_rate"] >= 0.999]
        assert full_tries and all(not r["accepted"] or r["n_fixed"] < 8 for r in full_tries)


def test_without_partial_resolution_the_biased_set_is_rejected():
    params = fx.FixerParams(ar=ArParams(partial=False))
    out = run(make_scene(0), bias_sat=3, params=params)
    assert out.hist[-1].n_held == 0
    assert any("ratio" in r["reason"] for r in out.fixer.log)


def test_slip_new_arc_is_fixed_again_and_old_hold_kept():
    out = run(make_scene(1), n_ep=40, slip=(15, 5, 7.0))
    old, new = N(5), out.arc_key[5]
    assert new != old
    held_pairs = {(h.ref_key, h.tgt_key) for h in out.fixer.holds.values()}
    assert (out.ref_key, old) in held_pairs          # the old arc's fix stays valid for its epochs
    assert (out.ref_key, new) in held_pairs
    assert wrong_holds(out) == []
    new_hold = out.fixer.holds[(out.ref_key, new)]
    assert new_hold.dd_cyc - out.fixer.holds[(out.ref_key, old)].dd_cyc == 7
    assert out.hist[-1].err_m < 0.005


def test_release_removes_factors_and_cooldown_delays_refix():
    params = fx.FixerParams(cooldown_s=50.0)
    out = run(make_scene(2), n_ep=36, release_at=(20, 4), params=params)
    rel = out.hist[20].released
    assert len(rel) == 1 and rel[0].tgt_key == N(4)
    # not re-fixed during the cooldown, fixed again (to the true integer) after it
    t_rel = out.hist[20].t
    refix = [h for h in out.hist if any(x.tgt_key == N(4) for x in h.res.holds) and h.t > t_rel]
    assert refix and refix[0].t >= t_rel + 50.0
    assert wrong_holds(out) == []
    # releasing the reference releases every hold of the group
    dropped = out.fixer.release([out.ref_key])
    assert len(dropped) == 8 and not out.fixer.holds


def test_residual_test_releases_a_wrong_hold_and_refixes():
    params = fx.FixerParams(cooldown_s=20.0)
    out = run(make_scene(1), n_ep=40, params=params, wrong_hold_at=(12, 6), residual_test=True)
    # the wrong integer is released at once (same epoch), re-fixed correctly after the cooldown
    rel = [h for r in out.hist for h in r.released]
    assert [h.tgt_key for h in rel] == [N(6)] and rel[0].dd_cyc == out.true_sd[N(6)] - out.true_sd[N(0)] + 1
    assert out.hist[12].released and not any(r.released for r in out.hist[13:])
    assert wrong_holds(out) == [] and out.hist[-1].n_held == 8
    assert out.hist[-1].err_m < 0.005
    # without the test the wrong hold stays and biases the position
    out = run(make_scene(1), n_ep=40, params=params, wrong_hold_at=(12, 6))
    assert len(wrong_holds(out)) == 1 and out.hist[-1].err_m > 0.01
    # correct holds pass the test: no release over a clean run
    out = run(make_scene(2), n_ep=40, residual_test=True)
    assert not any(r.released for r in out.hist) and wrong_holds(out) == []


def test_batch_fix_and_hold_and_residual_test():
    # float campaign without online fixing: a fixer that never accepts
    never = fx.FixerParams(ar=ArParams(min_success_rate=1.1))
    out = run(make_scene(4), n_ep=30, params=never)
    assert out.hist[-1].n_held == 0
    keys = sorted(set(out.arc_key.values()))
    arcs = [fx.ArcInfo(k, f"G{j + 1:02d}", "G", "L1", k == out.ref_key) for j, k in enumerate(keys)]
    fixer = fx.AmbiguityFixer()
    values, info = fx.batch_fix_and_hold(out.full, out.full_values, arcs, fixer)
    assert info.fix.accepted and info.cost_ok and not info.released
    assert len(fixer.holds) == 8
    for h in fixer.holds.values():
        assert h.dd_cyc == out.true_sd[h.tgt_key] - out.true_sd[h.ref_key]
    assert np.linalg.norm(values.atPoint3(P0) - out.scene.rx) < 0.003
    # the same holds with one integer a cycle off fail the chi-square test on the cost increase
    from fgo_nav.ambiguity import fixed_cost_consistent
    g = gtsam.NonlinearFactorGraph(out.full)
    for i, k in enumerate(keys):
        if k != out.ref_key:
            dd = out.true_sd[k] - out.true_sd[out.ref_key] + (1 if i == 3 else 0)
            g.add(gtsam.BetweenFactorDouble(out.ref_key, k, float(dd), gtsam.noiseModel.Isotropic.Sigma(1, 0.01)))
    flt = gtsam.LevenbergMarquardtOptimizer(out.full, out.full_values).optimize()
    wrong = gtsam.LevenbergMarquardtOptimizer(g, flt).optimize()
    ok, inc, bound = fixed_cost_consistent(2 * out.full.error(flt), 2 * out.full.error(wrong), 8)
    assert not ok and inc > bound
    ok, inc, bound = fixed_cost_consistent(2 * out.full.error(flt), 2 * out.full.error(values), 8)
    assert ok and inc < bound


def test_glonass_policy_and_inputs():
    with pytest.raises(ValueError):
        fx.AmbiguityFixer(fx.FixerParams(fix_glonass=True))
    fixer = fx.AmbiguityFixer(fx.FixerParams(ar=ArParams(min_fix=2)))
    keys = [N(i) for i in range(6)]
    vals = {k: float(v) for k, v in zip(keys, [10.0, 13.02, 7.99, 100.3, 101.7, 99.1])}
    cov = np.eye(6) * 1e-4
    arcs = [fx.ArcInfo(keys[0], "G01", "G", "L1", True), fx.ArcInfo(keys[1], "G02", "G", "L1"),
            fx.ArcInfo(keys[2], "G03", "G", "L1"),
            fx.ArcInfo(keys[3], "R01", "R", "G1", True), fx.ArcInfo(keys[4], "R02", "R", "G1"),
            fx.ArcInfo(keys[5], "R03", "R", "G1")]
    res = fixer.try_fix(vals, cov, arcs, 0.0)
    assert res.n_candidates == 2                      # GLONASS arcs are not offered
    assert res.accepted and res.dd_fixed == {(keys[0], keys[1]): 3, (keys[0], keys[2]): -2}
    assert fixer.held_integer(keys[1], keys[2]) == -5
    # the covariance may also come from a callable or a gtsam.Marginals-like object with joint_marginal
    fixer2 = fx.AmbiguityFixer(fx.FixerParams(ar=ArParams(min_fix=2)))
    res2 = fixer2.try_fix(vals, lambda ks: np.eye(len(ks)) * 1e-4, arcs[:3], 0.0)
    assert res2.dd_fixed == res.dd_fixed

    class MatrixSolver:        # like fgo_nav.estimators.solvers: full matrix in the order of the keys
        def joint_marginal(self, ks):
            return np.eye(len(ks)) * 1e-4

        def estimate(self, k, kind):
            assert kind == "double"
            return vals[k]

    class BlockSolver(MatrixSolver):
        def joint_marginal(self, ks):
            return {(a, b): np.array([[1e-4 if a == b else 0.0]]) for a in ks for b in ks}

    for src in (MatrixSolver(), BlockSolver()):
        f = fx.AmbiguityFixer(fx.FixerParams(ar=ArParams(min_fix=2)))
        assert f.try_fix(src, src, arcs, 0.0).dd_fixed == res.dd_fixed


# ------------------------------------------------------------------------------------------------
def test_truth_ambiguities_in_the_simulator_format(tmp_path):
    from fgo_nav.sim.campaign import _write_ambiguities
    t = np.arange(10.0) + 1000.0
    rover = SimpleNamespace(name="rover", sats=["G01", "G02"], t_tag_gps_s=t,
                            arcs=[SimpleNamespace(segments=[(0, 0, 9, 100), (1, 0, 4, 50), (1, 5, 9, 57)])])
    base = SimpleNamespace(name="base", sats=["G01", "G02"], t_tag_gps_s=t,
                           arcs=[SimpleNamespace(segments=[(0, 0, 9, 30), (1, 0, 9, 20)])])
    res = SimpleNamespace(rover=rover, base=base, params=SimpleNamespace(frequencies=("L1",)))
    path = tmp_path / "ambiguities.csv"
    _write_ambiguities(path, res)
    truth = fx.load_truth_ambiguities(path)
    assert fx.truth_sd(truth, "G01", "L1", 1003.0) == 70
    assert fx.truth_dd(truth, "G01", "G02", "L1", 1002.0) == 30 - 70
    assert fx.truth_dd(truth, "G01", "G02", "L1", 1007.0) == 37 - 70
    assert fx.truth_dd(truth, "G01", "G02", "L1", 2000.0) is None
    bad = tmp_path / "bad.csv"
    bad.write_text("sat,receiver\nG01,rover\n")
    from fgo_nav.errors import InputFileError
    with pytest.raises(InputFileError):
        fx.load_truth_ambiguities(bad)


def test_fix_metrics(tmp_path):
    n = 100
    t = 1000.0 + np.arange(n, dtype=float)
    origin = geodetic_to_ecef(math.radians(35.0), math.radians(137.0), 50.0)
    ref = Trajectory(t.copy(), np.tile(origin, (n, 1)))
    sol = Solution.empty(n, "fixed-rtk", "batch")
    sol.t_gps_s[:] = t
    sol.pos_ecef_m[:] = origin
    sol.quality[:] = 2
    sol.quality[20:] = 1                       # first fix after 20 s, fixed from then on but 10 epochs
    sol.quality[50:60] = 2
    rot = ecef_to_enu_rotation(math.radians(35.0), math.radians(137.0))
    sol.pos_ecef_m[70:73] += rot.T @ np.array([0.5, 0.0, 0.0])     # 3 fixed epochs 0.5 m off
    sol.pos_ecef_m[40] += rot.T @ np.array([0.0, 0.0, 0.29])       # under the 0.3 m bound
    m = fx.fix_metrics(sol, ref)
    assert m["fix_rate"] == pytest.approx(70 / 100)
    assert m["time_to_first_fix_s"] == pytest.approx(20.0)
    assert m["fix_rate_after_first_fix"] == pytest.approx(70 / 80)
    assert m["n_wrong_fix"] == 3 and m["wrong_fix_rate"] == pytest.approx(3 / 70)
    # a constant reference offset is removed before the test
    m2 = fx.fix_metrics(sol, ref, offset_enu_m=[0.5, 0.0, 0.0])
    assert m2["n_wrong_fix"] == 67
    # wrong integers against the truth file
    path = tmp_path / "ambiguities.csv"
    path.write_text("sat,receiver,band,arc_start_gps_s,arc_end_gps_s,N_cycles\n"
                    "G01,rover,L1,1000.0,1099.0,10\nG01,base,L1,1000.0,1099.0,3\n"
                    "G02,rover,L1,1000.0,1099.0,-4\nG02,base,L1,1000.0,1099.0,8\n")
    log = [{"t_s": 1020.0, "fixed": [("G01", "G02", "L1", -19)]}, {"t_s": 1030.0, "fixed": []},
           (1040.0, "G01", "G02", "L1", -18)]
    m3 = fx.fix_metrics(sol, None, path, log)
    assert m3["n_integers_checked"] == 2 and m3["n_wrong_integers"] == 1
    assert m3["wrong_integer_rate"] == pytest.approx(0.5)
    assert "wrong_fix_rate" not in m3


def test_batch_residual_test_releases_a_forced_wrong_fix():
    never = fx.FixerParams(ar=ArParams(min_success_rate=1.1))
    out = run(make_scene(5), n_ep=30, params=never, bias_sat=3)
    keys = sorted(set(out.arc_key.values()))
    arcs = [fx.ArcInfo(k, f"G{j + 1:02d}", "G", "L1", k == out.ref_key) for j, k in enumerate(keys)]
    # validation switched off: LAMBDA's best integers are accepted whatever they are
    careless = ArParams(ratio_nominal=1.0, ratio_min=1.0, min_success_rate=0.0, cost_alpha=1e-12, partial=False)
    # the linearised cost bound inside the validation already rejects the biased set ...
    _, info = fx.batch_fix_and_hold(out.full, out.full_values, arcs, fx.AmbiguityFixer(fx.FixerParams(ar=careless)))
    assert not info.fix.accepted and "cost" in info.fix.reason
    # ... without it (alpha 0: infinite bound) the graph's residual test after re-solving does
    reckless = fx.FixerParams(ar=replace(careless, cost_alpha=0.0))
    fixer = fx.AmbiguityFixer(reckless)
    values, info = fx.batch_fix_and_hold(out.full, out.full_values, arcs, fixer)
    assert info.fix.accepted and info.fix.n_fixed == 8
    assert not info.cost_ok and info.released and info.chi2_fixed - info.chi2_float > info.cost_bound
    assert not fixer.holds
    # the float solution is returned
    assert values.atPoint3(P0) is not None and abs(2 * out.full.error(values) - info.chi2_float) < 1e-6


def test_graph_glue_reads_builder_bookkeeping():
    def arc(key, t, metres=False):
        return SimpleNamespace(key=key, last_t=t, metres=metres)

    builder = SimpleNamespace(
        arcs={("G01", "L1"): arc(N(0), 10.0), ("G02", "L1"): arc(N(1), 10.0), ("G03", "L1"): arc(N(2), 9.0),
              ("E05", "L1"): arc(N(3), 10.0), ("E07", "L1"): arc(N(4), 10.0), ("R01", "L1"): arc(N(5), 10.0, True)},
        refs={("G", "L1"): "G02", ("E", "L1"): "E05"})
    arcs = fx.arcs_from_builder(builder, 10.0, {"G01": 0.2}, {("G01", "L1"): 8.0})
    by_sat = {a.sat: a for a in arcs}
    assert set(by_sat) == {"G01", "G02", "E05", "E07"}       # G03 not tracked now, R01 in metres
    assert by_sat["G02"].is_ref and by_sat["E05"].is_ref and not by_sat["G01"].is_ref
    assert by_sat["G01"].el_rad == 0.2 and by_sat["G01"].slip_t_s == 8.0
    fixer = fx.AmbiguityFixer(fx.FixerParams(ar=ArParams(min_fix=1)))
    assert fx.n_fixed_dd(fixer, arcs) == 0
    vals = {N(i): v for i, v in enumerate([3.01, 1.0, 0.0, 7.02, 9.0])}
    with pytest.raises(ValueError):
        fixer.try_fix(vals, np.eye(5) * 1e-4, arcs, 10.0)
    # a matrix is ordered like the arcs: G01 is poorly known, so only the Galileo DD is fixed
    cov = np.diag([0.5, 1e-4, 1e-4, 1e-4])
    res = fixer.try_fix(vals, cov, arcs, 10.0)
    assert res.accepted and res.dd_fixed == {(N(3), N(4)): 2}
    res = fixer.try_fix(vals, np.eye(4) * 1e-4, arcs, 10.0)
    assert res.accepted and res.dd_fixed == {(N(1), N(0)): 2}
    assert fx.n_fixed_dd(fixer, arcs) == 2
