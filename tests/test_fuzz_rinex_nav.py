"""Fuzz tests of the RINEX navigation reader (issue 10): hostile files end in a parse or one InputFileError.

Seeds (tests/data/fuzz/README.md): a mixed RINEX 3.03 excerpt of the UCR nav file (one GPS, one Galileo, one
BeiDou record), a RINEX 3.02 GLONASS excerpt of the Hong Kong station file (two records) and a RINEX 2.11 GPS
file written by RTKLIB convbin (three records; its last orbit lines hold two values only).

Properties checked for every case:

* no crash (only :class:`fgo_nav.errors.InputFileError`, naming the file), no hang, no MemoryError;
* every record read has finite values, a toe within half a week of its toc, a plausible week-based toe
  and GLONASS frequency number;
* neutral changes (CRLF, gzip, no final newline) give exactly the original records;
* a change confined to the records never rejects the file, every record it does not touch is read
  exactly as in the original, and a record it makes disappear is reported in ``NavData.warnings``.
"""

from __future__ import annotations

import dataclasses
import math
import random
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgo_nav.io.rinex_nav import read_rinex_nav

from fuzz_util import (DATA_DIR, Case, CaseFile, FuzzStats, HOSTILE_NUMBERS, cases_per_reader, check_error,
                       make_case, run_guarded)

# A reader that warns (overflow, invalid value) on hostile input is as wrong as one that crashes.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

SEEDS = ("nav_v3_ucr.nav", "nav_v3_hk_glo.nav", "nav_v2_walk.nav")
CI_CASES = 10_000
WEEK_S = 604800.0


def _records(nav) -> list:
    return [r for recs in nav.kepler.values() for r in recs] + [r for recs in nav.glonass.values() for r in recs]


class _Seed:
    def __init__(self, name: str):
        self.name = name
        self.data = (DATA_DIR / name).read_bytes()
        lines = self.data.split(b"\n")
        if lines[-1] == b"":
            lines.pop()
        self.header_end = next(i for i, ln in enumerate(lines) if b"END OF HEADER" in ln) + 1
        # A record starts at a line whose first two columns are not blank (RINEX 2 "PP", RINEX 3 "Snn").
        starts = [i for i in range(self.header_end, len(lines)) if lines[i][:2].strip()]
        self.spans = [set(range(a, b)) for a, b in zip(starts, starts[1:] + [len(lines)])]
        self.nav = read_rinex_nav(DATA_DIR / name)
        self.recs = _records(self.nav)
        assert not self.nav.warnings and len(self.recs) == len(starts)
        # Records are listed per satellite in file order here (one record per satellite in every seed).
        by_sat = {r.sat: r for r in self.recs}
        self.rec_spans = [(by_sat[self._sat(lines[a])], span) for a, span in zip(starts, self.spans)]

    def _sat(self, line: bytes) -> str:
        s = line.decode()
        if s[0].isalpha():
            return f"{s[0]}{int(s[1:3]):02d}"
        return f"G{int(s[0:2]):02d}"


def _finite_record(r) -> bool:
    for f in dataclasses.fields(r):
        v = getattr(r, f.name)
        vals = v if isinstance(v, tuple) else (v,)
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                return False
    return True


def _check_result(nav, seed: _Seed, case: Case) -> str | None:
    recs = _records(nav)
    for r in recs:
        if not _finite_record(r):
            return f"non-finite value in {r}"
        if hasattr(r, "toc_gps_s"):
            if abs(r.toe_gps_s - r.toc_gps_s) > WEEK_S / 2 + 1e-6:
                return f"toe {r.toe_gps_s} more than half a week from toc {r.toc_gps_s}"
            if not 0 <= r.toe_gps_s < 1e10:
                return f"implausible toe {r.toe_gps_s}"
        elif not -7 <= r.freq_num <= 13:
            return f"GLONASS frequency number {r.freq_num} outside -7..13"
    if case.neutral:
        return None if recs == seed.recs and not nav.warnings else "a neutral change altered the records"
    if case.touched is None or min(case.touched, default=1 << 30) < seed.header_end:
        return None
    missing = []
    for r0, span in seed.rec_spans:
        found = r0 in (nav.kepler.get(r0.sat, []) + nav.glonass.get(r0.sat, []))
        if span & case.touched:
            if not found:
                missing.append(r0.sat)
        elif not found:
            return f"untouched record {r0.sat} missing or changed"
    if missing and not case.truncated and not nav.warnings and len(recs) < len(seed.recs):
        return f"records {missing} dropped without a warning"
    return None


