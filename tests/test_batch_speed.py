"""The speed paths of the batch solver give the results of the plain paths they replace.

- ``fgo_nav.estimators.ordering.guarded_metis_ordering``: METIS computed in a forked child (a segfault there
  must not kill the caller) is the ordering METIS gives in-process, and any failure of the child means None.
- ``fgo_nav.estimators.fde``: the dense-on-used-columns innovation covariance and the LAPACK Cholesky are the
  sparse product and the GTSAM noise-model whitening they replace.
"""

from __future__ import annotations

import os
import signal
import time

import gtsam
import numpy as np
import pytest

from fgo_nav.estimators import fde
from fgo_nav.estimators import ordering as O

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")


def _chain(n: int = 300):
    """A 2-D random walk with priors and a loop closure: a graph with a non-trivial ordering."""
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    rng = np.random.default_rng(0)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.1)
    for i in range(n):
        v.insert(i, rng.normal(size=2))
        if i == 0:
            g.add(gtsam.PriorFactorVector(i, np.zeros(2), noise))
        else:
            g.add(gtsam.BetweenFactorVector(i - 1, i, np.array([1.0, 0.5]), noise))
    g.add(gtsam.BetweenFactorVector(0, n - 1, np.array([n - 1.0, 0.5 * (n - 1)]) + 0.3, noise))
    return g, v


def _keys(order: gtsam.Ordering) -> list[int]:
    return [order.at(i) for i in range(order.size())]


def test_child_ordering_is_the_in_process_metis_ordering_and_solves_the_same():
    g, v = _chain()
    order, child_cpu = O.guarded_metis_ordering(g, min_factors=0)
    assert order is not None and child_cpu >= 0.0
    assert _keys(order) == _keys(gtsam.Ordering.MetisNonlinearFactorGraph(g))
    p_colamd = gtsam.LevenbergMarquardtParams()
    p_colamd.setOrderingType("COLAMD")
    p_metis = gtsam.LevenbergMarquardtParams()
    p_metis.setOrdering(order)
    a = gtsam.LevenbergMarquardtOptimizer(g, v, p_colamd).optimize()
    b = gtsam.LevenbergMarquardtOptimizer(g, v, p_metis).optimize()
    diff = max(np.abs(a.atVector(k) - b.atVector(k)).max() for k in range(300))
    assert diff < 1e-9


def test_small_graphs_are_not_forked_for():
    g, _ = _chain(50)
    assert O.guarded_metis_ordering(g) == (None, 0.0)     # default min_factors


def test_a_crash_in_the_child_gives_none_and_the_caller_lives(monkeypatch):
    g, _ = _chain(50)
    monkeypatch.setattr(gtsam.Ordering, "MetisNonlinearFactorGraph",
                        staticmethod(lambda graph: os.kill(os.getpid(), signal.SIGSEGV)))
    order, _ = O.guarded_metis_ordering(g, min_factors=0)
    assert order is None


def test_a_hanging_child_is_killed_after_the_timeout(monkeypatch):
    g, _ = _chain(50)
    monkeypatch.setattr(gtsam.Ordering, "MetisNonlinearFactorGraph", staticmethod(lambda graph: time.sleep(30)))
    t0 = time.perf_counter()
    order, _ = O.guarded_metis_ordering(g, min_factors=0, timeout_s=0.5)
    assert order is None
    assert time.perf_counter() - t0 < 10.0


def test_an_ordering_that_is_not_a_permutation_of_the_keys_is_refused(monkeypatch):
    g, _ = _chain(50)

    def partial(graph):
        o = gtsam.Ordering()
        for k in range(49):   # one key missing
            o.push_back(k)
        return o

    monkeypatch.setattr(gtsam.Ordering, "MetisNonlinearFactorGraph", staticmethod(partial))
    order, _ = O.guarded_metis_ordering(g, min_factors=0)
    assert order is None


def _sparse_rows(m: int, n: int, seed: int):
    rng = np.random.default_rng(seed)
    a = np.zeros((m, n))
    for i in range(m):
        a[i, :6] = rng.normal(size=6)                       # every row touches the pose
        a[i, 6 + rng.choice(n - 6, 2, replace=False)] = rng.normal(size=2)
    b = rng.normal(size=(n, n))
    return a, b @ b.T / n + 1e-3 * np.eye(n), rng.normal(size=m) * 2.0


