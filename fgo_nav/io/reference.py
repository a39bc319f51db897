"""Reference trajectory reader: RTKLIB ``.pos`` files and CSV files to :class:`fgo_nav.records.Trajectory`.

Recognised without configuration (``[reference_format] preset = "auto"``):

* RTKLIB ``.pos``: ``%`` header lines, the column line ``%  GPST  latitude(deg) ...`` (or ``x-ecef(m)``,
  ``UTC`` time), time as ``2020/07/12 01:36:24.000`` or GPS week and time of week, Q, ns, standard
  deviations, and optionally velocities (``vn(m/s) ve(m/s) vu(m/s)``, rtklibexplorer's extension).
* CSV with a header of standard names (case-insensitive): time ``t_gps_s`` (continuous GPS seconds), or
  ``gps_week`` + ``tow_s``, or ``tow_s`` alone (the week is then taken from ``t_ref_gps_s``, e.g. the first
  observation epoch); position ECEF ``x_ecef_m, y_ecef_m, z_ecef_m`` (preferred) or geodetic ``lat_deg,
  lon_deg, height_m``; optional ``vel_e_mps``.., ``roll_deg, pitch_deg, yaw_deg``, ``quality``,
  ``std_e_m``... This also reads fgo_nav's own ``solution.csv``.
* the UC Riverside ground truth (preset ``ucr``): header ``Index,GPS time,X,Y,Z,Lat,Lon,Alt (HAE)``,
  ``GPS time`` = seconds of the GPS week.
* the UrbanNav ground truth (preset ``urbannav``): no header, rows ``tow, tow, lat, lon, h``.

A time-of-week column whose values exceed one week is taken as continuous GPS seconds.
"""

from __future__ import annotations

import itertools
import logging
import re
from pathlib import Path

import numpy as np

from ..config import ReferenceFormat
from ..errors import ConfigError, InputFileError
from ..gnss.geodesy import ecef_to_enu_rotation, ecef_to_geodetic, geodetic_to_ecef
from ..gnss.timesys import SECONDS_PER_WEEK, datetime_to_gps_s, leap_seconds, nearest_week_tow
from ..records import Trajectory
from .imu import read_text

log = logging.getLogger(__name__)

# Accepted header names per role (lower case); the first match in the file wins.
STANDARD_NAMES: dict[str, tuple[str, ...]] = {
    "time": ("t_gps_s", "gps_s", "time_gps_s", "gpst_s"),
    "week": ("gps_week", "week"),
    "tow": ("tow_s", "tow", "gps_tow_s", "time_of_week_s", "gps time"),
    "x": ("x_ecef_m", "x_m", "ecef_x_m", "ecef_x", "x"),
    "y": ("y_ecef_m", "y_m", "ecef_y_m", "ecef_y", "y"),
    "z": ("z_ecef_m", "z_m", "ecef_z_m", "ecef_z", "z"),
    "lat": ("lat_deg", "latitude_deg", "latitude", "lat"),
    "lon": ("lon_deg", "longitude_deg", "longitude", "lon"),
    "height": ("height_m", "h_m", "alt_m", "alt (hae)", "height", "alt", "h"),
    "vel_e": ("vel_e_mps", "ve_mps", "ve"),
    "vel_n": ("vel_n_mps", "vn_mps", "vn"),
    "vel_u": ("vel_u_mps", "vu_mps", "vu"),
    "roll": ("roll_deg",),
    "pitch": ("pitch_deg",),
    "yaw": ("yaw_deg", "heading_deg"),
    "quality": ("quality", "q"),
    "std_e": ("std_e_m", "sde_m", "sde"),
    "std_n": ("std_n_m", "sdn_m", "sdn"),
    "std_u": ("std_u_m", "sdu_m", "sdu"),
}

PRESET_COLUMNS: dict[str, dict[str, str | int]] = {
    "ucr": {"tow": "GPS time", "x": "X", "y": "Y", "z": "Z"},
    "urbannav": {"tow": 0, "lat": 2, "lon": 3, "height": 4},
}

_POS_DATE = re.compile(r"^\d{4}/\d{1,2}/\d{1,2}$")


