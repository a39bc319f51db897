"""RINEX observation files (2.10/2.11 and 3.02-3.05): reader and RINEX 3.04 writer.

The reader normalises everything at the edge: RINEX 2 observation types become RINEX 3 codes, epoch
times become GPST ``t_gps_s`` whatever the file's time system, and per system and band one signal is
selected per satellite by a priority list (:data:`fgo_nav.gnss.constants.SIGNAL_PRIORITY`). Code,
phase, Doppler and strength of a satellite always come from the same signal (e.g. C1C/L1C/D1C/S1C).

Speed: the epoch structure is scanned line by line in Python, but the observation fields (F14.3 plus
LLI and SSI digits) of all satellites of one system are decoded at once with numpy on a fixed-width
byte matrix; only fields that are not in canonical F14.3 form fall back to ``float()``.

Time precision: ``t_gps_s`` is float64, whose spacing is 2.4e-7 s around 2020 (1.3e9 s), so an epoch
time is the double nearest to the written value (error <= 1.2e-7 s). The integer seconds and the
written fraction are added in one rounding step, so nothing else is lost.
"""

from __future__ import annotations

import datetime
import gzip
import logging
import math
import re
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fgo_nav.errors import InputFileError
from fgo_nav.gnss import constants
from fgo_nav.gnss.timesys import BDT_MINUS_GPST_S, GPS_EPOCH, datetime_to_gps_s, glonass_to_gps_s
from fgo_nav.records import LLI_HALF_CYCLE, LLI_SLIP, ObsData, ObsEpoch, ObsHeader

logger = logging.getLogger(__name__)

__all__ = ["read_rinex_obs", "write_rinex_obs"]

_SUPPORTED_VERSIONS = {210: 2.10, 211: 2.11, 302: 3.02, 303: 3.03, 304: 3.04, 305: 3.05}
_MAX_DETAILED_WARNINGS = 100
_FIELD_W = 16          # F14.3 + LLI digit + SSI digit
_VALUE_W = 14

# RINEX 2 observation types (type letter + band digit, or P1/P2) -> RINEX 3 attribute, per system.
# Phase/Doppler/strength of a band get the attribute of the code chosen for that band (see
# _v2_attribute_table), so that C, L, D, S pair up as one signal.
_V2_CODE_ATTR = {
    "G": {"C1": "1C", "P1": "1W", "C2": "2X", "P2": "2W", "C5": "5X"},
    "R": {"C1": "1C", "P1": "1P", "C2": "2C", "P2": "2P"},
    "E": {"C1": "1X", "C5": "5X", "C7": "7X", "C8": "8X", "C6": "6X"},
    "C": {"C1": "2I", "C2": "2I", "C7": "7I", "C6": "6I"},
    "J": {"C1": "1C", "C2": "2X", "C5": "5X"},
    "S": {"C1": "1C", "C5": "5X"},
}
# Attribute of L/D/S of a band when the header lists no code on that band.
_V2_DEFAULT_ATTR = {
    "G": {"1": "1C", "2": "2W", "5": "5X"},
    "R": {"1": "1C", "2": "2C"},
    "E": {"1": "1X", "5": "5X", "7": "7X", "8": "8X", "6": "6X"},
    "C": {"1": "2I", "2": "2I", "7": "7I", "6": "6I"},
    "J": {"1": "1C", "2": "2X", "5": "5X"},
    "S": {"1": "1C", "5": "5X"},
}
_V2_SYSTEMS = ("G", "R", "E", "S", "C", "J")

_V2_EPOCH_RE = re.compile(
    rb"^ [ \d]\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d[ \d]{2}\d\.\d{7}  [0-6](?:  \d| \d\d|\d\d\d)")
_V2_SAT_RE = re.compile(rb"^[A-Z ][ \d]\d$")
_V2_EVENT_RE = re.compile(rb"^ {28}[2-5](?:  \d| \d\d|\d\d\d)")

_TIME_SYSTEMS = {"GPS": "GPS", "GLO": "GLO", "GAL": "GAL", "BDT": "BDT", "QZS": "GPS", "IRN": "GPS"}


# --------------------------------------------------------------------------------------------------
# Reading
@dataclass
class _Epoch:
    t_gps_s: float
    flag: int
    clk_s: float
    line: int                       # 1-based line number of the epoch line
    rec_lines: list[int] = field(default_factory=list)   # 0-based line index of each satellite record
    sats: list[bytes] | None = None  # RINEX 2: satellite ids from the epoch line


class _Warnings:
    """Detailed warnings (capped, never unbounded memory) plus counters."""

    def __init__(self, path: str):
        self.path = path
        self.items: list[str] = []
        self.n_dropped = 0
        self.n_malformed = 0

    def add(self, line: int | None, msg: str) -> None:
        if len(self.items) < _MAX_DETAILED_WARNINGS:
            where = f"{self.path}, line {line}" if line is not None else self.path
            self.items.append(f"{where}: {msg}")
        else:
            self.n_dropped += 1

    def malformed(self, line: int, msg: str) -> None:
        self.n_malformed += 1
        self.add(line, f"malformed epoch skipped: {msg}")

    def finish(self) -> list[str]:
        out = list(self.items)
        if self.n_dropped:
            out.append(f"{self.path}: {self.n_dropped} further warnings not listed")
        return out


def _gunzip(raw: bytes, path: Path) -> tuple[bytes, bool]:
    """Decompress (multi-member) gzip; a truncated stream yields what was written before the cut."""
    out = []
    data = raw
    while data:
        d = zlib.decompressobj(16 + zlib.MAX_WBITS)
        try:
            out.append(d.decompress(data))
        except zlib.error as err:
            if not out:
                raise InputFileError(path, f"corrupt gzip file: {err}") from None
            return b"".join(out), False
        if not d.eof:
            return b"".join(out), False
        data = d.unused_data.lstrip(b"\x00")
        if data[:2] != b"\x1f\x8b":
            break
    return b"".join(out), True


def _open_bytes(path: Path) -> bytes:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except OSError as err:
        raise InputFileError(path, f"cannot read file: {err}") from None
    if raw[:2] == b"\x1f\x8b":
        raw, complete = _gunzip(raw, path)
        if not complete:
            logger.warning("%s: gzip stream truncated or damaged; reading the %d bytes recovered", path, len(raw))
    return raw


def _merge_priority(signal_priority) -> dict[str, dict[str, tuple[str, ...]]]:
    table = {s: dict(b) for s, b in constants.SIGNAL_PRIORITY.items()}
    if signal_priority:
        for sys_, bands in signal_priority.items():
            table.setdefault(sys_, {})
            for band, codes in bands.items():
                table[sys_][band] = tuple(codes)
    return table


