"""NHC formulations in a campaign-long graph: exact Python CustomFactor vs native re-linearised containers.

A 1-hour planar drive (1 Hz position fixes with a 30 s outage every 5 min, 100 Hz IMU, CombinedImuFactor,
GPSFactorArm, NHC at every epoch; 3600 epochs, ~10.8k variables). Levenberg-Marquardt from the same
perturbed initial values, for

- ``native``: no NHC at all (the floor),
- ``container``: NHC as ``LinearContainerFactor`` (analytic 2x6/2x3 blocks), outer loop of LM solves with
  re-linearised containers (:func:`factors.vehicle.optimize_with_nhc`),
- ``exact``: NHC as a Python ``CustomFactor`` per epoch (the reference),
- ``fixed-lag exact``: the CustomFactor inside an ``IncrementalFixedLagSmoother`` (10 s lag), per-epoch cost.

Prints the median CPU time (``time.process_time``: the machine is shared) of ``--runs`` runs of each, LM
iterations, and the largest position/velocity difference
between the container and the exact solutions.

Run: ``cd /work/main && PYTHONPATH=. python3 benchmarks/bench_vehicle.py [--epochs 3600] [--runs 3]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from factors.vehicle import nhc_factor, optimize_with_nhc, relinearize_nhc  # noqa: E402
from fgo_nav.estimators.loose import LooseParams, LooseProblem, _Builder, carve_problem_gaps  # noqa: E402
from test_vehicle_factors import simulate_planar  # noqa: E402


def drive_segments(duration_s: float, seed: int = 0):
    """Random suburban-like segments: straights, turns of +-0.05..0.15 rad/s, speed changes, stops."""
    rng = np.random.default_rng(seed)
    segs, t, speed = [], 0.0, 0.0
    while t < duration_s:
        r = rng.random()
        if speed < 1.0:
            d = 5.0
            segs.append((d, 2.0, 0.0))
            speed += 10.0
        elif r < 0.08:
            d = 5.0
            segs.append((d, -speed / d, 0.0))
            segs.append((20.0, 0.0, 0.0))
            speed = 0.0
            t += 20.0
        elif r < 0.5:
            d = float(rng.uniform(10, 30))
            segs.append((d, 0.0, float(rng.choice([-1, 1]) * rng.uniform(0.05, 0.15))))
        else:
            d = float(rng.uniform(10, 40))
            a = float(np.clip(rng.normal(0, 0.2), (2.0 - speed) / d, (18.0 - speed) / d))
            segs.append((d, a, 0.0))
            speed += a * d
        t += d
    return segs


def build(n_epochs: int, seed: int = 0):
    """Simulated drive, its problem (outages carved) and perturbed initial values."""
    t0 = time.process_time()
    sim = simulate_planar(drive_segments(n_epochs + 60, seed), grade="mti", vibration_mps2=0.1, seed=seed)
    idx = sim.every(100)[:n_epochs]
    rng = np.random.default_rng(seed + 1)
    t = sim.t_s[idx]
    fixes = sim.pos_nav_m[idx] + rng.normal(size=(len(idx), 3)) * 0.02
    prob = LooseProblem(t, fixes, np.full((len(idx), 3), 0.02), sim.imu,
                        gtsam.Pose3(gtsam.Rot3(sim.nav_R_body[0]), sim.pos_nav_m[0]), sim.vel_nav_mps[0])
    prob, gaps = carve_problem_gaps(prob, [t[0] + s for s in np.arange(150.0, t[-1] - t[0] - 40, 300.0)], 30.0)
    t_sim = time.process_time() - t0
    return sim, idx, prob, t_sim


def make_graph(sim, idx, prob, p: LooseParams, seed: int = 0):
    """The whole graph via the estimator's builder, initial values = truth perturbed."""
    rng = np.random.default_rng(seed + 2)
    bld = _Builder(prob, p)
    t0 = time.process_time()
    for k, i in enumerate(idx):
        pose = gtsam.Pose3(gtsam.Rot3(sim.nav_R_body[i]), sim.pos_nav_m[i]).retract(
            np.concatenate([rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.5]))
        vel = sim.vel_nav_mps[i] + rng.normal(size=3) * 0.1
        bld.epoch(k, pose, vel, gtsam.imuBias.ConstantBias())
    return bld, time.process_time() - t0


def lm_params():
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(100)
    return lm