def read_reference(path, fmt: ReferenceFormat | None = None, t_ref_gps_s: float | None = None) -> Trajectory:
    """Read a reference trajectory (RTKLIB ``.pos`` or CSV; gzip allowed).

    Args:
        path: the file.
        fmt: layout (``[reference_format]``); default: auto-detection.
        t_ref_gps_s: a GPS time near the data [s], to resolve times of week without a week.

    Returns:
        Trajectory sorted by time (duplicate epochs dropped, keeping the first).

    Raises:
        InputFileError: unreadable or malformed file, naming the line.
        ConfigError: the file has times of week only and no ``t_ref_gps_s`` was given, or a column
            mapping that does not fit the file.
    """
    fmt = fmt or ReferenceFormat()
    path = Path(path)
    text = read_text(path)
    lines = text.splitlines()
    preset = fmt.preset
    if preset == "auto":
        preset = _detect(path, lines)
    if preset == "pos":
        traj = _read_pos(path, lines)
    else:
        traj = _read_csv(path, lines, fmt, preset, t_ref_gps_s)
    return _sorted_unique(traj)


def load_reference(cfg, t_ref_gps_s: float | None = None) -> Trajectory | None:
    """The campaign's reference trajectory (``[inputs] reference`` read with ``[reference_format]``), or None.

    Args:
        cfg: a :class:`fgo_nav.config.Config`.
        t_ref_gps_s: a GPS time near the data (first observation epoch) [s], for time-of-week columns.
    """
    if cfg.inputs.reference is None:
        return None
    return read_reference(cfg.inputs.reference, cfg.reference_format, t_ref_gps_s=t_ref_gps_s)


def _detect(path: Path, lines: list[str]) -> str:
    first_data = None
    for ln in lines:
        s = ln.strip()
        if not s:
            continue
        if s.startswith("%"):
            if "GPST" in s or "UTC" in s:
                return "pos"
            continue
        if s.startswith("#"):
            continue
        first_data = s
        break
    if first_data is None:
        raise InputFileError(path, "empty reference file: no data lines")
    tokens = first_data.split()
    if tokens and _POS_DATE.match(tokens[0]):
        return "pos"
    low = first_data.lower()
    if "gps time" in low and "index" in low:
        return "ucr"
    fields = [f.strip() for f in first_data.split(",")] if "," in first_data else tokens
    if len(fields) == 5 and all(_is_float(f) for f in fields) and float(fields[0]) == float(fields[1]):
        return "urbannav"
    return "csv"


def _require_finite(path: Path, values, line_nos: list[int], what: str, nan_ok: bool = False) -> None:
    """Raise naming the first row whose ``values`` (n or n x k) are not all finite ("nan", "inf", overflow).

    ``nan_ok``: NaN means "no value" (optional columns such as velocity in fgo_nav's own solution files).
    """
    v = np.asarray(values, float)
    fin = np.isfinite(v) | np.isnan(v) if nan_ok else np.isfinite(v)
    ok = fin if v.ndim == 1 else fin.all(axis=1)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        raise InputFileError(path, f"non-finite {what}: {v[i].tolist()}", line_nos[i])


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


