"""IMU log reader: delimited text (gzip allowed) to :class:`fgo_nav.records.ImuData` in SI units, FRD body
frame and GPS time, as described by :class:`fgo_nav.config.ImuFormat`.

Also reads RTKLIB time-tag files (``*.tag``), which give the GPST start of a log whose own time stamps are
a free-running millisecond counter (RTKLIB ``str2str``/rtklibexplorer logs).
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..config import IMU_COLUMNS, ImuFormat
from ..errors import ConfigError, InputFileError
from ..gnss.timesys import SECONDS_PER_WEEK, nearest_week_tow
from ..records import ImuData
from .files import read_file_bytes

log = logging.getLogger(__name__)

G0_MPS2 = 9.80665                 # standard gravity, the unit "g" of accelerometer logs
UNIX_MINUS_GPS_EPOCH_S = 315_964_800.0  # seconds from 1970-01-01 to 1980-01-06 (no leap seconds: GPST scale)
_TAG_HEADER_LEN = 60


def read_text(path) -> str:
    """The text of a file, gunzipped when it starts with the gzip magic bytes.

    Raises:
        InputFileError: missing/unreadable file, corrupt gzip, or not UTF-8/Latin-1 text.
    """
    raw = read_file_bytes(path)
    try:
        return raw.decode("utf-8-sig")  # drops a byte-order mark that spreadsheet exports put first
    except UnicodeDecodeError:
        return raw.decode("latin-1")


class RtklibTimeTag(NamedTuple):
    """Content of an RTKLIB time-tag file.

    Attributes:
        start_gps_s: GPST of the start of the log [s].
        tick_f_ms: the host's millisecond tick at the start.
        ticks_ms: per record, ms since the start.
        file_pos: per record, byte position in the logged file.
        header: the text header (``TIMETAG RTKLIB demo5`` ...).
    """

    start_gps_s: float
    tick_f_ms: int
    ticks_ms: np.ndarray
    file_pos: np.ndarray
    header: str

    @property
    def end_gps_s(self) -> float:
        """GPST of the last time tag [s]."""
        return self.start_gps_s + (float(self.ticks_ms[-1]) / 1000.0 if len(self.ticks_ms) else 0.0)


def read_rtklib_timetag(path) -> RtklibTimeTag:
    """Read an RTKLIB ``.tag`` file.

    Layout: a 60-byte text header starting ``TIMETAG RTKLIB``, uint32 tick_f [ms], uint32 time (GPST
    seconds since 1970-01-01, Unix-style), float64 fraction [s], then 8-byte records (uint32 tick [ms since
    start], uint32 file position), little-endian.

    Raises:
        InputFileError: not a time-tag file, or truncated.
    """
    path = Path(path)
    raw = read_file_bytes(path, "time-tag file")
    if not raw.startswith(b"TIMETAG RTKLIB"):
        raise InputFileError(path, f"not an RTKLIB time-tag file: expected a header starting 'TIMETAG RTKLIB', "
                                   f"found {raw[:20]!r}")
    if len(raw) < _TAG_HEADER_LEN + 16:
        raise InputFileError(path, f"truncated time-tag file ({len(raw)} bytes, the header alone is 76)")
    header = raw[:_TAG_HEADER_LEN].split(b"\x00", 1)[0].decode("ascii", "replace").strip()
    tick_f, time_s = struct.unpack_from("<II", raw, _TAG_HEADER_LEN)
    (frac_s,) = struct.unpack_from("<d", raw, _TAG_HEADER_LEN + 8)
    body = raw[_TAG_HEADER_LEN + 16:]
    n = len(body) // 8
    rec = np.frombuffer(body[: n * 8], dtype="<u4").reshape(n, 2)
    # The integer and fractional seconds are added in the GPS frame to keep float64 sub-microsecond.
    start_gps_s = (float(time_s) - UNIX_MINUS_GPS_EPOCH_S) + float(frac_s)
    return RtklibTimeTag(start_gps_s, int(tick_f), rec[:, 0].astype(np.int64), rec[:, 1].astype(np.int64), header)


def _split(line: str, delimiter: str) -> list[str]:
    if delimiter in (" ", "whitespace", ""):
        return line.split()
    return [f.strip() for f in line.split(delimiter)]


def _find_tag_file(path: Path) -> Path | None:
    candidates = [Path(str(path) + ".tag")]
    if path.suffix == ".gz":
        candidates.append(path.with_suffix(".tag"))  # imu.csv.gz -> imu.csv.tag
    for c in candidates:
        if c.exists():
            return c
    return None


def _parse_numeric_rows(path: Path, rows: list[str], line_nos: list[int], delimiter: str) -> np.ndarray:
    """Rows of numbers to an (n, m) float array; errors name the first bad line."""
    fields = [_split(r, delimiter) for r in rows]
    counts = np.fromiter((len(f) for f in fields), int, len(fields))
    n_cols = counts[0]
    bad = np.flatnonzero(counts != n_cols)
    if bad.size:
        i = int(bad[0])
        raise InputFileError(path, f"expected {n_cols} columns (as on line {line_nos[0]}), found {counts[i]}: "
                                   f"{rows[i][:80]!r}", line_nos[i])
    flat = [x for f in fields for x in f]
    try:
        data = np.array(flat, dtype=float)
    except ValueError:
        for i, f in enumerate(fields):
            for x in f:
                try:
                    float(x)
                except ValueError:
                    raise InputFileError(path, f"expected numbers, found {x!r} in {rows[i][:80]!r}",
                                         line_nos[i]) from None
        raise  # pragma: no cover - numpy and float() disagree
    return data.reshape(len(rows), n_cols)


def read_imu(path, fmt: ImuFormat | None = None, t_ref_gps_s: float | None = None,
             time_offset_s: float = 0.0) -> ImuData:
    """Read an IMU log.

    Args:
        path: delimited text file, gzip allowed (detected by its magic bytes).
        fmt: the file's layout, units and time base (default: the simulator's CSV).
        t_ref_gps_s: a GPS time near the data (e.g. the first observation epoch) [s]; needed for
            ``time_base = "gps_tow_s"``, which takes the GPS week from it.
        time_offset_s: added to every time stamp (``[imu] time_offset_s``, a logging delay) [s].

    Returns:
        ImuData with strictly increasing ``t_gps_s`` [s], specific force [m/s^2] and angular rate [rad/s]
        in the FRD body frame.

    Raises:
        InputFileError: empty file, missing columns, a non-numeric field, a row with a different number of
            columns, or time not strictly increasing (each naming the line).
        ConfigError: a format that cannot apply to this file (column names without a header, no start time).
    """
    fmt = fmt or ImuFormat()
    path = Path(path)
    text = read_text(path)
    rows: list[str] = []
    line_nos: list[int] = []
    for i, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            rows.append(s)
            line_nos.append(i)
    if not rows:
        raise InputFileError(path, "empty IMU file: no data lines")
    header_names: list[str] | None = None
    if fmt.header:
        header_names = _split(rows[0], fmt.delimiter)
        header_line = line_nos[0]
        rows, line_nos = rows[1:], line_nos[1:]
    n_skip_end = fmt.skip_last_rows
    rows = rows[fmt.skip_first_rows: len(rows) - n_skip_end if n_skip_end else None]
    line_nos = line_nos[fmt.skip_first_rows: len(line_nos) - n_skip_end if n_skip_end else None]
    if len(rows) < 2:
        raise InputFileError(path, f"too few IMU samples: {len(rows)} data line(s) after the header and the "
                                   f"skipped rows (skip_first_rows={fmt.skip_first_rows}, "
                                   f"skip_last_rows={fmt.skip_last_rows})")
    data = _parse_numeric_rows(path, rows, line_nos, fmt.delimiter)

    missing_roles = [r for r in IMU_COLUMNS if r not in fmt.columns]
    if missing_roles:
        raise ConfigError(f"no column given for {', '.join(missing_roles)}", section="imu_format", key="columns")
    idx: dict[str, int] = {}
    for role in IMU_COLUMNS:
        spec = fmt.columns[role]
        if isinstance(spec, str):
            if header_names is None:
                raise ConfigError(f"column {role} = {spec!r} is a name but the file has no header "
                                  f"(header = false); give a 0-based index", section="imu_format", key="columns")
            if spec not in header_names:
                raise InputFileError(path, f"column {spec!r} (for {role}) not in the header; found "
                                           f"{', '.join(header_names)}", header_line)
            idx[role] = header_names.index(spec)
        else:
            idx[role] = int(spec)
        if idx[role] >= data.shape[1]:
            raise InputFileError(path, f"column {idx[role]} (for {role}) does not exist: the rows have "
                                       f"{data.shape[1]} columns", line_nos[0])

    t_raw = data[:, idx["time"]]
    if not np.isfinite(t_raw).all():
        i = int(np.flatnonzero(~np.isfinite(t_raw))[0])
        raise InputFileError(path, f"non-finite time stamp {t_raw[i]!r}", line_nos[i])
    accel = data[:, [idx["ax"], idx["ay"], idx["az"]]]
    gyro = data[:, [idx["gx"], idx["gy"], idx["gz"]]]
    if fmt.accel_unit == "g":
        accel = accel * G0_MPS2
    if fmt.gyro_unit == "degps":
        gyro = np.deg2rad(gyro)
    if fmt.frame == "flu":
        flip = np.array([1.0, -1.0, -1.0])
        accel = accel * flip
        gyro = gyro * flip

    # Time order is checked on the raw stamps, so the message points at the file's own values.
    dt = np.diff(t_raw)
    bad = np.flatnonzero(~(dt > 0))
    if fmt.time_base == "gps_tow_s":
        bad = bad[~(dt[bad] < -SECONDS_PER_WEEK / 2)]  # a week rollover is not a step back
    if bad.size:
        i = int(bad[0]) + 1
        raise InputFileError(path, f"time not strictly increasing: {t_raw[i]!r} after {t_raw[i - 1]!r}",
                             line_nos[i])
    t_gps_s = _to_gps_time(path, t_raw, fmt, t_ref_gps_s) + time_offset_s
    # An absurd stamp (e.g. -1e300 as the origin of a counter) can make the converted times collapse.
    if not (np.all(np.diff(t_gps_s) > 0) and np.isfinite(t_gps_s).all()):
        i = int(np.argmax(np.abs(t_raw - np.median(t_raw))))      # the most outlying stamp is the culprit
        raise InputFileError(path, f"time stamps not increasing after conversion to GPS time: absurd time "
                                   f"stamp {t_raw[i]!r}?", line_nos[i])
    if not np.all(np.isfinite(accel)) or not np.all(np.isfinite(gyro)):
        i = int(np.flatnonzero(~(np.isfinite(accel).all(1) & np.isfinite(gyro).all(1)))[0])
        raise InputFileError(path, "non-finite accelerometer or gyroscope value", line_nos[i])
    log.debug("read %d IMU samples from %s (%.1f s)", len(t_gps_s), path, t_gps_s[-1] - t_gps_s[0])
    return ImuData(t_gps_s=t_gps_s, accel_mps2=np.ascontiguousarray(accel), gyro_radps=np.ascontiguousarray(gyro),
                   path=str(path))


def _to_gps_time(path: Path, t_raw: np.ndarray, fmt: ImuFormat, t_ref_gps_s: float | None) -> np.ndarray:
    base = fmt.time_base
    if base == "gps_s":
        return t_raw.astype(float)
    if base == "unix_gps_s":
        return t_raw - UNIX_MINUS_GPS_EPOCH_S
    if base == "gps_tow_s":
        if t_ref_gps_s is None:
            raise ConfigError("time_base 'gps_tow_s' needs the GPS week: none was given (read the observations "
                              "first, or use time_base 'gps_s')", section="imu_format", key="time_base")
        rel = t_raw - t_raw[0]
        rel = rel + SECONDS_PER_WEEK * np.cumsum(np.concatenate([[0.0], np.diff(t_raw) < -SECONDS_PER_WEEK / 2]))
        return nearest_week_tow(float(t_raw[0]), t_ref_gps_s) + rel
    if base == "ms_since_start":
        sec = (t_raw - t_raw[0]) / 1000.0
        tag = None
        tag_path = fmt.tag_file
        if fmt.start_gps_s is not None:
            start = float(fmt.start_gps_s)
        else:
            tag_path = tag_path or _find_tag_file(path)
            if tag_path is None:
                raise ConfigError(f"time_base 'ms_since_start' needs a start time: give start_gps_s or a tag_file "
                                  f"(no {path.name}.tag found next to {path})", section="imu_format",
                                  key="start_gps_s")
            tag = read_rtklib_timetag(tag_path)
            start = tag.start_gps_s
        if tag is None and fmt.stretch_to_tag and fmt.tag_file is not None:
            tag = read_rtklib_timetag(fmt.tag_file)
        if fmt.stretch_to_tag and tag is not None and len(tag.ticks_ms) and sec[-1] > 0:
            scale = (tag.end_gps_s - tag.start_gps_s) / sec[-1]
            if abs(scale - 1.0) < 0.01:
                sec = sec * scale
            else:
                log.warning("%s: IMU counter span %.3f s and time-tag span %.3f s differ by more than 1%%; "
                            "not stretching", path, sec[-1], tag.end_gps_s - tag.start_gps_s)
        return start + sec
    raise ConfigError(f"unknown time base {base!r}", section="imu_format", key="time_base")  # pragma: no cover


def load_imu(cfg, t_ref_gps_s: float | None = None) -> ImuData | None:
    """The campaign's IMU log (``[inputs] imu`` read with ``[imu_format]`` and ``[imu] time_offset_s``), or
    None when the configuration has no IMU.

    Args:
        cfg: a :class:`fgo_nav.config.Config`.
        t_ref_gps_s: a GPS time near the data (first observation epoch) [s], for time-of-week stamps.
    """
    if cfg.inputs.imu is None:
        return None
    return read_imu(cfg.inputs.imu, cfg.imu_format, t_ref_gps_s=t_ref_gps_s, time_offset_s=cfg.imu.time_offset_s)
