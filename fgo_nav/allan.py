"""``fgo-nav allan``: noise parameters of a static IMU log from its overlapping Allan deviation (paper section
3.1, Table 1, Figures 3-4).

Per axis (accelerometer x, y, z [m/s^2]; gyroscope x, y, z [rad/s]) the overlapping Allan deviation
sigma(tau) is computed with ``allantools.oadev`` at log-spaced cluster times, and read as the paper does:

* **N** (white noise: velocity / angle random walk) is the value at tau = 1 s of the line of slope -1/2 fitted
  to the short cluster times: accelerometers [m/s^2/sqrt(Hz)] = [m/s/sqrt(s)], gyroscopes [rad/s/sqrt(Hz)].
* **B** (bias instability) from the flat part: B = (flat minimum of sigma) / 0.664; the correlation time Tc is
  the cluster time at that minimum.

A noisy curve makes both readings biased (the minimum of noisy points is too low, and white noise still lifts
the floor), so the readings come from a fit of the Allan variance over the reliable cluster times
(tau <= duration / ``max_tau_fraction``), weighted by allantools' error bars in the log domain::

    flicker:       sigma^2(tau) = N^2 / tau + (0.664 B)^2                    (a flat floor, Table 1's reading)
    Gauss-Markov:  sigma^2(tau) = N^2 / tau + AVAR_GM(tau; B, Tc)            (steady-state sigma B, time Tc)

The model with the smaller weighted residual is reported. For the flicker model, ``tau_min_s`` and Tc are the
cluster time of the minimum of the measured curve beyond the white-noise region; for a Gauss-Markov bias the
curve has no flat floor but a bump (top 0.617 B near 1.9 Tc, see :mod:`fgo_nav.sim.imu_model`), and the fit
gives B and Tc directly. The raw reading ``min(sigma)/0.664`` is kept as ``b_min_reading``.

Outputs: the paper's Table 1 layout (printed), ``allan_gyro.png`` and ``allan_accel.png`` (Figures 3 and 4),
``imu_noise.toml`` (an ``[imu]`` section for a campaign configuration) and ``allan.json``.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import FgoNavError, InputFileError
from .records import ImuData

log = logging.getLogger(__name__)

FLAT_FACTOR = 0.664   # minimum of the Allan deviation of flicker (bias-instability) noise, in units of B
AXES = ("x", "y", "z")


@dataclass
class AxisNoise:
    """Noise parameters of one sensor axis.

    Attributes:
        sensor: ``accel`` or ``gyro``.
        axis: ``x``, ``y`` or ``z``.
        n_white: N, white-noise density at tau = 1 s [m/s^2/sqrt(Hz) or rad/s/sqrt(Hz)].
        b_instability: B [m/s^2 or rad/s].
        corr_time_s: Tc [s].
        adev_min: the flat level 0.664 B that was read [m/s^2 or rad/s] (Table 1's "0.664" row).
        tau_min_s: cluster time of the minimum of the measured deviation (beyond the white-noise region) [s].
        b_min_reading: the raw reading min(sigma) / 0.664 [m/s^2 or rad/s].
        bias_model: ``flicker`` or ``gauss-markov`` (the better fit).
        adev_1s: measured deviation at tau = 1 s [same unit as N].
    """

    sensor: str
    axis: str
    n_white: float
    b_instability: float
    corr_time_s: float
    adev_min: float
    tau_min_s: float
    b_min_reading: float
    bias_model: str
    adev_1s: float


@dataclass
class AllanCurve:
    """An Allan deviation curve: cluster times [s], deviation and its 1-sigma error [unit of the data]."""

    tau_s: np.ndarray
    adev: np.ndarray
    adev_err: np.ndarray
    duration_s: float = 0.0


def allan_deviation(x: np.ndarray, rate_hz: float, n_taus: int = 80, max_tau_s: float | None = None) -> AllanCurve:
    """Overlapping Allan deviation of a rate signal (allantools ``oadev``, ``data_type="freq"``).

    Args:
        x: samples (n,) [unit], e.g. specific force or angular rate.
        rate_hz: sampling rate [Hz].
        n_taus: number of log-spaced cluster times.
        max_tau_s: largest cluster time (default: a quarter of the duration).
    """
    try:
        import allantools
    except ImportError:
        raise FgoNavError("the Allan analysis needs the allantools package: pip install allantools") from None

    x = np.asarray(x, float)
    dur = len(x) / rate_hz
    hi = max_tau_s if max_tau_s is not None else dur / 4.0
    taus = np.unique(np.round(np.logspace(0.0, np.log10(max(hi * rate_hz, 2.0)), n_taus)).astype(int)) / rate_hz
    t, ad, ade, _ = allantools.oadev(x, rate=rate_hz, data_type="freq", taus=taus)
    ok = np.isfinite(ad) & (ad > 0)
    return AllanCurve(np.asarray(t)[ok], np.asarray(ad)[ok], np.asarray(ade)[ok], dur)


def _gm_avar(tau, b, tc):
    from .sim.imu_model import gm_allan_variance

    return gm_allan_variance(tau, b, tc)


def _fit(curve: AllanCurve, model: str, n0: float, b0: float, tau_max_s: float):
    from scipy.optimize import least_squares

    sel = curve.tau_s <= tau_max_s
    tau, ad = curve.tau_s[sel], curve.adev[sel]
    # Overlapping estimates are strongly correlated, so allantools' error bars (sigma / sqrt(number of
    # overlapping terms)) are far too small at long tau; the non-overlapping cluster count K = T / tau gives
    # the usual conservative relative error 1 / sqrt(2 (K - 1)) of the deviation, twice that for log(variance).
    k = np.maximum(curve.duration_s / tau, 2.0)
    sig = np.maximum(2.0 / np.sqrt(2.0 * (k - 1.0)), 0.005)
    y = np.log(ad * ad)

    if model == "flicker":
        def f(p):
            n, fl = np.exp(p)
            return (np.log(n * n / tau + fl * fl) - y) / sig

        p0 = np.log([n0, FLAT_FACTOR * b0])
    else:
        def f(p):
            n, b, tc = np.exp(p)
            return (np.log(n * n / tau + _gm_avar(tau, b, tc)) - y) / sig

        p0 = np.log([n0, b0, max(tau_max_s / 4.0, 1.0)])
    r = least_squares(f, p0, method="lm" if len(tau) > len(p0) else "trf")
    return np.exp(r.x), float(np.sum(r.fun ** 2)), len(tau) - len(p0)


def analyse_axis(x: np.ndarray, rate_hz: float, sensor: str = "accel", axis: str = "x",
                 max_tau_fraction: float = 10.0, curve: AllanCurve | None = None) -> tuple[AxisNoise, AllanCurve]:
    """Allan deviation and noise parameters of one axis (see the module docstring).

    Args:
        x: samples [m/s^2 or rad/s].
        rate_hz: sampling rate [Hz].
        max_tau_fraction: the fit uses cluster times up to duration / this (longer ones have too few clusters).

    Raises:
        FgoNavError: too short a record (under 100 s).
    """
    dur = len(x) / rate_hz
    if dur < 100.0:
        raise FgoNavError(f"an Allan analysis needs a static record of at least 100 s (better 2 h); got {dur:.0f} s")
    c = curve if curve is not None else allan_deviation(x, rate_hz)
    tau_fit = dur / max_tau_fraction
    # white noise from the -1/2 slope region: the cluster times up to 1 s (at least the first 4 points)
    short = c.tau_s <= max(1.0, c.tau_s[min(3, len(c.tau_s) - 1)])
    n_line = float(np.exp(np.mean(np.log(c.adev[short]) + 0.5 * np.log(c.tau_s[short]))))
    adev_1s = float(np.exp(np.interp(0.0, np.log(c.tau_s), np.log(c.adev))))
    # the measured minimum beyond the white-noise region
    beyond = (c.tau_s >= 1.0) & (c.tau_s <= tau_fit)
    if not beyond.any():
        beyond = c.tau_s <= tau_fit
    i_min = np.flatnonzero(beyond)[np.argmin(c.adev[beyond])]
    adev_min_meas, tau_min = float(c.adev[i_min]), float(c.tau_s[i_min])
    b0 = adev_min_meas / FLAT_FACTOR
    (n_f, fl), chi_f, dof_f = _fit(c, "flicker", n_line, b0, tau_fit)
    (n_g, b_g, tc_g), chi_g, dof_g = _fit(c, "gauss-markov", n_line, b0, tau_fit)
    # Gauss-Markov has one parameter more and bends to the ripples of a flicker floor (reduced chi-square
    # better by up to 1.5x on simulated flicker noise); a Gauss-Markov bias improves it by 2x to 20x.
    if chi_g / max(dof_g, 1) < 0.5 * chi_f / max(dof_f, 1) and tc_g < 10.0 * tau_fit:
        res = AxisNoise(sensor, axis, float(n_g), float(b_g), float(tc_g), float(0.617 * b_g), tau_min,
                        adev_min_meas / FLAT_FACTOR, "gauss-markov", adev_1s)
    else:
        res = AxisNoise(sensor, axis, float(n_f), float(fl / FLAT_FACTOR), tau_min, float(fl), tau_min,
                        adev_min_meas / FLAT_FACTOR, "flicker", adev_1s)
    log.debug("%s %s: N %.3e (line %.3e), B %.3e, Tc %.0f s, model %s (chi2/dof flicker %.2f, GM %.2f)",
              sensor, axis, res.n_white, n_line, res.b_instability, res.corr_time_s, res.bias_model,
              chi_f / max(dof_f, 1), chi_g / max(dof_g, 1))
    return res, c


@dataclass
class AllanResult:
    """All six axes: ``accel`` and ``gyro`` lists (x, y, z) and the curves, keyed ``"accel x"`` etc."""

    accel: list[AxisNoise]
    gyro: list[AxisNoise]
    curves: dict
    rate_hz: float
    duration_s: float
    path: str = ""
    warnings: list = field(default_factory=list)

    def imu_section(self) -> dict:
        """The ``[imu]`` keys of :class:`fgo_nav.config.ImuConfig` that the analysis determines."""
        tcs = [a.corr_time_s for a in self.accel + self.gyro if math.isfinite(a.corr_time_s)]
        return {
            "accel_noise_density": [a.n_white for a in self.accel],
            "gyro_noise_density": [g.n_white for g in self.gyro],
            "accel_bias_instability": [a.b_instability for a in self.accel],
            "gyro_bias_instability": [g.b_instability for g in self.gyro],
            "bias_correlation_time_s": float(np.median(tcs)) if tcs else 300.0,
        }


def analyse_imu(imu: ImuData, max_tau_fraction: float = 10.0) -> AllanResult:
    """Allan analysis of the six axes of a static IMU log.

    Raises:
        InputFileError: irregular sampling (gaps) that an Allan analysis cannot use.
        FgoNavError: a record shorter than 100 s.
    """
    t = np.asarray(imu.t_gps_s, float)
    if len(t) < 10:
        raise InputFileError(imu.path or "IMU", f"only {len(t)} samples: an Allan analysis needs a long static log")
    dt = np.diff(t)
    dt_med = float(np.median(dt))
    if dt_med <= 0:
        raise InputFileError(imu.path or "IMU", "time stamps do not increase")
    gaps = np.flatnonzero(dt > 1.5 * dt_med)
    # a few dropped samples do not matter; long or frequent gaps would mix unrelated clusters
    if len(gaps) > 0.001 * len(dt) or (len(gaps) and dt.max() > max(10.0 * dt_med, 0.5)):
        raise InputFileError(imu.path or "IMU", f"{len(gaps)} gaps in the sampling (longest {dt.max():.3f} s at "
                                                f"{t[gaps[np.argmax(dt[gaps])]]:.3f} s): the Allan deviation needs "
                                                f"evenly spaced samples")
    rate = 1.0 / dt_med
    warnings = _static_warnings(imu, rate)
    for w in warnings:
        log.warning("%s: %s", imu.path or "IMU", w)
    accel, gyro, curves = [], [], {}
    for k, ax in enumerate(AXES):
        a, ca = analyse_axis(imu.accel_mps2[:, k], rate, "accel", ax, max_tau_fraction)
        g, cg = analyse_axis(imu.gyro_radps[:, k], rate, "gyro", ax, max_tau_fraction)
        accel.append(a)
        gyro.append(g)
        curves[f"accel {ax}"] = ca
        curves[f"gyro {ax}"] = cg
    return AllanResult(accel, gyro, curves, rate, float(t[-1] - t[0]), imu.path, warnings)


def _static_warnings(imu: ImuData, rate_hz: float) -> list[str]:
    """Signs that the log is not a static record: an Allan analysis of a moving IMU measures the motion."""
    out = []
    m = max(int(round(rate_hz)), 1)
    n = (len(imu.t_gps_s) // m) * m
    if n < 2 * m:
        return out
    g1 = imu.gyro_radps[:n].reshape(-1, m, 3).mean(axis=1)
    a1 = imu.accel_mps2[:n].reshape(-1, m, 3).mean(axis=1)
    # 1-s means of a static MEMS unit wander by well under 0.01 rad/s and 0.05 m/s^2 (bias instability)
    if np.max(np.ptp(g1, axis=0)) > 0.02:
        out.append(f"the 1-s mean angular rate varies by {np.max(np.ptp(g1, axis=0)):.3f} rad/s: the IMU does not "
                   f"look static, and the Allan deviation then measures the motion")
    if np.max(np.ptp(a1, axis=0)) > 0.2:
        out.append(f"the 1-s mean specific force varies by {np.max(np.ptp(a1, axis=0)):.2f} m/s^2 on one axis: the "
                   f"IMU does not look static")
    dur = len(imu.t_gps_s) / rate_hz
    if dur < 3600.0:
        out.append(f"only {dur / 60:.0f} min of data: B and Tc need hours (the paper's reading uses cluster times up "
                   f"to about a tenth of the record)")
    return out


def format_table1(res: AllanResult) -> str:
    """The paper's Table 1 layout: rows Tc, 0.664 (the flat level), B, N; columns accelerometer x, y, z and
    gyroscope x, y, z (SI units: m/s^2, rad/s; N in m/s^2/sqrt(Hz) and rad/s/sqrt(Hz))."""
    cols = res.accel + res.gyro
    w = 11
    lines = [f"{'IMU':<8s}" + f"{'Accelerometer':^{3 * w}s}" + f"{'Gyroscope':^{3 * w}s}",
             f"{'':<8s}" + "".join(f"{a.axis:>{w}s}" for a in cols)]
    lines.append(f"{'Tc (s)':<8s}" + "".join(f"{a.corr_time_s:>{w}.0f}" for a in cols))
    lines.append(f"{'0.664':<8s}" + "".join(f"{a.adev_min:>{w}.3e}" for a in cols))
    lines.append(f"{'B':<8s}" + "".join(f"{a.b_instability:>{w}.4e}" for a in cols))
    lines.append(f"{'N':<8s}" + "".join(f"{a.n_white:>{w}.3e}" for a in cols))
    lines.append(f"(bias model fitted: {', '.join(f'{a.sensor} {a.axis} {a.bias_model}' for a in cols)}; "
                 f"{res.duration_s / 3600:.2f} h at {res.rate_hz:.0f} Hz)")
    return "\n".join(lines)


def imu_noise_toml(res: AllanResult, source: str = "") -> str:
    """``imu_noise.toml``: an ``[imu]`` section (paste it into a campaign configuration, or load it as one)."""
    sec = res.imu_section()

    def arr(v):
        return "[" + ", ".join(f"{x:.4e}" for x in v) + "]"

    lines = [f"# IMU noise from an Allan analysis of {source or res.path or 'a static log'} "
             f"({res.duration_s / 3600:.2f} h at {res.rate_hz:.0f} Hz), written by fgo-nav allan",
             "[imu]",
             f"accel_noise_density = {arr(sec['accel_noise_density'])}  # m/s^2/sqrt(Hz)",
             f"gyro_noise_density = {arr(sec['gyro_noise_density'])}  # rad/s/sqrt(Hz)",
             f"accel_bias_instability = {arr(sec['accel_bias_instability'])}  # m/s^2",
             f"gyro_bias_instability = {arr(sec['gyro_bias_instability'])}  # rad/s",
             f"bias_correlation_time_s = {sec['bias_correlation_time_s']:.1f}"]
    return "\n".join(lines) + "\n"


def plot_allan(res: AllanResult, sensor: str, path) -> Path:
    """Figure 3 (gyro) / 4 (accel): the Allan deviation of x, y, z with the N line and the B level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params = res.accel if sensor == "accel" else res.gyro
    unit = "m/s^2" if sensor == "accel" else "rad/s"
    fig, ax = plt.subplots(figsize=(7.5, 5))
    colours = ("tab:blue", "tab:orange", "tab:green")
    for p, col in zip(params, colours):
        c = res.curves[f"{sensor} {p.axis}"]
        ax.loglog(c.tau_s, c.adev, "-", color=col, lw=1.4,
                  label=f"{p.axis}: N {p.n_white:.2e}, B {p.b_instability:.2e}")
        ax.fill_between(c.tau_s, c.adev - c.adev_err, c.adev + c.adev_err, color=col, alpha=0.15, lw=0)
        ax.loglog(c.tau_s, p.n_white / np.sqrt(c.tau_s), ":", color=col, lw=0.9)
        ax.axhline(p.adev_min, color=col, ls="--", lw=0.8)
        ax.plot([1.0], [p.n_white], "o", color=col, ms=5)
        ax.plot([p.tau_min_s], [p.b_min_reading * FLAT_FACTOR], "s", color=col, ms=5)  # the measured minimum
    ax.set_xlabel("cluster time tau [s]")
    ax.set_ylabel(f"Allan deviation [{unit}]")
    name = "accelerometer" if sensor == "accel" else "gyroscope"
    ax.set_title(f"Allan deviation of the {name} noise ({res.duration_s / 3600:.2f} h at {res.rate_hz:.0f} Hz)\n"
                 "dotted: slope -1/2 (N at 1 s), dashed: fitted flat level 0.664 B, squares: measured minimum")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_outputs(res: AllanResult, out_dir) -> list[Path]:
    """``imu_noise.toml``, ``allan.json``, ``allan_gyro.png``, ``allan_accel.png`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "imu_noise.toml", out / "allan.json"]
    files[0].write_text(imu_noise_toml(res), encoding="utf-8")
    doc = {"path": res.path, "rate_hz": res.rate_hz, "duration_s": res.duration_s, "warnings": res.warnings,
           "axes": [asdict(a) for a in res.accel + res.gyro], "imu": res.imu_section(),
           "curves": {k: {"tau_s": c.tau_s.tolist(), "adev": c.adev.tolist(), "adev_err": c.adev_err.tolist()}
                      for k, c in res.curves.items()}}
    files[1].write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    files.append(plot_allan(res, "gyro", out / "allan_gyro.png"))
    files.append(plot_allan(res, "accel", out / "allan_accel.png"))
    return files


def cmd_allan(args) -> int:
    """``fgo-nav allan IMU_FILE [--config CONFIG] [--out DIR]``."""
    from .config import ImuFormat, load_config
    from .io.imu import read_imu

    fmt = load_config(args.config, check_files=False).imu_format if args.config else ImuFormat()
    imu = read_imu(args.imu_file, fmt, t_ref_gps_s=None)
    res = analyse_imu(imu)
    out = args.out or Path(f"allan_{Path(args.imu_file).name.split('.')[0]}")
    files = write_outputs(res, out)
    print(format_table1(res))
    print(f"[imu] section for a configuration: {files[0]}; plots {files[2].name}, {files[3].name} in "
          f"{Path(out).resolve()}")
    return 0


def add_allan_parser(sub) -> None:
    """Register ``allan`` on the CLI's subparsers."""
    a = sub.add_parser("allan", help="Allan deviation of a static IMU log: N, B, correlation time, plots")
    a.add_argument("imu_file", type=Path)
    a.add_argument("--config", type=Path, default=None,
                   help="a campaign configuration whose [imu_format] describes the file (default: the simulator's "
                        "CSV, header t_gps_s,ax_mps2,...)")
    a.add_argument("--out", type=Path, default=None, help="output folder (default: ./allan_<file name>)")
    a.set_defaults(func=cmd_allan)
