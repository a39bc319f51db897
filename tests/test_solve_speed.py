"""The solve-side speed paths give the same numbers as the plain ones (graph driver, solvers, motion factors, LM).

Each fast path replaces wrapper calls by fewer native ones (bulk estimate reads, the batch's initial values, the
forward-pass std taken from the next epoch's FDE joint marginal, cached clock rows, a resumed LM damping); these
tests pin that the results are unchanged, bit for bit where the arithmetic is the same.
"""

from __future__ import annotations

import copy

import gtsam
import numpy as np
import pytest

import synthetic as syn
from factors import motion as fm
from factors import vehicle as fv
from fgo_nav.estimators import graph as G
from fgo_nav.estimators import solvers as S


def params(**kw) -> G.GraphParams:
    kw.setdefault("imu_earth_rotation", False)   # the generator has no Earth rate
    return G.GraphParams(**kw)


@pytest.fixture(scope="module")
def campaign():
    epochs, imu, truth = syn.generate(duration_s=20)
    return epochs, imu, truth, syn.noisy_init(truth, 1.0)


class _PerKey:
    """A solver seen only through its per-key interface (the fall-back paths of the driver)."""

    def __init__(self, solver):
        self._s = solver

    def estimate(self, key, kind):
        return self._s.estimate(key, kind)

    def has(self, key):
        return self._s.has(key)

    def joint_marginal(self, keys):
        return self._s.joint_marginal(keys)


def _run_online(campaign, solver, n=8):
    """Feed ``n`` epochs of float-rtk-ins into ``solver``; yields (increment, state) after each update."""
    epochs, imu, truth, init = campaign
    b = G.GraphBuilder(params(lever_arm_body_m=tuple(truth.lever_arm_body_m)), "float-rtk-ins", imu, init)
    st = None
    for i, e in enumerate(epochs[:n]):
        inc = b.build_epoch(i, e, st)
        g = gtsam.NonlinearFactorGraph(inc.factors)
        for r in inc.gnss:
            g.add(r.factor)
        solver.update(g, inc.values, inc.timestamps)
        st = G._read_state(solver, inc.keys, b)
        b.prev_state = st
        yield b, inc, st


@pytest.mark.parametrize("kind", ["isam2", "fixed-lag"])
def test_bulk_estimates_equal_key_by_key(campaign, kind):
    solver = S.Isam2Solver(S.isam2_params(wildfire=G.ONLINE_WILDFIRE)) if kind == "isam2" else \
        S.FixedLagSolver(3.0, S.isam2_params(wildfire=G.ONLINE_WILDFIRE))
    for b, inc, st in _run_online(campaign, solver):
        k = inc.keys
        o = b.current_key(G.O_KEY)
        v = solver.estimates([k.x, k.v, k.b, k.c, k.d, o])
        assert np.array_equal(v.atPose3(k.x).matrix(), solver.estimate(k.x, "pose").matrix())
        assert np.array_equal(v.atVector(k.v), solver.estimate(k.v, "vector"))
        assert np.array_equal(v.atConstantBias(k.b).vector(), solver.estimate(k.b, "bias").vector())
        for key in (k.c, k.d, o):
            assert v.atDouble(key) == solver.estimate(key, "double")
        assert solver.has_all([k.x, k.c, o]) and not solver.has_all([k.x, gtsam.symbol("N", 9999)])
        # the state read back in bulk is the per-key one
        ref = G._read_state(_PerKey(solver), k, b)
        assert np.array_equal(st.pose.matrix(), ref.pose.matrix()) and np.array_equal(st.vel, ref.vel)
        assert np.array_equal(st.bias.vector(), ref.bias.vector()) and np.array_equal(st.pos_ecef_m, ref.pos_ecef_m)
        assert (st.clock_s, st.drift, st.offset) == (ref.clock_s, ref.drift, ref.offset)


def test_forward_values_equal_overwritten_copy(campaign):
    solver = S.FixedLagSolver(3.0, S.isam2_params(wildfire=G.ONLINE_WILDFIRE))
    for b, inc, st in _run_online(campaign, solver):
        ref = gtsam.Values(inc.values)
        G._overwrite_state(ref, inc.keys, st)
        out = G._forward_values(solver, inc, st)
        assert sorted(out.keys()) == sorted(ref.keys())
        # Values.equals tests |a - b| < tol: 1e-300 is equality of the doubles
        assert out.equals(ref, 1e-300)
        assert G._forward_values(_PerKey(solver), inc, st).equals(ref, 1e-300)
        # a shared stop state: the epoch brings no pose/velocity/bias values, only its clock states are set
        k = inc.keys
        shared = G.EpochIncrement(inc.index, inc.t_gps_s, k, inc.factors, inc.gnss,
                                  inc.values.extract([kk for kk in inc.values.keys() if kk not in (k.x, k.v, k.b)]),
                                  inc.timestamps, inc.process_cov)
        ref2 = gtsam.Values(shared.values)
        G._overwrite_state(ref2, k, st)
        out2 = G._forward_values(solver, shared, st)
        assert not out2.exists(k.x) and out2.equals(ref2, 1e-300)


