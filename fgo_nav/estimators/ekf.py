"""Closed-loop tightly coupled extended Kalman filter (paper sections 2-4), for comparison with the graph.

One filter, every mode:

* IMU modes (``gnss-ins``, ``float-rtk-ins`` and ``dgnss``/``standalone`` when an IMU is given): the INS of
  :mod:`fgo_nav.estimators.ins` (mechanisation at the IMU rate in the local ENU frame, Eq. 12) with the
  21-state error model (position, velocity, attitude, accelerometer/gyro biases as Gauss-Markov processes,
  accelerometer/gyro scale factors, Eq. 13-20), estimated errors fed back and reset after every update.
* ``float-rtk`` (and the code modes without IMU): the constant-acceleration model of section 2 with the
  paper's [0.7, 0.7, 0.2] (m/s^2)^2 ENU PSD (:func:`factors.motion.ca_process_noise`), states in ECEF.
* Always: two-state receiver clock (bias, drift; Table 2 rover TCXO + base OCXO, section 4.1), and the
  "constant" states the graph has: minus the base drift ``O``, inter-system biases ``I(s)``, the GLONASS
  ICB model ``R``, ``K`` and per-frequency code corrections ``G(k)`` (tied as in the graph), and the float
  single-difference ambiguities ``N(j)`` (cycles, GLONASS in metres), one per arc.

Measurements are NOT re-derived here. The graph's :class:`~fgo_nav.estimators.graph.GraphBuilder` builds
each epoch's GNSS factors (same selection, masks, weighting, reference satellites, ambiguity arcs from the
slip decisions and GLONASS ties as the factor graph) and :mod:`factors.vehicle` the ZUPT/NHC/ZARU factors;
the factors are linearised at the predicted state (all of an epoch's GNSS factors in one
``NonlinearFactorGraph.linearize`` read back as one dense system, :meth:`_Filter.linear_system`), whose whitened
Jacobian ``A`` and right-hand side ``b`` are the EKF's ``H`` and innovation (``A dx = b`` with
``b = -whitened error``, i.e. measured minus predicted; ``R = I``). The GTSAM tangent of the ``Pose3``
nav_T_body key is ``[dtheta_body, dt_body]`` with ``R' = R Exp(dtheta)`` and ``t' = t + R dt``; with the
filter's nav-frame attitude error ``C_true = (I + [phi x]) C`` and position error in local ENU metres,
``dtheta = C^T phi`` and ``dt = C^T dp`` (the flat graph frame and the local-level frame differ by a
constant rotation that cancels), so ``H_phi = A_rot C^T``, ``H_p = A_t C^T``; the graph's nav velocity is the
local one rotated into the graph frame. Clock variables are seconds in GTSAM and metres in the filter
(columns scaled by 1/c), for conditioning.

Ambiguity arcs follow the builder's decisions: a new arc is a new state with the graph's prior (20 cycles);
a tie ``N_new = N_old + slip`` (ARC_CONTINUE_FLOAT or a repaired slip) replaces the old state by the new one
with the tie variance added (900 cycle^2 float, 1e-8 repaired); an ARC_CONTINUE that keeps the same
variable gets the process noise ``amb_tight_sigma2_cyc2``; arcs unused for ``amb_max_gap_s`` are removed.

Innovation test (section 4.3): :func:`fgo_nav.estimators.fde.innovation_test` on all GNSS rows of the epoch
(global chi-square pfa 0.2, local pfa 0.03, largest rejected until the global test passes); adaptation: a
channel whose phase fails in ``amb_reset_after`` consecutive epochs gets its ambiguity re-opened (an
undetected slip): the new-arc variance, centred on the value its phase gives at the updated state.
Cycle-slip detection gets the filter's INS prediction (antenna displacement and clock
change with their covariances) through ``slip_source(epoch, prediction, rover_pos_ecef_m)``.

Vehicle constraints (IMU modes, after the GNSS update): ZUPT and ZARU at epochs flagged by
:func:`fgo_nav.immobility.detect_stationary` (IMU test) with a filter speed below the paper's 0.5 m/s, NHC
while moving; each is gated by a chi-square test on its own innovation (a stop detector firing while the car
creeps off is caught there).

Known simplifications: the gyro-bias/scale-factor terms of the lever-arm velocity (Eq. 22, second part) are
left out of the Doppler rows (the native ``DopplerFactorArm`` takes the body rate as a constant); the
position-dependent terms F_rr, F_vr, F_er of the Annex are neglected (ins module). In the differential modes
the modelled differential atmosphere is removed once: by the builder's ``sd_tropo_correction`` (the default),
or else from the rover measurements (:func:`correct_epochs`).
"""

from __future__ import annotations

import functools
import inspect
import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.stats import chi2

from factors import motion as fm
from factors import vehicle as fv
from fgo_nav.errors import ConfigError
from fgo_nav.frames import nav_R_body_to_rpy
from fgo_nav.gnss.constants import C_MPS
from fgo_nav.immobility import ImmobilityParams, detect_stationary, stops_report
from fgo_nav.records import GnssEpoch, ImuData, MotionPrediction, Solution
from fgo_nav.estimators import ins
from fgo_nav.estimators.fde import plain_gaussian
from fgo_nav.estimators.graph import (MODES, O_KEY, QUALITY, EpochState, GraphBuilder, GraphParams, LliSlipSource,
                                      IMU_REQUIRED)

log = logging.getLogger(__name__)

SOLVER_NAME = "ekf"
_TIME_KEYS_CHR = {"C", "D", "O"}       # variables in seconds (s/s) in GTSAM, metres (m/s) in the filter


@dataclass(frozen=True)
class EkfParams:
    """EKF-specific settings (the shared ones come from :class:`~fgo_nav.estimators.graph.GraphParams`).

    Attributes:
        earth_model: ``"wgs84"`` (paper: local-level frame, transport rate, normal gravity at the position) or
            ``"flat"`` (fixed ENU at the first position: the simulator's and the graph's model).
        substep_s: sub-step of the error-state transition within a GNSS interval [s].
        accel_scale_prior, gyro_scale_prior: initial sigma of the scale-factor errors [-].
        scale_q_per_s, scale_tau_s: scale-factor Gauss-Markov driving noise [1/s] and correlation time [s].
        amb_tight_sigma2_cyc2: process noise of an ambiguity that continues (ARC_CONTINUE) [cycle^2].
        amb_max_gap_s: an ambiguity state unused for longer is removed (and the builder opens a new arc) [s].
        amb_new_sigma_cyc: initial sigma of a new ambiguity arc in the filter [cycles] (GLONASS: times the
            wavelength). None (default): the builder's prior (``GraphParams.amb_prior_sigma_cyc``, centred on
            the geometry at the epoch's code fix). A nearly diffuse start (300 cycles) was tried against prior
            anchoring after outages and was slightly worse on a simulated urban canyon (horizontal p68 2.29 m
            against 2.06 m), so it is off.
        constant_prior_sigma_m: initial sigma of a constant without a prior of its own (GLONASS G(k)) [m].
        zupt, nhc, zaru: vehicle constraints (IMU modes).
        zupt_sigma_mps: ZUPT sigma per axis [m/s]: the paper's filter value 0.5 (repeated every stationary
            epoch it still pins a long stop to ~2 cm/s; a tight value corrupts the velocity when the detector
            fires while the car creeps off, 5 cm in the zero-noise code-mode runs with 0.02).
        zaru_sigma_radps: ZARU sigmas (body x, y, z) [rad/s].
        nhc_min_speed_mps: NHC applied above this speed (below it ZUPT/nothing) [m/s].
        vehicle: NHC sigmas and mounting (:class:`factors.vehicle.VehicleConstraintParams`).
        immobility: stop detector (:class:`fgo_nav.immobility.ImmobilityParams`).
        gap_pos_sigma_mps, gap_vel_sigma_mps2: random-walk noise when an interval has no IMU sample
            (dead reckoning at constant velocity) [m/sqrt(s)], [m/s/sqrt(s)].
        first_epoch_iterations: iterated update at the first epoch (the attitude prior is wide).
        amb_reset_after: a channel whose phase is rejected by the innovation test in this many consecutive
            epochs gets its ambiguity variance re-inflated to the new-arc prior and its mean re-centred on the
            phase (adaptation step of section 4.3: an undetected slip would otherwise be rejected for the rest
            of the arc).
        constraint_pfa: ZUPT/ZARU/NHC updates whose normalised innovation fails a chi-square test at this
            false-alarm probability are skipped (a stop detector that fires while the car creeps off).
        diff_atmosphere: in the differential modes, subtract the modelled differential atmosphere from the
            rover code and phase before the builder forms the single differences (see :func:`correct_epochs`),
            unless the builder's own ``sd_tropo_correction`` (ionosphere and troposphere) does it.
        keep_covariance: store the per-epoch IMU/antenna position-velocity covariance and the IMU position in
            ``Solution.stats`` (``cov_pv_enu``, ``imu_pos_ecef_m``, ``imu_vel_enu_mps``) for consistency checks.
    """

    earth_model: str = "wgs84"
    substep_s: float = 0.1
    accel_scale_prior: float = 2e-3
    gyro_scale_prior: float = 2e-3
    scale_q_per_s: float = 1e-14
    scale_tau_s: float = 10800.0
    amb_tight_sigma2_cyc2: float = 1e-8
    amb_max_gap_s: float = 10.0
    amb_new_sigma_cyc: float | None = None
    constant_prior_sigma_m: float = 100.0
    zupt: bool = True
    nhc: bool = True
    zaru: bool = True
    zupt_sigma_mps: float = 0.5
    zaru_sigma_radps: tuple = (1.0e-3, 1.0e-3, 3.0e-4)
    nhc_min_speed_mps: float = 1.0
    vehicle: fv.VehicleConstraintParams = field(default_factory=fv.VehicleConstraintParams)
    # Doppler confirmation off unless configured ([constraints] immobility_doppler)
    immobility: ImmobilityParams = field(default_factory=lambda: ImmobilityParams(use_doppler=False))
    gap_pos_sigma_mps: float = 1.0
    gap_vel_sigma_mps2: float = 1.0
    first_epoch_iterations: int = 3
    amb_reset_after: int = 2
    constraint_pfa: float = 0.01
    diff_atmosphere: bool = True
    keep_covariance: bool = False


