"""The batch solver's forward pass split over two processes (``GraphParams.batch_workers``, batch_split.py).

A long campaign's forward pass runs its second half in a forked child that starts a warm-up earlier; the parent
joins the child's part at a junction epoch, tying the arcs both halves use there. The joined batch must equal the
one-process batch to the noise level, and every way the join can fail must leave exactly the one-process result.
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
import synthetic as syn

from fgo_nav import forked
from fgo_nav.estimators import batch_split as bs
from fgo_nav.estimators import graph as G


@pytest.fixture(scope="module")
def drive():
    epochs, imu, truth = syn.generate(duration_s=150, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                      seed=3, period_s=60.0)
    return epochs, imu, truth, syn.noisy_init(truth, 1.0)


def _params(truth, **kw) -> G.GraphParams:
    # a short campaign splits (the default threshold is 30 min); the generator has no Earth rate
    base = dict(imu_earth_rotation=False, lever_arm_body_m=tuple(truth.lever_arm_body_m), batch_split_min_epochs=100,
                batch_split_warmup_s=20.0)
    base.update(kw)
    return G.GraphParams(**base)


def _solve(drive, workers: int, mode: str = "float-rtk-ins", rows=None):
    epochs, imu, truth, init = drive
    on_epoch = None if rows is None else (lambda i, row: rows.append(i))
    return G.solve_graph(epochs, imu, _params(truth, batch_workers=workers), mode, "batch", init=init,
                         split_factory=lambda lo: (None, None), on_epoch=on_epoch)


@pytest.fixture(scope="module")
def single(drive):
    return _solve(drive, 1)


def _h(sol, truth):
    return np.hypot(*syn.enu_errors(sol, truth)[:, :2].T)


@pytest.mark.skipif(not forked.ENABLED, reason="no fork")
def test_split_equals_one_process(drive, single):
    """float-rtk-ins: the split is used, every arc alive at the junction is tied, and the joined batch is the
    one-process batch within 2 mm: the same rows (no FDE decision differs here), the child's half eliminated at
    its own solution, which the joint solve moves by a few centimetres at the junction (the join is exact to first
    order in that shift: 0.1-1.1 mm over junctions at epochs 85-111 of this drive; 26 mm without the arc ties)."""
    _, _, truth, _ = drive
    rows = []
    sol = _solve(drive, 2, rows=rows)
    info = sol.stats["batch_split"]
    assert info["used"], info
    assert info["tied_arcs"] >= 6 and info["tied_arcs"] == info["junction_arcs"] and info["junction_update"]
    assert 50 < info["split_epoch"] < 130 and info["warmup_epochs"] == 20
    assert "solver_fallbacks" not in info and sol.stats["batch_converged"]
    d = np.linalg.norm(sol.pos_ecef_m - single.pos_ecef_m, axis=1)
    assert np.all(np.isfinite(d)) and d.max() < 2e-3, d.max()
    assert sol.stats["outliers_rejected"] == single.stats["outliers_rejected"]
    assert np.percentile(_h(sol, truth), 95) < 0.05
    # the forward rows reach the callback once each, in order (the child's after the parent's)
    assert rows == list(range(len(truth.t_gps_s)))
    assert np.all(sol.n_sats > 0) and np.array_equal(sol.quality, single.quality)


@pytest.mark.skipif(not forked.ENABLED, reason="no fork")
def test_split_float_rtk(drive):
    """Without an IMU (constant-acceleration model, P/V/A keys, linear containers): the same agreement."""
    one = _solve(drive, 1, mode="float-rtk")
    two = _solve(drive, 2, mode="float-rtk")
    assert two.stats["batch_split"]["used"], two.stats["batch_split"]
    d = np.linalg.norm(two.pos_ecef_m - one.pos_ecef_m, axis=1)
    assert d.max() < 2e-3, d.max()


@pytest.mark.skipif(not forked.ENABLED, reason="no fork")
def test_child_lost_after_the_join_keeps_its_half_solution(drive, single, monkeypatch):
    """The child dies after sending its half (before the junction update): the parent's epochs are the joint
    solution, the child's keep the child's own half solution (said in stats, a warning logged)."""
    def boom(self, s_final):
        raise RuntimeError("lost")

    monkeypatch.setattr(bs.HalfSolve, "finish", boom)
    _, _, truth, _ = drive
    sol = _solve(drive, 2)
    info = sol.stats["batch_split"]
    assert info["used"] and info["junction_update"] is False
    assert np.all(np.isfinite(sol.pos_ecef_m))
    assert np.percentile(_h(sol, truth), 95) < 0.05
    n_s = info["split_epoch"]
    d = np.linalg.norm(sol.pos_ecef_m - single.pos_ecef_m, axis=1)
    assert d[:n_s].max() < 2e-3     # the joint solution (test_split_equals_one_process)


def test_disagreeing_halves_fall_back_to_one_process(drive, single, monkeypatch):
    """A junction the halves disagree on is not joined: the parent runs on, bit for bit the one-process batch."""
    monkeypatch.setattr(bs, "JUNCTION_MAX_POS_M", -1.0)
    sol = _solve(drive, 2)
    info = sol.stats["batch_split"]
    assert not info["used"]
    assert "disagree" in info["reason"] or "no result" in info["reason"]
    assert np.array_equal(sol.pos_ecef_m, single.pos_ecef_m)
    assert sol.stats["outliers_rejected"] == single.stats["outliers_rejected"]


@pytest.mark.skipif(not forked.ENABLED, reason="no fork")
def test_without_fork_the_same_split_runs_in_process(drive, monkeypatch):
    """No fork (one CPU, no os.fork, or forked.ENABLED off): the child's work runs in this process after the
    parent's forward pass, with the same messages: bit for bit the forked result (the split does not depend on the
    machine)."""
    forked_sol = _solve(drive, 2)
    monkeypatch.setattr(forked, "ENABLED", False)
    local = _solve(drive, 2)
    assert local.stats["batch_split"]["used"] and local.stats["batch_split"]["junction_update"]
    assert np.array_equal(local.pos_ecef_m, forked_sol.pos_ecef_m)
    assert np.array_equal(local.vel_enu_mps, forked_sol.vel_enu_mps)
    assert local.stats["outliers_rejected"] == forked_sol.stats["outliers_rejected"]


def test_failed_in_process_child_falls_back_to_one_process(drive, single, monkeypatch):
    """The child's half failing (here in process) leaves the parent to run the rest: the one-process batch."""
    monkeypatch.setattr(forked, "ENABLED", False)

    def boom(*a, **k):
        raise RuntimeError("no half")

    monkeypatch.setattr(bs, "_run_half", boom)
    sol = _solve(drive, 2)
    assert sol.stats["batch_split"]["used"] is False
    assert sol.stats["batch_split"]["reason"] == "the child gave no result"
    assert np.array_equal(sol.pos_ecef_m, single.pos_ecef_m)


