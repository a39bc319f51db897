"""Solution writers: RTKLIB-compatible ``.pos`` and the ``solution.csv`` table of INTERFACE.md.

Both are written row by row by :class:`SolutionWriter` (flushed after every epoch, so an online run that is
interrupted leaves valid partial files); :func:`write_pos` and :func:`write_csv` write a whole
:class:`fgo_nav.records.Solution` at once with the same formatting.

The ``.pos`` layout is that of RTKLIB 2.4.3 ``rnx2rtkp -t`` (GPST calendar time with milliseconds,
latitude/longitude [deg] with 9 decimals, ellipsoidal height [m] with 4), which RTKLIB's tools
(rtkplot, pos2kml) and :func:`fgo_nav.io.reference.read_reference` read.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from . import __version__
from .gnss.geodesy import ecef_to_geodetic
from .gnss.timesys import GPS_EPOCH
from .records import Solution

log = logging.getLogger(__name__)

POS_COLUMNS_LINE = ("%  GPST                  latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   "
                    "sdu(m)  sdne(m)  sdeu(m)  sdun(m) age(s)  ratio")
CSV_COLUMNS = ("t_gps_s", "x_ecef_m", "y_ecef_m", "z_ecef_m", "lat_deg", "lon_deg", "height_m",
               "vel_e_mps", "vel_n_mps", "vel_u_mps", "roll_deg", "pitch_deg", "yaw_deg", "clock_m",
               "std_e_m", "std_n_m", "std_u_m", "n_sats", "quality")
_DAYS_MS = 86_400_000


def format_gpst(t_gps_s: float, decimals: int = 3) -> str:
    """``t_gps_s`` as RTKLIB's ``yyyy/mm/dd hh:mm:ss.sss`` (rounded to ``decimals``, carried correctly)."""
    import datetime as _dt

    scale = 10 ** decimals
    units = int(round(t_gps_s * scale))
    whole_s, frac = divmod(units, scale)
    d = GPS_EPOCH + _dt.timedelta(seconds=whole_s)
    sec = f"{d.second:02d}" + (f".{frac:0{decimals}d}" if decimals > 0 else "")
    return f"{d.year:04d}/{d.month:02d}/{d.day:02d} {d.hour:02d}:{d.minute:02d}:{sec}"


def _num(v, default=0.0) -> float:
    v = float(v)
    return v if math.isfinite(v) else default


def pos_line(t_gps_s: float, pos_ecef_m, quality: int, n_sats: int, std_enu_m=None, age_s: float = 0.0,
             ratio: float = 0.0) -> str | None:
    """One ``.pos`` data line, or None when the position is not finite."""
    p = np.asarray(pos_ecef_m, float)
    if not np.all(np.isfinite(p)) or not math.isfinite(t_gps_s):
        return None
    return _pos_line_llh(t_gps_s, ecef_to_geodetic(p), quality, n_sats, std_enu_m, age_s, ratio)


def _pos_line_llh(t_gps_s, llh_rad_m, quality, n_sats, std_enu_m=None, age_s=0.0, ratio=0.0) -> str:
    lat, lon, h = (float(x) for x in llh_rad_m)
    s = np.full(3, np.nan) if std_enu_m is None else np.asarray(std_enu_m, float)
    sde, sdn, sdu = (_num(x) for x in s)
    return (f"{format_gpst(t_gps_s)} {math.degrees(lat):14.9f} {math.degrees(lon):14.9f} {h:10.4f} "
            f"{int(quality):3d} {int(n_sats):3d} {sdn:8.4f} {sde:8.4f} {sdu:8.4f} {0.0:8.4f} {0.0:8.4f} "
            f"{0.0:8.4f} {_num(age_s):6.2f} {_num(ratio):6.1f}")


def pos_header(mode: str = "", solver: str = "", inputs: list[str] | None = None) -> str:
    lines = [f"% program   : fgo_nav ver.{__version__}"]
    for p in inputs or []:
        lines.append(f"% inp file  : {p}")
    if mode or solver:
        lines.append(f"% pos mode  : {mode} ({solver})")
    lines.append("%")
    lines.append("% (lat/lon/height=WGS84/ellipsoidal,Q=1:fix,2:float,3:sbas,4:dgps,5:single,6:ppp,ns=# of satellites)")
    lines.append(POS_COLUMNS_LINE)
    return "\n".join(lines) + "\n"


