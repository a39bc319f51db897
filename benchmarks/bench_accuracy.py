"""Accuracy acceptance of issue #4: horizontal p50/p68/p95/p99 per solver, mode and configuration.

Usage::

    PYTHONPATH=. python3 benchmarks/bench_accuracy.py ucr [--solvers batch,fixed-lag,isam2] [--configs default,lli]
    PYTHONPATH=. python3 benchmarks/bench_accuracy.py urban [--seed 0] [--duration 600]
        [--solvers batch,isam2,fixed-lag,ekf]

``ucr``: ucr_riverside_rtk (real, no IMU, ../shared/data), ``float-rtk`` GPS+Galileo, against the reference
with the README's constant (E, N, U) offset of the reference frame removed (and, for comparison, raw). Configs:
``default`` (every default, cycle-slip method ``csdr``), ``lli`` (defaults with ``[cycle_slip] method =
"lli-only"``), ``lli-cs5`` (lli-only with the former tuned code sigma of 5 m), ``lli-cs0.5`` (lli-only, the
former default code sigma). RTKLIB's forward float (rnx2rtkp, matched masks/systems) is printed when installed;
the acceptance figures quoted by the issue for it are 0.10 / 0.25 / 0.37 m (p68/p95/p99).

``urban``: a simulated ``urban-canyon`` campaign (with IMU, defaults = the paper's parameters), ``float-rtk-ins``
with each solver and ``gnss-ins`` batch, against the simulated truth; the paper's downtown float figures are
2.14 / 3.82 / 5.6 m.

CPU times are per run (``time.process_time``); the machine may be shared.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fgo_nav import evaluate, pipeline  # noqa: E402
from fgo_nav.config import load_config  # noqa: E402

UCR = Path(__file__).resolve().parents[2] / "shared" / "data" / "ucr_riverside_rtk"
UCR_OFFSET_ENU_M = (-0.011, 0.061, -0.143)
UCR_TOML = """[inputs]
rover_obs = "{d}/COM3_200712.obs.gz"
base_obs = "{d}/rbst0711base.obs.gz"
nav = ["{d}/COM3_200712.nav.gz"]
base_position_ecef_m = [-2430697.636, -4704189.056, 3544329.070]
reference = "{d}/groundtruth.csv.gz"

[gnss]
systems = ["G", "E"]
{gnss_extra}
[solver]
mode = "float-rtk"

[output]
plots = false

[cycle_slip]
method = "{slip}"

[reference_format]
offset_enu_m = [{off}]
"""
UCR_CONFIGS = {"default": ("csdr", ""), "lli": ("lli-only", ""), "lli-cs5": ("lli-only", "code_sigma_m = 5.0\n"),
               "lli-cs0.5": ("lli-only", "code_sigma_m = 0.5\n")}


def _pct(h) -> str:
    return "/".join(f"{x:.3f}" for x in np.percentile(h, [50, 68, 95, 99]))


def _row(label: str, h, cpu: float, extra: str = "") -> None:
    print(f"| {label:34s} | {_pct(h):27s} | {cpu:7.0f} | {extra}", flush=True)


def _header() -> None:
    print(f"| {'mode:solver (config)':34s} | {'p50/p68/p95/p99 [m]':27s} | {'cpu [s]':7s} | notes")
    print(f"|{'-' * 36}|{'-' * 29}|{'-' * 9}|------")


def bench_ucr(solvers, configs) -> None:
    if not UCR.exists():
        print(f"{UCR} not found")
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench_acc_ucr_"))
    _header()
    camp0 = None
    for name in configs:
        slip, extra = UCR_CONFIGS[name]
        path = tmp / f"ucr_{name}.toml"
        path.write_text(UCR_TOML.format(d=UCR, gnss_extra=extra, slip=slip, off=", ".join(map(str, UCR_OFFSET_ENU_M))))
        cfg = load_config(path)
        if camp0 is None:
            camp0 = pipeline.load_campaign(cfg, need_base=True)
        camp = dataclasses.replace(camp0, cfg=cfg)
        for solver in solvers:
            c0 = time.process_time()
            sol = pipeline.solve(camp, "float-rtk", solver)
            cpu = time.process_time() - c0
            me = evaluate.horizontal_errors(sol, camp.reference, offset_enu_m=UCR_OFFSET_ENU_M)
            raw = evaluate.horizontal_errors(sol, camp.reference)
            rej = sol.stats.get("outliers_rejected", {})
            _row(f"float-rtk:{solver} ({name})", me.horizontal_m, cpu,
                 f"raw {_pct(raw.horizontal_m)}; rejected {rej}; first 60 s excluded p99 "
                 f"{np.percentile(me.horizontal_m[60:], 99):.3f}")
    try:
        from fgo_nav import rtklib

        if rtklib.find_rnx2rtkp() is None:
            return
        cfg = load_config(tmp / f"ucr_{configs[0]}.toml")
        c0 = time.perf_counter()
        sol, _ = rtklib.solve_rtklib(cfg, "kinematic", tmp / "rtklib")
        me = evaluate.horizontal_errors(sol, camp0.reference, offset_enu_m=UCR_OFFSET_ENU_M)
        raw = evaluate.horizontal_errors(sol, camp0.reference)
        _row("rtklib:kinematic-float (forward)", me.horizontal_m, time.perf_counter() - c0,
             f"raw {_pct(raw.horizontal_m)} (wall time)")
    except Exception as err:  # RTKLIB is a comparison only
        print(f"rtklib: {type(err).__name__}: {err}")


def bench_urban(solvers, seed: int, duration_s: float) -> None:
    from fgo_nav.sim.campaign import simulate_campaign

    d = Path(tempfile.mkdtemp(prefix="bench_acc_urban_"))
    simulate_campaign(d, scenario="urban-canyon", seed=seed, duration_s=duration_s)
    cfg = load_config(d / "config.toml")
    camp = pipeline.load_campaign(cfg, need_base=True, need_imu=True)
    print(f"urban-canyon seed {seed}, {duration_s:.0f} s; paper downtown float p68/p95/p99 2.14/3.82/5.6 m")
    _header()
    runs = [("float-rtk-ins", s) for s in solvers] + [("gnss-ins", "batch")]
    for mode, solver in runs:
        c0 = time.process_time()
        try:
            sol = pipeline.solve(camp, mode, solver)
        except Exception as err:
            print(f"| {mode}:{solver} failed: {type(err).__name__}: {err}")
            continue
        cpu = time.process_time() - c0
        me = evaluate.horizontal_errors(sol, camp.reference)
        _row(f"{mode}:{solver}", me.horizontal_m, cpu,
             f"max {me.horizontal_m.max():.2f}; rejected {sol.stats.get('outliers_rejected', {})}; "
             f"fallbacks {sol.stats.get('solver_fallbacks', 0)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("ucr", "urban"))
    ap.add_argument("--solvers", default=None)
    ap.add_argument("--configs", default="default,lli")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=600.0)
    a = ap.parse_args()
    if a.what == "ucr":
        bench_ucr((a.solvers or "batch,fixed-lag,isam2").split(","), a.configs.split(","))
    else:
        bench_urban((a.solvers or "batch,isam2,fixed-lag,ekf").split(","), a.seed, a.duration)


if __name__ == "__main__":
    main()
