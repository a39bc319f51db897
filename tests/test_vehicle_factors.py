"""Vehicle constraint factors: Jacobians, container vs exact NHC, ZUPT/ZARU, stops (planar simulation)."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from factors.vehicle import (NhcSlots, VehicleConstraintParams, nhc_error_and_jacobians, nhc_factor,
                             nhc_linear_factor, nhc_sigmas, optimize_with_nhc, relinearize_nhc, stationary_tie,
                             zaru_factor, zupt_factor)
from fgo_nav.frames import rpy_to_nav_R_body
from fgo_nav.records import ImuData

G_MPS2 = 9.80665


# --------------------------------------------------------------------------------------------------
# A planar land-vehicle simulator (shared with tests/test_loose.py and tests/test_immobility.py)
@dataclass
class PlanarSim:
    """Truth at the IMU rate and the (noisy) IMU of a planar drive; body = IMU (FRD)."""

    t_s: np.ndarray
    pos_nav_m: np.ndarray
    vel_nav_mps: np.ndarray
    nav_R_body: np.ndarray
    speed_mps: np.ndarray
    imu: ImuData
    accel_bias_mps2: np.ndarray  # (n, 3) true bias per sample
    gyro_bias_radps: np.ndarray

    def every(self, step: int) -> np.ndarray:
        return np.arange(0, len(self.t_s), step)


def simulate_planar(segments, rate_hz: float = 100.0, t0_s: float = 1000.0, yaw0_rad: float = 0.3,
                    accel_bias_mps2=(0.0, 0.0, 0.0), gyro_bias_radps=(0.0, 0.0, 0.0), accel_noise_density=0.0,
                    gyro_noise_density=0.0, vibration_mps2: float = 0.0, idle_vibration_mps2: float = 0.0,
                    vehicle_R_body=None, seed: int = 0, grade: str | None = None) -> PlanarSim:
    """Drive of constant-acceleration / constant-yaw-rate segments on flat ground.

    The truth is integrated with the same discrete scheme as GTSAM's preintegration (rotation at the start
    of each step, constant body inputs over a step) so that an error-free IMU reproduces it exactly; the
    centripetal kick is applied at the mid-step heading so the velocity stays along the vehicle's x axis.

    Args:
        segments: list of (duration [s], forward acceleration [m/s^2], yaw rate [rad/s]).
        vibration_mps2: white specific-force noise per axis while moving (road) [m/s^2].
        idle_vibration_mps2: the same while stopped (engine idling) [m/s^2].
        vehicle_R_body: IMU mounting (body -> vehicle); the vehicle frame obeys the NHC.
        grade: IMU grade of :mod:`fgo_nav.sim.imu_model` (``"mti"``: the paper's Xsens); replaces the simple
            constant-bias + white-noise errors (vibration is still added).
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    steps = [(int(round(d * rate_hz)), a, r) for d, a, r in segments]
    n = sum(s for s, _, _ in steps) + 1
    M = np.eye(3) if vehicle_R_body is None else np.asarray(vehicle_R_body, float)  # vehicle_R_body
    acc_in = np.zeros((n, 3))
    gyr_in = np.zeros((n, 3))
    speed = np.zeros(n)
    R = np.zeros((n, 3, 3))
    p = np.zeros((n, 3))
    v = np.zeros((n, 3))
    R[0] = rpy_to_nav_R_body(0.0, 0.0, yaw0_rad) @ M  # nav_R_body = nav_R_vehicle vehicle_R_body
    g_nav = np.array([0.0, 0.0, -G_MPS2])
    i = 0
    for m, a, r in steps:
        for _ in range(m):
            s_mid = speed[i] + 0.5 * a * dt
            half = gtsam.Rot3.Rz(0.5 * r * dt).matrix()  # about vehicle z (down): yaw clockwise from north
            a_veh = half @ np.array([a, s_mid * r, 0.0])
            w_veh = np.array([0.0, 0.0, r])
            a_b = M.T @ a_veh
            w_b = M.T @ w_veh
            acc_in[i] = a_b - R[i].T @ g_nav
            gyr_in[i] = w_b
            p[i + 1] = p[i] + v[i] * dt + 0.5 * (R[i] @ a_b) * dt * dt
            v[i + 1] = v[i] + (R[i] @ a_b) * dt
            R[i + 1] = R[i] @ gtsam.Rot3.Expmap(w_b * dt).matrix()
            speed[i + 1] = speed[i] + a * dt
            i += 1
    acc_in[-1] = acc_in[-2]
    gyr_in[-1] = gyr_in[-2]
    moving = np.abs(speed) > 1e-6
    vib = np.where(moving, vibration_mps2, idle_vibration_mps2)[:, None]
    if grade is not None:
        from fgo_nav.sim.imu_model import corrupt_imu

        acc, gyr, err = corrupt_imu(acc_in, gyr_in, rate_hz, grade, rng)
        acc = acc + rng.normal(size=(n, 3)) * vib
        ba, bg = err.accel_bias_mps2, err.gyro_bias_radps
    else:
        ba = np.broadcast_to(np.asarray(accel_bias_mps2, float), (n, 3))
        bg = np.broadcast_to(np.asarray(gyro_bias_radps, float), (n, 3))
        acc = (acc_in + ba + rng.normal(size=(n, 3)) * accel_noise_density * np.sqrt(rate_hz)
               + rng.normal(size=(n, 3)) * vib)
        gyr = gyr_in + bg + rng.normal(size=(n, 3)) * gyro_noise_density * np.sqrt(rate_hz)
    t = t0_s + np.arange(n) * dt
    return PlanarSim(t, p, v, R, speed, ImuData(t, acc, gyr), ba, bg)


# --------------------------------------------------------------------------------------------------
def _random_state(rng):
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.uniform(-1, 1, 3)), rng.normal(size=3) * 10)
    return pose, rng.normal(size=3) * 5


