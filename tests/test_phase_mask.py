"""The carrier phase's own C/N0 mask (``[gnss] phase_cn0_mask_dbhz``).

In a street canyon most reflected channels sit below the estimators' 35 dB-Hz mask; their phase carries a
constant excess path while the reflection is steady, which a float ambiguity absorbs. The key lets those phases
into the graph while the code and Doppler of the same channels keep ``cn0_mask_dbhz``. These tests check the
validation, that the absent key leaves every row as it was, and, on a constructed epoch, which rows a channel
between the two masks gets (against the masks evaluated here, not the builder's code).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.config import load_config
from fgo_nav.errors import ConfigError
from fgo_nav.estimators.graph import GraphBuilder, GraphParams

sys.path.insert(0, str(Path(__file__).resolve().parent))
import synthetic  # noqa: E402

WEAK = {"G03": 32.0, "E11": 28.0, "G12": 20.0}   # C/N0 of three channels [dB-Hz]; the others stay at 45


@pytest.fixture(scope="module")
def epochs():
    eps, _imu, _truth = synthetic.generate(duration_s=3.0, systems=("G", "E"), seed=2)
    out = []
    for e in eps:
        cn0 = np.asarray(e.cn0_dbhz, float).copy()
        for j, s in enumerate(e.sats):
            cn0[j] = WEAK.get(s, cn0[j])
        out.append(dataclasses.replace(e, cn0_dbhz=cn0))
    return out


def _rows(params: GraphParams, epochs, builder_cls=GraphBuilder):
    """(kind, sat, band, sigma, error at the initial values) of every GNSS row, each epoch built as the first of a fresh builder."""
    out = []
    for i, e in enumerate(epochs):
        inc = builder_cls(params, "float-rtk", None, None, None).build_epoch(i, e, None)
        out.append([(r.kind, r.sat, r.band, float(r.factor.noiseModel().sigmas()[0]), float(r.factor.error(inc.values)))
                    for r in inc.gnss])
    return out, None


def _expected(e, phase_mask_dbhz: float, code_mask_dbhz: float = 35.0, elevation_mask_deg: float = 10.0):
    """Independent masks: the code/Doppler satellites and the DD phase satellites (reference excluded)."""
    el_ok = np.degrees(np.asarray(e.el_rad)) >= elevation_mask_deg
    cn0 = np.asarray(e.cn0_dbhz, float)
    code = {s for s, ok in zip(e.sats, el_ok & (cn0 >= code_mask_dbhz)) if ok}
    phase_ok = el_ok & (cn0 >= phase_mask_dbhz)
    return code, phase_ok


def _problems(rows_per_epoch, epochs, phase_mask_dbhz: float) -> list:
    """What contradicts the masks: code/Doppler rows only at >= 35 dB-Hz, phase rows at >= the phase mask."""
    bad = []
    for rows, e in zip(rows_per_epoch, epochs):
        code_want, phase_ok = _expected(e, phase_mask_dbhz)
        for kind in ("code", "doppler"):
            got = {r[1] for r in rows if r[0] == kind}
            if got != code_want:
                bad.append((e.t_gps_s, kind, sorted(got ^ code_want)))
        # each constellation with >= 2 usable phases gives one DD row per non-reference satellite
        got_ph = {r[1] for r in rows if r[0] == "phase"}
        systems = np.asarray(e.systems)
        for s in ("G", "E"):
            members = [e.sats[j] for j in np.flatnonzero(phase_ok & (systems == s))]
            got_s = {x for x in got_ph if x[0] == s}
            if len(members) >= 2 and (len(got_s) != len(members) - 1 or not got_s <= set(members)):
                bad.append((e.t_gps_s, "phase", s, sorted(got_s), sorted(members)))
        if any(x not in {e.sats[j] for j in np.flatnonzero(phase_ok)} for x in got_ph):
            bad.append((e.t_gps_s, "phase below mask", sorted(got_ph)))
    return bad


# ---------------------------------------------------------------------------------------------------
def test_key_validated_and_reaches_graph_params(tmp_path):
    from fgo_nav import pipeline

    p = tmp_path / "c.toml"
    head = '[inputs]\nrover_obs = "r.obs"\n'
    p.write_text(head)
    cfg = load_config(p, check_files=False)
    assert cfg.gnss.phase_cn0_mask_dbhz is None
    assert pipeline.graph_params(cfg).phase_cn0_mask_dbhz is None
    p.write_text(head + "[gnss]\nphase_cn0_mask_dbhz = 28\n")
    gp = pipeline.graph_params(load_config(p, check_files=False))
    assert gp.phase_cn0_mask_dbhz == 28.0 and gp.cn0_mask_dbhz == 35.0
    for bad in ("-3.0", '"low"', "true"):
        p.write_text(head + f"[gnss]\nphase_cn0_mask_dbhz = {bad}\n")
        with pytest.raises(ConfigError, match="phase_cn0_mask_dbhz"):
            load_config(p, check_files=False)


def test_absent_key_rows_identical(epochs):
    today, _ = _rows(GraphParams(), epochs)
    same, _ = _rows(GraphParams(phase_cn0_mask_dbhz=35.0), epochs)
    assert today == same
    # and today's rows follow the one 35 dB-Hz mask for every kind (the weak channels have no row at all)
    assert _problems(today, epochs, 35.0) == []
    weak = {"G03", "E11", "G12"}
    assert not any(r[1] in weak for rows in today for r in rows)


def test_lower_phase_mask_adds_phase_rows_only(epochs):
    rows, _ = _rows(GraphParams(phase_cn0_mask_dbhz=30.0), epochs)
    assert _problems(rows, epochs, 30.0) == []
    for r in rows:
        kinds = {x[0] for x in r if x[1] == "G03"}
        assert kinds == {"phase"}          # 32 dB-Hz: between the masks, phase only
        assert not any(x[1] in ("E11", "G12") for x in r)    # 28 and 20 dB-Hz: below both masks
    # code, Doppler and the other phases are unchanged by the lower phase mask
    today, _ = _rows(GraphParams(), epochs)
    for a, b in zip(today, rows):
        assert [x for x in a] == [x for x in b if x[1] != "G03"]


def test_weak_phase_keeps_cn0_elevation_sigma(epochs):
    """At 28 dB-Hz the DD phase sigma follows the paper's C/N0-elevation model (no extra factor)."""
    params = GraphParams(phase_cn0_mask_dbhz=25.0)
    rows, _ = _rows(params, epochs[:1])
    e = epochs[0]
    j = e.sats.index("E11")
    el = np.degrees(np.asarray(e.el_rad))
    # E reference: the highest usable Galileo satellite (E19, 65 deg)
    ref = max((k for k, s in enumerate(e.sats) if s[0] == "E"), key=lambda k: el[k])
    n = params.noise

    def var_sd(k):
        def f(cn0, elev):
            f_el = max(1.0, (np.sin(np.radians(n.elev_threshold_deg)) / np.sin(np.radians(elev))) ** 2)
            return f_el * max(1.0, 10.0 ** ((n.cn0_ref_dbhz - cn0) / 10.0))
        return n.phase_sigma_m ** 2 * (f(e.cn0_dbhz[k], el[k]) + f(e.base_cn0_dbhz[k], el[k]))

    sig = [r[3] for r in rows[0] if r[0] == "phase" and r[1] == "E11"]
    assert sig == [pytest.approx(np.sqrt(var_sd(ref) + var_sd(j)), rel=1e-9)]
    # 28 dB-Hz at 30 deg: the rover side alone is sqrt(10^1.7) = 7.1 times the zenith sigma
    assert np.sqrt(var_sd(j) / n.phase_sigma_m ** 2 - 1.0) == pytest.approx(10 ** 0.85, rel=1e-3)


class _MaskAllKinds(GraphBuilder):
    """Mutant: the phase mask applied to code and Doppler too (what the tests above must catch)."""

    def _mask(self, e, cn0_mask_dbhz=None):
        return super()._mask(e, self.p.phase_cn0_mask_dbhz)


def test_check_catches_mask_applied_to_code(epochs):
    rows, _ = _rows(GraphParams(phase_cn0_mask_dbhz=30.0), epochs, _MaskAllKinds)
    bad = _problems(rows, epochs, 30.0)
    assert bad and all(b[1] in ("code", "doppler") for b in bad)
    assert any("G03" in b[2] for b in bad)
