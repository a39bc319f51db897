"""RINEX navigation reader: real files of three networks/receivers, synthetic RINEX 2 and damaged files."""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest

from fgo_nav.errors import InputFileError
from fgo_nav.gnss import timesys
from fgo_nav.io.rinex_nav import read_rinex_nav

HK_C = ("hksc155c.20n.gz", "hksc155c.20g.gz", "hksc155c.20l.gz", "hksc155c.20b.gz")

# The first GPS record of hksc155c.20n (RINEX 3.02), transcribed into RINEX 2.11 layout below.
G01_V3 = """\
G01 2020 06 03 01 59 44-3.874986432493D-04-2.046363078989D-12 0.000000000000D+00
     1.500000000000D+01-1.981250000000D+01 3.938021020389D-09-1.189473051150D+00
    -9.033828973770D-07 9.922643424943D-03 1.144036650658D-05 5.153627862930D+03
     2.663840000000D+05 2.011656761169D-07 2.949059940618D+00 6.705522537231D-08
     9.806272743078D-01 1.677187500000D+02 7.839507215285D-01-7.684605840552D-09
     4.478757920090D-10 1.000000000000D+00 2.108000000000D+03 0.000000000000D+00
     2.000000000000D+00 0.000000000000D+00 5.122274160385D-09 1.500000000000D+01
     2.591100000000D+05
"""

R01_V3 = """\
R01 2020 06 03 01 45 00 6.247963756323D-05 0.000000000000D+00 2.646300000000D+05
     8.498656250000D+03-1.179232597351D+00-1.862645149231D-09 0.000000000000D+00
     1.964758984375D+04-1.494419097900D+00 0.000000000000D+00 1.000000000000D+00
    -1.387758398438D+04-2.834570884705D+00 1.862645149231D-09 0.000000000000D+00
"""


def _hdr(version: str, ftype: str, system: str, extra: str = "") -> str:
    first = f"{version:>9s}{'':11s}{ftype:<20s}{system:<20s}RINEX VERSION / TYPE\n"
    return first + extra + f"{'':60s}END OF HEADER\n"


def _v2_from_v3(record: str) -> str:
    """Re-lay a RINEX 3 record as RINEX 2.11 (I2 PRN, 2-digit year, 3X indent)."""
    lines = record.splitlines()
    first = lines[0]
    prn = int(first[1:3])
    y, mo, d, h, mi, s = first[4:23].split()
    head = f"{prn:2d} {int(y) % 100:02d} {int(mo):2d} {int(d):2d} {int(h):2d} {int(mi):2d}{float(s):5.1f}"
    out = [head + first[23:]]
    out += ["   " + ln[4:] for ln in lines[1:]]
    return "\n".join(out) + "\n"


def _write(tmp_path, name: str, text: str, gz: bool = False):
    p = tmp_path / name
    data = text.encode("latin-1")
    p.write_bytes(gzip.compress(data) if gz else data)
    return p


# --------------------------------------------------------------------------------------------------
# Real files
def test_hk_single_system_files(hk_dir):
    nav = read_rinex_nav([hk_dir / f for f in HK_C])
    assert not nav.warnings
    systems = {s[0] for s in nav.kepler}
    assert systems == {"G", "E", "C"}
    assert len(nav.glonass) >= 15
    np.testing.assert_allclose(nav.ion_alpha, [6.5193e-09, 2.2352e-08, -5.9605e-08, -1.1921e-07])
    np.testing.assert_allclose(nav.ion_beta, [8.6016e04, 9.8304e04, -6.5536e04, -5.2429e05])
    assert nav.leap_seconds == 18
    # GLONASS frequency numbers from broadcast orbit 2, field 4
    assert nav.glonass_freq_num["R01"] == 1 and nav.glonass_freq_num["R02"] == -4
    assert nav.glonass_freq_num["R03"] == 5
    # Every record list sorted by toe
    for recs in list(nav.kepler.values()) + list(nav.glonass.values()):
        toes = [r.toe_gps_s for r in recs]
        assert toes == sorted(toes)


