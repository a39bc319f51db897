"""Comparison plots beyond :mod:`fgo_nav.plots` (which draws all runs on shared axes): one panel per run for the
horizontal error and the trajectory by fix state, satellites used and HDOP per epoch, the cycle-slip-free rate per
satellite against elevation, and the percentile table as an image (the paper's Table 3).

HDOP comes from the geometry of each :class:`fgo_nav.records.GnssEpoch` (see :func:`hdop_per_epoch`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .evaluate import horizontal_errors  # noqa: E402
from .gnss.geodesy import ecef_to_enu, ecef_to_enu_rotation, ecef_to_geodetic  # noqa: E402
from .gnss.weighting import usable_mask  # noqa: E402
from .plots import QUALITY_COLOURS, QUALITY_NAMES  # noqa: E402
from .records import GnssEpoch, Solution, Trajectory  # noqa: E402

log = logging.getLogger(__name__)
_DPI = 120


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    return path


def _finite_rows(traj) -> np.ndarray:
    return np.flatnonzero(np.isfinite(traj.t_gps_s) & np.all(np.isfinite(traj.pos_ecef_m), axis=1))


# --------------------------------------------------------------------------------------------------
# Geometry
def dop_from_geometry(sat_pos_ecef_m: np.ndarray, rx_pos_ecef_m: np.ndarray, systems) -> dict | None:
    """GDOP/PDOP/HDOP/VDOP of one epoch, with one receiver clock per constellation.

    Args:
        sat_pos_ecef_m: (n, 3) positions of the satellites used (one row per satellite) [m].
        rx_pos_ecef_m: (3,) receiver position [m].
        systems: (n,) constellation letters (each adds a clock column).

    Returns:
        ``{"gdop", "pdop", "hdop", "vdop"}`` or None when the geometry is singular (too few satellites).
    """
    sat = np.asarray(sat_pos_ecef_m, float)
    rx = np.asarray(rx_pos_ecef_m, float)
    d = sat - rx
    los = d / np.linalg.norm(d, axis=1)[:, None]
    syss = np.asarray(systems)
    names = sorted(set(syss.tolist()))
    h = np.zeros((len(sat), 3 + len(names)))
    h[:, :3] = -los
    for j, s in enumerate(names):
        h[syss == s, 3 + j] = 1.0
    if len(sat) < h.shape[1]:
        return None
    n_mat = h.T @ h
    if np.linalg.cond(n_mat) > 1e12:
        return None
    q = np.linalg.inv(n_mat)
    lat, lon, _ = ecef_to_geodetic(rx)
    r = ecef_to_enu_rotation(lat, lon)
    q_enu = r @ q[:3, :3] @ r.T
    return {"gdop": float(np.sqrt(np.trace(q))), "pdop": float(np.sqrt(np.trace(q[:3, :3]))),
            "hdop": float(np.sqrt(q_enu[0, 0] + q_enu[1, 1])), "vdop": float(np.sqrt(q_enu[2, 2]))}


def used_satellites(g: GnssEpoch, elevation_mask_deg: float, cn0_mask_dbhz: float) -> np.ndarray:
    """Indices of the channels that pass the masks (healthy, elevation, C/N0, code present), one per satellite."""
    ok = g.sat_ok & usable_mask(g.el_rad, g.cn0_dbhz, elevation_mask_deg, cn0_mask_dbhz) & np.isfinite(g.code_m)
    ok &= np.all(np.isfinite(g.sat_pos_ecef_m), axis=1)
    idx = np.flatnonzero(ok)
    seen: set[str] = set()
    keep = []
    for i in idx:
        if g.sats[i] not in seen:
            seen.add(g.sats[i])
            keep.append(i)
    return np.asarray(keep, int)


def hdop_per_epoch(epochs: list[GnssEpoch], sol: Solution | Trajectory, elevation_mask_deg: float = 10.0,
                   cn0_mask_dbhz: float = 35.0, max_dt_s: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """HDOP and satellite count of the satellites usable at each solution epoch.

    The satellites are those of the epoch's :class:`GnssEpoch` that pass the masks (what the estimators may
    use; the ones an outlier test removed are not known here); the geometry is taken at the solution position.

    Returns:
        (hdop (n,), n_usable (n,)) aligned with the solution rows (NaN / 0 where no epoch or no geometry).
    """
    t_ep = np.array([g.t_gps_s for g in epochs])
    n = len(sol.t_gps_s)
    hdop = np.full(n, np.nan)
    n_use = np.zeros(n, int)
    if not len(t_ep):
        return hdop, n_use
    order = np.argsort(t_ep)
    for i in _finite_rows(sol):
        j = np.searchsorted(t_ep[order], sol.t_gps_s[i])
        cand = [order[k] for k in (j - 1, j) if 0 <= k < len(order)]
        best = min(cand, key=lambda k: abs(t_ep[k] - sol.t_gps_s[i]))
        if abs(t_ep[best] - sol.t_gps_s[i]) > max_dt_s:
            continue
        g = epochs[best]
        use = used_satellites(g, elevation_mask_deg, cn0_mask_dbhz)
        n_use[i] = len(use)
        if len(use) < 4:
            continue
        d = dop_from_geometry(g.sat_pos_ecef_m[use], sol.pos_ecef_m[i], g.systems[use])
        if d is not None:
            hdop[i] = d["hdop"]
    return hdop, n_use


def mean_elevation_deg(epochs: list[GnssEpoch]) -> dict[str, float]:
    """Mean elevation of each satellite over the epochs where it was seen [deg]."""
    acc: dict[str, list[float]] = {}
    for g in epochs:
        for s, el in zip(g.sats, g.el_rad):
            if np.isfinite(el):
                acc.setdefault(s, []).append(float(el))
    return {s: float(np.degrees(np.mean(v))) for s, v in acc.items()}


# --------------------------------------------------------------------------------------------------
# Plots
def plot_error_panels(out_dir, sols: dict, ref: Trajectory, max_dt_s: float = 0.05, offset_enu_m=None,
                      name: str = "comparison_error_per_run.png") -> Path | None:
    """Horizontal error against time, one panel per run, points coloured by fix state."""
    labs = list(sols)
    if not labs:
        return None
    fig, axes = plt.subplots(len(labs), 1, figsize=(10, 2.4 * len(labs) + 0.6), sharex=True, squeeze=False)
    t0 = float(ref.t_gps_s[_finite_rows(ref)[0]])
    for ax, lab in zip(axes[:, 0], labs):
        m = horizontal_errors(sols[lab], ref, max_dt_s, offset_enu_m)
        if len(m.t_gps_s):
            tt = m.t_gps_s - t0
            ax.plot(tt, np.maximum(m.horizontal_m, 1e-4), "-", lw=0.5, color="0.6")
            qs = m.quality if m.quality is not None else np.zeros(len(tt), int)
            for q in np.unique(qs):
                sel = qs == q
                ax.plot(tt[sel], np.maximum(m.horizontal_m[sel], 1e-4), ".", ms=2.5,
                        color=QUALITY_COLOURS.get(int(q), "black"), label=f"Q={int(q)} {QUALITY_NAMES.get(int(q), '')}")
            p95 = float(np.percentile(m.horizontal_m, 95))
            ax.axhline(p95, color="tab:red", ls="--", lw=0.8, label=f"p95 {p95:.3f} m")
            ax.legend(loc="upper right", fontsize=7, ncol=4)
        ax.set_yscale("log")
        ax.set_ylabel("horiz. error [m]")
        ax.set_title(lab, fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    axes[-1, 0].set_xlabel("time since the first reference epoch [s]")
    return _save(fig, Path(out_dir) / name)


def plot_trajectory_by_state(out_dir, sols: dict, ref: Trajectory | None = None, max_dt_s: float = 0.05,
                             offset_enu_m=None, name: str = "comparison_trajectory_state.png") -> Path | None:
    """Trajectory per run: left coloured by fix state, right by horizontal error (with a reference)."""
    labs = [lab for lab in sols if len(_finite_rows(sols[lab]))]
    if not labs:
        return None
    ncol = 2 if ref is not None else 1
    fig, axes = plt.subplots(len(labs), ncol, figsize=(6.0 * ncol, 5.0 * len(labs)), squeeze=False)
    origin = (ref.pos_ecef_m[_finite_rows(ref)[0]] if ref is not None
              else sols[labs[0]].pos_ecef_m[_finite_rows(sols[labs[0]])[0]])
    for r, lab in enumerate(labs):
        s = sols[lab]
        rows = _finite_rows(s)
        e = ecef_to_enu(s.pos_ecef_m[rows], origin)
        ax = axes[r, 0]
        q = np.asarray(getattr(s, "quality", np.zeros(len(s.t_gps_s), int)))[rows]
        for qq in np.unique(q):
            sel = q == qq
            ax.plot(e[sel, 0], e[sel, 1], ".", ms=2.5, color=QUALITY_COLOURS.get(int(qq), "black"),
                    label=f"Q={int(qq)} {QUALITY_NAMES.get(int(qq), '')} ({sel.sum()})")
        ax.set_title(f"{lab}: fix state", fontsize=9)
        ax.legend(loc="best", fontsize=7, markerscale=3)
        if ref is not None:
            m = horizontal_errors(s, ref, max_dt_s, offset_enu_m)
            ax2 = axes[r, 1]
            if len(m.t_gps_s):
                em = ecef_to_enu(s.pos_ecef_m[m.sol_index], origin)
                hv = np.maximum(m.horizontal_m, 1e-3)
                sc = ax2.scatter(em[:, 0], em[:, 1], c=hv, s=3, cmap="viridis_r",
                                 norm=matplotlib.colors.LogNorm(vmin=float(hv.min()), vmax=max(float(hv.max()),
                                                                                               float(hv.min()) * 2)))
                fig.colorbar(sc, ax=ax2, label="horizontal error [m]", shrink=0.8)
            ax2.set_title(f"{lab}: horizontal error", fontsize=9)
        for ax_ in axes[r]:
            ax_.set_aspect("equal", adjustable="datalim")
            ax_.set_xlabel("east [m]")
            ax_.set_ylabel("north [m]")
            ax_.grid(True, alpha=0.3)
    return _save(fig, Path(out_dir) / name)


def plot_satellites_hdop(out_dir, sols: dict, hdops: dict, name: str = "comparison_satellites_hdop.png") -> Path | None:
    """Satellites used (each run's own count) and HDOP (from the epoch geometry) per epoch."""
    labs = list(sols)
    if not labs:
        return None
    t0 = min(float(np.nanmin(s.t_gps_s)) for s in sols.values() if np.isfinite(s.t_gps_s).any())
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, (ax, axh) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for k, lab in enumerate(labs):
        s = sols[lab]
        rows = _finite_rows(s)
        ns = getattr(s, "n_sats", None)
        if ns is not None:
            ax.plot(s.t_gps_s[rows] - t0, np.asarray(ns)[rows], "-", lw=0.8, color=colours[k % len(colours)],
                    label=lab)
        h = hdops.get(lab)
        if h is not None:
            axh.plot(s.t_gps_s[rows] - t0, np.asarray(h)[rows], "-", lw=0.8, color=colours[k % len(colours)],
                     label=lab)
    ax.set_ylabel("satellites used")
    ax.set_title("Satellites used and HDOP per epoch")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=7)
    axh.set_ylabel("HDOP (usable satellites)")
    axh.set_xlabel("time since the first epoch [s]")
    axh.grid(True, alpha=0.3)
    if axh.has_data():
        axh.legend(loc="upper right", fontsize=7)
    return _save(fig, Path(out_dir) / name)


