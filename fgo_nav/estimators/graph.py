"""The factor-graph estimator: keys, per-epoch increments and the driver ``solve_graph``.

Variables (one place assigns keys; every solver consumes the same per-epoch stream)
-----------------------------------------------------------------------------------
=====  =====================================================================================================
key    variable
=====  =====================================================================================================
X(k)   ``Pose3`` nav_T_body (IMU modes): IMU pose in the ENU nav frame anchored at the first epoch's initial
       position; GNSS factors are the ``...Arm`` ones with ``ecef_T_nav`` and the lever arm.
P(k)   ``Point3`` antenna position in ECEF (modes without IMU), with the plain GNSS factors.
V(k)   velocity: nav (ENU) of the IMU with an IMU, ECEF of the antenna without.
A(k)   acceleration ECEF (constant-acceleration model, no IMU).
B(k)   ``imuBias.ConstantBias``.
C(k)   receiver clock [s]: rover-base single-difference clock in the differential modes (what SD code and
       GLONASS SD phase see), rover clock in standalone.
D(k)   drift of C [s/s].
O      one variable: minus the base clock drift [s/s] (pinned to 0 in standalone). Doppler measures the
       ROVER drift = D(k) - O; the native DopplerFactor computes drift = (curr - prev)/dt, so it gets keys
       (prev=O, curr=D(k)) with dt = 1 s: exact and instantaneous, unlike a bias difference over the epoch.
N(j)   single-difference ambiguity of one arc: CYCLES for GPS/Galileo/BeiDou/QZSS (DD phase factors), METRES
       for GLONASS (SD phase, float, absorbing the phase inter-channel bias).
I(s)   code inter-system bias correction of system s [m] (``DifferentialPseudorangeFactor``: corr = -bias).
G(k)   GLONASS code correction of frequency number k (index k + 8) [m]; tied by an exact linear factor to
       R (b_r) and K (b_ICB): corr_k = -(b_r + k b_ICB) (paper Eq. 7), within ``glo_icb_tie_sigma_m``.
=====  =====================================================================================================

Factors per epoch: IMU (``CombinedImuFactor``) or constant-acceleration model, two-state clock model (exact
linear native factor), weak clock prior from the code (GTSAM_NOTES pitfall 3), SD code, DD phase (one
reference satellite per constellation and band, highest elevation, kept while usable), GLONASS SD
code/phase, rover Doppler, ambiguity priors/ties from the slip decisions, and whatever the extra factor
providers add (vehicle constraints).

Decisions worth knowing
-----------------------
* Clocks: SD code and GLONASS SD phase see the rover-base clock difference C(k); its two-state model (paper
  4.1) uses the rover TCXO plus the base OCXO h-parameters. Doppler sees the rover drift D(k) - O. The
  weak per-epoch clock prior and the priors of new arcs are centred on this epoch's code-only fix, not on
  the prediction (otherwise a zero-noise campaign is biased by prediction error times prior weight).
* Sagnac: the native factors add their own Sagnac term; the builders in ``factors.gnss`` compensate it
  because GnssEpoch satellite positions are already rotated.
* Single differences are corrected for the modelled rover-base atmosphere (``base_iono_m``/``base_tropo_m``
  of the pairing): 3 km and 25 m of height difference left a 1 cm / 2.5 cm bias in zero-noise simulations.
* FDE (section 4.3) uses the joint marginal of the previous state and of the ambiguity/bias variables the
  new rows touch (iSAM2 ``jointMarginalCovariance``), propagated to the predicted state to first order;
  the clock is tested at its prediction, not at the (possibly outlier-contaminated) code fix. The batch
  solver runs the same online machinery in a forward fixed-lag pass and optimises the accepted rows.
* Indeterminant systems (solvers module docstring): ``isam2`` factorises with QR, the fixed-lag smoother
  with Cholesky; on IndeterminantLinearSystem a solver rebuilds itself from its own factors with QR, then
  with regularising priors, so the error never reaches the user (``stats["solver_fallbacks"]``).
* Arcs are not continued across a gap longer than the solver's ``max_key_age_s`` (iSAM2 10 s, fixed-lag
  0.8 lag), nor across an epoch where the detector broke the channel while the graph did not use its phase
  (:meth:`GraphBuilder._forget_broken_arcs`).

Extra factor providers (hook for ZUPT/NHC/ZARU): callables
``provider(i, t_gps_s, keys: EpochKeys, predicted: gtsam.Values, builder) -> list[gtsam.NonlinearFactor]``
called once per epoch after the motion factors are built; ``predicted`` holds the initial values of this
epoch's new keys (pose, velocity, bias), ``builder.imu`` the IMU data. Returned factors go into the same
increment (and into the batch graph). A provider with a method ``replaces_motion(i) -> bool`` returning True
for this epoch (it tied the epoch to the previous one with zero-motion factors, a stop) has the epoch's
``CombinedImuFactor`` dropped. A provider with ``shares_stop_state(i, t_gps_s, builder, prev_state) -> bool``
is asked before the epoch's keys are assigned: True (the epoch and the previous one are in the same stop) gives
the epoch the previous epoch's pose, velocity and bias keys (no new values, no IMU factor; only its clock
states are new), so that a stop is one pose/velocity/bias state (``[constraints] stop_states = "shared"``).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors import gnss as fg
from factors import motion as fm
from fgo_nav.cycle_slip import _median     # np.median's value bit for bit, ~10x faster (test_detector_speed)
from fgo_nav.errors import ConfigError
from fgo_nav.gnss.geodesy import ecef_to_geodetic
from fgo_nav.frames import ecef_R_enu, ecef_T_nav_pose, nav_R_body_to_rpy, rpy_to_nav_R_body
from fgo_nav.gnss.constants import C_MPS
from fgo_nav.records import (ARC_CONTINUE, ARC_NEW, LLI_SLIP, GnssEpoch, ImuData, MotionPrediction, SlipDecision,
                             Solution)
from fgo_nav.estimators import fde as fde_mod
from fgo_nav.estimators.solvers import FixedLagSolver, Isam2Solver, batch_optimize, isam2_params, lm_signal_hook

log = logging.getLogger(__name__)

MODES = ("float-rtk", "gnss-ins", "float-rtk-ins", "standalone", "dgnss")
SOLVERS = ("batch", "isam2", "fixed-lag")
BATCH_FORWARDS = ("fixed-lag", "ekf")      # GraphParams.batch_forward
IMU_REQUIRED = ("gnss-ins", "float-rtk-ins")
PHASE_MODES = ("float-rtk", "float-rtk-ins")
QUALITY = {"float-rtk": 2, "float-rtk-ins": 2, "gnss-ins": 4, "dgnss": 4, "standalone": 5,
           "fixed-rtk": 2, "fixed-rtk-ins": 2}   # fixed modes: 2 float epochs, 1 fixed (graph_fixing)

X = lambda k: gtsam.symbol("X", k)  # noqa: E731
P = lambda k: gtsam.symbol("P", k)  # noqa: E731
V = lambda k: gtsam.symbol("V", k)  # noqa: E731
A = lambda k: gtsam.symbol("A", k)  # noqa: E731
B = lambda k: gtsam.symbol("B", k)  # noqa: E731
C = lambda k: gtsam.symbol("C", k)  # noqa: E731
D = lambda k: gtsam.symbol("D", k)  # noqa: E731
N = lambda k: gtsam.symbol("N", k)  # noqa: E731
O_KEY = gtsam.symbol("O", 0)
R_KEY = gtsam.symbol("R", 0)
K_KEY = gtsam.symbol("K", 0)
SYS_INDEX = {"G": 0, "R": 1, "E": 2, "C": 3, "J": 4}


# iSAM2 wildfire threshold of the causal online solver (solve_graph)
ONLINE_WILDFIRE = 1e3

# ties of re-keyed long-lived variables (GraphBuilder.rekey_s): effectively exact equalities
REKEY_AMB_SIGMA_CYC = 1e-4          # the paper's slip-free 1e-8 cycle^2
REKEY_O_SIGMA = 1e-4 / C_MPS        # base drift [s/s]: 0.1 mm/s (1 um/s made Cholesky indeterminate)
REKEY_ISB_SIGMA_M = 1e-4


def I_KEY(system: str) -> int:  # noqa: N802
    return gtsam.symbol("I", SYS_INDEX[system])


def I_SA_KEY(system: str) -> int:  # noqa: N802
    """Inter-system bias of the rover's undifferenced code (base-fallback epochs of the differential modes)."""
    return gtsam.symbol("I", 10 + SYS_INDEX[system])


def G_KEY(k: int) -> int:  # noqa: N802
    return gtsam.symbol("G", int(k) + 8)


class NoInitialFix(ValueError):
    """The first epoch of a run has neither an initial solution nor 4 usable code measurements."""


@dataclass(frozen=True)
class GraphParams:
    """Everything the graph needs (paper defaults where the paper gives them).

    Attributes:
        noise: GNSS sigmas and weighting (``factors.gnss.GnssNoise``).
        standalone_code_sigma_m: zenith sigma of undifferenced code (absorbs iono/tropo model errors) [m].
        elevation_mask_deg, cn0_mask_dbhz: a-priori masks (paper section 4.3: 10 deg, 35 dB-Hz).
        phase_cn0_mask_dbhz: C/N0 mask of the carrier-phase rows alone ([gnss] phase_cn0_mask_dbhz); code and
            Doppler keep ``cn0_mask_dbhz``. None: ``cn0_mask_dbhz`` (the same rows bit for bit).
        systems: systems used.
        use_doppler: add rover Doppler factors.
        clock_h: rover oscillator h-parameters (Table 2, TCXO); base_clock_h: base (OCXO), added to Q.
        clock_prior_sigma_m: weak per-epoch prior on the clock from the code (pitfall 3) [m].
        drift_prior_sigma_mps: prior on the first drift [m/s]; base_drift_sigma_mps: prior on O [m/s].
        clock_jump_m: a code clock that departs from the clock prediction by more than this breaks the bias
            chain (receiver millisecond jumps) [m].
        base_fallback: in the differential modes, epochs without a base epoch (base dropout, beyond
            ``max_base_age_s``) use the rover's undifferenced code of the CDMA systems (standalone, own
            inter-system biases, quality 5) instead of no code at all; the clock variable then holds the rover
            clock and its chain is broken at each switch (both ways); phase resumes with the base.
        ca_jerk_psd_enu: constant-acceleration model PSD [m^2/s^5] (paper [0.7, 0.7, 0.2]).
        amb_prior_sigma_cyc: prior of a new SD ambiguity arc [cycles] (pitfall 3).
        amb_same_key_sigma2_cyc2: an ARC_CONTINUE with zero slip and a tie variance at most this keeps the
            same ambiguity variable (a 1e-8 cycle^2 tie is equivalent); otherwise a new variable and a tie.
        isb_prior_sigma_m: inter-system bias prior [m]; estimate_isb: estimate a code inter-system bias per
            system other than the clock's (off: assume zero, e.g. identical rover and base receivers); glo_*: GLONASS ICB model (Eq. 7-8) and an optional
            pre-calibration table {frequency number: code bias [m]} subtracted from the SD code.
        sd_tropo_correction: correct single differences for the modelled rover-base atmosphere difference
            (``GraphBuilder._sd_atmo``).
        lever_arm_body_m: IMU to antenna in body FRD [m].
        imu_noise: Table 1 (``factors.motion.ImuNoise``); imu_earth_rotation: model the Earth rate.
        accel_bias_prior_mps2, gyro_bias_prior_radps: turn-on bias priors.
        roll_pitch_prior_deg, yaw_prior_deg, yaw_unknown_prior_deg: initial attitude priors.
        yaw_init_speed_mps: speed from which the velocity direction gives the initial yaw.
        init_pos_sigma_m, init_vel_sigma_mps: priors on the first epoch.
        init_reset_m: when a prediction is farther than this from the initial solution, the initial solution
            is used as initial value instead.
        init_reset_vote_m: opt-in (None: off, every reset kept): a reset by more than this is undone when this
            epoch's own code fix (from the prediction) lies within ``10 * init_pos_sigma_m`` of the prediction
            and closer to it than to the initial solution, i.e. the initialiser is the outlier (a canyon DGNSS
            fix 1.5 km off while motion model and code agree; ``GraphBuilder._vote_reset``) [m]. Not the default:
            on the simulated urban campaigns 300 m was not better overall (helpers/notes/s7/reset-clock.md).
        lag_s: fixed-lag smoother lag [s]; batch_forward_lag_s: lag of the forward (FDE/initialisation) pass
            of the batch solver.
        batch_forward: the batch solver's forward pass ([solver] batch_forward), which decides the rows the
            smoother gets (innovation test), aids the slip detector and gives the smoother its initial values:
            ``"fixed-lag"`` (a fixed-lag smoother of ``batch_forward_lag_s`` over the builder's stream, the
            test of :func:`_fde_filter` at its prediction) or ``"ekf"`` (the tightly coupled EKF of
            :mod:`fgo_nav.estimators.ekf` over the same stream, :class:`~fgo_nav.estimators.ekf.EkfStepper`:
            its accepted rows and its state estimates, ambiguities and constants included, become the smoother's
            factors and initial values, and the slip detector gets the filter's prediction as with the ``ekf``
            solver; float modes only). With ``"ekf"`` the builder keeps ambiguity arcs across gaps of up to the
            filter's ``EkfParams.amb_max_gap_s`` and every late stop factor (no window marginalises keys), the
            filter applies its own vehicle constraints (ZUPT/ZARU its own, NHC the providers' container of the
            epoch; the graph's factors go to the smoother), its modelled
            differential-atmosphere correction (``EkfParams.diff_atmosphere``) is not applied (the smoother's
            measurement model stays the graph's) and the forward ``std_enu_m`` is the filter's.
        batch_workers: processes of the batch's fixed-lag forward pass ([solver] batch_workers): 2 splits a
            campaign of at least ``batch_split_min_epochs`` epochs in time at a moving epoch, the second half's
            forward pass starting ``batch_split_warmup_s`` earlier in a forked child; every ambiguity arc starts
            afresh at the junction (:mod:`fgo_nav.estimators.batch_split`). Needs the caller's ``split_factory``.
        fde: innovation tests on (pfa_global, pfa_local paper 0.2/0.03); fde_min_keep: minimum rows kept.
        fde_max_reject: without an IMU (constant-acceleration model), when the test at the prediction would
            reject more rows than this, the prediction (not the measurements) is taken to be at fault and the
            epoch is re-tested with its state covariance inflated, at most this many rows then rejected
            ([fde] max_rejections; None: off).
        robust: None, "huber" or "cauchy" on the GNSS factors; robust_k: kernel parameter (whitened units). The
            FDE tests the rows without the kernel (``fde.plain_gaussian``); the accepted rows keep it.
        nlos_code_sigma_factor: code sigma multiplier of the channels the slip detector's C/N0 reflection screen
            suspects of NLOS reception ([gnss] nlos_code_sigma_factor; 1: off). Modes without phase run no
            detector and are unaffected. nlos_code_margin_db: for this, the screen's thresholds lowered by this
            much ([gnss] nlos_code_margin_db).
        batch_max_iterations: LM iterations.
        batch_kernel_all_rows: batch with a ``robust`` kernel only: the forward pass (FDE, initial values) runs
            on Gaussian rows and the smoother gets EVERY GNSS row under the kernel, the forward FDE's rejections
            included: the kernel then down-weights at the converged state, where the innovation test had only
            the prediction (simulated urban canyon: see ``[fde] robust_kernel_batch``).
        batch_ordering: elimination ordering of the batch solve with vehicle constraints: ``"metis"`` (computed in
            a child process, COLAMD when that fails: ``fgo_nav.estimators.ordering``; 1.6x faster LM at 1 h) or
            ``"colamd"``.
        isam2_rekey_s: with the ``isam2`` solver, ambiguity arcs, the base-drift offset O and the inter-system
            biases get a new variable every this many seconds, tied to the previous one by an exact equality
            (GraphBuilder._rekey_constants); None or 0: off. Same model, bounded per-variable factor lists.
    """

    noise: fg.GnssNoise = field(default_factory=fg.GnssNoise)
    standalone_code_sigma_m: float = 3.0
    elevation_mask_deg: float = 10.0
    cn0_mask_dbhz: float = 35.0
    phase_cn0_mask_dbhz: float | None = None
    systems: tuple = ("G", "E", "C", "J", "R")
    use_doppler: bool = True
    clock_h: tuple = fm.TCXO_H
    base_clock_h: tuple = fm.OCXO_H
    clock_prior_sigma_m: float = 30.0
    drift_prior_sigma_mps: float = 100.0
    base_drift_sigma_mps: float = 30.0
    clock_jump_m: float = 1000.0
    base_fallback: bool = True
    ca_jerk_psd_enu: tuple = (0.7, 0.7, 0.2)
    amb_prior_sigma_cyc: float = 20.0
    amb_same_key_sigma2_cyc2: float = 1e-6
    isb_prior_sigma_m: float = 10.0
    sd_tropo_correction: bool = True
    estimate_isb: bool = True
    glo_icb_tie_sigma_m: float = 0.5
    glo_br_prior_sigma_m: float = 100.0
    glo_icb_prior_sigma_m: float = 5.0
    glo_icb_table_m: dict = field(default_factory=dict)
    lever_arm_body_m: tuple = (0.0, 0.0, 0.0)
    imu_noise: fm.ImuNoise = field(default_factory=fm.ImuNoise)
    imu_earth_rotation: bool = True
    # how IMU samples are integrated (factors.motion.preintegrate): "hold" (GTSAM's zero-order hold; exact for
    # data generated that way, tests/synthetic.py) or "linear" (instantaneous samples: both simulators, real
    # logs; what the EKF assumes). The pipeline sets "linear".
    imu_interp: str = "hold"
    accel_bias_prior_mps2: float = 0.1
    gyro_bias_prior_radps: float = 5e-3
    roll_pitch_prior_deg: float = 3.0
    yaw_prior_deg: float = 10.0
    yaw_unknown_prior_deg: float = 90.0
    yaw_init_speed_mps: float = 2.0
    init_pos_sigma_m: float = 30.0
    init_vel_sigma_mps: float = 5.0
    init_reset_m: float = 30.0
    init_reset_vote_m: float | None = None
    lag_s: float = 10.0
    batch_forward_lag_s: float = 5.0
    batch_forward: str = "fixed-lag"
    batch_workers: int = 2
    batch_split_min_epochs: int = 1800
    batch_split_warmup_s: float = 60.0
    fde: bool = True
    fde_pfa_global: float = 0.2
    fde_pfa_local: float = 0.03
    fde_min_keep: int = 4
    fde_max_reject: int | None = 10
    robust: str | None = None
    robust_k: float = 1.345
    nlos_code_sigma_factor: float = 1.0
    nlos_code_margin_db: float = 0.0
    batch_max_iterations: int = 100
    batch_kernel_all_rows: bool = False
    batch_ordering: str = "metis"
    isam2_rekey_s: float | None = 30.0


