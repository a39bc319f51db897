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

NHC rate (default 10 Hz, ``VehicleConstraintParams.nhc_rate_hz``): the NHC sees an attitude error only as
speed x angle against sigmas of [0.04, 0.08] x speed, i.e. 2-5 degrees per row. Once per 1 s epoch that
cannot hold the pitch random walk of a MEMS gyro (0.3 deg in 30 s for the MTi), which leaks gravity into the
forward axis: the along-track error then dominates an outage. The rows inside an epoch interval are expressed
through the IMU integrated backwards from the epoch (:class:`NhcRateSamples`), so they depend on that
epoch's pose, velocity and bias only; :func:`nhc_rate_linear_factor` folds all of them (QR) into one native
container per epoch, re-linearised like the others (:func:`relinearize_nhc`), and :func:`nhc_rate_factor`
is the exact Python reference.

Stops (``[constraints] stop_states``; benchmarks/bench_stops.py): ``per-epoch`` (default) keeps one
pose/velocity/bias state per epoch, tied by the IMU factor plus ZUPT/ZARU; ``tied`` keeps the states but
:func:`stationary_tie` replaces the IMU factor between two stop epochs by native zero-motion factors
(identity ``BetweenFactorPose3``, ZUPT, bias tie, ZARU); ``shared`` gives the whole stop one pose/velocity/
bias state (:meth:`VehicleConstraintProvider.shares_stop_state`, the builder reuses the keys; each stop
epoch adds only its clock states, GNSS rows and ZUPT/ZARU). :func:`epoch_constraints` is the per-epoch
hook a graph builder calls (returns the native factors, the NHC factor and what to register in
:class:`NhcSlots`).
"""

from __future__ import annotations

import logging
import math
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
        nhc_rate_hz: rate of the NHC rows inside each epoch interval [Hz] (each row with the sigmas above,
            all folded into one native container per epoch, :class:`NhcRateSamples`); None or 0: one NHC per
            epoch. The NHC sees the attitude error only through ``speed x angle`` at ``[0.04, 0.08] x speed``,
            i.e. 2-5 deg per row: once per 1 s epoch it cannot hold the pitch random walk of a MEMS gyro
            (0.3 deg in 30 s) that leaks gravity into the forward axis; 10 rows per second can.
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
    nhc_rate_hz: float | None = 10.0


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

    def __init__(self, graph: gtsam.NonlinearFactorGraph, body_R_vehicle=None, lever_arm_body_m=None,
                 gravity_mps2: float = 9.80665):
        self.graph = graph
        self.vehicle_R_body = None if body_R_vehicle is None else np.asarray(body_R_vehicle, float).T.copy()
        self.lever_arm_body_m = np.zeros(3) if lever_arm_body_m is None else np.asarray(lever_arm_body_m, float)
        self.gravity_mps2 = float(gravity_mps2)
        self.slots: list[int] = []
        self.x_keys: list[int] = []
        self.v_keys: list[int] = []
        self.sigmas: list[tuple[float, float]] = []
        self.offsets: list[np.ndarray] = []
        # IMU-rate containers (keys X, V, B): None for the single-point ones
        self.b_keys: list[int | None] = []
        self.samples: list[NhcRateSamples | None] = []
        self._stack: tuple[int, dict] | None = None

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
        self.b_keys.append(None)
        self.samples.append(None)
        return slot

    def register(self, slot: int, x_key: int, v_key: int, sigma_lat_mps: float, sigma_vert_mps: float,
                 offset_body_mps=None, b_key: int | None = None, samples: NhcRateSamples | None = None) -> None:
        """Track a container the caller has already added to ``graph`` at index ``slot``.

        With ``samples`` (and ``b_key``) the container is an IMU-rate one (:func:`nhc_rate_linear_factor`);
        its sigmas and lever arm come from ``samples`` and the slots' ``lever_arm_body_m``.
        """
        if (samples is None) != (b_key is None):
            raise ValueError("an IMU-rate NHC container needs both b_key and samples")
        self.slots.append(int(slot))
        self.x_keys.append(x_key)
        self.v_keys.append(v_key)
        self.sigmas.append((float(sigma_lat_mps), float(sigma_vert_mps)))
        self.offsets.append(np.zeros(3) if offset_body_mps is None else np.asarray(offset_body_mps, float).reshape(3))
        self.b_keys.append(b_key)
        self.samples.append(samples)

    def _rate_index(self) -> tuple[list[int], dict | None]:
        idx = [i for i, s in enumerate(self.samples) if s is not None]
        if not idx:
            return idx, None
        if self._stack is None or self._stack[0] != len(idx):
            self._stack = (len(idx), _stack_samples([self.samples[i] for i in idx]))
        return idx, self._stack[1]

    def _rate_eval(self, values: gtsam.Values, idx: list[int], stk: dict):
        poses = [values.atPose3(self.x_keys[i]) for i in idx]
        R = np.array([p.rotation().matrix() for p in poses])
        v = np.array([values.atVector(self.v_keys[i]) for i in idx])
        bs = [values.atConstantBias(self.b_keys[i]) for i in idx]
        db = np.array([np.concatenate([b.accelerometer(), b.gyroscope()]) for b in bs]) - stk["bref"]
        M = np.eye(3) if self.vehicle_R_body is None else self.vehicle_R_body
        return R, v, db, M[1:3]

    def exact_error(self, values: gtsam.Values) -> float:
        """Sum of 0.5 |whitened exact NHC error|^2 at ``values`` (for checks)."""
        single = [i for i, s in enumerate(self.samples) if s is None]
        total = 0.0
        if single:
            R = np.array([values.atPose3(self.x_keys[i]).rotation().matrix() for i in single])
            v = np.array([values.atVector(self.v_keys[i]) for i in single])
            e, _, _ = nhc_error_and_jacobians(R, v, self.vehicle_R_body, np.array([self.offsets[i] for i in single]))
            total += 0.5 * float(np.sum((e / np.array([self.sigmas[i] for i in single])) ** 2))
        idx, stk = self._rate_index()
        if idx:
            R, v, db, SM = self._rate_eval(values, idx, stk)
            e = _rate_eval(R, v, db, stk["tau"], stk["Q"], stk["P"], stk["U"], stk["G"], stk["omega"],
                           self.gravity_mps2, SM, self.lever_arm_body_m)[0]
            total += 0.5 * float(np.sum((e * stk["w"]) ** 2))
        return total


def relinearize_nhc(graph_slots: NhcSlots, values: gtsam.Values) -> None:
    """Rebuild every NHC container of ``graph_slots`` at ``values`` (in place, ``graph.replace``).

    The Jacobians of all epochs are computed in one vectorised numpy call; only reading the states and
    constructing the ``JacobianFactor``/``LinearContainerFactor`` objects loops in Python.
    """
    s = graph_slots
    if not s.slots:
        return
    single = [i for i, smp in enumerate(s.samples) if smp is None]
    if single:
        poses = [values.atPose3(s.x_keys[i]) for i in single]
        vels = np.array([values.atVector(s.v_keys[i]) for i in single])
        R = np.array([p.rotation().matrix() for p in poses])
        e, Hp, Hv = nhc_error_and_jacobians(R, vels, s.vehicle_R_body, np.array([s.offsets[i] for i in single]))
        w = 1.0 / np.array([s.sigmas[i] for i in single])
        Ap = w[:, :, None] * Hp
        Av = w[:, :, None] * Hv
        b = -w * e
        for j, i in enumerate(single):
            s.graph.replace(s.slots[i], _container(s.x_keys[i], s.v_keys[i], poses[j], vels[j], Ap[j], Av[j], b[j],
                                                   values))
    idx, stk = s._rate_index()
    if idx:
        R, v, db, SM = s._rate_eval(values, idx, stk)
        R12, d = _rate_whitened(R, v, db, stk, s.gravity_mps2, SM, s.lever_arm_body_m)
        Ax, Av, Ab = _rate_blocks(R12)
        for j, i in enumerate(idx):
            s.graph.replace(s.slots[i], _rate_container(s.x_keys[i], s.v_keys[i], s.b_keys[i], Ax[j], Av[j], Ab[j],
                                                        d[j], values))


# --------------------------------------------------------------------------------------------------
# NHC at the IMU rate, folded into one native container per epoch
@dataclass
class NhcRateSamples:
    """NHC sample points inside one epoch interval, expressed relative to the state of the epoch that ends it.

    The IMU is integrated backwards from the epoch time ``t_k`` (state ``R_k``, ``v_k``) at a reference bias;
    at the start ``s_i`` of sample i (``tau_i = t_k - s_i``), with ``f' = f - b_a``, ``w' = w - b_g``:

    - ``R(s_i) = R_k Q_i`` with ``Q_i = Q_{i+1} Exp(-w'_i dt_i)``,
    - ``v(s_i) = v_k - g_nav tau_i - R_k U_i`` with ``U_i = U_{i+1} + Q_i f'_i dt_i`` (GTSAM's
      discretisation: rotation at the start of a step),
    - first-order bias sensitivities ``P_i = sum Q dt`` (``dU/db_a = -P``), ``K_i = Q_i^T P_i``
      (``Q(b_g + d) = Q Exp(K d)``) and ``G_i = sum Q [f']x K dt`` (``dU/db_g = -G``),

    so the body velocity of sample i is ``y_i = Q_i^T (R_k^T (v_k - g tau_i) - U_i)``: a function of this
    epoch's pose, velocity and bias only. Row 0 is the epoch itself (``tau = 0``, ``Q = I``).

    Attributes:
        tau_s: (m,) time before the epoch [s].
        Q, P, G: (m, 3, 3); U: (m, 3).
        omega_radps: (m, 3) gyro output of the sample minus the reference gyro bias (lever-arm term) [rad/s].
        bias_ref: (6,) reference bias (accelerometer, gyro) of the integration.
        sigmas: (m, 2) lateral/vertical sigmas [m/s] (set from the guess speed by :func:`nhc_rate_linear_factor`).
    """

    tau_s: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    U: np.ndarray
    G: np.ndarray
    omega_radps: np.ndarray
    bias_ref: np.ndarray
    sigmas: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.tau_s)


def _norm3(v: np.ndarray) -> float:
    """``float(np.linalg.norm(v))`` of a 1-D float64 vector: numpy computes exactly ``sqrt(v.dot(v))``."""
    if type(v) is not np.ndarray or v.ndim != 1 or v.dtype != np.float64:
        return float(np.linalg.norm(v))
    return math.sqrt(v.dot(v))


def _skew_nd(u: np.ndarray) -> np.ndarray:
    """Skew matrices of (..., 3) vectors -> (..., 3, 3)."""
    u = np.asarray(u, float)
    out = np.zeros(u.shape[:-1] + (9,))
    # the flattened 3x3: (0,1) = -u2, (0,2) = u1, (1,0) = u2, (1,2) = -u0, (2,0) = -u1, (2,1) = u0 (two
    # scatters instead of six: the same values)
    out[..., _SKEW_NEG] = -u
    out[..., _SKEW_POS] = u
    return out.reshape(u.shape + (3,))


_SKEW_NEG = [5, 6, 1]       # flat positions of -u0, -u1, -u2
_SKEW_POS = [7, 2, 3]       # flat positions of u0, u1, u2
_EYE3 = np.eye(3)
_EYE3.flags.writeable = False


def _rodrigues_and_jr(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(_rodrigues(phi), _right_jacobian(phi))``: the same floats, the angle, skew matrices and their square
    computed once for both (``np.linalg.norm(phi, axis=-1)`` is numpy's ``sqrt(add.reduce(phi * phi, -1))``)."""
    th = np.sqrt(np.add.reduce(phi * phi, axis=-1))
    K = _skew_nd(phi)
    KK = K @ K
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    E = _EYE3 + a[..., None, None] * K + b[..., None, None] * KK
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0 - th ** 2 / 120.0, (ths - np.sin(ths)) / ths ** 3)
    return E, _EYE3 - a[..., None, None] * K + b[..., None, None] * KK


