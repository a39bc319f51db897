"""IMU reader: the real rtklibexplorer log, RTKLIB time tags, unit/frame/time conversions and errors."""

from __future__ import annotations

import gzip
import struct
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.config import ImuFormat
from fgo_nav.errors import ConfigError, InputFileError
from fgo_nav.gnss.timesys import datetime_to_gps_s, week_tow_to_gps_s
from fgo_nav.io.imu import G0_MPS2, read_imu, read_rtklib_timetag

SIM_HEADER = "t_gps_s,ax_mps2,ay_mps2,az_mps2,gx_radps,gy_radps,gz_radps"


def _raw_lines(path: Path) -> list[str]:
    with gzip.open(path, "rt") as f:
        return f.read().splitlines()


def test_timetag_start_of_drive(drive_dir):
    tag = read_rtklib_timetag(drive_dir / "drive_0708" / "imu_1934.csv.tag")
    assert tag.header.startswith("TIMETAG RTKLIB")
    assert tag.start_gps_s == pytest.approx(datetime_to_gps_s(2025, 7, 8, 19, 34, 21.854), abs=1e-6)
    assert np.all(np.diff(tag.ticks_ms) >= 0) and np.all(np.diff(tag.file_pos) > 0)
    assert 548.0 < tag.end_gps_s - tag.start_gps_s < 549.5  # a 9-minute drive


