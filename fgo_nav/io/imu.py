"""IMU log reader: delimited text (gzip allowed) to :class:`fgo_nav.records.ImuData` in SI units, FRD body
frame and GPS time, as described by :class:`fgo_nav.config.ImuFormat`.

Also reads RTKLIB time-tag files (``*.tag``), which give the GPST start of a log whose own time stamps are
a free-running millisecond counter (RTKLIB ``str2str``/rtklibexplorer logs).
"""

from __future__ import annotations

import itertools
import logging
import struct
import warnings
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


# Text is parsed in pieces of about this many characters: the Python strings of one piece (lines, fields)
# cost ~10 times the text, so parsing a 2.9 M-sample log at once peaked at 3.1 GB (benchmarks/bench_long.py)
_CHUNK_CHARS = 1 << 23


def _text_pieces(text: str, chunk_chars: int):
    """``(first line number, lines)`` of consecutive pieces of ``text``, each cut right after a ``\\n``, so the
    pieces' ``splitlines()`` are, in order, exactly ``text.splitlines()`` (line numbers 1-based)."""
    n = len(text)
    pos = 0
    line0 = 1
    while pos < n:
        end = n if pos + chunk_chars >= n else text.find("\n", pos + chunk_chars - 1) + 1
        if end <= pos:   # no line feed after the cut: the rest is one piece
            end = n
        lines = text[pos:end].splitlines()
        yield line0, lines
        line0 += len(lines)
        pos = end


def _column_error(path: Path, fields: list[list[str]], rows: list[str], line_nos: list[int], n_cols: int,
                  first_line: int) -> InputFileError | None:
    """The error for the first row whose field count differs from ``n_cols`` (that of line ``first_line``)."""
    counts = np.fromiter((len(f) for f in fields), int, len(fields))
    bad = np.flatnonzero(counts != n_cols)
    if not bad.size:
        return None
    i = int(bad[0])
    return InputFileError(path, f"expected {n_cols} columns (as on line {first_line}), found {counts[i]}: "
                                f"{rows[i][:80]!r}", line_nos[i])


def _numbers(path: Path, fields: list[list[str]], rows: list[str], line_nos: list[int], n_cols: int) -> np.ndarray:
    """Fields of equal count to an (n, n_cols) float array; the error names the first non-numeric field."""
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


