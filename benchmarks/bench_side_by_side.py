"""EKF against the factor graph (iSAM2, batch) on the same data: horizontal p68/p95/p99 per dataset and mode.

Usage::

    PYTHONPATH=. python3 benchmarks/bench_side_by_side.py [--work /tmp/fgo_side_by_side] [--span 600]
        [--datasets urban,ucr,ucr-imu,ucr-imu-gaps] [--solvers ekf,isam2,batch] [--modes ...]
        [--urban-seed 5] [--gaps 90,120,30] [--results results.json] [--rerun]

Datasets (every run goes through :func:`fgo_nav.pipeline.solve`, i.e. the configuration, slip detector, FDE
and vehicle constraints the CLI uses):

* ``urban``: the simulator's ``urban-canyon`` scenario (seed ``--urban-seed``, ``--span`` seconds, simulated
  into the work folder on first use), modes float-rtk, gnss-ins, float-rtk-ins, its own config.toml.
* ``ucr``: ucr_riverside_rtk (real u-blox rover, real base, no IMU), float-rtk GPS+Galileo with the tuned
  configuration of the session notes (code sigma 5 m, LLI-only slips, the README's constant reference offset
  removed); the first ``--span`` seconds of the drive.
* ``ucr-imu``: the same files plus a 100 Hz MTi-grade IMU synthesised along the reference
  (:func:`fgo_nav.sim.campaign.simulate_imu_along_reference`, seed 0, lever arm 0); float-rtk, gnss-ins and
  float-rtk-ins. The synthesised IMU lives in the fixed ENU plane of the first reference point with constant
  gravity (the simulator's model), so the configuration says so (``[simulation] gravity_frame``) and the EKF
  mechanises in that plane; the span therefore starts at the beginning of the reference.
* ``ucr-imu-gaps``: ``ucr-imu`` with 30 s GNSS outages cut out of the data (every observation of the rover
  epochs inside ``[90 + 120 k, 120 + 120 k)`` s removed, ``--gaps FIRST,PERIOD,LEN`` to change; only outages
  followed by at least 30 s of data, so a span of 600 s has four; the epochs stay, so the estimators output
  their IMU-only prediction there), float-rtk-ins; reports the maximum and p95 horizontal error inside the
  gaps and the maximum of each gap.

The full hour-long ucr campaign is too slow for iSAM2 on the shared 2-core machine (446 s for float-rtk alone
under load), hence the span. Results are kept in ``--results`` (JSON, one entry per run); a run found there is
not repeated unless ``--rerun``. CPU time is the process time of the estimator call (the wall time on a
shared machine includes waiting for a core).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fgo_nav import evaluate  # noqa: E402
from fgo_nav.config import load_config  # noqa: E402
from fgo_nav.pipeline import load_campaign, solve  # noqa: E402

UCR_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "ucr_riverside_rtk"
UCR_OFFSET_ENU_M = (-0.011, 0.061, -0.143)
GAP_FIRST_S, GAP_PERIOD_S, GAP_LEN_S = 90.0, 120.0, 30.0
# an outage is cut out of the data only where GNSS resumes for at least this long before the span ends: an
# "outage" running into the end of the data is a 30-s free-inertial prediction, not a gap (a smoother has
# nothing to bridge it to)
GAP_MIN_AFTER_S = 30.0
MODES = {"urban": ("float-rtk", "gnss-ins", "float-rtk-ins"), "ucr": ("float-rtk",),
         "ucr-imu": ("float-rtk", "gnss-ins", "float-rtk-ins"), "ucr-imu-gaps": ("float-rtk-ins",)}


def _ucr_toml(imu_csv: Path | None) -> str:
    d = UCR_DIR
    s = f"""[inputs]
rover_obs = "{d / 'COM3_200712.obs.gz'}"
base_obs = "{d / 'rbst0711base.obs.gz'}"
nav = ["{d / 'COM3_200712.nav.gz'}"]
base_position_ecef_m = [-2430697.636, -4704189.056, 3544329.070]
reference = "{d / 'groundtruth.csv.gz'}"
{'imu = "%s"' % imu_csv if imu_csv is not None else ''}

[gnss]
systems = ["G", "E"]
code_sigma_m = 5.0

[output]
plots = false

[cycle_slip]
method = "lli-only"

[reference_format]
offset_enu_m = [{', '.join(str(v) for v in UCR_OFFSET_ENU_M)}]
"""
    if imu_csv is not None:
        s += """
[imu]
lever_arm_body_m = [0.0, 0.0, 0.0]