def run_nav_fuzz(n_cases: int, seed: int, tmp_dir: Path, limit_s: float = 2.0) -> FuzzStats:
    seeds = [_Seed(n) for n in SEEDS]
    stats = FuzzStats("rinex_nav")
    rng = random.Random(seed)
    files = [CaseFile(tmp_dir, s.name) for s in seeds]
    for k in range(n_cases):
        i = k % len(seeds)
        s = seeds[i]
        case = make_case(rng, s.data)
        path = files[i].write(case.data)
        out = run_guarded(lambda: read_rinex_nav(path), limit_s)
        stats.n_cases += 1
        stats.max_case_s = max(stats.max_case_s, out.elapsed_s)
        if out.error is not None:
            why = check_error(out.error, path, case)
            if why is None and case.touched is not None and min(case.touched, default=1 << 30) >= s.header_end:
                why = f"a change in the records rejected the whole file: {out.error}"
            if why:
                stats.fail(seed, k, case, f"{s.name}: {why}")
            else:
                stats.n_user_error += 1
            continue
        why = _check_result(out.result, s, case)
        if why:
            stats.fail(seed, k, case, f"{s.name}: {why}")
        else:
            stats.n_parsed += 1
    for f in files:
        f.close()
    return stats


def test_fuzz_rinex_nav_10k(tmp_path):
    n = cases_per_reader(CI_CASES)
    stats = run_nav_fuzz(n, seed=20261213, tmp_dir=tmp_path)
    print(stats.summary())
    assert stats.n_cases == n >= CI_CASES
    assert stats.n_failures == 0, "\n".join(stats.failures)
    assert stats.n_parsed > n // 4 and stats.n_user_error > n // 50


_SEEDS: dict = {}


def _seed(name):
    if name not in _SEEDS:
        _SEEDS[name] = _Seed(name)
    return _SEEDS[name]


@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(seed_idx=st.integers(0, len(SEEDS) - 1), rec=st.integers(0, 2), line=st.integers(0, 7),
       field=st.integers(0, 3), text=st.sampled_from(HOSTILE_NUMBERS))
def test_one_orbit_field_only_spoils_its_record(tmp_path_factory, seed_idx, rec, line, field, text):
    """Property: a hostile number in one field of one record leaves the other records exactly as they were;
    the record itself is either skipped with a warning or read with finite values."""
    s = _seed(SEEDS[seed_idx])
    r0, span = s.rec_spans[rec % len(s.rec_spans)]
    rows = sorted(span)
    li = rows[line % len(rows)]
    lines = s.data.split(b"\n")
    v3 = not s.name.startswith("nav_v2")
    start = (23 if v3 else 22) + 19 * (field % 3) if li == rows[0] else (4 if v3 else 3) + 19 * field
    ln = lines[li].ljust(80)
    lines[li] = ln[:start] + text.encode("utf-8").rjust(19)[:19] + ln[start + 19:]
    path = tmp_path_factory.mktemp("h") / s.name
    path.write_bytes(b"\n".join(lines))
    nav = read_rinex_nav(path)
    for r, sp in s.rec_spans:
        if sp is not span:
            assert r in nav.kepler.get(r.sat, []) + nav.glonass.get(r.sat, [])
    got = nav.kepler.get(r0.sat, []) + nav.glonass.get(r0.sat, [])
    if not got:
        assert any(f"line {rows[0] + 1}" in w for w in nav.warnings)
    else:
        assert all(_finite_record(r) for r in got)


@pytest.mark.parametrize("text", ["inf", "1e300", "nan", "9999999999999.999"])
def test_hostile_week_number(tmp_path, text):
    """The GPS week field (orbit line 5, third value) holding garbage: the record is skipped, not mis-timed."""
    lines = (DATA_DIR / "nav_v3_ucr.nav").read_bytes().split(b"\n")
    s = _seed("nav_v3_ucr.nav")
    li = sorted(s.rec_spans[0][1])[5]
    lines[li] = lines[li][:42] + text.encode().rjust(19) + lines[li][61:]
    path = tmp_path / "week.nav"
    path.write_bytes(b"\n".join(lines))
    nav = read_rinex_nav(path)
    sat = s.rec_spans[0][0].sat
    assert sat not in nav.kepler
    assert any("week" in w for w in nav.warnings)


# --------------------------------------------------------------------------------------------------
# Regressions of the bugs the fuzzing found
def _nav_lines(name):
    return (DATA_DIR / name).read_bytes().split(b"\n")


def _write_nav(tmp_path, name, lines):
    p = tmp_path / name
    p.write_bytes(b"\n".join(lines))
    return read_rinex_nav(p), p


