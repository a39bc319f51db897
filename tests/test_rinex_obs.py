"""Tests of the RINEX observation reader and writer (fgo_nav.io.rinex_obs)."""

from __future__ import annotations

import gzip
import logging
from fractions import Fraction

import numpy as np
import pytest

from fgo_nav.errors import InputFileError
from fgo_nav.gnss.timesys import datetime_to_gps_s, glonass_to_gps_s
from fgo_nav.io.rinex_obs import read_rinex_obs, write_rinex_obs
from fgo_nav.records import LLI_HALF_CYCLE, LLI_SLIP, ObsData


def h(content: str, label: str) -> str:
    """One header line: content in columns 1-60, label in 61-80."""
    return f"{content:<60s}{label:<20s}"


def v3_header(types=("G    4 C1C L1C D1C S1C",), version="3.03", time_system="GPS", extra=()):
    lines = [h(f"{version:>9s}           OBSERVATION DATA    M: Mixed", "RINEX VERSION / TYPE"),
             h("MINI", "MARKER NAME")]
    lines += [h(t, "SYS / # / OBS TYPES") for t in types]
    lines += list(extra)
    lines.append(h(f"  2020     7    12     1    36   12.2000000     {time_system}", "TIME OF FIRST OBS"))
    lines.append(h("", "END OF HEADER"))
    return "\n".join(lines) + "\n"


# Three 1 Hz epochs of two GPS satellites (values in the u-blox layout of the UCR files).
GOOD_BODY = """\
> 2020  7 12  1 36 24.0000000  0  2
G24  21710986.981 1 114092012.05326     -1528.782          40.000
G27  20117573.536 1 105718560.759 1     -1855.332          47.000
> 2020  7 12  1 36 25.0000000  0  2
G24  21711278.058 1 114093541.980 2     -1531.813          41.000
G27  20117926.611 1 105720416.091 1     -1856.092          47.000
> 2020  7 12  1 36 26.0000000  0  2
G24  21711569.513 1 114095073.703 2     -1533.100          41.000
G27  20118279.944 1 105722272.544 1     -1857.030          47.000
"""

# RINEX 2.11, 10 observation types (two header lines, two data lines per satellite), 13 satellites
# (satellite list continued on a second line, one with a blank system letter), a flag-4 header block,
# a flag-6 cycle-slip record, a power-failure epoch and short lines.
RINEX211 = """\
     2.11           OBSERVATION DATA    M (MIXED)           RINEX VERSION / TYPE
handmade            fgo_nav tests       20200712 000000 UTC PGM / RUN BY / DATE
TEST                                                        MARKER NAME
12345               TESTREC 1           1.0                 REC # / TYPE / VERS
 -2430649.9956 -4703693.1521  3544979.9129                  APPROX POSITION XYZ
        0.1000        0.0000        0.0000                  ANTENNA: DELTA H/E/N
    10    C1    P1    L1    D1    S1    P2    L2    C2    S2# / TYPES OF OBSERV
          D2                                                # / TYPES OF OBSERV
     1.000                                                  INTERVAL
  2020     7    12     1    36   24.0000000     GPS         TIME OF FIRST OBS
                                                            END OF HEADER
 20  7 12  1 36 24.0000000  0 13G01G02G03G04G05G06G07G08G09G10R05G12 0.000123456
                                 14
  20001000.125    20001000.625   105005000.250 8     -1489.500          41.000
  20001002.125    82004000.500 7                        39.000       -1191.750
  20002000.250                   105010000.500 8     -1479.000          42.000
  20002002.250    82008001.000 7                        40.000       -1183.500
  20003000.375    20003000.875   105015000.75018     -1468.500          43.000
  20003002.375    82012001.500 7                        41.000       -1175.250
  20004000.500    20004001.000   105020001.00028     -1458.000          44.000
  20004002.500    82016002.000 7                        42.000       -1167.000
  20005000.625    20005001.125   105025001.25078     -1447.500          45.000
  20005002.625    82020002.500 7                        43.000       -1158.750
  20006000.750    20006001.250   105030001.500 8     -1437.000          46.000
  20006002.750    82024003.00017  20006002.000          44.000       -1150.500
  20007000.875    20007001.375   105035001.750 8     -1426.500          47.000
  20007002.875    82028003.500 7                        45.000       -1142.250
  20008001.000    20008001.500   105040002.000 8     -1416.000          48.000
  20008003.000    82032004.000 7                        46.000       -1134.000
  20009001.125    20009001.625   105045002.250 8     -1405.500          49.000
  20009003.125    82036004.500 7                        47.000       -1125.750
  20010001.250    20010001.750   105050002.500 8     -1395.000          50.000

  20011001.375    20011001.875   105055002.750 8     -1384.500          51.000
  20011003.375    82044005.500 7  20011002.625          49.000       -1109.250
  20012001.500    20012002.000   105060003.000 8     -1374.000          52.000
  20012003.500    82048006.000 7                        50.000       -1101.000
  20013001.625    20013002.125   105065003.250 8     -1363.500          53.000
  20013003.625    82052006.500 7                        51.000       -1092.750
                            4  2
A COMMENT INSIDE A FLAG-4 BLOCK                             COMMENT
     1.000                                                  INTERVAL
 20  7 12  1 36 25.0000000  0  2G01R05
  21000000.500    21000001.000   106000000.750 9     -1000.000          45.000
  21000003.000    83000000.250                          43.000        -800.000
  21000000.500    21000001.000   106000000.750 9     -1000.000          45.000
  21000003.000    83000000.250    21000002.000          43.000        -800.000
 20  7 12  1 36 25.0000000  6  1G01
                                              1

 20  7 12  1 36 26.0000000  1  1G01
  21000100.500                   106000500.750
  21000103.000
"""


