"""Speed of the factor-graph estimator on a synthetic campaign (not a test: prints its figures).

Usage:
    python3 benchmarks/bench_graph.py [--duration 3600] [--sats 20] [--mode float-rtk-ins]
                                      [--solvers batch,isam2,fixed-lag] [--qr] [--no-constraints]
                                      [--profile out.prof]

Synthetic 1 Hz GNSS with ~20 satellites (GPS/Galileo/BeiDou, L1), 100 Hz IMU, float-rtk-ins, light noise,
one cycle slip (LLI) every 30 s, vehicle constraints (ZUPT/ZARU/NHC) on through the pipeline's own
providers (``fgo_nav.pipeline.constraint_providers`` with the default ``[constraints]``) unless
``--no-constraints``. Reports wall and CPU time end to end, per-epoch latency percentiles of the online
solvers (wall from the solver, CPU from the epoch callback), the RSS growth and the peak RSS sampled during
each solver's run. CPU time is printed next to wall time because the shared development machine was heavily
loaded (wall times there are several times the CPU times). For a clean per-solver peak RSS run one solver
per process (``--solvers isam2``). The CPU time includes that of child processes (the batch computes its METIS
ordering in a forked child, ``fgo_nav.estimators.ordering``); the stage split (``timing_s``) lists it as
``ordering_child``.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import synthetic as syn  # noqa: E402
from fgo_nav.config import Config  # noqa: E402
from fgo_nav.estimators import graph as G  # noqa: E402
from fgo_nav.estimators import solvers as S  # noqa: E402
from fgo_nav.pipeline import constraint_providers  # noqa: E402
from _memory import peak_mb, rss_mb  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--sats", type=int, default=20)
    ap.add_argument("--mode", default="float-rtk-ins")
    ap.add_argument("--solvers", default="batch,isam2,fixed-lag")
    ap.add_argument("--qr", action="store_true",
                    help="QR instead of Cholesky in every ISAM2 (the fixed-lag smoother too; iSAM2 uses QR anyway)")
    ap.add_argument("--no-fde", action="store_true")
    ap.add_argument("--no-constraints", action="store_true", help="no ZUPT/ZARU/NHC providers")
    ap.add_argument("--profile", default=None, help="write a cProfile of the (last) solver run here")
    a = ap.parse_args()

    t0 = time.perf_counter()
    sky = syn.random_sky(a.sats, seed=3)
    n_ep = int(a.duration) + 1
    sats = [f"{s}{prn:02d}" for s, prn, _, _ in sky]
    slips = {(k, sats[(k // 30) % len(sats)]): 3 for k in range(30, n_ep, 30)}
    epochs, imu, truth = syn.generate(duration_s=a.duration, sky=sky, systems=("G", "E", "C"), code_sigma_m=0.3,
                                      phase_sigma_m=0.003, doppler_sigma_mps=0.05, slips=slips, seed=1)
    init = syn.noisy_init(truth, 1.0)
    print(f"generated {len(epochs)} epochs, {len(imu.t_gps_s)} IMU samples, "
          f"{np.mean([e.n for e in epochs]):.1f} channels/epoch in {time.perf_counter() - t0:.1f} s")
    if a.qr:
        orig = S.isam2_params
        G.isam2_params = lambda **kw: orig(**{**kw, "qr": True})
    p = G.GraphParams(lever_arm_body_m=tuple(truth.lever_arm_body_m), imu_earth_rotation=False, fde=not a.no_fde)
    for solver in a.solvers.split(","):
        m0 = rss_mb()
        mem = []
        cpu_epoch = []
        last = [time.process_time()]

        peak = [m0]

        def on_epoch(i, row):
            now = time.process_time()
            cpu_epoch.append(now - last[0])
            last[0] = now
            if i % 60 == 0:
                m = rss_mb()
                peak[0] = max(peak[0], m)
                if i % 300 == 0:
                    mem.append(m)

        # fresh providers per run: they keep per-campaign state (NHC specs, stationarity history)
        providers = None if a.no_constraints else constraint_providers(Config(), _ImuOnly(imu, epochs), a.mode)
        prof = cProfile.Profile() if a.profile else None
        t = time.perf_counter()
        c0 = time.process_time()
        ch0 = _children_cpu()
        if prof is not None:
            prof.enable()
        sol = G.solve_graph(epochs, imu, p, a.mode, solver, init=init, on_epoch=on_epoch, providers=providers)
        if prof is not None:
            prof.disable()
            prof.dump_stats(a.profile)
            pstats.Stats(prof).sort_stats("tottime").print_stats(25)
        wall = time.perf_counter() - t
        # the batch's METIS ordering runs in a forked child (fgo_nav.estimators.ordering): its CPU counts too
        cpu = time.process_time() - c0 + (_children_cpu() - ch0)
        peak[0] = max(peak[0], rss_mb())
        err = syn.enu_errors(sol, truth)
        h = np.hypot(err[:, 0], err[:, 1])
        line = (f"{a.mode:14s} {solver:9s} wall {wall:7.2f} s  cpu {cpu:7.2f} s  horiz p95 {np.percentile(h, 95):.3f} m"
                f"  rss {m0:.0f} -> {rss_mb():.0f} MB (peak {peak[0]:.0f})")
        if cpu_epoch:
            ce = np.array(cpu_epoch[1:]) * 1e3
            line += f"  cpu/epoch ms median {np.median(ce):.1f} p99 {np.percentile(ce, 99):.1f}"
        if sol.epoch_latency_s is not None:
            lat = sol.epoch_latency_s * 1e3
            line += (f"  epoch ms median {np.median(lat):.1f} p99 {np.percentile(lat, 99):.1f} "
                     f"max {lat.max():.1f}")
        if "lm_iterations" in sol.stats:
            line += f"  LM iterations {sol.stats['lm_iterations']}"
        if "nhc_rounds" in sol.stats:
            line += f" in {sol.stats['nhc_rounds']} NHC rounds"
        if "timing_s" in sol.stats:
            line += "  [" + " ".join(f"{k} {v:.1f}" for k, v in sol.stats["timing_s"].items()) + " s]"
        print(line, flush=True)
        if mem:
            print("   rss every 300 epochs [MB]:", " ".join(f"{x:.0f}" for x in mem))
    print(f"peak RSS {peak_mb():.0f} MB")


def _children_cpu() -> float:
    t = os.times()
    return t.children_user + t.children_system


class _ImuOnly:
    """The part of a pipeline ``Campaign`` that ``constraint_providers`` reads."""

    def __init__(self, imu, epochs=None):
        self.imu = imu
        self.epochs = epochs


if __name__ == "__main__":
    main()
