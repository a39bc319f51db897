"""``fgo-nav compare``: several modes/solvers (and RTKLIB) on one campaign, one table, one set of plots.

The campaign is read and paired once; each requested ``MODE:SOLVER`` runs on the same epochs through
:func:`fgo_nav.pipeline.solve`, and RTKLIB's ``rnx2rtkp`` (with ``--rtklib``) on the same files with a
configuration written to match (:mod:`fgo_nav.rtklib`). An optional time window (``--start``/``--end``,
GPS seconds or seconds from the first epoch) restricts every run, RTKLIB's through ``-ts``/``-te``.

Written to the output folder: ``comparison.md`` and ``comparison.csv`` (one row per run: horizontal
p50/p68/p95/p99, vertical p95, availability, fix rate, runtime), ``<run>/`` with each run's solution files and
metrics, ``rtklib/`` with RTKLIB's configurations and ``.pos`` files, and the comparison plots.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import MODES, MODES_WITH_BASE, MODES_WITH_IMU, SOLVER_KINDS, Config
from .errors import ConfigError, FgoNavError
from .records import Solution

log = logging.getLogger(__name__)

WLS_MODES = ("standalone", "dgnss")
GRAPH_SOLVERS = ("batch", "isam2", "fixed-lag")
TABLE_COLUMNS = ("run", "mode", "solver", "epochs", "availability", "h_p50_m", "h_p68_m", "h_p95_m", "h_p99_m",
                 "v_p95_m", "fix_rate", "runtime_s")


@dataclass(frozen=True)
class RunSpec:
    """One requested run: ``mode`` with ``solver`` (``wls`` for the epoch-wise standalone/dgnss)."""

    mode: str
    solver: str

    @property
    def label(self) -> str:
        return f"{self.mode}:{self.solver}"


def parse_runs(text: str) -> list[RunSpec]:
    """Parse ``--runs`` (``MODE:SOLVER,...``; ``MODE`` alone means ``wls`` for standalone/dgnss).

    Raises:
        ConfigError: empty list, unknown mode or solver, a mode without a solver, duplicates.
    """
    items = [s.strip() for s in (text or "").split(",") if s.strip()]
    if not items:
        raise ConfigError("--runs: expected MODE:SOLVER[,MODE:SOLVER...], e.g. dgnss:wls,float-rtk:batch")
    out: list[RunSpec] = []
    for it in items:
        mode, _, solver = it.partition(":")
        mode, solver = mode.strip(), solver.strip()
        if mode not in MODES:
            raise ConfigError(f"--runs: unknown mode {mode!r} in {it!r}; expected one of {', '.join(MODES)}")
        if not solver:
            if mode in WLS_MODES:
                solver = "wls"
            else:
                raise ConfigError(f"--runs: {it!r} names no solver; write {mode}:SOLVER with SOLVER one of "
                                  f"{', '.join(SOLVER_KINDS)}")
        if solver not in SOLVER_KINDS + ("wls",):
            raise ConfigError(f"--runs: unknown solver {solver!r} in {it!r}; expected one of "
                              f"{', '.join(SOLVER_KINDS + ('wls',))}")
        if solver == "wls" and mode not in WLS_MODES:
            raise ConfigError(f"--runs: {it!r}: the epoch-wise solver wls only runs {' and '.join(WLS_MODES)}")
        spec = RunSpec(mode, solver)
        if spec in out:
            raise ConfigError(f"--runs: {spec.label} is listed twice")
        out.append(spec)
    return out


def check_available(specs: list[RunSpec], available: dict | None = None) -> None:
    """Raise one :class:`FgoNavError` naming every requested run whose estimator is not in this build."""
    from .pipeline import available_modes

    have = available if available is not None else available_modes()
    missing = []
    for s in specs:
        if s.solver == "wls":
            continue
        if s.solver == "ekf" and not have.get("ekf", False):
            missing.append(f"{s.label} (the EKF, fgo_nav.estimators.ekf)")
        elif s.solver in GRAPH_SOLVERS and not have.get("graph", False):
            missing.append(f"{s.label} (the factor graph, fgo_nav.estimators.graph)")
    if missing:
        avail = ["standalone:wls", "dgnss:wls"]
        if have.get("graph"):
            avail.append("MODE:batch|isam2|fixed-lag")
        if have.get("ekf"):
            avail.append("MODE:ekf")
        raise FgoNavError(f"not available in this build: {', '.join(missing)}; available: {', '.join(avail)}")


def rtklib_posmodes_for(specs: list[RunSpec], explicit: str | None = None) -> list[str]:
    """RTKLIB modes to run: the counterparts of the requested modes, or an explicit comma list."""
    from .rtklib import RTKLIB_POSMODES, rtklib_posmode_for

    if explicit and explicit != "auto":
        modes = [m.strip() for m in explicit.split(",") if m.strip()]
        for m in modes:
            if m not in RTKLIB_POSMODES and m not in MODES:
                raise ConfigError(f"--rtklib: unknown mode {m!r}; expected RTKLIB modes "
                                  f"{', '.join(RTKLIB_POSMODES)} or our modes")
        modes = [rtklib_posmode_for(m) for m in modes]
    else:
        modes = [rtklib_posmode_for(s.mode) for s in specs]
    return list(dict.fromkeys(modes))


# --------------------------------------------------------------------------------------------------
# Windows
def _resolve_window(t_first_s: float, start, end) -> tuple[float | None, float | None]:
    """Absolute window; values below 1e8 s are seconds from the first epoch; rounded to whole seconds
    (what rnx2rtkp -ts/-te take), so every run sees the same epochs."""
    def absolute(v):
        if v is None:
            return None
        v = float(v)
        return float(round(t_first_s + v if v < 1e8 else v))

    return absolute(start), absolute(end)


def window_campaign(camp, t_start_gps_s: float | None, t_end_gps_s: float | None, tol_s: float = 0.5):
    """A copy of a campaign whose GNSS epochs and reference lie in ``[start - tol, end + tol]``.

    Raises:
        ConfigError: no epoch in the window.
    """
    if t_start_gps_s is None and t_end_gps_s is None:
        return camp
    lo = -np.inf if t_start_gps_s is None else t_start_gps_s - tol_s
    hi = np.inf if t_end_gps_s is None else t_end_gps_s + tol_s
    eps = [g for g in camp.epochs if lo <= g.t_gps_s <= hi]
    if not eps:
        raise ConfigError(f"--start/--end: no epoch between {lo:.1f} and {hi:.1f} s GPST (the campaign runs "
                          f"{camp.epochs[0].t_gps_s:.1f}-{camp.epochs[-1].t_gps_s:.1f} s)", camp.cfg.path)
    ref = camp.reference
    if ref is not None:
        sel = (ref.t_gps_s >= lo) & (ref.t_gps_s <= hi)
        ref = dataclasses.replace(
            ref, t_gps_s=ref.t_gps_s[sel], pos_ecef_m=ref.pos_ecef_m[sel],
            **{k: (None if getattr(ref, k) is None else getattr(ref, k)[sel])
               for k in ("vel_enu_mps", "rpy_rad", "quality", "std_enu_m")})
        if not len(ref.t_gps_s):
            ref = None
    return dataclasses.replace(camp, epochs=eps, reference=ref)


# --------------------------------------------------------------------------------------------------
# Table
def _p(d: dict | None, k: str):
    return None if not d else d.get(k)


def table_row(label: str, sol: Solution, metrics: dict | None) -> dict:
    """One comparison-table row (errors None without a reference)."""
    valid = np.isfinite(sol.t_gps_s) & np.all(np.isfinite(sol.pos_ecef_m), axis=1)
    h = metrics["horizontal_error_m"] if metrics else None
    v = metrics["vertical_error_m"] if metrics else None
    fix = metrics.get("fix_rate") if metrics else (float(np.mean(sol.quality[valid] == 1)) if valid.any() else None)
    return {"run": label, "mode": sol.mode, "solver": sol.solver,
            "epochs": int(metrics["n_epochs"]) if metrics else int(valid.sum()),
            "availability": metrics.get("availability") if metrics else None,
            "h_p50_m": _p(h, "p50"), "h_p68_m": _p(h, "p68"), "h_p95_m": _p(h, "p95"), "h_p99_m": _p(h, "p99"),
            "v_p68_m": _p(v, "p68"), "v_p95_m": _p(v, "p95"), "v_p99_m": _p(v, "p99"),
            "fix_rate": fix, "runtime_s": float(sol.runtime_s)}


def _cell(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return format(v, fmt)


def format_markdown(rows: list[dict], title: str | None = None, notes: list[str] | None = None) -> str:
    """The comparison table as Markdown."""
    head = ["run", "epochs", "avail.", "h p50 [m]", "h p68 [m]", "h p95 [m]", "h p99 [m]", "v p95 [m]",
            "fix rate", "runtime [s]"]
    fmts = [("epochs", "d"), ("availability", ".3f"), ("h_p50_m", ".3f"), ("h_p68_m", ".3f"), ("h_p95_m", ".3f"),
            ("h_p99_m", ".3f"), ("v_p95_m", ".3f"), ("fix_rate", ".3f"), ("runtime_s", ".2f")]
    out = []
    if title:
        out += [f"# {title}", ""]
    out.append("| " + " | ".join(head) + " |")
    out.append("|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|")
    for r in rows:
        out.append("| " + " | ".join([r["run"]] + [_cell(r.get(k), f) for k, f in fmts]) + " |")
    if notes:
        out.append("")
        out += [f"- {n}" for n in notes]
    return "\n".join(out) + "\n"


def format_csv(rows: list[dict]) -> str:
    """The comparison table as CSV (full precision; empty cells for undefined values)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(TABLE_COLUMNS)
    for r in rows:
        w.writerow(["" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k])
                    for k in TABLE_COLUMNS])
    return buf.getvalue()