def run_native(bld_nonhc):
    opt = gtsam.LevenbergMarquardtOptimizer(bld_nonhc.graph, bld_nonhc.values, lm_params())
    t0 = time.process_time()
    est = opt.optimize()
    return time.process_time() - t0, est, {"iterations": int(opt.iterations())}


def run_container(bld):
    relinearize_nhc(bld.nhc_slots, bld.values)  # back to the initial linearisation for a fair repeat
    t0 = time.process_time()
    est, info = optimize_with_nhc(bld.graph, bld.values, bld.nhc_slots, lm_params())
    dt = time.process_time() - t0
    return dt, est, {"iterations": info.lm_iterations, "rounds": info.rounds, "converged": info.converged}


def exact_graph(bld):
    g = gtsam.NonlinearFactorGraph()
    s = bld.nhc_slots
    slots = set(s.slots)
    for i in range(bld.graph.size()):
        if i not in slots:
            g.add(bld.graph.at(i))
    for i in range(len(s)):
        g.add(nhc_factor(s.x_keys[i], s.v_keys[i], *s.sigmas[i], bld.body_R_vehicle, s.offsets[i]))
    return g


def run_exact(graph, values):
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params())
    t0 = time.process_time()
    est = opt.optimize()
    return time.process_time() - t0, est, {"iterations": int(opt.iterations())}


def run_fixed_lag(bld, lag_s: float = 10.0, exact: bool = True):
    """Per-epoch update cost of an IncrementalFixedLagSmoother fed the same factors epoch by epoch."""
    s = bld.nhc_slots
    nhc_at = {slot: i for i, slot in enumerate(s.slots)}
    per_epoch = {}
    for i in range(bld.graph.size()):
        f = bld.graph.at(i)
        k = max(gtsam.Symbol(key).index() for key in f.keys())
        if i in nhc_at and exact:
            j = nhc_at[i]
            f = nhc_factor(s.x_keys[j], s.v_keys[j], *s.sigmas[j], bld.body_R_vehicle, s.offsets[j])
        per_epoch.setdefault(k, []).append(f)
    isam_p = gtsam.ISAM2Params()
    isam_p.setFactorization("QR")  # Cholesky fails in the outages (GTSAM_NOTES pitfall 4)
    smoother = gtsam.IncrementalFixedLagSmoother(lag_s, isam_p)
    t = bld.prob.t_gps_s
    lat = []
    for k in range(len(t)):
        g = gtsam.NonlinearFactorGraph()
        for f in per_epoch.get(k, []):
            g.add(f)
        vals = gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        for key in (X(k), V(k), B(k)):
            vals.insert(key, bld.values.atPose3(key) if key == X(k) else
                        (bld.values.atVector(key) if key == V(k) else bld.values.atConstantBias(key)))
            stamps.insert((key, float(t[k])))
        t0 = time.process_time()
        smoother.update(g, vals, stamps)
        lat.append(time.process_time() - t0)
    return np.array(lat)


def max_diff(a: gtsam.Values, b: gtsam.Values, n: int):
    dp = max(float(np.linalg.norm(a.atPose3(X(k)).translation() - b.atPose3(X(k)).translation())) for k in range(n))
    dv = max(float(np.linalg.norm(a.atVector(V(k)) - b.atVector(V(k)))) for k in range(n))
    return dp, dv


# --------------------------------------------------------------------------------------------------
# Acceptance on the project's simulator (fgo_nav.sim: trajectory with stops, grades, Earth rotation)
# ImmobilityParams fields replaced in the acceptance problems (``--immobility``), e.g. the detector before
# session 4: edge_method=median,start_forward_window=false,edge_floor_mps=0.003,departure_hysteresis=false
IMMOBILITY_OVERRIDES: dict = {}


