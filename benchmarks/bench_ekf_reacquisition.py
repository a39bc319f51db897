"""EKF float DD ambiguities and horizontal error on a simulated campaign (loss of lock / re-acquisition).

Runs the EKF (float-rtk-ins, G/E/C/J as ``bench_stops.py``) on a simulated campaign and prints

- the DD ambiguity errors against ``ambiguities.csv`` over all epochs: DD-epochs, gross ones (> 5 cycles, a
  wrong arc or slip handling), RMS and median of the others; each DD with gross errors and its time span,
- the horizontal error (p50, p95, max) against ``truth_gnss.csv``, the EKF's ambiguity re-openings.

``--miss SAT`` makes the pipeline's detector report SAT's L1 slip-free from 5 s before to 3 s after each of
its rover losses of lock in ``events.csv`` (a missed loss of lock: the arc is continued across the outage).
``--old-adaptation`` re-opens rejected ambiguities as before this fix (variance only, mean kept).

Run::

    PYTHONPATH=. python3 benchmarks/bench_ekf_reacquisition.py --scenario suburban --seed 5 --duration 300
        [--first 300] [--miss G30] [--old-adaptation] [--dir DIR]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_stops as bs  # noqa: E402
from fgo_nav import pipeline  # noqa: E402
from fgo_nav.estimators import ekf  # noqa: E402
from fgo_nav.estimators.fixing import load_truth_ambiguities  # noqa: E402
from fgo_nav.records import ARC_CONTINUE, SlipDecision  # noqa: E402

GROSS_CYC = 5.0


class MissedLossOfLock:
    """The detector, with the channel reported slip-free in the given time windows."""

    def __init__(self, source, ch, windows):
        self.source, self.ch, self.windows = source, ch, windows

    def __call__(self, epoch, prediction=None, rover_pos_ecef_m=None):
        d = dict(self.source(epoch, prediction, rover_pos_ecef_m) or {})
        if self.ch in d and any(a <= epoch.t_gps_s <= b for a, b in self.windows):
            d[self.ch] = SlipDecision(action=ARC_CONTINUE)
        return d


def horizontal(sol, reference) -> np.ndarray:
    from fgo_nav.evaluate import horizontal_errors

    return horizontal_errors(sol, reference).horizontal_m


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="suburban")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--first", type=float, default=None, help="use only the first FIRST seconds")
    ap.add_argument("--miss", default=None, help="satellite whose losses of lock the detector misses")
    ap.add_argument("--old-adaptation", action="store_true")
    ap.add_argument("--dir", default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    if args.old_adaptation:
        orig = ekf._adapt_ambiguities
        ekf._adapt_ambiguities = lambda flt, rows, rej, run, counts, keys=None: orig(flt, rows, rej, run, counts)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(args.dir) if args.dir else Path(tmp) / f"{args.scenario}_{args.seed}"
        cfg_path = bs.simulate(d, args.scenario, args.seed, args.duration)
        camp = bs.load(cfg_path)
        t0 = camp.epochs[0].t_gps_s
        if args.first is not None:
            camp = dataclasses.replace(camp, epochs=[e for e in camp.epochs if e.t_gps_s - t0 < args.first])
        if args.miss:
            with open(d / "events.csv", newline="") as fh:
                win = [(float(e["t_start_gps_s"]) - 5.0, float(e["t_end_gps_s"]) + 3.0) for e in csv.DictReader(fh)
                       if e["type"] == "loss_of_lock" and e["sat"] == args.miss and e["receiver"] == "rover"]
            real = pipeline.slip_source
            pipeline.slip_source = lambda cfg, mode: MissedLossOfLock(real(cfg, mode), (args.miss, "L1"), win)
        truth = load_truth_ambiguities(d / "ambiguities.csv")
        rec = bs.AmbiguityRecorder()
        c0 = time.process_time()
        sol = ekf.solve_campaign(camp, bs.MODE, on_epoch=rec)
        cpu = time.process_time() - c0
        times, errs = bs.dd_errors(rec.rows, truth)
        v = np.array([a for e in errs for a in e.values()])
        g = np.abs(v) > GROSS_CYC
        h = horizontal(sol, camp.reference)
        print(f"{args.scenario} seed {args.seed}, {len(camp.epochs)} epochs, ekf {bs.MODE}"
              f"{', missed loss of lock ' + args.miss if args.miss else ''}"
              f"{', old adaptation' if args.old_adaptation else ''}: CPU {cpu:.1f} s")
        print(f"  DD-epochs {v.size}, gross (> {GROSS_CYC:.0f} cyc) {int(g.sum())}; others RMS "
              f"{np.sqrt(np.mean(v[~g] ** 2)):.3f} cyc, median |err| {np.median(np.abs(v[~g])):.3f} cyc")
        print(f"  horizontal p50 {np.percentile(h, 50):.3f} p95 {np.percentile(h, 95):.3f} max {h.max():.3f} m "
              f"({h.size} epochs); ambiguity re-openings {sol.stats['constraints']['ambiguity_resets']}")
        bad: dict = {}
        for t, e in zip(times, errs):
            for k, a in e.items():
                if abs(a) > GROSS_CYC:
                    bad.setdefault(k, []).append((t - t0, a))
        for k, lst in sorted(bad.items()):
            print(f"  gross {k[0]}-{k[1]} {k[2]}: {len(lst)} epochs in {lst[0][0]:.0f}-{lst[-1][0]:.0f} s, "
                  f"first {lst[0][1]:+.1f}, last {lst[-1][1]:+.1f} cyc")


if __name__ == "__main__":
    main()
