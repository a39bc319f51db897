"""Tightly coupled EKF (fgo_nav.estimators.ekf, issue 7): key mapping, zero-noise tracking, slip ties,
slip-detector prediction and NEES consistency on simulations."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from factors import gnss as fg
from factors import vehicle as fv
from fgo_nav.config import load_config
from fgo_nav.errors import ConfigError
from fgo_nav.estimators import ekf, ins
from fgo_nav.estimators.graph import B, C, D, V, X, EpochKeys, GraphParams, LliSlipSource
from fgo_nav.frames import ecef_R_enu, ecef_T_nav_pose, rpy_to_nav_R_body
from fgo_nav.gnss.geodesy import ecef_to_enu, ecef_to_enu_rotation, ecef_to_geodetic
from fgo_nav.pipeline import load_campaign, spp_params
from fgo_nav.records import ARC_CONTINUE, SlipDecision


@pytest.fixture(scope="module")
def zero_noise(tmp_path_factory):
    from fgo_nav.sim.campaign import simulate_campaign

    d = tmp_path_factory.mktemp("ekf0")
    files = simulate_campaign(d, scenario="suburban", seed=3, duration_s=70.0, zero_noise=True)
    camp = load_campaign(load_config(files.config), need_imu=True)
    from fgo_nav.estimators.spp import solve_dgnss

    return camp, solve_dgnss(camp.epochs, spp_params(camp.cfg))


def _params(camp, **kw) -> GraphParams:
    return GraphParams(lever_arm_body_m=tuple(camp.cfg.imu.lever_arm_body_m), **kw)


def _enu_errors(sol, ref):
    truth = np.stack([np.interp(sol.t_gps_s, ref.t_gps_s, ref.pos_ecef_m[:, i]) for i in range(3)], 1)
    return np.array([ecef_to_enu(p, q) for p, q in zip(sol.pos_ecef_m, truth)])


# --------------------------------------------------------------------------------------------------
class _FakeBuilder:
    def __init__(self, origin):
        self.origin = origin
        self.R_en = ecef_R_enu(origin)
        self.use_imu = True


@pytest.mark.parametrize("earth_kind", ["flat", "wgs84"])
def test_linearised_factor_rows_map_onto_the_error_state(earth_kind):
    """H from factor.linearize() mapped to (dp, dv, phi, b_a, b_g) equals finite differences of the whitened
    errors when the error is fed back through the filter's own correction, and r = -whitened error."""
    origin = np.array([-3811174.78, 3566434.28, 3653328.97])
    b = _FakeBuilder(origin)
    p = GraphParams(lever_arm_body_m=(0.5, 0.2, -1.2))
    f = ekf._Filter(p, ekf.EkfParams(), b)
    f.earth = ins.EarthModel(earth_kind, origin)
    pos = origin + b.R_en @ np.array([800.0, -300.0, 5.0])
    f.ins = ins.InsState(pos, np.array([10.0, 3.0, 0.5]), ins.dcm_to_quat(rpy_to_nav_R_body(0.05, -0.03, 1.2)),
                         np.array([0.01, -0.02, 0.03]), np.array([1e-3, 2e-3, -1e-3]))
    f.P = np.eye(f.n_core)
    f.omega_b = np.array([0.01, 0.02, 0.3])
    keys = EpochKeys(0, 0.0, X(0), V(0), C(0), D(0), B(0), None, True)
    o_key = gtsam.symbol("O", 0)
    f.add_state(o_key, 0.3, 1.0)
    geom = fg.Geometry(ecef_T_nav_pose(origin), np.asarray(p.lever_arm_body_m))
    sat = pos + np.array([1.2e7, -8e6, 1.9e7])
    facs = [fg.code_factor(geom, keys.x, keys.c, 2.3e7, sat, pos, 0.5),
            fg.doppler_factor(geom, keys.x, keys.v, o_key, keys.d, 100.0, 0.19, sat, np.array([1000.0, 2000, -500]),
                              0.0, pos, np.zeros(3), f.omega_b, 1.0, 0.1),
            fv.nhc_factor(keys.x, keys.v, 0.1, 0.2),
            fv.zupt_factor(keys.v, 0.1),
            fv.zaru_factor(keys.b, np.array([1e-3, 0, 0]), (1e-3, 1e-3, 1e-3))]
    f.val[f.ic], f.val[f.id] = 1234.5, -3.25          # non-zero clock: the one-graph path must account for it
    vals = f.values(keys)
    H, r = f.map_rows(keys, [fa.linearize(vals) for fa in facs])
    e0 = np.concatenate([fa.whitenedError(vals) for fa in facs])
    assert np.allclose(r, -e0)
    # one linear system for all factors: the same rows, with the scalars at their values ...
    h1, r1 = f.linear_system(keys, facs, exact_scalars=True)
    assert np.allclose(h1, H, rtol=1e-9, atol=1e-9) and np.allclose(r1, r, rtol=1e-9, atol=1e-7)
    # ... and with the scalars left at zero and the (exactly linear) GNSS innovation corrected
    h2, r2 = f.linear_system(keys, facs[:2])
    assert np.allclose(h2, H[:2], rtol=1e-9, atol=1e-9) and np.allclose(r2, r[:2], rtol=1e-9, atol=1e-6)
    cols = list(range(15)) + [f.ic, f.id, f.extra[o_key]]
    for comp in cols:
        d = np.zeros(f.n)
        d[comp] = 1e-4 if comp < 9 else (1e-6 if comp < 15 else 1e-2)
        g = ekf._Filter(p, ekf.EkfParams(), b)
        g.earth, g.ins, g.omega_b = f.earth, f.ins.copy(), f.omega_b
        g.val, g.extra = f.val.copy(), dict(f.extra)
        g.feedback(d)
        e1 = np.concatenate([fa.whitenedError(g.values(keys)) for fa in facs])
        num = (e1 - e0) / d[comp]
        assert np.allclose(num, H[:, comp], atol=1e-3 * max(1.0, np.max(np.abs(H[:, comp])))), comp


# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["float-rtk", "float-rtk-ins"])
def test_zero_noise_phase_modes_track_truth_within_1cm(zero_noise, mode):
    camp, init = zero_noise
    sol = ekf.solve_ekf(camp.epochs, camp.imu, _params(camp), mode, init=init)
    assert sol.solver == "ekf" and sol.mode == mode
    e = _enu_errors(sol, camp.reference)
    assert np.max(np.hypot(e[:, 0], e[:, 1])) < 0.01
    assert np.max(np.abs(e[:, 2])) < 0.01
    assert np.all(sol.quality == 2)
    assert np.all(sol.n_sats > 10)
    assert sol.epoch_latency_s is not None and np.all(np.isfinite(sol.epoch_latency_s))
    assert np.all(np.isfinite(sol.std_enu_m)) and np.all(sol.std_enu_m < 1.0)
    if mode == "float-rtk-ins":
        ref = camp.reference
        rpy_t = np.stack([np.interp(sol.t_gps_s, ref.t_gps_s, np.unwrap(ref.rpy_rad[:, i])) for i in range(3)], 1)
        d_rpy = (sol.rpy_rad - rpy_t + np.pi) % (2 * np.pi) - np.pi
        assert np.max(np.abs(d_rpy[:, :2])) < np.radians(0.05)
        v_t = np.stack([np.interp(sol.t_gps_s, ref.t_gps_s, ref.vel_enu_mps[:, i]) for i in range(3)], 1)
        assert np.max(np.abs(sol.vel_enu_mps - v_t)) < 0.01
        assert sol.stats["constraints"]["zupt"] > 0 and sol.stats["constraints"]["nhc"] > 0