def test_fde_bulk_read_gives_the_same_rejections(campaign, monkeypatch):
    epochs, imu, truth, init = campaign
    # code outliers so that the test rejects something (copies: the fixture is shared)
    bad = [copy.copy(e) for e in epochs]
    for i in (6, 11):
        code = np.array(bad[i].code_m, float)
        code[2] += 25.0
        bad[i].code_m = code
    p = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))
    fast = G.solve_graph(bad, imu, p, "float-rtk-ins", "fixed-lag", init=init)

    def missing(self):
        raise AttributeError("estimates")

    monkeypatch.setattr(S.FixedLagSolver, "estimates", property(missing))   # the driver's per-key paths
    slow = G.solve_graph(bad, imu, p, "float-rtk-ins", "fixed-lag", init=init)
    assert fast.stats["fde_rejections"] == slow.stats["fde_rejections"]
    assert len(fast.stats["fde_rejections"]) >= 2
    assert np.array_equal(fast.pos_ecef_m, slow.pos_ecef_m) and np.array_equal(fast.std_enu_m, slow.std_enu_m)


class _Rows:
    def __init__(self, ambiguities: bool):
        self.rows = []
        if ambiguities:
            self.wants_ambiguities = True   # the driver then hands rows over at once (no deferral)

    def __call__(self, i, row):
        self.rows.append((i, row))


def test_batch_std_from_the_next_fde_equals_the_marginal(campaign):
    epochs, imu, truth, init = campaign
    p = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))
    deferred, direct = _Rows(False), _Rows(True)
    a = G.solve_graph(epochs, imu, p, "float-rtk-ins", "batch", init=init, on_epoch=deferred)
    b = G.solve_graph(epochs, imu, p, "float-rtk-ins", "batch", init=init, on_epoch=direct)
    n = len(epochs)
    assert [i for i, _ in deferred.rows] == list(range(n)) == [i for i, _ in direct.rows]
    assert np.array_equal(a.pos_ecef_m, b.pos_ecef_m)
    assert np.all(np.isfinite(a.std_enu_m)) and np.all(a.std_enu_m > 0)
    # the same marginal computed through a joint of more keys: equal to rounding
    np.testing.assert_allclose(a.std_enu_m, b.std_enu_m, rtol=1e-6, atol=0)
    for (i, ra), (_, rb) in zip(deferred.rows, direct.rows):
        assert np.array_equal(ra["std_enu_m"], a.std_enu_m[i])      # the row carries its final std
        assert np.array_equal(ra["pos_ecef_m"], rb["pos_ecef_m"]) and ra["forward_pass"] and rb["forward_pass"]
        assert ra["n_sats"] == rb["n_sats"] and ra.get("quality") == rb.get("quality")


@pytest.mark.parametrize("ambiguities", [False, True])
def test_failing_forward_pass_still_delivers_the_rows_before(campaign, ambiguities):
    epochs, imu, truth, init = campaign
    p = params(lever_arm_body_m=tuple(truth.lever_arm_body_m))

    def provider(i, t, keys, predicted, builder):
        if i == 7:
            raise RuntimeError("provider failure at epoch 7")
        return []

    rows = _Rows(ambiguities)
    with pytest.raises(RuntimeError, match="epoch 7"):
        G.solve_graph(epochs, imu, p, "float-rtk-ins", "batch", init=init, on_epoch=rows, providers=[provider])
    assert [i for i, _ in rows.rows] == list(range(7))
    assert np.all(np.isfinite(rows.rows[-1][1]["std_enu_m"]))


