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
    # no IMU window before the first sample: the first epoch is tested on the window that follows it
    first = te - 1.0 < drive.t_s[0]
    truth[first] = [not moving[(drive.t_s >= t) & (drive.t_s < t + 1.0)].any() for t in te[first]]
    wrong = np.mean(flags != truth)
    assert wrong < 0.01, wrong
    # against the instantaneous truth (speed zero at the epoch) the only extra misses are the first epoch
    # of each stop, whose window still holds the end of the braking (the log's first epoch, at rest, is
    # detected on the window after it)
    instant = ~moving[idx]
    assert np.sum(flags & ~instant) == 0
    missed = np.flatnonzero(instant & ~flags)
    assert np.allclose(te[missed] - te[0], [70, 158, 264])
    assert flags[0]
    without = detect_stationary(drive.imu, te, speeds, ImmobilityParams(sigma_acc0_mps2=sigma0, acc_std_mode=mode,
                                                                        start_forward_window=False))
    assert not without[0] and np.array_equal(without[1:], flags[1:])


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
    # the static start (its first epoch tested on the window after it), then stops beginning (at rest) at 70,
    # 158 and 264 s; the detector needs one epoch
    assert len(stops) == 4
    assert np.allclose(starts, [0, 71, 159, 265], atol=1e-6)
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


