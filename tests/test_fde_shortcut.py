"""The FDE shortcut (graph ``FDE_SHORTCUT``): an epoch whose innovation test provably rejects nothing skips the
joint marginal, and the decisions and solutions stay those of the full test.

With whitened rows the innovation covariance is ``C = A P A^T + I >= A P_lb A^T + I >= I`` for the additive part
``P_lb`` of the predicted covariance (process noise, clock noise/reset prior, tie and new-arc variances), so
``r^T C^-1 r <= r^T (A P_lb A^T + I)^-1 r <= ||r||^2``.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import synthetic as syn
from fgo_nav.estimators import fde as F
from fgo_nav.estimators import graph as G
from fgo_nav.gnss.constants import C_MPS


def params(**kw) -> G.GraphParams:
    kw.setdefault("imu_earth_rotation", False)   # the generator has no Earth rate
    return G.GraphParams(**kw)


def _sse(a, p, r) -> float:
    """r^T (A P A^T + I)^-1 r by an independent route (numpy solve on the full matrices)."""
    c = a @ p @ a.T + np.eye(len(r))
    return float(r @ np.linalg.solve(c, r))


# --------------------------------------------------------------------------------------------------
# the bound on random problems, in the layout _fde_filter builds

# layout: pose 6, velocity 3, clock 1, drift 1, a tied ambiguity 1, an existing ambiguity 1, a new arc 1
_IDX = {"x": (0, 6), "v": (6, 9), "c": (9, 10), "d": (10, 11), "tie": (11, 12), "amb": (12, 13), "new": (13, 14)}
_N_MARG = 13    # coordinates from the joint marginal (all but the new arc)
_N_ALL = 14


def _fake_epoch(rng, clock_reset: bool, motion: str):
    """A fake increment (process noise, clock, tie and new-arc sigmas) and the exact predicted covariance that
    _fde_filter forms from a random joint marginal: P = Z (T M T^T + Q) Z + D."""
    keys = SimpleNamespace(x="x", v="v", a=None, c="c", d="d")
    # coordinate scales: attitude [rad], position [m], velocity [m/s], clock [s], drift [s/s], ambiguities [m]
    scale = np.r_[np.full(3, 0.01), np.full(3, 0.5), np.full(3, 0.2), 1e-9, 1e-10, 0.3, 0.3]
    b = rng.standard_normal((_N_MARG, _N_MARG + 3)) * (scale * rng.uniform(0.05, 3.0, _N_MARG))[:, None]
    marg = b @ b.T                                  # the joint marginal: PSD, correlated
    g = rng.standard_normal((9, 9)) * 0.1
    q = g @ g.T + 1e-4 * np.eye(9)
    t = np.eye(9) + 0.1 * rng.standard_normal((9, 9))
    dt, qclk = 1.0, np.array([[4e-18, 1e-19], [1e-19, 2e-19]]) * rng.uniform(0.5, 2.0)
    tie_sig, new_sig = rng.uniform(0.01, 0.5), rng.uniform(1.0, 30.0)
    proc = {"clock": (dt, qclk)}
    if clock_reset:
        proc["clock_reset"] = True
    pm = marg.copy()
    if motion == "imu":
        proc["imu"] = (t, q)
        pm = G._block_transform(pm, np.arange(9), t)
        pm[:9, :9] += q
    else:   # per-key process noise (no motion model)
        proc["x"], proc["v"] = q[:6, :6], q[6:, 6:]
        pm[:6, :6] += q[:6, :6]
        pm[6:9, 6:9] += q[6:, 6:]
    pm = G._block_transform(pm, np.array([9, 10]), np.array([[1.0, dt], [0.0, 1.0]]))
    pm[9:11, 9:11] += qclk
    pclk = params()
    if clock_reset:
        pm[9, :] = 0.0
        pm[:, 9] = 0.0
        pm[9, 9] = (pclk.clock_prior_sigma_m / C_MPS) ** 2
    pm[11, 11] += tie_sig ** 2
    p = np.zeros((_N_ALL, _N_ALL))
    p[:_N_MARG, :_N_MARG] = pm
    p[13, 13] = new_sig ** 2
    inc = SimpleNamespace(process_cov=proc, new_amb_sigma={"tie": ("old", tie_sig), "new": (None, new_sig)})
    return inc, keys, {"tie": tie_sig}, ["new"], p


def _additive_full(inc, keys, idx, tie, extra, n_all, clock_reset, p_set) -> np.ndarray:
    """graph._fde_additive_cov in the full layout."""
    cols, block = G._fde_additive_cov(inc, keys, idx, tie, extra, clock_reset, p_set)
    out = np.zeros((n_all, n_all))
    out[np.ix_(cols, cols)] = block
    return out


def _min_scaled_eig(d: np.ndarray, p: np.ndarray) -> float:
    """Smallest eigenvalue of d scaled by p's standard deviations (the clock is in seconds, the pose in metres)."""
    sd = np.sqrt(np.maximum(np.diag(p), 1e-300))
    return float(np.linalg.eigvalsh(d / np.outer(sd, sd)).min())


