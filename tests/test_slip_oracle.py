"""The oracle bound on exact cycle-slip repairs (fgo_nav.sim.slip_oracle)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fgo_nav.sim import slip_oracle as so
from fgo_nav.sim.campaign import simulate_campaign
from fgo_nav.slip_report import read_events


def test_sd_for_success_inverts_the_rounding_success_rate():
    from scipy.stats import norm

    sd = so.sd_for_success(0.999)
    assert 2.0 * norm.cdf(0.5 / sd) - 1.0 == pytest.approx(0.999, abs=1e-12)
    assert sd == pytest.approx(0.152, abs=5e-4)


def test_level_change_white_noise_closed_form():
    sw = np.full(12, 0.1)
    sd = so.level_change_sd(sw, np.zeros(12), 5.0, 4)
    assert sd == pytest.approx(0.1 * math.sqrt(1 / 4 + 1 / 8), rel=1e-9)


def test_level_change_multipath_limits():
    sw, sm = np.full(10, 0.08), np.full(10, 0.06)
    # tau -> 0: the multipath is white too
    white = so.level_change_sd(sw, sm, 1e-6, 3)
    assert white == pytest.approx(math.hypot(0.08, 0.06) * math.sqrt(1 / 3 + 1 / 7), rel=1e-9)
    # tau -> infinity: a constant offset, absorbed by the level
    const = so.level_change_sd(sw, sm, 1e9, 3)
    assert const == pytest.approx(0.08 * math.sqrt(1 / 3 + 1 / 7), rel=1e-6)


def test_level_change_sd_matches_monte_carlo():
    rng = np.random.default_rng(4)
    n, nb, tau = 16, 6, 5.0
    sw = rng.uniform(0.05, 0.15, n)
    sm = rng.uniform(0.03, 0.1, n)
    sd = so.level_change_sd(sw, sm, tau, nb)
    j = np.arange(n)
    cov = np.diag(sw**2) + sm[:, None] * np.exp(-np.abs(j[:, None] - j[None]) / tau) * sm[None]
    x = np.column_stack([np.ones(n), (j >= nb).astype(float)])
    g = np.linalg.solve(x.T @ np.linalg.solve(cov, x), x.T @ np.linalg.inv(cov))   # the GLS estimator
    y = rng.multivariate_normal(np.zeros(n), cov, size=40000) + 3.0 * (j >= nb)
    est = y @ g[1]
    assert est.mean() == pytest.approx(3.0, abs=0.01)
    assert est.std() == pytest.approx(sd, rel=0.03)
    # ignoring the correlation (OLS) is never better
    ols = np.linalg.solve(x.T @ x, x.T)[1]
    assert math.sqrt(ols @ cov @ ols) >= sd - 1e-12


def test_level_change_rejects_a_step_outside_the_window():
    with pytest.raises(ValueError):
        so.level_change_sd(np.ones(5), np.zeros(5), 5.0, 5)


def test_step_slip_needs_two_witnesses_with_independent_geometry():
    own = np.array([-3.0, 4.0])
    assert so.step_slip_sd(0.1, own, [0.05], [np.array([-2.0, 2.5])]) == math.inf
    # collinear witness rows do not separate the two setbacks
    col = [np.array([-2.0, 2.0]), np.array([-4.0, 4.0])]
    assert so.step_slip_sd(0.1, own, [0.05, 0.05], col) == math.inf
    # precise witnesses: the slip is as precise as its own level change
    wit = [np.array([-2.0, 2.5]), np.array([-5.0, 3.0])]
    assert so.step_slip_sd(0.1, own, [1e-6, 1e-6], wit) == pytest.approx(0.1, rel=1e-4)
    # noisy witnesses add the step's uncertainty
    assert so.step_slip_sd(0.1, own, [0.1, 0.1], wit) > 0.11


@pytest.fixture(scope="module")
def short_urban(tmp_path_factory):
    d = tmp_path_factory.mktemp("oracle") / "u"
    simulate_campaign(d, scenario="urban-canyon", seed=3, duration_s=90.0)
    return d


def test_resimulation_recovers_the_files_reflections(short_urban):
    tr = so.resimulate(short_urban)
    sats = tr.result.rover.sats
    t = tr.result.rover.t_tag_gps_s
    # the re-simulated reflections are the events.csv nlos runs (which list the tracked epochs)
    runs = {(ev["sat"], round(ev["t_start"], 3), round(ev["t_end"], 3)) for ev in read_events(short_urban / "events.csv")
            if ev["type"] == "nlos" and ev["receiver"] == "rover"}
    got = set()
    for i, s in enumerate(sats):
        m = np.r_[False, tr.nlos[:, i] & tr.result.rover.tracked[:, i], False].astype(int)
        for a, b in zip(np.flatnonzero(np.diff(m) == 1), np.flatnonzero(np.diff(m) == -1) - 1):
            got.add((s, round(float(t[a]), 3), round(float(t[b]), 3)))
    assert runs and got == runs
    assert np.all(tr.delay_m[~tr.nlos] == 0.0) and np.all(tr.delay_m[tr.nlos] >= 0.5)


def test_resimulation_refuses_a_different_campaign(short_urban, tmp_path):
    import shutil

    d = tmp_path / "edited"
    shutil.copytree(short_urban, d)
    lines = (d / "events.csv").read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("slip,") and ",rover," in ln)
    f = lines[i].split(",")
    f[6] = str(int(f[6]) + 1)
    lines[i] = ",".join(f)
    (d / "events.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="re-simulated rover slips differ"):
        so.resimulate(d)


def test_bound_classes_follow_the_truth(short_urban):
    tr = so.resimulate(short_urban)
    rv = tr.result.rover
    lam = rv.wavelength_m[:, 0]
    slips = [{"sat": rv.sats[ch], "k": k, "k0": k - 1} for ch, k, _s, _f in rv.arcs[0].slips if k >= 1]
    out = so.bound(tr, slips)
    assert len(out) == len(slips) and slips
    for s, o in zip(slips, out):
        i, k = rv.sats.index(s["sat"]), s["k"]
        assert o["cls"] in so.CLASSES
        a, b = tr.nlos[k - 1, i], tr.nlos[k, i]
        step = abs(tr.delay_m[k, i] - tr.delay_m[k - 1, i]) / lam[i]
        expect = ("direct" if not a and not b else "onset/end" if a != b else
                  "steady-nostep" if step < 0.05 else "steady-step")
        assert o["cls"].startswith(expect)
        assert o["repairable"] == (o["sd_cyc"] <= so.sd_for_success(0.999))
        if o["cls"] == "onset/end":
            assert not o["repairable"]


def test_budget_bound_spends_the_wrong_budget_on_the_surest_slips():
    assert so.success_rate(math.inf) == 0.0
    assert so.success_rate(so.sd_for_success(0.999)) == pytest.approx(0.999, abs=1e-12)
    # 1000 slips, 0.5 % budget = 5 expected wrong: 900 sure ones, then 0.5-success ones until 5 are spent
    assert so.budget_bound([1.0] * 900 + [0.5] * 100, 1000) == pytest.approx(900 + 10 * 0.5)
    # a budget that does not bind takes everything that has a chance
    assert so.budget_bound([1.0] * 990 + [0.9] * 10, 1000) == pytest.approx(999.0)
    assert so.budget_bound([0.0] * 3, 3) == 0.0


def test_interval_form_equals_the_level_change_and_grows_with_the_displacement_error():
    rng = np.random.default_rng(2)
    n, nb, tau = 12, 5, 5.0
    sw, sm = rng.uniform(0.05, 0.12, n), rng.uniform(0.02, 0.08, n)
    cov = so._gm_cov(sw, sm, tau)
    exact = so.level_change_sd(sw, sm, tau, nb)
    assert so.interval_slip_sd(cov, np.zeros(n - 1), nb - 1) == pytest.approx(exact, rel=1e-9)
    worse = so.interval_slip_sd(cov, np.full(n - 1, 0.01), nb - 1)
    assert worse > exact
    # a displacement error only in the slip's own interval adds its variance in full when the noise is white
    cov_w = np.diag(sw**2)
    base = so.interval_slip_sd(cov_w, np.zeros(n - 1), nb - 1)
    tv = np.zeros(n - 1)
    tv[nb - 1] = 0.02
    assert so.interval_slip_sd(cov_w, tv, nb - 1) ** 2 == pytest.approx(base**2 + 0.02, rel=1e-9)


def test_an_inaccurate_displacement_repairs_fewer(short_urban):
    tr = so.resimulate(short_urban)
    rv = tr.result.rover
    slips = [{"sat": rv.sats[ch], "k": k, "k0": k - 1} for ch, k, _s, _f in rv.arcs[0].slips if k >= 1]
    perfect = so.bound(tr, slips)
    aided = so.bound(tr, slips, pred_sigma_m=0.03)
    assert [a["cls"] for a in aided] == [p["cls"] for p in perfect]
    for a, p in zip(aided, perfect):
        assert a["sd_cyc"] >= p["sd_cyc"] - 1e-12
    assert sum(a["sd_cyc"] for a in aided if math.isfinite(a["sd_cyc"])) > sum(
        p["sd_cyc"] for p, a in zip(perfect, aided) if math.isfinite(a["sd_cyc"]))
