"""ECEF / geodetic / local ENU conversions (WGS-84), vectorised over leading dimensions."""

from __future__ import annotations

import numpy as np

from .constants import OMEGA_E_RADPS, C_MPS, WGS84_A_M, WGS84_E2


def geodetic_to_ecef(lat_rad, lon_rad, h_m) -> np.ndarray:
    """Geodetic latitude/longitude [rad] and ellipsoidal height [m] to ECEF [m], shape (..., 3)."""
    lat = np.asarray(lat_rad, float)
    lon = np.asarray(lon_rad, float)
    h = np.asarray(h_m, float)
    sl, cl = np.sin(lat), np.cos(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return np.stack([(n + h) * cl * np.cos(lon), (n + h) * cl * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * sl], -1)


def ecef_to_geodetic(pos_ecef_m) -> np.ndarray:
    """ECEF [m] (..., 3) to (lat [rad], lon [rad], h [m]) (..., 3); iterative, sub-mm."""
    p = np.asarray(pos_ecef_m, float)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r_xy = np.hypot(x, y)
    lon = np.arctan2(y, x)
    lat = np.arctan2(z, r_xy * (1.0 - WGS84_E2))
    h = np.zeros_like(lat)
    for _ in range(6):
        sl = np.sin(lat)
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sl * sl)
        h = np.where(np.abs(np.cos(lat)) > 1e-9, r_xy / np.maximum(np.cos(lat), 1e-12) - n, np.abs(z) - n * (1 - WGS84_E2))
        lat = np.arctan2(z, r_xy * (1.0 - WGS84_E2 * n / (n + h)))
    return np.stack([lat, lon, h], -1)


def ecef_to_enu_rotation(lat_rad: float, lon_rad: float) -> np.ndarray:
    """Rotation matrix R (3x3) with enu = R @ (ecef - origin): rows are the E, N, U unit vectors."""
    sl, cl = np.sin(lat_rad), np.cos(lat_rad)
    so, co = np.sin(lon_rad), np.cos(lon_rad)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def ecef_to_enu(pos_ecef_m, origin_ecef_m) -> np.ndarray:
    """ECEF positions (..., 3) to ENU [m] about an ECEF origin."""
    o = np.asarray(origin_ecef_m, float)
    lat, lon, _ = ecef_to_geodetic(o)
    r = ecef_to_enu_rotation(lat, lon)
    return (np.asarray(pos_ecef_m, float) - o) @ r.T


def enu_to_ecef(enu_m, origin_ecef_m) -> np.ndarray:
    o = np.asarray(origin_ecef_m, float)
    lat, lon, _ = ecef_to_geodetic(o)
    r = ecef_to_enu_rotation(lat, lon)
    return np.asarray(enu_m, float) @ r + o


def elevation_azimuth(sat_pos_ecef_m, rx_pos_ecef_m) -> tuple[np.ndarray, np.ndarray]:
    """Elevation and azimuth [rad] of satellites (n, 3) seen from a receiver position (3,)."""
    rx = np.asarray(rx_pos_ecef_m, float)
    lat, lon, _ = ecef_to_geodetic(rx)
    r = ecef_to_enu_rotation(lat, lon)
    los = np.asarray(sat_pos_ecef_m, float) - rx
    enu = los @ r.T
    horiz = np.hypot(enu[..., 0], enu[..., 1])
    el = np.arctan2(enu[..., 2], horiz)
    az = np.mod(np.arctan2(enu[..., 0], enu[..., 1]), 2 * np.pi)
    return el, az


def sagnac_rotate(sat_pos_ecef_m, travel_time_s) -> np.ndarray:
    """Rotate satellite ECEF positions at transmit time into the ECEF frame at reception time."""
    p = np.asarray(sat_pos_ecef_m, float)
    th = OMEGA_E_RADPS * np.asarray(travel_time_s, float)
    c, s = np.cos(th), np.sin(th)
    out = np.empty_like(p)
    out[..., 0] = c * p[..., 0] + s * p[..., 1]
    out[..., 1] = -s * p[..., 0] + c * p[..., 1]
    out[..., 2] = p[..., 2]
    return out


def geometric_range(sat_pos_ecef_m, rx_pos_ecef_m) -> np.ndarray:
    """Range [m] between satellite positions already in the reception ECEF frame and a receiver."""
    return np.linalg.norm(np.asarray(sat_pos_ecef_m, float) - np.asarray(rx_pos_ecef_m, float), axis=-1)


def sagnac_range_correction(sat_pos_ecef_m, rx_pos_ecef_m) -> np.ndarray:
    """The Earth-rotation (Sagnac) term OMEGA_E (xs*yr - ys*xr)/c [m] (RTKLIB's ``geodist`` form)."""
    s = np.asarray(sat_pos_ecef_m, float)
    r = np.asarray(rx_pos_ecef_m, float)
    return OMEGA_E_RADPS * (s[..., 0] * r[..., 1] - s[..., 1] * r[..., 0]) / C_MPS
