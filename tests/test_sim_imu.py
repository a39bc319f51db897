"""IMU simulation: error model statistics (Allan deviation, Gauss-Markov) and consistency with the truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from fgo_nav.gnss.geodesy import ecef_to_geodetic
from fgo_nav.io.imu import read_imu
from fgo_nav.sim.campaign import run_campaign, write_campaign
from fgo_nav.sim.imu_model import (
    IMU_GRADES,
    corrupt_imu,
    gauss_markov,
    gm_allan_variance,
    overlapping_adev,
)

MTI = IMU_GRADES["mti"]


def _adev(x, rate, max_tau):
    return overlapping_adev(x, rate, np.logspace(-1, np.log10(max_tau), 30))


def test_overlapping_adev_matches_allantools():
    allantools = pytest.importorskip("allantools")
    x = np.random.default_rng(5).normal(size=20_000) + np.linspace(0, 1, 20_000)
    taus = np.logspace(-1, 2, 12)
    tau_a, ad_a, _, _ = allantools.oadev(x, rate=10.0, data_type="freq", taus=taus)
    tau_b, ad_b = overlapping_adev(x, 10.0, taus)
    assert np.allclose(tau_a, tau_b) and np.allclose(ad_a, ad_b, rtol=1e-9)


def _axes(acc, gyr):
    for ax in range(3):
        yield acc[:, ax], MTI.accel_noise_density[ax], MTI.accel_bias_instability[ax]
        yield gyr[:, ax], MTI.gyro_noise_density[ax], MTI.gyro_bias_instability[ax]


def test_allan_table1_recovered_from_2h_static_flicker_model():
    """2 h static (at 20 Hz to keep the test fast; the slow test below reads a 100 Hz campaign file): N read
    on the -1/2 slope at 1 s and B = (flat floor) / 0.664, within 15 %.

    Uses ``bias_model="flicker"``: the bias instability of Table 1 is, by its definition, the flat floor of
    the Allan deviation (0.664 B), which is what this model produces. Spread of this B estimate over 240
    axis realisations (seeds 0-39, 20 Hz): 4.9 % (1 sigma), median -1.3 %, 2 of 240 outside 15 % (worst
    -17 %); N: 0.4 %. At 100 Hz (seeds 0-29 and 42): 4.6 %, 1 of 186 outside (seed 42, gyro x, -15.2 %).
    """
    rate, dur = 20.0, 7200.0
    n = int(rate * dur)
    acc, gyr, _ = corrupt_imu(np.zeros((n, 3)), np.zeros((n, 3)), rate, "mti", np.random.default_rng(0),
                              bias_model="flicker")
    for x, n_true, b_true in _axes(acc, gyr):
        tau, ad = _adev(x, rate, dur / 10)
        white = tau <= 1.0
        n_est = np.exp(np.mean(np.log(ad[white] * np.sqrt(tau[white]))))   # N = ADEV(1 s) on the -1/2 line
        # flat floor: ADEV^2 = N^2 / tau + (0.664 B)^2, points weighted by their number of clusters
        def floor_resid(q, tau=tau, ad=ad):
            return np.sqrt(dur / tau) * (0.5 * np.log(np.exp(2 * q[0]) / tau + (0.664 * np.exp(q[1])) ** 2)
                                         - np.log(ad))

        res = least_squares(floor_resid, np.log([n_est, ad.min() / 0.664]))
        b_est = np.exp(res.x[1])
        assert abs(n_est / n_true - 1) < 0.15, (n_est, n_true)
        assert abs(b_est / b_true - 1) < 0.15, (b_est, b_true)


def test_allan_gauss_markov_model_recovers_n_and_b():
    """The default Gauss-Markov bias (sigma B, Tc 300 s): fitting the analytic GM + white-noise Allan
    deviation recovers N and B within 15 % on every axis.

    A 2 h record gives B to only about +-11 % (1 sigma) per axis with this model (about 24 correlation
    times); the test uses 20 h at 5 Hz, where the statistical spread is about 4 %.
    """
    rate, dur = 5.0, 72000.0
    n = int(rate * dur)
    acc, gyr, _ = corrupt_imu(np.zeros((n, 3)), np.zeros((n, 3)), rate, "mti", np.random.default_rng(7))
    for x, n_true, b_true in _axes(acc, gyr):
        tau, ad = _adev(x, rate, dur / 10)

        def resid(q, tau=tau, ad=ad):
            model = np.exp(2 * q[0]) / tau + gm_allan_variance(tau, np.exp(q[1]), np.exp(q[2]))
            return np.sqrt(dur / tau) * (0.5 * np.log(model) - np.log(ad))

        res = least_squares(resid, np.log([ad[0] * np.sqrt(tau[0]), ad.max(), 300.0]))
        n_est, b_est, tc_est = np.exp(res.x)
        assert abs(n_est / n_true - 1) < 0.15, (n_est, n_true)
        assert abs(b_est / b_true - 1) < 0.15, (b_est, b_true)
        assert 150.0 < tc_est < 600.0


def test_gauss_markov_discretisation():
    rng = np.random.default_rng(3)
    dt, tau, sigma = 0.1, 5.0, 2.0
    x = gauss_markov(400_000, dt, [sigma], tau, rng)[:, 0]
    assert np.std(x) == pytest.approx(sigma, rel=0.03)
    lag = int(tau / dt)
    r = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert r == pytest.approx(np.exp(-1.0), abs=0.03)
    # paper Eq. 16: per-step driving variance 2 B^2 dt / Tc to first order
    phi = np.exp(-dt / tau)
    assert sigma ** 2 * (1 - phi ** 2) == pytest.approx(2 * sigma ** 2 * dt / tau, rel=0.03)


def test_white_noise_per_sample_sigma():
    rate = 200.0
    n = 200_000
    g = IMU_GRADES["tactical"]
    acc, _gyr, err = corrupt_imu(np.zeros((n, 3)), np.zeros((n, 3)), rate, g, np.random.default_rng(1))
    noise = acc - err.accel_bias_mps2
    assert np.std(noise, axis=0) == pytest.approx(np.array(g.accel_noise_density) * np.sqrt(rate), rel=0.02)


def test_zero_noise_is_truth():
    f = np.random.default_rng(0).normal(size=(100, 3))
    w = np.random.default_rng(1).normal(size=(100, 3))
    a, g, _ = corrupt_imu(f, w, 100.0, "mti", np.random.default_rng(2), zero_noise=True)
    assert np.array_equal(a, f) and np.array_equal(g, w)


def _exp_so3(phi):
    th = np.linalg.norm(phi)
    k = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + np.sin(th) / th * k + (1 - np.cos(th)) / th ** 2 * (k @ k)


def test_campaign_imu_integrates_to_truth(tmp_path):
    """Strapdown integration of the zero-noise imu.csv (read back) in the fixed ENU frame, with gravity g and
    Earth rate / Coriolis, follows the truth trajectory."""
    res = run_campaign("suburban", seed=3, duration_s=120.0, zero_noise=True)
    files = write_campaign(res, tmp_path)
    imu = read_imu(files.imu)
    tr = res.traj
    assert np.allclose(imu.t_gps_s, tr.t_gps_s)
    lat = ecef_to_geodetic(tr.origin_ecef_m)[0]
    w_ie = 7.2921151467e-5 * np.array([0.0, np.cos(lat), np.sin(lat)])
    g_n = np.array([0.0, 0.0, -tr.gravity_mps2])
    dt = 0.01
    R = tr.nav_R_body[0].copy()
    v = tr.vel_imu_enu_mps[0].copy()
    p = tr.pos_imu_enu_m[0].copy()
    a_prev = R @ imu.accel_mps2[0] + g_n - np.cross(2 * w_ie, v)
    for k in range(len(imu.t_gps_s) - 1):
        w0 = imu.gyro_radps[k] - R.T @ w_ie
        w1 = imu.gyro_radps[k + 1] - R.T @ w_ie
        R_new = R @ _exp_so3((w0 + w1) / 2 * dt)
        # velocity: trapezoid with a predictor for the Coriolis term
        v_pred = v + a_prev * dt
        a_new = R_new @ imu.accel_mps2[k + 1] + g_n - np.cross(2 * w_ie, v_pred)
        v_new = v + (a_prev + a_new) / 2 * dt
        p = p + (v + v_new) / 2 * dt
        R, v, a_prev = R_new, v_new, a_new
    assert np.linalg.norm(p - tr.pos_imu_enu_m[-1]) < 0.05
    assert np.linalg.norm(v - tr.vel_imu_enu_mps[-1]) < 2e-3
    dR = Rotation.from_matrix(R.T @ tr.nav_R_body[-1]).magnitude()
    assert dR < 1e-4
    assert tr.distance_m[-1] > 300.0  # it did drive


@pytest.mark.slow
def test_static_campaign_2h_allan(tmp_path):
    """The ``static`` scenario for 2 h: imu.csv read back gives Table 1's N and B within 15 % (slow)."""
    from fgo_nav.sim.campaign import simulate_campaign

    files = simulate_campaign(tmp_path, "static", seed=0, duration_s=7200.0)
    imu = read_imu(files.imu)
    rate, dur = 100.0, 7200.0
    for x, n_true, b_true in _axes(imu.accel_mps2 - imu.accel_mps2.mean(0), imu.gyro_radps - imu.gyro_radps.mean(0)):
        tau, ad = _adev(x, rate, dur / 10)
        white = tau <= 1.0
        n_est = np.exp(np.mean(np.log(ad[white] * np.sqrt(tau[white]))))

        def floor_resid(q, tau=tau, ad=ad):
            return np.sqrt(dur / tau) * (0.5 * np.log(np.exp(2 * q[0]) / tau + (0.664 * np.exp(q[1])) ** 2)
                                         - np.log(ad))

        b_est = np.exp(least_squares(floor_resid, np.log([n_est, ad.min() / 0.664])).x[1])
        assert abs(n_est / n_true - 1) < 0.15, (n_est, n_true)
        assert abs(b_est / b_true - 1) < 0.15, (b_est, b_true)
