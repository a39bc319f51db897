"""A small in-test generator of GnssEpoch sequences and IMU data from a known trajectory.

The trajectory is produced by integrating piecewise-constant IMU samples with the same discrete model GTSAM's
preintegration uses (zero-order hold per sample, flat ENU nav frame, constant gravity, no Earth rotation), so
zero-noise data are exactly consistent with the graph's models. Satellites move on straight lines at 3 km/s
from fixed directions (ranges, range rates and Doppler are exactly consistent); clocks are polynomials.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from factors.motion import local_gravity_mps2
from fgo_nav.frames import ecef_R_enu, nav_R_body_to_rpy, rpy_to_nav_R_body
from fgo_nav.gnss.constants import C_MPS, wavelength_m
from fgo_nav.gnss.geodesy import geodetic_to_ecef, elevation_azimuth
from fgo_nav.records import GnssEpoch, ImuData, Solution

ORIGIN = geodetic_to_ecef(np.deg2rad(33.97), np.deg2rad(-117.33), 300.0)

# (system, prn, azimuth deg, elevation deg)
SKY = [("G", 1, 10, 70), ("G", 3, 80, 40), ("G", 7, 160, 25), ("G", 9, 230, 55), ("G", 12, 300, 30),
       ("G", 15, 45, 15), ("G", 18, 200, 12),
       ("E", 2, 120, 60), ("E", 5, 260, 35), ("E", 11, 20, 30), ("E", 19, 330, 65),
       ("R", 4, 100, 50), ("R", 8, 280, 45)]
GLO_K = {"R04": -3, "R08": 2}


@dataclass
class Truth:
    t_gps_s: np.ndarray
    pos_ecef_m: np.ndarray        # antenna
    vel_enu_mps: np.ndarray       # IMU velocity (nav)
    rpy_rad: np.ndarray
    sd_clock_s: np.ndarray
    lever_arm_body_m: np.ndarray
    base_pos_ecef_m: np.ndarray


def _controls(t: float, static_s: float):
    """Body-frame acceleration (FRD) and yaw rate of a gentle drive after a static start."""
    if t < static_s:
        return 0.0, 0.0
    tau = t - static_s
    # smooth (C1) profiles: the constant-acceleration model of the no-IMU modes then fits them closely
    a_fwd = 1.2 * np.sin(np.pi * tau / 12.0) ** 2 if tau < 12.0 else 0.3 * np.sin(0.2 * (tau - 12.0)) ** 3
    yaw_rate = 0.0 if tau < 10.0 else 0.1 * np.sin(0.1 * (tau - 10.0)) ** 2
    return a_fwd, yaw_rate


def generate(duration_s: float = 40.0, gnss_rate_hz: float = 1.0, imu_rate_hz: float = 100.0,
             static_s: float = 3.0, systems=("G", "E"), lever_arm_body_m=(0.3, -0.1, -1.0), seed: int = 0,
             code_sigma_m: float = 0.0, phase_sigma_m: float = 0.0, doppler_sigma_mps: float = 0.0,
             slips: dict | None = None, outliers: dict | None = None, glo_icb_m: dict | None = None,
             t0_gps_s: float = 1_000_000.0, slip_lli: bool = True, outage: tuple | None = None,
             sky: list | None = None, period_s: float | None = None):
    """Generate (epochs, imu, truth).

    Args:
        slips: {(epoch index, sat): cycles} rover slips (LLI set on the rover at that epoch if ``slip_lli``).
        outage: (first, last) epoch indices with every satellite unusable (``sat_ok`` False).
        sky: list of (system, prn, azimuth deg, elevation deg) replacing :data:`SKY`.
        period_s: make the drive periodic with this period (long benchmark campaigns stay near the origin).
        outliers: {(epoch index, sat): metres} added to the rover code.
        glo_icb_m: {frequency number: SD code bias [m]} for GLONASS (default b_r + k b_icb = 1.5 + 0.3 k).
    """
    rng = np.random.default_rng(seed)
    slips = slips or {}
    outliers = outliers or {}
    g = local_gravity_mps2(ORIGIN)
    dt_imu = 1.0 / imu_rate_hz
    n_imu = int(round(duration_s * imu_rate_hz)) + 1
    t_imu = t0_gps_s + np.arange(n_imu) * dt_imu
    lever = np.asarray(lever_arm_body_m, float)
    # integrate the discrete model
    r = rpy_to_nav_R_body(0.0, 0.0, np.deg2rad(30.0))
    p = np.zeros(3) - r @ lever      # antenna at the origin at t0
    v = np.zeros(3)
    g_n = np.array([0.0, 0.0, -g])
    acc = np.zeros((n_imu, 3))
    gyr = np.zeros((n_imu, 3))
    states = []
    # truth = GTSAM's own preintegration of the samples (no bias, no Earth rate): exactly the graph's model
    pp = gtsam.PreintegrationCombinedParams.MakeSharedU(g)
    pp.setAccelerometerCovariance(np.eye(3) * 1e-6)
    pp.setGyroscopeCovariance(np.eye(3) * 1e-6)
    pp.setIntegrationCovariance(np.eye(3) * 1e-8)
    pim = gtsam.PreintegratedCombinedMeasurements(pp, gtsam.imuBias.ConstantBias())
    nav0 = gtsam.NavState(gtsam.Rot3(r), p, v)
    nav = nav0
    for j in range(n_imu):
        tc = t_imu[j] - t0_gps_s
        if period_s is not None and tc > static_s + period_s:
            tc = static_s + 12.0 + (tc - static_s - 12.0) % period_s
        a_fwd, yaw_rate = _controls(tc, static_s)
        r = nav.attitude().matrix()
        v = np.asarray(nav.velocity(), float)
        speed = float(np.linalg.norm(v))
        a_b = np.array([a_fwd, speed * yaw_rate, 0.0])     # forward and centripetal (right, for +yaw rate)
        w_b = np.array([0.0, 0.0, yaw_rate])               # yaw rate about body z (down): clockwise heading
        f_b = a_b - r.T @ g_n
        acc[j], gyr[j] = f_b, w_b
        states.append((r.copy(), np.asarray(nav.position(), float), v.copy()))
        pim.integrateMeasurement(f_b, w_b, dt_imu)
        nav = pim.predict(nav0, gtsam.imuBias.ConstantBias())
    imu = ImuData(t_imu, acc, gyr)

    r_en = ecef_R_enu(ORIGIN)
    base = ORIGIN + r_en @ np.array([800.0, 600.0, -2.0])
    sky = [s for s in (sky or SKY) if s[0] in systems]
    sats = [f"{s}{prn:02d}" for s, prn, _, _ in sky]
    dirs = []
    for _, _, az, el in sky:
        az, el = np.deg2rad(az), np.deg2rad(el)
        dirs.append(r_en @ np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)]))
    dirs = np.array(dirs)
    sat_vel = np.array([3000.0 * np.cross(d, [0, 0, 1.0]) / max(np.linalg.norm(np.cross(d, [0, 0, 1.0])), 1e-9)
                        for d in dirs])
    sat0 = ORIGIN + 2.2e7 * dirs
    lam = np.array([wavelength_m(s, "L1", GLO_K.get(n)) for (s, _, _, _), n in zip(sky, sats)])
    kk = np.array([GLO_K.get(n, 0) for n in sats])
    glo = np.array([s == "R" for s, _, _, _ in sky])
    icb = np.array([(glo_icb_m or {}).get(int(k), 1.5 + 0.3 * k) if gl else 0.0 for k, gl in zip(kk, glo)])
    phase_icb = np.where(glo, 0.02 * kk, 0.0)
    n_rov = rng.integers(-50, 50, len(sats)).astype(float)
    n_base = rng.integers(-50, 50, len(sats)).astype(float)
    sat_clk = rng.uniform(-1e-4, 1e-4, len(sats))
    sat_drift = rng.uniform(-1e-11, 1e-11, len(sats))
    cum_slip = np.zeros(len(sats))

    def rover_clock(t):
        return 2e-4 + 3e-8 * t + 1e-11 * t * t, 3e-8 + 2e-11 * t

    def base_clock(t):
        return -5e-5 + 1e-9 * t, 1e-9

    n_ep = int(round(duration_s * gnss_rate_hz)) + 1
    epochs, tt, pos, vel, rpy, sdc = [], [], [], [], [], []
    for k in range(n_ep):
        t = t0_gps_s + k / gnss_rate_hz
        j = int(round((t - t0_gps_s) * imu_rate_hz))
        r_nb, p_n, v_n = states[j]
        ant = ORIGIN + r_en @ (p_n + r_nb @ lever)
        # antenna velocity: v + R (w x l)
        w_b = gyr[j]
        v_ant = r_en @ (v_n + r_nb @ np.cross(w_b, lever))
        tau = t - t0_gps_s
        sp = sat0 + sat_vel * tau
        rho = np.linalg.norm(sp - ant, axis=1)
        rho_b = np.linalg.norm(sp - base, axis=1)
        e = (sp - ant) / rho[:, None]
        rc, rd = rover_clock(tau)
        bc, _ = base_clock(tau)
        m = len(sats)
        lli = np.zeros(m, np.int8)
        for jj, s in enumerate(sats):
            if (k, s) in slips:
                cum_slip[jj] += slips[(k, s)]
                lli[jj] = 1 if slip_lli else 0
        code = rho + C_MPS * (rc - sat_clk) + icb + code_sigma_m * rng.standard_normal(m)
        for jj, s in enumerate(sats):
            code[jj] += outliers.get((k, s), 0.0)
        phase = (rho + C_MPS * (rc - sat_clk) + phase_icb + phase_sigma_m * rng.standard_normal(m)) / lam \
            + n_rov + cum_slip
        rr = np.einsum("ij,ij->i", e, sat_vel - v_ant) + C_MPS * (rd - sat_drift)
        dop = -(rr + doppler_sigma_mps * rng.standard_normal(m)) / lam
        bcode = rho_b + C_MPS * (bc - sat_clk)
        bphase = (rho_b + C_MPS * (bc - sat_clk)) / lam + n_base
        el, az = elevation_azimuth(sp, ant)
        epochs.append(GnssEpoch(
            t_gps_s=t, sats=list(sats), systems=np.array([s[0] for s in sats]), bands=np.array(["L1"] * m),
            wavelength_m=lam, glo_freq_num=kk, code_m=code, phase_cyc=phase, doppler_hz=dop,
            cn0_dbhz=np.full(m, 45.0), lli=lli, sat_pos_ecef_m=sp, sat_vel_ecef_mps=sat_vel.copy(),
            sat_clk_s=sat_clk.copy(), sat_clk_drift_sps=sat_drift.copy(), el_rad=el, az_rad=az,
            iono_m=np.zeros(m), tropo_m=np.zeros(m),
            sat_ok=np.full(m, not (outage is not None and outage[0] <= k <= outage[1])),
            base_t_gps_s=t, base_age_s=0.0, base_code_m=bcode, base_phase_cyc=bphase,
            base_cn0_dbhz=np.full(m, 48.0), base_lli=np.zeros(m, np.int8), base_sat_pos_ecef_m=sp.copy(),
            base_sat_clk_s=sat_clk.copy(), base_pos_ecef_m=base))
        tt.append(t)
        pos.append(ant)
        vel.append(v_n)
        rpy.append(nav_R_body_to_rpy(r_nb))
        sdc.append(rc - bc)
    truth = Truth(np.array(tt), np.array(pos), np.array(vel), np.array(rpy), np.array(sdc), lever, base)
    return epochs, imu, truth


def noisy_init(truth: Truth, sigma_m: float = 1.0, seed: int = 1) -> Solution:
    """An initial Solution: truth + white noise on the position, truth velocity (antenna ~ IMU)."""
    rng = np.random.default_rng(seed)
    n = len(truth.t_gps_s)
    s = Solution.empty(n, "dgnss", "init")
    s.t_gps_s = truth.t_gps_s.copy()
    s.pos_ecef_m = truth.pos_ecef_m + sigma_m * rng.standard_normal((n, 3))
    s.vel_enu_mps = truth.vel_enu_mps.copy()
    s.clock_m = truth.sd_clock_s * C_MPS
    return s


def enu_errors(sol: Solution, truth: Truth) -> np.ndarray:
    r = ecef_R_enu(ORIGIN)
    return (sol.pos_ecef_m - truth.pos_ecef_m) @ r


def random_sky(n: int, seed: int = 0, systems=("G", "E", "C")) -> list:
    """n satellites spread over the sky above 12 deg elevation."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        s = systems[i % len(systems)]
        out.append((s, i + 1, float(rng.uniform(0, 360)), float(np.rad2deg(np.arcsin(rng.uniform(np.sin(np.deg2rad(12)), 1.0))))))
    return out
