"""Innovation-based fault detection and exclusion (paper section 4.3).

Before an epoch's GNSS factors enter the graph, each factor is linearised at the predicted state: its
whitened row ``a_i`` (Jacobian) and whitened innovation ``r_i`` (minus the whitened error, i.e. measured
minus predicted in sigma units). With the predicted covariance ``P`` of the involved variables, the
innovation covariance is ``C = A P A^T + I`` (whitened, so R = I). Then:

1. global test: ``r^T C^-1 r`` against the chi-square quantile ``1 - pfa_global`` with p degrees of freedom;
2. if it fails, local tests ``|r_i| / sqrt(C_ii)`` against the normal quantile ``1 - pfa_local / 2``; the
   largest one is rejected (even when no local test fails, as in the paper), and the global test re-run on
   the remaining measurements until it passes.

Carrier phases are included, so a large slip on a reference satellite shows up as a common failure.
"""

from __future__ import annotations

import functools

import gtsam
import numpy as np
import scipy.linalg
from scipy import sparse
from scipy.stats import chi2, norm


@functools.lru_cache(maxsize=4096)
def _chi2_quantile(q: float, dof: int) -> float:
    # scipy's ppf costs ~50 us a call (argument checking); the FDE asks for the same few values every epoch
    return float(chi2.ppf(q, dof))


@functools.lru_cache(maxsize=64)
def _norm_quantile(q: float) -> float:
    return float(norm.ppf(q))


# Below this size OpenBLAS factors on one thread: LAPACK's Cholesky is then 3-7x cheaper than building a GTSAM
# Gaussian noise model (57 rows: 27 against 94 us CPU; 100 rows: 48 against 387 us). From 128 rows on it went
# multi-threaded and took 4-15 ms CPU on the loaded 2-core machine (measured), so GTSAM's Eigen path stays there.
_LAPACK_MAX_ROWS = 120


def _sse(c: np.ndarray, r: np.ndarray) -> float:
    """r^T C^-1 r (Cholesky; raises RuntimeError when C is not positive definite).

    numpy's LAPACK goes through multi-threaded OpenBLAS, which on a loaded 2-core machine took 50-250 ms for
    a 128x128 system instead of 0.3 ms (measured); large systems use GTSAM's (Eigen, single-threaded)
    Cholesky instead.
    """
    if c.shape[0] <= _LAPACK_MAX_ROWS:
        try:
            low = scipy.linalg.cholesky(c, lower=True, check_finite=False)
        except np.linalg.LinAlgError as err:
            raise RuntimeError(str(err)) from None
        w = scipy.linalg.solve_triangular(low, r, lower=True, check_finite=False)
        sse = float(w @ w)
        if not np.isfinite(sse):
            raise RuntimeError("innovation covariance or innovations not finite")
        return sse
    model = gtsam.noiseModel.Gaussian.Covariance(c)
    w = np.asarray(model.whiten(r), float)
    return float(w @ w)


# multiply-adds of the larger of the two products below which OpenBLAS stayed on one thread (measured on the
# loaded machine: 90 rows x 60 columns 35 us CPU; 128 x 80 went multi-threaded, 1.2 ms against 0.8 ms sparse)
_DENSE_MAX_FLOPS = 500_000


def _innovation_cov(a: np.ndarray, p: np.ndarray) -> np.ndarray:
    """A P A^T + I, symmetrised.

    A is sparse (a row touches a pose and a few scalars): the product runs over the columns some row uses
    only. Dense on those columns when small enough for single-threaded BLAS (57 rows x 35 columns: 11 us
    against 134 us CPU through scipy.sparse, whose matrix construction dominated), sparse otherwise.
    """
    m = a.shape[0]
    cols = np.flatnonzero(np.any(a != 0.0, axis=0))
    k = cols.size
    if m * k * max(k, m) <= _DENSE_MAX_FLOPS:
        ac = a[:, cols]
        c_full = ac @ p[np.ix_(cols, cols)] @ ac.T + np.eye(m)
    else:
        sa = sparse.csr_matrix(a)
        ap = np.asarray(sa @ p)
        c_full = np.asarray(sa @ ap.T).T + np.eye(m)
    return 0.5 * (c_full + c_full.T)


def plain_gaussian(factor):
    """The factor with its robust kernel removed (the same factor when it has none).

    The innovation test needs the Gaussian whitened rows: GTSAM linearises a ``noiseModel.Robust`` factor with
    the kernel's re-weighting applied, so a 20-sigma code residual reaches the test as 5.2 (Huber, k 1.345) or
    1.34 (Cauchy): the test would see kernel-shrunk innovations and almost never fire (measured on the urban
    canyon: 0-2 rejections per 600-s run with Cauchy instead of 300-500). The kernel belongs to the accepted
    factors in the graph, not to the test that decides which ones are accepted.
    """
    model = factor.noiseModel()
    if isinstance(model, gtsam.noiseModel.Robust):
        return factor.cloneWithNewNoiseModel(model.noise())
    return factor


def innovation_test(a: np.ndarray, r: np.ndarray, p: np.ndarray, pfa_global: float = 0.2, pfa_local: float = 0.03,
                    min_keep: int = 0, max_reject: int | None = None) -> list[int]:
    """Global/local innovation tests with iterative exclusion of the largest local statistic.

    Args:
        a: (m, n) whitened Jacobian rows of the m measurements w.r.t. the n predicted state coordinates.
        r: (m,) whitened innovations.
        p: (n, n) predicted state covariance (in the same tangent coordinates as ``a``).
        pfa_global: false-alarm probability of the global chi-square test.
        pfa_local: false-alarm probability of each local (normal) test.
        min_keep: never reject below this many remaining measurements.
        max_reject: upper bound on rejections (default: no bound other than ``min_keep``).

    Returns:
        Indices (into the m rows) of the rejected measurements, in rejection order.
    """
    a = np.asarray(a, float)
    r = np.asarray(r, float)
    m = r.shape[0]
    if m == 0:
        return []
    c_full = _innovation_cov(a, np.asarray(p, float))
    keep = np.ones(m, bool)
    rejected: list[int] = []
    local_thr = _norm_quantile(1.0 - pfa_local / 2.0)
    limit = m if max_reject is None else max_reject
    while keep.sum() > max(min_keep, 0) and len(rejected) < limit:
        idx = np.flatnonzero(keep)
        c = c_full[np.ix_(idx, idx)]
        ri = r[idx]
        try:
            sse = _sse(c, ri)
        except RuntimeError:
            break
        if sse <= _chi2_quantile(1.0 - pfa_global, len(idx)):
            break
        w = np.abs(ri) / np.sqrt(np.diag(c))
        j = int(np.argmax(w))
        # the paper rejects the largest even when no local test fails; we do the same
        _ = w[j] > local_thr
        keep[idx[j]] = False
        rejected.append(int(idx[j]))
    return rejected
