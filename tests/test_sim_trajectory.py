"""Vehicle trajectory generator and IMU synthesis along a reference trajectory."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

from fgo_nav.gnss import ephemeris
from fgo_nav.gnss.geodesy import geodetic_to_ecef
from fgo_nav.gnss.timesys import datetime_to_gps_s
from fgo_nav.records import Trajectory
from fgo_nav.sim.campaign import (
    imu_along_reference,
    run_campaign,
    simulate_imu_along_reference,
)
from fgo_nav.sim.trajectory import TrajectoryParams, _Pulses, generate_trajectory

ORIGIN = geodetic_to_ecef(np.radians(35.17), np.radians(136.9), 50.0)


def test_pulse_integrals_are_exact():
    p = _Pulses([1.0, 5.0, 12.0], [2.0, 4.0, 3.0], [1.5, -0.7, 2.0])
    t = np.linspace(0.0, 20.0, 200_001)
    val, der, i1, i2 = p.evaluate(t)
    # central differences across the pulse ends, where the second derivative jumps by 2 pi^2 A / T^2, are
    # off by h * jump / 4 (1.9e-4 here)
    assert np.allclose(np.gradient(val, t), der, atol=5e-4)
    assert np.allclose(cumulative_trapezoid(val, t, initial=0.0), i1, atol=1e-8)
    assert np.allclose(cumulative_trapezoid(i1, t, initial=0.0), i2, atol=1e-7)
    assert i1[-1] == pytest.approx(1.5 + -0.7 * 2 + 3.0)


@pytest.mark.parametrize("max_speed", [15.0, 25.0])
def test_drive_is_smooth_and_realistic(max_speed):
    params = TrajectoryParams(max_speed_mps=max_speed)
    tr = generate_trajectory(0.0, 900.0, 100.0, ORIGIN, params, np.random.default_rng(4))
    dt = 0.01
    assert tr.speed_mps.max() <= max_speed + 1e-9
    assert tr.speed_mps.min() >= 0.0
    a_lat = tr.speed_mps * tr.yaw_rate_radps
    assert np.abs(a_lat).max() <= 3.0 + 1e-6
    # C2: acceleration continuous, jerk bounded
    jerk = np.diff(tr.acc_imu_enu_mps2, axis=0) / dt
    assert np.abs(jerk).max() < 5.0
    # stops of 10-60 s (besides the initial one)
    assert len(tr.stops) >= 2
    d = np.array([b - a for a, b in tr.stops[1:]])
    assert np.all((d >= 10.0 - 1e-9) & (d <= 60.0 + 1e-9))
    # gentle height changes
    assert np.abs(tr.rpy_rad[:, 1]).max() < 0.03
    # position integrates velocity; velocity integrates acceleration
    assert np.allclose(np.gradient(tr.pos_imu_enu_m, dt, axis=0)[1:-1], tr.vel_imu_enu_mps[1:-1], atol=1e-4)
    assert np.allclose(np.gradient(tr.vel_imu_enu_mps, dt, axis=0)[1:-1], tr.acc_imu_enu_mps2[1:-1], atol=1e-3)
    # stays within a few km of the start
    assert np.linalg.norm(tr.pos_imu_enu_m[:, :2], axis=1).max() < 6000.0


def test_multi_frequency_campaign_and_relaxed_validity():
    """L1+L2+L5 channels where the signals exist; a start beyond the GPS records' fit still simulates GPS."""
    res = run_campaign("open-sky", seed=1, duration_s=20.0, frequencies=("L1", "L2", "L5"))
    rv = res.rover
    glo = [j for j, s in enumerate(rv.sats) if s[0] == "R"]
    assert np.all(np.isnan(rv.code_m[:, glo, 2]))          # GLONASS has no L5
    assert np.isfinite(rv.code_m[:, glo, 1]).any()
    gps = [j for j, s in enumerate(rv.sats) if s[0] == "G"]
    assert np.isfinite(rv.code_m[:, gps, 2]).any()
    t_late = datetime_to_gps_s(2024, 6, 24, 12, 30)
    late = run_campaign("open-sky", seed=1, duration_s=20.0, start_gps_s=t_late)
    gps_sats = [s for s in late.rover.sats if s[0] == "G"]
    assert all(ephemeris.select_ephemeris(late.nav, s, t_late) is None for s in gps_sats)  # outside validity
    n_gps = late.rover.tracked[:, [j for j, s in enumerate(late.rover.sats) if s[0] == "G"]].sum(1)
    assert n_gps.min() >= 1


