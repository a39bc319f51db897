"""Larger fuzz run of the readers and the config loader (issue 10): prints cases, outcomes and failures.

The CI suite (tests/test_fuzz_*.py) runs 10,000 cases per reader with fixed seeds; this runs more (default
100,000 per reader) with other seeds, so it explores inputs CI never saw. Every failure line carries the
seed and case number that replay it (``make_case`` with ``random.Random(seed)``, case k).

Usage::

    python3 benchmarks/bench_fuzz.py [--cases 100000] [--seed 1] [--readers obs,nav,imu,reference,config]

Exit status 1 when any case failed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import test_fuzz_config  # noqa: E402
import test_fuzz_imu_reference  # noqa: E402
import test_fuzz_rinex_nav  # noqa: E402
import test_fuzz_rinex_obs  # noqa: E402

RUNNERS = {
    "obs": test_fuzz_rinex_obs.run_obs_fuzz,
    "nav": test_fuzz_rinex_nav.run_nav_fuzz,
    "imu": test_fuzz_imu_reference.run_imu_fuzz,
    "reference": test_fuzz_imu_reference.run_reference_fuzz,
    "config": test_fuzz_config.run_config_fuzz,
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=100_000, help="cases per reader")
    ap.add_argument("--seed", type=int, default=1, help="seed of the case generator (CI uses 20261213)")
    ap.add_argument("--readers", default=",".join(RUNNERS), help="comma-separated subset of " + ",".join(RUNNERS))
    args = ap.parse_args(argv)
    # The readers' log messages are captured per case by fuzz_util.run_guarded (the obs test checks the count
    # of malformed epochs in them): do not disable logging here.
    n_fail = 0
    t_all = time.perf_counter()
    for name in args.readers.split(","):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            stats = RUNNERS[name](args.cases, args.seed, Path(d))
            dt = time.perf_counter() - t0
        print(f"{stats.summary()}; {dt:.1f} s ({dt / max(stats.n_cases, 1) * 1e3:.2f} ms/case)", flush=True)
        for f in stats.failures:
            print("  FAIL " + f)
        if stats.n_failures > len(stats.failures):
            print(f"  ... {stats.n_failures - len(stats.failures)} more failures")
        n_fail += stats.n_failures
    print(f"total {time.perf_counter() - t_all:.1f} s, {n_fail} failures")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
