"""Cost of satellite_states() / transmit_states*() per call, on the MatRTKLIB mixed navigation file.

Run: ``python3 benchmarks/bench_satpos.py [path/to/nav]`` from the repository root. Prints microseconds
per call (best of 5 runs) for ~25 Kepler satellites, for GLONASS satellites (cached 60 s grid), and
for a mix of both.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fgo_nav.gnss.ephemeris import satellite_states, select_ephemeris, transmit_states, transmit_states_from_code  # noqa: E402
from fgo_nav.gnss.geodesy import geodetic_to_ecef  # noqa: E402
from fgo_nav.io.rinex_nav import read_rinex_nav  # noqa: E402

DEFAULT_NAV = REPO.parent / "shared" / "data" / "matrtklib_static_rtk" / "base.nav.gz"


def _time(fn, n_calls: int, repeats: int = 5) -> float:
    """Best of ``repeats`` mean call times [s] (the minimum is robust to other load on the machine)."""
    fn(0)                       # warm caches (record rows, GLONASS grid)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n_calls):
            fn(i)
        best = min(best, (time.perf_counter() - t0) / n_calls)
    return best


def main(argv: list[str]) -> None:
    path = Path(argv[1]) if len(argv) > 1 else DEFAULT_NAV
    t_read = time.perf_counter()
    nav = read_rinex_nav(path)
    t_read = time.perf_counter() - t_read
    # a time at which GLONASS records are valid too (their validity is only +-30 min)
    toes = [r.toe_gps_s for v in nav.glonass.values() for r in v] or [r.toe_gps_s for v in nav.kepler.values()
                                                                      for r in v]
    t_ref = float(np.median(toes)) + 100.0
    kep = [s for s in sorted(nav.kepler) if select_ephemeris(nav, s, t_ref) is not None][:25]
    glo = [s for s in sorted(nav.glonass) if select_ephemeris(nav, s, t_ref) is not None]
    mix = kep[:18] + glo[:7]
    rx = geodetic_to_ecef(np.radians(35.13), np.radians(136.98), 105.0)
    print(f"read {path.name}: {t_read * 1e3:.1f} ms")
    n = 400
    for name, sats in (("Kepler", kep), ("GLONASS", glo), ("mixed", mix)):
        if not sats:
            continue
        dt = _time(lambda i: satellite_states(nav, sats, t_ref + 0.5 * i), n)
        print(f"satellite_states   {name:8s} {len(sats):2d} sats: {dt * 1e6:8.1f} us/call "
              f"({dt * 1e6 / len(sats):.1f} us/sat)")
    code = np.full(len(mix), 2.2e7)
    dt = _time(lambda i: transmit_states_from_code(nav, mix, t_ref + 0.5 * i, code), n)
    print(f"transmit_states_from_code mixed {len(mix)} sats: {dt * 1e6:8.1f} us/call")
    dt = _time(lambda i: transmit_states(nav, mix, t_ref + 0.5 * i, rx), 100)
    print(f"transmit_states (light time)  mixed {len(mix)} sats: {dt * 1e6:8.1f} us/call")


if __name__ == "__main__":
    main(sys.argv)