@pytest.mark.parametrize("text", ["nan", "inf", "-inf"])
def test_non_finite_orbit_value_skips_the_record(tmp_path, text):
    s = _seed("nav_v3_ucr.nav")
    lines = _nav_lines(s.name)
    li = sorted(s.rec_spans[1][1])[3]                      # Galileo record, orbit line 3 (cis)
    lines[li] = lines[li][:61] + text.encode().rjust(19) + lines[li][80:]
    nav, _ = _write_nav(tmp_path, s.name, lines)
    assert s.rec_spans[1][0].sat not in nav.kepler and len(nav.warnings) == 1
    assert {r.sat for r in _records(nav)} == {s.rec_spans[0][0].sat, s.rec_spans[2][0].sat}


@pytest.mark.parametrize("text", ["inf", "1e300"])
def test_glonass_overflow_and_frequency(tmp_path, text):
    s = _seed("nav_v3_hk_glo.nav")
    lines = _nav_lines(s.name)
    rows = sorted(s.rec_spans[0][1])
    lines[rows[1]] = lines[rows[1]][:4] + text.encode().rjust(19) + lines[rows[1]][23:]   # x [km]: overflow
    lines2 = list(_nav_lines(s.name))
    lines2[rows[2]] = lines2[rows[2]][:61] + b"1e300".rjust(19) + lines2[rows[2]][80:]     # frequency number
    for ls in (lines, lines2):
        nav, _ = _write_nav(tmp_path, s.name, ls)
        assert set(nav.glonass) == {"R02"} and len(nav.warnings) == 1


def test_double_cr_line_endings_read_like_the_original(tmp_path):
    s = _seed("nav_v3_ucr.nav")
    p = tmp_path / "crcr.nav"
    p.write_bytes(s.data.replace(b"\n", b"\r\n"))          # the seed is CRLF already: CR CR LF
    nav = read_rinex_nav(p)
    assert _records(nav) == s.recs and not nav.warnings


@pytest.mark.parametrize("op", ["delete", "insert"])
def test_rinex2_one_line_more_or_less_spoils_one_record_only(tmp_path, op):
    s = _seed("nav_v2_walk.nav")
    lines = _nav_lines(s.name)
    li = sorted(s.rec_spans[0][1])[3]
    if op == "delete":
        del lines[li]
    else:
        lines.insert(li, lines[li])
    nav, _ = _write_nav(tmp_path, s.name, lines)
    for r, _sp in s.rec_spans[1:]:
        assert nav.kepler[r.sat] == [r]
    assert s.rec_spans[0][0].sat not in nav.kepler and nav.warnings


def test_rinex3_lost_epoch_line_and_unknown_system_are_reported(tmp_path):
    s = _seed("nav_v3_hk_glo.nav")
    lines = _nav_lines(s.name)
    first = min(s.rec_spans[1][1])
    nav, _ = _write_nav(tmp_path, s.name, lines[:first] + lines[first + 1:])   # R02 without its epoch line
    assert set(nav.glonass) == {"R01"} and any("outside any record" in w for w in nav.warnings)
    lines[first] = b"X" + lines[first][1:]
    nav, _ = _write_nav(tmp_path, s.name, lines)
    assert set(nav.glonass) == {"R01"} and any("unknown satellite system 'X02'" in w for w in nav.warnings)


def test_corrupt_gzip_is_an_input_error(tmp_path):
    import gzip

    from fgo_nav.errors import InputFileError

    gz = bytearray(gzip.compress((DATA_DIR / "nav_v2_walk.nav").read_bytes(), mtime=0))
    gz[12:40] = bytes(range(28))                            # deflate stream damaged, header intact
    p = tmp_path / "bad.nav.gz"
    p.write_bytes(bytes(gz))
    with pytest.raises(InputFileError, match="corrupt gzip"):
        read_rinex_nav(p)


@pytest.mark.parametrize("name, first", [("nav_v2_walk.nav", b"inf"), ("nav_v3_hk_glo.nav", b"Spider v7.4")])
def test_damaged_record_start_looking_like_sbas_is_reported(tmp_path, name, first):
    """A lower-case letter or an S/I without a PRN is a damaged epoch line, not an SBAS/IRNSS record."""
    s = _seed(name)
    lines = _nav_lines(name)
    a = min(s.rec_spans[1][1])
    lines[a] = first + lines[a][len(first):]
    nav, _ = _write_nav(tmp_path, name, lines)
    assert s.rec_spans[1][0].sat not in nav.kepler and s.rec_spans[1][0].sat not in nav.glonass
    assert any(f"line {a + 1}" in w for w in nav.warnings)
