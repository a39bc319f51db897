"""Time the campaign simulator: a 1-hour urban-canyon campaign (target: under 60 s on this machine).

Run: ``python3 benchmarks/bench_simulate.py [--duration 3600] [--scenario urban-canyon] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from fgo_nav.sim.campaign import run_campaign, write_campaign


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--scenario", default="urban-canyon")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fgo_sim_bench_"))
    t0 = time.perf_counter()
    res = run_campaign(args.scenario, seed=args.seed, duration_s=args.duration)
    t1 = time.perf_counter()
    files = write_campaign(res, out)
    t2 = time.perf_counter()
    n_ep = len(res.rover.t_tag_gps_s)
    n_obs = int(res.rover.tracked.sum() + res.base.tracked.sum())
    size_mb = sum(p.stat().st_size for p in out.iterdir()) / 1e6
    print(f"scenario {args.scenario}, {args.duration:.0f} s, {n_ep} epochs, {len(res.traj.t_gps_s)} IMU samples, "
          f"{n_obs} satellite observations (rover + base)")
    print(f"simulate: {t1 - t0:.1f} s   write files: {t2 - t1:.1f} s   total: {t2 - t0:.1f} s   "
          f"({size_mb:.0f} MB in {files.out_dir})")


if __name__ == "__main__":
    main()