def _numeric_jacobian(factor, pose, vel, h=1e-6):
    def err(p, v):
        vals = gtsam.Values()
        vals.insert(X(0), p)
        vals.insert(V(0), v)
        return factor.whitenedError(vals)

    J = np.zeros((2, 9))
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        J[:, i] = (err(pose.retract(d), vel) - err(pose.retract(-d), vel)) / (2 * h)
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        J[:, 6 + i] = (err(pose, vel + d) - err(pose, vel - d)) / (2 * h)
    return J


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nhc_jacobians_match_central_differences(seed):
    rng = np.random.default_rng(seed)
    pose, vel = _random_state(rng)
    body_R_vehicle = gtsam.Rot3.RzRyRx(*rng.uniform(-0.2, 0.2, 3)).matrix()
    off = rng.normal(size=3) * 0.1
    f = nhc_factor(X(0), V(0), 0.1, 0.3, body_R_vehicle, off)
    vals = gtsam.Values()
    vals.insert(X(0), pose)
    vals.insert(V(0), vel)
    A, b = f.linearize(vals).jacobian()
    J = _numeric_jacobian(f, pose, vel)
    assert np.allclose(A, J, atol=1e-6 * max(1.0, np.abs(J).max()))
    # the error is the vehicle-frame lateral/vertical velocity, computed independently
    v_vehicle = body_R_vehicle.T @ (pose.rotation().matrix().T @ vel + off)
    assert np.allclose(-b, v_vehicle[1:] / np.array([0.1, 0.3]))