def write(tmp_path, text, name="t.obs"):
    p = tmp_path / name
    p.write_bytes(text.encode("latin-1") if isinstance(text, str) else text)
    return p


def assert_same_obs(a: ObsData, b: ObsData):
    assert a.bands == b.bands
    assert len(a.epochs) == len(b.epochs)
    np.testing.assert_array_equal(a.times_gps_s, b.times_gps_s)
    for ea, eb in zip(a.epochs, b.epochs):
        assert ea.sats == eb.sats
        assert ea.flag == eb.flag
        assert ea.rx_clock_offset_s == eb.rx_clock_offset_s
        for name in ("code_m", "phase_cyc", "doppler_hz", "cn0_dbhz", "lli"):
            np.testing.assert_array_equal(getattr(ea, name), getattr(eb, name), err_msg=name)


def raw_fields(line: str, n_types: int):
    """Independent parse of one RINEX 3 satellite line: (value, lli) per observation type."""
    out = []
    for k in range(n_types):
        fld = line[3 + 16 * k:3 + 16 * k + 14]
        lli = line[3 + 16 * k + 14:3 + 16 * k + 15].strip()
        out.append((float(fld) if fld.strip() else np.nan, int(lli) if lli else 0))
    return out


# --------------------------------------------------------------------------------------------------
# Real files
def test_ucr_rover_303_beidou_c2i_is_l1(ucr_dir):
    path = ucr_dir / "COM3_200712.obs.gz"
    obs = read_rinex_obs(path)
    raw = gzip.open(path, "rt", encoding="latin-1").read().splitlines()
    n_epoch_lines = sum(1 for l in raw if l.startswith(">"))
    n_sat_lines = sum(1 for l in raw[23:] if l[:1] in "GEC")
    assert obs.header.version == 3.03
    assert len(obs.epochs) == n_epoch_lines == 3810
    assert sum(len(e.sats) for e in obs.epochs) == n_sat_lines
    assert obs.signals == {("G", "L1"): "1C", ("E", "L1"): "1C", ("C", "L1"): "2I"}
    assert obs.header.obs_types["C"] == ("C2I", "L2I", "D2I", "S2I")
    assert obs.warnings == []
    np.testing.assert_allclose(obs.header.approx_pos_ecef_m, [-2430649.9956, -4703693.1521, 3544979.9129])
    e0 = obs.epochs[0]
    assert e0.t_gps_s == datetime_to_gps_s(2020, 7, 12, 1, 36, 23) + 0.994
    # First epoch, by hand from the raw text: G24 and C20 (BeiDou B1I on band L1).
    assert e0.sats[0] == "G24"
    assert e0.code_m[0, 0] == 21710986.981 and e0.phase_cyc[0, 0] == 114092012.053
    assert e0.doppler_hz[0, 0] == -1528.782 and e0.cn0_dbhz[0, 0] == 40.0
    assert e0.lli[0, 0] == 0      # "...053 2": the 2 is the SSI column, the LLI column is blank
    k = e0.sats.index("C20")
    line = next(l for l in raw[24:48] if l.startswith("C20"))
    (c, _), (ph, lli), (d, _), (s, _) = raw_fields(line, 4)
    assert (e0.code_m[k, 0], e0.phase_cyc[k, 0], e0.doppler_hz[k, 0], e0.cn0_dbhz[k, 0]) == (c, ph, d, s)
    assert e0.lli[k, 0] == lli == 0
    # The first record with a phase LLI digit, by hand.
    n = next(n for n, l in enumerate(raw) if n > 23 and l[:1] in "GEC" and l[33:34].strip())
    ep = sum(1 for l in raw[:n] if l.startswith(">")) - 1
    line = raw[n]
    e = obs.epochs[ep]
    k = e.sats.index(line[0] + line[1:3].replace(" ", "0"))
    assert e.lli[k, 0] == int(line[33]) & 3 and e.phase_cyc[k, 0] == float(line[19:33])
    assert sum(int(np.count_nonzero(e.lli & LLI_SLIP)) for e in obs.epochs) > 100
    assert np.all(np.diff(obs.times_gps_s) > 0)
    assert e0.code_m.shape == (len(e0.sats), 1) and e0.lli.dtype == np.int8


def test_ucr_every_value_matches_independent_parse(ucr_dir, tmp_path):
    # A 2000-line prefix (about 80 epochs) of the base file, compared field by field with float().
    path = ucr_dir / "rbst0711base.obs.gz"
    raw = gzip.open(path, "rt", encoding="latin-1").read().splitlines()[:2000]
    while not raw[-1].startswith(">"):
        raw.pop()
    raw.pop()
    p = write(tmp_path, "\n".join(raw) + "\n")
    obs = read_rinex_obs(p, systems=("G", "E", "C"))
    i = next(k for k, l in enumerate(raw) if "END OF HEADER" in l) + 1
    ep = -1
    n_checked = 0
    for line in raw[i:]:
        if line.startswith(">"):
            ep += 1
            continue
        sat = line[0] + line[1:3].replace(" ", "0")
        e = obs.epochs[ep]
        k = e.sats.index(sat)
        (c, _), (ph, lli), (d, _), (s, _) = raw_fields(line, 4)
        got = (e.code_m[k, 0], e.phase_cyc[k, 0], e.doppler_hz[k, 0], e.cn0_dbhz[k, 0])
        np.testing.assert_array_equal(got, (c, ph, d, s))
        assert e.lli[k, 0] == lli & 3
        n_checked += 1
    assert n_checked == sum(len(e.sats) for e in obs.epochs) > 1500
    assert "G08" in obs.epochs[0].sats      # written "G 8"


