"""Code of reflection suspects is de-weighted in the factor graph and the EKF (``[gnss] nlos_code_sigma_factor``).

A reflected (NLOS) code carries the excess path of the reflection, always positive and several metres in a
street canyon (the simulator: twice the distance to the opposite wall projected on the line of sight plus
0.5-3 m; on the urban canyon seed 0 the start has +6 to +17 m on 5 of 9-12 usable channels), while the C/N0
weighting only models noise. The cycle-slip detector's C/N0 reflection screen
(:attr:`fgo_nav.cycle_slip.CycleSlipDetector.reflection_suspects`) names the suspects; the builder multiplies
their code sigmas. These tests check the wiring (every wrapper the pipeline and the EKF put around the detector)
and the effect on an injected reflection.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.config import load_config
from fgo_nav.estimators.graph import GraphBuilder, GraphParams

sys.path.insert(0, str(Path(__file__).resolve().parent))
import synthetic  # noqa: E402


class _Screen:
    """A stand-in for the detector: flags a fixed set of satellites (bound method like ``det.process``)."""

    def __init__(self, sats):
        self.sats = set(sats)
        self._flags = np.zeros(0, bool)

    def process(self, epoch, prediction=None, rover_pos_ecef_m=None):
        self._flags = np.array([s in self.sats for s in epoch.sats], bool)
        return {}

    @property
    def reflection_suspects(self):
        return self._flags.copy()


class _Wrapper:
    """Like ``pipeline._SlipRecorder`` / the EKF's adapter: exposes the wrapped callable as ``source``."""

    def __init__(self, source):
        self.source = source

    def __call__(self, epoch, prediction=None, *args):
        return self.source(epoch, prediction, *args)


def _code_sigmas(factor: float, source):
    epochs, _imu, _truth = synthetic.generate(duration_s=3.0, systems=("G", "E"), seed=2)
    params = GraphParams(nlos_code_sigma_factor=factor)
    b = GraphBuilder(params, "float-rtk", None, None, source)
    inc = b.build_epoch(0, epochs[0], None)
    out = {}
    for row in inc.gnss:
        if row.kind == "code":
            out[row.sat] = float(row.factor.noiseModel().sigmas()[0])
    return out, b


@pytest.mark.parametrize("depth", [0, 1, 2])
def test_suspect_code_sigma_multiplied_through_wrappers(depth):
    sats = ["G03", "E11"]
    plain, _ = _code_sigmas(1.0, _Screen(sats).process)
    src = _Screen(sats).process
    for _ in range(depth):
        src = _Wrapper(src)
    flagged, b = _code_sigmas(8.0, src)
    hit = [s for s in plain if s in sats]
    assert hit, "the synthetic sky must contain a flagged satellite"
    for s, sig in plain.items():
        want = 8.0 * sig if s in sats else sig
        assert flagged[s] == pytest.approx(want, rel=1e-12)
    assert b.n_code_suspects == len(hit)


def test_factor_one_and_screenless_source_change_nothing():
    plain, _ = _code_sigmas(1.0, _Screen([]).process)
    same, _ = _code_sigmas(1.0, _Screen(["G03", "E11"]).process)
    assert same == plain
    # a slip source without a reflection screen (the graph's LLI default): no inflation whatever the factor
    lli_only, b = _code_sigmas(10.0, None)
    assert lli_only == plain and b.n_code_suspects == 0


def test_config_key_reaches_graph_params(tmp_path):
    from fgo_nav import pipeline
    from fgo_nav.errors import ConfigError

    p = tmp_path / "c.toml"
    head = '[inputs]\nrover_obs = "r.obs"\n'
    p.write_text(head + "[gnss]\nnlos_code_sigma_factor = 6.5\nnlos_code_margin_db = 1.5\n")
    cfg = load_config(p, check_files=False)
    gp = pipeline.graph_params(cfg)
    assert gp.nlos_code_sigma_factor == 6.5 and gp.nlos_code_margin_db == 1.5
    p.write_text(head + "[gnss]\nnlos_code_sigma_factor = 0.5\n")
    with pytest.raises(ConfigError, match="nlos_code_sigma_factor"):
        load_config(p, check_files=False)


