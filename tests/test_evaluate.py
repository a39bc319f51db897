"""Evaluation: exact percentiles on synthetic errors, matching, availability, offsets, metrics.json, plots."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fgo_nav.evaluate import evaluate, horizontal_errors, match_epochs, write_metrics
from fgo_nav.gnss.geodesy import ecef_to_enu, enu_to_ecef, geodetic_to_ecef
from fgo_nav.plots import plot_comparison, plot_solution
from fgo_nav.records import Solution, Trajectory

T0 = 1.3e9


def _reference(n: int = 600, dt_s: float = 1.0) -> Trajectory:
    origin = geodetic_to_ecef(np.radians(43.6), np.radians(1.44), 150.0)
    k = np.arange(n)
    # a loop of 1.5 km radius: the local frames along it differ from the origin's by up to ~0.01 deg
    enu = np.stack([1500 * np.sin(k / 100.0), 1500 * (1 - np.cos(k / 100.0)), 2.0 * np.sin(k / 30.0)], 1)
    return Trajectory(t_gps_s=T0 + dt_s * k.astype(float), pos_ecef_m=enu_to_ecef(enu, origin))


def _solution_with_errors(ref: Trajectory, err_enu_m: np.ndarray, dt_s: float = 0.0) -> Solution:
    n = len(ref.t_gps_s)
    sol = Solution.empty(n, "float-rtk", "batch")
    sol.t_gps_s[:] = ref.t_gps_s + dt_s
    origin = ref.pos_ecef_m[0]
    sol.pos_ecef_m[:] = enu_to_ecef(ecef_to_enu(ref.pos_ecef_m, origin) + err_enu_m, origin)
    sol.quality[:] = 2
    sol.n_sats[:] = 12
    return sol


def test_exact_percentiles():
    ref = _reference()
    rng = np.random.default_rng(5)
    err = rng.normal(0, [0.3, 0.5, 0.8], (len(ref.t_gps_s), 3)) + [0.1, -0.2, 0.05]
    sol = _solution_with_errors(ref, err, dt_s=0.01)
    m = evaluate(sol, ref)
    h = np.hypot(err[:, 0], err[:, 1])
    v = np.abs(err[:, 2])
    for p in (50, 68, 95, 99):
        assert m["horizontal_error_m"][f"p{p}"] == pytest.approx(np.percentile(h, p), abs=1e-6)
        assert m["vertical_error_m"][f"p{p}"] == pytest.approx(np.percentile(v, p), abs=1e-6)
    assert m["horizontal_error_m"]["rms"] == pytest.approx(np.sqrt(np.mean(h ** 2)), abs=1e-6)
    assert m["horizontal_error_m"]["max"] == pytest.approx(h.max(), abs=1e-6)
    assert m["vertical_error_m"]["max"] == pytest.approx(v.max(), abs=1e-6)
    assert m["n_epochs"] == len(ref.t_gps_s) and m["availability"] == 1.0
    assert m["mode"] == "float-rtk" and m["solver"] == "batch" and m["fix_rate"] == 0.0


def test_constant_offset_and_its_removal():
    ref = _reference(100)
    off = np.array([3.0, 4.0, -1.5])
    sol = _solution_with_errors(ref, np.tile(off, (100, 1)))
    m = evaluate(sol, ref)
    for key in ("p50", "p68", "p95", "p99", "rms", "max"):
        assert m["horizontal_error_m"][key] == pytest.approx(5.0, abs=1e-6)
        assert m["vertical_error_m"][key] == pytest.approx(1.5, abs=1e-6)
    m0 = evaluate(sol, ref, offset_enu_m=off)
    assert m0["horizontal_error_m"]["max"] < 1e-6 and m0["vertical_error_m"]["max"] < 1e-6
    assert m0["offset_enu_m"] == off.tolist()


def test_matching_availability_and_fix_rate():
    ref = _reference(200)
    sol = _solution_with_errors(ref, np.zeros((200, 3)))
    sol.t_gps_s[1:51] += 0.2           # outside max_dt_s = 0.05: no match
    sol.pos_ecef_m[51:61] = np.nan     # no position
    sol.pos_ecef_m[0] = np.nan
    sol.quality[61:101] = 1
    m = evaluate(sol, ref, max_dt_s=0.05)
    assert m["n_epochs"] == 139 and m["availability"] == pytest.approx(139 / 200)
    assert m["n_solution_epochs"] == 189
    assert m["fix_rate"] == pytest.approx(40 / 189)
    assert m["wrong_fix_rate"] == 0.0
    e = horizontal_errors(sol, ref, 0.05)
    np.testing.assert_array_equal(e.ref_index, np.arange(61, 200))
    m2 = evaluate(sol, ref, max_dt_s=0.25)
    assert m2["n_epochs"] == 189


def test_dense_reference_is_thinned_to_the_solution_epochs():
    ref = _reference(2001, dt_s=0.01)             # 100 Hz truth over 20 s
    sol = _solution_with_errors(ref, np.zeros((2001, 3)))
    keep = np.arange(0, 2001, 100)                # a 1 Hz solution
    for name in ("t_gps_s", "pos_ecef_m", "quality", "n_sats"):
        setattr(sol, name, getattr(sol, name)[keep])
    sol.pos_ecef_m[5] = np.nan                    # one epoch without a position
    m = evaluate(sol, ref, max_dt_s=0.05)
    assert m["n_reference_epochs"] == 21
    assert m["n_epochs"] == 20 and m["availability"] == pytest.approx(20 / 21)
    e = horizontal_errors(sol, ref, 0.05)
    np.testing.assert_array_equal(ref.t_gps_s[e.ref_index], sol.t_gps_s[np.isfinite(sol.pos_ecef_m[:, 0])])


def test_match_epochs_against_brute_force():
    rng = np.random.default_rng(1)
    t_sol = np.sort(rng.uniform(0, 100, 300))
    t_ref = rng.uniform(-5, 105, 400)
    ri, si = match_epochs(t_sol, t_ref, 0.1)
    d = np.abs(t_ref[:, None] - t_sol[None, :])
    best = d.argmin(1)
    ok = d[np.arange(len(t_ref)), best] <= 0.1
    np.testing.assert_array_equal(ri, np.flatnonzero(ok))
    np.testing.assert_array_equal(si, best[ok])


def test_runtime_latency_stats_and_json(tmp_path):
    ref = _reference(100)
    sol = _solution_with_errors(ref, np.zeros((100, 3)))
    sol.runtime_s = 9.9
    sol.epoch_latency_s = np.linspace(0.001, 0.1, 100)
    sol.stats = {"outliers_rejected": {"code": 3, "phase": 1, "doppler": 0}, "cs_free_rate": {"G12": 0.57},
                 "cycle_slips": {"detected": np.int64(4)}}
    sol.quality[:10] = 1
    m = evaluate(sol, ref)
    assert m["realtime_factor"] == pytest.approx(99.0 / 9.9)
    assert m["epoch_latency_ms"]["p50"] == pytest.approx(np.percentile(sol.epoch_latency_s * 1e3, 50))
    assert m["epoch_latency_ms"]["max"] == pytest.approx(100.0)
    assert m["outliers_rejected"]["code"] == 3 and m["cs_free_rate"] == {"G12": 0.57}
    m["something"] = float("nan")
    p = write_metrics(tmp_path / "metrics.json", m)
    back = json.loads(p.read_text())  # strict JSON: NaN became null
    assert back["something"] is None and back["cycle_slips"]["detected"] == 4
    assert back["horizontal_error_m"]["p95"] == pytest.approx(m["horizontal_error_m"]["p95"])


def test_no_overlap_gives_nulls():
    ref = _reference(10)
    sol = _solution_with_errors(ref, np.zeros((10, 3)), dt_s=1000.0)
    m = evaluate(sol, ref)
    assert m["n_epochs"] == 0 and m["availability"] == 0.0 and m["horizontal_error_m"]["p50"] is None


def test_plots_are_written(tmp_path):
    ref = _reference(120)
    rng = np.random.default_rng(2)
    sol = _solution_with_errors(ref, rng.normal(0, 0.2, (120, 3)))
    sol.quality[::3] = 1
    sol.stats["hdop"] = np.full(120, 0.9)
    files = plot_solution(tmp_path / "one", sol, ref, label="test")
    assert [f.name for f in files] == ["horizontal_error.png", "error_cdf.png", "trajectory.png", "satellites.png"]
    for f in files:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 10_000
    files = plot_solution(tmp_path / "noref", sol)
    assert [f.name for f in files] == ["trajectory.png", "satellites.png"]
    other = _solution_with_errors(ref, rng.normal(0, 1.0, (120, 3)))
    files = plot_comparison(tmp_path / "cmp", {"a": sol, "b": other}, ref)
    assert len(files) == 3 and all(f.stat().st_size > 10_000 for f in files)
