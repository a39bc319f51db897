"""``fgo-nav batch``: many campaigns in parallel, with one summary table.

Each configuration runs :func:`fgo_nav.pipeline.run` in its own process (a spawn-safe
:class:`concurrent.futures.ProcessPoolExecutor` by default) or as a task on an existing Dask distributed
cluster (``--scheduler tcp://host:8786``; ``dask[distributed]`` is imported only then). Results of a
campaign go to ``OUT/<config stem>/`` (a suffix ``-2``, ``-3`` ... when two configurations share a stem). A
campaign that fails (bad file, estimator error) is reported in the summary with its message and does not
stop the others. ``summary.md`` and ``summary.csv`` hold one row per campaign: mode, solver, horizontal
p68/p95, runtime, status.

The worker function :func:`run_one` is a module-level function with picklable arguments and result, so it
works under the ``spawn`` start method and on remote Dask workers (which need fgo_nav installed).
"""

from __future__ import annotations

import csv
import io
import logging
import os
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

from .errors import FgoNavError

log = logging.getLogger(__name__)

SUMMARY_COLUMNS = ("campaign", "config", "status", "mode", "solver", "epochs", "h_p68_m", "h_p95_m", "runtime_s",
                   "wall_s", "out_dir", "message")


@dataclass
class CampaignOutcome:
    """One campaign's row of the summary (picklable: crosses process and network boundaries).

    Attributes:
        campaign: output folder name (config stem, made unique).
        config: the configuration file.
        status: ``ok`` or ``failed``.
        mode, solver: what ran (None when it failed before).
        epochs: solution epochs.
        h_p68_m, h_p95_m: horizontal error percentiles (None without a reference).
        runtime_s: estimation time reported by the solver [s].
        wall_s: wall time of the whole campaign in its worker (reading, estimation, writing) [s].
        out_dir: results folder.
        message: the error message when failed.
    """

    campaign: str
    config: str
    status: str
    mode: str | None = None
    solver: str | None = None
    epochs: int = 0
    h_p68_m: float | None = None
    h_p95_m: float | None = None
    runtime_s: float | None = None
    wall_s: float = 0.0
    out_dir: str = ""
    message: str = ""


def run_one(config_path: str, out_dir: str, campaign: str, mode: str | None = None, solver: str | None = None,
            plots: bool | None = None) -> CampaignOutcome:
    """Run one campaign (in a worker). Never raises: failures become a ``failed`` outcome."""
    import dataclasses

    t0 = time.perf_counter()
    try:
        from .config import load_config
        from .pipeline import run

        cfg = load_config(config_path)
        if plots is not None:
            cfg = dataclasses.replace(cfg, output=dataclasses.replace(cfg.output, plots=plots))
        res = run(cfg, Path(out_dir), mode=mode, solver=solver)
        sol = res.solution
        m = res.metrics or {}
        h = m.get("horizontal_error_m") or {}
        import numpy as np

        n = int(np.count_nonzero(np.all(np.isfinite(sol.pos_ecef_m), axis=1)))
        return CampaignOutcome(campaign, str(config_path), "ok", sol.mode, sol.solver, n, h.get("p68"), h.get("p95"),
                               float(sol.runtime_s), time.perf_counter() - t0, str(out_dir))
    except FgoNavError as err:
        msg = str(err)
    except Exception as err:  # a bug in one campaign must not stop the batch; keep the traceback's last line
        msg = f"{type(err).__name__}: {err} ({traceback.extract_tb(err.__traceback__)[-1].filename.split('/')[-1]}:" \
              f"{traceback.extract_tb(err.__traceback__)[-1].lineno})"
        log.debug("campaign %s failed:\n%s", campaign, traceback.format_exc())
    return CampaignOutcome(campaign, str(config_path), "failed", mode, solver, wall_s=time.perf_counter() - t0,
                           out_dir=str(out_dir), message=msg)


def campaign_names(configs) -> list[str]:
    """Unique output folder names from the configuration stems (``a``, ``a-2``, ...)."""
    names: list[str] = []
    seen: dict[str, int] = {}
    for c in configs:
        stem = Path(c).stem
        k = seen.get(stem, 0) + 1
        seen[stem] = k
        names.append(stem if k == 1 else f"{stem}-{k}")
    return names


