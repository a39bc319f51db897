"""Strapdown INS mechanisation in the local ENU frame and its error-state model (paper Eq. 12-20, Annex).

Mechanisation (Eq. 12), one GNSS interval at a time, vectorised over the IMU samples of the interval:

1. raw measurement correction with the estimated biases and scale factors (Eq. 9 inverted):
   ``f = (f~ - b_a) / (1 + s_a)``, ``w_ib = (w~ - b_g) / (1 + s_g)`` (body FRD);
2. attitude: quaternion update ``q_k+1 = q(-w_in dt) * q_k * q(w_ib dt)``; ``w_in = w_ie + w_en`` is held
   over the interval (it changes by < 1e-9 rad/s in a second), so the body increments are composed with a
   parallel prefix product and the nav-frame rotation applied in closed form;
3. velocity ``v' = C_b^n f - (2 w_ie + w_en) x v + g`` with the attitude at mid-sample;
4. position, integrated in metres along the local ENU axes and carried as ECEF coordinates of the IMU
   (equivalent to the geodetic rates ``F_rv v`` of the Annex, without the curvature round trip).

Earth models:

* ``"wgs84"`` (paper): local-level ENU at the current position, transport rate ``w_en`` (Annex), Earth rate
  ``w_ie`` at the current latitude and normal gravity (Somigliana + free air) at the current latitude/height.
* ``"flat"``: fixed ENU tangent plane at ``origin_ecef_m`` with constant ``w_ie``, no transport rate and
  constant gravity: exactly the model of the simulator (fgo_nav.sim.trajectory) and of the factor graph.

Error state (our sign convention: TRUE minus ESTIMATE, the paper's Eq. 13 with the opposite sign for
position and velocity; attitude ``C_true = (I + [phi x]) C_est``, phi in nav axes):
``[dp(3) local ENU m, dv(3) m/s, phi(3) rad, db_a(3), db_g(3), ds_a(3), ds_g(3)]`` (21 states, ``INS_DIM``).
Continuous dynamics (Eq. 14-15)::

    dp'  = dv
    dv'  = -[f^n x] phi - (2 w_ie + w_en) x dv - C db_a - C diag(f) ds_a
    phi' = -[w_in x] phi - (d w_en / dv) dv - C db_g - C diag(w_ib) ds_g
    db'  = -db / tau + eta_b,     ds' = -ds / tau_s + eta_s

The position-dependent terms ``F_rr, F_vr, F_er`` of the Annex are below 1e-5 of the others for a land vehicle
over a GNSS interval and are neglected. Discrete process noise (Eq. 16-20): white sensor noise of density N
gives a velocity (attitude) random-walk variance ``C N^2 C^T dt`` per step (the paper's ``N^2/dt`` per sample
integrated over dt), with the position-velocity coupling of Eq. 20; the Gauss-Markov drivers have
``2 B^2 / tau dt``; scale factors the paper's 1e-14 per second with tau = 3 h.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fgo_nav.gnss.constants import OMEGA_E_RADPS
from fgo_nav.gnss.geodesy import ecef_to_enu_rotation, ecef_to_geodetic

INS_DIM = 21
IP, IV, IA, IBA, IBG, ISA, ISG = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15),
                                  slice(15, 18), slice(18, 21))
EARTH_MODELS = ("wgs84", "flat")
_A_WGS84 = 6378137.0
_E2_WGS84 = 6.69437999014e-3


def normal_gravity_mps2(lat_rad: float, h_m: float) -> float:
    """Somigliana normal gravity with the free-air correction [m/s^2] (same formula as factors.motion)."""
    s2 = math.sin(lat_rad) ** 2
    g0 = 9.7803253359 * (1 + 0.00193185265241 * s2) / math.sqrt(1 - 0.00669437999013 * s2)
    return g0 - 3.086e-6 * h_m


def radii_m(lat_rad: float) -> tuple[float, float]:
    """Meridian (R_M) and normal (R_N) radii of curvature [m] (Annex)."""
    s2 = math.sin(lat_rad) ** 2
    w = math.sqrt(1 - _E2_WGS84 * s2)
    return _A_WGS84 * (1 - _E2_WGS84) / w ** 3, _A_WGS84 / w


def geodetic_scalar(x: float, y: float, z: float) -> tuple[float, float, float]:
    """One ECEF point [m] to (lat [rad], lon [rad], h [m]): the iteration of
    :func:`fgo_nav.gnss.geodesy.ecef_to_geodetic` in scalar arithmetic (about 30 times faster for one point,
    which the filter needs several times per epoch)."""
    r_xy = math.hypot(x, y)
    lon = math.atan2(y, x)
    lat = math.atan2(z, r_xy * (1.0 - _E2_WGS84))
    h = 0.0
    for _ in range(6):
        sl = math.sin(lat)
        n = _A_WGS84 / math.sqrt(1.0 - _E2_WGS84 * sl * sl)
        cl = math.cos(lat)
        h = r_xy / max(cl, 1e-12) - n if abs(cl) > 1e-9 else abs(z) - n * (1 - _E2_WGS84)
        lat = math.atan2(z, r_xy * (1.0 - _E2_WGS84 * n / (n + h)))
    return lat, lon, h


def skew(u) -> np.ndarray:
    return np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])


# --------------------------------------------------------------------------------------------------
# Quaternions [w, x, y, z], vectorised over leading axes
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def quat_from_rotvec(theta: np.ndarray) -> np.ndarray:
    """Exact quaternion of rotation vectors (..., 3)."""
    theta = np.asarray(theta, float)
    ang = np.sqrt(np.einsum("...i,...i->...", theta, theta))
    half = 0.5 * ang
    # sin(x/2)/x with its series near 0
    small = ang < 1e-8
    k = np.where(small, 0.5 - ang * ang / 48.0, np.sin(half) / np.where(small, 1.0, ang))
    out = np.empty(theta.shape[:-1] + (4,))
    out[..., 0] = np.cos(half)
    out[..., 1:] = theta * k[..., None]
    return out


def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def dcm_to_quat(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, float)
    tr = np.trace(r)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def _prefix_quat_products(q: np.ndarray) -> np.ndarray:
    """Inclusive prefix products q_0 q_1 ... q_k (Hillis-Steele scan, log2(n) batched products)."""
    out = q.copy()
    shift = 1
    n = out.shape[0]
    while shift < n:
        out[shift:] = quat_mul(out[:-shift], out[shift:])
        shift *= 2
    return out


# --------------------------------------------------------------------------------------------------
@dataclass
class EarthModel:
    """Which Earth the mechanisation integrates in (module docstring)."""

    kind: str = "wgs84"
    origin_ecef_m: np.ndarray | None = None
    earth_rotation: bool = True

    def __post_init__(self):
        if self.kind not in EARTH_MODELS:
            raise ValueError(f"earth model must be one of {EARTH_MODELS}, got {self.kind!r}")
        if self.kind == "flat":
            if self.origin_ecef_m is None:
                raise ValueError("the flat Earth model needs origin_ecef_m")
            o = np.asarray(self.origin_ecef_m, float)
            lat, lon, h = ecef_to_geodetic(o)
            self._R_en0 = ecef_to_enu_rotation(lat, lon).T
            self._w_ie0 = OMEGA_E_RADPS * np.array([0.0, math.cos(lat), math.sin(lat)])
            self._g0 = normal_gravity_mps2(lat, h)

    def ecef_R_nav(self, pos_ecef_m) -> np.ndarray:
        """Rotation nav (ENU) -> ECEF of the frame the velocity and attitude are resolved in."""
        if self.kind == "flat":
            return self._R_en0
        return self._geo(pos_ecef_m)[1]

    def _geo(self, pos_ecef_m):
        """(lat, lon, h), ECEF_R_ENU at a position, cached for the last position (called many times per epoch)."""
        pos = np.asarray(pos_ecef_m, float)
        key = pos.tobytes()
        if getattr(self, "_geo_key", None) != key:
            lat, lon, h = geodetic_scalar(float(pos[0]), float(pos[1]), float(pos[2]))
            sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
            self._geo_key = key
            # columns E, N, U in ECEF (ecef_to_enu_rotation(lat, lon).T)
            self._geo_val = ((lat, lon, h), np.array([[-so, -sl * co, cl * co], [co, -sl * so, cl * so],
                                                      [0.0, cl, sl]]))
        return self._geo_val

    def rates(self, pos_ecef_m, vel_nav_mps):
        """(w_ie^n, w_en^n, g^n, d w_en / d v) at a position/velocity."""
        wmul = 1.0 if self.earth_rotation else 0.0
        if self.kind == "flat":
            return self._w_ie0 * wmul, np.zeros(3), np.array([0.0, 0.0, -self._g0]), np.zeros((3, 3))
        lat, _, h = self._geo(pos_ecef_m)[0]
        rm, rn = radii_m(lat)
        ve, vn = float(vel_nav_mps[0]), float(vel_nav_mps[1])
        t = math.tan(lat)
        w_ie = wmul * OMEGA_E_RADPS * np.array([0.0, math.cos(lat), math.sin(lat)])
        w_en = np.array([-vn / (rm + h), ve / (rn + h), ve * t / (rn + h)])
        dwen_dv = np.array([[0.0, -1.0 / (rm + h), 0.0], [1.0 / (rn + h), 0.0, 0.0], [t / (rn + h), 0.0, 0.0]])
        return w_ie, w_en, np.array([0.0, 0.0, -normal_gravity_mps2(lat, h)]), dwen_dv


@dataclass
class InsState:
    """Whole-state INS estimate (the EKF's error state is relative to this).

    Attributes:
        pos_ecef_m: IMU position [m].
        vel_nav_mps: IMU velocity in the nav ENU frame [m/s].
        q_nav_body: attitude quaternion body FRD -> nav ENU [w, x, y, z].
        accel_bias_mps2, gyro_bias_radps: estimated biases (body).
        accel_scale, gyro_scale: estimated scale-factor errors [-] (body, diagonal).
    """

    pos_ecef_m: np.ndarray
    vel_nav_mps: np.ndarray
    q_nav_body: np.ndarray
    accel_bias_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_bias_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_scale: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_scale: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def nav_R_body(self) -> np.ndarray:
        # called a dozen times per epoch by the filter: cached for the current quaternion
        key = self.q_nav_body.tobytes()
        cache = self.__dict__.get("_dcm_cache")
        if cache is None or cache[0] != key:
            cache = (key, quat_to_dcm(self.q_nav_body))
            self.__dict__["_dcm_cache"] = cache
        return cache[1].copy()

    def copy(self) -> "InsState":
        return InsState(self.pos_ecef_m.copy(), self.vel_nav_mps.copy(), self.q_nav_body.copy(),
                        self.accel_bias_mps2.copy(), self.gyro_bias_radps.copy(), self.accel_scale.copy(),
                        self.gyro_scale.copy())

    def apply_correction(self, dx: np.ndarray, earth: EarthModel) -> None:
        """Closed-loop feedback of an estimated error vector (first 21 entries, module convention)."""
        r_en = earth.ecef_R_nav(self.pos_ecef_m)
        self.pos_ecef_m = self.pos_ecef_m + r_en @ dx[IP]
        self.vel_nav_mps = self.vel_nav_mps + dx[IV]
        self.q_nav_body = quat_mul(quat_from_rotvec(dx[IA]), self.q_nav_body)
        self.q_nav_body /= np.linalg.norm(self.q_nav_body)
        self.accel_bias_mps2 = self.accel_bias_mps2 + dx[IBA]
        self.gyro_bias_radps = self.gyro_bias_radps + dx[IBG]
        self.accel_scale = self.accel_scale + dx[ISA]
        self.gyro_scale = self.gyro_scale + dx[ISG]


@dataclass(frozen=True)
class InsNoise:
    """Continuous-time noise of the error-state model (paper Table 1 and section 3.3).

    Attributes:
        accel_n, gyro_n: white-noise densities N (per axis) [m/s^2/sqrt(Hz)], [rad/s/sqrt(Hz)].
        accel_b, gyro_b: Gauss-Markov steady-state sigmas B [m/s^2], [rad/s].
        tau_s: bias correlation time [s].
        scale_q_per_s: scale-factor driving noise [1/s] (paper 1e-14); scale_tau_s: its correlation time [s].
    """

    accel_n: tuple = (8e-4, 7.8e-4, 1e-3)
    gyro_n: tuple = (9.5e-4, 9e-4, 1e-3)
    accel_b: tuple = (4.5181e-4, 3.012e-4, 3.012e-4)
    gyro_b: tuple = (2.259e-4, 2.259e-4, 3.012e-4)
    tau_s: float = 300.0
    scale_q_per_s: float = 1e-14
    scale_tau_s: float = 10800.0


@dataclass
class Propagation:
    """Result of :func:`propagate` over one interval."""

    phi: np.ndarray              # (21, 21) error-state transition
    q: np.ndarray                # (21, 21) discrete process noise
    n_samples: int
    gyro_last_radps: np.ndarray  # corrected body rate of the last sample (lever-arm velocity)


def _segments(t_s: np.ndarray, t0: float, t1: float):
    """Samples covering [t0, t1]: indices j (sample j starts the segment), durations and the segment
    mid-time as a fraction of the sample interval [t_j, t_j+1] (for the linear interpolation)."""
    n = len(t_s)
    j0 = max(int(np.searchsorted(t_s, t0, side="right")) - 1, 0)
    j1 = min(int(np.searchsorted(t_s, t1, side="left")), n)
    idx = np.arange(j0, j1)
    if idx.size == 0:
        return idx, np.zeros(0), np.zeros(0)
    ta = np.maximum(t_s[idx], t0)
    has_next = idx + 1 < n
    nxt = np.where(has_next, t_s[np.minimum(idx + 1, n - 1)], t1)
    tb = np.minimum(nxt, t1)
    dt = tb - ta
    span = np.where(has_next, nxt - t_s[idx], 1.0)
    frac = np.where(has_next, (0.5 * (ta + tb) - t_s[idx]) / span, 0.0)
    keep = dt > 1e-9
    return idx[keep], dt[keep], frac[keep]


def _sample_values(x: np.ndarray, idx: np.ndarray, frac: np.ndarray, interp: str) -> np.ndarray:
    """Mean of the IMU signal over each segment: zero-order hold of sample j, or the linear interpolation
    between samples j and j+1 evaluated at the segment mid-time (exact mean of the interpolant)."""
    if interp == "hold":
        return x[idx]
    nxt = np.minimum(idx + 1, len(x) - 1)
    return x[idx] + frac[:, None] * (x[nxt] - x[idx])


def propagate(state: InsState, t_s: np.ndarray, accel_mps2: np.ndarray, gyro_radps: np.ndarray, t0: float,
              t1: float, earth: EarthModel, noise: InsNoise, substep_s: float = 0.1,
              max_chunk_s: float = 1.5, interp: str = "linear") -> Propagation:
    """Mechanise the IMU samples over [t0, t1] in place and return the error-state transition and noise.

    Args:
        state: INS state at t0 (updated to t1).
        t_s, accel_mps2, gyro_radps: IMU samples (body FRD).
        t0, t1: interval [s].
        earth: Earth model.
        noise: error-model noise.
        substep_s: the error-state transition is built from piecewise-constant F over sub-steps of about
            this length [s] (the navigation state itself is integrated at the IMU rate).
        max_chunk_s: longer intervals are mechanised in chunks (Earth rates and frame re-evaluated) [s].
        interp: ``"linear"`` (samples are instantaneous values: the signal is interpolated linearly between
            them, second-order accurate) or ``"hold"`` (each sample held until the next, as
            ``factors.motion.preintegrate``; half a sample of delay).

    Returns:
        :class:`Propagation`; with no samples in the interval ``n_samples`` is 0 and nothing is changed.
    """
    if t1 - t0 > max_chunk_s:
        # long gaps between GNSS epochs (tunnels): re-evaluate the Earth rates and the local-level frame
        edges = np.linspace(t0, t1, int(math.ceil((t1 - t0) / max_chunk_s)) + 1)
        phi = np.eye(INS_DIM)
        q = np.zeros((INS_DIM, INS_DIM))
        n = 0
        last = np.zeros(3)
        for a, b in zip(edges[:-1], edges[1:]):
            pr = propagate(state, t_s, accel_mps2, gyro_radps, float(a), float(b), earth, noise, substep_s, np.inf,
                           interp)
            phi = pr.phi @ phi
            q = pr.phi @ q @ pr.phi.T + pr.q
            n += pr.n_samples
            last = pr.gyro_last_radps if pr.n_samples else last
        return Propagation(phi, q, n, last)
    idx, dts, frac = _segments(t_s, t0, t1)
    if idx.size == 0:
        return Propagation(np.eye(INS_DIM), np.zeros((INS_DIM, INS_DIM)), 0, np.zeros(3))
    w = (_sample_values(gyro_radps, idx, frac, interp) - state.gyro_bias_radps) / (1.0 + state.gyro_scale)
    f = (_sample_values(accel_mps2, idx, frac, interp) - state.accel_bias_mps2) / (1.0 + state.accel_scale)
    w_ie, w_en, g_n, dwen_dv = earth.rates(state.pos_ecef_m, state.vel_nav_mps)
    w_in = w_ie + w_en
    # the mean state is integrated in the (Earth-fixed) nav frame of t0 and re-expressed in the local-level
    # frame of t1 at the end: that frame change IS the transport rate, so only w_ie enters the integration
    # (the error model below keeps the full w_in, 2 w_ie + w_en of the Annex)
    tau = np.concatenate([[0.0], np.cumsum(dts)])        # elapsed time at each segment boundary
    # attitude: q_k = q(-w_in tau_k) * q0 * prod_{j<k} q(w_j dt_j)
    qb = quat_from_rotvec(w * dts[:, None])
    qb_incl = _prefix_quat_products(qb)
    q0 = state.q_nav_body
    qa_mid = quat_from_rotvec(-w_ie[None, :] * (tau[:-1] + 0.5 * dts)[:, None])
    qb_mid = np.concatenate([q0[None, :], quat_mul(q0[None, :], qb_incl[:-1])], 0)
    qb_mid = quat_mul(qb_mid, quat_from_rotvec(0.5 * w * dts[:, None]))
    r_mid = quat_to_dcm(quat_mul(qa_mid, qb_mid))          # (n, 3, 3) attitude at mid-sample
    f_n = np.einsum("nij,nj->ni", r_mid, f)
    # velocity: two passes for the (tiny) Coriolis/transport term that depends on v itself
    a0 = f_n + g_n
    v_start = state.vel_nav_mps + np.vstack([np.zeros(3), np.cumsum(a0 * dts[:, None], 0)[:-1]])
    v_mid = v_start + 0.5 * a0 * dts[:, None]
    acc = a0 - np.cross(2.0 * w_ie, v_mid)
    dv = acc * dts[:, None]
    v_start = state.vel_nav_mps + np.vstack([np.zeros(3), np.cumsum(dv, 0)[:-1]])
    dp_nav = np.sum(v_start * dts[:, None] + 0.5 * acc * (dts * dts)[:, None], 0)
    r_en = earth.ecef_R_nav(state.pos_ecef_m)
    q_end = quat_mul(quat_from_rotvec(-w_ie * tau[-1]), quat_mul(q0, qb_incl[-1]))
    # error-state transition over sub-steps
    n_sub = max(1, int(round(tau[-1] / substep_s)))
    starts = np.unique(np.concatenate([[0], np.searchsorted(tau[:-1], np.linspace(0.0, tau[-1], n_sub + 1)[1:-1])]))
    starts = starts[starts < idx.size]
    h = np.add.reduceat(dts, starts)                                         # (K,)
    r_m = np.add.reduceat(dts[:, None, None] * r_mid, starts, axis=0) / h[:, None, None]
    fn_m = np.add.reduceat(dts[:, None] * f_n, starts, axis=0) / h[:, None]
    rdf = np.add.reduceat(dts[:, None, None] * r_mid * f[:, None, :], starts, axis=0) / h[:, None, None]
    rdw = np.add.reduceat(dts[:, None, None] * r_mid * w[:, None, :], starts, axis=0) / h[:, None, None]
    k = h.size
    F = np.zeros((k, INS_DIM, INS_DIM))
    F[:, IP, IV] = np.eye(3)
    F[:, IV, IV] = -skew(2.0 * w_ie + w_en)
    F[:, 3, 7], F[:, 3, 8] = fn_m[:, 2], -fn_m[:, 1]          # -[f^n x]
    F[:, 4, 6], F[:, 4, 8] = -fn_m[:, 2], fn_m[:, 0]
    F[:, 5, 6], F[:, 5, 7] = fn_m[:, 1], -fn_m[:, 0]
    F[:, IV, IBA] = -r_m
    F[:, IV, ISA] = -rdf
    F[:, IA, IV] = -dwen_dv
    F[:, IA, IA] = -skew(w_in)
    F[:, IA, IBG] = -r_m
    F[:, IA, ISG] = -rdw
    F[:, IBA, IBA] = F[:, IBG, IBG] = -np.eye(3) / noise.tau_s
    F[:, ISA, ISA] = F[:, ISG, ISG] = -np.eye(3) / noise.scale_tau_s
    fd = F * h[:, None, None]
    steps = np.eye(INS_DIM) + fd + 0.5 * fd @ fd
    # discrete noise of each sub-step (Eq. 16-20)
    na = np.square(np.asarray(noise.accel_n, float))
    ng = np.square(np.asarray(noise.gyro_n, float))
    qv = np.einsum("kij,j,klj->kil", r_m, na, r_m) * h[:, None, None]
    qd = np.zeros((k, INS_DIM, INS_DIM))
    qd[:, IP, IP] = qv * (h * h / 3.0)[:, None, None]
    qd[:, IP, IV] = qd[:, IV, IP] = qv * (h / 2.0)[:, None, None]
    qd[:, IV, IV] = qv
    qd[:, IA, IA] = np.einsum("kij,j,klj->kil", r_m, ng, r_m) * h[:, None, None]
    ia, ib = np.arange(9, 12), np.arange(12, 15)
    qd[:, ia, ia] = 2.0 * np.square(np.asarray(noise.accel_b, float)) / noise.tau_s * h[:, None]
    qd[:, ib, ib] = 2.0 * np.square(np.asarray(noise.gyro_b, float)) / noise.tau_s * h[:, None]
    isc = np.arange(15, 21)
    qd[:, isc, isc] = noise.scale_q_per_s * h[:, None]
    phi = steps[0]
    q = qd[0]
    for j in range(1, k):
        phi = steps[j] @ phi
        q = steps[j] @ q @ steps[j].T + qd[j]
    state.pos_ecef_m = state.pos_ecef_m + r_en @ dp_nav
    state.vel_nav_mps = state.vel_nav_mps + dv.sum(0)
    if earth.kind == "wgs84":
        # the nav frame moved with the vehicle: re-express velocity/attitude in the new local-level frame
        r_en1 = earth.ecef_R_nav(state.pos_ecef_m)
        c = r_en1.T @ r_en
        state.vel_nav_mps = c @ state.vel_nav_mps
        q_end = quat_mul(dcm_to_quat(c), q_end)
    state.q_nav_body = q_end / np.linalg.norm(q_end)
    return Propagation(phi, q, int(idx.size), w[-1].copy())