def test_nhc_container_equals_exact_linearisation_and_is_its_quadratic_model():
    rng = np.random.default_rng(5)
    pose, vel = _random_state(rng)
    body_R_vehicle = gtsam.Rot3.Ypr(0.09, -0.12, 0.0).matrix()
    exact = nhc_factor(X(0), V(0), 0.05, 0.08, body_R_vehicle)
    cont = nhc_linear_factor(X(0), V(0), pose, vel, 0.05, 0.08, body_R_vehicle)
    vals = gtsam.Values()
    vals.insert(X(0), pose)
    vals.insert(V(0), vel)
    A1, b1 = exact.linearize(vals).jacobian()
    A2, b2 = cont.linearize(vals).jacobian()
    assert np.allclose(A1, A2) and np.allclose(b1, b2)
    assert cont.error(vals) == pytest.approx(exact.error(vals), rel=1e-12)
    # small step: the container's error is the exact one to second order
    d = np.concatenate([rng.normal(size=6) * 1e-4, rng.normal(size=3) * 1e-4])
    vals2 = gtsam.Values()
    vals2.insert(X(0), pose.retract(d[:6]))
    vals2.insert(V(0), vel + d[6:])
    assert cont.error(vals2) == pytest.approx(exact.error(vals2), rel=1e-5)


def test_nhc_zero_for_forward_motion_and_boresight_applied():
    yaw = 0.7
    nav_R_vehicle = rpy_to_nav_R_body(0.0, 0.0, yaw)
    vel = nav_R_vehicle @ np.array([12.0, 0.0, 0.0])
    body_R_vehicle = gtsam.Rot3.Ypr(np.radians(5.35), np.radians(-6.79), 0.0).matrix()
    nav_R_body = nav_R_vehicle @ body_R_vehicle.T
    e, _, _ = nhc_error_and_jacobians(nav_R_body, vel, body_R_vehicle.T)
    assert np.allclose(e, 0.0, atol=1e-12)
    # ignoring the boresight leaves a lateral velocity of 12 sin(5.35 deg)
    e0, _, _ = nhc_error_and_jacobians(nav_R_body, vel)
    assert abs(e0[0, 0]) == pytest.approx(12 * np.sin(np.radians(5.35)), rel=2e-2)


def test_nhc_sigmas_scale_with_speed_and_floor():
    s = nhc_sigmas(np.array([0.0, 10.0]))
    assert np.allclose(s, [[0.05, 0.05], [0.4, 0.8]])


def test_zupt_and_zaru_errors():
    f = zupt_factor(V(3), 0.02)
    vals = gtsam.Values()
    vals.insert(V(3), np.array([0.02, -0.04, 0.0]))
    assert np.allclose(f.whitenedError(vals), [1.0, -2.0, 0.0])
    gyro = np.array([1e-3, -2e-3, 5e-4])
    z = zaru_factor(B(2), gyro, (1e-3, 1e-3, 2e-4))
    vals = gtsam.Values()
    vals.insert(B(2), gtsam.imuBias.ConstantBias(np.array([0.3, -0.2, 0.1]), gyro + np.array([0, 0, 2e-4])))
    w = z.whitenedError(vals)
    assert np.allclose(w[3:], [0, 0, 1.0])
    assert np.all(np.abs(w[:3]) < 1e-4)  # accelerometer part free


def test_stationary_tie_factors():
    fs = stationary_tie(X(1), X(2), V(2), B(1), B(2), gyro_mean_radps=np.zeros(3),
                        mean_accel_body_mps2=np.array([0, 0, -G_MPS2]))
    kinds = [type(f).__name__ for f in fs]
    assert kinds == ["BetweenFactorPose3", "PriorFactorVector", "BetweenFactorConstantBias",
                     "PriorFactorConstantBias", "AttitudeFactorPose3"]
    vals = gtsam.Values()
    level = gtsam.Pose3(gtsam.Rot3(rpy_to_nav_R_body(0, 0, 1.0)), np.zeros(3))
    vals.insert(X(1), level)
    vals.insert(X(2), level)
    vals.insert(V(2), np.zeros(3))
    vals.insert(B(1), gtsam.imuBias.ConstantBias())
    vals.insert(B(2), gtsam.imuBias.ConstantBias())
    assert all(f.error(vals) < 1e-12 for f in fs)
    with pytest.raises(ValueError):
        stationary_tie(X(1), X(2), V(2), B(1), None)


