"""Fuzz tests of the RINEX observation reader (issue 10): hostile files end in a parse or one InputFileError.

Seeds (tests/data/fuzz/README.md): a RINEX 3.03 excerpt of the UCR rover (GPS/Galileo/BeiDou, 3 epochs) and a
RINEX 2.11 file written by RTKLIB convbin (GPS/Galileo/SBAS, two-line satellite lists, 3 epochs).

Properties checked for every case:

* no crash (only :class:`fgo_nav.errors.InputFileError`, naming the file), no hang (2 s watchdog), no
  MemoryError;
* a parsed result is sane: finite, strictly increasing times, no infinite value, valid satellite ids, no
  satellite twice in an epoch, LLI within its bits;
* neutral changes (CRLF, gzip, no final newline) give exactly the original result;
* a change confined to the data section never rejects the file, leaves every epoch it does not touch
  exactly as in the original, and an epoch it makes disappear is reported in ``ObsData.warnings``; the
  count of malformed epochs in the log equals the number listed in the warnings.
"""

from __future__ import annotations

import random
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgo_nav.errors import InputFileError
from fgo_nav.io.rinex_obs import read_rinex_obs

from fuzz_util import (DATA_DIR, Case, CaseFile, FuzzStats, all_finite_or_nan, cases_per_reader, check_error,
                       make_case, run_guarded)

# A reader that warns (overflow, invalid value) on hostile input is as wrong as one that crashes.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

SEEDS = (("obs_v3_ucr.obs", ("L1",)), ("obs_v2_walk.obs", ("L1", "L2")))
CI_CASES = 10_000
_V2_EPOCH = re.compile(rb"^ [ \d]\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d[ \d]{2}\d\.\d{7}  \d")
_SAT_ID = re.compile(r"^[GRECJ]\d\d$")


class _Seed:
    """A clean seed: its bytes, parsed result and the line span of each epoch (found independently)."""

    def __init__(self, name: str, bands):
        self.name = name
        self.bands = bands
        self.data = (DATA_DIR / name).read_bytes()
        lines = self.data.split(b"\n")
        v3 = lines[0][:9].strip().startswith(b"3")
        starts = [i for i, ln in enumerate(lines) if (ln.startswith(b">") if v3 else _V2_EPOCH.match(ln))]
        self.header_end = starts[0]          # 0-based index of the first data line
        ends = starts[1:] + [len(lines) - (1 if lines[-1] == b"" else 0)]
        self.spans = [set(range(a, b)) for a, b in zip(starts, ends)]
        self.obs = read_rinex_obs(DATA_DIR / name, bands=bands)
        assert not self.obs.warnings and len(self.obs.epochs) == len(starts)
        self.by_time = {e.t_gps_s: (e, span) for e, span in zip(self.obs.epochs, self.spans)}


def _same_epoch(a, b) -> bool:
    if a.sats != b.sats or a.flag != b.flag or a.rx_clock_offset_s != b.rx_clock_offset_s:
        return False
    return all(np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True)
               for k in ("code_m", "phase_cyc", "doppler_hz", "cn0_dbhz", "lli"))


def _check_result(obs, seed: _Seed, case: Case, log: list[str]) -> str | None:
    t = np.array([e.t_gps_s for e in obs.epochs])
    if t.size and (not np.isfinite(t).all() or (np.diff(t) <= 0).any()):
        return f"epoch times not finite and strictly increasing: {t.tolist()}"
    nb = len(seed.bands)
    for e in obs.epochs:
        n = len(e.sats)
        if any(np.shape(getattr(e, k)) != (n, nb) for k in ("code_m", "phase_cyc", "doppler_hz", "cn0_dbhz", "lli")):
            return f"array shapes do not match {n} satellites x {nb} bands at t={e.t_gps_s}"
        if not all_finite_or_nan(e.code_m, e.phase_cyc, e.doppler_hz, e.cn0_dbhz, [e.rx_clock_offset_s]):
            return f"infinite value at t={e.t_gps_s}"
        if not all(_SAT_ID.match(s) for s in e.sats) or len(set(e.sats)) != n:
            return f"bad or repeated satellite ids {e.sats}"
        if ((e.lli < 0) | (e.lli > 3)).any():
            return f"LLI outside its bits: {e.lli.ravel().tolist()}"
    n_listed = sum("malformed epoch skipped" in w for w in obs.warnings)
    counted = [int(m.group(1)) for msg in log for m in [re.search(r": (\d+) malformed epoch\(s\) skipped", msg)] if m]
    if n_listed and len(obs.warnings) < 100 and counted != [n_listed]:
        return f"{n_listed} malformed epochs listed in warnings but the log counts {counted}"
    if case.neutral:
        if len(obs.epochs) != len(seed.obs.epochs) or not all(
                _same_epoch(a, b) for a, b in zip(obs.epochs, seed.obs.epochs)) or obs.warnings:
            return "a neutral change altered the result"
        return None
    if case.touched is None or min(case.touched, default=1 << 30) <= seed.header_end:
        return None                          # the header changed: only the sanity checks apply
    out = {e.t_gps_s: e for e in obs.epochs}
    dup = any("duplicated time" in w for w in obs.warnings)
    missing = []
    for t0, (e0, span) in seed.by_time.items():
        if span & case.touched:
            if t0 not in out:
                missing.append(t0)
            continue
        e = out.get(t0)
        if e is None:
            return f"untouched epoch t={t0} missing"
        if not _same_epoch(e, e0) and not dup:
            return f"untouched epoch t={t0} changed"
    if missing and not case.truncated and not obs.warnings and not (set(out) - set(seed.by_time)):
        return f"epochs {missing} dropped without a warning"
    return None