def _safe_name(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label)


# --------------------------------------------------------------------------------------------------
@dataclass
class ComparisonResult:
    """What :func:`compare` produced.

    Attributes:
        rows: table rows in run order (ours, then RTKLIB).
        solutions: label -> solution.
        metrics: label -> metrics dictionary (None without a reference).
        out_dir: output folder.
        files: files written.
        notes: remarks printed under the table.
        window_gps_s: the (start, end) window used, or (None, None).
    """

    rows: list[dict]
    solutions: dict[str, Solution]
    metrics: dict[str, dict | None]
    out_dir: Path
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    window_gps_s: tuple = (None, None)
    markdown: str = ""


def _evaluate(camp, sol) -> dict | None:
    from . import evaluate

    if camp.reference is None:
        return None
    cfg = camp.cfg
    off = cfg.reference_format.offset_enu_m
    m = evaluate.evaluate(sol, camp.reference, max_dt_s=cfg.evaluation.max_dt_s,
                          offset_enu_m=None if off is None else np.asarray(off, float))
    m["runtime_s"] = sol.runtime_s
    return m


def compare(cfg: Config, runs: list[RunSpec] | str, out_dir, rtklib: bool | str = False,
            start=None, end=None, plots: bool = True, camp=None) -> ComparisonResult:
    """Run several modes/solvers (and RTKLIB) on one campaign and tabulate them.

    Args:
        cfg: the campaign configuration.
        runs: run specifications (or the ``--runs`` text).
        out_dir: output folder (created).
        rtklib: False; True/``"auto"`` for the RTKLIB counterparts of the requested modes; or a comma list of
            RTKLIB modes (``single,dgps,kinematic``).
        start, end: processing window, GPS seconds, or seconds from the first epoch when below 1e8 s.
        plots: write the comparison plots.
        camp: an already loaded campaign of ``cfg`` (not reloaded).

    Raises:
        FgoNavError: an unavailable mode/solver, missing inputs for a mode, RTKLIB missing or failing.
    """
    from . import pipeline

    specs = parse_runs(runs) if isinstance(runs, str) else list(runs)
    check_available(specs)
    for s in specs:
        cfg.check_inputs_for_mode(s.mode)
    rt_modes: list[str] = []
    if rtklib:
        from .rtklib import find_rnx2rtkp

        rt_modes = rtklib_posmodes_for(specs, None if rtklib is True else str(rtklib))
        if find_rnx2rtkp() is None:
            raise FgoNavError("--rtklib: RTKLIB's rnx2rtkp is not installed (not found on PATH); install it "
                              "(Debian: apt-get install rtklib) or leave out --rtklib")
        if any(m != "single" for m in rt_modes) and cfg.inputs.base_obs is None:
            raise ConfigError("--rtklib: the RTKLIB relative modes need base_obs", cfg.path, "inputs", "base_obs")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if camp is None:
        need_base = any(s.mode in MODES_WITH_BASE for s in specs) or cfg.inputs.base_obs is not None
        need_imu = cfg.inputs.imu is not None and any(s.mode in MODES_WITH_IMU or s.solver != "wls" for s in specs)
        t0 = time.perf_counter()
        camp = pipeline.load_campaign(cfg, need_base=need_base, need_imu=need_imu)
        log.info("campaign loaded in %.2f s (%d epochs)", time.perf_counter() - t0, len(camp.epochs))
    ts, te = _resolve_window(camp.epochs[0].t_gps_s, start, end)
    camp = window_campaign(camp, ts, te)
    sols: dict[str, Solution] = {}
    mets: dict[str, dict | None] = {}
    rows: list[dict] = []
    files: list[Path] = []
    notes: list[str] = []
    from .progress import Progress

    for s in specs:
        log.info("running %s", s.label)
        # the online estimators report each epoch (on_epoch(i, row)): a progress line on a terminal
        with Progress(len(camp.epochs), s.label) as prog:
            sol = pipeline.solve(camp, s.mode, s.solver, on_epoch=lambda *a, _p=prog, **k: _p.update())
        if sol.solver and sol.solver != s.solver:
            notes.append(f"{s.label}: the estimator reported solver {sol.solver!r}")
        sols[s.label] = sol
        res = pipeline.write_results(camp, sol, out / _safe_name(s.label), plots=False)
        files += res.files
        m = _evaluate(camp, sol)  # the same call as for RTKLIB below, so all rows are computed alike
        mets[s.label] = m
        rows.append(table_row(s.label, sol, m))
        _write_tables(out, cfg, rows, notes)  # after each run, so an error later keeps what was computed
    if rt_modes:
        from .rtklib import RTKLIB_LABELS, rtklib_version, solve_rtklib

        rt_dir = out / "rtklib"
        for pm in rt_modes:
            sol, run = solve_rtklib(cfg, pm, rt_dir, ts, te)
            label = RTKLIB_LABELS[pm]
            sols[label] = sol
            m = _evaluate(camp, sol)
            mets[label] = m
            rows.append(table_row(label, sol, m))
            _write_tables(out, cfg, rows, notes)
            files += [run.conf_path, run.pos_path]
            if m is not None:
                from .evaluate import write_metrics

                files.append(write_metrics(rt_dir / f"metrics_{pm}.json", m))
        notes.append(f"RTKLIB: {rtklib_version(run.pos_path) or 'rnx2rtkp'}, forward filter, configuration in "
                     "rtklib/*.conf; its runtime includes reading the RINEX files, ours does not (the campaign is "
                     "read once)")
    if camp.reference is None:
        notes.append("no reference trajectory in the configuration: errors and availability are not computed")
    if ts is not None or te is not None:
        notes.append(f"window: {ts if ts is not None else '-'} to {te if te is not None else '-'} s GPST")
    if cfg.output.kml:
        from .export import write_geojson, write_kml

        for lab, sol in sols.items():
            files.append(write_kml(out / f"{_safe_name(lab)}.kml", sol, name=lab, max_points=5000))
            files.append(write_geojson(out / f"{_safe_name(lab)}.geojson", sol, name=lab))
    md = _write_tables(out, cfg, rows, notes)
    files += [out / "comparison.md", out / "comparison.csv"]
    if plots:
        files += make_comparison_plots(out, camp, sols, rows)
    return ComparisonResult(rows, sols, mets, out, files, notes, (ts, te), md)


