"""Land-vehicle constraints as GTSAM factors: ZUPT, ZARU, NHC and the zero-motion tie of a stop.

Paper section 4.5 (Wang & Julien 2017): zero velocity update (eq. 23-24), non-holonomic constraint
(eq. 25-26, sigma [0.04, 0.08] x speed) and zero angular rate update (eq. 27-28, yaw axis weighted higher).
State keys follow the graph builder: ``X(k)`` Pose3 ``nav_T_body`` (nav ENU, body = IMU FRD),
``V(k)`` Vector3 nav velocity of the IMU, ``B(k)`` ``imuBias.ConstantBias`` (accelerometer first, then gyro).

Every factor here is a GTSAM ``NonlinearFactor``, so an EKF can call ``factor.linearize(values)`` at its
predicted state and read the whitened Jacobian and residual.

NHC couples rotation and velocity and GTSAM 4.3's Python module offers no native factor for
``S vehicle_R_body nav_R_body^T v_nav`` (no expression factors are wrapped, ``DopplerFactorArm`` projects the
velocity on a fixed nav-frame direction, the NavState factors need NavState keys). Two forms are provided:

- :func:`nhc_factor`: the exact model as a Python ``CustomFactor``: the reference, for short graphs,
  fixed-lag windows and Jacobian checks. In a campaign-long graph every call copies the whole Values into
  Python (cost quadratic in the graph size, GTSAM_NOTES.md).
- :func:`nhc_linear_factor` + :class:`NhcSlots` / :func:`relinearize_nhc` / :func:`optimize_with_nhc`: the
  NHC linearised (analytic 2x6 and 2x3 blocks, vectorised in numpy) at an estimate and held in a native
  ``LinearContainerFactor``; an outer loop of a few Levenberg-Marquardt solves re-linearises the containers
  at each solution. At the fixed point the containers' gradient equals the exact factor's, so the outer
  loop converges to the exact solution (checked to < 1 mm in tests/test_vehicle_factors.py).

Stops: every epoch keeps its own keys; between two stationary epochs :func:`stationary_tie` replaces the
IMU factor by native zero-motion factors (identity ``BetweenFactorPose3``, ZUPT, bias tie, ZARU), so a stop
costs no preintegration and no IMU noise accumulates over it. :func:`epoch_constraints` is the per-epoch
hook a graph builder calls (returns the native factors, the NHC factor and what to register in
:class:`NhcSlots`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import gtsam
import numpy as np

log = logging.getLogger(__name__)

_BIG_SIGMA = 1.0e4  # sigma that effectively frees a component of a prior (weight 1e-8)


# --------------------------------------------------------------------------------------------------
# Parameters
@dataclass(frozen=True)
class VehicleConstraintParams:
    """Noise of the vehicle constraints.

    Attributes:
        nhc_speed_factors: NHC sigma per unit speed, (lateral, vertical) [-]; the paper's [0.04, 0.08].
        nhc_floor_mps: lower bound of the NHC sigmas at low speed, (lateral, vertical) [m/s].
        zupt_sigma_mps: ZUPT sigma per nav axis [m/s] (the paper's filter used 0.5 m/s; a smoother that
            ties the states of a stop can afford a tight value because it sees the whole stop).
        zaru_sigma_radps: ZARU sigma (x, y, z body) [rad/s]; the yaw (z) axis is weighted higher.
        tie_sigma_pos_m: position sigma of the zero-motion tie between two stationary epochs [m].
        tie_sigma_rot_rad: rotation sigma of that tie [rad].
        tie_sigma_bias_acc_mps2: accelerometer-bias change allowed between two stationary epochs [m/s^2].
        tie_sigma_bias_gyro_radps: gyro-bias change allowed between two stationary epochs [rad/s].
        vehicle_R_body: rotation IMU body -> vehicle frame (boresight; FRD vehicle frame).
        nhc_lever_arm_body_m: IMU -> point where the NHC holds (rear-axle centre), in body [m].
    """

    nhc_speed_factors: tuple[float, float] = (0.04, 0.08)
    nhc_floor_mps: tuple[float, float] = (0.05, 0.05)
    zupt_sigma_mps: float = 0.01
    zaru_sigma_radps: tuple[float, float, float] = (1.0e-3, 1.0e-3, 3.0e-4)
    tie_sigma_pos_m: float = 1.0e-3
    tie_sigma_rot_rad: float = 1.0e-4
    tie_sigma_bias_acc_mps2: float = 1.0e-4
    tie_sigma_bias_gyro_radps: float = 1.0e-6
    vehicle_R_body: np.ndarray = field(default_factory=lambda: np.eye(3))
    nhc_lever_arm_body_m: np.ndarray = field(default_factory=lambda: np.zeros(3))


def nhc_sigmas(speed_mps, speed_factors=(0.04, 0.08), floor_mps=(0.05, 0.05)) -> np.ndarray:
    """NHC sigmas (lateral, vertical) [m/s] for speed(s) [m/s]: ``max(factor * speed, floor)``.

    Returns:
        array (..., 2).
    """
    s = np.abs(np.asarray(speed_mps, float))[..., None]
    return np.maximum(s * np.asarray(speed_factors, float), np.asarray(floor_mps, float))


# --------------------------------------------------------------------------------------------------
# ZUPT and ZARU: native priors
def zupt_factor(v_key: int, sigma_mps: float) -> gtsam.NonlinearFactor:
    """Zero velocity update: nav velocity = 0 (equivalent to body velocity = 0), a native prior.

    Args:
        v_key: velocity key ``V(k)``.
        sigma_mps: sigma per axis [m/s].
    """
    return gtsam.PriorFactorVector(v_key, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, float(sigma_mps)))


def zaru_factor(b_key: int, gyro_mean_radps, sigma_radps_xyz=(1.0e-3, 1.0e-3, 3.0e-4),
                expected_rate_body_radps=None) -> gtsam.NonlinearFactor:
    """Zero angular rate update: the gyro bias equals the mean measured rate over the stop.

    A native ``PriorFactorConstantBias`` whose accelerometer part is left free (sigma 1e4 m/s^2).

    Args:
        b_key: bias key ``B(k)``.
        gyro_mean_radps: mean gyro output over the stop (3,) [rad/s] (body).
        sigma_radps_xyz: sigma per body axis [rad/s]; make z (yaw) the smallest (paper).
        expected_rate_body_radps: true rate during the stop if not zero (Earth rotation in body), (3,) [rad/s].
    """
    gyro = np.asarray(gyro_mean_radps, float).reshape(3)
    if expected_rate_body_radps is not None:
        gyro = gyro - np.asarray(expected_rate_body_radps, float).reshape(3)
    sig = np.asarray(sigma_radps_xyz, float).reshape(3)
    if np.any(sig <= 0):
        raise ValueError(f"ZARU sigmas must be positive, got {sig}")
    model = gtsam.noiseModel.Diagonal.Sigmas(np.concatenate([np.full(3, _BIG_SIGMA), sig]))
    return gtsam.PriorFactorConstantBias(b_key, gtsam.imuBias.ConstantBias(np.zeros(3), gyro), model)


# --------------------------------------------------------------------------------------------------
# NHC: the model, vectorised
def _skew(u: np.ndarray) -> np.ndarray:
    """Skew matrices of (n, 3) vectors -> (n, 3, 3)."""
    z = np.zeros(u.shape[0])
    return np.stack([np.stack([z, -u[:, 2], u[:, 1]], -1),
                     np.stack([u[:, 2], z, -u[:, 0]], -1),
                     np.stack([-u[:, 1], u[:, 0], z], -1)], 1)


def nhc_error_and_jacobians(nav_R_body, vel_nav_mps, vehicle_R_body=None, offset_body_mps=None):
    """Unwhitened NHC error and its Jacobians, vectorised over n epochs.

    error = S vehicle_R_body (nav_R_body^T v_nav + offset_body), S = rows (y, z) of the vehicle frame.
    Pose3 tangent [dtheta, dt] with ``R' = R Exp(dtheta)``: d error / d theta = S M [R^T v]x, d/dt = 0;
    d error / d v = S M R^T.

    Args:
        nav_R_body: (n, 3, 3) or (3, 3).
        vel_nav_mps: (n, 3) or (3,) [m/s].
        vehicle_R_body: (3, 3) boresight, default identity.
        offset_body_mps: (n, 3) or (3,) constant body-frame velocity added (omega x lever arm) [m/s].

    Returns:
        (error (n, 2) [m/s], H_pose (n, 2, 6), H_vel (n, 2, 3)).
    """
    R = np.asarray(nav_R_body, float).reshape(-1, 3, 3)
    v = np.asarray(vel_nav_mps, float).reshape(-1, 3)
    M = np.eye(3) if vehicle_R_body is None else np.asarray(vehicle_R_body, float)
    SM = M[1:3]
    u = np.einsum("nji,nj->ni", R, v)  # R^T v: body velocity
    u_off = u if offset_body_mps is None else u + np.asarray(offset_body_mps, float).reshape(-1, 3)
    err = u_off @ SM.T
    n = R.shape[0]
    H_pose = np.zeros((n, 2, 6))
    H_pose[:, :, :3] = np.einsum("ij,njk->nik", SM, _skew(u))
    H_vel = np.einsum("ij,nkj->nik", SM, R)  # SM @ R^T
    return err, H_pose, H_vel


def nhc_offset_body_mps(omega_body_radps, lever_arm_body_m) -> np.ndarray:
    """Body velocity of the NHC point relative to the IMU, omega x lever arm [m/s]."""
    return np.cross(np.asarray(omega_body_radps, float), np.asarray(lever_arm_body_m, float))


def nhc_factor(x_key: int, v_key: int, sigma_lat_mps: float, sigma_vert_mps: float, body_R_vehicle=None,
               offset_body_mps=None) -> gtsam.CustomFactor:
    """Exact non-holonomic constraint as a Python ``CustomFactor`` (reference form).

    Zero lateral and vertical vehicle-frame velocity:
    ``v_vehicle = vehicle_R_body @ (nav_R_body^T v_nav + offset_body)``, rows y and z = 0.

    Args:
        x_key, v_key: ``X(k)`` (Pose3 nav_T_body) and ``V(k)`` (nav velocity).
        sigma_lat_mps, sigma_vert_mps: sigmas (see :func:`nhc_sigmas`) [m/s].
        body_R_vehicle: rotation vehicle -> IMU body (mounting), default identity.
        offset_body_mps: optional omega x lever arm of the NHC point (3,) [m/s].
    """
    vehicle_R_body = None if body_R_vehicle is None else np.asarray(body_R_vehicle, float).T.copy()
    off = None if offset_body_mps is None else np.asarray(offset_body_mps, float).reshape(3).copy()
    model = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_lat_mps, sigma_vert_mps], float))

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H):
        keys = this.keys()
        pose = values.atPose3(keys[0])
        vel = values.atVector(keys[1])
        e, Hp, Hv = nhc_error_and_jacobians(pose.rotation().matrix(), vel, vehicle_R_body, off)
        if H is not None:
            H[0] = Hp[0]
            H[1] = Hv[0]
        return e[0]

    return gtsam.CustomFactor(model, [x_key, v_key], error_func)


def nhc_linear_factor(x_key: int, v_key: int, nav_T_body: gtsam.Pose3, vel_nav_mps, sigma_lat_mps: float,
                      sigma_vert_mps: float, body_R_vehicle=None, offset_body_mps=None
                      ) -> gtsam.LinearContainerFactor:
    """NHC linearised at (nav_T_body, vel) and held in a native ``LinearContainerFactor``.

    Exact at its linearisation point; keep it close to the estimate with :func:`relinearize_nhc`.
    """
    vehicle_R_body = None if body_R_vehicle is None else np.asarray(body_R_vehicle, float).T
    e, Hp, Hv = nhc_error_and_jacobians(nav_T_body.rotation().matrix(), vel_nav_mps, vehicle_R_body,
                                        offset_body_mps)
    w = 1.0 / np.array([sigma_lat_mps, sigma_vert_mps], float)
    return _container(x_key, v_key, nav_T_body, np.asarray(vel_nav_mps, float), w[:, None] * Hp[0],
                      w[:, None] * Hv[0], -w * e[0])


_UNIT2 = gtsam.noiseModel.Unit.Create(2)


def _container(x_key, v_key, pose, vel, A_pose, A_vel, b, values: gtsam.Values | None = None
               ) -> gtsam.LinearContainerFactor:
    jf = gtsam.JacobianFactor(x_key, A_pose, v_key, A_vel, b, _UNIT2)
    if values is None:
        values = gtsam.Values()
        values.insert(x_key, pose)
        values.insert(v_key, vel)
    # the container copies only its own keys out of ``values`` (1 us, against 28 us for a fresh Values)
    return gtsam.LinearContainerFactor(jf, values)


class NhcSlots:
    """The NHC containers of one graph: where they sit and what they need to be rebuilt.

    Args:
        graph: the ``NonlinearFactorGraph`` the containers are added to (kept by reference).
        body_R_vehicle: mounting rotation (vehicle -> body), default identity.
    """

    def __init__(self, graph: gtsam.NonlinearFactorGraph, body_R_vehicle=None):
        self.graph = graph
        self.vehicle_R_body = None if body_R_vehicle is None else np.asarray(body_R_vehicle, float).T.copy()
        self.slots: list[int] = []
        self.x_keys: list[int] = []
        self.v_keys: list[int] = []
        self.sigmas: list[tuple[float, float]] = []
        self.offsets: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.slots)

    def add(self, x_key: int, v_key: int, sigma_lat_mps: float, sigma_vert_mps: float, values: gtsam.Values,
            offset_body_mps=None) -> int:
        """Add one NHC container linearised at ``values`` (which must hold both keys); returns its slot."""
        off = np.zeros(3) if offset_body_mps is None else np.asarray(offset_body_mps, float).reshape(3)
        pose = values.atPose3(x_key)
        vel = values.atVector(v_key)
        e, Hp, Hv = nhc_error_and_jacobians(pose.rotation().matrix(), vel, self.vehicle_R_body, off)
        w = 1.0 / np.array([sigma_lat_mps, sigma_vert_mps], float)
        self.graph.add(_container(x_key, v_key, pose, vel, w[:, None] * Hp[0], w[:, None] * Hv[0], -w * e[0],
                                  values))
        slot = self.graph.size() - 1
        self.slots.append(slot)
        self.x_keys.append(x_key)
        self.v_keys.append(v_key)
        self.sigmas.append((float(sigma_lat_mps), float(sigma_vert_mps)))
        self.offsets.append(off)
        return slot

    def register(self, slot: int, x_key: int, v_key: int, sigma_lat_mps: float, sigma_vert_mps: float,
                 offset_body_mps=None) -> None:
        """Track a container the caller has already added to ``graph`` at index ``slot``."""
        self.slots.append(int(slot))
        self.x_keys.append(x_key)
        self.v_keys.append(v_key)
        self.sigmas.append((float(sigma_lat_mps), float(sigma_vert_mps)))
        self.offsets.append(np.zeros(3) if offset_body_mps is None else np.asarray(offset_body_mps, float).reshape(3))

    def exact_error(self, values: gtsam.Values) -> float:
        """Sum of 0.5 |whitened exact NHC error|^2 at ``values`` (for checks)."""
        if not self.slots:
            return 0.0
        R = np.array([values.atPose3(k).rotation().matrix() for k in self.x_keys])
        v = np.array([values.atVector(k) for k in self.v_keys])
        e, _, _ = nhc_error_and_jacobians(R, v, self.vehicle_R_body, np.array(self.offsets))
        return 0.5 * float(np.sum((e / np.array(self.sigmas)) ** 2))


def relinearize_nhc(graph_slots: NhcSlots, values: gtsam.Values) -> None:
    """Rebuild every NHC container of ``graph_slots`` at ``values`` (in place, ``graph.replace``).

    The Jacobians of all epochs are computed in one vectorised numpy call; only reading the states and
    constructing the ``JacobianFactor``/``LinearContainerFactor`` objects loops in Python.
    """
    s = graph_slots
    if not s.slots:
        return
    poses = [values.atPose3(k) for k in s.x_keys]
    vels = np.array([values.atVector(k) for k in s.v_keys])
    R = np.array([p.rotation().matrix() for p in poses])
    e, Hp, Hv = nhc_error_and_jacobians(R, vels, s.vehicle_R_body, np.array(s.offsets))
    w = 1.0 / np.array(s.sigmas)
    Ap = w[:, :, None] * Hp
    Av = w[:, :, None] * Hv
    b = -w * e
    for i, slot in enumerate(s.slots):
        s.graph.replace(slot, _container(s.x_keys[i], s.v_keys[i], poses[i], vels[i], Ap[i], Av[i], b[i], values))


@dataclass
class NhcSolveInfo:
    """What :func:`optimize_with_nhc` did: outer rounds, LM iterations per round, final max state change."""

    rounds: int = 0
    lm_iterations: list[int] = field(default_factory=list)
    max_change_m: list[float] = field(default_factory=list)
    converged: bool = False


def optimize_with_nhc(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, slots: NhcSlots,
                      lm_params: gtsam.LevenbergMarquardtParams | None = None, max_rounds: int = 6,
                      tol: float = 1.0e-4) -> tuple[gtsam.Values, NhcSolveInfo]:
    """Outer loop: solve, re-linearise the NHC containers at the solution, until the states settle.

    Round 1 is a full Levenberg-Marquardt solve; later rounds start at a converged point of a nearly identical
    problem, so each is one Gauss-Newton step (one linearisation and one elimination), with a fall-back to LM
    if that step does not lower the error. The rounds contract by about 100x each (measured: 2.3 m, 2.2 mm,
    0.02 mm, 0.3 um on a simulated drive).

    Args:
        graph: the graph holding the containers of ``slots``.
        initial: initial values.
        slots: the NHC containers (re-linearised at ``initial`` first).
        lm_params: Levenberg-Marquardt parameters of round 1 and of fall-backs (default GTSAM's).
        max_rounds: upper bound on rounds.
        tol: stop when no pose/velocity tangent component changed by more than this in a round
            (metres, metres/second and radians alike).

    Returns:
        (solution, info); ``info.lm_iterations`` holds LM iterations (round 1, fall-backs) or 1 per GN step.
    """
    params = lm_params or gtsam.LevenbergMarquardtParams()
    info = NhcSolveInfo()
    keys = list(slots.x_keys) + list(slots.v_keys)
    current = initial
    for r in range(max_rounds):
        relinearize_nhc(slots, current)
        new = None
        if r > 0:
            try:
                gn = gtsam.GaussNewtonOptimizer(graph, current, gtsam.GaussNewtonParams())
                gn.iterate()
                cand = gn.values()
            except RuntimeError:  # undamped step on a weakly determined graph: fall back to LM
                cand = None
            if cand is not None and graph.error(cand) <= graph.error(current) * (1.0 + 1e-9):
                new = cand
                info.lm_iterations.append(1)
        if new is None:
            opt = gtsam.LevenbergMarquardtOptimizer(graph, current, params)
            new = opt.optimize()
            info.lm_iterations.append(int(opt.iterations()))
        info.rounds += 1
        change = _values_change(current, new, keys)
        info.max_change_m.append(change)
        current = new
        if change < tol:
            info.converged = True
            break
    relinearize_nhc(slots, current)
    return current, info


def _values_change(a: gtsam.Values, b: gtsam.Values, keys: Sequence[int]) -> float:
    """Largest tangent-space component of b relative to a over ``keys`` (Pose3 and Vector keys)."""
    worst = 0.0
    for k in keys:
        try:
            pa, pb = a.atPose3(k), b.atPose3(k)
            d = pa.localCoordinates(pb)
        except RuntimeError:
            d = b.atVector(k) - a.atVector(k)
        worst = max(worst, float(np.max(np.abs(d))))
    return worst


# --------------------------------------------------------------------------------------------------
# Stops
def stationary_tie(x_prev: int, x_new: int, v_new: int, b_prev: int | None = None, b_new: int | None = None,
                   params: VehicleConstraintParams | None = None, gyro_mean_radps=None,
                   mean_accel_body_mps2=None, attitude_sigma_rad: float = 2.0e-3) -> list[gtsam.NonlinearFactor]:
    """Zero-motion factors that replace the IMU factor between two epochs of the same stop.

    How a stop is represented: every GNSS epoch keeps its own keys (so batch, iSAM2, fixed-lag and the
    EKF share one key scheme and the GNSS factors of the epoch need no remapping), but between two
    consecutive stationary epochs the graph adds no ``CombinedImuFactor`` (no preintegration, no IMU noise
    accumulating over the stop); instead the new state is tied to the previous one by:

    - ``BetweenFactorPose3(x_prev, x_new, identity)`` with tight sigmas (the vehicle did not move),
    - ZUPT on ``v_new``,
    - ``BetweenFactorConstantBias(b_prev, b_new, 0)`` (tight: the biases do not change in a second),
    - ZARU on ``b_new`` when the stop's mean gyro rate is given,
    - optionally an ``AttitudeFactorPose3`` (mean specific force = up) that keeps the roll/pitch
      information of the stop's accelerometer data.

    The first epoch of a stop keeps its IMU factor from the last moving epoch (it carries the stop's
    transition) plus a ZUPT.

    Args:
        x_prev, x_new: pose keys of the previous and the new stationary epoch.
        v_new: velocity key of the new epoch.
        b_prev, b_new: bias keys (both or neither).
        params: sigmas (:class:`VehicleConstraintParams`).
        gyro_mean_radps: mean gyro output over the stop so far (3,) [rad/s] (adds ZARU).
        mean_accel_body_mps2: mean specific force over the stop (3,) [m/s^2] (adds the attitude factor).
        attitude_sigma_rad: sigma of that attitude factor [rad] (accelerometer bias / g sets its scale).

    Returns:
        list of native factors.
    """
    p = params or VehicleConstraintParams()
    sig_pose = np.concatenate([np.full(3, p.tie_sigma_rot_rad), np.full(3, p.tie_sigma_pos_m)])
    out: list[gtsam.NonlinearFactor] = [
        gtsam.BetweenFactorPose3(x_prev, x_new, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig_pose)),
        zupt_factor(v_new, p.zupt_sigma_mps),
    ]
    if (b_prev is None) != (b_new is None):
        raise ValueError("give both bias keys or neither")
    if b_prev is not None:
        sig_b = np.concatenate([np.full(3, p.tie_sigma_bias_acc_mps2), np.full(3, p.tie_sigma_bias_gyro_radps)])
        out.append(gtsam.BetweenFactorConstantBias(b_prev, b_new, gtsam.imuBias.ConstantBias(),
                                                   gtsam.noiseModel.Diagonal.Sigmas(sig_b)))
        if gyro_mean_radps is not None:
            out.append(zaru_factor(b_new, gyro_mean_radps, p.zaru_sigma_radps))
    if mean_accel_body_mps2 is not None:
        f = np.asarray(mean_accel_body_mps2, float).reshape(3)
        # At rest the specific force is the reaction to gravity: "up" in ENU.
        out.append(gtsam.AttitudeFactorPose3(x_new, gtsam.Unit3(np.array([0.0, 0.0, 1.0])),
                                             gtsam.noiseModel.Isotropic.Sigma(2, attitude_sigma_rad),
                                             gtsam.Unit3(f)))
    return out


# --------------------------------------------------------------------------------------------------
# Per-epoch hook for the graph builders
@dataclass
class EpochConstraints:
    """The constraint factors of one epoch.

    Attributes:
        factors: native factors to add (ZUPT, ZARU, stop tie).
        nhc: the NHC factor (container linearised at the guess, or the exact CustomFactor), or None.
        nhc_spec: (x_key, v_key, sigma_lat, sigma_vert, offset_body) to :meth:`NhcSlots.register` once the
            container is in the graph (None without NHC).
        tied: True when the stop tie replaces the IMU factor between the previous epoch and this one (the
            builder then adds no ``CombinedImuFactor``).
    """

    factors: list
    nhc: gtsam.NonlinearFactor | None = None
    nhc_spec: tuple | None = None
    tied: bool = False


def epoch_constraints(x_key: int, v_key: int, b_key: int, pose_guess: gtsam.Pose3, vel_guess_nav_mps,
                      stationary: bool, *, prev_keys: tuple[int, int] | None = None, prev_stationary: bool = False,
                      gyro_mean_radps=None, interval_s: float | None = None, gyro_noise_density: float = 0.0,
                      params: VehicleConstraintParams | None = None, nhc: bool = True, zupt: bool = True,
                      zaru: bool = True, stop_tie: bool = False, exact_nhc: bool = False,
                      omega_body_radps=None) -> EpochConstraints:
    """All vehicle constraints of one epoch, as a graph builder's per-epoch hook calls them.

    Args:
        x_key, v_key, b_key: this epoch's keys.
        pose_guess, vel_guess_nav_mps: the state guess (IMU prediction): NHC sigma from its speed and the
            container's linearisation point.
        stationary: the immobility detector's flag for this epoch.
        prev_keys: (x_key, b_key) of the previous epoch (needed for the stop tie).
        prev_stationary: the previous epoch's flag.
        gyro_mean_radps: mean gyro over the epoch interval (ZARU measurement) [rad/s].
        interval_s: length of that interval [s] (floors the ZARU sigma at gyro_noise_density / sqrt(interval)).
        gyro_noise_density: gyro white noise [rad/s/sqrt(Hz)].
        params: sigmas and mounting.
        nhc, zupt, zaru, stop_tie: switches.
        exact_nhc: use the Python CustomFactor (short graphs, fixed-lag windows) instead of the container.
        omega_body_radps: bias-corrected angular rate for the NHC lever-arm term [rad/s].

    Returns:
        :class:`EpochConstraints`.
    """
    p = params or VehicleConstraintParams()
    out = EpochConstraints([])
    if stationary:
        if stop_tie and prev_stationary and prev_keys is not None:
            out.factors += stationary_tie(prev_keys[0], x_key, v_key, prev_keys[1], b_key, p)
            out.tied = True
        elif zupt:
            out.factors.append(zupt_factor(v_key, p.zupt_sigma_mps))
        if zaru and gyro_mean_radps is not None and np.all(np.isfinite(gyro_mean_radps)):
            sig = np.asarray(p.zaru_sigma_radps, float)
            if interval_s and gyro_noise_density > 0:
                # the mean of the gyro over the interval is no better than its white noise allows
                sig = np.maximum(sig, gyro_noise_density / np.sqrt(interval_s))
            out.factors.append(zaru_factor(b_key, gyro_mean_radps, sig))
    if nhc:
        vel = np.asarray(vel_guess_nav_mps, float)
        sl, sv = nhc_sigmas(float(np.linalg.norm(vel)), p.nhc_speed_factors, p.nhc_floor_mps)
        off = None
        if omega_body_radps is not None and np.any(np.asarray(p.nhc_lever_arm_body_m) != 0):
            off = nhc_offset_body_mps(omega_body_radps, p.nhc_lever_arm_body_m)
        body_R_vehicle = np.asarray(p.vehicle_R_body, float).T
        if exact_nhc:
            out.nhc = nhc_factor(x_key, v_key, sl, sv, body_R_vehicle, off)
        else:
            out.nhc = nhc_linear_factor(x_key, v_key, pose_guess, vel, sl, sv, body_R_vehicle, off)
        out.nhc_spec = (x_key, v_key, float(sl), float(sv), off)
    return out


class VehicleConstraintProvider:
    """Extra-factor provider for :mod:`fgo_nav.estimators.graph` (its ``providers`` hook).

    Called once per epoch as ``provider(i, t_gps_s, keys, predicted, builder)`` (``keys.x/.v/.b``, the
    prediction of this epoch's new keys in ``predicted``, the IMU in ``builder.imu``); returns ZUPT/ZARU
    when the immobility detector (IMU specific-force std over the window ending at the epoch + every
    predicted speed in the window below the threshold) declares a stop, and the NHC at every epoch.
    The NHC is a container linearised at the prediction (or the exact CustomFactor with ``exact_nhc``, for
    fixed-lag windows); for a batch solve, :meth:`nhc_slots` finds the containers in the batch graph and
    :func:`optimize_with_nhc` re-linearises them.

    The stop tie cannot be applied through this hook (the builder has already added the IMU factor).

    Args:
        params: constraint sigmas and mounting.
        immobility: :class:`fgo_nav.immobility.ImmobilityParams` (None: defaults).
        nhc, zupt, zaru: switches.
        exact_nhc: Python CustomFactor instead of the container.
        gyro_noise_density: gyro white noise [rad/s/sqrt(Hz)] (floors the ZARU sigma).
        doppler_speed_mps: optional callable t_gps_s -> speed from Doppler [m/s] (NaN if none) for the
            paper's confirmation.
    """

    def __init__(self, params: VehicleConstraintParams | None = None, immobility=None, nhc: bool = True,
                 zupt: bool = True, zaru: bool = True, exact_nhc: bool = False, gyro_noise_density: float = 0.0,
                 doppler_speed_mps=None):
        from fgo_nav.immobility import ImmobilityParams

        self.params = params or VehicleConstraintParams()
        self.immobility = immobility or ImmobilityParams()
        self.nhc, self.zupt, self.zaru, self.exact_nhc = nhc, zupt, zaru, exact_nhc
        self.gyro_noise_density = float(gyro_noise_density)
        self.doppler_speed_mps = doppler_speed_mps
        self.nhc_specs: list[tuple] = []
        self.stationary: dict[float, bool] = {}
        self._recent: list[tuple[float, float]] = []  # (t, predicted speed) of the last window
        self._t_prev: float | None = None

    def _imu_still(self, imu, t: float) -> bool:
        from fgo_nav.immobility import window_acc_std

        p = self.immobility
        std, n = window_acc_std(imu, np.array([t]), p.window_s, p.acc_std_mode)
        dt = float(np.median(np.diff(imu.t_gps_s[:1000]))) if len(imu.t_gps_s) > 1 else np.inf
        sigma0 = p.sigma_acc0_mps2 if p.sigma_acc0_mps2 is not None else p.default_sigma_acc0_mps2
        enough = n[0] >= max(2, p.min_samples_fraction * p.window_s / dt)
        return bool(enough and np.all(std[0] < p.acc_std_factor * sigma0))

    def __call__(self, i, t_gps_s, keys, predicted, builder) -> list:
        imu = getattr(builder, "imu", None)
        if imu is None or getattr(keys, "b", None) is None or not getattr(keys, "pose", True):
            return []
        t = float(t_gps_s)
        pose = predicted.atPose3(keys.x)
        vel = predicted.atVector(keys.v)
        speed = float(np.linalg.norm(vel))
        p = self.immobility
        self._recent = [(tt, s) for tt, s in self._recent if tt > t - p.window_s] + [(t, speed)]
        still = self._imu_still(imu, t) and all(s < p.speed_threshold_mps for _, s in self._recent)
        if still and p.use_doppler and self.doppler_speed_mps is not None:
            d = float(self.doppler_speed_mps(t))
            still = not (np.isfinite(d) and d >= p.doppler_speed_threshold_mps)
        self.stationary[t] = still
        gyro_mean, interval = None, None
        if self._t_prev is not None:
            ts = np.asarray(imu.t_gps_s)
            i0, i1 = np.searchsorted(ts, self._t_prev, side="left"), np.searchsorted(ts, t, side="left")
            if i1 > i0:
                gyro_mean = np.mean(np.asarray(imu.gyro_radps)[i0:i1], axis=0)
                interval = t - self._t_prev
        self._t_prev = t
        omega = None
        if gyro_mean is not None and predicted.exists(keys.b):
            omega = gyro_mean - predicted.atConstantBias(keys.b).gyroscope()
        con = epoch_constraints(keys.x, keys.v, keys.b, pose, vel, still, gyro_mean_radps=gyro_mean,
                                interval_s=interval, gyro_noise_density=self.gyro_noise_density,
                                params=self.params, nhc=self.nhc, zupt=self.zupt,
                                zaru=self.zaru and gyro_mean is not None, exact_nhc=self.exact_nhc,
                                omega_body_radps=omega)
        out = list(con.factors)
        if con.nhc is not None:
            out.append(con.nhc)
            self.nhc_specs.append(con.nhc_spec)
        return out

    def nhc_slots(self, graph: gtsam.NonlinearFactorGraph) -> NhcSlots:
        """The NHC containers of ``graph`` (a batch graph holding this provider's factors) as :class:`NhcSlots`."""
        slots = NhcSlots(graph, np.asarray(self.params.vehicle_R_body, float).T)
        spec = {(s[0], s[1]): s for s in self.nhc_specs}
        for idx in range(graph.size()):
            f = graph.at(idx)
            if isinstance(f, gtsam.LinearContainerFactor):
                ks = tuple(f.keys())
                if ks in spec:
                    slots.register(idx, *spec[ks])
        return slots