def test_hk_302_two_bands_glonass_c1i(hk_dir):
    obs = read_rinex_obs(hk_dir / "2020_06_03_TST_03.obs.gz", bands=("L1", "L2"))
    assert obs.header.version == 3.02
    assert len(obs.epochs) == 986
    assert obs.signals[("C", "L1")] == "1I" and obs.signals[("C", "L2")] == "7I"
    assert obs.signals[("R", "L1")] == "1C" and obs.signals[("R", "L2")] == "2C"
    assert obs.signals[("G", "L2")] == "2L" and obs.signals[("E", "L2")] == "7Q"
    e0 = obs.epochs[0]
    assert {s[0] for e in obs.epochs for s in e.sats} == {"G", "R", "E", "C", "J"}
    # "E15  24130320.902 1 126805698.482 1 ... 24130327.622 1  97162828.83511 ..."
    k = e0.sats.index("E15")
    np.testing.assert_array_equal(e0.code_m[k], [24130320.902, 24130327.622])
    np.testing.assert_array_equal(e0.phase_cyc[k], [126805698.482, 97162828.835])
    np.testing.assert_array_equal(e0.lli[k], [0, 1])     # "...482 1": SSI only; "...83511": LLI 1
    # "G22 ... 133282794.365 5": SSI 5, no LLI; no L2 data -> NaN.
    k = e0.sats.index("G22")
    assert e0.lli[k, 0] == 0 and np.isnan(e0.code_m[k, 1]) and np.isnan(e0.phase_cyc[k, 1])
    # "G 3  26201388.472 9               9 ...": blank phase is NaN, the code is kept.
    k = e0.sats.index("G03")
    assert e0.code_m[k, 0] == 26201388.472 and np.isnan(e0.phase_cyc[k, 0])
    assert e0.code_m.shape == (len(e0.sats), 2)


def test_hk_systems_filter_and_drop_counted(hk_dir, caplog):
    with caplog.at_level(logging.INFO, logger="fgo_nav.io.rinex_obs"):
        obs = read_rinex_obs(hk_dir / "2020_06_03_TST_03.obs.gz", systems=("G", "R"))
    assert {s[0] for e in obs.epochs for s in e.sats} == {"G", "R"}
    assert set(obs.signals) == {("G", "L1"), ("R", "L1")}
    assert "dropped" in caplog.text and " C" in caplog.text


def test_matrtklib_304_multifrequency_glonass_slots(matrtk_dir):
    obs = read_rinex_obs(matrtk_dir / "rover.obs.gz", bands=("L1", "L2", "L5"))
    hd = obs.header
    assert hd.version == 3.04 and hd.interval_s == 1.0 and hd.receiver_type == "SEPT MOSAIC-X5"
    assert hd.glonass_slots == {"R01": 1, "R02": -4, "R03": 5, "R11": 0, "R12": -1, "R17": 4, "R18": -3,
                                "R24": 2}
    assert hd.obs_types["G"][:3] == ("X1", "C1C", "L1C") and len(hd.obs_types["G"]) == 17
    assert obs.signals[("G", "L5")] == "5Q" and obs.signals[("C", "L5")] == "6I"
    assert obs.signals[("C", "L1")] == "2I" and obs.signals[("E", "L2")] == "7Q"
    assert len(obs.epochs) == 301
    e0 = obs.epochs[0]
    # "C01         9.000    36842422.530 7 191848164.08007 ..." (the X1 column comes first).
    k = e0.sats.index("C01")
    np.testing.assert_array_equal(e0.code_m[k], [36842422.530, 36842420.234, 36842422.020])
    np.testing.assert_array_equal(e0.phase_cyc[k], [191848164.080, 148349163.597, 155892347.721])
    np.testing.assert_array_equal(e0.cn0_dbhz[k], [44.438, 45.563, 46.750])
    assert not any(s.startswith("S") for e in obs.epochs for s in e.sats)


def test_signal_switch_sets_slip_and_priority_override(matrtk_dir):
    # G07 loses C2W/L2W at epoch 10 and is then read from C2L/L2L: another phase bias, so a slip.
    obs = read_rinex_obs(matrtk_dir / "rover.obs.gz", bands=("L2",))
    raw = gzip.open(matrtk_dir / "rover.obs.gz", "rt", encoding="latin-1").read().splitlines()
    g07 = [l for l in raw if l.startswith("G07")]
    types = obs.header.obs_types["G"]
    iw, il = types.index("L2W"), types.index("L2L")
    for ep in (9, 10, 11):
        e = obs.epochs[ep]
        k = e.sats.index("G07")
        f = raw_fields(g07[ep], len(types))
        expect = f[iw][0] if not np.isnan(f[iw][0]) else f[il][0]
        assert e.phase_cyc[k, 0] == expect
    assert np.isnan(raw_fields(g07[10], len(types))[iw][0])
    k10 = obs.epochs[10].sats.index("G07")
    k11 = obs.epochs[11].sats.index("G07")
    assert obs.epochs[10].lli[k10, 0] & LLI_SLIP
    assert obs.epochs[11].lli[k11, 0] == raw_fields(g07[11], len(types))[il][1] & 3
    obs_l = read_rinex_obs(matrtk_dir / "rover.obs.gz", bands=("L2",), signal_priority={"G": {"L2": ("2L",)}})
    assert obs_l.signals[("G", "L2")] == "2L" and obs_l.signals[("E", "L2")] == "7Q"
    e = obs_l.epochs[0]
    k = e.sats.index("G07")
    assert e.phase_cyc[k, 0] == raw_fields(g07[0], len(types))[il][0]


