"""The build side's speed work (issue #4) changes no result, bit for bit.

* :mod:`fgo_nav.slip_prefetch`: the detector whose screen, base side and code position come from a forked
  worker decides exactly as the plain detector (every decision field by bits, the suspects with and without
  margin, the variance factors, the stats), also when the stream is not the expected one or the worker dies.
* :mod:`fgo_nav.forked`: a call computed in a child returns the same value; failures are recomputed here.
* The graph builder's rewritten helpers (``_code_fix``, ``_mask``, ``_cross3``, the per-epoch variance
  factors, ``_sd_atmo``, the median) against the code they replaced, kept here, and a whole float-rtk-ins
  batch solve of a simulated campaign with the old helpers patched back in.
* The pipeline's prefetched initialiser and detector give the solution of the plain path.
"""
from __future__ import annotations

import math
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

import fgo_nav.cycle_slip as cs
from fgo_nav import forked, slip_prefetch
from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
from fgo_nav.estimators import graph
from fgo_nav.records import LLI_SLIP, MotionPrediction

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_cycle_slip import SlipSim, random_slips  # noqa: E402

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")


# --------------------------------------------------------------------------------------------------
# a stream of epochs with slips on both receivers, C/N0 drops (the reflection screen) and predictions
def _stream(seed: int, n_epochs: int, n_sats: int = 10):
    sim = SlipSim(seed, n_sats=n_sats)
    rng = np.random.default_rng(seed + 77)
    n = n_sats
    zero = np.zeros(n)
    eps = [sim.observe(zero, zero, np.zeros(n, int), np.zeros(n, int))]
    preds = [None]
    for k in range(n_epochs):
        dt = float(rng.choice([1.0, 1.0, 2.0]))
        x_before, clk_before = sim.x.copy(), sim.clk_r
        sim.advance(dt)
        rs = random_slips(rng, n, 0.02, 0.05)
        bs = random_slips(rng, n, 0.03, 0.0) if rng.random() < 0.3 else np.zeros(n)
        lli_r = np.where((rs != 0) & (rng.random(n) < 0.7), LLI_SLIP, 0)
        lli_b = np.where((bs != 0) & (rng.random(n) < 0.7), LLI_SLIP, 0)
        ep = sim.observe(rs, bs, lli_r, lli_b)
        # C/N0 with drops (reflections) on the rover and, sometimes, a base difference
        ep.cn0_dbhz = 45.0 + rng.normal(0.0, 1.0, n) - np.where(rng.random(n) < 0.1, rng.uniform(5, 15, n), 0.0)
        ep.base_cn0_dbhz = 46.0 + rng.normal(0.0, 1.0, n)
        if k % 37 == 5:
            ep.cn0_dbhz[rng.integers(0, n)] = np.nan
        eps.append(ep)
        dpos = sim.x - x_before + rng.normal(0, 0.03, 3)
        preds.append(MotionPrediction(dpos, np.eye(3) * 0.03 ** 2, sim.clk_r - clk_before + rng.normal(0, 0.1), 0.01))
    return eps, preds


def _bits(x) -> list:
    return np.asarray(x, float).reshape(-1).view(np.int64).tolist()


def _trace(det, feed, preds, positions=None) -> list:
    out = []
    for j, (e, p) in enumerate(zip(feed, preds)):
        x = None if positions is None else positions[j]
        d = det.process(e, p, x)
        out.append(([(k, v.action, _bits(v.slip_cycles), _bits(v.sigma2_cyc2), v.detected, v.repaired_integer, v.lli)
                     for k, v in d.items()],
                    det.reflection_suspects.tolist(), det.reflection_suspects_with_margin(2.0).tolist(),
                    _bits(det.variance_factor("rover")), _bits(det.variance_factor("base"))))
    out.append((det.stats, det.cs_free_rate()))
    return out


def _prefetcher(params, expected):
    src = slip_prefetch.prefetching(CycleSlipDetector(params).process, expected, min_epochs=1)
    det = src.__self__
    assert isinstance(det, slip_prefetch.PrefetchDetector)
    return det


@pytest.fixture(scope="module")
def stream():
    return _stream(3, 400)


def _params():
    return CycleSlipParams(inertial_aiding=True, nlos_cn0_drop_db=6.0, nlos_envelope_drop_db=10.0,
                           nlos_base_drop_db=8.0)


def test_prefetched_detector_decides_as_the_plain_one(stream):
    eps, preds = stream
    ref = _trace(CycleSlipDetector(_params()), eps, preds)
    det = _prefetcher(_params(), eps)
    got = _trace(det, eps, preds)
    det.close()
    assert got == ref
    st = det.prefetch_stats()
    assert st["fallback"] is None
    assert st["used"]["screen"] == len(eps) and st["used"]["base"] == len(eps) and st["used"]["position"] > 300
    # the stream exercises what the worker computes: base slips, screen flags, variance records
    assert ref[-1][0]["base_slips_detected"] > 0
    assert sum(any(r[2]) for r in ref[:-1]) > 20
    assert ref[-1][0]["repair_attempted"] > 0


