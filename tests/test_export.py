"""KML and GeoJSON export: parse the files back (xml.etree, json) and check coordinates, times and states."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from fgo_nav.export import solution_geojson, write_geojson, write_kml
from fgo_nav.gnss.geodesy import geodetic_to_ecef
from fgo_nav.gnss.timesys import datetime_to_gps_s
from fgo_nav.records import Solution

KML_NS = {"k": "http://www.opengis.net/kml/2.2"}


def _solution():
    """Five epochs on a known geodetic line (one with a NaN position), Q 1, 2, 4, 5, 1."""
    n = 5
    sol = Solution.empty(n, "float-rtk", "batch")
    t0 = datetime_to_gps_s(2024, 6, 24, 8, 10, 0.0)
    sol.t_gps_s[:] = t0 + np.arange(n)
    lat = np.radians(35.0 + 1e-5 * np.arange(n))
    lon = np.radians(136.9 - 2e-5 * np.arange(n))
    h = 50.0 + 0.1 * np.arange(n)
    sol.pos_ecef_m[:] = geodetic_to_ecef(lat, lon, h)
    sol.pos_ecef_m[2] = np.nan
    sol.quality[:] = [1, 2, 4, 5, 1]
    sol.n_sats[:] = [12, 11, 10, 9, 12]
    sol.std_enu_m[:] = 0.02
    return sol, np.degrees(lat), np.degrees(lon), h


def test_kml_parses_with_coordinates_and_times(tmp_path):
    sol, lat, lon, h = _solution()
    p = write_kml(tmp_path / "s.kml", sol, name="run <A&B>")
    root = ET.parse(p).getroot()
    doc = root.find("k:Document", KML_NS)
    assert doc.find("k:name", KML_NS).text == "run <A&B>"
    line = doc.find("k:Placemark/k:LineString/k:coordinates", KML_NS).text.split()
    keep = [0, 1, 3, 4]
    assert len(line) == 4
    for s, i in zip(line, keep):
        lo, la, hh = (float(v) for v in s.split(","))
        assert lo == pytest.approx(lon[i], abs=1e-9) and la == pytest.approx(lat[i], abs=1e-9)
        assert hh == pytest.approx(h[i], abs=1e-4)
    pts = doc.findall("k:Folder/k:Placemark", KML_NS)
    assert len(pts) == 4
    # GPS 2024-06-24 08:10:00 is UTC 08:09:42 (18 leap seconds)
    assert pts[0].find("k:TimeStamp/k:when", KML_NS).text == "2024-06-24T08:09:42.000Z"
    assert [p_.find("k:styleUrl", KML_NS).text for p_ in pts] == ["#q1", "#q2", "#q5", "#q1"]
    styles = {s.get("id") for s in doc.findall("k:Style", KML_NS)}
    assert {"q1", "q2", "q4", "q5", "track"} <= styles
    data = {d.get("name"): d.find("k:value", KML_NS).text for d in pts[2].findall("k:ExtendedData/k:Data", KML_NS)}
    assert float(data["t_gps_s"]) == pytest.approx(sol.t_gps_s[3]) and data["quality"] == "5"


def test_kml_max_points_thins_points_not_line(tmp_path):
    sol, *_ = _solution()
    root = ET.parse(write_kml(tmp_path / "s.kml", sol, max_points=2)).getroot()
    assert len(root.findall(".//k:Folder/k:Placemark", KML_NS)) == 2
    assert len(root.find(".//k:LineString/k:coordinates", KML_NS).text.split()) == 4


def test_geojson_parses(tmp_path):
    sol, lat, lon, h = _solution()
    p = write_geojson(tmp_path / "s.geojson", sol)
    doc = json.loads(p.read_text())
    assert doc["type"] == "FeatureCollection"
    feats = doc["features"]
    assert feats[0]["geometry"]["type"] == "LineString" and len(feats[0]["geometry"]["coordinates"]) == 4
    pts = [f for f in feats if f["geometry"]["type"] == "Point"]
    assert len(pts) == 4
    keep = [0, 1, 3, 4]
    for f, i in zip(pts, keep):
        lo, la, hh = f["geometry"]["coordinates"]
        assert lo == pytest.approx(lon[i], abs=1e-9) and la == pytest.approx(lat[i], abs=1e-9)
        assert hh == pytest.approx(h[i], abs=1e-4)
        assert f["properties"]["t_gps_s"] == pytest.approx(sol.t_gps_s[i], abs=1e-3)
        assert f["properties"]["quality"] == int(sol.quality[i])
        assert f["properties"]["n_sats"] == int(sol.n_sats[i])
    assert [f["properties"]["fix_state"] for f in pts] == ["fix", "float", "single", "fix"]
    assert pts[0]["properties"]["time_utc"] == "2024-06-24T08:09:42.000Z"


def test_geojson_nan_std_is_null_and_strict_json(tmp_path):
    sol, *_ = _solution()
    sol.std_enu_m[0] = np.nan
    doc = solution_geojson(sol)
    assert doc["features"][1]["properties"]["std_enu_m"] == [None, None, None]
    text = write_geojson(tmp_path / "s.geojson", sol).read_text()
    assert "NaN" not in text
    json.loads(text)


def test_empty_solution_exports(tmp_path):
    sol = Solution.empty(3)
    root = ET.parse(write_kml(tmp_path / "e.kml", sol)).getroot()
    assert root.find(".//k:LineString/k:coordinates", KML_NS).text is None
    doc = json.loads(write_geojson(tmp_path / "e.geojson", sol).read_text())
    assert len(doc["features"]) == 1 and doc["features"][0]["geometry"]["coordinates"] == []