@dataclass
class EpochKeys:
    """Keys of one epoch's state (None where the mode has no such variable)."""

    index: int
    t_gps_s: float
    x: int
    v: int
    c: int
    d: int
    b: int | None = None
    a: int | None = None
    pose: bool = True


@dataclass
class GnssRow:
    """One GNSS factor of an epoch, with what FDE and statistics need."""

    kind: str           # "code", "phase", "doppler"
    sat: str
    band: str
    factor: gtsam.NonlinearFactor


@dataclass
class EpochIncrement:
    """What the builder emits per epoch; every solver consumes exactly this."""

    index: int
    t_gps_s: float
    keys: EpochKeys
    factors: gtsam.NonlinearFactorGraph         # motion, clock, priors, ambiguity ties, providers
    gnss: list                                  # GnssRow
    values: gtsam.Values                        # initial values of the new keys
    timestamps: dict                            # key -> time, incl. refreshed long-lived keys
    process_cov: dict                           # key -> additive predicted covariance (FDE)
    prev_keys: EpochKeys | None = None
    new_amb_sigma: dict = field(default_factory=dict)   # new ambiguity key -> prior/tie sigma


@dataclass
class EpochState:
    """Estimate of one epoch read back from a solver (what the builder needs to predict the next one)."""

    pose: gtsam.Pose3 | None
    pos_ecef_m: np.ndarray
    vel: np.ndarray
    clock_s: float
    drift: float
    bias: gtsam.imuBias.ConstantBias | None = None
    accel: np.ndarray | None = None
    offset: float = 0.0


class LliSlipSource:
    """Default slip rule: LLI bit 0 on rover or base, or a channel absent at the previous epoch -> ARC_NEW."""

    def __init__(self):
        self._seen_prev: set = set()

    def __call__(self, epoch: GnssEpoch, prediction: MotionPrediction | None = None) -> dict:
        out = {}
        seen = set()
        for j, sat in enumerate(epoch.sats):
            ch = (sat, str(epoch.bands[j]))
            lli = int(epoch.lli[j]) & LLI_SLIP
            if epoch.base_lli is not None:
                lli |= int(epoch.base_lli[j]) & LLI_SLIP
            if not np.isfinite(epoch.phase_cyc[j]):
                continue
            seen.add(ch)
            new = bool(lli) or ch not in self._seen_prev
            out[ch] = SlipDecision(action=ARC_NEW if new else ARC_CONTINUE, detected=bool(lli), lli=bool(lli))
        self._seen_prev = seen
        return out


@dataclass
class _Arc:
    key: int
    last_t: float
    metres: bool
    born_t: float | None = None     # creation time of ``key`` (re-keying of long arcs, GraphBuilder.rekey_s)


def _code_fix(sat_pos: np.ndarray, meas: np.ndarray, x0: np.ndarray, w: np.ndarray, n_iter: int = 10):
    """Tiny Gauss-Newton position + clock fix [m] (initialisation only)."""
    x = np.array(x0, float)
    clk = 0.0
    # the design matrix's clock column and the weights do not change between iterations; the norms are
    # numpy's own formulas (np.linalg.norm: sqrt of the summed squares; sqrt(x.x) for one vector)
    h = np.empty((len(sat_pos), 4))
    h[:, 3] = 1.0
    sw = np.sqrt(w)
    for _ in range(n_iter):
        los = sat_pos - x
        rho = np.sqrt(np.add.reduce(los * los, axis=1))
        h[:, :3] = -los / rho[:, None]
        r = meas - (rho + clk)
        dx, *_ = np.linalg.lstsq(h * sw[:, None], r * sw, rcond=None)
        x += dx[:3]
        clk += dx[3]
        d3 = dx[:3]
        if math.sqrt(d3.dot(d3)) < 1e-4:
            break
    return x, clk


