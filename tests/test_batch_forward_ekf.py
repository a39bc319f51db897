"""The batch solver's EKF forward pass (``[solver] batch_forward = "ekf"``, ``GraphParams.batch_forward``).

The forward pass decides which GNSS rows the smoother gets (innovation test) and gives it its initial values.
Both forward passes are checked against the simulated truth with the same thresholds; the thresholds fail for a
broken forward pass (checked by mutation while writing: the EKF forward with its innovation test disabled fails
the outlier tests, with zero initial values the accuracy tests).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import synthetic as syn

from fgo_nav import evaluate, pipeline
from fgo_nav.config import load_config
from fgo_nav.demo import demo_config_path
from fgo_nav.errors import ConfigError
from fgo_nav.estimators import graph as G
from fgo_nav.estimators.ekf import EkfParams
from fgo_nav.frames import ecef_R_enu

# code outliers [m] at (epoch index, satellite): a forward pass without a working test lets them into the smoother
OUTLIERS = {(12, "G07"): 25.0, (16, "E05"): -40.0, (27, "G03"): 30.0}


@pytest.fixture(scope="module")
def noisy():
    epochs, imu, truth = syn.generate(duration_s=35, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                      seed=5, outliers=OUTLIERS)
    return epochs, imu, truth, syn.noisy_init(truth, 1.0)


def _params(truth, **kw) -> G.GraphParams:
    # the generator has no Earth rate and a flat gravity field (the filter's "flat" Earth model)
    return G.GraphParams(imu_earth_rotation=False, lever_arm_body_m=tuple(truth.lever_arm_body_m), **kw)


def _solve(noisy, mode: str, **kw):
    epochs, imu, truth, init = noisy
    return G.solve_graph(epochs, imu, _params(truth, **kw), mode, "batch", init=init,
                         forward_ekf_params=EkfParams(earth_model="flat"))


def _horizontal_m(sol, truth) -> np.ndarray:
    return np.hypot(*syn.enu_errors(sol, truth)[:, :2].T)


@pytest.mark.parametrize("forward", ["fixed-lag", "ekf"])
def test_code_outliers_rejected_and_truth_recovered(noisy, forward):
    """gnss-ins (code + Doppler, where the outliers matter): the forward test rejects the injected outliers and
    the smoother's horizontal error stays at the noise level."""
    _, _, truth, _ = noisy
    sol = _solve(noisy, "gnss-ins", batch_forward=forward)
    assert sol.stats["batch_forward"] == forward
    t0 = float(truth.t_gps_s[0])
    got = {(round(r["t_gps_s"] - t0), r["sat"]) for r in sol.stats["fde_rejections"] if r["kind"] == "code"}
    assert set(OUTLIERS) <= got
    assert sol.stats["outliers_rejected"]["code"] <= len(OUTLIERS) + 3
    h = _horizontal_m(sol, truth)
    assert np.percentile(h, 95) < 0.35


@pytest.mark.parametrize("forward", ["fixed-lag", "ekf"])
def test_float_rtk_ins_recovers_truth(noisy, forward):
    """The smoother's solution and the forward pass's own rows (``forward_pass``, what an interrupted run keeps)
    against the truth."""
    epochs, imu, truth, init = noisy
    rows = {}
    sol = G.solve_graph(epochs, imu, _params(truth, batch_forward=forward), "float-rtk-ins", "batch", init=init,
                        forward_ekf_params=EkfParams(earth_model="flat"),
                        on_epoch=lambda i, row: rows.__setitem__(i, row))
    h = _horizontal_m(sol, truth)
    assert np.all(np.isfinite(h)) and len(h) == len(truth.t_gps_s)
    assert np.percentile(h, 95) < 0.05
    assert sol.stats["batch_converged"]
    assert sorted(rows) == list(range(len(epochs))) and all(r["forward_pass"] for r in rows.values())
    fwd = np.array([rows[i]["pos_ecef_m"] for i in range(len(epochs))])
    h_fwd = np.hypot(*((fwd - truth.pos_ecef_m) @ ecef_R_enu(syn.ORIGIN))[:, :2].T)
    assert np.percentile(h_fwd, 95) < 0.15
    # the forward std is the forward pass's (filtered: not smaller than the smoother's spread of errors)
    assert np.all(np.isfinite(sol.std_enu_m)) and np.all(sol.std_enu_m[1:, :2] > 0)


def test_float_rtk_without_imu(noisy):
    """The constant-acceleration model (no IMU) as forward filter."""
    _, _, truth, _ = noisy
    fl = _solve(noisy, "float-rtk", batch_forward="fixed-lag")
    ek = _solve(noisy, "float-rtk", batch_forward="ekf")
    h_fl, h_ek = _horizontal_m(fl, truth), _horizontal_m(ek, truth)
    assert np.percentile(h_ek, 95) < 0.1 and np.percentile(h_fl, 95) < 0.1


def test_default_is_the_fixed_lag_forward_bit_for_bit(noisy):
    assert G.GraphParams().batch_forward == "fixed-lag"
    a = _solve(noisy, "float-rtk-ins")
    b = _solve(noisy, "float-rtk-ins", batch_forward="fixed-lag")
    np.testing.assert_array_equal(a.pos_ecef_m, b.pos_ecef_m)
    np.testing.assert_array_equal(a.std_enu_m, b.std_enu_m)
    assert a.stats["fde_rejections"] == b.stats["fde_rejections"]


def test_bad_values_rejected(noisy, tmp_path):
    epochs, imu, truth, init = noisy
    with pytest.raises(ConfigError) as e:
        G.solve_graph(epochs, imu, _params(truth, batch_forward="EKF"), "float-rtk-ins", "batch", init=init)
    assert e.value.key == "batch_forward"
    with pytest.raises(ConfigError) as e:
        G.solve_graph(epochs, imu, _params(truth, batch_forward="ekf"), "fixed-rtk-ins", "batch", init=init)
    assert e.value.key == "batch_forward" and "fixed-rtk-ins" in str(e.value)
    text = demo_config_path().read_text()
    assert "[solver]" in text
    for value, ok in (('"ekf"', True), ('"fixed-lag"', True), ('"ekff"', False), ("1", False)):
        p = tmp_path / "c.toml"
        p.write_text(text.replace("[solver]", f"[solver]\nbatch_forward = {value}"))
        if ok:
            cfg = load_config(p, check_files=False)
            assert pipeline.graph_params(cfg).batch_forward == value.strip('"')
        else:
            with pytest.raises(ConfigError) as e:
                load_config(p, check_files=False)
            assert e.value.key == "batch_forward" and "[solver] batch_forward" in str(e.value)


def test_demo_campaign_ekf_forward():
    """The bundled demo (suburban drive, float-rtk-ins batch with vehicle constraints): the EKF forward pass meets
    the fixed-lag forward's accuracy class (that one gives p95 0.070 m)."""
    cfg = load_config(demo_config_path())
    assert cfg.solver.batch_forward == "fixed-lag"
    cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, batch_forward="ekf"))
    camp = pipeline.load_campaign(cfg, need_imu=True)
    sol = pipeline.solve(camp, "float-rtk-ins", "batch")
    assert sol.stats["batch_forward"] == "ekf" and sol.stats["forward_constraints"]["nhc"] > 0
    h = evaluate.horizontal_errors(sol, camp.reference).horizontal_m
    assert len(h) > 0.95 * len(camp.epochs)
    assert np.percentile(h, 95) < 0.10 and np.percentile(h, 50) < 0.08
