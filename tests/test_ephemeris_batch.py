"""The batched transmit-time satellite states (many epochs in one call) against one call per epoch.

The batched path selects ephemerides per satellite over all epochs and runs the Kepler iteration over all rows
at once with per-epoch iteration counts; a mix-up between epochs (wrong record, wrong iteration count, rows
shifted) shows as a difference from the one-epoch calls.
"""
import numpy as np
import pytest

from fgo_nav.gnss import ephemeris as E
from fgo_nav.io.rinex_nav import read_rinex_nav


def _random_epochs(nav, rng, n_epochs=60):
    sats_all = sorted(set(nav.kepler) | set(nav.glonass)) + ["G99"]
    toes = [r.toe_gps_s for v in nav.kepler.values() for r in v]
    t0 = float(np.median(toes))
    S, T, C = [], [], []
    for k in range(n_epochs):
        t = t0 + (rng.uniform(-4000, 4000) if k % 3 else k * 30.0)
        sats = [s for s in sats_all if rng.random() < 0.7]
        sats = sats + [s for s in sats if rng.random() < 0.3]       # a second band of the same satellite
        code = rng.uniform(1.9e7, 3.9e7, len(sats))
        code[rng.random(len(sats)) < 0.05] = np.nan
        S.append(sats)
        T.append(t)
        C.append(code)
    S.append([])
    T.append(t0)
    C.append(np.zeros(0))
    return S, T, C


NAV_FILES = {
    "ucr": ("ucr_dir", ["COM3_200712.nav.gz"]),
    "hk": ("hk_dir", ["hksc155c.20n.gz", "hksc155c.20g.gz", "hksc155c.20l.gz", "hksc155c.20b.gz"]),
}


@pytest.mark.parametrize("name", sorted(NAV_FILES))
def test_batched_states_equal_per_epoch_calls(request, name):
    fixture, files = NAV_FILES[name]
    data_dir = request.getfixturevalue(fixture)    # skips when ../shared/data is absent
    nav = read_rinex_nav([data_dir / f for f in files])
    S, T, C = _random_epochs(nav, np.random.default_rng(11))
    many = E.transmit_states_from_code_many(nav, S, T, C)
    assert len(many) == len(S)
    n = 0
    for (st, ttx), s, t, c in zip(many, S, T, C):
        one, ttx1 = E.transmit_states_from_code(nav, s, t, c)
        for fld in ("pos_ecef_m", "vel_ecef_mps", "clk_s", "clk_drift_sps", "tgd_s", "ok"):
            a, b = np.asarray(getattr(st, fld)), np.asarray(getattr(one, fld))
            assert a.shape == b.shape, fld
            np.testing.assert_array_equal(a, b, err_msg=f"{fld} at t={t}")
        np.testing.assert_array_equal(np.asarray(ttx), np.asarray(ttx1))
        n += int(np.sum(np.asarray(one.ok)))
    assert n > 1000       # the comparison covered real satellite states, not only unknown satellites