class GraphBuilder:
    """Assigns keys and builds the per-epoch increments (see module docstring)."""

    def __init__(self, params: GraphParams, mode: str, imu: ImuData | None, init: Solution | None,
                 slip_source=None, providers=None, origin_ecef_m=None):
        if mode not in MODES:
            raise ConfigError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}", key="mode")
        if mode in IMU_REQUIRED and imu is None:
            raise ConfigError(f"mode {mode!r} needs IMU data", key="mode")
        self.p = params
        self.mode = mode
        self.use_imu = imu is not None and mode != "float-rtk"
        self.imu = imu if self.use_imu else None
        self.use_phase = mode in PHASE_MODES
        self.differential = mode != "standalone"
        self.init = init
        self.slip_source = slip_source or LliSlipSource()
        # the GNSS factors' kernel with its width ([fde] robust_k; the factor builders default to 1.345)
        self._robust = None if params.robust is None else (params.robust, float(params.robust_k))
        self.n_code_suspects = 0     # code rows whose sigma the reflection screen inflated
        self.providers = list(providers or [])
        self.origin = None if origin_ecef_m is None else np.asarray(origin_ecef_m, float)
        self.lever = np.asarray(params.lever_arm_body_m, float) if self.use_imu else np.zeros(3)
        self.max_key_age_s = np.inf
        # re-keying of long-lived scalar variables (iSAM2, see _rekey_constants): None = off
        self.rekey_s: float | None = None
        self.estimate_fn = None         # key -> current estimate (initial value of a re-keyed variable)
        self.n_reset_vetoed = 0         # 30-m resets undone by the epoch's code fix (_vote_reset)
        self._current: dict = {}        # base key (O_KEY, I_KEY(s)) -> (current key, creation time)
        self._n_rekey = 0
        self.arcs: dict = {}
        self.refs: dict = {}
        self.n_amb = 0
        self.constant_keys: set = set()
        self.prev_keys: EpochKeys | None = None
        self.prev_t: float | None = None
        self.prev_state: EpochState | None = None
        self.yaw_known = False
        self.clock_sys = None
        self.standalone_now = False     # this epoch: base fallback (rover undifferenced code)
        self.clock_kind = None          # "sd" or "rx": what the clock variable held at the last epoch with code
        self.fallback_epochs: set = set()
        self.clock_switched = False     # this epoch: the clock variable changed meaning (chain broken)
        self._imu_params = None
        if init is not None and len(init.t_gps_s):
            self._init_t = np.asarray(init.t_gps_s, float)
        else:
            self._init_t = None
        self.geom = None
        self._vf_memo = None            # (epoch, rover, base variance factors) of the epoch being built

    # -------------------------------------------------------------------------------------------
    def _setup_origin(self, epoch: GnssEpoch, x0: np.ndarray) -> None:
        self.origin = np.asarray(x0, float) if self.origin is None else self.origin
        self.R_en = ecef_R_enu(self.origin)
        if self.use_imu:
            self.geom = fg.Geometry(ecef_T_nav_pose(self.origin), self.lever)
            self._imu_params = fm.imu_params(self.p.imu_noise, self.origin, self.p.imu_earth_rotation)
        else:
            self.geom = fg.Geometry(None)

    def _init_row(self, t: float):
        if self._init_t is None:
            return None
        it = self._init_t
        if getattr(self, "_init_t_increasing", None) is None:
            self._init_t_increasing = bool(np.all(np.diff(it) > 0))
        if self._init_t_increasing:
            # the nearest of the two neighbours (the earlier on a tie, as argmin): O(log n), not O(n) an epoch
            k = int(np.searchsorted(it, t))
            j = k if k == 0 or (k < len(it) and abs(it[k] - t) < abs(it[k - 1] - t)) else k - 1
        else:
            j = int(np.argmin(np.abs(it - t)))
        if abs(self._init_t[j] - t) > 0.05 or not np.all(np.isfinite(self.init.pos_ecef_m[j])):
            return None
        return j

    def _init_velocity_enu(self, j) -> np.ndarray | None:
        if j is None:
            return None
        v = self.init.vel_enu_mps[j]
        if np.all(np.isfinite(v)):
            return np.asarray(v, float)
        # finite differences of the initial positions
        t = self._init_t
        jj = [k for k in (j - 1, j + 1) if 0 <= k < len(t) and np.all(np.isfinite(self.init.pos_ecef_m[k]))]
        if len(jj) == 0:
            return None
        k = jj[-1]
        dt = t[k] - t[j]
        if abs(dt) < 1e-3:
            return None
        return self.R_en.T @ (self.init.pos_ecef_m[k] - self.init.pos_ecef_m[j]) / dt

    # -------------------------------------------------------------------------------------------
    def _mask(self, e: GnssEpoch, cn0_mask_dbhz: float | None = None) -> np.ndarray:
        p = self.p
        cn0_mask_dbhz = p.cn0_mask_dbhz if cn0_mask_dbhz is None else cn0_mask_dbhz
        ok = np.asarray(e.sat_ok, bool).copy()
        # set membership, not np.isin (~6 us an epoch): the same flags for str system letters
        wanted = set(p.systems)
        ok &= np.fromiter((s in wanted for s in np.asarray(e.systems).tolist()), bool, len(ok))
        ok &= np.asarray(e.el_rad) >= np.deg2rad(p.elevation_mask_deg)
        cn0 = np.asarray(e.cn0_dbhz, float)
        ok &= ~(np.isfinite(cn0) & (cn0 < cn0_mask_dbhz))
        ok &= np.all(np.isfinite(e.sat_pos_ecef_m), axis=1)
        return ok

    def _initial_attitude(self, epochs_t0: float) -> tuple[np.ndarray, bool]:
        """Roll/pitch from gravity in the first second, yaw from the initial velocity direction."""
        imu = self.imu
        sel = (imu.t_gps_s >= epochs_t0 - 0.5) & (imu.t_gps_s <= epochs_t0 + 1.0)
        if sel.sum() < 5:
            sel = np.arange(len(imu.t_gps_s)) < 100
        f = imu.accel_mps2[sel].mean(axis=0)
        roll = math.atan2(-f[1], -f[2])
        pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
        yaw, known = 0.0, False
        if self._init_t is not None:
            for j in range(len(self._init_t)):
                if self._init_t[j] < epochs_t0 - 0.05:
                    continue
                v = self._init_velocity_enu(j)
                if v is not None and math.hypot(v[0], v[1]) > self.p.yaw_init_speed_mps:
                    yaw_move = math.atan2(v[0], v[1])  # heading clockwise from north
                    # rotate back by the gyro-integrated heading change between t0 and that epoch
                    r0 = rpy_to_nav_R_body(roll, pitch, 0.0)
                    r = r0.copy()
                    gsel = np.flatnonzero((imu.t_gps_s >= epochs_t0) & (imu.t_gps_s < self._init_t[j]))
                    for g in gsel:
                        dt = (imu.t_gps_s[g + 1] - imu.t_gps_s[g]) if g + 1 < len(imu.t_gps_s) else 0.01
                        r = r @ gtsam.Rot3.Expmap(imu.gyro_radps[g] * dt).matrix()
                    yaw_at_move_from_zero = nav_R_body_to_rpy(r)[2]
                    yaw = yaw_move - yaw_at_move_from_zero
                    known = True
                    break
        return np.array([roll, pitch, yaw]), known

    # -------------------------------------------------------------------------------------------
    def build_epoch(self, i: int, e: GnssEpoch, prev: EpochState | None) -> EpochIncrement:
        """Build the increment of epoch ``i`` given the current estimate of the previous epoch."""
        p = self.p
        t = float(e.t_gps_s)
        self._vf_memo = None
        j_init = self._init_row(t)
        ok = self._mask(e)
        if self.differential and e.has_base:
            ok &= np.isfinite(e.base_code_m) | np.isfinite(e.base_phase_cyc)
        # the phase rows' own C/N0 mask ([gnss] phase_cn0_mask_dbhz); code, Doppler and the code fixes keep ``ok``
        ok_phase = ok
        if p.phase_cn0_mask_dbhz is not None and p.phase_cn0_mask_dbhz != p.cn0_mask_dbhz:
            ok_phase = self._mask(e, p.phase_cn0_mask_dbhz)
            if self.differential and e.has_base:
                ok_phase &= np.isfinite(e.base_code_m) | np.isfinite(e.base_phase_cyc)
        use_base = self.differential and e.has_base and e.base_pos_ecef_m is not None
        self.standalone_now = self.differential and not use_base and p.base_fallback
        self.clock_switched = False

        # ---------------- predicted antenna position (for geometry and initial values)
        first = self.prev_keys is None
        init_pos = None if j_init is None else np.asarray(self.init.pos_ecef_m[j_init], float)
        if first:
            x0 = init_pos
            if x0 is None:
                x0 = self._code_init_position(e, ok, use_base)
            else:
                # centre the first-epoch priors on this epoch's code fix (the weak priors would otherwise pull
                # the poorly observed vertical by the initial solution's error times the prior weight)
                try:
                    x0 = self._code_init_position(e, ok, use_base, x0)
                except ValueError:
                    pass
            self._setup_origin(e, x0)
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        ts: dict = {}
        proc: dict = {}
        pose_mode = self.use_imu
        keys = EpochKeys(i, t, X(i) if pose_mode else P(i), V(i), C(i), D(i),
                         B(i) if pose_mode else None, None if pose_mode else A(i), pose_mode)
        dt = None if first else t - self.prev_t
        if dt is not None and dt <= 0:
            raise ValueError(f"epochs must be strictly increasing in time (epoch {i} at {t} after {self.prev_t})")
        # a stop with shared states (vehicle-constraint provider, ``shares_stop_state``): this epoch reuses the
        # previous pose/velocity/bias keys (no new variables, no IMU factor); only its clock states are new
        shared_stop = False
        if pose_mode and not first and prev is not None:
            for prov in self.providers:
                share = getattr(prov, "shares_stop_state", None)
                if share is not None and share(i, t, self, prev):
                    shared_stop = True
            if shared_stop:
                keys = EpochKeys(i, t, self.prev_keys.x, self.prev_keys.v, C(i), D(i), self.prev_keys.b, None, True)

        pred_pose = None
        pred_vel = None
        pred_bias = None
        pim = None
        # the motion model's antenna position when the 30-m reset below moved the initial value away from it
        rx_motion = None
        imu_factor_index = None
        if pose_mode:
            if first:
                rpy, self.yaw_known = self._initial_attitude(t)
                r_nb = rpy_to_nav_R_body(*rpy)
                p_nav = self.R_en.T @ (x0 - self.origin) - r_nb @ self.lever
                pred_pose = gtsam.Pose3(gtsam.Rot3(r_nb), p_nav)
                v0 = self._init_velocity_enu(j_init)
                pred_vel = np.zeros(3) if v0 is None else v0
                pred_bias = gtsam.imuBias.ConstantBias()
                yaw_sig = p.yaw_prior_deg if self.yaw_known else p.yaw_unknown_prior_deg
                sig = np.r_[np.deg2rad([p.roll_pitch_prior_deg, p.roll_pitch_prior_deg, yaw_sig]),
                            np.full(3, p.init_pos_sigma_m)]
                # Pose3 tangent is [rotation in body, translation in body]; yaw is about nav Up, so express
                # the prior covariance in body axes
                cov = np.diag(sig ** 2)
                rb = r_nb.T
                cov[:3, :3] = rb @ np.diag(sig[:3] ** 2) @ rb.T   # (E, N, Up) axes ~ (roll, pitch, yaw)
                cov[3:, 3:] = rb @ np.diag(sig[3:] ** 2) @ rb.T
                factors.add(gtsam.PriorFactorPose3(keys.x, pred_pose, gtsam.noiseModel.Gaussian.Covariance(cov)))
                factors.add(gtsam.PriorFactorVector(keys.v, pred_vel,
                                                    gtsam.noiseModel.Isotropic.Sigma(3, p.init_vel_sigma_mps)))
                factors.add(gtsam.PriorFactorConstantBias(keys.b, pred_bias, gtsam.noiseModel.Diagonal.Sigmas(
                    np.r_[np.full(3, p.accel_bias_prior_mps2), np.full(3, p.gyro_bias_prior_radps)])))
                proc[keys.x] = cov
                proc[keys.v] = np.eye(3) * p.init_vel_sigma_mps ** 2
            elif shared_stop:
                pred_pose, pred_vel, pred_bias = prev.pose, np.asarray(prev.vel, float), prev.bias
            else:
                pim = gtsam.PreintegratedCombinedMeasurements(self._imu_params, prev.bias)
                n = fm.preintegrate(pim, self.imu.t_gps_s, self.imu.accel_mps2, self.imu.gyro_radps, self.prev_t, t,
                                    interp=self.p.imu_interp)
                if n > 0:
                    nav = pim.predict(gtsam.NavState(prev.pose, prev.vel), prev.bias)
                    pred_pose, pred_vel = nav.pose(), np.asarray(nav.velocity(), float)
                    factors.add(gtsam.CombinedImuFactor(self.prev_keys.x, self.prev_keys.v, keys.x, keys.v,
                                                        self.prev_keys.b, keys.b, pim))
                    imu_factor_index = factors.size() - 1
                    proc["imu"] = _imu_error_propagation(pim, prev.pose, pred_pose, dt)
                else:
                    # no IMU samples in the interval: keep the chain determinate with loose ties
                    pred_pose, pred_vel = prev.pose, prev.vel
                    factors.add(gtsam.BetweenFactorPose3(self.prev_keys.x, keys.x, gtsam.Pose3(),
                                gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.1), np.full(3, 30.0)])))
                    factors.add(gtsam.BetweenFactorVector(self.prev_keys.v, keys.v, np.zeros(3),
                                                          gtsam.noiseModel.Isotropic.Sigma(3, 10.0)))
                    factors.add(gtsam.BetweenFactorConstantBias(self.prev_keys.b, keys.b,
                                gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
                    proc[keys.x] = np.diag(np.r_[np.full(3, 0.01), np.full(3, 900.0)])
                    proc[keys.v] = np.eye(3) * 100.0
                pred_bias = prev.bias
                if init_pos is not None:
                    ant = self._antenna_ecef(pred_pose)
                    if np.linalg.norm(ant - init_pos) > p.init_reset_m:
                        rx_motion = ant
                        pred_pose = gtsam.Pose3(pred_pose.rotation(), pred_pose.translation() +
                                                self.R_en.T @ (init_pos - ant))
            if not shared_stop:
                values.insert(keys.x, pred_pose)
                values.insert(keys.v, np.asarray(pred_vel, float))
                values.insert(keys.b, pred_bias)
            ts[keys.x] = ts[keys.v] = ts[keys.b] = t
            rx0 = self._antenna_ecef(pred_pose)
            omega_b = self._gyro_at(t) - pred_bias.gyroscope()
            vel_ecef0 = self.R_en @ (pred_vel + pred_pose.rotation().matrix() @ _cross3(omega_b, self.lever))
        else:
            omega_b = np.zeros(3)
            if first:
                v0 = self._init_velocity_enu(j_init)
                pos0, vel0, acc0 = x0, (np.zeros(3) if v0 is None else self.R_en @ v0), np.zeros(3)
                factors.add(gtsam.PriorFactorPoint3(keys.x, pos0, gtsam.noiseModel.Isotropic.Sigma(3, p.init_pos_sigma_m)))
                factors.add(gtsam.PriorFactorVector(keys.v, vel0, gtsam.noiseModel.Isotropic.Sigma(3, p.init_vel_sigma_mps)))
                factors.add(gtsam.PriorFactorVector(keys.a, acc0, gtsam.noiseModel.Isotropic.Sigma(3, 3.0)))
                proc[keys.x] = np.eye(3) * p.init_pos_sigma_m ** 2
                proc[keys.v] = np.eye(3) * p.init_vel_sigma_mps ** 2
                proc[keys.a] = np.eye(3) * 9.0
            else:
                phi = fm.ca_transition(dt)
                s0 = np.r_[prev.pos_ecef_m, prev.vel, prev.accel]
                s1 = phi @ s0
                pos0, vel0, acc0 = s1[:3], s1[3:6], s1[6:]
                q = fm.ca_process_noise(dt, p.ca_jerk_psd_enu, self.R_en)
                lp = gtsam.Values()
                for kk, vv in ((self.prev_keys.x, prev.pos_ecef_m), (self.prev_keys.v, prev.vel),
                               (self.prev_keys.a, prev.accel)):
                    lp.insert(kk, np.asarray(vv, float))
                for kk, vv in ((keys.x, pos0), (keys.v, vel0), (keys.a, acc0)):
                    lp.insert(kk, np.asarray(vv, float))
                factors.add(fm.ca_factor((self.prev_keys.x, self.prev_keys.v, self.prev_keys.a),
                                         (keys.x, keys.v, keys.a), dt, q, lp))
                proc["ca"] = (phi, q)
                if init_pos is not None and np.linalg.norm(pos0 - init_pos) > p.init_reset_m:
                    rx_motion = pos0
                    pos0 = init_pos
            values.insert(keys.x, np.asarray(pos0, float))
            values.insert(keys.v, np.asarray(vel0, float))
            values.insert(keys.a, np.asarray(acc0, float))
            ts[keys.x] = ts[keys.v] = ts[keys.a] = t
            rx0 = np.asarray(pos0, float)
            vel_ecef0 = np.asarray(vel0, float)
            pred_vel = vel0

        # ---------------- clock: initial value from the code at the predicted position
        sat = np.asarray(e.sat_pos_ecef_m, float)
        rho_rov = np.linalg.norm(sat - rx0, axis=1)
        code_meas, code_sig, code_sel = self._code_measurements(e, ok, use_base)
        # the slip detector runs before any code is used: its reflection screen weights this epoch's code
        decisions = None
        if self.use_phase and use_base:
            prediction = None
            if self.prev_state is not None and not first:
                # the motion model's displacement, not the jump to a reset initial value: that one carries the
                # initialiser's error (a canyon DGNSS fix 30 m off) with the motion covariance (cm), and the slip
                # detector anchored S on it (urban seed 0 at 169 s: 2 wrong integers on direct signals)
                x_pred = rx0 if rx_motion is None else rx_motion
                prediction = MotionPrediction(x_pred - self.prev_state.pos_ecef_m, self._prediction_cov(proc))
            decisions = self.slip_source(e, prediction) or {}
        code_sig = self._suspect_code_sigma(e, code_sig)
        clock_kind = "rx" if self.standalone_now else "sd"
        if self.standalone_now and code_sel.any():
            self.fallback_epochs.add(i)
        if rx_motion is not None and p.init_reset_vote_m is not None and \
                np.linalg.norm(rx_motion - rx0) > p.init_reset_vote_m:
            rx0, rho_rov, rx_motion = self._vote_reset(e, code_meas, code_sig, code_sel, rx0, rx_motion, keys,
                                                       pred_pose, values, rho_rov)
        clk0 = None
        rx_fix = rx0
        if code_sel.any():
            clk0 = _median(code_meas[code_sel] - rho_rov[code_sel]) / C_MPS
            # a code-only fix of this epoch centres the weak clock and ambiguity priors (centring them on the
            # prediction would bias the estimate by the prediction error times the prior weight)
            fix_sel = code_sel & (np.asarray(e.systems) != "R")
            if fix_sel.sum() >= 5:
                x_fix, clk_fix_m = _code_fix(sat[fix_sel], code_meas[fix_sel], rx0, 1.0 / code_sig[fix_sel] ** 2)
                if np.linalg.norm(x_fix - rx0) < 10 * self.p.init_pos_sigma_m:
                    rx_fix, clk0 = x_fix, clk_fix_m / C_MPS
        if first:
            if clk0 is None:
                clk0 = 0.0
            drift0 = self._doppler_drift(e, ok, rx0, vel_ecef0)
            drift0 = 0.0 if drift0 is None else drift0
            factors.add(gtsam.PriorFactorDouble(keys.d, drift0, gtsam.noiseModel.Isotropic.Sigma(
                1, p.drift_prior_sigma_mps / C_MPS)))
            values.insert(O_KEY, 0.0)
            osig = (p.base_drift_sigma_mps if self.differential else 0.01) / C_MPS
            factors.add(gtsam.PriorFactorDouble(O_KEY, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, osig)))
            self.constant_keys.add(O_KEY)
            proc[keys.c] = np.array([[(p.clock_prior_sigma_m / C_MPS) ** 2]])
            proc[keys.d] = np.array([[(p.drift_prior_sigma_mps / C_MPS) ** 2]])
        else:
            qclk = fm.clock_process_noise(dt, p.clock_h) + fm.clock_process_noise(dt, p.base_clock_h)
            clk_pred = prev.clock_s + prev.drift * dt
            # base fallback on/off: the clock variable changes meaning (rover-base <-> rover clock)
            switched = bool(code_sel.any()) and self.clock_kind not in (None, clock_kind)
            self.clock_switched = switched
            jump = clk0 is not None and (switched or abs(clk0 - clk_pred) * C_MPS > p.clock_jump_m)
            if jump:
                proc["clock_reset"] = True
                log.info("epoch %d: %s, clock bias chain broken", i, "base fallback switched" if switched else
                         f"receiver clock jump of {(clk0 - clk_pred) * C_MPS:.0f} m")
                factors.add(gtsam.BetweenFactorDouble(self.prev_keys.d, keys.d, 0.0,
                                                      gtsam.noiseModel.Isotropic.Sigma(1, math.sqrt(qclk[1, 1]))))
            else:
                lp = fm.double_values(((self.prev_keys.c, prev.clock_s), (self.prev_keys.d, prev.drift),
                                       (keys.c, clk_pred), (keys.d, prev.drift)))
                factors.add(fm.clock_factor(self.prev_keys.c, self.prev_keys.d, keys.c, keys.d, dt, qclk, lp))
                clk0 = clk_pred if clk0 is None else clk0
            drift0 = prev.drift
            proc["clock_pred"] = clk_pred
            proc[keys.c] = np.array([[qclk[0, 0]]])
            proc[keys.d] = np.array([[qclk[1, 1]]])
            proc["clock"] = (dt, qclk)
            if clk0 is None:
                clk0 = clk_pred
        if code_sel.any():
            self.clock_kind = clock_kind
        values.insert(fm.double_values(((keys.c, float(clk0)), (keys.d, float(drift0)))))
        ts[keys.c] = ts[keys.d] = t
        factors.add(gtsam.PriorFactorDouble(keys.c, float(clk0), gtsam.noiseModel.Isotropic.Sigma(
            1, p.clock_prior_sigma_m / C_MPS)))

        # ---------------- extra factor providers (vehicle constraints)
        replace_motion = False
        for prov in self.providers:
            for f in prov(i, t, keys, values, self) or []:
                factors.add(f)
            # a provider that tied this epoch to the previous one (zero-motion factors of a stop) asks for the
            # IMU factor to be dropped
            replace_motion |= bool(getattr(prov, "replaces_motion", lambda _i: False)(i))
        if replace_motion and imu_factor_index is not None:
            kept = gtsam.NonlinearFactorGraph()
            for j in range(factors.size()):
                if j != imu_factor_index:
                    kept.add(factors.at(j))
            factors = kept

        # ---------------- GNSS factors
        rows: list[GnssRow] = []
        new_amb_sigma: dict = {}
        if self.rekey_s is not None and not first:
            self._rekey_constants(t, values, factors, new_amb_sigma)
        # nominal position for the Doppler line of sight and the Sagnac compensation: the filter prediction,
        # except at the start (or after a bad prediction) where this epoch's code fix is better
        rx_nom = rx_fix if (first or np.linalg.norm(rx_fix - rx0) > p.init_reset_m) else rx0
        self._add_code(e, keys, code_meas, code_sig, code_sel, rx_nom, values, factors, rows, clk0)
        if self.p.use_doppler:
            self._add_doppler(e, ok, keys, rx_nom, vel_ecef0, omega_b, rows)
        if decisions is not None:
            if proc.get("clock_reset"):
                # a clock jump seen in the code need not be in the phase (u-blox): the GLONASS SD phase, which
                # sees the clock, restarts its arcs (the DD phase does not see the clock at all)
                decisions = dict(decisions)
                for j in np.flatnonzero(np.asarray(e.systems) == "R"):
                    decisions[(e.sats[j], str(e.bands[j]))] = SlipDecision(action=ARC_NEW, detected=True)
            # the 30-m reset put rx0 (and the code clock taken there) on the initial solution, away from the
            # motion model, and no code fix replaced it (rx_fix is rx0): a new arc's prior centre carries that
            # disagreement (urban seed 0 at 531 s: a canyon DGNSS fix 1.6 km off, BeiDou priors off by 6000
            # cycles at 20-cycle sigma dragged the batch)
            prior_doubt_m = float(np.linalg.norm(rx_motion - rx0)) if rx_motion is not None and rx_fix is rx0 else 0.0
            self._add_phase(e, ok_phase, keys, rx_nom, rx_fix, clk0, decisions, values, factors, rows, new_amb_sigma,
                            prior_doubt_m=prior_doubt_m)
        for k in self.constant_keys:
            ts[k] = t
        for a in self.arcs.values():
            if a.last_t == t:
                ts[a.key] = t
        for prev_key, _ in new_amb_sigma.values():
            if prev_key is not None:
                ts[prev_key] = t
        inc = EpochIncrement(i, t, keys, factors, rows, values, ts, proc, self.prev_keys, new_amb_sigma)
        self.prev_keys = keys
        self.prev_t = t
        return inc

    def _vote_reset(self, e, code_meas, code_sig, code_sel, rx0, rx_motion, keys, pred_pose, values, rho_rov):
        """Undo a 30-m reset the epoch's own code fix contradicts (``GraphParams.init_reset_vote_m``).

        The reset trusts the initialiser over the motion model. In a canyon the initialiser's DGNSS fix can be
        km off while the motion model and this epoch's code agree (urban seed 0 at 531 s: the initial solution
        1557 m from the track, the code fix on it). Kept, the reset initialises the epoch at the bad point, where
        the forward pass's innovation test (predicted covariance: cm) rejects most of the epoch's rows, the code
        clock is taken there (a false receiver clock jump breaks the clock chain when the offset is mostly
        vertical) and new arcs' prior centres are computed there. The code fix decides: within
        ``10 * init_pos_sigma_m`` of the prediction (the code-fix acceptance radius) and closer to it than to
        the initial solution, the prediction stays.

        Returns:
            (rx0, rho_rov, rx_motion): the antenna initial value [m ECEF], the ranges from it [m] and the motion
            model's position when the reset stays (None when it was undone).
        """
        sat = np.asarray(e.sat_pos_ecef_m, float)
        fix_sel = code_sel & (np.asarray(e.systems) != "R")
        if fix_sel.sum() < 5:
            return rx0, rho_rov, rx_motion
        x_fix, _ = _code_fix(sat[fix_sel], code_meas[fix_sel], rx_motion, 1.0 / code_sig[fix_sel] ** 2)
        d_motion = float(np.linalg.norm(x_fix - rx_motion))
        if not (d_motion < 10 * self.p.init_pos_sigma_m and d_motion < np.linalg.norm(x_fix - rx0)):
            return rx0, rho_rov, rx_motion
        log.debug("epoch at %.1f: 30-m reset by %.0f m undone (code fix %.0f m from the prediction)",
                  float(e.t_gps_s), float(np.linalg.norm(rx_motion - rx0)), d_motion)
        self.n_reset_vetoed += 1
        if keys.pose:
            values.update(keys.x, gtsam.Pose3(pred_pose.rotation(),
                                              pred_pose.translation() + self.R_en.T @ (rx_motion - rx0)))
        else:
            values.update(keys.x, np.asarray(rx_motion, float))
        return np.asarray(rx_motion, float), np.linalg.norm(sat - rx_motion, axis=1), None

    # -------------------------------------------------------------------------------------------
    def _antenna_ecef(self, pose: gtsam.Pose3) -> np.ndarray:
        return self.origin + self.R_en @ (pose.translation() + pose.rotation().matrix() @ self.lever)

    def _gyro_at(self, t: float) -> np.ndarray:
        # a Python clamp: np.clip on a scalar costs ~10 us, and this runs 2-3 times an epoch
        j = min(max(int(np.searchsorted(self.imu.t_gps_s, t, side="right")) - 1, 0), len(self.imu.t_gps_s) - 1)
        return np.asarray(self.imu.gyro_radps[j], float)

    def _code_init_position(self, e: GnssEpoch, ok: np.ndarray, use_base: bool, x_guess=None) -> np.ndarray:
        if x_guess is None:
            x_guess = np.asarray(e.base_pos_ecef_m, float) if use_base else np.zeros(3)
        meas, sig, sel = self._code_measurements(e, ok, use_base)
        sel = sel & (np.asarray(e.systems) != "R")
        if sel.sum() < 5:
            raise NoInitialFix(f"epoch at {e.t_gps_s}: no initial solution and fewer than 4 usable code measurements")
        x, _ = _code_fix(np.asarray(e.sat_pos_ecef_m)[sel], meas[sel], x_guess, 1.0 / sig[sel] ** 2)
        return x

    def _prediction_cov(self, proc: dict) -> np.ndarray:
        """Covariance of the predicted antenna displacement since the previous epoch (ECEF) [m^2].

        The process noise of the motion model over the interval (CA: position block of Q; IMU: position
        block of the preintegration covariance rotated to ECEF), floored at (2 cm)^2; the previous state's
        own error cancels in a displacement to first order.
        """
        if "ca" in proc:
            cov = proc["ca"][1][:3, :3]
        elif "imu" in proc:
            t_imu, q = proc["imu"]
            r_nb = self.prev_state.pose.rotation().matrix() if self.prev_state.pose is not None else np.eye(3)
            cov = self.R_en @ r_nb @ q[3:6, 3:6] @ r_nb.T @ self.R_en.T
        else:
            cov = np.eye(3)
        return cov + np.eye(3) * 4e-4

    def _sd_atmo(self, e: GnssEpoch, phase: bool = False) -> np.ndarray:
        """Modelled rover-minus-base atmosphere [m] of the single differences (code: +iono, phase: -iono).

        The delays do not cancel between receivers at different heights (25 m of height difference is about
        7 mm at the zenith, 4 cm at 10 deg). With the base-side models of the pairing (``base_iono_m``,
        ``base_tropo_m``) the difference of the models is used; without them the base troposphere is the
        rover's scaled by exp(-dh / 8.4 km) (the dry part, 90 % of the delay, follows the pressure scale
        height) and the ionosphere is taken as common.
        """
        if not self.p.sd_tropo_correction or e.base_pos_ecef_m is None or self.origin is None:
            return np.zeros(e.n)
        b_tr = getattr(e, "base_tropo_m", None)
        b_io = getattr(e, "base_iono_m", None)
        if b_tr is not None and b_io is not None:
            sgn = -1.0 if phase else 1.0
            d = (sgn * np.asarray(e.iono_m, float) + np.asarray(e.tropo_m, float)) - \
                (sgn * np.asarray(b_io, float) + np.asarray(b_tr, float))
            return d if np.isfinite(d).all() else np.nan_to_num(d)
        if getattr(self, "_h_cache", None) is None or self._h_cache[0] is not e.base_pos_ecef_m:
            h_b = float(ecef_to_geodetic(np.asarray(e.base_pos_ecef_m, float))[2])
            h_r = float(ecef_to_geodetic(self.origin)[2])
            self._h_cache = (e.base_pos_ecef_m, h_b - h_r)
        dh = self._h_cache[1]
        tr = np.asarray(e.tropo_m, float)
        return (tr if np.isfinite(tr).all() else np.nan_to_num(tr)) * (1.0 - math.exp(-dh / 8400.0))

    def _variance_factors(self, e: GnssEpoch, base: bool = True):
        """Rover and (``base``) base variance factors of the epoch being built, computed once an epoch."""
        m = getattr(self, "_vf_memo", None)
        if m is None or m[0] is not e:
            p = self.p
            m = self._vf_memo = [e, fg.variance_factor(e.el_rad, e.cn0_dbhz, p.noise.elev_threshold_deg,
                                                       p.noise.cn0_ref_dbhz), None]
        if base and m[2] is None:
            p = self.p
            m[2] = fg.variance_factor(e.el_rad, e.base_cn0_dbhz if e.base_cn0_dbhz is not None else e.cn0_dbhz,
                                      p.noise.elev_threshold_deg, p.noise.cn0_ref_dbhz)
        return m[1], m[2]

    def _code_measurements(self, e: GnssEpoch, ok: np.ndarray, use_base: bool):
        """Code 'measured' values as the factors take them (rho + c clock form) and their sigmas."""
        p = self.p
        n = e.n
        vf, _ = self._variance_factors(e, base=False)
        code = np.asarray(e.code_m, float)
        fallback = self.differential and not use_base and self.standalone_now
        if self.differential and not fallback:
            if not use_base:
                return np.zeros(n), np.ones(n), np.zeros(n, bool)
            bsat = np.asarray(e.base_sat_pos_ecef_m, float)
            rho_b = np.linalg.norm(bsat - np.asarray(e.base_pos_ecef_m, float), axis=1)
            bclk = np.zeros(n) if e.base_sat_clk_s is None else np.asarray(e.base_sat_clk_s, float)
            meas = (code + C_MPS * e.sat_clk_s) - (np.asarray(e.base_code_m, float) + C_MPS * bclk) + rho_b \
                - self._sd_atmo(e)
            _, vfb = self._variance_factors(e)
            sig = p.noise.code_sigma_m * np.sqrt(vf + vfb)
        else:
            meas = code + C_MPS * np.asarray(e.sat_clk_s, float) - np.nan_to_num(e.iono_m) - np.nan_to_num(e.tropo_m)
            sig = p.standalone_code_sigma_m * np.sqrt(vf)
        if len(p.glo_icb_table_m):
            k = np.asarray(e.glo_freq_num, int)
            glo = np.asarray(e.systems) == "R"
            meas = meas - np.where(glo, [p.glo_icb_table_m.get(int(kk), 0.0) for kk in k], 0.0)
        sel = ok & np.isfinite(meas)
        if fallback:
            # GLONASS undifferenced code carries the receiver's ICBs and the GLONASS time offset: left out
            sel &= np.asarray(e.systems) != "R"
        return meas, sig, sel

    def _suspect_code_sigma(self, e: GnssEpoch, sig: np.ndarray) -> np.ndarray:
        """Code sigmas with those of reflection suspects multiplied by ``nlos_code_sigma_factor``.

        The suspects are the slip detector's C/N0 reflection screen for this epoch
        (:attr:`fgo_nav.cycle_slip.CycleSlipDetector.reflection_suspects`, reached through the wrappers'
        ``source``); a slip source without a screen changes nothing.
        """
        fac = self.p.nlos_code_sigma_factor
        if fac == 1.0:
            return sig
        src = self.slip_source
        det = None
        for _ in range(4):
            obj = getattr(src, "__self__", src)
            if hasattr(obj, "reflection_suspects"):
                det = obj
                break
            src = getattr(src, "source", None)
            if src is None:
                break
        if det is None:
            return sig
        margin = self.p.nlos_code_margin_db
        if margin > 0.0 and hasattr(det, "reflection_suspects_with_margin"):
            flags = np.asarray(det.reflection_suspects_with_margin(margin), bool)
        else:
            flags = np.asarray(det.reflection_suspects, bool)
        if flags.size != e.n or not flags.any():
            return sig
        self.n_code_suspects += int(flags.sum())
        return np.where(flags, sig * fac, sig)

    def _add_code(self, e, keys, meas, sig, sel, rx0, values, factors, rows, clk0):
        p = self.p
        systems = np.asarray(e.systems)
        if self.clock_sys is None:
            # the clock variable is that of the first CDMA system seen; the others get a bias variable
            cdma = [s for s in p.systems if s != "R"]
            self.clock_sys = next((s for s in cdma if np.any(sel & (systems == s))), None)
        clock_sys = self.clock_sys
        # Sagnac terms of the native factors for all satellites at once (same values as one by one)
        sag = fg.sagnac_m(np.asarray(e.sat_pos_ecef_m, float), np.asarray(rx0, float))
        for j in np.flatnonzero(sel):
            s = str(systems[j])
            corr = None
            if s == "R":
                corr = self._glonass_code_key(int(e.glo_freq_num[j]), values, factors)
            elif s != clock_sys and clock_sys is not None and p.estimate_isb:
                corr = I_SA_KEY(s) if self.standalone_now else I_KEY(s)
                if corr not in self.constant_keys:
                    values.insert(corr, 0.0)
                    sd = p.isb_prior_sigma_m if (self.differential and not self.standalone_now) else \
                        100.0 * p.isb_prior_sigma_m
                    factors.add(gtsam.PriorFactorDouble(corr, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, sd)))
                    self.constant_keys.add(corr)
                corr = self.current_key(corr)
            f = fg.code_factor(self.geom, keys.x, keys.c, float(meas[j]), e.sat_pos_ecef_m[j], rx0, float(sig[j]),
                               corr, self._robust, sagnac=sag[j])
            rows.append(GnssRow("code", e.sats[j], str(e.bands[j]), f))

    def _glonass_code_key(self, k: int, values, factors) -> int:
        p = self.p
        key = G_KEY(k)
        if key in self.constant_keys:
            return key
        if R_KEY not in self.constant_keys:
            values.insert(R_KEY, 0.0)
            values.insert(K_KEY, 0.0)
            factors.add(gtsam.PriorFactorDouble(R_KEY, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, p.glo_br_prior_sigma_m)))
            factors.add(gtsam.PriorFactorDouble(K_KEY, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, p.glo_icb_prior_sigma_m)))
            self.constant_keys.update((R_KEY, K_KEY))
        values.insert(key, 0.0)
        w = 1.0 / p.glo_icb_tie_sigma_m
        # corr_k + b_r + k b_ICB = 0 (corr = -bias, DifferentialPseudorangeFactor convention)
        factors.add(fm.linear_factor([(key, np.array([[w]])), (R_KEY, np.array([[w]])),
                                      (K_KEY, np.array([[w * k]]))], np.zeros(1)))
        self.constant_keys.add(key)
        return key

    def _doppler_drift(self, e, ok, rx0, vel_ecef0):
        sel = ok & np.isfinite(e.doppler_hz)
        if not sel.any():
            return None
        sat = np.asarray(e.sat_pos_ecef_m, float)[sel]
        los = sat - rx0
        los /= np.linalg.norm(los, axis=1)[:, None]
        rr = -np.asarray(e.wavelength_m)[sel] * np.asarray(e.doppler_hz)[sel]
        geo = np.einsum("ij,ij->i", los, np.asarray(e.sat_vel_ecef_mps)[sel] - vel_ecef0)
        return float(np.median(rr - geo + C_MPS * np.asarray(e.sat_clk_drift_sps)[sel]) / C_MPS)

    def _add_doppler(self, e, ok, keys, rx0, vel_ecef0, omega_b, rows):
        p = self.p
        sel = ok & np.isfinite(e.doppler_hz)
        vf, _ = self._variance_factors(e, base=False)
        o_key = self.current_key(O_KEY)
        sag_rate = fg.sagnac_rate_mps(np.asarray(e.sat_pos_ecef_m, float), np.asarray(e.sat_vel_ecef_mps, float),
                                      np.asarray(rx0, float), np.asarray(vel_ecef0, float))
        for j in np.flatnonzero(sel):
            f = fg.doppler_factor(self.geom, keys.x, keys.v, o_key, keys.d, float(e.doppler_hz[j]),
                                  float(e.wavelength_m[j]), e.sat_pos_ecef_m[j], e.sat_vel_ecef_mps[j],
                                  float(e.sat_clk_drift_sps[j]), rx0, vel_ecef0, omega_b, 1.0,
                                  p.noise.doppler_sigma_mps * math.sqrt(vf[j]), self._robust, sagnac_rate=sag_rate[j])
            rows.append(GnssRow("doppler", e.sats[j], str(e.bands[j]), f))

    def _add_phase(self, e, ok, keys, rx0, rx_fix, clk0, decisions, values, factors, rows, new_amb_sigma,
                   prior_doubt_m: float = 0.0):
        p = self.p
        t = float(e.t_gps_s)
        lam = np.asarray(e.wavelength_m, float)
        bclk = np.zeros(e.n) if e.base_sat_clk_s is None else np.asarray(e.base_sat_clk_s, float)
        ph_r = np.asarray(e.phase_cyc, float) * lam + C_MPS * np.asarray(e.sat_clk_s, float) - self._sd_atmo(e, phase=True)
        ph_b = np.asarray(e.base_phase_cyc, float) * lam + C_MPS * bclk
        sel = ok & np.isfinite(ph_r) & np.isfinite(ph_b)
        if not sel.any():
            self._forget_broken_arcs(decisions, set())
            return
        sat = np.asarray(e.sat_pos_ecef_m, float)
        bsat = np.asarray(e.base_sat_pos_ecef_m, float)
        base = np.asarray(e.base_pos_ecef_m, float)
        rho_b = np.linalg.norm(bsat - base, axis=1)
        rho_r = np.linalg.norm(sat - rx_fix, axis=1)
        sag_r = fg.sagnac_m(sat, np.asarray(rx0, float))
        sag_b = fg.sagnac_m(bsat, base)
        sd_m = ph_r - ph_b
        vf, vfb = self._variance_factors(e)
        var_sd = p.noise.phase_sigma_m ** 2 * (vf + vfb)
        systems = np.asarray(e.systems)
        bands = np.asarray(e.bands)
        groups: dict = {}
        for j in np.flatnonzero(sel):
            s = str(systems[j])
            if s == "R":
                groups.setdefault(("R", str(bands[j]), j), []).append(j)   # SD: each its own "group"
            else:
                groups.setdefault((s, str(bands[j])), []).append(j)
        used = set()
        for g, members in groups.items():
            if g[0] != "R" and len(members) < 2:
                continue          # a satellite alone in its constellation: no DD
            amb = {}
            for j in members:
                ch = (e.sats[j], str(bands[j]))
                used.add(ch)
                metres = g[0] == "R"
                unit = lam[j] if metres else 1.0
                geo0 = (sd_m[j] - (rho_r[j] - rho_b[j]) - C_MPS * clk0) / (1.0 if metres else lam[j])
                amb[j] = self._ambiguity(ch, t, decisions.get(ch), metres, unit, geo0, values, factors, new_amb_sigma,
                                         prior_doubt_cyc=prior_doubt_m / lam[j])
            if g[0] == "R":
                j = members[0]
                f = fg.sd_phase_factor(self.geom, keys.x, keys.c, amb[j], float(sd_m[j] + rho_b[j]), sat[j], rx0,
                                       math.sqrt(var_sd[j]), self._robust)
                rows.append(GnssRow("phase", e.sats[j], str(bands[j]), f))
                continue
            ref_sat = self.refs.get(g)
            ref = next((j for j in members if e.sats[j] == ref_sat), None)
            if ref is None:
                ref = max(members, key=lambda j: e.el_rad[j])
                self.refs[g] = e.sats[ref]
            for j in members:
                if j == ref:
                    continue
                f = fg.dd_phase_factor(self.geom, keys.x, amb[ref], amb[j],
                                       (ph_r[ref], ph_b[ref], ph_r[j], ph_b[j]), (sat[ref], sat[j], bsat[ref], bsat[j]),
                                       base, rx0, float(lam[j]), math.sqrt(var_sd[ref] + var_sd[j]), self._robust,
                                       sagnac=(sag_r[ref], sag_b[ref], sag_r[j], sag_b[j]))
                rows.append(GnssRow("phase", e.sats[j], str(bands[j]), f))
        self._forget_broken_arcs(decisions, used)

    def _forget_broken_arcs(self, decisions: dict, used: set) -> None:
        """Channels the detector saw break (new arc, slip) in an epoch whose phase the graph did not use
        (masked, no base phase, alone in its constellation): the detector's next "continue" is relative to
        this epoch, not to the arc variable's last epoch, so that arc must not be continued. Seen on the
        simulated urban canyon: a satellite masked at the first epoch after a 23 s outage came back slip-free
        one epoch later and the pre-outage ambiguity was tied to it, wrong by the cycles lost in the outage."""
        for ch, dec in decisions.items():
            if ch in used or ch not in self.arcs:
                continue
            if dec.action != ARC_CONTINUE or dec.slip_cycles != 0:
                del self.arcs[ch]

    def _ambiguity(self, ch, t, dec: SlipDecision | None, metres, unit, geo0, values, factors, new_amb_sigma,
                   prior_doubt_cyc: float = 0.0) -> int:
        """The ambiguity variable of channel ``ch`` at ``t``; ``prior_doubt_cyc`` [cycles] widens a new arc's
        prior (added in quadrature to ``amb_prior_sigma_cyc``) when its centre ``geo0`` is known to be doubtful."""
        p = self.p
        arc = self.arcs.get(ch)
        if dec is None:
            dec = SlipDecision(action=ARC_NEW) if arc is None else SlipDecision()
        if arc is not None and dec.action != ARC_NEW and (t - arc.last_t) <= self.max_key_age_s:
            if dec.action == ARC_CONTINUE and dec.slip_cycles == 0 and dec.sigma2_cyc2 <= p.amb_same_key_sigma2_cyc2:
                arc.last_t = t
                born = arc.born_t if arc.born_t is not None else t
                if self.rekey_s is None or t - born < self.rekey_s:
                    return arc.key
                # long arc (iSAM2): a new variable tied slip-free (section 4.4: 1e-8 cycle^2) to the old one,
                # started at its estimate, so that no variable collects the factors of the whole campaign
                key = N(self.n_amb)
                self.n_amb += 1
                x0 = self.estimate_fn(arc.key) if self.estimate_fn is not None else float(geo0)
                values.insert(fm.double_values(((key, x0),)))
                sig = REKEY_AMB_SIGMA_CYC * unit
                factors.add(fm.ambiguity_tie(arc.key, key, 0.0, sig))
                new_amb_sigma[key] = (arc.key, sig)
                self.arcs[ch] = _Arc(key, t, metres, t)
                return key
            key = N(self.n_amb)
            self.n_amb += 1
            values.insert(key, float(geo0))
            sig = math.sqrt(max(dec.sigma2_cyc2, 1e-12)) * unit
            factors.add(fm.ambiguity_tie(arc.key, key, dec.slip_cycles * unit, sig))
            new_amb_sigma[key] = (arc.key, sig)
            self.arcs[ch] = _Arc(key, t, metres, t)
            return key
        key = N(self.n_amb)
        self.n_amb += 1
        values.insert(key, float(geo0))
        sig = math.hypot(p.amb_prior_sigma_cyc, prior_doubt_cyc) * unit
        factors.add(gtsam.PriorFactorDouble(key, float(geo0), gtsam.noiseModel.Isotropic.Sigma(1, sig)))
        new_amb_sigma[key] = (None, sig)
        self.arcs[ch] = _Arc(key, t, metres, t)
        return key

    # -------------------------------------------------------------------------------------------
    def current_key(self, base_key: int) -> int:
        """The variable currently standing for a long-lived scalar (``O_KEY``, ``I_KEY(s)``): itself unless
        re-keyed (:meth:`_rekey_constants`)."""
        cur = self._current.get(base_key)
        return base_key if cur is None else cur[0]

    def _rekey_constants(self, t: float, values, factors, new_amb_sigma) -> None:
        """Re-key the base-drift offset O and the inter-system biases I(s) every ``rekey_s`` (iSAM2 only).

        Every epoch's Doppler touches O and every code row an I(s): in a full-history iSAM2 each update then
        scans the factor lists of those variables (all their factors since the start) to find the affected
        factors, which grew to ~10 ms an epoch within 15 minutes (measured). A new variable every ``rekey_s``,
        tied to the previous one by an (effectively exact) equality and started at its estimate, keeps the
        lists short; the model is unchanged (the FDE predicts the new variable from the old one through
        ``new_amb_sigma``).
        """
        for base in [O_KEY] + [I_KEY(s) for s in SYS_INDEX if I_KEY(s) in self.constant_keys]:
            if base not in self.constant_keys:
                continue
            cur, born = self._current.setdefault(base, (base, t))
            if t - born < self.rekey_s:
                continue
            is_o = base == O_KEY
            new = gtsam.symbol("O" if is_o else "I", 1000 + self._n_rekey)
            self._n_rekey += 1
            x0 = self.estimate_fn(cur) if self.estimate_fn is not None else 0.0
            values.insert(fm.double_values(((new, x0),)))
            sig = REKEY_O_SIGMA if is_o else REKEY_ISB_SIGMA_M
            factors.add(gtsam.BetweenFactorDouble(cur, new, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, sig)))
            new_amb_sigma[new] = (cur, sig)
            self._current[base] = (new, t)