@dataclass
class BatchResult:
    outcomes: list[CampaignOutcome]
    out_dir: Path
    wall_s: float
    backend: str

    @property
    def n_failed(self) -> int:
        return sum(o.status != "ok" for o in self.outcomes)


def _progress_line(done: int, total: int, o: CampaignOutcome, t0: float, prog) -> None:
    prog.update()
    tag = "ok" if o.status == "ok" else "FAILED"
    log.info("[%d/%d] %s: %s (%.1f s)%s", done, total, o.campaign, tag, o.wall_s,
             f": {o.message}" if o.message else "")


def run_batch(configs, out_dir, workers: int | None = None, scheduler: str | None = None, mode: str | None = None,
              solver: str | None = None, plots: bool | None = None, client=None,
              connect_timeout_s: float = 10.0) -> BatchResult:
    """Run campaigns in parallel and write ``summary.md`` / ``summary.csv``.

    Args:
        configs: configuration files.
        out_dir: output folder; campaign ``k`` goes to ``out_dir/<name k>`` (:func:`campaign_names`).
        workers: worker processes (default: the CPU count, at most the number of campaigns); 1 runs in this
            process, one after the other.
        scheduler: address of a running Dask scheduler (``tcp://host:port``); None for the process pool.
        mode, solver: override every configuration's ``[solver]``.
        plots: override ``[output] plots`` (None keeps each file's value).
        client: an existing ``distributed.Client`` (instead of ``scheduler``).
        connect_timeout_s: how long to try reaching the scheduler [s].

    Returns:
        The outcomes in the order of ``configs``.

    Raises:
        FgoNavError: no configuration, a missing configuration file, or Dask missing/unreachable.
    """
    from .progress import Progress

    configs = [Path(c) for c in configs]
    if workers is not None and workers < 1:
        raise FgoNavError(f"--workers: expected a positive number of worker processes, got {workers}")
    if not configs:
        raise FgoNavError("batch: no configuration file given")
    for c in configs:
        if not c.is_file():
            raise FgoNavError(f"{c}: configuration file not found")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = campaign_names(configs)
    jobs = [(str(c.resolve()), str((out / n).resolve()), n, mode, solver, plots) for c, n in zip(configs, names)]
    t0 = time.perf_counter()
    results: dict[int, CampaignOutcome] = {}
    prog = Progress(len(jobs), "batch", unit="campaigns")
    if scheduler is not None or client is not None:
        backend = "dask"
        own_client = client is None
        if client is None:
            try:
                from distributed import Client
            except ImportError:
                raise FgoNavError("--scheduler needs Dask distributed: pip install \"dask[distributed]\"") from None
            try:
                client = Client(scheduler, timeout=f"{connect_timeout_s}s")
            except (OSError, TimeoutError) as err:
                raise FgoNavError(f"--scheduler {scheduler}: cannot connect to the Dask scheduler ({err})") from None
        try:
            from distributed import as_completed as dask_as_completed

            futs = {client.submit(run_one, *j, pure=False, key=f"fgo-nav-{j[2]}-{os.getpid()}-{k}"): k
                    for k, j in enumerate(jobs)}
            for fut in dask_as_completed(list(futs)):
                k = futs[fut]
                try:
                    o = fut.result()
                except Exception as err:  # the worker died (lost, killed): report, keep going
                    o = CampaignOutcome(names[k], jobs[k][0], "failed", out_dir=jobs[k][1],
                                        message=f"Dask task failed: {type(err).__name__}: {err}")
                results[k] = o
                _progress_line(len(results), len(jobs), o, t0, prog)
        finally:
            if own_client:
                client.close()
    else:
        n_workers = workers or min(len(jobs), os.cpu_count() or 1)
        n_workers = max(1, min(n_workers, len(jobs)))
        if n_workers == 1:
            backend = "serial"
            for k, j in enumerate(jobs):
                results[k] = run_one(*j)
                _progress_line(len(results), len(jobs), results[k], t0, prog)
        else:
            backend = f"process pool ({n_workers} workers)"
            import multiprocessing as mp

            # forkserver: a clean single-threaded server that has imported fgo_nav/gtsam/numpy once forks the
            # workers, so each does not pay the ~1 s import (spawn did, which cost 2 workers their speed-up)
            if "forkserver" in mp.get_all_start_methods():
                ctx = mp.get_context("forkserver")
                ctx.set_forkserver_preload(["fgo_nav.pipeline", "fgo_nav.estimators.spp", "gtsam", "numpy", "scipy"])
            else:
                ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as ex:
                futs = {ex.submit(run_one, *j): k for k, j in enumerate(jobs)}
                for fut in as_completed(futs):
                    k = futs[fut]
                    try:
                        o = fut.result()
                    except Exception as err:  # BrokenProcessPool: a worker crashed (e.g. out of memory)
                        o = CampaignOutcome(names[k], jobs[k][0], "failed", out_dir=jobs[k][1],
                                            message=f"worker process failed: {type(err).__name__}: {err}")
                    results[k] = o
                    _progress_line(len(results), len(jobs), o, t0, prog)
    prog.close()
    outcomes = [results[k] for k in range(len(jobs))]
    res = BatchResult(outcomes, out, time.perf_counter() - t0, backend)
    (out / "summary.md").write_text(format_summary_markdown(res), encoding="utf-8")
    (out / "summary.csv").write_text(format_summary_csv(outcomes), encoding="utf-8")
    return res