def _write_tables(out: Path, cfg: Config, rows: list[dict], notes: list[str]) -> str:
    title = f"Comparison on {cfg.path.name if cfg.path else 'the campaign'}"
    md = format_markdown(rows, title, notes)
    (out / "comparison.md").write_text(md, encoding="utf-8")
    (out / "comparison.csv").write_text(format_csv(rows), encoding="utf-8")
    return md


def make_comparison_plots(out: Path, camp, sols: dict, rows: list[dict]) -> list[Path]:
    """All comparison plots: :func:`fgo_nav.plots.plot_comparison` plus those of :mod:`fgo_nav.plots_compare`."""
    from . import plots, plots_compare as pc

    cfg = camp.cfg
    ref = camp.reference
    off = cfg.reference_format.offset_enu_m
    off = None if off is None else np.asarray(off, float)
    dt = cfg.evaluation.max_dt_s
    written = [Path(p) for p in plots.plot_comparison(out, sols, ref, max_dt_s=dt, offset_enu_m=off)]
    if ref is not None:
        written.append(pc.plot_error_panels(out, sols, ref, dt, off))
        if any(r["h_p68_m"] is not None for r in rows):
            written.append(pc.plot_percentile_table(out, rows))
    written.append(pc.plot_trajectory_by_state(out, sols, ref, dt, off))
    hdops = {lab: pc.hdop_per_epoch(camp.epochs, s, cfg.gnss.elevation_mask_deg, cfg.gnss.cn0_mask_dbhz)[0]
             for lab, s in sols.items()}
    written.append(pc.plot_satellites_hdop(out, sols, hdops))
    rates = {lab: s.stats["cs_free_rate"] for lab, s in sols.items()
             if isinstance(getattr(s, "stats", None), dict) and isinstance(s.stats.get("cs_free_rate"), dict)}
    if rates:
        written.append(pc.plot_cs_free_rate(out, rates, pc.mean_elevation_deg(camp.epochs)))
    return [p for p in written if p is not None]