def test_prefetch_falls_back_when_the_stream_is_not_the_expected_one(stream):
    eps, preds = stream
    feed = eps[:150] + eps[151:]          # the caller skipped an epoch the worker computed
    fpreds = preds[:150] + preds[151:]
    ref = _trace(CycleSlipDetector(_params()), feed, fpreds)
    det = _prefetcher(_params(), eps)
    got = _trace(det, feed, fpreds)
    assert got == ref
    assert "not the expected epoch" in det.prefetch_stats()["fallback"]
    assert det.prefetch_stats()["used"]["base"] == 150


def test_prefetch_falls_back_when_the_worker_dies(stream):
    eps, preds = stream
    ref = _trace(CycleSlipDetector(_params()), eps, preds)
    det = _prefetcher(_params(), eps)
    got = _trace(det, eps[:40], preds[:40])[:-1]
    os.kill(det._pf["pid"], signal.SIGKILL)
    # the records already in the pipe are still good; then EOF and the local path
    got += _trace(det, eps[40:], preds[40:])
    assert got == ref
    assert det.prefetch_stats()["fallback"] is not None


def test_prefetch_with_given_positions_uses_the_callers(stream):
    eps, preds = stream
    rng = np.random.default_rng(5)
    pos = [None if j % 3 else np.asarray(e.base_pos_ecef_m) + rng.normal(0, 2, 3) for j, e in enumerate(eps)]
    ref = _trace(CycleSlipDetector(_params()), eps, preds, pos)
    det = _prefetcher(_params(), eps)
    got = _trace(det, eps, preds, pos)
    det.close()
    assert got == ref
    assert det.prefetch_stats()["fallback"] is None


def test_prefetching_leaves_other_sources_alone(stream):
    eps, _ = stream
    plain = CycleSlipDetector(_params()).process
    assert slip_prefetch.prefetching(plain, eps[:10]) is plain               # too short to be worth a fork
    lli = graph.LliSlipSource()
    assert slip_prefetch.prefetching(lli, eps, min_epochs=1) is lli
    used = CycleSlipDetector(_params())
    used.process(eps[0])
    assert slip_prefetch.prefetching(used.process, eps, min_epochs=1) == used.process   # not fresh


# --------------------------------------------------------------------------------------------------
def _boom(x):
    raise ValueError(f"bad input {x}")


def _unpicklable(x):
    return lambda: x


def test_forked_call_returns_the_childs_value_or_recomputes():
    a = np.random.default_rng(1).normal(size=(50, 3))
    f = forked.ForkedCall(np.linalg.svd, a)
    got = f.result()
    ref = np.linalg.svd(a)
    assert all(np.array_equal(u, v) for u, v in zip(got, ref))
    assert not f.computed_here and f.child_cpu_s >= 0.0
    with pytest.raises(ValueError, match="bad input 3"):
        forked.ForkedCall(_boom, 3).result()
    g = forked.ForkedCall(_unpicklable, 4)
    assert g.result()() == 4 and g.computed_here
    h = forked.ForkedCall(sum, [1, 2])
    h.cancel()
    with pytest.raises(RuntimeError):
        h.result()


# --------------------------------------------------------------------------------------------------
# the graph builder's helpers against the code they replaced
def _old_code_fix(sat_pos, meas, x0, w, n_iter=10):
    x = np.array(x0, float)
    clk = 0.0
    for _ in range(n_iter):
        los = sat_pos - x
        rho = np.linalg.norm(los, axis=1)
        h = np.hstack([-los / rho[:, None], np.ones((len(rho), 1))])
        r = meas - (rho + clk)
        sw = np.sqrt(w)
        dx, *_ = np.linalg.lstsq(h * sw[:, None], r * sw, rcond=None)
        x += dx[:3]
        clk += dx[3]
        if np.linalg.norm(dx[:3]) < 1e-4:
            break
    return x, clk


def _old_mask(self, e):
    p = self.p
    ok = np.asarray(e.sat_ok, bool).copy()
    ok &= np.isin(np.asarray(e.systems), list(p.systems))
    ok &= np.asarray(e.el_rad) >= np.deg2rad(p.elevation_mask_deg)
    cn0 = np.asarray(e.cn0_dbhz, float)
    ok &= ~(np.isfinite(cn0) & (cn0 < p.cn0_mask_dbhz))
    ok &= np.all(np.isfinite(e.sat_pos_ecef_m), axis=1)
    return ok


