"""Stops in the factor graph (issue 5 item 4): shared stop states and ambiguity health through a stop.

The campaign: simulated open sky, seed 6, 110 s, one 25 s stop (66-91 s), GPS/Galileo/BeiDou/QZSS L1, the
default cycle-slip detector (healthy on this campaign). The float DD ambiguities are compared with the truth
(``ambiguities.csv``) before, at the end of and after the stop (benchmarks/bench_stops.py).
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_stops as bs  # noqa: E402
from test_vehicle_factors import simulate_planar  # noqa: E402

SIM = dict(scenario="open-sky", seed=6, duration_s=110.0,
           overrides=dict(initial_stop_s=10.0, p_stop=0.7, stop_s=(20.0, 30.0), straight_s=(8.0, 20.0)))

# through a stop, the RMS error of the float DD ambiguities at the end of the stop may exceed the one just before
# it by at most this much [cycles] (their epoch-to-epoch wander while moving on this campaign is ~0.03-0.06)
GROWTH_TOL_CYC = 0.05


def healthy(report: dict) -> bool:
    """The ambiguity criterion of a stop: no growth of the DD error through it, small after it."""
    return (report["dd_end"] <= report["dd_before"] + GROWTH_TOL_CYC and report["dd_after"] <= 0.3
            and report["dd_end"] <= 0.3)


# --------------------------------------------------------------------------------------------------
# Provider: one pose/velocity/bias state per stop
def test_provider_shares_the_states_of_a_stop_and_detects_the_same_stop():
    from factors.vehicle import VehicleConstraintProvider
    from fgo_nav.immobility import ImmobilityParams

    sim = simulate_planar([(10, 0.0, 0.0), (4, 2.5, 0.0), (6, 0.0, 0.1)], accel_noise_density=2e-3,
                          gyro_noise_density=2e-4, vibration_mps2=0.3, idle_vibration_mps2=0.01, seed=3)
    imm = ImmobilityParams(sigma_acc0_mps2=0.03)
    shared = VehicleConstraintProvider(immobility=imm, share_stop_states=True)
    plain = VehicleConstraintProvider(immobility=imm)
    builder = SimpleNamespace(imu=sim.imu)
    keys_used, kinds, prev = [], [], None
    for k, i in enumerate(sim.every(100)):
        pose = gtsam.Pose3(gtsam.Rot3(sim.nav_R_body[i]), sim.pos_nav_m[i])
        pred = gtsam.Values()
        pred.insert(X(k), pose)
        pred.insert(V(k), sim.vel_nav_mps[i])
        pred.insert(B(k), gtsam.imuBias.ConstantBias())
        plain(k, sim.t_s[i], SimpleNamespace(x=X(k), v=V(k), b=B(k), pose=True), pred, builder)
        if shared.shares_stop_state(k, sim.t_s[i], builder, prev):
            keys = SimpleNamespace(x=keys_used[-1][0], v=keys_used[-1][1], b=keys_used[-1][2], pose=True)
            pred = gtsam.Values()          # the builder inserts no value for a shared key
        else:
            keys = SimpleNamespace(x=X(k), v=V(k), b=B(k), pose=True)
        out = shared(k, sim.t_s[i], keys, pred, builder)
        kinds.append([type(f).__name__ for f in out])
        keys_used.append((keys.x, keys.v, keys.b))
        prev = SimpleNamespace(pose=pose, vel=sim.vel_nav_mps[i])
    flags = np.array(list(shared.stationary.values()))
    # the same stop as without sharing (the detection runs before the keys exist, on the previous speed)
    assert np.array_equal(flags, np.array(list(plain.stationary.values())))
    assert flags[1:11].all() and not flags[11:].any()
    is_shared = np.array([k > 0 and keys_used[k][0] == keys_used[k - 1][0] for k in range(len(flags))])
    # shared only inside the stop, and then for all of it but its first epochs (confirmed late, own keys)
    assert not np.any(is_shared & ~flags) and is_shared[5:11].all() and shared.n_shared == is_shared.sum()
    assert len({x for x, _, _ in keys_used}) == len(flags) - is_shared.sum()
    for k in np.flatnonzero(is_shared):
        # a shared epoch adds its ZUPT/ZARU on the shared keys (and the late ones of the stop's first epochs)
        assert {"PriorFactorConstantBias", "PriorFactorVector"} <= set(kinds[k])
        assert "LinearContainerFactor" not in kinds[k] and "CombinedImuFactor" not in kinds[k]
    # and motion after the stop is again one state per epoch with NHC
    assert all("LinearContainerFactor" in kinds[k] for k in range(12, len(flags)))


def test_provider_doppler_confirmation_vetoes_a_stop_epoch():
    from factors.vehicle import VehicleConstraintProvider
    from fgo_nav.immobility import ImmobilityParams

    sim = simulate_planar([(10, 0.0, 0.0), (4, 2.5, 0.0)], accel_noise_density=2e-3, gyro_noise_density=2e-4,
                          vibration_mps2=0.3, idle_vibration_mps2=0.01, seed=3)
    idx = sim.every(100)
    veto_t = float(sim.t_s[idx[6]])
    for use, expect in ((True, False), (False, True)):
        prov = VehicleConstraintProvider(immobility=ImmobilityParams(sigma_acc0_mps2=0.03, use_doppler=use,
                                                                     edge_trim=False),
                                         doppler_speed_mps=lambda t: 1.0 if abs(t - veto_t) < 1e-6 else 0.01)
        for k, i in enumerate(idx):
            pred = gtsam.Values()
            pred.insert(X(k), gtsam.Pose3(gtsam.Rot3(sim.nav_R_body[i]), sim.pos_nav_m[i]))
            pred.insert(V(k), sim.vel_nav_mps[i])
            pred.insert(B(k), gtsam.imuBias.ConstantBias())
            prov(k, sim.t_s[i], SimpleNamespace(x=X(k), v=V(k), b=B(k), pose=True), pred,
                 SimpleNamespace(imu=sim.imu))
        assert prov.stationary[veto_t] is expect
        assert prov.stationary[float(sim.t_s[idx[5]])] and prov.stationary[float(sim.t_s[idx[7]])]


# --------------------------------------------------------------------------------------------------
# Simulated campaign with a stop
@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    d = tmp_path_factory.mktemp("stops") / "os6"
    cfg = bs.simulate(d, SIM["scenario"], SIM["seed"], SIM["duration_s"], **SIM["overrides"])
    camp = bs.load(cfg)
    from fgo_nav.estimators.fixing import load_truth_ambiguities

    truth = load_truth_ambiguities(cfg.parent / "ambiguities.csv")
    stops, _, _ = bs.truth_stops(cfg)
    assert len(stops) == 1 and stops[0][1] - stops[0][0] >= 20.0
    return SimpleNamespace(cfg=cfg, camp=camp, truth=truth, stops=stops, runs={})


def _run(c, solver, rep):
    if (solver, rep) not in c.runs:
        sol, rows, cpu = bs.run_one(bs.with_options(c.camp, stop_states=rep), solver)
        bv = sol.stats.get("batch_ambiguities") if solver == "batch" else None
        c.runs[(solver, rep)] = (sol, rows, bs.stop_report(sol, rows, c.truth, c.stops, c.camp.reference, bv))
    return c.runs[(solver, rep)]


@pytest.mark.parametrize("solver,rep", [("fixed-lag", "shared"), ("fixed-lag", "per-epoch"), ("ekf", "per-epoch"),
                                        pytest.param("isam2", "shared", marks=pytest.mark.slow),
                                        pytest.param("batch", "shared", marks=pytest.mark.slow),
                                        pytest.param("batch", "per-epoch", marks=pytest.mark.slow)])
def test_float_ambiguities_stay_healthy_through_a_stop(campaign, solver, rep):
    sol, rows, report = _run(campaign, solver, rep)
    (r,) = report
    assert np.isfinite(r["dd_before"]) and np.isfinite(r["dd_end"]) and np.isfinite(r["dd_after"])
    assert healthy(r), r
    assert r["h_after_m"] < 0.1, r
    det = sol.stats["detected_stops"]
    # the truth stop is detected (one run covering most of it)
    ts, te = campaign.stops[0]
    assert any(a <= ts + 5 and b >= te - 2 for a, b in det["stops_t_gps_s"]), det


def test_shared_stop_states_shrink_the_graph_and_keep_the_solution(campaign):
    sol_s, rows_s, _ = _run(campaign, "fixed-lag", "shared")
    sol_p, rows_p, _ = _run(campaign, "fixed-lag", "per-epoch")
    size_s, size_p = bs.graph_size(rows_s), bs.graph_size(rows_p)
    n = len(sol_p.t_gps_s)
    assert size_p["state_variables"] == 3 * n
    ts, te = campaign.stops[0]
    # all but the first few epochs of the 25 s stop reuse one pose/velocity/bias state
    assert size_p["state_variables"] - size_s["state_variables"] >= 3 * (te - ts - 6)
    assert size_s["new_values"] < size_p["new_values"] and size_s["factors"] < size_p["factors"]
    d = np.linalg.norm(sol_s.pos_ecef_m - sol_p.pos_ecef_m, axis=1)
    assert np.nanmax(d) < 0.02


def test_the_health_criterion_catches_ambiguities_drifting_during_a_stop(campaign):
    sol, rows, (r,) = _run(campaign, "fixed-lag", "shared")
    assert healthy(r)
    ts, te = campaign.stops[0]
    # the paper's failure (Figure 18): float ambiguities pulled away while the vehicle stands still; here a drift
    # of 0.01 cycle per epoch on every satellite but the references, during the stop and kept after it
    bad = []
    for row in rows:
        t = row["t_gps_s"]
        drift = 0.01 * float(np.clip(t - ts, 0.0, te - ts))
        refs = set(row["ambiguity_refs"].values())
        amb = {ch: (v if ch[0] in refs else v + drift) for ch, v in row["ambiguities"].items()}
        bad.append(dict(row, ambiguities=amb))
    (rb,) = bs.stop_report(sol, bad, campaign.truth, campaign.stops, campaign.camp.reference)
    assert not healthy(rb), rb
