"""Real-IMU acceptance of the vehicle constraints: GNSS gaps carved out of the rtklibexplorer drive.

Loosely coupled graph (fgo_nav.estimators.loose): CombinedImuFactor between the 4 Hz RTK-fixed positions,
fixes as GPSFactorArm with the antenna lever arm, with and without NHC/ZUPT/ZARU (NHC rows at 10 Hz, the
default, and once per epoch for comparison). Fixes are removed over
20 s gaps; the table gives, per gap, the horizontal error against the removed fixes

- at the end of the gap, causal (iSAM2 estimate with the data up to that epoch: what a real-time
  system outputs when the fixes come back),
- the largest error inside the gap after batch smoothing (LM over the whole drive).

Run: ``cd /work/main && PYTHONPATH=. python3 benchmarks/bench_real_imu_gaps.py [--gaps N] [--rate HZ]``
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fgo_nav.config import ImuFormat  # noqa: E402
from fgo_nav.estimators.loose import (LooseParams, carve_problem_gaps, problem_from_fixes, solve_batch,  # noqa: E402
                                     solve_causal)
from fgo_nav.frames import rpy_to_nav_R_body  # noqa: E402
from fgo_nav.gnss.geodesy import ecef_to_geodetic  # noqa: E402
from fgo_nav.immobility import learn_sigma_acc0  # noqa: E402
from fgo_nav.io.imu import read_imu  # noqa: E402
from fgo_nav.io.reference import read_reference  # noqa: E402
from fgo_nav.records import ImuData  # noqa: E402
from fgo_nav.sim.imu_model import normal_gravity_mps2  # noqa: E402
from fgo_nav.frames import ENU_R_NED  # noqa: E402

DRIVE = REPO.parent / "shared" / "data" / "rtklibexplorer_drive" / "drive_0708"

# Mounting from the upstream configuration (README): the raw IMU axes are turned into FRD by roll/pitch/yaw
# [180, 0, 180] deg (x -> -x, z -> -z), then the IMU sits at roll/pitch/yaw [0, -6.79, 5.35] deg in the vehicle.
RAW_TO_FRD = np.diag([-1.0, 1.0, -1.0])
VEHICLE_R_BODY = ENU_R_NED.T @ rpy_to_nav_R_body(0.0, np.radians(-6.79), np.radians(5.35))
IMU_OFFSET_VEHICLE_M = np.array([0.0, 0.0, -0.65])
ANTENNA_OFFSET_VEHICLE_M = np.array([0.0, -0.05, -0.65])
IMU_DELAY_S = -0.125            # logging delay, added to the IMU time stamps
STATIC_START_S = 30.0           # the car stands still for the first ~38 s of the log
GAP_LENGTH_S = 20.0
DEFAULT_GAP_STARTS_S = (60.0, 110.0, 165.0, 225.0, 285.0, 345.0, 405.0, 465.0)  # after the first fix used


def load_drive(drive_dir: Path = DRIVE, rate_hz: float = 4.0, params: LooseParams | None = None):
    """The drive as a loosely coupled problem, IMU noise learned on the static start."""
    imu_raw = read_imu(drive_dir / "imu_1934.csv.gz", ImuFormat.from_preset("rtklib_raw"),
                       time_offset_s=IMU_DELAY_S)
    imu = ImuData(imu_raw.t_gps_s, imu_raw.accel_mps2 @ RAW_TO_FRD, imu_raw.gyro_radps @ RAW_TO_FRD,
                  imu_raw.path)
    ref = read_reference(drive_dir / "gnss_1934_sf.pos.gz")
    t0 = max(imu.t_gps_s[0], ref.t_gps_s[0]) + 1.0
    # white noise at 100 Hz measured on the static start (engine running): std * sqrt(dt)
    sel = (imu.t_gps_s > t0) & (imu.t_gps_s < t0 + STATIC_START_S)
    dt = float(np.median(np.diff(imu.t_gps_s)))
    acc_nd = float(np.median(np.std(imu.accel_mps2[sel], axis=0))) * np.sqrt(dt)
    gyr_nd = float(np.median(np.std(imu.gyro_radps[sel], axis=0))) * np.sqrt(dt)
    sigma_acc0 = learn_sigma_acc0(imu, t0, t0 + STATIC_START_S)
    lat, _, h = ecef_to_geodetic(ref.pos_ecef_m[0])
    body_R_vehicle = VEHICLE_R_BODY.T
    base = params or LooseParams()
    p = replace(base, gravity_mps2=normal_gravity_mps2(lat, h), accel_noise_density=acc_nd,
                gyro_noise_density=gyr_nd,
                lever_arm_body_m=tuple(body_R_vehicle @ (ANTENNA_OFFSET_VEHICLE_M - IMU_OFFSET_VEHICLE_M)),
                vehicle=replace(base.vehicle, vehicle_R_body=VEHICLE_R_BODY),
                immobility=replace(base.immobility, sigma_acc0_mps2=sigma_acc0))
    prob, origin, enu_all, sel_ref = problem_from_fixes(imu, ref, t0, ref.t_gps_s[-1], p, rate_hz=rate_hz)
    return prob, p, enu_all


def run_gaps(prob, p: LooseParams, enu_all, gap_starts_s, gap_length_s=GAP_LENGTH_S, batch=True):
    """Causal end-of-gap and smoothed in-gap horizontal errors [m] for constraints on and off."""
    t = prob.t_gps_s
    gp, gaps = carve_problem_gaps(prob, [t[0] + s for s in gap_starts_s], gap_length_s)
    fixes = gp.fix_pos_nav_m
    out = {}
    configs = (("IMU only", p.without_constraints()), ("NHC+ZUPT+ZARU", p),
               ("NHC 1/epoch+ZUPT+ZARU", replace(p, vehicle=replace(p.vehicle, nhc_rate_hz=None))))
    for name, pp in configs:
        t_run = time.perf_counter()
        causal, _, _ = solve_causal(gp, pp)
        end_err = [float(np.linalg.norm((causal.antenna_nav_m[g[-1]] - enu_all[g[-1]])[:2])) for g in gaps]
        row = {"end_causal_m": np.array(end_err), "causal_runtime_s": causal.runtime_s,
               "stationary_epochs": int(causal.stationary.sum())}
        if batch:
            sm = solve_batch(gp, pp)
            row["max_smoothed_m"] = np.array([float(np.max(np.linalg.norm((sm.antenna_nav_m[g] - enu_all[g])[:, :2],
                                                                         axis=1))) for g in gaps])
            row["batch_info"] = sm.info
            used = np.isfinite(fixes[:, 0])
            row["fit_rms_m"] = float(np.sqrt(np.mean(np.sum((sm.antenna_nav_m[used] - fixes[used])[:, :2] ** 2, 1))))
        row["runtime_s"] = time.perf_counter() - t_run
        out[name] = row
    return out, gaps


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--gaps", type=int, default=len(DEFAULT_GAP_STARTS_S))
    ap.add_argument("--rate", type=float, default=4.0, help="fix/state rate [Hz]")
    ap.add_argument("--no-batch", action="store_true")
    args = ap.parse_args(argv)
    prob, p, enu_all = load_drive(rate_hz=args.rate)
    starts = DEFAULT_GAP_STARTS_S[: args.gaps]
    print(f"drive_0708: {len(prob.t_gps_s)} epochs at {args.rate} Hz, {prob.t_gps_s[-1] - prob.t_gps_s[0]:.0f} s; "
          f"IMU noise (static start) accel {p.accel_noise_density:.2e} m/s^2/rtHz, gyro "
          f"{p.gyro_noise_density:.2e} rad/s/rtHz, sigma_acc0 {p.immobility.sigma_acc0_mps2:.3f} m/s^2")
    res, gaps = run_gaps(prob, p, enu_all, starts, batch=not args.no_batch)
    names = list(res)
    print(f"\n{len(starts)} gaps of {GAP_LENGTH_S:.0f} s; horizontal error [m] against the removed fixes")
    hdr = f"{'gap start [s]':>14} {'speed [m/s]':>11} " + " ".join(f"{n + ' end':>20}" for n in names)
    if not args.no_batch:
        hdr += " " + " ".join(f"{n + ' max sm.':>22}" for n in names)
    print(hdr)
    t = prob.t_gps_s
    speeds = np.linalg.norm(np.gradient(enu_all[:, :2], t, axis=0), axis=1)
    for i, g in enumerate(gaps):
        line = f"{t[g[0]] - t[0]:14.1f} {np.mean(speeds[g]):11.1f} " + " ".join(
            f"{res[n]['end_causal_m'][i]:20.2f}" for n in names)
        if not args.no_batch:
            line += " " + " ".join(f"{res[n]['max_smoothed_m'][i]:22.2f}" for n in names)
        print(line)
    line = f"{'median':>14} {'':>11} " + " ".join(f"{np.median(res[n]['end_causal_m']):20.2f}" for n in names)
    if not args.no_batch:
        line += " " + " ".join(f"{np.median(res[n]['max_smoothed_m']):22.2f}" for n in names)
    print(line)
    for n in names:
        extra = ""
        if not args.no_batch:
            extra = (f", batch LM iterations {res[n]['batch_info'].get('lm_iterations')}, "
                     f"fit rms {res[n]['fit_rms_m']:.3f} m")
        print(f"{n}: causal {res[n]['causal_runtime_s']:.1f} s, total {res[n]['runtime_s']:.1f} s, "
              f"stationary epochs {res[n]['stationary_epochs']}{extra}")


if __name__ == "__main__":
    main()