# --------------------------------------------------------------------------------------------------
# RINEX 2.11
def test_rinex211_literal(tmp_path):
    obs = read_rinex_obs(write(tmp_path, RINEX211, "t.20o"), bands=("L1", "L2"))
    hd = obs.header
    assert hd.version == 2.11 and hd.marker_name == "TEST" and hd.receiver_type == "TESTREC 1"
    np.testing.assert_array_equal(hd.antenna_delta_hen_m, [0.1, 0.0, 0.0])
    assert hd.obs_types["G"] == ("C1C", "C1W", "L1C", "D1C", "S1C", "C2W", "L2W", "C2X", "S2W", "D2W")
    assert hd.obs_types["R"] == ("C1C", "C1P", "L1C", "D1C", "S1C", "C2P", "L2C", "C2C", "S2C", "D2C")
    assert obs.signals == {("G", "L1"): "1C", ("G", "L2"): "2W", ("R", "L1"): "1C", ("R", "L2"): "2C"}
    # Flag 4 (header block) and flag 6 (cycle-slip record) epochs leave no epoch behind.
    assert [e.flag for e in obs.epochs] == [0, 0, 1]
    t0 = datetime_to_gps_s(2020, 7, 12, 1, 36, 24)
    np.testing.assert_array_equal(obs.times_gps_s, [t0, t0 + 1, t0 + 2])
    assert any("flag 4" in w and "line 40" in w for w in obs.warnings)
    e = obs.epochs[0]
    assert e.rx_clock_offset_s == 0.000123456
    assert e.sats == ["G01", "G02", "G03", "G04", "G05", "G06", "G07", "G08", "G09", "G10", "R05", "G12", "G14"]
    # Values by hand from the literal.
    assert e.code_m[0, 0] == 20001000.125 and e.phase_cyc[0, 0] == 105005000.250
    assert e.doppler_hz[0, 0] == -1489.5 and e.cn0_dbhz[0, 0] == 41.0
    assert e.code_m[0, 1] == 20001002.125 and e.phase_cyc[0, 1] == 82004000.5       # P2 with L2
    assert e.doppler_hz[0, 1] == -1191.75 and e.cn0_dbhz[0, 1] == 39.0
    assert e.code_m[1, 0] == 20002000.25          # G02: C1 used although P1 is blank
    np.testing.assert_array_equal(e.lli[2:6, 0], [1, 2, 3, 0])    # LLI 7 -> bits 0 and 1
    assert e.lli[5, 1] == 1
    assert np.isnan(e.code_m[9, 1]) and np.isnan(e.phase_cyc[9, 1])   # G10: empty second line
    assert e.code_m[10, 1] == 20011002.625 and e.phase_cyc[10, 1] == 82044005.5   # R05: C2 with L2
    assert e.code_m[12, 0] == 20013001.625         # " 14" -> G14
    e2 = obs.epochs[2]
    assert e2.sats == ["G01"] and e2.code_m[0, 1] == 21000103.0 and np.isnan(e2.phase_cyc[0, 1])
    assert np.isnan(e2.doppler_hz[0, 0])


def test_rinex211_events_do_not_count_as_malformed(tmp_path, caplog):
    with caplog.at_level(logging.WARNING):
        obs = read_rinex_obs(write(tmp_path, RINEX211))
    assert not any("malformed" in w for w in obs.warnings)
    assert "malformed" not in caplog.text


def test_rinex211_truncated_epoch(tmp_path):
    lines = RINEX211.splitlines()
    cut = "\n".join(lines[:lines.index(" 20  7 12  1 36 25.0000000  0  2G01R05") + 3]) + "\n"
    obs = read_rinex_obs(write(tmp_path, cut, "cut.11o"))
    assert len(obs.epochs) == 1
    assert any("cut.11o, line 43" in w and "malformed" in w for w in obs.warnings)


# --------------------------------------------------------------------------------------------------
# Times
def test_irregular_5hz_epochs_exact(tmp_path):
    secs = ["12.2000000", "12.4000000", "12.7000000", "12.9000000", "13.2000000", "13.4000000", "59.9000000"]
    body = "".join(f"> 2020  7 12  1 36 {s:>10s}  0  1\nG24  21710986.981 1 114092012.053 2\n" for s in secs)
    p = write(tmp_path, v3_header() + body)
    obs = read_rinex_obs(p)
    t = obs.times_gps_s
    base = datetime_to_gps_s(2020, 7, 12, 1, 36, 0)
    for ti, s in zip(t, secs):
        exact = Fraction(int(base)) + Fraction(s)
        # The nearest float64 (spacing 2.4e-7 s at this date): nothing lost beyond that rounding.
        assert abs(Fraction(ti) - exact) <= Fraction(np.spacing(ti)) / 2
        assert abs(float(Fraction(ti) - exact)) < 1.2e-7
    np.testing.assert_array_equal(np.round(np.diff(t), 7), [0.2, 0.3, 0.2, 0.3, 0.2, 46.5])
    # The writer reproduces the written seconds text.
    out = tmp_path / "w.obs"
    write_rinex_obs(out, obs)
    epoch_lines = [l for l in out.read_text().splitlines() if l.startswith(">")]
    assert [l[18:29].strip() for l in epoch_lines] == secs
    assert "INTERVAL" not in out.read_text()          # irregular spacing: no INTERVAL line
    np.testing.assert_array_equal(read_rinex_obs(out).times_gps_s, t)