def plot_cs_free_rate(out_dir, rates: dict, elevation_deg: dict[str, float],
                      name: str = "comparison_cs_free_rate.png") -> Path | None:
    """Cycle-slip-free rate per satellite against its mean elevation, one marker series per run.

    Args:
        rates: run label -> ``{satellite: rate in [0, 1]}`` (``Solution.stats["cs_free_rate"]``).
        elevation_deg: satellite -> mean elevation [deg].
    """
    if not rates:
        return None
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    markers = "osD^v<>"
    for k, (lab, r) in enumerate(rates.items()):
        sats = [s for s in r if s in elevation_deg and r[s] is not None]
        if not sats:
            continue
        el = np.array([elevation_deg[s] for s in sats])
        v = np.array([float(r[s]) for s in sats]) * 100.0
        ax.scatter(el, v, marker=markers[k % len(markers)], s=22, label=lab, alpha=0.8)
        if k == 0:
            for s, x, y in zip(sats, el, v):
                ax.annotate(s, (x, y), fontsize=6, xytext=(2, 2), textcoords="offset points")
    ax.set_xlabel("mean elevation [deg]")
    ax.set_ylabel("cycle-slip-free rate [%]")
    ax.set_title("Cycle-slip-free rate per satellite")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, Path(out_dir) / name)


