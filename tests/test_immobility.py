"""Immobility detector: learned sigma_acc0, per-epoch flags against the simulated truth, stops, Doppler."""

from __future__ import annotations

import numpy as np
import pytest

from fgo_nav.immobility import (ImmobilityParams, detect_stationary, learn_sigma_acc0, mean_gyro_radps,
                                stops_from_flags, window_acc_std)
from fgo_nav.records import ImuData
from test_vehicle_factors import simulate_planar

# drive with three stops of 20-40 s (braking and starting at 2 m/s^2), turns in between
SEGMENTS = [(30, 0.0, 0.0),                       # static start (calibration stretch)
            (5, 2.0, 0.0), (30, 0.0, 0.05), (5, -2.0, 0.0), (20, 0.0, 0.0),
            (4, 2.5, 0.0), (40, 0.0, -0.08), (20, 0.0, 0.0), (4, -2.5, 0.0), (40, 0.0, 0.0),
            (3, 1.0, 0.0), (60, 0.0, 0.1), (3, -1.0, 0.0), (30, 0.0, 0.0), (5, 3.0, 0.0), (20, 0.0, 0.0)]


@pytest.fixture(scope="module")
def drive():
    return simulate_planar(SEGMENTS, accel_noise_density=2e-3, gyro_noise_density=2e-4,
                           accel_bias_mps2=(0.05, 0.02, -0.03), gyro_bias_radps=(1e-3, 0, 2e-3),
                           vibration_mps2=0.25, idle_vibration_mps2=0.01, seed=7)


def test_learn_sigma_acc0_matches_injected_noise(drive):
    sigma0 = learn_sigma_acc0(drive.imu, drive.t_s[0], drive.t_s[0] + 29.0)
    # static: |f| noise = per-axis noise along the (vertical) gravity direction
    expected = np.hypot(2e-3 * np.sqrt(100.0), 0.01)
    assert sigma0 == pytest.approx(expected, rel=0.05)
    axis = learn_sigma_acc0(drive.imu, drive.t_s[0], drive.t_s[0] + 29.0, mode="axis")
    assert axis == pytest.approx(expected, rel=0.05)
    with pytest.raises(ValueError):
        learn_sigma_acc0(drive.imu, 0.0, 1.0)


def test_window_std_equals_direct_computation(drive):
    te = drive.t_s[::100][5:50]
    std, n = window_acc_std(drive.imu, te, 1.0)
    t = drive.imu.t_gps_s
    for k in (0, 17, 44):
        sel = (t >= te[k] - 1.0) & (t < te[k])
        assert n[k] == sel.sum()
        assert std[k, 0] == pytest.approx(np.std(np.linalg.norm(drive.imu.accel_mps2[sel], axis=1), ddof=1),
                                          rel=1e-8)


@pytest.mark.parametrize("mode", ["norm", "axis"])
def test_detection_error_rate_below_one_percent(drive, mode):
    idx = drive.every(100)                          # 1 Hz GNSS epochs
    te = drive.t_s[idx]
    sigma0 = learn_sigma_acc0(drive.imu, te[0], te[0] + 29.0, mode=mode)
    p = ImmobilityParams(sigma_acc0_mps2=sigma0, acc_std_mode=mode)
    rng = np.random.default_rng(0)
    speeds = drive.speed_mps[idx] + rng.normal(size=len(idx)) * 0.05  # noisy velocity estimates
    flags = detect_stationary(drive.imu, te, speeds, p)
    # truth: at rest over the whole window ending at the epoch (what the detector is defined on)
    moving = drive.speed_mps > 1e-6
    truth = np.array([not moving[(drive.t_s > t - 1.0) & (drive.t_s <= t)].any() for t in te])
    truth[te - 1.0 < drive.t_s[0]] = False  # no IMU window before the first sample
    wrong = np.mean(flags != truth)
    assert wrong < 0.01, wrong
    # against the instantaneous truth (speed zero at the epoch) the only extra misses are the first epoch
    # of each stop, whose window still holds the end of the braking
    instant = ~moving[idx]
    assert np.sum(flags & ~instant) == 0
    missed = np.flatnonzero(instant & ~flags)
    assert np.allclose(te[missed] - te[0], [0, 70, 158, 264])


def test_imu_test_alone_is_fooled_by_smooth_motion_without_speed():
    # a vibration-free constant-speed drive: the IMU std test passes, the velocity test must reject it
    sim = simulate_planar([(10, 0.0, 0.0)], accel_noise_density=2e-3, seed=1)
    sim_speed = 10.0
    te = sim.t_s[::100][1:]
    p = ImmobilityParams(sigma_acc0_mps2=0.02)
    assert detect_stationary(sim.imu, te, None, p).all()
    assert not detect_stationary(sim.imu, te, np.full(len(te), sim_speed), p).any()