@pytest.mark.parametrize("ts, expected", [
    ("GPS", datetime_to_gps_s(2020, 7, 12, 1, 36, 24)),
    ("GAL", datetime_to_gps_s(2020, 7, 12, 1, 36, 24)),
    ("BDT", datetime_to_gps_s(2020, 7, 12, 1, 36, 24) + 14.0),
    ("GLO", glonass_to_gps_s(2020, 7, 12, 1, 36, 24)),
])
def test_time_systems(tmp_path, ts, expected):
    obs = read_rinex_obs(write(tmp_path, v3_header(time_system=ts) + GOOD_BODY))
    assert obs.epochs[0].t_gps_s == expected
    assert obs.header.time_system == ts
    if ts == "GLO":
        assert expected == datetime_to_gps_s(2020, 7, 11, 22, 36, 24) + 18


def test_out_of_order_and_duplicate_epochs(tmp_path):
    ep = GOOD_BODY.splitlines(keepends=True)
    e1, e2, e3 = "".join(ep[0:3]), "".join(ep[3:6]), "".join(ep[6:9])
    dup = e2.replace("21711278.058", "99999999.999")
    obs = read_rinex_obs(write(tmp_path, v3_header() + e3 + e2 + e1 + dup))
    t0 = datetime_to_gps_s(2020, 7, 12, 1, 36, 24)
    np.testing.assert_array_equal(obs.times_gps_s, [t0, t0 + 1, t0 + 2])
    assert obs.epochs[1].code_m[0, 0] == 21711278.058     # first occurrence kept
    assert any("2 epoch(s) out of time order" in w for w in obs.warnings)
    assert any("1 epoch(s) with a duplicated time" in w for w in obs.warnings)
    # An unreadable first occurrence does not take the good duplicate with it.
    bad_first = e2.replace("21711278.058", "2171127x.058")
    obs = read_rinex_obs(write(tmp_path, v3_header() + e1 + bad_first + e3 + e2))
    assert len(obs.epochs) == 3 and obs.epochs[1].code_m[0, 0] == 21711278.058


def test_flags_clock_offset_and_events_v3(tmp_path):
    body = ("> 2020  7 12  1 36 24.0000000  1  1       0.000123456789\n"
            "G24  21710986.981 1 114092012.053 2\n"
            ">                              4  1\n"
            + h("SOME COMMENT", "COMMENT") + "\n"
            "> 2020  7 12  1 36 24.5000000  5  0\n"
            "> 2020  7 12  1 36 24.9000000  6  1\n"
            "G24                 114092512.053 1\n"
            "> 2020  7 12  1 36 25.0000000  0  1\n"
            "G24  21711278.058 1 114093541.980 2\n")
    obs = read_rinex_obs(write(tmp_path, v3_header() + body))
    assert [e.flag for e in obs.epochs] == [1, 0]
    assert obs.epochs[0].rx_clock_offset_s == 0.000123456789 and obs.epochs[1].rx_clock_offset_s == 0.0
    assert any("flag 4" in w for w in obs.warnings) and any("event" in w for w in obs.warnings)
    assert not any("malformed" in w for w in obs.warnings)


# --------------------------------------------------------------------------------------------------
# Robustness
def _malformed(obs, name, line):
    return [w for w in obs.warnings if f"{name}, line {line}" in w and "malformed" in w]


def test_garbage_number_skips_epoch(tmp_path, caplog):
    body = GOOD_BODY.replace("20117926.611", "2011x926.611")
    with caplog.at_level(logging.WARNING):
        obs = read_rinex_obs(write(tmp_path, v3_header() + body, "garbage.obs"))
    assert len(obs.epochs) == 2
    t0 = datetime_to_gps_s(2020, 7, 12, 1, 36, 24)
    np.testing.assert_array_equal(obs.times_gps_s, [t0, t0 + 2])
    n_hdr = len(v3_header().splitlines())
    w = _malformed(obs, "garbage.obs", n_hdr + 4)
    assert w and f"line {n_hdr + 6}" in w[0]
    assert "1 malformed epoch" in caplog.text


def test_truncated_file(tmp_path):
    body = GOOD_BODY.replace("0  2\nG24  21711569.513", "0  3\nG24  21711569.513")
    obs = read_rinex_obs(write(tmp_path, v3_header() + body, "trunc.obs"))
    assert len(obs.epochs) == 2
    n_hdr = len(v3_header().splitlines())
    assert any("file ends" in w for w in _malformed(obs, "trunc.obs", n_hdr + 7))
    # Truncated in the middle of a satellite line: the shorter line still parses (blanks -> NaN).
    text = v3_header() + GOOD_BODY
    obs = read_rinex_obs(write(tmp_path, text[:-30], "cut.obs"))
    assert len(obs.epochs) == 3 and np.isnan(obs.epochs[2].doppler_hz[1, 0])


def test_wrong_satellite_count(tmp_path):
    n_hdr = len(v3_header().splitlines())
    too_many = GOOD_BODY.replace("24.0000000  0  2", "24.0000000  0  3")
    obs = read_rinex_obs(write(tmp_path, v3_header() + too_many, "many.obs"))
    assert len(obs.epochs) == 2 and _malformed(obs, "many.obs", n_hdr + 1)
    too_few = GOOD_BODY.replace("25.0000000  0  2", "25.0000000  0  1")
    obs = read_rinex_obs(write(tmp_path, v3_header() + too_few, "few.obs"))
    assert len(obs.epochs) == 2 and _malformed(obs, "few.obs", n_hdr + 4)
    assert obs.epochs[1].code_m[0, 0] == 21711569.513