@pytest.mark.parametrize("m, n", [(57, 60), (150, 200)])   # dense path, sparse path
def test_innovation_covariance_equals_the_full_product(m, n):
    a, p, _ = _sparse_rows(m, n, 1)
    c = fde._innovation_cov(a, p)
    ref = a @ p @ a.T + np.eye(m)
    np.testing.assert_allclose(c, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(c, c.T)


@pytest.mark.parametrize("m", [20, 100, 130])   # LAPACK path below _LAPACK_MAX_ROWS, GTSAM above
def test_sse_equals_the_gtsam_whitening(m):
    a, p, r = _sparse_rows(m, m + 10, 2)
    c = a @ p @ a.T + np.eye(m)
    w = np.asarray(gtsam.noiseModel.Gaussian.Covariance(c).whiten(r))
    assert fde._sse(c, r) == pytest.approx(float(w @ w), rel=1e-10)
    assert fde._sse(c, r) == pytest.approx(float(r @ np.linalg.solve(c, r)), rel=1e-10)


def test_sse_raises_runtime_error_on_a_non_positive_definite_covariance():
    c = np.diag([1.0, -1.0, 2.0])
    with pytest.raises(RuntimeError):
        fde._sse(c, np.ones(3))


def test_innovation_test_rejects_the_outlier_through_the_fast_paths():
    a, p, r = _sparse_rows(40, 50, 3)
    c = a @ p @ a.T + np.eye(40)
    r = np.linalg.cholesky(c) @ np.random.default_rng(4).normal(size=40)   # consistent innovations
    r[17] += 40.0 * np.sqrt(c[17, 17])                                      # one gross error
    rej = fde.innovation_test(a, r, p, min_keep=4)
    assert rej[:1] == [17]


def test_optimize_with_nhc_with_the_child_metis_ordering_matches_colamd():
    from factors.vehicle import NhcSlots, optimize_with_nhc
    from fgo_nav.frames import rpy_to_nav_R_body

    X = lambda k: gtsam.symbol("X", k)   # noqa: E731
    V = lambda k: gtsam.symbol("V", k)   # noqa: E731
    rng = np.random.default_rng(5)
    g = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    n = 40
    for k in range(n):
        pose = gtsam.Pose3(gtsam.Rot3(rpy_to_nav_R_body(0.0, 0.0, 0.4 + 0.01 * k)), np.array([10.0 * k, 0.0, 0.0]))
        vel = pose.rotation().matrix() @ np.array([10.0, 0.8, 0.1]) + rng.normal(scale=0.1, size=3)
        g.add(gtsam.PriorFactorPose3(X(k), pose, gtsam.noiseModel.Isotropic.Sigma(6, 0.05)))
        g.add(gtsam.PriorFactorVector(V(k), vel, gtsam.noiseModel.Isotropic.Sigma(3, 0.3)))
        if k:   # connected (isolated variables crash METIS: test below)
            g.add(gtsam.BetweenFactorVector(V(k - 1), V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.5)))
            g.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(gtsam.Rot3.Yaw(0.01), np.array([10.0, 0, 0])),
                                           gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
        vals.insert(X(k), pose)
        vals.insert(V(k), vel)

    def solve(ordering):
        graph = g.clone() if hasattr(g, "clone") else gtsam.NonlinearFactorGraph(g)
        slots = NhcSlots(graph)
        for k in range(n):
            slots.add(X(k), V(k), 0.4, 0.8, vals)
        return optimize_with_nhc(graph, vals, slots, gtsam.LevenbergMarquardtParams(), tol=1e-9, max_rounds=20,
                                 ordering=ordering)

    order, _ = O.guarded_metis_ordering(g, min_factors=0)
    assert order is not None
    fast, info = solve(order)
    ref, _ = solve(None)
    assert info.converged
    for k in range(n):
        np.testing.assert_allclose(fast.atVector(V(k)), ref.atVector(V(k)), atol=1e-8)
        np.testing.assert_allclose(fast.atPose3(X(k)).translation(), ref.atPose3(X(k)).translation(), atol=1e-8)


def test_metis_crash_on_isolated_variables_is_survived():
    # GTSAM 4.3's METIS ordering segfaulted in-process on this graph (chained velocities, poses held by priors
    # only: isolated vertices), which is how it once killed a batch run; the guard must return None or a valid
    # ordering and keep this process alive either way
    X = lambda k: gtsam.symbol("X", k)   # noqa: E731
    V = lambda k: gtsam.symbol("V", k)   # noqa: E731
    g = gtsam.NonlinearFactorGraph()
    for k in range(40):
        g.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.05)))
        g.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.3)))
        if k:
            g.add(gtsam.BetweenFactorVector(V(k - 1), V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.5)))
    order, _ = O.guarded_metis_ordering(g, min_factors=0)
    if order is not None:
        assert sorted(_keys(order)) == sorted(g.keyVector())
