"""Measurement masks and weights of the paper (section 2.2 and 4.3), shared by every estimator."""

from __future__ import annotations

import numpy as np


def elevation_factor(el_rad, t_elev_deg: float = 25.0) -> np.ndarray:
    """The paper's elevation-dependent variance factor (sin T_elev / sin el)^2, floored at 1 above T_elev."""
    s = np.sin(np.maximum(np.asarray(el_rad, float), np.radians(1.0)))
    return np.maximum((np.sin(np.radians(t_elev_deg)) / s) ** 2, 1.0)


def cn0_factor(cn0_dbhz, cn0_ref_dbhz: float = 45.0) -> np.ndarray:
    """C/N0 variance factor 10^((C0 - C/N0)/10), floored at 1 for strong signals (missing C/N0 -> 1).

    The tracking-noise variance of code and phase is inversely proportional to C/N0 (linear units), so a signal
    10 dB weaker than the reference has a 10 times larger variance.
    """
    c = np.asarray(cn0_dbhz, float)
    f = 10.0 ** ((cn0_ref_dbhz - np.where(np.isfinite(c), c, cn0_ref_dbhz)) / 10.0)
    return np.maximum(f, 1.0)


def measurement_sigma(sigma0, el_rad, cn0_dbhz, t_elev_deg: float = 25.0, cn0_ref_dbhz: float = 45.0) -> np.ndarray:
    """One-sigma of a measurement: sigma0 * sqrt(elevation factor * C/N0 factor)."""
    return sigma0 * np.sqrt(elevation_factor(el_rad, t_elev_deg) * cn0_factor(cn0_dbhz, cn0_ref_dbhz))


def usable_mask(el_rad, cn0_dbhz, elevation_mask_deg: float = 10.0, cn0_mask_dbhz: float = 35.0) -> np.ndarray:
    """Elevation and C/N0 masks (a missing C/N0 passes the C/N0 mask)."""
    el = np.asarray(el_rad, float)
    c = np.asarray(cn0_dbhz, float)
    return (el >= np.radians(elevation_mask_deg)) & (~np.isfinite(c) | (c >= cn0_mask_dbhz))
