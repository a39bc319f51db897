"""INS mechanisation and error-state model (fgo_nav.estimators.ins, issue 7)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fgo_nav.estimators import ins
from fgo_nav.frames import rpy_to_nav_R_body
from fgo_nav.gnss.geodesy import geodetic_to_ecef

ORIGIN = np.asarray(geodetic_to_ecef(np.radians(35.17), np.radians(136.9), 50.0), float)


def test_quaternion_helpers_match_gtsam():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3) * 0.3
        qa, qb = ins.quat_from_rotvec(a), ins.quat_from_rotvec(b)
        r = ins.quat_to_dcm(ins.quat_mul(qa, qb))
        ref = gtsam.Rot3.Expmap(a).matrix() @ gtsam.Rot3.Expmap(b).matrix()
        assert np.allclose(r, ref, atol=1e-12)
        q = ins.dcm_to_quat(ref)
        assert np.allclose(ins.quat_to_dcm(q), ref, atol=1e-12)
    # prefix products equal the sequential ones
    qs = ins.quat_from_rotvec(rng.normal(size=(37, 3)) * 0.1)
    pre = ins._prefix_quat_products(qs)
    acc = np.array([1.0, 0, 0, 0])
    for k in range(37):
        acc = ins.quat_mul(acc, qs[k])
        assert np.allclose(pre[k], acc, atol=1e-12)


def _synthetic_imu(earth: ins.EarthModel, n: int = 501, rate_hz: float = 100.0):
    """Exact IMU of a constant-rate turn with constant forward acceleration in the flat Earth model."""
    dt = 1.0 / rate_hz
    t = np.arange(n) * dt
    yaw_rate, acc_fwd, v0 = 0.2, 0.8, 5.0
    w_ie, _, g_n, _ = earth.rates(ORIGIN, np.zeros(3))
    r0 = rpy_to_nav_R_body(0.0, 0.0, 0.3)
    # body rate w.r.t. nav: yaw about nav Up = -z body (FRD), level vehicle
    w_nb = np.array([0.0, 0.0, -yaw_rate])
    rs = np.array([r0 @ gtsam.Rot3.Expmap(w_nb * tk).matrix() for tk in t])
    v_b = np.column_stack([v0 + acc_fwd * t, np.zeros(n), np.zeros(n)])
    a_b = np.cross(w_nb, v_b) + np.array([acc_fwd, 0.0, 0.0])
    v_n = np.einsum("nij,nj->ni", rs, v_b)
    f_b = a_b + np.einsum("nji,j->ni", rs, -g_n) + np.einsum("nji,nj->ni", rs, np.cross(2 * w_ie, v_n))
    gyro = w_nb + np.einsum("nji,j->ni", rs, w_ie)
    # exact position by dense integration (analytic velocity, fine Simpson rule)
    fine = 20
    tf = np.arange((n - 1) * fine + 1) * dt / fine
    rf = np.array([r0 @ gtsam.Rot3.Expmap(w_nb * tk).matrix() for tk in tf])
    vf = np.einsum("nij,nj->ni", rf, np.column_stack([v0 + acc_fwd * tf, 0 * tf, 0 * tf]))
    pos_end = (vf[0] + vf[-1] + 4 * vf[1:-1:2].sum(0) + 2 * vf[2:-1:2].sum(0)) * (dt / fine) / 3
    return t, f_b, gyro, rs, v_n, pos_end


def test_free_inertial_matches_exact_trajectory_flat_earth():
    earth = ins.EarthModel("flat", ORIGIN)
    t, f_b, gyro, rs, v_n, pos_end = _synthetic_imu(earth)
    st = ins.InsState(ORIGIN.copy(), v_n[0].copy(), ins.dcm_to_quat(rs[0]))
    for k in range(5):
        ins.propagate(st, t, f_b, gyro, t[0] + k, t[0] + k + 1.0, earth, ins.InsNoise())
    r_en = earth.ecef_R_nav(ORIGIN)
    # 5 s of a 0.2 rad/s turn while accelerating: position to 0.1 mm, velocity to 0.01 mm/s, attitude 1 urad
    assert np.linalg.norm(r_en.T @ (st.pos_ecef_m - ORIGIN) - pos_end) < 1e-4
    assert np.linalg.norm(st.vel_nav_mps - v_n[-1]) < 1e-5
    d = gtsam.Rot3.Logmap(gtsam.Rot3(st.nav_R_body @ rs[-1].T))
    assert np.linalg.norm(d) < 1e-6


def test_sample_hold_is_worse_than_interpolation():
    """Instantaneous samples: the zero-order hold lags half a sample; the default interpolation does not."""
    earth = ins.EarthModel("flat", ORIGIN)
    t, f_b, gyro, rs, v_n, pos_end = _synthetic_imu(earth)
    errs = {}
    for interp in ("linear", "hold"):
        st = ins.InsState(ORIGIN.copy(), v_n[0].copy(), ins.dcm_to_quat(rs[0]))
        ins.propagate(st, t, f_b, gyro, 0.0, 5.0, earth, ins.InsNoise(), interp=interp)
        errs[interp] = np.linalg.norm(st.vel_nav_mps - v_n[-1])
    assert errs["linear"] < 0.05 * errs["hold"]


def test_wgs84_static_level_imu_stays_put():
    """At rest the accelerometers measure the normal gravity and the gyros the Earth rate: no drift."""
    earth = ins.EarthModel("wgs84")
    lat = np.radians(35.17)
    g = ins.normal_gravity_mps2(lat, 50.0)
    r = rpy_to_nav_R_body(0.01, -0.02, 1.0)
    w_ie = earth.rates(ORIGIN, np.zeros(3))[0]
    n = 1001
    t = np.arange(n) * 0.01
    f_b = np.tile(r.T @ np.array([0.0, 0.0, g]), (n, 1))
    gyro = np.tile(r.T @ w_ie, (n, 1))
    st = ins.InsState(ORIGIN.copy(), np.zeros(3), ins.dcm_to_quat(r))
    ins.propagate(st, t, f_b, gyro, 0.0, 10.0, earth, ins.InsNoise())
    assert np.linalg.norm(st.pos_ecef_m - ORIGIN) < 1e-4
    assert np.linalg.norm(st.vel_nav_mps) < 1e-5
    assert np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(st.nav_R_body @ r.T))) < 1e-8


def test_wgs84_transport_rate_keeps_level_flight_level():
    """Driving east at constant speed on the ellipsoid: the local-level frame rotates (transport rate); a
    level IMU whose gyros see w_ie + w_en stays level and at constant height."""
    earth = ins.EarthModel("wgs84")
    speed = 30.0
    lat, lon, h = np.radians(35.17), np.radians(136.9), 50.0
    rm, rn = ins.radii_m(lat)
    n = 2001
    dt = 0.01
    t = np.arange(n) * dt
    lons = lon + speed / ((rn + h) * np.cos(lat)) * t
    pos = np.array([geodetic_to_ecef(lat, lo, h) for lo in lons])
    v_n = np.array([speed, 0.0, 0.0])
    w_ie, w_en, g_n, _ = earth.rates(pos[0], v_n)
    r = rpy_to_nav_R_body(0.0, 0.0, np.pi / 2)         # heading east
    # specific force: -g plus the centripetal/Coriolis terms of the moving local frame
    f_n = -g_n + np.cross(2 * w_ie + w_en, v_n)
    f_b = np.tile(r.T @ f_n, (n, 1))
    gyro = np.tile(r.T @ (w_ie + w_en), (n, 1))
    st = ins.InsState(pos[0].copy(), v_n.copy(), ins.dcm_to_quat(r))
    for k in range(20):
        ins.propagate(st, t, f_b, gyro, k * 1.0, (k + 1) * 1.0, earth, ins.InsNoise())
    assert np.linalg.norm(st.pos_ecef_m - pos[-1]) < 0.02           # 600 m travelled
    assert np.linalg.norm(st.vel_nav_mps - v_n) < 2e-3
    from fgo_nav.frames import nav_R_body_to_rpy

    rpy = nav_R_body_to_rpy(st.nav_R_body)
    assert abs(rpy[0]) < 1e-5 and abs(rpy[1]) < 1e-5


@pytest.mark.parametrize("kind", ["flat", "wgs84"])
def test_error_state_transition_matches_perturbed_mechanisation(kind):
    """Phi of propagate() against finite differences of the mechanisation itself (module sign convention)."""
    earth = ins.EarthModel(kind, ORIGIN)
    t, f_b, gyro, rs, v_n, _ = _synthetic_imu(earth)
    st0 = ins.InsState(ORIGIN + np.array([100.0, 50.0, 20.0]), v_n[0] + np.array([0.0, 0.0, 0.3]),
                       ins.dcm_to_quat(rs[0]))
    ref = st0.copy()
    pr = ins.propagate(ref, t, f_b, gyro, 0.0, 1.0, earth, ins.InsNoise())

    def diff(a, b):
        r = earth.ecef_R_nav(b.pos_ecef_m)
        d = np.zeros(ins.INS_DIM)
        d[ins.IP] = r.T @ (a.pos_ecef_m - b.pos_ecef_m)
        d[ins.IV] = a.vel_nav_mps - b.vel_nav_mps
        d[ins.IA] = gtsam.Rot3.Logmap(gtsam.Rot3(a.nav_R_body @ b.nav_R_body.T))
        d[ins.IBA] = a.accel_bias_mps2 - b.accel_bias_mps2
        d[ins.IBG] = a.gyro_bias_radps - b.gyro_bias_radps
        d[ins.ISA] = a.accel_scale - b.accel_scale
        d[ins.ISG] = a.gyro_scale - b.gyro_scale
        return d

    steps = [1e-2] * 6 + [1e-4] * 3 + [1e-4] * 3 + [1e-6] * 3 + [1e-4] * 6
    for comp in range(ins.INS_DIM):
        s2 = st0.copy()
        d0 = np.zeros(ins.INS_DIM)
        d0[comp] = steps[comp]
        s2.apply_correction(d0, earth)
        ins.propagate(s2, t, f_b, gyro, 0.0, 1.0, earth, ins.InsNoise())
        num = diff(s2, ref) / steps[comp]
        ana = pr.phi[:, comp]
        assert np.allclose(num, ana, atol=0.02 * max(1e-3, np.max(np.abs(ana)))), (comp, num, ana)


def test_process_noise_matches_paper_random_walk():
    """Over 1 s of a static level IMU the velocity variance is N^2 dt per axis (Eq. 17-18) and the
    position-velocity coupling 1/3, 1/2 of Eq. 20; biases grow by 2 B^2 / tau dt (Eq. 16)."""
    earth = ins.EarthModel("flat", ORIGIN)
    n = 101
    t = np.arange(n) * 0.01
    g = earth.rates(ORIGIN, np.zeros(3))[2]
    f_b = np.tile(ins.quat_to_dcm(np.array([1.0, 0, 0, 0])).T @ -g, (n, 1))
    st = ins.InsState(ORIGIN.copy(), np.zeros(3), np.array([1.0, 0, 0, 0]))
    noise = ins.InsNoise()
    pr = ins.propagate(st, t, f_b, np.zeros((n, 3)), 0.0, 1.0, earth, noise, substep_s=1.0)
    na = np.square(noise.accel_n)
    assert np.allclose(np.diag(pr.q)[3:6], na, rtol=1e-6)
    assert np.allclose(np.diag(pr.q)[0:3], na / 3.0, rtol=1e-6)
    assert np.allclose(np.diag(pr.q[0:3, 3:6]), na / 2.0, rtol=1e-6)
    assert np.allclose(np.diag(pr.q)[9:12], 2 * np.square(noise.accel_b) / noise.tau_s, rtol=1e-6)