def _rows(rng, m: int) -> np.ndarray:
    """Whitened rows: code/phase rows touch the position, clock and (phase) one ambiguity; sigma 0.3 m / 3 mm."""
    a = np.zeros((m, _N_ALL))
    for i in range(m):
        los = rng.standard_normal(3)
        los /= np.linalg.norm(los)
        sig = 0.3 if i % 2 == 0 else 0.003
        a[i, 3:6] = los / sig
        a[i, 9] = C_MPS / sig
        if i % 2:
            a[i, rng.choice([11, 12, 13])] = 0.19 / sig
    return a


@pytest.mark.parametrize("motion", ["imu", "per-key"])
@pytest.mark.parametrize("clock_reset", [False, True])
def test_additive_part_is_a_lower_bound_and_the_bounds_hold(motion, clock_reset):
    rng = np.random.default_rng(11 + 2 * clock_reset + (motion == "imu"))
    p_set = params()
    n_skip = 0
    for trial in range(40):
        inc, keys, tie, extra, p = _fake_epoch(rng, clock_reset, motion)
        p_lb = _additive_full(inc, keys, _IDX, tie, extra, _N_ALL, clock_reset, p_set)
        # P - P_lb = Z T M T^T Z: positive semi-definite
        assert _min_scaled_eig(p - p_lb, p) >= -1e-9, trial
        m = int(rng.integers(6, 20))
        a = _rows(rng, m)
        # white innovations of a random scale (skips and full tests both occur), every fourth with a blunder
        r = rng.standard_normal(m) * rng.uniform(0.3, 1.5)
        if trial % 4 == 0:
            r[rng.integers(m)] += 15.0
        exact, lower, ident = _sse(a, p, r), _sse(a, p_lb, r), float(r @ r)
        assert exact <= lower * (1 + 1e-9) + 1e-12
        assert lower <= ident * (1 + 1e-9) + 1e-12
        skip = G._fde_cannot_reject(inc, keys, _IDX, tie, extra, a, r, clock_reset, p_set)
        full = F.innovation_test(a, r, p, p_set.fde_pfa_global, p_set.fde_pfa_local, min_keep=p_set.fde_min_keep)
        # the skip is "a bound is below the threshold less the margin" (to the rounding of the two routes)
        thr = F._chi2_quantile(1 - p_set.fde_pfa_global, m) * (1 - G._FDE_BOUND_MARGIN)
        if skip:
            n_skip += 1
            assert full == [], trial
            assert lower <= thr * (1 + 1e-9), trial
        else:
            assert ident > thr and lower > thr * (1 - 1e-9), trial
    assert 0 < n_skip < 40


