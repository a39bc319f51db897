"""Receiver faults (issue 10, items 2-3): horizontal p95 with and without each fault, per solver.

    python3 benchmarks/bench_receiver_faults.py [--scenario suburban] [--duration 90] [--seed 5] [--max-base-age 5]
        [--mode float-rtk-ins] [--solvers batch,isam2,fixed-lag,ekf] [--faults clock-jump,base-dropout,...]

Each fault campaign is the same simulated campaign (scenario, seed) with one fault switch
(:mod:`fgo_nav.sim.faults`, default parameters unless given as ``kind:key=value``); p95 is over the epochs each
run solved, ``avail`` the share of reference epochs solved. Prints one table row per (fault, solver) and the
ratio to the fault-free run, plus CPU seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fgo_nav import evaluate
from fgo_nav.config import load_config
from fgo_nav.pipeline import load_campaign, solve
from fgo_nav.sim.campaign import simulate_campaign
from fgo_nav.sim.faults import FAULT_KINDS


def run_one(out: Path, scenario: str, seed: int, duration: float, fault, mode: str, solvers, max_base_age_s=None):
    files = simulate_campaign(out, scenario=scenario, seed=seed, duration_s=duration,
                              faults=[fault] if fault else None)
    cfg = load_config(files.config)
    if max_base_age_s is not None:
        cfg = dataclasses.replace(cfg, gnss=dataclasses.replace(cfg.gnss, max_base_age_s=max_base_age_s))
    camp = load_campaign(cfg, need_imu=True)
    rows = {}
    for s in solvers:
        t = time.process_time()
        try:
            sol = solve(camp, mode, s)
            m = evaluate.evaluate(sol, camp.reference)
            rows[s] = (m["horizontal_error_m"]["p95"], m["availability"], time.process_time() - t, "")
        except Exception as err:  # noqa: BLE001 - reported in the table
            rows[s] = (float("nan"), 0.0, time.process_time() - t, f"{type(err).__name__}: {err}"[:80])
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="suburban")
    ap.add_argument("--duration", type=float, default=90.0)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--mode", default="float-rtk-ins")
    ap.add_argument("--solvers", default="batch,isam2,fixed-lag,ekf")
    ap.add_argument("--faults", default=",".join(FAULT_KINDS), help="comma-separated kinds (';' between specs)")
    ap.add_argument("--max-base-age", type=float, default=None, help="[gnss] max_base_age_s override [s]")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    solvers = a.solvers.split(",")
    specs = a.faults.split(";") if ";" in a.faults else a.faults.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        ref = run_one(Path(tmp) / "none", a.scenario, a.seed, a.duration, None, a.mode, solvers, a.max_base_age)
        print(f"{a.scenario} {a.duration:.0f} s seed {a.seed}, mode {a.mode}")
        print(f"{'fault':34s} {'solver':10s} {'p95_h_m':>8s} {'no-fault':>8s} {'ratio':>6s} {'avail':>6s} {'cpu_s':>6s}")
        for s in solvers:
            print(f"{'(none)':34s} {s:10s} {ref[s][0]:8.3f} {ref[s][0]:8.3f} {1.0:6.2f} {ref[s][1]:6.3f} "
                  f"{ref[s][2]:6.1f} {ref[s][3]}")
        for spec in specs:
            rows = run_one(Path(tmp) / spec.replace(":", "_").replace(",", "_"), a.scenario, a.seed, a.duration,
                           spec, a.mode, solvers, a.max_base_age)
            for s in solvers:
                p95, av, cpu, err = rows[s]
                print(f"{spec:34s} {s:10s} {p95:8.3f} {ref[s][0]:8.3f} {p95 / ref[s][0]:6.2f} {av:6.3f} {cpu:6.1f} "
                      f"{err}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
