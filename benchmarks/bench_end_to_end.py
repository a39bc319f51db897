"""End-to-end benchmark of ``fgo-nav run`` (issue 4: a 1-h campaign at 1 Hz, 100-Hz IMU, ~20 satellites,
float-rtk-ins with vehicle constraints and the batch solver in under 30 s on the 2-core machine).

Each repetition runs in a fresh Python process (as ``fgo-nav run`` would: nothing cached) that times the imports
and then :func:`fgo_nav.pipeline.run` with every stage wrapped, wall and CPU (``time.process_time``, all threads of
the process) separately:

* load_campaign: rover obs, base obs, nav, pairing (``build_epochs``), IMU, reference/truth, the rest;
* solve: the initialiser (``spp.solve_dgnss``/``solve_standalone``), the estimator (``graph.solve_graph`` with its
  ``stats["timing_s"]`` CPU split, or the EKF), the events.csv scoring of the slip decisions, the rest;
* write_results: metrics (``evaluate``), plots, the rest (solution files);
* run_other: what ``run`` does outside those (the row-by-row writer of the forward pass, ...);
* the CPU of the child processes (``os.times``: the slip-detector prefetch worker, the forked initialiser, the
  METIS ordering), printed apart: they run on the second core.

The wrappers replace module attributes, so they time the code path the pipeline really takes. For the batch
solver the NHC outer-loop rounds and LM iterations of each run are printed too (``stats["nhc_rounds"]``). The figures of
the repetitions are reduced to medians (per stage). Usage::

    python3 benchmarks/bench_end_to_end.py [--campaign /tmp/lead/os1h] [--config config_gej.toml] [--repeat 3]
        [--mode float-rtk-ins] [--solver batch] [--batch-forward fixed-lag|ekf|both] [--batch-workers 1|2|both]
        [--no-plots]
        [--profile FILE] [--json FILE]

``--batch-workers`` sets ``[solver] batch_workers`` (2: the forward pass split over two processes, 1: one; ``both``
alternates them like ``--batch-forward both``; the split's child is reported with the other child processes).
``--batch-forward`` sets ``[solver] batch_forward`` (the batch's forward pass, default the configuration's);
``both`` alternates the two in the repetitions (fixed-lag, ekf, fixed-lag, ... : the same machine conditions
for both sides) and prints the medians of each side.

Without the campaign directory the 1-h open-sky campaign is simulated there first (seed 0) and a configuration
restricted to G/E/J (18 satellites an epoch) is written beside it. The machine is shared: quote the CPU column,
the wall column is inflated by the other processes (the line "machine load" says how busy it was).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CAMPAIGN = Path("/tmp/lead/os1h")
DEFAULT_CONFIG = "config_gej.toml"

# (stage name, module, attribute): wrapped in the child; nested stages are reported under their parents
_WRAPPED = [
    ("load_campaign", "fgo_nav.pipeline", "load_campaign"),
    ("load.nav", "fgo_nav.io.rinex_nav", "read_rinex_nav"),
    ("load.pairing", "fgo_nav.pipeline", "build_epochs"),
    ("load.imu", "fgo_nav.io.imu", "load_imu"),
    ("load.reference", "fgo_nav.io.reference", "load_reference"),
    ("solve", "fgo_nav.pipeline", "solve"),
    ("solve.initialiser", "fgo_nav.estimators.spp", "solve_dgnss"),
    ("solve.initialiser", "fgo_nav.estimators.spp", "solve_standalone"),
    ("solve.estimator", "fgo_nav.estimators.graph", "solve_graph"),
    ("solve.estimator", "fgo_nav.estimators.ekf", "solve_campaign"),
    ("solve.events", "fgo_nav.slip_report", "evaluate_against_events"),
    ("write_results", "fgo_nav.pipeline", "write_results"),
    ("write.metrics", "fgo_nav.evaluate", "evaluate"),
    ("write.plots", "fgo_nav.plots", "plot_solution"),
]

ORDER = ["imports", "run", "load_campaign", "load.rover_obs", "load.base_obs", "load.nav", "load.pairing",
         "load.imu", "load.reference", "load.other", "solve", "solve.initialiser", "solve.estimator",
         "solve.events", "solve.other", "write_results", "write.metrics", "write.plots", "write.other", "run_other"]


# --------------------------------------------------------------------------------------------------
# child: one instrumented run
def _child(a) -> dict:
    t0w, t0c = time.perf_counter(), time.process_time()
    import importlib

    import numpy  # noqa: F401

    import fgo_nav.estimators.graph  # noqa: F401  (gtsam: imported by any graph run)
    from fgo_nav import pipeline
    from fgo_nav.config import load_config
    imports = (time.perf_counter() - t0w, time.process_time() - t0c)

    acc: dict[str, list[float]] = {}
    extra: dict = {}
    cfg = load_config(a.config)
    obs_names = {}
    if cfg.inputs.rover_obs is not None:
        obs_names[str(cfg.inputs.rover_obs)] = "load.rover_obs"
    if cfg.inputs.base_obs is not None:
        obs_names[str(cfg.inputs.base_obs)] = "load.base_obs"

    def add(name, w, c):
        s = acc.setdefault(name, [0.0, 0.0])
        s[0] += w
        s[1] += c

    def wrap(name, fn):
        def timed(*args, **kw):
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                res = fn(*args, **kw)
            finally:
                add(name, time.perf_counter() - w0, time.process_time() - c0)
            if name == "solve.estimator" and hasattr(res, "stats"):
                extra["timing_s"] = dict(res.stats.get("timing_s", {}) or {})
                extra["n_epochs"] = len(res.t_gps_s)
                # the batch's NHC outer loop: rounds and LM iterations (GN steps count 1)
                for k in ("nhc_rounds", "lm_iterations", "batch_converged", "batch_split"):
                    if k in res.stats:
                        extra[k] = res.stats[k]
            if name == "load_campaign":
                extra["load_s"] = dict(res.load_s)
                extra["n_rover_epochs"] = len(res.epochs)
                extra["mean_channels"] = float(sum(g.n for g in res.epochs) / max(len(res.epochs), 1))
            return res
        timed.__wrapped__ = fn
        return timed

    def wrap_obs(fn):
        def timed(path, *args, **kw):
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                return fn(path, *args, **kw)
            finally:
                add(obs_names.get(str(path), "load.obs_other"), time.perf_counter() - w0, time.process_time() - c0)
        return timed

    for name, mod, attr in _WRAPPED:
        try:
            m = importlib.import_module(mod)
        except ImportError:
            continue
        if hasattr(m, attr):
            setattr(m, attr, wrap(name, getattr(m, attr)))
    from fgo_nav.io import rinex_obs
    rinex_obs.read_rinex_obs = wrap_obs(rinex_obs.read_rinex_obs)

    import dataclasses

    # Config and its sections are frozen dataclasses: replace the section
    if a.no_plots:
        object.__setattr__(cfg, "output", dataclasses.replace(cfg.output, plots=False))
    if a.batch_forward:
        object.__setattr__(cfg, "solver", dataclasses.replace(cfg.solver, batch_forward=a.batch_forward))
    if a.batch_workers:
        object.__setattr__(cfg, "solver", dataclasses.replace(cfg.solver, batch_workers=int(a.batch_workers)))
    with tempfile.TemporaryDirectory(prefix="bench_e2e_") as out:
        w0, c0 = time.perf_counter(), time.process_time()
        job = (lambda: _load_and_initialise(pipeline, cfg, a.mode)) if a.load_only else (
            lambda: pipeline.run(cfg, Path(out), mode=a.mode, solver=a.solver))
        if a.profile:
            import cProfile

            prof = cProfile.Profile()
            prof.enable()
            res = job()
            prof.disable()
            prof.dump_stats(a.profile)
        else:
            res = job()
        add("run", time.perf_counter() - w0, time.process_time() - c0)
        # CPU of the reaped child processes (slip-detector prefetch, forked initialiser, METIS ordering): on the
        # second core, not in the process_time column
        ct = os.times()
        extra["children_cpu_s"] = ct.children_user + ct.children_system
        h = (getattr(res, "metrics", None) or {}).get("horizontal_error_m", {})
        for q in ("p50", "p68", "p95", "p99"):
            extra[f"h_{q}_m"] = h.get(q)
    acc["imports"] = list(imports)

    def rest(parent, children):
        if parent in acc:
            acc[_other(parent)] = [acc[parent][k] - sum(acc.get(c, [0.0, 0.0])[k] for c in children) for k in (0, 1)]

    rest("load_campaign", [s for s in acc if s.startswith("load.")])
    rest("solve", [s for s in acc if s.startswith("solve.")])
    rest("write_results", [s for s in acc if s.startswith("write.")])
    parts = ("load_campaign", "solve", "write_results") + (() if "solve" in acc else ("solve.initialiser",))
    acc["run_other"] = [acc["run"][k] - sum(acc.get(s, [0.0, 0.0])[k] for s in parts) for k in (0, 1)]
    return {"stages": acc, **extra}


def _load_and_initialise(pipeline, cfg, mode):
    """What :func:`fgo_nav.pipeline.run` does before the estimator: load the campaign (same options) and run the
    graph's initialiser (``--load-only``)."""
    from fgo_nav.config import MODES_WITH_BASE, MODES_WITH_IMU
    from fgo_nav.estimators import spp

    mode = mode or cfg.solver.mode
    camp = pipeline.load_campaign(cfg, need_base=mode in MODES_WITH_BASE or cfg.inputs.base_obs is not None,
                                  need_imu=mode in MODES_WITH_IMU or mode in ("standalone", "dgnss"))
    sp = pipeline.spp_params(cfg)
    if cfg.solver.initializer == "dgnss" and any(g.has_base for g in camp.epochs):
        spp.solve_dgnss(camp.epochs, sp)
    else:
        spp.solve_standalone(camp.epochs, sp)
    return camp