@pytest.mark.parametrize("mode", ["gnss-ins", "dgnss", "standalone"])
def test_zero_noise_code_modes_track_truth_within_1cm(zero_noise, mode):
    """Code modes, with the filter told the simulated noise level (zero-noise data: 2 cm code, 5 mm/s
    Doppler); with the default 0.5 m code sigma the realised TCXO clock wander leaks a few cm into the
    vertical through the clock-height correlation (see the report)."""
    camp, init = zero_noise
    params = _params(camp, noise=fg.GnssNoise(code_sigma_m=0.02, doppler_sigma_mps=0.005),
                     standalone_code_sigma_m=0.02)
    sol = ekf.solve_ekf(camp.epochs, camp.imu, params, mode, init=init)
    e = _enu_errors(sol, camp.reference)
    assert np.max(np.hypot(e[:, 0], e[:, 1])) < 0.01
    assert np.max(np.abs(e[:, 2])) < 0.01
    assert np.all(sol.quality == (5 if mode == "standalone" else 4))


def test_invalid_mode_and_missing_imu_raise(zero_noise):
    camp, init = zero_noise
    with pytest.raises(ConfigError):
        ekf.solve_ekf(camp.epochs, camp.imu, _params(camp), "fixed-rtk")
    with pytest.raises(ConfigError):
        ekf.solve_ekf(camp.epochs, None, _params(camp), "gnss-ins")


# --------------------------------------------------------------------------------------------------
def _target_channel(camp):
    """A GPS channel with phase at every epoch that is not the highest (reference) one."""
    e0 = camp.epochs[0]
    ok = [j for j in range(e0.n) if e0.systems[j] == "G" and np.isfinite(e0.phase_cyc[j]) and
          e0.el_rad[j] > np.radians(25)]
    ok = sorted(ok, key=lambda j: e0.el_rad[j])
    for j in ok:
        ch = (e0.sats[j], str(e0.bands[j]))
        if all(ch in zip(e.sats, map(str, e.bands)) for e in camp.epochs):
            return ch
    pytest.skip("no GPS channel tracked over the whole campaign")


class _RecordingSource:
    """3-argument slip source: LLI rule plus a repaired slip on one channel at one epoch; records predictions."""

    def __init__(self, ch, k_slip, slip_cycles):
        self.lli = LliSlipSource()
        self.ch, self.k_slip, self.slip = ch, k_slip, slip_cycles
        self.k = -1
        self.predictions = []

    def __call__(self, epoch, prediction, rover_pos_ecef_m):
        self.k += 1
        self.predictions.append((epoch.t_gps_s, prediction, None if rover_pos_ecef_m is None else
                                 np.array(rover_pos_ecef_m)))
        out = self.lli(epoch, prediction)
        if self.k == self.k_slip and self.ch in out and out[self.ch].action == ARC_CONTINUE:
            out[self.ch] = SlipDecision(ARC_CONTINUE, float(self.slip), 1e-8, detected=True, repaired_integer=True)
        return out


def _with_slip(epochs, ch, k_slip, cycles):
    out = []
    for k, e in enumerate(epochs):
        if k >= k_slip:
            j = [i for i in range(e.n) if (e.sats[i], str(e.bands[i])) == ch][0]
            ph = np.array(e.phase_cyc, float)
            ph[j] += cycles
            e = dataclasses.replace(e, phase_cyc=ph)
        out.append(e)
    return out


def test_repaired_slip_tie_keeps_the_arc_and_the_prediction_reaches_the_detector(zero_noise):
    camp, init = zero_noise
    ch = _target_channel(camp)
    k_slip = 40
    epochs = _with_slip(camp.epochs, ch, k_slip, 7.0)
    src = _RecordingSource(ch, k_slip, 7.0)
    sol = ekf.solve_ekf(epochs, camp.imu, _params(camp), "float-rtk-ins", init=init, slip_source=src)
    e = _enu_errors(sol, camp.reference)
    assert np.max(np.abs(e)) < 0.01
    rej = [r for r in sol.stats["fde_rejections"] if r["sat"] == ch[0] and r["t_gps_s"] >= epochs[k_slip].t_gps_s]
    assert rej == []
    # the same jump told as "no slip": the innovation test has to reject that channel
    src0 = _RecordingSource(ch, k_slip, 0.0)
    sol0 = ekf.solve_ekf(epochs, camp.imu, _params(camp), "float-rtk-ins", init=init, slip_source=src0)
    rej0 = [r for r in sol0.stats["fde_rejections"] if r["sat"] == ch[0] and r["t_gps_s"] >= epochs[k_slip].t_gps_s]
    assert len(rej0) >= 1
    # the INS prediction handed to the detector: antenna displacement within its covariance (+1 cm)
    ref = camp.reference
    for (t, pred, rover), t_prev in zip(src.predictions[1:], [p[0] for p in src.predictions[:-1]]):
        assert pred is not None and rover is not None
        p1 = np.array([np.interp(t, ref.t_gps_s, ref.pos_ecef_m[:, i]) for i in range(3)])
        p0 = np.array([np.interp(t_prev, ref.t_gps_s, ref.pos_ecef_m[:, i]) for i in range(3)])
        err = np.linalg.norm(pred.delta_pos_ecef_m - (p1 - p0))
        assert err < 3.0 * np.sqrt(np.trace(pred.cov_delta_pos_m2)) + 0.01
        assert np.linalg.norm(rover - p1) < 0.05
        assert pred.var_delta_clock_m2 is not None and pred.var_delta_clock_m2 > 0