def test_clock_factor_cached_rows_are_the_direct_ones():
    q = fm.clock_process_noise(1.0) + fm.clock_process_noise(1.0, fm.OCXO_H)
    keys = [gtsam.symbol(c, k) for c, k in (("C", 1), ("D", 1), ("C", 2), ("D", 2))]
    lp = fm.double_values(zip(keys, (1.2345e-3, 3.3e-8, 1.2346e-3, 3.3e-8)))
    at = fm.double_values(zip(keys, (1.2e-3, 3.1e-8, 1.3e-3, 3.0e-8)))
    # the definition: whitened [b1 - b0 - dt d0, d1 - d0] through the generic linear factor; a linearisation
    # point with one key more takes its general (key by key) branch
    lp_plus = gtsam.Values(lp)
    lp_plus.insert(fm.double_values([(gtsam.symbol("C", 99), 0.0)]))
    for dt in (1.0, 0.5, 1.0):
        qq = fm.clock_process_noise(dt) + fm.clock_process_noise(dt, fm.OCXO_H)
        w = np.linalg.inv(np.linalg.cholesky(qq))
        a = w @ np.array([[-1.0, -dt, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0]])
        ref = fm.linear_factor([(k, a[:, [j]]) for j, k in enumerate(keys)], np.zeros(2), lp_plus)
        f = fm.clock_factor(*keys, dt, qq, lp)
        assert f.error(at) == ref.error(at)
        a1, b1 = f.linearize(at).jacobian()
        a2, b2 = ref.linearize(at).jacobian()
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(b1, b2)
    # the linearisation point is a copy of lp's values: changing lp afterwards changes nothing
    f = fm.clock_factor(*keys, 1.0, q, lp)
    e0 = f.error(at)
    fm.set_double(lp, keys[0], 5.0)
    assert f.error(at) == e0


def _pose2_problem():
    """One Pose2 known to 1 mm in translation and 10 rad in heading: GTSAM's Cholesky rejects it below lambda
    ~0.05 at the start point, so LM raises its damping in the first iteration."""
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(1, gtsam.Pose2(1.0, 2.0, 0.3),
                                 gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 10.0]))))
    v = gtsam.Values()
    v.insert(1, gtsam.Pose2(-3.0, 5.0, 2.5))
    return g, v


def test_fallback_lm_resumes_with_the_damping_lm_ended_at(monkeypatch):
    g, v = _pose2_problem()
    starts = []
    real_lm = gtsam.LevenbergMarquardtOptimizer

    def spy_lm(graph, values, prm):
        starts.append(prm.getlambdaInitial())
        return real_lm(graph, values, prm)

    changes = iter([1.0, 0.0] * 4)
    gn_calls = []

    def no_gn(*a, **k):
        gn_calls.append(1)
        raise RuntimeError("Indeterminant linear system")   # the Gauss-Newton step of round 2 fails

    monkeypatch.setattr(gtsam, "LevenbergMarquardtOptimizer", spy_lm)
    monkeypatch.setattr(gtsam, "GaussNewtonOptimizer", no_gn)
    monkeypatch.setattr(fv, "_values_change", lambda a, b, keys: next(changes))   # force a second round
    slots = fv.NhcSlots(g)
    results = {}
    for remember in (True, False):
        starts.clear()
        gn_calls.clear()
        prm = gtsam.LevenbergMarquardtParams()
        prm.setlambdaInitial(1e-9)
        out, info = fv.optimize_with_nhc(g, v, slots, prm, remember_damping=remember, qr_step=False)
        assert info.rounds == 2 and len(starts) == 2
        assert prm.getlambdaInitial() == 1e-9            # the caller's parameters are left as they were
        results[remember] = (out, list(starts))
        # a damped round 1: the resumed round 2 goes straight to LM
        assert len(gn_calls) == (0 if remember else 1)
    # round 1 raised lambda from 1e-9 to 0.1 and then lowered it by 10 per iteration: round 2 resumes there
    (out_r, st_r), (out_p, st_p) = results[True], results[False]
    assert st_p == [1e-9, 1e-9]
    assert st_r[0] == 1e-9 and 1e-9 < st_r[1] < 0.1
    d = out_r.atPose2(1).localCoordinates(out_p.atPose2(1))
    assert np.abs(d).max() < 1e-6
    assert np.abs(out_r.atPose2(1).translation() - np.array([1.0, 2.0])).max() < 1e-6


def test_lm_without_a_raise_starts_where_it_always_did(monkeypatch):
    # a well-conditioned problem: round 1 ends below the configured lambda, the fall-back starts at it
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose2(1, gtsam.Pose2(1.0, 2.0, 0.3), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    v = gtsam.Values()
    v.insert(1, gtsam.Pose2(-1.0, 1.0, 1.5))
    starts = []
    real_lm = gtsam.LevenbergMarquardtOptimizer

    def spy_lm(graph, values, prm):
        starts.append(prm.getlambdaInitial())
        return real_lm(graph, values, prm)

    changes = iter([1.0, 0.0])
    monkeypatch.setattr(gtsam, "LevenbergMarquardtOptimizer", spy_lm)
    monkeypatch.setattr(gtsam, "GaussNewtonOptimizer", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("x")))
    monkeypatch.setattr(fv, "_values_change", lambda a, b, keys: next(changes))
    fv.optimize_with_nhc(g, v, fv.NhcSlots(g), gtsam.LevenbergMarquardtParams())
    assert starts == [1e-5, 1e-5]