@pytest.mark.parametrize("drop_db, plain, with_margin", [(5.0, False, True), (3.0, False, False), (7.0, True, True)])
def test_margin_lowers_each_screen_threshold(drop_db, plain, with_margin):
    """A channel whose C/N0 falls ``drop_db`` below its own steady level (the own-maximum rule, 6 dB): a
    suspect for the integer decisions only beyond 6 dB, for the code with a 2-dB margin beyond 4 dB."""
    from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
    from test_cycle_slip import SlipSim

    sim = SlipSim(4, n_sats=10)
    det = CycleSlipDetector(CycleSlipParams(nlos_envelope_drop_db=None, nlos_base_drop_db=None))
    n = 10
    z, zi = np.zeros(n), np.zeros(n, int)
    for k in range(8):
        if k:
            sim.advance(1.0)
        ep = sim.observe(z, z, zi, zi)
        ep.cn0_dbhz = np.full(n, 45.0)
        if k == 7:
            ep.cn0_dbhz[2] = 45.0 - drop_db
        det.process(ep, None, sim.x)
    assert bool(det.reflection_suspects[2]) is plain
    assert bool(det.reflection_suspects_with_margin(2.0)[2]) is with_margin
    others = np.arange(n) != 2
    assert not det.reflection_suspects_with_margin(2.0)[others].any()
    # no margin: exactly the detector's own flags
    assert np.array_equal(det.reflection_suspects_with_margin(0.0), det.reflection_suspects)


def _reflected_start(exclude: bool):
    """40 s synthetic float-rtk campaign; the 3 lowest satellites are received by reflection for the first 20 s
    (code and phase +10 m, C/N0 10 dB lower: the base's C/N0 is then 13 dB higher, the usual difference 3 dB).
    ``exclude``: those channels removed instead (the oracle)."""
    import dataclasses

    epochs, _imu, truth = synthetic.generate(duration_s=40.0, systems=("G", "E"), seed=3, code_sigma_m=0.3,
                                             phase_sigma_m=0.002, doppler_sigma_mps=0.03)
    out = []
    for k, e in enumerate(epochs):
        if k < 20:
            js = np.argsort(e.el_rad)[:3]
            code, phase, cn0, ok = e.code_m.copy(), e.phase_cyc.copy(), e.cn0_dbhz.copy(), e.sat_ok.copy()
            code[js] += 10.0
            phase[js] += 10.0 / e.wavelength_m[js]
            cn0[js] -= 10.0
            ok[js] = not exclude
            e = dataclasses.replace(e, code_m=code, phase_cyc=phase, cn0_dbhz=cn0, sat_ok=ok)
        out.append(e)
    return out, truth


@pytest.mark.parametrize("solver", ["isam2", "fixed-lag", "ekf"])
def test_reflected_start_screened_code_matches_oracle_exclusion(solver):
    """While the reflections last, the screened run is within 0.15 m (half the code noise) of the run without
    the reflected channels (measured 0.14 against 0.12 m); unscreened, the +10-m excess pulls it more than
    0.5 m further off (measured 2.19 m). The reflected phase is used in both runs with those channels."""
    from factors.gnss import GnssNoise
    from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
    from fgo_nav.estimators.ekf import solve_ekf
    from fgo_nav.estimators.graph import solve_graph

    def run(epochs, truth, fac):
        p = GraphParams(nlos_code_sigma_factor=fac, noise=GnssNoise(code_sigma_m=1.0, phase_sigma_m=0.005))
        src = CycleSlipDetector(CycleSlipParams()).process
        if solver == "ekf":
            sol = solve_ekf(epochs, None, p, "float-rtk", slip_source=src)
        else:
            sol = solve_graph(epochs, None, p, "float-rtk", solver, slip_source=src)
        return np.linalg.norm(synthetic.enu_errors(sol, truth)[:20, :2], axis=1).mean(), sol.stats

    refl, truth = _reflected_start(False)
    oracle, _ = run(*_reflected_start(True), 1.0)
    screened, st = run(refl, truth, 10.0)
    plain, st_plain = run(refl, truth, 1.0)
    # the 3 reflected channels of the 20 epochs, nothing else (their C/N0 is steady and equal otherwise)
    assert st["nlos_code_deweighted"] == 60 and "nlos_code_deweighted" not in st_plain
    assert screened <= oracle + 0.15, (screened, oracle)
    assert plain >= screened + 0.5, (plain, screened)
