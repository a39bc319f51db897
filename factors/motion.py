"""Motion and process models as NATIVE GTSAM factors (no Python callbacks inside optimisers).

Everything linear (receiver clock, constant-acceleration kinematics, ambiguity ties) is written as an exact,
whitened ``JacobianFactor`` wrapped in a ``LinearContainerFactor``: for vector-space variables the error of
such a factor is exactly ``|A x - b|^2`` at every point (the linearisation point only shifts ``b``), so it is
as exact as a nonlinear factor and costs nothing in Python during optimisation (GTSAM_NOTES.md: a Python
``CustomFactor`` per epoch costs quadratically in long graphs).

Models
------
* Receiver clock, two-state (bias [s], drift [s/s]) with the process noise of the paper, section 4.1
  (h-parameters of Table 2, fractional-frequency units, so Q comes out in s^2, s^2/s, s^2/s^2).
* Constant-acceleration model (paper section 2.3): states position, velocity, acceleration; the acceleration
  is driven by white jerk of power spectral density ``q`` per axis [m^2/s^5] (we read the paper's
  "[0.7, 0.7, 0.2] (m/s^2)^2 along ENU" as the acceleration variance added per second, i.e. this PSD). The
  model is written in whatever frame the position variables live in (ECEF for the no-IMU graph), with the
  ENU PSD rotated into it.
* IMU: ``PreintegrationCombinedParams`` from the Table 1 Allan-variance figures. The first-order Gauss-Markov
  bias (correlation time tau, bias instability B) is represented as a random walk with the GM driving noise
  PSD ``2 B^2 / tau`` (paper Eq. 16), which has the same short-term variance growth; over times longer than
  tau/2 the random walk is more permissive than the GM (conservative). Earth rotation: the gyro measures
  ``omega_ib = omega_nb + omega_ie``; with a fixed ENU nav frame we set ``omegaCoriolis = omega_ie^n`` so that
  GTSAM removes the Earth rate from the attitude increments and applies the Coriolis acceleration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

from fgo_nav.gnss.constants import OMEGA_E_RADPS
from fgo_nav.gnss.geodesy import ecef_to_geodetic

# Paper Table 2 (TCXO rover, OCXO reference receiver).
TCXO_H = (2e-19, 7e-21, 2e-20)
OCXO_H = (2e-25, 7e-25, 6e-25)


# ------------------------------------------------------------------------------------------------
# Fast construction of scalar Values
_ZERO_DOUBLES = gtsam.Values()   # 0.0 at every scalar key seen so far (process-wide, a few bytes per key)


def double_values(items) -> gtsam.Values:
    """``gtsam.Values`` holding the doubles ``{key: x}`` of ``items`` (pairs ``(key, x)``).

    ``Values.insert(key, float)`` resolves the last of 46 pybind overloads and costs about 25 us (measured);
    a graph epoch inserts dozens of scalars (clocks, linearisation points, FDE estimates). This builds them
    with one ``extract`` of zeros and one ``retract``: 0.0 + x is x exactly, so the values are identical,
    at about 1.3 us per key.
    """
    items = list(items)
    vv = gtsam.VectorValues()
    keys = []
    for key, x in items:
        if not _ZERO_DOUBLES.exists(key):
            insert_double(_ZERO_DOUBLES, key, 0.0)
        vv.insert(key, np.array((float(x),)))
        keys.append(key)
    if not keys:
        return gtsam.Values()
    return _ZERO_DOUBLES.extract(keys).retract(vv)


def insert_double(values: gtsam.Values, key: int, x: float) -> None:
    """``values.insert(key, float(x))`` through the double overload named by its keyword (``c``).

    Positionally a float reaches that overload, the last of 46, only after the others' conversions failed
    (~23 us); by keyword pybind skips the overloads with other parameter names (~9 us). The same double.
    """
    try:
        values.insert(key, c=float(x))
    except TypeError:       # a wrapper whose double overload names its parameter otherwise
        values.insert(key, float(x))


def set_double(values: gtsam.Values, key: int, x: float) -> None:
    """``values.update(key, x)`` (or insert) for a scalar key without the slow float overload (see above)."""
    if values.exists(key):
        values.erase(key)
    values.insert(double_values(((key, x),)))


# ------------------------------------------------------------------------------------------------
# Generic exact linear factor
def linear_factor(terms, b, lin_point: gtsam.Values | None = None) -> gtsam.LinearContainerFactor:
    """A whitened linear factor ``|sum_j A_j x_j - b|^2`` as a native nonlinear factor.

    Args:
        terms: sequence of ``(key, A_j)``, ``A_j`` of shape (m, dim_j), already whitened.
        b: right-hand side (m,), same units as ``A x``.
        lin_point: values of the keys near which the factor is evaluated (numerical nicety only: the
            factor is exact for vector-space variables). Defaults to zeros.

    Returns:
        ``gtsam.LinearContainerFactor`` whose error is exactly ``0.5 |A x - b|^2``.
    """
    b = np.atleast_1d(np.asarray(b, float))
    m = b.shape[0]
    lp = gtsam.Values()
    scalars = []
    b_shift = b.copy()
    for key, a in terms:
        a = np.asarray(a, float).reshape(m, -1)
        if lin_point is not None and lin_point.exists(key):
            x0 = _vector_value(lin_point, key, a.shape[1])
        else:
            x0 = np.zeros(a.shape[1])
        if x0.shape[0] == 1:
            scalars.append((key, x0[0]))
        else:
            _insert_vector(lp, key, x0)
        b_shift = b_shift - a @ x0
    if scalars and lp.size() == 0 and lin_point is not None and lin_point.size() == len(scalars) == len(terms):
        # every key a scalar taken from lin_point (the clock factor): the same doubles, one native call
        lp = lin_point.extract([k for k, _ in scalars])
    elif scalars:
        lp.insert(double_values(scalars))
    # the terms constructor exists only for conditionals; re-pack through a graph into a PLAIN JacobianFactor:
    # a conditional-derived factor inside iSAM2 made every update ~10x slower (measured, 11.5 vs 1.0 ms)
    cond = gtsam.GaussianConditional([(k, np.asarray(a, float).reshape(m, -1)) for k, a in terms], 1, b_shift,
                                     gtsam.noiseModel.Unit.Create(m))
    g = gtsam.GaussianFactorGraph()
    g.push_back(cond)
    return gtsam.LinearContainerFactor(gtsam.JacobianFactor(g), lp)


def _vector_value(values: gtsam.Values, key: int, dim: int) -> np.ndarray:
    if dim == 1:
        return np.array([values.atDouble(key)])
    return np.asarray(values.atVector(key) if dim != 3 else values.atPoint3(key), float)


def _insert_vector(values: gtsam.Values, key: int, x: np.ndarray) -> None:
    if x.shape[0] == 1:
        insert_double(values, key, x[0])
    elif x.shape[0] == 3:
        values.insert(key, np.asarray(x, float))  # Point3 and Vector3 are the same type in the wrapper
    else:
        values.insert(key, np.asarray(x, float))


def whitening(cov: np.ndarray) -> np.ndarray:
    """W with W cov W^T = I (inverse of the lower Cholesky factor)."""
    cov = np.atleast_2d(np.asarray(cov, float))
    return np.linalg.inv(np.linalg.cholesky(cov))


# ------------------------------------------------------------------------------------------------
# Receiver clock
def clock_process_noise(dt_s: float, h=TCXO_H) -> np.ndarray:
    """Two-state clock process-noise covariance (paper section 4.1).

    Args:
        dt_s: propagation interval [s].
        h: (h0, h_-1, h_-2) Allan-variance coefficients [fractional frequency].

    Returns:
        2x2 covariance of (bias [s], drift [s/s]).
    """
    h0, hm1, hm2 = h
    t = float(dt_s)
    pi2 = math.pi ** 2
    q11 = h0 / 2 * t + 2 * hm1 * t ** 2 + 2.0 / 3.0 * pi2 * hm2 * t ** 3
    q12 = hm1 * t + pi2 * hm2 * t ** 2
    q22 = h0 / (2 * t) + 4 * hm1 + 8.0 / 3.0 * pi2 * hm2 * t
    return np.array([[q11, q12], [q12, q22]])


# whitened clock transition rows per (dt, covariance): one a campaign at a steady epoch rate (the inverse of
# the Cholesky factor cost ~30 us an epoch); bounded
_CLOCK_ROWS: dict = {}


def clock_factor(bias0_key: int, drift0_key: int, bias1_key: int, drift1_key: int, dt_s: float,
                 cov: np.ndarray, lin_point: gtsam.Values | None = None) -> gtsam.LinearContainerFactor:
    """Exact two-state clock transition ``[b1 - b0 - d0 dt, d1 - d0] ~ N(0, cov)``, variables in s and s/s."""
    cov = np.asarray(cov, float)
    ck = (float(dt_s), cov.tobytes())
    got = _CLOCK_ROWS.get(ck)
    if got is None:
        w = whitening(cov)
        # rows of e = [b1 - b0 - dt d0, d1 - d0] as coefficients of (b0, d0, b1, d1)
        e = np.array([[-1.0, -dt_s, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0]])
        a = w @ e
        if len(_CLOCK_ROWS) > 256:
            _CLOCK_ROWS.clear()
        got = _CLOCK_ROWS[ck] = (a, [a[:, [j]] for j in range(4)], a.tolist())
    a, cols, a_l = got
    keys = (bias0_key, drift0_key, bias1_key, drift1_key)
    if lin_point is not None and lin_point.size() == 4 and all(lin_point.exists(k) for k in keys):
        # linear_factor's own arithmetic for four scalar terms and a zero right-hand side, in Python floats:
        # b - sum_j A_j x_j term by term (each A_j x_j a single product), the same doubles
        x = [lin_point.atDouble(k) for k in keys]
        b0 = b1 = 0.0
        for j in range(4):
            b0 = b0 - a_l[0][j] * x[j]
            b1 = b1 - a_l[1][j] * x[j]
        cond = gtsam.GaussianConditional(list(zip(keys, cols)), 1, np.array([b0, b1]), gtsam.noiseModel.Unit.Create(2))
        g = gtsam.GaussianFactorGraph()
        g.push_back(cond)
        return gtsam.LinearContainerFactor(gtsam.JacobianFactor(g), lin_point.extract(list(keys)))
    terms = [(bias0_key, cols[0]), (drift0_key, cols[1]), (bias1_key, cols[2]), (drift1_key, cols[3])]
    return linear_factor(terms, np.zeros(2), lin_point)


# ------------------------------------------------------------------------------------------------
# Constant-acceleration kinematics
def ca_transition(dt_s: float) -> np.ndarray:
    """9x9 state transition of (p, v, a) for one axis block layout [p(3), v(3), a(3)]."""
    i3 = np.eye(3)
    return np.block([[i3, dt_s * i3, 0.5 * dt_s ** 2 * i3], [0 * i3, i3, dt_s * i3], [0 * i3, 0 * i3, i3]])


def ca_process_noise(dt_s: float, jerk_psd: np.ndarray, frame_R_enu: np.ndarray | None = None) -> np.ndarray:
    """9x9 process noise of the constant-acceleration model with white jerk.

    Args:
        dt_s: interval [s].
        jerk_psd: per-axis PSD in ENU (3,) [m^2/s^5] (paper: [0.7, 0.7, 0.2]).
        frame_R_enu: rotation ENU -> frame of the state (e.g. ECEF); identity when None.
    """
    t = float(dt_s)
    s = np.diag(np.asarray(jerk_psd, float))
    if frame_R_enu is not None:
        s = frame_R_enu @ s @ frame_R_enu.T
    k = np.array([[t ** 5 / 20, t ** 4 / 8, t ** 3 / 6], [t ** 4 / 8, t ** 3 / 3, t ** 2 / 2],
                  [t ** 3 / 6, t ** 2 / 2, t]])
    return np.kron(k, s)


def ca_factor(keys0, keys1, dt_s: float, cov: np.ndarray,
              lin_point: gtsam.Values | None = None) -> gtsam.LinearContainerFactor:
    """Exact CA transition between (p0, v0, a0) and (p1, v1, a1) (Point3/Vector3 keys)."""
    w = whitening(cov)
    phi = ca_transition(dt_s)
    a0 = -w @ phi
    a1 = w
    terms = [(keys0[j], a0[:, 3 * j:3 * j + 3]) for j in range(3)] + \
            [(keys1[j], a1[:, 3 * j:3 * j + 3]) for j in range(3)]
    return linear_factor(terms, np.zeros(9), lin_point)


# ------------------------------------------------------------------------------------------------
# Ambiguities
def ambiguity_tie(prev_key: int, new_key: int, slip: float, sigma: float) -> gtsam.BetweenFactorDouble:
    """``N_new - N_prev = slip`` with standard deviation ``sigma`` (units of the ambiguity variables)."""
    return gtsam.BetweenFactorDouble(prev_key, new_key, float(slip),
                                     gtsam.noiseModel.Isotropic.Sigma(1, max(float(sigma), 1e-9)))


# ------------------------------------------------------------------------------------------------
# IMU
@dataclass(frozen=True)
class ImuNoise:
    """IMU noise (paper Table 1, XSENS MTi; per-axis values averaged to isotropic where GTSAM wants 3x3).

    Attributes:
        accel_n: accelerometer white noise density N [m/s^2/sqrt(Hz)] per axis.
        gyro_n: gyro white noise density N [rad/s/sqrt(Hz)] per axis.
        accel_b: accelerometer bias instability B [m/s^2].
        gyro_b: gyro bias instability B [rad/s].
        tau_s: bias correlation time [s].
        integration_sigma: preintegration integration uncertainty [m/s^2 equivalent].
    """

    accel_n: tuple = (8e-4, 7.8e-4, 1e-3)
    gyro_n: tuple = (9.5e-4, 9e-4, 1e-3)
    accel_b: tuple = (4.5181e-4, 3.012e-4, 3.012e-4)
    gyro_b: tuple = (2.259e-4, 2.259e-4, 3.012e-4)
    tau_s: float = 300.0
    integration_sigma: float = 1e-5


def local_gravity_mps2(origin_ecef_m) -> float:
    """Normal gravity (Somigliana + free-air) at the origin [m/s^2]."""
    lat, _, h = ecef_to_geodetic(np.asarray(origin_ecef_m, float))
    s2 = math.sin(lat) ** 2
    g0 = 9.7803253359 * (1 + 0.00193185265241 * s2) / math.sqrt(1 - 0.00669437999013 * s2)
    return g0 - 3.086e-6 * h


def earth_rate_enu(origin_ecef_m) -> np.ndarray:
    """Earth rotation rate in the ENU frame at the origin [rad/s]."""
    lat, _, _ = ecef_to_geodetic(np.asarray(origin_ecef_m, float))
    return OMEGA_E_RADPS * np.array([0.0, math.cos(lat), math.sin(lat)])


def imu_params(noise: ImuNoise, origin_ecef_m, earth_rotation: bool = True) -> gtsam.PreintegrationCombinedParams:
    """``PreintegrationCombinedParams`` for an ENU nav frame (gravity along -Up).

    Covariances are continuous-time PSDs as GTSAM expects: N^2 for the white noises, 2 B^2 / tau for the
    bias random walks (module docstring).
    """
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(local_gravity_mps2(origin_ecef_m))
    p.setAccelerometerCovariance(np.diag(np.square(noise.accel_n)))
    p.setGyroscopeCovariance(np.diag(np.square(noise.gyro_n)))
    p.setIntegrationCovariance(np.eye(3) * noise.integration_sigma ** 2)
    p.setBiasAccCovariance(np.diag(2.0 * np.square(noise.accel_b) / noise.tau_s))
    p.setBiasOmegaCovariance(np.diag(2.0 * np.square(noise.gyro_b) / noise.tau_s))
    if earth_rotation:
        p.setOmegaCoriolis(earth_rate_enu(origin_ecef_m))
    return p


def preintegrate(pim: gtsam.PreintegratedCombinedMeasurements, t_s: np.ndarray, accel: np.ndarray,
                 gyro: np.ndarray, t0_s: float, t1_s: float, interp: str = "hold") -> int:
    """Integrate IMU samples covering [t0, t1] (the interval is cut exactly at t0 and t1).

    Args:
        pim: preintegration to extend.
        t_s, accel, gyro: IMU samples (body frame) [s], [m/s^2], [rad/s].
        t0_s, t1_s: interval [s].
        interp: ``"hold"``: sample j holds on [t_j, t_{j+1}) (zero-order hold; for instantaneous samples this
            is half a sample of delay). ``"linear"``: samples are instantaneous values of the signal,
            interpolated linearly; each segment gets the mean of the interpolant (as the EKF,
            :func:`fgo_nav.estimators.ins.propagate`), and the specific force is turned by half the segment's
            rotation (at the preintegration's bias estimate), because GTSAM rotates each segment's specific
            force with the attitude at the segment START. Without the two corrections an error-free IMU along
            a car drive drifts 0.1 m (median) to 0.7 m in 30 s; with them 3 mm to 2 cm
            (benchmarks/bench_side_by_side.py notes, tests/test_ucr_ins.py).

    Returns:
        the number of integration steps.
    """
    if interp not in ("hold", "linear"):
        raise ValueError(f"interp must be 'hold' or 'linear', not {interp!r}")
    j0 = max(int(np.searchsorted(t_s, t0_s, side="right")) - 1, 0)
    j1 = min(int(np.searchsorted(t_s, t1_s, side="left")), len(t_s))
    if j1 <= j0:
        return 0
    if interp == "linear":
        seg = _linear_segments(t_s, accel, gyro, t0_s, t1_s, j0, j1)
        if seg is not None:
            a_seg, w_seg, dts = seg
            if not dts.size:
                return 0
            return _integrate_linear(pim, a_seg, w_seg, dts)
    # interval ends of the samples j0..j1-1, computed at once (same arithmetic as sample by sample)
    t_s = np.asarray(t_s, float)
    ta = np.maximum(t_s[j0:j1], t0_s)
    nxt = np.append(t_s[j0 + 1:j1 + 1], t1_s) if j1 >= len(t_s) else t_s[j0 + 1:j1 + 1]
    tb = np.minimum(nxt, t1_s)
    dts = tb - ta
    keep = np.flatnonzero(dts > 1e-9)
    if interp == "hold":
        for jj in keep:
            j = j0 + int(jj)
            pim.integrateMeasurement(accel[j], gyro[j], float(dts[jj]))
        return int(keep.size)
    idx = j0 + keep
    has_next = idx + 1 < len(t_s)
    nx = np.minimum(idx + 1, len(t_s) - 1)
    span = np.where(has_next, t_s[nx] - t_s[idx], 1.0)
    frac = np.where(has_next, (0.5 * (ta[keep] + tb[keep]) - t_s[idx]) / span, 0.0)[:, None]
    acc = np.asarray(accel, float)
    gyr = np.asarray(gyro, float)
    a_seg = acc[idx] + frac * (acc[nx] - acc[idx])
    w_seg = gyr[idx] + frac * (gyr[nx] - gyr[idx])
    return _integrate_linear(pim, a_seg, w_seg, dts[keep])


def _integrate_linear(pim, a_seg: np.ndarray, w_seg: np.ndarray, dts: np.ndarray) -> int:
    """The "linear" segments' half-rotation correction and their integration (see :func:`preintegrate`).

    ``np.cross`` written out: its own products and differences in the same order (``a1 b2 - a2 b1``, ...), so
    the same floats, without its ~15 us of axis handling.
    """
    b = pim.biasHat()
    u = w_seg - b.gyroscope()
    v = a_seg - b.accelerometer()
    u0, u1, u2 = u[:, 0], u[:, 1], u[:, 2]
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    cp = np.empty(u.shape)
    cp[:, 0] = u1 * v2 - u2 * v1
    cp[:, 1] = u2 * v0 - u0 * v2
    cp[:, 2] = u0 * v1 - u1 * v0
    a_seg = a_seg + 0.5 * dts[:, None] * cp
    integrate = pim.integrateMeasurement
    for a_j, w_j, dt_j in zip(a_seg, w_seg, dts.tolist()):
        integrate(a_j, w_j, dt_j)
    return len(dts)


class _SegmentBlock:
    """The "linear" segments of IMU samples whose whole sample interval [t_j, t_{j+1}] lies inside the
    preintegration interval: they do not depend on the interval, so they are computed once for a block of
    samples, with :func:`preintegrate`'s own element-wise formulas (the same floats), and sliced per call.

    The block keeps copies of the samples it was computed from and serves a call only when the call's samples
    are those, bit for bit (whatever array holds them: no reference to the caller's arrays is kept, and an
    array written in place is simply recomputed).
    """

    SIZE = 4096     # samples per block (41 s at 100 Hz: ~330 kB with the copies)

    def __init__(self, t_s: np.ndarray, accel: np.ndarray, gyro: np.ndarray, b0: int, b1: int):
        self.b0, self.b1 = b0, b1              # segments of samples b0..b1-1 (each with its next sample)
        t = t_s[b0:b1 + 1].copy()
        acc = accel[b0:b1 + 1].copy()
        gyr = gyro[b0:b1 + 1].copy()
        self.src = (t.view(np.int64), acc.view(np.int64), gyr.view(np.int64))
        ta, tb = t[:-1], t[1:]
        self.dts = tb - ta
        with np.errstate(all="ignore"):     # zero-length sample intervals are never used (not kept)
            frac = ((0.5 * (ta + tb) - ta) / self.dts)[:, None]
            self.acc = acc[:-1] + frac * (acc[1:] - acc[:-1])
            self.gyr = gyr[:-1] + frac * (gyr[1:] - gyr[:-1])
        self.keep_all = bool((self.dts > 1e-9).all())
        # finite, non-decreasing times: only then are the segments strictly inside an interval the interior ones
        self.usable = bool(np.isfinite(t).all() and (self.dts >= 0.0).all())

    def covers(self, t_s, accel, gyro, lo: int, hi: int) -> bool:
        """True when samples lo..hi (inclusive) are inside the block and equal to those it was computed from."""
        if not (self.b0 <= lo and hi <= self.b1):
            return False
        s, e = lo - self.b0, hi + 1 - self.b0
        return bool((t_s[lo:hi + 1].view(np.int64) == self.src[0][s:e]).all()
                    and (accel[lo:hi + 1].view(np.int64) == self.src[1][s:e]).all()
                    and (gyro[lo:hi + 1].view(np.int64) == self.src[2][s:e]).all())


_BLOCK: list = [None]


class _Generic(Exception):
    """A segment only the generic (numpy) code computes exactly."""


def _edge_row(t_s, accel, gyro, j: int, t0: float, t1: float):
    """One segment of :func:`preintegrate`'s "linear" branch in Python floats (the same IEEE operations as the
    element-wise numpy formulas): (a (3,), w (3,), dt), or None when it is not kept."""
    n = len(t_s)
    tj = float(t_s[j])
    nxt = float(t_s[j + 1]) if j + 1 < n else t1
    if not (math.isfinite(tj) and math.isfinite(nxt)) or tj == 0.0 or nxt == 0.0:
        raise _Generic
    ta = max(tj, t0)       # numpy's maximum/minimum for the finite, nonzero times checked above
    tb = min(nxt, t1)
    dt = tb - ta
    if not dt > 1e-9:
        return None
    aj, wj = accel[j].tolist(), gyro[j].tolist()
    if j + 1 < n:
        frac = (0.5 * (ta + tb) - tj) / (float(t_s[j + 1]) - tj)
        an, wn = accel[j + 1].tolist(), gyro[j + 1].tolist()
    else:
        frac, an, wn = 0.0, aj, wj
    return ([x + frac * (y - x) for x, y in zip(aj, an)], [x + frac * (y - x) for x, y in zip(wj, wn)], dt)


def _linear_segments(t_s, accel, gyro, t0_s, t1_s, j0: int, j1: int):
    """The kept "linear" segments of samples j0..j1-1 as (a (k, 3), w (k, 3), dt (k,)), from the block cache and
    at most two edge segments; None where only the generic code is exact (inputs not float64 arrays,
    non-finite times, a time of zero whose sign numpy's maximum would pick)."""
    if not (type(t_s) is np.ndarray and type(accel) is np.ndarray and type(gyro) is np.ndarray
            and t_s.dtype == np.float64 and accel.dtype == np.float64 and gyro.dtype == np.float64
            and t_s.ndim == 1 and accel.ndim == 2 and gyro.ndim == 2 and accel.shape[1] == 3 == gyro.shape[1]
            and len(accel) >= len(t_s) and len(gyro) >= len(t_s)):
        return None
    t0, t1 = float(t0_s), float(t1_s)
    if not (math.isfinite(t0) and math.isfinite(t1)) or t0 == 0.0 or t1 == 0.0:
        return None
    n = len(t_s)
    # rows j0+1 .. j1-2 are interior; j0 is one when its sample is not before t0, j1-1 when its next sample is
    # not after t1 (and exists)
    first = j0 if float(t_s[j0]) < t0 else None
    last = j1 - 1 if (j1 >= n or float(t_s[j1]) > t1) else None
    lo = j0 + (first is not None)
    hi = j1 - (last is not None)
    if first is not None and first == last:
        lo, hi = j0, j0       # one segment cut at both ends
        last = None
    parts = []
    if hi > lo:
        if not (float(t_s[lo]) >= t0 and float(t_s[hi]) <= t1):
            return None
        blk = _BLOCK[0]
        if blk is None or not blk.covers(t_s, accel, gyro, lo, hi):
            b1 = min(n - 1, max(lo + _SegmentBlock.SIZE, hi))
            if hi > b1:
                return None
            blk = _BLOCK[0] = _SegmentBlock(t_s, accel, gyro, lo, b1)
        if not blk.usable:
            return None
        s, e = lo - blk.b0, hi - blk.b0
        a_c, w_c, d_c = blk.acc[s:e], blk.gyr[s:e], blk.dts[s:e]
        if not blk.keep_all:
            k = d_c > 1e-9
            a_c, w_c, d_c = a_c[k], w_c[k], d_c[k]
        parts.append((a_c, w_c, d_c))
    try:
        if first is not None:
            r = _edge_row(t_s, accel, gyro, first, t0, t1)
            if r is not None:
                parts.insert(0, (np.array([r[0]]), np.array([r[1]]), np.array([r[2]])))
        if last is not None:
            r = _edge_row(t_s, accel, gyro, last, t0, t1)
            if r is not None:
                parts.append((np.array([r[0]]), np.array([r[1]]), np.array([r[2]])))
    except _Generic:
        return None
    if len(parts) == 1:
        return parts[0]
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    return tuple(np.concatenate([p[c] for p in parts]) for c in range(3))
