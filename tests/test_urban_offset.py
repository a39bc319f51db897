"""The near-constant horizontal offset of the simulated urban canyon, seed 1: reflected (NLOS) code.

Batch float-rtk-ins on ``simulate --scenario urban-canyon --seed 1 --duration 600`` was 6.49/6.70/6.84 m
(p68/p95/p99) off horizontally for the whole run, mostly to the west. Cause, from the simulator's truth: a third
of the code channels the estimator uses (1250 of 3730 channel-epochs above the 10 deg / 35 dB-Hz masks) are
received by reflection only, with a mean excess path of +8.5 m (always positive). The float-ambiguity phase
holds the relative trajectory, so the absolute position is the code's weighted mean over each phase-connected
stretch, and that mean carries the reflections' common mode. Same campaign with the excess path set to zero
(every other random draw unchanged): 0.30/0.95/0.98 m; with it on the code only: 6.45 m p68; on the phase only:
0.51 m. The innovation FDE does not separate them (it rejected 450 direct against 415 reflected code rows);
the slip detector's C/N0 reflection screen does (97 % of the reflected used channels flagged, 5 % of the
direct ones; with the 2-dB code margin 99 % and 10 %). ``[gnss] nlos_code_sigma_factor`` multiplies the code
sigma of the screen's suspects (these tests set it and ``nlos_code_margin_db`` explicitly, whatever the defaults).

These tests run the batch solver on the stretch 230-480 s of that campaign (vehicle moving and stopping in a
WNW street; 3 s of CPU per run): unscreened it is 8.45/11.09 m off (p68/p95), screened (factor 10, margin
2 dB) 2.07/2.14 m.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgo_nav import evaluate, pipeline
from fgo_nav.config import load_config
from fgo_nav.cycle_slip import CycleSlipDetector
from fgo_nav.sim.campaign import run_campaign, write_campaign

SEED = 1
DURATION_S = 600.0
WINDOW_S = (230.0, 480.0)      # seconds after the first epoch
FACTOR = 10.0
MARGIN_DB = 2.0


@pytest.fixture(scope="module")
def urban1(tmp_path_factory):
    """The seed-1 urban canyon (files and the in-memory truth) and its loaded campaign, cut to WINDOW_S."""
    res = run_campaign("urban-canyon", SEED, DURATION_S)
    out = tmp_path_factory.mktemp("urban1")
    files = write_campaign(res, out)
    cfg = load_config(files.config)
    camp = pipeline.load_campaign(cfg, need_base=True, need_imu=True)
    return res, camp


def _window(camp, cfg):
    t0 = camp.epochs[0].t_gps_s
    a, b = t0 + WINDOW_S[0], t0 + WINDOW_S[1]
    imu = camp.imu
    k = (imu.t_gps_s >= a - 1.0) & (imu.t_gps_s <= b + 1.0)
    imu = dataclasses.replace(imu, t_gps_s=imu.t_gps_s[k], accel_mps2=imu.accel_mps2[k],
                              gyro_radps=imu.gyro_radps[k])
    return dataclasses.replace(camp, cfg=cfg, epochs=[e for e in camp.epochs if a <= e.t_gps_s <= b], imu=imu)


def _horizontal(camp, factor: float, margin_db: float) -> dict:
    cfg = camp.cfg
    cfg = dataclasses.replace(cfg, gnss=dataclasses.replace(cfg.gnss, nlos_code_sigma_factor=factor,
                                                            nlos_code_margin_db=margin_db))
    cut = _window(camp, cfg)
    sol = pipeline.solve(cut, "float-rtk-ins", "batch")
    m = evaluate.evaluate(sol, cut.reference, max_dt_s=cfg.evaluation.max_dt_s)
    assert m["n_solution_epochs"] >= 0.95 * (WINDOW_S[1] - WINDOW_S[0])
    return m["horizontal_error_m"]


def test_reflected_code_is_the_common_mode(urban1):
    """Truth check of the cause on this campaign: many used code channels are reflected, all with a positive
    excess of metres, and the screen the fix relies on names nearly all of them and few direct ones."""
    res, camp = urban1
    r = res.rover
    t0 = r.t_tag_gps_s[0]
    col = {s: j for j, s in enumerate(r.sats)}
    excess = (r.code_m - r.code_model_m)[..., 0]
    det = CycleSlipDetector(camp.cfg.cycle_slip.to_params())
    flagged = {True: [0, 0], False: [0, 0]}       # reflected? -> [flagged, total]
    excess_used = []
    for e in camp.epochs:
        det.process(e)
        sus = det.reflection_suspects_with_margin(MARGIN_DB)
        i = int(round(e.t_gps_s - t0))
        used = ((np.asarray(e.el_rad) >= np.radians(camp.cfg.gnss.elevation_mask_deg))
                & (np.nan_to_num(np.asarray(e.cn0_dbhz, float)) >= camp.cfg.gnss.cn0_mask_dbhz)
                & np.isfinite(np.asarray(e.code_m, float)) & (e.base_code_m is not None))
        for j in np.flatnonzero(used):
            nl = bool(r.nlos[i, col[e.sats[j]]])
            flagged[nl][0] += bool(sus[j])
            flagged[nl][1] += 1
            if nl:
                excess_used.append(excess[i, col[e.sats[j]]])
    n_refl, n_direct = flagged[True][1], flagged[False][1]
    assert n_refl > 0.25 * (n_refl + n_direct)          # measured 1250 of 3730
    assert np.mean(excess_used) > 5.0                   # measured +8.5 m
    assert flagged[True][0] > 0.95 * n_refl             # measured 1240 of 1250
    assert flagged[False][0] < 0.15 * n_direct          # measured 254 of 2480


def test_unscreened_code_leaves_the_offset(urban1):
    """The excerpt still shows the defect (guards the test below against a simulator that lost it)."""
    _res, camp = urban1
    h = _horizontal(camp, 1.0, 0.0)
    assert h["p68"] > 5.0, h                            # measured 8.45 m


def test_screened_code_removes_the_offset(urban1):
    _res, camp = urban1
    h = _horizontal(camp, FACTOR, MARGIN_DB)
    assert h["p68"] < 3.0 and h["p95"] < 3.5, h
