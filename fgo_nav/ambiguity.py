"""Integer ambiguity resolution: LAMBDA, validation and partial ambiguity resolution.

Integer estimation follows the LAMBDA method (Teunissen 1995; de Jonge & Tiberius 1996) with the modified
search of Chang, Yang & Zhou (2005, "MLAMBDA"), i.e. the algorithm of RTKLIB's ``lambda.c``:

* :func:`ltdl` factorises ``Q = L^T diag(d) L`` (``L`` unit lower triangular),
* :func:`decorrelate` applies integer Gauss transformations and permutations until ``Qz = Z^T Q Z`` is
  reduced (``z = Z^T a``, ``Z`` unimodular),
* :func:`ils_search` enumerates integers inside a shrinking ellipsoid and keeps the ``m`` best,
* :func:`lambda_ils` chains the three and maps the candidates back (``a = Z^-T z``).

Validation
----------
* **Ratio test** ``R = s2 / s1`` (second-best over best squared norm ``(a - c)^T Q^-1 (a - c)``). The
  threshold adapts to the number of ambiguities ``n`` (:func:`ratio_threshold`). Rule ``"f-test"`` (the
  default): ``mu(n) = clip(F^-1_{1-alpha}(n, n), ratio_min, ratio_nominal)`` with the F quantile of Euler &
  Schaffrin (1991). For ``n <= 9`` (alpha 0.05) the quantile exceeds 3, so the classic constant 3 of RTKLIB
  applies; above, the threshold falls (n = 10: 2.98, 20: 2.12, 30: 1.84), as the fixed-failure-rate
  tables of Verhagen & Teunissen (2013) do, because with many ambiguities both squared norms grow and a
  constant ratio rejects well-determined large sets. Rule ``"constant"``: ``mu = ratio_nominal``.
* **Success rate** of integer bootstrapping from the decorrelated conditional variances ``d_i``
  (Teunissen 1998), a sharp lower bound of the ILS success rate:
  ``P = prod_i (2 Phi(1 / (2 sqrt(d_i))) - 1)`` (:func:`bootstrap_success_rate`).
* **Cost bound**: fixing a linear(ised) float solution to ``c`` raises its chi-square cost by exactly
  ``s1``; a correct fix has ``s1 ~ chi2(n)`` (the float error), so ``s1 > chi2^-1_{1-alpha}(n)`` means the
  float solution is inconsistent with any nearby integer vector (a bias, an undetected slip).
  :func:`fixed_cost_consistent` applies the same bound to the actual (nonlinear) cost change of a graph.
* **Partial ambiguity resolution** (:func:`resolve`): when the full set fails, ambiguities are removed one at
  a time, flagged ones first (recently slipped or low elevation, by ``drop_priority``), then the one with
  the largest conditional variance given the others still in the set, until all tests pass with at least
  ``min_fix`` ambiguities, or the set becomes too small (no fix).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

RATIO_RULES = ("f-test", "constant")


# ------------------------------------------------------------------------------------------------
# LAMBDA
def ltdl(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LtDL factorisation ``Q = L^T diag(d) L`` with ``L`` unit lower triangular.

    ``d[i]`` is the variance of element ``i`` conditioned on elements ``i+1 .. n-1``.

    Args:
        q: (n, n) symmetric positive-definite matrix.

    Returns:
        ``(L, d)``.

    Raises:
        ValueError: ``q`` is not positive definite.
    """
    a = np.array(q, dtype=float, copy=True)
    n = a.shape[0]
    if a.shape != (n, n):
        raise ValueError(f"Q must be square, got shape {a.shape}")
    lmat = np.zeros((n, n))
    d = np.zeros(n)
    for i in range(n - 1, -1, -1):
        d[i] = a[i, i]
        if not d[i] > 0.0:
            raise ValueError(f"Q is not positive definite (conditional variance {d[i]:.3g} at index {i})")
        row = a[i, :i + 1] / math.sqrt(d[i])
        a[:i, :i] -= np.outer(row[:i], row[:i])
        lmat[i, :i + 1] = row / row[i]
    return lmat, d