def test_an_outlier_is_never_skipped():
    rng = np.random.default_rng(5)
    p_set = params()
    inc, keys, tie, extra, p = _fake_epoch(rng, False, "imu")
    m = 14
    a = _rows(rng, m)
    r = 0.5 * rng.standard_normal(m)
    assert G._fde_cannot_reject(inc, keys, _IDX, tie, extra, a, r, False, p_set)
    r[4] += 20.0        # a 20-sigma code blunder: no bound can hide it
    assert not G._fde_cannot_reject(inc, keys, _IDX, tie, extra, a, r, False, p_set)
    rej = F.innovation_test(a, r, p, p_set.fde_pfa_global, p_set.fde_pfa_local, min_keep=p_set.fde_min_keep)
    assert rej[:1] == [4]


def test_few_rows_skip_and_counts():
    rng = np.random.default_rng(2)
    p_set = params()
    inc, keys, tie, extra, p = _fake_epoch(rng, False, "imu")
    a = _rows(rng, 4)
    r = np.array([50.0, -40.0, 30.0, 0.0])     # blunders, but no more rows than fde_min_keep (4): nothing to reject
    assert F.innovation_test(a, r, p, min_keep=p_set.fde_min_keep) == []
    counter = SimpleNamespace()
    assert G._fde_cannot_reject(inc, keys, _IDX, tie, extra, a, r, False, p_set, counter)
    a = _rows(rng, 8)
    assert not G._fde_cannot_reject(inc, keys, _IDX, tie, extra, a, np.full(8, 9.0), False, p_set, counter)
    assert counter.fde_shortcut_counts == {"few_rows": 1, "identity": 0, "additive": 0, "full": 1}


def test_overlapping_layout_gives_no_additive_bound():
    rng = np.random.default_rng(3)
    p_set = params()
    inc, keys, tie, extra, p = _fake_epoch(rng, False, "imu")
    bad = dict(_IDX, tie=_IDX["c"])        # a tie on the clock's coordinate: not a layout _fde_filter builds
    with pytest.raises(ValueError):
        G._fde_additive_cov(inc, keys, bad, tie, extra, False, p_set)
    a = _rows(rng, 10)
    r = np.full(10, 1.6)                   # ||r||^2 = 25.6 above the 13.4 threshold: only the bound could skip
    assert G._fde_cannot_reject(inc, keys, _IDX, tie, extra, a, r, False, p_set)
    assert not G._fde_cannot_reject(inc, keys, bad, tie, extra, a, r, False, p_set)
    assert G._fde_cannot_reject(inc, keys, bad, tie, extra, a, r / 2, False, p_set)   # ||r||^2 6.4: passes


# --------------------------------------------------------------------------------------------------
# whole campaigns: shortcut on and off give the same rejections and solutions


@pytest.fixture(scope="module")
def noisy_campaign():
    """30 s drive, code/phase noise, two code blunders and a flagged slip."""
    epochs, imu, truth = syn.generate(duration_s=30, seed=5, code_sigma_m=0.9, phase_sigma_m=0.005,
                                      doppler_sigma_mps=0.05, outliers={(10, "G07"): 15.0, (20, "E11"): -12.0},
                                      slips={(15, "G09"): 7})
    return epochs, imu, truth, syn.noisy_init(truth, 1.0)


def _solve(monkeypatch, campaign, mode, solver, shortcut: bool):
    epochs, imu, truth, init = campaign
    monkeypatch.setattr(G, "FDE_SHORTCUT", shortcut)
    builders = []
    orig = G._fde_filter

    def spy(inc, s, builder, p):
        builders.append(builder)
        return orig(inc, s, builder, p)

    monkeypatch.setattr(G, "_fde_filter", spy)
    kw = {"lever_arm_body_m": tuple(truth.lever_arm_body_m)} if mode.endswith("-ins") else {}
    sol = G.solve_graph(epochs, imu if mode.endswith("-ins") else None, params(**kw), mode, solver, init=init)
    monkeypatch.setattr(G, "_fde_filter", orig)
    counts = getattr(builders[-1], "fde_shortcut_counts", None) if builders else None
    return sol, counts


