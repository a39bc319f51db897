"""Stops in the factor graph (issue 5 item 4): state representation, graph size, and ambiguity health.

On a simulated campaign with stops (``fgo_nav.sim``, truth ambiguities in ``ambiguities.csv``), runs
float-rtk-ins with each solver (batch, isam2, fixed-lag, ekf) and each ``[constraints] stop_states``
(``per-epoch``: one pose/velocity/bias per epoch tied by the IMU factor + ZUPT/ZARU; ``tied``: own states, zero-
motion ties instead of the IMU factor; ``shared``: one pose/velocity/bias state for the whole stop), and prints

- the graph size (pose/velocity/bias variables, new values and factors added by the epochs) and CPU time,
- per truth stop, the error of the float DD ambiguities against the truth (RMS over the DDs of an epoch,
  median over the epochs of a window) before the stop (5 epochs), at its end (its last 5 epochs) and after it
  (10 epochs), with the largest per-DD growth from before to the end of the stop,
- the horizontal position error over the 10 s after the stop,
- the stop detector's wrong stationary epochs (against the truth antenna speed < 1 mm/s, ``--truth-speed``)
  with and without the Doppler confirmation (``[constraints] immobility_doppler``); ``--immobility`` overrides
  detector settings for both solvers (the detector before session 4:
  ``--immobility edge_method=median,start_forward_window=false,edge_floor_mps=0.003``).

Online solvers report the estimate at each epoch (filtered); batch the smoothed per-arc values.

Run::

    PYTHONPATH=. python3 benchmarks/bench_stops.py [--scenario suburban --seed 5 --duration 300]
        [--solvers batch,isam2,fixed-lag,ekf] [--stop-states per-epoch,shared] [--slips lli-only]
        [--doppler] [--truth-speed 1e-3] [--immobility KEY=VALUE,...]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fgo_nav.config import load_config  # noqa: E402
from fgo_nav.estimators.fixing import load_truth_ambiguities, truth_dd  # noqa: E402
from fgo_nav.evaluate import horizontal_errors  # noqa: E402
from fgo_nav.immobility import flags_from_stops  # noqa: E402
from fgo_nav.pipeline import load_campaign, solve  # noqa: E402

MODE = "float-rtk-ins"


class AmbiguityRecorder:
    """``on_epoch`` callback asking the estimators for their float SD ambiguities (``wants_ambiguities``)."""

    wants_ambiguities = True

    def __init__(self):
        self.rows: list[dict] = []

    def __call__(self, i, row):
        self.rows.append(row)


def simulate(out_dir: Path, scenario: str, seed: int, duration_s: float, **overrides) -> Path:
    """Simulate (once: reused when ``out_dir`` holds a config) and return the config path."""
    from fgo_nav.sim.campaign import simulate_campaign

    cfg = out_dir / "config.toml"
    if not cfg.exists():
        simulate_campaign(out_dir, scenario, seed, duration_s, **overrides)
    return cfg


def with_options(camp, slips=None, **constraints):
    """The campaign with a modified config (``[constraints]`` keys, ``[cycle_slip] method``)."""
    cfg = camp.cfg
    cfg = dataclasses.replace(cfg, constraints=dataclasses.replace(cfg.constraints, **constraints))
    if slips is not None:
        cfg = dataclasses.replace(cfg, cycle_slip=dataclasses.replace(cfg.cycle_slip, method=slips))
    return dataclasses.replace(camp, cfg=cfg)


def load(cfg_path: Path, systems=("G", "E", "C", "J")):
    """The campaign of a simulated config, read with these systems only (GLONASS stays float in metres)."""
    cfg = load_config(cfg_path)
    cfg = dataclasses.replace(cfg, gnss=dataclasses.replace(cfg.gnss, systems=tuple(systems)))
    return load_campaign(cfg, need_base=True, need_imu=True)


def truth_stops(cfg_path: Path, min_s: float = 10.0, after_start_s: float = 20.0, speed_mps: float = 1e-3):
    """Truth stops (t_start, t_end) [s] of at least ``min_s``, leaving out the one at the start, and the
    per-epoch (times, stationary) arrays. Stationary: antenna speed below ``speed_mps`` (1 mm/s) in ``truth.csv``.

    The ``stationary`` column of truth_gnss.csv is not used: it asks for ``speed == 0.0`` exactly, and the
    simulator's speed after a stop is a running sum of its acceleration pulses that round-off leaves at
    3.6e-15 m/s in most stops (suburban seed 7: 4 of its 5 stops, 106 stop epochs, are not marked stationary;
    the yaw rate is exactly zero there). ``speed_mps=1e-6`` (``--truth-speed``) is the simulator's own stop,
    the planned stop interval (``truth.csv`` prints its speed as 0.000000): stricter than 1 mm/s, it also
    counts the last 0.2-0.7 s of creep below 1 mm/s at each end as moving."""
    d = np.genfromtxt(cfg_path.parent / "truth.csv", delimiter=",", names=True)
    t = np.asarray(d["t_gps_s"], float)
    speed = np.sqrt(d["vel_e_mps"] ** 2 + d["vel_n_mps"] ** 2 + d["vel_u_mps"] ** 2)
    st = speed < speed_mps
    out = []
    dd = np.diff(np.concatenate([[0], st.astype(int), [0]]))
    for a, b in zip(np.flatnonzero(dd == 1), np.flatnonzero(dd == -1) - 1):
        if t[b] - t[a] >= min_s and t[a] > t[0] + after_start_s:
            out.append((float(t[a]), float(t[b])))
    return out, t, st


def dd_errors(rows, truth, batch_values=None) -> tuple[np.ndarray, list[dict]]:
    """Per epoch: {(ref, sat, band): DD estimate - truth [cycles]}, with the epoch's reference satellites.

    ``batch_values``: {key: smoothed SD value} of a batch solution (the epoch's keys from its forward pass)."""
    times, out = [], []
    for row in rows:
        t = float(row["t_gps_s"])
        amb = row.get("ambiguities", {})
        if batch_values is not None:
            amb = {ch: batch_values[k] for ch, k in row.get("ambiguity_keys", {}).items() if k in batch_values}
        errs = {}
        for (system, band), ref in row.get("ambiguity_refs", {}).items():
            if (ref, band) not in amb:
                continue
            for (sat, b2), val in amb.items():
                if b2 != band or sat == ref or sat[0] != system:
                    continue
                tr = truth_dd(truth, ref, sat, band, t)
                if tr is not None:
                    errs[(ref, sat, band)] = val - amb[(ref, band)] - tr
        times.append(t)
        out.append(errs)
    return np.array(times), out


# a DD error beyond this is a wrong slip repair or arc handling (counted apart), not float-estimate health
GROSS_CYC = 5.0


def _window_stat(times, errs, t0, t1):
    """Median over epochs in [t0, t1] of the RMS DD error of the epoch [cycles] (NaN without DDs), DDs with a
    gross error (> ``GROSS_CYC``) left out."""
    v = []
    for t, e in zip(times, errs):
        x = np.array([a for a in e.values() if abs(a) <= GROSS_CYC])
        if t0 <= t <= t1 and x.size:
            v.append(np.sqrt(np.mean(x * x)))
    return float(np.median(v)) if v else float("nan")


def _gross(times, errs, t0, t1) -> int:
    """Largest number of DDs with a gross error at one epoch of [t0, t1]."""
    return max([sum(abs(a) > GROSS_CYC for a in e.values()) for t, e in zip(times, errs) if t0 <= t <= t1] or [0])


def _growth(times, errs, ts, te):
    """(largest |DD error| growth of one DD, RMS of the DD error changes) from the last epoch before the stop to
    the stop's last epoch, over the DDs (same reference and satellite) present at both [cycles]."""
    before = [e for t, e in zip(times, errs) if ts - 3.5 <= t < ts]
    end = [e for t, e in zip(times, errs) if te - 2.5 <= t <= te]
    if not before or not end:
        return float("nan"), float("nan")
    g, ch = 0.0, []
    for k in set(before[-1]) & set(end[-1]):
        if abs(before[-1][k]) <= GROSS_CYC and abs(end[-1][k]) <= GROSS_CYC:
            g = max(g, abs(end[-1][k]) - abs(before[-1][k]))
            ch.append(end[-1][k] - before[-1][k])
    return float(g), (float(np.sqrt(np.mean(np.square(ch)))) if ch else float("nan"))


def stop_report(sol, rows, truth_amb, stops, reference, batch_values=None) -> list[dict]:
    """Ambiguity and position errors around each stop (see module docstring)."""
    times, errs = dd_errors(rows, truth_amb, batch_values)
    matched = horizontal_errors(sol, reference)
    out = []
    for ts, te in stops:
        r = {"stop": (ts, te), "dd_before": _window_stat(times, errs, ts - 5.5, ts - 0.5),
             "dd_end": _window_stat(times, errs, te - 4.5, te),
             "dd_after": _window_stat(times, errs, te + 0.5, te + 10.5),
             "dd_gross": _gross(times, errs, ts - 5.5, te + 10.5)}
        r["dd_growth_max"], r["dd_change_rms"] = _growth(times, errs, ts, te)
        h = matched.horizontal_m[(matched.t_gps_s > te + 0.5) & (matched.t_gps_s <= te + 10.5)]
        r["h_after_m"] = float(np.mean(h)) if len(h) else float("nan")
        out.append(r)
    return out


def wrong_stationary(flags, t_truth, st_truth, epoch_times) -> tuple[float, int, int]:
    """(share of wrong epochs, false, missed) of a detector's per-epoch flags against the truth."""
    te = np.asarray(epoch_times, float)
    j = np.clip(np.searchsorted(t_truth, te), 0, len(t_truth) - 1)
    truth = st_truth[j] & (np.abs(t_truth[j] - te) < 0.05)
    flag = np.asarray(flags, bool)
    return float(np.mean(flag != truth)), int(np.sum(flag & ~truth)), int(np.sum(~flag & truth))


def run_one(camp, solver: str):
    """One solve with the ambiguity recorder; returns (solution, rows, CPU s)."""
    rec = AmbiguityRecorder()
    c0 = time.process_time()
    sol = solve(camp, MODE, solver, on_epoch=rec)
    return sol, rec.rows, time.process_time() - c0


def graph_size(rows) -> dict:
    """Pose/velocity/bias variables, new values and factors added by the epochs (graph solvers' rows)."""
    keys = {k for r in rows for k in r.get("state_keys", ())}
    return {"state_variables": len(keys), "new_values": int(sum(r.get("n_new_values", 0) for r in rows)),
            "factors": int(sum(r.get("n_factors", 0) for r in rows)),
            "gnss_rows": int(sum(r.get("n_gnss_rows", 0) for r in rows))}


def study(cfg_path: Path, solvers, stop_states, slips=None, systems=("G", "E", "C", "J"), doppler=False,
          log_fn=print, doppler_speed_mps: float = 0.2, truth_speed_mps: float = 1e-3) -> dict:
    """Every (solver, stop_states) combination on one campaign; returns {(solver, rep): result dict}."""
    camp0 = load(cfg_path, systems)
    truth_amb = load_truth_ambiguities(cfg_path.parent / "ambiguities.csv")
    stops, _, _ = truth_stops(cfg_path)
    _, t_truth, st_truth = truth_stops(cfg_path, speed_mps=truth_speed_mps)
    log_fn(f"{cfg_path.parent.name}: {len(camp0.epochs)} epochs, truth stops "
           + ", ".join(f"{a - camp0.epochs[0].t_gps_s:.0f}-{b - camp0.epochs[0].t_gps_s:.0f} s" for a, b in stops))
    results = {}
    for solver in solvers:
        for rep in (stop_states if solver != "ekf" else ("per-epoch",)):
            for dop in ((False, True) if doppler else (False,)):
                camp = with_options(camp0, slips=slips, stop_states=rep, immobility_doppler=dop,
                                    immobility_doppler_speed_mps=doppler_speed_mps)
                sol, rows, cpu = run_one(camp, solver)
                bv = sol.stats.get("batch_ambiguities") if solver == "batch" else None
                rep_rows = stop_report(sol, rows, truth_amb, stops, camp0.reference, bv)
                te = np.asarray(sol.t_gps_s, float)
                det = sol.stats.get("detected_stops") or {"stops_t_gps_s": []}
                flags = flags_from_stops(te, det["stops_t_gps_s"])
                res = {"cpu_s": cpu, "stops": rep_rows, "size": graph_size(rows),
                       "wrong_stationary": wrong_stationary(flags, t_truth, st_truth, te),
                       "timing_s": sol.stats.get("timing_s"), "fallbacks": sol.stats.get("solver_fallbacks", 0)}
                results[(solver, rep, dop)] = res
                log_fn(format_result(solver, rep, dop, res))
    return results


def format_result(solver, rep, dop, res) -> str:
    s = res["size"]
    w = res["wrong_stationary"]
    head = (f"{solver:>9} {rep:>9}{' +doppler' if dop else ''}: CPU {res['cpu_s']:.1f} s; "
            f"pose/vel/bias variables {s['state_variables']}, new values {s['new_values']}, non-GNSS factors "
            f"{s['factors']} (+{s['gnss_rows']} GNSS rows); "
            f"wrong stationary {100 * w[0]:.2f} % (false {w[1]}, missed {w[2]})"
            + (f"; {res['fallbacks']} QR fallback(s)" if res.get("fallbacks") else ""))
    lines = [head]
    for r in res["stops"]:
        a, b = r["stop"]
        lines.append(f"{'':>12}stop {b - a:.0f} s: DD error before/end/after {r['dd_before']:.3f}/{r['dd_end']:.3f}/"
                     f"{r['dd_after']:.3f} cyc, change through it RMS {r['dd_change_rms']:.3f} cyc, largest growth "
                     f"{r['dd_growth_max']:+.3f} cyc"
                     + (f" ({r['dd_gross']} DD > {GROSS_CYC:.0f} cyc left out)" if r["dd_gross"] else "") + "; "
                     f"horizontal error after {r['h_after_m']:.3f} m")
    return "\n".join(lines)


def parse_overrides(text: str) -> dict:
    """``"a=1,b=false,c=mean"`` -> {"a": 1.0, "b": False, "c": "mean"}."""
    out = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        k, _, v = item.partition("=")
        low = v.strip().lower()
        if low in ("true", "false"):
            out[k.strip()] = low == "true"
        else:
            try:
                out[k.strip()] = float(v)
            except ValueError:
                out[k.strip()] = v.strip()
    return out


def override_immobility(over: dict) -> None:
    """Make ``pipeline.vehicle_constraint_params`` (the graph provider's and the EKF's settings) return its
    ImmobilityParams with these fields replaced."""
    import fgo_nav.pipeline as pipeline

    orig = pipeline.vehicle_constraint_params

    def patched(cfg):
        vp, imm = orig(cfg)
        return vp, dataclasses.replace(imm, **over)

    pipeline.vehicle_constraint_params = patched


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="suburban")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--p-stop", type=float, default=None, help="override the simulator's stop probability")
    ap.add_argument("--solvers", default="batch,isam2,fixed-lag,ekf")
    ap.add_argument("--stop-states", default="per-epoch,shared")
    ap.add_argument("--slips", default=None, help="[cycle_slip] method (default: the campaign's, csdr)")
    ap.add_argument("--doppler", action="store_true", help="also run with the Doppler confirmation of stops")
    ap.add_argument("--doppler-speed", type=float, default=0.2, help="its threshold [m/s]")
    ap.add_argument("--truth-speed", type=float, default=1e-3,
                    help="truth stationary below this antenna speed [m/s] (1e-6: the simulator's planned stops)")
    ap.add_argument("--dir", default=None, help="campaign folder (default: a temporary one)")
    ap.add_argument("--immobility", default=None,
                    help="ImmobilityParams overrides KEY=VALUE,... for both solvers, e.g. the earlier detector: "
                         "edge_method=median,start_forward_window=false")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    if args.immobility:
        override_immobility(parse_overrides(args.immobility))
    over = {} if args.p_stop is None else {"p_stop": args.p_stop}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(args.dir) if args.dir else Path(tmp) / f"{args.scenario}_{args.seed}"
        cfg = simulate(d, args.scenario, args.seed, args.duration, **over)
        print(f"{args.scenario} seed {args.seed}, {args.duration:.0f} s, slips "
              f"{args.slips or 'campaign default'}, mode {MODE}, systems G E C J")
        study(cfg, args.solvers.split(","), args.stop_states.split(","), args.slips, doppler=args.doppler,
              doppler_speed_mps=args.doppler_speed, truth_speed_mps=args.truth_speed)


if __name__ == "__main__":
    main()
