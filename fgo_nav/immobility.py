"""Immobility (stop) detection for ZUPT/ZARU, paper section 4.5.1 a).

The vehicle is declared stationary at a GNSS epoch when, over the window ``T_imm`` ending at that epoch,
every velocity estimate is below 0.5 m/s AND the standard deviation of the measured specific force is below
``3 sigma_acc0`` (``sigma_acc0`` learned on a known-static stretch), optionally confirmed by a Doppler
speed below 0.2 m/s.

Both window tests pass while the car creeps at a few cm/s at the ends of a stop (a smooth arrival or start
keeps the specific-force std at its static level, and no velocity estimate resolves 0.01 m/s); the ends of
each detected stop are then trimmed by the velocity that the integrated specific force shows relative to
the neighbouring epochs of the same stop (:class:`EdgeTester`, :func:`trim_stop_edges`).

The window is trailing, ``[t - T_imm, t)``: at an arrival it holds the last of the deceleration, but in the
default ``"norm"`` mode a horizontal acceleration ``a`` changes ``|f|`` by only ``a^2 / 2g`` (0.3 m/s^2: 5 mm/s^2),
so the std stays at its static level; at a departure the window is before the first motion. Neither the
Doppler speed (stop epochs: median 0.025 m/s, p95 0.059) nor the gyro std resolves the last mm/s of creep
(the same distributions at static and creeping epochs of ten simulated suburban campaigns): the creep test
does, down to about 2-3 mm/s (1-sigma about 0.6 mm/s with a 100 Hz MEMS IMU).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .records import ImuData

log = logging.getLogger(__name__)

ACC_STD_MODES = ("norm", "axis")
EDGE_METHODS = ("mean", "median")


@dataclass(frozen=True)
class ImmobilityParams:
    """Immobility detector settings.

    Attributes:
        window_s: ``T_imm``, the window ending at the epoch over which both tests must hold [s].
        speed_threshold_mps: every velocity estimate in the window must be below this [m/s] (paper 0.5).
        acc_std_factor: the specific-force std must be below ``acc_std_factor * sigma_acc0`` (paper 3).
        sigma_acc0_mps2: static specific-force std (from :func:`learn_sigma_acc0`); None uses
            ``default_sigma_acc0_mps2``.
        default_sigma_acc0_mps2: fallback for ``sigma_acc0`` [m/s^2] (a MEMS IMU in a car with the engine on).
        acc_std_mode: ``"norm"`` (std of |f|) or ``"axis"`` (std of each axis, all must pass).
        use_doppler: require the Doppler speed (when given and finite) to be below the next threshold.
        doppler_speed_threshold_mps: Doppler confirmation threshold [m/s].
        min_samples_fraction: a window with fewer IMU samples than this fraction of the expected number
            (from the median sample interval) is not declared stationary.
        edge_trim: refine both ends of every detected stop with :func:`trim_stop_edges` (the window tests
            pass while the car creeps at a few cm/s at the ends of a stop: a smooth start or arrival keeps
            the specific-force std at its static level, but the integrated specific force shows the speed).
        edge_ref_epochs, edge_max_epochs, edge_k_sigma, edge_floor_mps: its settings (reference epochs,
            most epochs trimmed per end, threshold in sigmas of the integrated accelerometer noise, least
            velocity difference that counts as moving [m/s]; 1 mm/s, the simulated truth's stop speed).
        edge_method: ``"mean"`` (default) or ``"median"`` (the earlier test, whose floor was 3 mm/s), see
            :class:`EdgeTester`.
        edge_span_epochs: ``"mean"`` test: the velocity at the epoch is compared with the mean velocity
            over the span to its ``edge_span_epochs``-th nearest reference epoch (1: the next epoch inward;
            the shorter span has the lower noise, sqrt(L/3); creep right after an arrival or before a
            departure lowers the difference by about a quarter of its duration in s, i.e. ~10 %).
        start_forward_window: an epoch whose window would begin before the first IMU sample (the first
            epoch of a log that starts with it) is tested on the window [t, t + window_s) that follows it
            instead of being declared moving; online users apply its ZUPT late (the creep test at the
            arrival end of a stop defers the first epochs anyway).
        departure_hysteresis: online (:class:`StopEdgeTracker`): a stop ends only when two consecutive epochs
            fail the departure creep test; a single failure is re-flagged one epoch late.
    """

    window_s: float = 1.0
    speed_threshold_mps: float = 0.5
    acc_std_factor: float = 3.0
    sigma_acc0_mps2: float | None = None
    default_sigma_acc0_mps2: float = 0.02
    acc_std_mode: str = "norm"
    use_doppler: bool = True
    doppler_speed_threshold_mps: float = 0.2
    min_samples_fraction: float = 0.5
    edge_trim: bool = True
    edge_ref_epochs: int = 3
    edge_max_epochs: int = 5
    edge_k_sigma: float = 4.0
    edge_floor_mps: float = 0.001
    edge_method: str = "mean"
    edge_span_epochs: int = 1
    start_forward_window: bool = True
    departure_hysteresis: bool = True

    def __post_init__(self):
        if self.acc_std_mode not in ACC_STD_MODES:
            raise ValueError(f"acc_std_mode must be one of {ACC_STD_MODES}, got {self.acc_std_mode!r}")
        if self.window_s <= 0:
            raise ValueError(f"window_s must be positive, got {self.window_s}")
        if self.edge_method not in EDGE_METHODS:
            raise ValueError(f"edge_method must be one of {EDGE_METHODS}, got {self.edge_method!r}")


def _signal(imu: ImuData, mode: str) -> np.ndarray:
    """(n, m) signal whose std is tested: |f| (m=1) or the three axes; centred to keep sums accurate."""
    f = np.asarray(imu.accel_mps2, float)
    x = np.linalg.norm(f, axis=1)[:, None] if mode == "norm" else f
    return x - np.median(x, axis=0)


def learn_sigma_acc0(imu: ImuData, t0: float, t1: float, mode: str = "norm") -> float:
    """Static specific-force std ``sigma_acc0`` [m/s^2] from a stretch [t0, t1] known to be static.

    Args:
        imu: IMU samples.
        t0, t1: the static stretch [s, GPST].
        mode: ``"norm"`` (std of |f|) or ``"axis"`` (largest per-axis std).

    Raises:
        ValueError: fewer than 10 samples in the stretch.
    """
    if mode not in ACC_STD_MODES:
        raise ValueError(f"mode must be one of {ACC_STD_MODES}, got {mode!r}")
    t = np.asarray(imu.t_gps_s, float)
    sel = (t >= t0) & (t <= t1)
    if sel.sum() < 10:
        raise ValueError(f"need at least 10 IMU samples in [{t0}, {t1}], got {int(sel.sum())}")
    x = _signal(ImuData(t[sel], imu.accel_mps2[sel], imu.gyro_radps[sel]), mode)
    return float(np.max(np.std(x, axis=0, ddof=1)))


class WindowAccStd:
    """Std of the specific force over [t - window, t) at any epoch time, from cumulative sums computed once per log.

    Sample i holds over [t_i, t_i+1): the window takes the samples measured before the epoch. Built once and
    queried epoch by epoch (the graph's constraint provider) or for all epochs at once (:func:`window_acc_std`).
    """

    def __init__(self, imu: ImuData, window_s: float, mode: str = "norm"):
        self.imu, self.window_s = imu, float(window_s)
        self.t = np.asarray(imu.t_gps_s, float)
        x = _signal(imu, mode)
        self.c1 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
        self.c2 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x * x, axis=0)])

    def __call__(self, epoch_times_gps_s):
        """(std (n_epochs, m) [m/s^2], number of samples (n_epochs,)); std NaN with fewer than 2 samples."""
        te = np.atleast_1d(np.asarray(epoch_times_gps_s, float))
        i1 = np.searchsorted(self.t, te, side="left")
        i0 = np.searchsorted(self.t, te - self.window_s, side="left")
        n = (i1 - i0).astype(float)
        with np.errstate(invalid="ignore", divide="ignore"):
            s1 = self.c1[i1] - self.c1[i0]
            s2 = self.c2[i1] - self.c2[i0]
            var = (s2 - s1 * s1 / n[:, None]) / (n[:, None] - 1.0)
            std = np.sqrt(np.maximum(var, 0.0))
        std[n < 2] = np.nan
        return std, i1 - i0


def window_end_times(t_imu_first_s: float, epoch_times_gps_s, params: ImmobilityParams) -> np.ndarray:
    """End times of the specific-force window of each epoch: the epoch itself, or ``t + window_s`` (the
    window that follows it) for an epoch whose window would begin before the first IMU sample, when
    ``params.start_forward_window``."""
    te = np.atleast_1d(np.asarray(epoch_times_gps_s, float))
    if not params.start_forward_window:
        return te
    return np.where(te - params.window_s < t_imu_first_s, te + params.window_s, te)


def window_acc_std(imu: ImuData, epoch_times_gps_s, window_s: float, mode: str = "norm"):
    """Std of the specific force of the samples in [t - window, t) for each epoch time, vectorised with cumulative sums.

    Returns:
        (std (n_epochs, m) [m/s^2], number of samples (n_epochs,)); std NaN with fewer than 2 samples.
    """
    return WindowAccStd(imu, window_s, mode)(epoch_times_gps_s)


def _window_all_below(times: np.ndarray, values: np.ndarray, threshold: float, window_s: float) -> np.ndarray:
    """Per epoch: every finite value at epochs in (t - window, t] is below threshold (NaN = no estimate)."""
    bad = np.isfinite(values) & (np.abs(values) >= threshold)
    cb = np.concatenate([[0], np.cumsum(bad)])
    i1 = np.searchsorted(times, times, side="right")
    i0 = np.searchsorted(times, times - window_s, side="right")
    # the epoch itself is always in its window, even when the window is shorter than the epoch interval
    i0 = np.minimum(i0, i1 - 1)
    return (cb[i1] - cb[i0]) == 0


def detect_stationary(imu: ImuData, epoch_times_gps_s, speeds_mps=None, params: ImmobilityParams | None = None,
                      doppler_speeds_mps=None) -> np.ndarray:
    """Per-epoch stationary flags.

    Args:
        imu: IMU samples (body frame; the std test does not depend on the frame in ``"norm"`` mode).
        epoch_times_gps_s: GNSS epoch times (n,) [s], increasing.
        speeds_mps: velocity estimates (n,) [m/s] at the epochs (INS, GNSS, filter); NaN = no estimate,
            None = velocity test skipped.
        params: :class:`ImmobilityParams`.
        doppler_speeds_mps: Doppler-derived speeds (n,) [m/s] for the optional confirmation; NaN = none.

    Returns:
        bool array (n,).
    """
    p = params or ImmobilityParams()
    te = np.asarray(epoch_times_gps_s, float)
    if te.ndim != 1 or (te.size > 1 and np.any(np.diff(te) <= 0)):
        raise ValueError("epoch_times_gps_s must be a strictly increasing 1-D array")
    sigma0 = p.sigma_acc0_mps2 if p.sigma_acc0_mps2 is not None else p.default_sigma_acc0_mps2
    t_imu = np.asarray(imu.t_gps_s, float)
    t_win = window_end_times(t_imu[0], te, p) if t_imu.size else te
    std, n = window_acc_std(imu, t_win, p.window_s, p.acc_std_mode)
    dt_imu = float(np.median(np.diff(t_imu))) if t_imu.size > 1 else np.inf
    enough = n >= max(2, p.min_samples_fraction * p.window_s / dt_imu)
    with np.errstate(invalid="ignore"):
        flags = enough & np.all(std < p.acc_std_factor * sigma0, axis=1)
    if speeds_mps is not None:
        s = np.asarray(speeds_mps, float)
        if s.shape != te.shape:
            raise ValueError(f"speeds_mps has shape {s.shape}, expected {te.shape}")
        flags &= _window_all_below(te, s, p.speed_threshold_mps, p.window_s)
    if p.use_doppler and doppler_speeds_mps is not None:
        d = np.asarray(doppler_speeds_mps, float)
        if d.shape != te.shape:
            raise ValueError(f"doppler_speeds_mps has shape {d.shape}, expected {te.shape}")
        with np.errstate(invalid="ignore"):
            flags &= ~(np.isfinite(d) & (np.abs(d) >= p.doppler_speed_threshold_mps))
    if p.edge_trim and flags.any():
        flags = trim_stop_edges(imu, te, flags, p, sigma0)
    return flags


def _integrated_force(imu: ImuData):
    """Closure c(t) = integral of the specific force from the first sample to t (zero-order hold) [m/s]."""
    t = np.asarray(imu.t_gps_s, float)
    f = np.asarray(imu.accel_mps2, float)
    f = f - f[0]  # keeps the cumulative sums small (a constant offset drops out of every difference used)
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2] if t.size > 1 else 0.0))
    C = np.vstack([np.zeros((1, 3)), np.cumsum(f * dt[:, None], axis=0)])

    def c(times):
        times = np.asarray(times, float)
        i = np.clip(np.searchsorted(t, times, side="right") - 1, 0, t.size - 1)
        return C[i] + f[i] * np.clip(times - t[i], 0.0, None)[:, None], times

    return c


class _ForceIntegrals:
    """First and second integrals of the specific force (zero-order hold) and cumulative squared first
    differences of the samples, for the creep test's velocity trace, its mean over a span and its noise."""

    def __init__(self, imu: ImuData):
        t = np.asarray(imu.t_gps_s, float)
        f = np.asarray(imu.accel_mps2, float)
        f = f - f[0]  # keeps the sums small (a constant offset drops out of every difference used)
        dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
        self.t, self.f = t, f
        self.C = np.vstack([np.zeros((1, 3)), np.cumsum(f * dt[:, None], axis=0)])[:-1]   # C at each t_i
        # C is linear between samples, so its integral over a sample interval is exact by the trapezoid rule
        self.D = np.concatenate([np.zeros((1, 3)), np.cumsum(dt[:, None] * self.C + 0.5 * dt[:, None] ** 2 * f,
                                                            axis=0)])[:-1]
        df2 = np.diff(f, axis=0) ** 2
        self.Q = np.vstack([np.zeros((1, 3)), np.cumsum(df2, axis=0)])  # Q[i] = sum of the first i squared diffs

    def _idx(self, times):
        times = np.atleast_1d(np.asarray(times, float))
        i = np.clip(np.searchsorted(self.t, times, side="right") - 1, 0, self.t.size - 1)
        return i, np.clip(times - self.t[i], 0.0, None)[:, None]

    def first(self, times) -> np.ndarray:
        """Integral of f from the first sample to each time (n, 3) [m/s]."""
        i, tau = self._idx(times)
        return self.C[i] + self.f[i] * tau

    def second(self, times) -> np.ndarray:
        """Integral of :meth:`first` from the first sample to each time (n, 3) [m]."""
        i, tau = self._idx(times)
        return self.D[i] + self.C[i] * tau + 0.5 * self.f[i] * tau ** 2

    def white_sigma(self, t0: float, t1: float) -> tuple[np.ndarray, int]:
        """Per-axis white-noise std of the samples in [t0, t1] from their first differences (a slow ramp,
        e.g. the last of a deceleration, or a bias drift does not enter) (3,) [m/s^2], and the sample count."""
        i0 = int(np.searchsorted(self.t, t0, side="left"))
        i1 = int(np.searchsorted(self.t, t1, side="right"))
        m = i1 - i0 - 1   # differences inside the span
        if m < 1:
            return np.full(3, np.nan), max(i1 - i0, 0)
        return np.sqrt((self.Q[i1 - 1] - self.Q[i0]) / (2.0 * m)), i1 - i0


class EdgeTester:
    """Creeping test at the ends of a stop (see :func:`trim_stop_edges`), usable epoch by epoch.

    Within a stop the attitude is constant, so the body velocity at an epoch relative to other epochs of the
    stop is the integral of the specific force minus its mean over the stop; its noise is the random walk of
    the accelerometer white noise, ``sigma sqrt(dt_imu)`` per sqrt(s).

    ``edge_method="mean"`` (default): the velocity at the tested epoch is compared with the MEAN of the
    velocity trace over the span from it to its ``edge_span_epochs``-th nearest reference epoch (noise
    variance ``sigma^2 dt L / 3`` for a span of length L: 1 s gives 1/3, against about ``sigma^2 dt * 2 s`` for
    the median of three reference epochs 1-3 s away), and the white-noise std ``sigma`` is measured per axis on
    the stop's own samples (first differences over the stop span, so that the last of a deceleration or a bias
    drift does not enter) instead of taken from ``sigma_acc0`` (the default 0.02 m/s^2 is twice the noise of
    the simulated MEMS IMU, which doubled the creep speed that passed). The epoch is moving when the whitened
    3-D difference ``|dv / sd|`` exceeds ``edge_k_sigma`` AND ``|dv|`` exceeds ``edge_floor`` (see
    :meth:`statistic`). On static epochs of ten simulated suburban campaigns the whitened statistic follows
    the chi distribution with 3 degrees of freedom (2482 tests: median 1.49, 99.9 % 3.98, 0.12 % above 4),
    so ``edge_k_sigma = 4`` rejects about 0.1 % of static epochs; its 1-sigma speed is about 0.6 mm/s there.
    ``edge_method="median"``: the earlier test, the velocity relative to the median of those at the reference
    epochs against ``max(edge_floor, k sigma_acc0 sqrt(dt gap))``.

    Args:
        imu: IMU samples (body frame).
        params: :class:`ImmobilityParams` (edge settings).
        sigma_acc0_mps2: static specific-force std per sample [m/s^2] (default: the params'); with
            ``edge_method="mean"`` only the fallback when a stop span has too few samples to measure it.
    """

    def __init__(self, imu: ImuData, params: ImmobilityParams | None = None, sigma_acc0_mps2: float | None = None):
        self.p = params or ImmobilityParams()
        s0 = sigma_acc0_mps2 if sigma_acc0_mps2 is not None else (
            self.p.sigma_acc0_mps2 if self.p.sigma_acc0_mps2 is not None else self.p.default_sigma_acc0_mps2)
        self.sigma0 = float(s0)
        t_imu = np.asarray(imu.t_gps_s, float)
        self.ok = t_imu.size >= 2
        self.dt = float(np.median(np.diff(t_imu))) if self.ok else np.inf
        self.density = s0 * np.sqrt(self.dt) if self.ok else np.inf
        self.c = _integrated_force(imu) if self.ok else None
        self.ints = _ForceIntegrals(imu) if self.ok and self.p.edge_method == "mean" else None

    def statistic(self, t_k: float, t_refs, span_lo_s: float, span_hi_s: float) -> tuple[float, float]:
        """(whitened velocity difference |dv / sd|, |dv| [m/s]) of the ``"mean"`` test: the velocity at ``t_k``
        minus the mean velocity over [min(t_k, t_refs), max(t_k, t_refs)], the mean specific force and the
        per-axis noise taken over the stop span [span_lo, span_hi]."""
        t_refs = np.atleast_1d(np.asarray(t_refs, float))
        ig = self.ints
        S = max(span_hi_s - span_lo_s, 1e-9)
        f_mean = (ig.first(span_hi_s)[0] - ig.first(span_lo_s)[0]) / S
        near = t_refs[np.argsort(np.abs(t_refs - t_k), kind="stable")[:max(1, int(self.p.edge_span_epochs))]]
        a, b = float(min(t_k, near.min())), float(max(t_k, near.max()))
        L = max(b - a, 1e-9)
        mean_c = (ig.second(b)[0] - ig.second(a)[0]) / L
        # velocity at t_k minus the mean over [a, b], both relative to the stop's mean specific force
        dv = ig.first(t_k)[0] - mean_c + f_mean * (0.5 * (a + b) - t_k)
        sig, n = ig.white_sigma(span_lo_s, span_hi_s)
        if n < 20:
            sig = np.full(3, self.sigma0)
        # noise-free (synthetic) samples: the configured sigma, not a zero variance
        sig = np.where(np.isfinite(sig) & (sig > 0.0), sig, self.sigma0)
        # Brownian motion: Var(W(t_k) - mean over [a, b] of W) = L/3 when t_k is an end of [a, b]; the error
        # of the mean specific force (S / dt samples) adds a ramp of lever (a + b) / 2 - t_k
        var = sig ** 2 * self.dt * (L / 3.0 + (0.5 * (a + b) - t_k) ** 2 / S)
        z = dv / np.sqrt(var)
        return float(np.linalg.norm(z)), float(np.linalg.norm(dv))

    def moving(self, t_k: float, t_refs, span_lo_s: float, span_hi_s: float) -> bool:
        """True when the velocity at ``t_k`` relative to the epochs at ``t_refs`` (of the same stop) is
        significant; the mean specific force is taken over [span_lo, span_hi] (see the class docstring)."""
        t_refs = np.atleast_1d(np.asarray(t_refs, float))
        if not self.ok or t_refs.size == 0:
            return False
        p = self.p
        if p.edge_method == "mean":
            z, dv = self.statistic(t_k, t_refs, span_lo_s, span_hi_s)
            return bool(z > p.edge_k_sigma and dv > p.edge_floor_mps)
        (c_lo, c_hi), _ = self.c([span_lo_s, span_hi_s])
        f_mean = (c_hi - c_lo) / max(span_hi_s - span_lo_s, 1e-9)
        times = np.concatenate([[t_k], t_refs])
        cv, _ = self.c(times)
        vel = cv - np.outer(times - t_k, f_mean)
        dv = vel[0] - np.median(vel[1:], axis=0)
        gap = float(np.median(np.abs(t_refs - t_k)))
        thr = max(p.edge_floor_mps, p.edge_k_sigma * self.density * np.sqrt(gap))
        return bool(np.linalg.norm(dv) > thr)


class StopEdgeTracker:
    """The creep tests of :class:`EdgeTester` applied epoch by epoch (online estimators).

    Departure end, causal: an epoch continuing a confirmed stop must not have moved relative to the last
    ``edge_ref_epochs`` epochs of the stop. Arrival end: the first epochs of a stop are held back until
    ``edge_ref_epochs`` later epochs of the same stop exist, then tested against them from the first on (as
    :func:`trim_stop_edges`); :meth:`update` returns them once confirmed, so their ZUPT/ZARU can be added
    late (a factor on existing keys; the online estimate of those epochs is made without them).

    Hysteresis at the departure end (``departure_hysteresis``): every epoch of a stop is tested causally, so a
    noise false alarm of the creep test (about 0.1 % a test) would end a stop in its middle; an epoch whose
    creep test fails is held, and when the next epoch passes the window tests and has not moved relative to the
    same reference epochs, the held epoch is returned (late) as stationary and the stop goes on.

    Args:
        tester: :class:`EdgeTester`.
    """

    def __init__(self, tester: EdgeTester):
        self.tester = tester
        self.p = tester.p
        self.t: dict[int, float] = {}
        self.run_start: int | None = None
        self.deferred: list[int] = []
        self.confirmed = False
        # epoch held by a failed departure test: (epoch, reference times, stop span start, its run start)
        self.pending: tuple[int, list[float], float, int] | None = None

    def update(self, k: int, t_k: float, stat: bool) -> tuple[bool, list[int]]:
        """Epoch ``k`` at ``t_k`` with the window tests' verdict ``stat``.

        Returns:
            (flag of epoch k now, earlier epochs confirmed stationary at this epoch).
        """
        p = self.p
        self.t[k] = float(t_k)
        for old in [j for j in self.t if j < k - 4 * (p.edge_ref_epochs + p.edge_max_epochs) - 10]:
            if self.run_start is None or old < self.run_start:
                del self.t[old]
        pending, self.pending = self.pending, None
        if pending is not None and stat and pending[0] == k - 1:
            pk, ref_t, lo, run_start = pending
            if not self.tester.moving(t_k, ref_t, lo, ref_t[-1]):
                # the held epoch was a false alarm: still at rest relative to the epochs before it
                self.run_start, self.deferred, self.confirmed = run_start, [], True
                return True, [pk]
        if stat and self.confirmed:
            refs = [j for j in range(max(self.run_start, k - p.edge_ref_epochs), k) if j in self.t]
            ref_t = [self.t[j] for j in refs]
            if refs and self.tester.moving(t_k, ref_t, self.t[self.run_start], self.t[k - 1]):
                stat = False
                if p.departure_hysteresis:
                    self.pending = (k, ref_t, self.t[self.run_start], self.run_start)
        if not stat:
            self.run_start, self.deferred, self.confirmed = None, [], False
            return False, []
        if self.run_start is None:
            self.run_start = k
        if self.confirmed:
            return True, []
        self.deferred.append(k)
        late: list[int] = []
        while self.deferred and k >= self.deferred[0] + p.edge_ref_epochs:
            d = self.deferred[0]
            refs = [self.t[j] for j in range(d + 1, d + 1 + p.edge_ref_epochs)]
            if self.tester.moving(self.t[d], refs, self.t[d + 1], t_k):
                self.deferred.pop(0)
                self.run_start = d + 1
                continue
            late, self.deferred, self.confirmed = [x for x in self.deferred if x < k], [], True
            break
        return self.confirmed, late


def trim_stop_edges(imu: ImuData, epoch_times_gps_s, flags, params: ImmobilityParams | None = None,
                    sigma_acc0_mps2: float | None = None) -> np.ndarray:
    """Unflag the creeping epochs at both ends of each detected stop (:class:`EdgeTester`).

    Starting from each end of a run of stationary epochs, an epoch is unflagged while its velocity relative to
    its next ``edge_ref_epochs`` flagged epochs inward fails :meth:`EdgeTester.moving`, at most
    ``edge_max_epochs`` per end. The departure end uses only earlier data; the arrival end looks up to
    ``edge_ref_epochs`` epochs ahead.

    Args:
        imu: IMU samples (body frame).
        epoch_times_gps_s: (n,) epoch times [s].
        flags: (n,) stationary flags from the window tests.
        params: :class:`ImmobilityParams`.
        sigma_acc0_mps2: static specific-force std per sample [m/s^2] (default: the params').

    Returns:
        trimmed flags (n,).
    """
    p = params or ImmobilityParams()
    te = np.asarray(epoch_times_gps_s, float)
    out = np.asarray(flags, bool).copy()
    tester = EdgeTester(imu, p, sigma_acc0_mps2)
    if not tester.ok:
        return out
    d = np.diff(np.concatenate([[0], out.astype(int), [0]]))
    for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1):
        if b - a < 1:
            continue
        inner = min(p.edge_max_epochs, (b - a) // 3)
        lo, hi = te[a + inner] - p.window_s, te[b - inner]
        for side in (-1, 1):   # -1: departure end (from b backwards), +1: arrival end (from a forwards)
            k = b if side < 0 else a
            for _ in range(p.edge_max_epochs):
                ref = (np.arange(k - p.edge_ref_epochs, k) if side < 0 else
                       np.arange(k + 1, k + 1 + p.edge_ref_epochs))
                ref = ref[(ref >= a) & (ref <= b)]
                ref = ref[out[ref]]
                if ref.size == 0 or not tester.moving(te[k], te[ref], lo, hi):
                    break
                out[k] = False
                k += side
                if not (a <= k <= b):
                    break
    return out


def stops_from_flags(times_gps_s, flags, min_duration_s: float = 0.0) -> list[tuple[float, float]]:
    """Runs of stationary epochs as (t_start, t_end) [s] (first and last flagged epoch of each run)."""
    t = np.asarray(times_gps_s, float)
    f = np.asarray(flags, bool)
    if f.size == 0:
        return []
    d = np.diff(np.concatenate([[0], f.astype(int), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends) if t[b] - t[a] >= min_duration_s]


def stops_report(times_gps_s, flags) -> dict:
    """The detected stops of a run, for ``Solution.stats["detected_stops"]`` (and metrics.json).

    Returns:
        {"n_stationary_epochs": int, "stops_t_gps_s": [[first, last flagged epoch time], ...]} (runs of
        consecutive flagged epochs).
    """
    f = np.asarray(flags, bool)
    return {"n_stationary_epochs": int(f.sum()),
            "stops_t_gps_s": [[a, b] for a, b in stops_from_flags(times_gps_s, f)]}


def flags_from_stops(times_gps_s, stops_t_gps_s) -> np.ndarray:
    """Per-epoch stationary flags back from :func:`stops_report` runs (epochs inside any [first, last])."""
    t = np.asarray(times_gps_s, float)
    out = np.zeros(t.shape, bool)
    for a, b in stops_t_gps_s:
        out |= (t >= a - 1e-6) & (t <= b + 1e-6)
    return out


def mean_gyro_radps(imu: ImuData, t0: float, t1: float) -> np.ndarray:
    """Mean gyro output over [t0, t1] (3,) [rad/s] (the ZARU measurement of a stop); NaN if no samples."""
    t = np.asarray(imu.t_gps_s, float)
    i0, i1 = np.searchsorted(t, t0, side="left"), np.searchsorted(t, t1, side="right")
    if i1 <= i0:
        return np.full(3, np.nan)
    return np.mean(np.asarray(imu.gyro_radps, float)[i0:i1], axis=0)


def mean_accel_mps2(imu: ImuData, t0: float, t1: float) -> np.ndarray:
    """Mean specific force over [t0, t1] (3,) [m/s^2]; NaN if no samples."""
    t = np.asarray(imu.t_gps_s, float)
    i0, i1 = np.searchsorted(t, t0, side="left"), np.searchsorted(t, t1, side="right")
    if i1 <= i0:
        return np.full(3, np.nan)
    return np.mean(np.asarray(imu.accel_mps2, float)[i0:i1], axis=0)
