"""Accuracy of a solution against a reference trajectory: the ``metrics.json`` of INTERFACE.md.

Epochs are matched by nearest time (each reference epoch takes the solution epoch closest in time, if
within ``max_dt_s``). Only reference epochs inside the solution's processed time span count, and a reference much
denser than the solution (a 100 Hz truth) is thinned to the row nearest each solution epoch. Errors are solution minus reference, in the local east-north-up frame at the
reference's first point, minus an optional known constant offset ``offset_enu_m`` (the offset of the
reference w.r.t. the solution's frame, e.g. a reference computed with another base position).
Horizontal error = hypot(east, north); vertical error = |up|. Percentiles are ``numpy.percentile`` (linear).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .gnss.geodesy import ecef_to_enu_rotation, ecef_to_geodetic
from .records import Solution, Trajectory

PERCENTILES = (50, 68, 95, 99)


@dataclass
class MatchedErrors:
    """Per-epoch errors at the matched reference epochs.

    Attributes:
        t_gps_s: reference epoch times [s] that have a solution.
        err_enu_m: (n, 3) solution minus reference (minus offset) in ENU at ``origin_ecef_m`` [m].
        horizontal_m, vertical_m: hypot(e, n) and |u| [m].
        sol_index, ref_index: indices of the matched rows in the solution and in the reference.
        quality: solution Q of the matched rows (None when the solution has none).
        n_sats: satellites used of the matched rows (None for a :class:`Trajectory`).
        n_reference: number of reference epochs.
        origin_ecef_m: the ENU origin (the reference's first point) [m].
    """

    t_gps_s: np.ndarray
    err_enu_m: np.ndarray
    horizontal_m: np.ndarray
    vertical_m: np.ndarray
    sol_index: np.ndarray
    ref_index: np.ndarray
    quality: np.ndarray | None
    n_sats: np.ndarray | None
    n_reference: int
    origin_ecef_m: np.ndarray


def match_epochs(t_sol_s: np.ndarray, t_ref_s: np.ndarray, max_dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-time matching, vectorised.

    Args:
        t_sol_s: solution times, sorted ascending [s].
        t_ref_s: reference times [s].
        max_dt_s: largest accepted |dt| [s].

    Returns:
        (ref_index, sol_index) of the matched pairs, in reference order.
    """
    t_sol_s = np.asarray(t_sol_s, float)
    t_ref_s = np.asarray(t_ref_s, float)
    if len(t_sol_s) == 0 or len(t_ref_s) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    j = np.searchsorted(t_sol_s, t_ref_s)
    lo = np.clip(j - 1, 0, len(t_sol_s) - 1)
    hi = np.clip(j, 0, len(t_sol_s) - 1)
    take_hi = np.abs(t_sol_s[hi] - t_ref_s) < np.abs(t_sol_s[lo] - t_ref_s)
    best = np.where(take_hi, hi, lo)
    ok = np.abs(t_sol_s[best] - t_ref_s) <= max_dt_s
    return np.flatnonzero(ok), best[ok]


def _reference_rows(ref: Trajectory, sol, max_dt_s: float) -> np.ndarray:
    """Reference rows that count: finite, inside the solution's processed time span, and - when the reference is
    much denser than the solution (a 100 Hz truth against 1 Hz epochs) - only the row nearest to each nominal
    solution epoch, so that availability means "share of reference epochs with a solution" at the solution's
    rate and each solution epoch is compared with the truth at its own time."""
    ok = np.isfinite(ref.t_gps_s) & np.all(np.isfinite(ref.pos_ecef_m), axis=1)
    t_all = np.asarray(sol.t_gps_s, float)
    t_all = t_all[np.isfinite(t_all)]
    if t_all.size:
        ok &= (ref.t_gps_s >= t_all.min() - max_dt_s) & (ref.t_gps_s <= t_all.max() + max_dt_s)
    rows = np.flatnonzero(ok)
    if rows.size > 2 and t_all.size > 2:
        d_ref = float(np.median(np.diff(ref.t_gps_s[rows])))
        d_sol = float(np.median(np.diff(np.sort(t_all))))
        if d_ref > 0 and d_ref < 0.75 * d_sol:
            ts = np.sort(t_all)
            j = np.clip(np.searchsorted(ts, ref.t_gps_s[rows]), 1, ts.size - 1)
            near = np.minimum(np.abs(ts[j] - ref.t_gps_s[rows]), np.abs(ts[j - 1] - ref.t_gps_s[rows]))
            # processed epochs: keep the reference row nearest to each; between epochs (or at failed epochs that
            # still have a time) the nominal grid of the solution decides
            phase = (ref.t_gps_s[rows] - ts[0]) / d_sol
            on_grid = np.abs(phase - np.round(phase)) * d_sol <= d_ref / 2 + 1e-9
            rows = rows[(near <= d_ref / 2 + 1e-9) | on_grid]
    return rows


def _valid_rows(sol) -> np.ndarray:
    return np.flatnonzero(np.isfinite(sol.t_gps_s) & np.all(np.isfinite(sol.pos_ecef_m), axis=1))


def horizontal_errors(sol: Solution | Trajectory, ref: Trajectory, max_dt_s: float = 0.05,
                      offset_enu_m=None) -> MatchedErrors:
    """Per-epoch ENU errors of a solution at the reference epochs it covers (for plots and metrics)."""
    valid = _valid_rows(sol)
    order = valid[np.argsort(sol.t_gps_s[valid], kind="stable")]
    t_sol = sol.t_gps_s[order]
    finite = np.flatnonzero(np.isfinite(ref.t_gps_s) & np.all(np.isfinite(ref.pos_ecef_m), axis=1))
    if len(finite) == 0:
        raise ValueError("the reference trajectory has no finite position")
    origin = ref.pos_ecef_m[finite[0]]
    ref_ok = _reference_rows(ref, sol, max_dt_s)
    ri, si_sorted = match_epochs(t_sol, ref.t_gps_s[ref_ok], max_dt_s)
    ref_index = ref_ok[ri]
    sol_index = order[si_sorted]
    lat, lon, _ = ecef_to_geodetic(origin)
    rot = ecef_to_enu_rotation(lat, lon)
    err = (sol.pos_ecef_m[sol_index] - ref.pos_ecef_m[ref_index]) @ rot.T
    if offset_enu_m is not None:
        err = err - np.asarray(offset_enu_m, float)
    q = getattr(sol, "quality", None)
    ns = getattr(sol, "n_sats", None)
    return MatchedErrors(
        t_gps_s=ref.t_gps_s[ref_index], err_enu_m=err, horizontal_m=np.hypot(err[:, 0], err[:, 1]),
        vertical_m=np.abs(err[:, 2]), sol_index=sol_index, ref_index=ref_index,
        quality=None if q is None else np.asarray(q)[sol_index],
        n_sats=None if ns is None else np.asarray(ns)[sol_index],
        n_reference=len(ref_ok), origin_ecef_m=origin)


def error_stats(values_m: np.ndarray) -> dict:
    """p50/p68/p95/p99, rms and max of non-negative errors (None for each when empty)."""
    v = np.asarray(values_m, float)
    if v.size == 0:
        return {**{f"p{p}": None for p in PERCENTILES}, "rms": None, "max": None}
    out = {f"p{p}": float(np.percentile(v, p)) for p in PERCENTILES}
    out["rms"] = float(np.sqrt(np.mean(v * v)))
    out["max"] = float(np.max(v))
    return out


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def _fix_timing(sol, valid: np.ndarray, m, threshold_m: float) -> dict:
    """Time to first fix [s], fix rate from the first fix on, and the 3-D wrong-fix count (Q=1 epochs farther
    than ``threshold_m`` from the reference in 3-D, the issue-9 definition; ``wrong_fix_rate`` is horizontal)."""
    t = np.asarray(sol.t_gps_s, float)[valid]
    q = np.asarray(sol.quality)[valid]
    out: dict = {"time_to_first_fix_s": None, "fix_rate_after_first_fix": None}
    if (q == 1).any():
        tf = float(t[q == 1].min())
        out["time_to_first_fix_s"] = tf - float(t.min())
        out["fix_rate_after_first_fix"] = float(np.mean(q[t >= tf] == 1))
    fixed = m.quality == 1
    err3 = np.sqrt(m.horizontal_m ** 2 + m.vertical_m ** 2)
    out["n_fixed_matched"] = int(fixed.sum())
    out["n_wrong_fix_3d"] = int((fixed & (err3 > threshold_m)).sum())
    out["wrong_fix_rate_3d"] = float(out["n_wrong_fix_3d"] / fixed.sum()) if fixed.any() else 0.0
    out["fixed_horizontal_error_m"] = error_stats(m.horizontal_m[fixed]) if fixed.any() else None
    return out


def evaluate(sol: Solution | Trajectory, ref: Trajectory, max_dt_s: float = 0.05, offset_enu_m=None,
             wrong_fix_threshold_m: float = 0.30) -> dict:
    """Metrics of a solution (ours, or an RTKLIB ``.pos`` read as a Trajectory) against a reference.

    Args:
        sol: the solution.
        ref: the reference trajectory.
        max_dt_s: largest time difference of a matched pair [s].
        offset_enu_m: known constant (east, north, up) offset of the solution frame w.r.t. the reference,
            subtracted from the errors [m].
        wrong_fix_threshold_m: a fixed epoch (Q=1) with a horizontal error above this counts as a wrong fix [m].

    Returns:
        The ``metrics.json`` dictionary: ``mode``, ``solver``, ``n_epochs`` (matched), ``n_reference_epochs``,
        ``availability`` (matched / reference epochs), ``horizontal_error_m`` and ``vertical_error_m``
        ({p50, p68, p95, p99, rms, max}), ``fix_rate`` (Q=1 share of the solution's epochs),
        ``wrong_fix_rate`` (share of matched fixed epochs with a horizontal error above the threshold),
        ``runtime_s``, ``realtime_factor``, ``epoch_latency_ms`` (online solvers), velocity/yaw errors when
        both sides have them, and the solver's ``stats`` (cycle slips, outliers, ...). Undefined values are None.
    """
    m = horizontal_errors(sol, ref, max_dt_s, offset_enu_m)
    valid = _valid_rows(sol)
    out: dict = {
        "mode": getattr(sol, "mode", "") or "",
        "solver": getattr(sol, "solver", "") or "",
        "n_epochs": int(len(m.t_gps_s)),
        "n_reference_epochs": int(m.n_reference),
        "n_solution_epochs": int(len(valid)),
        "availability": float(len(m.t_gps_s) / m.n_reference) if m.n_reference else 0.0,
        "horizontal_error_m": error_stats(m.horizontal_m),
        "vertical_error_m": error_stats(m.vertical_m),
        "max_dt_s": float(max_dt_s),
    }
    if offset_enu_m is not None:
        out["offset_enu_m"] = [float(x) for x in offset_enu_m]
    q = getattr(sol, "quality", None)
    if q is not None and len(valid):
        qv = np.asarray(q)[valid]
        out["fix_rate"] = float(np.mean(qv == 1))
        fixed = m.quality == 1
        out["wrong_fix_rate"] = (float(np.mean(m.horizontal_m[fixed] > wrong_fix_threshold_m)) if fixed.any()
                                 else 0.0)
        out["wrong_fix_threshold_m"] = float(wrong_fix_threshold_m)
        out.update(_fix_timing(sol, valid, m, wrong_fix_threshold_m))
    else:
        out["fix_rate"] = None
        out["wrong_fix_rate"] = None
    runtime = float(getattr(sol, "runtime_s", 0.0) or 0.0)
    out["runtime_s"] = runtime
    duration = float(np.ptp(sol.t_gps_s[valid])) if len(valid) > 1 else 0.0
    out["duration_s"] = duration
    out["realtime_factor"] = duration / runtime if runtime > 0 else None
    lat_s = getattr(sol, "epoch_latency_s", None)
    out["epoch_latency_ms"] = None
    if lat_s is not None and len(lat_s):
        ms = np.asarray(lat_s, float)
        ms = ms[np.isfinite(ms)] * 1e3
        out["epoch_latency_ms"] = ({"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)),
                                    "p99": float(np.percentile(ms, 99)), "max": float(ms.max())} if ms.size
                                   else None)
    # velocity and yaw, when both sides have them
    sv = getattr(sol, "vel_enu_mps", None)
    if sv is not None and ref.vel_enu_mps is not None and len(m.t_gps_s):
        dv = sv[m.sol_index] - ref.vel_enu_mps[m.ref_index]
        ok = np.all(np.isfinite(dv), axis=1)
        if ok.any():
            out["horizontal_velocity_error_mps"] = error_stats(np.hypot(dv[ok, 0], dv[ok, 1]))
    sr = getattr(sol, "rpy_rad", None)
    if sr is not None and ref.rpy_rad is not None and len(m.t_gps_s):
        d = _wrap_deg(np.degrees(sr[m.sol_index] - ref.rpy_rad[m.ref_index]))
        ok = np.all(np.isfinite(d), axis=1)
        if ok.any():
            out["roll_pitch_error_deg"] = error_stats(np.abs(d[ok, :2]).ravel())
            out["yaw_error_deg"] = error_stats(np.abs(d[ok, 2]))
    stats = getattr(sol, "stats", None) or {}
    for k, v in stats.items():
        if k not in out:
            out[k] = v
    return out


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, Path):
        return str(v)
    return v


def write_metrics(path, metrics: dict) -> Path:
    """Write metrics as strict JSON (NaN/inf become null; numpy types converted), indented."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(metrics), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return path
