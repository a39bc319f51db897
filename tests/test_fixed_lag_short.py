"""A fixed-lag window shorter than the stop-confirmation delay (bundled demo campaign, float-rtk-ins).

The immobility detector confirms the first epochs of a stop a few epochs late and the vehicle-constraint
provider then adds their ZUPT/ZARU on those epochs' keys. With ``[solver] lag_s = 1`` the smoother had already
marginalised them and the update failed at epoch 3 ('Attempting to at the key "V0"'). Late factors on keys
older than the window are now dropped (the epochs stay flagged stationary).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from factors import vehicle as fv
from fgo_nav import evaluate, pipeline
from fgo_nav.config import load_config
from fgo_nav.demo import demo_config_path


@pytest.fixture(scope="module")
def demo_campaign():
    cfg = load_config(demo_config_path())
    return cfg, pipeline.load_campaign(cfg, need_imu=True)


def _providers(monkeypatch):
    made = []
    orig = fv.VehicleConstraintProvider.__init__

    def init(self, *a, **k):
        orig(self, *a, **k)
        made.append(self)

    monkeypatch.setattr(fv.VehicleConstraintProvider, "__init__", init)
    return made


def test_fixed_lag_shorter_than_the_stop_confirmation(monkeypatch, demo_campaign):
    cfg, camp = demo_campaign
    made = _providers(monkeypatch)
    short = dataclasses.replace(camp, cfg=cfg.with_overrides(lag_s=1.0))
    assert pipeline.graph_params(short.cfg).lag_s == 1.0
    sol = pipeline.solve(short, "float-rtk-ins", "fixed-lag")
    assert len(made) == 1
    # the demo starts at rest: the first epochs' ZUPT/ZARU arrive after the 0.8-s usable window
    assert made[0].n_late_dropped > 0
    assert sum(made[0].stationary.values()) > 0
    h = evaluate.horizontal_errors(sol, camp.reference).horizontal_m
    assert len(h) > 0.9 * len(camp.epochs)
    assert np.percentile(h, 95) < 0.5


def test_default_lag_keeps_every_late_stop_factor(monkeypatch, demo_campaign):
    cfg, camp = demo_campaign
    made = _providers(monkeypatch)
    pipeline.solve(camp, "float-rtk-ins", "fixed-lag")
    assert len(made) == 1 and made[0].n_late_dropped == 0
