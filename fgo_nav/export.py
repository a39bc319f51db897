"""Solutions for map viewers: KML 2.2 (Google Earth) and GeoJSON (RFC 7946: QGIS, geojson.io, Leaflet).

Both hold the track as one line plus one point per epoch carrying its time, fix state (RTKLIB Q), number of
satellites and standard deviations; points are coloured by Q (fix green, float orange, DGNSS blue, single red).
Coordinates are WGS84 longitude, latitude [deg] and ellipsoidal height [m]; times are written as UTC ISO 8601
(GPS time minus the leap seconds), and the GPS seconds are kept in the properties.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from .gnss.geodesy import ecef_to_geodetic
from .gnss.timesys import gps_s_to_datetime, leap_seconds
from .records import Solution, Trajectory

QUALITY_NAMES = {0: "none", 1: "fix", 2: "float", 3: "sbas", 4: "dgnss", 5: "single", 6: "dead-reckoning"}
# KML colours are aabbggrr
_KML_COLOURS = {1: "ff00b000", 2: "ff0090ff", 3: "ffb0309d", 4: "ffd07020", 5: "ff2020e0", 6: "ff808080",
                0: "ff000000"}
_HEX_COLOURS = {1: "#00b000", 2: "#ff9000", 3: "#9d30b0", 4: "#2070d0", 5: "#e02020", 6: "#808080", 0: "#000000"}


def _rows(sol) -> np.ndarray:
    return np.flatnonzero(np.isfinite(sol.t_gps_s) & np.all(np.isfinite(sol.pos_ecef_m), axis=1))


def _utc_iso(t_gps_s: float) -> str:
    d = gps_s_to_datetime(float(t_gps_s) - leap_seconds(float(t_gps_s)))
    return d.replace(tzinfo=None).isoformat(timespec="milliseconds") + "Z"


def _geodetic_deg(sol, rows):
    llh = np.atleast_2d(ecef_to_geodetic(sol.pos_ecef_m[rows]))
    return np.degrees(llh[:, 0]), np.degrees(llh[:, 1]), llh[:, 2]


def _quality(sol, rows) -> np.ndarray:
    q = getattr(sol, "quality", None)
    return np.zeros(len(rows), int) if q is None else np.asarray(q)[rows].astype(int)


def _nsats(sol, rows) -> np.ndarray | None:
    ns = getattr(sol, "n_sats", None)
    return None if ns is None else np.asarray(ns)[rows].astype(int)


def write_kml(path, sol: Solution | Trajectory, name: str | None = None, points: bool = True,
              max_points: int | None = None) -> Path:
    """Write a solution as KML: a track line and (optionally) one point per epoch, styled by Q.

    Args:
        path: output file (``.kml``).
        sol: a solution or trajectory (rows with a non-finite position are left out).
        name: document name (default: ``mode (solver)``).
        points: add the per-epoch points.
        max_points: keep at most this many points (evenly spaced) so large campaigns stay light in viewers;
            the line keeps every epoch.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = _rows(sol)
    name = name or " ".join(x for x in (getattr(sol, "mode", ""), f"({getattr(sol, 'solver', '')})"
                                        if getattr(sol, "solver", "") else "") if x) or "solution"
    lat, lon, h = _geodetic_deg(sol, rows) if len(rows) else (np.zeros(0),) * 3
    q = _quality(sol, rows)
    ns = _nsats(sol, rows)
    out = ['<?xml version="1.0" encoding="UTF-8"?>',
           '<kml xmlns="http://www.opengis.net/kml/2.2">', "<Document>", f"<name>{escape(name)}</name>"]
    for qq, col in _KML_COLOURS.items():
        out.append(f'<Style id="q{qq}"><IconStyle><color>{col}</color><scale>0.4</scale><Icon><href>'
                   "http://maps.google.com/mapfiles/kml/shapes/shaded_dot.png</href></Icon></IconStyle>"
                   "<LabelStyle><scale>0</scale></LabelStyle></Style>")
    out.append('<Style id="track"><LineStyle><color>ffffffff</color><width>2</width></LineStyle></Style>')
    coords = " ".join(f"{lo:.9f},{la:.9f},{hh:.4f}" for la, lo, hh in zip(lat, lon, h))
    out.append(f"<Placemark><name>{escape(name)} track</name><styleUrl>#track</styleUrl>"
               f"<LineString><altitudeMode>absolute</altitudeMode><coordinates>{coords}</coordinates>"
               "</LineString></Placemark>")
    if points and len(rows):
        keep = np.arange(len(rows))
        if max_points is not None and len(rows) > max_points:
            keep = np.unique(np.linspace(0, len(rows) - 1, max_points).round().astype(int))
        out.append("<Folder><name>epochs</name>")
        for k in keep:
            i = rows[k]
            t = float(sol.t_gps_s[i])
            qq = int(q[k])
            desc = f"t_gps_s={t:.3f} Q={qq} ({QUALITY_NAMES.get(qq, '?')})"
            if ns is not None:
                desc += f" ns={int(ns[k])}"
            out.append(f"<Placemark><TimeStamp><when>{_utc_iso(t)}</when></TimeStamp>"
                       f"<styleUrl>#q{qq if qq in _KML_COLOURS else 0}</styleUrl>"
                       f"<description>{escape(desc)}</description>"
                       f"<ExtendedData><Data name=\"t_gps_s\"><value>{t:.3f}</value></Data>"
                       f"<Data name=\"quality\"><value>{qq}</value></Data></ExtendedData>"
                       f"<Point><altitudeMode>absolute</altitudeMode><coordinates>{lon[k]:.9f},{lat[k]:.9f},"
                       f"{h[k]:.4f}</coordinates></Point></Placemark>")
        out.append("</Folder>")
    out += ["</Document>", "</kml>"]
    path.write_text("\n".join(out) + "\n", encoding="utf-8")
    return path


