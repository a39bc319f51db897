"""The IMU synthesised along a reference trajectory, and the graph's IMU integration, are consistent.

Issue #4 (ucr with a synthesised IMU): the IMU has to follow the antenna path at carrier-phase precision, and the
graph's preintegration has to reproduce an error-free IMU, or float-rtk-ins cannot beat float-rtk.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

import factors.motion as fm
from fgo_nav.records import Trajectory
from fgo_nav.sim.campaign import imu_along_reference
from fgo_nav.sim.trajectory import TrajectoryParams, generate_trajectory

ORIGIN = np.array([-2430550.69, -4703759.45, 3544971.765])   # ucr's first reference point


def _drive(duration_s=200.0, seed=3):
    params = TrajectoryParams(max_speed_mps=20.0, initial_stop_s=5.0, p_stop=0.1)
    return generate_trajectory(1.0e9, duration_s, 100.0, ORIGIN, params, np.random.default_rng(seed),
                               lever_arm_body_m=(0.0, 0.0, 0.0))


def _chain(params, t, acc, gyr, nav0, t0, t1, interp, step_s=1.0):
    """Integrate the IMU over [t0, t1] in 1 s preintegrations (the graph's epoch interval) from nav0."""
    nav = nav0
    ta = t0
    while ta < t1 - 1e-9:
        tb = min(ta + step_s, t1)
        pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
        fm.preintegrate(pim, t, acc, gyr, ta, tb, interp=interp)
        nav = pim.predict(nav, gtsam.imuBias.ConstantBias())
        ta = tb
    return nav


def _drift_30s(t, pos, vel, nav_R_body, acc, gyr, interp, starts_s):
    params = fm.imu_params(fm.ImuNoise(), ORIGIN, True)
    out = []
    for ts in starts_s:
        k0, k1 = int(np.searchsorted(t, t[0] + ts)), int(np.searchsorted(t, t[0] + ts + 30.0))
        nav0 = gtsam.NavState(gtsam.Rot3(nav_R_body[k0]), pos[k0], vel[k0])
        nav = _chain(params, t, acc, gyr, nav0, t[k0], t[k1], interp)
        d = nav.position() - pos[k1]
        out.append(float(np.hypot(d[0], d[1])))
    return np.array(out)


def test_preintegrate_linear_reproduces_an_error_free_imu():
    """Exact IMU signals of a simulated drive: 'linear' integrates them to < 2 cm in 30 s; 'hold' (half a
    sample of delay, GTSAM's start-of-segment attitude) drifts several times more."""
    tr = _drive()
    args = (tr.t_gps_s, tr.pos_imu_enu_m, tr.vel_imu_enu_mps, tr.nav_R_body, tr.specific_force_body_mps2,
            tr.gyro_body_radps)
    starts = np.arange(10.0, 160.0, 15.0)
    lin = _drift_30s(*args, "linear", starts)
    hold = _drift_30s(*args, "hold", starts)
    assert lin.max() < 0.02
    assert np.median(hold) > 3.0 * np.median(lin)
    assert hold.max() > 0.05


def test_preintegrate_linear_on_constant_signal_matches_hold():
    p = fm.imu_params(fm.ImuNoise(), ORIGIN, earth_rotation=False)
    t = 100.0 + np.arange(0, 2.0, 0.01)
    acc = np.tile([0.3, 0.0, -fm.local_gravity_mps2(ORIGIN)], (len(t), 1))
    gyr = np.zeros((len(t), 3))
    pims = {}
    for interp in ("hold", "linear"):
        pims[interp] = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias())
        assert fm.preintegrate(pims[interp], t, acc, gyr, 100.005, 101.005, interp=interp) == 101
    np.testing.assert_allclose(pims["linear"].deltaVij(), pims["hold"].deltaVij(), atol=1e-12)
    assert pims["linear"].deltaTij() == pytest.approx(1.0, abs=1e-9)
    with pytest.raises(ValueError, match="interp"):
        fm.preintegrate(pims["hold"], t, acc, gyr, 100.0, 101.0, interp="cubic")


