"""Loosely coupled IMU + position-fix graph: exact recovery, NHC in outages (simulated), real-IMU gaps."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest

from fgo_nav.estimators.loose import (LooseParams, LooseProblem, carve_gaps, carve_problem_gaps, imu_segments,
                                      solve_batch, solve_causal)
from test_vehicle_factors import simulate_planar

# a suburban-like drive: turns, straights, speed changes, one stop
SUBURBAN = [(5, 2.0, 0.0), (25, 0.0, 0.0), (15, 0.0, 0.1), (20, 0.3, 0.0), (10, 0.0, -0.15), (30, 0.0, 0.0),
            (5, -1.0, 0.0), (20, 0.0, 0.08), (5, -1.6, 0.0), (15, 0.0, 0.0), (5, 2.0, 0.0), (20, 0.0, -0.1),
            (30, 0.0, 0.0), (15, 0.0, 0.12), (20, -0.2, 0.0), (20, 0.0, -0.05), (30, 0.0, 0.0)]
OUTAGES_S = (40.0, 100.0, 175.0, 240.0)


def _sim_problem(sim, fix_step=100, outages=(), outage_s=30.0, sigma_m=0.02, seed=2):
    rng = np.random.default_rng(seed)
    idx = sim.every(fix_step)
    t = sim.t_s[idx]
    fixes = sim.pos_nav_m[idx] + rng.normal(size=(len(idx), 3)) * sigma_m
    prob = LooseProblem(t, fixes, np.full((len(idx), 3), max(sigma_m, 1e-3)), sim.imu,
                        gtsam.Pose3(gtsam.Rot3(sim.nav_R_body[0]), sim.pos_nav_m[0]), sim.vel_nav_mps[0])
    prob, gaps = carve_problem_gaps(prob, [t[0] + s for s in outages], outage_s)
    return prob, idx, gaps


def test_imu_segments_cover_the_interval_exactly():
    t = np.arange(0.0, 1.0, 0.01)
    idx, dt = imu_segments(t, 0.105, 0.5)
    assert idx[0] == 10 and idx[-1] == 49
    assert dt.sum() == pytest.approx(0.395)
    assert dt[0] == pytest.approx(0.005)


def test_noise_free_drive_is_recovered_exactly_with_all_constraints():
    sim = simulate_planar(SUBURBAN[:8])
    prob, idx, _ = _sim_problem(sim, sigma_m=0.0)
    p = LooseParams(fix_sigma_floor_m=(1e-3, 1e-3, 1e-3))
    sol = solve_batch(prob, p)
    assert np.abs(sol.pos_nav_m - sim.pos_nav_m[idx]).max() < 1e-5
    assert np.abs(sol.vel_nav_mps - sim.vel_nav_mps[idx]).max() < 1e-5
    assert np.abs(sol.bias_acc_mps2).max() < 1e-5


def _outage_end_errors(seeds, configs):
    err = {name: [] for name in configs}
    for seed in seeds:
        sim = simulate_planar(SUBURBAN, grade="mti", vibration_mps2=0.1, idle_vibration_mps2=0.01, seed=seed)
        prob, idx, gaps = _sim_problem(sim, outages=OUTAGES_S)
        truth = sim.pos_nav_m[idx]
        for name, p in configs.items():
            sol, _, _ = solve_causal(prob, p)
            err[name] += [np.linalg.norm((sol.pos_nav_m[g[-1]] - truth[g[-1]])[:2]) for g in gaps]
    return {k: float(np.median(v)) for k, v in err.items()}


_BASE = LooseParams(accel_noise_density=1e-3, gyro_noise_density=1e-3, gyro_bias_rw=2e-5, accel_bias_rw=4e-5)
_PAPER = replace(_BASE, zupt=False, zaru=False)
_HALF = replace(_PAPER, vehicle=replace(_BASE.vehicle, nhc_speed_factors=(0.02, 0.04)))


def test_nhc_halves_the_error_at_the_end_of_30s_outages():
    """Simulated Xsens MTi (the paper's IMU grade), suburban-like drive, 4 outages of 30 s, 3 seeds, the
    paper's NHC sigmas at the default 10 Hz. Measured: 20.8 m without, 8.1 m with NHC (0.39)."""
    med = _outage_end_errors(range(3), {"without": _BASE.without_constraints(), "paper": _PAPER})
    assert med["paper"] <= 0.5 * med["without"], med


@pytest.mark.slow
def test_nhc_outage_errors_8_seeds_paper_and_half_sigmas():
    """8 seeds, 32 outages. Measured pooled medians: without constraints 20.8 m; NHC with the paper's sigmas
    [0.04, 0.08] x speed at 10 Hz 7.8 m (0.38; once per epoch it was 10.5 m, 0.51); half the paper's
    sigmas 5.9 m (0.28)."""
    med = _outage_end_errors(range(8), {"without": _BASE.without_constraints(), "paper": _PAPER, "half": _HALF})
    assert med["half"] <= 0.5 * med["without"], med
    assert med["paper"] <= 0.5 * med["without"], med


def test_stop_tie_replaces_imu_factors_during_stops():
    segs = [(4, 2.5, 0.0), (10, 0.0, 0.0), (4, -2.5, 0.0), (30, 0.0, 0.0), (4, 2.5, 0.0), (10, 0.0, 0.1)]
    sim = simulate_planar(segs, accel_noise_density=2e-3, gyro_noise_density=2e-4, vibration_mps2=0.2,
                          idle_vibration_mps2=0.01, accel_bias_mps2=(0.03, 0.02, -0.02), seed=4)
    prob, idx, gaps = _sim_problem(sim, outages=[17.0], outage_s=32.0)
    p = LooseParams(stop_tie=True)
    sol = solve_batch(prob, p)
    assert sol.stationary[gaps[0][3:-2]].all()
    causal, bld, _ = solve_causal(prob, p)
    kinds = [type(bld.graph.at(i)).__name__ for i in range(bld.graph.size())]
    n_tied = int(bld.tied.sum())
    # ties only inside stops (the first epochs of a stop are confirmed late and keep their IMU factor)
    assert n_tied >= 20 and not np.any(bld.tied[1:] & ~(sol.stationary[1:] & sol.stationary[:-1]))
    assert kinds.count("CombinedImuFactor") == len(idx) - 1 - n_tied
    assert kinds.count("BetweenFactorPose3") == n_tied
    stop = gaps[0][-3]
    assert np.linalg.norm(sol.pos_nav_m[stop] - sim.pos_nav_m[idx][stop]) < 0.2


def test_carve_gaps():
    t = np.arange(10.0)
    f, g = carve_gaps(t, np.zeros((10, 3)), [2.0, 7.0], 2.0)
    assert [list(x) for x in g] == [[2, 3], [7, 8]]
    assert np.isnan(f[[2, 3, 7, 8]]).all() and np.isfinite(f[[0, 1, 4, 5, 6, 9]]).all()


# --------------------------------------------------------------------------------------------------
# Real IMU (rtklibexplorer drive): constraints reduce the end-of-gap error
def _bench_module():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_real_imu_gaps

    return bench_real_imu_gaps


def test_real_drive_constraints_reduce_end_of_gap_error(drive_dir):
    bench = _bench_module()
    prob, p, enu_all = bench.load_drive(drive_dir / "drive_0708", rate_hz=2.0)
    t = prob.t_gps_s
    n = int(np.searchsorted(t, t[0] + 200.0))
    gp, gaps = carve_problem_gaps(prob, [t[0] + s for s in (60.0, 110.0, 165.0)], 20.0)
    err = {}
    for name, pp in (("imu", p.without_constraints()), ("constrained", p)):
        sol, _, _ = solve_causal(gp, pp, n_epochs=n)
        err[name] = np.array([np.linalg.norm((sol.antenna_nav_m[g[-1]] - enu_all[g[-1]])[:2]) for g in gaps])
        used = np.isfinite(gp.fix_pos_nav_m[:n, 0])
        # with the fixes the causal solution follows them at the cm level
        fit = np.linalg.norm((sol.antenna_nav_m - enu_all[:n])[used][:, :2], axis=1)
        assert np.median(fit) < 0.03, (name, np.median(fit))
    assert np.median(err["constrained"]) < 0.7 * np.median(err["imu"]), err
    # the drive stands still for ~38 s at the start: ZUPT/ZARU epochs are found there and nowhere fast
    assert sol.stationary[: int(30 * 2)].mean() > 0.9
    fs = gp.fix_speed_mps[:n][sol.stationary]
    assert np.all(fs[np.isfinite(fs)] < p.immobility.doppler_speed_threshold_mps)


# --------------------------------------------------------------------------------------------------
# The project's simulator (fgo_nav.sim: suburban trajectory with stops, road grades, Earth rotation, MTi IMU)
def _bench_vehicle():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_vehicle

    return bench_vehicle


def test_project_sim_stop_detection_and_drift_over_a_60s_stop():
    bench = _bench_vehicle()
    r = bench.project_sim_acceptance(seed=0, duration_s=900.0, names=("IMU only", "NHC+ZUPT+ZARU"))
    assert r["stop_s"] > 55.0
    con = r["NHC+ZUPT+ZARU"]
    assert con["stop_drift_m"] < 0.2, con
    assert r["IMU only"]["stop_drift_m"] > 10.0
    # against the strict truth (speed < 1 mm/s at the epoch): the creeping ends of the stops (a few cm/s,
    # invisible to the window tests) are caught by the integrated-specific-force edge test
    assert con["wrong_stationary"] < 0.01, con


@pytest.mark.slow
def test_project_sim_nhc_halves_end_of_outage_error():
    """3 seeds x 1800 s, 18 outages of 30 s. Measured pooled medians: IMU only 14.0 m; NHC with the paper's
    sigmas at 10 Hz (default) 5.0 m (ratio 0.36), the same once per 1 s epoch 8.2 m (0.58: the NHC sees the
    pitch error only as speed x angle at 0.08 x speed, too weak once a second to hold the gyro's pitch random
    walk that leaks gravity into the forward axis)."""
    bench = _bench_vehicle()
    err = {"IMU only": [], "NHC": [], "NHC 1/epoch": []}
    for seed in range(3):
        r = bench.project_sim_acceptance(seed=seed, names=tuple(err))
        for k in err:
            err[k] += list(r[k]["end_m"])
    med = {k: float(np.median(v)) for k, v in err.items()}
    assert med["NHC"] <= 0.5 * med["IMU only"], med
    assert med["NHC"] < med["NHC 1/epoch"], med
