"""LAMBDA speed: median wall time per call of ``fgo_nav.ambiguity.lambda_ils`` for n = 10, 20, 30.

Two kinds of float covariance:

* ``gnss``: DD ambiguities of n + 1 satellites spread over the sky (single frequency L1), the float
  covariance of a code+phase solution whose position sigma is ``pos_sigma_m`` (0.30 m: a single-epoch code
  solution, hard; 0.03 m: after some epochs, near the fixing point), phase sigma 3 mm undifferenced.
* ``random``: ``Q = 0.01 A A^T + 1e-3 I`` with A standard normal (strongly correlated, large search).

Also times :func:`fgo_nav.ambiguity.resolve` (full + partial validation) on the ``gnss`` cases, and the
RTKLIB C implementation through pyrtklib when installed (same inputs).

Run: ``cd /work/main && python3 benchmarks/bench_lambda.py``
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fgo_nav.ambiguity import ArParams, lambda_ils, resolve

LAM_L1_M = 299_792_458.0 / 1575.42e6


def gnss_cov(n: int, pos_sigma_m: float, rng) -> np.ndarray:
    az = rng.uniform(0, 2 * np.pi, n + 1)
    el = np.arcsin(rng.uniform(np.sin(np.deg2rad(15)), 1.0, n + 1))
    el[0] = np.deg2rad(80)
    los = np.c_[np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)]
    d = np.c_[-np.ones((n, 1)), np.eye(n)]          # DD operator, satellite 0 the reference
    sd_var = 2 * (0.003 / np.sin(el)) ** 2            # SD phase variance [m^2]
    c_phase = d @ np.diag(sd_var) @ d.T
    g = d @ los
    c_pos = np.eye(3) * pos_sigma_m ** 2
    return (c_phase + g @ c_pos @ g.T) / LAM_L1_M ** 2


def rtklib_call(a, q, m=2):
    import pyrtklib as p
    n = len(a)
    arr = p.Arr1Ddouble
    qa, fa, f, s = arr(n * n), arr(n), arr(n * m), arr(m)
    for i in range(n * n):
        qa[i] = q.flat[i]
    for i in range(n):
        fa[i] = a[i]
    t0 = time.perf_counter()
    getattr(p, "lambda")(n, m, fa, qa, f, s)
    return time.perf_counter() - t0


def median_ms(fn, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main() -> None:
    rng = np.random.default_rng(42)
    try:
        import pyrtklib  # noqa: F401
        have_rtk = True
    except ImportError:
        have_rtk = False
    print(f"{'case':<16}{'n':>4}{'lambda_ils ms':>15}{'resolve ms':>12}{'rtklib C ms':>13}")
    for case in ("gnss 0.30 m", "gnss 0.03 m", "random"):
        for n in (10, 20, 30):
            ts, tr, tc = [], [], []
            for trial in range(15):
                if case == "random":
                    a_mat = rng.normal(size=(n, n))
                    q = 0.01 * a_mat @ a_mat.T + 1e-3 * np.eye(n)
                else:
                    q = gnss_cov(n, float(case.split()[1]), rng)
                a = rng.integers(-1000, 1000, n) + rng.multivariate_normal(np.zeros(n), q)
                ts.append(median_ms(lambda a=a, q=q: lambda_ils(a, q), 3))
                if case != "random":
                    tr.append(median_ms(lambda a=a, q=q: resolve(a, q, ArParams()), 1))
                if have_rtk:
                    tc.append(1e3 * min(rtklib_call(a, q) for _ in range(3)))
            r = f"{statistics.median(tr):12.2f}" if tr else f"{'-':>12}"
            c = f"{statistics.median(tc):13.3f}" if tc else f"{'-':>13}"
            print(f"{case:<16}{n:>4}{statistics.median(ts):15.2f}{r}{c}")


if __name__ == "__main__":
    main()
