"""The core nouns of fgo_nav, in one short file.

Readers turn files into these typed records (standard units, GPS time ``t_gps_s``, see
:mod:`fgo_nav.gnss.timesys`); nothing downstream knows a file format. Estimators consume
:class:`GnssEpoch` (satellite geometry and rover/base measurements of one epoch, from
:mod:`fgo_nav.gnss.pairing`) and :class:`ImuData`.

Array conventions: per-satellite arrays are aligned with ``sats``; a missing measurement is NaN
(LLI missing is 0). Observation arrays of a multi-band file have shape ``(n_sats, n_bands)``, columns in
the order of ``ObsData.bands``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# LLI bits (RINEX): bit 0 loss of lock since the previous epoch (possible slip), bit 1 half-cycle
# ambiguity/opposite wavelength factor, bit 2 (RINEX 3) BOC tracking / anti-spoofing.
LLI_SLIP = 1
LLI_HALF_CYCLE = 2

# RINEX epoch flags
EPOCH_OK = 0
EPOCH_POWER_FAILURE = 1
EPOCH_MOVING_ANTENNA = 2
EPOCH_NEW_SITE = 3
EPOCH_HEADER_INFO = 4
EPOCH_EXTERNAL_EVENT = 5
EPOCH_CYCLE_SLIP_RECORDS = 6


# --------------------------------------------------------------------------------------------------
# Observations
@dataclass(frozen=True)
class ObsHeader:
    """What the RINEX observation header says.

    Attributes:
        path: file read.
        version: RINEX version (2.11, 3.02, ...).
        marker_name: MARKER NAME.
        approx_pos_ecef_m: APPROX POSITION XYZ, or None when absent/zero.
        antenna_delta_hen_m: ANTENNA: DELTA H/E/N.
        obs_types: per system letter, the RINEX 3 style observation codes in file order
            (RINEX 2 types are translated, e.g. ``P1``->``C1P``, ``L1``->``L1C``).
        interval_s: INTERVAL, or None.
        time_system: ``GPS``, ``GLO``, ``GAL``, ``BDT`` (epochs are converted to GPST when read).
        glonass_slots: GLONASS SLOT / FRQ # (satellite -> frequency number), possibly empty.
        receiver_type: REC # / TYPE / VERS receiver type.
    """

    path: str
    version: float
    marker_name: str = ""
    approx_pos_ecef_m: np.ndarray | None = None
    antenna_delta_hen_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    obs_types: dict[str, tuple[str, ...]] = field(default_factory=dict)
    interval_s: float | None = None
    time_system: str = "GPS"
    glonass_slots: dict[str, int] = field(default_factory=dict)
    receiver_type: str = ""


@dataclass
class ObsEpoch:
    """One receiver epoch.

    Attributes:
        t_gps_s: reception time (receiver clock) in GPST [s].
        flag: RINEX epoch flag (0 ok, 1 power failure, 6 cycle-slip records, ...).
        sats: satellite ids such as ``"G05"``, ``"R12"``, ``"E11"``, ``"C30"``, ``"J02"``.
        code_m: pseudorange [m], shape (n_sats, n_bands).
        phase_cyc: carrier phase [cycles].
        doppler_hz: Doppler [Hz] (RINEX sign: positive when approaching).
        cn0_dbhz: signal strength [dB-Hz].
        lli: loss-of-lock indicator of the phase (int8, bits ``LLI_SLIP``, ``LLI_HALF_CYCLE``).
        rx_clock_offset_s: receiver clock offset written in the epoch line, if any (else 0).
    """

    t_gps_s: float
    flag: int
    sats: list[str]
    code_m: np.ndarray
    phase_cyc: np.ndarray
    doppler_hz: np.ndarray
    cn0_dbhz: np.ndarray
    lli: np.ndarray
    rx_clock_offset_s: float = 0.0


@dataclass
class ObsData:
    """A RINEX observation file: header, bands kept (``("L1",)`` or more) and epochs in time order.

    ``signals[(system, band)]`` is the observation code (band digit + attribute, e.g. ``"1C"``) selected
    for that system and band, by the priority list of :data:`fgo_nav.gnss.constants.SIGNAL_PRIORITY`.
    ``warnings`` lists what the reader skipped or repaired (malformed epochs, ...).
    """

    header: ObsHeader
    bands: tuple[str, ...]
    epochs: list[ObsEpoch]
    signals: dict[tuple[str, str], str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def times_gps_s(self) -> np.ndarray:
        return np.array([e.t_gps_s for e in self.epochs])


# --------------------------------------------------------------------------------------------------
# Navigation
@dataclass(frozen=True)
class KeplerEphemeris:
    """Broadcast Keplerian ephemeris of GPS, Galileo, BeiDou or QZSS (one record).

    All epochs are converted to GPST: ``toe_gps_s`` and ``toc_gps_s`` are continuous GPS seconds
    (for BeiDou the BDT values + 14 s), so ``t - toe_gps_s`` is the ICD's t_k for every system.
    Angles [rad], rates [rad/s], clock terms [s, s/s, s/s^2], harmonic corrections [rad or m].
    ``tgd_s``: GPS/QZSS TGD, Galileo BGD E1-E5a, BeiDou TGD1 (B1I); ``tgd2_s``: Galileo BGD E1-E5b,
    BeiDou TGD2. ``health``: 0 when healthy (Galileo: SVhealth bits; BeiDou: SatH1).
    ``data_source`` (Galileo): the RINEX "data sources" word, bit 0 I/NAV, bits 1/8 F/NAV.
    """

    sat: str
    toc_gps_s: float
    af0: float
    af1: float
    af2: float
    iode: int
    crs: float
    delta_n: float
    m0: float
    cuc: float
    e: float
    cus: float
    sqrt_a: float
    toe_gps_s: float
    cic: float
    omega0: float
    cis: float
    i0: float
    crc: float
    omega: float
    omega_dot: float
    idot: float
    health: int = 0
    tgd_s: float = 0.0
    tgd2_s: float = 0.0
    iodc: int = 0
    ura_m: float = 0.0
    fit_interval_h: float = 4.0
    data_source: int = 0


@dataclass(frozen=True)
class GlonassEphemeris:
    """GLONASS broadcast ephemeris (PZ-90 state vector at ``toe_gps_s``, GPST).

    ``tau_n_s`` and ``gamma_n`` as broadcast: satellite clock offset dt_sv = -tau_n + gamma_n (t - toe).
    """

    sat: str
    toe_gps_s: float
    tau_n_s: float
    gamma_n: float
    pos_ecef_m: tuple[float, float, float]
    vel_ecef_mps: tuple[float, float, float]
    acc_ecef_mps2: tuple[float, float, float]
    health: int
    freq_num: int
    age_d: int = 0


@dataclass
class NavData:
    """Broadcast navigation data of one or more files merged.

    Attributes:
        kepler: satellite -> ephemerides sorted by ``toe_gps_s``.
        glonass: satellite -> GLONASS ephemerides sorted by ``toe_gps_s``.
        ion_alpha, ion_beta: Klobuchar (GPS) coefficients, or None.
        glonass_freq_num: satellite -> frequency number (from the ephemerides and headers).
        leap_seconds: header LEAP SECONDS, if any.
        paths: files read.
    """

    kepler: dict[str, list[KeplerEphemeris]] = field(default_factory=dict)
    glonass: dict[str, list[GlonassEphemeris]] = field(default_factory=dict)
    ion_alpha: np.ndarray | None = None
    ion_beta: np.ndarray | None = None
    glonass_freq_num: dict[str, int] = field(default_factory=dict)
    leap_seconds: int | None = None
    paths: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------------------
# Inertial data and trajectories
@dataclass
class ImuData:
    """IMU samples in the IMU body frame (forward-right-down or as configured).

    Attributes:
        t_gps_s: sample times (n,) [s], strictly increasing.
        accel_mps2: specific force (n, 3) [m/s^2].
        gyro_radps: angular rate (n, 3) [rad/s].
    """

    t_gps_s: np.ndarray
    accel_mps2: np.ndarray
    gyro_radps: np.ndarray
    path: str = ""


@dataclass
class Trajectory:
    """A reference or estimated trajectory: times and ECEF antenna positions (optionally more).

    Attributes:
        t_gps_s: (n,) [s].
        pos_ecef_m: (n, 3) [m].
        vel_enu_mps: (n, 3) or None.
        rpy_rad: (n, 3) roll/pitch/yaw of the body in ENU, or None.
        quality: (n,) RTKLIB-style Q flags (1 fix, 2 float, 4 dgps, 5 single), or None.
        std_enu_m: (n, 3) or None.
    """

    t_gps_s: np.ndarray
    pos_ecef_m: np.ndarray
    vel_enu_mps: np.ndarray | None = None
    rpy_rad: np.ndarray | None = None
    quality: np.ndarray | None = None
    std_enu_m: np.ndarray | None = None
    path: str = ""


# --------------------------------------------------------------------------------------------------
# Paired, geometry-annotated GNSS epochs: what every estimator consumes
@dataclass
class GnssEpoch:
    """One rover epoch with satellite geometry and (optionally) the time-aligned base epoch.

    One row per channel (satellite and band). Satellite positions are at the signal transmit time and
    rotated into the ECEF frame of the reception time (Earth rotation during travel applied), so the
    geometric range is simply ``norm(sat_pos - receiver_pos)``.

    Attributes:
        t_gps_s: rover reception time [s].
        sats, systems, bands: channel identity (``"G05"``, ``"G"``, ``"L1"``).
        wavelength_m: carrier wavelength per channel [m] (GLONASS per frequency number).
        glo_freq_num: GLONASS frequency number k per channel (0 for other systems).
        code_m, phase_cyc, doppler_hz, cn0_dbhz, lli: rover measurements (NaN where missing).
        sat_pos_ecef_m: (n, 3) satellite position for the rover's signal [m].
        sat_vel_ecef_mps: (n, 3) satellite velocity [m/s] (ECEF).
        sat_clk_s: satellite clock offset incl. relativistic correction and group delay for this band [s].
        sat_clk_drift_sps: satellite clock drift [s/s].
        el_rad, az_rad: elevation and azimuth seen from the rover's approximate position.
        iono_m, tropo_m: modelled rover-side ionosphere (Klobuchar, scaled to the band) and troposphere
            (Saastamoinen) delays [m] (used by standalone; cancel in short-baseline differences).
        base_*: the base station's measurements, satellite positions and models for the same channels;
            None when no base epoch could be paired. ``base_age_s`` = rover time - base time.
            ``base_iono_m``/``base_tropo_m`` are the base-side models: differenced estimators subtract
            ``(iono_m + tropo_m) - (base_iono_m + base_tropo_m)`` (for phase: ``-iono + tropo``), which removes
            the modelled part of the differential atmosphere (height difference, baseline length).
        sat_ok: channel usable (ephemeris found and healthy).
    """

    t_gps_s: float
    sats: list[str]
    systems: np.ndarray
    bands: np.ndarray
    wavelength_m: np.ndarray
    glo_freq_num: np.ndarray
    code_m: np.ndarray
    phase_cyc: np.ndarray
    doppler_hz: np.ndarray
    cn0_dbhz: np.ndarray
    lli: np.ndarray
    sat_pos_ecef_m: np.ndarray
    sat_vel_ecef_mps: np.ndarray
    sat_clk_s: np.ndarray
    sat_clk_drift_sps: np.ndarray
    el_rad: np.ndarray
    az_rad: np.ndarray
    iono_m: np.ndarray
    tropo_m: np.ndarray
    sat_ok: np.ndarray
    flag: int = 0
    base_t_gps_s: float | None = None
    base_age_s: float | None = None
    base_code_m: np.ndarray | None = None
    base_phase_cyc: np.ndarray | None = None
    base_cn0_dbhz: np.ndarray | None = None
    base_lli: np.ndarray | None = None
    base_sat_pos_ecef_m: np.ndarray | None = None
    base_sat_clk_s: np.ndarray | None = None
    base_pos_ecef_m: np.ndarray | None = None
    base_iono_m: np.ndarray | None = None
    base_tropo_m: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.sats)

    @property
    def has_base(self) -> bool:
        return self.base_code_m is not None


# --------------------------------------------------------------------------------------------------
# Estimator output
@dataclass
class Solution:
    """What an estimator returns: one row per GNSS epoch it solved.

    Attributes:
        t_gps_s: (n,) epoch times [s].
        pos_ecef_m: (n, 3) antenna position [m].
        vel_enu_mps: (n, 3) antenna velocity in the local ENU frame [m/s] (NaN when not estimated).
        rpy_rad: (n, 3) body roll/pitch/yaw w.r.t. ENU [rad] (NaN without IMU).
        clock_m: (n,) receiver clock bias (standalone) or rover-base clock difference [m].
        std_enu_m: (n, 3) one-sigma position uncertainty [m] (NaN when unknown).
        n_sats: (n,) satellites used.
        quality: (n,) RTKLIB Q: 1 fix, 2 float, 4 DGPS, 5 single, 6 dead reckoning (IMU only).
        mode, solver: as on the command line.
        runtime_s: wall time of the estimation.
        epoch_latency_s: (n,) wall time spent on each epoch by online solvers, else None.
        stats: counters for metrics.json (``outliers_rejected``, ``cycle_slips``, ``cs_free_rate``, ...).
    """

    t_gps_s: np.ndarray
    pos_ecef_m: np.ndarray
    vel_enu_mps: np.ndarray
    rpy_rad: np.ndarray
    clock_m: np.ndarray
    std_enu_m: np.ndarray
    n_sats: np.ndarray
    quality: np.ndarray
    mode: str = ""
    solver: str = ""
    runtime_s: float = 0.0
    epoch_latency_s: np.ndarray | None = None
    stats: dict = field(default_factory=dict)

    @classmethod
    def empty(cls, n: int, mode: str = "", solver: str = "") -> "Solution":
        nan3 = np.full((n, 3), np.nan)
        return cls(np.full(n, np.nan), nan3.copy(), nan3.copy(), nan3.copy(), np.full(n, np.nan), nan3.copy(),
                   np.zeros(n, int), np.zeros(n, int), mode, solver)


# --------------------------------------------------------------------------------------------------
# Cycle-slip decisions: the interface between the slip detector and the ambiguity factors / EKF states
ARC_CONTINUE = "continue"              # slip-free or integer-repaired: tie to the previous arc with a tiny sigma
ARC_CONTINUE_FLOAT = "continue_float"  # only a float slip estimate: tie with an inflated sigma (30^2 cycle^2)
ARC_NEW = "new_arc"                    # no usable link: a new ambiguity variable


@dataclass(frozen=True)
class SlipDecision:
    """What the ambiguity of one channel (satellite, band) does at this epoch.

    The decision applies to the rover-base single-difference ambiguity, so it combines both receivers:
    ``slip_cycles`` = rover slip - base slip (the amount by which this epoch's SD phase jumped), and the tie
    between the previous and the new ambiguity value is ``N_new - N_old = slip_cycles`` with variance
    ``sigma2_cyc2``. Estimators subtract nothing from the phase themselves; they use this tie.

    Attributes:
        action: ``ARC_CONTINUE``, ``ARC_CONTINUE_FLOAT`` or ``ARC_NEW``.
        slip_cycles: estimated SD slip [cycles] (integer when repaired).
        sigma2_cyc2: variance of the tie [cycle^2] (1e-8 tight, 900 float by default).
        detected: the detector saw a slip (on either receiver).
        repaired_integer: the slip was fixed to an integer and validated.
        lli: the receiver flagged loss of lock.
    """

    action: str = ARC_CONTINUE
    slip_cycles: float = 0.0
    sigma2_cyc2: float = 1e-8
    detected: bool = False
    repaired_integer: bool = False
    lli: bool = False


@dataclass(frozen=True)
class MotionPrediction:
    """Inertial (or filter) prediction between two GNSS epochs, the paper's supplementary constraints.

    Attributes:
        delta_pos_ecef_m: predicted antenna displacement since the previous epoch (3,) [m].
        cov_delta_pos_m2: its covariance (3, 3) [m^2].
        delta_clock_m: predicted rover clock change [m], or None.
        var_delta_clock_m2: its variance [m^2], or None.
    """

    delta_pos_ecef_m: np.ndarray
    cov_delta_pos_m2: np.ndarray
    delta_clock_m: float | None = None
    var_delta_clock_m2: float | None = None