# --------------------------------------------------------------------------------------------------
# Graph-level checks on the simulated drive (loosely coupled graph)
def _problem(sim: PlanarSim, fix_step: int, gaps=(), gap_len_s=0.0, fix_sigma_m=0.02, seed=1):
    from fgo_nav.estimators.loose import LooseProblem, carve_gaps

    rng = np.random.default_rng(seed)
    idx = sim.every(fix_step)
    t = sim.t_s[idx]
    fixes = sim.pos_nav_m[idx] + rng.normal(size=(len(idx), 3)) * fix_sigma_m
    fixes, gap_idx = carve_gaps(t, fixes, [t[0] + g for g in gaps], gap_len_s)
    prob = LooseProblem(t, fixes, np.full((len(idx), 3), fix_sigma_m), sim.imu,
                        gtsam.Pose3(gtsam.Rot3(sim.nav_R_body[0]), sim.pos_nav_m[0]), sim.vel_nav_mps[0])
    return prob, idx, gap_idx


def test_container_outer_loop_matches_exact_customfactor_solution():
    from fgo_nav.estimators.loose import LooseParams, solve_batch

    segs = [(5, 2.0, 0.0), (20, 0.0, 0.12), (10, 0.0, 0.0), (20, 0.0, -0.15), (15, -0.5, 0.0)]
    sim = simulate_planar(segs, accel_bias_mps2=(0.05, -0.04, 0.02), gyro_bias_radps=(1e-3, -5e-4, 8e-4),
                          accel_noise_density=2e-3, gyro_noise_density=2e-4, seed=3)
    prob, idx, _ = _problem(sim, 100, gaps=[25.0], gap_len_s=30.0)
    p = LooseParams(zupt=False, zaru=False)
    fast = solve_batch(prob, p)
    exact = solve_batch(prob, p, exact_nhc=True)
    assert fast.info["nhc_converged"]
    dpos = np.abs(fast.pos_nav_m - exact.pos_nav_m).max()
    dvel = np.abs(fast.vel_nav_mps - exact.vel_nav_mps).max()
    assert dpos < 1e-3, dpos
    assert dvel < 1e-3, dvel


@pytest.mark.parametrize("grade", [None, "mti"])
def test_zupt_zaru_keep_a_60s_stop_in_an_outage_under_20cm(grade):
    from fgo_nav.estimators.loose import LooseParams, solve_causal

    # drive 20 s, stop 60 s (GNSS lost from the start of the stop), drive again
    segs = [(4, 2.5, 0.0), (12, 0.0, 0.05), (4, -2.5, 0.0), (60, 0.0, 0.0), (4, 2.0, 0.0), (6, 0.0, 0.0)]
    errors = (dict(grade="mti") if grade else
              dict(accel_bias_mps2=(0.04, -0.03, 0.02), gyro_bias_radps=(8e-4, -6e-4, 1e-3),
                   accel_noise_density=2e-3, gyro_noise_density=2e-4))
    sim = simulate_planar(segs, vibration_mps2=0.3, idle_vibration_mps2=0.004, seed=11, **errors)
    prob, idx, gaps = _problem(sim, 100, gaps=[20.0], gap_len_s=61.0)
    stop_end = gaps[0][-1]
    truth = sim.pos_nav_m[idx]
    drift = {}
    for name, p in {"none": LooseParams().without_constraints(),
                    "zupt_zaru": LooseParams(nhc=False),
                    "tie": LooseParams(nhc=False, stop_tie=True)}.items():
        sol, _, _ = solve_causal(prob, p)
        drift[name] = float(np.linalg.norm(sol.pos_nav_m[stop_end] - truth[stop_end]))
        if name != "none":
            stat = sol.stationary[gaps[0]]
            assert stat[2:].all()  # the detector sees the stop (IMU test + INS speed)
    assert drift["zupt_zaru"] < 0.2, drift
    assert drift["tie"] < 0.2, drift
    assert drift["none"] > 1.0, drift  # without the constraints the IMU alone drifts metres


