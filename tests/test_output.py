"""Solution writers: .pos round trip, RTKLIB layout (against rnx2rtkp's own output), CSV, incremental writer."""

from __future__ import annotations

import gzip
import shutil
import subprocess

import numpy as np
import pytest

from fgo_nav.gnss.geodesy import ecef_to_geodetic, enu_to_ecef, geodetic_to_ecef
from fgo_nav.gnss.timesys import datetime_to_gps_s
from fgo_nav.io.reference import read_reference
from fgo_nav.output import CSV_COLUMNS, SolutionWriter, format_gpst, write_csv, write_kml, write_pos
from fgo_nav.records import Solution


def _solution(n: int = 50, seed: int = 3) -> Solution:
    rng = np.random.default_rng(seed)
    origin = geodetic_to_ecef(np.radians(33.98), np.radians(-117.33), 290.0)
    sol = Solution.empty(n, "float-rtk-ins", "isam2")
    sol.t_gps_s[:] = datetime_to_gps_s(2020, 7, 12, 1, 36, 24) + 0.1 * np.arange(n) + 1e-4
    sol.pos_ecef_m[:] = enu_to_ecef(np.cumsum(rng.normal(0, 3.0, (n, 3)), axis=0), origin)
    sol.vel_enu_mps[:] = rng.normal(0, 5, (n, 3))
    sol.rpy_rad[:] = rng.uniform(-3, 3, (n, 3))
    sol.clock_m[:] = rng.normal(0, 100, n)
    sol.std_enu_m[:] = rng.uniform(0.01, 2.0, (n, 3))
    sol.n_sats[:] = rng.integers(4, 30, n)
    sol.quality[:] = rng.choice([1, 2, 4, 5], n)
    return sol


def test_format_gpst_rounds_with_carry():
    t = datetime_to_gps_s(2020, 12, 31, 23, 59, 59.9996)
    assert format_gpst(t) == "2021/01/01 00:00:00.000"
    assert format_gpst(datetime_to_gps_s(2020, 7, 12, 1, 36, 24.25)) == "2020/07/12 01:36:24.250"


def test_write_pos_read_back(tmp_path):
    sol = _solution()
    sol.pos_ecef_m[7] = np.nan  # an epoch without a position is left out of the .pos
    p = write_pos(tmp_path / "solution.pos", sol)
    back = read_reference(p)
    ok = np.all(np.isfinite(sol.pos_ecef_m), axis=1)
    assert len(back.t_gps_s) == ok.sum() == len(sol.t_gps_s) - 1
    np.testing.assert_allclose(back.t_gps_s, np.round(sol.t_gps_s[ok], 3), atol=1e-6)
    want = ecef_to_geodetic(sol.pos_ecef_m[ok])
    got = ecef_to_geodetic(back.pos_ecef_m)
    assert np.degrees(np.abs(got[:, :2] - want[:, :2])).max() <= 0.5e-9 + 1e-12
    assert np.abs(got[:, 2] - want[:, 2]).max() <= 0.5e-4 + 1e-9
    np.testing.assert_array_equal(back.quality, sol.quality[ok])
    np.testing.assert_allclose(back.std_enu_m, sol.std_enu_m[ok], atol=0.5e-4 + 1e-12)
    header = [ln for ln in p.read_text().splitlines() if ln.startswith("%")]
    assert header[-1].split() == ["%", "GPST", "latitude(deg)", "longitude(deg)", "height(m)", "Q", "ns", "sdn(m)",
                                  "sde(m)", "sdu(m)", "sdne(m)", "sdeu(m)", "sdun(m)", "age(s)", "ratio"]


def test_write_csv_read_back(tmp_path):
    sol = _solution(20)
    sol.vel_enu_mps[3] = np.nan
    p = write_csv(tmp_path / "solution.csv", sol)
    lines = p.read_text().splitlines()
    assert lines[0].split(",") == list(CSV_COLUMNS)
    assert len(lines) == 21
    back = read_reference(p)  # our own CSV uses the standard names the reference reader knows
    np.testing.assert_allclose(back.t_gps_s, np.round(sol.t_gps_s, 3), atol=1e-6)
    np.testing.assert_allclose(back.pos_ecef_m, sol.pos_ecef_m, atol=0.5e-4 + 1e-9)
    np.testing.assert_allclose(back.vel_enu_mps, sol.vel_enu_mps, atol=0.5e-4 + 1e-12)
    assert np.all(np.isnan(back.vel_enu_mps[3]))
    np.testing.assert_allclose(back.rpy_rad, sol.rpy_rad, atol=np.radians(0.5e-4) + 1e-12)
    np.testing.assert_array_equal(back.quality, sol.quality)
    row = dict(zip(CSV_COLUMNS, lines[1].split(",")))
    llh = ecef_to_geodetic(sol.pos_ecef_m[0])
    assert float(row["lat_deg"]) == pytest.approx(np.degrees(llh[0]), abs=1e-9)
    assert int(row["n_sats"]) == sol.n_sats[0]
    assert float(row["clock_m"]) == pytest.approx(sol.clock_m[0], abs=1e-4)