# --------------------------------------------------------------------------------------------------
def test_nees_of_position_and_velocity_is_consistent_on_a_noisy_simulation(tmp_path):
    """Seeded noisy open-sky drive, float-rtk-ins: the 6-dof NEES of IMU position and velocity lies inside its
    two-sided 95 % chi-square interval for at least 90 % of the epochs (after 10 s of start-up).

    GLONASS is left out: its code inter-channel biases are simulated as arbitrary per-frequency offsets that the
    shared linear ICB model (tie sigma 0.5 m) does not describe (with GLONASS: 84 % on a 300 s run).
    """
    from fgo_nav.estimators.spp import solve_dgnss
    from fgo_nav.sim.campaign import simulate_campaign

    files = simulate_campaign(tmp_path, scenario="open-sky", seed=11, duration_s=240.0)
    camp = load_campaign(load_config(files.config), need_imu=True)
    init = solve_dgnss(camp.epochs, spp_params(camp.cfg))
    params = _params(camp, systems=("G", "E", "C", "J"))
    sol = ekf.solve_ekf(camp.epochs, camp.imu, params, "float-rtk-ins", init=init,
                        ekf_params=ekf.EkfParams(keep_covariance=True))
    tr = np.genfromtxt(files.truth, delimiter=",", names=True)
    t = sol.t_gps_s
    pos_t = np.stack([np.interp(t, tr["t_gps_s"], tr[k]) for k in ("imu_x_ecef_m", "imu_y_ecef_m", "imu_z_ecef_m")], 1)
    vel_t = np.stack([np.interp(t, tr["t_gps_s"], tr[k]) for k in ("imu_vel_e_mps", "imu_vel_n_mps",
                                                                     "imu_vel_u_mps")], 1)
    # the simulator's velocities are in its fixed ENU frame at the origin; the filter's in the local one
    o = np.asarray(camp.cfg.simulation["nav_origin_ecef_m"], float)
    lat0, lon0, _ = ecef_to_geodetic(o)
    r0 = ecef_to_enu_rotation(lat0, lon0)
    nees = []
    for i in range(10, len(t)):
        lat, lon, _ = ecef_to_geodetic(sol.stats["imu_pos_ecef_m"][i])
        r = ecef_to_enu_rotation(lat, lon)
        err = np.r_[r @ (pos_t[i] - sol.stats["imu_pos_ecef_m"][i]), r @ r0.T @ vel_t[i] - sol.stats["imu_vel_enu_mps"][i]]
        nees.append(err @ np.linalg.solve(sol.stats["cov_pv_enu"][i], err))
    nees = np.array(nees)
    inside = (nees >= chi2.ppf(0.025, 6)) & (nees <= chi2.ppf(0.975, 6))
    print("NEES inside fraction", inside.mean(), "mean", nees.mean())
    assert inside.mean() >= 0.90, (inside.mean(), nees.mean())