def project_sim_problem(seed: int = 0, duration_s: float = 1800.0, scenario: str = "suburban",
                        fix_sigma_m: float = 0.02, outage_s: float = 30.0, n_outages: int = 6):
    """Loosely coupled problem from ``fgo_nav.sim`` truth: 1 Hz antenna fixes, 30 s outages while moving,
    plus one outage covering the longest stop (from 2 s before it to 1 s after it).

    Returns:
        (problem, trajectory, state indices into the IMU samples, list of moving-outage index arrays,
        stop-outage index array, (t_start, t_end) of that stop).
    """
    from dataclasses import replace as _replace

    from fgo_nav.estimators.loose import carve_gaps
    from fgo_nav.gnss.geodesy import geodetic_to_ecef
    from fgo_nav.records import ImuData
    from fgo_nav.sim.campaign import _rng, scenario_params
    from fgo_nav.sim.imu_model import corrupt_imu
    from fgo_nav.sim.trajectory import generate_trajectory

    sp = scenario_params(scenario)
    origin = geodetic_to_ecef(np.radians(sp.origin_llh[0]), np.radians(sp.origin_llh[1]), sp.origin_llh[2])
    tr = generate_trajectory(sp.start_gps_s, duration_s, sp.imu_rate_hz, origin, sp.trajectory,
                             _rng(seed, "trajectory"), sp.lever_arm_body_m, sp.earth_rotation)
    acc, gyr, _ = corrupt_imu(tr.specific_force_body_mps2, tr.gyro_body_radps, sp.imu_rate_hz, sp.grade,
                              _rng(seed, "imu"))
    step = int(round(sp.imu_rate_hz * sp.epoch_interval_s))
    idx = np.arange(0, len(tr.t_gps_s), step)
    t = tr.t_gps_s[idx]
    rng = np.random.default_rng(seed + 7)
    fixes = tr.pos_ant_enu_m[idx] + rng.normal(size=(len(idx), 3)) * fix_sigma_m
    speed = np.linalg.norm(tr.vel_ant_enu_mps[idx], axis=1) + np.abs(rng.normal(size=len(idx)) * 0.03)
    prob = LooseProblem(t, fixes, np.full((len(idx), 3), fix_sigma_m), ImuData(tr.t_gps_s, acc, gyr),
                        gtsam.Pose3(gtsam.Rot3(tr.nav_R_body[0]), tr.pos_imu_enu_m[0]), tr.vel_imu_enu_mps[0],
                        fix_speed_mps=speed)
    stops = [(a, b) for a, b in tr.stops if a > t[0] + 30 and b < t[-1] - 5]
    stop = max(stops, key=lambda s: s[1] - s[0]) if stops else None
    # moving outages: evenly spread, each entirely in motion and away from the stop outage
    cands = np.arange(t[0] + 60.0, t[-1] - outage_s - 5.0, 5.0)
    moving = tr.speed_mps[idx] > 1.0
    starts = []
    for c in cands:
        sel = (t >= c) & (t < c + outage_s)
        clear = stop is None or c + outage_s < stop[0] - 10 or c > stop[1] + 10
        if moving[sel].all() and clear and (not starts or c - starts[-1] > (t[-1] - t[0]) / (n_outages + 2)):
            starts.append(float(c))
    starts = starts[:n_outages]
    all_starts = starts + ([stop[0] - 2.0] if stop else [])
    lengths = [outage_s] * len(starts) + ([stop[1] - stop[0] + 3.0] if stop else [])
    fix_c = np.array(fixes, copy=True)
    speed_c = np.array(speed, copy=True)
    gaps = []
    for s, L in zip(all_starts, lengths):
        fix_c, g = carve_gaps(t, fix_c, [s], L)
        speed_c[g[0]] = np.nan
        gaps.append(g[0])
    prob = _replace(prob, fix_pos_nav_m=fix_c, fix_speed_mps=speed_c)
    # sigma_acc0 learned on the known-static start of the drive (the paper's prior calibration phase)
    from fgo_nav.immobility import ImmobilityParams, learn_sigma_acc0

    s0 = tr.stops[0]
    sigma0 = learn_sigma_acc0(prob.imu, s0[0] + 1.0, s0[1] - 2.0) if s0[1] - s0[0] > 6.0 else None
    p = LooseParams(gravity_mps2=tr.gravity_mps2, lever_arm_body_m=tuple(tr.lever_arm_body_m),
                    accel_noise_density=1e-3, gyro_noise_density=1e-3, gyro_bias_rw=2e-5, accel_bias_rw=4e-5,
                    immobility=ImmobilityParams(sigma_acc0_mps2=sigma0, **IMMOBILITY_OVERRIDES))
    return prob, p, tr, idx, gaps[: len(starts)], (gaps[-1] if stop else None), stop


