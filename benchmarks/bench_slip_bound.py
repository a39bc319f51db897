"""Exact cycle-slip repairs against what an oracle could repair, per slip class (issue #6's 95 % target).

Run: ``cd /work/main && python3 benchmarks/bench_slip_bound.py DIR [DIR ...] [--delayed S] [--unaided]`` with
``fgo-nav simulate`` folders (e.g. ``/tmp/s4rep/sim/urban-canyon_0``; ``--sim-dir D --seeds 0,1`` simulates 600-s
urban-canyon and suburban campaigns into D first, reusing folders that exist). The detector runs as in
:func:`fgo_nav.slip_report.run_on_simulation` (truth position + 1 m, inertial prediction = true displacement + 3 cm
per axis unless ``--unaided``); the campaign is re-simulated to recover the excess path of the reflections
(:mod:`fgo_nav.sim.slip_oracle`; ``--oracle-pred S``: the oracle estimates the displacement from the continuous
phases plus a prediction of S m per axis instead of knowing it). For the detected slips on epochs with >= 5 slip-free satellites it prints per
class the count, how many a generous oracle could repair at the detector's success-rate standard (0.999), and how
many the detector repaired exactly (per epoch, and with the delayed repairs when ``--delayed`` is on), and the
oracle's expected exact repairs when its wrong integers may use the acceptance's whole 0.5 % budget; and the same
counts on the phases the estimators use (C/N0 at or above ``[gnss] cn0_mask_dbhz`` at both epochs).
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fgo_nav.cycle_slip import CycleSlipParams  # noqa: E402
from fgo_nav.records import ARC_CONTINUE  # noqa: E402
from fgo_nav.sim import slip_oracle  # noqa: E402
from fgo_nav.slip_report import run_on_simulation  # noqa: E402


def one(d: Path, delayed_s: float, aided: bool, pred_sigma_m: float | None = None) -> dict:
    params = CycleSlipParams(inertial_aiding=aided, delayed_repair_s=delayed_s)
    details: list = []
    rep, _stats = run_on_simulation(d, aided=aided, params=params, details=details)
    truth = slip_oracle.resimulate(d)
    t_tag = truth.result.rover.t_tag_gps_s
    t0 = float(t_tag[0])
    dt = float(t_tag[1] - t_tag[0])
    band = truth.result.params.frequencies[0]
    ge5 = [r for r in details if r["truth"] != 0 and r["n_clean"] >= 5 and r["key"][1] == band
           and not (r["action"] == ARC_CONTINUE and r["slip"] == 0.0)]
    slips = [{"sat": r["key"][0], "k": round((r["t"] - t0) / dt), "k0": round((r["t_prev"] - t0) / dt)} for r in ge5]
    classes = slip_oracle.bound(truth, slips, pred_sigma_m=pred_sigma_m)
    table = {c: [0, 0, 0, 0] for c in slip_oracle.CLASSES}
    # the phases the estimators use: C/N0 at or above [gnss] cn0_mask_dbhz at both epochs of the interval
    from fgo_nav.config import load_config

    mask = load_config(d / "config.toml").gnss.cn0_mask_dbhz
    cn0 = truth.result.rover.cn0_dbhz[..., 0]
    si = {s: i for i, s in enumerate(truth.result.rover.sats)}
    used = [0, 0, 0, 0]
    for r, c, s in zip(ge5, classes, slips):
        exact = r["action"] == ARC_CONTINUE and r["slip"] == r["truth"]
        if min(cn0[s["k0"], si[s["sat"]]], cn0[s["k"], si[s["sat"]]]) >= mask:
            used[0] += 1
            used[1] += c["repairable"]
            used[2] += exact
            used[3] += exact or (r["delayed"] is not None and r["delayed"] == r["truth"])
    for r, c in zip(ge5, classes):
        exact = r["action"] == ARC_CONTINUE and r["slip"] == r["truth"]
        row = table[c["cls"]]
        row[0] += 1
        row[1] += c["repairable"]
        row[2] += exact
        row[3] += exact or (r["delayed"] is not None and r["delayed"] == r["truth"])
    n = sum(v[0] for v in table.values())
    print(f"{d.name} ({'aided' if aided else 'unaided'}{', delayed %g s' % delayed_s if delayed_s else ''}): "
          f"{n} detected on >= 5 slip-free (report: {rep['ge5_detected']}); oracle displacement "
          f"{'exact' if pred_sigma_m is None else 'from the continuous phases + %g m prediction' % pred_sigma_m}")
    print(f"   {'class':18s} {'n':>5s} {'oracle':>7s} {'exact':>6s} {'+delayed':>9s}")
    for c, v in table.items():
        if v[0]:
            print(f"   {c:18s} {v[0]:5d} {v[1]:7d} {v[2]:6d} {v[3]:9d}")
    tot = [sum(v[i] for v in table.values()) for i in range(4)]
    if n:
        budget = slip_oracle.budget_bound([c["success"] for c in classes], n)
        print(f"   {'all':18s} {tot[0]:5d} {tot[1]:7d} {tot[2]:6d} {tot[3]:9d}   oracle bound {100 * tot[1] / n:.1f} % "
              f"(with a 0.5 % wrong budget {100 * budget / n:.1f} %), exact {100 * tot[2] / n:.1f} % "
              f"(+delayed {100 * tot[3] / n:.1f} %), wrong {rep['ge5_repaired_wrong']}")
        print(f"   {'used phases':18s} {used[0]:5d} {used[1]:7d} {used[2]:6d} {used[3]:9d}   (C/N0 >= {mask:g} dB-Hz at "
              "both epochs: the phases the estimators use)")
    else:
        budget = 0.0
    return {"n": n, "oracle": tot[1], "budget": budget, "exact": tot[2], "combined": tot[3], "used": used}


def main(argv: list) -> None:
    delayed = float(argv[argv.index("--delayed") + 1]) if "--delayed" in argv else 0.0
    aided = "--unaided" not in argv
    pred = float(argv[argv.index("--oracle-pred") + 1]) if "--oracle-pred" in argv else None
    dirs = [Path(a) for a in argv if not a.startswith("--") and Path(a).is_dir() and (Path(a) / "config.toml").exists()]
    if "--sim-dir" in argv:
        from fgo_nav.sim.campaign import simulate_campaign

        root = Path(argv[argv.index("--sim-dir") + 1])
        seeds = [int(s) for s in argv[argv.index("--seeds") + 1].split(",")] if "--seeds" in argv else [0, 1]
        for scen in ("urban-canyon", "suburban"):
            for seed in seeds:
                d = root / f"{scen}_{seed}"
                if not (d / "config.toml").exists():
                    simulate_campaign(d, scenario=scen, seed=seed, duration_s=600.0)
                dirs.append(d)
    if not dirs:
        sys.exit(__doc__)
    for d in dirs:
        one(d, delayed, aided, pred)


if __name__ == "__main__":
    main(sys.argv[1:])