# --------------------------------------------------------------------------------------------------
# RTKLIB .pos
def _read_pos(path: Path, lines: list[str]) -> Trajectory:
    col_line = None
    data_rows: list[list[str]] = []
    line_nos: list[int] = []
    for i, ln in enumerate(lines, 1):
        s = ln.strip()
        if not s:
            continue
        if s.startswith("%"):
            body = s[1:].strip()
            if body.startswith(("GPST", "UTC", "JST")) and col_line is None:
                col_line = (i, body.split())      # the first one: a stray later line must not relabel all rows
            continue
        data_rows.append(s.split())
        line_nos.append(i)
    if not data_rows:
        raise InputFileError(path, "no solution lines in the .pos file")
    time_sys = col_line[1][0] if col_line else "GPST"
    if time_sys == "JST":
        raise InputFileError(path, "JST time in a .pos file is not supported; write GPST or UTC", col_line[0])
    names = [n.lower() for n in col_line[1][1:]] if col_line else []
    ecef = any(n.startswith("x-ecef") for n in names)
    if any("(d'\")" in n or "(dms)" in n for n in names):
        raise InputFileError(path, "latitude/longitude in degrees-minutes-seconds are not supported; "
                                   "write degrees (RTKLIB option: no -g)", col_line[0])
    if any(n.startswith(("e-baseline", "n-baseline")) for n in names):
        raise InputFileError(path, "baseline (e/n/u-baseline) .pos files are not positions; write "
                                   "latitude/longitude/height or x/y/z-ecef", col_line[0])

    n = len(data_rows)
    t = np.empty(n)
    date_cache: dict[str, float] = {}
    width = len(data_rows[0])
    for k, (row, ln) in enumerate(zip(data_rows, line_nos)):
        if len(row) < 7:
            raise InputFileError(path, f"expected time, 3 coordinates, Q, ns, ... (at least 7 fields), found "
                                       f"{len(row)}", ln)
        if len(row) != width:
            raise InputFileError(path, f"expected {width} fields (as on line {line_nos[0]}), found {len(row)}", ln)
        try:
            if "/" in row[0]:
                day = date_cache.get(row[0])
                if day is None:
                    y, mo, d = (int(v) for v in row[0].split("/"))
                    day = datetime_to_gps_s(y, mo, d)
                    date_cache[row[0]] = day
                hh, mm, ss = row[1].split(":")
                t[k] = day + int(hh) * 3600.0 + int(mm) * 60.0 + float(ss)
            else:
                t[k] = int(row[0]) * SECONDS_PER_WEEK + float(row[1])
        except (ValueError, OverflowError):       # OverflowError: a year or hour too large for datetime
            raise InputFileError(path, f"cannot read the time {row[0]} {row[1]!r}: expected "
                                       f"'yyyy/mm/dd hh:mm:ss.sss' or 'week tow'", ln) from None
    try:
        num = np.array([r[2:] for r in data_rows], dtype=float)
    except ValueError:
        for row, ln in zip(data_rows, line_nos):
            for v in row[2:]:
                if not _is_float(v):
                    raise InputFileError(path, f"expected a number, found {v!r}", ln) from None
        raise  # pragma: no cover
    _require_finite(path, t, line_nos, "time")
    _require_finite(path, num[:, :4], line_nos, "position or Q")
    if not ecef:
        bad = np.flatnonzero((np.abs(num[:, 0]) > 90.0) | (np.abs(num[:, 1]) > 360.0))
        if bad.size:
            raise InputFileError(path, f"latitude/longitude {num[bad[0], :2].tolist()} out of range",
                                 line_nos[bad[0]])
    if time_sys == "UTC":
        t = t + np.array([leap_seconds(x + 20.0) for x in t])
    bad = np.flatnonzero(~(np.abs(num[:, 3]) < 2.0 ** 31))
    if bad.size:
        raise InputFileError(path, f"quality flag Q {num[bad[0], 3]!r} is not an integer", line_nos[bad[0]])
    quality = num[:, 3].astype(int)
    if ecef:
        pos = num[:, 0:3]
    else:
        pos = geodetic_to_ecef(np.deg2rad(num[:, 0]), np.deg2rad(num[:, 1]), num[:, 2])
    _require_finite(path, pos, line_nos, "position")
    std = None
    if num.shape[1] >= 11:
        sd = num[:, 5:11]
        _require_finite(path, sd, line_nos, "standard deviation", nan_ok=True)
        if ecef:
            std = _ecef_std_to_enu(sd, pos)
        else:
            std = sd[:, [1, 0, 2]].copy()
    vel = None
    if names:
        # The column line has one name for the two time fields, so names[j] labels num[:, j].
        idx = {nm: j for j, nm in enumerate([v.split("(")[0] for v in names])}
        if all(k in idx for k in ("vn", "ve", "vu")) and num.shape[1] > max(idx["vn"], idx["ve"], idx["vu"]):
            vel = num[:, [idx["ve"], idx["vn"], idx["vu"]]].copy()
        elif all(k in idx for k in ("vx", "vy", "vz")) and num.shape[1] > max(idx["vx"], idx["vy"], idx["vz"]):
            vel = _ecef_vel_to_enu(num[:, [idx["vx"], idx["vy"], idx["vz"]]], pos)
        if vel is not None:
            _require_finite(path, vel, line_nos, "velocity", nan_ok=True)
    return Trajectory(t_gps_s=t, pos_ecef_m=pos, vel_enu_mps=vel, quality=quality, std_enu_m=std, path=str(path))