def _cross3(a, b) -> np.ndarray:
    """``np.cross`` of two 3-vectors, written out (the same products and differences; np.cross costs ~15 us)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _skew(u) -> np.ndarray:
    return np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])


def _imu_error_propagation(pim, pose0: gtsam.Pose3, pose1: gtsam.Pose3, dt: float):
    """First-order map of (pose0 tangent, v0) errors to (pose1 tangent, v1) and the preintegration noise.

    Pose3 tangents are [rotation, translation] in body axes (translation perturbation = R dt). With
    v1 = v0 + g dt + R0 dV, p1 = p0 + v0 dt + g dt^2/2 + R0 dP and R1 = R0 dR, a perturbation R0 Exp(th)
    gives dv = -R0 [dV x] th and dp = -R0 [dP x] th.
    """
    r0 = pose0.rotation().matrix()
    r1 = pose1.rotation().matrix()
    d_r = pim.deltaRij().matrix()
    d_p = np.asarray(pim.deltaPij(), float)
    d_v = np.asarray(pim.deltaVij(), float)
    t = np.zeros((9, 9))
    t[0:3, 0:3] = d_r.T
    t[3:6, 0:3] = -r1.T @ r0 @ _skew(d_p)
    t[3:6, 3:6] = r1.T @ r0
    t[3:6, 6:9] = r1.T * dt
    t[6:9, 0:3] = -r0 @ _skew(d_v)
    t[6:9, 6:9] = np.eye(3)
    cov = np.asarray(pim.preintMeasCov())[:9, :9]
    rot = np.zeros((9, 9))
    rot[0:3, 0:3] = np.eye(3)
    rot[3:6, 3:6] = r1.T @ r0
    rot[6:9, 6:9] = r0
    return t, rot @ cov @ rot.T


# ------------------------------------------------------------------------------------------------
# Driver
def _read_state(solver, keys: EpochKeys, builder: GraphBuilder) -> EpochState:
    bulk = getattr(solver, "estimates", None)
    if bulk is not None:
        # one native extract/retract of the epoch's state (the same values bit for bit as key by key)
        o_key = builder.current_key(O_KEY)
        if keys.pose:
            v = bulk((o_key, keys.x, keys.v, keys.b, keys.c, keys.d))
            pose = v.atPose3(keys.x)
            return EpochState(pose, builder._antenna_ecef(pose), np.asarray(v.atVector(keys.v), float),
                              v.atDouble(keys.c), v.atDouble(keys.d), bias=v.atConstantBias(keys.b),
                              offset=v.atDouble(o_key))
        v = bulk((o_key, keys.x, keys.v, keys.a, keys.c, keys.d))
        return EpochState(None, np.asarray(v.atPoint3(keys.x), float), np.asarray(v.atVector(keys.v), float),
                          v.atDouble(keys.c), v.atDouble(keys.d), accel=np.asarray(v.atVector(keys.a), float),
                          offset=v.atDouble(o_key))
    offset = solver.estimate(builder.current_key(O_KEY), "double")
    if keys.pose:
        pose = solver.estimate(keys.x, "pose")
        vel = solver.estimate(keys.v, "vector")
        bias = solver.estimate(keys.b, "bias")
        return EpochState(pose, builder._antenna_ecef(pose), vel, solver.estimate(keys.c, "double"),
                          solver.estimate(keys.d, "double"), bias=bias, offset=offset)
    pos = solver.estimate(keys.x, "point")
    return EpochState(None, pos, solver.estimate(keys.v, "vector"), solver.estimate(keys.c, "double"),
                      solver.estimate(keys.d, "double"), accel=solver.estimate(keys.a, "vector"), offset=offset)


_KEY_DIMS = {"X": 6, "B": 6, "V": 3, "P": 3, "A": 3}


def _key_dim(key: int) -> int:
    # a gtsam.Symbol keeps its character in the top byte (constructing a Symbol costs more than the shift)
    return _KEY_DIMS.get(chr(key >> 56), 1)


def _block_transform(pm: np.ndarray, sl: np.ndarray, t: np.ndarray) -> np.ndarray:
    """T P T^T for T = identity except the block ``t`` on the indices ``sl`` (small products only)."""
    out = pm.copy()
    rows = t @ pm[sl, :]
    out[sl, :] = rows
    out[:, sl] = rows.T
    out[np.ix_(sl, sl)] = t @ pm[np.ix_(sl, sl)] @ t.T
    return out


# Skip the joint marginal of an epoch whose innovation test provably rejects nothing (_fde_cannot_reject);
# False: always the full test (the tests compare both)
FDE_SHORTCUT = True
# relative margin below the chi-square threshold for a skip: the exact statistic is computed in floating point
# too (symmetrised A P A^T + I, Cholesky), and its rounding grows with the largest whitened variance (a new arc's
# 1-km prior on a 3-mm phase row: 1e11, i.e. up to ~1e-5 relative in the worst case). Within the margin the
# exact test decides.
_FDE_BOUND_MARGIN = 1e-4


def _fde_additive_cov(inc: EpochIncrement, keys: EpochKeys, idx: dict, tie_sig: dict, extra: list,
                      clock_reset: bool, params: GraphParams) -> tuple[np.ndarray, np.ndarray]:
    """The part of :func:`_fde_filter`'s predicted covariance that does not come from the joint marginal.

    ``_fde_filter`` forms ``P = Z (T M T^T + Q) Z + D`` from the joint marginal ``M`` (PSD): ``T`` the motion/clock
    transforms, ``Q`` the process noise (motion model and clock), ``Z`` the clock-reset mask (identity when no
    reset), ``D`` the reset clock's prior, the ties' and the new keys' variances. This is ``P_lb = Z Q Z + D``:
    ``P - P_lb = Z T M T^T Z`` is PSD whatever ``Q`` is, so ``P_lb <= P``. The terms sit on disjoint
    coordinates (pose/velocity/acceleration, clock/drift, one per tie or new key), so ``P_lb`` is block diagonal.

    Returns:
        (cols, block): ``P_lb`` is zero outside the coordinates ``cols`` (of the layout ``idx``, in block order)
        and ``block`` there [tangent units of the keys].

    Raises:
        ValueError: two terms on the same coordinate (not the layout _fde_filter builds; no bound then).
    """
    proc = inc.process_cov
    blocks = []     # (coordinates, matrix)
    if "ca" in proc:
        blocks.append(([*range(*idx[keys.x]), *range(*idx[keys.v]), *range(*idx[keys.a])], proc["ca"][1]))
    elif "imu" in proc:
        blocks.append(([*range(*idx[keys.x]), *range(*idx[keys.v])], proc["imu"][1]))
    else:
        for k in (keys.x, keys.v):
            if k in proc:
                blocks.append((list(range(*idx[k])), proc[k]))
    if "clock" in proc:
        q = np.asarray(proc["clock"][1], float)
        if clock_reset:
            # the reset masks the clock's row and column, then sets its prior (the drift keeps its noise)
            q = q.copy()
            q[0, :] = 0.0
            q[:, 0] = 0.0
            q[0, 0] = (params.clock_prior_sigma_m / C_MPS) ** 2
        blocks.append(([idx[keys.c][0], idx[keys.d][0]], q))
    scalars = [(idx[k][0], sig ** 2) for k, sig in tie_sig.items()]
    scalars += [(idx[k][0], inc.new_amb_sigma.get(k, (None, 1e3))[1] ** 2) for k in extra]
    cols = [c for sl, _ in blocks for c in sl] + [a for a, _ in scalars]
    if len(set(cols)) != len(cols):
        raise ValueError("additive covariance terms overlap")
    block = np.zeros((len(cols), len(cols)))
    o = 0
    for sl, q in blocks:
        block[o:o + len(sl), o:o + len(sl)] = q
        o += len(sl)
    for j, (_, var) in enumerate(scalars):
        block[o + j, o + j] = var
    return np.array(cols, int), block


def _fde_cannot_reject(inc: EpochIncrement, keys: EpochKeys, idx: dict, tie_sig: dict, extra: list,
                       a_rows: np.ndarray, r: np.ndarray, clock_reset: bool, params: GraphParams,
                       builder=None) -> bool:
    """True when :func:`fde.innovation_test` of the epoch would return [] whatever the joint marginal.

    The test returns [] when no more than ``fde_min_keep`` rows exist, and otherwise when its first global test
    ``r^T C^-1 r <= chi2`` passes (the cascade re-test needs rejections). With whitened rows
    ``C = A P A^T + I >= A P_lb A^T + I >= I`` for the additive part ``P_lb <= P`` (:func:`_fde_additive_cov`),
    so ``r^T C^-1 r <= r^T (A P_lb A^T + I)^-1 r <= ||r||^2``: either bound below the threshold (less the
    margin) decides. Counts of the decisions go to ``builder.fde_shortcut_counts`` (when given).

    Args:
        a_rows: (m, n_all) whitened Jacobian in the layout ``idx``.
        r: (m,) whitened innovations.

    Returns:
        True: skip (the test cannot reject); False: run the full test.
    """
    counts = None
    if builder is not None:
        counts = builder.__dict__.setdefault("fde_shortcut_counts",
                                             {"few_rows": 0, "identity": 0, "additive": 0, "full": 0})
    m = r.shape[0]
    verdict = None
    if m <= max(params.fde_min_keep, 0):
        verdict = "few_rows"
    else:
        thr = fde_mod._chi2_quantile(1.0 - params.fde_pfa_global, m) * (1.0 - _FDE_BOUND_MARGIN)
        if float(r @ r) <= thr:
            verdict = "identity"
        else:
            try:
                cols, block = _fde_additive_cov(inc, keys, idx, tie_sig, extra, clock_reset, params)
                ac = a_rows[:, cols]
                c_lb = ac @ block @ ac.T
                c_lb = 0.5 * (c_lb + c_lb.T)
                c_lb.flat[::m + 1] += 1.0
                if fde_mod._sse(c_lb, r) <= thr:
                    verdict = "additive"
            except (RuntimeError, KeyError, ValueError, IndexError):
                # no bound (not positive definite, unexpected layout): the full test decides
                verdict = None
    if counts is not None:
        counts[verdict or "full"] += 1
    return verdict is not None


def _fde_filter(inc: EpochIncrement, solver, builder: GraphBuilder, params: GraphParams) -> list[int]:
    """Innovation test of this epoch's GNSS rows at the predicted state; returns rejected row indices.

    An epoch whose test provably rejects nothing (:func:`_fde_cannot_reject`, ``FDE_SHORTCUT``) skips the joint
    marginal, with the same decisions (measured: 3590 of the 3600 epochs of the 1-h open-sky campaign, 66-70 % of
    those of the simulated urban canyons)."""
    if not inc.gnss or inc.prev_keys is None:
        return []
    prev = inc.prev_keys
    keys = inc.keys
    # values: predicted new keys + current estimates of the existing keys the rows touch
    vals = gtsam.Values(inc.values)
    # shared stop states (keys equal to the previous epoch's): their current estimate is the prediction
    for k, kind in ((keys.x, "pose"), (keys.v, "vector"), (keys.b, "bias")):
        if k is not None and k in (prev.x, prev.v, prev.b) and not vals.exists(k):
            if not solver.has(k):
                return []
            vals.insert(k, solver.estimate(k, kind))
    clock_reset = bool(inc.process_cov.get("clock_reset", False))
    if "clock_pred" in inc.process_cov and not clock_reset:
        # the initial clock comes from this epoch's code fix, which outliers contaminate: test against the
        # clock PREDICTION, consistent with the predicted covariance (not after a clock jump / base-fallback
        # switch: the chain is broken, the code fix is all there is)
        fm.set_double(vals, keys.c, float(inc.process_cov["clock_pred"]))
    # the rows as one graph: one native call gives their keys here and their whitened Jacobian below (per-row
    # linearize/jacobian/keys calls and the Python loops over them cost ~0.5 ms an epoch)
    rows_graph = gtsam.NonlinearFactorGraph()
    # with [fde] robust_kernel the test still sees the Gaussian rows (a kernel-linearised row is re-weighted:
    # Cauchy caps every whitened innovation at k, and the test could never fire); the graph gets the kernel
    plain = fde_mod.plain_gaussian if params.robust else None
    for row in inc.gnss:
        rows_graph.add(row.factor if plain is None else plain(row.factor))
    row_keys = list(rows_graph.keyVector())
    row_key_set = set(row_keys)
    existing = [k for k in row_keys if not vals.exists(k)]
    if hasattr(solver, "estimates"):
        # one native extract/retract (the same doubles as key by key: ~25 keys an epoch)
        if not solver.has_all(existing):
            return []
        if existing:
            vals.insert(solver.estimates(existing))
    else:
        for k in existing:
            if not solver.has(k):
                return []
        vals.insert(fm.double_values((k, solver.estimate(k, "double")) for k in existing))
    # predicted covariance: joint marginal of the previous state and existing keys, shifted to the new
    # state keys and inflated by the process noise (cross-covariances kept, dynamics coupling approximated)
    state_map = [(prev.x, keys.x), (prev.v, keys.v), (prev.c, keys.c), (prev.d, keys.d)]
    if prev.a is not None:
        state_map.append((prev.a, keys.a))
    # ambiguities tied to a previous arc variable (repaired or float slips): predicted from that variable
    tie_sig = {}
    for k_new, (k_prev, sig) in inc.new_amb_sigma.items():
        if k_prev is not None and solver.has(k_prev) and k_prev not in existing:
            state_map.append((k_prev, k_new))
            tie_sig[k_new] = sig
    query = [a for a, _ in state_map] + existing
    # the layout of the predicted covariance (known before the marginal: the rows and the bound need it)
    new_of = {a: b for a, b in state_map}
    order = [new_of.get(k, k) for k in query]
    dims = [_key_dim(k) for k in order]
    offs = np.cumsum([0] + dims)
    n = int(offs[-1])
    idx = {k: (int(offs[i]), int(offs[i + 1])) for i, k in enumerate(order)}
    # other new keys of this epoch (new arcs, new bias variables): their prior variance, uncorrelated
    extra = [k for k in inc.values.keys() if k not in idx and k in row_key_set]
    for ii, k in enumerate(extra):
        idx[k] = (n + ii, n + ii + 1)
    n_all = n + len(extra)
    # linearise the rows (each is one scalar measurement): whitened [A | b] of the whole epoch at once, columns
    # in the order of row_keys, scattered into the layout of pm
    if any(k not in idx for k in row_keys):
        return []
    ordering = gtsam.Ordering()
    for k in row_keys:
        ordering.push_back(k)
    amat, bvec = rows_graph.linearize(vals).jacobian(ordering)
    if amat.shape[0] != len(inc.gnss):
        return []
    a_rows = np.zeros((len(inc.gnss), n_all))
    col = 0
    for k in row_keys:
        lo, hi = idx[k]
        a_rows[:, lo:hi] = amat[:, col:col + hi - lo]
        col += hi - lo
    if col != amat.shape[1]:
        return []
    r = np.asarray(bvec, float).reshape(-1)
    if FDE_SHORTCUT and _fde_cannot_reject(inc, keys, idx, tie_sig, extra, a_rows, r, clock_reset, params,
                                           builder):
        # innovation_test would return [] (its first global test passes): no marginal. The batch driver's
        # deferred std then reads the previous pose's marginal itself (finish_pending)
        return []
    try:
        pm = solver.joint_marginal(query)
    except RuntimeError:
        return []
    # the previous pose's block: the batch driver's std of that epoch (solve_graph, ``defer_std``)
    d_prev = _key_dim(prev.x)
    if pm.shape[0] >= d_prev:
        builder.fde_prev_cov = (prev.x, pm[:d_prev, :d_prev].copy())
    if pm.shape != (n, n):
        return []
    # process noise
    if "ca" in inc.process_cov:
        phi, q = inc.process_cov["ca"]
        sl = np.r_[np.arange(*idx[keys.x]), np.arange(*idx[keys.v]), np.arange(*idx[keys.a])]
        pm = _block_transform(pm, sl, phi)
        pm[np.ix_(sl, sl)] += q
    elif "imu" in inc.process_cov:
        t_imu, q = inc.process_cov["imu"]
        sl = np.r_[np.arange(*idx[keys.x]), np.arange(*idx[keys.v])]
        pm = _block_transform(pm, sl, t_imu)
        pm[np.ix_(sl, sl)] += q
    else:
        for k in (keys.x, keys.v):
            if k in inc.process_cov:
                a, b = idx[k]
                pm[a:b, a:b] += inc.process_cov[k]
    if "clock" in inc.process_cov:
        dt, qclk = inc.process_cov["clock"]
        ic, id_ = idx[keys.c][0], idx[keys.d][0]
        pm = _block_transform(pm, np.array([ic, id_]), np.array([[1.0, dt], [0.0, 1.0]]))
        pm[np.ix_([ic, id_], [ic, id_])] += qclk
        if clock_reset:
            # chain broken: the clock is known only through its weak prior at the code fix
            pm[ic, :] = 0.0
            pm[:, ic] = 0.0
            pm[ic, ic] = (params.clock_prior_sigma_m / C_MPS) ** 2
    for k_new, sig in tie_sig.items():
        a, _ = idx[k_new]
        pm[a, a] += sig ** 2
    # the other new keys (``extra``, placed after the n marginal coordinates in ``idx``)
    if extra:
        m0 = pm.shape[0]
        ext = np.zeros((m0 + len(extra), m0 + len(extra)))
        ext[:m0, :m0] = pm
        for ii, k in enumerate(extra):
            prev_key, sig = inc.new_amb_sigma.get(k, (None, 1e3))
            ext[m0 + ii, m0 + ii] = sig ** 2
        pm = ext
    rej = fde_mod.innovation_test(a_rows, r, pm, params.fde_pfa_global, params.fde_pfa_local,
                                  min_keep=params.fde_min_keep)
    limit = params.fde_max_reject
    if limit is not None and len(rej) > limit and "ca" in inc.process_cov:
        # A cascade (ucr: 12-30 of 35-43 rows at once, all kinds) means the PREDICTION is off, not the
        # measurements: hard braking beyond the constant-acceleration model put the predicted position 0.3-0.6 m
        # and velocity 0.5-0.9 m/s away (3 sigma), every phase row failed and good rows were thrown away one
        # by one. Re-test with the epoch's state made diffuse: what remains is the rows' mutual consistency.
        # Only for the constant-acceleration model: an IMU prediction over one epoch is good to centimetres,
        # and there a cascade means many bad rows (simulated urban canyon, NLOS: the diffuse re-test let them
        # in and fixed-lag p95 went from 11 m to 37 m).
        pm2 = _diffuse_epoch_state(pm, idx, keys)
        rej = fde_mod.innovation_test(a_rows, r, pm2, params.fde_pfa_global, params.fde_pfa_local,
                                      min_keep=params.fde_min_keep, max_reject=limit)
        log.info("epoch %d: FDE cascade at the prediction; re-tested with a diffuse state, %d rows rejected",
                 inc.index, len(rej))
    return rej


# variances added to the epoch state by the cascade re-test: position 10 m, velocity 3 m/s, acceleration
# 3 m/s^2, attitude 2 deg, clock 30 m, drift 3 m/s (far beyond any prediction error, small enough to stay
# well conditioned next to 1-sigma whitened rows)
_DIFFUSE_VAR = {"P": 100.0, "V": 9.0, "A": 9.0, "C": (30.0 / C_MPS) ** 2, "D": (3.0 / C_MPS) ** 2}
_DIFFUSE_ROT_VAR = np.radians(2.0) ** 2


def _diffuse_epoch_state(pm: np.ndarray, idx: dict, keys: EpochKeys) -> np.ndarray:
    """Predicted covariance with large variances added to this epoch's own state (pose/position, velocity,
    acceleration, clock, drift); ambiguities and biases keep their covariance."""
    out = pm.copy()
    for key, ch in ((keys.x, "X" if keys.pose else "P"), (keys.v, "V"), (keys.a, "A"), (keys.c, "C"), (keys.d, "D")):
        if key is None or key not in idx:
            continue
        lo, hi = idx[key]
        if ch == "X":
            out[lo:lo + 3, lo:lo + 3] += np.eye(3) * _DIFFUSE_ROT_VAR
            out[lo + 3:hi, lo + 3:hi] += np.eye(3) * _DIFFUSE_VAR["P"]
        else:
            out[lo:hi, lo:hi] += np.eye(hi - lo) * _DIFFUSE_VAR[ch]
    return out


def solve_graph(epochs: list[GnssEpoch], imu: ImuData | None, params: GraphParams, mode: str, solver: str,
                init: Solution | None = None, slip_source=None, on_epoch=None, providers=None,
                fix_hook=None, slip_repair=None, forward_ekf_params=None, split_factory=None,
                _part=None) -> Solution:
    """Factor-graph estimation of a campaign.

    Args:
        epochs: paired GNSS epochs in time order.
        imu: IMU samples (body FRD) or None.
        params: :class:`GraphParams`.
        mode: one of :data:`MODES`.
        solver: ``"batch"``, ``"isam2"`` or ``"fixed-lag"``. Batch runs a forward fixed-lag pass (FDE and
            initial values) and then Levenberg-Marquardt over the graph of accepted measurements.
        init: initial trajectory (standalone/DGNSS solution), matched to epochs by time; optional.
        slip_source: ``callable(epoch, prediction) -> {(sat, band): SlipDecision}``; default LLI rule.
        on_epoch: ``callable(i, row: dict)`` called after each epoch's update (row: ``t_gps_s``,
            ``pos_ecef_m``, ``vel_enu_mps``, ``rpy_rad``, ``clock_m``, ``std_enu_m``, ``n_sats``, optional
            ``quality``); for batch, with the forward pass's filtered rows (``forward_pass: True``) before LM.
        providers: extra factor providers (module docstring).
        fix_hook: integer ambiguity resolution of the modes ``fixed-rtk``/``fixed-rtk-ins``
            (:class:`fgo_nav.estimators.graph_fixing.GraphFixHook`; a default one when None). Fixed epochs get
            quality 1; ``stats["ambiguity_fixing"]`` (and ``stats["batch_fixing"]`` for batch) report it.
        slip_repair: :class:`fgo_nav.estimators.slip_fixing.SlipFixParams` to resolve the detector's float ties
            (and new arcs) from the solver's marginals (float phase modes only; ``stats["graph_slip_repair"]``);
            None: off.
        forward_ekf_params: :class:`fgo_nav.estimators.ekf.EkfParams` of the batch's EKF forward pass
            (``params.batch_forward == "ekf"``; default ``EkfParams()``).
        split_factory: ``callable(lo) -> (slip_source, providers)`` making fresh ones for a forward pass that
            starts at epoch ``lo``: with it, a long batch campaign's forward pass is split over two processes
            (:mod:`fgo_nav.estimators.batch_split`, ``params.batch_workers``; ``stats["batch_split"]``).
        _part: internal (the child of a split forward pass).

    Returns:
        :class:`fgo_nav.records.Solution` with one row per epoch. ``std_enu_m`` comes from the marginal of
        each epoch's pose right after its update (online solvers; for batch, that of the forward pass, i.e.
        filtered and conservative). ``stats``: ``outliers_rejected`` {code, phase, doppler},
        ``fde_rejections`` [{t_gps_s, sat, band, kind}], ``solver_fallbacks`` and, for batch,
        ``lm_iterations``/``lm_initial_error``/``lm_final_error``, ``timing_s`` (CPU seconds per stage:
        ``build``, ``fde``, ``update``, ``read`` and, for batch, ``lm`` and ``ordering_child``: CPU of the
        METIS child process, not part of ``lm``), ``batch_ordering``. Quality 6 marks IMU-only epochs. With the
        EKF forward pass, ``update`` holds the filter's whole predict/test/update and ``fde`` is 0;
        ``batch_forward`` names the forward pass, ``forward_constraints`` the filter's constraint counts.
    """
    if solver not in SOLVERS:
        raise ConfigError(f"unknown solver {solver!r}; expected one of {', '.join(SOLVERS)}", key="solver")
    if params.batch_forward not in BATCH_FORWARDS:
        raise ConfigError(f"unknown batch_forward {params.batch_forward!r}; expected one of "
                          f"{', '.join(BATCH_FORWARDS)}", key="batch_forward")
    t_start = time.perf_counter()
    from fgo_nav.estimators import graph_fixing

    # fixed-rtk(-ins): the float problem of float-rtk(-ins) plus integer resolution (graph_fixing.GraphFixHook)
    if mode in graph_fixing.FIXED_MODES:
        if fix_hook is None:
            fix_hook = graph_fixing.GraphFixHook(keep_phase_factors=solver == "batch")
    else:
        fix_hook = None
    slip_hook = None
    if slip_repair is not None and fix_hook is None and mode in PHASE_MODES:
        from fgo_nav.estimators.slip_fixing import SlipFixHook

        slip_hook = SlipFixHook(slip_repair, online=solver != "batch")
    ekf_mod = None
    if solver == "batch" and params.batch_forward == "ekf":
        if fix_hook is not None:
            raise ConfigError(f"batch_forward ekf: not supported in mode {mode} (integer fixing runs in the "
                              "fixed-lag forward pass)", key="batch_forward")
        from fgo_nav.estimators import ekf as ekf_mod

        # the slip detector gets the filter's prediction and rover position (as with the ekf solver)
        slip_source = ekf_mod._SlipSourceAdapter(slip_source)
    builder = GraphBuilder(params, graph_fixing.FIXED_MODES.get(mode, mode), imu, init, slip_source, providers,
                           origin_ecef_m=None if _part is None else _part.origin_ecef_m)
    from fgo_nav.estimators import batch_split

    if _part is not None:
        builder.n_amb = batch_split.CHILD_AMB_KEY0
    split = None
    if (_part is None and split_factory is not None and solver == "batch" and params.batch_forward == "fixed-lag"
            and int(getattr(params, "batch_workers", 1)) >= 2 and fix_hook is None and slip_hook is None
            and not getattr(on_epoch, "wants_ambiguities", False)):
        split = batch_split.plan_split(epochs, init, params.batch_split_min_epochs, params.batch_split_warmup_s)
    split_info = None if split is None else {"used": False, "split_epoch": split.n_s,
                                             "t_split_gps_s": split.t_split_gps_s,
                                             "warmup_epochs": split.n_s - split.lo_b}
    ekf_fwd = None
    if ekf_mod is not None:
        ekf_fwd = ekf_mod.EkfStepper(epochs, imu, params, builder.mode, init,
                                     forward_ekf_params or ekf_mod.EkfParams(), builder, slip_source)
        ekf_fwd.nhc_from_builder = True     # the providers' NHC containers (built for the smoother anyway)
    if ekf_fwd is not None:
        online = None
    elif solver == "isam2":
        # the output is causal (the newest state, always in the re-eliminated top of the Bayes tree): do not
        # back-substitute into the untouched past (wildfire), it cost O(campaign) an epoch (4-7 ms after
        # 10 min) and doubled the memory growth, for the same outputs (bench_graph.py)
        # and check relinearisation from the top down only (the full check scans every variable of the
        # campaign each update: 5.9 ms against 3.2 ms median after 30 min, same outputs)
        online = Isam2Solver(isam2_params(wildfire=ONLINE_WILDFIRE if fix_hook is None else None,
                                          partial_check=fix_hook is None))
    else:
        lag = params.lag_s if solver == "fixed-lag" else params.batch_forward_lag_s
        # reuse the factor slots the marginalisation frees: with an ever-growing factor array the update cost
        # grew through the campaign (10 s lag: 5.2 ms median and 7.5 ms after 20 min, against a flat 3.6 ms)
        online = FixedLagSolver(lag, isam2_params(wildfire=ONLINE_WILDFIRE if fix_hook is None else None,
                                                  find_unused_factor_slots=fix_hook is None))
    # the EKF forward pass: arcs continue across the filter's gap, nothing is marginalised (late stop factors kept)
    builder.max_key_age_s = online.max_key_age_s if online is not None else ekf_fwd.ep.amb_max_gap_s
    # keys older than this may be marginalised already (fixed-lag windows only): late factors must skip them
    builder.window_age_s = online.max_key_age_s if isinstance(online, FixedLagSolver) else math.inf
    if solver == "isam2" and fix_hook is None and params.isam2_rekey_s:
        # full history: keep every variable's factor list short (GraphBuilder._rekey_constants)
        builder.rekey_s = float(params.isam2_rekey_s)
        builder.estimate_fn = lambda k: online.estimate(k, "double")
    n = len(epochs)
    sol = Solution.empty(n, mode, solver)
    latency = np.full(n, np.nan)
    rejected = {"code": 0, "phase": 0, "doppler": 0}
    fde_list = []
    full_graph = gtsam.NonlinearFactorGraph() if solver == "batch" else None
    kernel_all_rows = full_graph is not None and bool(params.robust) and params.batch_kernel_all_rows
    full_values = gtsam.Values() if solver == "batch" else None
    epoch_keys: list[EpochKeys] = []
    nhc_candidates: list[int] = []      # batch: factor indices that can hold an NHC container
    n_sats = np.zeros(n, int)
    has_gnss = np.zeros(n, bool)
    state = None
    # CPU seconds per stage (stats["timing_s"]): the development machine is shared, CPU time is what compares
    cpu = {"build": 0.0, "fde": 0.0, "update": 0.0, "read": 0.0}
    # batch: the forward pass's std of epoch i is the pose block of the joint marginal that the FDE of epoch i + 1
    # computes anyway (the solver has not moved in between): its row is finished, and handed to on_epoch, then
    # (0.25 ms an epoch less). Not with integer fixing or an ambiguity-reading callback (they read the solver and
    # the builder's arcs as of epoch i).
    defer_std = solver == "batch" and fix_hook is None and ekf_fwd is None and \
        not getattr(on_epoch, "wants_ambiguities", False)
    pending = None      # (epoch index, keys) of the row waiting for its std

    def finish_pending(deliver: bool = True) -> int | None:
        """Write the pending row's std; hand the row to on_epoch (``deliver``) or return its index."""
        nonlocal pending
        if pending is None:
            return None
        j, keys_j, st_j = pending
        pending = None
        cov = getattr(builder, "fde_prev_cov", None)
        if cov is not None and cov[0] == keys_j.x:
            _write_std(sol, j, keys_j, builder, cov[1], st_j)
        else:
            try:
                _write_std(sol, j, keys_j, builder, online.marginal(keys_j.x), st_j)
            except RuntimeError:
                pass
        if deliver and on_epoch is not None:
            on_epoch(j, _epoch_row(j))
            return None
        return j

    def _epoch_row(j: int) -> dict:
        row = _row_dict(sol, j)
        row["n_sats"] = int(n_sats[j])
        if not has_gnss[j] and builder.use_imu:
            row["quality"] = 6
        if fix_hook is not None:
            row["quality"] = 1 if fix_hook.epoch_fixed(j) else QUALITY[mode]
        if j in builder.fallback_epochs and has_gnss[j]:
            row["quality"] = 5   # base fallback: standalone code
        if full_graph is not None:
            # batch: the forward pass's filtered estimate (what a failed/interrupted run can still keep)
            row["forward_pass"] = True
        return row

    emit_from = 0 if _part is None else int(_part.emit_from)
    job = None          # the split's child (batch_split.ChildLink)
    job_started = False
    joined = None       # the child's HalfSummary once joined
    junction = None     # the child: its state right before its first emitted epoch
    split_merge: dict = {}      # what batch_split.merge_part reports
    def run_epochs(lo: int, hi: int) -> None:
        nonlocal state, skipped_start, job, job_started, junction, pending
        for i in range(lo, hi):
            e = epochs[i]
            emit = i >= emit_from
            if _part is not None and i == emit_from:
                junction = batch_split.junction_snapshot(builder, online, state, slip_source)
            t0 = time.perf_counter()
            c0 = time.process_time()
            builder.fde_prev_cov = None     # set by this epoch's FDE only (never a stale one: shared stop keys)
            if ekf_fwd is not None:
                ekf_fwd.predict(float(e.t_gps_s))     # time update; the slip source gets its prediction
                c0b = time.process_time()
                cpu["update"] += c0b - c0
                c0 = c0b
            try:
                inc = builder.build_epoch(i, e, state)
            except NoInitialFix:
                if builder.prev_keys is not None:
                    raise
                # the graph starts at the first epoch that can be positioned; earlier ones stay unsolved (NaN)
                skipped_start += 1
                continue
            if slip_hook is not None:
                slip_hook.after_build(builder, inc, e)
            c1 = time.process_time()
            cpu["build"] += c1 - c0
            if ekf_fwd is not None:
                # the filter's innovation test and measurement update (its CPU counts as "update")
                rej, _ = ekf_fwd.update(i, e, inc)
                c1b = time.process_time()
                cpu["update"] += c1b - c1
                c1 = c1b
            else:
                rej = _fde_filter(inc, online, builder, params) if params.fde else []
            c2 = time.process_time()
            done = finish_pending(deliver=False)
            c2b = time.process_time()
            cpu["fde"] += c2 - c1
            cpu["read"] += c2b - c2
            if done is not None and on_epoch is not None:
                on_epoch(done, _epoch_row(done))    # outside the stage timings, as for the online solvers
                c2b = time.process_time()
            rej_set = set(rej)
            g = gtsam.NonlinearFactorGraph(inc.factors)
            used_sats = set()
            for ir, row in enumerate(inc.gnss):
                if ir in rej_set:
                    if emit:
                        rejected[row.kind] += 1
                        fde_list.append({"t_gps_s": inc.t_gps_s, "sat": row.sat, "band": row.band,
                                         "kind": row.kind})
                    continue
                g.add(fde_mod.plain_gaussian(row.factor) if kernel_all_rows else row.factor)
                if row.kind != "doppler":
                    used_sats.add(row.sat)
            # new keys touched only by rejected rows must not enter without a factor: they always have a prior
            if online is not None:
                online.update(g, inc.values, inc.timestamps)
            c3 = time.process_time()
            cpu["update"] += c3 - c2b
            if fix_hook is not None:
                fix_hook.after_update(i, e, inc, online, builder, rej_set)
            if slip_hook is not None:
                slip_hook.after_update(i, inc.t_gps_s, online)
            state = _read_state(online, inc.keys, builder) if ekf_fwd is None else ekf_fwd.prev_state
            builder.prev_state = state
            n_sats[i] = len(used_sats)
            has_gnss[i] = len(used_sats) > 0
            _write_row(sol, i, inc, state, builder, online, std=not defer_std)
            if ekf_fwd is not None:
                sol.std_enu_m[i] = ekf_fwd.antenna_std_enu_m()
                ekf_fwd.log_scalars()
            latency[i] = time.perf_counter() - t0
            cpu["read"] += time.process_time() - c3
            if full_graph is not None and emit:
                epoch_keys.append(inc.keys)   # batch only (rows rewritten after LM): online runs keep no per-epoch keys
                # where this epoch's non-GNSS factors (the only possible NHC containers) land in the batch graph
                nhc_candidates.extend(range(full_graph.size(), full_graph.size() + inc.factors.size()))
                if kernel_all_rows:
                    # the forward pass ran Gaussian; the smoother gets every row under the kernel
                    full_graph.push_back(inc.factors)
                    for row in inc.gnss:
                        full_graph.add(row.factor)
                else:
                    full_graph.push_back(g)
                full_values.insert(_forward_values(online, inc, state))
            else:
                # the NHC specs (with their IMU samples, ~3 KB an epoch) serve the batch's LM only: an online run
                # that kept them grew through the campaign (benchmarks/bench_long.py)
                for prov in builder.providers:
                    if getattr(prov, "nhc_specs", None):
                        prov.nhc_specs.clear()
            if defer_std:
                pending = (i, inc.keys, state)
            elif on_epoch is not None:
                row = _epoch_row(i)
                if getattr(on_epoch, "wants_ambiguities", False):
                    row.update(ambiguity_row(builder, inc.t_gps_s, lambda k: online.estimate(k, "double")))
                    row["state_keys"] = (inc.keys.x, inc.keys.v, inc.keys.b)
                    row["n_new_values"] = int(inc.values.size())
                    row["n_factors"] = int(inc.factors.size())     # motion, clock, priors, ties, constraints
                    row["n_gnss_rows"] = int(g.size() - inc.factors.size())
                on_epoch(i, row)
            if split is not None and not job_started and builder.origin is not None:
                # the child starts once the navigation frame exists (its origin is the parent's)
                job_started = True
                job = batch_split.start_child(
                    solve_graph, (epochs, imu, params, mode, solver),
                    dict(init=init, forward_ekf_params=forward_ekf_params), split_factory,
                    batch_split.ChildSpec(split.lo_b, split.n_s, builder.origin.copy()))

    skipped_start = 0
    blas = None
    if ekf_fwd is not None:
        # the filter's small dense matrices: single-threaded OpenBLAS (ekf._SingleThreadBlas)
        blas = ekf_mod._SingleThreadBlas()
        blas.__enter__()
    try:
        t_fwd = time.perf_counter()
        run_epochs(0 if _part is None else int(_part.lo), n if split is None else split.n_s)
        if split is not None:
            # the child has about as much to do as this process had (plan_split balances them): a child that
            # takes far longer is taken for hung (a fork can deadlock in a library lock) and the parent goes on
            wait_s = max(120.0, 4.0 * (time.perf_counter() - t_fwd))
            part = job.recv(wait_s) if job is not None else None
            reason = "the child gave no result" if part is None else None
            if part is not None:
                split_info["child_timing_s"] = part.cpu
                split_info["child_lm"] = part.lm
                reason = batch_split.join_half(part, epochs=epochs, sol=sol, full_graph=full_graph,
                                               full_values=full_values, epoch_keys=epoch_keys, n_sats=n_sats,
                                               has_gnss=has_gnss, rejected=rejected, fde_list=fde_list,
                                               builder=builder, slip_source=slip_source, info=split_merge)
            if reason is None:
                joined = part
                finish_pending()    # the parent's last row, before the child's rows
                split_info["used"] = True
                split_info["junction_variables"] = len(part.s_keys)
                split_info["junction_arcs"] = len(part.junction_arcs)
                if on_epoch is not None:
                    for j in range(split.n_s, n):
                        on_epoch(j, _epoch_row(j))
            else:
                # the parent carries on alone: the same forward pass as without a split
                if job is not None:
                    job.close(kill=True)
                    split_info["child_cpu_s"] = job.child_cpu_s
                    job = None
                split_info["reason"] = reason
                log.info("batch: the split forward pass is not used (%s); continuing in one process", reason)
                run_epochs(split.n_s, n)
        finish_pending()
    except BaseException:
        # a failed or interrupted forward pass still delivers the last finished row (as without the deferral)
        try:
            finish_pending()
        except Exception:   # pragma: no cover - the original error is the one to report
            pass
        raise
    finally:
        if blas is not None:
            blas.__exit__(None, None, None)
    if builder.prev_keys is None and n:
        raise NoInitialFix(f"no epoch of the {n} could be positioned: none has an initial solution or 4 usable "
                           "code measurements (check the masks and the initialiser)")
    if skipped_start:
        log.warning("the first %d epoch(s) have no initial solution and fewer than 4 usable code measurements: "
                    "left unsolved, the graph starts at %.1f", skipped_start, float(epochs[skipped_start].t_gps_s))
    stats = {"outliers_rejected": rejected, "fde_rejections": fde_list,
             "solver_fallbacks": online.fallbacks if online is not None else 0,
             "timing_s": cpu, "unsolved_start_epochs": skipped_start}
    if split_info is not None:
        stats["batch_split"] = split_info
        stats["solver_fallbacks"] += int(split_merge.get("solver_fallbacks", 0))
        if "tied_arcs" in split_merge:
            split_info["tied_arcs"] = split_merge["tied_arcs"]
    if solver == "batch":
        stats["batch_forward"] = params.batch_forward
    if ekf_fwd is not None:
        stats["forward_constraints"] = dict(ekf_fwd.counts)
    if slip_hook is not None:
        slip_hook.finish()
    if builder.n_code_suspects:
        stats["nlos_code_deweighted"] = builder.n_code_suspects   # code rows of reflection suspects
    if _part is not None:
        # the child of a split forward pass: its half of the batch, solved here (batch_split.HalfSolve)
        return _half_solve(_part, junction, builder, online, sol, full_graph, full_values, epoch_keys,
                           nhc_candidates, n_sats, has_gnss, rejected, fde_list, cpu, slip_source, n, params)
    if full_graph is not None:
        c_lm = time.process_time()
        # refresh the ambiguity/constant initial values from the forward pass where still available
        if ekf_fwd is not None:
            # the filter's last estimate of every scalar it held (arcs ended long ago included)
            for k, v in ekf_fwd.scalar_log.items():
                if full_values.exists(k):
                    full_values.update(k, v)
        else:
            for k in list(builder.constant_keys) + [a.key for a in builder.arcs.values()]:
                if online.has(k):
                    full_values.update(k, online.estimate(k, "double"))
        result = _batch_solve(full_graph, full_values, builder, nhc_candidates, params, cpu, stats)
        cpu["lm"] = time.process_time() - c_lm
        if slip_hook is not None:
            c_sr = time.process_time()
            result, _ = slip_hook.after_batch(full_graph, result, params.batch_max_iterations)
            cpu["slip_repair"] = time.process_time() - c_sr
        if fix_hook is not None:
            result, stats["batch_fixing"] = fix_hook.after_batch(full_graph, result, params.batch_max_iterations)
        if on_epoch is not None and getattr(on_epoch, "wants_ambiguities", False):
            stats["batch_ambiguities"] = {k: result.atDouble(k) for k in result.keys()
                                          if chr(gtsam.Symbol(k).chr()) == "N"}
        for keys in epoch_keys:
            st = _state_from_values(result, keys, builder)
            _write_row(sol, keys.index, None, st, builder, None, std=False, keys=keys)
        if joined is not None:
            # the child's epochs: its interior given the joint solution of the junction variables
            c_j = time.process_time()
            upd = batch_split.finish_join(job, joined, result, sol)
            split_info["junction_update"] = upd is not None
            if upd is None:
                log.warning("batch: the split's child did not update its half to the joint solution; its epochs keep "
                            "its own half solution")
            else:
                split_info["child_update_cpu_s"] = upd
            # how far the joint solution moved the junction pose from the child's own half solution [m]
            split_info["junction_shift_m"] = joined.lm.get("junction_shift_m")
            job.close()
            split_info["child_cpu_s"] = job.child_cpu_s
            cpu["join"] = time.process_time() - c_j
        sol.epoch_latency_s = None
    else:
        sol.epoch_latency_s = latency
    sol.n_sats = n_sats
    q = QUALITY[mode]
    sol.quality = np.where(has_gnss, q, 6 if builder.use_imu else q).astype(int)
    sol.quality[:skipped_start] = 0     # unsolved start (NaN rows, not written to the solution files)
    if fix_hook is not None:
        sol.quality[np.asarray(fix_hook.fixed_online, bool) & has_gnss] = 1
        stats["ambiguity_fixing"] = fix_hook.report()
    if builder.fallback_epochs:
        fb = np.zeros(n, bool)
        fb[sorted(builder.fallback_epochs)] = True
        sol.quality[fb & has_gnss] = 5
        stats["base_fallback_epochs"] = int(fb.sum())
    verdicts = [getattr(prov, "stationary") for prov in builder.providers if hasattr(prov, "stationary")]
    if verdicts:
        # the stop detector's final verdicts (incl. the epochs confirmed late at the arrival end of a stop)
        from fgo_nav.immobility import stops_report

        stats["detected_stops"] = stops_report(sol.t_gps_s, [any(v.get(float(tt), False) for v in verdicts)
                                                             for tt in sol.t_gps_s])
    sol.runtime_s = time.perf_counter() - t_start
    if slip_hook is not None:
        stats["graph_slip_repair"] = slip_hook.report()
    sol.stats = stats
    return sol


