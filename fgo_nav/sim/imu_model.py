"""IMU error model of the simulator (paper Eq. 9-11, Table 1) and the IMU CSV writer.

Measured specific force and angular rate in the body frame (FRD)::

    f_meas = b_a + (I + M_a) f_true + w_a        b_a = b_a,turn-on + b_a,GM(t)
    w_meas = b_g + (I + M_g) w_true + w_g        b_g = b_g,turn-on + b_g,GM(t)

* ``w``: white noise with density N (Table 1 "N", read on the Allan deviation at 1 s). Units as the paper's
  table is read in :mod:`fgo_nav.config`: accelerometer N in [m/s^2/sqrt(Hz)] = [m/s/sqrt(s)], gyroscope N in
  [rad/s/sqrt(Hz)] = [rad/sqrt(s)]. One sample at rate ``f`` has sigma ``N sqrt(f)`` (paper Eq. 17, N^2/dt).
* ``b_GM``: first-order Gauss-Markov bias (Eq. 11) with steady-state sigma B (Table 1 "B") and correlation time
  Tc (300 s). It is discretised exactly: ``b[k+1] = phi b[k] + e[k]``, ``phi = exp(-dt/Tc)``,
  ``var(e) = B^2 (1 - phi^2)``, which is the paper's Eq. 16 ``2 B^2 dt / Tc`` to first order in dt. The first
  sample is drawn from the stationary distribution.
  On the Allan deviation this process does not give a flat floor at 0.664 B (that is the signature of flicker
  noise): it gives a bump whose top is 0.617 B at a cluster time of about 1.9 Tc (analytic ADEV of a GM
  process); reading B as "top of the bias plateau / 0.664" therefore returns 0.93 B (7 % low).
* ``b_turn-on``: constant per run, normal with the grade's sigma.
* ``M``: scale factors on the diagonal and misalignment off the diagonal, constant per run (small).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

log = logging.getLogger(__name__)

IMU_CSV_HEADER = "t_gps_s,ax_mps2,ay_mps2,az_mps2,gx_radps,gy_radps,gz_radps"


@dataclass(frozen=True)
class ImuGrade:
    """Error parameters of one IMU grade (per axis x, y, z of the body frame).

    Attributes:
        name: grade name.
        accel_noise_density: N of the accelerometers [m/s^2/sqrt(Hz)].
        gyro_noise_density: N of the gyroscopes [rad/s/sqrt(Hz)].
        accel_bias_instability: B (Gauss-Markov steady-state sigma) of the accelerometers [m/s^2].
        gyro_bias_instability: B of the gyroscopes [rad/s].
        bias_correlation_time_s: Tc of the Gauss-Markov biases [s].
        accel_turn_on_bias_sigma_mps2: sigma of the constant turn-on accelerometer bias [m/s^2].
        gyro_turn_on_bias_sigma_radps: sigma of the constant turn-on gyroscope bias [rad/s].
        scale_factor_sigma: sigma of the constant scale-factor errors [-].
        misalignment_sigma_rad: sigma of the constant axis misalignments [rad].
    """

    name: str
    accel_noise_density: tuple[float, float, float]
    gyro_noise_density: tuple[float, float, float]
    accel_bias_instability: tuple[float, float, float]
    gyro_bias_instability: tuple[float, float, float]
    bias_correlation_time_s: float = 300.0
    accel_turn_on_bias_sigma_mps2: float = 0.02
    gyro_turn_on_bias_sigma_radps: float = 0.002
    scale_factor_sigma: float = 1e-3
    misalignment_sigma_rad: float = 5e-4


IMU_GRADES: dict[str, ImuGrade] = {
    # Paper Table 1 (Xsens MTi, Allan variance); turn-on biases, scale factors, misalignment: our choice,
    # inside the estimator's default priors.
    "mti": ImuGrade("mti", (8e-4, 7.8e-4, 1e-3), (9.5e-4, 9e-4, 1e-3), (4.5181e-4, 3.012e-4, 3.012e-4),
                    (2.259e-4, 2.259e-4, 3.012e-4), 300.0, 0.02, 0.002, 1e-3, 5e-4),
    # A phone / automotive consumer MEMS unit (our choice of typical data-sheet values).
    "consumer": ImuGrade("consumer", (2e-3, 2e-3, 2.5e-3), (2e-3, 2e-3, 2e-3), (1.5e-3, 1.5e-3, 2e-3),
                         (8e-4, 8e-4, 8e-4), 100.0, 0.05, 0.005, 3e-3, 1e-3),
    # A tactical-grade unit (0.1 deg/sqrt(h), 1 deg/h, 25 ug/sqrt(Hz), 10 ug).
    "tactical": ImuGrade("tactical", (2.5e-4, 2.5e-4, 2.5e-4), (2.9e-5, 2.9e-5, 2.9e-5), (1e-4, 1e-4, 1e-4),
                         (4.8e-6, 4.8e-6, 4.8e-6), 1000.0, 1e-3, 1e-5, 1e-4, 1e-4),
}


def get_grade(grade: str | ImuGrade) -> ImuGrade:
    """Look an IMU grade up by name (``"mti"``, ``"consumer"``, ``"tactical"``) or pass one through."""
    if isinstance(grade, ImuGrade):
        return grade
    try:
        return IMU_GRADES[grade]
    except KeyError:
        raise ValueError(f"unknown IMU grade {grade!r}; expected one of {sorted(IMU_GRADES)}") from None


@dataclass
class ImuErrorTruth:
    """The error realisation of one simulated IMU run (for truth files and tests).

    Attributes:
        accel_bias_mps2: total accelerometer bias per sample (n, 3) [m/s^2].
        gyro_bias_radps: total gyroscope bias per sample (n, 3) [rad/s].
        accel_turn_on_mps2, gyro_turn_on_radps: the constant parts (3,).
        accel_matrix, gyro_matrix: (I + M) actually applied (3, 3).
    """

    accel_bias_mps2: np.ndarray
    gyro_bias_radps: np.ndarray
    accel_turn_on_mps2: np.ndarray
    gyro_turn_on_radps: np.ndarray
    accel_matrix: np.ndarray
    gyro_matrix: np.ndarray
    grade: dict = field(default_factory=dict)


def gauss_markov(n: int, dt_s: float, sigma, tau_s: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary first-order Gauss-Markov sequences, exact discretisation.

    Args:
        n: number of samples.
        dt_s: sample interval [s].
        sigma: steady-state standard deviation, scalar or per column (m,).
        tau_s: correlation time [s].
        rng: random generator.

    Returns:
        (n, m) array (m = len(sigma)).
    """
    sigma = np.atleast_1d(np.asarray(sigma, float))
    phi = np.exp(-dt_s / tau_s)
    drive = rng.standard_normal((n, sigma.size)) * (sigma * np.sqrt(1.0 - phi * phi))
    x0 = rng.standard_normal(sigma.size) * sigma
    # lfilter runs the AR(1) recursion in C; zi carries the stationary initial state.
    out = lfilter([1.0], [1.0, -phi], drive, axis=0, zi=(phi * x0)[None, :])[0]
    return out


