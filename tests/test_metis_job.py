"""``ordering.start_metis_ordering``: the METIS child of the batch runs while the parent works (the driver finds
the NHC slots and evaluates the initial error meanwhile); the result is that of ``guarded_metis_ordering``."""

from __future__ import annotations

import os
import time

import gtsam
import numpy as np
import pytest

from fgo_nav.estimators import ordering as O


def _chain(n: int = 300):
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    rng = np.random.default_rng(1)
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.1)
    for i in range(n):
        v.insert(i, rng.normal(size=2))
        if i == 0:
            g.add(gtsam.PriorFactorVector(i, np.zeros(2), noise))
        else:
            g.add(gtsam.BetweenFactorVector(i - 1, i, np.array([1.0, 0.5]), noise))
    g.add(gtsam.BetweenFactorVector(0, n - 1, np.array([n - 1.0, 0.5 * (n - 1)]) + 0.3, noise))
    return g, v


def _keys(order):
    return [order.at(i) for i in range(order.size())]


def test_job_gives_the_in_process_metis_ordering_after_parent_work():
    g, v = _chain()
    job = O.start_metis_ordering(g, min_factors=0)
    e0 = g.error(v)     # the parent's own work while the child runs
    order, child_cpu = job.result()
    assert order is not None and child_cpu >= 0.0
    assert _keys(order) == _keys(gtsam.Ordering.MetisNonlinearFactorGraph(g))
    assert job.result()[0] is order          # collected once
    assert e0 == g.error(v)
    p = gtsam.LevenbergMarquardtParams()
    p.setOrdering(order)
    res = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
    assert g.error(res) < 1e-6 * e0


def test_small_graph_or_no_fork_gives_none_without_a_child(monkeypatch):
    g, _ = _chain(20)
    assert O.start_metis_ordering(g).result() == (None, 0.0)          # below min_factors
    monkeypatch.delattr(os, "fork")
    assert O.start_metis_ordering(g, min_factors=0).result() == (None, 0.0)


def test_cancel_kills_and_reaps_the_child(monkeypatch):
    g, _ = _chain()
    monkeypatch.setattr(gtsam.Ordering, "MetisNonlinearFactorGraph", staticmethod(lambda graph: time.sleep(30)))
    t0 = time.perf_counter()
    job = O.start_metis_ordering(g, min_factors=0)
    pid = job._pid
    job.cancel()
    assert time.perf_counter() - t0 < 10.0
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)           # already reaped: no zombie left
    assert job.result() == (None, 0.0)
    job.cancel()                              # idempotent


def test_guarded_ordering_still_times_out_through_the_job(monkeypatch):
    g, _ = _chain()
    monkeypatch.setattr(gtsam.Ordering, "MetisNonlinearFactorGraph", staticmethod(lambda graph: time.sleep(30)))
    order, _ = O.guarded_metis_ordering(g, min_factors=0, timeout_s=0.5)
    assert order is None