def _signed_square(v: np.ndarray) -> np.ndarray:
    """RTKLIB writes covariances as sign(c) sqrt(|c|); undo it."""
    return np.sign(v) * v * v


def _ecef_std_to_enu(sd: np.ndarray, pos_ecef_m: np.ndarray) -> np.ndarray:
    """ENU standard deviations from RTKLIB's sdx, sdy, sdz, sdxy, sdyz, sdzx (per row)."""
    n = len(sd)
    q = np.empty((n, 3, 3))
    q[:, 0, 0], q[:, 1, 1], q[:, 2, 2] = sd[:, 0] ** 2, sd[:, 1] ** 2, sd[:, 2] ** 2
    q[:, 0, 1] = q[:, 1, 0] = _signed_square(sd[:, 3])
    q[:, 1, 2] = q[:, 2, 1] = _signed_square(sd[:, 4])
    q[:, 2, 0] = q[:, 0, 2] = _signed_square(sd[:, 5])
    llh = ecef_to_geodetic(pos_ecef_m)
    r = np.stack([ecef_to_enu_rotation(a, b) for a, b in llh[:, :2]])
    qe = r @ q @ np.transpose(r, (0, 2, 1))
    return np.sqrt(np.maximum(np.diagonal(qe, axis1=1, axis2=2), 0.0))


def _ecef_vel_to_enu(v: np.ndarray, pos_ecef_m: np.ndarray) -> np.ndarray:
    llh = ecef_to_geodetic(pos_ecef_m)
    r = np.stack([ecef_to_enu_rotation(a, b) for a, b in llh[:, :2]])
    return np.einsum("nij,nj->ni", r, v)


# --------------------------------------------------------------------------------------------------
# CSV
def _split(line: str, delimiter: str) -> list[str]:
    if delimiter in (" ", "whitespace", ""):
        return line.split()
    return [f.strip() for f in line.split(delimiter)]


def _numeric_columns(rows: list[str], delimiter: str, split_rows, n_cols: int, cols: list[int]) -> dict | None:
    """The columns ``cols`` of all rows as float arrays in one C-level parse, or None when a field of them is not
    a number in the strict syntax of np.loadtxt (then the caller's per-line path parses, with Python's more
    lenient ``float`` syntax, e.g. ``1_0``, and names the offending line): ~10x faster than lists per line on a
    100-Hz truth. Both give the same correctly rounded values wherever both accept a field."""
    try:
        if split_rows is None:
            tab = np.loadtxt(rows, delimiter=delimiter, comments=None, usecols=cols, ndmin=2, dtype=float)
        else:
            tab = np.array([f for r in split_rows for f in r], dtype=float).reshape(len(rows), n_cols)[:, cols]
    except ValueError:
        return None
    if tab.shape != (len(rows), len(cols)):
        return None
    return {j: tab[:, k] for k, j in enumerate(cols)}


