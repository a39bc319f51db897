"""Loosely coupled IMU + position-fix factor graph with the vehicle constraints (ZUPT, ZARU, NHC).

One state per position-fix epoch (``X(k)`` Pose3 nav_T_body, ``V(k)`` nav velocity, ``B(k)`` IMU bias, nav =
ENU, body = IMU FRD), ``CombinedImuFactor`` between consecutive epochs, fixes as native ``GPSFactorArm``
(antenna = p + R lever arm), NHC/ZUPT/ZARU from :mod:`factors.vehicle`. Epochs without a fix (outages) keep
their states, bridged by the IMU. Used for the real-IMU acceptance of the constraints (GNSS gaps carved
out of an RTK-fixed drive) and for simulations.

Two solutions are produced:

- causal (``solve_causal``): iSAM2, epoch by epoch, the estimate of each epoch using only data up to it (what
  a real-time system would output at the end of an outage). The NHC of an epoch is a native container
  linearised at the IMU prediction of that epoch.
- batch (``solve_batch``): Levenberg-Marquardt over the whole graph (initialised from the causal pass), NHC
  containers re-linearised in an outer loop (:func:`factors.vehicle.optimize_with_nhc`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from factors.vehicle import NhcSlots, VehicleConstraintParams, epoch_constraints, nhc_rate_samples, optimize_with_nhc

from ..immobility import EdgeTester, ImmobilityParams, StopEdgeTracker, detect_stationary
from ..records import ImuData

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LooseParams:
    """Noise and switches of the loosely coupled graph.

    Attributes:
        gravity_mps2: local gravity magnitude [m/s^2].
        accel_noise_density: accelerometer white noise [m/s^2/sqrt(Hz)].
        gyro_noise_density: gyro white noise [rad/s/sqrt(Hz)].
        accel_bias_rw: accelerometer bias random walk [m/s^3/sqrt(Hz)].
        gyro_bias_rw: gyro bias random walk [rad/s^2/sqrt(Hz)].
        integration_sigma: preintegration position integration noise [m/sqrt(s)]-ish (GTSAM's parameter).
        bias_prior_sigma_acc_mps2, bias_prior_sigma_gyro_radps: prior on the initial bias.
        init_pos_sigma_m, init_rot_sigma_rad (roll, pitch, yaw about the body axes), init_vel_sigma_mps: prior
            on the first state.
        fix_sigma_floor_m: lower bound of each fix's per-axis sigma [m] (E, N, U).
        lever_arm_body_m: IMU -> antenna, body frame [m].
        nhc, zupt, zaru: constraint switches.
        stop_tie: between two stationary epochs, replace the IMU factor by :func:`stationary_tie`.
        vehicle: constraint sigmas and mounting (:class:`factors.vehicle.VehicleConstraintParams`).
        immobility: detector settings.
        nhc_max_rounds: outer NHC re-linearisation rounds of the batch solve.
    """

    gravity_mps2: float = 9.80665
    accel_noise_density: float = 2.0e-3
    gyro_noise_density: float = 2.0e-4
    accel_bias_rw: float = 2.0e-4
    gyro_bias_rw: float = 2.0e-5
    integration_sigma: float = 1.0e-4
    bias_prior_sigma_acc_mps2: float = 0.2
    bias_prior_sigma_gyro_radps: float = 0.01
    init_pos_sigma_m: float = 0.1
    init_rot_sigma_rad: tuple[float, float, float] = (0.05, 0.05, 0.2)
    init_vel_sigma_mps: float = 0.3
    fix_sigma_floor_m: tuple[float, float, float] = (0.02, 0.02, 0.04)
    lever_arm_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    nhc: bool = True
    zupt: bool = True
    zaru: bool = True
    stop_tie: bool = False
    vehicle: VehicleConstraintParams = field(default_factory=VehicleConstraintParams)
    immobility: ImmobilityParams = field(default_factory=ImmobilityParams)
    nhc_max_rounds: int = 5

    def without_constraints(self) -> "LooseParams":
        """The same parameters with NHC, ZUPT, ZARU and the stop tie switched off."""
        from dataclasses import replace

        return replace(self, nhc=False, zupt=False, zaru=False, stop_tie=False)


@dataclass
class LooseProblem:
    """Inputs of the loosely coupled graph.

    Attributes:
        t_gps_s: state epochs (n,) [s], increasing (every fix epoch, including those whose fix was removed).
        fix_pos_nav_m: (n, 3) antenna position fixes in nav (ENU) [m]; NaN rows = no fix (outage).
        fix_std_nav_m: (n, 3) one-sigma of the fixes [m] (floored by ``fix_sigma_floor_m``), or None.
        imu: IMU samples in the body frame, covering ``t_gps_s``.
        nav_T_body0: initial pose of the IMU at ``t_gps_s[0]``.
        vel0_nav_mps: initial nav velocity (3,) [m/s].
        stationary: (n,) stop flags from an external detector; None = :func:`detect_stationary` on the IMU
            with the INS speed (and ``fix_speed_mps`` as the Doppler-like confirmation).
        fix_speed_mps: (n,) speed measured by the position source (RTK velocity) [m/s], NaN where unknown.
    """

    t_gps_s: np.ndarray
    fix_pos_nav_m: np.ndarray
    fix_std_nav_m: np.ndarray | None
    imu: ImuData
    nav_T_body0: gtsam.Pose3
    vel0_nav_mps: np.ndarray
    stationary: np.ndarray | None = None
    fix_speed_mps: np.ndarray | None = None


@dataclass
class LooseSolution:
    """Estimated states per epoch.

    Attributes:
        t_gps_s: (n,) [s].
        nav_T_body: list of Pose3.
        pos_nav_m: (n, 3) IMU position [m]; ``antenna_nav_m`` (n, 3) antenna position [m].
        vel_nav_mps: (n, 3) [m/s].
        bias_acc_mps2, bias_gyro_radps: (n, 3).
        stationary: (n,) stop flags used.
        runtime_s: wall time of the solve [s].
        info: solver details (LM iterations, NHC rounds, ...).
    """

    t_gps_s: np.ndarray
    nav_T_body: list
    pos_nav_m: np.ndarray
    antenna_nav_m: np.ndarray
    vel_nav_mps: np.ndarray
    bias_acc_mps2: np.ndarray
    bias_gyro_radps: np.ndarray
    stationary: np.ndarray
    runtime_s: float = 0.0
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
def preintegration_params(p: LooseParams) -> gtsam.PreintegrationCombinedParams:
    """GTSAM combined-IMU parameters in ENU (gravity along -z) from the noise densities."""
    pp = gtsam.PreintegrationCombinedParams.MakeSharedU(p.gravity_mps2)
    pp.setAccelerometerCovariance(np.eye(3) * p.accel_noise_density ** 2)
    pp.setGyroscopeCovariance(np.eye(3) * p.gyro_noise_density ** 2)
    pp.setIntegrationCovariance(np.eye(3) * p.integration_sigma ** 2)
    pp.setBiasAccCovariance(np.eye(3) * p.accel_bias_rw ** 2)
    pp.setBiasOmegaCovariance(np.eye(3) * p.gyro_bias_rw ** 2)
    return pp


def imu_segments(imu_t_s: np.ndarray, t0: float, t1: float):
    """Sample indices and hold durations covering [t0, t1) (sample i holds over [t_i, t_{i+1})).

    Returns:
        (indices (m,), dt (m,) [s]).
    """
    i0 = max(int(np.searchsorted(imu_t_s, t0, side="right")) - 1, 0)
    i1 = int(np.searchsorted(imu_t_s, t1, side="left"))
    idx = np.arange(i0, max(i1, i0 + 1))
    starts = np.maximum(imu_t_s[idx], t0)
    ends = np.minimum(np.append(imu_t_s[idx[1:]], t1), t1)
    dt = ends - starts
    keep = dt > 0
    return idx[keep], dt[keep]


def _preintegrate(pim, imu: ImuData, t0: float, t1: float):
    idx, dt = imu_segments(imu.t_gps_s, t0, t1)
    acc, gyr = imu.accel_mps2, imu.gyro_radps
    for i, d in zip(idx, dt):
        pim.integrateMeasurement(acc[i], gyr[i], float(d))
    return pim


def _fix_model(std_row, floor):
    s = np.maximum(np.nan_to_num(std_row, nan=0.0), floor)
    return gtsam.noiseModel.Diagonal.Sigmas(s)


def _segment_gyro_mean(imu: ImuData, t0: float, t1: float) -> np.ndarray:
    idx, dt = imu_segments(imu.t_gps_s, t0, t1)
    if idx.size == 0:
        return np.full(3, np.nan)
    return (imu.gyro_radps[idx] * dt[:, None]).sum(0) / dt.sum()


def _segment_acc_mean(imu: ImuData, t0: float, t1: float) -> np.ndarray:
    idx, dt = imu_segments(imu.t_gps_s, t0, t1)
    return (imu.accel_mps2[idx] * dt[:, None]).sum(0) / dt.sum()


class _Builder:
    """Adds one epoch at a time; shared by the causal (iSAM2) and the batch solve."""

    def __init__(self, prob: LooseProblem, p: LooseParams):
        self.prob = prob
        self.p = p
        self.pp = preintegration_params(p)
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        vp = p.vehicle
        self.body_R_vehicle = np.asarray(vp.vehicle_R_body, float).T
        self.nhc_slots = NhcSlots(self.graph, self.body_R_vehicle, vp.nhc_lever_arm_body_m, p.gravity_mps2)
        t = np.asarray(prob.t_gps_s, float)
        # the IMU-rate NHC rows of every interval, integrated backwards from its end at a zero reference bias
        self.nhc_samples = (nhc_rate_samples(prob.imu, t[:-1], t[1:], vp.nhc_rate_hz)
                            if p.nhc and vp.nhc_rate_hz and len(t) > 1 else None)
        self.lever = np.asarray(p.lever_arm_body_m, float)
        self.floor = np.asarray(p.fix_sigma_floor_m, float)
        # window tests only: the creep tests at the ends of a stop need the speed test first (self._edges)
        self.imu_flags = (detect_stationary(prob.imu, prob.t_gps_s, None, replace(p.immobility, edge_trim=False))
                          if (p.zupt or p.zaru or p.stop_tie) else np.zeros(len(prob.t_gps_s), bool))
        self.stationary = np.zeros(len(prob.t_gps_s), bool)
        self.tied = np.zeros(len(prob.t_gps_s), bool)   # epochs tied to the previous one (no IMU factor)
        imm = p.immobility
        self.edges = (StopEdgeTracker(EdgeTester(prob.imu, imm)) if imm.edge_trim and prob.stationary is None
                      and (p.zupt or p.zaru or p.stop_tie) else None)
        self.speeds = np.full(len(prob.t_gps_s), np.nan)

    def _is_stationary(self, k: int, speed_mps: float) -> bool:
        if self.prob.stationary is not None:
            return bool(self.prob.stationary[k])
        fs = None if self.prob.fix_speed_mps is None else self.prob.fix_speed_mps[k]
        if fs is not None and np.isfinite(fs):
            # the measured speed vetoes a stop the INS cannot see (slow creeping); paper: Doppler confirmation
            speed_mps = max(speed_mps, float(fs))
            if self.p.immobility.use_doppler and fs >= self.p.immobility.doppler_speed_threshold_mps:
                self.speeds[k] = speed_mps
                return False
        self.speeds[k] = speed_mps
        if not self.imu_flags[k]:
            return False
        t = self.prob.t_gps_s
        i0 = int(np.searchsorted(t, t[k] - self.p.immobility.window_s, side="right"))
        i0 = min(i0, k)
        s = self.speeds[i0:k + 1]
        return bool(np.all(~np.isfinite(s) | (s < self.p.immobility.speed_threshold_mps)))

    def _edges(self, k: int, stat: bool) -> tuple[bool, list[int]]:
        """Creep tests at both ends of a stop (:class:`fgo_nav.immobility.StopEdgeTracker`).

        Returns:
            (flag of epoch k now, earlier epochs confirmed stationary at this epoch).
        """
        stat, late = self.edges.update(k, float(self.prob.t_gps_s[k]), stat)
        for d in late:
            self.stationary[d] = True
        return stat, late

    def epoch(self, k: int, pose_guess: gtsam.Pose3, vel_guess: np.ndarray, bias_guess):
        """Factors and initial values of epoch k (returned graph = the new factors; also kept in self.graph)."""
        p, prob = self.p, self.prob
        new = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        vals.insert(X(k), pose_guess)
        vals.insert(V(k), np.asarray(vel_guess, float))
        vals.insert(B(k), bias_guess)
        t = prob.t_gps_s
        if k == 0:
            sig = np.concatenate([np.asarray(p.init_rot_sigma_rad, float), np.full(3, p.init_pos_sigma_m)])
            new.add(gtsam.PriorFactorPose3(X(0), pose_guess, gtsam.noiseModel.Diagonal.Sigmas(sig)))
            new.add(gtsam.PriorFactorVector(V(0), np.asarray(vel_guess, float),
                                            gtsam.noiseModel.Isotropic.Sigma(3, p.init_vel_sigma_mps)))
            bsig = np.array([p.bias_prior_sigma_acc_mps2] * 3 + [p.bias_prior_sigma_gyro_radps] * 3)
            new.add(gtsam.PriorFactorConstantBias(B(0), bias_guess, gtsam.noiseModel.Diagonal.Sigmas(bsig)))
        stat = self._is_stationary(k, float(np.linalg.norm(vel_guess)))
        late = []
        if self.edges is not None:
            stat, late = self._edges(k, stat)
        self.stationary[k] = stat
        gyro_mean = _segment_gyro_mean(prob.imu, t[k - 1], t[k]) if k > 0 else None
        omega = None if gyro_mean is None else gyro_mean - bias_guess.gyroscope()
        con = epoch_constraints(X(k), V(k), B(k), pose_guess, vel_guess, stat,
                                prev_keys=(X(k - 1), B(k - 1)) if k > 0 else None,
                                prev_stationary=bool(k > 0 and self.stationary[k - 1]), gyro_mean_radps=gyro_mean,
                                interval_s=(t[k] - t[k - 1]) if k > 0 else None,
                                gyro_noise_density=p.gyro_noise_density, params=p.vehicle, nhc=p.nhc,
                                zupt=p.zupt, zaru=p.zaru and k > 0, stop_tie=p.stop_tie, omega_body_radps=omega,
                                nhc_samples=None if (self.nhc_samples is None or k == 0) else self.nhc_samples[k - 1],
                                bias_guess=bias_guess, gravity_mps2=p.gravity_mps2)
        self.tied[k] = con.tied
        if k > 0 and not con.tied:
            pim = gtsam.PreintegratedCombinedMeasurements(self.pp, bias_guess)
            _preintegrate(pim, prob.imu, t[k - 1], t[k])
            new.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        fix = prob.fix_pos_nav_m[k]
        if np.all(np.isfinite(fix)):
            std = None if prob.fix_std_nav_m is None else prob.fix_std_nav_m[k]
            model = _fix_model(std if std is not None else np.zeros(3), self.floor)
            new.add(gtsam.GPSFactorArm(X(k), fix, self.lever, model))
        for f in con.factors:
            new.add(f)
        for d in late:   # stop epochs confirmed now: their ZUPT/ZARU join this increment (keys already exist)
            gm = _segment_gyro_mean(prob.imu, t[d - 1], t[d]) if d > 0 else None
            lc = epoch_constraints(X(d), V(d), B(d), None, None, True, gyro_mean_radps=gm,
                                   interval_s=(t[d] - t[d - 1]) if d > 0 else None,
                                   gyro_noise_density=p.gyro_noise_density, params=p.vehicle, nhc=False,
                                   zupt=p.zupt, zaru=p.zaru and d > 0)
            for f in lc.factors:
                new.add(f)
        self.values.insert(vals)
        for i in range(new.size()):
            self.graph.add(new.at(i))
        if con.nhc is not None:
            self.graph.add(con.nhc)
            self.nhc_slots.register(self.graph.size() - 1, *con.nhc_spec)
            new.add(con.nhc)
        return new, vals


def _to_solution(prob: LooseProblem, p: LooseParams, est: gtsam.Values, stationary, runtime_s, info) -> LooseSolution:
    n = len(prob.t_gps_s)
    poses = [est.atPose3(X(k)) for k in range(n)]
    pos = np.array([q.translation() for q in poses])
    lever = np.asarray(p.lever_arm_body_m, float)
    ant = np.array([q.translation() + q.rotation().matrix() @ lever for q in poses])
    vel = np.array([est.atVector(V(k)) for k in range(n)])
    biases = [est.atConstantBias(B(k)) for k in range(n)]
    return LooseSolution(np.asarray(prob.t_gps_s, float), poses, pos, ant, vel,
                         np.array([b.accelerometer() for b in biases]), np.array([b.gyroscope() for b in biases]),
                         np.asarray(stationary, bool).copy(), runtime_s, info)


def solve_causal(prob: LooseProblem, p: LooseParams | None = None, n_epochs: int | None = None
                 ) -> tuple[LooseSolution, "_Builder", gtsam.Values]:
    """Incremental (iSAM2) solve: each epoch's estimate uses only the data up to that epoch.

    Args:
        prob: the inputs.
        p: parameters.
        n_epochs: stop after this many epochs (default all).

    Returns:
        (causal solution: row k = the filtered estimate right after epoch k, builder holding the full graph,
        final iSAM2 estimate of all states = initial values for a batch solve).
    """
    p = p or LooseParams()
    n = len(prob.t_gps_s) if n_epochs is None else int(n_epochs)
    t_start = time.perf_counter()
    bld = _Builder(prob, p)
    isam_p = gtsam.ISAM2Params()
    isam_p.setFactorization("QR")  # long IMU-only stretches (GTSAM_NOTES pitfall 4)
    isam = gtsam.ISAM2(isam_p)
    pose = prob.nav_T_body0
    vel = np.asarray(prob.vel0_nav_mps, float)
    bias = gtsam.imuBias.ConstantBias()
    filt = gtsam.Values()
    t = prob.t_gps_s
    for k in range(n):
        if k > 0:
            pim = gtsam.PreintegratedCombinedMeasurements(bld.pp, bias)
            _preintegrate(pim, prob.imu, t[k - 1], t[k])
            pred = pim.predict(gtsam.NavState(pose.rotation(), pose.translation(), vel), bias)
            pose, vel = pred.pose(), pred.velocity()
        new, vals = bld.epoch(k, pose, vel, bias)
        isam.update(new, vals)
        pose = isam.calculateEstimatePose3(X(k))
        vel = isam.calculateEstimateVector(V(k))
        bias = isam.calculateEstimateConstantBias(B(k))
        filt.insert(X(k), pose)
        filt.insert(V(k), vel)
        filt.insert(B(k), bias)
    sub = LooseProblem(t[:n], prob.fix_pos_nav_m[:n], None if prob.fix_std_nav_m is None else prob.fix_std_nav_m[:n],
                       prob.imu, prob.nav_T_body0, prob.vel0_nav_mps)
    runtime = time.perf_counter() - t_start
    sol = _to_solution(sub, p, filt, bld.stationary[:n], runtime, {"n_factors": bld.graph.size()})
    return sol, bld, isam.calculateEstimate()


def solve_batch(prob: LooseProblem, p: LooseParams | None = None, n_epochs: int | None = None,
                exact_nhc: bool = False) -> LooseSolution:
    """Batch smoothing: the causal pass gives the initial values, then LM over the whole graph.

    Args:
        prob, p, n_epochs: as :func:`solve_causal`.
        exact_nhc: use the exact Python NHC factor instead of the re-linearised containers (slow; reference).
    """
    p = p or LooseParams()
    causal, bld, init = solve_causal(prob, p, n_epochs)
    t0 = time.perf_counter()
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(50)
    info: dict = {"causal_runtime_s": causal.runtime_s}
    if p.nhc and exact_nhc:
        from factors.vehicle import nhc_factor, nhc_rate_factor

        s = bld.nhc_slots
        for i, slot in enumerate(s.slots):
            if s.samples[i] is not None:
                f = nhc_rate_factor(s.x_keys[i], s.v_keys[i], s.b_keys[i], s.samples[i], p.gravity_mps2,
                                    p.vehicle.vehicle_R_body, p.vehicle.nhc_lever_arm_body_m)
            else:
                f = nhc_factor(s.x_keys[i], s.v_keys[i], *s.sigmas[i], bld.body_R_vehicle, s.offsets[i])
            bld.graph.replace(slot, f)
        opt = gtsam.LevenbergMarquardtOptimizer(bld.graph, init, lm)
        est = opt.optimize()
        info["lm_iterations"] = [int(opt.iterations())]
    elif p.nhc:
        est, nhc_info = optimize_with_nhc(bld.graph, init, bld.nhc_slots, lm, p.nhc_max_rounds)
        info["lm_iterations"] = nhc_info.lm_iterations
        info["nhc_rounds"] = nhc_info.rounds
        info["nhc_converged"] = nhc_info.converged
    else:
        opt = gtsam.LevenbergMarquardtOptimizer(bld.graph, init, lm)
        est = opt.optimize()
        info["lm_iterations"] = [int(opt.iterations())]
    n = len(causal.t_gps_s)
    sub = LooseProblem(prob.t_gps_s[:n], prob.fix_pos_nav_m[:n], None, prob.imu, prob.nav_T_body0,
                       prob.vel0_nav_mps)
    return _to_solution(sub, p, est, causal.stationary, time.perf_counter() - t0 + causal.runtime_s, info)


def carve_gaps(t_gps_s: np.ndarray, fix_pos_nav_m: np.ndarray, gap_starts_s, gap_length_s: float):
    """Remove the fixes of outages [start, start + length) (NaN rows); returns (fixes, list of index arrays)."""
    fixes = np.array(fix_pos_nav_m, float, copy=True)
    gaps = []
    for s in gap_starts_s:
        idx = np.flatnonzero((t_gps_s >= s) & (t_gps_s < s + gap_length_s))
        fixes[idx] = np.nan
        gaps.append(idx)
    return fixes, gaps


def initial_attitude(imu: ImuData, t0: float, course_rad: float, vehicle_R_body=None,
                     level_window_s: float = 1.0) -> np.ndarray:
    """nav_R_body at t0: roll/pitch by levelling the mean specific force over [t0, t0 + window] (vehicle at
    rest or moving steadily), heading such that the vehicle's forward axis points along ``course_rad``
    (clockwise from north) [rad].
    """
    from ..frames import rpy_to_nav_R_body

    f = _segment_acc_mean(imu, t0, t0 + level_window_s)
    # at rest, FRD: f_body = g (sin(pitch), -sin(roll) cos(pitch), -cos(roll) cos(pitch))
    roll = np.arctan2(-f[1], -f[2])
    pitch = np.arctan2(f[0], np.hypot(f[1], f[2]))
    body_R_vehicle = np.eye(3) if vehicle_R_body is None else np.asarray(vehicle_R_body, float).T
    R0 = rpy_to_nav_R_body(roll, pitch, 0.0)
    fwd = R0 @ body_R_vehicle @ np.array([1.0, 0.0, 0.0])
    c0 = np.arctan2(fwd[0], fwd[1])
    return rpy_to_nav_R_body(roll, pitch, course_rad - c0)


def problem_from_fixes(imu: ImuData, fixes, t_start_s: float, t_end_s: float, p: LooseParams,
                       rate_hz: float | None = None, good_quality=(1,), min_course_speed_mps: float = 2.0):
    """A :class:`LooseProblem` from a position-fix trajectory (e.g. an RTKLIB ``.pos``).

    State epochs are the fix epochs in [t_start, t_end] (decimated to ``rate_hz`` if given); fixes whose
    quality is not in ``good_quality`` become outages. The nav frame is ENU at the first fix.
    The first state: levelled attitude, heading from the course of the first fix epoch faster than
    ``min_course_speed_mps`` (the vehicle is assumed to leave its initial stop straight ahead), velocity from
    the trajectory (zero if it has none).

    Args:
        imu: IMU samples in the body frame.
        fixes: :class:`fgo_nav.records.Trajectory` of antenna positions (``vel_enu_mps`` optional).
        t_start_s, t_end_s: interval [s].
        p: parameters (``vehicle.vehicle_R_body`` and ``lever_arm_body_m`` are used).

    Returns:
        (problem, origin_ecef_m, all fixes of the chosen epochs in nav (n, 3) [m], indices into ``fixes``).
    """
    from ..gnss.geodesy import ecef_to_enu

    t = np.asarray(fixes.t_gps_s, float)
    sel = np.flatnonzero((t >= t_start_s) & (t <= t_end_s) & (t >= imu.t_gps_s[0]) & (t <= imu.t_gps_s[-1]))
    if rate_hz is not None:
        step = max(1, int(round(1.0 / (rate_hz * np.median(np.diff(t[sel]))))))
        sel = sel[::step]
    if sel.size < 2:
        raise ValueError(f"fewer than 2 fix epochs in [{t_start_s}, {t_end_s}] covered by the IMU")
    origin = np.asarray(fixes.pos_ecef_m[sel[0]], float)
    enu = ecef_to_enu(fixes.pos_ecef_m[sel], origin)
    good = np.ones(sel.size, bool) if fixes.quality is None else np.isin(fixes.quality[sel], good_quality)
    fix_nav = np.where(good[:, None], enu, np.nan)
    std = None if fixes.std_enu_m is None else np.asarray(fixes.std_enu_m, float)[sel]
    if fixes.vel_enu_mps is not None:
        vel = np.asarray(fixes.vel_enu_mps, float)[sel]
    else:
        vel = np.gradient(enu, t[sel], axis=0)
    speed = np.linalg.norm(vel[:, :2], axis=1)
    moving = np.flatnonzero(speed > min_course_speed_mps)
    course = float(np.arctan2(vel[moving[0], 0], vel[moving[0], 1])) if moving.size else 0.0
    R0 = initial_attitude(imu, t[sel[0]], course, p.vehicle.vehicle_R_body)
    lever = np.asarray(p.lever_arm_body_m, float)
    pos0 = enu[0] - R0 @ lever
    fix_speed = np.where(good, np.linalg.norm(vel, axis=1), np.nan)
    prob = LooseProblem(t[sel], fix_nav, std, imu, gtsam.Pose3(gtsam.Rot3(R0), pos0), vel[0],
                        fix_speed_mps=fix_speed)
    return prob, origin, enu, sel


def carve_problem_gaps(prob: LooseProblem, gap_starts_s, gap_length_s: float):
    """:func:`carve_gaps` applied to a problem: fixes and fix speeds removed over the outages.

    Returns:
        (new problem, list of epoch-index arrays of the outages).
    """
    from dataclasses import replace

    fixes, gaps = carve_gaps(prob.t_gps_s, prob.fix_pos_nav_m, gap_starts_s, gap_length_s)
    speed = None
    if prob.fix_speed_mps is not None:
        speed = np.array(prob.fix_speed_mps, float, copy=True)
        for g in gaps:
            speed[g] = np.nan
    return replace(prob, fix_pos_nav_m=fixes, fix_speed_mps=speed), gaps