def _loadtxt_rows(rows: list[str], delimiter: str) -> np.ndarray | None:
    """Rows to an (n, m) float array in one C-level parse (~10x faster than per-line lists), or None when a row
    has another number of fields or a field is not a number in np.loadtxt's syntax, which is stricter than
    Python's ``float`` (no ``1_0``); the caller then takes the per-field path, which finds and names the error.
    Where both accept a field they give the same correctly rounded value."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            a = np.loadtxt(rows, delimiter=None if delimiter in (" ", "whitespace", "") else delimiter,
                           comments=None, ndmin=2, dtype=float)
    except ValueError:
        return None
    return a if a.shape[0] == len(rows) else None


def _parse_numeric_rows(path: Path, rows: list[str], line_nos: list[int], delimiter: str) -> np.ndarray:
    """Rows of numbers to an (n, m) float array; errors name the first bad line."""
    fields = [_split(r, delimiter) for r in rows]
    n_cols = len(fields[0])
    err = _column_error(path, fields, rows, line_nos, n_cols, line_nos[0])
    if err is not None:
        raise err
    return _numbers(path, fields, rows, line_nos, n_cols)


def read_imu(path, fmt: ImuFormat | None = None, t_ref_gps_s: float | None = None,
             time_offset_s: float = 0.0) -> ImuData:
    """Read an IMU log.

    The text is parsed in pieces (about 8 M characters each) into float arrays, so the memory peak is about
    twice the file's size, not the ten times that the Python strings of the whole file would take. The
    errors are those of a parse of the whole file: an empty file or too few samples first, then the first
    row with a different number of columns, then the first non-numeric field.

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
    header_names: list[str] | None = None
    header_line = 0
    any_line = False
    to_skip = fmt.skip_first_rows
    keep_last = fmt.skip_last_rows
    carry_rows: list[str] = []     # the newest rows, held back while they may be among the skip_last_rows
    carry_nos: list[int] = []
    n_rows = 0                     # data rows after the header and the skipped rows
    n_cols = first_line = 0
    blocks: list[np.ndarray] = []
    block_nos: list[np.ndarray] = []
    err: InputFileError | None = None
    err_is_columns = False
    for line0, lines in _text_pieces(text, _CHUNK_CHARS):
        rows = list(map(str.strip, lines))
        if all(rows) and not any(map(str.startswith, rows, itertools.repeat("#"))):
            line_nos = list(range(line0, line0 + len(rows)))     # the usual piece: no blank or comment line
        else:
            kept = [(i, s) for i, s in enumerate(rows, line0) if s and not s.startswith("#")]
            line_nos = [i for i, _ in kept]
            rows = [s for _, s in kept]
        del lines
        if rows:
            any_line = True
        if rows and fmt.header and header_names is None:
            header_names = _split(rows[0], fmt.delimiter)
            header_line = line_nos[0]
            rows, line_nos = rows[1:], line_nos[1:]
        if to_skip and rows:
            k = min(to_skip, len(rows))
            rows, line_nos = rows[k:], line_nos[k:]
            to_skip -= k
        if keep_last:
            rows, line_nos = carry_rows + rows, carry_nos + line_nos
            cut = max(len(rows) - keep_last, 0)
            rows, carry_rows = rows[:cut], rows[cut:]
            line_nos, carry_nos = line_nos[:cut], line_nos[cut:]
        if not rows:
            continue
        n_rows += len(rows)
        if err_is_columns:
            continue                 # only counting now: the column error is the one to report
        fast = _loadtxt_rows(rows, fmt.delimiter)
        if fast is not None and (not first_line or fast.shape[1] == n_cols):
            # the usual piece: equal columns, all numbers; the same outcome as the per-field path below
            if not first_line:
                n_cols, first_line = fast.shape[1], line_nos[0]
            if err is None:
                blocks.append(fast)
                block_nos.append(np.asarray(line_nos, np.int64))
            continue
        fields = [_split(r, fmt.delimiter) for r in rows]
        if not first_line:
            n_cols, first_line = len(fields[0]), line_nos[0]
        col_err = _column_error(path, fields, rows, line_nos, n_cols, first_line)
        if col_err is not None:
            err, err_is_columns = col_err, True
            blocks, block_nos = [], []
            continue
        if err is not None:
            continue                 # a non-numeric field earlier: later pieces are checked for columns only
        try:
            blocks.append(_numbers(path, fields, rows, line_nos, n_cols))
            block_nos.append(np.asarray(line_nos, np.int64))
        except InputFileError as e:
            err = e
            blocks, block_nos = [], []
    del text
    if not any_line:
        raise InputFileError(path, "empty IMU file: no data lines")
    if n_rows < 2:
        raise InputFileError(path, f"too few IMU samples: {n_rows} data line(s) after the header and the "
                                   f"skipped rows (skip_first_rows={fmt.skip_first_rows}, "
                                   f"skip_last_rows={fmt.skip_last_rows})")
    if err is not None:
        raise err
    data = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
    del blocks
    line_nos = block_nos[0] if len(block_nos) == 1 else np.concatenate(block_nos)
    del block_nos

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
                                       f"{data.shape[1]} columns", int(line_nos[0]))

    t_raw = data[:, idx["time"]]
    if not np.isfinite(t_raw).all():
        i = int(np.flatnonzero(~np.isfinite(t_raw))[0])
        raise InputFileError(path, f"non-finite time stamp {t_raw[i]!r}", int(line_nos[i]))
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
                             int(line_nos[i]))
    t_gps_s = _to_gps_time(path, t_raw, fmt, t_ref_gps_s) + time_offset_s
    # An absurd stamp (e.g. -1e300 as the origin of a counter) can make the converted times collapse.
    if not (np.all(np.diff(t_gps_s) > 0) and np.isfinite(t_gps_s).all()):
        i = int(np.argmax(np.abs(t_raw - np.median(t_raw))))      # the most outlying stamp is the culprit
        raise InputFileError(path, f"time stamps not increasing after conversion to GPS time: absurd time "
                                   f"stamp {t_raw[i]!r}?", int(line_nos[i]))
    if not np.all(np.isfinite(accel)) or not np.all(np.isfinite(gyro)):
        i = int(np.flatnonzero(~(np.isfinite(accel).all(1) & np.isfinite(gyro).all(1)))[0])
        raise InputFileError(path, "non-finite accelerometer or gyroscope value", int(line_nos[i]))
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
