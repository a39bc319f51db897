"""Integer ambiguity resolution acceptance runs (issue 9): fix rate, time to first fix, wrong fixes, errors.

Usage (from the checkout)::

    PYTHONPATH=. python3 benchmarks/bench_fixing.py matrtklib [--solver isam2]
    PYTHONPATH=. python3 benchmarks/bench_fixing.py ucr --config /work/helpers/ucr5.toml --solver isam2
    PYTHONPATH=. python3 benchmarks/bench_fixing.py ucr --config /work/helpers/ucr5.toml --solver batch
    PYTHONPATH=. python3 benchmarks/bench_fixing.py sim --scenario open-sky --duration 300 --solver isam2
    PYTHONPATH=. python3 benchmarks/bench_fixing.py sim --scenario urban-canyon --duration 300 --solver isam2

``matrtklib`` uses ../shared/data/matrtklib_static_rtk with L1/E1/B1I only (G, E, C, J) and the surveyed rover
position as the reference; ``ucr`` takes a config (GPS+Galileo, code sigma 5 m, lli-only slips, the README's
constant reference offset); ``sim`` simulates a campaign (truth ambiguities check the integers). Prints the
metrics and the CPU time (process time: wall clock is shared with other jobs).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fgo_nav import evaluate  # noqa: E402
from fgo_nav.config import MODES_WITH_IMU, load_config  # noqa: E402
from fgo_nav.pipeline import load_campaign, solve  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"


def _matrtklib_config(tmp: Path) -> Path:
    """A config and a static reference file for the MatRTKLIB pair, single frequency."""
    from fgo_nav.gnss.geodesy import geodetic_to_ecef

    d = SHARED / "matrtklib_static_rtk"
    lat_b, lon_b, h_b = (float(x) for x in (d / "base_position.txt").read_text().split()[:3])
    lat_r, lon_r, h_r = (float(x) for x in (d / "rover_position.txt").read_text().split()[:3])
    base = geodetic_to_ecef(math.radians(lat_b), math.radians(lon_b), h_b)
    # 2024-06-24 08:20:00 GPST = GPS week 2320, 116400 s; 301 epochs at 1 Hz
    ref = tmp / "mat_ref.csv"
    with open(ref, "w") as fh:
        fh.write("gps_week,tow_s,lat_deg,lon_deg,height_m\n")
        for k in range(301):
            fh.write(f"2320,{116400.0 + k:.1f},{lat_r},{lon_r},{h_r}\n")
    cfg = tmp / "mat.toml"
    cfg.write_text(f"""[inputs]
rover_obs = "{d / 'rover.obs.gz'}"
base_obs = "{d / 'base.obs.gz'}"
nav = ["{d / 'base.nav.gz'}"]
base_position_ecef_m = [{float(base[0])!r}, {float(base[1])!r}, {float(base[2])!r}]
reference = "{ref}"

[gnss]
systems = ["G", "E", "C", "J"]
frequencies = ["L1"]

[output]
plots = false
""")
    return cfg


def run_case(cfg_path: Path, mode: str, solver: str) -> dict:
    cfg = load_config(cfg_path)
    camp = load_campaign(cfg, need_base=True, need_imu=mode in MODES_WITH_IMU)
    t0 = time.process_time()
    sol = solve(camp, mode, solver)
    cpu = time.process_time() - t0
    off = cfg.reference_format.offset_enu_m
    m = evaluate.evaluate(sol, camp.reference, max_dt_s=cfg.evaluation.max_dt_s,
                          offset_enu_m=None if off is None else np.asarray(off, float))
    m["cpu_s"] = cpu
    return m


def _fmt(v, nd=4):
    if v is None:
        return "None"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def report(name: str, m: dict) -> None:
    af = m.get("ambiguity_fixing") or {}
    fh = m.get("fixed_horizontal_error_m") or {}
    h = m["horizontal_error_m"]
    print(f"== {name}: {m['mode']}:{m['solver']}  CPU {m['cpu_s']:.1f} s, {m['n_solution_epochs']} epochs")
    print(f"   fix rate {_fmt(m['fix_rate'])}, after first fix {_fmt(m.get('fix_rate_after_first_fix'))}, "
          f"time to first fix {_fmt(m.get('time_to_first_fix_s'), 1)} s")
    print(f"   wrong fixes: horizontal > {m.get('wrong_fix_threshold_m')} m {_fmt(m['wrong_fix_rate'])}, "
          f"3-D {m.get('n_wrong_fix_3d')} of {m.get('n_fixed_matched')} ({_fmt(m.get('wrong_fix_rate_3d'))})")
    if fh:
        print(f"   fixed epochs horizontal p50/p95/max {_fmt(fh.get('p50'))} / {_fmt(fh.get('p95'))} / "
              f"{_fmt(fh.get('max'))} m")
    print(f"   all epochs horizontal p50/p95 {_fmt(h['p50'])} / {_fmt(h['p95'])} m, vertical p95 "
          f"{_fmt(m['vertical_error_m']['p95'])} m")
    if "n_integers_checked" in af:
        print(f"   integers: {af['n_wrong_integers']} wrong of {af['n_integers_checked']} "
              f"({_fmt(af['wrong_integer_rate'])})")
    print(f"   fixer: {({k: v for k, v in af.items() if k not in ('glonass',)})}")
    if m.get("batch_fixing"):
        print(f"   batch: {m['batch_fixing']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", choices=("matrtklib", "ucr", "sim"))
    ap.add_argument("--config", type=Path, help="ucr: the campaign config")
    ap.add_argument("--mode", default="fixed-rtk")
    ap.add_argument("--solver", default="isam2")
    ap.add_argument("--scenario", default="open-sky")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--slip-method", default=None, help="override [cycle_slip] method (e.g. lli-only)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.case == "matrtklib":
            cfg = _matrtklib_config(tmp)
        elif args.case == "ucr":
            if args.config is None:
                ap.error("ucr needs --config")
            cfg = args.config
        else:
            from fgo_nav.sim.campaign import simulate_campaign

            cfg = simulate_campaign(tmp / "sim", scenario=args.scenario, seed=args.seed,
                                    duration_s=args.duration).config
        if args.slip_method:
            import re

            text = Path(cfg).read_text()
            if re.search(r"^\[cycle_slip\]", text, re.M):
                text = re.sub(r'(?ms)^(\[cycle_slip\].*?^method\s*=\s*)"[^"]*"', rf'\1"{args.slip_method}"', text)
                if f'"{args.slip_method}"' not in text:
                    text = text.replace("[cycle_slip]", f'[cycle_slip]\nmethod = "{args.slip_method}"', 1)
            else:
                text += f'\n[cycle_slip]\nmethod = "{args.slip_method}"\n'
            cfg = Path(cfg).parent / "bench_config.toml"   # relative input paths stay valid
            cfg.write_text(text)
        m = run_case(Path(cfg), args.mode, args.solver)
        report(args.case if args.case != "sim" else f"sim {args.scenario} seed {args.seed} {args.duration:.0f} s", m)
    return 0


if __name__ == "__main__":
    sys.exit(main())