class _SlipSourceAdapter:
    """What the builder calls: forwards the EKF's own prediction and rover position to the slip source."""

    def __init__(self, source):
        self.source = source or LliSlipSource()
        try:
            ps = list(inspect.signature(self.source).parameters.values())
            n = len([p for p in ps if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)])
            if any(p.kind == p.VAR_POSITIONAL for p in ps):      # e.g. the pipeline's _SlipRecorder
                n = 3
        except (TypeError, ValueError):
            n = 3
        self.three_args = n >= 3
        self.prediction: MotionPrediction | None = None
        self.rover_pos_ecef_m: np.ndarray | None = None

    def __call__(self, epoch, prediction=None):
        if self.three_args:
            return self.source(epoch, self.prediction, self.rover_pos_ecef_m)
        return self.source(epoch, self.prediction)


class _SingleThreadBlas:
    """Run numpy's OpenBLAS single-threaded inside the filter.

    The filter's matrices are small (tens to a few hundred rows); with GTSAM's TBB workers spinning on the same
    cores, multi-threaded OpenBLAS calls were measured 10-30 times slower than single-threaded ones here.
    Best effort: without the bundled OpenBLAS symbols nothing is changed.
    """

    def __init__(self):
        self._lib = None
        self._prev = None
        try:
            import ctypes
            import glob
            import os

            libdir = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
            for path in glob.glob(os.path.join(libdir, "libscipy_openblas*.so*")):
                lib = ctypes.CDLL(path)
                if hasattr(lib, "scipy_openblas_set_num_threads64_") and hasattr(lib, "scipy_openblas_get_num_threads64_"):
                    self._lib = lib
                    break
        except OSError:
            self._lib = None

    def __enter__(self):
        if self._lib is not None:
            self._prev = int(self._lib.scipy_openblas_get_num_threads64_())
            self._lib.scipy_openblas_set_num_threads64_(1)
        return self

    def __exit__(self, *exc):
        if self._lib is not None and self._prev is not None:
            self._lib.scipy_openblas_set_num_threads64_(self._prev)
        return False


def correct_epochs(epochs: list[GnssEpoch], tropo: bool = True, iono: bool = True) -> list[GnssEpoch]:
    """Rover measurements with the modelled differential atmosphere removed (differential modes).

    :class:`~fgo_nav.records.GnssEpoch` says differenced estimators subtract
    ``(iono + tropo) - (base_iono + base_tropo)`` from the code (``-iono + tropo`` for the phase): 1-7 cm on a
    3 km, 25 m height-difference baseline, a 1-2 cm position bias in zero-noise simulations when left out.
    Applied to the rover side, it cancels the base-side model as intended, without touching the builder.
    Epochs without base models are returned unchanged.

    Args:
        tropo, iono: which parts to apply (the filter applies both, and only when the builder's
            ``GraphParams.sd_tropo_correction``, which removes both from the single differences, is off).
    """
    import dataclasses

    out = []
    for e in epochs:
        if e.base_iono_m is None or e.base_tropo_m is None or not e.has_base or not (tropo or iono):
            out.append(e)
            continue
        d_iono = np.nan_to_num(np.asarray(e.iono_m, float)) - np.nan_to_num(np.asarray(e.base_iono_m, float))
        d_tropo = np.nan_to_num(np.asarray(e.tropo_m, float)) - np.nan_to_num(np.asarray(e.base_tropo_m, float))
        d_iono = d_iono if iono else 0.0 * d_iono
        d_tropo = d_tropo if tropo else 0.0 * d_tropo
        lam = np.asarray(e.wavelength_m, float)
        out.append(dataclasses.replace(e, code_m=np.asarray(e.code_m, float) - (d_iono + d_tropo),
                                       phase_cyc=np.asarray(e.phase_cyc, float) - (d_tropo - d_iono) / lam))
    return out


def _sym(key: int) -> tuple[str, int]:
    s = gtsam.Symbol(key)
    return chr(s.chr()), int(s.index())


