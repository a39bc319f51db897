"""Campaign configuration: a TOML file read into frozen dataclasses, one per section.

Defaults are those of the reference paper (Wang & Julien 2017, "Tightly coupled GNSS/INS float RTK with
carrier-phase cycle-slip detection and repair"), where it gives them; the other defaults are our choices
and are documented at the field. Every key is validated where it is read: unknown sections and keys
(with a "did you mean" suggestion), wrong types, wrong list lengths, bad choices and missing input files
raise :class:`fgo_nav.errors.ConfigError` naming the file, the section and the key.

Units and conventions of the paper's Table 1 (Xsens MTi, Allan variance), as assumed here:

* ``N`` (white noise, read on the Allan deviation at a cluster time of 1 s): accelerometer velocity
  random walk in [m/s/sqrt(s)] = [m/s^2/sqrt(Hz)], gyroscope angle random walk in
  [rad/s/sqrt(s)] = [rad/sqrt(s)]. The values (8e-4 m/s^2/sqrt(Hz) = 82 ug/sqrt(Hz), 9.5e-4 rad/s/sqrt(Hz)
  = 0.054 deg/s/sqrt(Hz)) match the MTi data sheet, which confirms SI units (not g or deg).
  Discrete white-noise variance of one sample is ``N^2 / dt`` (paper eq. 17).
* ``B`` (bias instability) in [m/s^2] and [rad/s]: the flat minimum of the Allan deviation divided by
  0.664 (the table's "0.664" row is that minimum). The paper uses B as the steady-state standard
  deviation of a first-order Gauss-Markov bias with correlation time ``Tc`` = 300 s: the driving noise
  has PSD ``2 B^2 / Tc`` [(m/s^2)^2/s] and discrete variance ``2 B^2 dt / Tc`` (eq. 16).
* Scale factors: Gauss-Markov with driving-noise PSD 1e-14 [1/s] and correlation time 3 h.

Receiver clock (Table 2): the power-law coefficients ``h_0``, ``h_{-1}``, ``h_{-2}`` of the fractional
frequency PSD, written ``h0``, ``h_1``, ``h_2`` in the keys (``h_1`` means h_{-1}). ``Q_clk`` in the paper
is in [s^2] for the clock bias; multiply by c^2 for metres.
"""

from __future__ import annotations

import dataclasses
import datetime
import difflib
import functools
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError

MODES = ("standalone", "dgnss", "float-rtk", "gnss-ins", "float-rtk-ins", "fixed-rtk", "fixed-rtk-ins")
SOLVER_KINDS = ("batch", "isam2", "fixed-lag", "ekf")
MODES_WITH_BASE = ("dgnss", "float-rtk", "gnss-ins", "float-rtk-ins", "fixed-rtk", "fixed-rtk-ins")
MODES_WITH_IMU = ("gnss-ins", "float-rtk-ins", "fixed-rtk-ins")
MODES_WITH_PHASE = ("float-rtk", "float-rtk-ins", "fixed-rtk", "fixed-rtk-ins")
IMU_TIME_BASES = ("gps_s", "gps_tow_s", "unix_gps_s", "ms_since_start")
IMU_COLUMNS = ("time", "ax", "ay", "az", "gx", "gy", "gz")
REFERENCE_COLUMNS = ("week", "tow", "time", "x", "y", "z", "lat", "lon", "height",
                     "vel_e", "vel_n", "vel_u", "roll", "pitch", "yaw", "quality", "std_e", "std_n", "std_u")