def project_sim_acceptance(seed: int = 0, duration_s: float = 1800.0, scenario: str = "suburban",
                           names=None) -> dict:
    """Detector errors, drift over the longest stop in an outage, end-of-outage errors with/without NHC."""
    from dataclasses import replace as _replace

    from fgo_nav.estimators.loose import solve_causal

    prob, p, tr, idx, gaps, stop_gap, stop = project_sim_problem(seed, duration_s, scenario)
    truth_ant = tr.pos_ant_enu_m[idx]
    still = tr.speed_mps[idx] < 1e-3
    res = {"epochs": len(idx), "stop_s": None if stop is None else stop[1] - stop[0]}
    configs = {"IMU only": p.without_constraints(), "NHC": _replace(p, zupt=False, zaru=False),
               "NHC 1/epoch": _replace(p, zupt=False, zaru=False, vehicle=_replace(p.vehicle, nhc_rate_hz=None)),
               "NHC+ZUPT+ZARU": p, "NHC/2+ZUPT+ZARU": _replace(p, vehicle=_replace(
                   p.vehicle, nhc_speed_factors=(0.02, 0.04))),
               # the detector without the Doppler veto (the measured speed still enters the speed test)
               "NHC+ZUPT+ZARU no Doppler": _replace(p, immobility=_replace(p.immobility, use_doppler=False))}
    for name, pp in configs.items():
        if names is not None and name not in names:
            continue
        sol, _, _ = solve_causal(prob, pp)
        end = [float(np.linalg.norm((sol.antenna_nav_m[g[-1]] - truth_ant[g[-1]])[:2])) for g in gaps]
        row = {"end_m": np.array(end)}
        if stop_gap is not None:
            k0 = stop_gap[np.searchsorted(prob.t_gps_s[stop_gap], stop[0])]
            k1 = stop_gap[np.searchsorted(prob.t_gps_s[stop_gap], stop[1], side="right") - 1]
            e0 = sol.antenna_nav_m[k0] - truth_ant[k0]
            e1 = sol.antenna_nav_m[k1] - truth_ant[k1]
            row["stop_drift_m"] = float(np.linalg.norm(e1 - e0))
            row["stop_err_end_m"] = float(np.linalg.norm(e1))
        if pp.zupt:
            row["wrong_stationary"] = float(np.mean(sol.stationary != still))
            row["false_stationary"] = int(np.sum(sol.stationary & ~still))
            row["missed_stationary"] = int(np.sum(~sol.stationary & still))
            # against "slower than the Doppler confirmation threshold": the creeping epochs at the ends of a stop
            slow = tr.speed_mps[idx] < pp.immobility.doppler_speed_threshold_mps
            row["wrong_vs_slow"] = float(np.mean(sol.stationary != slow))
        res[name] = row
    return res


ALL_CONFIGS = ("IMU only", "NHC", "NHC 1/epoch", "NHC+ZUPT+ZARU", "NHC/2+ZUPT+ZARU", "NHC+ZUPT+ZARU no Doppler")


