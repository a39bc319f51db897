"""Long campaigns: memory and runtime of the online graph solvers over hours (not a test: prints its figures).

Usage:
    python3 benchmarks/bench_long.py [--hours 8] [--solvers fixed-lag,isam2] [--mode float-rtk-ins]
                                     [--scenario open-sky] [--systems G,E] [--seed 1] [--dir /tmp/fgo_long]
                                     [--sample-every 60] [--budget-s 0]

Phases, each in its own process so that one's memory does not show in another's RSS:

1. simulate: ``fgo_nav.sim.campaign.simulate_campaign`` writes the campaign (1 Hz GNSS, rover + base, 100 Hz
   IMU) into ``--dir`` unless a campaign of the same length is already there. Prints CPU, wall and peak RSS.
2. one process per solver: ``pipeline.load_campaign`` + ``pipeline.solve`` (the path ``fgo-nav run`` takes,
   cycle-slip detector and FDE included, reference not loaded during the solve), RSS read from
   /proc/self/status every ``--sample-every`` epochs. Prints RSS at hours 1..N and its growth per hour,
   runtime (CPU and wall; the machine is shared, CPU is the figure to quote), per-epoch latency median/p99/max
   (wall, as measured by the solver, and CPU from the epoch callback), peak RSS, and the horizontal error
   p50/p95 against truth.csv (read after the solve).

Ephemeris validity: the bundled broadcast file covers about one hour from the default start with the standard
validity windows (fgo_nav/data/brdc/PROVENANCE.md). For longer campaigns the simulator keeps the nearest record
of each satellite, but an estimator with the standard windows would then drop most satellites after 2-6 h. This
benchmark widens ``fgo_nav.gnss.ephemeris.MAX_DTOE_S`` to 10 days in both the simulator and the solver
processes, so both use the same (extrapolated, self-consistent) orbits for the whole campaign and satellites
rise and set as they would.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from _memory import peak_mb, rss_mb  # noqa: E402

WIDE_DTOE_S = 10 * 86400.0


def _widen_ephemeris_validity() -> None:
    from fgo_nav.gnss import ephemeris

    for k in ephemeris.MAX_DTOE_S:
        ephemeris.MAX_DTOE_S[k] = WIDE_DTOE_S


def _simulate(a) -> None:
    _widen_ephemeris_validity()
    from fgo_nav.sim.campaign import simulate_campaign

    c0, t0 = time.process_time(), time.perf_counter()
    over = {"systems": tuple(a.systems.split(","))} if a.systems else {}
    files = simulate_campaign(a.dir, scenario=a.scenario, seed=a.seed, duration_s=a.hours * 3600.0, **over)
    size_mb = sum(p.stat().st_size for p in Path(a.dir).iterdir()) / 1e6
    print(f"simulate {a.scenario} {a.hours:g} h seed {a.seed}: cpu {time.process_time() - c0:.1f} s, "
          f"wall {time.perf_counter() - t0:.1f} s, peak RSS {peak_mb():.0f} MB, {size_mb:.0f} MB of files "
          f"in {files.out_dir}", flush=True)
    (Path(a.dir) / "bench_long.json").write_text(json.dumps(_meta(a)))


class _OverBudget(Exception):
    """Raised from the epoch callback when the wall-clock budget is spent."""


def _meta(a) -> dict:
    return {"hours": a.hours, "scenario": a.scenario, "seed": a.seed, "systems": a.systems}


def _solve(a, solver: str) -> None:
    _widen_ephemeris_validity()
    import dataclasses

    from fgo_nav import pipeline
    from fgo_nav.config import MODES_WITH_BASE, MODES_WITH_IMU, load_config

    cfg = load_config(Path(a.dir) / "config.toml")
    ref_path = cfg.inputs.reference
    cfg = dataclasses.replace(cfg, inputs=dataclasses.replace(cfg.inputs, reference=None))
    m_start = rss_mb()
    c0 = time.process_time()
    camp = pipeline.load_campaign(cfg, need_base=a.mode in MODES_WITH_BASE,
                                  need_imu=a.mode in MODES_WITH_IMU)
    n = len(camp.epochs)
    t_first = camp.epochs[0].t_gps_s
    print(f"[{solver}] loaded {n} epochs ({np.mean([e.n for e in camp.epochs]):.1f} rover channels/epoch), "
          f"IMU {0 if camp.imu is None else len(camp.imu.t_gps_s)} samples: cpu {time.process_time() - c0:.1f} s, "
          f"RSS {m_start:.0f} -> {rss_mb():.0f} MB, peak while loading {peak_mb():.0f} MB", flush=True)
    samples = []          # (epoch index, hours since start, RSS MB, cpu s)
    cpu_epoch = np.full(n, np.nan)
    wall_epoch = np.full(n, np.nan)
    last = [time.process_time(), time.perf_counter()]
    next_hour = [1]
    c_solve, t_solve = time.process_time(), time.perf_counter()

    def on_epoch(i, row):
        now, wnow = time.process_time(), time.perf_counter()
        cpu_epoch[i] = now - last[0]
        wall_epoch[i] = wnow - last[1]
        if i % a.sample_every == 0 or i == n - 1:
            h = (row["t_gps_s"] - t_first) / 3600.0
            samples.append((i, h, rss_mb(), now - c_solve))
            if h >= next_hour[0] - 1e-9:
                print(f"[{solver}] hour {next_hour[0]}: epoch {i}, RSS {samples[-1][2]:.0f} MB, "
                      f"cpu {now - c_solve:.0f} s, wall {wnow - t_solve:.0f} s", flush=True)
                next_hour[0] += 1
            if a.budget_s and wnow - t_solve > a.budget_s:
                raise _OverBudget(i)
        last[0], last[1] = time.process_time(), time.perf_counter()   # sampling is not the solver's latency

    sol = None
    try:
        sol = pipeline.solve(camp, a.mode, solver, on_epoch=on_epoch)
    except _OverBudget as stop:
        print(f"[{solver}] STOPPED after epoch {stop.args[0]} of {n}: wall budget {a.budget_s:.0f} s exceeded "
              f"(figures below cover the epochs solved)", flush=True)
    cpu = time.process_time() - c_solve
    wall = time.perf_counter() - t_solve
    peak = peak_mb()
    s = np.array(samples)
    hours = s[:, 1]
    rss = s[:, 2]
    at_hour = {}
    for h in range(1, int(np.floor(hours[-1] + 1e-9)) + 1):
        j = int(np.argmin(np.abs(hours - h)))
        at_hour[h] = rss[j]
    done = int(np.isfinite(cpu_epoch).sum())
    extra = ("" if sol is None else
             f", QR fallbacks {sol.stats.get('solver_fallbacks')}, outliers {sol.stats.get('outliers_rejected')}")
    print(f"[{solver}] {a.mode}: {done} of {n} epochs, cpu {cpu:.0f} s, wall {wall:.0f} s, "
          f"peak RSS {peak:.0f} MB (process), RSS at the last sample {rss[-1]:.0f} MB{extra}", flush=True)
    print(f"[{solver}] RSS at hours " + " ".join(f"{h}:{v:.0f}" for h, v in at_hour.items()) + " MB")
    if len(at_hour) >= 2:
        hs = sorted(at_hour)
        steps = np.diff([at_hour[h] for h in hs])
        print(f"[{solver}] RSS growth per hour [MB]: " + " ".join(f"{x:+.0f}" for x in steps)
              + f"; hour {hs[-1]} / hour 1 = {at_hour[hs[-1]] / at_hour[1]:.3f}")
    ok = np.isfinite(cpu_epoch)
    ce = cpu_epoch[ok][1:] * 1e3
    we = wall_epoch[ok][1:] * 1e3
    print(f"[{solver}] per-epoch latency ms: cpu median {np.median(ce):.1f} p99 {np.percentile(ce, 99):.1f} "
          f"max {ce.max():.0f}; wall median {np.median(we):.1f} p99 {np.percentile(we, 99):.1f} max {we.max():.0f}")
    # cost per hour of campaign (is the solver slowing down?)
    per_hour = []
    for h in range(int(np.ceil(n / 3600))):
        seg = cpu_epoch[h * 3600:(h + 1) * 3600]
        seg = seg[np.isfinite(seg)]
        if len(seg):
            per_hour.append((np.median(seg) * 1e3, np.percentile(seg, 99) * 1e3))
    print(f"[{solver}] cpu/epoch per hour of campaign, median/p99 [ms]: "
          + " ".join(f"{m:.1f}/{q:.0f}" for m, q in per_hour))
    if ref_path is not None and sol is not None:
        from fgo_nav import evaluate
        from fgo_nav.io.reference import load_reference

        cfg_ref = dataclasses.replace(cfg, inputs=dataclasses.replace(cfg.inputs, reference=ref_path))
        ref = load_reference(cfg_ref, t_ref_gps_s=t_first)
        m = evaluate.evaluate(sol, ref, max_dt_s=cfg.evaluation.max_dt_s)
        hz = m.get("horizontal_error_m", {})
        keys = [k for k in ("p50", "p68", "p95", "p99") if k in hz]
        print(f"[{solver}] horizontal error vs truth [m]: " + " ".join(f"{k} {hz[k]:.3f}" for k in keys)
              if keys else f"[{solver}] metrics: {json.dumps(m, default=str)[:400]}")
    np.save(Path(a.dir) / f"rss_{solver}.npy", s)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hours", type=float, default=8.0)
    ap.add_argument("--solvers", default="fixed-lag,isam2")
    ap.add_argument("--mode", default="float-rtk-ins")
    ap.add_argument("--scenario", default="open-sky")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--systems", default="G,E", help="constellations simulated (comma separated)")
    ap.add_argument("--dir", default="/tmp/fgo_long")
    ap.add_argument("--sample-every", type=int, default=60, help="RSS sample interval [epochs]")
    ap.add_argument("--budget-s", type=float, default=0.0,
                    help="stop a solver after this wall time [s] and report the hours reached (0: no limit)")
    ap.add_argument("--phase", default="all", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.phase == "simulate":
        _simulate(a)
        return
    if a.phase.startswith("solve:"):
        _solve(a, a.phase.split(":", 1)[1])
        return
    meta = Path(a.dir) / "bench_long.json"
    want = _meta(a)
    base = [sys.executable, __file__, "--hours", str(a.hours), "--mode", a.mode, "--scenario", a.scenario,
            "--seed", str(a.seed), "--systems", a.systems, "--dir", a.dir, "--sample-every", str(a.sample_every),
            "--budget-s", str(a.budget_s)]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OPENBLAS_NUM_THREADS="1")
    if not (meta.exists() and json.loads(meta.read_text()) == want):
        subprocess.run(base + ["--phase", "simulate"], check=True, env=env)
    else:
        print(f"reusing the campaign in {a.dir}")
    for solver in a.solvers.split(","):
        subprocess.run(base + ["--phase", f"solve:{solver}"], check=True, env=env)


if __name__ == "__main__":
    main()