def test_garbage_lines_and_bad_epoch_line(tmp_path):
    lines = GOOD_BODY.splitlines()
    lines[3] = "> 2020  7 1x  1 36 25.0000000  0  2"
    text = v3_header() + "\n".join(lines[:3]) + "\n\x00\xff\xfe binary junk \x9c\n" + "\n".join(lines[3:]) + "\n"
    obs = read_rinex_obs(write(tmp_path, text, "junk.obs"))
    assert len(obs.epochs) == 2
    n_hdr = len(v3_header().splitlines())
    assert any(f"junk.obs, line {n_hdr + 4}" in w for w in obs.warnings)
    assert _malformed(obs, "junk.obs", n_hdr + 5)


def test_unknown_version(tmp_path):
    p = write(tmp_path, v3_header(version="3.01") + GOOD_BODY, "old.obs")
    with pytest.raises(InputFileError) as err:
        read_rinex_obs(p)
    msg = str(err.value)
    assert "old.obs" in msg and "line 1" in msg
    assert "unsupported RINEX version 3.01; expected 2.10-2.11 or 3.02-3.05" in msg
    with pytest.raises(InputFileError, match="unsupported RINEX version 4.00"):
        read_rinex_obs(write(tmp_path, v3_header(version="4.00") + GOOD_BODY))


def test_empty_and_binary_and_nav_files(tmp_path):
    for name, content in (("empty.obs", b""), ("blank.obs", b"\n\n  \n")):
        with pytest.raises(InputFileError, match=rf"{name}, line 1: empty file"):
            read_rinex_obs(write(tmp_path, content, name))
    rng = np.random.default_rng(1)
    with pytest.raises(InputFileError, match=r"noise.obs, line 1: not a RINEX file"):
        read_rinex_obs(write(tmp_path, rng.integers(0, 256, 5000, dtype=np.uint8).tobytes(), "noise.obs"))
    nav = h("     3.04           N: GNSS NAV DATA    M: Mixed", "RINEX VERSION / TYPE") + "\n"
    with pytest.raises(InputFileError, match=r"brdc.nav, line 1: not a RINEX observation file"):
        read_rinex_obs(write(tmp_path, nav + h("", "END OF HEADER") + "\n", "brdc.nav"))
    with pytest.raises(InputFileError, match="file not found"):
        read_rinex_obs(tmp_path / "missing.obs")
    with pytest.raises(InputFileError, match=r"empty.gz, line 1: empty file"):
        read_rinex_obs(write(tmp_path, gzip.compress(b""), "empty.gz"))


def test_broken_headers(tmp_path):
    hdr = v3_header().splitlines()
    no_end = "\n".join(hdr[:-1]) + "\n" + GOOD_BODY
    with pytest.raises(InputFileError, match=rf"noend.obs, line {len(hdr)}: END OF HEADER missing"):
        read_rinex_obs(write(tmp_path, no_end, "noend.obs"))
    with pytest.raises(InputFileError, match=rf"onlyhdr.obs, line {len(hdr) - 1}: END OF HEADER not found"):
        read_rinex_obs(write(tmp_path, "\n".join(hdr[:-1]) + "\n", "onlyhdr.obs"))
    no_types = v3_header(types=())
    with pytest.raises(InputFileError, match=r"notypes.obs, line 4: header lists no observation types"):
        read_rinex_obs(write(tmp_path, no_types + GOOD_BODY, "notypes.obs"))
    bad_count = v3_header(types=("G    5 C1C L1C D1C S1C",))
    with pytest.raises(InputFileError, match=r"count.obs, line 3: .*announces 5 types but lists 4"):
        read_rinex_obs(write(tmp_path, bad_count + GOOD_BODY, "count.obs"))
    bad_pos = v3_header(extra=[h(" -2430649.99x6 -4703693.1521  3544979.9129", "APPROX POSITION XYZ")])
    with pytest.raises(InputFileError, match=r"pos.obs, line 4: bad APPROX POSITION XYZ"):
        read_rinex_obs(write(tmp_path, bad_pos + GOOD_BODY, "pos.obs"))


def test_latin1_bytes_and_crlf(tmp_path):
    text = v3_header().replace("MINI", "M\xe9n\xfc") + GOOD_BODY
    obs = read_rinex_obs(write(tmp_path, text.replace("\n", "\r\n")))
    assert obs.header.marker_name == "M\xe9n\xfc" and len(obs.epochs) == 3
    assert obs.epochs[2].code_m[1, 0] == 20118279.944


def test_gzip_detected_by_magic(tmp_path):
    p = tmp_path / "no_suffix.obs"
    p.write_bytes(gzip.compress((v3_header() + GOOD_BODY).encode()))
    obs = read_rinex_obs(p)
    assert len(obs.epochs) == 3 and obs.epochs[0].lli[0, 0] == LLI_HALF_CYCLE


def test_argument_validation(tmp_path):
    p = write(tmp_path, v3_header() + GOOD_BODY)
    with pytest.raises(ValueError, match="band"):
        read_rinex_obs(p, bands=("L3",))
    with pytest.raises(ValueError, match="systems"):
        read_rinex_obs(p, systems=("X",))


def test_scale_factor(tmp_path):
    hdr = v3_header(extra=[h("G   10   1 C1C", "SYS / SCALE FACTOR")])     # A1,1X,I4,2X,I2,12(1X,A3)
    obs = read_rinex_obs(write(tmp_path, hdr + GOOD_BODY))
    assert obs.epochs[0].code_m[0, 0] == pytest.approx(2171098.6981, abs=1e-9)
    assert obs.epochs[0].phase_cyc[0, 0] == 114092012.053
    obs = read_rinex_obs(write(tmp_path, v3_header(extra=[h("G  100", "SYS / SCALE FACTOR")]) + GOOD_BODY))
    assert obs.epochs[0].code_m[0, 0] == pytest.approx(217109.86981, abs=1e-9)
    assert obs.epochs[0].phase_cyc[0, 0] == pytest.approx(1140920.12053, abs=1e-9)