def _batch_solve(full_graph: gtsam.NonlinearFactorGraph, full_values: gtsam.Values, builder, nhc_candidates: list,
                 params: GraphParams, cpu: dict, stats: dict) -> gtsam.Values:
    """Levenberg-Marquardt over the batch graph (the NHC outer loop when the providers hold NHC containers);
    writes the LM figures into ``stats`` (and the METIS child's CPU into ``cpu``)."""
    nhc = [p for p in builder.providers if hasattr(p, "nhc_slots") and getattr(p, "nhc_specs", None)]
    if nhc:
        # NHC rides in linear containers (no Python factor in the LM inner loop): solve, re-linearise the
        # containers at the solution, repeat until the states settle (factors/vehicle.py)
        from factors.vehicle import optimize_with_nhc

        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(int(params.batch_max_iterations))
        lm.iterationHook = lm_signal_hook   # Ctrl-C is raised between LM iterations, not after LM
        lm.setOrderingType("COLAMD")
        # lambda shrinks by max(1/3, 1 - (2 rho - 1)^3) after a success instead of a fixed 10x: fewer
        # rejected (Cholesky-failing) small lambdas after each accepted step (CPU of the LM, same inputs:
        # 1 h 6.9 -> 6.5 s, urban 600 s 2.06 -> 1.71 and 1.60 -> 1.36 s; final errors lower, positions
        # within 1e-7 m)
        lm.setUseFixedLambdaFactor(False)
        ordering = None
        job = None
        if params.batch_ordering == "metis":
            from fgo_nav.estimators.ordering import start_metis_ordering

            # the child orders the graph while this process finds the NHC slots and evaluates the initial
            # error (neither changes the graph)
            job = start_metis_ordering(full_graph)
        try:
            slots = nhc[0].nhc_slots(full_graph, nhc_candidates)
            e0 = float(full_graph.error(full_values))
        except BaseException:
            if job is not None:
                job.cancel()
            raise
        if job is not None:
            ordering, child_cpu_s = job.result()
            # the child's CPU time is not in this process's process_time
            cpu["ordering_child"] = child_cpu_s
        stats["batch_ordering"] = "metis" if ordering is not None else "colamd"
        result, ninfo = optimize_with_nhc(full_graph, full_values, slots, lm, ordering=ordering)
        stats["lm_iterations"] = int(sum(ninfo.lm_iterations))
        stats["nhc_rounds"] = len(ninfo.lm_iterations)
        stats["lm_initial_error"] = e0
        stats["lm_final_error"] = float(full_graph.error(result))
        stats["batch_converged"] = bool(ninfo.converged)
        stats["nhc_last_change"] = float(ninfo.max_change_m[-1]) if ninfo.max_change_m else None
    else:
        result, info = batch_optimize(full_graph, full_values, params.batch_max_iterations)
        stats["lm_iterations"] = info.iterations
        stats["batch_converged"] = bool(info.iterations < params.batch_max_iterations)
        stats["lm_initial_error"] = info.initial_error
        stats["lm_final_error"] = info.final_error
    lm_limited = nhc and any(it >= params.batch_max_iterations for it in ninfo.lm_iterations)
    if not stats["batch_converged"] and nhc and not lm_limited:
        # the NHC re-linearisation rounds ran out with every LM converged: say by how much the states still
        # moved (the demo: 0.11 mm in the last of 6 rounds against the 0.1 mm tolerance)
        log.warning("batch: the NHC re-linearisation stopped after %d rounds with the states still moving by "
                    "%.2g (m, m/s, rad; tolerance 1e-4)", stats["nhc_rounds"], stats["nhc_last_change"])
    elif not stats["batch_converged"]:
        # an unconverged smoother looks like a converged one in the output: say so (seen on a simulated
        # urban canyon: 6 NHC rounds of 50 LM iterations each, p95 4.7 m against 7.1 m converged)
        log.warning("batch: the smoother stopped before converging (%d LM iterations in all, limit %d a "
                    "solve); raise [solver] max_iterations", stats["lm_iterations"],
                    int(params.batch_max_iterations))
    return result


