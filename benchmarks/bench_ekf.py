"""Speed of the tightly coupled EKF: real-time factor on a simulated 1-hour campaign with a 100 Hz IMU.

Usage::

    PYTHONPATH=. python3 benchmarks/bench_ekf.py [campaign_dir] [--modes float-rtk-ins,gnss-ins,float-rtk]
        [--duration 3600] [--scenario urban-canyon] [--seed 7]

Without an existing campaign directory (holding config.toml) one is simulated there first (about a minute
for an hour). Prints, per mode: wall time, real-time factor (campaign duration / wall time, target >= 100),
per-epoch latency percentiles, and the cost of the mechanisation alone (IMU samples per second). The CPU
time of the process is printed too (and the real-time factor on it): on a shared machine the wall time
includes waiting for a core.

Filter defaults (``EkfParams()``): the vehicle constraints on, with the IMU-rate NHC of
``factors.vehicle.VehicleConstraintParams.nhc_rate_hz``; measurements through one linearised system per epoch.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fgo_nav.config import load_config  # noqa: E402
from fgo_nav.estimators import ekf, ins  # noqa: E402
from fgo_nav.estimators.graph import GraphParams  # noqa: E402
from fgo_nav.estimators.spp import solve_dgnss  # noqa: E402
from fgo_nav.pipeline import load_campaign, spp_params  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaign", nargs="?", default="/tmp/fgo_bench_ekf_campaign")
    ap.add_argument("--modes", default="float-rtk-ins,gnss-ins,float-rtk")
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--scenario", default="urban-canyon")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    d = Path(args.campaign)
    if not (d / "config.toml").exists():
        from fgo_nav.sim.campaign import simulate_campaign

        t0 = time.perf_counter()
        simulate_campaign(d, scenario=args.scenario, seed=args.seed, duration_s=args.duration)
        print(f"simulated {args.scenario} {args.duration:.0f} s in {time.perf_counter() - t0:.1f} s -> {d}")
    t0 = time.perf_counter()
    camp = load_campaign(load_config(d / "config.toml"), need_imu=True)
    init = solve_dgnss(camp.epochs, spp_params(camp.cfg))
    dur = camp.epochs[-1].t_gps_s - camp.epochs[0].t_gps_s
    print(f"loaded {len(camp.epochs)} epochs, {len(camp.imu.t_gps_s)} IMU samples ({dur:.0f} s) "
          f"in {time.perf_counter() - t0:.1f} s (load + DGNSS initialiser, not counted below)")

    # mechanisation alone, epoch by epoch as the filter calls it
    imu = camp.imu
    earth = ins.EarthModel("wgs84")
    st = ins.InsState(np.asarray(camp.epochs[0].base_pos_ecef_m if camp.epochs[0].base_pos_ecef_m is not None
                                 else init.pos_ecef_m[0], float), np.zeros(3), np.array([1.0, 0, 0, 0]))
    te = np.array([e.t_gps_s for e in camp.epochs])
    t0 = time.perf_counter()
    for a, b in zip(te[:-1], te[1:]):
        ins.propagate(st, imu.t_gps_s, imu.accel_mps2, imu.gyro_radps, a, b, earth, ins.InsNoise())
    t_mech = time.perf_counter() - t0
    n_imu = int(np.sum((imu.t_gps_s >= te[0]) & (imu.t_gps_s < te[-1])))
    print(f"mechanisation + error-state transition: {t_mech:.2f} s for {n_imu} samples "
          f"({t_mech / max(n_imu, 1) * 1e6:.1f} us/sample, {t_mech / max(len(te) - 1, 1) * 1e3:.2f} ms/epoch)")

    params = GraphParams(lever_arm_body_m=tuple(camp.cfg.imu.lever_arm_body_m))
    for mode in args.modes.split(","):
        t0, c0 = time.perf_counter(), time.process_time()
        sol = ekf.solve_ekf(camp.epochs, camp.imu, params, mode, init=init)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        lat = np.asarray(sol.epoch_latency_s) * 1e3
        print(f"{mode:14s} wall {wall:7.1f} s (cpu {cpu:6.1f} s)  real-time x{dur / wall:6.1f} wall, "
              f"x{dur / cpu:6.1f} cpu  latency p50 {np.percentile(lat, 50):.1f} "
              f"p95 {np.percentile(lat, 95):.1f} p99 {np.percentile(lat, 99):.1f} ms  rejected "
              f"{sol.stats['outliers_rejected']}")


if __name__ == "__main__":
    main()