def test_hk_gps_record_fields(hk_dir):
    nav = read_rinex_nav(hk_dir / "hksc155c.20n.gz")
    r = nav.kepler["G01"][0]
    assert r.toc_gps_s == timesys.datetime_to_gps_s(2020, 6, 3, 1, 59, 44)
    assert r.toe_gps_s == 2108 * 604800 + 266384.0
    assert r.af0 == pytest.approx(-3.874986432493e-04, rel=1e-15)
    assert r.crs == pytest.approx(-19.8125)
    assert r.sqrt_a == pytest.approx(5153.627862930)
    assert r.iode == 15 and r.iodc == 15 and r.health == 0
    assert r.tgd_s == pytest.approx(5.122274160385e-09)
    assert r.ura_m == 2.0


def test_hk_beidou_time_conversion(hk_dir):
    nav = read_rinex_nav(hk_dir / "hksc155c.20b.gz")
    r = nav.kepler["C01"][0]
    # Epoch 2020-06-03 01:00:00 BDT; BDT week 752 + toe 262800 s; BDT = GPST - 14 s.
    assert r.toc_gps_s == timesys.datetime_to_gps_s(2020, 6, 3, 1, 0, 0) + 14.0
    assert r.toe_gps_s == (752 + 1356) * 604800 + 262800.0 + 14.0
    assert r.toe_gps_s == r.toc_gps_s
    assert r.tgd_s == pytest.approx(-5.199999986161e-09) and r.tgd2_s == pytest.approx(-1.019999995577e-08)
    assert r.iode == 0 and r.health == 0


def test_hk_galileo_data_sources(hk_dir):
    nav = read_rinex_nav(hk_dir / "hksc155c.20l.gz")
    sources = {r.data_source for recs in nav.kepler.values() for r in recs}
    assert {258, 517} <= sources                 # both F/NAV and I/NAV records present
    r = nav.kepler["E01"][0]
    assert r.toe_gps_s == 2108 * 604800 + 201000.0
    assert r.tgd_s == pytest.approx(-1.862645149231e-09)     # BGD E5a/E1


def test_hk_glonass_record(hk_dir):
    nav = read_rinex_nav(hk_dir / "hksc155c.20g.gz")
    r = nav.glonass["R01"][0]
    # Epoch in UTC; GPST = UTC + 18 s in 2020
    assert r.toe_gps_s == timesys.datetime_to_gps_s(2020, 6, 3, 1, 45, 0) + 18.0
    assert r.tau_n_s == pytest.approx(-6.247963756323e-05)        # file holds -TauN
    assert r.pos_ecef_m == pytest.approx((8498656.25, 19647589.84375, -13877583.98438))
    assert r.vel_ecef_mps[0] == pytest.approx(-1179.232597351)
    assert r.acc_ecef_mps2[0] == pytest.approx(-1.862645149231e-06)
    assert r.freq_num == 1 and r.health == 0


def test_ucr_mixed_303_without_leading_zeros(ucr_dir):
    nav = read_rinex_nav(ucr_dir / "COM3_200712.nav.gz")
    assert {s[0] for s in nav.kepler} == {"G", "E", "C"}
    assert sum(len(v) for v in nav.kepler.values()) >= 70
    r = nav.kepler["G21"][0]
    assert r.af0 == pytest.approx(0.225934199989e-04)          # written ".225934199989E-04"
    assert r.toe_gps_s == 2114 * 604800 + 7200.0
    assert r.fit_interval_h == 4.0
    assert nav.ion_alpha is None


def test_matrtklib_mixed_304(matrtk_dir):
    nav = read_rinex_nav(matrtk_dir / "base.nav.gz")
    assert {s[0] for s in nav.kepler} == {"G", "E", "C", "J"}
    assert sum(map(len, nav.glonass.values())) == 19 and len(nav.glonass_freq_num) == len(nav.glonass) == 10
    assert nav.ion_alpha is not None and nav.ion_alpha[0] == pytest.approx(1.8626e-08)
    # Exact duplicate records (the same broadcast logged twice) are merged
    for recs in nav.kepler.values():
        keys = [(r.toe_gps_s, r.data_source, r.iode, r.af0) for r in recs]
        assert len(keys) == len(set(keys))


