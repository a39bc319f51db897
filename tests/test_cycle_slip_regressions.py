"""Regression tests of the cycle-slip detector (issue 6): the real-data bugs found on the ucr drive.

1. The RINEX half-cycle LLI bit (bit 1) is a state, not an event: u-blox receivers keep it set for many
   epochs while the phase is continuous. Read as a slip, every such epoch went to a float tie (csdr) or a
   new arc (lli-only, reset).
2. ``lli-only`` needs no geometry: a satellite without a base-side position (unhealthy) was unlinked on
   the base side and opened a new arc at every epoch.
3. Data snooping gave up (all channels float, "case b") whenever the chi-square failed by a little and
   several single removals would pass, although one w-test stood out; the integer repair then failed as a
   whole when one value in the epoch was non-integer.
4. A poor filter prediction made S fail with it; S is now searched again without the prediction.

The synthetic generator is the independent one of tests/test_cycle_slip.py. The real-data test scores
the detector against slips derived from the ucr reference trajectory (an RTK solution, mm scatter): the
between-epoch single-difference phase minus the true geometry change is the slip plus the receivers' clock
change, which the median over the channels removes.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams, bootstrap_fix
from fgo_nav.records import ARC_CONTINUE, ARC_NEW, LLI_HALF_CYCLE, LLI_SLIP, MotionPrediction
from test_cycle_slip import SlipSim


def _zeros(n):
    return np.zeros(n), np.zeros(n, int)


@pytest.mark.parametrize("method", ["csdr", "lli-only", "reset"])
def test_persistent_half_cycle_bit_is_not_a_slip(method):
    n = 10
    sim = SlipSim(21, n_sats=n)
    z, zi = _zeros(n)
    det = CycleSlipDetector(CycleSlipParams(method=method))
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    j = 4
    key = (sim.sats[j], "L1")
    half = zi.copy()
    half[j] = LLI_HALF_CYCLE
    acts = []
    for _ in range(6):                   # bit 1 set: first epoch is its transition, then persistent
        sim.advance(1.0)
        acts.append(det.process(sim.observe(z, z, half, zi), None, sim.x)[key])
    for d in acts[1:]:
        assert d.action == ARC_CONTINUE and d.slip_cycles == 0.0 and not d.lli and not d.detected
    # the receiver resolves the half cycle (bit cleared) and subtracts it from the phase
    sim.advance(1.0)
    rs = z.copy()
    rs[j] = -0.5
    d = det.process(sim.observe(rs, z, zi, zi), None, sim.x)[key]
    assert d.lli
    if method == "csdr":
        assert d.action == ARC_CONTINUE and d.slip_cycles == -0.5 and d.repaired_integer
    else:
        assert d.action == ARC_NEW


def test_half_cycle_state_on_base_is_not_a_slip():
    n = 9
    sim = SlipSim(22, n_sats=n)
    z, zi = _zeros(n)
    det = CycleSlipDetector(CycleSlipParams())
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    half = zi.copy()
    half[2] = LLI_HALF_CYCLE
    for k in range(4):
        sim.advance(1.0)
        d = det.process(sim.observe(z, z, zi, half), None, sim.x)[(sim.sats[2], "L1")]
        if k > 0:
            assert d.action == ARC_CONTINUE and d.slip_cycles == 0.0 and not d.lli


@pytest.mark.parametrize("method", ["lli-only", "csdr"])
def test_channels_without_base_satellite_position_are_linked(method):
    n = 8
    sim = SlipSim(23, n_sats=n)
    z, zi = _zeros(n)
    det = CycleSlipDetector(CycleSlipParams(method=method))
    for k in range(4):
        if k:
            sim.advance(1.0)
        ep = sim.observe(z, z, zi, zi)
        ep.base_sat_pos_ecef_m[3] = np.nan      # unhealthy: the pairing gives the base side no position
        ep.base_sat_clk_s[3] = np.nan
        d = det.process(ep, None, sim.x)
        if k:
            assert all(x.action == ARC_CONTINUE and x.slip_cycles == 0.0 for x in d.values())


def test_bootstrap_leaves_a_non_integer_value_float_and_fixes_the_others():
    rng = np.random.default_rng(3)
    sd = 0.03
    truth = np.array([3.0, -7.0, 12.0, 0.0, 5.0])
    a = truth + rng.normal(0, sd, truth.size)
    a[2] += 0.45                          # a reflection's path change, not whole cycles
    q = np.eye(truth.size) * sd**2
    fixed, zz, _ = bootstrap_fix(a, q, np.ones(truth.size), 0.15, 0.999, 0.001)
    assert not fixed[2]
    assert np.all(fixed[[0, 1, 3, 4]]) and np.array_equal(zz[[0, 1, 3, 4]], truth[[0, 1, 3, 4]])


def test_wrong_prediction_does_not_turn_every_channel_float():
    n = 12
    sim = SlipSim(24, n_sats=n)
    z, zi = _zeros(n)
    det = CycleSlipDetector(CycleSlipParams())
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    x0 = sim.x.copy()
    sim.advance(1.0)
    # prediction 1.5 m off with a claimed 5 cm sigma (a filter in trouble)
    pred = MotionPrediction(sim.x - x0 + np.array([1.5, 0.0, 0.0]), np.eye(3) * 0.05**2)
    rs = z.copy()
    rs[6] = 7.0
    d = det.process(sim.observe(rs, z, zi, zi), pred, sim.x)
    for j, s in enumerate(sim.sats):
        want = 7.0 if j == 6 else 0.0
        assert d[(s, "L1")].action == ARC_CONTINUE and d[(s, "L1")].slip_cycles == want
    assert det.stats.get("s_without_prediction", 0) == 1


# --------------------------------------------------------------------------------------------------
def _rinex3_excerpt(src, dst, t0: str, n_epochs: int) -> None:
    """Header and the epochs from time ``t0`` ("YYYY MM DD hh mm ss", RINEX 3 order) on, n_epochs of them."""
    import gzip

    with gzip.open(src, "rt") as fi, open(dst, "w") as fo:
        in_header, keep, n = True, False, 0
        for line in fi:
            if in_header:
                fo.write(line)
                in_header = "END OF HEADER" not in line
                continue
            if line.startswith(">"):
                stamp = " ".join(f"{float(x):02.0f}" for x in line[1:].split()[:6])
                keep = stamp >= t0
                n += keep
                if n > n_epochs:
                    break
            if keep:
                fo.write(line)


@pytest.fixture(scope="module")
def ucr_excerpt(tmp_path_factory):
    """The first 300 paired epochs of the ucr drive (RINEX excerpts, cheap to read) and the reference."""
    from conftest import shared_path

    from fgo_nav.config import load_config
    from fgo_nav.io.reference import read_reference
    from fgo_nav.pipeline import load_campaign

    ucr_dir = shared_path("ucr_riverside_rtk")
    tmp = tmp_path_factory.mktemp("ucr")
    # rover starts 2020-07-12 01:36:24 GPST; the base, logging since 01:12:49, from 5 s before
    _rinex3_excerpt(ucr_dir / "COM3_200712.obs.gz", tmp / "rover.obs", "2020 07 12 01 36 24", 300)
    _rinex3_excerpt(ucr_dir / "rbst0711base.obs.gz", tmp / "base.obs", "2020 07 12 01 36 19", 310)
    toml = f"""