def plot_percentile_table(out_dir, rows: list[dict], name: str = "comparison_table.png") -> Path | None:
    """The horizontal and vertical 68/95/99 % errors of each run as a table image (the paper's Table 3).

    Args:
        rows: dictionaries with ``run`` and ``h_p68_m``, ``h_p95_m``, ``h_p99_m``, ``v_p68_m``, ``v_p95_m``,
            ``v_p99_m`` (None shown as "-").
    """
    if not rows:
        return None
    cols = ["h 68%", "h 95%", "h 99%", "v 68%", "v 95%", "v 99%"]
    keys = ["h_p68_m", "h_p95_m", "h_p99_m", "v_p68_m", "v_p95_m", "v_p99_m"]
    cells = [[("-" if r.get(k) is None else f"{r[k]:.3f}") for k in keys] for r in rows]
    fig, ax = plt.subplots(figsize=(8.5, 0.45 * len(rows) + 1.2))
    ax.axis("off")
    tab = ax.table(cellText=cells, rowLabels=[r["run"] for r in rows], colLabels=cols, loc="center",
                   cellLoc="center")
    tab.auto_set_font_size(False)
    tab.set_fontsize(9)
    tab.scale(1.0, 1.3)
    ax.set_title("Position error percentiles [m] (horizontal, vertical)", fontsize=10)
    return _save(fig, Path(out_dir) / name)