class _Filter:
    """State, covariance and key mapping of the EKF."""

    def __init__(self, params: GraphParams, ep: EkfParams, builder: GraphBuilder):
        self.p = params
        self.ep = ep
        self.b = builder
        self.use_imu = builder.use_imu
        self.n_core = ins.INS_DIM + 2 if self.use_imu else 11
        self.ic = self.n_core - 2           # clock [m]
        self.id = self.n_core - 1           # drift [m/s]
        self.extra: dict[int, int] = {}     # key -> index
        self.val = np.zeros(self.n_core)    # additive states (INS part unused: error state, always reset)
        self.P = np.zeros((self.n_core, self.n_core))
        self.ins: ins.InsState | None = None
        self.earth: ins.EarthModel | None = None
        self.lever = np.asarray(params.lever_arm_body_m, float) if self.use_imu else np.zeros(3)
        self.inoise = ins.InsNoise(params.imu_noise.accel_n, params.imu_noise.gyro_n, params.imu_noise.accel_b,
                                   params.imu_noise.gyro_b, params.imu_noise.tau_s, ep.scale_q_per_s,
                                   ep.scale_tau_s)
        self.amb_last_t: dict[int, float] = {}
        self.nhc_cache: fv.NhcRateCache | None = None     # IMU-rate NHC rows (factors.vehicle), built in chunks
        self.omega_b = np.zeros(3)
        self._zero_tpl = gtsam.Values()
        self._tpl_keys: set = set()

    # ------------------------------------------------------------------ state bookkeeping
    @property
    def n(self) -> int:
        return self.P.shape[0]

    def add_state(self, key: int, mean: float, var: float) -> int:
        n = self.n
        P = np.zeros((n + 1, n + 1))
        P[:n, :n] = self.P
        P[n, n] = var
        self.P = P
        self.val = np.append(self.val, mean)
        self.extra[key] = n
        return n

    def remove_states(self, keys) -> None:
        idx = [self.extra[k] for k in keys if k in self.extra]
        if not idx:
            return
        keep = np.setdiff1d(np.arange(self.n), idx)
        self.P = self.P[np.ix_(keep, keep)]
        self.val = self.val[keep]
        remap = {old: new for new, old in enumerate(keep)}
        self.extra = {k: remap[i] for k, i in self.extra.items() if i in remap}
        for k in keys:
            self.amb_last_t.pop(k, None)

    # ------------------------------------------------------------------ frames
    def nav_R_body(self) -> np.ndarray:
        return self.ins.nav_R_body

    def graph_C_local(self) -> np.ndarray:
        """Rotation local nav frame of the filter -> the builder's (flat, origin) nav frame."""
        return self.b.R_en.T @ self.earth.ecef_R_nav(self.ins.pos_ecef_m)

    def pose_flat(self) -> gtsam.Pose3:
        c = self.graph_C_local()
        p_flat = self.b.R_en.T @ (self.ins.pos_ecef_m - self.b.origin)
        return gtsam.Pose3(gtsam.Rot3(c @ self.nav_R_body()), p_flat)

    def antenna_ecef(self) -> np.ndarray:
        if not self.use_imu:
            return self.val[0:3].copy()
        r_en = self.earth.ecef_R_nav(self.ins.pos_ecef_m)
        return self.ins.pos_ecef_m + r_en @ (self.nav_R_body() @ self.lever)

    def antenna_jacobian(self) -> np.ndarray:
        """(3, n_core) d antenna position (local ENU for the INS, ECEF for CA) / d core error state (Eq. 22)."""
        j = np.zeros((3, self.n_core))
        j[:, 0:3] = np.eye(3)
        if self.use_imu:
            j[:, ins.IA] = -ins.skew(self.nav_R_body() @ self.lever)
        return j

    def antenna_vel_jacobian(self) -> np.ndarray:
        j = np.zeros((3, self.n_core))
        j[:, 3:6] = np.eye(3)
        if self.use_imu:
            r = self.nav_R_body()
            j[:, ins.IA] = -ins.skew(r @ np.cross(self.omega_b, self.lever))
        return j

    # ------------------------------------------------------------------ GTSAM values and Jacobian mapping
    def values(self, keys, needed=None, zero_scalars: bool = False) -> gtsam.Values:
        """GTSAM values of the current estimate: the epoch keys in ``needed`` (all when None) and the scalars.

        ``Values.insert`` of a Python float (or an IMU bias) costs about 45-200 us (pybind11 tries the double
        overload after two dozen others), so the scalars are produced by retracting a persistent all-zero
        template by a ``VectorValues``; with ``zero_scalars`` the template itself is used (copied) and every
        scalar is zero (:meth:`linear_system`).
        """
        v = gtsam.Values()
        want = (lambda k: True) if needed is None else (lambda k: k in needed)
        if self.use_imu:
            if want(keys.x):
                v.insert(keys.x, self.pose_flat())
            if want(keys.v):
                v.insert(keys.v, self.graph_C_local() @ self.ins.vel_nav_mps)
            if want(keys.b):
                v.insert(keys.b, gtsam.imuBias.ConstantBias(self.ins.accel_bias_mps2, self.ins.gyro_bias_radps))
        else:
            for k, sl in ((keys.x, slice(0, 3)), (keys.v, slice(3, 6)), (keys.a, slice(6, 9))):
                if want(k):
                    v.insert(k, self.val[sl].copy())
        if needed is not None and not any(k == keys.c or k == keys.d or k in self.extra for k in needed):
            return v                                # no scalar involved (vehicle constraints)
        scal = {keys.c: self.val[self.ic] / C_MPS, keys.d: self.val[self.id] / C_MPS}
        for k, j in self.extra.items():
            scal[k] = self.val[j] / C_MPS if k == O_KEY else self.val[j]
        tpl = self._zero_tpl
        for k in list(self._tpl_keys):
            if k not in scal:
                tpl.erase(k)
                self._tpl_keys.discard(k)
        for k in scal:
            if k not in self._tpl_keys:
                tpl.insert(k, 0.0)
                self._tpl_keys.add(k)
        if zero_scalars:
            v.insert(tpl)
            return v
        delta = gtsam.VectorValues()
        for k, x in scal.items():
            delta.insert(k, np.array([float(x)]))
        v.insert(tpl.retract(delta))
        return v

    def _key_column(self, keys, k) -> tuple[int, float]:
        """Filter index and GTSAM-unit factor (value_gtsam = value_filter * factor) of a scalar key."""
        if k == keys.c:
            return self.ic, 1.0 / C_MPS
        if k == keys.d:
            return self.id, 1.0 / C_MPS
        return self.extra[k], (1.0 / C_MPS if k == O_KEY else 1.0)

    def linear_system(self, keys, factors, exact_scalars: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Whitened Jacobian ``H`` (over the filter state) and innovation ``r`` of factors at the current state.

        All factors go into one graph, linearised in one call and read back as one dense system
        (``GaussianFactorGraph.jacobian``) instead of one ``factor.linearize`` and one Python block loop per
        factor. Unless ``exact_scalars`` (or a robust kernel is configured), the scalar states (clock, drift,
        ambiguities, inter-system and GLONASS biases, base drift) are left at zero in the linearisation point and
        the innovation is corrected by ``-A_s x_s``: the GNSS models are exactly linear in them, so this is the
        same system (tests/test_ekf.py checks it against the per-factor path), and no scalar has to be written
        into a ``gtsam.Values`` (about 10 us per scalar through pybind11).
        """
        if not factors:
            return np.zeros((0, self.n)), np.zeros(0)
        g = gtsam.NonlinearFactorGraph()
        fkeys: set = set()
        for f in factors:
            g.add(f)
            fkeys.update(f.keys())
        exact = exact_scalars or self.p.robust is not None
        vals = self.values(keys, fkeys, zero_scalars=not exact)
        order = [k for k in (keys.x, keys.v, keys.b, keys.a) if k is not None and k in fkeys]
        scal = [k for k in fkeys if k not in order]
        ordering = gtsam.Ordering()
        for k in order + scal:
            ordering.push_back(k)
        A, b = g.linearize(vals).jacobian(ordering)
        b = np.asarray(b, float).ravel()
        H = np.zeros((A.shape[0], self.n))
        col = 0
        for k in order:
            if k == keys.x:
                if self.use_imu:
                    rt = self.nav_R_body().T
                    H[:, ins.IA] = A[:, col:col + 3] @ rt
                    H[:, ins.IP] = A[:, col + 3:col + 6] @ rt
                    col += 6
                else:
                    H[:, 0:3] = A[:, col:col + 3]
                    col += 3
            elif k == keys.v:
                H[:, 3:6] = A[:, col:col + 3] @ self.graph_C_local() if self.use_imu else A[:, col:col + 3]
                col += 3
            elif k == keys.b:
                H[:, ins.IBA] = A[:, col:col + 3]
                H[:, ins.IBG] = A[:, col + 3:col + 6]
                col += 6
            else:                                   # keys.a (constant-acceleration model)
                H[:, 6:9] = A[:, col:col + 3]
                col += 3
        if scal:
            idx_fac = np.array([self._key_column(keys, k) for k in scal])
            idx = idx_fac[:, 0].astype(int)
            a_s = A[:, col:col + len(scal)]
            H[:, idx] = a_s * idx_fac[:, 1]
            if not exact:
                b = b - a_s @ (self.val[idx] * idx_fac[:, 1])
        return H, b

    def map_rows(self, keys, jf_list) -> tuple[np.ndarray, np.ndarray]:
        """Stack linearised factors into (H, r) over the filter state."""
        ab = [jf.jacobian() for jf in jf_list]
        m = sum(a.shape[0] for a, _ in ab)
        H = np.zeros((m, self.n))
        r = np.zeros(m)
        row = 0
        if self.use_imu:
            rt = self.nav_R_body().T
            cvel = self.graph_C_local()
        for jf, (a, b) in zip(jf_list, ab):
            k_rows = a.shape[0]
            sl = slice(row, row + k_rows)
            r[sl] = b
            col = 0
            for k in jf.keys():
                if k == keys.x:
                    if self.use_imu:
                        H[sl, ins.IA] += a[:, col:col + 3] @ rt
                        H[sl, ins.IP] += a[:, col + 3:col + 6] @ rt
                        col += 6
                    else:
                        H[sl, 0:3] += a[:, col:col + 3]
                        col += 3
                elif k == keys.v:
                    H[sl, 3:6] += a[:, col:col + 3] @ (cvel if self.use_imu else np.eye(3))
                    col += 3
                elif keys.b is not None and k == keys.b:
                    H[sl, ins.IBA] += a[:, col:col + 3]
                    H[sl, ins.IBG] += a[:, col + 3:col + 6]
                    col += 6
                elif keys.a is not None and k == keys.a:
                    H[sl, 6:9] += a[:, col:col + 3]
                    col += 3
                elif k == keys.c:
                    H[sl, self.ic] += a[:, col] / C_MPS
                    col += 1
                elif k == keys.d:
                    H[sl, self.id] += a[:, col] / C_MPS
                    col += 1
                else:
                    j = self.extra[k]
                    H[sl, j] += a[:, col] / (C_MPS if k == O_KEY else 1.0)
                    col += 1
            row += k_rows
        return H, r

    # ------------------------------------------------------------------ Kalman update and feedback
    def update(self, H: np.ndarray, r: np.ndarray) -> np.ndarray:
        if H.shape[0] == 0:
            return np.zeros(self.n)
        P = self.P
        PHt = P @ H.T
        S = H @ PHt + np.eye(H.shape[0])
        try:
            K = np.linalg.solve(S, PHt.T).T
        except np.linalg.LinAlgError:
            K = PHt @ np.linalg.pinv(S)
        dx = K @ r
        # Joseph form (I - K H) P (I - K H)^T + K K^T, evaluated in O(n^2 m) instead of O(n^3):
        # with A = P - K (P H^T)^T = (I - K H) P, the first term is A - (A H^T) K^T
        a = P - K @ PHt.T
        self.P = a - (a @ H.T) @ K.T + K @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        self.feedback(dx)
        return dx

    def feedback(self, dx: np.ndarray) -> None:
        if self.use_imu:
            self.ins.apply_correction(dx[:ins.INS_DIM], self.earth)
            self.val[ins.INS_DIM:] += dx[ins.INS_DIM:]
        else:
            self.val += dx

    def epoch_state(self, keys) -> EpochState:
        """The posterior in the builder's terms (what it predicts the next epoch's geometry from)."""
        offset = float(self.val[self.extra[O_KEY]] / C_MPS) if O_KEY in self.extra else 0.0
        clk, drift = float(self.val[self.ic] / C_MPS), float(self.val[self.id] / C_MPS)
        if self.use_imu:
            pose = self.pose_flat()
            return EpochState(pose, self.antenna_ecef(), self.graph_C_local() @ self.ins.vel_nav_mps, clk, drift,
                              bias=gtsam.imuBias.ConstantBias(self.ins.accel_bias_mps2, self.ins.gyro_bias_radps),
                              offset=offset)
        return EpochState(None, self.val[0:3].copy(), self.val[3:6].copy(), clk, drift,
                          accel=self.val[6:9].copy(), offset=offset)


# --------------------------------------------------------------------------------------------------
def _factor_lists(graph: gtsam.NonlinearFactorGraph):
    priors_d, between_d, linear, pose_priors = {}, {}, [], []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        if isinstance(f, gtsam.PriorFactorDouble):
            priors_d[f.keys()[0]] = f
        elif isinstance(f, gtsam.BetweenFactorDouble):
            between_d[f.keys()[1]] = f
        elif isinstance(f, gtsam.LinearContainerFactor):
            linear.append(f)
        elif isinstance(f, gtsam.PriorFactorPose3):
            pose_priors.append(f)
    return priors_d, between_d, linear, pose_priors


def _sigma_of(f) -> float:
    return float(np.asarray(f.noiseModel().sigmas(), float)[0])


def campaign_ekf_params(cfg) -> EkfParams:
    """:class:`EkfParams` of a configuration (the ``ekf`` solver's and the batch's EKF forward pass's).

    A simulated campaign whose ``[simulation] gravity_frame`` is the fixed ENU frame gets the flat Earth model
    (the simulator's), others WGS-84; the ``[constraints]`` switches, NHC sigmas, mounting and immobility
    settings are the graph's. The ``[constraints]`` ZUPT/ZARU sigmas are the smoother's and are not used.
    """
    from fgo_nav import pipeline

    sim = cfg.simulation if isinstance(getattr(cfg, "simulation", None), dict) else {}
    earth = "flat" if str(sim.get("gravity_frame", "")).startswith("fixed ENU") else "wgs84"
    c = cfg.constraints
    # the smoother's ZUPT/ZARU sigmas stay out (EkfParams has its own); mounting, NHC rate and the
    # immobility settings (incl. the Doppler confirmation) are the graph's
    vp, imm = pipeline.vehicle_constraint_params(cfg)
    return EkfParams(earth_model=earth, zupt=c.zupt, zaru=c.zaru, nhc=c.nhc, vehicle=vp, immobility=imm)


def solve_campaign(camp, mode: str, on_epoch=None, ekf_params: EkfParams | None = None) -> Solution:
    """The EKF on a loaded :class:`fgo_nav.pipeline.Campaign`, configured as the pipeline configures the graph.

    Parameters from :func:`fgo_nav.pipeline.graph_params`, the slip detector of
    :func:`fgo_nav.pipeline.slip_source`, the DGNSS (or standalone) initialiser, the ``[constraints]``
    switches, NHC sigmas and immobility settings; a simulated campaign whose ``[simulation] gravity_frame``
    is the fixed ENU frame gets the flat Earth model (the simulator's), others WGS-84. The ``[constraints]``
    ZUPT/ZARU sigmas are the smoother's and are not used (see :class:`EkfParams`).
    """
    from fgo_nav import pipeline
    from fgo_nav.estimators import spp

    cfg = camp.cfg
    params = pipeline.graph_params(cfg)
    sp = pipeline.spp_params(cfg)
    has_base = any(g.has_base for g in camp.epochs)
    init = spp.solve_dgnss(camp.epochs, sp) if (mode != "standalone" and has_base) else spp.solve_standalone(
        camp.epochs, sp)
    if ekf_params is None:
        ekf_params = campaign_ekf_params(cfg)
    # the detector's decisions are recorded as on the graph path: metrics.json gets the same cycle_slips block
    source = pipeline.slip_source(cfg, mode) if mode in ("float-rtk", "float-rtk-ins") else None
    recorder = pipeline._SlipRecorder(source) if source is not None else None
    sol = solve_ekf(camp.epochs, camp.imu, params, mode, init=init, slip_source=recorder, on_epoch=on_epoch,
                    ekf_params=ekf_params)
    if recorder is not None:
        sol.stats.update(recorder.report(cfg))
    return sol


def solve_ekf(epochs: list[GnssEpoch], imu: ImuData | None = None, params: GraphParams | None = None,
              mode: str | None = None, init: Solution | None = None, slip_source=None, on_epoch=None,
              ekf_params: EkfParams | None = None) -> Solution:
    """Run the tightly coupled EKF over a campaign.

    ``solve_ekf(camp, mode, on_epoch=...)`` with a :class:`fgo_nav.pipeline.Campaign` first is accepted too
    (forwarded to :func:`solve_campaign`).

    Args:
        epochs: paired GNSS epochs in time order.
        imu: IMU samples (body FRD) or None.
        params: the graph's :class:`~fgo_nav.estimators.graph.GraphParams` (noise, masks, priors, lever arm,
            IMU noise, clock model, FDE settings).
        mode: one of :data:`fgo_nav.estimators.graph.MODES`.
        init: initial trajectory (DGNSS/standalone) used for the first state and the initial heading, as the
            graph uses it; computed here (code solution) when None in an IMU mode.
        slip_source: ``callable(epoch, prediction, rover_pos_ecef_m) -> {(sat, band): SlipDecision}`` (two-
            argument sources such as the graph's ``LliSlipSource`` are accepted); default LLI rule.
        on_epoch: ``callable(i, row: dict)`` after each epoch.
        ekf_params: :class:`EkfParams`.

    Returns:
        :class:`fgo_nav.records.Solution` (solver ``"ekf"``).
    """
    if hasattr(epochs, "epochs") and hasattr(epochs, "cfg"):
        return solve_campaign(epochs, imu if isinstance(imu, str) else mode, on_epoch=on_epoch, ekf_params=ekf_params)
    if params is None:
        params = GraphParams()
    if mode not in MODES:
        raise ConfigError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}", key="mode")
    if mode in IMU_REQUIRED and imu is None:
        raise ConfigError(f"mode {mode!r} needs IMU data", key="mode")
    with _SingleThreadBlas():
        return _solve(epochs, imu, params, mode, init, slip_source, on_epoch, ekf_params or EkfParams())


class EkfStepper:
    """The filter one epoch at a time over a :class:`~fgo_nav.estimators.graph.GraphBuilder`'s increments.

    The one EKF loop body: :func:`solve_ekf` drives it, and so does the batch solver's EKF forward pass
    (``GraphParams.batch_forward = "ekf"``, :func:`fgo_nav.estimators.graph.solve_graph`), whose builder then
    carries the graph's vehicle-constraint providers: their factors go to the smoother, the filter applies its
    own constraints (:func:`_constraints`), with the provider's NHC container of the epoch as its NHC factor
    when :attr:`nhc_from_builder` is set (the same IMU-rate rows, built once). Per epoch: :meth:`predict` (time update; the
    prediction goes to the slip source through the ``adapter``), then the builder's ``build_epoch`` with
    :attr:`prev_state`, then :meth:`update`.

    Args:
        epochs: the campaign's epochs (their times feed the stop detector).
        imu, params, mode, init, ep: as :func:`solve_ekf`.
        builder: the graph builder whose increments the filter consumes.
        adapter: the builder's slip source (:class:`_SlipSourceAdapter`), or None.
    """

    def __init__(self, epochs, imu, params: GraphParams, mode: str, init, ep: EkfParams, builder: GraphBuilder,
                 adapter=None):
        self.p, self.ep, self.imu, self.builder, self.adapter = params, ep, imu, builder, adapter
        self.use_imu = use_imu = imu is not None and mode != "float-rtk"
        self.flt = flt = _Filter(params, ep, builder)
        n = len(epochs)
        self.counts = {"zupt": 0, "nhc": 0, "zaru": 0, "rejected": 0, "clock_resets": 0, "ambiguity_resets": 0}
        self.reject_run: dict = {}
        self.t_epochs = t_epochs = np.array([e.t_gps_s for e in epochs], float)
        if use_imu and ep.nhc and ep.vehicle.nhc_rate_hz:
            flt.nhc_cache = fv.NhcRateCache(imu, ep.vehicle.nhc_rate_hz)
            flt.nhc_cache.t_epochs = t_epochs
        self.stationary = np.zeros(n, bool)
        if use_imu and (ep.zupt or ep.zaru) and n:
            doppler = init_speeds = None
            if init is not None:
                from fgo_nav.pipeline import doppler_speeds

                # the initialiser's velocities are the window's velocity estimates (paper: every one below 0.5 m/s;
                # the filter's own speed exists only at the epoch): without them the IMU window test alone accepted
                # smooth cruising, and the stop runs reached far beyond the creep test's reach at their ends (6-7 %
                # wrong stationary epochs with the Doppler confirmation off, against 0-0.5 % with them)
                init_speeds = doppler_speeds(init, t_epochs)
                doppler = init_speeds if ep.immobility.use_doppler else None
            self.stationary = detect_stationary(imu, t_epochs, init_speeds, ep.immobility, doppler_speeds_mps=doppler)
        self.still_used = np.zeros(n, bool)
        self.prev_state: EpochState | None = None
        self.prev_t: float | None = None
        self.scalar_log: dict = {}
        # the builder's vehicle-constraint provider makes the smoother's NHC container of each epoch: the
        # filter linearises that one instead of building the same rows again (solve_graph's EKF forward pass)
        self.nhc_from_builder = False

    def predict(self, t_gps_s: float) -> None:
        """Time update to ``t_gps_s`` (nothing before the first epoch); hands the prediction to the adapter."""
        if self.prev_state is None:
            return
        pred = _predict(self.flt, self.imu, self.prev_t, float(t_gps_s), self.builder)
        if self.adapter is not None:
            self.adapter.prediction = pred
            self.adapter.rover_pos_ecef_m = self.flt.antenna_ecef()

    def update(self, i: int, e: GnssEpoch, inc) -> tuple[list[int], list[int]]:
        """Measurement update with the increment of epoch ``i`` (after :meth:`predict` and ``build_epoch``).

        Returns:
            (rejected, used): indices into ``inc.gnss`` of the rows the innovation test rejected (in rejection
            order) and of the rows the update used. Rows on a key the filter does not hold are in neither.
        """
        flt, params, ep, builder = self.flt, self.p, self.ep, self.builder
        t = float(e.t_gps_s)
        first = self.prev_state is None
        keys = inc.keys
        priors_d, between_d, linear, pose_priors = _factor_lists(inc.factors)
        if first:
            _initialise(flt, inc, priors_d, pose_priors, builder)
        _ambiguities(flt, inc, e, priors_d, between_d, t)
        _constants(flt, inc, keys, priors_d, linear)
        # ---------------- GNSS rows, linearised at the predicted state
        idx_rows = list(range(len(inc.gnss)))
        needed = set()
        for row in inc.gnss:
            needed.update(row.factor.keys())
        for k in list(needed):
            if k not in (keys.x, keys.v, keys.b, keys.a, keys.c, keys.d) and k not in flt.extra:
                log.warning("epoch %d: factor key %s not in the filter state; rows dropped", i, gtsam.Symbol(k))
                idx_rows = [j for j in idx_rows if k not in inc.gnss[j].factor.keys()]
        rows = [inc.gnss[j] for j in idx_rows]
        n_iter = ep.first_epoch_iterations if first else 1
        used_rows = list(range(len(rows)))
        rej: list[int] = []
        if rows:
            H, r = flt.linear_system(keys, [row.factor for row in rows])
            # the innovation test and the clock-jump check see the rows without the robust kernel (as the
            # graph's FDE, fde.plain_gaussian): a kernel would shrink the very residuals they test
            h_t, r_t = (flt.linear_system(keys, [plain_gaussian(row.factor) for row in rows]) if params.robust
                        else (H, r))
            if not first:
                r_chk = _clock_jump_check(flt, inc, rows, h_t, r_t, self.counts)
                if r_chk is not r_t and params.robust:
                    # the clock state was restarted: the kernel's weights depend on the residuals
                    H, r = flt.linear_system(keys, [row.factor for row in rows])
                elif not params.robust:
                    r = r_chk
                r_t = r_chk
            if params.fde and not first:
                rej = innovation_test(h_t, r_t, flt.P, params.fde_pfa_global, params.fde_pfa_local,
                                      min_keep=params.fde_min_keep)
                rej_set = set(rej)
                used_rows = [j for j in range(len(rows)) if j not in rej_set]
            if log.isEnabledFor(logging.DEBUG):
                kinds = np.array([row.kind for row in rows])
                log.debug("epoch %d: innovations rms code %.3f doppler %.3f phase %.3f (sigma units)", i,
                          *(float(np.sqrt(np.mean(r[kinds == k] ** 2))) if np.any(kinds == k) else float("nan")
                            for k in ("code", "doppler", "phase")))
            if n_iter == 1:
                flt.update(H[used_rows], r[used_rows])
            else:
                _iterated_update(flt, keys, [rows[j] for j in used_rows], needed, n_iter)
            _adapt_ambiguities(flt, rows, set(range(len(rows))) - set(used_rows), self.reject_run, self.counts,
                               keys)
        # ---------------- vehicle constraints
        if self.use_imu:
            # the verdict _constraints acts on (IMU window test and the filter speed below the threshold)
            self.still_used[i] = bool(self.stationary[i]) and float(np.linalg.norm(flt.ins.vel_nav_mps)) < \
                ep.immobility.speed_threshold_mps
            nhc = None
            if self.nhc_from_builder:
                xvb = (keys.x, keys.v, keys.b)
                nhc = next((f for f in linear if tuple(f.keys()) == xvb), None)
            _constraints(flt, keys, self.imu, t, bool(self.stationary[i]), self.counts, self.prev_t, nhc)
        self.prev_state = flt.epoch_state(keys)
        self.prev_t = t
        return [idx_rows[j] for j in rej], [idx_rows[j] for j in used_rows]

    def log_scalars(self) -> None:
        """Record the current estimate of every scalar state (ambiguities, constants) in :attr:`scalar_log`
        (key -> value in GTSAM units: the last estimate of a state the filter has since dropped stays there)."""
        flt = self.flt
        if flt.extra:
            self.scalar_log.update(zip(flt.extra.keys(), flt.val[list(flt.extra.values())].tolist()))
            if O_KEY in flt.extra:
                self.scalar_log[O_KEY] = float(flt.val[flt.extra[O_KEY]] / C_MPS)

    def antenna_std_enu_m(self) -> np.ndarray:
        """ENU standard deviation of the antenna position [m] (the filter's covariance)."""
        flt = self.flt
        nc = flt.n_core
        j = flt.antenna_jacobian()
        cov = j @ flt.P[:nc, :nc] @ j.T
        if not flt.use_imu:
            r_en = flt.b.R_en
            cov = r_en.T @ cov @ r_en
        return np.sqrt(np.clip(np.diag(cov), 0.0, None))


def _solve(epochs, imu, params, mode, init, slip_source, on_epoch, ep: EkfParams) -> Solution:
    t_start = time.perf_counter()
    use_imu = imu is not None and mode != "float-rtk"
    # the builder's sd_tropo_correction already removes the modelled rover-base ionosphere and troposphere
    # from the single differences (GraphBuilder._sd_atmo); correcting the rover measurements too applied the
    # ionosphere twice
    if ep.diff_atmosphere and mode != "standalone" and not getattr(params, "sd_tropo_correction", False):
        epochs = correct_epochs(epochs)
    if init is None and use_imu and epochs:
        from fgo_nav.estimators import spp

        sp = spp.SppParams(elevation_mask_deg=params.elevation_mask_deg, cn0_mask_dbhz=params.cn0_mask_dbhz)
        diff = mode != "standalone" and any(e.has_base for e in epochs)
        init = spp.solve_dgnss(epochs, sp) if diff else spp.solve_standalone(epochs, sp)
    adapter = _SlipSourceAdapter(slip_source)
    builder = GraphBuilder(params, mode, imu, init, adapter, providers=None)
    builder.max_key_age_s = ep.amb_max_gap_s
    stepper = EkfStepper(epochs, imu, params, mode, init, ep, builder, adapter)
    flt = stepper.flt
    n = len(epochs)
    sol = Solution.empty(n, mode, SOLVER_NAME)
    latency = np.full(n, np.nan)
    n_sats = np.zeros(n, int)
    has_gnss = np.zeros(n, bool)
    rejected = {"code": 0, "phase": 0, "doppler": 0}
    fde_list: list[dict] = []
    counts = stepper.counts
    cov_pv = np.full((n, 6, 6), np.nan) if ep.keep_covariance else None
    imu_pos = np.full((n, 3), np.nan) if ep.keep_covariance else None
    imu_vel = np.full((n, 3), np.nan) if ep.keep_covariance else None
    t_epochs = stepper.t_epochs
    still_used = stepper.still_used
    for i, e in enumerate(epochs):
        t0 = time.perf_counter()
        t = float(e.t_gps_s)
        stepper.predict(t)
        inc = builder.build_epoch(i, e, stepper.prev_state)
        rej, used = stepper.update(i, e, inc)
        for j in rej:
            row = inc.gnss[j]
            rejected[row.kind] += 1
            fde_list.append({"t_gps_s": t, "sat": row.sat, "band": row.band, "kind": row.kind})
        used_sats = {inc.gnss[j].sat for j in used if inc.gnss[j].kind != "doppler"}
        n_sats[i] = len(used_sats)
        has_gnss[i] = len(used_sats) > 0
        _write(sol, i, t, flt)
        if cov_pv is not None:
            _keep_cov(flt, i, cov_pv, imu_pos, imu_vel)
        latency[i] = time.perf_counter() - t0
        if on_epoch is not None:
            row = {"t_gps_s": t, "pos_ecef_m": sol.pos_ecef_m[i].copy(), "vel_enu_mps": sol.vel_enu_mps[i].copy(),
                   "rpy_rad": sol.rpy_rad[i].copy(), "clock_m": float(sol.clock_m[i]),
                   "std_enu_m": sol.std_enu_m[i].copy()}
            if getattr(on_epoch, "wants_ambiguities", False):
                from fgo_nav.estimators.graph import ambiguity_row

                def _amb(k):
                    if k not in flt.extra:
                        raise RuntimeError("not in the filter state")
                    return flt.val[flt.extra[k]]
                row.update(ambiguity_row(builder, t, _amb))
            row["stationary"] = bool(still_used[i])
            on_epoch(i, row)
    sol.n_sats = n_sats
    q = QUALITY[mode]
    sol.quality = np.where(has_gnss, q, 6 if use_imu else q).astype(int)
    if builder.fallback_epochs:
        # base fallback (standalone code while the base is missing): RTKLIB's single-point quality
        fb = np.zeros(n, bool)
        fb[sorted(builder.fallback_epochs)] = True
        sol.quality[fb & has_gnss] = 5
    sol.epoch_latency_s = latency
    sol.runtime_s = time.perf_counter() - t_start
    sol.stats = {"outliers_rejected": rejected, "fde_rejections": fde_list, "constraints": counts,
                 "base_fallback_epochs": len(builder.fallback_epochs),
                 "earth_model": ep.earth_model if use_imu else None,
                 "detected_stops": stops_report(t_epochs, still_used) if use_imu else None}
    if builder.n_code_suspects:
        sol.stats["nlos_code_deweighted"] = builder.n_code_suspects   # code rows of reflection suspects
    if cov_pv is not None:
        sol.stats.update(cov_pv_enu=cov_pv, imu_pos_ecef_m=imu_pos, imu_vel_enu_mps=imu_vel)
    return sol


# --------------------------------------------------------------------------------------------------
def _initialise(flt: _Filter, inc, priors_d, pose_priors, builder: GraphBuilder) -> None:
    p, ep = flt.p, flt.ep
    keys = inc.keys
    vals = inc.values
    nc = flt.n_core
    P = np.zeros((nc, nc))
    if flt.use_imu:
        flt.earth = ins.EarthModel(ep.earth_model, builder.origin, p.imu_earth_rotation)
        pose = vals.atPose3(keys.x)
        r_flat = pose.rotation().matrix()
        pos = builder.origin + builder.R_en @ pose.translation()
        r_local_T_flat = flt.earth.ecef_R_nav(pos).T @ builder.R_en     # flat -> local
        r_local = r_local_T_flat @ r_flat
        vel = r_local_T_flat @ np.asarray(vals.atVector(keys.v), float)
        flt.ins = ins.InsState(pos, vel, ins.dcm_to_quat(r_local))
        if pose_priors:
            cov = np.asarray(pose_priors[0].noiseModel().covariance(), float)
        else:
            cov = np.diag(np.r_[np.full(3, np.deg2rad(p.roll_pitch_prior_deg)), np.full(3, p.init_pos_sigma_m)] ** 2)
        t6 = np.zeros((6, 6))
        t6[:3, :3] = t6[3:, 3:] = r_local                              # [phi; dp] = blockdiag(C, C) [dtheta; dt]
        c6 = t6 @ cov @ t6.T
        P[ins.IA, ins.IA] = c6[:3, :3]
        P[ins.IP, ins.IP] = c6[3:, 3:]
        P[ins.IA, ins.IP] = c6[:3, 3:]
        P[ins.IP, ins.IA] = c6[3:, :3]
        P[ins.IV, ins.IV] = np.eye(3) * p.init_vel_sigma_mps ** 2
        P[ins.IBA, ins.IBA] = np.eye(3) * p.accel_bias_prior_mps2 ** 2
        P[ins.IBG, ins.IBG] = np.eye(3) * p.gyro_bias_prior_radps ** 2
        P[ins.ISA, ins.ISA] = np.eye(3) * ep.accel_scale_prior ** 2
        P[ins.ISG, ins.ISG] = np.eye(3) * ep.gyro_scale_prior ** 2
    else:
        flt.val[0:3] = np.asarray(vals.atPoint3(keys.x), float)
        flt.val[3:6] = np.asarray(vals.atVector(keys.v), float)
        flt.val[6:9] = np.asarray(vals.atVector(keys.a), float)
        P[0:3, 0:3] = np.eye(3) * p.init_pos_sigma_m ** 2
        P[3:6, 3:6] = np.eye(3) * p.init_vel_sigma_mps ** 2
        P[6:9, 6:9] = np.eye(3) * 9.0
    flt.val[flt.ic] = vals.atDouble(keys.c) * C_MPS
    flt.val[flt.id] = vals.atDouble(keys.d) * C_MPS
    P[flt.ic, flt.ic] = p.clock_prior_sigma_m ** 2
    P[flt.id, flt.id] = p.drift_prior_sigma_mps ** 2
    flt.P = P


def _predict(flt: _Filter, imu: ImuData | None, t_prev: float, t: float, builder: GraphBuilder) -> MotionPrediction:
    """Time update of state and covariance; returns the antenna/clock prediction for the slip detector."""
    p, ep = flt.p, flt.ep
    dt = t - t_prev
    nc = flt.n_core
    P0 = flt.P[:nc, :nc].copy()
    j0 = flt.antenna_jacobian()
    if flt.use_imu:
        r0 = flt.earth.ecef_R_nav(flt.ins.pos_ecef_m)
    ant0 = flt.antenna_ecef()
    phi = np.eye(nc)
    q = np.zeros((nc, nc))
    if flt.use_imu:
        pr = ins.propagate(flt.ins, imu.t_gps_s, imu.accel_mps2, imu.gyro_radps, t_prev, t, flt.earth, flt.inoise,
                           ep.substep_s)
        if pr.n_samples == 0:
            r_en = flt.earth.ecef_R_nav(flt.ins.pos_ecef_m)
            flt.ins.pos_ecef_m = flt.ins.pos_ecef_m + r_en @ (flt.ins.vel_nav_mps * dt)
            phi[ins.IP, ins.IV] = np.eye(3) * dt
            q[ins.IP, ins.IP] = np.eye(3) * ep.gap_pos_sigma_mps ** 2 * dt
            q[ins.IV, ins.IV] = np.eye(3) * ep.gap_vel_sigma_mps2 ** 2 * dt
            q[ins.IA, ins.IA] = np.eye(3) * 1e-6 * dt
        else:
            phi[:ins.INS_DIM, :ins.INS_DIM] = pr.phi
            q[:ins.INS_DIM, :ins.INS_DIM] = pr.q
            flt.omega_b = pr.gyro_last_radps
    else:
        phi[:9, :9] = fm.ca_transition(dt)
        q[:9, :9] = fm.ca_process_noise(dt, p.ca_jerk_psd_enu, builder.R_en)
        flt.val[:9] = phi[:9, :9] @ flt.val[:9]
    ic, id_ = flt.ic, flt.id
    phi[ic, id_] = dt
    q[np.ix_([ic, id_], [ic, id_])] = (fm.clock_process_noise(dt, p.clock_h) +
                                       fm.clock_process_noise(dt, p.base_clock_h)) * C_MPS ** 2
    flt.val[ic] += flt.val[id_] * dt
    P = flt.P
    P[:nc, :nc] = phi @ P0 @ phi.T + q
    P[:nc, nc:] = phi @ P[:nc, nc:]
    P[nc:, :nc] = P[:nc, nc:].T
    # prediction for the slip detector: antenna displacement and clock change with their covariance
    j1 = flt.antenna_jacobian()
    if flt.use_imu:
        r1 = flt.earth.ecef_R_nav(flt.ins.pos_ecef_m)
        m = r1 @ j1 @ phi - r0 @ j0
        cov_d = m @ P0 @ m.T + (r1 @ j1) @ q @ (r1 @ j1).T
    else:
        m = j1 @ phi - j0
        cov_d = m @ P0 @ m.T + j1 @ q @ j1.T
    e_c = np.zeros(nc)
    e_c[ic] = 1.0
    mc = e_c @ phi - e_c
    var_c = float(mc @ P0 @ mc + q[ic, ic])
    return MotionPrediction(flt.antenna_ecef() - ant0, cov_d, float(flt.val[id_] * dt), var_c)


def _clock_jump_check(flt: _Filter, inc, rows, H: np.ndarray, r: np.ndarray, counts) -> np.ndarray:
    """Receiver clock jump (millisecond resets): the median code innovation at the predicted state departs
    from zero by more than ``clock_jump_m``; the clock bias state is then restarted at the predicted clock
    plus that median. The median of the innovations is used, not the builder's code-fix clock, which a
    poor fix in a canyon can throw off by kilometres for one epoch. Returns the innovations (corrected for the
    restarted clock: every GNSS model is linear in it)."""
    ic = flt.ic
    code = np.array([row.kind == "code" for row in rows], bool)
    hc = H[:, ic]
    code &= np.abs(hc) > 0
    # the builder switched the clock's meaning this epoch (base fallback on/off: rover-base <-> rover clock)
    forced = bool(getattr(flt.b, "clock_switched", False))
    if code.sum() < (1 if forced else 3):
        return r
    # whitened code row: d(error)/d(clock [m]) = 1 / sigma, so the innovation in metres is r / H_clock
    med = float(np.median(r[code] / hc[code]))
    if abs(med) <= flt.p.clock_jump_m and not forced:
        return r
    log.info("t=%.1f: receiver clock jump of %.0f m, clock state restarted", inc.t_gps_s, med)
    flt.P[ic, :] = 0.0
    flt.P[:, ic] = 0.0
    flt.P[ic, ic] = flt.p.clock_prior_sigma_m ** 2
    flt.val[ic] += med
    counts["clock_resets"] += 1
    return r - hc * med


def _ambiguities(flt: _Filter, inc, e: GnssEpoch, priors_d, between_d, t: float) -> None:
    """Apply the builder's arc decisions to the ambiguity states (module docstring)."""
    new_keys = set(inc.new_amb_sigma)
    for key, (prev_key, sig) in inc.new_amb_sigma.items():
        if prev_key is not None and prev_key in flt.extra:
            tie = between_d.get(key)
            slip = float(tie.measured()) if tie is not None else 0.0
            j = flt.extra.pop(prev_key)
            flt.amb_last_t.pop(prev_key, None)
            flt.extra[key] = j
            flt.val[j] += slip
            flt.P[j, j] += sig * sig
        else:
            pr = priors_d.get(key)
            mean = float(pr.prior()) if pr is not None else float(inc.values.atDouble(key))
            s = _sigma_of(pr) if pr is not None else sig
            if flt.ep.amb_new_sigma_cyc is not None:
                s = max(s, flt.ep.amb_new_sigma_cyc * s / max(flt.p.amb_prior_sigma_cyc, 1e-9))
            flt.add_state(key, mean, s * s)
        flt.amb_last_t[key] = t
    lam = {(s, str(b)): float(w) for s, b, w in zip(e.sats, e.bands, e.wavelength_m)}
    tight = flt.ep.amb_tight_sigma2_cyc2
    for ch, arc in flt.b.arcs.items():
        if arc.last_t == t and arc.key not in new_keys and arc.key in flt.extra:
            unit2 = lam.get(ch, 0.19) ** 2 if arc.metres else 1.0
            j = flt.extra[arc.key]
            flt.P[j, j] += tight * unit2
            flt.amb_last_t[arc.key] = t
    stale = [k for k, tl in flt.amb_last_t.items() if t - tl > flt.ep.amb_max_gap_s]
    live = {a.key for a in flt.b.arcs.values()}
    stale += [k for k in flt.amb_last_t if k not in live and k not in stale]
    if stale:
        flt.remove_states(stale)


def _constants(flt: _Filter, inc, keys, priors_d, linear) -> None:
    """New constant variables (O, I(s), R, K, G(k)) with their priors, then their exact linear ties."""
    epoch_keys = {keys.x, keys.v, keys.b, keys.a, keys.c, keys.d}
    added = []
    for k in inc.values.keys():
        if k in epoch_keys or k in flt.extra or _sym(k)[0] == "N":
            continue
        pr = priors_d.get(k)
        scale = C_MPS if k == O_KEY else 1.0
        if pr is not None:
            flt.add_state(k, float(pr.prior()) * scale, (_sigma_of(pr) * scale) ** 2)
        else:
            flt.add_state(k, float(inc.values.atDouble(k)) * scale, flt.ep.constant_prior_sigma_m ** 2)
        added.append(k)
    if not added:
        return
    ties = [f for f in linear if all(k in flt.extra for k in f.keys()) and any(k in added for k in f.keys())]
    if ties:
        H, r = flt.linear_system(keys, ties, exact_scalars=True)
        flt.update(H, r)


def _iterated_update(flt: _Filter, keys, rows, needed, n_iter: int) -> None:
    """Iterated EKF update (Gauss-Newton on prior + measurements) for the first epoch's wide priors."""
    if not rows:
        return
    P0 = flt.P.copy()
    acc = np.zeros(flt.n)            # accumulated correction from the prior mean
    for it in range(n_iter):
        H, r = flt.linear_system(keys, [row.factor for row in rows])
        # x_{i+1} - x_prior = K (r + H (x_i - x_prior)); apply the difference to the current state
        PHt = P0 @ H.T
        S = H @ PHt + np.eye(H.shape[0])
        K = np.linalg.solve(S, PHt.T).T
        target = K @ (r + H @ acc)
        step = target - acc
        flt.feedback(step)
        acc = target
        if np.max(np.abs(step[:3])) < 1e-4:
            break
    ikh = np.eye(flt.n) - K @ H
    flt.P = ikh @ P0 @ ikh.T + K @ K.T
    flt.P = 0.5 * (flt.P + flt.P.T)


@functools.lru_cache(maxsize=1024)
def _chi2_threshold(dof: int, pfa: float) -> float:
    return float(chi2.ppf(1.0 - pfa, dof))


def innovation_test(a: np.ndarray, r: np.ndarray, p: np.ndarray, pfa_global: float = 0.2, pfa_local: float = 0.03,
                    min_keep: int = 0, max_reject: int | None = None) -> list[int]:
    """Section 4.3 innovation test, the same decisions as :func:`fgo_nav.estimators.fde.innovation_test`.

    Global chi-square test of ``r`` against ``C = A P A^T + I``, then the largest normalised innovation
    ``|r_i| / sqrt(C_ii)`` is rejected and the test repeated until it passes. Written for the filter's dense
    matrices: the chi-square quantiles are cached (``scipy.stats.chi2.ppf`` costs about 0.2 ms a call, one
    call per rejection) and ``C`` is factored with numpy (the filter runs OpenBLAS single-threaded).

    Returns:
        Indices of the rejected rows, in rejection order.
    """
    r = np.asarray(r, float)
    m = r.shape[0]
    if m == 0:
        return []
    ap = a @ p
    c_full = ap @ a.T + np.eye(m)
    c_full = 0.5 * (c_full + c_full.T)
    keep = np.ones(m, bool)
    rejected: list[int] = []
    limit = m if max_reject is None else max_reject
    while keep.sum() > max(min_keep, 0) and len(rejected) < limit:
        idx = np.flatnonzero(keep)
        c = c_full[np.ix_(idx, idx)]
        ri = r[idx]
        try:
            sse = float(ri @ np.linalg.solve(c, ri))
        except np.linalg.LinAlgError:
            break
        if sse <= _chi2_threshold(len(idx), pfa_global):
            break
        j = int(np.argmax(np.abs(ri) / np.sqrt(np.diag(c))))
        keep[idx[j]] = False
        rejected.append(int(idx[j]))
    return rejected


def _adapt_ambiguities(flt: _Filter, rows, rejected: set, run: dict, counts, keys=None) -> None:
    """Re-open the ambiguity of a channel whose phase keeps failing the innovation test.

    The re-opened state is re-centred on the value that zeroes the channel's phase innovation at the updated
    state (``keys``: the epoch's keys; None keeps the old mean). Only inflating the variance is not enough
    for a gross error: with G30's arc continued across its loss of lock on simulated suburban seed 5 (a missed
    loss of lock, 338,563 cycles), the state stayed thousands of sigmas off its phase, every row was rejected
    again and the filter re-opened it 127 times in 265 s without ever using the channel. For a small error
    (a reflection) the next update would move the wide state there anyway. The reference satellite has no
    row of its own: a wrong reference arc fails every DD of its group, whose members are all re-centred by
    the same amount, which leaves the DDs consistent."""
    bad = {(rows[j].sat, rows[j].band) for j in rejected if rows[j].kind == "phase"}
    bad_rows = {}
    for j in rejected:
        if rows[j].kind == "phase":
            bad_rows.setdefault((rows[j].sat, rows[j].band), rows[j])
    for ch in list(run):
        if ch not in bad:
            run.pop(ch)
    sig2 = flt.p.amb_prior_sigma_cyc ** 2
    for ch in bad:
        run[ch] = run.get(ch, 0) + 1
        if run[ch] >= flt.ep.amb_reset_after:
            arc = flt.b.arcs.get(ch)
            if arc is not None and arc.key in flt.extra:
                j = flt.extra[arc.key]
                row = bad_rows.get(ch)
                if keys is not None and row is not None and arc.key in row.factor.keys():
                    H, r = flt.linear_system(keys, [row.factor])
                    if H.shape[0] == 1 and abs(H[0, j]) > 0 and np.isfinite(r[0]):
                        flt.val[j] += float(r[0] / H[0, j])
                # GLONASS arcs are in metres: the prior in cycles times a nominal L1 wavelength
                unit2 = 0.19 ** 2 if arc.metres else 1.0
                flt.P[j, :] = 0.0
                flt.P[:, j] = 0.0
                flt.P[j, j] = sig2 * unit2
                counts["ambiguity_resets"] += 1
                log.info("ambiguity of %s re-opened after %d rejected epochs", ch, run[ch])
            run.pop(ch)


def _constraints(flt: _Filter, keys, imu: ImuData, t: float, stationary: bool, counts, prev_t=None,
                 nhc_factor=None) -> None:
    """ZUPT/ZARU at a stop, NHC while moving, each gated by a chi-square test on its innovation.

    ``nhc_factor``: the epoch's NHC factor built elsewhere (the smoother's IMU-rate container from the graph's
    constraint provider, same rows and sigmas as the filter's own :func:`factors.vehicle.nhc_rate_factor`,
    linearised at the builder's prediction): used instead of building the filter's own.
    """
    ep = flt.ep
    speed = float(np.linalg.norm(flt.ins.vel_nav_mps))
    facs = []
    if stationary and speed < ep.immobility.speed_threshold_mps:
        if ep.zupt:
            facs.append(fv.zupt_factor(keys.v, ep.zupt_sigma_mps))
            counts["zupt"] += 1
        if ep.zaru:
            i0 = int(np.searchsorted(imu.t_gps_s, t - ep.immobility.window_s, side="left"))
            i1 = int(np.searchsorted(imu.t_gps_s, t, side="left"))
            sel = slice(i0, i1)
            if i1 - i0 >= 2:
                w_ie = flt.earth.rates(flt.ins.pos_ecef_m, np.zeros(3))[0]
                expected = flt.nav_R_body().T @ w_ie
                # the builder's bias is that of uncorrected-for-scale rates; the scale part is negligible at rest
                facs.append(fv.zaru_factor(keys.b, imu.gyro_radps[sel].mean(0), ep.zaru_sigma_radps, expected))
                counts["zaru"] += 1
    elif ep.nhc and speed > ep.nhc_min_speed_mps:
        sig = fv.nhc_sigmas(speed, ep.vehicle.nhc_speed_factors, ep.vehicle.nhc_floor_mps)
        body_R_vehicle = np.asarray(ep.vehicle.vehicle_R_body, float).T
        if nhc_factor is not None:
            facs.append(nhc_factor)
        elif ep.vehicle.nhc_rate_hz and prev_t is not None:
            # the smoother's IMU-rate NHC rows (factors.vehicle.NhcRateSamples): all functions of this epoch's
            # pose, velocity and bias, so one update holds them
            bias = np.concatenate([flt.ins.accel_bias_mps2, flt.ins.gyro_bias_radps])
            if flt.nhc_cache is None:
                flt.nhc_cache = fv.NhcRateCache(imu, ep.vehicle.nhc_rate_hz)
            smp = flt.nhc_cache.get(prev_t, t, bias)
            g = float(-flt.earth.rates(flt.ins.pos_ecef_m, np.zeros(3))[2][2])
            pose = flt.pose_flat()
            vel = flt.graph_C_local() @ flt.ins.vel_nav_mps
            fv.nhc_rate_set_sigmas(smp, pose.rotation().matrix(), vel, ep.vehicle.nhc_speed_factors,
                                   ep.vehicle.nhc_floor_mps, g)
            facs.append(fv.nhc_rate_factor(keys.x, keys.v, keys.b, smp, g, ep.vehicle.vehicle_R_body,
                                           ep.vehicle.nhc_lever_arm_body_m))
        else:
            off = fv.nhc_offset_body_mps(flt.omega_b, ep.vehicle.nhc_lever_arm_body_m)
            facs.append(fv.nhc_factor(keys.x, keys.v, float(sig[0]), float(sig[1]), body_R_vehicle, off))
        counts["nhc"] += 1
    if not facs:
        return
    for f in facs:
        H, r = flt.linear_system(keys, [f])
        s_mat = H @ flt.P @ H.T + np.eye(H.shape[0])
        if float(r @ np.linalg.solve(s_mat, r)) > _chi2_threshold(H.shape[0], ep.constraint_pfa):
            counts["rejected"] += 1
            continue
        flt.update(H, r)


def _write(sol: Solution, i: int, t: float, flt: _Filter) -> None:
    sol.t_gps_s[i] = t
    sol.pos_ecef_m[i] = flt.antenna_ecef()
    sol.clock_m[i] = flt.val[flt.ic]
    nc = flt.n_core
    j = flt.antenna_jacobian()
    cov = j @ flt.P[:nc, :nc] @ j.T
    if flt.use_imu:
        r = flt.nav_R_body()
        sol.vel_enu_mps[i] = flt.ins.vel_nav_mps + r @ np.cross(flt.omega_b, flt.lever)
        sol.rpy_rad[i] = nav_R_body_to_rpy(r)
    else:
        r_en = flt.b.R_en
        sol.vel_enu_mps[i] = r_en.T @ flt.val[3:6]
        cov = r_en.T @ cov @ r_en
    sol.std_enu_m[i] = np.sqrt(np.clip(np.diag(cov), 0.0, None))


def _keep_cov(flt: _Filter, i: int, cov_pv, imu_pos, imu_vel) -> None:
    if flt.use_imu:
        imu_pos[i] = flt.ins.pos_ecef_m
        imu_vel[i] = flt.ins.vel_nav_mps
        cov_pv[i] = flt.P[:6, :6]
    else:
        r_en = flt.b.R_en
        imu_pos[i] = flt.val[0:3]
        imu_vel[i] = r_en.T @ flt.val[3:6]
        t6 = np.zeros((6, 6))
        t6[:3, :3] = t6[3:, 3:] = r_en.T
        cov_pv[i] = t6 @ flt.P[:6, :6] @ t6.T
