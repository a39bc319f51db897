"""The innovation FDE tests the Gaussian rows even when ``[fde] robust_kernel`` is set.

GTSAM linearises a ``noiseModel.Robust`` factor with the kernel's re-weighting applied, so the graph's FDE
used to see kernel-shrunk innovations: a 20-sigma residual reached it as 5.2 with Huber and 1.34 with
Cauchy (k = 1.345), and on the urban canyon Cauchy left 0-2 rejections per run instead of 300-500. The test
now linearises a kernel-free copy of each row (:func:`fgo_nav.estimators.fde.plain_gaussian`); the graph
still gets the kerneled factor.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

import synthetic as syn
from factors import gnss as fg
from fgo_nav.estimators import fde as F
from fgo_nav.estimators import graph as G

K_OUT = 12          # epoch of the outlier
SAT_OUT = "G07"     # elevation 25 deg in synthetic.SKY


def params(**kw) -> G.GraphParams:
    kw.setdefault("imu_earth_rotation", False)
    return G.GraphParams(**kw)


def _one_row(robust, residual_sigmas: float):
    """A unit-sigma pseudorange factor whose whitened residual at ``vals`` is ``residual_sigmas``."""
    sat = np.array([2.0e7, 0.0, 0.0])
    f = gtsam.PseudorangeFactor(1, 2, 2.0e7 + residual_sigmas, sat, 0.0, fg._noise(1.0, robust))
    vals = gtsam.Values()
    vals.insert(1, np.zeros(3))
    vals.insert(2, 0.0)
    return f, vals


@pytest.mark.parametrize("robust, shrunk", [(("huber", 1.345), 5.19), (("cauchy", 1.345), 1.34)])
def test_plain_gaussian_strips_the_kernel(robust, shrunk):
    f, vals = _one_row(robust, 20.0)
    _, b_kernel = f.linearize(vals).jacobian()
    # the kernel-linearised residual is what the FDE used to test
    assert abs(float(b_kernel[0])) == pytest.approx(shrunk, abs=0.01)
    plain = F.plain_gaussian(f)
    _, b_plain = plain.linearize(vals).jacobian()
    assert float(b_plain[0]) == pytest.approx(20.0, rel=1e-9)
    assert not isinstance(plain.noiseModel(), gtsam.noiseModel.Robust)
    assert list(plain.keys()) == list(f.keys())
    # the original keeps its kernel (it is the one that enters the graph)
    assert isinstance(f.noiseModel(), gtsam.noiseModel.Robust)
    # a Gaussian factor comes back as it is
    g, _ = _one_row(None, 20.0)
    assert F.plain_gaussian(g) is g


@pytest.fixture(scope="module")
def static_outlier():
    """Zero-noise static campaign with one 20-sigma SD code outlier.

    Static and noise-free, every accepted residual is ~0, so a kernel does not change the estimates: the
    FDE's inputs must then be the same with and without a kernel, to rounding.
    """
    el = math.radians(next(e for s, prn, _, e in syn.SKY if f"{s}{prn:02d}" == SAT_OUT))
    vf = fg.variance_factor(np.array([el, el]), np.array([45.0, 48.0]))     # rover and base C/N0 of synthetic
    sigma_m = fg.GnssNoise().code_sigma_m * math.sqrt(float(vf.sum()))
    epochs, _, truth = syn.generate(duration_s=20, static_s=25.0, seed=4, outliers={(K_OUT, SAT_OUT): 20.0 * sigma_m})
    return epochs, truth


def _spied_solve(monkeypatch, epochs, truth, solver, robust):
    seen = []
    orig = F.innovation_test

    def spy(a, r, p, *args, **kw):
        out = orig(a, r, p, *args, **kw)
        seen.append((np.array(r, float), list(out)))
        return out

    monkeypatch.setattr(F, "innovation_test", spy)
    # every epoch's inputs are compared: no epoch may skip the test (graph.FDE_SHORTCUT, tests/test_fde_shortcut.py)
    monkeypatch.setattr(G, "FDE_SHORTCUT", False)
    sol = G.solve_graph(epochs, None, params(robust=robust), "float-rtk", solver, init=syn.noisy_init(truth, 1.0))
    monkeypatch.setattr(F, "innovation_test", orig)
    rej = [(int(round(r["t_gps_s"] - epochs[0].t_gps_s)), r["sat"], r["kind"]) for r in sol.stats["fde_rejections"]]
    return sol, rej, seen


@pytest.mark.parametrize("solver", ["fixed-lag", "isam2", "batch"])
def test_twenty_sigma_outlier_rejected_identically_with_any_kernel(monkeypatch, static_outlier, solver):
    epochs, truth = static_outlier
    runs = {k: _spied_solve(monkeypatch, epochs, truth, solver, k) for k in (None, "huber", "cauchy")}
    sol0, rej0, seen0 = runs[None]
    assert rej0 == [(K_OUT, SAT_OUT, "code")]
    # the outlier epoch's innovations: the outlier row at 20 sigma, the rest at noise level
    r_out, _ = seen0[K_OUT - 1]        # the first epoch has no FDE
    assert np.max(np.abs(r_out)) == pytest.approx(20.0, abs=0.2)
    for k in ("huber", "cauchy"):
        sol, rej, seen = runs[k]
        assert rej == rej0, k
        assert len(seen) == len(seen0)
        for (r, out), (r0, out0) in zip(seen, seen0):
            # the kernel would shrink the 20-sigma row to 5.2 / 1.3: the test sees the Gaussian value
            np.testing.assert_allclose(r, r0, atol=0.05)
            assert out == out0
        err = np.abs(syn.enu_errors(sol, truth)).max()
        assert err < 0.01, (k, err)


def test_ekf_rejects_the_twenty_sigma_outlier_identically_with_any_kernel(static_outlier):
    """The EKF's innovation test (its own copy of section 4.3) also sees the rows without the kernel."""
    from fgo_nav.estimators import ekf as E

    epochs, truth = static_outlier
    rej = {}
    for k in (None, "huber", "cauchy"):
        sol = E.solve_ekf(epochs, None, params(robust=k), "float-rtk", init=syn.noisy_init(truth, 1.0))
        rej[k] = [(int(round(r["t_gps_s"] - epochs[0].t_gps_s)), r["sat"], r["kind"])
                  for r in sol.stats["fde_rejections"]]
        assert np.abs(syn.enu_errors(sol, truth)).max() < 0.05, k
    assert (K_OUT, SAT_OUT, "code") in rej[None]
    assert rej["huber"] == rej[None]
    assert rej["cauchy"] == rej[None]


