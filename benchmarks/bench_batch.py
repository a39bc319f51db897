"""Batch processing (issue 8): 4 simulated campaigns with 1 worker, with 2 worker processes, and on a local Dask
cluster of 2 worker processes; target: 2 workers < 65 % of the time of one, and the Dask path gives identical
solutions.

    python3 benchmarks/bench_batch.py [--duration 600] [--mode dgnss] [--solver wls]

Wall times are of the whole batch (reading, pairing, estimation, writing; plots off). The machine has 2 cores:
run it on a quiet machine, other processes inflate the parallel times.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fgo_nav.batch import run_batch  # noqa: E402
from fgo_nav.sim.campaign import simulate_campaign  # noqa: E402


def _solutions(out: Path, names) -> dict:
    return {n: np.genfromtxt(out / n / "solution.csv", delimiter=",", skip_header=1) for n in names}


def _burn(n: int) -> float:
    t = time.perf_counter()
    s = 0
    for i in range(n):
        s += i * i
    return time.perf_counter() - t


def control_parallelism(n: int = 10_000_000) -> float:
    """Wall time of two pure-Python CPU burns in 2 processes over the time of the same two in one process: about
    0.5 on a quiet 2-core machine, near 1 when other work saturates it (then no batch can be 2x faster)."""
    import multiprocessing as mp

    t0 = time.perf_counter()
    _burn(n)
    _burn(n)
    serial = time.perf_counter() - t0
    with mp.get_context("spawn").Pool(2) as pool:
        pool.map(_burn, [1000, 1000])  # start-up outside the timing
        t0 = time.perf_counter()
        pool.map(_burn, [n, n])
        par = time.perf_counter() - t0
    return par / serial


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=600.0, help="length of each campaign [s]")
    ap.add_argument("--mode", default="dgnss")
    ap.add_argument("--solver", default="wls")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each configuration (the best is kept)")
    args = ap.parse_args()
    print(f"control: 2 CPU burns in 2 processes / in 1 process = {control_parallelism():.2f} "
          f"(0.5 = two free cores; near 1 = the machine is busy and the target cannot be met)")
    with tempfile.TemporaryDirectory() as td:
        root = Path(td)
        cfgs = []
        t0 = time.perf_counter()
        for k, scen in enumerate(("open-sky", "suburban", "urban-canyon", "suburban")):
            files = simulate_campaign(root / f"sim{k}", scen, seed=20 + k, duration_s=args.duration)
            text = Path(files.config).read_text().replace("plots = true", "plots = false")
            p = root / f"sim{k}" / f"campaign{k}.toml"
            p.write_text(text)
            cfgs.append(p)
        print(f"simulated 4 campaigns of {args.duration:.0f} s in {time.perf_counter() - t0:.1f} s; "
              f"running {args.mode}:{args.solver}")
        names = [c.stem for c in cfgs]
        times = {}
        for label, kw in (("1 worker", {"workers": 1}), ("2 workers", {"workers": 2})):
            best = np.inf
            for r in range(args.repeat):
                res = run_batch(cfgs, root / f"out_{label[0]}_{r}", mode=args.mode, solver=args.solver, **kw)
                assert res.n_failed == 0, [o.message for o in res.outcomes]
                best = min(best, res.wall_s)
            times[label] = best
            print(f"{label:10s}: {best:6.2f} s ({res.backend})")
        ratio = times["2 workers"] / times["1 worker"]
        print(f"2 workers / 1 worker = {ratio:.2f} (target < 0.65): {'met' if ratio < 0.65 else 'NOT met'}")
        try:
            import distributed
        except ImportError:
            print("dask distributed not installed: Dask path skipped (pip install \"dask[distributed]\")")
            return
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                      silence_logs=40) as cluster:
            t0 = time.perf_counter()
            res = run_batch(cfgs, root / "out_dask", mode=args.mode, solver=args.solver,
                            scheduler=cluster.scheduler_address)
            print(f"Dask (LocalCluster, 2 processes): {time.perf_counter() - t0:6.2f} s, {res.n_failed} failed")
        a = _solutions(root / "out_1_0", names)
        b = _solutions(root / "out_dask", names)
        same = all(a[n].shape == b[n].shape and np.array_equal(a[n], b[n], equal_nan=True) for n in names)
        print(f"Dask solutions identical to the single-worker ones: {same}")


if __name__ == "__main__":
    main()