def _half_solve(spec, junction, builder, online, sol, full_graph, full_values, epoch_keys, nhc_candidates,
                n_sats, has_gnss, rejected, fde_list, cpu, slip_source, n, params):
    """The child's half of a split batch (epochs ``[spec.emit_from, n)``): solved with its junction variables
    free, eliminated onto them (:class:`~fgo_nav.estimators.batch_split.HalfSolve`, kept in the child)."""
    from fgo_nav.estimators import batch_split

    lo = int(spec.emit_from)
    if junction is None or junction.get("state_values") is None:
        raise RuntimeError("split child: no state at the junction")
    # the forward pass's latest estimates of the arcs and constants (as the batch refreshes its own)
    for k in list(builder.constant_keys) + [a.key for a in builder.arcs.values()]:
        if full_values.exists(k) and online.has(k):
            full_values.update(k, online.estimate(k, "double"))
    carried = batch_split.carried_variables(full_graph, full_values, junction, builder.p.amb_prior_sigma_cyc)
    state_vals = junction["state_values"]
    s_keys = [k for k in state_vals.keys()]
    junction_amb = {kb for kb, _ in junction.get("arcs", {}).values()}
    s_priors = {}
    for k, (val, sig) in carried.items():
        if state_vals.exists(k):
            continue
        if val is None:
            raise RuntimeError(f"split child: no estimate of {gtsam.DefaultKeyFormatter(k)} at the junction")
        if sig is not None and online.has(k):
            val = float(online.estimate(k, "double"))
        fm.insert_double(full_values, k, float(val))
        if sig is not None:
            # an arc from the warm-up: the new-arc prior (gauge); the junction tie joins it to the parent's arc
            full_graph.add(gtsam.PriorFactorDouble(k, float(val), gtsam.noiseModel.Isotropic.Sigma(1, sig)))
            if k in junction_amb:
                s_keys.append(k)
                s_priors[k] = (float(val), float(sig))
        else:
            s_keys.append(k)    # a constant of both halves (base drift, inter-system and GLONASS biases)
    full_values.insert(state_vals)
    c0 = time.process_time()
    stats: dict = {}
    result = _batch_solve(full_graph, full_values, builder, nhc_candidates, params, cpu, stats)
    cpu["lm"] = time.process_time() - c0

    def rows_of(values: gtsam.Values) -> dict:
        for keys in epoch_keys:
            _write_row(sol, keys.index, None, _state_from_values(values, keys, builder), builder, None, std=False,
                       keys=keys)
        return {name: np.array(getattr(sol, name)[lo:n]) for name in ("pos_ecef_m", "vel_enu_mps", "rpy_rad",
                                                                       "clock_m")}

    fwd_rows = {name: np.array(getattr(sol, name)[lo:n]) for name in
                ("t_gps_s", "pos_ecef_m", "vel_enu_mps", "rpy_rad", "clock_m", "std_enu_m")}
    c0 = time.process_time()
    half = batch_split.HalfSolve(full_graph, result, s_keys, rows_of, s_priors)
    cpu["marginal"] = time.process_time() - c0
    half_rows = rows_of(result)
    t_from = float(sol.t_gps_s[lo]) if lo < n else math.inf
    stationary = {}
    for prov in builder.providers:
        if hasattr(prov, "stationary"):
            stationary.update({t: v for t, v in prov.stationary.items() if t >= t_from})
    export = getattr(slip_source, "export", None)
    payload = export(junction["slip"], t_from) if export is not None and junction["slip"] is not None else None
    s_vals = gtsam.Values()
    for k in half.s_keys:
        s_vals.insert(k, batch_split._value_of(result, k))
    half.summary = batch_split.HalfSummary(
        emit_from=lo, hi=n, epoch_keys=epoch_keys, rows=fwd_rows, half_rows=half_rows,
        n_sats=np.array(n_sats[lo:n]), has_gnss=np.array(has_gnss[lo:n]), rejected=dict(rejected),
        fde_list=fde_list, fallback_epochs=sorted(j for j in builder.fallback_epochs if j >= lo),
        n_code_suspects=int(builder.n_code_suspects) - int(junction["n_code_suspects"]), stationary=stationary,
        junction_keys=junction["keys"], junction_state=junction["state"], junction_arcs=junction.get("arcs", {}),
        s_keys=list(half.s_keys), s_values=batch_split.pack_values(s_vals), marginal_a=half.marginal_a,
        marginal_b=half.marginal_b, slip_payload=payload, cpu=dict(cpu), lm=stats,
        solver_fallbacks=int(online.fallbacks))
    return half