def test_real_drive_log(drive_dir):
    path = drive_dir / "drive_0708" / "imu_1934.csv.gz"
    imu = read_imu(path, ImuFormat.from_preset("rtklib_raw"))
    raw = [ln for ln in _raw_lines(path) if ln.strip()]
    kept = raw[1:-1]  # first and last lines may be partial
    assert len(imu.t_gps_s) == len(kept) == 54858
    first = [float(x) for x in kept[0].split(",")]
    last = [float(x) for x in kept[-1].split(",")]
    np.testing.assert_allclose(imu.accel_mps2[0], np.array(first[0:3]) * 9.80665, rtol=0, atol=1e-12)
    np.testing.assert_allclose(imu.gyro_radps[0], np.array(first[3:6]) * np.pi / 180.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(imu.accel_mps2[-1], np.array(last[0:3]) * 9.80665, atol=1e-12)
    start = datetime_to_gps_s(2025, 7, 8, 19, 34, 21.854)
    assert imu.t_gps_s[0] == pytest.approx(start, abs=1e-6)
    # the counter is mapped linearly onto the time-tag span (drift of the IMU clock < 0.1 %)
    span_counter_s = (last[6] - first[6]) / 1000.0
    span_s = imu.t_gps_s[-1] - imu.t_gps_s[0]
    assert span_s == pytest.approx(span_counter_s, rel=1e-3)
    dt = np.diff(imu.t_gps_s)
    assert np.all(dt > 0) and np.median(dt) == pytest.approx(0.01, rel=0.01)
    # static-bias sanity check: the car stands still for the first seconds -> |f| ~ g
    at_rest = imu.t_gps_s < imu.t_gps_s[0] + 2.0
    norm = np.linalg.norm(imu.accel_mps2[at_rest], axis=1)
    assert 9.6 < norm.mean() < 10.1
    assert np.linalg.norm(imu.gyro_radps[at_rest], axis=1).mean() < 0.1


def test_walk_log_matches_upstream_converter(drive_dir):
    """rtklibexplorer's own converter wrote imu_1730_sf.csv from imu_1730.csv + .tag: same time stamps."""
    walk = drive_dir / "walk_0827"
    ours = read_imu(walk / "imu_1730.csv.gz", ImuFormat.from_preset("rtklib_raw"))
    theirs = read_imu(walk / "imu_1730_sf.csv.gz", ImuFormat.from_preset("rtklib_sf"))
    assert len(ours.t_gps_s) == len(theirs.t_gps_s)
    np.testing.assert_allclose(ours.t_gps_s, theirs.t_gps_s, rtol=0, atol=1e-6)
    # theirs is low-pass filtered; the means of a quiet stretch agree
    np.testing.assert_allclose(ours.accel_mps2[:200].mean(0), theirs.accel_mps2[:200].mean(0) * 1.0, atol=0.05)


def test_timetag_synthetic(tmp_path):
    p = tmp_path / "x.tag"
    header = b"TIMETAG RTKLIB demo5".ljust(60, b"\0")
    unix_s = 1_600_000_000
    body = struct.pack("<IId", 12345, unix_s, 0.25) + np.array([[0, 0], [1000, 80], [2500, 160]], "<u4").tobytes()
    p.write_bytes(header + body)
    tag = read_rtklib_timetag(p)
    assert tag.start_gps_s == pytest.approx(unix_s - 315_964_800 + 0.25, abs=1e-9)
    assert tag.tick_f_ms == 12345 and list(tag.ticks_ms) == [0, 1000, 2500]
    assert tag.end_gps_s - tag.start_gps_s == pytest.approx(2.5)
    (tmp_path / "bad.tag").write_bytes(b"NOT A TAG" + b"\0" * 100)
    with pytest.raises(InputFileError, match="not an RTKLIB time-tag file"):
        read_rtklib_timetag(tmp_path / "bad.tag")


def _sim_file(tmp_path: Path, rows: list[str], name="imu.csv", header=SIM_HEADER, gz=False) -> Path:
    text = (header + "\n" if header else "") + "\n".join(rows) + "\n"
    p = tmp_path / name
    if gz:
        p.write_bytes(gzip.compress(text.encode()))
    else:
        p.write_text(text)
    return p


def test_simulator_format_default(tmp_path):
    t0 = 1.3e9
    rows = [f"{t0 + 0.01 * i:.3f},{0.1 * i},0.2,-9.8,0.001,{-0.002 * i},0.003" for i in range(5)]
    p = _sim_file(tmp_path, rows, "imu.csv.gz", gz=True)
    imu = read_imu(p)
    np.testing.assert_allclose(imu.t_gps_s, t0 + 0.01 * np.arange(5), atol=1e-6)
    np.testing.assert_allclose(imu.accel_mps2[:, 0], 0.1 * np.arange(5))
    np.testing.assert_allclose(imu.gyro_radps[:, 1], -0.002 * np.arange(5))
    # time offset of the configuration
    imu2 = read_imu(p, time_offset_s=-0.125)
    np.testing.assert_allclose(imu2.t_gps_s, imu.t_gps_s - 0.125)


def test_units_frame_and_column_indices(tmp_path):
    rows = ["100.0 1.0 2.0 3.0 10.0 20.0 30.0", "100.01 1.0 2.0 3.0 10.0 20.0 30.0"]
    p = _sim_file(tmp_path, rows, header=None)
    fmt = ImuFormat(columns={"time": 0, "ax": 1, "ay": 2, "az": 3, "gx": 4, "gy": 5, "gz": 6}, delimiter=" ",
                    header=False, accel_unit="g", gyro_unit="degps", frame="flu")
    imu = read_imu(p, fmt)
    np.testing.assert_allclose(imu.accel_mps2[0], [G0_MPS2, -2 * G0_MPS2, -3 * G0_MPS2])
    np.testing.assert_allclose(imu.gyro_radps[0], np.radians([10.0, -20.0, -30.0]))


def test_time_bases(tmp_path):
    # a week rollover between the 2nd and 3rd sample
    rows = [f"{tw},0,0,-9.8,0,0,0" for tw in (604799.98, 604799.99, 0.0, 0.01)]
    p = _sim_file(tmp_path, rows)
    fmt = ImuFormat(time_base="gps_tow_s")
    ref = week_tow_to_gps_s(2114, 604000.0)
    imu = read_imu(p, fmt, t_ref_gps_s=ref)
    np.testing.assert_allclose(imu.t_gps_s - week_tow_to_gps_s(2115, 0.0), [-0.02, -0.01, 0.0, 0.01], atol=1e-6)
    with pytest.raises(ConfigError, match="gps_tow_s"):
        read_imu(p, fmt)
    rows = [f"{1_600_000_000 + 0.01 * i:.2f},0,0,-9.8,0,0,0" for i in range(3)]
    imu = read_imu(_sim_file(tmp_path, rows, "u.csv"), ImuFormat(time_base="unix_gps_s"))
    assert imu.t_gps_s[0] == pytest.approx(1_600_000_000 - 315_964_800, abs=1e-6)
    rows = [f"{5000 + 10 * i},0,0,-9.8,0,0,0" for i in range(3)]
    imu = read_imu(_sim_file(tmp_path, rows, "m.csv"), ImuFormat(time_base="ms_since_start", start_gps_s=1e9))
    np.testing.assert_allclose(imu.t_gps_s, 1e9 + np.array([0.0, 0.01, 0.02]), atol=1e-6)
    with pytest.raises(ConfigError, match="start time"):
        read_imu(_sim_file(tmp_path, rows, "m2.csv"), ImuFormat(time_base="ms_since_start"))


def test_errors_name_the_line(tmp_path):
    with pytest.raises(InputFileError, match="empty IMU file"):
        read_imu(_sim_file(tmp_path, [], "e.csv", header=None))
    rows = ["1.0,0,0,-9.8,0,0,0", "1.01,0,0,-9.8,0,0,0", "1.02,0,abc,-9.8,0,0,0"]
    with pytest.raises(InputFileError) as e:
        read_imu(_sim_file(tmp_path, rows, "n.csv"))
    assert e.value.line == 4 and "'abc'" in str(e.value) and "line 4" in str(e.value)
    rows = ["1.0,0,0,-9.8,0,0,0", "1.01,0,0,-9.8,0,0,0", "1.01,0,0,-9.8,0,0,0", "1.00,0,0,-9.8,0,0,0"]
    with pytest.raises(InputFileError, match="not strictly increasing") as e:
        read_imu(_sim_file(tmp_path, rows, "t.csv"))
    assert e.value.line == 4
    rows = ["1.0,0,0,-9.8,0,0,0", "1.01,0,0,-9.8,0,0", "1.02,0,0,-9.8,0,0,0"]
    with pytest.raises(InputFileError, match="expected 7 columns") as e:
        read_imu(_sim_file(tmp_path, rows, "c.csv"))
    assert e.value.line == 3
    rows = ["1.0,0,0,-9.8,0,0,0", "1.01,0,0,-9.8,0,0,0"]
    with pytest.raises(InputFileError, match="'gz_radps'.*not in the header") as e:
        read_imu(_sim_file(tmp_path, rows, "h.csv", header=SIM_HEADER.replace("gz_radps", "gz")))
    assert e.value.line == 1
    with pytest.raises(InputFileError, match="cannot read"):
        read_imu(tmp_path / "missing.csv")


def test_load_imu_from_config(drive_dir, tmp_path):
    from fgo_nav.config import load_config
    from fgo_nav.io.imu import load_imu

    d = drive_dir / "drive_0708"
    (tmp_path / "rover.obs").write_text("x")
    p = tmp_path / "c.toml"
    p.write_text(f'[inputs]\nrover_obs = "rover.obs"\nimu = "{d / "imu_1934.csv.gz"}"\n'
                 '[imu_format]\npreset = "rtklib_raw"\n[imu]\ntime_offset_s = -0.125\n')
    imu = load_imu(load_config(p))  # the .tag file is found next to the log
    assert imu.t_gps_s[0] == pytest.approx(datetime_to_gps_s(2025, 7, 8, 19, 34, 21.854) - 0.125, abs=1e-6)
    (tmp_path / "c2.toml").write_text('[inputs]\nrover_obs = "rover.obs"\n')
    assert load_imu(load_config(tmp_path / "c2.toml")) is None