def test_relinearize_nhc_rebuilds_every_container_at_new_values():
    rng = np.random.default_rng(9)
    body_R_vehicle = gtsam.Rot3.Ypr(0.05, 0.1, 0.0).matrix()
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorVector(V(0), np.zeros(3), gtsam.noiseModel.Unit.Create(3)))  # slot 0: not NHC
    slots = NhcSlots(graph, body_R_vehicle)
    vals, vals2 = gtsam.Values(), gtsam.Values()
    for k in range(5):
        pose, vel = _random_state(rng)
        vals.insert(X(k), pose)
        vals.insert(V(k), vel)
        vals2.insert(X(k), pose.retract(rng.normal(size=6) * 0.1))
        vals2.insert(V(k), vel + rng.normal(size=3))
    for k in range(5):
        slots.add(X(k), V(k), 0.1 + k * 0.01, 0.2, vals, offset_body_mps=np.full(3, 0.01 * k))
    assert slots.slots == [1, 2, 3, 4, 5]
    relinearize_nhc(slots, vals2)
    for k in range(5):
        exact = nhc_factor(X(k), V(k), 0.1 + k * 0.01, 0.2, body_R_vehicle, np.full(3, 0.01 * k))
        A1, b1 = exact.linearize(vals2).jacobian()
        A2, b2 = graph.at(slots.slots[k]).linearize(vals2).jacobian()
        assert np.allclose(A1, A2) and np.allclose(b1, b2)
    total = sum(nhc_factor(X(k), V(k), 0.1 + k * 0.01, 0.2, body_R_vehicle, np.full(3, 0.01 * k)).error(vals2)
                for k in range(5))
    assert slots.exact_error(vals2) == pytest.approx(total, rel=1e-12)
    assert isinstance(graph.at(0), gtsam.PriorFactorVector)


def test_optimize_with_nhc_converges_on_a_single_state():
    # a prior pulls the velocity sideways; NHC (exact vs outer loop) must give the same compromise
    pose = gtsam.Pose3(gtsam.Rot3(rpy_to_nav_R_body(0, 0, 0.4)), np.zeros(3))
    prior_v = pose.rotation().matrix() @ np.array([10.0, 1.0, 0.2])

    def graph_with(nhc):
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Isotropic.Sigma(6, 0.05)))
        g.add(gtsam.PriorFactorVector(V(0), prior_v, gtsam.noiseModel.Isotropic.Sigma(3, 0.3)))
        if nhc:
            g.add(nhc_factor(X(0), V(0), 0.1, 0.1))
        return g

    vals = gtsam.Values()
    vals.insert(X(0), pose)
    vals.insert(V(0), prior_v)
    exact = gtsam.LevenbergMarquardtOptimizer(graph_with(True), vals).optimize()
    g = graph_with(False)
    slots = NhcSlots(g)
    slots.add(X(0), V(0), 0.1, 0.1, vals)
    fast, info = optimize_with_nhc(g, vals, slots, tol=1e-9, max_rounds=20)
    assert info.converged and info.rounds > 1
    assert np.allclose(fast.atVector(V(0)), exact.atVector(V(0)), atol=1e-6)
    assert np.allclose(fast.atPose3(X(0)).rotation().matrix(), exact.atPose3(X(0)).rotation().matrix(), atol=1e-8)