def test_the_graph_keeps_the_kernel(monkeypatch, static_outlier):
    """The accepted rows still carry the kernel: the FDE only linearises a copy."""
    epochs, truth = static_outlier
    builder_rows = []
    orig = G._fde_filter

    def spy(inc, solver, builder, p):
        builder_rows.extend(row.factor for row in inc.gnss)
        return orig(inc, solver, builder, p)

    monkeypatch.setattr(G, "_fde_filter", spy)
    G.solve_graph(epochs[:4], None, params(robust="cauchy"), "float-rtk", "isam2", init=syn.noisy_init(truth, 1.0))
    assert builder_rows
    assert all(isinstance(f.noiseModel(), gtsam.noiseModel.Robust) for f in builder_rows)


def test_batch_kernel_key_reaches_the_batch_only(tmp_path):
    from fgo_nav import pipeline
    from fgo_nav.config import load_config
    from fgo_nav.errors import ConfigError

    p = tmp_path / "c.toml"
    head = '[inputs]\nrover_obs = "r.obs"\n'
    p.write_text(head + '[fde]\nrobust_kernel = "huber"\nrobust_kernel_batch = "cauchy"\n')
    cfg = load_config(p, check_files=False)
    batch = pipeline.solver_graph_params(cfg, "batch")
    assert batch.robust == "cauchy" and batch.batch_kernel_all_rows
    for solver in ("isam2", "fixed-lag", "ekf"):
        online = pipeline.solver_graph_params(cfg, solver)
        assert online.robust == "huber" and not online.batch_kernel_all_rows
    # "same": the batch keeps robust_kernel and its accepted-rows-only smoother
    p.write_text(head + '[fde]\nrobust_kernel = "huber"\n')
    same = pipeline.solver_graph_params(load_config(p, check_files=False), "batch")
    assert same.robust == "huber" and not same.batch_kernel_all_rows
    p.write_text(head + '[fde]\nrobust_kernel = "cauchy"\nrobust_kernel_batch = "none"\n')
    off = pipeline.solver_graph_params(load_config(p, check_files=False), "batch")
    assert off.robust is None and not off.batch_kernel_all_rows
    p.write_text(head + '[fde]\nrobust_kernel_batch = "tukey"\n')
    with pytest.raises(ConfigError, match="robust_kernel_batch"):
        load_config(p, check_files=False)


@pytest.fixture(scope="module")
def moving_outliers():
    """A moving campaign with noise and two large code outliers the forward FDE rejects."""
    out = {(8, "G07"): 12.0, (14, "E05"): -15.0}
    epochs, _, truth = syn.generate(duration_s=20, code_sigma_m=0.3, phase_sigma_m=0.003, doppler_sigma_mps=0.05,
                                    seed=4, outliers=out)
    return epochs, truth, out