@pytest.mark.parametrize("mode, solver", [("float-rtk-ins", "batch"), ("float-rtk", "fixed-lag"),
                                          ("float-rtk-ins", "isam2")])
def test_campaign_same_rejections_and_solution(monkeypatch, noisy_campaign, mode, solver):
    off, c_off = _solve(monkeypatch, noisy_campaign, mode, solver, False)
    on, c_on = _solve(monkeypatch, noisy_campaign, mode, solver, True)
    assert c_off is None
    # both outliers are found, by the full test (their epochs are not skipped)
    t0 = noisy_campaign[0][0].t_gps_s
    got = {(int(round(r["t_gps_s"] - t0)), r["sat"], r["kind"]) for r in on.stats["fde_rejections"]}
    assert {(10, "G07", "code"), (20, "E11", "code")} <= got
    assert on.stats["fde_rejections"] == off.stats["fde_rejections"]
    assert on.stats["outliers_rejected"] == off.stats["outliers_rejected"]
    # some epochs skipped, some tested in full
    assert c_on["full"] >= 2 and c_on["identity"] + c_on["additive"] + c_on["few_rows"] >= 10, c_on
    np.testing.assert_array_equal(on.pos_ecef_m, off.pos_ecef_m)
    np.testing.assert_array_equal(on.vel_enu_mps, off.vel_enu_mps)
    np.testing.assert_array_equal(on.clock_m, off.clock_m)
    # batch: the forward-pass std of a skipped epoch comes from the pose's own marginal, not from the next
    # epoch's joint marginal: the same covariance to rounding
    np.testing.assert_allclose(on.std_enu_m, off.std_enu_m, rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("mode", ["float-rtk-ins", "float-rtk"])
def test_full_test_sees_every_skipped_epoch_pass(monkeypatch, noisy_campaign, mode):
    """On real increments (IMU process noise, clock, ties, new arcs): where the shortcut would skip, the full
    test rejects nothing, the exact statistic is below the bound, and P - P_lb is PSD."""
    records = []
    orig_bound, orig_test = G._fde_cannot_reject, F.innovation_test

    def bound_spy(inc, keys, idx, tie_sig, extra, a_rows, r, clock_reset, p, builder=None):
        verdict = orig_bound(inc, keys, idx, tie_sig, extra, a_rows, r, clock_reset, p)
        p_lb = _additive_full(inc, keys, idx, tie_sig, extra, a_rows.shape[1], clock_reset, p)
        records.append({"skip": verdict, "a": a_rows.copy(), "r": r.copy(), "p_lb": p_lb, "exact": None})
        return False        # the full test runs every time

    def test_spy(a, r, p, *args, **kw):
        out = orig_test(a, r, p, *args, **kw)
        if records and records[-1]["exact"] is None:
            records[-1].update(exact=(np.array(p), out))
        return out

    monkeypatch.setattr(G, "_fde_cannot_reject", bound_spy)
    monkeypatch.setattr(F, "innovation_test", test_spy)
    epochs, imu, truth, init = noisy_campaign
    ins = mode == "float-rtk-ins"      # IMU process noise / constant-acceleration model
    G.solve_graph(epochs, imu if ins else None, params(**({"lever_arm_body_m": tuple(truth.lever_arm_body_m)}
                                                          if ins else {})), mode, "fixed-lag", init=init)
    tested = [rec for rec in records if rec["exact"] is not None]
    assert len(tested) >= 25
    n_skip = 0
    for rec in tested:
        p, out = rec["exact"]
        a, r, p_lb = rec["a"], rec["r"], rec["p_lb"]
        assert _min_scaled_eig(p - p_lb, p) >= -1e-8
        assert _sse(a, p, r) <= _sse(a, p_lb, r) * (1 + 1e-8) <= float(r @ r) * (1 + 1e-7)
        if rec["skip"]:
            n_skip += 1
            assert out == []
    assert 10 <= n_skip < len(tested)