def _c(v, fmt):
    return "-" if v is None else format(v, fmt)


def format_summary_markdown(res: BatchResult) -> str:
    """The summary table as Markdown."""
    lines = [f"# Batch of {len(res.outcomes)} campaigns ({res.backend}, {res.wall_s:.1f} s wall time, "
             f"{res.n_failed} failed)", "",
             "| campaign | status | mode | solver | epochs | h p68 [m] | h p95 [m] | runtime [s] | wall [s] |",
             "|---|---|---|---|---:|---:|---:|---:|---:|"]
    for o in res.outcomes:
        lines.append(f"| {o.campaign} | {o.status} | {o.mode or '-'} | {o.solver or '-'} | {o.epochs} | "
                     f"{_c(o.h_p68_m, '.3f')} | {_c(o.h_p95_m, '.3f')} | {_c(o.runtime_s, '.2f')} | {o.wall_s:.1f} |")
    failed = [o for o in res.outcomes if o.status != "ok"]
    if failed:
        lines += ["", "Failures:"] + [f"- {o.campaign} ({o.config}): {o.message}" for o in failed]
    return "\n".join(lines) + "\n"


def format_summary_csv(outcomes: list[CampaignOutcome]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SUMMARY_COLUMNS)
    for o in outcomes:
        d = asdict(o)
        w.writerow(["" if d[k] is None else (repr(d[k]) if isinstance(d[k], float) else d[k]) for k in SUMMARY_COLUMNS])
    return buf.getvalue()


def cmd_batch(args) -> int:
    """``fgo-nav batch CONFIG... [--workers N] [--scheduler ADDRESS] [--out DIR]``; exit 1 when any failed."""
    res = run_batch(args.configs, args.out, workers=args.workers, scheduler=args.scheduler, mode=args.mode,
                    solver=args.solver, plots=False if args.no_plots else None)
    print(format_summary_markdown(res), end="")
    print(f"summary in {(Path(args.out) / 'summary.md').resolve()}")
    return 1 if res.n_failed else 0


def add_batch_parser(sub) -> None:
    """Register ``batch`` on the CLI's subparsers."""
    from .config import MODES, SOLVER_KINDS

    b = sub.add_parser("batch", help="many campaigns in parallel (process pool or a Dask cluster), one summary")
    b.add_argument("configs", nargs="+", type=Path, metavar="CONFIG")
    b.add_argument("--workers", type=int, default=None, help="worker processes (default: CPU count)")
    b.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on an existing Dask distributed cluster, e.g. tcp://127.0.0.1:8786")
    b.add_argument("--mode", choices=MODES, default=None, help="override every file's [solver] mode")
    b.add_argument("--solver", choices=SOLVER_KINDS + ("wls",), default=None, help="override [solver] kind")
    b.add_argument("--no-plots", action="store_true", help="no plots (faster)")
    b.add_argument("--out", type=Path, default=Path("batch_out"), help="output folder (default: ./batch_out)")
    b.set_defaults(func=cmd_batch)
