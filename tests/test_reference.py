"""Reference trajectory reader: the three real reference files as they are, RTKLIB .pos variants, CSVs."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.config import ReferenceFormat
from fgo_nav.errors import ConfigError, InputFileError
from fgo_nav.gnss.geodesy import ecef_to_geodetic, geodetic_to_ecef
from fgo_nav.gnss.timesys import datetime_to_gps_s, week_tow_to_gps_s
from fgo_nav.io.reference import read_reference


def _lines(path: Path) -> list[str]:
    with gzip.open(path, "rt") as f:
        return [ln for ln in f.read().splitlines() if ln.strip()]


def test_ucr_groundtruth_as_is(ucr_dir):
    path = ucr_dir / "groundtruth.csv.gz"
    t_first_obs = datetime_to_gps_s(2020, 7, 12, 1, 36, 24)
    ref = read_reference(path, t_ref_gps_s=t_first_obs)
    raw = _lines(path)
    assert raw[0].startswith("Index,GPS time,X,Y,Z")
    assert len(ref.t_gps_s) == len(raw) - 1 == 3780
    f0 = [float(x) for x in raw[1].split(",")]
    fl = [float(x) for x in raw[-1].split(",")]
    assert ref.t_gps_s[0] == week_tow_to_gps_s(2114, f0[1])  # 2020-07-12 is the first day of week 2114
    assert ref.t_gps_s[-1] == week_tow_to_gps_s(2114, fl[1])
    np.testing.assert_array_equal(ref.pos_ecef_m[0], f0[2:5])
    np.testing.assert_array_equal(ref.pos_ecef_m[-1], fl[2:5])
    # the ECEF and geodetic columns describe the same points (independent check of the columns' roles)
    llh = ecef_to_geodetic(ref.pos_ecef_m[[0, -1]])
    np.testing.assert_allclose(np.degrees(llh[:, :2]), [f0[5:7], fl[5:7]], atol=2e-7)
    np.testing.assert_allclose(llh[:, 2], [f0[7], fl[7]], atol=0.02)
    # the explicit preset gives the same; without the week it cannot be placed in time
    ref2 = read_reference(path, ReferenceFormat(preset="ucr"), t_ref_gps_s=t_first_obs + 3 * 86400.0)
    np.testing.assert_array_equal(ref2.t_gps_s, ref.t_gps_s)
    with pytest.raises(ConfigError, match="time of week without the week"):
        read_reference(path)


def test_urbannav_groundtruth_as_is(hk_dir):
    path = hk_dir / "groundTruth_TST.csv.gz"
    ref = read_reference(path, t_ref_gps_s=datetime_to_gps_s(2020, 6, 3, 3, 2, 27))
    raw = _lines(path)
    assert len(ref.t_gps_s) == len(raw) == 157
    f = [float(x) for x in raw[0].split(",")]
    assert ref.t_gps_s[0] == datetime_to_gps_s(2020, 6, 3) - 3 * 86400.0 + f[0]  # Wednesday: TOW from Sunday
    expected = geodetic_to_ecef(np.radians(f[2]), np.radians(f[3]), f[4])
    np.testing.assert_allclose(ref.pos_ecef_m[0], expected, atol=1e-6)
    assert np.ptp(ref.pos_ecef_m, axis=0).max() < 1e-6  # one constant point
    assert np.all(np.diff(ref.t_gps_s) == 1.0)


def test_rtklibexplorer_pos_as_is(drive_dir):
    path = drive_dir / "drive_0708" / "gnss_1934_sf.pos.gz"
    ref = read_reference(path)
    data = [ln for ln in _lines(path) if not ln.startswith("%")]
    assert len(ref.t_gps_s) == len(data) == 2197
    assert int(np.sum(ref.quality == 1)) == 2189
    assert ref.t_gps_s[0] == pytest.approx(datetime_to_gps_s(2025, 7, 8, 19, 34, 18.499), abs=1e-6)
    tok = data[0].split()
    llh = ecef_to_geodetic(ref.pos_ecef_m[0])
    np.testing.assert_allclose(np.degrees(llh[:2]), [float(tok[2]), float(tok[3])], atol=1e-10)
    assert llh[2] == pytest.approx(float(tok[4]), abs=1e-6)
    # velocity columns vn, ve, vu -> ENU; standard deviations sdn, sde, sdu -> ENU
    np.testing.assert_allclose(ref.vel_enu_mps[0], [float(tok[16]), float(tok[15]), float(tok[17])])
    np.testing.assert_allclose(ref.std_enu_m[0], [float(tok[8]), float(tok[7]), float(tok[9])])


def test_pos_week_tow_utc_and_ecef(tmp_path):
    lat, lon, h = 33.990272438, -117.336874177, 276.6488
    body = (f"{lat:14.9f} {lon:14.9f} {h:10.4f}   5  17   3.8347   3.2555   7.6900   0.5685   2.3415  -2.3484"
            "   0.00    0.0")
    hdr = ("%  GPST          latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   sdu(m)  sdne(m)"
           "  sdeu(m)  sdun(m) age(s)  ratio\n")
    (tmp_path / "w.pos").write_text(hdr + f"2114   6000.000 {body}\n2114   6001.000 {body}\n")
    w = read_reference(tmp_path / "w.pos")
    np.testing.assert_allclose(w.t_gps_s, week_tow_to_gps_s(2114, 6000.0) + np.array([0.0, 1.0]))
    np.testing.assert_allclose(np.degrees(ecef_to_geodetic(w.pos_ecef_m[0])[:2]), [lat, lon], atol=1e-11)
    np.testing.assert_allclose(w.std_enu_m[0], [3.2555, 3.8347, 7.69])
    assert list(w.quality) == [5, 5]
    (tmp_path / "u.pos").write_text(hdr.replace("GPST", "UTC ") + f"2020/07/12 01:39:42.000 {body}\n")
    u = read_reference(tmp_path / "u.pos")
    assert u.t_gps_s[0] == week_tow_to_gps_s(2114, 6000.0)  # GPST = UTC + 18 s
    x = ("%  GPST                      x-ecef(m)      y-ecef(m)      z-ecef(m)   Q  ns   sdx(m)   sdy(m)   sdz(m)"
         "  sdxy(m)  sdyz(m)  sdzx(m) age(s)  ratio\n")
    (tmp_path / "x.pos").write_text(x + "2020/07/12 01:40:00.000  -2431159.6307  -4702856.8401   3545706.6392   5  17"
                                        "   2.0000   2.0000   2.0000   0.0000   0.0000   0.0000   0.00    0.0\n")
    e = read_reference(tmp_path / "x.pos")
    np.testing.assert_allclose(e.pos_ecef_m[0], [-2431159.6307, -4702856.8401, 3545706.6392])
    np.testing.assert_allclose(e.std_enu_m[0], [2.0, 2.0, 2.0], atol=1e-9)  # isotropic stays isotropic
    (tmp_path / "bad.pos").write_text(hdr + f"2020/07/12 01:40:00.000 {body}\n2020/07/12 01:40:0x.000 {body}\n")
    with pytest.raises(InputFileError) as err:
        read_reference(tmp_path / "bad.pos")
    assert err.value.line == 3


def test_csv_standard_names(tmp_path):
    p0 = geodetic_to_ecef(np.radians(35.0), np.radians(137.0), 100.0)
    t = week_tow_to_gps_s(2300, 1000.0)
    rows = [f"2300,{1000.0 + i},{p0[0] + i},{p0[1]},{p0[2]},1.0,2.0,0.5,0.0,0.0,90.0" for i in range(3)]
    (tmp_path / "a.csv").write_text("gps_week,tow_s,x_ecef_m,y_ecef_m,z_ecef_m,vel_e_mps,vel_n_mps,vel_u_mps,"
                                    "roll_deg,pitch_deg,yaw_deg\n" + "\n".join(rows) + "\n")
    a = read_reference(tmp_path / "a.csv")
    np.testing.assert_allclose(a.t_gps_s, t + np.arange(3))
    np.testing.assert_allclose(a.pos_ecef_m[2], p0 + [2.0, 0.0, 0.0])
    np.testing.assert_allclose(a.vel_enu_mps[0], [1.0, 2.0, 0.5])
    np.testing.assert_allclose(a.rpy_rad[0], [0.0, 0.0, np.pi / 2])
    # tow alone (week from the observations), geodetic columns
    (tmp_path / "b.csv").write_text("tow_s,lat_deg,lon_deg,height_m\n1000.0,35.0,137.0,100.0\n"
                                    "1001.0,35.0,137.0,100.0\n")
    b = read_reference(tmp_path / "b.csv", t_ref_gps_s=t + 5000.0)
    assert b.t_gps_s[0] == t
    np.testing.assert_allclose(b.pos_ecef_m[0], p0, atol=1e-6)
    # custom names through [reference_format] columns
    (tmp_path / "c.txt").write_text("time;E;N\n" + "\n".join(f"{t + i};{p0[0]};{p0[1]}" for i in range(2)) + "\n")
    fmt = ReferenceFormat(preset="csv", delimiter=";", columns={"time": "time", "x": "E", "y": "N", "z": 0})
    with pytest.raises(InputFileError, match="not near the Earth"):
        read_reference(tmp_path / "c.txt", fmt)  # z taken from the time column: caught, not silently used
    fmt = ReferenceFormat(preset="csv", delimiter=";", columns={"time": "time", "x": "E", "y": "N", "z": "N"})
    c = read_reference(tmp_path / "c.txt", fmt)
    assert c.pos_ecef_m[0, 2] == p0[1]


def test_csv_errors(tmp_path):
    (tmp_path / "a.csv").write_text("foo,bar\n1,2\n")
    with pytest.raises(InputFileError, match="no time column"):
        read_reference(tmp_path / "a.csv")
    (tmp_path / "b.csv").write_text("t_gps_s,lat_deg,lon_deg,height_m\n1e9,35,137,100\n1e9,35,1x7,100\n")
    with pytest.raises(InputFileError) as e:
        read_reference(tmp_path / "b.csv")
    assert e.value.line == 3 and "'1x7'" in str(e.value)
    (tmp_path / "c.csv").write_text("t_gps_s,lat_deg,lon_deg,height_m\n1e9,35,137,100\n1e9,35,137\n")
    with pytest.raises(InputFileError, match="expected 4 columns"):
        read_reference(tmp_path / "c.csv")
    (tmp_path / "d.csv").write_text("")
    with pytest.raises(InputFileError, match="empty"):
        read_reference(tmp_path / "d.csv")


def test_unsorted_and_duplicate_epochs(tmp_path):
    (tmp_path / "a.csv").write_text("t_gps_s,lat_deg,lon_deg,height_m\n"
                                    "1000000002,35,137,102\n1000000001,35,137,101\n1000000001,35,137,109\n")
    a = read_reference(tmp_path / "a.csv")
    np.testing.assert_array_equal(a.t_gps_s, [1000000001.0, 1000000002.0])
    assert ecef_to_geodetic(a.pos_ecef_m[0])[2] == pytest.approx(101.0)


def test_load_reference_from_config(ucr_dir, tmp_path):
    from fgo_nav.config import load_config
    from fgo_nav.io.reference import load_reference

    (tmp_path / "rover.obs").write_text("x")
    p = tmp_path / "c.toml"
    p.write_text(f'[inputs]\nrover_obs = "rover.obs"\nreference = "{ucr_dir / "groundtruth.csv.gz"}"\n'
                 '[reference_format]\npreset = "ucr"\n')
    ref = load_reference(load_config(p), t_ref_gps_s=datetime_to_gps_s(2020, 7, 12, 1, 36, 24))
    assert len(ref.t_gps_s) == 3780


def test_csv_with_byte_order_mark(tmp_path):
    text = "\ufefft_gps_s,lat_deg,lon_deg,height_m\n1000000001,35,137,101\n"
    (tmp_path / "bom.csv").write_bytes(text.encode("utf-8"))
    a = read_reference(tmp_path / "bom.csv")
    assert a.t_gps_s[0] == 1000000001.0
