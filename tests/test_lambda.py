"""LAMBDA integer estimation, validation and partial ambiguity resolution (fgo_nav.ambiguity)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import stats

from fgo_nav import ambiguity as am

# de Jonge & Tiberius (1996), "The LAMBDA method for integer ambiguity estimation: implementation aspects",
# 3-D example (also the LAMBDA toolbox demo): float (5.45, 3.10, 2.97) -> integer (5, 3, 4)
Q3 = np.array([[6.290, 5.978, 0.544], [5.978, 6.292, 2.340], [0.544, 2.340, 6.288]])
A3 = np.array([5.450, 3.100, 2.970])


def sq_norm(a, q, c) -> float:
    r = np.asarray(a, float) - np.asarray(c, float)
    return float(r @ np.linalg.solve(q, r))


def random_cov(rng, n: int, ill: bool) -> np.ndarray:
    a = rng.normal(size=(n, n))
    if ill:
        a = a @ np.diag(np.logspace(-2, 1, n)) @ rng.normal(size=(n, n))
    return a @ a.T + 1e-3 * np.eye(n)


def brute_force(a, q, m=2, extra=()):
    """All integer vectors in the box where the m best can lie: (a_i - z_i)^2 <= Q_ii * s_bound.

    ``s_bound`` is the m-th smallest norm over some integer vectors (rounding, its neighbours and
    ``extra``): any vector at least as good lies in the box, so the enumeration is exhaustive whatever
    ``extra`` holds.
    """
    a = np.asarray(a, float)
    n = len(a)
    base = np.floor(a + 0.5)
    trial = [base] + [base + s * np.eye(n)[i] for i in range(n) for s in (-1, 1)] + [np.asarray(e) for e in extra]
    uniq = {tuple(np.asarray(c, float)) for c in trial}
    bound = sorted(sq_norm(a, q, c) for c in uniq)[m - 1]
    rad = np.sqrt(np.diag(q) * bound)
    ranges = [range(math.ceil(a[i] - rad[i]), math.floor(a[i] + rad[i]) + 1) for i in range(n)]
    grid = np.array(list(itertools.product(*ranges)), float)
    r = a - grid
    norms = np.einsum("ij,jk,ik->i", r, np.linalg.inv(q), r)
    order = np.argsort(norms, kind="stable")[:m]
    return grid[order], norms[order]


# ------------------------------------------------------------------------------------------------
def test_ltdl_reconstructs_and_conditional_variances():
    rng = np.random.default_rng(3)
    q = random_cov(rng, 6, True)
    lmat, d = am.ltdl(q)
    assert np.allclose(np.triu(lmat, 1), 0.0) and np.allclose(np.diag(lmat), 1.0)
    assert np.allclose(lmat.T @ np.diag(d) @ lmat, q, rtol=1e-10, atol=1e-10)
    # d[0] is the variance of a_0 given a_1..a_{n-1}: 1 / (Q^-1)_00; d[n-1] is Q_{n-1,n-1}
    assert d[0] == pytest.approx(1.0 / np.linalg.inv(q)[0, 0], rel=1e-9)
    assert d[-1] == pytest.approx(q[-1, -1])
    with pytest.raises(ValueError):
        am.ltdl(np.array([[1.0, 2.0], [2.0, 1.0]]))


def test_decorrelation_is_unimodular_and_reduces():
    rng = np.random.default_rng(4)
    for n in (3, 8, 15):
        q = random_cov(rng, n, True)
        z, lmat, d = am.decorrelate(q)
        assert np.allclose(z, np.rint(z))
        assert abs(round(np.linalg.det(z))) == 1
        qz = z.T @ q @ z
        assert np.allclose(qz, lmat.T @ np.diag(d) @ lmat, rtol=1e-8, atol=1e-8 * np.abs(qz).max())
        # reduction: |L_ij| <= 1/2 below the diagonal, and the product of d is the determinant
        assert np.all(np.abs(np.tril(lmat, -1)) <= 0.5 + 1e-9)
        assert np.prod(d) == pytest.approx(np.linalg.det(q), rel=1e-6)
        # permutations order the conditional variances (d_j + L^2 d_{j+1} >= d_{j+1} for all j)
        assert np.all(d[:-1] + lmat[1:, :-1].diagonal() ** 2 * d[1:] + 1e-6 >= d[1:])


def test_diagonal_q_gives_rounding():
    rng = np.random.default_rng(5)
    sig2 = np.array([0.04, 0.5, 0.1, 2.0, 0.01])
    q = np.diag(sig2)
    a = rng.normal(size=5) * 50
    r = am.lambda_ils(a, q, 2)
    assert np.array_equal(r.best, np.floor(a + 0.5))
    frac = a - np.floor(a + 0.5)
    s1 = float(np.sum(frac ** 2 / sig2))
    # second best: flip the one component whose move to the other neighbour costs least
    extra = ((1 - 2 * np.abs(frac)) / sig2)
    i = int(np.argmin(extra))
    second = np.floor(a + 0.5)
    second[i] += 1 if frac[i] > 0 else -1
    assert r.sq_norms[0] == pytest.approx(s1, rel=1e-10)
    assert np.array_equal(r.candidates[1], second)
    assert r.sq_norms[1] == pytest.approx(s1 + extra[i], rel=1e-10)


def test_literature_3d_example():
    r = am.lambda_ils(A3, Q3, 3)
    assert np.array_equal(r.best, [5, 3, 4])
    # squared norms computed independently
    for c, s in zip(r.candidates, r.sq_norms):
        assert s == pytest.approx(sq_norm(A3, Q3, c), rel=1e-9)
    assert r.sq_norms[0] == pytest.approx(0.2183, abs=1e-4)
    assert np.all(np.diff(r.sq_norms) >= 0)


def test_hand_checkable_2d():
    q = Q3[:2, :2]
    a = A3[:2]
    r = am.lambda_ils(a, q, 2)
    # by hand: Q^-1 = [[q22, -q12], [-q12, q11]] / det; the strong correlation favours (5, 3) then (6, 4)
    det = q[0, 0] * q[1, 1] - q[0, 1] ** 2
    qi = np.array([[q[1, 1], -q[0, 1]], [-q[0, 1], q[0, 0]]]) / det
    cands = {c: float((a - c) @ qi @ (a - c)) for c in itertools.product(range(2, 9), range(7))}
    ranked = sorted(cands, key=cands.get)
    assert tuple(r.candidates[0]) == ranked[0] == (5, 3)
    assert tuple(r.candidates[1]) == ranked[1] == (6, 4)
    assert r.sq_norms[0] == pytest.approx(cands[(5, 3)], rel=1e-10)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_against_brute_force(n):
    rng = np.random.default_rng(10 + n)
    n_ill = 0
    for trial in range(8):
        while True:
            q = random_cov(rng, n, trial % 2 == 1)
            q *= (0.05 if trial < 4 else 0.5) / np.max(np.diag(q))
            a = rng.normal(size=n) * 20
            r = am.lambda_ils(a, q, 2)
            # keep the enumeration box small enough for a unit test
            if np.prod(2 * np.sqrt(np.diag(q) * r.sq_norms[1]) + 1) < 2e5:
                break
        n_ill += np.linalg.cond(q) > 1e3
        cb, sb = brute_force(a, q, 2, extra=r.candidates)
        assert len(sb) == 2
        assert np.allclose(r.sq_norms, sb, rtol=1e-8)
        assert np.array_equal(r.candidates[0], cb[0])
        if n > 1 or not np.isclose(sb[0], sb[1]):
            assert np.array_equal(r.candidates[1], cb[1])
    assert n == 1 or n_ill >= 1


def test_against_rtklib_lambda():
    p = pytest.importorskip("pyrtklib")
    fn = getattr(p, "lambda", None)
    if fn is None:
        pytest.skip("pyrtklib does not expose lambda")
    arr = p.Arr1Ddouble
    rng = np.random.default_rng(20)
    for trial in range(60):
        n = int(rng.integers(2, 21))
        q = random_cov(rng, n, trial % 2 == 1)
        a = rng.normal(size=n) * 10
        qa, fa, f, s = arr(n * n), arr(n), arr(2 * n), arr(2)
        for i in range(n * n):
            qa[i] = q.flat[i]
        for i in range(n):
            fa[i] = a[i]
        info = fn(n, 2, fa, qa, f, s)
        assert info == 0
        f_rtk = np.array([f[i] for i in range(2 * n)]).reshape(2, n)
        s_rtk = np.array([s[0], s[1]])
        r = am.lambda_ils(a, q, 2)
        assert np.allclose(r.sq_norms, s_rtk, rtol=1e-6)
        # RTKLIB returns Z^-T z unrounded (integers to ~1e-12)
        assert np.allclose(f_rtk, np.rint(f_rtk), atol=1e-6)
        assert np.array_equal(r.candidates, np.rint(f_rtk))


# ------------------------------------------------------------------------------------------------
def test_bootstrap_success_rate_formula_and_bound():
    d = np.array([0.01, 0.04, 0.09])
    expect = np.prod([2 * stats.norm.cdf(1 / (2 * math.sqrt(v))) - 1 for v in d])
    assert am.bootstrap_success_rate(d) == pytest.approx(expect, rel=1e-12)
    assert am.bootstrap_success_rate([]) == 1.0
    # the bootstrapped rate is a lower bound of the ILS success rate (Teunissen 1999): Monte Carlo
    rng = np.random.default_rng(7)
    q = random_cov(rng, 4, False) * 0.2
    _, _, dz = am.decorrelate(q)
    pb = am.bootstrap_success_rate(dz)
    assert 0.2 < pb < 0.98
    truth = np.array([3.0, -7.0, 12.0, 0.0])
    lq = np.linalg.cholesky(q)
    n_mc = 600
    ok = sum(np.array_equal(am.lambda_ils(truth + lq @ rng.normal(size=4), q).best, truth) for _ in range(n_mc))
    p_ils = ok / n_mc
    assert p_ils >= pb - 3 * math.sqrt(pb * (1 - pb) / n_mc)


def test_ratio_threshold_rule():
    # F(0.95; n, n) quantiles (statistical tables): n=10: 2.98, n=20: 2.12, n=30: 1.84
    assert am.ratio_threshold(10) == pytest.approx(2.978, abs=2e-3)
    assert am.ratio_threshold(20) == pytest.approx(2.124, abs=2e-3)
    assert am.ratio_threshold(30) == pytest.approx(1.841, abs=2e-3)
    assert am.ratio_threshold(4) == 3.0          # capped at the nominal
    assert am.ratio_threshold(200) == 1.5        # floor
    assert am.ratio_threshold(30, "constant") == 3.0
    ts = [am.ratio_threshold(n) for n in range(1, 60)]
    assert all(b <= a for a, b in itertools.pairwise(ts))
    with pytest.raises(ValueError):
        am.ratio_threshold(5, "bogus")


def test_fixed_cost_consistent():
    ok, inc, bound = am.fixed_cost_consistent(100.0, 110.0, 8, 1e-3)
    assert ok and inc == pytest.approx(10.0) and bound == pytest.approx(stats.chi2.ppf(0.999, 8))
    ok, inc, bound = am.fixed_cost_consistent(100.0, 140.0, 8, 1e-3)
    assert not ok


# ------------------------------------------------------------------------------------------------
def _gnss_like(rng, n: int, pos_sigma_m: float, truth):
    az = rng.uniform(0, 2 * np.pi, n + 1)
    el = np.arcsin(rng.uniform(np.sin(np.deg2rad(15)), 1.0, n + 1))
    los = np.c_[np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)]
    dmat = np.c_[-np.ones((n, 1)), np.eye(n)]
    lam = 0.1903
    g = dmat @ los
    q = (dmat @ np.diag(2 * (0.003 / np.sin(el)) ** 2) @ dmat.T + g @ g.T * pos_sigma_m ** 2) / lam ** 2
    a = truth + np.linalg.cholesky(q) @ rng.normal(size=n)
    return a, q


def test_resolve_full_fix_of_well_determined_set():
    rng = np.random.default_rng(11)
    truth = rng.integers(-500, 500, 9).astype(float)
    a, q = _gnss_like(rng, 9, 0.01, truth)
    res = am.resolve(a, q, am.ArParams())
    assert res.accepted and res.n_fixed == 9
    assert np.array_equal(res.a_fixed, truth)
    assert res.success_rate >= 0.999 and res.ratio >= res.threshold


def test_resolve_partial_drops_the_poor_ambiguity():
    rng = np.random.default_rng(12)
    n = 8
    truth = rng.integers(-500, 500, n).astype(float)
    q = np.diag(np.full(n, 0.003))
    q[5, 5] = 0.6                                   # one ambiguity barely determined
    a = truth + np.sqrt(np.diag(q)) * rng.normal(size=n)
    a[5] = truth[5] + 0.45
    full = am.resolve(a, q, am.ArParams(partial=False))
    assert not full.accepted
    res = am.resolve(a, q, am.ArParams())
    assert res.accepted and res.n_fixed == n - 1
    assert not res.fixed_mask[5] and np.isnan(res.a_fixed[5])
    assert np.array_equal(res.a_fixed[res.fixed_mask], truth[res.fixed_mask])
    assert res.n_tried == 2


def test_resolve_priority_drops_flagged_first():
    rng = np.random.default_rng(13)
    n = 7
    truth = rng.integers(-50, 50, n).astype(float)
    q = np.diag(np.full(n, 0.003))
    q[1, 1] = 0.5                                   # largest variance ...
    q[4, 4] = 0.3                                   # ... but the flagged one (recent slip) goes first
    a = truth.copy()
    a[1] += 0.05
    a[4] += 0.48
    prio = np.zeros(n)
    prio[4] = 2.0
    res = am.resolve(a, q, am.ArParams(), drop_priority=prio)
    assert res.accepted
    assert not res.fixed_mask[4]
    assert np.array_equal(res.a_fixed[res.fixed_mask], truth[res.fixed_mask])


def test_resolve_rejects_half_cycle_bias_and_weak_sets():
    rng = np.random.default_rng(14)
    n = 6
    truth = rng.integers(-50, 50, n).astype(float)
    q = np.diag(np.full(n, 0.002))
    a = truth + 0.01 * rng.normal(size=n)
    a[2] += 0.5                                      # a precise float half a cycle off: ambiguous
    res = am.resolve(a, q, am.ArParams(partial=False))
    assert not res.accepted and "ratio" in res.reason
    # with partial resolution the ambiguous one is never fixed to a wrong integer
    res = am.resolve(a, q, am.ArParams())
    if res.accepted:
        assert not res.fixed_mask[2]
        assert np.array_equal(res.a_fixed[res.fixed_mask], truth[res.fixed_mask])
    # a weak float (sigma 0.5 cycles everywhere) is never fixed
    q = np.eye(n) * 0.25
    res = am.resolve(truth + 0.5 * rng.normal(size=n), q, am.ArParams())
    assert not res.accepted and res.n_fixed == 0 and "success rate" in res.reason
    # fewer than min_fix: nothing tried
    res = am.resolve(truth[:3], np.eye(3) * 1e-4, am.ArParams(min_fix=4))
    assert not res.accepted and res.n_tried == 0


def test_resolve_cost_bound_rejects_inconsistent_float():
    # every ambiguity 0.3 cycles off with sigma 0.05: rounding is unambiguous (ratio large) but the
    # float is 6 sigma from every integer in each component: the cost increase test rejects it
    n = 6
    q = np.eye(n) * 0.05 ** 2
    a = np.arange(n, dtype=float) + 0.3
    res = am.resolve(a, q, am.ArParams(partial=False, ratio_nominal=1.2, ratio_min=1.2))
    assert not res.accepted and "cost" in res.reason