def test_solution_writer_incremental(tmp_path):
    sol = _solution(5)
    w = SolutionWriter(tmp_path / "out", mode="float-rtk", solver="isam2")
    for i in range(3):
        w.write_epoch(sol.t_gps_s[i], sol.pos_ecef_m[i], sol.vel_enu_mps[i], sol.rpy_rad[i], sol.clock_m[i],
                      sol.std_enu_m[i], int(sol.n_sats[i]), int(sol.quality[i]))
    w.write_epoch(sol.t_gps_s[3], np.full(3, np.nan), quality=0)
    # not closed yet ("interrupted"): both files are already complete up to the last epoch
    part_pos = read_reference(tmp_path / "out" / "solution.pos")
    part_csv = (tmp_path / "out" / "solution.csv").read_text().splitlines()
    assert len(part_pos.t_gps_s) == 3 and len(part_csv) == 1 + 4
    np.testing.assert_allclose(part_pos.pos_ecef_m, sol.pos_ecef_m[:3], atol=2e-4)
    w.close()
    with SolutionWriter(tmp_path / "out2", write_csv=False) as w2:
        w2.write_solution(sol)
    assert not (tmp_path / "out2" / "solution.csv").exists()
    full = read_reference(tmp_path / "out2" / "solution.pos")
    assert len(full.t_gps_s) == 5


def _columns_of(line: str) -> list[int]:
    """End positions of the whitespace-separated fields (the fixed-width layout)."""
    ends, inside = [], False
    for i, ch in enumerate(line + " "):
        if ch != " " and not inside:
            inside = True
        elif ch == " " and inside:
            inside = False
            ends.append(i)
    return ends


@pytest.mark.skipif(shutil.which("rnx2rtkp") is None, reason="RTKLIB rnx2rtkp not installed")
def test_layout_matches_rnx2rtkp(ucr_dir, tmp_path):
    (tmp_path / "rover.obs").write_bytes(gzip.decompress((ucr_dir / "COM3_200712.obs.gz").read_bytes()))
    (tmp_path / "nav.nav").write_bytes(gzip.decompress((ucr_dir / "COM3_200712.nav.gz").read_bytes()))
    out = tmp_path / "rtklib.pos"
    subprocess.run(["rnx2rtkp", "-p", "0", "-t", "-sys", "G,E", "-ts", "2020/07/12", "01:40:00", "-te",
                    "2020/07/12", "01:40:09", "-o", str(out), str(tmp_path / "rover.obs"), str(tmp_path / "nav.nav")],
                   check=True, capture_output=True, timeout=60)
    theirs = read_reference(out)
    assert len(theirs.t_gps_s) == 10
    # rewrite RTKLIB's own solution with our writer; read both back
    sol = Solution.empty(len(theirs.t_gps_s))
    sol.t_gps_s[:] = theirs.t_gps_s
    sol.pos_ecef_m[:] = theirs.pos_ecef_m
    sol.std_enu_m[:] = theirs.std_enu_m
    sol.quality[:] = theirs.quality
    rtk_lines = [ln for ln in out.read_text().splitlines() if not ln.startswith("%")]
    sol.n_sats[:] = [int(ln.split()[6]) for ln in rtk_lines]
    ours_path = write_pos(tmp_path / "ours.pos", sol)
    ours = read_reference(ours_path)
    np.testing.assert_array_equal(ours.t_gps_s, theirs.t_gps_s)
    np.testing.assert_allclose(ours.pos_ecef_m, theirs.pos_ecef_m, atol=1e-4)
    np.testing.assert_array_equal(ours.quality, theirs.quality)
    our_lines = [ln for ln in ours_path.read_text().splitlines() if not ln.startswith("%")]
    for a, b in zip(our_lines, rtk_lines):
        assert _columns_of(a) == _columns_of(b)  # same fixed-width layout, field by field
        assert a.split()[:9] == b.split()[:9]     # same time, lat, lon, height, Q, ns, sdn, sde, sdu text
    their_hdr = [ln for ln in out.read_text().splitlines() if ln.startswith("%  GPST")][0]
    our_hdr = [ln for ln in ours_path.read_text().splitlines() if ln.startswith("%  GPST")][0]
    assert our_hdr == their_hdr


def test_write_kml(tmp_path):
    import xml.etree.ElementTree as ET

    sol = _solution(6)
    sol.pos_ecef_m[2] = np.nan
    p = write_kml(tmp_path / "solution.kml", sol)
    root = ET.parse(p).getroot()  # well-formed XML
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    points = root.findall(".//k:Point/k:coordinates", ns)
    assert len(points) == 5
    lon, lat, _ = (float(x) for x in points[0].text.split(","))
    llh = ecef_to_geodetic(sol.pos_ecef_m[0])
    assert lat == pytest.approx(np.degrees(llh[0]), abs=1e-9) and lon == pytest.approx(np.degrees(llh[1]), abs=1e-9)