def test_epoch_constraints_hook():
    from factors.vehicle import epoch_constraints

    p = VehicleConstraintParams()
    pose = gtsam.Pose3()
    moving = epoch_constraints(X(3), V(3), B(3), pose, np.array([10.0, 0, 0]), False, params=p)
    assert moving.factors == [] and isinstance(moving.nhc, gtsam.LinearContainerFactor)
    assert moving.nhc_spec[2:4] == pytest.approx((0.4, 0.8))
    stop = epoch_constraints(X(3), V(3), B(3), pose, np.zeros(3), True, prev_keys=(X(2), B(2)), prev_stationary=True,
                             gyro_mean_radps=np.zeros(3), interval_s=1.0, gyro_noise_density=1e-3, params=p,
                             stop_tie=True, exact_nhc=True)
    assert stop.tied and isinstance(stop.nhc, gtsam.CustomFactor)
    kinds = [type(f).__name__ for f in stop.factors]
    assert kinds == ["BetweenFactorPose3", "PriorFactorVector", "BetweenFactorConstantBias",
                     "PriorFactorConstantBias"]
    # ZARU sigma floored by the gyro white noise over the 1 s interval
    vals = gtsam.Values()
    vals.insert(B(3), gtsam.imuBias.ConstantBias(np.zeros(3), np.array([0.0, 0.0, 1e-3])))
    assert stop.factors[-1].whitenedError(vals)[5] == pytest.approx(1.0)
    first = epoch_constraints(X(3), V(3), B(3), pose, np.zeros(3), True, params=p, nhc=False)
    assert [type(f).__name__ for f in first.factors] == ["PriorFactorVector"] and first.nhc is None