def test_imu_gap_and_gnss_outage_are_bridged(zero_noise):
    """3 s without IMU samples (constant-velocity dead reckoning) and 10 s without GNSS (INS only, quality 6)."""
    from fgo_nav.records import ImuData

    camp, init = zero_noise
    imu, t0 = camp.imu, camp.epochs[0].t_gps_s
    keep = ~((imu.t_gps_s > t0 + 45.5) & (imu.t_gps_s < t0 + 48.5))
    imu_gap = ImuData(imu.t_gps_s[keep], imu.accel_mps2[keep], imu.gyro_radps[keep])
    epochs = []
    for k, e in enumerate(camp.epochs):
        if 52 <= k < 62:
            nan = np.full(e.n, np.nan)
            e = dataclasses.replace(e, code_m=nan, phase_cyc=nan.copy(), doppler_hz=nan.copy())
        epochs.append(e)
    sol = ekf.solve_ekf(epochs, imu_gap, _params(camp), "float-rtk-ins", init=init)
    e = _enu_errors(sol, camp.reference)
    assert np.all(sol.quality[52:62] == 6) and np.all(sol.n_sats[52:62] == 0)
    assert np.max(np.linalg.norm(e[40:62], axis=1)) < 0.05
    assert np.max(np.linalg.norm(e[67:], axis=1)) < 0.01
    # the outage shows in the reported uncertainty
    assert sol.std_enu_m[61, 0] > 3 * sol.std_enu_m[51, 0]


def test_receiver_clock_jump_restarts_the_clock_state(zero_noise):
    """A 1 ms rover clock reset (code and phase jump by c x 1 ms) is caught by the median code innovation."""
    camp, init = zero_noise
    jump_s = 1e-3
    epochs = []
    for k, e in enumerate(camp.epochs):
        if k >= 30:
            lam = np.asarray(e.wavelength_m, float)
            e = dataclasses.replace(e, code_m=np.asarray(e.code_m, float) + 299792458.0 * jump_s,
                                    phase_cyc=np.asarray(e.phase_cyc, float) + 299792458.0 * jump_s / lam)
        epochs.append(e)
    sol = ekf.solve_ekf(epochs, None, _params(camp), "float-rtk", init=init)
    assert sol.stats["constraints"]["clock_resets"] == 1
    e = _enu_errors(sol, camp.reference)
    assert np.max(np.abs(e)) < 0.01
    assert abs((sol.clock_m[31] - sol.clock_m[29]) - 299792458.0 * jump_s) < 50.0


def test_pipeline_solve_with_the_ekf_solver(zero_noise):
    """``pipeline.solve(camp, mode, "ekf")`` (config-driven parameters and the configured slip detector)."""
    from fgo_nav import pipeline

    camp, _ = zero_noise
    rows = []
    sol = pipeline.solve(camp, "float-rtk", "ekf", on_epoch=lambda i, row: rows.append(i))
    assert sol.solver == "ekf" and len(rows) == len(camp.epochs)
    e = _enu_errors(sol, camp.reference)
    assert np.max(np.abs(e)) < 0.01


def test_one_graph_linearisation_equals_the_per_factor_path_on_every_epoch(zero_noise, monkeypatch):
    """Through a whole float-rtk-ins run (code, Doppler, DD phase with ambiguities, ISB, O): the zero-scalar one-
    graph system equals per-factor ``linearize`` at the full state, epoch by epoch."""
    camp, init = zero_noise
    orig = ekf._Filter.linear_system
    checked = []

    def both(self, keys, factors, exact_scalars=False):
        h, r = orig(self, keys, factors, exact_scalars)
        if factors and not exact_scalars:
            vals = self.values(keys)
            h0, r0 = self.map_rows(keys, [f.linearize(vals) for f in factors])
            assert np.allclose(h, h0, rtol=1e-9, atol=1e-9)
            assert np.allclose(r, r0, rtol=1e-9, atol=1e-6), np.max(np.abs(r - r0))
            checked.append(len(factors))
        return h, r

    monkeypatch.setattr(ekf._Filter, "linear_system", both)
    ekf.solve_ekf(camp.epochs[:25], camp.imu, _params(camp), "float-rtk-ins", init=init)
    # every epoch's GNSS system (tens of rows) and the vehicle-constraint updates (one factor each)
    assert sum(n > 10 for n in checked) >= 24 and any(n == 1 for n in checked)