def run_obs_fuzz(n_cases: int, seed: int, tmp_dir: Path, limit_s: float = 2.0) -> FuzzStats:
    """``n_cases`` mutated files over the seeds; returns the statistics (failures listed, not raised)."""
    seeds = [_Seed(n, b) for n, b in SEEDS]
    stats = FuzzStats("rinex_obs")
    rng = random.Random(seed)
    files = [CaseFile(tmp_dir, s.name) for s in seeds]
    for k in range(n_cases):
        s = seeds[k % len(seeds)]
        case = make_case(rng, s.data)
        path = files[k % len(seeds)].write(case.data)
        out = run_guarded(lambda: read_rinex_obs(path, bands=s.bands), limit_s)
        stats.n_cases += 1
        stats.max_case_s = max(stats.max_case_s, out.elapsed_s)
        if out.error is not None:
            why = check_error(out.error, path, case)
            if why is None and case.touched is not None and min(case.touched, default=1 << 30) > s.header_end:
                why = f"a change in the data section rejected the whole file: {out.error}"
            if why:
                stats.fail(seed, k, case, f"{s.name}: {why}")
            else:
                stats.n_user_error += 1
            continue
        why = _check_result(out.result, s, case, out.log)
        if why:
            stats.fail(seed, k, case, f"{s.name}: {why}")
        else:
            stats.n_parsed += 1
    for f in files:
        f.close()
    return stats


def test_fuzz_rinex_obs_10k(tmp_path):
    n = cases_per_reader(CI_CASES)
    stats = run_obs_fuzz(n, seed=20261213, tmp_dir=tmp_path)
    print(stats.summary())
    assert stats.n_cases == n >= CI_CASES
    assert stats.n_failures == 0, "\n".join(stats.failures)
    # The mix must exercise both outcomes (a fuzzer that only ever errors out tests nothing).
    assert stats.n_parsed > n // 4 and stats.n_user_error > n // 50


@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(seed_idx=st.integers(0, len(SEEDS) - 1), epoch=st.integers(0, 2), sat=st.integers(0, 30),
       col=st.integers(0, 79), text=st.sampled_from(["1e300", "9999999999999.999", "nan", "inf", "-inf", "   ",
                                                      "x", "\t", "1.5D+03", "\x00", "é"]))
def test_one_record_field_only_spoils_its_epoch(tmp_path_factory, seed_idx, epoch, sat, col, text):
    """Property: text written over one satellite record leaves the other epochs exactly as they were."""
    name, bands = SEEDS[seed_idx]
    s = _seed_cache(name, bands)
    span = sorted(s.spans[epoch])
    recs = span[1:]                       # after the epoch line (RINEX 2: its satellite list lines too)
    line_idx = recs[sat % len(recs)]
    lines = s.data.split(b"\n")
    ln = lines[line_idx].ljust(80)
    lines[line_idx] = ln[:col] + text.encode("utf-8") + ln[col + len(text.encode("utf-8")):]
    path = tmp_path_factory.mktemp("h") / name
    path.write_bytes(b"\n".join(lines))
    obs = read_rinex_obs(path, bands=bands)
    out = {e.t_gps_s: e for e in obs.epochs}
    for k, e0 in enumerate(s.obs.epochs):
        if k != epoch:
            assert _same_epoch(out[e0.t_gps_s], e0)
    e = out.get(s.obs.epochs[epoch].t_gps_s)
    if e is None:
        assert any("malformed epoch skipped" in w for w in obs.warnings)
    else:
        assert all_finite_or_nan(e.code_m, e.phase_cyc, e.doppler_hz, e.cn0_dbhz)


