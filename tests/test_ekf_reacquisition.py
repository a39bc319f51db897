"""EKF ambiguity states across a loss of lock and re-acquisition (simulated suburban seed 5).

On this campaign G30 is NLOS at 28-31 s and loses lock at 32-35 s; the rover phase comes back 338,563 cycles
away (``events.csv``). The EKF must carry the right DD ambiguity after the re-acquisition, both when the
detector opens a new arc (the pipeline's detector) and when an arc is wrongly continued across the outage (a
missed loss of lock: the filter's adaptation step must re-open the state at the value the phase gives, not
only inflate its variance around a mean that is 338,563 cycles off). The DD errors are checked against the
simulator's ``ambiguities.csv``, the position against ``truth_gnss.csv``.
"""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest

from fgo_nav import pipeline
from fgo_nav.config import load_config
from fgo_nav.estimators import ekf
from fgo_nav.estimators.fixing import load_truth_ambiguities, truth_dd
from fgo_nav.evaluate import horizontal_errors
from fgo_nav.records import ARC_CONTINUE, SlipDecision

MODE = "float-rtk-ins"
CH = ("G30", "L1")
N_EPOCHS = 60               # the loss of lock ends at 35 s: 25 epochs after it


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    from fgo_nav.sim.campaign import simulate_campaign

    d = tmp_path_factory.mktemp("sub5")
    simulate_campaign(d, "suburban", 5, 300.0)
    cfg = load_config(d / "config.toml")
    # GLONASS stays float in metres and has no DD: the DD check is over G/E/C/J as in benchmarks/bench_stops.py
    cfg = dataclasses.replace(cfg, gnss=dataclasses.replace(cfg.gnss, systems=("G", "E", "C", "J")))
    camp = pipeline.load_campaign(cfg, need_base=True, need_imu=True)
    camp = dataclasses.replace(camp, epochs=camp.epochs[:N_EPOCHS])
    with open(d / "events.csv", newline="") as fh:
        events = list(csv.DictReader(fh))
    return camp, load_truth_ambiguities(d / "ambiguities.csv"), events


class _Recorder:
    wants_ambiguities = True

    def __init__(self):
        self.rows = []

    def __call__(self, i, row):
        self.rows.append(row)


class _MissedLossOfLock:
    """The pipeline's detector, except that it reports ``CH`` slip-free within [t0, t1] (a missed loss of lock:
    the builder then continues the pre-outage arc across the outage)."""

    def __init__(self, source, t0, t1):
        self.source, self.t0, self.t1 = source, t0, t1

    def __call__(self, epoch, prediction=None, rover_pos_ecef_m=None):
        d = dict(self.source(epoch, prediction, rover_pos_ecef_m) or {})
        if self.t0 <= epoch.t_gps_s <= self.t1 and CH in d:
            d[CH] = SlipDecision(action=ARC_CONTINUE)
        return d


def _run(camp, monkeypatch=None, t_miss=None):
    if t_miss is not None:
        real = pipeline.slip_source
        monkeypatch.setattr(pipeline, "slip_source",
                            lambda cfg, mode: _MissedLossOfLock(real(cfg, mode), *t_miss))
    rec = _Recorder()
    sol = ekf.solve_campaign(camp, MODE, on_epoch=rec)
    return sol, rec.rows


def _g30_dd_errors(rows, truth, t_from):
    """[(t, DD error [cycles])] of G30 against its constellation's reference, epochs after ``t_from``."""
    out = []
    for row in rows:
        t = float(row["t_gps_s"])
        amb, ref = row["ambiguities"], row["ambiguity_refs"].get(("G", "L1"))
        if t < t_from or CH not in amb or ref is None or (ref, "L1") not in amb or ref == CH[0]:
            continue
        tr = truth_dd(truth, ref, CH[0], "L1", t)
        if tr is not None:
            out.append((t, amb[CH] - amb[(ref, "L1")] - tr))
    return out


def _horizontal_errors(sol, reference, t_from):
    m = horizontal_errors(sol, reference)
    return m.horizontal_m[m.t_gps_s >= t_from]


def _loss_of_lock(events, t0):
    ev = [e for e in events if e["type"] == "loss_of_lock" and e["sat"] == CH[0] and e["band"] == CH[1]
          and float(e["t_start_gps_s"]) - t0 < N_EPOCHS]
    assert len(ev) == 1, "the campaign no longer has G30's loss of lock in its first minute"
    return float(ev[0]["t_start_gps_s"]), float(ev[0]["t_end_gps_s"]), int(ev[0]["size_cycles"])


def test_new_arc_after_loss_of_lock_has_the_right_dd(campaign):
    camp, truth, events = campaign
    t0 = camp.epochs[0].t_gps_s
    _, t_end, size = _loss_of_lock(events, t0)
    assert abs(size) > 1000
    sol, rows = _run(camp)
    before = _g30_dd_errors(rows, truth, t0)
    after = _g30_dd_errors(rows, truth, t_end + 1.0)
    assert len([e for t, e in before if t < t_end]) >= 10 and len(after) >= 20
    assert max(abs(e) for _, e in after) < 1.5, after[:5]
    h = _horizontal_errors(sol, camp.reference, t_end)
    assert h.size >= 20 and np.percentile(h, 95) < 0.3


def test_wrongly_continued_arc_is_reopened_at_the_phase(campaign, monkeypatch):
    """A missed loss of lock: the EKF's state is 338,563 cycles off at re-acquisition. The adaptation step
    must bring the DD back within the float precision within a few epochs and use the channel again."""
    camp, truth, events = campaign
    t0 = camp.epochs[0].t_gps_s
    t_lol, t_end, size = _loss_of_lock(events, t0)
    ref_sol, _ = _run(camp)
    sol, rows = _run(camp, monkeypatch, (t_lol - 5.0, t_end + 3.0))
    errs = _g30_dd_errors(rows, truth, t_end)
    # the missed loss of lock did reach the filter: the first epochs after it carry the whole jump
    assert abs(abs(errs[0][1]) - abs(size)) < 0.01 * abs(size)
    late = [e for t, e in errs if t >= t_end + 5.0]
    assert len(late) >= 20
    assert max(abs(e) for e in late) < 1.5, late[:5]
    rejected = [r for r in sol.stats["fde_rejections"] if r["sat"] == CH[0] and r["kind"] == "phase"
                and r["t_gps_s"] >= t_end + 5.0]
    assert len(rejected) <= 3
    assert 1 <= sol.stats["constraints"]["ambiguity_resets"] <= 3
    h, h_ref = (_horizontal_errors(s, camp.reference, t_end) for s in (sol, ref_sol))
    assert np.percentile(h, 95) < 0.3
    assert np.percentile(h, 95) < np.percentile(h_ref, 95) + 0.05
