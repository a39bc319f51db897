"""The ``fgo-nav`` command line (contract: INTERFACE.md).

User errors (:class:`fgo_nav.errors.FgoNavError`) become one message on stderr and exit status 2; results computed
before the error are still written by the commands that produce them.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

# GTSAM runs on one core here; a multi-threaded OpenBLAS next to it made small numpy solves 10-30x slower under
# load (measured by the graph and EKF work). One BLAS thread unless the user says otherwise; set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from . import __version__
from .errors import FgoNavError, RunFailed

log = logging.getLogger("fgo_nav")

EXIT_USER_ERROR = 2
EXIT_RUN_FAILED = 3
EXIT_INTERRUPTED = 130


def _add_run_args(p):
    from .config import MODES, SOLVER_KINDS

    p.add_argument("--mode", choices=MODES, help="override [solver] mode")
    p.add_argument("--solver", choices=SOLVER_KINDS + ("wls",), help="override [solver] kind")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: ./out_<config name>)")


def _print_result(res, stream=None):
    stream = stream or sys.stdout
    print(f"mode {res.solution.mode}, solver {res.solution.solver}: {len(res.solution.t_gps_s)} epochs in "
          f"{res.solution.runtime_s:.2f} s", file=stream)
    if res.metrics and res.metrics.get("horizontal_error_m", {}).get("p50") is not None:
        h = res.metrics["horizontal_error_m"]
        v = res.metrics["vertical_error_m"]
        print(f"horizontal error p50/p68/p95/p99: {h['p50']:.3f} / {h['p68']:.3f} / {h['p95']:.3f} / {h['p99']:.3f} m;"
              f" vertical p95 {v['p95']:.3f} m; availability {res.metrics['availability']:.3f}", file=stream)
    print(f"results in {res.out_dir.resolve()}", file=stream)


def cmd_run(args) -> int:
    from .config import load_config
    from .pipeline import run

    cfg = load_config(args.config)
    out = args.out or Path(f"out_{Path(args.config).stem}")
    res = run(cfg, out, mode=args.mode, solver=args.solver)
    _print_result(res)
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    res, note = run_demo(args.out)
    print(note)
    _print_result(res)
    return 0


def cmd_evaluate(args) -> int:
    from .config import ReferenceFormat
    from .evaluate import evaluate, write_metrics
    from .io.reference import read_reference

    sol = read_reference(args.solution, ReferenceFormat())
    ref = read_reference(args.reference, ReferenceFormat(), t_ref_gps_s=float(sol.t_gps_s[0]))
    m = evaluate(sol, ref, max_dt_s=args.max_dt)
    out = args.out or Path("metrics.json")
    write_metrics(out, m)
    h = m["horizontal_error_m"]
    if h.get("p50") is None:
        print(f"no solution epoch matches a reference epoch within {args.max_dt} s -> {out}")
        return 1
    print(f"{m['n_epochs']} epochs, availability {m['availability']:.3f}; horizontal p50/p68/p95/p99 "
          f"{h['p50']:.3f} / {h['p68']:.3f} / {h['p95']:.3f} / {h['p99']:.3f} m -> {out}")
    return 0


def cmd_simulate(args) -> int:
    from .sim.campaign import simulate_campaign

    files = simulate_campaign(args.out, scenario=args.scenario, seed=args.seed, duration_s=args.duration,
                              zero_noise=args.zero_noise, faults=getattr(args, "fault", None) or None)
    print(f"simulated {args.scenario} campaign ({args.duration:.0f} s, seed {args.seed}) in {Path(args.out).resolve()}")
    cfg = getattr(files, "config", None)
    if cfg:
        print(f"run it with: fgo-nav run {cfg}")
    return 0


def cmd_simulate_imu(args) -> int:
    from .config import ReferenceFormat, load_config
    from .io.reference import read_reference
    from .sim.campaign import simulate_imu_along_reference

    base = load_config(args.config) if args.config else None
    t_ref = None
    if args.gps_week is not None:
        t_ref = args.gps_week * 604800.0 + 302400.0
    elif base is not None:
        from .io.rinex_obs import read_rinex_obs

        t_ref = read_rinex_obs(base.inputs.rover_obs).epochs[0].t_gps_s  # the week of a time-of-week reference
    fmt = base.reference_format if base is not None else ReferenceFormat()
    ref = read_reference(args.reference, fmt, t_ref_gps_s=t_ref)
    path = simulate_imu_along_reference(ref, args.out, seed=args.seed)
    print(f"IMU written to {path}")
    if base is not None:
        import dataclasses

        import numpy as np

        from .config import ImuFormat, config_to_toml

        inputs = dataclasses.replace(base.inputs, imu=Path(path).resolve())
        # the synthesised log is in fgo_nav's own IMU format, whatever the base config's IMU format was
        # the synthesised specific force uses constant gravity in a flat ENU frame at the first reference point:
        # tell the estimators, or the EKF mechanises on the ellipsoid (about 1e-2 m/s^2 apart after 5 km)
        sim = dict(base.simulation) if isinstance(base.simulation, dict) else {}
        sim.update(gravity_frame="fixed ENU at nav_origin_ecef_m",
                   nav_origin_ecef_m=[float(v) for v in np.asarray(ref.pos_ecef_m)[0]])
        cfg = dataclasses.replace(base, inputs=inputs, imu_format=ImuFormat(), simulation=sim)
        out_cfg = Path(args.out) / "config.toml"
        out_cfg.write_text(config_to_toml(cfg, relative_to=Path(args.out)))
        print(f"config written to {out_cfg}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fgo-nav", description="Factor-graph GNSS RTK + MEMS IMU navigation.")
    p.add_argument("--version", action="version", version=f"fgo-nav {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log decisions (FDE, slips) epoch by epoch")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the main job on the bundled campaign")
    d.add_argument("--out", type=Path, default=Path("demo_out"))
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("run", help="one campaign described by a TOML file")
    r.add_argument("config", type=Path)
    _add_run_args(r)
    r.set_defaults(func=cmd_run)

    e = sub.add_parser("evaluate", help="compare a solution with a reference trajectory")
    e.add_argument("solution", type=Path)
    e.add_argument("reference", type=Path)
    e.add_argument("--out", type=Path, default=None)
    e.add_argument("--max-dt", type=float, default=0.05, help="largest time difference for matching epochs [s]")
    e.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("simulate", help="a synthetic campaign with exact truth")
    s.add_argument("--scenario", default="urban-canyon", choices=("open-sky", "suburban", "urban-canyon", "static"))
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--duration", type=float, default=600.0, help="[s]")
    s.add_argument("--zero-noise", action="store_true", help="no noise, multipath, NLOS (exact consistency)")
    s.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a receiver fault, e.g. clock-jump:t=30,phase=no or base-dropout:t=40,duration=60 "
                        "(repeatable; kinds and keys in fgo_nav.sim.faults)")
    s.add_argument("--out", type=Path, required=True)
    s.set_defaults(func=cmd_simulate)

    si = sub.add_parser("simulate-imu", help="a 100 Hz IMU log along a real reference trajectory")
    si.add_argument("--reference", type=Path, required=True)
    si.add_argument("--config", type=Path, default=None)
    si.add_argument("--seed", type=int, default=0)
    si.add_argument("--gps-week", type=int, default=None,
                    help="GPS week of a reference that has time of week only (else taken from --config's rover file)")
    si.add_argument("--out", type=Path, required=True)
    si.set_defaults(func=cmd_simulate_imu)

    from .allan import add_allan_parser
    from .batch import add_batch_parser
    from .compare import add_compare_parser

    add_compare_parser(sub)
    add_batch_parser(sub)
    add_allan_parser(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except RunFailed as err:
        print(f"fgo-nav: {'interrupted' if err.interrupted else 'error'}: {err}", file=sys.stderr)
        return EXIT_INTERRUPTED if err.interrupted else EXIT_RUN_FAILED
    except FgoNavError as err:
        print(f"fgo-nav: error: {err}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("fgo-nav: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except FileNotFoundError as err:
        print(f"fgo-nav: error: {err.filename or err}: file not found", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
