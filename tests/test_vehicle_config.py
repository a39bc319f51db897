"""``[constraints]`` keys of the vehicle constraints and their wiring (pipeline and EKF)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from fgo_nav.config import Config, config_from_dict
from fgo_nav.errors import ConfigError
from fgo_nav.records import Solution
from test_vehicle_factors import simulate_planar


def _cfg(**constraints) -> Config:
    return config_from_dict({"constraints": constraints}, check_files=False, require_rover=False)


def test_constraint_keys_defaults_and_values():
    c = _cfg().constraints
    assert (c.nhc_rate_hz, c.stop_states, c.immobility_doppler, c.immobility_doppler_speed_mps) == \
        (10.0, "per-epoch", True, 0.2)
    c = _cfg(nhc_rate_hz=0, stop_states="shared", immobility_doppler=False, immobility_doppler_speed_mps=0.1)
    assert (c.constraints.nhc_rate_hz, c.constraints.stop_states, c.constraints.immobility_doppler,
            c.constraints.immobility_doppler_speed_mps) == (0.0, "shared", False, 0.1)


@pytest.mark.parametrize("table,needle", [({"stop_state": "shared"}, "stop_state"),
                                          ({"nhc_rate": 10}, "nhc_rate"),
                                          ({"stop_states": "alias"}, "stop_states"),
                                          ({"nhc_rate_hz": -1.0}, "nhc_rate_hz"),
                                          ({"immobility_doppler": "yes"}, "immobility_doppler"),
                                          ({"immobility_doppler_speed_mps": 0.0}, "immobility_doppler_speed_mps")])
def test_bad_constraint_keys_name_the_key(table, needle):
    with pytest.raises(ConfigError) as e:
        _cfg(**table)
    assert e.value.section == "constraints" and needle in str(e.value)


def test_pipeline_passes_the_keys_to_the_provider_and_the_ekf_params():
    from fgo_nav import pipeline

    sim = simulate_planar([(5, 0.0, 0.0), (4, 2.5, 0.0)], seed=1)
    epochs = [SimpleNamespace(t_gps_s=float(t)) for t in sim.t_s[sim.every(100)]]
    camp = SimpleNamespace(imu=sim.imu, epochs=epochs)
    (p,) = pipeline.constraint_providers(_cfg(immobility_doppler=False), camp, "float-rtk-ins")
    assert p.params.nhc_rate_hz == 10.0 and not p.stop_tie and not p.share_stop_states
    assert p.doppler_speed_mps is None and not p.immobility.use_doppler
    (p,) = pipeline.constraint_providers(_cfg(), camp, "float-rtk-ins")   # Doppler on, but no initialiser given
    assert p.doppler_speed_mps is None and p.immobility.use_doppler
    (p,) = pipeline.constraint_providers(_cfg(nhc_rate_hz=0, stop_states="tied"), camp, "float-rtk-ins")
    assert p.params.nhc_rate_hz is None and p.stop_tie and not p.share_stop_states
    (p,) = pipeline.constraint_providers(_cfg(nhc_rate_hz=25.0, stop_states="shared"), camp, "float-rtk-ins")
    assert p.params.nhc_rate_hz == 25.0 and p.share_stop_states and not p.stop_tie

    # Doppler confirmation: the initialiser's Doppler speeds, looked up at the epoch times
    init = Solution.empty(len(epochs), "dgnss", "wls")
    init.t_gps_s[:] = [e.t_gps_s for e in epochs]
    init.vel_enu_mps[:] = 0.0
    init.vel_enu_mps[3] = [0.3, 0.4, 0.0]
    init.vel_enu_mps[4] = np.nan
    cfg = _cfg(immobility_doppler=True, immobility_doppler_speed_mps=0.1)
    (p,) = pipeline.constraint_providers(cfg, camp, "float-rtk-ins", init)
    assert p.immobility.use_doppler and p.immobility.doppler_speed_threshold_mps == 0.1
    assert p.doppler_speed_mps(epochs[3].t_gps_s) == pytest.approx(0.5)
    assert np.isnan(p.doppler_speed_mps(epochs[4].t_gps_s)) and p.doppler_speed_mps(epochs[2].t_gps_s) == 0.0
    sp = pipeline.doppler_speeds(init, [epochs[3].t_gps_s + 0.01, epochs[3].t_gps_s + 0.5])
    assert sp[0] == pytest.approx(0.5) and np.isnan(sp[1])

    vp, imm = pipeline.vehicle_constraint_params(_cfg(nhc_rate_hz=5.0, immobility_doppler=True))
    assert vp.nhc_rate_hz == 5.0 and imm.use_doppler
    # direct EKF use keeps the Doppler confirmation off unless asked for (its solve_campaign takes imm above)
    from fgo_nav.estimators.ekf import EkfParams

    assert not EkfParams().immobility.use_doppler