def _num(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def solution_geojson(sol: Solution | Trajectory, name: str | None = None, points: bool = True) -> dict:
    """A solution as a GeoJSON FeatureCollection (a LineString track, then one Point per epoch)."""
    rows = _rows(sol)
    lat, lon, h = _geodetic_deg(sol, rows) if len(rows) else (np.zeros(0),) * 3
    q = _quality(sol, rows)
    ns = _nsats(sol, rows)
    std = getattr(sol, "std_enu_m", None)
    name = name or f"{getattr(sol, 'mode', '')}:{getattr(sol, 'solver', '')}".strip(":") or "solution"
    feats = [{"type": "Feature",
              "geometry": {"type": "LineString",
                           "coordinates": [[round(float(lo), 9), round(float(la), 9), round(float(hh), 4)]
                                           for la, lo, hh in zip(lat, lon, h)]},
              "properties": {"name": f"{name} track", "n_epochs": int(len(rows)),
                             "mode": getattr(sol, "mode", ""), "solver": getattr(sol, "solver", "")}}]
    if points:
        for k, i in enumerate(rows):
            t = float(sol.t_gps_s[i])
            props = {"t_gps_s": round(t, 3), "time_utc": _utc_iso(t), "quality": int(q[k]),
                     "fix_state": QUALITY_NAMES.get(int(q[k]), "?"),
                     "marker-color": _HEX_COLOURS.get(int(q[k]), "#000000")}
            if ns is not None:
                props["n_sats"] = int(ns[k])
            if std is not None:
                props["std_enu_m"] = [_num(x) for x in np.asarray(std)[i]]
            feats.append({"type": "Feature",
                          "geometry": {"type": "Point", "coordinates": [round(float(lon[k]), 9),
                                                                        round(float(lat[k]), 9),
                                                                        round(float(h[k]), 4)]},
                          "properties": props})
    return {"type": "FeatureCollection", "name": name, "features": feats}


def write_geojson(path, sol: Solution | Trajectory, name: str | None = None, points: bool = True) -> Path:
    """Write :func:`solution_geojson` as strict JSON; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(solution_geojson(sol, name, points), allow_nan=False) + "\n", encoding="utf-8")
    return path


__all__ = ["write_kml", "write_geojson", "solution_geojson", "QUALITY_NAMES"]