def test_innovation_test_makes_the_same_decisions_as_the_fde_module():
    from fgo_nav.estimators import fde

    rng = np.random.default_rng(4)
    n_rej = 0
    for trial in range(40):
        m, n = int(rng.integers(3, 40)), int(rng.integers(4, 30))
        a = rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.3)
        l = rng.normal(size=(n, n)) * 0.3
        p = l @ l.T + np.eye(n) * 0.01
        r = rng.normal(size=m) * np.sqrt(np.diag(a @ p @ a.T) + 1.0)
        bad = rng.random(m) < 0.15
        r[bad] += rng.choice([-1, 1], bad.sum()) * rng.uniform(4, 30, bad.sum())
        got = ekf.innovation_test(a, r, p, 0.2, 0.03, min_keep=2)
        assert got == fde.innovation_test(a, r, p, 0.2, 0.03, min_keep=2), trial
        n_rej += len(got)
    assert n_rej > 20


def test_ekf_path_reports_cycle_slips_like_the_graph_path(zero_noise):
    """``cycle_slips`` / ``cs_free_rate`` in the EKF's stats (metrics.json), scored against events.csv, and the
    detector got the filter's rover position (three-argument call through the pipeline's recorder)."""
    from fgo_nav import pipeline

    camp, _ = zero_noise
    seen = []
    orig = pipeline._SlipRecorder.__call__

    def spy(self, epoch, prediction=None, *args):
        seen.append((prediction is not None, len(args) == 1 and args[0] is not None))
        return orig(self, epoch, prediction, *args)

    pipeline._SlipRecorder.__call__ = spy
    try:
        sol = pipeline.solve(camp, "float-rtk-ins", "ekf")
    finally:
        pipeline._SlipRecorder.__call__ = orig
    cs = sol.stats["cycle_slips"]
    for k in ("injected", "detected", "missed", "false_alarms", "satellite_epochs", "repaired_exact",
              "epochs_with_slips"):
        assert k in cs, k
    assert cs["injected"] > 0 and cs["satellite_epochs"] > 100
    assert cs["detected"] + cs["missed"] == cs["injected"]
    assert sol.stats["cs_free_rate"]
    assert len(seen) == len(camp.epochs) and all(b for a, b in seen[1:]) and all(a for a, b in seen[1:])
    assert "cycle_slips" not in pipeline.solve(camp, "gnss-ins", "ekf").stats


def test_nhc_rate_rows_in_chunks_equal_the_per_interval_rows(zero_noise):
    """The filter's chunked :func:`factors.vehicle.nhc_rate_samples` (one call for the coming intervals) gives the
    rows of the one-interval call, keeps an outage-length interval out of a chunk, and recomputes when the gyro
    bias estimate moves."""
    camp, _ = zero_noise
    t = np.array([e.t_gps_s for e in camp.epochs], float)
    t = np.r_[t[:20], t[20] + 12.0, t[21:30] + 12.0]           # a 13 s interval (an outage) at index 20
    cache = fv.NhcRateCache(camp.imu, 10.0, chunk=16)
    cache.t_epochs = t
    bias = np.r_[0.01, -0.02, 0.005, 1e-3, -2e-3, 5e-4]
    for k in list(range(1, 25)):
        got = cache.get(t[k - 1], t[k], bias)
        ref = fv.nhc_rate_samples(camp.imu, [t[k - 1]], [t[k]], 10.0, bias)[0]
        for name in ("tau_s", "Q", "P", "U", "G", "omega_radps"):
            assert np.allclose(getattr(got, name), getattr(ref, name), rtol=1e-12, atol=1e-12), (k, name)
    assert cache.n_computed == 4          # [1, 17), [17, 20), the outage alone, then [21, ...)
    cache.get(t[24], t[25], bias + np.r_[0, 0, 0, 2e-3, 0, 0])
    assert cache.n_computed == 5