def test_one_worker_and_short_campaigns_do_not_split(drive, single):
    assert "batch_split" not in single.stats
    epochs, imu, truth, init = drive
    sol = G.solve_graph(epochs, imu, _params(truth, batch_split_min_epochs=10_000), "float-rtk-ins", "batch",
                        init=init, split_factory=lambda lo: (None, None))
    assert "batch_split" not in sol.stats
    assert np.array_equal(sol.pos_ecef_m, single.pos_ecef_m)


def test_plan_split_picks_a_moving_epoch(drive):
    epochs, _, truth, init = drive
    plan = bs.plan_split(epochs, init, 100, 20.0)
    t = np.array([e.t_gps_s for e in epochs])
    speed = np.linalg.norm(init.vel_enu_mps, axis=1)
    near = np.abs(t - t[plan.n_s]) <= bs.JUNCTION_CLEAR_S
    assert np.all(speed[near] > bs.JUNCTION_MIN_SPEED_MPS)
    assert abs(t[plan.n_s] - t[plan.lo_b] - 20.0) <= 1.0
    assert bs.plan_split(epochs, init, len(epochs) + 1, 20.0) is None
    stopped = dataclasses.replace(init, vel_enu_mps=np.zeros_like(init.vel_enu_mps),
                                  pos_ecef_m=np.repeat(init.pos_ecef_m[:1], len(init.t_gps_s), axis=0))
    assert bs.plan_split(epochs, stopped, 100, 20.0) is None


def test_pack_values_round_trip():
    """The wheel's Values does not pickle with poses: the child's junction values travel as (key, value) pairs."""
    import pickle

    x, v, c = gtsam.symbol("X", 1), gtsam.symbol("V", 1), gtsam.symbol("C", 1)
    vals = gtsam.Values()
    vals.insert(x, gtsam.Pose3(gtsam.Rot3.Yaw(0.3), np.array([1.0, 2.0, 3.0])))
    vals.insert(v, np.array([0.5, -1.0, 2.0]))
    vals.insert(c, 1.25e-7)
    back = bs.unpack_values(pickle.loads(pickle.dumps(bs.pack_values(vals))))
    assert back.atPose3(x).equals(vals.atPose3(x), 0.0)
    assert np.array_equal(back.atVector(v), vals.atVector(v)) and back.atDouble(c) == vals.atDouble(c)