def gm_allan_variance(tau_s, sigma: float, corr_time_s: float):
    """Analytic Allan variance of a first-order Gauss-Markov process of steady-state sigma [unit^2]."""
    tau = np.asarray(tau_s, float)
    x = tau / corr_time_s
    q = 2.0 * sigma * sigma / corr_time_s
    shape = 3.0 - 4.0 * np.exp(-x) + np.exp(-2.0 * x)
    return q * corr_time_s ** 2 / tau * (1.0 - corr_time_s / (2.0 * tau) * shape)


# Correlation times of the Gauss-Markov bank that imitates flicker (bias-instability) noise: a flat Allan
# deviation from about 5 s to 2000 s.
_FLICKER_TAUS_S = np.logspace(0.0, 3.0, 7)
_FLICKER_CAL_TAUS_S = np.logspace(1.0, 3.0, 41)


def flicker_bank_sigma(level: float) -> float:
    """Per-component sigma of the GM bank whose Allan deviation is flat at ``level`` (geometric mean)."""
    unit = sum(gm_allan_variance(_FLICKER_CAL_TAUS_S, 1.0, t) for t in _FLICKER_TAUS_S)
    return float(level / np.sqrt(np.exp(np.mean(np.log(unit)))))


def flicker_bias(n: int, dt_s: float, bias_instability, rng: np.random.Generator) -> np.ndarray:
    """Bias-instability noise with an Allan deviation floor at 0.664 B (the Table 1 reading), (n, m).

    Realised as a bank of Gauss-Markov processes with log-spaced correlation times (1 s to 1000 s), the
    usual finite-dimensional approximation of flicker noise.
    """
    b = np.atleast_1d(np.asarray(bias_instability, float))
    sig = flicker_bank_sigma(1.0) * 0.664 * b
    out = np.zeros((n, b.size))
    for t in _FLICKER_TAUS_S:
        out += gauss_markov(n, dt_s, sig, float(t), rng)
    return out


def _error_matrix(rng: np.random.Generator, scale_sigma: float, misalign_sigma: float) -> np.ndarray:
    m = rng.standard_normal((3, 3)) * misalign_sigma
    m[np.diag_indices(3)] = rng.standard_normal(3) * scale_sigma
    return np.eye(3) + m


