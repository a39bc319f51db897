"""Fuzz tests of the IMU and reference-trajectory readers (issue 10).

Seeds (tests/data/fuzz/README.md): IMU logs in the simulator's CSV (``fgo``), rtklibexplorer's converted CSV
(``rtklib_sf``) and raw logger CSV (``rtklib_raw``: partial first and last line, millisecond counter); reference
trajectories as an RTKLIB ``.pos`` with velocities, the UC Riverside ground truth (time of week) and the
UrbanNav ground truth (header-less, time of week). 20-25 rows each.

These readers reject a file with any bad row (by design: a CSV is all or nothing, and the error names the
line). Properties checked for every case:

* no crash (only :class:`fgo_nav.errors.FgoNavError`, naming the file), no hang, no MemoryError; for a
  change to one or two rows, the line of the error is at (or next to) a changed line;
* a result is sane: finite, strictly increasing times, finite values, positions near the Earth;
* neutral changes (CRLF, gzip, no final newline) give exactly the original values;
* a change to some rows leaves every other row's values exactly as in the original.
"""

from __future__ import annotations

import logging
import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fgo_nav.config import ImuFormat
from fgo_nav.errors import FgoNavError, InputFileError
from fgo_nav.io.imu import read_imu
from fgo_nav.io.reference import read_reference

from fuzz_util import (DATA_DIR, HOSTILE_NUMBERS, Case, CaseFile, FuzzStats, all_finite_or_nan, cases_per_reader,
                       check_error, line_near_change, make_case, run_guarded)

# A reader that warns (overflow, invalid value) on hostile input is as wrong as one that crashes.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

CI_CASES = 10_000
T_REF_UCR = 2113 * 604800.0 + 5784.0          # UCR data: GPS week 2113 (2020-07-12)
T_REF_HK = 2108 * 604800.0 + 270149.0         # UrbanNav TST: GPS week 2108 (2020-06-03)

# name, reader kwargs, number of leading lines whose change is global (header, skipped row, time origin)
IMU_SEEDS = (
    ("imu_fgo.csv", {"fmt": ImuFormat()}, 1),
    ("imu_rtklib_sf.csv", {"fmt": ImuFormat.from_preset("rtklib_sf")}, 0),
    ("imu_rtklib_raw.csv", {"fmt": ImuFormat.from_preset("rtklib_raw", start_gps_s=1440437440.0)}, 2),
)
REF_SEEDS = (
    ("ref_walk.pos", {}, 1),
    ("ref_ucr.csv", {"t_ref_gps_s": T_REF_UCR}, 2),
    ("ref_urbannav.csv", {"t_ref_gps_s": T_REF_HK}, 1),
)


class _Seed:
    def __init__(self, name, kwargs, n_global, reader):
        self.name, self.kwargs, self.reader = name, kwargs, reader
        self.data = (DATA_DIR / name).read_bytes()
        lines = self.data.decode().split("\n")
        if lines[-1] == "":
            lines.pop()
        self.n_lines = len(lines)
        self.header_end = n_global
        self.out = reader(DATA_DIR / name, **kwargs)
        self.imu = reader is read_imu
        # Line of each sample: data lines in file order (the readers keep them in order; seeds are sorted).
        data_lines = [i for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith(("#", "%"))]
        if self.imu:
            fmt = kwargs["fmt"]
            data_lines = data_lines[int(fmt.header):]
            data_lines = data_lines[fmt.skip_first_rows: len(data_lines) - fmt.skip_last_rows]
        elif name.endswith(".csv") and not lines[0][:1].isdigit():
            data_lines = data_lines[1:]
        self.sample_lines = data_lines
        assert len(data_lines) == len(self.out.t_gps_s)

    def values(self, out, k):
        if self.imu:
            return (out.t_gps_s[k], *out.accel_mps2[k], *out.gyro_radps[k])
        vals = [out.t_gps_s[k], *out.pos_ecef_m[k]]
        for a in (out.vel_enu_mps, out.std_enu_m, out.quality, out.rpy_rad):
            if a is not None:
                vals.extend(np.atleast_1d(a[k]).tolist())
        return tuple(vals)