def _reference_from_campaign(seed=2, duration=300.0):
    res = run_campaign("suburban", seed=seed, duration_s=duration, zero_noise=True)
    tr = res.traj
    k = np.arange(0, len(tr.t_gps_s), 100)  # 1 Hz
    from fgo_nav.frames import ecef_R_enu

    pos = tr.origin_ecef_m + tr.pos_imu_enu_m[k] @ ecef_R_enu(tr.origin_ecef_m).T
    return res, Trajectory(tr.t_gps_s[k], pos)


def test_imu_along_reference_follows_truth():
    """IMU synthesised from a 1 Hz reference of a known drive reproduces its heading and speed."""
    res, ref = _reference_from_campaign()
    sim = imu_along_reference(ref, 100.0, position_sigma_m=0.001)
    tr = res.traj
    assert len(sim["t_gps_s"]) == len(tr.t_gps_s)
    speed = np.linalg.norm(sim["vel_enu_mps"], axis=1)
    assert np.percentile(np.abs(speed - tr.speed_mps), 95) < 0.05
    moving = tr.speed_mps > 3.0
    dyaw = np.angle(np.exp(1j * (sim["rpy_rad"][moving, 2] - tr.rpy_rad[moving, 2])))
    assert np.percentile(np.abs(dyaw), 95) < np.radians(1.0)
    # gyro z ~ yaw rate of the truth; the NHC holds by construction
    assert np.percentile(np.abs(sim["gyro_radps"][:, 2] - tr.gyro_body_radps[:, 2]), 95) < 0.01
    assert not sim["in_gap"].any()


def test_imu_along_reference_with_gaps(tmp_path):
    _res, ref = _reference_from_campaign(duration=200.0)
    keep = np.ones(len(ref.t_gps_s), bool)
    keep[50:53] = False       # 4 s gap: bridged
    keep[100:130] = False     # 31 s gap: flagged
    t_short = ref.t_gps_s[[49, 53]]
    t_long = ref.t_gps_s[[99, 130]]
    ref = Trajectory(ref.t_gps_s[keep], ref.pos_ecef_m[keep])
    path = simulate_imu_along_reference(ref, tmp_path, seed=1, max_gap_s=5.0)
    truth = np.genfromtxt(tmp_path / "imu_truth.csv", delimiter=",", names=True)
    t = truth["t_gps_s"]
    gap = truth["in_gap"] > 0
    assert not gap[(t > t_short[0]) & (t < t_short[1])].any()
    inside = (t > t_long[0] + 2.5) & (t < t_long[1] - 2.5)
    assert gap[inside].all() and gap.sum() == inside.sum()
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    assert data.shape[1] == 7
    assert np.allclose(np.diff(data[:, 0]), 0.01, atol=1e-4)


def test_reference_ucr(ucr_dir, tmp_path):
    from fgo_nav.io.reference import read_reference

    ref = read_reference(ucr_dir / "groundtruth.csv.gz", t_ref_gps_s=datetime_to_gps_s(2020, 7, 12, 1, 40))
    ref = Trajectory(ref.t_gps_s[:600], ref.pos_ecef_m[:600])
    path = simulate_imu_along_reference(ref, tmp_path, seed=0)
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    assert len(data) == pytest.approx((ref.t_gps_s[-1] - ref.t_gps_s[0]) * 100 + 1, abs=1)
    # gravity dominates the vertical specific force; realistic car dynamics
    assert np.median(data[:, 3]) == pytest.approx(-9.796, abs=0.05)
    assert np.abs(data[:, 6]).max() < 1.0