def _other(parent: str) -> str:
    return {"load_campaign": "load.other", "solve": "solve.other", "write_results": "write.other"}[parent]


# --------------------------------------------------------------------------------------------------
# parent
def _ensure_campaign(campaign: Path, config_name: str) -> Path:
    cfg_path = campaign / config_name
    if cfg_path.exists():
        return cfg_path
    if not (campaign / "config.toml").exists():
        print(f"simulating the 1-h open-sky campaign (seed 0) in {campaign} ...", flush=True)
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        subprocess.run([sys.executable, "-m", "fgo_nav.cli", "simulate", "--scenario", "open-sky", "--seed", "0",
                        "--duration", "3600", "--out", str(campaign)], check=True, env=env, cwd=str(REPO))
    text = (campaign / "config.toml").read_text()
    text, n = re.subn(r"(?m)^systems\s*=.*$", 'systems = ["G", "E", "J"]', text, count=1)
    if not n:
        raise SystemExit(f"{campaign / 'config.toml'}: no [gnss] systems line to restrict")
    cfg_path.write_text(text)
    return cfg_path


def _run_child(a, cfg_path: Path, profile: str | None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--config", str(cfg_path)]
    for opt, val in (("--mode", a.mode), ("--solver", a.solver), ("--profile", profile),
                     ("--batch-forward", a.batch_forward), ("--batch-workers", a.batch_workers)):
        if val:
            cmd += [opt, val]
    for flag, on in (("--no-plots", a.no_plots), ("--load-only", a.load_only)):
        if on:
            cmd.append(flag)
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(cfg_path.parent), check=False)
    if out.returncode != 0:
        sys.stderr.write(out.stderr)
        raise SystemExit(f"child run failed ({out.returncode})")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _load_avg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--campaign", type=Path, default=DEFAULT_CAMPAIGN)
    ap.add_argument("--config", default=None, help=f"configuration (default CAMPAIGN/{DEFAULT_CONFIG})")
    ap.add_argument("--repeat", type=int, default=1, help="runs, each in a fresh process; medians are printed")
    ap.add_argument("--mode", default=None, help="default: the configuration's [solver] mode")
    ap.add_argument("--solver", default=None, help="default: the configuration's [solver] kind")
    ap.add_argument("--batch-forward", default=None, choices=("fixed-lag", "ekf", "both"),
                    help="[solver] batch_forward (default: the configuration's); both: alternate the two")
    ap.add_argument("--batch-workers", default=None, choices=("1", "2", "both"),
                    help="[solver] batch_workers (default: the configuration's); both: alternate the two")
    ap.add_argument("--no-plots", action="store_true", help="skip the plots even if the configuration asks")
    ap.add_argument("--load-only", action="store_true",
                    help="only load_campaign and the initialiser (no estimator, nothing written)")
    ap.add_argument("--profile", default=None, help="cProfile the run (the first repetition) into FILE")
    ap.add_argument("--json", default=None, help="also write the per-run figures and medians to FILE")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        sys.path.insert(0, str(REPO))
        print(json.dumps(_child(a)))
        return
    cfg_path = Path(a.config) if a.config else _ensure_campaign(a.campaign, DEFAULT_CONFIG)
    if not cfg_path.is_absolute() and not cfg_path.exists():
        cfg_path = a.campaign / cfg_path
    cfg_path = cfg_path.resolve()
    print(f"config {cfg_path}; mode {a.mode or '(config)'}, solver {a.solver or '(config)'}, batch forward "
          f"{a.batch_forward or '(config)'}; {a.repeat} run(s), each in a fresh process; machine load before: "
          f"{_load_avg()}", flush=True)
    if a.batch_forward == "both" and a.batch_workers == "both":
        raise SystemExit("--batch-forward both and --batch-workers both: one comparison at a time")
    side_key = "batch_workers" if a.batch_workers == "both" else "batch_forward"
    sides = (["fixed-lag", "ekf"] if a.batch_forward == "both" else ["1", "2"] if a.batch_workers == "both"
             else [getattr(a, side_key)])
    by_side: dict = {sd: [] for sd in sides}
    for i in range(a.repeat):
        for sd in sides:
            r = _run_child(argparse.Namespace(**{**vars(a), side_key: sd}), cfg_path,
                           a.profile if i == 0 and sd == sides[0] else None)
            by_side[sd].append(r)
            st = r["stages"]
            print(f"  run {i + 1}{' (' + sd + ')' if len(sides) > 1 else ''}: total wall "
                  f"{st['run'][0] + st['imports'][0]:.2f} s, CPU {st['run'][1] + st['imports'][1]:.2f} s (load "
                  f"{st['load_campaign'][1]:.2f}, solve {st.get('solve', [0.0, 0.0])[1]:.2f} CPU s)", flush=True)
    meds = {}
    for sd in sides:
        if len(sides) > 1:
            print(f"\n=== {side_key.replace('_', ' ')} {sd}")
        meds[sd] = _report(by_side[sd])
    if a.profile:
        print(f"profile of run 1 in {a.profile}")
    if a.json:
        out = {"config": str(cfg_path), "runs": by_side[sides[0]], "medians": meds[sides[0]]}
        if len(sides) > 1:
            out = {"config": str(cfg_path), "sides": {sd: {"runs": by_side[sd], "medians": meds[sd]} for sd in sides}}
        Path(a.json).write_text(json.dumps(out, indent=1))