def _sane(seed: _Seed, out) -> str | None:
    t = np.asarray(out.t_gps_s, float)
    if t.size == 0 or not np.isfinite(t).all() or (np.diff(t) <= 0).any():
        return "times not finite and strictly increasing"
    if seed.imu:
        if not (np.isfinite(out.accel_mps2).all() and np.isfinite(out.gyro_radps).all()):
            return "non-finite IMU value"
        return None
    with np.errstate(over="ignore"):
        r = np.linalg.norm(out.pos_ecef_m, axis=1)
    if not np.isfinite(out.pos_ecef_m).all():
        return "non-finite position"
    # CSV positions are checked against the Earth's surface; a .pos may be a (diverged) solution.
    if not seed.name.endswith(".pos") and ((r < 6.0e6).any() or (r > 7.0e6).any()):
        return f"position not near the Earth's surface: radius {r.tolist()}"
    # NaN is "no value" in the optional columns (fgo_nav's own solution files write it); inf never is.
    if not all_finite_or_nan(out.vel_enu_mps, out.std_enu_m, out.rpy_rad):
        return "infinite velocity, sigma or attitude"
    return None


def _check_result(seed: _Seed, case: Case, out, log: list[str]) -> str | None:
    why = _sane(seed, out)
    if why:
        return why
    n0 = len(seed.out.t_gps_s)
    if case.neutral:
        same = len(out.t_gps_s) == n0 and all(seed.values(out, k) == seed.values(seed.out, k) for k in range(n0))
        return None if same else "a neutral change altered the values"
    if case.touched is None or min(case.touched, default=1 << 30) < seed.header_end:
        return None
    lo, hi = min(case.touched, default=1 << 30), max(case.touched, default=-1)
    before = [k for k, ln in enumerate(seed.sample_lines) if ln < lo]
    after = [k for k, ln in enumerate(seed.sample_lines) if ln > hi and case.touched]
    n = len(out.t_gps_s)
    if seed.imu:
        # Samples keep file order: rows before the change align from the start, rows after it from the end.
        if n < len(before) + len(after):
            return f"{n} samples, fewer than the {len(before) + len(after)} untouched rows"
        for k in before:
            if seed.values(out, k) != seed.values(seed.out, k):
                return f"untouched sample {k} (line {seed.sample_lines[k] + 1}) changed"
        for j, k in enumerate(reversed(after)):
            if seed.values(out, n - 1 - j) != seed.values(seed.out, k):
                return f"untouched sample {k} (line {seed.sample_lines[k] + 1}) changed"
        return None
    # Reference: sorted by time, duplicates dropped (first kept, logged); match untouched rows by time.
    index = {float(t): k for k, t in enumerate(out.t_gps_s)}
    dup = any("duplicate epochs dropped" in m for m in log)
    for k in before + after:
        t0 = float(seed.out.t_gps_s[k])
        j = index.get(t0)
        if j is None:
            return f"untouched row at line {seed.sample_lines[k] + 1} (t={t0}) missing"
        if seed.values(out, j) != seed.values(seed.out, k) and not dup:
            return f"untouched row at line {seed.sample_lines[k] + 1} (t={t0}) changed"
    return None


def _run(seeds, name: str, n_cases: int, seed: int, tmp_dir: Path, limit_s: float) -> FuzzStats:
    stats = FuzzStats(name)
    rng = random.Random(seed)
    files = [CaseFile(tmp_dir, s.name) for s in seeds]
    for k in range(n_cases):
        i = k % len(seeds)
        s = seeds[i]
        case = make_case(rng, s.data)
        path = files[i].write(case.data)
        out = run_guarded(lambda: s.reader(path, **s.kwargs), limit_s)
        stats.n_cases += 1
        stats.max_case_s = max(stats.max_case_s, out.elapsed_s)
        if out.error is not None:
            why = check_error(out.error, path, case)
            local = case.touched is not None and min(case.touched, default=1 << 30) >= s.header_end
            if why is None and local and isinstance(out.error, InputFileError) and not line_near_change(
                    out.error, case, s.header_end):
                why = f"error line {out.error.line} is not at a changed line {sorted(case.out_lines)}: {out.error}"
            if why:
                stats.fail(seed, k, case, f"{s.name}: {why}")
            else:
                stats.n_user_error += 1
            continue
        why = _check_result(s, case, out.result, out.log)
        if why:
            stats.fail(seed, k, case, f"{s.name}: {why}")
        else:
            stats.n_parsed += 1
    for f in files:
        f.close()
    return stats