def test_slip_stats_delta_and_add():
    then = {"epochs": 5, "sat_epochs": {"G01": 5}, "slip_free_sats_per_epoch": [3, 4], "flag": True}
    now = {"epochs": 9, "sat_epochs": {"G01": 9, "G02": 2}, "slip_free_sats_per_epoch": [3, 4, 5, 6], "flag": True}
    d = bs.slip_delta(now, then)
    assert d == {"epochs": 4, "sat_epochs": {"G01": 4, "G02": 2}, "slip_free_sats_per_epoch": [5, 6]}
    parent = {"epochs": 10, "sat_epochs": {"G01": 10}, "slip_free_sats_per_epoch": [1]}
    bs.slip_add(parent, d)
    assert parent == {"epochs": 14, "sat_epochs": {"G01": 14, "G02": 2}, "slip_free_sats_per_epoch": [1, 5, 6]}


@pytest.mark.parametrize("value", [3, 0, "2", True, 1.5])
def test_config_batch_workers_checked(value):
    from fgo_nav.config import config_from_dict, default_config_dict
    from fgo_nav.errors import ConfigError

    d = default_config_dict()
    d["inputs"].update(rover_obs="rover.obs", nav=["nav.rnx"])
    d.setdefault("solver", {})["batch_workers"] = value
    with pytest.raises(ConfigError, match=r"\[solver\] batch_workers: expected 1 or 2"):
        config_from_dict(d, check_files=False)


def test_config_batch_workers_reaches_the_graph():
    from fgo_nav import pipeline
    from fgo_nav.config import config_from_dict, default_config_dict

    d = default_config_dict()
    d["inputs"].update(rover_obs="rover.obs", nav=["nav.rnx"])
    assert pipeline.graph_params(config_from_dict(d, check_files=False)).batch_workers == 2
    d.setdefault("solver", {})["batch_workers"] = 1
    assert pipeline.graph_params(config_from_dict(d, check_files=False)).batch_workers == 1


@pytest.mark.skipif(not forked.ENABLED, reason="no fork")
def test_pipeline_split_keeps_the_slip_report(monkeypatch):
    """The bundled demo (simulated, with events.csv) through pipeline.solve: the child's slip detector (its own
    prefetch worker) decides the second half, the parent's report absorbs its decisions and counters: the same
    cycle-slip score and CS-free rates as the one-process run, and the same solution within millimetres."""
    from fgo_nav import evaluate, pipeline
    from fgo_nav.config import load_config
    from fgo_nav.demo import demo_config_path

    real = pipeline.solver_graph_params
    monkeypatch.setattr(pipeline, "solver_graph_params", lambda cfg, solver: dataclasses.replace(
        real(cfg, solver), batch_split_min_epochs=100, batch_split_warmup_s=30.0))
    cfg = load_config(demo_config_path())
    camp = pipeline.load_campaign(cfg, need_imu=True)
    sols = {}
    for w in (1, 2):
        c = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, batch_workers=w))
        sols[w] = pipeline.solve(dataclasses.replace(camp, cfg=c), "float-rtk-ins", "batch")
    one, two = sols[1], sols[2]
    assert "batch_split" not in one.stats and two.stats["batch_split"]["used"], two.stats.get("batch_split")
    cs1, cs2 = one.stats["cycle_slips"], two.stats["cycle_slips"]
    for k in ("injected", "satellite_epochs", "detected", "missed", "false_alarms", "repaired_exact"):
        assert cs2[k] == cs1[k], (k, cs1, cs2)
    assert cs1["satellite_epochs"] > 1000 and cs1["injected"] > 0
    assert two.stats["cs_free_rate"].keys() == one.stats["cs_free_rate"].keys()
    for s, r in one.stats["cs_free_rate"].items():
        assert two.stats["cs_free_rate"][s] == pytest.approx(r, abs=0.02)
    h1 = evaluate.horizontal_errors(one, camp.reference).horizontal_m
    h2 = evaluate.horizontal_errors(two, camp.reference).horizontal_m
    assert np.percentile(h2, 95) == pytest.approx(np.percentile(h1, 95), abs=0.005)