def _round(x: float) -> float:
    return math.floor(x + 0.5)


def decorrelate(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LAMBDA reduction: integer Gauss transformations and permutations.

    Args:
        q: (n, n) float ambiguity covariance [cycle^2].

    Returns:
        ``(Z, L, d)`` with ``Z`` unimodular (integer, det +-1), ``Z^T Q Z = L^T diag(d) L``; the transformed
        ambiguities are ``z = Z^T a``.
    """
    lmat, d = ltdl(q)
    n = len(d)
    z = np.eye(n)
    j = n - 2
    k = n - 2
    while j >= 0:
        if j <= k:
            for i in range(j + 1, n):
                mu = _round(lmat[i, j])
                if mu != 0.0:
                    lmat[i:, j] -= mu * lmat[i:, i]
                    z[:, j] -= mu * z[:, i]
        delta = d[j] + lmat[j + 1, j] ** 2 * d[j + 1]
        # RTKLIB's tolerance: permute only on a clear decrease (avoids cycling on round-off)
        if delta + 1e-6 < d[j + 1]:
            eta = d[j] / delta
            lam = d[j + 1] * lmat[j + 1, j] / delta
            d[j] = eta * d[j + 1]
            d[j + 1] = delta
            a0 = lmat[j, :j].copy()
            a1 = lmat[j + 1, :j].copy()
            lmat[j, :j] = -lmat[j + 1, j] * a0 + a1
            lmat[j + 1, :j] = eta * a0 + lam * a1
            lmat[j + 1, j] = lam
            tmp = lmat[j + 2:, j].copy()
            lmat[j + 2:, j] = lmat[j + 2:, j + 1]
            lmat[j + 2:, j + 1] = tmp
            tmp = z[:, j].copy()
            z[:, j] = z[:, j + 1]
            z[:, j + 1] = tmp
            k = j
            j = n - 2
        else:
            j -= 1
    return z, lmat, d


def ils_search(lmat: np.ndarray, d: np.ndarray, z_float: np.ndarray, m: int = 2,
               max_iter: int = 1_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Integer least-squares search (MLAMBDA search-and-shrink) in the decorrelated space.

    Minimises ``(z_float - z)^T Qz^-1 (z_float - z)`` over integers with ``Qz = L^T diag(d) L``.

    Args:
        lmat, d: factors of ``Qz`` (:func:`decorrelate`).
        z_float: (n,) float decorrelated ambiguities.
        m: number of candidates kept.
        max_iter: bound on search steps.

    Returns:
        ``(candidates (m, n), sq_norms (m,))`` sorted by squared norm (best first).

    Raises:
        RuntimeError: the search did not finish within ``max_iter`` steps.
    """
    n = len(d)
    zs = [float(x) for x in np.asarray(z_float, float)]
    dl = [float(x) for x in d]
    # zb[k] = zs[k] + sum_{i>k} L[i, k] (z[i] - zb[i]): one dot product per descent with the column
    # below the diagonal (contiguous copies) instead of RTKLIB's O(k) update of the S matrix
    lcols = [np.ascontiguousarray(lmat[k + 1:, k]) for k in range(n)]
    dz = np.zeros(n)
    dist = [0.0] * n
    zb = [0.0] * n
    zi = [0.0] * n
    step = [0.0] * n
    cands = np.zeros((m, n))
    norms = np.full(m, np.inf)
    nn = 0
    imax = 0
    maxdist = math.inf
    floor = math.floor
    k = n - 1
    zb[k] = zs[k]
    zi[k] = floor(zb[k] + 0.5)
    y = zb[k] - zi[k]
    step[k] = -1.0 if y <= 0 else 1.0
    for _ in range(max_iter):
        newdist = dist[k] + y * y / dl[k]
        if newdist < maxdist:
            if k != 0:
                dz[k] = -y
                k -= 1
                dist[k] = newdist
                zb[k] = zs[k] + float(lcols[k] @ dz[k + 1:])
                zi[k] = floor(zb[k] + 0.5)
                y = zb[k] - zi[k]
                step[k] = -1.0 if y <= 0 else 1.0
            else:
                if nn < m:
                    if nn == 0 or newdist > norms[imax]:
                        imax = nn
                    cands[nn] = zi
                    norms[nn] = newdist
                    nn += 1
                    if nn == m:
                        maxdist = norms[imax]
                else:
                    if newdist < norms[imax]:
                        cands[imax] = zi
                        norms[imax] = newdist
                        imax = int(np.argmax(norms))
                    maxdist = norms[imax]
                zi[0] += step[0]
                y = zb[0] - zi[0]
                step[0] = -step[0] - (-1.0 if step[0] <= 0 else 1.0)
        else:
            if k == n - 1:
                break
            k += 1
            zi[k] += step[k]
            y = zb[k] - zi[k]
            step[k] = -step[k] - (-1.0 if step[k] <= 0 else 1.0)
    else:
        raise RuntimeError(f"integer search did not finish within {max_iter} steps")
    order = np.argsort(norms, kind="stable")
    return cands[order], norms[order]


@dataclass
class IlsResult:
    """Integer least-squares solution.

    Attributes:
        candidates: (m, n) integer vectors, best first [cycles].
        sq_norms: (m,) squared norms ``(a - c)^T Q^-1 (a - c)``.
        z_mat: (n, n) Z transformation (``z = Z^T a``).
        cond_var: (n,) conditional variances ``d`` of the decorrelated ambiguities [cycle^2].
    """

    candidates: np.ndarray
    sq_norms: np.ndarray
    z_mat: np.ndarray
    cond_var: np.ndarray

    @property
    def best(self) -> np.ndarray:
        return self.candidates[0]

    @property
    def ratio(self) -> float:
        """Second-best over best squared norm (inf when the best is exact, nan with one candidate)."""
        if len(self.sq_norms) < 2:
            return math.nan
        s1, s2 = float(self.sq_norms[0]), float(self.sq_norms[1])
        return math.inf if s1 <= 0.0 else s2 / s1


def lambda_ils(a_float, q, m: int = 2) -> IlsResult:
    """LAMBDA: best ``m`` integer candidates of a float ambiguity vector.

    Args:
        a_float: (n,) float ambiguities [cycles].
        q: (n, n) their covariance [cycle^2].
        m: number of candidates (2 for the ratio test).

    Returns:
        :class:`IlsResult`.
    """
    a = np.asarray(a_float, float)
    q = np.asarray(q, float)
    n = len(a)
    if n == 0:
        raise ValueError("no ambiguities")
    if q.shape != (n, n):
        raise ValueError(f"Q has shape {q.shape}, expected ({n}, {n})")
    # solve on the fractional part: Z^T a of large ambiguities would lose digits for nothing
    a_int = np.floor(a + 0.5)
    zmat, lmat, d = decorrelate(0.5 * (q + q.T))
    return _search_back(a - a_int, a_int, zmat, lmat, d, m)


def _search_back(frac, a_int, zmat, lmat, d, m) -> IlsResult:
    cz, norms = ils_search(lmat, d, zmat.T @ frac, m)
    # a = Z^-T z; Z is unimodular so the result is integer up to round-off
    cands = np.rint(np.linalg.solve(zmat.T, cz.T).T) + a_int
    return IlsResult(cands, norms, zmat, d)


# ------------------------------------------------------------------------------------------------
# Validation
def bootstrap_success_rate(cond_var) -> float:
    """Integer bootstrapping success rate ``prod(2 Phi(1 / (2 sqrt(d_i))) - 1)``.

    Args:
        cond_var: conditional variances of the (decorrelated) ambiguities [cycle^2].
    """
    d = np.asarray(cond_var, float)
    if len(d) == 0:
        return 1.0
    p = 2.0 * stats.norm.cdf(0.5 / np.sqrt(np.maximum(d, 1e-300))) - 1.0
    return float(np.prod(p))


def ratio_threshold(n: int, rule: str = "f-test", nominal: float = 3.0, alpha: float = 0.05,
                    minimum: float = 1.5) -> float:
    """Ratio-test threshold for ``n`` ambiguities (module docstring).

    Args:
        n: number of ambiguities tested.
        rule: ``"f-test"`` (``clip(F^-1_{1-alpha}(n, n), minimum, nominal)``) or ``"constant"`` (``nominal``).
        nominal: the constant threshold, and the cap of the adaptive one.
        alpha: significance of the F quantile.
        minimum: floor of the adaptive threshold.
    """
    if rule == "constant":
        return float(nominal)
    if rule != "f-test":
        raise ValueError(f"ratio rule must be one of {RATIO_RULES}, got {rule!r}")
    if n < 1:
        return float(nominal)
    f = float(stats.f.ppf(1.0 - alpha, n, n))
    return float(min(max(f, minimum), nominal))


def fixed_cost_consistent(chi2_float: float, chi2_fixed: float, n_fixed: int, alpha: float = 1e-3):
    """Residual consistency of a fixed solution: the cost increase against a chi-square bound.

    Args:
        chi2_float: sum of squared whitened residuals of the float solution (a GTSAM graph's
            ``2 * graph.error(values)``).
        chi2_fixed: the same after adding the integer constraints and re-solving.
        n_fixed: number of ambiguities fixed (degrees of freedom of the increase).
        alpha: probability of rejecting a correct fix.

    Returns:
        ``(ok, increase, bound)``.
    """
    increase = float(chi2_fixed - chi2_float)
    bound = float(stats.chi2.ppf(1.0 - alpha, max(int(n_fixed), 1)))
    return increase <= bound, increase, bound


@dataclass(frozen=True)
class ArParams:
    """Acceptance rules of :func:`resolve`.

    Attributes:
        ratio_nominal: constant ratio threshold / cap of the adaptive one (``AmbiguityConfig.ratio_threshold``).
        ratio_rule: ``"f-test"`` or ``"constant"`` (:func:`ratio_threshold`).
        ratio_alpha, ratio_min: parameters of the adaptive threshold.
        min_success_rate: bootstrapped success rate required (``AmbiguityConfig.min_success_rate``).
        min_fix: fewest ambiguities in an accepted (partial) set (``AmbiguityConfig.min_fix_sats``).
        cost_alpha: significance of the cost bound ``s1 <= chi2^-1_{1-alpha}(n)``.
        partial: try subsets when the full set fails.
    """

    ratio_nominal: float = 3.0
    ratio_rule: str = "f-test"
    ratio_alpha: float = 0.05
    ratio_min: float = 1.5
    min_success_rate: float = 0.999
    min_fix: int = 4
    cost_alpha: float = 1e-3
    partial: bool = True

    @classmethod
    def from_config(cls, cfg, **overrides) -> ArParams:
        """From a :class:`fgo_nav.config.AmbiguityConfig`."""
        kw = {"ratio_nominal": cfg.ratio_threshold, "min_success_rate": cfg.min_success_rate,
              "min_fix": cfg.min_fix_sats}
        kw.update(overrides)
        return cls(**kw)


@dataclass
class ArResult:
    """Outcome of :func:`resolve`.

    Attributes:
        accepted: a set passed all tests.
        fixed_mask: (n,) which ambiguities were fixed.
        a_fixed: (n,) integer values where fixed, NaN elsewhere [cycles].
        ratio, threshold: ratio statistic and its threshold of the last set tested.
        success_rate: bootstrapped success rate of the last set tested.
        s1, s2: best and second-best squared norms of the last set tested.
        n_fixed: number of ambiguities fixed.
        n_tried: number of sets tested.
        reason: why the last set tested failed ("" when accepted).
    """

    accepted: bool
    fixed_mask: np.ndarray
    a_fixed: np.ndarray
    ratio: float = math.nan
    threshold: float = math.nan
    success_rate: float = math.nan
    s1: float = math.nan
    s2: float = math.nan
    n_fixed: int = 0
    n_tried: int = 0
    reason: str = ""


def validate_set(a_float, q, params: ArParams) -> tuple[bool, IlsResult | None, dict]:
    """LAMBDA and the three tests on one set. Returns ``(passed, ils, figures)``.

    The success rate only needs the decorrelation, so the (costlier) search runs only when it passes;
    ``ils`` is None then.
    """
    a = np.asarray(a_float, float)
    n = len(a)
    a_int = np.floor(a + 0.5)
    zmat, lmat, d = decorrelate(0.5 * (q + q.T))
    ps = bootstrap_success_rate(d)
    thr = ratio_threshold(n, params.ratio_rule, params.ratio_nominal, params.ratio_alpha, params.ratio_min)
    fig = {"success_rate": ps, "threshold": thr, "ratio": math.nan, "s1": math.nan, "s2": math.nan, "reason": ""}
    if ps < params.min_success_rate:
        fig["reason"] = f"success rate {ps:.6f} < {params.min_success_rate}"
        return False, None, fig
    ils = _search_back(a - a_int, a_int, zmat, lmat, d, 2)
    ratio = ils.ratio
    s1 = float(ils.sq_norms[0])
    cost_bound = float(stats.chi2.ppf(1.0 - params.cost_alpha, n))
    fig.update(ratio=ratio, s1=s1, s2=float(ils.sq_norms[1]))
    if not ratio >= thr:
        fig["reason"] = f"ratio {ratio:.3f} < {thr:.3f}"
    elif s1 > cost_bound:
        fig["reason"] = f"cost increase {s1:.2f} > chi2 bound {cost_bound:.2f}"
    return fig["reason"] == "", ils, fig


def resolve(a_float, q, params: ArParams | None = None, drop_priority=None) -> ArResult:
    """Full, then partial, integer ambiguity resolution with validation (module docstring).

    Args:
        a_float: (n,) float ambiguities [cycles] (double differences).
        q: (n, n) covariance [cycle^2].
        params: :class:`ArParams`.
        drop_priority: (n,) non-negative numbers; ambiguities with a higher priority are removed first
            (e.g. 2 recently slipped, 1 low elevation, 0 otherwise); ties (and zeros) by largest conditional
            variance.

    Returns:
        :class:`ArResult`.
    """
    p = params or ArParams()
    a = np.asarray(a_float, float)
    q = np.asarray(q, float)
    n = len(a)
    prio = np.zeros(n) if drop_priority is None else np.asarray(drop_priority, float)
    keep = list(range(n))
    res = ArResult(False, np.zeros(n, bool), np.full(n, np.nan), reason="no ambiguities")
    n_tried = 0
    while len(keep) >= max(p.min_fix, 1):
        idx = np.array(keep)
        qs = q[np.ix_(idx, idx)]
        try:
            ok, ils, fig = validate_set(a[idx], qs, p)
        except (ValueError, np.linalg.LinAlgError) as err:
            ok, ils, fig = False, None, {"reason": f"bad covariance: {err}"}
        n_tried += 1
        res = ArResult(ok, np.zeros(n, bool), np.full(n, np.nan), fig.get("ratio", math.nan),
                       fig.get("threshold", math.nan), fig.get("success_rate", math.nan), fig.get("s1", math.nan),
                       fig.get("s2", math.nan), 0, n_tried, fig["reason"])
        if ok:
            res.fixed_mask[idx] = True
            res.a_fixed[idx] = ils.best
            res.n_fixed = len(idx)
            return res
        if not p.partial or len(keep) <= 1:
            break
        # next to drop: highest priority, then largest conditional variance given the rest of the set
        try:
            cond = 1.0 / np.diag(np.linalg.inv(qs))
        except np.linalg.LinAlgError:
            cond = np.diag(qs)
        order = sorted(range(len(idx)), key=lambda k: (-prio[idx[k]], -cond[k]))
        keep.remove(int(idx[order[0]]))
    res.n_tried = n_tried
    return res
