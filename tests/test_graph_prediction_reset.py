"""The motion prediction the graph gives the slip detector when the 30-m reset moves an initial value.

The reset (``GraphParams.init_reset_m``) moves the linearisation point of an epoch to the initialiser's fix when
the motion model's prediction is farther than that from it. The prediction handed to the slip detector must
still be the motion model's displacement: on the simulated urban canyon (seed 0, 169 s) a canyon DGNSS fix ~30 m
off became a 33-m "predicted displacement" with the motion model's 2-cm sigma, the detector anchored its S set on
it and repaired two direct, slip-free channels to wrong integers (+10 and +13 cycles).
"""

from __future__ import annotations

import numpy as np
import pytest

import synthetic as syn
from fgo_nav.estimators import graph as G
from fgo_nav.records import ARC_NEW, SlipDecision

BAD = 10                # epoch whose initial solution is far off
OFFSET_M = 60.0         # > init_reset_m (30 m)


@pytest.mark.parametrize("mode", ["float-rtk-ins", "float-rtk"])
def test_prediction_is_motion_model_not_reset_jump(mode):
    epochs, imu, truth = syn.generate(duration_s=16)
    init = syn.noisy_init(truth, 0.3)
    init.pos_ecef_m = init.pos_ecef_m.copy()
    init.pos_ecef_m[BAD] += np.array([OFFSET_M, -OFFSET_M, 0.0])
    got = {}

    def slip_source(epoch, prediction):
        k = int(round(epoch.t_gps_s - epochs[0].t_gps_s))
        got[k] = prediction
        return {(s, "L1"): SlipDecision(action=ARC_NEW) if k == 0 else SlipDecision() for s in epoch.sats}

    p = G.GraphParams(imu_earth_rotation=False, lever_arm_body_m=tuple(truth.lever_arm_body_m), fde=False)
    G.solve_graph(epochs, imu if mode.endswith("ins") else None, p, mode, "isam2", init=init,
                  slip_source=slip_source)
    true_step = truth.pos_ecef_m[BAD] - truth.pos_ecef_m[BAD - 1]
    # independent check: the motion model cannot be farther from the true step than its own few-sigma bound,
    # while the reset jump would be ~85 m off
    err = np.linalg.norm(np.asarray(got[BAD].delta_pos_ecef_m) - true_step)
    sd = np.sqrt(np.trace(np.asarray(got[BAD].cov_delta_pos_m2)))
    assert err < max(5.0 * sd, 0.5), (err, sd)
    # the neighbouring epochs are unaffected (ordinary predictions)
    for k in (BAD - 1, BAD + 1):
        assert np.linalg.norm(np.asarray(got[k].delta_pos_ecef_m)
                              - (truth.pos_ecef_m[k] - truth.pos_ecef_m[k - 1])) < 0.5
