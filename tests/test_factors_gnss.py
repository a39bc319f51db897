"""Conventions of the native GNSS factors, pinned against independent numpy formulas."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from factors import gnss as fg
from fgo_nav.frames import ecef_T_nav_pose, ecef_R_enu, rpy_to_nav_R_body
from fgo_nav.gnss.constants import C_MPS
from fgo_nav.gnss.geodesy import geodetic_to_ecef

ORIGIN = geodetic_to_ecef(np.deg2rad(33.97), np.deg2rad(-117.33), 300.0)
SAT1 = ORIGIN + np.array([1.2e7, 1.1e7, 1.5e7])
SAT2 = ORIGIN + np.array([-1.4e7, 0.6e7, 1.7e7])
SATV1 = np.array([1200.0, -2500.0, 800.0])
LEVER = np.array([0.4, -0.2, -1.1])
NAV_R_BODY = rpy_to_nav_R_body(0.05, -0.03, 1.2)
P_NAV = np.array([12.0, -30.0, 2.0])
BASE = ORIGIN + ecef_R_enu(ORIGIN) @ np.array([500.0, 800.0, -3.0])


def antenna_ecef(p_nav=P_NAV, r=NAV_R_BODY, lever=LEVER):
    return ORIGIN + ecef_R_enu(ORIGIN) @ (p_nav + r @ lever)


def pose(p_nav=P_NAV, r=NAV_R_BODY):
    return gtsam.Pose3(gtsam.Rot3(r), p_nav)


def err(f, values):
    return float(f.unwhitenedError(values)[0])


@pytest.fixture
def geom():
    return fg.Geometry(ecef_T_nav_pose(ORIGIN), LEVER)


def test_sagnac_matches_native_geodist():
    # PseudorangeFactor with zero clocks: error = |sat - rx| + sagnac - measured
    rx = antenna_ecef()
    f = gtsam.PseudorangeFactor(0, 1, 0.0, SAT1, 0.0, gtsam.noiseModel.Unit.Create(1))
    v = gtsam.Values()
    v.insert(0, rx)
    v.insert(1, 0.0)
    assert err(f, v) == pytest.approx(np.linalg.norm(SAT1 - rx) + fg.sagnac_m(SAT1, rx), abs=1e-6)


def test_code_factor_sd_clock_seconds_and_sagnac_compensated(geom):
    rx = antenna_ecef()
    clk_s = 3.3e-7
    rho_base = np.linalg.norm(SAT1 - BASE)
    sd = np.linalg.norm(SAT1 - rx) - rho_base + C_MPS * clk_s       # SD code with SD clock, zero noise
    f = fg.code_factor(geom, 0, 1, sd + rho_base, SAT1, rx + np.array([3.0, -2.0, 1.0]), 1.0)
    v = gtsam.Values()
    v.insert(0, pose())
    v.insert(1, clk_s)
    e0 = err(f, v)
    assert abs(e0) < 1e-4                 # approximate position 3.7 m off: Sagnac gradient error < 0.1 mm
    v.update(1, clk_s + 1e-9)
    assert err(f, v) - e0 == pytest.approx(C_MPS * 1e-9, rel=1e-6)   # +c per second of clock


def test_code_factor_correction_sign(geom):
    rx = antenna_ecef()
    bias_m = 4.2
    meas = np.linalg.norm(SAT1 - rx) + bias_m
    f = fg.code_factor(geom, 0, 1, meas, SAT1, rx, 1.0, corr_key=2)
    v = gtsam.Values()
    v.insert(0, pose())
    v.insert(1, 0.0)
    v.insert(2, -bias_m)                 # corr = -bias
    assert abs(err(f, v)) < 1e-6


def test_point3_code_factor_and_position_jacobian():
    g = fg.Geometry(None)
    rx = antenna_ecef()
    f = fg.code_factor(g, 0, 1, np.linalg.norm(SAT1 - rx), SAT1, rx, 2.0)
    v = gtsam.Values()
    v.insert(0, rx)
    v.insert(1, 0.0)
    assert abs(err(f, v)) < 1e-6
    jac = f.linearize(v).jacobian()[0]
    e = (SAT1 - rx) / np.linalg.norm(SAT1 - rx)
    np.testing.assert_allclose(jac[0, :3] * 2.0, -e, atol=1e-5)   # whitened by sigma 2
    assert jac[0, 3] * 2.0 == pytest.approx(C_MPS, rel=1e-9)


def test_pose_jacobian_of_arm_factor_numerical(geom):
    rx = antenna_ecef()
    f = fg.code_factor(geom, 0, 1, np.linalg.norm(SAT1 - rx), SAT1, rx, 1.0)
    v = gtsam.Values()
    v.insert(0, pose())
    v.insert(1, 0.0)
    a = f.linearize(v).jacobian()[0][0, :6]

    def model(xi):
        p = pose().retract(xi)
        ant = ORIGIN + ecef_R_enu(ORIGIN) @ (p.translation() + p.rotation().matrix() @ LEVER)
        return np.linalg.norm(SAT1 - ant)

    h = 1e-4
    num = np.array([(model(h * np.eye(6)[i]) - model(-h * np.eye(6)[i])) / (2 * h) for i in range(6)])
    np.testing.assert_allclose(a, num, atol=1e-5)


def test_dd_phase_sign_reference_plus_lambda(geom):
    rx = antenna_ecef()
    lam = 0.19029367
    n_ref, n_tgt = 12.0, -7.0
    clk_sd = 2e-7 * C_MPS
    # undifferenced phases [m] with a common satellite-independent clock per receiver
    rov_ref = np.linalg.norm(SAT1 - rx) + clk_sd + lam * (n_ref + 100)
    base_ref = np.linalg.norm(SAT1 - BASE) + lam * 100
    rov_tgt = np.linalg.norm(SAT2 - rx) + clk_sd + lam * (n_tgt + 50)
    base_tgt = np.linalg.norm(SAT2 - BASE) + lam * 50
    f = fg.dd_phase_factor(geom, 0, 1, 2, (rov_ref, base_ref, rov_tgt, base_tgt), (SAT1, SAT2, SAT1, SAT2), BASE,
                           rx, lam, 0.01)
    v = gtsam.Values()
    v.insert(0, pose())
    v.insert(1, n_ref)
    v.insert(2, n_tgt)
    assert abs(err(f, v)) < 1e-5
    v.update(1, n_ref + 1)
    assert err(f, v) == pytest.approx(lam, abs=1e-5)       # +lambda per cycle of the REFERENCE
    v.update(1, n_ref)
    v.update(2, n_tgt + 1)
    assert err(f, v) == pytest.approx(-lam, abs=1e-5)


def test_sd_phase_ambiguity_in_metres(geom):
    rx = antenna_ecef()
    amb_m = 3.7
    meas = np.linalg.norm(SAT1 - rx) + C_MPS * 1e-7 + amb_m
    f = fg.sd_phase_factor(geom, 0, 1, 2, meas, SAT1, rx, 0.01)
    v = gtsam.Values()
    v.insert(0, pose())
    v.insert(1, 1e-7)
    v.insert(2, amb_m)
    assert abs(err(f, v)) < 1e-6
    v.update(2, amb_m + 0.5)
    assert err(f, v) == pytest.approx(0.5, abs=1e-7)


def test_doppler_sign_clock_keys_and_lever_arm(geom):
    rx = antenna_ecef()
    lam = 0.19029367
    v_nav = np.array([10.0, -4.0, 0.3])
    omega_b = np.array([0.01, -0.02, 0.3])
    r_en = ecef_R_enu(ORIGIN)
    v_ant_ecef = r_en @ (v_nav + NAV_R_BODY @ np.cross(omega_b, LEVER))
    e = (SAT1 - rx) / np.linalg.norm(SAT1 - rx)
    drift = 2.5e-8
    sat_drift = 1e-10
    range_rate = e @ (SATV1 - v_ant_ecef) + C_MPS * (drift - sat_drift)
    doppler = -range_rate / lam                                  # positive when approaching
    dt = 1.0
    f = fg.doppler_factor(geom, 0, 1, 2, 3, doppler, lam, SAT1, SATV1, sat_drift, rx, v_ant_ecef, omega_b, dt, 0.1)
    vals = gtsam.Values()
    vals.insert(0, pose())
    vals.insert(1, v_nav)
    vals.insert(2, 0.0)          # "previous" key: drift = (curr - prev) / dt
    vals.insert(3, drift)
    assert abs(err(f, vals)) < 1e-6
    vals.update(3, drift + 1e-9)
    assert err(f, vals) == pytest.approx(C_MPS * 1e-9, rel=1e-6)   # swapping keys would flip this sign
    vals.update(3, drift)
    vals.update(1, v_nav + np.array([0.1, 0, 0]))
    assert err(f, vals) == pytest.approx(-(e @ (r_en @ np.array([0.1, 0, 0]))), abs=1e-6)


def test_variance_factor():
    vf = fg.variance_factor(np.deg2rad([10.0, 25.0, 60.0]), [45.0, 35.0, 50.0])
    assert vf[0] == pytest.approx((np.sin(np.deg2rad(25)) / np.sin(np.deg2rad(10))) ** 2)
    assert vf[1] == pytest.approx(10.0)
    assert vf[2] == pytest.approx(1.0)


def test_robust_kernel_reduces_weight_of_outlier(geom):
    rx = antenna_ecef()
    v = gtsam.Values()
    v.insert(0, pose())
    v.insert(1, 0.0)
    plain = fg.code_factor(geom, 0, 1, np.linalg.norm(SAT1 - rx) + 50.0, SAT1, rx, 1.0)
    hub = fg.code_factor(geom, 0, 1, np.linalg.norm(SAT1 - rx) + 50.0, SAT1, rx, 1.0, robust="huber")
    assert hub.error(v) < 0.2 * plain.error(v)
    with pytest.raises(ValueError):
        fg.code_factor(geom, 0, 1, 0.0, SAT1, rx, 1.0, robust="tukey-ish")


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_robust_k_reaches_every_gnss_factor(kernel):
    """[fde] robust_k sets the kernel width of every GNSS row the builder makes (it used to stay at 1.345)."""
    import synthetic as syn
    from fgo_nav.estimators import graph as G

    epochs, imu, truth = syn.generate(duration_s=3, seed=3)
    k = 3.0
    p = G.GraphParams(lever_arm_body_m=tuple(truth.lever_arm_body_m), imu_earth_rotation=False, robust=kernel,
                      robust_k=k)
    from fgo_nav.estimators.solvers import Isam2Solver

    builder = G.GraphBuilder(p, "float-rtk-ins", imu, syn.noisy_init(truth, 0.5))
    inc0 = builder.build_epoch(0, epochs[0], None)
    g = gtsam.NonlinearFactorGraph(inc0.factors)
    for r in inc0.gnss:
        g.add(r.factor)
    online = Isam2Solver()
    online.update(g, inc0.values, inc0.timestamps)
    state = G._read_state(online, inc0.keys, builder)
    builder.prev_state = state
    rows = builder.build_epoch(1, epochs[1], state).gnss
    assert {r.kind for r in rows} >= {"code", "phase", "doppler"}
    d2 = 100.0          # squared whitened residual (10 sigma)
    expected = {"huber": k * math.sqrt(d2) - 0.5 * k * k,
                "cauchy": 0.5 * k * k * math.log1p(d2 / (k * k))}[kernel]
    for r in rows:
        assert r.factor.noiseModel().loss(d2) == pytest.approx(expected, rel=1e-9), r.kind
