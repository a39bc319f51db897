"""Simulated campaigns through the real pipeline: zero-noise consistency of standalone and DGNSS (issue 3)."""

from __future__ import annotations

import numpy as np
import pytest

from fgo_nav.config import load_config
from fgo_nav.estimators.spp import solve_dgnss, solve_standalone
from fgo_nav.gnss.geodesy import ecef_to_enu
from fgo_nav.pipeline import load_campaign, spp_params


@pytest.fixture(scope="module")
def zero_noise_campaign(tmp_path_factory):
    from fgo_nav.sim.campaign import simulate_campaign

    d = tmp_path_factory.mktemp("sim0")
    files = simulate_campaign(d, scenario="suburban", seed=3, duration_s=90.0, zero_noise=True)
    return load_campaign(load_config(files.config))


def _errors(sol, ref):
    ok = np.isfinite(sol.pos_ecef_m[:, 0])
    # truth at the solution epochs (the truth file is at the IMU rate; interpolate linearly)
    truth = np.stack([np.interp(sol.t_gps_s[ok], ref.t_gps_s, ref.pos_ecef_m[:, i]) for i in range(3)], 1)
    return np.array([ecef_to_enu(p, q) for p, q in zip(sol.pos_ecef_m[ok], truth)]), ok


@pytest.mark.parametrize("solver", [solve_standalone, solve_dgnss])
def test_zero_noise_recovers_truth_within_1cm(zero_noise_campaign, solver):
    camp = zero_noise_campaign
    sol = solver(camp.epochs, spp_params(camp.cfg))
    e, ok = _errors(sol, camp.reference)
    assert ok.mean() > 0.95
    assert np.max(np.hypot(e[:, 0], e[:, 1])) < 0.01
    assert np.max(np.abs(e[:, 2])) < 0.01
