"""Broadcast-grade atmospheric delay models, in RTKLIB's forms (vectorised over satellites).

* :func:`saastamoinen_m`: RTKLIB ``tropmodel()``: Saastamoinen with a standard atmosphere
  (1013.25 hPa, 15 degC at sea level, relative humidity 0.7), zenith delay / cos(zenith angle).
* :func:`klobuchar_l1_m`: RTKLIB ``ionmodel()``: GPS broadcast (Klobuchar) L1 delay; default
  coefficients (RTKLIB's 2004-01-01 set) when none are broadcast.
* :func:`iono_scale`: first-order ionosphere scaling from L1 to another carrier.
"""

from __future__ import annotations

import math

import numpy as np

from fgo_nav.gnss.constants import C_MPS, FREQ_L1

# RTKLIB's ion_default (2004/1/1), used when the navigation data carries no Klobuchar coefficients.
KLOBUCHAR_DEFAULT_ALPHA = np.array([0.1118e-07, -0.7451e-08, -0.5961e-07, 0.1192e-06])
KLOBUCHAR_DEFAULT_BETA = np.array([0.1167e06, -0.2294e06, -0.1311e06, 0.1049e07])

# np.clip(x, lo, hi) of a float array is this ufunc call, after argument checks that cost more than the clip
# itself (the models run a few times per epoch in the pairing's sequential refinement loop).
_CLIP = getattr(getattr(np, "_core", None), "umath", None)
_CLIP = getattr(_CLIP, "clip", None) or np.clip

# (lat, h, humidity) -> the elevation-independent part of saastamoinen_m (a fixed site asks every epoch)
_SAAS_SITE: dict = {}


def _saastamoinen_site(lat, h, humidity: float):
    """Height validity, hydrostatic and wet numerators of :func:`saastamoinen_m` for a scalar site, as its
    expressions compute them (0-d operands, the same operations in the same order)."""
    key = (float(lat), float(h), float(humidity))
    hit = _SAAS_SITE.get(key)
    if hit is not None:
        return hit
    valid_h = (h >= -100.0) & (h <= 1.0e4)
    hgt = np.clip(h, 0.0, 1.0e4)
    pres_hpa = 1013.25 * (1.0 - 2.2557e-5 * hgt) ** 5.2568
    temp_k = 15.0 - 6.5e-3 * hgt + 273.16
    e_hpa = 6.108 * humidity * np.exp((17.15 * temp_k - 4684.0) / (temp_k - 38.45))
    hydro_num = 0.0022768 * pres_hpa / (1.0 - 0.00266 * np.cos(2.0 * lat) - 0.00028 * hgt / 1e3)
    wet_num = 0.002277 * (1255.0 / temp_k + 0.05) * e_hpa
    hit = (valid_h, hydro_num, wet_num)
    if all(math.isfinite(v) for v in key):
        if len(_SAAS_SITE) > 4096:
            _SAAS_SITE.clear()
        _SAAS_SITE[key] = hit
    return hit


def saastamoinen_m(lat_rad, h_m, el_rad, humidity: float = 0.7) -> np.ndarray:
    """Slant tropospheric delay [m] by the Saastamoinen model with a standard atmosphere.

    Args:
        lat_rad: receiver geodetic latitude [rad].
        h_m: receiver height [m] (RTKLIB uses the ellipsoidal height; negative heights count as 0).
        el_rad: satellite elevation(s) [rad].
        humidity: relative humidity [0..1].

    Returns:
        Delay [m], shaped like the broadcast of the inputs; 0 for elevations <= 0 or heights outside
        [-100 m, 10 km] (RTKLIB's validity range).
    """
    lat = np.asarray(lat_rad, float)
    h = np.asarray(h_m, float)
    el = np.asarray(el_rad, float)
    if lat.ndim == 0 and h.ndim == 0:
        valid_h, hydro_num, wet_num = _saastamoinen_site(lat, h, humidity)
        valid = valid_h & (el > 0.0)
        cos_z = np.cos(np.pi / 2.0 - np.where(valid, el, np.pi / 2.0))
        return np.where(valid, hydro_num / cos_z + wet_num / cos_z, 0.0)
    valid = (h >= -100.0) & (h <= 1.0e4) & (el > 0.0)
    hgt = np.clip(h, 0.0, 1.0e4)
    pres_hpa = 1013.25 * (1.0 - 2.2557e-5 * hgt) ** 5.2568
    temp_k = 15.0 - 6.5e-3 * hgt + 273.16
    e_hpa = 6.108 * humidity * np.exp((17.15 * temp_k - 4684.0) / (temp_k - 38.45))
    cos_z = np.cos(np.pi / 2.0 - np.where(valid, el, np.pi / 2.0))
    hydro = 0.0022768 * pres_hpa / (1.0 - 0.00266 * np.cos(2.0 * lat) - 0.00028 * hgt / 1e3) / cos_z
    wet = 0.002277 * (1255.0 / temp_k + 0.05) * e_hpa / cos_z
    return np.where(valid, hydro + wet, 0.0)


