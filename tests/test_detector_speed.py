"""The cycle-slip detector's fast scalar helpers give the numpy results bit for bit.

The detector replaced ``np.median``, ``np.linalg.norm`` and the chain's full-scan pruning by cheaper
equivalents (issue #4). These tests check each helper against numpy on random data (NaN, even/odd sizes,
ties, signed zeros), and run whole detector campaigns twice - with the fast helpers and with the numpy
calls patched back in - requiring every decision field, the suspects and the stats to be identical.
(The identity against the pre-change module on the urban and 1-h campaigns was checked by
/tmp/detspeed/check.sh; see the helper notes.)
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

import fgo_nav.cycle_slip as cs
from fgo_nav.cycle_slip import CycleSlipParams

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_cycle_slip import run_campaign  # noqa: E402
from test_cycle_slip_steady import _run as run_steady  # noqa: E402


def _bits(x: float) -> int:
    return int(np.float64(x).view(np.int64))


def test_median_is_numpys_bit_for_bit():
    rng = np.random.default_rng(3)
    for trial in range(3000):
        n = int(rng.integers(1, 25))
        x = rng.normal(0.0, 10.0 ** rng.uniform(-4, 3), n)
        if trial % 5 == 0:
            x = np.round(x, 1)                       # ties
        if trial % 7 == 0:
            x[rng.integers(0, n)] = np.nan
        if trial % 11 == 0:
            x[rng.integers(0, n)] = np.inf
        ref = float(np.median(x))
        got = cs._median(x)
        assert type(got) is float
        assert (math.isnan(ref) and math.isnan(got)) or _bits(got) == _bits(ref), (x, got, ref)


def test_median_of_empty_keeps_numpys_nan():
    with pytest.warns(RuntimeWarning):
        assert math.isnan(cs._median(np.zeros(0)))


def test_norms_are_numpys_bit_for_bit():
    rng = np.random.default_rng(4)
    for _ in range(3000):
        scale = 10.0 ** rng.uniform(-3, 8)
        v = rng.normal(0.0, scale, 3)
        assert _bits(cs._vnorm(v)) == _bits(float(np.linalg.norm(v)))
        # a strided view (dx[:3] of a longer vector) too
        w = rng.normal(0.0, scale, 7)[::2]
        assert _bits(cs._vnorm(w[:3])) == _bits(float(np.linalg.norm(w[:3])))
        d = rng.normal(0.0, scale, (int(rng.integers(1, 30)), 3))
        assert np.array_equal(cs._rownorm(d).view(np.int64), np.linalg.norm(d, axis=1).view(np.int64))


def test_cross_flatnonzero_and_cond_are_numpys_bit_for_bit():
    rng = np.random.default_rng(6)
    for _ in range(2000):
        u = rng.normal(size=3)
        e = rng.normal(size=(int(rng.integers(1, 25)), 3))
        up = rng.normal(size=3)
        assert np.array_equal(cs._cross_rows(u, e), np.cross(u[None, :], e))
        assert np.array_equal(cs._cross_rows(u, e) @ up, np.cross(u[None, :], e) @ up)
        m = rng.random(int(rng.integers(0, 30))) < 0.4
        assert np.array_equal(cs._flatnz(m), np.flatnonzero(m))
        a = rng.normal(size=(int(rng.integers(5, 20)), 4))
        if rng.random() < 0.2:
            a[:, 3] = a[:, 2] * 1e-9            # near-singular
        n_ = a.T @ a
        assert _bits(cs._cond2(n_)) == _bits(float(np.linalg.cond(n_)))
    assert cs._cond2(np.zeros((4, 4))) == np.linalg.cond(np.zeros((4, 4))) == math.inf
    for f in (cs._cond2, np.linalg.cond):           # both refuse a NaN matrix alike
        with pytest.raises(np.linalg.LinAlgError):
            f(np.full((4, 4), np.nan))


def test_chain_pruning_matches_the_full_scan():
    rng = np.random.default_rng(5)
    ch = cs._Chain()
    for idx in range(700):
        if rng.random() < 0.2:
            ch.add(idx, None, None)
        else:
            ch.add(idx, rng.normal(size=4), np.eye(4) * rng.random())
        assert set(ch.cum) == set(range(max(0, idx - 200), idx + 1))


def _numpy_helpers(monkeypatch):
    monkeypatch.setattr(cs, "_median", lambda x: float(np.median(x)))
    monkeypatch.setattr(cs, "_vnorm", lambda v: float(np.linalg.norm(v)))
    monkeypatch.setattr(cs, "_rownorm", lambda d: np.linalg.norm(d, axis=1))


def _digest(records, det):
    rows = [(k, d.action, _bits(d.slip_cycles), _bits(d.sigma2_cyc2), d.detected, d.repaired_integer, d.lli)
            for k, _sd, _s, _n, d in records]
    st = {k: v for k, v in det.stats.items()}
    return rows, st, det.cs_free_rate(), det.variance_factor("rover"), det.variance_factor("base")


@pytest.mark.parametrize("aiding,give_position", [(True, True), (True, False), (False, False)])
def test_detector_decisions_identical_with_numpy_helpers(monkeypatch, aiding, give_position):
    fast = _digest(*run_campaign(21, 300, aiding, give_position=give_position))
    with monkeypatch.context() as m:
        _numpy_helpers(m)
        ref = _digest(*run_campaign(21, 300, aiding, give_position=give_position))
    assert fast == ref
    # the campaign exercises the decisions it compares: slips, repairs and arcs of every kind
    assert sum(r[4] for r in fast[0]) > 50 and sum(r[5] for r in fast[0]) > 20
    assert fast[1]["repair_accepted"] > 0 and fast[1]["rover_slips_detected"] > 0


def test_steady_reflection_decisions_identical_with_numpy_helpers(monkeypatch):
    params = CycleSlipParams()

    def digest(out):
        return [sorted((k, d.action, _bits(d.slip_cycles), _bits(d.sigma2_cyc2), d.detected, d.repaired_integer)
                       for k, d in dec.items()) for dec in out]

    fast, _refl, _cand, _k = run_steady(params, cand_change_cyc=0.2)
    with monkeypatch.context() as m:
        _numpy_helpers(m)
        ref, *_ = run_steady(params, cand_change_cyc=0.2)
    assert digest(fast) == digest(ref)