def test_speed_window_and_nan_speeds():
    t = np.arange(0.0, 10.0, 0.01)
    imu = ImuData(t, np.tile([0.0, 0.0, -9.8], (len(t), 1)), np.zeros((len(t), 3)))
    te = np.arange(1.0, 10.0, 0.25)
    speeds = np.zeros(len(te))
    speeds[10] = 0.6                               # one fast estimate at t = 3.5 s
    speeds[20] = np.nan                            # no estimate: does not veto
    flags = detect_stationary(imu, te, speeds, ImmobilityParams(sigma_acc0_mps2=0.01))
    vetoed = (te >= 3.5) & (te < 4.5)              # every window (t-1, t] that holds t = 3.5
    assert np.array_equal(flags, ~vetoed)


def test_doppler_confirmation():
    t = np.arange(0.0, 5.0, 0.01)
    imu = ImuData(t, np.tile([0.0, 0.0, -9.8], (len(t), 1)), np.zeros((len(t), 3)))
    te = np.arange(1.0, 5.0, 1.0)
    dop = np.array([0.05, 0.3, np.nan, 0.1])
    p = ImmobilityParams(sigma_acc0_mps2=0.01)
    assert detect_stationary(imu, te, None, p, dop).tolist() == [True, False, True, True]
    p_off = ImmobilityParams(sigma_acc0_mps2=0.01, use_doppler=False)
    assert detect_stationary(imu, te, None, p_off, dop).all()


def test_stops_from_flags_and_mean_gyro(drive):
    idx = drive.every(100)
    te = drive.t_s[idx]
    flags = detect_stationary(drive.imu, te, drive.speed_mps[idx],
                              ImmobilityParams(sigma_acc0_mps2=learn_sigma_acc0(drive.imu, te[0], te[0] + 29)))
    stops = stops_from_flags(te, flags, min_duration_s=5.0)
    t0 = te[0]
    starts = [s - t0 for s, _ in stops]
    # the static start, then stops beginning (at rest) at 70, 158 and 264 s; the detector needs one epoch
    assert len(stops) == 4
    assert np.allclose(starts, [1, 71, 159, 265], atol=1e-6)
    assert stops_from_flags(np.arange(5.0), [1, 1, 0, 1, 0]) == [(0.0, 1.0), (3.0, 3.0)]
    g = mean_gyro_radps(drive.imu, stops[1][0], stops[1][1])
    assert np.allclose(g, [1e-3, 0, 2e-3], atol=1e-4)


def test_bad_inputs():
    t = np.arange(0.0, 2.0, 0.01)
    imu = ImuData(t, np.zeros((len(t), 3)), np.zeros((len(t), 3)))
    with pytest.raises(ValueError):
        detect_stationary(imu, np.array([1.0, 0.5]))
    with pytest.raises(ValueError):
        detect_stationary(imu, np.array([1.0, 1.5]), speeds_mps=np.zeros(3))
    with pytest.raises(ValueError):
        ImmobilityParams(acc_std_mode="max")


def test_edge_trim_removes_creeping_epochs_at_both_ends_of_a_stop():
    from fgo_nav.immobility import trim_stop_edges

    # arrival and departure creep at 2 cm/s^2 (specific-force std stays at its static level), then 1 m/s^2
    segs = [(20, 0.0, 0.0), (5, 1.0, 0.0), (10, 0.0, 0.0), (4.94, -1.0, 0.0), (3, -0.02, 0.0),
            (25, 0.0, 0.0), (3, 0.02, 0.0), (5, 1.0, 0.0), (10, 0.0, 0.0)]
    sim = simulate_planar(segs, accel_noise_density=1e-3, gyro_noise_density=1e-4, seed=2)
    idx = sim.every(100)
    te = sim.t_s[idx]
    sigma0 = learn_sigma_acc0(sim.imu, te[0] + 1, te[0] + 19)
    speeds = sim.speed_mps[idx]
    raw = detect_stationary(sim.imu, te, speeds, ImmobilityParams(sigma_acc0_mps2=sigma0, edge_trim=False))
    flags = detect_stationary(sim.imu, te, speeds, ImmobilityParams(sigma_acc0_mps2=sigma0))
    creeping = (speeds > 0.01) & (speeds < 0.5)
    assert np.sum(raw & creeping) >= 4          # the window tests alone accept the creep
    assert np.sum(flags & creeping) == 0        # the integrated specific force does not
    still = speeds < 1e-9
    # the stops themselves are kept (the first epoch has no window; the epoch right after a constant-
    # deceleration arrival still holds its last centimetres per second)
    assert np.sum(still & ~flags) <= np.sum(still & ~raw) + 2
    np.testing.assert_array_equal(trim_stop_edges(sim.imu, te, raw, ImmobilityParams(sigma_acc0_mps2=sigma0)),
                                  flags)