def test_synthesised_imu_follows_a_1hz_reference_at_phase_precision():
    """A 1 Hz reference (2 mm noise) of a known drive: the synthesised IMU's path stays within 1 cm of it,
    and integrating the error-free synthesised IMU over 30 s from the true state drifts < 5 cm."""
    tr = _drive(seed=5)
    k = np.arange(0, len(tr.t_gps_s), 100)
    rng = np.random.default_rng(1)
    from fgo_nav.frames import ecef_R_enu

    pos = ORIGIN + (tr.pos_imu_enu_m[k] + rng.normal(0.0, 0.002, (len(k), 3))) @ ecef_R_enu(ORIGIN).T
    sim = imu_along_reference(Trajectory(tr.t_gps_s[k], pos))
    i = np.searchsorted(sim["t_gps_s"], tr.t_gps_s[k] - 1e-6)
    off = sim["pos_enu_m"][i] - tr.pos_imu_enu_m[k]      # same origin: the first reference point ~ ORIGIN
    off -= off.mean(0)
    assert np.sqrt(np.mean(np.sum(off[:, :2] ** 2, 1))) < 0.01
    moving = np.arange(20.0, 160.0, 20.0)
    d = _drift_30s(sim["t_gps_s"], sim["pos_enu_m"], sim["vel_enu_mps"], sim["nav_R_body"], sim["accel_mps2"],
                   sim["gyro_radps"], "linear", moving)
    assert d.max() < 0.05


def test_ucr_synthesised_imu_consistent_with_reference(ucr_dir):
    """ucr: the synthesised IMU path is within 1 cm rms of the reference and integrates (error-free) to < 5 cm
    over 30 s windows (it was 2.8 cm rms and 0.7 m with the former 2 cm spline and zero-order hold)."""
    from fgo_nav.config import ReferenceFormat
    from fgo_nav.gnss.geodesy import ecef_to_enu_rotation, ecef_to_geodetic
    from fgo_nav.io.reference import read_reference

    ref = read_reference(ucr_dir / "groundtruth.csv.gz", ReferenceFormat(), t_ref_gps_s=1278552984.0)
    keep = np.flatnonzero(ref.t_gps_s - ref.t_gps_s[0] < 900.0)
    ref = Trajectory(ref.t_gps_s[keep], ref.pos_ecef_m[keep])
    sim = imu_along_reference(ref)
    lat, lon, _ = ecef_to_geodetic(sim["origin_ecef_m"])
    enu = (ref.pos_ecef_m - sim["origin_ecef_m"]) @ ecef_to_enu_rotation(lat, lon).T
    i = np.searchsorted(sim["t_gps_s"], ref.t_gps_s - 1e-6)
    r = sim["pos_enu_m"][i] - enu
    assert np.sqrt(np.mean(np.sum(r[:, :2] ** 2, 1))) < 0.01
    d = _drift_30s(sim["t_gps_s"], sim["pos_enu_m"], sim["vel_enu_mps"], sim["nav_R_body"], sim["accel_mps2"],
                   sim["gyro_radps"], "linear", np.arange(60.0, 840.0, 60.0))
    assert d.max() < 0.05


@pytest.mark.slow
def test_ucr_batch_float_rtk_ins_beats_float_rtk(ucr_dir, tmp_path):
    """Issue #4 acceptance on the first 600 s of ucr (benchmarks/bench_side_by_side.py ucr-imu, batch): with the
    synthesised IMU, float-rtk-ins is better than float-rtk at p95 and p99 (measured 0.051/0.055 against
    0.066/0.069 m)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_side_by_side as bench

    cfg_path = bench.prepare("ucr-imu", tmp_path, 600.0, 5)
    camp = bench.load_span(cfg_path, "ucr-imu", 600.0)
    rtk = bench.run_one(camp, "ucr-imu", "float-rtk", "batch")
    ins = bench.run_one(camp, "ucr-imu", "float-rtk-ins", "batch")
    assert ins["p95"] < rtk["p95"] and ins["p99"] < rtk["p99"]
    assert ins["p99"] < 0.1


@pytest.mark.slow
def test_ucr_batch_bridges_30s_gaps_below_3m(ucr_dir, tmp_path):
    """Four 30-s GNSS outages cut out of the first 600 s of ucr: batch float-rtk-ins stays below 3 m inside them
    (measured 0.48 m at most)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_side_by_side as bench

    cfg_path = bench.prepare("ucr-imu-gaps", tmp_path, 600.0, 5)
    camp = bench.load_span(cfg_path, "ucr-imu-gaps", 600.0)
    res = bench.run_one(camp, "ucr-imu-gaps", "float-rtk-ins", "batch")
    assert res["n_gap_epochs"] == 120 and len(res["gap_max_each"]) == 4
    assert res["gap_max"] < 3.0