def test_provider_hook_for_the_graph_builder():
    from types import SimpleNamespace

    from factors.vehicle import VehicleConstraintProvider
    from fgo_nav.immobility import ImmobilityParams

    segs = [(10, 0.0, 0.0), (4, 2.5, 0.0), (10, 0.0, 0.1)]
    sim = simulate_planar(segs, accel_noise_density=2e-3, gyro_noise_density=2e-4, vibration_mps2=0.3,
                          idle_vibration_mps2=0.01, gyro_bias_radps=(0, 0, 1e-3), seed=3)
    prov = VehicleConstraintProvider(immobility=ImmobilityParams(sigma_acc0_mps2=0.03), gyro_noise_density=2e-4)
    builder = SimpleNamespace(imu=sim.imu)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, i in enumerate(sim.every(100)):
        keys = SimpleNamespace(x=X(k), v=V(k), b=B(k), pose=True)
        pred = gtsam.Values()
        pred.insert(X(k), gtsam.Pose3(gtsam.Rot3(sim.nav_R_body[i]), sim.pos_nav_m[i]))
        pred.insert(V(k), sim.vel_nav_mps[i])
        pred.insert(B(k), gtsam.imuBias.ConstantBias())
        values.insert(pred)
        graph.add(gtsam.PriorFactorVector(V(k), sim.vel_nav_mps[i], gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
        for f in prov(k, sim.t_s[i], keys, pred, builder):
            graph.add(f)
    flags = np.array(list(prov.stationary.values()))
    # at rest until t = 10 s (epoch 0, with no IMU window before it, is tested on the window [0, 1) after it;
    # epoch 10's window [9, 10) is still at rest)
    assert flags[0:11].all() and not flags[11:].any()
    kinds = [type(graph.at(j)).__name__ for j in range(graph.size())]
    assert kinds.count("LinearContainerFactor") == len(sim.every(100))
    # ZARU at every stationary epoch with an interval before it (not epoch 0)
    assert kinds.count("PriorFactorConstantBias") == 10
    assert kinds.count("PriorFactorVector") == len(sim.every(100)) + 11  # the test's priors + ZUPT
    slots = prov.nhc_slots(graph)
    assert len(slots) == len(sim.every(100))
    # the truth satisfies NHC: the IMU-rate rows' exact error there is far below one sigma per row (the
    # 0.3 m/s^2 road vibration integrated back over < 1 s aside); with the single-point form it is ~0
    for k in range(len(sim.every(100))):
        values.update(B(k), gtsam.imuBias.ConstantBias(np.zeros(3), np.array([0.0, 0.0, 1e-3])))
    n_rows = sum(len(s) for s in slots.samples if s is not None)
    assert n_rows >= 9 * len(sim.every(100))
    assert slots.exact_error(values) / n_rows < 0.01
    single = VehicleConstraintProvider(VehicleConstraintParams(nhc_rate_hz=None),
                                       immobility=ImmobilityParams(sigma_acc0_mps2=0.03))
    g1 = gtsam.NonlinearFactorGraph()
    for k, i in enumerate(sim.every(100)):
        keys = SimpleNamespace(x=X(k), v=V(k), b=B(k), pose=True)
        pred = gtsam.Values()
        for key in (X(k), V(k), B(k)):
            pred.insert(key, values.atPose3(key) if key == X(k) else
                        (values.atVector(key) if key == V(k) else values.atConstantBias(key)))
        for f in single(k, sim.t_s[i], keys, pred, builder):
            g1.add(f)
    assert single.nhc_slots(g1).exact_error(values) < 1e-3


# --------------------------------------------------------------------------------------------------
# NHC at the IMU rate (one folded container per epoch)
def _rate_setup():
    from factors.vehicle import nhc_rate_samples

    sim = simulate_planar([(3, 1.0, 0.0), (5, 0.0, 0.2), (4, -0.5, -0.1)])
    k, kp = 800, 700
    samples = nhc_rate_samples(sim.imu, [sim.t_s[kp]], [sim.t_s[k]], 10.0)[0]
    return sim, k, kp, samples


def test_nhc_rate_rows_are_the_truth_body_velocity_and_jacobians_match_differences():
    from factors.vehicle import nhc_rate_error_and_jacobians, nhc_rate_samples

    sim, k, kp, s = _rate_setup()
    np.testing.assert_allclose(s.tau_s, np.arange(10) * 0.1, atol=1e-9)
    R, v = sim.nav_R_body[k], sim.vel_nav_mps[k]
    e, Hr, Hv, Hb, y = nhc_rate_error_and_jacobians(R, v, np.zeros(6), s, G_MPS2)
    for i in range(len(s)):   # backward integration reproduces the truth at each row's time
        j = k - int(round(s.tau_s[i] * 100))
        np.testing.assert_allclose(y[i], sim.nav_R_body[j].T @ sim.vel_nav_mps[j], atol=1e-6)
    assert np.abs(e).max() < 1e-5
    # Jacobians at a bias away from the reference, with boresight and lever arm
    rng = np.random.default_rng(1)
    b0 = rng.normal(size=6) * np.r_[[0.02] * 3, [2e-3] * 3]
    M = gtsam.Rot3.Ypr(0.02, -0.01, 0.03).matrix()
    lever = np.array([-1.0, 0.2, 0.3])

    def f(RR, vv, bb):
        return nhc_rate_error_and_jacobians(RR, vv, bb, s, G_MPS2, M, lever)[0].reshape(-1)

    _, Hr, Hv, Hb, _ = nhc_rate_error_and_jacobians(R, v, b0, s, G_MPS2, M, lever)
    h = 1e-6
    num = np.zeros((2 * len(s), 12))
    for c in range(3):
        d = np.zeros(3)
        d[c] = h
        num[:, c] = (f(R @ gtsam.Rot3.Expmap(d).matrix(), v, b0) - f(R @ gtsam.Rot3.Expmap(-d).matrix(), v, b0)) / (2 * h)
        num[:, 3 + c] = (f(R, v + d, b0) - f(R, v - d, b0)) / (2 * h)
    for c in range(6):
        d = np.zeros(6)
        d[c] = h
        num[:, 6 + c] = (f(R, v, b0 + d) - f(R, v, b0 - d)) / (2 * h)
    ana = np.concatenate([Hr, Hv, Hb], axis=2).reshape(2 * len(s), 12)
    np.testing.assert_allclose(ana, num, atol=1e-7)
    # first-order bias model against integrating again at that bias: second-order residue only
    s_b = nhc_rate_samples(sim.imu, [sim.t_s[kp]], [sim.t_s[k]], 10.0, bias_ref=b0)[0]
    e_b = nhc_rate_error_and_jacobians(R, v, b0, s_b, G_MPS2, M, lever)[0]
    assert np.abs(e_b.reshape(-1) - f(R, v, b0)).max() < 1e-4


def test_nhc_rate_container_holds_the_rows_information():
    from factors.vehicle import nhc_rate_error_and_jacobians, nhc_rate_linear_factor, nhc_rate_set_sigmas

    sim, k, _, s = _rate_setup()
    R = sim.nav_R_body[k] @ gtsam.Rot3.Expmap(np.array([0.01, -0.02, 0.03])).matrix()
    v = sim.vel_nav_mps[k] + np.array([0.1, -0.2, 0.05])
    nhc_rate_set_sigmas(s, R, v)
    assert s.sigmas.shape == (10, 2) and np.all(s.sigmas >= 0.05)
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose3(gtsam.Rot3(R), sim.pos_nav_m[k]))
    vals.insert(V(0), v)
    bias = np.r_[0.01, -0.02, 0.0, 1e-3, 0.0, -2e-3]
    vals.insert(B(0), gtsam.imuBias.ConstantBias(bias[:3], bias[3:]))
    c = nhc_rate_linear_factor(X(0), V(0), B(0), vals, s, G_MPS2)
    e, Hr, Hv, Hb, _ = nhc_rate_error_and_jacobians(R, v, bias, s, G_MPS2)
    w = (1.0 / s.sigmas).reshape(-1, 1)
    A = np.hstack([Hr.reshape(-1, 3), np.zeros((20, 3)), Hv.reshape(-1, 3), Hb.reshape(-1, 6)]) * w
    b = -e.reshape(-1, 1) * w
    aug = np.hstack([A, b])
    info = c.linearize(vals).augmentedInformation()
    # same Hessian and gradient as the 20 stacked rows (only the constant residual is dropped)
    np.testing.assert_allclose(info[:-1, :], (aug.T @ aug)[:-1, :], rtol=1e-9, atol=1e-9)


def test_provider_stop_tie_asks_the_builder_to_drop_the_imu_factor():
    from types import SimpleNamespace

    from factors.vehicle import VehicleConstraintProvider
    from fgo_nav.immobility import ImmobilityParams

    sim = simulate_planar([(10, 0.0, 0.0), (4, 2.5, 0.0), (6, 0.0, 0.1)], accel_noise_density=2e-3,
                          gyro_noise_density=2e-4, vibration_mps2=0.3, idle_vibration_mps2=0.01, seed=3)
    prov = VehicleConstraintProvider(immobility=ImmobilityParams(sigma_acc0_mps2=0.03), stop_tie=True)
    builder = SimpleNamespace(imu=sim.imu)
    kinds = []
    for k, i in enumerate(sim.every(100)):
        pred = gtsam.Values()
        pred.insert(X(k), gtsam.Pose3(gtsam.Rot3(sim.nav_R_body[i]), sim.pos_nav_m[i]))
        pred.insert(V(k), sim.vel_nav_mps[i])
        pred.insert(B(k), gtsam.imuBias.ConstantBias())
        out = prov(k, sim.t_s[i], SimpleNamespace(x=X(k), v=V(k), b=B(k), pose=True), pred, builder)
        kinds.append([type(f).__name__ for f in out])
    flags = np.array(list(prov.stationary.values()))
    tied = np.array([prov.replaces_motion(k) for k in range(len(flags))])
    # tied only when the epoch and the previous one are stationary (the first epochs of the stop are confirmed
    # late, after the arrival creep test, with ZUPT/ZARU on their own IMU factor); ties hold zero-motion factors
    assert not np.any(tied[1:] & ~(flags[1:] & flags[:-1])) and not tied[0]
    assert flags[1:11].all() and not flags[11:].any()
    assert tied.sum() >= 5
    for k in np.flatnonzero(tied):
        assert {"BetweenFactorPose3", "BetweenFactorConstantBias", "PriorFactorVector"} <= set(kinds[k])