def _fmt(v: float, spec: str) -> str:
    v = float(v)
    return format(v, spec) if math.isfinite(v) else "nan"


def csv_line(t_gps_s: float, pos_ecef_m, vel_enu_mps=None, rpy_rad=None, clock_m: float = math.nan,
             std_enu_m=None, n_sats: int = 0, quality: int = 0, llh_rad_m=None) -> str:
    """One ``solution.csv`` data line (NaN written as ``nan``); ``llh_rad_m`` may give the precomputed
    geodetic position (lat, lon [rad], h [m])."""
    p = np.asarray(pos_ecef_m, float)
    if np.all(np.isfinite(p)):
        lat, lon, h = ecef_to_geodetic(p) if llh_rad_m is None else llh_rad_m
        llh = (math.degrees(lat), math.degrees(lon), h)
    else:
        llh = (math.nan,) * 3
    nan3 = (math.nan,) * 3
    v = nan3 if vel_enu_mps is None else np.asarray(vel_enu_mps, float)
    r = nan3 if rpy_rad is None else np.degrees(np.asarray(rpy_rad, float))
    s = nan3 if std_enu_m is None else np.asarray(std_enu_m, float)
    parts = [_fmt(t_gps_s, ".3f"), *(_fmt(x, ".4f") for x in p), _fmt(llh[0], ".9f"), _fmt(llh[1], ".9f"),
             _fmt(llh[2], ".4f"), *(_fmt(x, ".4f") for x in v), *(_fmt(x, ".4f") for x in r), _fmt(clock_m, ".4f"),
             *(_fmt(x, ".4f") for x in s), str(int(n_sats)), str(int(quality))]
    return ",".join(parts)


class SolutionWriter:
    """Incremental writer of ``solution.pos`` and ``solution.csv`` (flushed after each epoch).

    Args:
        out_dir: output folder (created).
        write_pos, write_csv: which files to write.
        mode, solver, inputs: recorded in the ``.pos`` header.
        pos_name, csv_name: file names.

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, out_dir, write_pos: bool = True, write_csv: bool = True, mode: str = "", solver: str = "",
                 inputs: list[str] | None = None, pos_name: str = "solution.pos", csv_name: str = "solution.csv"):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.pos_path = self.out_dir / pos_name if write_pos else None
        self.csv_path = self.out_dir / csv_name if write_csv else None
        self._pos = None
        self._csv = None
        self.n_written = 0
        if self.pos_path is not None:
            self._pos = open(self.pos_path, "w", encoding="ascii", newline="\n")
            self._pos.write(pos_header(mode, solver, inputs))
            self._pos.flush()
        if self.csv_path is not None:
            self._csv = open(self.csv_path, "w", encoding="ascii", newline="\n")
            self._csv.write(",".join(CSV_COLUMNS) + "\n")
            self._csv.flush()

    def write_epoch(self, t_gps_s: float, pos_ecef_m, vel_enu_mps=None, rpy_rad=None, clock_m: float = math.nan,
                    std_enu_m=None, n_sats: int = 0, quality: int = 5, age_s: float = 0.0,
                    ratio: float = 0.0) -> None:
        """Append one epoch to both files (a non-finite position is written to the CSV only, as NaN)."""
        if self._pos is not None:
            line = pos_line(t_gps_s, pos_ecef_m, quality, n_sats, std_enu_m, age_s, ratio)
            if line is not None:
                self._pos.write(line + "\n")
                self._pos.flush()
        if self._csv is not None:
            self._csv.write(csv_line(t_gps_s, pos_ecef_m, vel_enu_mps, rpy_rad, clock_m, std_enu_m, n_sats,
                                     quality) + "\n")
            self._csv.flush()
        self.n_written += 1

    def write_solution(self, sol: Solution, start: int = 0) -> None:
        """Append rows ``start:`` of a :class:`Solution`."""
        for i in range(start, len(sol.t_gps_s)):
            self.write_epoch(sol.t_gps_s[i], sol.pos_ecef_m[i], sol.vel_enu_mps[i], sol.rpy_rad[i], sol.clock_m[i],
                             sol.std_enu_m[i], sol.n_sats[i], sol.quality[i])

    def close(self) -> None:
        for f in (self._pos, self._csv):
            if f is not None:
                f.close()
        self._pos = self._csv = None

    def __enter__(self) -> "SolutionWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_pos(path, sol: Solution, inputs: list[str] | None = None) -> Path:
    """Write a whole solution as an RTKLIB ``.pos`` file (rows with a non-finite position are left out)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [pos_header(sol.mode, sol.solver, inputs)]
    llh = ecef_to_geodetic(sol.pos_ecef_m)
    ok = np.isfinite(sol.t_gps_s) & np.all(np.isfinite(sol.pos_ecef_m), axis=1)
    for i in np.flatnonzero(ok):
        lines.append(_pos_line_llh(sol.t_gps_s[i], llh[i], sol.quality[i], sol.n_sats[i], sol.std_enu_m[i]) + "\n")
    path.write_text("".join(lines), encoding="ascii")
    return path