def _creep_log(seed: int, t_depart_s: float = 30.6, noise_mps2=(0.008, 0.008, 0.01)):
    """100 Hz IMU at rest (white noise per axis) until ``t_depart_s``, then a smooth departure along x whose
    acceleration is a raised cosine (2 m/s^2 peak over 8 s, as the simulator's speed changes): the speed grows
    as ~A pi^2 tau^3 / (3 T^2), 6.6 mm/s 0.4 s after the start. Returns (imu, 1 Hz epoch times, true speed at
    the epochs)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 40.0, 0.01)
    A, T = 2.0, 8.0
    tau = np.clip(t - t_depart_s, 0.0, T)
    acc = np.where(t > t_depart_s, A * (1 - np.cos(2 * np.pi * tau / T)) / 2, 0.0)
    speed = np.where(t > t_depart_s, A / 2 * (tau - T / (2 * np.pi) * np.sin(2 * np.pi * tau / T)), 0.0)
    f = np.column_stack([acc, np.zeros_like(t), np.full_like(t, -9.8)]) + rng.normal(size=(len(t), 3)) * noise_mps2
    imu = ImuData(t, f, np.zeros((len(t), 3)))
    te = np.arange(1.0, 40.0, 1.0)
    return imu, te, np.interp(te, t, speed)


def test_edge_statistic_is_calibrated_on_static_data():
    from fgo_nav.immobility import EdgeTester

    imu, te, _ = _creep_log(seed=11, t_depart_s=1e9)     # at rest throughout
    tester = EdgeTester(imu, ImmobilityParams())
    z = []
    for k in range(5, 34):
        z.append(tester.statistic(te[k], te[k + 1:k + 4], te[2], te[-2])[0])   # arrival-end geometry
        z.append(tester.statistic(te[k], te[k - 3:k], te[2], te[-2])[0])       # departure-end geometry
    z = np.array(z)
    # whitened 3-D velocity difference: chi distribution with 3 degrees of freedom (median 1.54)
    assert 1.2 < np.median(z) < 1.9, np.median(z)
    assert np.mean(z > 4.0) < 0.03
    # the per-axis noise is measured on the samples (first differences), not taken from sigma_acc0
    from fgo_nav.immobility import _ForceIntegrals

    sig, n = _ForceIntegrals(imu).white_sigma(5.0, 35.0)
    assert n == 3001
    np.testing.assert_allclose(sig, [0.008, 0.008, 0.01], rtol=0.05)
    # a slow ramp (the end of a deceleration) does not enter that estimate
    ramp = ImuData(imu.t_gps_s, imu.accel_mps2 + np.outer(imu.t_gps_s, [0.05, 0.0, 0.0]), imu.gyro_radps)
    np.testing.assert_allclose(_ForceIntegrals(ramp).white_sigma(5.0, 35.0)[0], sig, rtol=1e-3)


def test_mean_edge_test_trims_millimetre_per_second_creep_the_median_test_kept():
    # departure 0.6 s before the epoch at 31 s: 6.6 mm/s there, while the window std stays at its static level
    missed_by_old, caught = 0, 0
    for seed in range(6):
        imu, te, speed = _creep_log(seed)
        k = int(np.flatnonzero(te == 31.0)[0])
        assert 5e-3 < speed[k] < 8e-3 and speed[k - 1] == 0.0
        new = detect_stationary(imu, te, speed, ImmobilityParams())
        old = detect_stationary(imu, te, speed, ImmobilityParams(edge_method="median"))
        raw = detect_stationary(imu, te, speed, ImmobilityParams(edge_trim=False))
        assert raw[k]                                   # the window tests alone accept it
        missed_by_old += bool(old[k])
        caught += not new[k]
        # the stop itself is kept (the first epoch, at 1 s, has a full window before it)
        assert new[:k - 1].all()
    assert caught == 6
    assert missed_by_old >= 4


def test_first_epoch_uses_the_window_after_it():
    from fgo_nav.immobility import window_end_times

    t = np.arange(0.0, 5.0, 0.01)
    imu = ImuData(t, np.tile([0.0, 0.0, -9.8], (len(t), 1)) + 0.01 * np.random.default_rng(0).normal(size=(len(t), 3)),
                  np.zeros((len(t), 3)))
    te = np.array([0.0, 0.5, 1.0, 2.0])
    p = ImmobilityParams(sigma_acc0_mps2=0.01)
    np.testing.assert_allclose(window_end_times(t[0], te, p), [1.0, 1.5, 1.0, 2.0])
    np.testing.assert_allclose(window_end_times(t[0], te, ImmobilityParams(start_forward_window=False)), te)
    assert detect_stationary(imu, te, None, p).all()
    assert detect_stationary(imu, te, None, ImmobilityParams(sigma_acc0_mps2=0.01,
                                                             start_forward_window=False)).tolist() == \
        [False, True, True, True]
    with pytest.raises(ValueError):
        ImmobilityParams(edge_method="mode")


class _ScriptedTester:
    """Stands in for EdgeTester: ``moving`` is True at the listed epoch times only."""

    def __init__(self, params, moving_at):
        self.p, self.moving_at = params, set(moving_at)

    def moving(self, t_k, t_refs, lo, hi):
        return float(t_k) in self.moving_at


def _track(params, moving_at, stat):
    from fgo_nav.immobility import StopEdgeTracker

    tr = StopEdgeTracker(_ScriptedTester(params, moving_at))
    flags = np.zeros(len(stat), bool)
    for k, s in enumerate(stat):
        f, late = tr.update(k, float(k), bool(s))
        flags[k] = f
        flags[late] = True
    return flags


def test_tracker_departure_hysteresis():
    stat = np.ones(30, bool)
    stat[25:] = False                                  # the window tests end the stop at epoch 25
    on, off = ImmobilityParams(), ImmobilityParams(departure_hysteresis=False)
    # one noise false alarm of the departure test in the middle of the stop: re-flagged one epoch late
    assert _track(on, [12.0], stat)[:25].all()
    without = _track(off, [12.0], stat)
    assert not without[12] and without[:12].all()
    # two consecutive failures (the vehicle leaves): the stop ends at the first of them, with or without
    for p in (on, off):
        f = _track(p, [20.0, 21.0], stat)
        assert f[:20].all() and not f[20:].any()
    # a failure followed by an epoch the window tests reject: the stop ends there too
    stat2 = stat.copy()
    stat2[21:] = False
    f = _track(on, [20.0], stat2)
    assert f[:20].all() and not f[20:].any()