def _f(text: str, path, line: int, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise InputFileError(path, f"bad {what}: {text.strip()!r}", line) from None


def _parse_header(lines: list[bytes], path: Path) -> tuple[dict, int]:
    """Header fields and the index of the first data line."""
    if not lines or not any(l.strip() for l in lines):
        raise InputFileError(path, "empty file", 1)
    first = lines[0].decode("latin-1")
    if "COMPACT RINEX" in first or "CRINEX" in first[60:]:
        raise InputFileError(path, "Hatanaka-compressed RINEX (CRINEX); decompress it with crx2rnx first", 1)
    if first[60:80].strip() != "RINEX VERSION / TYPE":
        raise InputFileError(path, "not a RINEX file: line 1 must carry the label 'RINEX VERSION / TYPE', "
                             f"found {first.rstrip()[:80]!r}", 1)
    ftype = first[20:21]
    if ftype != "O":
        kind = {"N": "navigation", "G": "GLONASS navigation", "H": "SBAS navigation", "M": "meteorological",
                "C": "clock"}.get(ftype, f"type {ftype!r}")
        raise InputFileError(path, f"not a RINEX observation file (RINEX file type {ftype!r}: {kind} data)", 1)
    vtext = first[:9].strip()
    try:
        vkey = int(round(float(vtext) * 100))
    except (ValueError, OverflowError):     # OverflowError: "inf"
        vkey = -1
    if vkey not in _SUPPORTED_VERSIONS:
        raise InputFileError(path, f"unsupported RINEX version {vtext or '(blank)'}; expected 2.10-2.11 or 3.02-3.05", 1)
    hdr = {
        "version": _SUPPORTED_VERSIONS[vkey], "file_system": first[40:41].strip() or "G",
        "marker_name": "", "approx_pos": None, "delta_hen": np.zeros(3), "obs_types": {}, "interval": None,
        "time_system": "", "glonass_slots": {}, "receiver_type": "", "scale": {}, "v2_types": [],
        "warnings": [],
    }
    v3 = hdr["version"] >= 3.0
    cur_sys = None          # continuation of SYS / # / OBS TYPES
    v2_count = 0
    n = len(lines)
    for i in range(1, n):
        s = lines[i].decode("latin-1").rstrip("\r\n")
        label = s[60:80].strip()
        if not label and s.rstrip().endswith("END OF HEADER"):
            label = "END OF HEADER"        # some writers misplace this one label
        if label == "END OF HEADER":
            if v3 and not hdr["obs_types"] or not v3 and not hdr["v2_types"]:
                raise InputFileError(path, "header lists no observation types "
                                     f"({'SYS / # / OBS TYPES' if v3 else '# / TYPES OF OBSERV'} missing)", i + 1)
            for sys_, v in hdr["obs_types"].items():
                if len(v) - 1 != v[0]:
                    raise InputFileError(path, f"SYS / # / OBS TYPES of system {sys_} announces {v[0]} types but "
                                         f"lists {len(v) - 1}", hdr["_obs_line"][sys_])
            if not v3 and len(hdr["v2_types"]) < v2_count:
                raise InputFileError(path, f"'# / TYPES OF OBSERV' announces {v2_count} types but lists "
                                     f"{len(hdr['v2_types'])}", i + 1)
            if not v3:
                del hdr["v2_types"][v2_count:]
            return hdr, i + 1
        if (v3 and s.startswith(">")) or (not v3 and _V2_EPOCH_RE.match(lines[i])):
            raise InputFileError(path, "END OF HEADER missing before the first epoch", i + 1)
        if label == "MARKER NAME":
            hdr["marker_name"] = s[:60].strip()
        elif label == "APPROX POSITION XYZ":
            xyz = np.array([_f(s[k:k + 14], path, i + 1, "APPROX POSITION XYZ") for k in (0, 14, 28)])
            hdr["approx_pos"] = None if not np.any(xyz) else xyz
            if not (np.isfinite(xyz).all() and np.all(np.abs(xyz) < 1e8)):     # beyond any orbit: unusable
                hdr["approx_pos"] = None
                hdr["warnings"].append((i + 1, f"APPROX POSITION XYZ {s[:42].strip()!r} ignored (not a position)"))
        elif label == "ANTENNA: DELTA H/E/N":
            hdr["delta_hen"] = np.array([_f(s[k:k + 14] or "0", path, i + 1, "ANTENNA: DELTA H/E/N")
                                         for k in (0, 14, 28)])
            if not (np.isfinite(hdr["delta_hen"]).all() and np.all(np.abs(hdr["delta_hen"]) < 1e4)):
                hdr["delta_hen"] = np.zeros(3)
                hdr["warnings"].append((i + 1, f"ANTENNA: DELTA H/E/N {s[:42].strip()!r} ignored (taken as 0)"))
        elif label == "REC # / TYPE / VERS":
            hdr["receiver_type"] = s[20:40].strip()
        elif label == "INTERVAL":
            txt = s[:10].strip()
            if txt:
                val = _f(txt, path, i + 1, "INTERVAL")
                hdr["interval"] = val if 0 < val < 1e7 else None       # also drops nan and inf
        elif label == "TIME OF FIRST OBS":
            hdr["time_system"] = s[48:51].strip()
        elif label == "SYS / # / OBS TYPES":
            if s[0:1].strip():
                cur_sys = s[0]
                try:
                    cnt = int(s[3:6])
                except ValueError:
                    raise InputFileError(path, f"bad number of observation types {s[3:6]!r}", i + 1) from None
                hdr["obs_types"][cur_sys] = [cnt]
                hdr.setdefault("_obs_line", {})[cur_sys] = i + 1
            elif cur_sys is None:
                raise InputFileError(path, "SYS / # / OBS TYPES continuation without a system", i + 1)
            hdr["obs_types"][cur_sys].extend(s[7 + 4 * k:10 + 4 * k].strip() for k in range(13)
                                             if s[7 + 4 * k:10 + 4 * k].strip())
        elif label == "# / TYPES OF OBSERV":
            if s[:6].strip():
                try:
                    v2_count = int(s[:6])
                except ValueError:
                    raise InputFileError(path, f"bad number of observation types {s[:6]!r}", i + 1) from None
            hdr["v2_types"].extend(s[6 * k + 10:6 * k + 12].strip() for k in range(9)
                                   if s[6 * k + 10:6 * k + 12].strip())
        elif label == "GLONASS SLOT / FRQ #":
            for k in range(8):
                sat = s[4 + 7 * k:7 + 7 * k]
                frq = s[8 + 7 * k:10 + 7 * k]
                if sat.strip() and frq.strip():
                    try:
                        hdr["glonass_slots"][f"R{int(sat[1:]):02d}"] = int(frq)
                    except ValueError:
                        raise InputFileError(path, f"bad GLONASS SLOT / FRQ # entry {s[4 + 7 * k:10 + 7 * k]!r}",
                                             i + 1) from None
        elif label == "SYS / SCALE FACTOR":
            sys_ = s[0:1].strip() or hdr.get("_scale_sys")
            hdr["_scale_sys"] = sys_
            try:
                fac = int(s[2:6]) if s[2:6].strip() else hdr.get("_scale_fac", 1)
            except ValueError:
                raise InputFileError(path, f"bad scale factor {s[2:6]!r}", i + 1) from None
            hdr["_scale_fac"] = fac
            # A1,1X,I4,2X,I2,12(1X,A3)
            types = [s[11 + 4 * k:14 + 4 * k].strip() for k in range(12) if s[11 + 4 * k:14 + 4 * k].strip()]
            hdr["scale"].setdefault(sys_, {})
            if not types and s[0:1].strip():
                hdr["scale"][sys_]["*"] = fac
            for t in types:
                hdr["scale"][sys_][t] = fac
    raise InputFileError(path, "END OF HEADER not found", n)


def _v2_attribute_table(v2_types: list[str], priority) -> dict[str, list[str]]:
    """RINEX 3 codes of the RINEX 2 types, per system."""
    out = {}
    for sys_ in _V2_SYSTEMS:
        code_attr = _V2_CODE_ATTR[sys_]
        # Per band digit, the attribute of the code that the priority list prefers among those present.
        band_attr = {}
        present = {code_attr[t] for t in v2_types if t in code_attr}
        for digit in {t[1:2] for t in v2_types}:
            cands = [a for a in present if a[0] == digit or (sys_ == "C" and digit in "12" and a[0] in "12")]
            if not cands:
                band_attr[digit] = _V2_DEFAULT_ATTR[sys_].get(digit, digit + "X")
                continue
            order = [c for band in priority.get(sys_, {}).values() for c in band]
            cands.sort(key=lambda a: order.index(a) if a in order else len(order))
            band_attr[digit] = cands[0]
        codes = []
        for t in v2_types:
            if t in code_attr:
                codes.append("C" + code_attr[t])
            elif len(t) == 2 and t[0] in "CLDS" and t[1].isdigit():
                codes.append(t[0] + band_attr[t[1]])
            else:
                codes.append(t)           # unknown type: kept verbatim, never selected
        out[sys_] = codes
    return out


def _epoch_time(y: int, mo: int, d: int, h: int, mi: int, sec_txt: str, time_system: str,
                day_cache: dict) -> float:
    """GPST of an epoch; integer part exact, the written fraction added in one rounding."""
    sec_txt = sec_txt.strip()
    whole_txt, _, frac_txt = sec_txt.partition(".")
    whole = int(whole_txt)
    if not frac_txt.isdigit() and frac_txt != "":
        raise ValueError(sec_txt)
    frac = float("0." + frac_txt) if frac_txt else 0.0
    if not (1 <= mo <= 12 and 1 <= d <= 31 and 0 <= h <= 23 and 0 <= mi <= 59 and 0 <= whole <= 60):
        raise ValueError("date out of range")
    if time_system == "GLO":
        return glonass_to_gps_s(y, mo, d, h, mi, whole) + frac
    key = (y, mo, d)
    day = day_cache.get(key)
    if day is None:
        day = day_cache[key] = datetime_to_gps_s(y, mo, d)
    t_int = day + (h * 3600 + mi * 60 + whole)
    if time_system == "BDT":
        t_int -= BDT_MINUS_GPST_S
    return t_int + frac


def _check_event_block(lines, start: int, n: int, warn: _Warnings) -> None:
    for j in range(start, min(start + n, len(lines))):
        label = lines[j][60:80].strip()
        if label in (b"SYS / # / OBS TYPES", b"# / TYPES OF OBSERV", b"SYS / SCALE FACTOR"):
            warn.add(j + 1, f"{label.decode()} redefined inside the file: not supported, the header's "
                     "definition is kept")


def _skip_records(lines, start: int, n: int, is_epoch_line) -> int:
    """Index after ``n`` special records, stopping early at an epoch line (a wrong count)."""
    j = start
    end = min(start + n, len(lines))
    while j < end and not is_epoch_line(lines[j]):
        j += 1
    return j


_SAT_RE = re.compile(rb"^[A-Z][ \d]\d")


def _looks_like_sat(line: bytes) -> bool:
    return _SAT_RE.match(line) is not None


def _scan_v3(lines, start, path, time_system, warn: _Warnings, slip_records: list | None = None) -> list[_Epoch]:
    epochs: list[_Epoch] = []
    n = len(lines)
    i = start
    day_cache: dict = {}
    n_events = 0
    while i < n:
        line = lines[i]
        if not line.startswith(b">"):
            if line.strip():
                # Stray line between epochs: resynchronise on the next epoch line.
                j = i + 1
                while j < n and not lines[j].startswith(b">"):
                    j += 1
                warn.add(i + 1, f"{j - i} line(s) outside any epoch skipped")
                i = j
            else:
                i += 1
            continue
        s = line.decode("latin-1")
        try:
            flag = int(s[29:32])
            nrec = int(s[32:35])
            if nrec < 0:
                raise ValueError
        except ValueError:
            warn.malformed(i + 1, f"bad epoch flag or satellite count in {s.rstrip()!r}")
            i += 1
            continue
        if 2 <= flag <= 5 or flag == 6:
            if flag == 5:
                n_events += 1
            elif flag != 6:
                warn.add(i + 1, f"special record (epoch flag {flag}) with {nrec} header line(s) skipped")
                _check_event_block(lines, i + 1, nrec, warn)
            j6 = _skip_records(lines, i + 1, nrec, lambda b: b.startswith(b">"))
            if flag == 6 and slip_records is not None:
                # cycle-slip records: the satellites listed slipped at this epoch (their LLI is set later)
                try:
                    y, mo, d, h, mi = (int(v) for v in s[1:18].split())
                    t6 = _epoch_time(y, mo, d, h, mi, s[18:29], time_system, day_cache)
                    slip_records.append((t6, {lines[k][:3].decode("latin-1") for k in range(i + 1, j6)
                                              if _looks_like_sat(lines[k])}, i + 1))
                except (ValueError, OverflowError):
                    warn.malformed(i + 1, f"bad epoch line {s.rstrip()!r}")
            i = j6
            continue
        if flag > 6:
            warn.malformed(i + 1, f"epoch flag {flag} not in 0-6")
            i += 1
            continue
        try:
            y, mo, d, h, mi = (int(v) for v in s[1:18].split())
            t = _epoch_time(y, mo, d, h, mi, s[18:29], time_system, day_cache)
            rest = s[35:].split()
            clk = float(rest[0]) if rest else 0.0
            if not math.isfinite(clk):
                raise ValueError("receiver clock offset not finite")
        except (ValueError, OverflowError):
            warn.malformed(i + 1, f"bad epoch line {s.rstrip()!r}")
            i += 1
            continue
        ep = _Epoch(t, flag, clk, i + 1)
        j = i + 1
        bad = None
        while j < n and len(ep.rec_lines) < nrec:
            if lines[j].startswith(b">"):
                bad = f"epoch line announces {nrec} satellites, found {len(ep.rec_lines)}"
                break
            if not _looks_like_sat(lines[j]):
                bad = f"line {j + 1} is not a satellite record"
                j += 1
                break
            ep.rec_lines.append(j)
            j += 1
        if bad is None and len(ep.rec_lines) < nrec:
            bad = f"file ends after {len(ep.rec_lines)} of {nrec} satellite records"
        if bad is None:
            k = j
            while k < n and not lines[k].strip():
                k += 1
            if k < n and _looks_like_sat(lines[k]):
                bad = f"more satellite records than the {nrec} announced"
        if bad is not None:
            warn.malformed(i + 1, bad)
            i = j
            continue
        epochs.append(ep)
        i = j
    if n_events:
        warn.add(None, f"{n_events} external event record(s) (epoch flag 5) ignored")
    return epochs


def _scan_v2(lines, start, path, n_types, time_system, warn: _Warnings) -> list[_Epoch]:
    epochs: list[_Epoch] = []
    n = len(lines)
    i = start
    day_cache: dict = {}
    nl_per_sat = max(1, -(-n_types // 5))
    n_events = 0

    def is_epoch(b: bytes) -> bool:
        return bool(_V2_EPOCH_RE.match(b) or _V2_EVENT_RE.match(b))

    while i < n:
        line = lines[i]
        if not is_epoch(line):
            if line.strip():
                j = i + 1
                while j < n and not is_epoch(lines[j]):
                    j += 1
                warn.add(i + 1, f"{j - i} line(s) outside any epoch skipped")
                i = j
            else:
                i += 1
            continue
        s = line.decode("latin-1")
        flag = int(s[28])
        nrec = int(s[29:32])
        if 2 <= flag <= 5:
            if flag == 5:
                n_events += 1
            else:
                warn.add(i + 1, f"special record (epoch flag {flag}) with {nrec} header line(s) skipped")
                _check_event_block(lines, i + 1, nrec, warn)
            i = _skip_records(lines, i + 1, nrec, is_epoch)
            continue
        n_sat_lines = max(1, -(-nrec // 12))
        sat_txt = s[32:68]
        for k in range(1, n_sat_lines):
            if i + k < n:
                sat_txt += lines[i + k].decode("latin-1")[32:68].ljust(36)
        if flag == 6:
            i = _skip_records(lines, i + 1, n_sat_lines - 1 + nrec * nl_per_sat, is_epoch)
            continue
        try:
            y2, mo, d, h, mi = (int(v) for v in s[1:15].split())
            y = y2 + (1900 if y2 >= 80 else 2000) if y2 < 100 else y2
            t = _epoch_time(y, mo, d, h, mi, s[15:26], time_system, day_cache)
            clk_txt = s[68:80].strip()
            clk = float(clk_txt) if clk_txt else 0.0
            if not math.isfinite(clk):
                raise ValueError("receiver clock offset not finite")
        except (ValueError, OverflowError):
            warn.malformed(i + 1, f"bad epoch line {s.rstrip()!r}")
            i += 1
            continue
        sats = [sat_txt[3 * k:3 * k + 3].encode("latin-1") for k in range(nrec)]
        ep = _Epoch(t, flag, clk, i + 1, sats=sats)
        j = i + n_sat_lines
        bad = None
        if j > n:
            bad = "file ends inside the satellite list"
        elif not all(_V2_SAT_RE.match(sat) for sat in sats):
            bad = f"satellite list {sat_txt.rstrip()!r} does not hold {nrec} satellites"
        else:
            for k in range(1, n_sat_lines):
                if is_epoch(lines[i + k]):
                    bad = f"satellite list of {nrec} satellites is incomplete"
                    break
        if bad is not None:
            # A wrong satellite count: the next epoch may lie inside the lines it announced.
            warn.malformed(i + 1, bad)
            i += 1
            continue
        need = nrec * nl_per_sat
        if bad is None:
            while j < n and len(ep.rec_lines) < need:
                if is_epoch(lines[j]):
                    bad = (f"epoch line announces {nrec} satellites, found records for "
                           f"{len(ep.rec_lines) // nl_per_sat}")
                    break
                ep.rec_lines.append(j)
                j += 1
            if bad is None and len(ep.rec_lines) < need:
                bad = "file ends inside the epoch's observation records"
        if bad is None:
            k = j
            while k < n and not lines[k].strip():
                k += 1
            if k < n and not is_epoch(lines[k]):
                bad = f"more observation records than the {nrec} satellites announced"
        if bad is not None:
            warn.malformed(i + 1, bad)
            i = max(j, i + 1)
            continue
        epochs.append(ep)
        i = j
    if n_events:
        warn.add(None, f"{n_events} external event record(s) (epoch flag 5) ignored")
    return epochs


_POW10 = 10 ** np.arange(9, -1, -1, dtype=np.int64)


def _parse_fields(mat: np.ndarray, col: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decode one F14.3 column of a fixed-width byte matrix.

    Returns:
        values (NaN where blank), lli digit (0 where blank), and a mask of fields that are neither
        blank nor valid numbers.
    """
    blk = mat[:, col:col + _VALUE_W]
    nrow = blk.shape[0]
    space = blk == 32
    blank = space.all(axis=1)
    dig = (blk >= 48) & (blk <= 57)
    minus = blk == 45
    cat = np.where(space[:, :10], 0, np.where(minus[:, :10], 1, np.where(dig[:, :10], 2, 9)))
    canonical = ((blk[:, 10] == 46) & dig[:, 11:14].all(axis=1) & (cat.max(axis=1) <= 2)
                 & (np.diff(cat, axis=1) >= 0).all(axis=1) & (minus[:, :10].sum(axis=1) <= 1)
                 & ~blank)
    digits = np.where(dig, blk.astype(np.int64) - 48, 0)
    ipart = digits[:, :10] @ _POW10
    fpart = digits[:, 11] * 100 + digits[:, 12] * 10 + digits[:, 13]
    val = (ipart * 1000 + fpart) / 1000.0
    val = np.where(minus[:, :10].any(axis=1), -val, val)
    val[~canonical] = np.nan
    bad = np.zeros(nrow, bool)
    other = np.flatnonzero(~canonical & ~blank)
    for r in other:      # rare: non-canonical layout written by some converters (e.g. "1.5D+03", shifted)
        txt = bytes(blk[r]).decode("latin-1").strip().replace("D", "E").replace("d", "e")
        try:
            v = float(txt)
            val[r] = v if math.isfinite(v) else np.nan
            bad[r] = not math.isfinite(v)
        except ValueError:
            bad[r] = True
    lli_c = mat[:, col + _VALUE_W] if mat.shape[1] > col + _VALUE_W else np.full(nrow, 32, np.uint8)
    lli = np.where((lli_c >= 48) & (lli_c <= 57), lli_c.astype(np.int16) - 48, 0).astype(np.int8)
    return val, lli, bad


def _carrier_key(sys_: str, code: str) -> str:
    # RINEX 3.02 names BeiDou B1I band "1", 3.03+ band "2": the same carrier.
    if sys_ == "C" and code[0] in "12":
        return "2"
    return code[0]


def read_rinex_obs(path, bands=("L1",), systems=None, signal_priority=None) -> ObsData:
    """Read a RINEX 2.10/2.11 or 3.02-3.05 observation file (plain or gzip).

    Args:
        path: file name; gzip is detected by its magic bytes.
        bands: bands to keep, a subset of ``("L1", "L2", "L5")``, in the column order wanted.
        systems: system letters to keep (None: all of G, R, E, C, J). SBAS, NavIC and unknown systems
            are always dropped (counted in the log).
        signal_priority: overrides of :data:`fgo_nav.gnss.constants.SIGNAL_PRIORITY` (system -> band
            -> codes such as ``"1C"``); entries not given keep the default.

    Returns:
        ObsData with epochs in time order (GPST). Satellites with neither code, phase nor Doppler on
        any kept band are left out of an epoch. Per satellite and epoch, each band holds the first
        signal of the priority list that has a code or phase value; when the signal used for a
        satellite changes, the slip bit is set on its phase LLI.

    Raises:
        InputFileError: unreadable, empty, non-observation or unsupported-version file, broken header.
        ValueError: unknown band or system requested.
    """
    path = Path(path)
    bands = tuple(dict.fromkeys((bands,) if isinstance(bands, str) else bands))
    for b in bands:
        if b not in constants.BANDS:
            raise ValueError(f"unknown band {b!r}; expected a subset of {constants.BANDS}")
    if not bands:
        raise ValueError("bands must not be empty")
    if systems is None:
        wanted = set(constants.SYSTEMS)
    else:
        wanted = set(systems)
        unknown = wanted - set(constants.SYSTEMS)
        if unknown:
            raise ValueError(f"unknown systems {sorted(unknown)}; expected letters of {constants.SYSTEMS}")
    priority = _merge_priority(signal_priority)

    raw = _open_bytes(path)
    if not raw.strip():
        raise InputFileError(path, "empty file", 1)
    lines = raw.replace(b"\r", b"").split(b"\n")
    if lines and not lines[-1]:
        lines.pop()         # the final newline does not start another line
    hdr, data_start = _parse_header(lines, path)
    version = hdr["version"]
    v3 = version >= 3.0

    if v3:
        obs_types = {s: tuple(v[1:]) for s, v in hdr["obs_types"].items()}
    else:
        obs_types = _v2_attribute_table(hdr["v2_types"], priority)

    fs = hdr["file_system"]
    ts = hdr["time_system"] or {"R": "GLO", "E": "GAL", "C": "BDT"}.get(fs, "GPS")
    if ts not in _TIME_SYSTEMS:
        raise InputFileError(path, f"unsupported time system {ts!r} in TIME OF FIRST OBS; expected GPS, GLO, "
                             "GAL, BDT, QZS or IRN")
    time_system = _TIME_SYSTEMS[ts]

    warn = _Warnings(str(path))
    for line_no, msg in hdr["warnings"]:
        warn.add(line_no, msg)
    slip_records: list = []
    if v3:
        epochs = _scan_v3(lines, data_start, path, time_system, warn, slip_records)
    else:
        epochs = _scan_v2(lines, data_start, path, len(hdr["v2_types"]), time_system, warn)

    # Time order and duplicates, decided before decoding so records are decoded in final order.
    t_arr = np.array([e.t_gps_s for e in epochs], dtype=np.float64)
    n_back = int(np.count_nonzero(np.diff(t_arr) < 0)) if len(t_arr) > 1 else 0
    order = np.argsort(t_arr, kind="stable")
    if n_back:
        warn.add(None, f"{n_back} epoch(s) out of time order; epochs sorted by time")
    epochs = [epochs[k] for k in order]

    signals, rows = _decode(lines, epochs, obs_types, hdr["scale"], version, bands, wanted, priority, warn)

    # Assemble epochs (malformed and duplicated ones were dropped by _decode and reported there).
    kept_epochs, rec_epoch, sats_arr, code, phase, dopp, cn0, lli = rows
    bounds = np.searchsorted(rec_epoch, np.arange(len(epochs) + 1))
    out: list[ObsEpoch] = []
    for k in np.flatnonzero(kept_epochs):
        a, b = bounds[k], bounds[k + 1]
        e = epochs[k]
        out.append(ObsEpoch(e.t_gps_s, e.flag, sats_arr[a:b].tolist(), code[a:b], phase[a:b], dopp[a:b],
                            cn0[a:b], lli[a:b], e.clk_s))

    if slip_records:
        _apply_slip_records(out, slip_records, warn)
    if warn.n_malformed:
        logger.warning("%s: %d malformed epoch(s) skipped", path, warn.n_malformed)

    systems_seen = list(obs_types) if v3 else sorted({s[0] for e in out for s in e.sats} | ({fs} - {"M"}))
    header = ObsHeader(
        path=str(path), version=version, marker_name=hdr["marker_name"], approx_pos_ecef_m=hdr["approx_pos"],
        antenna_delta_hen_m=hdr["delta_hen"],
        obs_types={s: tuple(obs_types[s]) for s in systems_seen if s in obs_types},
        interval_s=hdr["interval"], time_system=ts, glonass_slots=dict(hdr["glonass_slots"]),
        receiver_type=hdr["receiver_type"])
    return ObsData(header=header, bands=bands, epochs=out, signals=signals, warnings=warn.finish())


def _apply_slip_records(out: list[ObsEpoch], slip_records: list, warn: _Warnings) -> None:
    """Epoch-flag-6 records: set the slip bit of the listed satellites' phases at the epoch of the same time."""
    times = np.array([e.t_gps_s for e in out])
    n_set = 0
    for t6, sats, line_no in slip_records:
        k = int(np.searchsorted(times, t6 - 1e-6))
        if k >= len(out) or abs(times[k] - t6) > 1e-6:
            warn.add(line_no, "cycle-slip record (epoch flag 6) without an observation epoch of the same time")
            continue
        ep = out[k]
        for i, sat in enumerate(ep.sats):
            if sat in sats:
                has = ~np.isnan(ep.phase_cyc[i])
                ep.lli[i, has] |= LLI_SLIP
                n_set += int(has.any())
    warn.add(None, f"{len(slip_records)} cycle-slip record(s) (epoch flag 6): loss of lock set on {n_set} "
             "satellite phase(s)")


def _decode(lines, epochs, obs_types, scale, version, bands, wanted, priority, warn: _Warnings):
    """Decode all satellite records of all epochs, system by system, on fixed-width byte matrices."""
    v3 = version >= 3.0
    nb = len(bands)
    # Records per system: (epoch index, line index) in RINEX 3, (epoch index, (sat id, lines)) in RINEX 2.
    by_sys: dict[str, list] = {}
    epoch_bad = np.zeros(len(epochs), bool)
    dropped = Counter()
    if v3:
        for ei, e in enumerate(epochs):
            for j in e.rec_lines:
                ln = lines[j]
                by_sys.setdefault(chr(ln[0]) if ln else " ", []).append((ei, j))
    else:
        nl = max(1, -(-len(next(iter(obs_types.values()))) // 5))
        for ei, e in enumerate(epochs):
            for k, sat in enumerate(e.sats):
                sys_ = chr(sat[0]) if sat[0] != 32 else "G"
                by_sys.setdefault(sys_, []).append((ei, (sat, e.rec_lines[k * nl:(k + 1) * nl])))

    sys_results = []   # per system: epoch index, sats, values by observable, lli, selected signal, line
    chosen: dict[tuple[str, str], Counter] = {}
    n_carrier_drop = 0
    for sys_, recs in by_sys.items():
        if sys_ not in obs_types:
            if "A" <= sys_ <= "Z" and sys_ not in ("S", "I"):
                what = f"satellite of system {sys_!r} not declared in the header"
            elif "A" <= sys_ <= "Z":
                dropped[sys_] += len(recs)
                continue
            else:
                what = f"bad satellite id {sys_!r}"
            for ei, ref in recs:
                if not epoch_bad[ei]:
                    epoch_bad[ei] = True
                    ln = ref + 1 if v3 else (ref[1][0] + 1 if ref[1] else epochs[ei].line)
                    warn.malformed(epochs[ei].line, f"{what} (line {ln})")
            continue
        if sys_ not in wanted:
            dropped[sys_] += len(recs)
            continue
        types = obs_types[sys_]
        nt = len(types)
        W = 3 + _FIELD_W * nt
        ei_arr = np.fromiter((r[0] for r in recs), dtype=np.int64, count=len(recs))
        if v3:
            buf = b"".join([lines[j][:W].ljust(W) for _, j in recs])
            line_no = np.fromiter((r[1] + 1 for r in recs), dtype=np.int64, count=len(recs))
        else:
            parts = []
            for _, (sat, lns) in recs:
                parts.append(sat + b"".join(lines[j][:80].ljust(80) for j in lns))
            W = 3 + 80 * len(recs[0][1][1]) if recs else W
            buf = b"".join(p[:W].ljust(W) for p in parts)
            line_no = np.fromiter((r[1][1][0] + 1 for r in recs), dtype=np.int64, count=len(recs))
        mat = np.frombuffer(buf, dtype=np.uint8).reshape(len(recs), W)
        # Satellite ids: "G 8" -> "G08"; v2 blank system letter -> G.
        idb = mat[:, :3].copy()
        idb[:, 0] = ord(sys_)
        idb[:, 1:3][idb[:, 1:3] == 32] = 48
        digit_ok = (idb[:, 1:3] >= 48) & (idb[:, 1:3] <= 57)
        id_ok = digit_ok.all(axis=1)
        idb[:, 1:3][~digit_ok] = 48      # keeps the ids ASCII; those records are rejected below
        sats = idb.view("S3").ravel().astype("U3")
        row_bad = ~id_ok
        # Columns needed: every C/L/D/S of every candidate signal of the kept bands.
        cand = {}
        for band in bands:
            cl = []
            for c in priority.get(sys_, {}).get(band, ()):
                idx = {o: (types.index(o + c) if o + c in types else None) for o in "CLDS"}
                if idx["C"] is not None or idx["L"] is not None:
                    cl.append((c, idx))
            cand[band] = cl
        parsed = {}
        sys_scale = scale.get(sys_, {})
        for band in bands:
            for c, idx in cand[band]:
                for o, k in idx.items():
                    if k is None or k in parsed:
                        continue
                    val, lli_k, bad_k = _parse_fields(mat, 3 + _FIELD_W * k)
                    fac = sys_scale.get(types[k], sys_scale.get("*", 1))
                    if fac != 1:
                        val = val / fac
                    parsed[k] = (val, lli_k)
                    row_bad |= bad_k
        n = len(recs)
        nan = np.full(n, np.nan)
        cols = {o: np.full((n, nb), np.nan) for o in "CLDS"}
        lli_out = np.zeros((n, nb), np.int8)
        sel_out = np.full((n, nb), -1, np.int8)
        for bi, band in enumerate(bands):
            cl = cand[band]
            if not cl:
                continue
            present = np.zeros((len(cl), n), bool)
            for ci, (c, idx) in enumerate(cl):
                cv = parsed[idx["C"]][0] if idx["C"] is not None else nan
                lv = parsed[idx["L"]][0] if idx["L"] is not None else nan
                present[ci] = ~np.isnan(cv) | ~np.isnan(lv)
            any_p = present.any(axis=0)
            sel = np.where(any_p, np.argmax(present, axis=0), -1)
            # Main code: used by the most satellites (ties: priority order).
            cnt = [len(np.unique(sats[(sel == ci) & ~row_bad])) for ci in range(len(cl))]
            main_ci = int(np.argmax(cnt)) if max(cnt) > 0 else 0
            main_code = cl[main_ci][0]
            if max(cnt) > 0:
                chosen.setdefault((sys_, band), Counter())
                for ci, nsat in enumerate(cnt):
                    chosen[(sys_, band)][cl[ci][0]] += nsat * 1000 + (len(cl) - ci)
            # A signal on another carrier than the main one (BeiDou B3I vs B2a) cannot share the band.
            for ci, (c, idx) in enumerate(cl):
                if _carrier_key(sys_, c) != _carrier_key(sys_, main_code):
                    m = sel == ci
                    n_carrier_drop += int(np.count_nonzero(m))
                    sel[m] = -1
            for ci, (c, idx) in enumerate(cl):
                m = sel == ci
                if not m.any():
                    continue
                for o in "CLDS":
                    if idx[o] is not None:
                        cols[o][m, bi] = parsed[idx[o]][0][m]
                if idx["L"] is not None:
                    lli_out[m, bi] = parsed[idx["L"]][1][m] & (LLI_SLIP | LLI_HALF_CYCLE)
            sel_out[:, bi] = sel
        for r in np.flatnonzero(row_bad):
            ei = ei_arr[r]
            if not epoch_bad[ei]:
                epoch_bad[ei] = True
                warn.malformed(epochs[ei].line, f"unreadable satellite record at line {line_no[r]}")
        sys_results.append((ei_arr, sats, cols, lli_out, sel_out, line_no))

    if dropped:
        logger.info("%s: dropped %s satellite records of systems not kept",
                    warn.path, ", ".join(f"{v} {k}" for k, v in sorted(dropped.items())))
    if n_carrier_drop:
        warn.add(None, f"{n_carrier_drop} satellite observation(s) dropped: selected signal on another "
                 "carrier than the band's main signal")

    signals = {}
    for (sys_, band), ctr in sorted(chosen.items(), key=lambda kv: (constants.SYSTEMS.index(kv[0][0])
                                                                   if kv[0][0] in constants.SYSTEMS else 99,
                                                                   bands.index(kv[0][1]))):
        signals[(sys_, band)] = ctr.most_common(1)[0][0]

    # Merge systems back into file order: sort by (epoch, line of the record in the file).
    if sys_results:
        ei_all = np.concatenate([r[0] for r in sys_results])
        sats_all = np.concatenate([r[1] for r in sys_results])
        cols_all = {o: np.concatenate([r[2][o] for r in sys_results]) for o in "CLDS"}
        lli_all = np.concatenate([r[3] for r in sys_results])
        sel_all = np.concatenate([r[4] for r in sys_results])
        pos = np.concatenate([r[5] for r in sys_results])
    else:
        ei_all = np.zeros(0, np.int64)
        sats_all = np.zeros(0, "U3")
        cols_all = {o: np.zeros((0, nb)) for o in "CLDS"}
        lli_all = np.zeros((0, nb), np.int8)
        sel_all = np.zeros((0, nb), np.int8)
        pos = np.zeros(0, np.int64)

    # Same time twice (after sorting, among readable epochs): keep the first in the file.
    good = np.flatnonzero(~epoch_bad)
    t_good = np.array([epochs[k].t_gps_s for k in good])
    dup = np.zeros(len(good), bool)
    dup[1:] = t_good[1:] == t_good[:-1]
    if dup.any():
        warn.add(None, f"{int(dup.sum())} epoch(s) with a duplicated time dropped (first kept)")
        epoch_bad[good[dup]] = True

    # Keep: epochs not malformed; rows with some code/phase/Doppler; no satellite twice in an epoch.
    useful = (~np.isnan(cols_all["C"]) | ~np.isnan(cols_all["L"]) | ~np.isnan(cols_all["D"])).any(axis=1)
    row_keep = ~epoch_bad[ei_all] & useful
    order = np.lexsort((pos, ei_all))
    order = order[row_keep[order]]
    ei_s = ei_all[order]
    sats_s = sats_all[order]
    if len(order) > 1:
        key = np.char.add(ei_s.astype("U9"), sats_s)
        _, first = np.unique(key, return_index=True)
        if len(first) < len(order):
            warn.add(None, f"{len(order) - len(first)} repeated satellite record(s) in an epoch dropped "
                     "(first kept)")
            order = order[np.sort(first)]
            ei_s = ei_all[order]
            sats_s = sats_all[order]
    code = cols_all["C"][order]
    phase = cols_all["L"][order]
    dopp = cols_all["D"][order]
    cn0 = cols_all["S"][order]
    lli = lli_all[order]
    sel = sel_all[order]

    # A change of the signal used by a satellite breaks phase continuity: flag it as a slip.
    if len(order) > 1:
        by_sat = np.argsort(sats_s, kind="stable")   # stable: time order kept within a satellite
        for bi in range(nb):
            sb = sel[by_sat, bi]
            valid = sb >= 0
            idx = by_sat[valid]
            sv = sb[valid]
            same_sat = sats_s[idx][1:] == sats_s[idx][:-1]
            changed = same_sat & (sv[1:] != sv[:-1])
            hit = idx[1:][changed]
            hit = hit[~np.isnan(phase[hit, bi])]
            lli[hit, bi] |= LLI_SLIP

    return signals, (~epoch_bad, ei_s, sats_s, code, phase, dopp, cn0, lli)


# --------------------------------------------------------------------------------------------------
# Writing
def _hline(content: str, label: str) -> str:
    return f"{content[:60]:<60s}{label:<20s}\n"


def _calendar(t_gps_s: float) -> tuple[int, int, int, int, int, str]:
    """GPST -> calendar fields and the seconds text (F11.7), shortest decimal that reads back exactly."""
    whole = math.floor(t_gps_s)
    frac = t_gps_s - whole
    digits = "0000000"
    for d in range(0, 8):
        n = round(frac * 10 ** d)
        if float(whole) + n / 10 ** d == t_gps_s or d == 7:
            if n >= 10 ** d:         # rounding carried into the next second
                whole += 1
                n = 0
            digits = f"{n:0{d}d}".ljust(7, "0") if d else "0000000"
            break
    dt = GPS_EPOCH + datetime.timedelta(seconds=int(whole))
    return dt.year, dt.month, dt.day, dt.hour, dt.minute, f"{dt.second:3d}.{digits}"


def write_rinex_obs(path, obs: ObsData, program="fgo_nav") -> None:
    """Write a RINEX 3.04 mixed observation file (gzip when the name ends in ``.gz``).

    Observation types per system are C, L, D, S of ``obs.signals[(system, band)]`` for each band of
    ``obs.bands`` (systems without an entry use the first code of the default priority list). Values of
    a satellite are written under that main code even when the reader took them from another signal.
    Times are written in GPST. The output is deterministic (no creation date, gzip mtime 0).

    Args:
        path: output file.
        obs: observations; NaN values are written blank, the phase LLI digit is written when non-zero.
        program: PGM field of the header.
    """
    path = Path(path)
    bands = tuple(obs.bands)
    present_sys = {s[0] for e in obs.epochs for s in e.sats}
    sys_codes: dict[str, list[str | None]] = {}
    for sys_ in constants.SYSTEMS:
        codes = []
        for band in bands:
            c = obs.signals.get((sys_, band))
            if c is None and sys_ in present_sys:
                c = (constants.SIGNAL_PRIORITY.get(sys_, {}).get(band) or (None,))[0]
            codes.append(c)
        if any(c is not None for c in codes) and (sys_ in present_sys or any(
                (sys_, b) in obs.signals for b in bands)):
            sys_codes[sys_] = codes
    h = obs.header
    out = []
    out.append(_hline(f"{3.04:9.2f}{'':11s}{'OBSERVATION DATA':20s}{'M: Mixed':20s}", "RINEX VERSION / TYPE"))
    out.append(_hline(f"{program[:20]:20s}{'':20s}{'':20s}", "PGM / RUN BY / DATE"))
    out.append(_hline(h.marker_name if h is not None else "", "MARKER NAME"))
    out.append(_hline("", "OBSERVER / AGENCY"))
    out.append(_hline(f"{'':20s}{(h.receiver_type if h is not None else '')[:20]:20s}", "REC # / TYPE / VERS"))
    out.append(_hline("", "ANT # / TYPE"))
    pos = h.approx_pos_ecef_m if h is not None and h.approx_pos_ecef_m is not None else np.zeros(3)
    out.append(_hline("".join(f"{v:14.4f}" for v in pos), "APPROX POSITION XYZ"))
    dhen = h.antenna_delta_hen_m if h is not None else np.zeros(3)
    out.append(_hline("".join(f"{v:14.4f}" for v in dhen), "ANTENNA: DELTA H/E/N"))
    for sys_, codes in sys_codes.items():
        types = [o + c for c in codes if c is not None for o in "CLDS"]
        for k in range(0, len(types), 13):
            head = f"{sys_}  {len(types):3d}" if k == 0 else " " * 6
            out.append(_hline(head + "".join(f" {t:3s}" for t in types[k:k + 13]), "SYS / # / OBS TYPES"))
    out.append(_hline("DBHZ", "SIGNAL STRENGTH UNIT"))
    times = np.array([e.t_gps_s for e in obs.epochs], dtype=float)
    interval = None
    if len(times) > 1:
        # Regular: every spacing a whole multiple of the smallest one (data gaps allowed).
        dt = np.diff(times)
        step = float(np.round(dt.min(), 6)) if dt.size else 0.0
        if step > 0 and np.all(np.abs(dt / step - np.round(dt / step)) * step < 1e-6):
            interval = step
    elif h is not None and h.interval_s:
        interval = h.interval_s
    if interval is not None:
        out.append(_hline(f"{interval:10.3f}", "INTERVAL"))
    for t, label in ((times[:1], "TIME OF FIRST OBS"), (times[-1:], "TIME OF LAST OBS")):
        if t.size:
            y, mo, d, hh, mi, sec = _calendar(float(t[0]))
            out.append(_hline(f"{y:6d}{mo:6d}{d:6d}{hh:6d}{mi:6d}{sec:>13s}     GPS", label))
    if "R" in sys_codes:
        slots = sorted((h.glonass_slots if h is not None else {}).items())
        if not slots:
            out.append(_hline(f"{0:3d}", "GLONASS SLOT / FRQ #"))
        for k in range(0, len(slots), 8):
            head = f"{len(slots):3d} " if k == 0 else "    "
            out.append(_hline(head + "".join(f"{s:3s} {f:2d} " for s, f in slots[k:k + 8]),
                              "GLONASS SLOT / FRQ #"))
    for sys_, codes in sys_codes.items():
        for c in codes:
            if c is not None:
                out.append(_hline(f"{sys_} L{c}", "SYS / PHASE SHIFT"))
    if "R" in sys_codes:
        out.append(_hline("", "GLONASS COD/PHS/BIS"))
    out.append(_hline("", "END OF HEADER"))

    band_idx = {s: tuple(bi for bi, c in enumerate(codes) if c is not None) for s, codes in sys_codes.items()}
    nb = len(bands)
    n_rows = [len(e.sats) for e in obs.epochs]
    if sum(n_rows):
        def stack(name, dtype):
            return np.concatenate([np.asarray(getattr(e, name), dtype).reshape(len(e.sats), nb)
                                   for e in obs.epochs])
        code, phase, dopp, cn0 = (stack(nm, float) for nm in ("code_m", "phase_cyc", "doppler_hz", "cn0_dbhz"))
        lli = stack("lli", np.int64)
    else:
        code = phase = dopp = cn0 = np.zeros((0, nb))
        lli = np.zeros((0, nb), np.int64)
    sats = [s for e in obs.epochs for s in e.sats]
    # F14.3 holds -999999999.999 .. 9999999999.999: anything else is written blank.
    n_over = 0
    for arr in (code, phase, dopp, cn0):
        over = ~np.isnan(arr) & ((arr >= 1e10 - 0.0005) | (arr <= -1e9 + 0.0005))
        n_over += int(np.count_nonzero(over))
        arr[over] = np.nan
    if n_over:
        logger.warning("%s: %d value(s) do not fit RINEX F14.3 and were written blank", path, n_over)
    lli_chr = np.where((lli > 0) & (lli <= 9), lli.astype(str), " ")
    row_txt: list[str | None] = [None] * len(sats)
    sys_arr = np.array([s[:1] for s in sats], dtype="U1")
    nan14 = "%14.3f" % float("nan")
    for sys_, cols in band_idx.items():
        if not cols:
            continue
        rows = np.flatnonzero(sys_arr == sys_)
        if rows.size == 0:
            continue
        c = list(cols)
        useful = (~np.isnan(code[np.ix_(rows, c)]) | ~np.isnan(phase[np.ix_(rows, c)])
                  | ~np.isnan(dopp[np.ix_(rows, c)])).any(axis=1)
        rows = rows[useful]
        fmt = "%s" + "%14.3f  %14.3f%s %14.3f  %14.3f  " * len(c)
        per_band = [(code[rows, bi], phase[rows, bi], lli_chr[rows, bi], dopp[rows, bi], cn0[rows, bi]) for bi in c]
        columns = [[f"{sats[r][0]}{int(sats[r][1:]):02d}" for r in rows]]
        for cb in per_band:
            columns.extend([cb[0].tolist(), cb[1].tolist(), cb[2].tolist(), cb[3].tolist(), cb[4].tolist()])
        for r, vals in zip(rows.tolist(), zip(*columns)):
            row_txt[r] = (fmt % vals).replace(nan14, "              ").rstrip() + "\n"
    pos = 0
    for e, n in zip(obs.epochs, n_rows):
        rows = [t for t in row_txt[pos:pos + n] if t is not None]
        pos += n
        y, mo, d, hh, mi, sec = _calendar(float(e.t_gps_s))
        flag = int(e.flag) if int(e.flag) in (0, 1) else 0
        line = f"> {y:4d} {mo:02d} {d:02d} {hh:02d} {mi:02d}{sec:>11s}  {flag:1d}{len(rows):3d}"
        if e.rx_clock_offset_s:
            line += f"{'':6s}{e.rx_clock_offset_s:15.12f}"
        out.append(line + "\n")
        out.extend(rows)
    data = "".join(out).encode("latin-1")
    if path.name.endswith(".gz"):
        with open(path, "wb") as fh, gzip.GzipFile(filename="", mode="wb", fileobj=fh, mtime=0, compresslevel=6) as gz:
            gz.write(data)
    else:
        path.write_bytes(data)