def _rodrigues(phi: np.ndarray) -> np.ndarray:
    """Exp of (..., 3) rotation vectors -> (..., 3, 3)."""
    th = np.linalg.norm(phi, axis=-1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    K = _skew_nd(phi)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3) at (..., 3) rotation vectors -> (..., 3, 3)."""
    th = np.linalg.norm(phi, axis=-1)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0 - th ** 2 / 120.0, (ths - np.sin(ths)) / ths ** 3)
    K = _skew_nd(phi)
    return np.eye(3) - a[..., None, None] * K + b[..., None, None] * (K @ K)


def nhc_rate_samples(imu, t_prev_s, t_s, rate_hz: float, bias_ref=None,
                     dt_imu_s: float | None = None) -> list[NhcRateSamples]:
    """:class:`NhcRateSamples` of many epoch intervals (t_prev, t] at once, vectorised over the intervals.

    Args:
        imu: :class:`fgo_nav.records.ImuData` (body frame; zero-order hold of each sample).
        t_prev_s, t_s: (n,) interval bounds [s] (``t_prev`` = previous epoch).
        rate_hz: NHC rate; rows every ``round(imu_rate / rate_hz)`` samples (at least the epoch itself).
        bias_ref: reference bias (6,) or (n, 6) (accelerometer, gyro); default zero (the first-order bias
            terms carry the estimate; their neglected second-order part is ~|d b_g|^2 tau^2 |v|, 4e-5 m/s for
            2e-3 rad/s over 1 s at 10 m/s).
        dt_imu_s: the log's sample interval when the caller knows it (:func:`_imu_interval` of ``imu``, as
            :class:`NhcRateCache` keeps it: the median over a 1-h log costs ~4 ms a call); default computed here.

    Returns:
        list of n :class:`NhcRateSamples`.
    """
    t_imu = np.asarray(imu.t_gps_s, float)
    acc = np.asarray(imu.accel_mps2, float)
    gyr = np.asarray(imu.gyro_radps, float)
    t0 = np.atleast_1d(np.asarray(t_prev_s, float))
    t1 = np.atleast_1d(np.asarray(t_s, float))
    n = t0.size
    bref = np.zeros((n, 6)) if bias_ref is None else np.broadcast_to(np.asarray(bias_ref, float), (n, 6)).copy()
    dt_imu = _imu_interval(t_imu) if dt_imu_s is None else float(dt_imu_s)
    stride = max(1, int(round(1.0 / (rate_hz * dt_imu))))
    # samples covering [t0, t1): i0 = last sample at or before t0, i1 = first sample at or after t1
    i0 = np.maximum(np.searchsorted(t_imu, t0, side="right") - 1, 0)
    i1 = np.searchsorted(t_imu, t1, side="left")
    cnt = np.maximum(i1 - i0, 0)
    L = int(cnt.max()) if n else 0
    # backward position j = 0 is the last sample of each interval
    j = np.arange(L)
    idx = (i1[:, None] - 1 - j[None, :])
    valid = j[None, :] < cnt[:, None]
    idx_c = np.clip(idx, 0, len(t_imu) - 1)
    start = np.maximum(t_imu[idx_c], t0[:, None])
    nxt = np.where(idx_c + 1 < len(t_imu), t_imu[np.minimum(idx_c + 1, len(t_imu) - 1)], t1[:, None])
    end = np.minimum(nxt, t1[:, None])
    dt = np.where(valid, np.maximum(end - start, 0.0), 0.0)
    f = acc[idx_c] - bref[:, None, :3]
    w = gyr[idx_c] - bref[:, None, 3:]
    Q = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    P = np.zeros((n, 3, 3))
    U = np.zeros((n, 3))
    G = np.zeros((n, 3, 3))
    rows_at = [(0, np.zeros(n), Q.copy(), P.copy(), U.copy(), G.copy(), np.where(cnt[:, None] > 0, w[:, 0], 0.0))]
    # the per-sample rotations and skew matrices at once: inside the loop each numpy call is overhead-bound
    # (64 intervals: 95 -> ~20 us per sample step; the 3-operand einsum alone was 38 us)
    A_all = _rodrigues(-w * dt[..., None])
    F_all = _skew_nd(f)
    for jj in range(L):
        d = dt[:, jj]
        Q = Q @ A_all[:, jj]
        P = P + Q * d[:, None, None]
        U = U + np.einsum("nij,nj->ni", Q, f[:, jj]) * d[:, None]
        K = np.swapaxes(Q, -1, -2) @ P  # Q^T P
        G = G + (Q @ F_all[:, jj] @ K) * d[:, None, None]
        if (jj + 1) % stride == 0:
            tau = t1 - start[:, jj]
            rows_at.append((jj + 1, tau, Q.copy(), P.copy(), U.copy(), G.copy(), w[:, jj]))
    # (n, rows, ...) arrays; a row exists when its sample lies inside the interval (tau < interval)
    pos = np.array([r[0] for r in rows_at])
    taus = np.stack([r[1] for r in rows_at], 1)
    keep = (pos[None, :] == 0) | ((pos[None, :] <= cnt[:, None]) & (taus < (t1 - t0)[:, None] - 1e-9))
    arr = [taus] + [np.stack([r[c] for r in rows_at], 1) for c in range(2, 7)]
    out = []
    for e in range(n):
        sel = keep[e]
        out.append(NhcRateSamples(*(a[e, sel] for a in arr), bref[e].copy()))
    return out


def _imu_interval(t_imu: np.ndarray) -> float:
    """The IMU log's sample interval as :func:`nhc_rate_samples` takes it: the median difference [s] (1 when a
    single sample)."""
    return float(np.median(np.diff(t_imu))) if t_imu.size > 1 else 1.0


def _rate_eval(R, v, db, tau, Q, P, U, G, omega, gravity_mps2, SM, lever):
    """Batched core of :func:`nhc_rate_error_and_jacobians`: leading dims (n,) for the epoch, (n, m) per row."""
    g = np.array([0.0, 0.0, -gravity_mps2])
    wv = v[:, None, :] - g * tau[..., None]                                 # v_k - g tau (nav), (n, m, 3)
    Rt_w = wv @ R                                                           # R^T w
    Qs = np.swapaxes(Q, -1, -2)
    K = Qs @ P                                                              # Q^T P
    dba = db[:, None, :3, None]
    dbg = db[:, None, 3:, None]
    phi = -(K @ dbg)[..., 0]
    E, Jr = _rodrigues_and_jr(phi)
    Qt = E @ Qs                                                             # (Q Exp(K d))^T = Exp(-K d) Q^T
    z = Rt_w - U + (P @ dba)[..., 0] + (G @ dbg)[..., 0]
    y = (Qt @ z[..., None])[..., 0]
    qz = (Qs @ z[..., None])[..., 0]                                        # Q^T z
    # d/d(db_g) of Exp(-K db_g) Q^T z = Exp(-K db) [Q^T z]x Jr(-K db) K (right Jacobian of SO(3))
    dEy = E @ _skew_nd(qz) @ Jr @ K
    # np.cross(omega - b_g, lever) written out: numpy's own products and differences, in its order
    u = omega - db[:, None, 3:]
    lv = np.asarray(lever, float)
    cp = np.empty(u.shape if lv.shape == (3,) else np.broadcast_shapes(u.shape, lv.shape))
    cp[..., 0] = u[..., 1] * lv[..., 2] - u[..., 2] * lv[..., 1]
    cp[..., 1] = u[..., 2] * lv[..., 0] - u[..., 0] * lv[..., 2]
    cp[..., 2] = u[..., 0] * lv[..., 1] - u[..., 1] * lv[..., 0]
    y_pt = y + cp
    err = y_pt @ SM.T
    SMQt = SM @ Qt
    H_rot = SMQt @ _skew_nd(Rt_w)
    H_vel = SMQt @ np.swapaxes(R, -1, -2)[:, None]                          # SM Qt R^T
    H_ba = SMQt @ P
    H_bg = SM @ dEy + SMQt @ G + _sm_skew(SM, lv)
    return err, H_rot, H_vel, np.concatenate([H_ba, H_bg], axis=-1), y


_SM_SKEW: dict = {}


def _sm_skew(SM: np.ndarray, lever: np.ndarray) -> np.ndarray:
    """``SM @ _skew_nd(lever)`` (constant of a campaign), computed once per (SM, lever) (read-only)."""
    key = (SM.shape, SM.strides, SM.tobytes(), lever.shape, lever.tobytes())
    got = _SM_SKEW.get(key)
    if got is None:
        got = SM @ _skew_nd(lever)
        got.flags.writeable = False
        if len(_SM_SKEW) > 64:
            _SM_SKEW.clear()
        _SM_SKEW[key] = got
    return got


def nhc_rate_error_and_jacobians(nav_R_body, vel_nav_mps, bias, samples: NhcRateSamples, gravity_mps2: float,
                                 vehicle_R_body=None, lever_arm_body_m=None):
    """Unwhitened NHC errors of all sample rows of one epoch and their Jacobians.

    ``error_i = S vehicle_R_body (y_i + (w_i - b_g) x l)`` with ``y_i`` the body velocity of row i
    (:class:`NhcRateSamples`), evaluated with the first-order bias model ``Q(b) = Q Exp(K db_g)``,
    ``U(b) = U - P db_a - G db_g``. Pose3 tangent ``[dtheta, dt]`` with ``R' = R Exp(dtheta)``.

    Args:
        nav_R_body: (3, 3) epoch attitude; vel_nav_mps: (3,) epoch velocity (nav ENU, gravity along -z).
        bias: (6,) current bias (accelerometer, gyro).
        samples: :class:`NhcRateSamples` of the epoch.
        gravity_mps2: gravity magnitude [m/s^2].
        vehicle_R_body: boresight (3, 3), default identity.
        lever_arm_body_m: IMU -> NHC point in body [m].

    Returns:
        (error (m, 2) [m/s], H_rot (m, 2, 3), H_vel (m, 2, 3), H_bias (m, 2, 6), body velocity y (m, 3)).
    """
    s = samples
    M = np.eye(3) if vehicle_R_body is None else np.asarray(vehicle_R_body, float)
    lever = np.zeros(3) if lever_arm_body_m is None else np.asarray(lever_arm_body_m, float)
    db = (np.asarray(bias, float) - s.bias_ref)[None]
    out = _rate_eval(np.asarray(nav_R_body, float)[None], np.asarray(vel_nav_mps, float)[None], db, s.tau_s[None],
                     s.Q[None], s.P[None], s.U[None], s.G[None], s.omega_radps[None], gravity_mps2, M[1:3], lever)
    return tuple(o[0] for o in out)


def nhc_rate_set_sigmas(samples: NhcRateSamples, nav_R_body, vel_nav_mps, speed_factors=(0.04, 0.08),
                        floor_mps=(0.05, 0.05), gravity_mps2: float = 9.80665) -> None:
    """Fix the rows' sigmas from the speed at each sample time predicted from the epoch's guess (in place)."""
    s = samples
    g = np.array([0.0, 0.0, -gravity_mps2])
    R = np.asarray(nav_R_body, float)
    v_i = np.asarray(vel_nav_mps, float)[None] - g * s.tau_s[:, None] - s.U @ R.T
    # np.linalg.norm(v_i, axis=1) is numpy's sqrt(add.reduce(v_i * v_i, axis=1))
    s.sigmas = nhc_sigmas(np.sqrt(np.add.reduce(v_i * v_i, axis=1)), speed_factors, floor_mps)


def _compress(A: np.ndarray, b: np.ndarray):
    """(n, r, c) whitened rows and (n, r) right-hand sides -> the same least-squares information in at most c
    rows (QR of [A | b]; the dropped last row only holds the constant residual)."""
    aug = np.concatenate([A, b[..., None]], axis=-1)
    r = np.linalg.qr(aug, mode="r")
    k = min(r.shape[-2], A.shape[-1])
    return r[..., :k, :-1], r[..., :k, -1]


def _rate_whitened(R, v, db, stk, gravity_mps2, SM, lever):
    err, Hr, Hv, Hb, _ = _rate_eval(R, v, db, stk["tau"], stk["Q"], stk["P"], stk["U"], stk["G"], stk["omega"],
                                    gravity_mps2, SM, lever)
    w = stk["w"]                                                            # (n, m, 2), 0 on padding rows
    A = np.concatenate([Hr, Hv, Hb], axis=-1) * w[..., None]
    n, m = w.shape[:2]
    return _compress(A.reshape(n, 2 * m, 12), (-err * w).reshape(n, 2 * m))


def _stack_samples(samples: Sequence[NhcRateSamples]) -> dict:
    n = len(samples)
    m = max(len(s) for s in samples)
    out = {"tau": np.zeros((n, m)), "Q": np.broadcast_to(np.eye(3), (n, m, 3, 3)).copy(),
           "P": np.zeros((n, m, 3, 3)), "U": np.zeros((n, m, 3)), "G": np.zeros((n, m, 3, 3)),
           "omega": np.zeros((n, m, 3)), "w": np.zeros((n, m, 2)), "bref": np.zeros((n, 6))}
    for i, s in enumerate(samples):
        k = len(s)
        out["tau"][i, :k] = s.tau_s
        out["Q"][i, :k] = s.Q
        out["P"][i, :k] = s.P
        out["U"][i, :k] = s.U
        out["G"][i, :k] = s.G
        out["omega"][i, :k] = s.omega_radps
        out["w"][i, :k] = 1.0 / s.sigmas
        out["bref"][i] = s.bias_ref
    return out


def _stack_one(s: NhcRateSamples) -> dict:
    """``_stack_samples([s])`` without the copies: the arrays of ``s`` viewed with a leading axis of one (the
    same values in the same C-ordered float64 layout). Anything else (a shape the padding would broadcast, other
    dtypes or layouts) goes through :func:`_stack_samples`."""
    m = len(s)
    arrs = (s.tau_s, s.Q, s.P, s.U, s.G, s.omega_radps, s.sigmas, s.bias_ref)
    shapes = ((m,), (m, 3, 3), (m, 3, 3), (m, 3), (m, 3, 3), (m, 3), (m, 2), (6,))
    for a, shp in zip(arrs, shapes):
        if type(a) is not np.ndarray or a.dtype != np.float64 or a.shape != shp or not a.flags.c_contiguous:
            return _stack_samples([s])
    return {"tau": s.tau_s[None], "Q": s.Q[None], "P": s.P[None], "U": s.U[None], "G": s.G[None],
            "omega": s.omega_radps[None], "w": (1.0 / s.sigmas)[None], "bref": s.bias_ref[None]}


_UNIT_K: dict[int, gtsam.noiseModel.Unit] = {}


def _rate_blocks(R12: np.ndarray):
    """(..., k, 12) folded rows -> the X (rotation + zero translation), V and B blocks."""
    Ax = np.concatenate([R12[..., :3], np.zeros(R12.shape[:-1] + (3,))], axis=-1)   # no position dependence
    return Ax, np.ascontiguousarray(R12[..., 3:6]), np.ascontiguousarray(R12[..., 6:12])


def _rate_container(x_key, v_key, b_key, Ax, Av, Ab, d, values: gtsam.Values) -> gtsam.LinearContainerFactor:
    k = Ax.shape[0]
    model = _UNIT_K.get(k)
    if model is None:
        model = _UNIT_K[k] = gtsam.noiseModel.Unit.Create(k)
    return gtsam.LinearContainerFactor(gtsam.JacobianFactor(x_key, Ax, v_key, Av, b_key, Ab, d, model), values)


def nhc_rate_linear_factor(x_key: int, v_key: int, b_key: int, values: gtsam.Values, samples: NhcRateSamples,
                           gravity_mps2: float, vehicle_R_body=None, lever_arm_body_m=None
                           ) -> gtsam.LinearContainerFactor:
    """All NHC rows of one epoch linearised at ``values`` and folded (QR) into one native container.

    ``samples.sigmas`` must be set (:func:`nhc_rate_set_sigmas`). Exact at its linearisation point; keep it
    close to the estimate with :func:`relinearize_nhc`.
    """
    pose = values.atPose3(x_key)
    vel = values.atVector(v_key)
    bias = values.atConstantBias(b_key)
    M = np.eye(3) if vehicle_R_body is None else np.asarray(vehicle_R_body, float)
    lever = np.zeros(3) if lever_arm_body_m is None else np.asarray(lever_arm_body_m, float)
    stk = _stack_one(samples)
    db = np.concatenate([bias.accelerometer(), bias.gyroscope()])[None] - stk["bref"]
    R12, d = _rate_whitened(pose.rotation().matrix()[None], np.asarray(vel, float)[None], db, stk, gravity_mps2,
                            M[1:3], lever)
    Ax, Av, Ab = _rate_blocks(R12[0])
    return _rate_container(x_key, v_key, b_key, Ax, Av, Ab, d[0], values)


def nhc_rate_factor(x_key: int, v_key: int, b_key: int, samples: NhcRateSamples, gravity_mps2: float,
                    vehicle_R_body=None, lever_arm_body_m=None) -> gtsam.CustomFactor:
    """The IMU-rate NHC of one epoch as a Python ``CustomFactor`` (reference for the container form)."""
    s = samples
    M = None if vehicle_R_body is None else np.asarray(vehicle_R_body, float).copy()
    lever = None if lever_arm_body_m is None else np.asarray(lever_arm_body_m, float).copy()
    model = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(s.sigmas, float).reshape(-1))

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H):
        pose = values.atPose3(x_key)
        b = values.atConstantBias(b_key)
        e, Hr, Hv, Hb, _ = nhc_rate_error_and_jacobians(pose.rotation().matrix(), values.atVector(v_key),
                                                        np.concatenate([b.accelerometer(), b.gyroscope()]), s,
                                                        gravity_mps2, M, lever)
        if H is not None:
            m = e.shape[0]
            H[0] = np.hstack([Hr.reshape(2 * m, 3), np.zeros((2 * m, 3))])
            H[1] = Hv.reshape(2 * m, 3)
            H[2] = Hb.reshape(2 * m, 6)
        return e.reshape(-1)

    return gtsam.CustomFactor(model, [x_key, v_key, b_key], error_func)


@dataclass
class NhcSolveInfo:
    """What :func:`optimize_with_nhc` did: outer rounds, LM iterations per round, final max state change."""

    rounds: int = 0
    lm_iterations: list[int] = field(default_factory=list)
    max_change_m: list[float] = field(default_factory=list)
    converged: bool = False


def optimize_with_nhc(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, slots: NhcSlots,
                      lm_params: gtsam.LevenbergMarquardtParams | None = None, max_rounds: int = 10,
                      tol: float = 1.0e-4, ordering: gtsam.Ordering | None = None,
                      remember_damping: bool = True, qr_step: bool = True) -> tuple[gtsam.Values, NhcSolveInfo]:
    """Outer loop: solve, re-linearise the NHC containers at the solution, until the states settle.

    Round 1 is a full Levenberg-Marquardt solve; later rounds start at a converged point of a nearly identical
    problem, so each is one Gauss-Newton step (one linearisation and one elimination), with a fall-back to LM
    if that step does not lower the error (with ``remember_damping``, when round 1's LM ended above its initial
    damping, the undamped step is skipped and the fall-back LM resumes at that damping). The rounds contract by about 100x each (measured: 2.3 m, 2.2 mm,
    0.02 mm, 0.3 um on a simulated drive).

    Args:
        graph: the graph holding the containers of ``slots``.
        initial: initial values.
        slots: the NHC containers (re-linearised at ``initial`` first).
        lm_params: Levenberg-Marquardt parameters of round 1 and of fall-backs (default GTSAM's).
        max_rounds: upper bound on rounds (a converged run stops earlier; with weak code, e.g. reflection
            suspects de-weighted, the rounds contract by only ~2x each: the bundled demo needs 7).
        tol: stop when no pose/velocity tangent component changed by more than this in a round
            (metres, metres/second and radians alike).
        ordering: elimination ordering of every solve (LM and Gauss-Newton; e.g.
            :func:`fgo_nav.estimators.ordering.guarded_metis_ordering`); default: that of ``lm_params`` for LM
            and COLAMD for the Gauss-Newton steps.
        remember_damping: when the previous LM solve ended with a damping (lambda) above ``lm_params``' initial
            one, i.e. the system had to be damped to factorise, a later round skips the undamped Gauss-Newton step
            and its LM starts at that damping (LM resumed rather than restarted) instead of failing through the
            smaller lambdas again. Otherwise nothing changes.
        qr_step: with ``remember_damping``, take that skipped undamped step with QR instead (no Cholesky pivot
            check, the cause of the damping); the resumed LM runs only when that step does not lower the error. Without it the
            later rounds were single LM iterations at lambda ~0.1, damped steps that contracted by only ~2x a
            round (the bundled demo: 7 rounds, 0.45 m, 1.2 mm, 0.67, 0.37, 0.20, 0.11, 0.057 mm); the QR
            Gauss-Newton step contracts quadratically (demo: 3 rounds, to a lower error).

    Returns:
        (solution, info); ``info.lm_iterations`` holds LM iterations (round 1, fall-backs) or 1 per GN step.
    """
    params = lm_params or gtsam.LevenbergMarquardtParams()
    gn_params = gtsam.GaussNewtonParams()
    gn_qr_params = gtsam.GaussNewtonParams()
    gn_qr_params.setLinearSolverType("MULTIFRONTAL_QR")
    if ordering is not None:
        params.setOrdering(ordering)
        gn_params.setOrdering(ordering)
        gn_qr_params.setOrdering(ordering)
    info = NhcSolveInfo()
    keys = list(slots.x_keys) + list(slots.v_keys)
    current = initial
    lam0 = float(params.getlambdaInitial())
    lam_resume = None       # the damping state the last LM solve ended with (``remember_damping``)
    for r in range(max_rounds):
        relinearize_nhc(slots, current)
        new = None
        # an LM that ended above its initial damping had its smaller lambdas rejected at (nearly) this point:
        # a Cholesky Gauss-Newton step is rejected too (at 1 h it cost a linearisation and a failed
        # elimination, ~0.7 s): the step is taken with QR (``qr_step``) or skipped for the LM fall-back
        damped = lam_resume is not None and lam_resume > lam0
        if r > 0 and (not damped or qr_step):
            try:
                # after a damped LM the undamped step is taken with QR: Cholesky would reject it (see above)
                gn = gtsam.GaussNewtonOptimizer(graph, current, gn_qr_params if damped else gn_params)
                # the optimiser evaluates the error before and after its step anyway (a full-graph error costs
                # ~0.1 s at 1 h)
                e_current = gn.error()
                gn.iterate()
                cand = gn.values()
                e_cand = gn.error()
            except RuntimeError:  # undamped step on a weakly determined graph: fall back to LM
                cand = None
            if cand is not None and e_cand <= e_current * (1.0 + 1e-9):
                new = cand
                info.lm_iterations.append(1)
            elif cand is not None and _values_change(current, cand, keys) < tol:
                # already converged: the step moves no state by ``tol`` and its error differs only by rounding
                # at the optimum; LM from here made 0 iterations after several failed eliminations (3 s at 1 h,
                # bench_graph.py) and returned ``current`` unchanged
                new = current
                info.lm_iterations.append(0)
        if new is None:
            if lam_resume is not None:
                params.setlambdaInitial(lam_resume)
            try:
                opt = gtsam.LevenbergMarquardtOptimizer(graph, current, params)
            finally:
                params.setlambdaInitial(lam0)
            new = opt.optimize()
            info.lm_iterations.append(int(opt.iterations()))
            if remember_damping:
                # a fall-back LM resumes with the damping LM ended at (what one more iteration would try first),
                # never below the configured start: GTSAM's Cholesky rejects this system at small damping
                # (clock variables in seconds next to metres and cycles, solvers docstring) and every rejected
                # lambda is a full elimination (at 1 h: round 2 failed at 1e-5 .. 1e-2 before 0.1 succeeded,
                # 4 of the 12 eliminations, ~1.5 s); with no raise in round 1 it starts at the configured lambda
                lam_resume = max(float(opt.lambda_()), lam0)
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
        if gtsam.Symbol(k).chr() in _POSE_CHARS:
            d = a.atPose3(k).localCoordinates(b.atPose3(k))
        else:
            try:
                d = b.atVector(k) - a.atVector(k)
            except RuntimeError:
                d = a.atPose3(k).localCoordinates(b.atPose3(k))
        worst = max(worst, float(np.abs(d).max()))
    return worst


_POSE_CHARS = (ord("x"), ord("X"))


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
                      omega_body_radps=None, nhc_samples: NhcRateSamples | None = None, bias_guess=None,
                      gravity_mps2: float = 9.80665, lin_values: gtsam.Values | None = None) -> EpochConstraints:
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
        nhc_samples: :class:`NhcRateSamples` of the interval ending at this epoch (:func:`nhc_rate_samples`):
            the NHC becomes the IMU-rate container on (X, V, B) (sigmas set here from the guess).
        bias_guess: ``imuBias.ConstantBias`` guess (linearisation point of the IMU-rate container).
        gravity_mps2: gravity magnitude of the nav frame [m/s^2] (IMU-rate NHC).
        lin_values: optional ``gtsam.Values`` holding exactly ``pose_guess``, ``vel_guess_nav_mps`` and
            ``bias_guess`` at ``x_key``, ``v_key``, ``b_key`` (e.g. ``predicted.extract(...)``): the IMU-rate
            container's linearisation point without re-inserting them (the wrapper's insert of a bias costs
            ~50 us in its overload resolution).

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
    if nhc and nhc_samples is not None:
        vel = np.asarray(vel_guess_nav_mps, float)
        sl, sv = nhc_sigmas(_norm3(vel), p.nhc_speed_factors, p.nhc_floor_mps)
        nhc_rate_set_sigmas(nhc_samples, pose_guess.rotation().matrix(), vel, p.nhc_speed_factors, p.nhc_floor_mps,
                            gravity_mps2)
        M = np.asarray(p.vehicle_R_body, float)
        lever = np.asarray(p.nhc_lever_arm_body_m, float)
        if exact_nhc:
            out.nhc = nhc_rate_factor(x_key, v_key, b_key, nhc_samples, gravity_mps2, M, lever)
        else:
            vals = lin_values
            if vals is None:
                vals = gtsam.Values()
                vals.insert(x_key, pose_guess)
                vals.insert(v_key, vel)
                vals.insert(b_key, bias_guess if bias_guess is not None else gtsam.imuBias.ConstantBias())
            out.nhc = nhc_rate_linear_factor(x_key, v_key, b_key, vals, nhc_samples, gravity_mps2, M, lever)
        out.nhc_spec = (x_key, v_key, float(sl), float(sv), None, b_key, nhc_samples)
    elif nhc:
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


class NhcRateCache:
    """:func:`factors.vehicle.nhc_rate_samples` of the coming epoch intervals, computed in chunks.

    That function is vectorised over intervals and loops over the IMU samples of an interval; called for one
    interval per epoch it cost about 10 ms (more than the rest of the filter). The EKF and the graph's constraint provider therefore ask it for
    the next ``chunk`` intervals at once (the epoch times are the schedule, the samples of interval k use only the
    IMU data inside it, so every output stays causal), at the bias estimate of the first epoch of the chunk. The
    rows are exactly linear in the accelerometer bias and carry first-order gyro-bias sensitivities, so a
    reference bias a little older than the current estimate changes them only in second order
    (|db_g|^2 tau^2 |v|: 2.5e-5 m/s for 1e-3 rad/s at 25 m/s, against NHC sigmas >= 0.05 m/s); the chunk is
    recomputed when the gyro-bias estimate has moved by more than ``gyro_tol_radps`` since.
    """

    def __init__(self, imu, rate_hz: float, chunk: int = 64, gyro_tol_radps: float = 1e-3):
        self.imu, self.rate_hz, self.chunk = imu, rate_hz, chunk
        self.tol = np.r_[np.full(3, np.inf), np.full(3, gyro_tol_radps)]
        self.n_computed = 0
        self.t_epochs: np.ndarray | None = None
        self.samples: dict = {}
        self.bias_ref = None
        self.dt_imu_s: float | None = None     # _imu_interval of the log, computed at the first call

    def get(self, t_prev: float, t: float, bias6: np.ndarray):
        hit = self.samples.get(t)
        if hit is not None and hit[0] == t_prev and np.all(np.abs(bias6 - self.bias_ref) <= self.tol):
            return hit[1]
        t1 = [t]
        if self.t_epochs is not None:
            k = int(np.searchsorted(self.t_epochs, t))
            if k < len(self.t_epochs) and self.t_epochs[k] == t:
                t1 = list(self.t_epochs[k:k + self.chunk])
        t0 = [t_prev] + t1[:-1]
        # the loop inside runs over the longest interval of the call: keep long ones (outages) out of a chunk
        d = np.diff(np.r_[t0[0], t1])
        long_ = np.flatnonzero(d > max(2.0 * d[0], 2.0))
        cut = int(long_[long_ > 0][0]) if np.any(long_ > 0) else len(t1)
        if d[0] > 2.0:
            cut = 1
        t0, t1 = t0[:cut], t1[:cut]
        if self.dt_imu_s is None:
            self.dt_imu_s = _imu_interval(np.asarray(self.imu.t_gps_s, float))
        out = nhc_rate_samples(self.imu, t0, t1, self.rate_hz, bias6, dt_imu_s=self.dt_imu_s)
        self.n_computed += 1
        self.samples = {b: (a, smp) for a, b, smp in zip(t0, t1, out)}
        self.bias_ref = np.array(bias6, float)
        return out[0]


class VehicleConstraintProvider:
    """Extra-factor provider for :mod:`fgo_nav.estimators.graph` (its ``providers`` hook).

    Called once per epoch as ``provider(i, t_gps_s, keys, predicted, builder)`` (``keys.x/.v/.b``, the
    prediction of this epoch's new keys in ``predicted``, the IMU in ``builder.imu``); returns ZUPT/ZARU
    when the immobility detector (IMU specific-force std over the window ending at the epoch + every
    predicted speed in the window below the threshold) declares a stop, and the NHC at every epoch.
    The NHC is a container linearised at the prediction (or the exact CustomFactor with ``exact_nhc``, for
    fixed-lag windows); for a batch solve, :meth:`nhc_slots` finds the containers in the batch graph and
    :func:`optimize_with_nhc` re-linearises them.

    The NHC rows run at ``params.nhc_rate_hz`` inside each epoch interval (one container on X, V, B per
    epoch). Stops: the creep tests of :class:`fgo_nav.immobility.StopEdgeTracker` trim both ends (the first
    epochs of a stop get their ZUPT/ZARU a few epochs late, returned with a later epoch's factors);
    the states of a stop stay one per epoch, each tied to the previous one by its IMU factor plus ZUPT/ZARU,
    or (``stop_tie``) by the zero-motion factors of :func:`stationary_tie` that replace the IMU factor, or
    (``share_stop_states``) the stop is one pose/velocity/bias state that every stop epoch reuses
    (:meth:`shares_stop_state`).

    Args:
        params: constraint sigmas and mounting.
        immobility: :class:`fgo_nav.immobility.ImmobilityParams` (None: defaults).
        nhc, zupt, zaru: switches.
        exact_nhc: Python CustomFactor instead of the container.
        gyro_noise_density: gyro white noise [rad/s/sqrt(Hz)] (floors the ZARU sigma).
        doppler_speed_mps: optional callable t_gps_s -> speed from Doppler [m/s] (NaN if none) for the
            paper's confirmation.
        stop_tie: between two stationary epochs, :func:`stationary_tie` replaces the IMU factor (the builder
            drops it through :meth:`replaces_motion`).
        share_stop_states: one pose/velocity/bias state per stop: the builder asks
            :meth:`shares_stop_state` before it assigns an epoch's keys and, when it says yes, gives the epoch
            the previous epoch's pose, velocity and bias keys (no new variables, no IMU factor); the epoch adds
            its clock states, its GNSS rows and the ZUPT/ZARU of its interval on the shared velocity/bias.
    """

    def __init__(self, params: VehicleConstraintParams | None = None, immobility=None, nhc: bool = True,
                 zupt: bool = True, zaru: bool = True, exact_nhc: bool = False, gyro_noise_density: float = 0.0,
                 doppler_speed_mps=None, stop_tie: bool = False, share_stop_states: bool = False):
        from fgo_nav.immobility import ImmobilityParams

        self.params = params or VehicleConstraintParams()
        self.immobility = immobility or ImmobilityParams()
        self.nhc, self.zupt, self.zaru, self.exact_nhc = nhc, zupt, zaru, exact_nhc
        self.gyro_noise_density = float(gyro_noise_density)
        self.doppler_speed_mps = doppler_speed_mps
        self.nhc_specs: list[tuple] = []
        self._gravity_seen = 9.80665
        self.stationary: dict[float, bool] = {}
        self._recent: list[tuple[float, float]] = []  # (t, predicted speed) of the last window
        self._t_prev: float | None = None
        self._edge = None   # fgo_nav.immobility.StopEdgeTracker, created with the first IMU seen
        self._info: dict[int, tuple] = {}   # recent epochs: keys, gyro mean, interval (late ZUPT/ZARU)
        self.stop_tie = bool(stop_tie)
        self.share_stop_states = bool(share_stop_states)
        self._pre: dict[int, tuple] = {}    # epoch -> detection made by shares_stop_state before its keys existed
        self.n_shared = 0
        self.n_late_dropped = 0     # late stop factors dropped: their keys older than the solver keeps
        self._prev_keys: tuple[int, int] | None = None
        self._tied: set[int] = set()
        # epoch times of the campaign when known (the pipeline sets them): IMU-rate NHC rows are then built for
        # many coming intervals at once (NhcRateCache; one interval per call cost ~11 ms an epoch)
        self.epoch_times_s: np.ndarray | None = None
        self._nhc_cache: NhcRateCache | None = None
        self._still_table: tuple | None = None   # _still_verdicts of the campaign's epochs

    def replaces_motion(self, i: int) -> bool:
        """True when epoch ``i`` was tied to the previous one (the builder then drops its IMU factor)."""
        return i in self._tied

    @staticmethod
    def _gravity(builder) -> float:
        ip = getattr(builder, "_imu_params", None)
        try:
            return _norm3(np.asarray(ip.n_gravity, float))
        except AttributeError:
            return 9.80665

    def _imu_still(self, imu, t: float) -> bool:
        from fgo_nav.immobility import window_end_times

        p = self.immobility
        tab = getattr(self, "_still_table", None)
        if tab is None or tab[0] is not imu or tab[1] is not self.epoch_times_s or tab[2] is not p:
            tab = self._still_table = self._still_verdicts(imu)
        got = tab[3].get(t)
        if got is not None:
            return got
        if len(imu.t_gps_s):
            # the log's first epoch has no window before it: the one after it (its ZUPT comes late, with the
            # arrival-end creep test's deferral)
            t = float(window_end_times(float(imu.t_gps_s[0]), t, p)[0])
        std, n = self._acc_std(imu, t)
        dt = self._imu_dt
        sigma0 = p.sigma_acc0_mps2 if p.sigma_acc0_mps2 is not None else p.default_sigma_acc0_mps2
        enough = n[0] >= max(2, p.min_samples_fraction * p.window_s / dt)
        return bool(enough and np.all(std[0] < p.acc_std_factor * sigma0))

    def _still_verdicts(self, imu) -> tuple:
        """:meth:`_imu_still` of every epoch of ``epoch_times_s`` at once: ``(imu, epoch times, params, {t: flag})``.

        The same element-wise arithmetic as one epoch at a time (window ends, cumulative-sum std, thresholds), so
        the same flags; per epoch the window statistics cost ~130 us in numpy call overhead.
        """
        from fgo_nav.immobility import window_end_times

        p = self.immobility
        te = self.epoch_times_s
        flags: dict = {}
        if te is not None and len(imu.t_gps_s) and len(te):
            t_ep = np.asarray(te, float)
            ends = window_end_times(float(imu.t_gps_s[0]), t_ep, p)
            self._acc_std(imu, float(ends[0]))          # the per-log cumulative sums and the sample interval
            std, n = self._std_cache(ends)
            sigma0 = p.sigma_acc0_mps2 if p.sigma_acc0_mps2 is not None else p.default_sigma_acc0_mps2
            enough = n >= max(2, p.min_samples_fraction * p.window_s / self._imu_dt)
            still = enough & np.all(std < p.acc_std_factor * sigma0, axis=1)
            flags = dict(zip(t_ep.tolist(), still.tolist()))
        return imu, te, p, flags

    def _acc_std(self, imu, t: float):
        """``immobility.window_acc_std`` at one epoch, from cumulative sums computed once per IMU log.

        Calling ``window_acc_std`` per epoch re-centred and re-summed the whole log every epoch, quadratic in the
        campaign length (20 ms an epoch after 1 h).
        """
        from fgo_nav.immobility import WindowAccStd

        p = self.immobility
        w = getattr(self, "_std_cache", None)
        if w is None or w.imu is not imu:
            w = self._std_cache = WindowAccStd(imu, p.window_s, p.acc_std_mode)
            self._imu_dt = float(np.median(np.diff(w.t[:1000]))) if len(w.t) > 1 else np.inf
        return w(float(t))

    def _detect(self, i: int, t: float, speed: float, imu) -> tuple[bool, list[int]]:
        """Immobility verdict of epoch ``i`` (window tests, Doppler confirmation, creep tests at the ends)."""
        p = self.immobility
        self._recent = [(tt, s) for tt, s in self._recent if tt > t - p.window_s] + [(t, speed)]
        still = self._imu_still(imu, t) and all(s < p.speed_threshold_mps for _, s in self._recent)
        if still and p.use_doppler and self.doppler_speed_mps is not None:
            d = float(self.doppler_speed_mps(t))
            still = not (np.isfinite(d) and d >= p.doppler_speed_threshold_mps)
        late: list[int] = []
        if self.immobility.edge_trim:
            # creep at both ends of a stop (the first epochs of a stop are confirmed a few epochs late)
            if self._edge is None:
                from fgo_nav.immobility import EdgeTester, StopEdgeTracker

                self._edge = StopEdgeTracker(EdgeTester(imu, self.immobility))
            still, late = self._edge.update(int(i), t, still)
        return still, late

    def shares_stop_state(self, i: int, t_gps_s: float, builder, prev_state) -> bool:
        """Asked by the graph builder before it assigns the keys of epoch ``i``: True when the epoch and the
        previous one are both stationary, so that the epoch reuses the previous pose/velocity/bias keys.

        The detection is made here with the previous epoch's speed estimate (no prediction exists yet) and
        reused by :meth:`__call__`; without ``share_stop_states`` it is always False and detects nothing.
        """
        imu = getattr(builder, "imu", None)
        if not self.share_stop_states or imu is None or prev_state is None or prev_state.pose is None:
            return False
        t = float(t_gps_s)
        still, late = self._detect(int(i), t, float(np.linalg.norm(prev_state.vel)), imu)
        prev_still = bool(self._t_prev is not None and (self.stationary.get(self._t_prev, False) or (
            self._edge is not None and any(self._edge.t.get(d) == self._t_prev for d in late))))
        share = bool(still and prev_still and self._prev_keys is not None)
        self._pre[int(i)] = (still, late, share)
        return share

    def __call__(self, i, t_gps_s, keys, predicted, builder) -> list:
        imu = getattr(builder, "imu", None)
        if imu is None or getattr(keys, "b", None) is None or not getattr(keys, "pose", True):
            return []
        t = float(t_gps_s)
        max_age = float(getattr(builder, "window_age_s", np.inf))
        pre = self._pre.pop(int(i), None)
        shared = bool(pre is not None and pre[2])
        if shared:
            pose, vel = None, np.zeros(3)
        else:
            pose = predicted.atPose3(keys.x)
            vel = predicted.atVector(keys.v)
        if pre is not None:
            still, late = pre[0], pre[1]
        else:
            still, late = self._detect(int(i), t, _norm3(vel), imu)
        prev_still = bool(self._t_prev is not None and self.stationary.get(self._t_prev, False))
        self.stationary[t] = still
        t_prev = self._t_prev
        gyro_mean, interval = None, None
        if self._t_prev is not None:
            ts = np.asarray(imu.t_gps_s)
            i0, i1 = ts.searchsorted(self._t_prev, side="left"), ts.searchsorted(t, side="left")
            if i1 > i0:
                gyro_mean = np.asarray(imu.gyro_radps)[i0:i1].mean(axis=0)
                interval = t - self._t_prev
        self._t_prev = t
        omega = None
        if gyro_mean is not None and predicted.exists(keys.b):
            omega = gyro_mean - predicted.atConstantBias(keys.b).gyroscope()
        if shared:
            # one state for the whole stop: this interval's ZUPT and ZARU on the shared keys (the same information
            # as one ZUPT/ZARU per epoch on per-epoch states tied by IMU factors; without the repeated ZUPT the
            # velocity leaving a long stop was known to 0.1 m/s only); the NHC is void at rest
            self.n_shared += 1
            self.stationary[t] = True
            out = []
            for d in late:
                out += self._late_factors(d, t, max_age)
            out += epoch_constraints(keys.x, keys.v, keys.b, None, None, True, gyro_mean_radps=gyro_mean,
                                     interval_s=interval, gyro_noise_density=self.gyro_noise_density,
                                     params=self.params, nhc=False, zupt=self.zupt,
                                     zaru=self.zaru and gyro_mean is not None).factors
            self._info[int(i)] = (keys.x, keys.v, keys.b, gyro_mean, interval)
            self._prev_keys = (keys.x, keys.b)
            return out
        samples, bias = None, None
        if predicted.exists(keys.b):
            bias = predicted.atConstantBias(keys.b)
        if self.nhc and self.params.nhc_rate_hz and t_prev is not None:
            bref = None if bias is None else bias.vector()      # (accelerometer, gyro)
            if self._nhc_cache is None or self._nhc_cache.imu is not imu:
                self._nhc_cache = NhcRateCache(imu, self.params.nhc_rate_hz)
                if self.epoch_times_s is not None:
                    self._nhc_cache.t_epochs = np.asarray(self.epoch_times_s, float)
            samples = self._nhc_cache.get(t_prev, t, np.zeros(6) if bref is None else bref)
        con = epoch_constraints(keys.x, keys.v, keys.b, pose, vel, still, gyro_mean_radps=gyro_mean,
                                interval_s=interval, gyro_noise_density=self.gyro_noise_density,
                                params=self.params, nhc=self.nhc, zupt=self.zupt,
                                zaru=self.zaru and gyro_mean is not None, exact_nhc=self.exact_nhc,
                                omega_body_radps=omega, nhc_samples=samples, bias_guess=bias,
                                gravity_mps2=self._gravity(builder), stop_tie=self.stop_tie,
                                prev_keys=self._prev_keys, prev_stationary=prev_still,
                                lin_values=predicted.extract([keys.x, keys.v, keys.b]) if bias is not None and
                                predicted.exists(keys.x) and predicted.exists(keys.v) else None)
        self._prev_keys = (keys.x, keys.b)
        if con.tied:
            self._tied.add(i)
        self._gravity_seen = self._gravity(builder)
        out = list(con.factors)
        self._info[int(i)] = (keys.x, keys.v, keys.b, gyro_mean, interval)
        for old in [j for j in self._info if j < int(i) - 30]:
            del self._info[old]
        for d in late:   # stop epochs confirmed now: their ZUPT/ZARU on the (existing) keys of epoch d
            out += self._late_factors(d, t, max_age)
        if con.nhc is not None:
            out.append(con.nhc)
            self.nhc_specs.append(con.nhc_spec)
        return out

    def _late_factors(self, d: int, t_now: float | None = None, max_age_s: float = np.inf) -> list:
        """ZUPT/ZARU of stop epoch ``d`` confirmed late (creep test at the arrival end), on its existing keys.

        The epoch is flagged stationary either way; its factors are dropped when it is older than
        ``max_age_s`` at ``t_now`` (the builder's ``window_age_s``: a fixed-lag window shorter than the
        confirmation delay has already marginalised its keys, and a factor on them fails the update).
        """
        if d not in self._info:
            return []
        xk, vk, bk, gm, iv = self._info[d]
        self.stationary[self._edge.t[d]] = True
        if t_now is not None and t_now - float(self._edge.t[d]) > max_age_s:
            self.n_late_dropped += 1
            return []
        return epoch_constraints(xk, vk, bk, None, None, True, gyro_mean_radps=gm, interval_s=iv,
                                 gyro_noise_density=self.gyro_noise_density, params=self.params, nhc=False,
                                 zupt=self.zupt, zaru=self.zaru and gm is not None).factors

    def nhc_slots(self, graph: gtsam.NonlinearFactorGraph, candidates=None) -> NhcSlots:
        """The NHC containers of ``graph`` (a batch graph holding this provider's factors) as :class:`NhcSlots`.

        Args:
            graph: the batch graph.
            candidates: increasing factor indices that can hold a container (e.g. the non-GNSS factors of each
                epoch); default every factor. Each index costs a wrapper call (199k factors at 1 h: ~0.4 s).
        """
        slots = NhcSlots(graph, np.asarray(self.params.vehicle_R_body, float).T, self.params.nhc_lever_arm_body_m,
                         self._gravity_seen)
        spec = {((s[0], s[1]) if len(s) < 7 else (s[0], s[1], s[5])): s for s in self.nhc_specs}
        for idx in (range(graph.size()) if candidates is None else candidates):
            f = graph.at(idx)
            if isinstance(f, gtsam.LinearContainerFactor):
                ks = tuple(f.keys())
                if ks in spec:
                    slots.register(idx, *spec[ks])
        return slots
