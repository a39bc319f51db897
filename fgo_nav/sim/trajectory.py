"""Seeded land-vehicle trajectories and the exact IMU signals along them.

The motion is built from smooth "raised-cosine" pulses (longitudinal acceleration, yaw rate), whose integrals
are analytic, so speed, distance, heading, yaw rate and yaw acceleration are exact at every IMU sample and the
trajectory is C2 (acceleration and its derivative continuous). Pitch follows a gentle road grade that is a
function of the distance travelled (so the vehicle does not rotate while stopped); roll is a small outward
lean proportional to the lateral acceleration; the body velocity is ``[v, slip, 0]`` (FRD) with the side slip
``slip_gain_s * v * yaw_rate`` (default 0: the non-holonomic constraints hold exactly).

Frames (see :mod:`fgo_nav.frames`): the nav frame is a fixed, flat ENU frame at the campaign origin (the
route start); gravity is ``g_nav = (0, 0, -g)`` with ``g`` the normal gravity at the origin. The true IMU
signals are

* specific force ``f_b = nav_R_body^T (a_nav - g_nav + 2 w_ie^n x v_nav)`` where the Coriolis term is only
  present with ``earth_rotation=True`` (the ENU frame is Earth-fixed, so a strapdown IMU senses it),
* angular rate ``w_ib^b = w_nb^b + nav_R_body^T w_ie^n`` (again the Earth-rate term only with
  ``earth_rotation=True``), ``w_ie^n = OMEGA_E (0, cos lat, sin lat)`` at the origin.

The transport rate and the curvature of the Earth are neglected (flat-Earth ENU, fine over a few km); an
estimator that integrates this IMU in the fixed ENU frame at the origin, with the same ``g`` and (when
``earth_rotation``) GTSAM's ``omegaCoriolis = w_ie^n``, is exactly consistent with the truth.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..frames import ENU_R_NED
from ..gnss.constants import OMEGA_E_RADPS
from ..gnss.geodesy import ecef_to_enu_rotation, ecef_to_geodetic

log = logging.getLogger(__name__)


class _Pulses:
    """Non-overlapping raised-cosine pulses ``A (1 - cos(2 pi (t - t0) / T)) / 2`` on ``[t0, t0 + T]``.

    Provides the value, its derivative and the first and second integrals from ``-inf`` (analytic).
    """

    def __init__(self, t0, dur, amp):
        order = np.argsort(t0)
        self.t0 = np.asarray(t0, float)[order]
        self.T = np.asarray(dur, float)[order]
        self.A = np.asarray(amp, float)[order]
        if len(self.t0) > 1 and np.any(self.t0[1:] < self.t0[:-1] + self.T[:-1] - 1e-9):
            raise ValueError("pulses overlap")
        area = self.A * self.T / 2.0
        # completed-pulse sums for I1 and the linear form of I2 (= c1 * t - c0)
        self.cum_area = np.concatenate([[0.0], np.cumsum(area)])
        self.cum_c0 = np.concatenate([[0.0], np.cumsum(area * (self.t0 + self.T) - self.A * self.T ** 2 / 4.0)])

    def evaluate(self, t):
        """Return (value, derivative, first integral, second integral) at times ``t``."""
        t = np.asarray(t, float)
        if len(self.t0) == 0:
            z = np.zeros_like(t)
            return z, z.copy(), z.copy(), z.copy()
        idx = np.searchsorted(self.t0, t, side="right") - 1
        valid = idx >= 0
        k = np.clip(idx, 0, None)
        tau = t - self.t0[k]
        T = self.T[k]
        A = np.where(valid, self.A[k], 0.0)
        inside = valid & (tau < T)
        ph = 2.0 * np.pi * np.clip(tau, 0.0, T) / T
        val = np.where(inside, A * (1.0 - np.cos(ph)) / 2.0, 0.0)
        der = np.where(inside, A * np.pi / T * np.sin(ph), 0.0)
        # integrals: previous pulses (0..k-1) complete; pulse k partial or complete
        prev_area = self.cum_area[k]
        prev_c0 = self.cum_c0[k]
        tc = np.clip(tau, 0.0, T)
        g1 = A / 2.0 * (tc - T / (2 * np.pi) * np.sin(2 * np.pi * tc / T))
        g2 = A / 2.0 * (tc ** 2 / 2.0 + T ** 2 / (4 * np.pi ** 2) * (np.cos(2 * np.pi * tc / T) - 1.0))
        after = np.clip(tau - T, 0.0, None)
        g2 = g2 + np.where(valid & ~inside, A * T / 2.0 * after, 0.0)
        i1 = np.where(valid, prev_area + g1, 0.0)
        i2 = np.where(valid, prev_area * t - prev_c0 + g2, 0.0)
        return val, der, i1, i2


@dataclass(frozen=True)
class TrajectoryParams:
    """Road-network driving parameters (all seeded by the campaign seed).

    Attributes:
        max_speed_mps: cruise speeds are drawn in [0.5, 1] x this [m/s].
        turn_speed_mps: (min, max) speed through 90 deg turns [m/s].
        max_lat_accel_mps2: (min, max) peak lateral acceleration of turns [m/s^2].
        max_long_accel_mps2: (min, max) peak longitudinal acceleration [m/s^2].
        straight_s: (min, max) duration of straight cruise segments [s].
        stop_s: (min, max) duration of stops [s].
        p_stop, p_turn, p_curve: probabilities, after a straight, of a stop, a 90 deg turn, a gentle curve.
        initial_stop_s: stationary time at the start [s] (for static alignment).
        grade_rad: amplitude of the road grade (pitch) [rad].
        roll_gain_rad_per_mps2: outward lean per lateral acceleration [rad/(m/s^2)].
        slip_gain_s: side slip velocity = slip_gain_s * v * yaw_rate [s] (0: NHC exact).
        max_radius_m: turns steer back towards the start beyond this distance [m].
        static: the vehicle never moves.
    """

    max_speed_mps: float = 15.0
    turn_speed_mps: tuple[float, float] = (4.0, 8.0)
    max_lat_accel_mps2: tuple[float, float] = (1.5, 3.0)
    max_long_accel_mps2: tuple[float, float] = (0.8, 2.0)
    straight_s: tuple[float, float] = (8.0, 45.0)
    stop_s: tuple[float, float] = (10.0, 60.0)
    p_stop: float = 0.25
    p_turn: float = 0.4
    p_curve: float = 0.15
    initial_stop_s: float = 20.0
    grade_rad: float = 0.02
    roll_gain_rad_per_mps2: float = 0.008
    slip_gain_s: float = 0.0
    max_radius_m: float = 1500.0
    static: bool = False


@dataclass
class VehicleTrajectory:
    """Truth of the vehicle at the IMU rate (nav = flat ENU at ``origin_ecef_m``).

    Attributes:
        t_gps_s: (n,) sample times [s].
        pos_imu_enu_m, vel_imu_enu_mps, acc_imu_enu_mps2: IMU position, velocity, acceleration (n, 3).
        rpy_rad: (n, 3) roll, pitch, yaw (aviation, body FRD w.r.t. NED).
        nav_R_body: (n, 3, 3).
        omega_nb_body_radps: (n, 3) body rate w.r.t. the nav frame.
        speed_mps: (n,) forward speed; distance_m: (n,) travelled distance.
        specific_force_body_mps2, gyro_body_radps: (n, 3) true IMU signals.
        lever_arm_body_m: IMU -> antenna in the body frame.
        pos_ant_enu_m, vel_ant_enu_mps: antenna position and velocity (n, 3).
        stops: list of (t_start, t_end) of stationary intervals [s].
    """

    t_gps_s: np.ndarray
    origin_ecef_m: np.ndarray
    pos_imu_enu_m: np.ndarray
    vel_imu_enu_mps: np.ndarray
    acc_imu_enu_mps2: np.ndarray
    rpy_rad: np.ndarray
    nav_R_body: np.ndarray
    omega_nb_body_radps: np.ndarray
    speed_mps: np.ndarray
    distance_m: np.ndarray
    yaw_rate_radps: np.ndarray
    specific_force_body_mps2: np.ndarray
    gyro_body_radps: np.ndarray
    lever_arm_body_m: np.ndarray
    pos_ant_enu_m: np.ndarray
    vel_ant_enu_mps: np.ndarray
    gravity_mps2: float
    earth_rotation: bool
    stops: list = field(default_factory=list)

    def antenna_at(self, t_gps_s) -> tuple[np.ndarray, np.ndarray]:
        """Antenna ENU position and velocity at arbitrary times (cubic Hermite between samples)."""
        t = np.atleast_1d(np.asarray(t_gps_s, float))
        dt = self.t_gps_s[1] - self.t_gps_s[0]
        k = np.clip(np.searchsorted(self.t_gps_s, t, side="right") - 1, 0, len(self.t_gps_s) - 2)
        s = ((t - self.t_gps_s[k]) / dt)[:, None]
        p0, p1 = self.pos_ant_enu_m[k], self.pos_ant_enu_m[k + 1]
        v0, v1 = self.vel_ant_enu_mps[k] * dt, self.vel_ant_enu_mps[k + 1] * dt
        h00 = 2 * s ** 3 - 3 * s ** 2 + 1
        h10 = s ** 3 - 2 * s ** 2 + s
        h01 = -2 * s ** 3 + 3 * s ** 2
        h11 = s ** 3 - s ** 2
        pos = h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1
        dpos = ((6 * s ** 2 - 6 * s) * p0 + (3 * s ** 2 - 4 * s + 1) * v0 + (-6 * s ** 2 + 6 * s) * p1
                + (3 * s ** 2 - 2 * s) * v1) / dt
        return pos, dpos


def _plan(duration_s: float, p: TrajectoryParams, rng: np.random.Generator):
    """Draw the longitudinal-acceleration and yaw-rate pulses of a drive."""
    acc, yaw = [], []
    t = p.initial_stop_s
    v = 0.0
    stops = [(0.0, p.initial_stop_s)]
    heading = rng.uniform(0, 2 * np.pi)
    yaw0 = heading
    # crude dead-reckoned position, to steer turns back toward the start
    pos = np.zeros(2)

    def change_speed(v_to, t, v):
        a_pk = rng.uniform(*p.max_long_accel_mps2)
        dv = v_to - v
        if abs(dv) < 0.05:
            return t, v
        T = max(2.0 * abs(dv) / a_pk, 2.0)
        acc.append((t, T, 2.0 * dv / T))
        return t + T, v_to

    def advance(pos, hd, dist):
        return pos + dist * np.array([np.sin(hd), np.cos(hd)])

    while t < duration_s + 5.0:
        v_cruise = rng.uniform(0.5, 1.0) * p.max_speed_mps
        t1, v1 = change_speed(v_cruise, t, v)
        pos = advance(pos, heading, (v + v1) / 2 * (t1 - t))
        t, v = t1, v1
        dur = rng.uniform(*p.straight_s)
        pos = advance(pos, heading, v * dur)
        t += dur
        u = rng.uniform()
        if u < p.p_stop:
            t1, v1 = change_speed(0.0, t, v)
            pos = advance(pos, heading, v / 2 * (t1 - t))
            t = t1
            v = 0.0
            ds = rng.uniform(*p.stop_s)
            stops.append((t, t + ds))
            t += ds
        elif u < p.p_stop + p.p_turn + p.p_curve:
            is_turn = u < p.p_stop + p.p_turn
            if is_turn:
                vt = min(rng.uniform(*p.turn_speed_mps), v)
                t1, v1 = change_speed(vt, t, v)
                pos = advance(pos, heading, (v + v1) / 2 * (t1 - t))
                t, v = t1, v1
                dpsi = np.pi / 2
                a_lat = rng.uniform(*p.max_lat_accel_mps2)
            else:
                dpsi = rng.uniform(np.radians(10), np.radians(40))
                a_lat = min(rng.uniform(*p.max_lat_accel_mps2), 1.5)
            # turn toward the start when far away, else a random side
            to_start = -pos
            if np.hypot(*pos) > p.max_radius_m:
                cross = np.sin(heading) * to_start[1] - np.cos(heading) * to_start[0]
                sign = 1.0 if cross < 0 else -1.0  # yaw clockwise positive: right turn if start is to the right
            else:
                sign = rng.choice([-1.0, 1.0])
            r_pk = a_lat / max(v, 1.0)
            T = max(2.0 * dpsi / r_pk, 3.0)
            yaw.append((t, T, sign * 2.0 * dpsi / T))
            pos = advance(pos, heading + sign * dpsi / 2, v * T)
            heading += sign * dpsi
            t += T
    return acc, yaw, stops, yaw0


def generate_trajectory(t0_gps_s: float, duration_s: float, rate_hz: float, origin_ecef_m, params: TrajectoryParams,
                        rng: np.random.Generator, lever_arm_body_m=(0.5, 0.0, -1.2), earth_rotation: bool = True,
                        gravity_mps2: float | None = None, start_enu_m=(0.0, 0.0, 0.0)) -> VehicleTrajectory:
    """Simulate a drive (or a static session) and the true IMU signals, sampled at ``rate_hz``.

    Args:
        t0_gps_s: first sample time [s].
        duration_s: length [s] (samples ``t0 + k / rate_hz`` up to and including ``t0 + duration``).
        rate_hz: IMU rate [Hz].
        origin_ecef_m: nav-frame (ENU) origin [m].
        params: driving parameters.
        rng: random generator.
        lever_arm_body_m: antenna position relative to the IMU in the body frame (FRD) [m].
        earth_rotation: include Earth rate in the gyros and Coriolis in the accelerometers.
        gravity_mps2: gravity magnitude; default the normal gravity at the origin.
        start_enu_m: IMU position at the start in the nav frame [m].
    """
    from .imu_model import normal_gravity_mps2

    origin = np.asarray(origin_ecef_m, float)
    lat, _lon, h = ecef_to_geodetic(origin)
    g = normal_gravity_mps2(lat, h) if gravity_mps2 is None else float(gravity_mps2)
    n = round(duration_s * rate_hz) + 1
    dt = 1.0 / rate_hz
    tr = np.arange(n) * dt  # relative time
    if params.static:
        acc_p, yaw_p, stops, yaw0 = [], [], [(0.0, duration_s)], rng.uniform(0, 2 * np.pi)
    else:
        acc_p, yaw_p, stops, yaw0 = _plan(duration_s, params, rng)
    pa = _Pulses(*zip(*acc_p)) if acc_p else _Pulses([], [], [])
    py = _Pulses(*zip(*yaw_p)) if yaw_p else _Pulses([], [], [])
    a_long, _jerk, v, s = pa.evaluate(tr)
    v = np.maximum(v, 0.0)  # rounding of exact zeros
    r, r_dot, dpsi, _ = py.evaluate(tr)
    yaw = yaw0 + dpsi
    # road grade as a function of distance: pitch and its rate
    n_h = 3
    amp = rng.uniform(0.3, 1.0, n_h) * params.grade_rad / n_h * (0.0 if params.static else 1.0)
    lam = rng.uniform(300.0, 1500.0, n_h)
    ph0 = rng.uniform(0, 2 * np.pi, n_h)
    arg = 2 * np.pi * s[:, None] / lam + ph0
    pitch = np.sum(amp * np.sin(arg), axis=1)
    pitch_rate = np.sum(amp * 2 * np.pi / lam * np.cos(arg), axis=1) * v
    a_lat = v * r
    roll = -params.roll_gain_rad_per_mps2 * a_lat
    roll_rate = -params.roll_gain_rad_per_mps2 * (a_long * r + v * r_dot)
    if params.static:
        roll = roll + rng.normal(0, np.radians(1.0))
        pitch = pitch + rng.normal(0, np.radians(1.0))
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    # NED_R_body = Rz(yaw) Ry(pitch) Rx(roll), vectorised
    ned_R_b = np.empty((n, 3, 3))
    ned_R_b[:, 0, 0] = cy * cp
    ned_R_b[:, 0, 1] = cy * sp * sr - sy * cr
    ned_R_b[:, 0, 2] = cy * sp * cr + sy * sr
    ned_R_b[:, 1, 0] = sy * cp
    ned_R_b[:, 1, 1] = sy * sp * sr + cy * cr
    ned_R_b[:, 1, 2] = sy * sp * cr - cy * sr
    ned_R_b[:, 2, 0] = -sp
    ned_R_b[:, 2, 1] = cp * sr
    ned_R_b[:, 2, 2] = cp * cr
    nav_R_b = np.einsum("ij,njk->nik", ENU_R_NED, ned_R_b)
    # body rate w.r.t. nav from the Euler-angle rates (3-2-1 sequence)
    w_nb = np.column_stack([roll_rate - r * sp, pitch_rate * cr + r * cp * sr, r * cp * cr - pitch_rate * sr])
    slip = params.slip_gain_s * v * r
    slip_dot = params.slip_gain_s * (a_long * r + v * r_dot)
    v_b = np.column_stack([v, slip, np.zeros(n)])
    vdot_b = np.column_stack([a_long, slip_dot, np.zeros(n)])
    v_nav = np.einsum("nij,nj->ni", nav_R_b, v_b)
    a_b = np.cross(w_nb, v_b) + vdot_b  # nav_R_body^T a_nav
    a_nav = np.einsum("nij,nj->ni", nav_R_b, a_b)
    # position: 4th-order (Hermite) integration of the exact velocity and acceleration
    incr = dt / 2 * (v_nav[1:] + v_nav[:-1]) + dt * dt / 12 * (a_nav[:-1] - a_nav[1:])
    pos = np.asarray(start_enu_m, float) + np.vstack([np.zeros(3), np.cumsum(incr, axis=0)])
    w_ie_n = OMEGA_E_RADPS * np.array([0.0, np.cos(lat), np.sin(lat)]) if earth_rotation else np.zeros(3)
    gravity_b = np.einsum("nji,j->ni", nav_R_b, np.array([0.0, 0.0, g]))
    coriolis_b = np.einsum("nji,nj->ni", nav_R_b, np.cross(2.0 * w_ie_n, v_nav))
    f_b = a_b + gravity_b + coriolis_b
    gyro = w_nb + np.einsum("nji,j->ni", nav_R_b, w_ie_n)
    lever = np.asarray(lever_arm_body_m, float)
    pos_ant = pos + np.einsum("nij,j->ni", nav_R_b, lever)
    vel_ant = v_nav + np.einsum("nij,nj->ni", nav_R_b, np.cross(w_nb, lever))
    rpy = np.column_stack([roll, pitch, np.mod(yaw, 2 * np.pi)])
    stops = [(t0_gps_s + a, t0_gps_s + min(b, duration_s)) for a, b in stops if a < duration_s]
    return VehicleTrajectory(t0_gps_s + tr, origin, pos, v_nav, a_nav, rpy, nav_R_b, w_nb, v, s, r, f_b, gyro,
                             lever, pos_ant, vel_ant, g, earth_rotation, stops)


def enu_to_ecef_rotation(origin_ecef_m) -> np.ndarray:
    """Rotation ENU -> ECEF at an origin (3, 3)."""
    lat, lon, _ = ecef_to_geodetic(np.asarray(origin_ecef_m, float))
    return ecef_to_enu_rotation(lat, lon).T