def test_merge_is_idempotent(hk_dir):
    one = read_rinex_nav(hk_dir / "hksc155c.20n.gz")
    twice = read_rinex_nav([hk_dir / "hksc155c.20n.gz", hk_dir / "hksc155c.20n.gz"])
    assert {s: len(v) for s, v in one.kepler.items()} == {s: len(v) for s, v in twice.kepler.items()}
    both = read_rinex_nav([hk_dir / "hksc155c.20n.gz", hk_dir / "hksc155d.20n.gz"])
    assert sum(map(len, both.kepler.values())) > sum(map(len, one.kepler.values()))
    assert len(both.paths) == 2


# --------------------------------------------------------------------------------------------------
# Synthetic files
def test_rinex2_gps_equals_rinex3(tmp_path):
    v3 = _write(tmp_path, "a.nav", _hdr("3.02", "N: GNSS NAV DATA", "G: GPS") + G01_V3)
    ion = (f"{'':2s}{'  .6519D-08':>12s}{'  .2235D-07':>12s}{' -.5960D-07':>12s}{' -.1192D-06':>12s}{'':10s}ION ALPHA\n"
           f"{'':2s}{'  .8602D+05':>12s}{'  .9830D+05':>12s}{' -.6554D+05':>12s}{' -.5243D+06':>12s}{'':10s}ION BETA\n")
    v2 = _write(tmp_path, "a.20n", _hdr("2.11", "N: GPS NAV DATA", "", ion) + _v2_from_v3(G01_V3))
    r3 = read_rinex_nav(v3).kepler["G01"][0]
    nav2 = read_rinex_nav(v2)
    assert nav2.kepler["G01"][0] == r3
    np.testing.assert_allclose(nav2.ion_alpha, [0.6519e-08, 0.2235e-07, -0.5960e-07, -0.1192e-06])
    np.testing.assert_allclose(nav2.ion_beta[3], -0.5243e06)


def test_rinex2_glonass_equals_rinex3(tmp_path):
    v3 = _write(tmp_path, "a.nav", _hdr("3.02", "N: GNSS NAV DATA", "R: GLONASS") + R01_V3)
    v2 = _write(tmp_path, "a.20g", _hdr("2.11", "G: GLONASS NAV DATA", "") + _v2_from_v3(R01_V3))
    assert read_rinex_nav(v2).glonass["R01"][0] == read_rinex_nav(v3).glonass["R01"][0]


def test_rinex305_glonass_extra_line_and_touching_numbers(tmp_path):
    rec = R01_V3 + "     0.000000000000D+00 0.000000000000D+00 0.000000000000D+00 0.000000000000D+00\n"
    text = _hdr("3.05", "N: GNSS NAV DATA", "M") + rec + G01_V3
    nav = read_rinex_nav(_write(tmp_path, "m.rnx", text))
    assert "R01" in nav.glonass and "G01" in nav.kepler and not nav.warnings
    # Fields that touch each other and use lower-case 'd' exponents
    g = G01_V3.replace("-3.874986432493D-04", "-3.874986432493d-04")
    nav2 = read_rinex_nav(_write(tmp_path, "g.rnx", _hdr("3.04", "N: GNSS NAV DATA", "G") + g))
    assert nav2.kepler["G01"][0].af0 == pytest.approx(-3.874986432493e-04)
    assert nav2.kepler["G01"][0].af1 == pytest.approx(-2.046363078989e-12)