[simulation]
gravity_frame = "fixed ENU at the first reference point (fgo_nav.sim.campaign.imu_along_reference)"
earth_rotation = true
"""
    return s


def prepare(dataset: str, work: Path, span_s: float, urban_seed: int) -> Path:
    """Config file of a dataset (simulating or synthesising what is missing)."""
    work.mkdir(parents=True, exist_ok=True)
    if dataset == "urban":
        d = work / f"urban_canyon_s{urban_seed}_{int(span_s)}"
        if not (d / "config.toml").exists():
            from fgo_nav.sim.campaign import simulate_campaign

            t0 = time.perf_counter()
            simulate_campaign(d, scenario="urban-canyon", seed=urban_seed, duration_s=span_s)
            print(f"simulated urban-canyon seed {urban_seed}, {span_s:.0f} s in {time.perf_counter() - t0:.0f} s",
                  flush=True)
        return d / "config.toml"
    if dataset == "ucr":
        p = work / "ucr.toml"
        p.write_text(_ucr_toml(None))
        return p
    # ucr-imu, ucr-imu-gaps
    d = work / "ucr_imu"
    imu_csv = d / "imu.csv"
    if not imu_csv.exists():
        from fgo_nav.sim.campaign import simulate_imu_along_reference

        base = work / "ucr.toml"
        base.write_text(_ucr_toml(None))
        camp = load_campaign(load_config(base), need_base=False)
        simulate_imu_along_reference(camp.reference, d, seed=0)
        print(f"IMU synthesised along the ucr reference -> {imu_csv}", flush=True)
    p = work / "ucr_imu.toml"
    p.write_text(_ucr_toml(imu_csv))
    return p


def gap_mask(t_rel_s: np.ndarray, t_end_rel_s: float | None = None) -> np.ndarray:
    """Epochs inside the outages [first + k period, first + k period + len) (times from the first epoch [s]);
    with ``t_end_rel_s``, only outages followed by GAP_MIN_AFTER_S of data before it."""
    t_rel_s = np.asarray(t_rel_s, float)
    k = np.floor((t_rel_s - GAP_FIRST_S) / GAP_PERIOD_S)
    start = GAP_FIRST_S + k * GAP_PERIOD_S
    m = (t_rel_s >= GAP_FIRST_S) & (t_rel_s >= start) & (t_rel_s < start + GAP_LEN_S)
    if t_end_rel_s is not None:
        m &= start + GAP_LEN_S + GAP_MIN_AFTER_S <= t_end_rel_s
    return m


def _blank(e):
    """The epoch with every rover observation removed (a GNSS outage)."""
    nan = np.full(e.n, np.nan)
    return dataclasses.replace(e, code_m=nan, phase_cyc=nan.copy(), doppler_hz=nan.copy(),
                               sat_ok=np.zeros(e.n, bool))


def load_span(cfg_path: Path, dataset: str, span_s: float):
    cfg = load_config(cfg_path)
    camp = load_campaign(cfg, need_base=True, need_imu=cfg.inputs.imu is not None)
    t0 = camp.epochs[0].t_gps_s
    eps = [e for e in camp.epochs if e.t_gps_s - t0 < span_s]
    if dataset == "ucr-imu-gaps":
        rel = np.array([e.t_gps_s - t0 for e in eps])
        gm = gap_mask(rel, float(rel[-1]))
        eps = [_blank(e) if g else e for e, g in zip(eps, gm)]
    camp.epochs = eps
    return camp


def run_one(camp, dataset: str, mode: str, solver: str) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        sol = solve(camp, mode, solver)
    except Exception as err:  # one failing cell must not stop the table
        logging.getLogger(__name__).debug("run failed", exc_info=True)
        return {"error": f"{type(err).__name__}: {err}"}
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    off = camp.cfg.reference_format.offset_enu_m
    off = None if off is None else np.asarray(off, float)
    me = evaluate.horizontal_errors(sol, camp.reference, camp.cfg.evaluation.max_dt_s, off)
    h = me.horizontal_m
    res = {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "n_epochs": int(len(sol.t_gps_s)),
           "n_matched": int(len(h))}
    for q in (50, 68, 95, 99):
        res[f"p{q}"] = round(float(np.percentile(h, q)), 3) if len(h) else None
    res["max"] = round(float(np.max(h)), 3) if len(h) else None
    if dataset == "ucr-imu-gaps":
        rel = me.t_gps_s - camp.epochs[0].t_gps_s
        g = gap_mask(rel, float(camp.epochs[-1].t_gps_s - camp.epochs[0].t_gps_s))
        res["gap_max"] = round(float(np.max(h[g])), 3) if g.any() else None
        res["gap_p95"] = round(float(np.percentile(h[g], 95)), 3) if g.any() else None
        res["n_gap_epochs"] = int(g.sum())
        res["outside_gap_p95"] = round(float(np.percentile(h[~g], 95)), 3) if (~g).any() else None
        # the largest error of each outage (gap index k = floor((t - first) / period))
        k = np.floor((rel[g] - GAP_FIRST_S) / GAP_PERIOD_S).astype(int)
        res["gap_max_each"] = [round(float(np.max(h[g][k == j])), 3) for j in np.unique(k)]
    st = sol.stats or {}
    rej = st.get("outliers_rejected")
    if rej is not None:
        res["rejected"] = rej
    if "cycle_slips" in st:
        res["cycle_slips"] = st["cycle_slips"]
    return res


def table(results: dict, span_s: float) -> str:
    lines = [f"Horizontal error [m] (span {span_s:.0f} s; CPU time of the estimator in brackets)", "",
             "| dataset | mode | solver | p68 | p95 | p99 | max | cpu [s] |", "|---|---|---|---|---|---|---|---|"]
    gap_lines = []
    for key in sorted(results):
        ds, mode, solver = key.split("|")
        r = results[key]
        if "error" in r:
            lines.append(f"| {ds} | {mode} | {solver} | failed: {r['error'][:60]} | | | | |")
            continue
        lines.append(f"| {ds} | {mode} | {solver} | {r['p68']:.3f} | {r['p95']:.3f} | {r['p99']:.3f} | "
                     f"{r['max']:.3f} | {r['cpu_s']:.0f} |")
        if "gap_max" in r and r["gap_max"] is not None:
            gap_lines.append(f"| {mode} | {solver} | {r['n_gap_epochs']} | {r['gap_p95']:.3f} | {r['gap_max']:.3f} | "
                             f"{r['outside_gap_p95']:.3f} |")
    if gap_lines:
        lines += ["", f"ucr + synthesised IMU, {GAP_LEN_S:.0f} s GNSS outages every {GAP_PERIOD_S:.0f} s from "
                  f"{GAP_FIRST_S:.0f} s: horizontal error inside the outages [m] (target max < 3 m)", "",
                  "| mode | solver | epochs in gaps | p95 in gaps | max in gaps | p95 outside |", "|---|---|---|---|---|---|"]
        lines += gap_lines
    return "\n".join(lines)


def main() -> None:
    global GAP_FIRST_S, GAP_PERIOD_S, GAP_LEN_S
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/fgo_side_by_side"))
    ap.add_argument("--span", type=float, default=600.0)
    ap.add_argument("--datasets", default="urban,ucr,ucr-imu,ucr-imu-gaps")
    ap.add_argument("--solvers", default="ekf,isam2,batch")
    ap.add_argument("--modes", default=None, help="restrict to these modes (comma separated)")
    ap.add_argument("--urban-seed", type=int, default=5)
    ap.add_argument("--gaps", default=None, metavar="FIRST,PERIOD,LEN",
                    help=f"outage schedule of ucr-imu-gaps [s] (default {GAP_FIRST_S:.0f},{GAP_PERIOD_S:.0f},"
                         f"{GAP_LEN_S:.0f}); results are cached per schedule only through --results")
    ap.add_argument("--results", type=Path, default=None, help="JSON cache (default WORK/results.json)")
    ap.add_argument("--rerun", action="store_true", help="repeat runs found in the results file")
    ap.add_argument("--table-only", action="store_true")
    args = ap.parse_args()
    if args.gaps:
        GAP_FIRST_S, GAP_PERIOD_S, GAP_LEN_S = (float(v) for v in args.gaps.split(","))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    res_path = args.results or (args.work / "results.json")
    results = json.loads(res_path.read_text()) if res_path.exists() else {}
    if not args.table_only:
        want_modes = None if args.modes is None else set(args.modes.split(","))
        for ds in args.datasets.split(","):
            cells = [(m, s) for m in MODES[ds] for s in args.solvers.split(",")
                     if (want_modes is None or m in want_modes)
                     and (args.rerun or f"{ds}|{m}|{s}" not in results)]
            if not cells:
                continue
            cfg_path = prepare(ds, args.work, args.span, args.urban_seed)
            camp = load_span(cfg_path, ds, args.span)
            for mode, solver in cells:
                r = run_one(camp, ds, mode, solver)
                r["t_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
                results[f"{ds}|{mode}|{solver}"] = r
                res_path.parent.mkdir(parents=True, exist_ok=True)
                res_path.write_text(json.dumps(results, indent=1))
                print(f"{ds:13s} {mode:14s} {solver:6s} " + (r["error"] if "error" in r else
                      f"p68 {r['p68']:.3f} p95 {r['p95']:.3f} p99 {r['p99']:.3f} max {r['max']:.3f} "
                      f"cpu {r['cpu_s']:.0f} s wall {r['wall_s']:.0f} s"
                      + (f"  gaps: max {r['gap_max']:.3f} p95 {r['gap_p95']:.3f} each {r.get('gap_max_each')}"
                         if r.get("gap_max") is not None else "")), flush=True)
    print()
    print(table(results, args.span))


if __name__ == "__main__":
    main()