def _old_variance_factors(self, e, base=True):
    import factors.gnss as fg
    p = self.p
    vf = fg.variance_factor(e.el_rad, e.cn0_dbhz, p.noise.elev_threshold_deg, p.noise.cn0_ref_dbhz)
    vfb = fg.variance_factor(e.el_rad, e.base_cn0_dbhz if e.base_cn0_dbhz is not None else e.cn0_dbhz,
                             p.noise.elev_threshold_deg, p.noise.cn0_ref_dbhz) if base else None
    return vf, vfb


def _old_sd_atmo(self, e, phase=False):
    if not self.p.sd_tropo_correction or e.base_pos_ecef_m is None or self.origin is None:
        return np.zeros(e.n)
    b_tr = getattr(e, "base_tropo_m", None)
    b_io = getattr(e, "base_iono_m", None)
    if b_tr is not None and b_io is not None:
        sgn = -1.0 if phase else 1.0
        d = (sgn * np.asarray(e.iono_m, float) + np.asarray(e.tropo_m, float)) - \
            (sgn * np.asarray(b_io, float) + np.asarray(b_tr, float))
        return np.nan_to_num(d)
    from fgo_nav.gnss.geodesy import ecef_to_geodetic
    h_b = float(ecef_to_geodetic(np.asarray(e.base_pos_ecef_m, float))[2])
    h_r = float(ecef_to_geodetic(self.origin)[2])
    return np.nan_to_num(np.asarray(e.tropo_m, float)) * (1.0 - math.exp(-(h_b - h_r) / 8400.0))


def test_sd_atmo_equals_the_nan_to_num_form():
    from types import SimpleNamespace

    rng = np.random.default_rng(9)
    b = graph.GraphBuilder.__new__(graph.GraphBuilder)
    b.p = SimpleNamespace(sd_tropo_correction=True)
    b.origin = np.array([-3811174.78, 3566434.28, 3653328.98])
    for trial in range(100):
        n = 12
        e = SimpleNamespace(n=n, base_pos_ecef_m=b.origin + rng.normal(0, 500, 3), iono_m=rng.normal(3, 1, n),
                            tropo_m=rng.normal(2.5, 0.3, n), base_iono_m=rng.normal(3, 1, n),
                            base_tropo_m=rng.normal(2.5, 0.3, n))
        for arr in (e.iono_m, e.tropo_m, e.base_tropo_m):
            arr[rng.random(n) < 0.1] = np.nan
            arr[rng.random(n) < 0.03] = np.inf
        if trial % 2:
            e.base_tropo_m = e.base_iono_m = None
        b._h_cache = None
        for ph in (False, True):
            assert _bits(graph.GraphBuilder._sd_atmo(b, e, ph)) == _bits(_old_sd_atmo(b, e, ph))


def test_code_fix_and_cross_are_the_old_arithmetic():
    rng = np.random.default_rng(11)
    for _ in range(300):
        n = int(rng.integers(5, 16))
        x_true = rng.normal(0, 1, 3) * 6.4e6 / math.sqrt(3)
        sat = rng.normal(0, 1, (n, 3)) * 2.6e7
        meas = np.linalg.norm(sat - x_true, axis=1) + rng.normal(0, 3, n) + 1e4
        w = rng.uniform(0.1, 2.0, n)
        x0 = x_true + rng.normal(0, 10.0 ** rng.uniform(0, 5), 3)
        a, b = graph._code_fix(sat, meas, x0, w), _old_code_fix(sat, meas, x0, w)
        assert _bits(a[0]) == _bits(b[0]) and _bits(a[1]) == _bits(b[1])
        u, v = rng.normal(0, 10.0 ** rng.uniform(-3, 3), (2, 3))
        assert _bits(graph._cross3(u, v)) == _bits(np.cross(u, v))
    assert _bits(graph._median(np.array([3.0, 1.0, 2.0, 8.0]))) == _bits(float(np.median([3.0, 1.0, 2.0, 8.0])))


def test_suspects_with_margin_equal_the_nan_to_num_form():
    det = CycleSlipDetector(_params())
    rng = np.random.default_rng(2)
    for trial in range(200):
        n = int(rng.integers(1, 20))
        dfc = rng.normal(5.0, 6.0, (3, n))
        dfc[rng.random((3, n)) < 0.2] = np.nan
        dfc[rng.random((3, n)) < 0.05] = np.inf
        dfc[rng.random((3, n)) < 0.05] = -np.inf
        det._cn0_deficit = dfc
        det._suspect = rng.random(n) < 0.1
        margin = float(rng.choice([0.5, 2.0, 1e301]))
        ref = det._suspect.copy()
        p = det.params
        for row, thr in enumerate((p.nlos_cn0_drop_db, p.nlos_envelope_drop_db, p.nlos_base_drop_db)):
            ref |= np.nan_to_num(dfc[row], nan=-np.inf) > thr - margin
        assert det.reflection_suspects_with_margin(margin).tolist() == ref.tolist()