def write_csv(path, sol: Solution) -> Path:
    """Write a whole solution as ``solution.csv`` (columns :data:`CSV_COLUMNS`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [",".join(CSV_COLUMNS) + "\n"]
    llh = ecef_to_geodetic(sol.pos_ecef_m)
    for i in range(len(sol.t_gps_s)):
        rows.append(csv_line(sol.t_gps_s[i], sol.pos_ecef_m[i], sol.vel_enu_mps[i], sol.rpy_rad[i], sol.clock_m[i],
                             sol.std_enu_m[i], sol.n_sats[i], sol.quality[i], llh[i]) + "\n")
    path.write_text("".join(rows), encoding="ascii")
    return path


_KML_COLOURS = {1: "ff00ff00", 2: "ff00aaff", 4: "ffff0000", 5: "ff0000ff", 6: "ff888888"}  # aabbggrr


def write_kml(path, sol: Solution, name: str = "fgo_nav solution") -> Path:
    """Write a Google Earth KML: the track as a line and one point per epoch coloured by Q
    (green fix, orange float, blue DGNSS, red single, grey dead reckoning). Heights are ellipsoidal and
    written clamped to the ground, as RTKLIB's pos2kml does by default."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok = np.isfinite(sol.t_gps_s) & np.all(np.isfinite(sol.pos_ecef_m), axis=1)
    llh = ecef_to_geodetic(sol.pos_ecef_m[ok])
    lat, lon = np.degrees(llh[:, 0]), np.degrees(llh[:, 1])
    q = np.asarray(sol.quality)[ok]
    t = sol.t_gps_s[ok]
    out = ['<?xml version="1.0" encoding="UTF-8"?>', '<kml xmlns="http://www.opengis.net/kml/2.2">', "<Document>",
           f"<name>{name}</name>"]
    for qq, col in _KML_COLOURS.items():
        out.append(f'<Style id="q{qq}"><IconStyle><color>{col}</color><scale>0.4</scale><Icon><href>'
                   "http://maps.google.com/mapfiles/kml/shapes/placemark_circle.png</href></Icon></IconStyle></Style>")
    out.append('<Placemark><name>track</name><Style><LineStyle><color>ffffffff</color><width>1.5</width>'
               "</LineStyle></Style><LineString><coordinates>")
    out.extend(f"{a:.9f},{b:.9f},0" for a, b in zip(lon, lat))
    out.append("</coordinates></LineString></Placemark>")
    for i in range(len(t)):
        style = f"#q{int(q[i])}" if int(q[i]) in _KML_COLOURS else "#q5"
        out.append(f"<Placemark><name></name><description>{format_gpst(t[i])} GPST Q={int(q[i])}</description>"
                   f"<styleUrl>{style}</styleUrl><Point><coordinates>{lon[i]:.9f},{lat[i]:.9f},0</coordinates>"
                   "</Point></Placemark>")
    out += ["</Document>", "</kml>"]
    path.write_text("\n".join(out) + "\n", encoding="utf-8")
    return path