def run_imu_fuzz(n_cases: int, seed: int, tmp_dir: Path, limit_s: float = 2.0) -> FuzzStats:
    return _run([_Seed(n, kw, g, read_imu) for n, kw, g in IMU_SEEDS], "imu", n_cases, seed, tmp_dir, limit_s)


def run_reference_fuzz(n_cases: int, seed: int, tmp_dir: Path, limit_s: float = 2.0) -> FuzzStats:
    return _run([_Seed(n, kw, g, read_reference) for n, kw, g in REF_SEEDS], "reference", n_cases, seed, tmp_dir,
                limit_s)


def test_fuzz_imu_10k(tmp_path):
    n = cases_per_reader(CI_CASES)
    stats = run_imu_fuzz(n, seed=20261213, tmp_dir=tmp_path)
    print(stats.summary())
    assert stats.n_cases == n >= CI_CASES
    assert stats.n_failures == 0, "\n".join(stats.failures)
    assert stats.n_parsed > n // 10 and stats.n_user_error > n // 10


def test_fuzz_reference_10k(tmp_path):
    n = cases_per_reader(CI_CASES)
    stats = run_reference_fuzz(n, seed=20261213, tmp_dir=tmp_path)
    print(stats.summary())
    assert stats.n_cases == n >= CI_CASES
    assert stats.n_failures == 0, "\n".join(stats.failures)
    assert stats.n_parsed > n // 10 and stats.n_user_error > n // 10


@settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(which=st.integers(0, 5), row=st.integers(0, 30), col=st.integers(0, 10), text=st.sampled_from(HOSTILE_NUMBERS))
def test_one_hostile_field(tmp_path_factory, which, row, col, text):
    """Property: one field replaced by a hostile number gives the original values elsewhere, or an error that
    names the file and that very line."""
    name, kw, n_global = (IMU_SEEDS + REF_SEEDS)[which]
    reader = read_imu if which < 3 else read_reference
    s = _Seed(name, kw, n_global, reader)
    li = s.sample_lines[max(row % len(s.sample_lines), 0)]
    if li < s.header_end:
        return
    lines = s.data.decode().split("\n")
    sep = " " if name.endswith(".pos") else ","
    fields = lines[li].split(sep) if sep == "," else lines[li].split()
    fields[col % len(fields)] = text
    lines[li] = sep.join(fields)
    path = tmp_path_factory.mktemp("h") / name
    path.write_text("\n".join(lines), encoding="utf-8")
    try:
        out = reader(path, **kw)
    except FgoNavError as err:
        assert str(path) in str(err)
        if isinstance(err, InputFileError) and err.line is not None:
            assert abs(err.line - (li + 1)) <= 1, str(err)
        return
    assert _sane(s, out) is None
    k = s.sample_lines.index(li)
    for j in range(len(s.sample_lines)):
        if j != k and s.sample_lines[j] not in (li - 1, li + 1):
            t0 = float(s.out.t_gps_s[j])
            jj = int(np.flatnonzero(out.t_gps_s == t0)[0]) if s.imu is False else j
            assert s.values(out, jj) == s.values(s.out, j)


@pytest.mark.parametrize("tow", ["-1e300", "9999999999999.999", "700000", "-5"])
def test_one_bad_time_of_week_does_not_shift_the_rest(tmp_path, tow):
    """A time of week outside the week in one row must not be taken as a week rollover that moves every later
    row by a week: the row is rejected with its line."""
    lines = (DATA_DIR / "ref_urbannav.csv").read_text().split("\n")
    f = lines[5].split(",")
    f[0] = f[1] = tow
    lines[5] = ",".join(f)
    p = tmp_path / "ref.csv"
    p.write_text("\n".join(lines))
    with pytest.raises(InputFileError) as ei:
        read_reference(p, t_ref_gps_s=T_REF_HK)
    assert ei.value.line == 6 and str(p) in str(ei.value)