@pytest.fixture(scope="module")
def sim_campaign(tmp_path_factory):
    from fgo_nav import pipeline
    from fgo_nav.config import load_config
    from fgo_nav.sim.campaign import simulate_campaign

    d = tmp_path_factory.mktemp("build_speed_sim")
    files = simulate_campaign(d, scenario="urban-canyon", seed=1, duration_s=45.0)
    cfg = load_config(files.config)
    return cfg, pipeline.load_campaign(cfg, need_base=True, need_imu=True)


def _solution_bits(sol) -> dict:
    out = {k: _bits(getattr(sol, k)) for k in ("pos_ecef_m", "vel_enu_mps", "rpy_rad", "clock_m", "std_enu_m")}
    out["n_sats"] = np.asarray(sol.n_sats).tolist()
    out["stats"] = repr({k: v for k, v in sol.stats.items() if k not in ("timing_s", "slip_prefetch")})
    return out


def test_graph_build_identical_with_the_old_helpers(sim_campaign, monkeypatch):
    from fgo_nav import pipeline

    cfg, camp = sim_campaign
    monkeypatch.setattr(slip_prefetch, "ENABLED", False)
    new = _solution_bits(pipeline.solve(camp, "float-rtk-ins", "batch"))
    monkeypatch.setattr(graph, "_code_fix", _old_code_fix)
    monkeypatch.setattr(graph, "_cross3", np.cross)
    monkeypatch.setattr(graph, "_median", lambda x: float(np.median(x)))
    monkeypatch.setattr(graph.GraphBuilder, "_mask", _old_mask)
    monkeypatch.setattr(graph.GraphBuilder, "_variance_factors", _old_variance_factors)
    monkeypatch.setattr(graph.GraphBuilder, "_sd_atmo", _old_sd_atmo)
    old = _solution_bits(pipeline.solve(camp, "float-rtk-ins", "batch"))
    assert new == old
    assert np.isfinite(np.asarray(camp.epochs[0].cn0_dbhz, float)).any()


def test_pipeline_prefetch_gives_the_plain_solution(sim_campaign, monkeypatch):
    from fgo_nav import pipeline

    cfg, camp = sim_campaign
    monkeypatch.setattr(slip_prefetch, "ENABLED", False)
    monkeypatch.setattr(forked, "ENABLED", False)
    plain = _solution_bits(pipeline.solve(camp, "float-rtk-ins", "batch"))
    monkeypatch.setattr(slip_prefetch, "ENABLED", True)
    monkeypatch.setattr(forked, "ENABLED", True)
    monkeypatch.setattr(slip_prefetch, "MIN_EPOCHS", 1)
    camp.init_future = forked.ForkedCall(pipeline.graph_initialiser, cfg, camp.epochs)
    sol = pipeline.solve(camp, "float-rtk-ins", "batch")
    assert _solution_bits(sol) == plain
    assert camp.init_future is None and "initialiser_child_cpu_s" in camp.load_s
    assert sol.stats["slip_prefetch"]["fallback"] is None
    assert sol.stats["slip_prefetch"]["used"]["base"] > 30


def test_prefetch_stops_on_a_reset_from_outside(stream):
    eps, preds = stream
    ref_det = CycleSlipDetector(_params())
    ref = _trace(ref_det, eps[:100], preds[:100])[:-1]
    ref_det.reset()
    ref += _trace(ref_det, eps[100:], preds[100:])
    det = _prefetcher(_params(), eps)
    got = _trace(det, eps[:100], preds[:100])[:-1]
    det.reset()
    got += _trace(det, eps[100:], preds[100:])
    assert got == ref
    assert "reset" in det.prefetch_stats()["fallback"]


def _slow_in_child(parent_pid):
    import time

    if os.getpid() != parent_pid:
        time.sleep(60.0)
    return 7


def test_a_silent_child_is_killed_and_the_value_computed_here(monkeypatch):
    import time

    monkeypatch.setattr(forked, "TIMEOUT_S", 0.5)
    t0 = time.perf_counter()
    f = forked.ForkedCall(_slow_in_child, os.getpid())
    assert f.result() == 7 and f.computed_here
    assert time.perf_counter() - t0 < 30.0


def test_a_silent_worker_stops_the_prefetch(stream, monkeypatch):
    import time

    eps, preds = stream
    ref = _trace(CycleSlipDetector(_params()), eps[:60], preds[:60])
    monkeypatch.setattr(slip_prefetch, "TIMEOUT_S", 0.5)
    monkeypatch.setattr(slip_prefetch, "_worker", lambda expected, params, wfd: time.sleep(60.0))
    det = _prefetcher(_params(), eps)
    got = _trace(det, eps[:60], preds[:60])
    assert got == ref
    assert det.prefetch_stats()["fallback"] is not None