def klobuchar_l1_m(t_gps_s, lat_rad, lon_rad, az_rad, el_rad, alpha=None, beta=None) -> np.ndarray:
    """GPS broadcast ionosphere (Klobuchar) delay on L1 [m], as RTKLIB's ``ionmodel()``.

    Args:
        t_gps_s: time [s GPST] (only the time of day matters).
        lat_rad, lon_rad: receiver geodetic latitude and longitude [rad].
        az_rad, el_rad: satellite azimuth and elevation [rad]. All five broadcast together.
        alpha, beta: the 4 + 4 broadcast coefficients [s, s/semicircle^n]; None (or all zero) selects
            RTKLIB's default set.

    Returns:
        L1 delay [m]; 0 for elevations <= 0. Scale to another carrier with :func:`iono_scale`.
    """
    a = np.zeros(4) if alpha is None else np.asarray(alpha, float).reshape(4)
    b = np.zeros(4) if beta is None else np.asarray(beta, float).reshape(4)
    ab = np.concatenate([a, b])
    if ab.dot(ab) <= 0.0:       # np.linalg.norm(ab) <= 0 (the norm is sqrt(ab . ab))
        a, b = KLOBUCHAR_DEFAULT_ALPHA, KLOBUCHAR_DEFAULT_BETA
    az = np.asarray(az_rad, float)
    el = np.asarray(el_rad, float)
    el_sc = el / np.pi
    # Earth-centred angle and ionospheric pierce point [semicircles]
    psi = 0.0137 / (el_sc + 0.11) - 0.022
    phi = _CLIP(np.asarray(lat_rad, float) / np.pi + psi * np.cos(az), -0.416, 0.416)
    lam = np.asarray(lon_rad, float) / np.pi + psi * np.sin(az) / np.cos(phi * np.pi)
    phi_m = phi + 0.064 * np.cos((lam - 1.617) * np.pi)          # geomagnetic latitude
    tow = np.mod(np.asarray(t_gps_s, float), 604800.0)
    t_local = 43200.0 * lam + tow
    t_local = t_local - np.floor(t_local / 86400.0) * 86400.0
    slant = 1.0 + 16.0 * (0.53 - el_sc) ** 3
    amp = a[0] + phi_m * (a[1] + phi_m * (a[2] + phi_m * a[3]))
    per = b[0] + phi_m * (b[1] + phi_m * (b[2] + phi_m * b[3]))
    amp = np.maximum(amp, 0.0)
    per = np.maximum(per, 72000.0)
    x = 2.0 * np.pi * (t_local - 50400.0) / per
    delay_s = np.where(np.abs(x) < 1.57, 5e-9 + amp * (1.0 + x * x * (-0.5 + x * x / 24.0)), 5e-9)
    return np.where(el > 0.0, C_MPS * slant * delay_s, 0.0)


def iono_scale(freq_hz: float) -> float:
    """Factor (f_L1 / f)^2 turning an L1 ionospheric group delay into that of carrier ``freq_hz``."""
    return (FREQ_L1 / float(freq_hz)) ** 2
