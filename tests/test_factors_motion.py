"""Motion-model factors: exactness against numpy formulas, units, native types."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from factors import motion as fm
from fgo_nav.frames import ecef_R_enu
from fgo_nav.gnss.geodesy import geodetic_to_ecef

ORIGIN = geodetic_to_ecef(np.deg2rad(45.0), np.deg2rad(1.4), 150.0)


def test_clock_process_noise_matches_paper_formula():
    h0, hm1, hm2 = fm.TCXO_H
    t = 0.5
    q = fm.clock_process_noise(t, fm.TCXO_H)
    pi2 = math.pi ** 2
    assert q[0, 0] == pytest.approx(h0 / 2 * t + 2 * hm1 * t ** 2 + 2 / 3 * pi2 * hm2 * t ** 3)
    assert q[0, 1] == q[1, 0] == pytest.approx(hm1 * t + pi2 * hm2 * t ** 2)
    assert q[1, 1] == pytest.approx(h0 / (2 * t) + 4 * hm1 + 8 / 3 * pi2 * hm2 * t)
    assert np.all(np.linalg.eigvalsh(q) > 0)


def test_linear_factor_is_exact_quadratic():
    rng = np.random.default_rng(3)
    a1, a2 = rng.normal(size=(2, 1)), rng.normal(size=(2, 3))
    b = rng.normal(size=2)
    lp = gtsam.Values()
    lp.insert(1, 5.0)
    lp.insert(2, np.array([1e6, -2e6, 3e6]))
    f = fm.linear_factor([(1, a1), (2, a2)], b, lp)
    v = gtsam.Values()
    x1, x2 = -3.0, np.array([1e6 + 3, -2e6 - 1, 3e6 + 0.5])
    v.insert(1, x1)
    v.insert(2, x2)
    r = a1[:, 0] * x1 + a2 @ x2 - b
    assert f.error(v) == pytest.approx(0.5 * r @ r, rel=1e-9)


def test_clock_factor_error_and_whitening():
    dt = 1.0
    q = fm.clock_process_noise(dt)
    f = fm.clock_factor(1, 2, 3, 4, dt, q)
    b0, d0, b1, d1 = 1e-4, 2e-8, 1e-4 + 2e-8 + 3e-10, 2e-8 + 5e-10
    v = gtsam.Values()
    for k, x in zip((1, 2, 3, 4), (b0, d0, b1, d1)):
        v.insert(k, x)
    e = np.array([b1 - b0 - d0 * dt, d1 - d0])
    assert f.error(v) == pytest.approx(0.5 * e @ np.linalg.solve(q, e), rel=1e-6)


def test_clock_factor_in_graph_propagates_drift():
    dt = 1.0
    q = fm.clock_process_noise(dt)
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorDouble(10, 1e-4, gtsam.noiseModel.Isotropic.Sigma(1, 1e-12)))
    g.add(gtsam.PriorFactorDouble(20, 3e-8, gtsam.noiseModel.Isotropic.Sigma(1, 1e-13)))
    for k in range(5):
        g.add(fm.clock_factor(10 + k, 20 + k, 11 + k, 21 + k, dt, q))
    v = gtsam.Values()
    for k in range(6):
        v.insert(10 + k, 0.0)
        v.insert(20 + k, 0.0)
    r = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    assert r.atDouble(15) == pytest.approx(1e-4 + 5 * 3e-8, abs=1e-13)
    assert r.atDouble(25) == pytest.approx(3e-8, abs=1e-14)


def test_ca_model_transition_and_noise():
    dt = 0.5
    phi = fm.ca_transition(dt)
    x = np.r_[1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 0.01, 0.02, 0.03]
    np.testing.assert_allclose(phi @ x, np.r_[x[:3] + x[3:6] * dt + 0.5 * x[6:] * dt ** 2, x[3:6] + x[6:] * dt, x[6:]])
    q = fm.ca_process_noise(dt, (0.7, 0.7, 0.2))
    # acceleration variance grows by q * dt per axis
    np.testing.assert_allclose(np.diag(q)[6:], np.array([0.7, 0.7, 0.2]) * dt)
    np.testing.assert_allclose(np.diag(q)[:3], np.array([0.7, 0.7, 0.2]) * dt ** 5 / 20)
    r = ecef_R_enu(ORIGIN)
    qe = fm.ca_process_noise(dt, (0.7, 0.7, 0.2), r)
    np.testing.assert_allclose(r.T @ qe[6:, 6:] @ r, np.diag([0.7, 0.7, 0.2]) * dt, atol=1e-12)


def test_ca_factor_error():
    dt = 1.0
    q = fm.ca_process_noise(dt, (0.7, 0.7, 0.2), ecef_R_enu(ORIGIN))
    keys0, keys1 = (1, 2, 3), (4, 5, 6)
    f = fm.ca_factor(keys0, keys1, dt, q)
    rng = np.random.default_rng(0)
    s0 = np.r_[ORIGIN, rng.normal(size=6)]
    s1 = fm.ca_transition(dt) @ s0 + rng.normal(size=9) * 0.1
    v = gtsam.Values()
    for j in range(3):
        v.insert(keys0[j], s0[3 * j:3 * j + 3])
        v.insert(keys1[j], s1[3 * j:3 * j + 3])
    e = s1 - fm.ca_transition(dt) @ s0
    assert f.error(v) == pytest.approx(0.5 * e @ np.linalg.solve(q, e), rel=1e-6)


def test_ambiguity_tie_sign():
    f = fm.ambiguity_tie(1, 2, 3.0, 0.01)
    v = gtsam.Values()
    v.insert(1, 10.0)
    v.insert(2, 13.0)
    assert f.error(v) == pytest.approx(0.0, abs=1e-12)
    v.update(2, 13.01)
    assert f.error(v) == pytest.approx(0.5, rel=1e-6)


def test_imu_params_from_table1():
    noise = fm.ImuNoise()
    p = fm.imu_params(noise, ORIGIN)
    np.testing.assert_allclose(np.diag(p.getAccelerometerCovariance()), np.square(noise.accel_n))
    np.testing.assert_allclose(np.diag(p.getGyroscopeCovariance()), np.square(noise.gyro_n))
    np.testing.assert_allclose(np.diag(p.getBiasAccCovariance()), 2 * np.square(noise.accel_b) / 300.0)
    np.testing.assert_allclose(np.diag(p.getBiasOmegaCovariance()), 2 * np.square(noise.gyro_b) / 300.0)
    np.testing.assert_allclose(p.n_gravity, [0, 0, -fm.local_gravity_mps2(ORIGIN)])
    lat = np.deg2rad(45.0)
    np.testing.assert_allclose(p.getOmegaCoriolis(), 7.2921151467e-5 * np.array([0, np.cos(lat), np.sin(lat)]))
    assert 9.80 < fm.local_gravity_mps2(ORIGIN) < 9.81


def test_preintegrate_covers_interval_exactly():
    noise = fm.ImuNoise()
    p = fm.imu_params(noise, ORIGIN, earth_rotation=False)
    t = 100.0 + np.arange(0, 2.0, 0.01)
    acc = np.tile([0.0, 0.0, -fm.local_gravity_mps2(ORIGIN)], (len(t), 1))
    acc[:, 0] += 0.5                      # 0.5 m/s^2 forward (level, body x = nav x after the rotation below)
    gyr = np.zeros((len(t), 3))
    pim = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias())
    # interval starting and ending between samples
    fm.preintegrate(pim, t, acc, gyr, 100.005, 101.005)
    assert pim.deltaTij() == pytest.approx(1.0, abs=1e-9)
    # body FRD level: z down, so with identity nav_R_body the "up" axis is flipped; use a FRD->ENU rotation
    r = gtsam.Rot3(np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]))
    nav = pim.predict(gtsam.NavState(r, np.zeros(3), np.zeros(3)), gtsam.imuBias.ConstantBias())
    np.testing.assert_allclose(nav.velocity(), [0.5, 0, 0], atol=1e-9)
    np.testing.assert_allclose(nav.position(), [0.25, 0, 0], atol=1e-9)
