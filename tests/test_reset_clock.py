"""The 30-m reset against a km-off initial solution (``GraphParams.init_reset_vote_m``, opt-in).

When the motion prediction is more than ``init_reset_m`` (30 m) from the initialiser's fix, ``build_epoch`` moves
the epoch's initial value onto that fix. A canyon DGNSS fix can be km off while the motion model (cm over 1 s)
and the epoch's own code fix agree (urban seed 0 at 531 s: 1557 m). Kept, the reset tested the epoch's rows at
the bad point with the prediction's covariance (the forward pass rejected most of them), took the code clock
there (2 km up: a false receiver clock jump that broke the clock chain) and initialised the epoch there; isam2
ended 160 m off. With ``init_reset_vote_m`` set, a reset by more than that is undone when the code fix sides with
the prediction; a bad prediction (the case the reset is for) is still reset. It is off by default: on the
simulated urban campaigns it was not better overall (helpers/notes/s7/reset-clock.md).
"""

from __future__ import annotations

import numpy as np
import pytest

import synthetic as syn
from fgo_nav.estimators import graph as G

BAD = 8                 # epoch whose initial solution is far off
VOTE = {"init_reset_vote_m": 300.0}


@pytest.fixture(scope="module")
def campaign():
    return syn.generate(duration_s=14, code_sigma_m=0.3, phase_sigma_m=0.003, seed=3)


def _offsets(truth):
    up = truth.pos_ecef_m[0] / np.linalg.norm(truth.pos_ecef_m[0])
    # mostly vertical (the code clock absorbs it: > clock_jump_m) and mostly horizontal
    return {"up2000": 2000.0 * up, "horiz1800": np.array([1500.0, -900.0, 450.0])}


def _run(campaign, solver, offset, **kw):
    epochs, imu, truth = campaign
    init = syn.noisy_init(truth, 0.3)
    init.pos_ecef_m = init.pos_ecef_m.copy()
    init.pos_ecef_m[BAD] += offset
    seen = {}
    build, fde = G.GraphBuilder.build_epoch, G._fde_filter

    def build_spy(self, i, e, prev):
        inc = build(self, i, e, prev)
        seen.setdefault(i, {})["clock_reset"] = bool(inc.process_cov.get("clock_reset"))
        seen[i]["builder"] = self
        return inc

    def fde_spy(inc, *a, **k):
        rej = fde(inc, *a, **k)
        seen.setdefault(inc.index, {})["rejected"] = len(rej)
        return rej

    G.GraphBuilder.build_epoch, G._fde_filter = build_spy, fde_spy
    try:
        p = G.GraphParams(imu_earth_rotation=False, lever_arm_body_m=tuple(truth.lever_arm_body_m), **kw)
        sol = G.solve_graph(epochs, imu, p, "float-rtk-ins", solver, init=init)
    finally:
        G.GraphBuilder.build_epoch, G._fde_filter = build, fde
    return np.linalg.norm(sol.pos_ecef_m - truth.pos_ecef_m, axis=1), seen


@pytest.mark.parametrize("solver", ["batch", "isam2"])
@pytest.mark.parametrize("which", ["up2000", "horiz1800"])
def test_km_off_initialiser_does_not_move_a_good_prediction(campaign, solver, which):
    err_ok, seen_ok = _run(campaign, solver, np.zeros(3), **VOTE)
    err_bad, seen_bad = _run(campaign, solver, _offsets(campaign[2])[which], **VOTE)
    # the good run is what the bad one must reproduce: no rejections, no clock jump at BAD
    assert seen_ok[BAD]["rejected"] == 0 and not seen_ok[BAD]["clock_reset"]
    # measured without the veto: 19-20 of 31 rows rejected at BAD, a false clock jump (up2000), and after BAD
    # batch 0.06-0.07 m, isam2 5.0 / 159.7 m (horiz1800 / up2000) from the good run
    assert seen_bad[BAD]["rejected"] == 0
    assert not seen_bad[BAD]["clock_reset"]
    assert np.max(np.abs(err_bad[BAD:] - err_ok[BAD:])) < 0.01, (err_bad[BAD:], err_ok[BAD:])
    assert seen_bad[BAD]["builder"].n_reset_vetoed == 1


def test_default_keeps_the_old_reset(campaign):
    # off (the default) is the old behaviour: the false clock jump and the rejections are there
    assert G.GraphParams().init_reset_vote_m is None
    _, seen = _run(campaign, "batch", _offsets(campaign[2])["up2000"])
    assert seen[BAD]["builder"].n_reset_vetoed == 0
    assert seen[BAD]["clock_reset"] and seen[BAD]["rejected"] > 10


def _step(campaign, prev_shift_m, init_shift_m, **kw):
    """Epochs 0 and 1 of the constant-acceleration builder with a given previous state and initial solution."""
    epochs, _, truth = campaign
    init = syn.noisy_init(truth, 0.0)
    init.pos_ecef_m = init.pos_ecef_m.copy()
    init.pos_ecef_m[1] += init_shift_m
    b = G.GraphBuilder(G.GraphParams(**kw), "float-rtk", None, init)
    inc0 = b.build_epoch(0, epochs[0], None)
    k0 = inc0.keys
    vel_ecef = b.R_en @ truth.vel_enu_mps[0]
    prev = G.EpochState(pose=None, pos_ecef_m=truth.pos_ecef_m[0] + prev_shift_m, vel=vel_ecef,
                        clock_s=inc0.values.atDouble(k0.c), drift=inc0.values.atDouble(k0.d), accel=np.zeros(3))
    inc1 = b.build_epoch(1, epochs[1], prev)
    return np.asarray(inc1.values.atPoint3(inc1.keys.x)), prev, truth, b


def test_bad_prediction_is_still_reset(campaign):
    # the prediction 500 m off, the initial solution and the code right: the reset stands
    x1, prev, truth, b = _step(campaign, np.array([300.0, 300.0, -300.0]), np.zeros(3), **VOTE)
    assert np.linalg.norm(x1 - truth.pos_ecef_m[1]) < 1e-6 and b.n_reset_vetoed == 0


def test_good_prediction_survives_a_bad_initial_solution(campaign):
    up = campaign[2].pos_ecef_m[0] / np.linalg.norm(campaign[2].pos_ecef_m[0])
    x1, prev, truth, b = _step(campaign, np.zeros(3), 2000.0 * up, **VOTE)
    # the prediction (constant velocity from the true state) is within a metre; the initial solution 2 km off
    assert np.linalg.norm(x1 - truth.pos_ecef_m[1]) < 1.0 and b.n_reset_vetoed == 1
    x1_old, *_ = _step(campaign, np.zeros(3), 2000.0 * up)
    assert np.linalg.norm(x1_old - truth.pos_ecef_m[1] - 2000.0 * up) < 1e-6


def test_small_resets_are_untouched(campaign):
    # 100 m (between init_reset_m and init_reset_vote_m): the reset stays as before, even though the code sides
    # with the prediction
    x1, _, truth, b = _step(campaign, np.zeros(3), np.array([60.0, -60.0, 50.0]), **VOTE)
    assert np.linalg.norm(x1 - truth.pos_ecef_m[1] - np.array([60.0, -60.0, 50.0])) < 1e-6
    assert b.n_reset_vetoed == 0
