"""Result plots (matplotlib, Agg backend: no display needed).

:func:`plot_solution` writes, for one solution, ``horizontal_error.png`` and ``error_cdf.png`` (with a
reference), ``trajectory.png`` and ``satellites.png``; :func:`plot_comparison` puts several solutions on
the same axes for ``fgo-nav compare``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .evaluate import horizontal_errors  # noqa: E402
from .gnss.geodesy import ecef_to_enu  # noqa: E402
from .records import Solution, Trajectory  # noqa: E402

log = logging.getLogger(__name__)

QUALITY_NAMES = {1: "fix", 2: "float", 3: "SBAS", 4: "DGNSS", 5: "single", 6: "dead reckoning / PPP", 0: "none"}
QUALITY_COLOURS = {1: "tab:green", 2: "tab:orange", 3: "tab:purple", 4: "tab:blue", 5: "tab:red", 6: "tab:gray",
                   0: "black"}
_DPI = 120
# points of a reference line on the trajectory plots: a 100 Hz reference of a 1-h drive has 360k rows (0.3 s of
# the 1.2 s of plot_solution went to converting and drawing them); 20k points are still > 20 a pixel at 120 dpi
MAX_LINE_POINTS = 20000


def _rel_time(t: np.ndarray, t0: float) -> np.ndarray:
    return np.asarray(t, float) - t0


def _finite_rows(traj) -> np.ndarray:
    return np.flatnonzero(np.isfinite(traj.t_gps_s) & np.all(np.isfinite(traj.pos_ecef_m), axis=1))


def _thin(rows: np.ndarray, max_points: int = MAX_LINE_POINTS) -> np.ndarray:
    """Every k-th of ``rows`` (and the last) so that at most about ``max_points`` remain (line plots only)."""
    rows = np.asarray(rows)
    if len(rows) <= max_points:
        return rows
    step = -(-len(rows) // max_points)
    out = rows[::step]
    return out if out[-1] == rows[-1] else np.append(out, rows[-1])


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    return path


def plot_solution(out_dir, sol: Solution | Trajectory, ref: Trajectory | None = None, label: str | None = None,
                  max_dt_s: float = 0.05, offset_enu_m=None, hdop=None) -> list[Path]:
    """Plots of one solution.

    Args:
        out_dir: folder (created).
        sol: the solution (or a trajectory, e.g. an RTKLIB ``.pos``).
        ref: reference trajectory; without it only the trajectory and satellite plots are made.
        label: name in titles and legends (default: ``mode (solver)``).
        max_dt_s, offset_enu_m: as in :func:`fgo_nav.evaluate.evaluate`.
        hdop: per-epoch HDOP aligned with the solution rows (default ``sol.stats["hdop"]`` if present).

    Returns:
        The files written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    label = label or " ".join(x for x in (getattr(sol, "mode", ""), f"({getattr(sol, 'solver', '')})"
                                          if getattr(sol, "solver", "") else "") if x) or "solution"
    rows = _finite_rows(sol)
    if len(rows) == 0:
        log.warning("no finite solution epoch to plot")
        return []
    t0 = float(ref.t_gps_s[0]) if ref is not None else float(sol.t_gps_s[rows[0]])
    written: list[Path] = []
    m = horizontal_errors(sol, ref, max_dt_s, offset_enu_m) if ref is not None else None

    if m is not None and len(m.t_gps_s):
        fig, (ax, axv) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True, height_ratios=(2, 1))
        tt = _rel_time(m.t_gps_s, t0)
        ax.plot(tt, np.maximum(m.horizontal_m, 1e-4), "-", lw=0.6, color="0.55", label=f"{label}")
        if m.quality is not None:
            for q in np.unique(m.quality):
                sel = m.quality == q
                ax.plot(tt[sel], np.maximum(m.horizontal_m[sel], 1e-4), ".", ms=2.5,
                        color=QUALITY_COLOURS.get(int(q), "black"),
                        label=f"Q={int(q)} {QUALITY_NAMES.get(int(q), '')} ({sel.sum()} epochs)")
        p95 = float(np.percentile(m.horizontal_m, 95))
        ax.axhline(p95, color="tab:red", ls="--", lw=0.8, label=f"p95 = {p95:.3f} m")
        ax.set_yscale("log")
        ax.set_ylabel("horizontal error [m]")
        ax.set_title(f"Position error against the reference: {label}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        axv.plot(tt, m.err_enu_m[:, 2], "-", lw=0.7, color="tab:blue", label="up error (solution - reference)")
        axv.axhline(0.0, color="k", lw=0.6)
        axv.set_xlabel("time since the first reference epoch [s]")
        axv.set_ylabel("up error [m]")
        axv.grid(True, alpha=0.3)
        axv.legend(loc="upper right", fontsize=8)
        written.append(_save(fig, out / "horizontal_error.png"))

        fig, ax = plt.subplots(figsize=(7, 4.5))
        for vals, name, col in ((m.horizontal_m, "horizontal", "tab:blue"), (m.vertical_m, "vertical |up|",
                                                                               "tab:gray")):
            v = np.sort(vals)
            ax.plot(v, np.arange(1, len(v) + 1) / len(v) * 100.0, color=col, label=f"{label}: {name}")
        for p in (68, 95):
            ax.axhline(p, color="k", ls=":", lw=0.7)
        ax.set_xscale("log")
        lo = float(np.percentile(m.horizontal_m, 1)) / 3.0
        if lo > 0:
            ax.set_xlim(left=lo)  # the tiny vertical errors of a few epochs would squeeze the curves
        ax.set_xlabel("error [m]")
        ax.set_ylabel("share of matched epochs [%]")
        ax.set_title(f"Cumulative distribution of the error ({len(m.t_gps_s)} epochs)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
        written.append(_save(fig, out / "error_cdf.png"))

    origin = ref.pos_ecef_m[_finite_rows(ref)[0]] if ref is not None else sol.pos_ecef_m[rows[0]]
    fig, ax = plt.subplots(figsize=(7.5, 7))
    if ref is not None:
        r_enu = ecef_to_enu(ref.pos_ecef_m[_thin(_finite_rows(ref))], origin)
        ax.plot(r_enu[:, 0], r_enu[:, 1], "-", color="0.6", lw=1.5, label="reference", zorder=1)
    s_enu = ecef_to_enu(sol.pos_ecef_m[rows], origin)
    if m is not None and len(m.t_gps_s):
        e_enu = ecef_to_enu(sol.pos_ecef_m[m.sol_index], origin)
        sc = ax.scatter(e_enu[:, 0], e_enu[:, 1], c=m.horizontal_m, s=4, cmap="viridis_r", zorder=2,
                        norm=matplotlib.colors.LogNorm(vmin=max(float(m.horizontal_m.min()), 1e-3),
                                                       vmax=max(float(m.horizontal_m.max()), 2e-3)),
                        label=label)
        fig.colorbar(sc, ax=ax, label="horizontal error [m]", shrink=0.8)
    else:
        q = getattr(sol, "quality", None)
        if q is not None:
            qv = np.asarray(q)[rows]
            for qq in np.unique(qv):
                sel = qv == qq
                ax.plot(s_enu[sel, 0], s_enu[sel, 1], ".", ms=3, color=QUALITY_COLOURS.get(int(qq), "black"),
                        label=f"{label}: Q={int(qq)} {QUALITY_NAMES.get(int(qq), '')}")
        else:
            ax.plot(s_enu[:, 0], s_enu[:, 1], ".", ms=3, label=label)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title("Trajectory (local ENU at the " + ("reference's" if ref is not None else "solution's")
                 + " first point)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    written.append(_save(fig, out / "trajectory.png"))

    ns = getattr(sol, "n_sats", None)
    if hdop is None:
        hdop = (getattr(sol, "stats", None) or {}).get("hdop")
    if hdop is not None and len(np.asarray(hdop)) != len(sol.t_gps_s):
        log.warning("HDOP has %d values for %d epochs: not plotted", len(np.asarray(hdop)), len(sol.t_gps_s))
        hdop = None
    if ns is not None or hdop is not None:
        n_panels = int(ns is not None) + int(hdop is not None)
        fig, axes = plt.subplots(n_panels, 1, figsize=(10, 2.6 + 1.6 * n_panels), sharex=True, squeeze=False)
        axes = axes[:, 0]
        tt = _rel_time(sol.t_gps_s[rows], t0)
        k = 0
        if ns is not None:
            axes[k].step(tt, np.asarray(ns)[rows], where="post", color="tab:blue", lw=0.9, label="satellites used")
            axes[k].set_ylabel("satellites used")
            axes[k].set_title(f"Satellites used per epoch: {label}")
            k += 1
        if hdop is not None:
            h = np.asarray(hdop, float)[rows]
            axes[k].plot(tt, h, "-", color="tab:orange", lw=0.9, label="HDOP")
            axes[k].set_ylabel("HDOP")
            if ns is None:
                axes[k].set_title(f"HDOP per epoch: {label}")
        for a in axes:
            a.grid(True, alpha=0.3)
            a.legend(loc="upper right", fontsize=8)
        axes[-1].set_xlabel("time since the first " + ("reference" if ref is not None else "solution")
                            + " epoch [s]")
        written.append(_save(fig, out / "satellites.png"))
    return written


def plot_comparison(out_dir, sols: dict, ref: Trajectory | None, max_dt_s: float = 0.05,
                    offset_enu_m=None) -> list[Path]:
    """Several solutions on the same axes: ``comparison_horizontal_error.png``, ``comparison_error_cdf.png``
    (with a reference) and ``comparison_trajectory.png``.

    Args:
        out_dir: folder (created).
        sols: label -> :class:`Solution` or :class:`Trajectory`.
        ref: the reference trajectory, or None.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    if ref is not None:
        errs = {lab: horizontal_errors(s, ref, max_dt_s, offset_enu_m) for lab, s in sols.items()}
        t0 = float(ref.t_gps_s[0])
        fig, ax = plt.subplots(figsize=(10, 4.5))
        for k, (lab, m) in enumerate(errs.items()):
            if len(m.t_gps_s):
                p95 = float(np.percentile(m.horizontal_m, 95))
                ax.plot(m.t_gps_s - t0, m.horizontal_m, "-", lw=0.8, color=colours[k % len(colours)],
                        label=f"{lab} (p95 {p95:.3f} m)")
        ax.set_yscale("log")
        ax.set_xlabel("time since the first reference epoch [s]")
        ax.set_ylabel("horizontal error [m]")
        ax.set_title("Horizontal error against the reference")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        written.append(_save(fig, out / "comparison_horizontal_error.png"))

        fig, ax = plt.subplots(figsize=(7, 4.5))
        for k, (lab, m) in enumerate(errs.items()):
            if len(m.t_gps_s):
                v = np.sort(m.horizontal_m)
                ax.plot(v, np.arange(1, len(v) + 1) / len(v) * 100.0, color=colours[k % len(colours)],
                        label=f"{lab} ({len(v)} epochs)")
        for p in (68, 95):
            ax.axhline(p, color="k", ls=":", lw=0.7)
        ax.set_xscale("log")
        ax.set_xlabel("horizontal error [m]")
        ax.set_ylabel("share of matched epochs [%]")
        ax.set_title("Cumulative distribution of the horizontal error")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
        written.append(_save(fig, out / "comparison_error_cdf.png"))

    fig, ax = plt.subplots(figsize=(7.5, 7))
    origin = None
    if ref is not None:
        rr = _finite_rows(ref)
        origin = ref.pos_ecef_m[rr[0]]
        r_enu = ecef_to_enu(ref.pos_ecef_m[_thin(rr)], origin)
        ax.plot(r_enu[:, 0], r_enu[:, 1], "-", color="0.6", lw=2.0, label="reference")
    for k, (lab, s) in enumerate(sols.items()):
        rows = _finite_rows(s)
        if not len(rows):
            continue
        if origin is None:
            origin = s.pos_ecef_m[rows[0]]
        e = ecef_to_enu(s.pos_ecef_m[rows], origin)
        ax.plot(e[:, 0], e[:, 1], ".", ms=2, color=colours[k % len(colours)], label=lab)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title("Trajectories (local ENU)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8, markerscale=4)
    written.append(_save(fig, out / "comparison_trajectory.png"))
    return written