def print_acceptance(n_seeds: int, names=None) -> None:
    pooled: dict = {}
    names = tuple(names) if names else ALL_CONFIGS
    for seed in range(n_seeds):
        r = project_sim_acceptance(seed, names=names)
        print(f"seed {seed}: {r['epochs']} epochs, longest stop {r['stop_s']} s")
        for name in names:
            row = r[name]
            pooled.setdefault(name, []).extend(row["end_m"])
            extra = ""
            if "stop_drift_m" in row:
                extra += f", drift over the stop {row['stop_drift_m']:.3f} m"
                pooled.setdefault(name + " drift", []).append(row["stop_drift_m"])
            if "wrong_stationary" in row:
                extra += (f", wrong stationary epochs {100 * row['wrong_stationary']:.2f} % "
                          f"(false {row['false_stationary']}, missed {row['missed_stationary']}; against speed < "
                          f"0.2 m/s {100 * row['wrong_vs_slow']:.2f} %)")
                pooled.setdefault(name + " wrong", []).append(row["wrong_stationary"])
                pooled.setdefault(name + " wrong slow", []).append(row["wrong_vs_slow"])
            print(f"  {name:>16}: end-of-outage horizontal error {np.round(row['end_m'], 2).tolist()}{extra}")
    base = np.median(pooled["IMU only"]) if "IMU only" in pooled else np.nan
    print("\npooled over seeds: median end-of-outage horizontal error [m] (ratio to IMU only)")
    for name in names:
        m = np.median(pooled[name])
        extra = ""
        if name + " drift" in pooled:
            extra += f"; stop drift max {np.max(pooled[name + ' drift']):.3f} m"
        if name + " wrong" in pooled:
            extra += (f"; wrong stationary epochs mean {100 * np.mean(pooled[name + ' wrong']):.2f} % "
                      f"(against speed < 0.2 m/s {100 * np.mean(pooled[name + ' wrong slow']):.2f} %)")
        print(f"  {name:>16}: {m:7.2f} m ({m / base:.2f}){extra}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--epochs", type=int, default=3600)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--exact-runs", type=int, default=None, help="runs of the slow exact version (default --runs)")
    ap.add_argument("--fixed-lag-epochs", type=int, default=600)
    ap.add_argument("--acceptance", type=int, default=0, metavar="SEEDS",
                    help="instead: constraint acceptance on fgo_nav.sim (suburban, 1800 s) for this many seeds")
    ap.add_argument("--configs", default=None,
                    help=f"with --acceptance: comma-separated subset of {', '.join(ALL_CONFIGS)}")
    ap.add_argument("--immobility", default=None,
                    help="with --acceptance: ImmobilityParams overrides KEY=VALUE,... (see IMMOBILITY_OVERRIDES)")
    args = ap.parse_args(argv)
    if args.immobility:
        from bench_stops import parse_overrides

        IMMOBILITY_OVERRIDES.update(parse_overrides(args.immobility))
    if args.acceptance:
        print_acceptance(args.acceptance, args.configs.split(",") if args.configs else None)
        return
    exact_runs = args.runs if args.exact_runs is None else args.exact_runs

    sim, idx, prob, t_sim = build(args.epochs)
    p = LooseParams(zupt=False, zaru=False, accel_noise_density=1e-3, gyro_noise_density=1e-3)
    bld, t_build = make_graph(sim, idx, prob, p)
    bld0, _ = make_graph(sim, idx, prob, p.without_constraints())
    print(f"{args.epochs} epochs, {bld.graph.size()} factors ({len(bld.nhc_slots)} NHC), "
          f"{bld.values.size()} variables; simulation {t_sim:.1f} s, graph construction incl. preintegration "
          f"{t_build:.1f} s")
    t0 = time.process_time()
    relinearize_nhc(bld.nhc_slots, bld.values)
    print(f"relinearize_nhc of {len(bld.nhc_slots)} containers: {time.process_time() - t0:.3f} s")

    rows = {}
    ests = {}
    for name, fn, runs in (("native (no NHC)", lambda: run_native(bld0), args.runs),
                           ("container + outer loop", lambda: run_container(bld), args.runs)):
        times = []
        for _ in range(runs):
            dt, est, info = fn()
            times.append(dt)
            print(f"  {name} run: {dt:.2f} s {info}", flush=True)
        rows[name] = (times, info)
        ests[name] = est
    if exact_runs > 0:
        g_exact = exact_graph(bld)
        times = []
        for _ in range(exact_runs):
            dt, est, info = run_exact(g_exact, bld.values)
            times.append(dt)
            print(f"  exact run: {dt:.1f} s", flush=True)
        rows["exact CustomFactor"] = (times, info)
        ests["exact CustomFactor"] = est

    print("\nLevenberg-Marquardt, median CPU time of runs [s]")
    for name, (times, info) in rows.items():
        print(f"{name:>26}: {np.median(times):8.2f}  (runs {', '.join(f'{x:.2f}' for x in times)}; {info})")
    if "exact CustomFactor" in ests:
        dp, dv = max_diff(ests["container + outer loop"], ests["exact CustomFactor"], args.epochs)
        print(f"container vs exact solution: max position difference {dp * 1e3:.5f} mm, "
              f"velocity {dv * 1e3:.5f} mm/s")
    truth = sim.pos_nav_m[idx]
    for name, est in ests.items():
        e = np.array([est.atPose3(X(k)).translation() for k in range(args.epochs)]) - truth
        print(f"{name:>26}: horizontal error vs truth p50 {np.median(np.linalg.norm(e[:, :2], axis=1)):.3f} m, "
              f"max {np.max(np.linalg.norm(e[:, :2], axis=1)):.3f} m")

    if args.fixed_lag_epochs:
        n = min(args.fixed_lag_epochs, args.epochs)
        sub_sim, sub_idx, sub_prob, _ = build(n)
        bsub, _ = make_graph(sub_sim, sub_idx, sub_prob, p)
        for exact in (True, False):
            lat = run_fixed_lag(bsub, 10.0, exact)
            label = "exact CustomFactor" if exact else "container (at initial values)"
            print(f"fixed-lag 10 s, {n} epochs, NHC {label}: per-epoch update median {np.median(lat) * 1e3:.2f} ms, "
                  f"p99 {np.percentile(lat, 99) * 1e3:.2f} ms, total {lat.sum():.2f} s")


if __name__ == "__main__":
    main()