# --------------------------------------------------------------------------------------------------
# Writer
def test_round_trip_matrtklib_three_bands(matrtk_dir, tmp_path):
    obs = read_rinex_obs(matrtk_dir / "rover.obs.gz", bands=("L1", "L2", "L5"))
    out = tmp_path / "rt.obs.gz"
    write_rinex_obs(out, obs)
    assert out.read_bytes()[:2] == b"\x1f\x8b"
    back = read_rinex_obs(out, bands=("L1", "L2", "L5"))
    assert_same_obs(obs, back)
    assert back.signals == obs.signals
    assert back.header.glonass_slots == obs.header.glonass_slots
    assert back.header.version == 3.04 and back.header.interval_s == 1.0
    np.testing.assert_array_equal(back.header.approx_pos_ecef_m, obs.header.approx_pos_ecef_m)
    # Deterministic: identical bytes for identical input.
    out2 = tmp_path / "rt2.obs.gz"
    write_rinex_obs(out2, obs)
    assert out.read_bytes() == out2.read_bytes()


def test_round_trip_rinex211_and_layout(tmp_path):
    obs = read_rinex_obs(write(tmp_path, RINEX211), bands=("L1", "L2"))
    out = tmp_path / "w.obs"
    write_rinex_obs(out, obs, program="unit-test")
    text = out.read_text()
    lines = text.splitlines()
    assert lines[0] == h("     3.04           OBSERVATION DATA    M: Mixed", "RINEX VERSION / TYPE")
    assert lines[1].startswith("unit-test")
    assert h("G    8 C1C L1C D1C S1C C2W L2W D2W S2W", "SYS / # / OBS TYPES") in lines
    assert h("R    8 C1C L1C D1C S1C C2C L2C D2C S2C", "SYS / # / OBS TYPES") in lines
    assert all(len(l) == 80 for l in lines[:lines.index(h("", "END OF HEADER")) + 1])
    i = lines.index("> 2020 07 12 01 36 24.0000000  0 13       0.000123456000")
    assert lines[i + 1] == ("G01  20001000.125   105005000.250       -1489.500          41.000  "
                            "  20001002.125    82004000.500       -1191.750          39.000")
    assert lines[i + 3].startswith("G03  20003000.375   105015000.7501 ")
    assert "> 2020 07 12 01 36 26.0000000  1  1" in lines
    assert h("     1.000", "INTERVAL") in lines
    assert h("  2020     7    12     1    36   24.0000000     GPS", "TIME OF FIRST OBS") in lines
    back = read_rinex_obs(out, bands=("L1", "L2"))
    assert_same_obs(obs, back)


def test_round_trip_ucr_prefix(ucr_dir, tmp_path):
    raw = gzip.open(ucr_dir / "COM3_200712.obs.gz", "rt", encoding="latin-1").read().splitlines()[:3000]
    p = write(tmp_path, "\n".join(raw) + "\n")
    obs = read_rinex_obs(p)
    n_epoch_lines = sum(1 for l in raw if l.startswith(">"))
    assert len(obs.epochs) in (n_epoch_lines, n_epoch_lines - 1) and len(obs.epochs) > 100
    assert len(obs.epochs) == n_epoch_lines or any("file ends" in w for w in obs.warnings)
    out = tmp_path / "w.obs"
    write_rinex_obs(out, obs)
    assert_same_obs(obs, read_rinex_obs(out))


def test_truncated_gzip_reads_what_was_written(tmp_path):
    full = (v3_header() + GOOD_BODY * 1).encode()
    gz = gzip.compress(full)
    cut = gz[:-40]
    import zlib
    expect = zlib.decompressobj(31).decompress(cut)
    assert 0 < len(expect) < len(full)
    p = write(tmp_path, cut, "cut.obs.gz")
    obs = read_rinex_obs(p)
    n_complete = expect.decode().count(">") - 1
    assert len(obs.epochs) >= n_complete
    with pytest.raises(InputFileError, match="corrupt gzip"):
        read_rinex_obs(write(tmp_path, b"\x1f\x8b" + b"\x00" * 50, "bad.gz"))


def test_obs_types_redefined_in_event_block_is_reported(tmp_path):
    body = (">                              4  1\n"
            + h("G    2 C1C L1C", "SYS / # / OBS TYPES") + "\n" + GOOD_BODY)
    obs = read_rinex_obs(write(tmp_path, v3_header() + body, "redef.obs"))
    n_hdr = len(v3_header().splitlines())
    assert any(f"redef.obs, line {n_hdr + 2}: SYS / # / OBS TYPES redefined" in w for w in obs.warnings)
    assert len(obs.epochs) == 3


def test_rtklib_reads_written_file_like_the_original(matrtk_dir, tmp_path):
    """RTKLIB (an independent RINEX reader) gives the same single-point solution on both files."""
    import shutil
    import subprocess
    exe = shutil.which("rnx2rtkp")
    if exe is None:
        pytest.skip("rnx2rtkp (RTKLIB) not installed")
    orig = tmp_path / "rover.obs"
    orig.write_bytes(gzip.decompress((matrtk_dir / "rover.obs.gz").read_bytes()))
    nav = tmp_path / "base.nav"
    nav.write_bytes(gzip.decompress((matrtk_dir / "base.nav.gz").read_bytes()))
    written = tmp_path / "written.obs"
    write_rinex_obs(written, read_rinex_obs(orig, bands=("L1", "L2", "L5")))

    def spp(obs_path):
        out = tmp_path / (obs_path.stem + ".pos")
        subprocess.run([exe, "-p", "0", "-sys", "G,R,E,C,J", "-o", str(out), str(obs_path), str(nav)],
                       check=True, capture_output=True, timeout=60)
        return [l for l in out.read_text().splitlines() if not l.startswith("%")]

    a, b = spp(orig), spp(written)
    assert len(a) > 290
    assert a == b


