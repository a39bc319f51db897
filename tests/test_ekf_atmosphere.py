"""The EKF and the graph remove a modelled rover-base ionosphere difference exactly once (issue 4: one
measurement model, two estimators).

The rover measurements of a zero-noise simulation get an extra ionospheric delay that the rover's model also
knows (``iono_m``; code delayed, phase advanced), the base side is left alone: an estimator that applies the
modelled single-difference atmosphere once recovers the truth; one that applies it twice (the EKF once
corrected the rover measurements itself and then let the builder correct the single differences again) is off
by the extra delay.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fgo_nav.config import load_config
from fgo_nav.estimators import ekf
from fgo_nav.estimators.graph import GraphParams, solve_graph
from fgo_nav.gnss.geodesy import ecef_to_enu
from fgo_nav.pipeline import load_campaign, spp_params


@pytest.fixture(scope="module")
def ionised(tmp_path_factory):
    from fgo_nav.estimators.spp import solve_dgnss
    from fgo_nav.sim.campaign import simulate_campaign

    d = tmp_path_factory.mktemp("iono")
    files = simulate_campaign(d, scenario="open-sky", seed=5, duration_s=40.0, zero_noise=True)
    camp = load_campaign(load_config(files.config), need_imu=True)
    assert all(e.base_iono_m is not None and e.base_tropo_m is not None for e in camp.epochs if e.has_base)
    out = []
    for e in camp.epochs:
        # 0-2 m at the zenith with the usual obliquity growth, varying over 20 s so that float ambiguities
        # cannot absorb it: far above the tests' tolerance
        t_s = float(e.t_gps_s - camp.epochs[0].t_gps_s)
        extra_m = (1.0 + np.sin(2.0 * np.pi * t_s / 20.0)) / np.maximum(np.sin(np.asarray(e.el_rad, float)), 0.3)
        lam = np.asarray(e.wavelength_m, float)
        out.append(dataclasses.replace(e, code_m=np.asarray(e.code_m, float) + extra_m,
                                       phase_cyc=np.asarray(e.phase_cyc, float) - extra_m / lam,
                                       iono_m=np.asarray(e.iono_m, float) + extra_m))
    return camp, out, solve_dgnss(out, spp_params(camp.cfg))


def _max_horizontal_error_m(sol, ref) -> float:
    truth = np.stack([np.interp(sol.t_gps_s, ref.t_gps_s, ref.pos_ecef_m[:, i]) for i in range(3)], 1)
    enu = np.array([ecef_to_enu(p, q) for p, q in zip(sol.pos_ecef_m, truth)])
    return float(np.max(np.hypot(enu[:, 0], enu[:, 1])))


def _params(camp) -> GraphParams:
    return GraphParams(lever_arm_body_m=tuple(camp.cfg.imu.lever_arm_body_m))


def test_graph_removes_the_modelled_ionosphere_difference(ionised):
    camp, epochs, init = ionised
    sol = solve_graph(epochs, None, _params(camp), "float-rtk", "isam2", init=init)
    assert _max_horizontal_error_m(sol, camp.reference) < 0.01


@pytest.mark.parametrize("mode", ["float-rtk", "dgnss"])
def test_ekf_removes_the_modelled_ionosphere_difference_once(ionised, mode):
    camp, epochs, init = ionised
    sol = ekf.solve_ekf(epochs, camp.imu, _params(camp), mode, init=init)
    # 1-2 mm; 0.6 m (float-rtk) and 5 cm (dgnss) with the ionosphere applied twice
    assert _max_horizontal_error_m(sol, camp.reference) < 0.01