_SEED_CACHE: dict = {}


def _seed_cache(name, bands) -> _Seed:
    if name not in _SEED_CACHE:
        _SEED_CACHE[name] = _Seed(name, bands)
    return _SEED_CACHE[name]


@pytest.mark.parametrize("text", ["1e300", "9999999999999.999", "nan", "inf"])
def test_hostile_header_numbers_are_rejected_or_dropped(tmp_path, text):
    """APPROX POSITION XYZ holding a non-finite or absurd number never reaches the header as a position."""
    data = (DATA_DIR / SEEDS[0][0]).read_bytes().split(b"\n")
    k = next(i for i, ln in enumerate(data) if b"APPROX POSITION XYZ" in ln)
    data[k] = text.rjust(14).encode() + data[k][14:]
    path = tmp_path / "hdr.obs"
    path.write_bytes(b"\n".join(data))
    try:
        obs = read_rinex_obs(path)
    except InputFileError as err:
        assert str(path) in str(err) and err.line == k + 1
        return
    pos = obs.header.approx_pos_ecef_m
    assert pos is None or (np.isfinite(pos).all() and np.linalg.norm(pos) < 1e8)


# --------------------------------------------------------------------------------------------------
# Regressions of the bugs the fuzzing found (each was a crash or a silently lost/wrong epoch)
def _seed_lines(name):
    return (DATA_DIR / name).read_bytes().split(b"\n")


def test_version_inf_is_an_input_error(tmp_path):
    lines = _seed_lines("obs_v3_ucr.obs")
    lines[0] = b"      inf" + lines[0][9:]            # was: OverflowError from int(round(inf * 100))
    p = tmp_path / "v.obs"
    p.write_bytes(b"\n".join(lines))
    with pytest.raises(InputFileError, match="unsupported RINEX version inf") as ei:
        read_rinex_obs(p)
    assert ei.value.line == 1


@pytest.mark.parametrize("clock", [b"9" * 400, b"inf", b"nan"], ids=["400-digits", "inf", "nan"])
def test_non_finite_receiver_clock_skips_the_epoch(tmp_path, clock):
    s = _seed_cache(*SEEDS[0])
    lines = _seed_lines(SEEDS[0][0])
    k = min(s.spans[1])
    lines[k] = lines[k].rstrip(b"\r").ljust(41) + b" " + clock + b"\r"
    p = tmp_path / "c.obs"
    p.write_bytes(b"\n".join(lines))
    obs = read_rinex_obs(p)
    assert [e.t_gps_s for e in obs.epochs] == [s.obs.epochs[0].t_gps_s, s.obs.epochs[2].t_gps_s]
    assert any(f"line {k + 1}: malformed epoch skipped" in w for w in obs.warnings)


def test_rinex2_inflated_satellite_count_does_not_swallow_the_next_epoch(tmp_path):
    s = _seed_cache(*SEEDS[1])
    lines = _seed_lines(SEEDS[1][0])
    k = min(s.spans[1])
    lines[k] = lines[k][:29] + b"817" + lines[k][32:]    # 17 -> 817 satellites: 69 satellite-list lines
    p = tmp_path / "n.obs"
    p.write_bytes(b"\n".join(lines))
    obs = read_rinex_obs(p, bands=SEEDS[1][1])
    got = {e.t_gps_s: e for e in obs.epochs}
    for j in (0, 2):
        assert _same_epoch(got[s.obs.epochs[j].t_gps_s], s.obs.epochs[j])
    assert s.obs.epochs[1].t_gps_s not in got and obs.warnings


def test_absurd_antenna_delta_is_ignored_with_a_warning(tmp_path):
    lines = _seed_lines(SEEDS[0][0])
    k = next(i for i, ln in enumerate(lines) if b"ANTENNA: DELTA H/E/N" in ln)
    lines[k] = b"nan".rjust(14) + lines[k][14:]
    p = tmp_path / "d.obs"
    p.write_bytes(b"\n".join(lines))
    obs = read_rinex_obs(p)
    assert np.array_equal(obs.header.antenna_delta_hen_m, np.zeros(3))
    assert any(f"line {k + 1}" in w and "ANTENNA" in w for w in obs.warnings)
