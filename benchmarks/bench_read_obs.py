"""Benchmark: read the UCR rover and base RINEX observation files (fgo_nav.io.rinex_obs).

Each repetition runs in a fresh Python process (nothing cached, imports not counted) and times
``read_rinex_obs`` alone; the median of 5 repetitions per file is printed, with the epochs and
satellite records read. Usage::

    python3 benchmarks/bench_read_obs.py [--repeat 5] [--data /work/shared/data/ucr_riverside_rtk]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("FGO_NAV_SHARED_DATA", REPO.parent / "shared" / "data")) / "ucr_riverside_rtk"

_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from fgo_nav.io.rinex_obs import read_rinex_obs
t1 = time.perf_counter()
obs = read_rinex_obs(sys.argv[1])
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "read_s": t2 - t1, "epochs": len(obs.epochs),
                  "sat_records": sum(len(e.sats) for e in obs.epochs),
                  "sats": len({s for e in obs.epochs for s in e.sats}), "warnings": len(obs.warnings)}))
"""


def run_once(path: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", _CHILD, str(path)], capture_output=True, text=True, env=env,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    args = ap.parse_args()
    total = 0.0
    for name in ("COM3_200712.obs.gz", "rbst0711base.obs.gz"):
        path = args.data / name
        if not path.exists():
            print(f"{path}: not found, skipped")
            continue
        runs = [run_once(path) for _ in range(args.repeat)]
        med = statistics.median(r["read_s"] for r in runs)
        total += med
        r = runs[0]
        print(f"{name}: median read {med:.3f} s over {args.repeat} fresh processes "
              f"(min {min(x['read_s'] for x in runs):.3f}, max {max(x['read_s'] for x in runs):.3f}; "
              f"import {statistics.median(x['import_s'] for x in runs):.3f} s); "
              f"{r['epochs']} epochs, {r['sat_records']} satellite records, {r['sats']} satellites, "
              f"{r['warnings']} warnings")
    print(f"rover + base: {total:.3f} s (median sum)")


if __name__ == "__main__":
    main()