def ambiguity_row(builder: GraphBuilder, t_gps_s: float, estimate) -> dict:
    """The float SD ambiguities of this epoch's arcs, for an ``on_epoch`` callback with ``wants_ambiguities``.

    Args:
        builder: the graph builder after this epoch.
        t_gps_s: epoch time [s].
        estimate: key -> current estimate [cycles].

    Returns:
        {"ambiguities": {(sat, band): SD estimate [cycles]}, "ambiguity_keys": {(sat, band): key},
        "ambiguity_refs": {(system, band): reference satellite}} for the non-GLONASS arcs used at this epoch.
    """
    amb, akeys = {}, {}
    for ch, arc in builder.arcs.items():
        if arc.metres or arc.last_t != t_gps_s:
            continue
        try:
            amb[ch] = float(estimate(arc.key))
        except RuntimeError:
            continue
        akeys[ch] = arc.key
    return {"ambiguities": amb, "ambiguity_keys": akeys, "ambiguity_refs": dict(builder.refs)}


def _forward_values(solver, inc: EpochIncrement, st: EpochState) -> gtsam.Values:
    """The epoch's new values with its state at the forward pass's estimate (the batch's initial values).

    The state keys are read from the solver in one native call (the same values as ``st``, which was read from
    it; ``Values.update`` with a Python object costs ~25 us a key in the wrapper's overload resolution)."""
    if not hasattr(solver, "estimates"):
        vals = gtsam.Values(inc.values)
        _overwrite_state(vals, inc.keys, st)
        return vals
    keys = inc.keys
    new = inc.values
    state = [k for k in (keys.x, keys.v, keys.b if keys.pose else keys.a, keys.c, keys.d) if new.exists(k)]
    out = solver.estimates(state)
    done = set(state)
    rest = [k for k in new.keys() if k not in done]
    if rest:
        out.insert(new.extract(rest))
    return out