def test_misaligned_line_free_form_fallback(tmp_path):
    # A writer that put one space less before the values: fixed columns fail, tokens still parse.
    bad = G01_V3.replace("     1.500000000000D+01-1.981250000000D+01",
                         "    1.500000000000D+01 -1.981250000000D+01")
    nav = read_rinex_nav(_write(tmp_path, "x.rnx", _hdr("3.02", "N: GNSS NAV DATA", "G") + bad))
    assert nav.kepler["G01"][0].crs == pytest.approx(-19.8125)


def test_gzip_by_magic_and_latin1(tmp_path):
    text = _hdr("3.02", "N: GNSS NAV DATA", "G", "Zürich é station \xb0                                COMMENT\n") + G01_V3
    p = _write(tmp_path, "nav_without_gz_suffix.txt", text, gz=True)
    nav = read_rinex_nav(str(p))
    assert len(nav.kepler["G01"]) == 1


def test_malformed_record_skipped_with_file_and_line(tmp_path, caplog):
    g02 = G01_V3.replace("G01", "G02")
    bad = G01_V3.replace("G01", "G03").replace("9.922643424943D-03", "9.92264X424943D-03")
    text = _hdr("3.02", "N: GNSS NAV DATA", "G") + G01_V3 + bad + g02
    p = _write(tmp_path, "bad.rnx", text)
    with caplog.at_level("WARNING"):
        nav = read_rinex_nav(p)
    assert set(nav.kepler) == {"G01", "G02"}
    assert len(nav.warnings) == 1
    w = nav.warnings[0]
    assert str(p) in w and "line 11" in w        # header 2 lines + 8 lines of G01 -> G03 at line 11
    assert any("1 malformed" in r.message for r in caplog.records)


def test_truncated_record_resynchronises(tmp_path):
    lines = G01_V3.splitlines(keepends=True)
    truncated = "".join(lines[:4]).replace("G01", "G05")        # epoch + 3 orbit lines, then next record
    text = _hdr("3.02", "N: GNSS NAV DATA", "G") + truncated + G01_V3
    nav = read_rinex_nav(_write(tmp_path, "t.rnx", text))
    assert set(nav.kepler) == {"G01"} and len(nav.warnings) == 1 and "line 3" in nav.warnings[0]
    # Truncated at end of file
    nav2 = read_rinex_nav(_write(tmp_path, "t2.rnx", _hdr("3.02", "N: GNSS NAV DATA", "G") + G01_V3 + truncated))
    assert set(nav2.kepler) == {"G01"} and len(nav2.warnings) == 1


def test_implausible_values_are_malformed(tmp_path):
    bad = G01_V3.replace("5.153627862930D+03", "0.000000000000D+00")   # sqrt(A) = 0
    nav = read_rinex_nav(_write(tmp_path, "z.rnx", _hdr("3.02", "N: GNSS NAV DATA", "G") + bad))
    assert not nav.kepler and len(nav.warnings) == 1


@pytest.mark.parametrize("content, fragment, line", [
    ("", "empty", 1),
    ("\n\n", "empty", 1),
    ("     3.04           OBSERVATION DATA    M                   RINEX VERSION / TYPE\n"
     f"{'':60s}END OF HEADER\n", "not a navigation file", 1),
    ("     4.00           N: GNSS NAV DATA    M                   RINEX VERSION / TYPE\n"
     f"{'':60s}END OF HEADER\n", "unsupported RINEX version 4", 1),
    ("hello world\n", "RINEX VERSION / TYPE", 1),
    ("     3.04           N: GNSS NAV DATA    M                   RINEX VERSION / TYPE\n"
     "G01 2020 06 03 01 59 44-3.874986432493D-04-2.046363078989D-12 0.000000000000D+00\n",
     "END OF HEADER", 2),
])
def test_not_a_nav_file_raises(tmp_path, content, fragment, line):
    p = _write(tmp_path, "x.nav", content)
    with pytest.raises(InputFileError) as ei:
        read_rinex_nav(p)
    assert fragment in str(ei.value) and str(p) in str(ei.value)
    assert ei.value.line == line