def _fld(default=None, *, choices: tuple | None = None, length: int | None = None, minimum: float | None = None,
         positive: bool = False, path: bool = False, must_exist: bool = True, items: tuple | None = None,
         parse=None, unit: str = "", broadcast: bool = False):
    """A dataclass field with validation metadata.

    ``choices``: allowed values (str fields, or items of tuple fields). ``length``: exact list length
    (with ``broadcast``, a scalar is accepted for all axes). ``path``: resolved against the config folder
    (``must_exist`` checked).
    ``parse``: custom converter ``parse(value, where) -> value`` for table-valued keys.
    """
    meta = {"choices": choices, "length": length, "minimum": minimum, "positive": positive, "path": path,
            "must_exist": must_exist, "items": items, "parse": parse, "unit": unit,
            "broadcast": broadcast}
    if isinstance(default, (dict, list)):
        d = default
        return field(default_factory=lambda: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------------------------------
# Parsers of table-valued keys
def _parse_workers(value, where):
    if isinstance(value, bool) or not isinstance(value, int) or value not in (1, 2):
        where.fail("expected 1 or 2 (processes of the batch's forward pass)", value)
    return int(value)


def _parse_signal_priority(value, where):
    """``{system: {band: [codes]}}`` e.g. ``G = {L1 = ["1C", "1W"]}``."""
    if not isinstance(value, dict):
        where.fail("expected a table {system = {band = [codes]}}", value)
    out: dict[str, dict[str, tuple[str, ...]]] = {}
    for sys_, bands in value.items():
        if sys_ not in ("G", "R", "E", "C", "J"):
            where.fail(f"unknown system {sys_!r}; expected one of G, R, E, C, J", value)
        if not isinstance(bands, dict):
            where.fail(f"{sys_}: expected a table {{band = [codes]}}", bands)
        out[sys_] = {}
        for band, codes in bands.items():
            if band not in ("L1", "L2", "L5"):
                where.fail(f"{sys_}: unknown band {band!r}; expected L1, L2 or L5", band)
            if isinstance(codes, str):
                codes = [codes]
            if not isinstance(codes, (list, tuple)) or not all(isinstance(c, str) and len(c) == 2 for c in codes):
                where.fail(f"{sys_}.{band}: expected a list of 2-character codes such as [\"1C\", \"1W\"]", codes)
            out[sys_][band] = tuple(codes)
    return out


def _parse_icb_table(value, where):
    """GLONASS inter-channel code biases ``{"k" = metres}`` for frequency numbers k in [-7, 6]."""
    if not isinstance(value, dict):
        where.fail("expected a table {\"<frequency number>\" = bias_m}", value)
    out: dict[int, float] = {}
    for k, v in value.items():
        try:
            kk = int(k)
        except ValueError:
            where.fail(f"key {k!r} is not a GLONASS frequency number (an integer -7..6)", k)
        if not -7 <= kk <= 6:
            where.fail(f"frequency number {kk} outside -7..6", k)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            where.fail(f"{k}: expected a finite number [m]", v)
        out[kk] = float(v)
    return out


def _parse_columns(allowed: tuple[str, ...]):
    def parse(value, where):
        if not isinstance(value, dict):
            where.fail("expected a table {name = column name or 0-based index}", value)
        out: dict[str, str | int] = {}
        for k, v in value.items():
            if k not in allowed:
                hint = difflib.get_close_matches(k, allowed, n=1)
                where.fail(f"unknown column role {k!r}" + (f"; did you mean {hint[0]}?" if hint else "")
                           + f" (roles: {', '.join(allowed)})", k)
            if isinstance(v, bool) or not isinstance(v, (str, int)) or (isinstance(v, int) and v < 0):
                where.fail(f"{k}: expected a column name or a 0-based column index", v)
            out[k] = v
        return out
    return parse


def _parse_free_table(value, where):
    if not isinstance(value, dict):
        where.fail("expected a table", value)
    return dict(value)


# --------------------------------------------------------------------------------------------------
# Sections
@dataclass(frozen=True)
class InputsConfig:
    """``[inputs]``: the campaign's files (resolved absolute paths).

    Attributes:
        rover_obs: rover RINEX observations (required; gzip allowed).
        base_obs: base-station RINEX observations, or None.
        nav: broadcast navigation files (a single string is accepted).
        base_position_ecef_m: base antenna ECEF [m], overriding the base RINEX header; None = header.
        imu: IMU log, format in ``[imu_format]``, or None.
        reference: reference trajectory (``.pos`` or CSV, see ``[reference_format]``), or None.
        truth: simulator truth file, or None.
        events: simulator events.csv (injected slips/outliers), or None.
    """

    rover_obs: Path | None = _fld(None, path=True)
    base_obs: Path | None = _fld(None, path=True)
    nav: tuple[Path, ...] = _fld((), path=True)
    base_position_ecef_m: tuple[float, ...] | None = _fld(None, length=3, unit="m")
    imu: Path | None = _fld(None, path=True)
    reference: Path | None = _fld(None, path=True)
    truth: Path | None = _fld(None, path=True)
    events: Path | None = _fld(None, path=True)


@dataclass(frozen=True)
class GnssConfig:
    """``[gnss]``: signals, masks and measurement noise.

    The sigmas are one-way (undifferenced, one receiver) values for a satellite at or above
    ``elevation_weight_threshold_deg`` with a strong signal (C/N0 >= ``cn0_ref_dbhz``); a single difference
    between rover and base has variance 2 sigma^2, a double difference 4 sigma^2 (before the correlation of
    the pivot). Per-measurement variance: ``sigma^2 * w_el * w_cn0`` with the paper's elevation factor
    ``w_el = max(1, (sin T_elev / sin el)^2)`` and ``w_cn0 = 10^((cn0_ref - cn0)/10)`` (clipped at 1) when
    ``weighting`` includes ``cn0``.

    Attributes:
        systems: constellations used (G GPS, E Galileo, C BeiDou, R GLONASS, J QZSS).
        frequencies: bands used (L1, L2, L5).
        elevation_mask_deg: paper: 10 deg.
        cn0_mask_dbhz: paper: 35 dB-Hz.
        phase_cn0_mask_dbhz: C/N0 mask of the carrier phase alone in the estimators with phase [dB-Hz]; code and
            Doppler keep ``cn0_mask_dbhz``. None (default): ``cn0_mask_dbhz``. A steady reflection's phase
            carries a constant excess path that its float ambiguity absorbs (the cycle-slip detector breaks or
            ties the arc where it changes), and in a street canyon most reflected channels sit at 25-33 dB-Hz.
            The phase keeps the C/N0-elevation weighting (28 dB-Hz: 7.1 x ``phase_sigma_m``).
        elevation_weight_threshold_deg: T_elev of the elevation factor; paper: 25 deg.
        weighting: ``cn0-elevation`` (default), ``elevation``, ``cn0`` or ``none``.
        cn0_ref_dbhz: C/N0 at and above which the sigma applies unscaled [dB-Hz].
        code_sigma_m: one-way code sigma [m]. 1.0 m for a u-blox M8T on a patch antenna: its one-epoch SD code
            residuals are about 0.3-0.45 m at high C/N0 (ucr; the paper's Figure 1 about 0.7 m), but they are
            correlated over 10-60 s (autocorrelation 0.84 at 1 s, 0.52 at 10 s on ucr), and a filter or
            smoother that integrates code over time with the white sigma weights it about 3x too strongly:
            on ucr float-rtk (lli-only) fixed-lag p68/p95 0.103/0.213 m at 0.5 m, 0.059/0.150 at 1.0 m,
            0.185/0.289 at 5 m. The snapshot WLS (standalone/dgnss) barely changes (p95 +2 mm).
        phase_sigma_m: one-way carrier-phase sigma [m] (about 0.03 cycles on L1).
        doppler_sigma_mps: one-way Doppler (range-rate) sigma [m/s].
        max_base_age_s: largest rover-base time difference accepted for pairing [s].
        signal_priority: optional ``{system: {band: [codes]}}`` overriding
            :data:`fgo_nav.gnss.constants.SIGNAL_PRIORITY`.
        glonass_icb: ``estimate`` (one code ICB state per frequency number, the paper's model),
            ``table`` (use ``glonass_icb_table``) or ``none``.
        glonass_icb_table: pre-calibrated GLONASS code ICB per frequency number [m].
        nlos_code_sigma_factor: multiplier of the code sigma of a channel that the cycle-slip detector's C/N0
            reflection screen (``[cycle_slip] nlos_*_drop_db``) suspects of NLOS reception, in the factor graph
            and the EKF (modes with phase; 1: off). A reflected code carries the excess path, always positive
            and several metres in a street canyon (twice the distance to the reflecting wall projected on the
            line of sight), which the C/N0 weighting (a noise model) does not cover. Default 10: a weak
            (35-40 dB-Hz) SD code has a sigma of 2-3 m, so the inflated 20-30 m covers the largest excess path
            of a canyon with 10-m setbacks (2 x 10 m + 3 m) while the code still keeps an underdetermined start
            determinate (urban seed 1 has < 5 direct CDMA satellites in 56 of its first 61 epochs; excluding
            the reflected code there made it worse, 28.5 m mean). Measured on the simulated urban canyon
            (seeds 0-2, isam2, with the 2-dB margin): p68 1.43/7.23/3.00 -> 0.48/1.68/0.88 m, p95
            11.08/13.40/14.35 -> 9.60/12.16/10.32 m; suburban/open sky unchanged; ucr within a few mm.
        nlos_code_margin_db: for the code de-weighting only, the screen's three thresholds are lowered by this
            much [dB]: a false alarm there costs a little geometry, a missed reflection metres of bias, while
            the detector's integer decisions keep the full thresholds.
    """

    systems: tuple[str, ...] = _fld(("G", "E", "C", "R"), choices=("G", "R", "E", "C", "J"))
    frequencies: tuple[str, ...] = _fld(("L1",), choices=("L1", "L2", "L5"))
    elevation_mask_deg: float = _fld(10.0, minimum=-90.0, unit="deg")
    cn0_mask_dbhz: float = _fld(35.0, minimum=0.0, unit="dB-Hz")
    phase_cn0_mask_dbhz: float | None = _fld(None, minimum=0.0, unit="dB-Hz")
    elevation_weight_threshold_deg: float = _fld(25.0, minimum=0.0, unit="deg")
    weighting: str = _fld("cn0-elevation", choices=("cn0-elevation", "elevation", "cn0", "none"))
    cn0_ref_dbhz: float = _fld(45.0, minimum=0.0, unit="dB-Hz")
    code_sigma_m: float = _fld(1.0, positive=True, unit="m")
    phase_sigma_m: float = _fld(0.005, positive=True, unit="m")
    doppler_sigma_mps: float = _fld(0.1, positive=True, unit="m/s")
    max_base_age_s: float = _fld(30.0, minimum=0.0, unit="s")
    signal_priority: dict | None = _fld(None, parse=_parse_signal_priority)
    glonass_icb: str = _fld("estimate", choices=("estimate", "table", "none"))
    glonass_icb_table: dict | None = _fld(None, parse=_parse_icb_table)
    nlos_code_sigma_factor: float = _fld(10.0, minimum=1.0)
    nlos_code_margin_db: float = _fld(2.0, minimum=0.0, unit="dB")


@dataclass(frozen=True)
class ImuConfig:
    """``[imu]``: sensor error model (paper Table 1, Xsens MTi; see the module docstring for units) and mounting.

    Attributes:
        accel_noise_density: N of the accelerometers, per axis x, y, z [m/s/sqrt(s)].
        gyro_noise_density: N of the gyroscopes [rad/s/sqrt(s)] = [rad/sqrt(s)].
        accel_bias_instability: B of the accelerometers (Gauss-Markov steady-state sigma) [m/s^2].
        gyro_bias_instability: B of the gyroscopes [rad/s].
        bias_correlation_time_s: Tc of the bias Gauss-Markov processes [s]; paper: 300 s.
        scale_factor_noise: driving-noise PSD of the scale-factor Gauss-Markov processes [1/s]; paper: 1e-14.
        scale_factor_correlation_time_s: paper: 3 h.
        accel_turn_on_bias_sigma_mps2: prior sigma of the static (turn-on) accelerometer bias [m/s^2]
            (our choice, a few mg for a MEMS unit).
        gyro_turn_on_bias_sigma_radps: prior sigma of the static gyroscope bias [rad/s] (our choice, 0.3 deg/s).
        lever_arm_body_m: antenna position relative to the IMU, in the body frame (FRD) [m].
        body_to_vehicle_rpy_deg: IMU mounting (boresight) roll, pitch, yaw of the vehicle frame w.r.t.
            the IMU body frame [deg] (for NHC, which holds in the vehicle frame).
        gravity_mps2: fixed gravity magnitude [m/s^2]; None = the normal gravity model.
        time_offset_s: added to the IMU time stamps (logging delay) [s].
    """

    accel_noise_density: tuple[float, ...] = _fld((8e-4, 7.8e-4, 1e-3), length=3, positive=True, broadcast=True,
                                                  unit="m/s/sqrt(s)")
    gyro_noise_density: tuple[float, ...] = _fld((9.5e-4, 9e-4, 1e-3), length=3, positive=True, broadcast=True,
                                                 unit="rad/s/sqrt(s)")
    accel_bias_instability: tuple[float, ...] = _fld((4.5181e-4, 3.012e-4, 3.012e-4), length=3, positive=True,
                                                     broadcast=True, unit="m/s^2")
    gyro_bias_instability: tuple[float, ...] = _fld((2.259e-4, 2.259e-4, 3.012e-4), length=3, positive=True,
                                                    broadcast=True, unit="rad/s")
    bias_correlation_time_s: float = _fld(300.0, positive=True, unit="s")
    scale_factor_noise: float = _fld(1e-14, minimum=0.0, unit="1/s")
    scale_factor_correlation_time_s: float = _fld(10800.0, positive=True, unit="s")
    accel_turn_on_bias_sigma_mps2: float = _fld(0.05, positive=True, unit="m/s^2")
    gyro_turn_on_bias_sigma_radps: float = _fld(0.005, positive=True, unit="rad/s")
    lever_arm_body_m: tuple[float, ...] = _fld((0.0, 0.0, 0.0), length=3, unit="m")
    body_to_vehicle_rpy_deg: tuple[float, ...] = _fld((0.0, 0.0, 0.0), length=3, unit="deg")
    gravity_mps2: float | None = _fld(None, positive=True, unit="m/s^2")
    time_offset_s: float = _fld(0.0, unit="s")


_IMU_FORMAT_PRESETS: dict[str, dict[str, Any]] = {
    # The simulator's files: header t_gps_s,ax_mps2,...,gz_radps
    "fgo": {"columns": {"time": "t_gps_s", "ax": "ax_mps2", "ay": "ay_mps2", "az": "az_mps2",
                        "gx": "gx_radps", "gy": "gy_radps", "gz": "gz_radps"},
            "delimiter": ",", "header": True, "accel_unit": "mps2", "gyro_unit": "radps", "time_base": "gps_s",
            "skip_first_rows": 0, "skip_last_rows": 0, "frame": "frd"},
    # RTKLIB-logged raw IMU CSV (rtklibexplorer): ax,ay,az [g], gx,gy,gz [deg/s], t [ms since power-up],
    # no header, first and last line possibly partial; start time from the .tag file next to it.
    "rtklib_raw": {"columns": {"ax": 0, "ay": 1, "az": 2, "gx": 3, "gy": 4, "gz": 5, "time": 6},
                   "delimiter": ",", "header": False, "accel_unit": "g", "gyro_unit": "degps",
                   "time_base": "ms_since_start", "skip_first_rows": 1, "skip_last_rows": 1, "frame": "frd"},
    # rtklibexplorer's converted file (*_sf.csv): GPST Unix seconds, accel [g], gyro [rad/s], 4 zero columns
    "rtklib_sf": {"columns": {"time": 0, "ax": 1, "ay": 2, "az": 3, "gx": 4, "gy": 5, "gz": 6},
                  "delimiter": ",", "header": False, "accel_unit": "g", "gyro_unit": "radps",
                  "time_base": "unix_gps_s", "skip_first_rows": 0, "skip_last_rows": 0, "frame": "frd"},
}


@dataclass(frozen=True)
class ImuFormat:
    """``[imu_format]``: how to read the IMU log. Default: the simulator's CSV.

    Attributes:
        preset: ``fgo`` (default), ``rtklib_raw`` or ``rtklib_sf``: sets the other keys, which may still be
            given to override single ones.
        columns: role (time, ax, ay, az, gx, gy, gz) -> column name (with a header) or 0-based index;
            roles not given keep the preset's column.
        delimiter: field separator; ``" "`` means any whitespace.
        header: the first (non-skipped) line holds column names.
        accel_unit: ``mps2`` or ``g`` (1 g = 9.80665 m/s^2).
        gyro_unit: ``radps`` or ``degps``.
        time_base: ``gps_s`` (continuous GPS seconds), ``gps_tow_s`` (time of week; the week is taken from
            the observations), ``unix_gps_s`` (GPST seconds since 1970-01-01, as RTKLIB writes) or
            ``ms_since_start`` (a free-running millisecond counter; its first kept sample is at
            ``start_gps_s``, or at the start time of the RTKLIB time-tag file ``tag_file``).
        start_gps_s: GPS time of the first kept sample for ``ms_since_start`` [s].
        tag_file: RTKLIB ``.tag`` file giving the start time; default: ``<imu file>.tag`` when it exists.
        stretch_to_tag: scale the counter so the last sample falls on the tag file's last time tag (as
            RTKLIB's converter does; corrects the drift of the IMU's oscillator).
        skip_first_rows, skip_last_rows: data lines dropped at the start/end (partial lines of a live log).
        frame: ``frd`` (forward-right-down, the internal convention) or ``flu`` (converted to FRD).
    """

    preset: str = _fld("fgo", choices=tuple(_IMU_FORMAT_PRESETS))
    columns: dict = _fld(dict(_IMU_FORMAT_PRESETS["fgo"]["columns"]), parse=_parse_columns(IMU_COLUMNS))
    delimiter: str = _fld(",")
    header: bool = _fld(True)
    accel_unit: str = _fld("mps2", choices=("mps2", "g"))
    gyro_unit: str = _fld("radps", choices=("radps", "degps"))
    time_base: str = _fld("gps_s", choices=IMU_TIME_BASES)
    start_gps_s: float | None = _fld(None, unit="s")
    tag_file: Path | None = _fld(None, path=True)
    stretch_to_tag: bool = _fld(True)
    skip_first_rows: int = _fld(0, minimum=0)
    skip_last_rows: int = _fld(0, minimum=0)
    frame: str = _fld("frd", choices=("frd", "flu"))

    @classmethod
    def from_preset(cls, name: str, **overrides) -> "ImuFormat":
        """An :class:`ImuFormat` from a preset name, with optional overrides."""
        if name not in _IMU_FORMAT_PRESETS:
            raise ConfigError(f"unknown preset {name!r}; expected one of {', '.join(_IMU_FORMAT_PRESETS)}",
                              section="imu_format", key="preset")
        kw = dict(_IMU_FORMAT_PRESETS[name])
        kw["columns"] = dict(kw["columns"])
        kw.update(overrides)
        return cls(preset=name, **kw)


@dataclass(frozen=True)
class ReferenceFormat:
    """``[reference_format]``: how to read a reference trajectory.

    Attributes:
        preset: ``auto`` (default: RTKLIB ``.pos`` when the file has a ``%  GPST`` header or
            date/time rows, the UCR header ``Index,GPS time,X,Y,Z,...``, the UrbanNav header-less
            ``tow,tow,lat,lon,h`` rows, or a CSV with the standard column names ``gps_week``/``tow_s``/
            ``t_gps_s``, ``x_ecef_m``.. or ``lat_deg``..), ``pos``, ``csv``, ``ucr`` or ``urbannav``.
        columns: role -> column name or 0-based index, overriding the standard names (roles: week, tow,
            time (continuous GPS seconds), x, y, z (ECEF m), lat, lon (deg), height (m), vel_e/n/u,
            roll/pitch/yaw (deg), quality, std_e/n/u).
        delimiter: field separator (``" "`` = whitespace).
        header: the CSV has a header line (``auto`` decides for you; set it for custom files).
        comment: lines starting with this are skipped.
        offset_enu_m: a known constant offset of the reference (east, north, up) [m], removed by the
            evaluation (e.g. UCR's (-0.011, +0.061, -0.143) against RTKLIB fixes; off by default).
    """

    preset: str = _fld("auto", choices=("auto", "pos", "csv", "ucr", "urbannav"))
    columns: dict = _fld({}, parse=_parse_columns(REFERENCE_COLUMNS))
    delimiter: str = _fld(",")
    header: bool = _fld(True)
    comment: str = _fld("%")
    offset_enu_m: tuple[float, ...] | None = _fld(None, length=3, unit="m")


@dataclass(frozen=True)
class ConstraintsConfig:
    """``[constraints]``: vehicle constraints (paper section 4.5).

    Attributes:
        zupt, zaru, nhc: enable zero-velocity, zero-angular-rate and non-holonomic constraints.
        nhc_sigma_factor: lateral and vertical body-velocity sigma as a share of the speed; paper [0.04, 0.08].
        nhc_sigma_floor_mps: lower bound of the NHC sigma, so it stays finite at low speed [m/s].
        zupt_sigma_mps: sigma of each body-velocity component when immobile [m/s] (our choice; the
            paper's 0.5 m/s is on the forward speed of the NHC-type update). 0.1 m/s: the immobility detector
            also fires while the car creeps (< 0.2 m/s) at the ends of stops, where 0.01 m/s dragged the
            smoothed position by decimetres (demo campaign: horizontal p95 0.40 m with 0.01, 0.086 m with 0.1).
        zaru_sigma_radps: sigma of the angular rate about x, y, z when immobile [rad/s]; smaller about
            yaw, which vibration disturbs less (paper, after [14]).
        immobility_window_s: T_imm, the window of the immobility test [s].
        immobility_speed_mps: all velocities in the window below this [m/s]; paper: 0.5 m/s.
        immobility_acc_std_factor: accelerometer std in the window below this times sigma_acc0; paper: 3.
        sigma_acc0_mps2: accelerometer std at rest [m/s^2]; None = learned from the data.
        nhc_rate_hz: rate of the NHC rows inside each epoch interval [Hz], all folded into one native factor
            per epoch (a MEMS pitch random walk needs more than one NHC row per second); 0 = one NHC per epoch.
        stop_states: how the states of a detected stop are represented in the factor graph: ``per-epoch``
            (every epoch its own pose/velocity/bias, tied by the IMU factor plus ZUPT/ZARU), ``tied`` (own
            states, the IMU factor between two stop epochs replaced by zero-motion factors) or ``shared``
            (one pose/velocity/bias state for the whole stop: the stop epochs add only their clock states,
            GNSS rows and ZUPT/ZARU). The EKF has one state whatever this says.
        immobility_doppler: confirm a stop by the Doppler speed of the initialiser's (DGNSS/standalone)
            velocity fix: an epoch whose Doppler speed is at or above ``immobility_doppler_speed_mps`` is not
            stationary (paper: "optionally confirmed by Doppler"); epochs without a Doppler fix are not vetoed.
            On: on simulated suburban drives with many stops it cut the EKF's wrong stationary epochs from
            3.3-7.3 % to 0.7-1.7 % and left the graph's (whose window test sees the predicted speeds) unchanged
            (benchmarks/bench_stops.py --doppler).
        immobility_doppler_speed_mps: that threshold [m/s].
    """

    zupt: bool = _fld(True)
    zaru: bool = _fld(True)
    nhc: bool = _fld(True)
    nhc_sigma_factor: tuple[float, ...] = _fld((0.04, 0.08), length=2, minimum=0.0)
    nhc_sigma_floor_mps: float = _fld(0.05, positive=True, unit="m/s")
    zupt_sigma_mps: float = _fld(0.1, positive=True, unit="m/s")
    zaru_sigma_radps: tuple[float, ...] = _fld((0.01, 0.01, 0.002), length=3, positive=True, unit="rad/s",
                                               broadcast=True)
    immobility_window_s: float = _fld(1.0, positive=True, unit="s")
    immobility_speed_mps: float = _fld(0.5, positive=True, unit="m/s")
    immobility_acc_std_factor: float = _fld(3.0, positive=True)
    sigma_acc0_mps2: float | None = _fld(None, positive=True, unit="m/s^2")
    nhc_rate_hz: float = _fld(10.0, minimum=0.0, unit="Hz")
    stop_states: str = _fld("per-epoch", choices=("per-epoch", "tied", "shared"))
    immobility_doppler: bool = _fld(True)
    immobility_doppler_speed_mps: float = _fld(0.2, positive=True, unit="m/s")


GRAPH_REPAIR_KEYS = ("graph_repair", "graph_repair_delay_s")


@dataclass(frozen=True)
class CycleSlipConfig:
    """``[cycle_slip]``: cycle-slip detection and repair (CS-DR, paper section 4.4).

    Attributes:
        method: ``csdr`` (the paper's 4 steps), ``lli-only`` (trust the receiver's LLI) or ``reset``
            (new ambiguity at every LLI or detected jump).
        pfa_step1: false-alarm rate of the raw phase-prediction test (step 1).
        margin_cycles: added to the step-1 threshold [cycles].
        pfa_step2: significance of the chi-square test of group S (step 2).
        min_s_size: group S is augmented to at least this many satellites.
        tight_sigma2_cyc2: ambiguity process noise without slip or with an integer-repaired slip [cycle^2].
        float_sigma2_cyc2: inflation after a float slip estimate [cycle^2]; paper 30^2.
        inertial_aiding: use the INS position/clock prediction as supplementary constraints.
        integer_repair: round well-determined slip estimates and repair the phase.

    Detector tuning (each is the :class:`fgo_nav.cycle_slip.CycleSlipParams` field of the same name, which
    documents the measurements behind the defaults; ``0`` switches off the keys marked "0: off"):
        phase_sigma_m, doppler_sigma_mps: noise of one phase [m] / Doppler [m/s] at 45 dB-Hz.
        los_jerk_sigma_mps3: unmodelled line-of-sight jerk of the Doppler integration [m/s^3].
        weighting: ``cn0``, ``elevation`` or ``none``.
        elevation_mask_deg: channels below do not estimate the displacement [deg].
        max_gap_s: a channel unseen for longer starts a new arc [s].
        repair_max_sigma_cyc, repair_min_success_rate, repair_pfa, repair_value_pfa: integer repair
            (largest standard deviation fixed [cycles], bootstrapping success rate, residual tests).
        allow_half_cycle: half-cycle grid for channels with the half-cycle LLI bit.
        max_exclusions, max_wtest_correlation, pfa_step2_recover (0: off), max_mdb_cycles: step-2 data
            snooping, recovery and control.
        clock_drift_rw_mps: receiver clock drift random walk of case b [m/s/sqrt(s)].
        max_cn0_jump_db: C/N0 change sending a channel to F [dB] (0: off, the default).
        repair_variance_window (0: a-priori), repair_variance_bounds, detection_variance_factor: the
            a-posteriori variance factor of the repair.
        nonint_hold_s: no integer repair after a non-integer jump for this long [s] (0: off).
        nlos_cn0_drop_db, nlos_envelope_drop_db, nlos_base_drop_db (0: off), cn0_ref_decay_dbps,
            suspect_in_s: the C/N0 reflection screen: a rover channel this far below its own C/N0 reference,
            below the elevation envelope of all channels, or below the base's C/N0 for the satellite is
            suspected of NLOS reception; its jumps are never integer-fixed [dB, dB/s] except inside a steady
            reflection:
        prior_block_test: test the inertial prediction as one block in step 2 and drop it when it, not a phase,
            is the outlier (true by default; false: the paper's snooping of phase rows only).
        nlos_steady_cn0_db (0: off), nlos_steady_witnesses: a jump of a channel suspected at both ends of a
            one-epoch interval whose C/N0 changed by at most this [dB] (inside one reflection) may be
            integer-fixed when the other such channels on its side of the street (at least this many; 3 while
            moving) show that the reflection geometry did not change by half a cycle for it.
        nlos_steady_still_m (0: off): at rest (the interval's horizontal displacement, plus its standard
            deviation at the step-1 confidence, below this [m]) the reflection geometry cannot change, so no
            witness is needed.
        base_offset_min_el_deg, base_offset_min_cn0_dbhz (0: off): the screen's usual rover-base C/N0
            difference is the median over channels at or above this elevation [deg] and C/N0 [dB-Hz] only
            (e.g. the ``[gnss]`` masks, 10 and 35). Off by default: on the simulated urban canyon it helped
            the batch (seeds 0-2 p95 4.94/1.64/4.89 -> 4.65/1.40/4.35 m) but not the online start.
        delayed_repair_s (0: off, the default): keep a steady-reflection slip the detector left float pending
            this long [s] and decide its integer from the window of steady intervals around it (the
            detector's per-epoch decisions are unchanged; the repairs are reported by the detector and
            ``fgo_nav.slip_report``, not yet used by the estimators).
        float_tie_from_estimate (off by default): tie a precisely estimated float slip of an unsuspected
            channel with its estimate's variance instead of ``float_sigma2_cyc2`` (real ucr float-rtk batch
            p95 0.070 -> 0.051 m, but worse with an IMU; see ``fgo_nav.cycle_slip.CycleSlipParams``).

    Graph-level repair (the factor graph, not the detector; :mod:`fgo_nav.estimators.slip_fixing`; method
    ``csdr``, modes ``float-rtk``/``float-rtk-ins``):
        graph_repair: resolve the detector's float ties (and new arcs of a channel still tracked) to integers
            from the solver's joint marginal of the two ambiguity variables, with LAMBDA validation; accepted
            integers become tight ties. Batch: after the float solve; isam2/fixed-lag: online.
        graph_repair_delay_s: online: the first test this long after the slip [s] (fixed-lag: keep it below
            ``[solver] lag_s``, the old variable leaves the window).
    """

    method: str = _fld("csdr", choices=("csdr", "lli-only", "reset"))
    pfa_step1: float = _fld(0.003, positive=True)
    margin_cycles: float = _fld(1.0, minimum=0.0, unit="cycles")
    pfa_step2: float = _fld(0.2, positive=True)
    min_s_size: int = _fld(5, minimum=1)
    tight_sigma2_cyc2: float = _fld(1e-8, positive=True, unit="cycle^2")
    float_sigma2_cyc2: float = _fld(900.0, positive=True, unit="cycle^2")
    inertial_aiding: bool = _fld(True)
    integer_repair: bool = _fld(True)
    phase_sigma_m: float = _fld(0.005, positive=True, unit="m")
    doppler_sigma_mps: float = _fld(0.1, positive=True, unit="m/s")
    los_jerk_sigma_mps3: float = _fld(1.0, minimum=0.0, unit="m/s^3")
    weighting: str = _fld("cn0", choices=("cn0", "elevation", "none"))
    elevation_mask_deg: float = _fld(0.0, minimum=0.0, unit="deg")
    max_gap_s: float = _fld(5.0, positive=True, unit="s")
    repair_max_sigma_cyc: float = _fld(0.15, positive=True, unit="cycles")
    repair_min_success_rate: float = _fld(0.999, positive=True)
    repair_pfa: float = _fld(0.001, positive=True)
    repair_value_pfa: float = _fld(0.001, positive=True)
    allow_half_cycle: bool = _fld(True)
    max_exclusions: int = _fld(12, minimum=0)
    max_wtest_correlation: float = _fld(0.9, positive=True)
    pfa_step2_recover: float = _fld(0.001, minimum=0.0)
    max_mdb_cycles: float = _fld(2.0, positive=True, unit="cycles")
    clock_drift_rw_mps: float = _fld(0.2, minimum=0.0, unit="m/s/sqrt(s)")
    max_cn0_jump_db: float = _fld(0.0, minimum=0.0, unit="dB")
    repair_variance_window: int = _fld(60, minimum=0)
    repair_variance_bounds: tuple[float, ...] = _fld((0.1, 4.0), length=2, positive=True)
    detection_variance_factor: bool = _fld(False)
    nonint_hold_s: float = _fld(0.0, minimum=0.0, unit="s")
    nlos_cn0_drop_db: float = _fld(6.0, minimum=0.0, unit="dB")
    nlos_envelope_drop_db: float = _fld(10.0, minimum=0.0, unit="dB")
    nlos_base_drop_db: float = _fld(8.0, minimum=0.0, unit="dB")
    cn0_ref_decay_dbps: float = _fld(0.02, minimum=0.0, unit="dB/s")
    suspect_in_s: bool = _fld(False)
    prior_block_test: bool = _fld(True)
    nlos_steady_cn0_db: float = _fld(1.0, minimum=0.0, unit="dB")
    nlos_steady_witnesses: int = _fld(2, minimum=1)
    nlos_steady_still_m: float = _fld(0.05, minimum=0.0, unit="m")
    base_offset_min_el_deg: float = _fld(0.0, minimum=0.0, unit="deg")
    base_offset_min_cn0_dbhz: float = _fld(0.0, minimum=0.0, unit="dB-Hz")
    delayed_repair_s: float = _fld(0.0, minimum=0.0, unit="s")
    float_tie_from_estimate: bool = _fld(False)
    graph_repair: bool = _fld(False)
    graph_repair_delay_s: float = _fld(5.0, positive=True, unit="s")

    def to_params(self, path=None):
        """The detector's :class:`fgo_nav.cycle_slip.CycleSlipParams` (``0`` -> off where allowed).

        Raises:
            ConfigError: a value the detector rejects (e.g. a probability >= 1), naming file and key.
        """
        from .cycle_slip import CycleSlipParams

        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for key in GRAPH_REPAIR_KEYS:     # the estimators' graph-level repair, not the detector's
            kw.pop(key)
        for key in ("pfa_step2_recover", "max_cn0_jump_db", "nlos_cn0_drop_db", "nlos_envelope_drop_db",
                    "nlos_base_drop_db", "nlos_steady_cn0_db", "base_offset_min_el_deg", "base_offset_min_cn0_dbhz",
                    "nlos_steady_still_m"):
            if kw[key] == 0.0:
                kw[key] = None
        kw["repair_variance_bounds"] = tuple(kw["repair_variance_bounds"])
        try:
            return CycleSlipParams(**kw)
        except ConfigError as err:
            raise ConfigError(str(err).split(": ", 1)[-1], path=path,
                              section="cycle_slip", key=err.key) from None


@dataclass(frozen=True)
class FdeConfig:
    """``[fde]``: fault detection and exclusion (innovation/residual tests).

    Attributes:
        enabled: run global and local tests.
        pfa_global: false-alarm probability of the global chi-square test; paper 0.2.
        pfa_local: of the local (w-test) identification; paper 0.03.
        robust_kernel: ``none``, ``huber`` or ``cauchy`` on the graph solvers' GNSS factors, in addition to the
            FDE (which tests the Gaussian rows: a kernel-linearised row would reach it shrunk, a 20-sigma
            residual as 1.34 with Cauchy).
        robust_k: kernel parameter (in sigmas).
        robust_kernel_batch: the batch solver's kernel: ``same`` (that of ``robust_kernel``), ``none``,
            ``huber`` or ``cauchy``. A kernel set here puts EVERY GNSS row into the batch's smoother under the
            kernel, the forward pass's FDE rejections too (its forward pass runs Gaussian): the kernel then
            down-weights at the converged state, where the innovation test only had the prediction. The
            online solvers keep ``robust_kernel``.
        max_rejections: most measurements removed per epoch.
    """

    enabled: bool = _fld(True)
    pfa_global: float = _fld(0.2, positive=True)
    pfa_local: float = _fld(0.03, positive=True)
    robust_kernel: str = _fld("none", choices=("none", "huber", "cauchy"))
    robust_k: float = _fld(1.345, positive=True)
    robust_kernel_batch: str = _fld("same", choices=("same", "none", "huber", "cauchy"))
    max_rejections: int = _fld(10, minimum=0)


@dataclass(frozen=True)
class ClockConfig:
    """``[clock]``: receiver clock models (paper Table 2); ``h_1`` is h_{-1}, ``h_2`` is h_{-2}.

    Defaults: rover TCXO (u-blox), base OCXO (geodetic receiver). The rover-base clock difference of the
    differenced models has the sum of both process noises.
    """

    rover_h0: float = _fld(2e-19, minimum=0.0)
    rover_h_1: float = _fld(7e-21, minimum=0.0)
    rover_h_2: float = _fld(2e-20, minimum=0.0)
    base_h0: float = _fld(2e-25, minimum=0.0)
    base_h_1: float = _fld(7e-25, minimum=0.0)
    base_h_2: float = _fld(6e-25, minimum=0.0)


@dataclass(frozen=True)
class MotionConfig:
    """``[motion]``: constant-acceleration-type motion model for GNSS-only modes (no IMU).

    Attributes:
        accel_psd_enu: PSD of the white acceleration driving the velocity, east/north/up
            [(m/s^2)^2/Hz = m^2/s^3].
    """

    accel_psd_enu: tuple[float, ...] = _fld((0.7, 0.7, 0.2), length=3, positive=True, unit="m^2/s^3")


@dataclass(frozen=True)
class AmbiguityConfig:
    """``[ambiguity]``: float ambiguity priors and (optional) integer resolution.

    Attributes:
        initial_sigma_cyc: prior sigma of a new (SD/DD) ambiguity [cycles] (weak).
        enabled: integer ambiguity resolution (LAMBDA + ratio test) in the ``fixed-*`` modes.
        ratio_threshold: accept when second-best / best squared norm >= this.
        min_success_rate: bootstrapped success rate required.
        hold_sigma_cyc: sigma of the constraint holding a fixed ambiguity [cycles].
        min_fix_sats: fewest ambiguities to attempt a fix.
    """

    initial_sigma_cyc: float = _fld(20.0, positive=True, unit="cycles")
    enabled: bool = _fld(False)
    ratio_threshold: float = _fld(3.0, positive=True)
    min_success_rate: float = _fld(0.999, minimum=0.0)
    hold_sigma_cyc: float = _fld(0.01, positive=True, unit="cycles")
    min_fix_sats: int = _fld(4, minimum=1)


@dataclass(frozen=True)
class SolverConfig:
    """``[solver]``: estimation mode and back end.

    Attributes:
        mode: see :data:`MODES` (INTERFACE.md "Modes").
        kind: ``batch``, ``isam2``, ``fixed-lag`` or ``ekf``.
        lag_s: window of the fixed-lag smoother [s].
        max_iterations: Levenberg-Marquardt iterations (batch).
        relinearize_skip: iSAM2 relinearizeSkip.
        relinearize_threshold: iSAM2 relinearizeThreshold.
        initializer: first guess of the positions: ``dgnss`` (needs the base) or ``standalone``.
        batch_forward: the batch solver's forward pass (innovation test, slip-detector aiding, initial values
            of the smoother): ``fixed-lag`` (a fixed-lag smoother over the graph's stream) or ``ekf`` (the
            tightly coupled EKF over the same stream; float modes only). See ``GraphParams.batch_forward``.
        batch_workers: processes of the batch's fixed-lag forward pass: 2 (default) splits campaigns of 30 min
            or more in time over two processes (both cores; every ambiguity arc restarts at the junction), 1 runs
            it in one. The split depends on the campaign only, not on the machine. See
            ``GraphParams.batch_workers``.
    """

    mode: str = _fld("float-rtk-ins", choices=MODES)
    kind: str = _fld("batch", choices=SOLVER_KINDS)
    lag_s: float = _fld(10.0, positive=True, unit="s")
    max_iterations: int = _fld(50, minimum=1)
    relinearize_skip: int = _fld(1, minimum=1)
    relinearize_threshold: float = _fld(0.01, positive=True)
    initializer: str = _fld("dgnss", choices=("dgnss", "standalone"))
    batch_forward: str = _fld("fixed-lag", choices=("fixed-lag", "ekf"))
    batch_workers: int = _fld(2, parse=lambda v, where: _parse_workers(v, where))


@dataclass(frozen=True)
class OutputConfig:
    """``[output]``: what to write in the output folder."""

    plots: bool = _fld(True)
    write_pos: bool = _fld(True)
    write_csv: bool = _fld(True)
    kml: bool = _fld(False)
    verbose: bool = _fld(False)


@dataclass(frozen=True)
class EvaluationConfig:
    """``[evaluation]``: matching of solution and reference epochs.

    Attributes:
        max_dt_s: largest time difference of a matched pair [s].
    """

    max_dt_s: float = _fld(0.05, positive=True, unit="s")


_SECTIONS: dict[str, type] = {
    "inputs": InputsConfig, "gnss": GnssConfig, "imu": ImuConfig, "imu_format": ImuFormat,
    "reference_format": ReferenceFormat, "constraints": ConstraintsConfig, "cycle_slip": CycleSlipConfig,
    "fde": FdeConfig, "clock": ClockConfig, "motion": MotionConfig, "ambiguity": AmbiguityConfig,
    "solver": SolverConfig, "output": OutputConfig, "evaluation": EvaluationConfig,
}


@dataclass(frozen=True)
class Config:
    """A whole campaign configuration.

    Attributes:
        path: the TOML file read (None when built from a dict).
        base_dir: folder against which relative paths were resolved.
        simulation: free table of the simulator's parameters (any keys).
    """

    inputs: InputsConfig = field(default_factory=InputsConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    imu_format: ImuFormat = field(default_factory=ImuFormat)
    reference_format: ReferenceFormat = field(default_factory=ReferenceFormat)
    constraints: ConstraintsConfig = field(default_factory=ConstraintsConfig)
    cycle_slip: CycleSlipConfig = field(default_factory=CycleSlipConfig)
    fde: FdeConfig = field(default_factory=FdeConfig)
    clock: ClockConfig = field(default_factory=ClockConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    ambiguity: AmbiguityConfig = field(default_factory=AmbiguityConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    simulation: dict = field(default_factory=dict)
    path: Path | None = field(default=None, compare=False)
    base_dir: Path | None = field(default=None, compare=False)

    def with_overrides(self, mode: str | None = None, kind: str | None = None, lag_s: float | None = None,
                       **section_updates) -> "Config":
        """A copy with command-line overrides, validated like the file.

        Args:
            mode, kind, lag_s: ``[solver]`` overrides (``--mode``, ``--solver``); None keeps the file's value.
            section_updates: ``section={key: value}`` for any other section.
        """
        upd = {k: v for k, v in (("mode", mode), ("kind", kind), ("lag_s", lag_s)) if v is not None}
        cfg = self
        if upd:
            section_updates = dict(section_updates)
            section_updates["solver"] = {**section_updates.get("solver", {}), **upd}
        for name, values in section_updates.items():
            if name not in _SECTIONS:
                raise ConfigError(_unknown_msg("section", name, _SECTIONS), path=self.path, section=name)
            current = _section_to_dict(getattr(cfg, name))
            current.update(values)
            sec = _build_section(_SECTIONS[name], current, name, self.path, self.base_dir or Path.cwd(),
                                 check_files=False)
            cfg = dataclasses.replace(cfg, **{name: sec})
        return cfg

    def check_inputs_for_mode(self, mode: str | None = None) -> None:
        """Raise :class:`ConfigError` when the inputs the mode needs are missing (base, IMU, nav)."""
        mode = mode or self.solver.mode
        if not self.inputs.nav:
            raise ConfigError("no navigation file: every mode needs broadcast ephemerides (nav = [...])",
                              path=self.path, section="inputs", key="nav")
        if mode in MODES_WITH_BASE and self.inputs.base_obs is None:
            raise ConfigError(f"mode {mode!r} needs base-station observations (base_obs)", path=self.path,
                              section="inputs", key="base_obs")
        if mode in MODES_WITH_IMU and self.inputs.imu is None:
            raise ConfigError(f"mode {mode!r} needs an IMU log (imu)", path=self.path, section="inputs", key="imu")


# --------------------------------------------------------------------------------------------------
# Reading and validation
class _Where:
    """Names the place of a value in error messages."""

    def __init__(self, path, section: str, key: str):
        self.path, self.section, self.key = path, section, key

    def fail(self, message: str, got=None):
        got_s = "" if got is None else f" (got {got!r})"
        raise ConfigError(message + got_s, path=self.path, section=self.section, key=self.key)


def _unknown_msg(kind: str, name: str, valid) -> str:
    hint = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.6)
    msg = f"unknown {kind}"
    if hint:
        msg += f"; did you mean {hint[0]}?"
    else:
        msg += f"; expected one of {', '.join(valid)}"
    return msg


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_range(v: float, meta, where: _Where):
    if isinstance(v, float) and not math.isfinite(v):
        where.fail("expected a finite number", v)
    if meta["positive"] and not v > 0:
        where.fail("expected a positive number", v)
    if meta["minimum"] is not None and v < meta["minimum"]:
        where.fail(f"expected a number >= {meta['minimum']}", v)


def _convert(value, tp, meta, where: _Where, base_dir: Path, check_files: bool):
    """Validate and convert one TOML value to the field's type."""
    if isinstance(value, Path):
        value = str(value)
    elif isinstance(value, tuple):
        value = [str(v) if isinstance(v, Path) else v for v in value]
    if meta["parse"] is not None:
        return meta["parse"](value, where)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        tp = inner[0]
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
    unit = f" [{meta['unit']}]" if meta["unit"] else ""
    if tp is bool:
        if not isinstance(value, bool):
            where.fail("expected true or false", value)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            where.fail("expected an integer", value)
        _check_range(value, meta, where)
        return value
    if tp is float:
        if not _is_number(value):
            where.fail(f"expected a number{unit}", value)
        v = float(value)
        _check_range(v, meta, where)
        return v
    if tp is str:
        if not isinstance(value, str):
            where.fail("expected a string", value)
        if meta["choices"] and value not in meta["choices"]:
            hint = difflib.get_close_matches(value, meta["choices"], n=1)
            where.fail(f"expected one of {', '.join(repr(c) for c in meta['choices'])}"
                       + (f"; did you mean {hint[0]!r}?" if hint else ""), value)
        return value
    if tp is Path:
        if not isinstance(value, str) or not value:
            where.fail("expected a file path (string)", value)
        return _resolve_path(value, meta, where, base_dir, check_files)
    if origin is tuple:
        item_tp = args[0]
        n = meta["length"]
        if item_tp is float and _is_number(value) and n is not None and meta["broadcast"]:
            value = [value] * n
        if item_tp in (str, Path) and isinstance(value, str):
            value = [value]
        if not isinstance(value, list):
            what = {float: "numbers", str: "strings", Path: "file paths"}[item_tp]
            where.fail(f"expected a list of {what}{unit}" + (f" of length {n}" if n else ""), value)
        if n is not None and len(value) != n:
            where.fail(f"expected a list of {n} values{unit}, got {len(value)}", value)
        out = []
        for v in value:
            if item_tp is float:
                if not _is_number(v):
                    where.fail(f"expected a list of numbers{unit}", value)
                v = float(v)
                _check_range(v, meta, where)
            elif item_tp is str:
                if not isinstance(v, str):
                    where.fail("expected a list of strings", value)
                if meta["choices"] and v not in meta["choices"]:
                    where.fail(f"unknown item {v!r}; expected items among {', '.join(meta['choices'])}", value)
            elif item_tp is Path:
                if not isinstance(v, str) or not v:
                    where.fail("expected a list of file paths", value)
                v = _resolve_path(v, meta, where, base_dir, check_files)
            out.append(v)
        return tuple(out)
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            where.fail("expected a table", value)
        return dict(value)
    raise TypeError(f"unsupported config field type {tp!r}")  # a programming error, not user input


def _resolve_path(value: str, meta, where: _Where, base_dir: Path, check_files: bool) -> Path:
    try:
        p = Path(value).expanduser()
        if not p.is_absolute():
            p = base_dir / p
        p = p.resolve()
        if check_files and meta["must_exist"] and not p.exists():
            where.fail(f"input file not found: {p}")
    except (OSError, ValueError, RuntimeError) as err:
        # A NUL byte (ValueError), a name too long for the file system (OSError), "~nosuchuser" (RuntimeError).
        where.fail(f"unusable file path: {err}", value[:200])
    return p


@functools.cache
def _type_hints(cls) -> dict:
    # Resolving the string annotations is half the time of loading a config: once per section class.
    return typing.get_type_hints(cls)


def _build_section(cls, table: dict, name: str, path, base_dir: Path, check_files: bool):
    if not isinstance(table, dict):
        raise ConfigError(f"expected a table [{name}]", path=path, section=name)
    if cls is ImuFormat:
        # A preset sets every key; the file's keys override single ones, and a partial ``columns`` table
        # overrides single roles of the preset's columns.
        preset = table.get("preset", "fgo")
        if not isinstance(preset, str) or preset not in _IMU_FORMAT_PRESETS:   # a list or table is unhashable
            _Where(path, name, "preset").fail(
                f"expected one of {', '.join(repr(p) for p in _IMU_FORMAT_PRESETS)}", preset)
        merged = {**_IMU_FORMAT_PRESETS[preset], **table}
        if isinstance(table.get("columns"), dict):
            merged["columns"] = {**_IMU_FORMAT_PRESETS[preset]["columns"], **table["columns"]}
        table = merged
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = _type_hints(cls)
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            raise ConfigError(_unknown_msg("key", key, fields), path=path, section=name, key=key)
        f = fields[key]
        if value is None:  # only from with_overrides (TOML has no null): an unset optional key
            kwargs[key] = None
            continue
        kwargs[key] = _convert(value, hints[key], f.metadata, _Where(path, name, key), base_dir, check_files)
    out = cls(**kwargs)
    if cls is CycleSlipConfig:
        out.to_params(path)      # the detector's own range checks, reported with the file
    return out


def config_from_dict(d: dict, path=None, base_dir=None, check_files: bool = True,
                     require_rover: bool = True) -> Config:
    """Build and validate a :class:`Config` from a parsed TOML dictionary.

    Args:
        d: ``{section: {key: value}}`` as ``tomllib`` returns.
        path: the file it came from (for messages), or None.
        base_dir: folder for relative paths; default the folder of ``path``, else the working directory.
        check_files: raise when an input file does not exist.
        require_rover: ``[inputs] rover_obs`` must be given.

    Raises:
        ConfigError: naming file, section and key.
    """
    path = None if path is None else Path(path)
    if base_dir is None:
        base_dir = path.parent if path is not None else Path.cwd()
    base_dir = Path(base_dir).resolve()
    if not isinstance(d, dict):
        raise ConfigError("expected a table of sections", path=path)
    sections = {}
    simulation: dict = {}
    for name, table in d.items():
        if name == "simulation":
            simulation = _parse_free_table(table, _Where(path, name, None))
            continue
        if name not in _SECTIONS:
            if not isinstance(table, dict):
                raise ConfigError(f"top-level key outside any section; expected sections "
                                  f"[{'], ['.join(_SECTIONS)}]", path=path, key=name)
            raise ConfigError(_unknown_msg("section", name, list(_SECTIONS) + ["simulation"]), path=path,
                              section=name)
        sections[name] = _build_section(_SECTIONS[name], table, name, path, base_dir, check_files)
    cfg = Config(**sections, simulation=simulation, path=path, base_dir=base_dir)
    if require_rover and cfg.inputs.rover_obs is None:
        raise ConfigError("required key missing: the rover observation file", path=path, section="inputs",
                          key="rover_obs")
    return cfg


def load_config(path, check_files: bool = True) -> Config:
    """Read and validate a campaign TOML file (relative paths are relative to its folder).

    Raises:
        ConfigError: unreadable file, TOML syntax error, or an invalid section/key/value.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"cannot read configuration file: {err.strerror or err}", path=path) from None
    try:
        d = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError("not a UTF-8 text file", path=path) from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"TOML syntax error: {err}", path=path) from None
    except ValueError as err:      # tomllib: an integer of more than 4300 digits
        raise ConfigError(f"TOML value not readable: {err}", path=path) from None
    except RecursionError:         # tomllib parses nested arrays and tables recursively
        raise ConfigError("TOML syntax error: arrays or tables nested too deeply", path=path) from None
    return config_from_dict(d, path=path, check_files=check_files)


# --------------------------------------------------------------------------------------------------
# Writing
def _section_to_dict(sec) -> dict:
    return {f.name: getattr(sec, f.name) for f in dataclasses.fields(sec)}


def _toml_key(k) -> str:
    k = str(k)
    if k and all(c.isalnum() or c in "_-" for c in k):
        return k
    return _toml_str(k)


def _toml_str(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    # Other control characters are not allowed in a TOML basic string: escape them.
    out = "".join(f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c for c in out)
    return f'"{out}"'


def _toml_value(v, relative_to: Path | None) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, Path):
        if relative_to is not None:
            try:
                return _toml_str(v.relative_to(relative_to).as_posix())
            except ValueError:
                pass
        return _toml_str(v.as_posix())
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (datetime.datetime, datetime.date, datetime.time)):   # TOML dates (free [simulation] table)
        return v.isoformat()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x, relative_to) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x, relative_to)}" for k, x in v.items()
                               if x is not None) + "}"
    if hasattr(v, "tolist"):  # numpy scalars and arrays
        return _toml_value(v.tolist(), relative_to)
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def config_to_toml(cfg: Config, relative_to=None, only_changed: bool = False) -> str:
    """Write a configuration as TOML that :func:`load_config` reads back to an equal :class:`Config`.

    Args:
        cfg: the configuration.
        relative_to: write input paths inside this folder relative to it (for a relocatable campaign
            folder, e.g. the simulator's output); other paths stay absolute.
        only_changed: write only values that differ from the defaults (``[inputs]`` always in full).
    """
    rel = None if relative_to is None else Path(relative_to).resolve()
    lines = ["# fgo_nav campaign configuration (written by fgo_nav.config.config_to_toml)"]
    for name, cls in _SECTIONS.items():
        sec = getattr(cfg, name)
        default = _section_to_dict(cls())
        values = _section_to_dict(sec)
        if name == "imu_format":
            default = _section_to_dict(ImuFormat.from_preset(sec.preset))
        body = []
        for key, v in values.items():
            if v is None:
                continue
            if only_changed and name != "inputs" and v == default[key] and not (
                    name == "imu_format" and key == "preset"):
                continue
            body.append(f"{key} = {_toml_value(v, rel)}")
        if body:
            lines.append("")
            lines.append(f"[{name}]")
            lines.extend(body)
    if cfg.simulation:
        lines.append("")
        lines.append("[simulation]")
        for k, v in cfg.simulation.items():
            if v is not None:
                lines.append(f"{_toml_key(k)} = {_toml_value(v, rel)}")
    return "\n".join(lines) + "\n"


def default_config_dict() -> dict:
    """The defaults as ``{section: {key: value}}`` (None for unset optional keys), for documentation."""
    cfg = Config()
    return {name: _section_to_dict(getattr(cfg, name)) for name in _SECTIONS}
