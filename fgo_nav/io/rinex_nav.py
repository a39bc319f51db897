"""RINEX broadcast navigation files (2.x GPS/GLONASS/Galileo/BeiDou, 3.02-3.05 single-system or mixed).

Everything is normalised here: epochs to GPST ``t_gps_s`` (:mod:`fgo_nav.gnss.timesys`), kilometres to
metres, the RINEX ``-TauN`` to ``tau_n_s``, BeiDou BDT to GPST (+14 s), and ``toe`` from week + seconds of
week in the system's own week numbering (resolved to within half a week of ``toc``, as RTKLIB does, so
that truncated week numbers cannot throw a record a week away).

Records are parsed by their fixed columns (numbers may touch: ``-1.234D-05-6.789D-01``), with a free-form
fallback for lines that writers did not align. A record that cannot be parsed is skipped with a warning
naming the file and line (``NavData.warnings``); a file that is not a navigation file, of an unknown
version, or empty raises :class:`fgo_nav.errors.InputFileError`.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path
from typing import Iterable

import numpy as np

from fgo_nav.errors import InputFileError
from fgo_nav.io.files import read_file_bytes
from fgo_nav.gnss import timesys
from fgo_nav.records import GlonassEphemeris, KeplerEphemeris, NavData

log = logging.getLogger(__name__)

# BDT week 0 starts at GPS week 1356 (2006-01-01 00:00:00 UTC = BDT 0 = GPST 2006-01-01 00:00:14).
BDT_WEEK0_GPS_WEEK = 1356
_BDT_TO_GPST_S = -timesys.BDT_MINUS_GPST_S   # +14 s

_NUM_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][+-]?\d+)?")

# Broadcast-orbit lines after the epoch line, per system (RINEX 3; RINEX 3.05 GLONASS has a 4th line).
_ORBIT_LINES = {"G": 7, "E": 7, "C": 7, "J": 7, "I": 7, "R": 3, "S": 3}
_SUPPORTED_SYSTEMS = ("G", "E", "C", "J", "R")


class _Malformed(Exception):
    """A record that cannot be parsed (message says why)."""


def _read_text(path: Path) -> str:
    raw = read_file_bytes(path, "navigation file")
    # Latin-1 maps every byte, so a stray non-ASCII comment can never stop the reader.
    return raw.decode("latin-1")


def _num(field: str) -> float:
    s = field.strip()
    if not s:
        return 0.0
    return float(s.replace("D", "E").replace("d", "e"))


def _fields(line: str, starts: Iterable[int], width: int = 19) -> list[float]:
    """Values at fixed columns; blank fields are 0 (RTKLIB's convention). Falls back to free-form tokens."""
    starts = list(starts)
    try:
        vals = [_num(line[s:s + width]) for s in starts]
    except ValueError:
        # Misaligned writer: take the numbers in order if there are enough of them.
        tokens = _NUM_RE.findall(line[starts[0]:].replace("d", "D"))
        if len(tokens) < len(starts):
            raise _Malformed(f"cannot read numbers from {line.rstrip()!r}") from None
        try:
            vals = [float(t.replace("D", "E")) for t in tokens[:len(starts)]]
        except ValueError as err:  # pragma: no cover - the regex only matches numbers
            raise _Malformed(str(err)) from err
    # "nan", "inf" and overflowing exponents parse as floats but are never broadcast values.
    if not all(math.isfinite(v) for v in vals):
        raise _Malformed(f"non-finite number in {line.rstrip()!r}")
    return vals


def _resolve_week(t_gps_s: float, t_ref_gps_s: float) -> float:
    """Shift ``t_gps_s`` by whole weeks to within half a week of ``t_ref_gps_s``."""
    n_weeks = round((t_ref_gps_s - t_gps_s) / timesys.SECONDS_PER_WEEK)
    return t_gps_s + n_weeks * timesys.SECONDS_PER_WEEK


class _Header:
    def __init__(self):
        self.version = 0.0
        self.system = "G"          # file system letter ("M" mixed)
        self.ion_alpha: np.ndarray | None = None
        self.ion_beta: np.ndarray | None = None
        self.leap_seconds: int | None = None
        self.n_lines = 0           # lines of the header, END OF HEADER included


def _parse_header(path: Path, lines: list[str]) -> _Header:
    hdr = _Header()
    if not lines or not any(s.strip() for s in lines):
        raise InputFileError(path, "empty file (expected a RINEX navigation header)", 1)
    first = lines[0]
    if "RINEX VERSION / TYPE" not in first:
        raise InputFileError(path, f"not a RINEX file: first line lacks 'RINEX VERSION / TYPE': {first.rstrip()[:80]!r}",
                             1)
    try:
        hdr.version = float(first[:9])
    except ValueError:
        raise InputFileError(path, f"unreadable RINEX version {first[:9].strip()!r}", 1) from None
    if not 2.0 <= hdr.version < 4.0:
        raise InputFileError(path, f"unsupported RINEX version {hdr.version:g} (supported: 2.x and 3.x)", 1)
    ftype = first[20:21].upper()
    type_text = first[20:40].upper()
    sys_char = first[40:41].upper()
    if hdr.version < 3.0:
        if ftype == "N":
            hdr.system = sys_char if sys_char in _SUPPORTED_SYSTEMS else "G"
        elif ftype == "G":
            hdr.system = "R"
        elif ftype == "H":
            hdr.system = "S"
        elif ftype in ("L", "E") and "NAV" in type_text:
            hdr.system = "E"
        elif ftype in ("B", "C") and "NAV" in type_text:
            hdr.system = "C"
        elif ftype == "J" and "NAV" in type_text:
            hdr.system = "J"
        else:
            raise InputFileError(path, f"not a navigation file (RINEX file type {first[20:40].strip()!r})", 1)
    else:
        if ftype != "N":
            raise InputFileError(path, f"not a navigation file (RINEX file type {first[20:40].strip()!r})", 1)
        hdr.system = sys_char if sys_char.strip() else "G"

    alpha = beta = None
    for i, line in enumerate(lines[1:], start=2):
        label = line[60:].strip()
        try:
            if label.startswith("END OF HEADER"):
                hdr.n_lines = i
                break
            if label.startswith("ION ALPHA"):
                alpha = _fields(line, (2, 14, 26, 38), 12)
            elif label.startswith("ION BETA"):
                beta = _fields(line, (2, 14, 26, 38), 12)
            elif label.startswith("IONOSPHERIC CORR"):
                kind = line[:4].strip().upper()
                if kind == "GPSA":
                    alpha = _fields(line, (5, 17, 29, 41), 12)
                elif kind == "GPSB":
                    beta = _fields(line, (5, 17, 29, 41), 12)
            elif label.startswith("LEAP SECONDS"):
                n = int(line[:6])
                ident = line[24:27].strip().upper()
                # BeiDou files may state BDT - UTC (identifier BDS, or left blank in a BeiDou-only file).
                if ident == "BDS" or (not ident and hdr.system == "C"):
                    n += int(_BDT_TO_GPST_S)
                hdr.leap_seconds = n
        except (ValueError, _Malformed) as err:
            log.warning("%s, line %d: ignoring unreadable header line %r (%s)", path, i, label, err)
    else:
        raise InputFileError(path, "no END OF HEADER line (truncated or not a navigation file)", len(lines))
    if alpha is not None and beta is not None:
        hdr.ion_alpha = np.array(alpha, float)
        hdr.ion_beta = np.array(beta, float)
    return hdr


def _epoch_v3(line: str) -> tuple[int, int, int, int, int, float]:
    parts = line[3:23].split()
    if len(parts) != 6:
        raise _Malformed(f"bad epoch {line[:23]!r}")
    try:
        y, mo, d, h, mi = (int(p) for p in parts[:5])
        s = float(parts[5])
    except ValueError:
        raise _Malformed(f"bad epoch {line[:23]!r}") from None
    return y, mo, d, h, mi, s


def _epoch_v2(line: str) -> tuple[int, int, int, int, int, float]:
    parts = line[2:22].split()
    if len(parts) != 6:
        raise _Malformed(f"bad epoch {line[:22]!r}")
    try:
        y, mo, d, h, mi = (int(p) for p in parts[:5])
        s = float(parts[5].replace("D", "E"))
    except ValueError:
        raise _Malformed(f"bad epoch {line[:22]!r}") from None
    y += 2000 if y < 80 else (1900 if y < 100 else 0)
    return y, mo, d, h, mi, s


def _check_calendar(ep) -> None:
    y, mo, d, h, mi, s = ep
    if not (1980 <= y <= 2100 and 1 <= mo <= 12 and 1 <= d <= 31 and 0 <= h <= 24 and 0 <= mi <= 60
            and 0.0 <= s <= 61.0):
        raise _Malformed(f"epoch out of range {ep}")


def _kepler_record(sat: str, ep, head: list[float], orb: list[list[float]]) -> KeplerEphemeris:
    sys_ = sat[0]
    if sys_ == "C":
        toc = timesys.datetime_to_gps_s(*ep) + _BDT_TO_GPST_S
    else:
        toc = timesys.datetime_to_gps_s(*ep)
    o1, o2, o3, o4, o5, o6 = orb[:6]
    o7 = orb[6] if len(orb) > 6 else [0.0, 0.0]
    week = int(round(o5[2]))
    if not 0 <= week <= 99999:      # beyond this, week * 604800 + toes loses the seconds of week
        raise _Malformed(f"implausible week number {o5[2]!r}")
    toes = o3[0]
    if not 0.0 <= toes <= timesys.SECONDS_PER_WEEK:
        raise _Malformed(f"toe {toes!r} s is not a time of week")
    if sys_ == "C":
        toe = (week + BDT_WEEK0_GPS_WEEK) * timesys.SECONDS_PER_WEEK + toes + _BDT_TO_GPST_S
    else:
        toe = week * timesys.SECONDS_PER_WEEK + toes
    # Trust the seconds of week, not the week number (writers truncate it modulo 1024 or get the
    # handover wrong): the toe is the one nearest to toc.
    toe = _resolve_week(toe, toc)
    sqrt_a = o2[3]
    if not sqrt_a > 1000.0:
        raise _Malformed(f"implausible sqrt(A) {sqrt_a!r}")
    if not 0.0 <= o2[1] < 1.0:
        raise _Malformed(f"implausible eccentricity {o2[1]!r}")
    health = int(round(o6[1]))
    data_source = 0
    tgd2 = 0.0
    iodc = 0
    fit_h = 4.0
    if sys_ == "E":
        data_source = int(round(o5[1]))
        tgd, tgd2 = o6[2], o6[3]
        iodc = int(round(o1[0]))
    elif sys_ == "C":
        tgd, tgd2 = o6[2], o6[3]
        iodc = int(round(o7[1]))
    else:
        tgd = o6[2]
        iodc = int(round(o6[3]))
        if o7[1] > 0.0:
            fit_h = o7[1] if sys_ == "G" else (4.0 if o7[1] >= 1.0 else 2.0)
        elif sys_ == "J":
            fit_h = 2.0
    return KeplerEphemeris(
        sat=sat, toc_gps_s=toc, af0=head[0], af1=head[1], af2=head[2],
        iode=int(round(o1[0])), crs=o1[1], delta_n=o1[2], m0=o1[3],
        cuc=o2[0], e=o2[1], cus=o2[2], sqrt_a=sqrt_a,
        toe_gps_s=toe, cic=o3[1], omega0=o3[2], cis=o3[3],
        i0=o4[0], crc=o4[1], omega=o4[2], omega_dot=o4[3],
        idot=o5[0], health=health, tgd_s=tgd, tgd2_s=tgd2, iodc=iodc, ura_m=o6[0],
        fit_interval_h=fit_h, data_source=data_source)


def _glonass_record(sat: str, ep, head: list[float], orb: list[list[float]]) -> GlonassEphemeris:
    o1, o2, o3 = orb[:3]
    toe = timesys.utc_to_gps_s(*ep)
    freq = int(round(o2[3]))
    if freq > 128:          # some writers store the channel as an unsigned byte
        freq -= 256
    if not -7 <= freq <= 13:
        raise _Malformed(f"GLONASS frequency number {o2[3]!r} outside -7..13")
    pos = (o1[0] * 1e3, o2[0] * 1e3, o3[0] * 1e3)
    r = float(np.sqrt(pos[0] ** 2 + pos[1] ** 2 + pos[2] ** 2))
    if not 1.0e7 < r < 5.0e7:
        raise _Malformed(f"implausible GLONASS position radius {r:.0f} m")
    return GlonassEphemeris(
        sat=sat, toe_gps_s=toe, tau_n_s=-head[0], gamma_n=head[1],
        pos_ecef_m=pos, vel_ecef_mps=(o1[1] * 1e3, o2[1] * 1e3, o3[1] * 1e3),
        acc_ecef_mps2=(o1[2] * 1e3, o2[2] * 1e3, o3[2] * 1e3),
        health=int(round(o1[3])), freq_num=freq, age_d=int(round(o3[3])))


def _read_one(path: Path, nav: NavData) -> tuple[int, int]:
    """Parse one file into ``nav``; returns (records read, records skipped)."""
    text = _read_text(path)
    # Split on LF only, dropping every CR (CRLF, CR CR LF): str.splitlines() would also break lines at
    # form feeds, \x1c-\x1e and the Latin-1 NEL byte 0x85 that stray bytes and comments can hold.
    lines = text.replace("\r", "").split("\n")
    if lines and not lines[-1]:
        lines.pop()
    hdr = _parse_header(path, lines)
    v3 = hdr.version >= 3.0
    if hdr.ion_alpha is not None and nav.ion_alpha is None:
        nav.ion_alpha, nav.ion_beta = hdr.ion_alpha, hdr.ion_beta
    if hdr.leap_seconds is not None and (nav.leap_seconds is None or hdr.system in ("G", "M")):
        nav.leap_seconds = hdr.leap_seconds

    # Column layout: RINEX 3 "G01 yyyy mm dd hh mm ss" + 3 values from col 23, orbit lines 4X,4D19.12;
    # RINEX 2 "PP yy mm dd hh mm ss.s" + 3 values from col 22, orbit lines 3X,4D19.12.
    head_cols = (23, 42, 61) if v3 else (22, 41, 60)
    orb_cols = (4, 23, 42, 61) if v3 else (3, 22, 41, 60)
    n_ok = n_bad = 0
    i = hdr.n_lines
    n = len(lines)

    def skip(line_no: int, why: str) -> None:
        nonlocal n_bad
        n_bad += 1
        msg = f"{path}, line {line_no}: skipped malformed navigation record ({why})"
        log.warning(msg)
        nav.warnings.append(msg)

    while i < n:
        line = lines[i]
        line_no = i + 1
        if not line.strip():
            i += 1
            continue
        if v3:
            sys_ = line[0].upper()
            if not sys_.isalpha():
                skip(line_no, f"expected a satellite id at column 1, found {line[:23]!r}")
                i += 1
                while i < n and lines[i][:1] == " ":   # resynchronise on the next record
                    i += 1
                continue
            n_orb = _ORBIT_LINES.get(sys_, 7)
            if sys_ == "R" and hdr.version >= 3.05:
                n_orb = 4
        else:
            if not line[:2].strip():
                # RINEX 2 records start with the PRN in columns 1-2; orbit lines start with 3 blanks.
                skip(line_no, f"expected a satellite number in columns 1-2, found {line[:22]!r}")
                i += 1
                while i < n and not lines[i][:2].strip():   # resynchronise on the next record
                    i += 1
                continue
            sys_ = line[0].upper() if line[0].isalpha() else hdr.system
            n_orb = 3 if sys_ in ("R", "S") else 7
        # The record's lines: the epoch line and its continuation lines. A new record starting early
        # (RINEX 3: a line not starting with a blank) means a truncated record.
        body = []
        j = i + 1
        while j < n and len(body) < n_orb:
            nxt = lines[j]
            if (v3 and nxt[:1] not in (" ", "")) or (not v3 and nxt[:2].strip()):
                break
            body.append(nxt)
            j += 1
        if v3:
            # Tolerate an extra continuation line (e.g. a 3.05-style GLONASS line in an older file).
            j0 = j
            while j < n and lines[j][:1] == " " and lines[j].strip():
                j += 1
            if j - j0 > 1:           # more than that: a record whose first line is lost
                msg = f"{path}, line {j0 + 1}: {j - j0} continuation line(s) outside any record skipped"
                log.warning(msg)
                nav.warnings.append(msg)
        i = j
        if sys_ not in _SUPPORTED_SYSTEMS:
            # SBAS / IRNSS records ("S20", "I05", or an SBAS RINEX 2 file) are skipped silently: not used by
            # fgo_nav. Anything else in column 1 is a damaged record.
            if line[0].isalpha() and not (line[0] in ("S", "I") and line[1:3].strip().isdigit()):
                skip(line_no, f"unknown satellite system {line[:3]!r}")
            continue
        need = 6 if sys_ not in ("R", "S") else 3
        # Every orbit line must be there (the last may be blank or short): with one missing, the values of
        # the following lines would land in the wrong fields.
        if len(body) < need + (sys_ not in ("R", "S")):
            skip(line_no, f"{len(body)} of {n_orb} broadcast-orbit lines")
            continue
        try:
            if v3:
                prn = int(line[1:3])
                ep = _epoch_v3(line)
            else:
                prn = int(line[1:3]) if line[0].isalpha() else int(line[0:2])
                ep = _epoch_v2(line)
            if prn <= 0:
                raise _Malformed(f"bad PRN {prn}")
            _check_calendar(ep)
            sat = f"{sys_}{prn:02d}"
            head = _fields(line, head_cols)
            orb = [_fields(b, orb_cols) if b.strip() else [0.0] * 4 for b in body[:need]]
            if len(body) > need:
                # Trailing lines (RINEX 3 orbit 7) may be partly blank; a short line reads as zeros.
                orb += [_fields(b.ljust(80), orb_cols[:2]) for b in body[need:need + 1]]
            if sys_ == "R":
                rec = _glonass_record(sat, ep, head, orb)
                nav.glonass.setdefault(sat, []).append(rec)
                nav.glonass_freq_num[sat] = rec.freq_num
            else:
                rec = _kepler_record(sat, ep, head, orb)
                nav.kepler.setdefault(sat, []).append(rec)
            n_ok += 1
        except (_Malformed, ValueError, IndexError, OverflowError) as err:
            skip(line_no, str(err))
    if n_bad:
        msg = f"{path}: {n_bad} malformed navigation record(s) skipped, {n_ok} read"
        log.warning(msg)
    return n_ok, n_bad


def _dedupe_sort(records: list, key) -> list:
    """Sort by toe (stable: file order among equals) and drop exact repeats (the same broadcast twice)."""
    seen = set()
    out = []
    for r in sorted(records, key=lambda r: r.toe_gps_s):
        k = key(r)
        if k in seen:
            continue
        seen.add(k)
        out.append(r)
    return out


def read_rinex_nav(paths) -> NavData:
    """Read and merge RINEX navigation files.

    Args:
        paths: one path or a list of paths (plain or gzip-compressed, recognised by magic bytes).

    Returns:
        NavData with ephemerides per satellite sorted by ``toe_gps_s`` (exact duplicates across files
        removed), the first GPS Klobuchar coefficients found, GLONASS frequency numbers and warnings
        about skipped records.

    Raises:
        InputFileError: a file that cannot be read, is empty, is not a navigation file or has an
            unsupported version (names the file and line).
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    nav = NavData()
    for p in paths:
        path = Path(p)
        _read_one(path, nav)
        nav.paths.append(str(path))
    for sat, recs in nav.kepler.items():
        nav.kepler[sat] = _dedupe_sort(recs, lambda r: (r.toe_gps_s, r.toc_gps_s, r.iode, r.af0, r.data_source,
                                                         r.m0))
    for sat, recs in nav.glonass.items():
        nav.glonass[sat] = _dedupe_sort(recs, lambda r: (r.toe_gps_s, r.tau_n_s, r.pos_ecef_m))
    return nav