def _batch_graph_size(monkeypatch, epochs, truth, **kw):
    sizes = []
    orig = G.batch_optimize

    def spy(graph, values, *args, **kwargs):
        sizes.append(int(graph.size()))
        return orig(graph, values, *args, **kwargs)

    monkeypatch.setattr(G, "batch_optimize", spy)
    sol = G.solve_graph(epochs, None, params(**kw), "float-rtk", "batch", init=syn.noisy_init(truth, 1.0))
    monkeypatch.setattr(G, "batch_optimize", orig)
    return sol, sizes[0]


def test_batch_kernel_all_rows_puts_the_rejected_rows_back_under_the_kernel(monkeypatch, moving_outliers):
    epochs, truth, out = moving_outliers
    plain, n_plain = _batch_graph_size(monkeypatch, epochs, truth)
    acc, _ = _batch_graph_size(monkeypatch, epochs, truth, robust="cauchy")
    allr, n_all = _batch_graph_size(monkeypatch, epochs, truth, robust="cauchy", batch_kernel_all_rows=True)
    rej = allr.stats["fde_rejections"]
    got = {(int(round(r["t_gps_s"] - epochs[0].t_gps_s)), r["sat"]) for r in rej}
    assert set(out) <= got
    # the forward pass runs on the Gaussian rows: the same decisions as without a kernel ...
    assert rej == plain.stats["fde_rejections"]
    # ... and the smoother has every row, the rejected ones too (plain: the accepted ones only)
    assert n_all == n_plain + len(rej)
    # under the kernel the outliers stay harmless in the smoother
    err = np.abs(syn.enu_errors(allr, truth)).max()
    err_acc = np.abs(syn.enu_errors(acc, truth)).max()
    assert err < 0.1 and err < err_acc + 0.02, (err, err_acc)
    # without a kernel the flag changes nothing
    flag_only, n_flag = _batch_graph_size(monkeypatch, epochs, truth, batch_kernel_all_rows=True)
    assert n_flag == n_plain and flag_only.stats["fde_rejections"] == rej
    np.testing.assert_array_equal(flag_only.pos_ecef_m, plain.pos_ecef_m)


@pytest.mark.parametrize("masked", [False, True])
def test_usual_base_offset_uses_the_channels_above_the_masks(masked):
    """The screen's usual base-rover C/N0 difference at the first epoch (no history): below-mask channels,
    mostly reflections in a canyon (14-15 dB weaker than at the base), outvoted the direct ones (1 dB) and a
    reflected channel above the masks (10 dB) went unflagged (simulated urban canyon seed 0: 10.4 dB at t=0)."""
    from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
    from test_cycle_slip import SlipSim

    n = 13
    sim = SlipSim(4, n_sats=n)
    kw = dict(base_offset_min_el_deg=10.0, base_offset_min_cn0_dbhz=35.0) if masked else {}
    det = CycleSlipDetector(CycleSlipParams(nlos_cn0_drop_db=None, nlos_envelope_drop_db=None, **kw))
    z, zi = np.zeros(n), np.zeros(n, int)
    ep = sim.observe(z, z, zi, zi)
    rover = np.full(n, 45.0)
    base = rover + 1.0                          # direct: 1 dB weaker at the rover
    low_cn0, low_el, refl = np.arange(6, 9), np.arange(9, 12), 12
    rover[low_cn0] = 30.0                       # below the 35 dB-Hz mask, 15 dB down
    base[low_cn0] = 45.0
    rover[low_el] = 40.0                        # below the 10-degree mask, 14 dB down
    base[low_el] = 54.0
    el = np.asarray(ep.el_rad, float).copy()
    el[low_el] = math.radians(5.0)
    rover[refl], base[refl] = 36.0, 46.0         # above both masks, 10 dB down: reflected
    ep.cn0_dbhz, ep.base_cn0_dbhz, ep.el_rad = rover, base, el
    assert np.all(el[:9] >= math.radians(10.0)) and el[refl] >= math.radians(10.0)
    det.process(ep, None, sim.x)
    off = det._base_offset[0]
    sus = det.reflection_suspects
    if masked:
        assert off == pytest.approx(1.0)
        assert sus[refl] and not sus[:6].any()
    else:
        assert off == pytest.approx(10.0)       # the median of all 13 differences
        assert not sus[refl]


def test_base_offset_mask_keys_reach_the_detector(tmp_path):
    from fgo_nav.config import load_config

    p = tmp_path / "c.toml"
    head = '[inputs]\nrover_obs = "r.obs"\n'
    p.write_text(head)
    off = load_config(p, check_files=False).cycle_slip.to_params()
    assert off.base_offset_min_el_deg is None and off.base_offset_min_cn0_dbhz is None
    p.write_text(head + "[cycle_slip]\nbase_offset_min_el_deg = 10.0\nbase_offset_min_cn0_dbhz = 35.0\n")
    on = load_config(p, check_files=False).cycle_slip.to_params()
    assert on.base_offset_min_el_deg == 10.0 and on.base_offset_min_cn0_dbhz == 35.0