def corrupt_imu(true_accel_mps2: np.ndarray, true_gyro_radps: np.ndarray, rate_hz: float, grade: str | ImuGrade,
                rng: np.random.Generator, zero_noise: bool = False,
                bias_model: str = "gauss-markov") -> tuple[np.ndarray, np.ndarray, ImuErrorTruth]:
    """Apply the IMU error model to true specific force and angular rate.

    Args:
        true_accel_mps2: (n, 3) true specific force in the body frame [m/s^2].
        true_gyro_radps: (n, 3) true angular rate w.r.t. inertial space in the body frame [rad/s].
        rate_hz: sampling rate [Hz].
        grade: IMU grade name or parameters.
        rng: random generator (consumed in a fixed order, so a seed gives one realisation).
        zero_noise: return the true values (no errors at all).
        bias_model: ``"gauss-markov"`` (paper Eq. 11/16: steady-state sigma B, correlation time Tc; what the
            estimator assumes) or ``"flicker"`` (Allan floor at 0.664 B, as Table 1 was read; see
            :func:`flicker_bias`).

    Returns:
        (measured accel (n, 3), measured gyro (n, 3), error realisation).
    """
    g = get_grade(grade)
    n = len(true_accel_mps2)
    dt = 1.0 / rate_hz
    if zero_noise:
        z = np.zeros((n, 3))
        truth = ImuErrorTruth(z, z.copy(), np.zeros(3), np.zeros(3), np.eye(3), np.eye(3), asdict(g))
        return np.array(true_accel_mps2, float), np.array(true_gyro_radps, float), truth
    ma = _error_matrix(rng, g.scale_factor_sigma, g.misalignment_sigma_rad)
    mg = _error_matrix(rng, g.scale_factor_sigma, g.misalignment_sigma_rad)
    ba0 = rng.standard_normal(3) * g.accel_turn_on_bias_sigma_mps2
    bg0 = rng.standard_normal(3) * g.gyro_turn_on_bias_sigma_radps
    if bias_model == "gauss-markov":
        ba = ba0 + gauss_markov(n, dt, g.accel_bias_instability, g.bias_correlation_time_s, rng)
        bg = bg0 + gauss_markov(n, dt, g.gyro_bias_instability, g.bias_correlation_time_s, rng)
    elif bias_model == "flicker":
        ba = ba0 + flicker_bias(n, dt, g.accel_bias_instability, rng)
        bg = bg0 + flicker_bias(n, dt, g.gyro_bias_instability, rng)
    else:
        raise ValueError(f"unknown bias_model {bias_model!r}; expected 'gauss-markov' or 'flicker'")
    wa = rng.standard_normal((n, 3)) * (np.asarray(g.accel_noise_density) * np.sqrt(rate_hz))
    wg = rng.standard_normal((n, 3)) * (np.asarray(g.gyro_noise_density) * np.sqrt(rate_hz))
    acc = ba + np.asarray(true_accel_mps2, float) @ ma.T + wa
    gyr = bg + np.asarray(true_gyro_radps, float) @ mg.T + wg
    return acc, gyr, ImuErrorTruth(ba, bg, ba0, bg0, ma, mg, asdict(g))


def write_imu_csv(path, t_gps_s: np.ndarray, accel_mps2: np.ndarray, gyro_radps: np.ndarray) -> Path:
    """Write the IMU CSV of the default ``[imu_format]`` (header ``t_gps_s,ax_mps2,...,gz_radps``, body FRD).

    Times with 1e-4 s resolution, specific force to 1e-7 m/s^2 and rates to 1e-9 rad/s (well below the
    noise of any grade simulated).
    """
    path = Path(path)
    data = np.column_stack([t_gps_s, accel_mps2, gyro_radps])
    np.savetxt(path, data, fmt=["%.4f"] + ["%.7f"] * 3 + ["%.9f"] * 3, delimiter=",", header=IMU_CSV_HEADER,
               comments="")
    return path


def normal_gravity_mps2(lat_rad: float, h_m: float) -> float:
    """WGS-84 normal gravity (Somigliana) with the free-air height correction [m/s^2]."""
    s2 = np.sin(lat_rad) ** 2
    g0 = 9.7803253359 * (1 + 0.00193185265241 * s2) / np.sqrt(1 - 0.00669437999013 * s2)
    return float(g0 * (1 - 2 * h_m / 6378137.0 * (1 + 1 / 298.257223563 + 0.00344978600308 - 2 / 298.257223563 * s2)
                       + 3 * h_m * h_m / 6378137.0 ** 2))


def overlapping_adev(rate_samples, rate_hz: float, taus_s) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of rate-type samples (allantools' ``oadev`` with ``data_type="freq"``).

    Args:
        rate_samples: (n,) samples (e.g. a static accelerometer axis) [unit].
        rate_hz: sampling rate [Hz].
        taus_s: wanted cluster times [s] (rounded to whole samples, duplicates dropped).

    Returns:
        (cluster times [s], Allan deviation [unit]).
    """
    y = np.asarray(rate_samples, float)
    x = np.concatenate([[0.0], np.cumsum(y)]) / rate_hz
    n = len(x)
    ms = np.unique(np.round(np.asarray(taus_s, float) * rate_hz).astype(int))
    ms = ms[(ms >= 1) & (2 * ms < n)]
    out = np.empty(len(ms))
    for i, m in enumerate(ms):
        d = x[2 * m:] - 2.0 * x[m:n - m] + x[:n - 2 * m]
        tau = m / rate_hz
        out[i] = np.sqrt(np.sum(d * d) / (2.0 * tau * tau * len(d)))
    return ms / rate_hz, out