def test_binary_garbage_and_missing_file(tmp_path):
    rng = np.random.default_rng(1)
    p = tmp_path / "garbage.nav"
    p.write_bytes(rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes())
    with pytest.raises(InputFileError):
        read_rinex_nav(p)
    with pytest.raises(InputFileError, match="cannot read"):
        read_rinex_nav(tmp_path / "missing.nav")
    bad_gz = tmp_path / "bad.gz"
    bad_gz.write_bytes(b"\x1f\x8b" + b"\x00" * 20)
    with pytest.raises(InputFileError, match="gzip"):
        read_rinex_nav(bad_gz)


def test_week_resolved_against_toc(tmp_path):
    # A writer that put the week modulo 1024 (2108 % 1024 = 60): toe is resolved to the toc's week.
    rec = G01_V3.replace("2.108000000000D+03", "6.000000000000D+01")
    nav = read_rinex_nav(_write(tmp_path, "w.rnx", _hdr("3.02", "N: GNSS NAV DATA", "G") + rec))
    r = nav.kepler["G01"][0]
    assert r.toe_gps_s == 2108 * 604800 + 266384.0
    assert math.isclose(r.toe_gps_s - r.toc_gps_s, 266384.0 - (3 * 86400 + 7184.0))


def test_rtklib_convbin_rinex2_and_rinex3_agree(drive_dir, tmp_path):
    """A real RINEX 2.11 GPS nav file (and a GEO 'H' nav file) written by RTKLIB's convbin from the
    u-blox log, against the RINEX 3.04 file convbin writes from the same messages."""
    import shutil
    import subprocess
    convbin = shutil.which("convbin")
    if convbin is None:
        pytest.skip("RTKLIB convbin not installed")
    ubx = tmp_path / "walk.ubx"
    ubx.write_bytes(gzip.decompress((drive_dir / "walk_0827" / "gnss_1730.ubx.gz").read_bytes()))
    out = {}
    for ver in ("2.11", "3.04"):
        d = tmp_path / ver
        d.mkdir()
        subprocess.run([convbin, "-r", "ubx", "-v", ver, "-d", str(d), str(ubx)], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)
        out[ver] = read_rinex_nav(d / "walk.nav")
        assert not out[ver].warnings
    v2, v3 = out["2.11"], out["3.04"]
    assert len(v2.kepler) >= 4
    for sat, recs in v2.kepler.items():
        assert recs == v3.kepler[sat], sat
    if (tmp_path / "2.11" / "walk.hnav").exists():       # SBAS GEO navigation: read, nothing kept
        geo = read_rinex_nav(tmp_path / "2.11" / "walk.hnav")
        assert not geo.kepler and not geo.glonass and not geo.warnings


@pytest.mark.parametrize("fname, ftype, system", [
    ("hksc155c.20l.gz", "N: GNSS NAV DATA", "E: GALILEO"),
    ("hksc155c.20l.gz", "L: GALILEO NAV DATA", ""),
    ("hksc155c.20b.gz", "N: GNSS NAV DATA", "C: BEIDOU"),
    ("hksc155c.20b.gz", "B: BDS NAV DATA", ""),
])
def test_rinex2_layout_galileo_beidou(hk_dir, tmp_path, fname, ftype, system):
    """RINEX 2-layout Galileo/BeiDou records (2-digit PRN and year, 3X indent) read like the 3.02 ones."""
    text = gzip.decompress((hk_dir / fname).read_bytes()).decode("latin-1")
    lines = text.splitlines()
    body = lines[[i for i, ln in enumerate(lines) if "END OF HEADER" in ln][0] + 1:]
    rec3 = "\n".join(body[:8]) + "\n"
    sat = rec3[:3]
    v3 = read_rinex_nav(_write(tmp_path, "r3.nav", _hdr("3.02", "N: GNSS NAV DATA", system[:1] or sat[0]) + rec3))
    v2 = read_rinex_nav(_write(tmp_path, "r2.nav", _hdr("2.12", ftype, system) + _v2_from_v3(rec3)))
    assert v2.kepler[sat] == v3.kepler[sat] and not v2.warnings
