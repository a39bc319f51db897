"""FDE when the PREDICTION, not the measurements, is wrong (graph ``_fde_filter`` cascade re-test).

On ucr (real, no IMU) hard braking put the constant-acceleration prediction 0.3-0.6 m / 0.5-0.9 m/s away
(about 3 sigma); the innovation test at the prediction then failed for every phase row and threw away 12-30
of 35-43 good rows one by one. Here the same situation is made exactly: from epoch K on, every rover code and
phase measurement is consistent with an antenna displaced by 1 m (a step no motion model predicts) while
all measurements stay mutually consistent.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

import synthetic as syn
from fgo_nav.estimators import graph as G
from fgo_nav.gnss.constants import C_MPS
from fgo_nav.frames import ecef_R_enu

K_STEP = 12
STEP_ENU_M = np.array([1.0, -0.4, 0.0])


def params(**kw) -> G.GraphParams:
    kw.setdefault("imu_earth_rotation", False)
    return G.GraphParams(**kw)


@pytest.fixture(scope="module")
def stepped():
    epochs, imu, truth = syn.generate(duration_s=22, seed=3)
    d = ecef_R_enu(syn.ORIGIN) @ STEP_ENU_M
    out = []
    tr = copy.deepcopy(truth)
    for k, e in enumerate(epochs):
        if k >= K_STEP:
            e = copy.deepcopy(e)
            ant = truth.pos_ecef_m[k]
            delta = np.linalg.norm(e.sat_pos_ecef_m - (ant + d), axis=1) - np.linalg.norm(e.sat_pos_ecef_m - ant, axis=1)
            e.code_m = e.code_m + delta
            e.phase_cyc = e.phase_cyc + delta / e.wavelength_m
            tr.pos_ecef_m[k] = ant + d
        out.append(e)
    return out, tr


def _rejections_at(sol, t):
    return [r for r in sol.stats["fde_rejections"] if r["t_gps_s"] == t]


@pytest.mark.parametrize("solver", ["fixed-lag", "isam2"])
def test_prediction_fault_does_not_throw_away_good_rows(stepped, solver):
    epochs, truth = stepped
    init = syn.noisy_init(truth, 1.0)
    t_step = epochs[K_STEP].t_gps_s
    old = G.solve_graph(epochs, None, params(fde_max_reject=None), "float-rtk", solver, init=init)
    new = G.solve_graph(epochs, None, params(), "float-rtk", solver, init=init)
    # without the re-test the cascade removes good rows one by one (13 of the 31 here)
    assert len(_rejections_at(old, t_step)) > 10
    # with it, the consistent rows all stay
    assert _rejections_at(new, t_step) == []
    err_new = np.abs(syn.enu_errors(new, truth))
    err_old = np.abs(syn.enu_errors(old, truth))
    assert err_new[K_STEP:].max() < 0.01, err_new[K_STEP:].max()
    assert err_old[K_STEP].max() > 5 * err_new[K_STEP].max()


def test_real_outliers_still_rejected_after_a_prediction_fault(stepped):
    epochs, truth = stepped
    epochs = [copy.deepcopy(e) if k == K_STEP else e for k, e in enumerate(epochs)]
    j = epochs[K_STEP].sats.index("G07")
    epochs[K_STEP].code_m[j] += 30.0
    init = syn.noisy_init(truth, 1.0)
    sol = G.solve_graph(epochs, None, params(), "float-rtk", "fixed-lag", init=init)
    rej = _rejections_at(sol, epochs[K_STEP].t_gps_s)
    assert ("G07", "code") in {(r["sat"], r["kind"]) for r in rej}
    assert len(rej) <= 2
    assert np.abs(syn.enu_errors(sol, truth))[K_STEP:].max() < 0.02


def test_diffuse_state_inflates_only_the_epoch_state():
    keys = G.EpochKeys(5, 0.0, G.P(5), G.V(5), G.C(5), G.D(5), None, G.A(5), False)
    amb = G.N(3)
    order = [keys.x, keys.v, keys.a, keys.c, keys.d, amb]
    dims = [3, 3, 3, 1, 1, 1]
    offs = np.cumsum([0] + dims)
    idx = {k: (int(offs[i]), int(offs[i + 1])) for i, k in enumerate(order)}
    rng = np.random.default_rng(0)
    m = rng.standard_normal((12, 12))
    pm = m @ m.T
    out = G._diffuse_epoch_state(pm, idx, keys)
    d = np.diag(out - pm)
    assert np.allclose(d[:3], 100.0) and np.allclose(d[3:6], 9.0) and np.allclose(d[6:9], 9.0)
    assert np.isclose(d[9], (30.0 / C_MPS) ** 2) and np.isclose(d[10], (3.0 / C_MPS) ** 2)
    assert d[11] == 0.0
    off_diag = (out - pm) - np.diag(d)
    assert np.all(off_diag == 0.0)
    assert np.all(np.linalg.eigvalsh(out) > 0)