def _read_csv(path: Path, lines: list[str], fmt: ReferenceFormat, preset: str, t_ref_gps_s) -> Trajectory:
    stripped = list(map(str.strip, lines))
    prefixes = ("#", fmt.comment) if fmt.comment else ("#",)
    if all(stripped) and not any(map(str.startswith, stripped, itertools.repeat(prefixes))):
        rows, line_nos = stripped, list(range(1, len(stripped) + 1))   # the usual file: no blank/comment line
    else:
        rows, line_nos = [], []
        for i, s in enumerate(stripped, 1):
            if s and not s.startswith(prefixes):
                rows.append(s)
                line_nos.append(i)
    if not rows:
        raise InputFileError(path, "empty reference file: no data lines")
    has_header = fmt.header
    if preset == "urbannav":
        has_header = False
    elif preset in ("ucr", "csv") and fmt.preset == "auto":
        # A header is present when the first line is not all numbers.
        delim0 = "," if "," in rows[0] else " "
        has_header = not all(_is_float(f) for f in _split(rows[0], delim0))
    delimiter = fmt.delimiter
    if fmt.preset == "auto" or preset == "urbannav":
        delimiter = "," if "," in rows[0] else " "
    header: list[str] | None = None
    header_line = None
    if has_header:
        header = _split(rows[0], delimiter)
        header_line = line_nos[0]
        rows, line_nos = rows[1:], line_nos[1:]
    if not rows:
        raise InputFileError(path, "no data lines after the header")

    whitespace = delimiter in (" ", "whitespace", "")
    split_rows = [r.split() for r in rows] if whitespace else None
    if whitespace:
        counts = np.fromiter(map(len, split_rows), int, len(rows))
    else:
        counts = np.fromiter((r.count(delimiter) for r in rows), int, len(rows)) + 1
    bad = np.flatnonzero(counts != counts[0])
    if bad.size:
        i = int(bad[0])
        raise InputFileError(path, f"expected {counts[0]} columns (as on line {line_nos[0]}), found {counts[i]}",
                             line_nos[i])
    n_cols = int(counts[0])
    fields: list[list[str]] = []     # per-line split fields, made only when the numeric table fails
    table: dict = {}

    mapping: dict[str, str | int] = dict(PRESET_COLUMNS.get(preset, {}))
    mapping.update(fmt.columns)
    idx: dict[str, int] = {}
    low_header = [h.lower() for h in header] if header else None
    for role, spec in mapping.items():
        if isinstance(spec, int):
            if spec >= n_cols:
                raise InputFileError(path, f"column {spec} (for {role}) does not exist: rows have {n_cols} columns",
                                     line_nos[0])
            idx[role] = spec
        else:
            if low_header is None:
                raise ConfigError(f"column {role} = {spec!r} is a name but {path} has no header; give a 0-based "
                                  f"index", section="reference_format", key="columns")
            if spec.lower() not in low_header:
                raise InputFileError(path, f"column {spec!r} (for {role}) not in the header; found "
                                           f"{', '.join(header)}", header_line)
            idx[role] = low_header.index(spec.lower())
    if low_header is not None:
        for role, names in STANDARD_NAMES.items():
            if role in idx:
                continue
            for nm in names:
                if nm in low_header:
                    idx[role] = low_header.index(nm)
                    break
        for role, j in idx.items():
            if j >= n_cols:
                raise InputFileError(path, f"column {header[j]!r} (for {role}) is beyond the {n_cols} columns of "
                                           f"the rows", line_nos[0])

    def column(role: str) -> np.ndarray:
        j = idx[role]
        if "cols" not in table:
            table["cols"] = _numeric_columns(rows, delimiter, split_rows, n_cols, sorted(set(idx.values())))
        if table["cols"] is not None:
            return table["cols"][j].copy()
        if not fields:
            fields.extend(split_rows if whitespace else (_split(r, delimiter) for r in rows))
        try:
            return np.array([f[j] for f in fields], dtype=float)
        except ValueError:
            for f, ln in zip(fields, line_nos):
                if not _is_float(f[j]):
                    raise InputFileError(path, f"expected a number in column {j + 1} ({role}), found {f[j]!r}",
                                         ln) from None
            raise  # pragma: no cover

    # time
    if "time" in idx:
        t = column("time")
    elif "tow" in idx:
        tow = column("tow")
        _require_finite(path, tow, line_nos, "time of week")
        if not np.all(tow > SECONDS_PER_WEEK):
            # A time of week outside the week is a damaged row, not a week rollover that would move every
            # later row by a week.
            bad = np.flatnonzero((tow < 0.0) | (tow > SECONDS_PER_WEEK))
            if bad.size:
                raise InputFileError(path, f"time of week {tow[bad[0]]!r} s outside 0..{SECONDS_PER_WEEK:.0f} s",
                                     line_nos[bad[0]])
        if "week" in idx:
            t = column("week") * SECONDS_PER_WEEK + tow
        elif np.all(tow > SECONDS_PER_WEEK):
            t = tow
        else:
            if t_ref_gps_s is None:
                raise ConfigError(f"{path} gives GPS time of week without the week: the reference time "
                                  f"(t_ref_gps_s, e.g. the first observation) is needed", section="reference_format",
                                  key="columns")
            rel = tow - tow[0]
            rel = rel + SECONDS_PER_WEEK * np.cumsum(np.concatenate([[0.0], np.diff(tow) < -SECONDS_PER_WEEK / 2]))
            t = nearest_week_tow(float(tow[0]), t_ref_gps_s) + rel
    else:
        raise InputFileError(path, "no time column: expected t_gps_s, or gps_week and tow_s, or tow_s"
                             + (f"; header: {', '.join(header)}" if header else ""), header_line)

    _require_finite(path, t, line_nos, "time")
    # position: ECEF preferred (geodetic columns are often rounded to ~1 cm)
    if all(r in idx for r in ("x", "y", "z")):
        pos = np.stack([column("x"), column("y"), column("z")], 1)
    elif all(r in idx for r in ("lat", "lon", "height")):
        lat, lon = column("lat"), column("lon")
        bad = np.flatnonzero(~(np.abs(lat) <= 90.0) | ~(np.abs(lon) <= 360.0))
        if bad.size:
            raise InputFileError(path, f"latitude/longitude {[lat[bad[0]], lon[bad[0]]]} out of range",
                                 line_nos[bad[0]])
        pos = geodetic_to_ecef(np.deg2rad(lat), np.deg2rad(lon), column("height"))
    else:
        raise InputFileError(path, "no position columns: expected x_ecef_m, y_ecef_m, z_ecef_m or lat_deg, "
                                   "lon_deg, height_m" + (f"; header: {', '.join(header)}" if header else ""),
                             header_line)
    with np.errstate(over="ignore"):        # 1e300 coordinates: an infinite radius, rejected below
        radius = np.linalg.norm(pos, axis=1)
    if not np.all((radius >= 6.0e6) & (radius <= 7.0e6)):     # written so that NaN fails too
        i = int(np.flatnonzero(~((radius >= 6.0e6) & (radius <= 7.0e6)))[0])
        raise InputFileError(path, f"position {pos[i].tolist()} is not near the Earth's surface (ECEF radius "
                                   f"{radius[i]:.0f} m): wrong columns or units?", line_nos[i])

    def optional3(roles, scale=1.0):
        if all(r in idx for r in roles):
            return np.stack([column(r) for r in roles], 1) * scale
        return None

    vel = optional3(("vel_e", "vel_n", "vel_u"))
    rpy = optional3(("roll", "pitch", "yaw"), np.pi / 180.0)
    std = optional3(("std_e", "std_n", "std_u"))
    for what, a in (("velocity", vel), ("attitude", rpy), ("standard deviation", std)):
        if a is not None:
            _require_finite(path, a, line_nos, what, nan_ok=True)
    quality = None
    if "quality" in idx:
        q = column("quality")
        bad = np.flatnonzero(~(np.abs(q) < 2.0 ** 31))
        if bad.size:
            raise InputFileError(path, f"quality flag {q[bad[0]]!r} is not an integer", line_nos[bad[0]])
        quality = q.astype(int)
    return Trajectory(t_gps_s=t, pos_ecef_m=pos, vel_enu_mps=vel, rpy_rad=rpy, quality=quality, std_enu_m=std,
                      path=str(path))


def _sorted_unique(traj: Trajectory) -> Trajectory:
    t = traj.t_gps_s
    if len(t) > 1 and np.all(np.diff(t) > 0):
        return traj
    order = np.argsort(t, kind="stable")
    ts = t[order]
    keep = np.concatenate([[True], np.diff(ts) > 0])
    sel = order[keep]
    n_dup = int((~keep).sum())
    if n_dup:
        log.warning("%s: %d duplicate epochs dropped", traj.path, n_dup)

    def pick(a):
        return None if a is None else a[sel]

    return Trajectory(t_gps_s=t[sel], pos_ecef_m=traj.pos_ecef_m[sel], vel_enu_mps=pick(traj.vel_enu_mps),
                      rpy_rad=pick(traj.rpy_rad), quality=pick(traj.quality), std_enu_m=pick(traj.std_enu_m),
                      path=traj.path)