def cmd_compare(args) -> int:
    """``fgo-nav compare CONFIG --runs MODE:SOLVER,... [--rtklib [MODES]] [--start S] [--end S] [--out DIR]``."""
    from .config import load_config

    cfg = load_config(args.config)
    out = args.out or Path(f"compare_{Path(args.config).stem}")
    res = compare(cfg, args.runs, out, rtklib=args.rtklib or False, start=args.start, end=args.end,
                  plots=not args.no_plots)
    print(res.markdown, end="")
    print(f"results in {Path(out).resolve()}")
    return 0


def add_compare_parser(sub) -> None:
    """Register ``compare`` on the CLI's subparsers."""
    c = sub.add_parser("compare", help="several modes/solvers (and RTKLIB) on one campaign: one table, one set of "
                                       "plots")
    c.add_argument("config", type=Path)
    c.add_argument("--runs", required=True, help="MODE:SOLVER,... e.g. standalone:wls,dgnss:wls,float-rtk:batch")
    c.add_argument("--rtklib", nargs="?", const=True, default=False, metavar="MODES",
                   help="also run RTKLIB rnx2rtkp with a matching configuration: the counterparts of the requested "
                        "modes, or the RTKLIB modes listed (single,dgps,kinematic,kinematic-fix)")
    c.add_argument("--start", type=float, default=None,
                   help="window start: GPS seconds, or seconds from the first epoch when below 1e8")
    c.add_argument("--end", type=float, default=None, help="window end (as --start)")
    c.add_argument("--no-plots", action="store_true", help="tables only")
    c.add_argument("--out", type=Path, default=None, help="output folder (default: ./compare_<config name>)")
    c.set_defaults(func=cmd_compare)