[inputs]
rover_obs = "{tmp / 'rover.obs'}"
base_obs = "{tmp / 'base.obs'}"
nav = ["{ucr_dir / 'COM3_200712.nav.gz'}"]
base_position_ecef_m = [-2430697.636, -4704189.056, 3544329.070]
[gnss]
systems = ["G", "E"]
[solver]
mode = "float-rtk"
"""
    p = tmp / "ucr.toml"
    p.write_text(toml)
    cfg = load_config(p)
    epochs = load_campaign(cfg).epochs[:300]
    assert len(epochs) == 300 and all(e.has_base for e in epochs)
    ref = read_reference(ucr_dir / "groundtruth.csv.gz", cfg.reference_format, t_ref_gps_s=epochs[0].t_gps_s)
    return epochs, ref, np.asarray(cfg.inputs.base_position_ecef_m, float)


def _truth_slips(epochs, ref, xb):
    """Per epoch k >= 1 {(sat, band): single-difference slip [cycles]} from the reference trajectory."""
    def truth(t):
        return np.array([np.interp(t, ref.t_gps_s, ref.pos_ecef_m[:, j]) for j in range(3)])
    out = [None]
    for k in range(1, len(epochs)):
        ep, pe = epochs[k], epochs[k - 1]
        x, px = truth(ep.t_gps_s), truth(pe.t_gps_s)
        ia = {s: i for i, s in enumerate(pe.sats)}
        vals = {}
        for j, s in enumerate(ep.sats):
            i = ia.get(s)
            if i is None or not (ep.sat_ok[j] and pe.sat_ok[i]):
                continue
            if not (np.all(np.isfinite(ep.base_sat_pos_ecef_m[j])) and np.all(np.isfinite(pe.base_sat_pos_ecef_m[i]))):
                continue
            lam = ep.wavelength_m[j]
            yr = lam * (ep.phase_cyc[j] - pe.phase_cyc[i]) - (np.linalg.norm(ep.sat_pos_ecef_m[j] - x)
                                                               - np.linalg.norm(pe.sat_pos_ecef_m[i] - px))
            yb = lam * (ep.base_phase_cyc[j] - pe.base_phase_cyc[i]) - (
                np.linalg.norm(ep.base_sat_pos_ecef_m[j] - xb) - np.linalg.norm(pe.base_sat_pos_ecef_m[i] - xb))
            if np.isfinite(yr - yb):
                vals[(s, str(ep.bands[j]))] = ((yr - yb), lam, bool((ep.lli[j] | ep.base_lli[j]) & LLI_SLIP))
        med = np.median([v[0] for v in vals.values() if not v[2]])
        out.append({key: (y - med) / lam for key, (y, lam, _f) in vals.items()})
    return out


def test_ucr_excerpt_decisions_against_reference(ucr_excerpt):
    epochs, ref, xb = ucr_excerpt
    truth = _truth_slips(epochs, ref, xb)
    det = CycleSlipDetector(CycleSlipParams())
    n_cont = n_linked = wrong = 0
    for k, ep in enumerate(epochs):
        d = det.process(ep)
        if k == 0:
            continue
        for key, tr in truth[k].items():
            dec = d.get(key)
            if dec is None:
                continue
            n_linked += 1
            if dec.action == ARC_CONTINUE:
                n_cont += 1
                wrong += abs(dec.slip_cycles - tr) > 0.3
    # before the fixes 3 of these 300 epochs left every channel float (case b) and 59 channel-epochs went
    # float; the reference shows no unflagged slip here
    assert det.stats["case_b"] == 0
    assert wrong == 0
    assert n_cont >= 0.995 * n_linked, (n_cont, n_linked)


def test_ucr_excerpt_lli_only_new_arcs_only_at_flags(ucr_excerpt):
    epochs, _ref, _xb = ucr_excerpt
    det = CycleSlipDetector(CycleSlipParams(method="lli-only"))
    prev: dict = {}
    unexplained = 0
    for ep in epochs:
        d = det.process(ep)
        now = {}
        for j, s in enumerate(ep.sats):
            key = (s, str(ep.bands[j]))
            if key not in d:
                continue
            half = (int(ep.lli[j]) & LLI_HALF_CYCLE, int(ep.base_lli[j]) & LLI_HALF_CYCLE)
            now[key] = half
            if key in prev and d[key].action == ARC_NEW and not d[key].lli and prev[key] == half:
                unexplained += 1
        prev = now
    assert unexplained == 0


def test_variance_factor_estimates_the_true_phase_noise():
    # the generator's phase noise is 3 mm, the detector's a-priori model 5 mm: factor (3/5)^2 = 0.36,
    # somewhat less because the confirmed S sets are the ones that passed the test
    n = 12
    sim = SlipSim(25, n_sats=n, phase_noise_m=0.003)
    z, zi = _zeros(n)
    det = CycleSlipDetector(CycleSlipParams())
    assert det.variance_factor() == 1.0
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    for _ in range(80):
        x0 = sim.x.copy()
        sim.advance(1.0)
        pred = MotionPrediction(sim.x - x0, np.eye(3) * 0.03**2)
        det.process(sim.observe(z, z, zi, zi), pred, sim.x)
    assert 0.25 <= det.variance_factor("rover") <= 0.45
    assert 0.25 <= det.variance_factor("base") <= 0.45
    off = CycleSlipDetector(CycleSlipParams(repair_variance_window=0))
    assert off.variance_factor() == 1.0