def test_duplicate_rows_logged(tmp_path, caplog):
    lines = (DATA_DIR / "ref_walk.pos").read_text().split("\n")
    lines.insert(5, lines[4])
    p = tmp_path / "dup.pos"
    p.write_text("\n".join(lines))
    with caplog.at_level(logging.WARNING):
        traj = read_reference(p)
    assert len(traj.t_gps_s) == 20 and any("1 duplicate epochs dropped" in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------------------------------
# Regressions of the bugs the fuzzing found
def _with_line(tmp_path, name, k, text):
    lines = (DATA_DIR / name).read_text().split("\n")
    lines[k] = text if not callable(text) else text(lines[k])
    p = tmp_path / name
    p.write_text("\n".join(lines))
    return p


def test_imu_infinite_time_stamp_names_the_line(tmp_path):
    p = _with_line(tmp_path, "imu_fgo.csv", 20, lambda ln: "inf" + ln[ln.index(","):])
    with pytest.raises(InputFileError, match="non-finite time") as ei:
        read_imu(p)
    assert ei.value.line == 21


@pytest.mark.parametrize("reader, name", [(read_imu, "imu_fgo.csv"), (read_reference, "ref_walk.pos")])
def test_corrupt_gzip_is_an_input_error(tmp_path, reader, name):
    import gzip

    gz = bytearray(gzip.compress((DATA_DIR / name).read_bytes(), mtime=0))
    gz[12:40] = bytes(range(28))
    p = tmp_path / (name + ".gz")
    p.write_bytes(bytes(gz))
    with pytest.raises(InputFileError, match="corrupt gzip"):
        reader(p)


@pytest.mark.parametrize("name, k, edit, fragment", [
    ("ref_urbannav.csv", 4, lambda ln: ln.replace("22.299915404", "nan"), "out of range"),
    ("ref_urbannav.csv", 4, lambda ln: ln.replace("22.299915404", "1e300"), "out of range"),
    ("ref_urbannav.csv", 4, lambda ln: ln.replace("270153,270153", "inf,inf"), "non-finite time"),
    ("ref_ucr.csv", 5, lambda ln: ",".join(ln.split(",")[:2] + ["nan"] + ln.split(",")[3:]), "not near the Earth"),
    ("ref_walk.pos", 6, lambda ln: " ".join(ln.split()[:4] + ["nan"] + ln.split()[5:]), "non-finite position"),
    ("ref_walk.pos", 6, lambda ln: " ".join(ln.split()[:1] + ["17:30:nan"] + ln.split()[2:]), "non-finite time"),
    ("ref_walk.pos", 6, lambda ln: " ".join(ln.split()[:16] + ["inf"] + ln.split()[17:]), "non-finite velocity"),
    ("ref_walk.pos", 6, lambda ln: " ".join(ln.split()[:5] + ["1e300"] + ln.split()[6:]), "not an integer"),
    ("ref_walk.pos", 6, lambda ln: "99999999999/08/28" + ln[10:], "cannot read the time"),
])
def test_reference_non_finite_or_absurd_values_name_the_line(tmp_path, name, k, edit, fragment):
    p = _with_line(tmp_path, name, k, edit)
    kw = {"t_ref_gps_s": T_REF_HK if "urbannav" in name else T_REF_UCR}
    with pytest.raises(InputFileError, match=fragment) as ei:
        read_reference(p, **kw)
    assert ei.value.line == k + 1 and str(p) in str(ei.value)


def test_stray_pos_column_line_does_not_relabel_the_rows(tmp_path):
    lines = (DATA_DIR / "ref_walk.pos").read_text().split("\n")
    lines.insert(10, "%  GPST")
    p = tmp_path / "s.pos"
    p.write_text("\n".join(lines))
    traj = read_reference(p)
    ref = read_reference(DATA_DIR / "ref_walk.pos")
    assert traj.vel_enu_mps is not None and np.array_equal(traj.vel_enu_mps, ref.vel_enu_mps)


def test_header_wider_than_rows_is_an_input_error(tmp_path):
    lines = (DATA_DIR / "ref_ucr.csv").read_text().split("\n")
    p = tmp_path / "w.csv"
    p.write_text("\n".join([lines[0]] + [",".join(ln.split(",")[:3]) for ln in lines[1:] if ln]))
    with pytest.raises(InputFileError, match="beyond the 3 columns"):
        read_reference(p, t_ref_gps_s=T_REF_UCR)


def test_absurd_counter_origin_cannot_collapse_the_times(tmp_path):
    """rtklib_raw: times are counted from the first kept row; -1e300 there made every converted time equal."""
    p = _with_line(tmp_path, "imu_rtklib_raw.csv", 1, lambda ln: ln.rsplit(",", 1)[0] + ",-1e300")
    with pytest.raises(InputFileError, match="not increasing after conversion") as ei:
        read_imu(p, ImuFormat.from_preset("rtklib_raw", start_gps_s=1440437440.0))
    assert ei.value.line == 2
