"""GNSS measurement factors: GTSAM 4.3 native factors with the conventions of fgo_nav pinned down.

Conventions of the native factors (measured and pinned in tests/test_factors_gnss.py):

* Every native GNSS factor adds a first-order Sagnac term ``OMEGA_E/c (xs ys_r - ys xs_r)`` to the geometric
  range (``gnss::geodist``) and, for Doppler, the matching Sagnac range-rate terms. fgo_nav's
  :class:`~fgo_nav.records.GnssEpoch` already carries satellite positions rotated into the reception ECEF
  frame (range = ``|sat - rx|``), so the builders here ADD the same Sagnac term, evaluated at an approximate
  receiver position, to each measurement: the factor's model then equals ``|sat - rx|`` up to the Sagnac
  gradient times the position error (6e-6 m per metre of error in the approximate position).
* Receiver clocks are in SECONDS (Jacobian c); satellite clock terms are folded into the measurements.
* ``PseudorangeFactor``: error = rho + c dt_r - c dt_s - measured.
* ``DifferentialPseudorangeFactor``: error = rho + c dt_r - c dt_s - corr - measured, so a bias ``b`` of the
  measurement (``measured = rho + c dt + b``) is the variable value ``corr = -b``.
* ``CarrierPhaseFactor``: error = rho + c dt_r - c dt_s + amb - measured, ambiguity in METRES.
* ``DoubleDifferenceCarrierPhaseFactor``: error = DDrho + lambda (amb_ref - amb_target) - DDphi, with
  DDphi = (phi_rov_ref - phi_base_ref) - (phi_rov_tgt - phi_base_tgt) [m]; ambiguities in CYCLES are the
  rover-base single-difference ambiguities (phi [m] = rho + c dt + lambda N).
* ``DopplerFactor``: error = e.(v_sat - v_rx) + c ((b_curr - b_prev)/dt - drift_sat) + sagnac_rate
  - (-lambda D) (RINEX Doppler sign: positive when approaching).

Weighting (paper section 2.2 and 4.3): sigma^2 = sigma0^2 * f_el * f_cn0 with
``f_el = (sin(T_elev)/sin(el))^2`` below ``T_elev`` (25 deg) and 1 above, and
``f_cn0 = 10^((C0 - cn0)/10)`` below ``C0`` (45 dB-Hz by default) and 1 above, i.e. the variance grows like
the inverse of the carrier-to-noise density ratio for weak signals. Single differences add the rover and
base variances; double differences add the two single-difference variances (the correlation of DDs that
share a reference satellite is neglected, as in most factor-graph RTK).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgo_nav.gnss.constants import C_MPS, OMEGA_E_RADPS
from fgo_nav.gnss.weighting import cn0_factor, elevation_factor

_K_SAGNAC = OMEGA_E_RADPS / C_MPS


@dataclass(frozen=True)
class GnssNoise:
    """Zenith, strong-signal standard deviations of one undifferenced measurement and the weighting knobs.

    Attributes:
        code_sigma_m: pseudorange [m].
        phase_sigma_m: carrier phase [m].
        doppler_sigma_mps: range rate from Doppler [m/s].
        elev_threshold_deg: T_elev of the elevation factor [deg].
        cn0_ref_dbhz: C0 of the C/N0 factor [dB-Hz].
    """

    code_sigma_m: float = 0.5
    phase_sigma_m: float = 0.004
    doppler_sigma_mps: float = 0.1
    elev_threshold_deg: float = 25.0
    cn0_ref_dbhz: float = 45.0


def variance_factor(el_rad, cn0_dbhz, elev_threshold_deg: float = 25.0, cn0_ref_dbhz: float = 45.0) -> np.ndarray:
    """Multiplicative variance factor f_el * f_cn0 (module docstring); NaN C/N0 counts as C0.

    The same weighting as the epoch-wise solvers (:mod:`fgo_nav.gnss.weighting`), so every estimator weights alike.
    """
    return elevation_factor(el_rad, elev_threshold_deg) * cn0_factor(cn0_dbhz, cn0_ref_dbhz)


def sagnac_m(sat_pos_ecef_m, rx_pos_ecef_m) -> np.ndarray:
    """First-order Sagnac range term the native factors add [m] (vectorised over satellites)."""
    s = np.asarray(sat_pos_ecef_m, float)
    r = np.asarray(rx_pos_ecef_m, float)
    return _K_SAGNAC * (s[..., 0] * r[..., 1] - s[..., 1] * r[..., 0])


def sagnac_rate_mps(sat_pos_ecef_m, sat_vel_ecef_mps, rx_pos_ecef_m, rx_vel_ecef_mps) -> np.ndarray:
    """Sagnac range-rate term the native Doppler factors add [m/s]: the time derivative of :func:`sagnac_m`."""
    s = np.asarray(sat_pos_ecef_m, float)
    vs = np.asarray(sat_vel_ecef_mps, float)
    r = np.asarray(rx_pos_ecef_m, float)
    vr = np.asarray(rx_vel_ecef_mps, float)
    return _K_SAGNAC * (vs[..., 0] * r[..., 1] + s[..., 0] * vr[..., 1] - vs[..., 1] * r[..., 0] - s[..., 1] * vr[..., 0])


@dataclass(frozen=True)
class Geometry:
    """How the position variable relates to the antenna.

    ``ecef_T_nav`` given: pose keys are ``gtsam.Pose3`` nav_T_body in the ENU nav frame and the ``...Arm``
    factors apply the lever arm (body frame) [m]. ``ecef_T_nav`` None: position keys are ``Point3`` antenna
    positions in ECEF and velocities are ECEF, with the plain factors.
    """

    ecef_T_nav: gtsam.Pose3 | None = None
    lever_arm_body_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def uses_pose(self) -> bool:
        return self.ecef_T_nav is not None


def _noise(sigma: float, robust: str | tuple | None = None, robust_k: float = 1.345) -> gtsam.noiseModel.Base:
    """Scalar noise model, optionally robust: ``robust`` is a kernel name or a ``(name, k)`` pair [whitened units]."""
    base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
    if not robust:
        return base
    if isinstance(robust, tuple):
        robust, robust_k = robust
    if robust == "huber":
        est = gtsam.noiseModel.mEstimator.Huber.Create(robust_k)
    elif robust == "cauchy":
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(robust_k)
    else:
        raise ValueError(f"robust kernel must be None, 'huber' or 'cauchy', got {robust!r}")
    return gtsam.noiseModel.Robust.Create(est, base)


def code_factor(geom: Geometry, pos_key: int, clock_key: int, measured_m: float, sat_pos_ecef_m, rx_approx_ecef_m,
                sigma_m: float, corr_key: int | None = None, robust: str | None = None, sagnac: float | None = None):
    """Pseudorange-type factor ``measured = |sat - rx| + c clock [- corr]``.

    For a rover-base single difference pass ``measured = (P_rov + c dts_rov) - (P_base + c dts_base) +
    |sat_base - base|`` and the SD clock key; for an undifferenced (standalone) code pass
    ``P + c dts - iono - tropo`` and the rover clock key. The Sagnac term is added here.

    Args:
        corr_key: optional correction variable [m] (inter-system / GLONASS inter-channel bias); the model is
            then ``|sat - rx| + c clock - corr`` (``DifferentialPseudorangeFactor`` convention).
        sagnac: ``sagnac_m(sat_pos_ecef_m, rx_approx_ecef_m)`` when the caller has it (vectorised over the
            epoch's satellites; the same value, computed once).
    """
    sat = np.asarray(sat_pos_ecef_m, float)
    meas = float(measured_m + (sagnac_m(sat, rx_approx_ecef_m) if sagnac is None else sagnac))
    nm = _noise(sigma_m, robust)
    if geom.uses_pose:
        if corr_key is None:
            return gtsam.PseudorangeFactorArm(pos_key, clock_key, meas, sat, geom.lever_arm_body_m, geom.ecef_T_nav,
                                              0.0, nm)
        return gtsam.DifferentialPseudorangeFactorArm(pos_key, clock_key, corr_key, meas, sat, geom.lever_arm_body_m,
                                                      geom.ecef_T_nav, 0.0, nm)
    if corr_key is None:
        return gtsam.PseudorangeFactor(pos_key, clock_key, meas, sat, 0.0, nm)
    return gtsam.DifferentialPseudorangeFactor(pos_key, clock_key, corr_key, meas, sat, 0.0, nm)


def sd_phase_factor(geom: Geometry, pos_key: int, clock_key: int, amb_m_key: int, measured_m: float, sat_pos_ecef_m,
                    rx_approx_ecef_m, sigma_m: float, robust: str | None = None):
    """Single-difference phase ``measured = |sat - rx| + c clock + amb_m`` (GLONASS; ambiguity in metres).

    ``measured = (phi_rov + c dts_rov) - (phi_base + c dts_base) + |sat_base - base|`` [m].
    """
    sat = np.asarray(sat_pos_ecef_m, float)
    meas = float(measured_m + sagnac_m(sat, rx_approx_ecef_m))
    nm = _noise(sigma_m, robust)
    if geom.uses_pose:
        return gtsam.CarrierPhaseFactorArm(pos_key, clock_key, amb_m_key, meas, sat, geom.lever_arm_body_m,
                                           geom.ecef_T_nav, 0.0, nm)
    return gtsam.CarrierPhaseFactor(pos_key, clock_key, amb_m_key, meas, sat, 0.0, nm)


def dd_phase_factor(geom: Geometry, pos_key: int, amb_ref_key: int, amb_tgt_key: int, phase_m, sats, base_pos_ecef_m,
                    rx_approx_ecef_m, wavelength_m: float, sigma_m: float, robust: str | None = None, sagnac=None):
    """Double-difference carrier phase with SD ambiguities in cycles.

    Args:
        phase_m: (rov_ref, base_ref, rov_tgt, base_tgt) phases in metres with the satellite clock added
            (``phi + c dts``) [m].
        sats: (sat_ref_rov, sat_tgt_rov, sat_ref_base, sat_tgt_base) ECEF positions [m].
        sagnac: optional precomputed Sagnac terms of the four (rov_ref, base_ref, rov_tgt, base_tgt) ranges
            (``sagnac_m`` at ``rx_approx_ecef_m`` for the rover, at the base for the base) [m].
    """
    s_rr, s_tr, s_rb, s_tb = (np.asarray(s, float) for s in sats)
    base = np.asarray(base_pos_ecef_m, float)
    rr, br, rt, bt = (float(x) for x in phase_m)
    if sagnac is None:
        sagnac = (sagnac_m(s_rr, rx_approx_ecef_m), sagnac_m(s_rb, base), sagnac_m(s_tr, rx_approx_ecef_m),
                  sagnac_m(s_tb, base))
    rr += float(sagnac[0])
    rt += float(sagnac[2])
    br += float(sagnac[1])
    bt += float(sagnac[3])
    nm = _noise(sigma_m, robust)
    if geom.uses_pose:
        return gtsam.DoubleDifferenceCarrierPhaseFactorArm(pos_key, amb_ref_key, amb_tgt_key, rr, br, rt, bt, s_rr,
                                                           s_tr, s_rb, s_tb, base, float(wavelength_m),
                                                           geom.lever_arm_body_m, geom.ecef_T_nav, nm)
    return gtsam.DoubleDifferenceCarrierPhaseFactor(pos_key, amb_ref_key, amb_tgt_key, rr, br, rt, bt, s_rr, s_tr,
                                                    s_rb, s_tb, base, float(wavelength_m), nm)


def doppler_factor(geom: Geometry, pos_key: int, vel_key: int, prev_clock_key: int, curr_clock_key: int,
                   doppler_hz: float, wavelength_m: float, sat_pos_ecef_m, sat_vel_ecef_mps, sat_clk_drift_sps: float,
                   rx_approx_ecef_m, rx_vel_approx_ecef_mps, omega_body_radps, dt_s: float, sigma_mps: float,
                   robust: str | None = None, sagnac_rate: float | None = None):
    """Rover Doppler: ``-lambda D = e.(v_sat - v_ant) + c ((b_curr - b_prev)/dt - drift_sat)``.

    The native Sagnac range-rate term is compensated by shifting the Doppler (at the approximate receiver
    position/velocity). Without a pose (``geom.uses_pose`` False) ``pos_key`` is ignored and the velocity is
    ECEF; with a pose the velocity is in nav and ``omega_body_radps`` is the body angular rate for the
    lever-arm velocity. ``sagnac_rate``: ``sagnac_rate_mps`` of these arguments when precomputed [m/s].
    """
    sat = np.asarray(sat_pos_ecef_m, float)
    vs = np.asarray(sat_vel_ecef_mps, float)
    rx = np.asarray(rx_approx_ecef_m, float)
    vr = np.asarray(rx_vel_approx_ecef_mps, float)
    if sagnac_rate is None:
        sagnac_rate = sagnac_rate_mps(sat, vs, rx, vr)
    d = float(doppler_hz - sagnac_rate / wavelength_m)
    nm = _noise(sigma_mps, robust)
    if geom.uses_pose:
        return gtsam.DopplerFactorArm(pos_key, vel_key, prev_clock_key, curr_clock_key, d, float(wavelength_m), sat,
                                      vs, rx, geom.lever_arm_body_m, geom.ecef_T_nav,
                                      np.asarray(omega_body_radps, float), float(dt_s), float(sat_clk_drift_sps), nm)
    return gtsam.DopplerFactor(vel_key, prev_clock_key, curr_clock_key, d, float(wavelength_m), sat, vs, rx,
                               float(dt_s), float(sat_clk_drift_sps), nm)
