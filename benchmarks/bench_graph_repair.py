"""Graph-level slip repair (``[cycle_slip] graph_repair``): detector-only against detector + graph.

For each simulated campaign folder (``fgo-nav simulate``, with events.csv) and solver, runs ``float-rtk-ins``
with the repair off and on and prints, on the detected slips of epochs with >= 5 slip-free satellites (the
denominator of ``ge5_repaired_exact``): exact and wrong integer repairs of the detector alone and of the
detector plus the graph; the graph's own accepted/wrong ties over all channel-epochs (slipped or not); the
horizontal error percentiles p68/p95/p99 [m]; CPU seconds of the run.

Usage::

    python3 benchmarks/bench_graph_repair.py DIR [DIR ...] [--solvers batch,isam2] [--delay 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fgo_nav import evaluate, pipeline  # noqa: E402
from fgo_nav.config import load_config  # noqa: E402


def run(folder: Path, solver: str, on: bool, delay_s: float) -> dict:
    cfg = load_config(folder / "config.toml")
    object.__setattr__(cfg, "cycle_slip", dataclasses.replace(cfg.cycle_slip, graph_repair=on,
                                                              graph_repair_delay_s=delay_s))
    camp = pipeline.load_campaign(cfg, need_imu=True)
    c0 = time.process_time()
    sol = pipeline.solve(camp, "float-rtk-ins", solver)
    cpu = time.process_time() - c0
    h = evaluate.horizontal_errors(sol, camp.reference).horizontal_m
    out = {"p": np.percentile(h, [68, 95, 99]), "cpu": cpu}
    g = sol.stats.get("graph_slip_repair")
    if g is not None and "score" in g:
        out["score"] = g["score"]
        out["pairs"] = g["pairs"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--solvers", default="batch,isam2")
    ap.add_argument("--delay", type=float, default=5.0, help="graph_repair_delay_s [s]")
    a = ap.parse_args(argv)
    logging.disable(logging.WARNING)
    print("campaign solver | ge5 det | exact det -> det+graph | wrong det -> det+graph | graph pairs/tested/"
          "accepted/wrong(all) | p68/p95/p99 off -> on [m] | cpu off/on [s]")
    for d in a.dirs:
        for s in a.solvers.split(","):
            off = run(d, s, False, a.delay)
            on = run(d, s, True, a.delay)
            sc = on["score"]
            print(f"{d.name} {s} | {sc['ge5_detected']} | {sc['ge5_detector_exact']} -> {sc['ge5_combined_exact']} "
                  f"({sc['ge5_combined_exact_rate']:.1%}) | {sc['ge5_detector_wrong']} -> {sc['ge5_combined_wrong']} | "
                  f"{on['pairs']}/{sc['graph_tested']}/{sc['graph_accepted']}/{sc['graph_wrong']} | "
                  f"{'/'.join(f'{x:.2f}' for x in off['p'])} -> {'/'.join(f'{x:.2f}' for x in on['p'])} | "
                  f"{off['cpu']:.1f}/{on['cpu']:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