@pytest.mark.parametrize("base", ["v3", "v2"])
def test_random_corruption_never_crashes(tmp_path, base):
    """Seeded random edits and cuts: the reader returns consistent data or raises InputFileError."""
    text = (v3_header(types=("G    4 C1C L1C D1C S1C", "R    4 C1C L1C D1C S1C")) + GOOD_BODY
            if base == "v3" else RINEX211).encode()
    rng = np.random.default_rng(7)
    alphabet = np.frombuffer(b" 0123456789.-+>GREx\n\xff\x00ED", np.uint8)
    p = tmp_path / "fuzz.obs"
    n_ok = 0
    for _ in range(200):
        b = bytearray(text)
        for _ in range(int(rng.integers(1, 6))):
            op = int(rng.integers(0, 4))
            pos = int(rng.integers(0, max(1, len(b))))
            if op == 0 and b:
                b[pos] = int(rng.choice(alphabet))
            elif op == 1:
                del b[pos:pos + int(rng.integers(1, 30))]
            elif op == 2:
                b[pos:pos] = bytes(rng.choice(alphabet, int(rng.integers(1, 10))))
            else:
                del b[pos:]
        p.write_bytes(bytes(b))
        try:
            obs = read_rinex_obs(p, bands=("L1", "L2"))
        except InputFileError as err:
            assert "fuzz.obs" in str(err)
            continue
        n_ok += 1
        for e in obs.epochs:
            assert e.code_m.shape == e.phase_cyc.shape == e.lli.shape == (len(e.sats), 2)
        assert np.all(np.diff(obs.times_gps_s) > 0)
    assert n_ok > 50


def test_write_hand_made_obsdata_without_signals(tmp_path):
    """An ObsData built in code (as a simulator would) with no ``signals``: default codes are used."""
    from fgo_nav.records import ObsEpoch, ObsHeader
    t0 = datetime_to_gps_s(2021, 3, 4, 5, 6, 7)
    sats = ["G05", "R12", "E11"]
    rng = np.random.default_rng(3)
    epochs = []
    for k, dt in enumerate((0.0, 1.0, 3.0)):       # a gap: INTERVAL is still 1 s
        code = np.round(2.0e7 + rng.uniform(0, 1e6, (3, 2)), 3)
        phase = np.round(1.0e8 + rng.uniform(0, 1e6, (3, 2)), 3)
        phase[1, 1] = np.nan
        lli = np.zeros((3, 2), np.int8)
        lli[0, 0] = LLI_SLIP if k == 1 else 0
        epochs.append(ObsEpoch(t0 + dt, 0, list(sats), code, phase, np.round(rng.normal(0, 1e3, (3, 2)), 3),
                               np.full((3, 2), 45.25), lli))
    epochs[2].code_m[2, 0] = 3.0e10                   # does not fit F14.3 -> written blank
    hdr = ObsHeader(path="sim", version=3.04, glonass_slots={"R12": -1})
    obs = ObsData(hdr, ("L1", "L2"), epochs)
    out = tmp_path / "sim.obs"
    write_rinex_obs(out, obs)
    back = read_rinex_obs(out, bands=("L1", "L2"))
    assert back.signals == {("G", "L1"): "1C", ("G", "L2"): "2W", ("R", "L1"): "1C", ("R", "L2"): "2C",
                            ("E", "L1"): "1C", ("E", "L2"): "7Q"}
    assert back.header.glonass_slots == {"R12": -1} and back.header.interval_s == 1.0
    assert np.isnan(back.epochs[2].code_m[2, 0]) and back.epochs[2].phase_cyc[2, 0] == epochs[2].phase_cyc[2, 0]
    epochs[2].code_m[2, 0] = np.nan
    assert_same_obs(obs, back)


def test_undeclared_system_skips_epoch(tmp_path):
    body = GOOD_BODY.replace("G27  20117926.611", "Q27  20117926.611")
    obs = read_rinex_obs(write(tmp_path, v3_header() + body, "undecl.obs"))
    n_hdr = len(v3_header().splitlines())
    assert len(obs.epochs) == 2
    assert any("not declared" in w and f"line {n_hdr + 6}" in w for w in _malformed(obs, "undecl.obs", n_hdr + 4))


def test_many_malformed_epochs_capped_warnings(tmp_path, caplog):
    bad = "> 2020  7 12  1 36 24.0000000  0  2\nG24  2171098x.981\nG27  20117573.536\n"
    with caplog.at_level(logging.WARNING):
        obs = read_rinex_obs(write(tmp_path, v3_header() + bad * 300 + GOOD_BODY, "many_bad.obs"))
    assert len(obs.epochs) == 3
    assert len(obs.warnings) == 101 and "further warnings not listed" in obs.warnings[-1]
    assert "many_bad.obs: 300 malformed epoch(s) skipped" in caplog.text


def test_rinex211_short_satellite_list(tmp_path):
    text = RINEX211.replace(" 20  7 12  1 36 25.0000000  0  2G01R05", " 20  7 12  1 36 25.0000000  0  2G01")
    obs = read_rinex_obs(write(tmp_path, text, "short.11o"))
    assert [e.flag for e in obs.epochs] == [0, 1]
    assert _malformed(obs, "short.11o", 43)