def _overwrite_state(vals: gtsam.Values, keys: EpochKeys, st: EpochState) -> None:
    if keys.pose and not vals.exists(keys.x):
        # a shared stop state (GraphBuilder: ``shares_stop_state``) has its value from the stop's first epoch
        fm.set_double(vals, keys.c, st.clock_s)
        fm.set_double(vals, keys.d, st.drift)
        return
    if keys.pose:
        vals.update(keys.x, st.pose)
        vals.update(keys.b, st.bias)
    else:
        vals.update(keys.x, st.pos_ecef_m)
        vals.update(keys.a, st.accel)
    vals.update(keys.v, st.vel)
    fm.set_double(vals, keys.c, st.clock_s)
    fm.set_double(vals, keys.d, st.drift)


def _state_from_values(v: gtsam.Values, keys: EpochKeys, builder: GraphBuilder) -> EpochState:
    if keys.pose:
        pose = v.atPose3(keys.x)
        return EpochState(pose, builder._antenna_ecef(pose), np.asarray(v.atVector(keys.v)), v.atDouble(keys.c),
                          v.atDouble(keys.d), bias=v.atConstantBias(keys.b))
    return EpochState(None, np.asarray(v.atPoint3(keys.x)), np.asarray(v.atVector(keys.v)), v.atDouble(keys.c),
                      v.atDouble(keys.d), accel=np.asarray(v.atVector(keys.a)))


def _write_row(sol: Solution, i: int, inc, st: EpochState, builder: GraphBuilder, solver, std: bool, keys=None):
    keys = keys if keys is not None else inc.keys
    sol.t_gps_s[i] = keys.t_gps_s
    sol.pos_ecef_m[i] = st.pos_ecef_m
    sol.clock_m[i] = st.clock_s * C_MPS
    r_en = builder.R_en
    if keys.pose:
        r_nb = st.pose.rotation().matrix()
        omega = builder._gyro_at(keys.t_gps_s) - st.bias.gyroscope()
        lv = builder.lever   # omega x lever, written out (np.cross costs ~15 us a call)
        sol.vel_enu_mps[i] = st.vel + r_nb @ np.array([omega[1] * lv[2] - omega[2] * lv[1],
                                                      omega[2] * lv[0] - omega[0] * lv[2],
                                                      omega[0] * lv[1] - omega[1] * lv[0]])
        sol.rpy_rad[i] = nav_R_body_to_rpy(r_nb)
    else:
        sol.vel_enu_mps[i] = r_en.T @ st.vel
    if std and solver is not None:
        try:
            _write_std(sol, i, keys, builder, solver.marginal(keys.x), st)
        except RuntimeError:
            pass


def _write_std(sol: Solution, i: int, keys: EpochKeys, builder: GraphBuilder, cov: np.ndarray,
               st: EpochState) -> None:
    """``std_enu_m`` of row ``i`` from the marginal covariance of its pose (IMU) or ECEF position."""
    if keys.pose:
        r_nb = st.pose.rotation().matrix()
        c = r_nb @ cov[3:, 3:] @ r_nb.T
    else:
        r_en = builder.R_en
        c = r_en.T @ cov @ r_en
    sol.std_enu_m[i] = np.sqrt(np.clip(np.diag(c), 0, None))


def _row_dict(sol: Solution, i: int) -> dict:
    return {"t_gps_s": float(sol.t_gps_s[i]), "pos_ecef_m": sol.pos_ecef_m[i].copy(),
            "vel_enu_mps": sol.vel_enu_mps[i].copy(), "rpy_rad": sol.rpy_rad[i].copy(),
            "clock_m": float(sol.clock_m[i]), "std_enu_m": sol.std_enu_m[i].copy()}