def _report(runs: list) -> dict:
    """Print the medians of ``runs`` (one configuration); returns them."""
    names = [n for n in ORDER if any(n in r["stages"] for r in runs)]
    names += sorted({n for r in runs for n in r["stages"]} - set(names))
    med = {n: [statistics.median(r["stages"][n][k] for r in runs if n in r["stages"]) for k in (0, 1)]
           for n in names}
    tot = [med["imports"][k] + med["run"][k] for k in (0, 1)]
    print(f"\nmedians of {len(runs)} run(s) [s]       wall      CPU")
    print(f"{'END TO END (imports + run)':30s} {tot[0]:8.2f} {tot[1]:8.2f}")
    for n in names:
        indent = "    " if "." in n else ""
        print(f"{indent + n:30s} {med[n][0]:8.2f} {med[n][1]:8.2f}")
    timing = [r.get("timing_s") for r in runs if r.get("timing_s")]
    if timing:
        keys = list(timing[0])
        print("solve_graph stats['timing_s'] (CPU, medians): " + ", ".join(
            f"{k} {statistics.median(t.get(k, 0.0) for t in timing):.2f}" for k in keys
            if isinstance(timing[0][k], (int, float))))
    kids = [r["children_cpu_s"] for r in runs if r.get("children_cpu_s") is not None]
    if kids:
        print(f"child processes (slip-detector prefetch, forked initialiser, METIS), CPU median "
              f"{statistics.median(kids):.2f} s: on the second core, not in the CPU column")
    r0 = runs[0]
    if r0.get("batch_split"):
        bs = r0["batch_split"]
        print(f"batch split (run 1): used {bs.get('used')}, junction epoch {bs.get('split_epoch')}, warm-up "
              f"{bs.get('warmup_epochs')} epochs, arcs tied {bs.get('tied_arcs')}, child CPU "
              f"{bs.get('child_cpu_s', 0.0):.2f} s ({', '.join(f'{k} {v:.2f}' for k, v in bs.get('child_timing_s', {}).items())})"
              + (f"; not used: {bs['reason']}" if bs.get("reason") else ""))
    if "nhc_rounds" in r0:
        print("batch NHC rounds per run: " + ", ".join(str(r.get("nhc_rounds")) for r in runs)
              + "; LM iterations: " + ", ".join(str(r.get("lm_iterations")) for r in runs))
    print(f"epochs {r0.get('n_rover_epochs')}, mean channels/epoch {r0.get('mean_channels', 0):.1f}; "
          f"horizontal error (run 1) p50 {r0.get('h_p50_m')}, p68 {r0.get('h_p68_m')}, p95 {r0.get('h_p95_m')}, p99 "
          f"{r0.get('h_p99_m')} m; machine load after: {_load_avg()}")
    return med


if __name__ == "__main__":
    main()
