"""Foundation acceptance figures (issue 2): read speed, standalone/DGNSS against RTKLIB on the same files, and
multi-constellation standalone in Hong Kong. Needs ../shared/data; RTKLIB's rnx2rtkp for the comparison.

    python3 benchmarks/bench_foundation.py
"""

from __future__ import annotations

import glob
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fgo_nav.config import config_from_dict  # noqa: E402
from fgo_nav.estimators.spp import SppParams, solve_dgnss, solve_standalone  # noqa: E402
from fgo_nav.rtklib import find_rnx2rtkp, solve_rtklib  # noqa: E402
from fgo_nav.evaluate import evaluate  # noqa: E402
from fgo_nav.gnss.pairing import PairingParams, build_epochs  # noqa: E402
from fgo_nav.io.reference import read_reference  # noqa: E402
from fgo_nav.io.rinex_nav import read_rinex_nav  # noqa: E402
from fgo_nav.io.rinex_obs import read_rinex_obs  # noqa: E402
from fgo_nav.gnss.geodesy import ecef_to_enu, geodetic_to_ecef  # noqa: E402

DATA = REPO.parent / "shared" / "data"
UCR = DATA / "ucr_riverside_rtk"
BASE_POS = [-2430697.636, -4704189.056, 3544329.070]

def _fmt(m):
    h = m["horizontal_error_m"]
    return f"{h['p50']:7.3f} {h['p68']:7.3f} {h['p95']:7.3f} {h['p99']:7.3f}   avail {m['availability']:.3f}"


def read_speed(n=5):
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        read_rinex_obs(UCR / "COM3_200712.obs.gz")
        read_rinex_obs(UCR / "rbst0711base.obs.gz")
        read_rinex_nav(UCR / "COM3_200712.nav.gz")
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def main():
    med, ts = read_speed()
    print(f"read ucr rover + base + nav (63 min, 1 Hz): median {med:.2f} s over {len(ts)} runs "
          f"({', '.join(f'{t:.2f}' for t in ts)}); target < 15 s")
    rover = read_rinex_obs(UCR / "COM3_200712.obs.gz")
    base = read_rinex_obs(UCR / "rbst0711base.obs.gz")
    nav = read_rinex_nav(UCR / "COM3_200712.nav.gz")
    t0 = time.perf_counter()
    epochs = build_epochs(rover, nav, base, np.array(BASE_POS), PairingParams(systems=("G", "E", "C")))
    print(f"pairing + geometry of {len(epochs)} epochs: {time.perf_counter() - t0:.2f} s")
    ref = read_reference(UCR / "groundtruth.csv.gz", t_ref_gps_s=epochs[0].t_gps_s)
    print("\nucr_riverside_rtk, GPS+Galileo+BeiDou L1, el mask 10, C/N0 mask 35; horizontal error [m]")
    print(f"{'solution':24s} {'p50':>7s} {'p68':>7s} {'p95':>7s} {'p99':>7s}")
    p = SppParams()
    for name, fn in (("fgo_nav standalone", solve_standalone), ("fgo_nav dgnss", solve_dgnss)):
        sol = fn(epochs, p)
        print(f"{name:24s} {_fmt(evaluate(sol, ref))}   ({sol.runtime_s:.2f} s)")
    cfg = config_from_dict({"inputs": {"rover_obs": str(UCR / "COM3_200712.obs.gz"),
                                       "base_obs": str(UCR / "rbst0711base.obs.gz"),
                                       "nav": [str(UCR / "COM3_200712.nav.gz")], "base_position_ecef_m": BASE_POS},
                            "gnss": {"systems": ["G", "E", "C"]}})
    if find_rnx2rtkp() is None:
        print("rnx2rtkp not installed: RTKLIB rows skipped")
    else:
        with tempfile.TemporaryDirectory() as td:
            for mode in ("single", "dgps"):
                rsol, _ = solve_rtklib(cfg, mode, Path(td))
                print(f"{'RTKLIB ' + mode:24s} {_fmt(evaluate(rsol, ref))}")
    hk = DATA / "urbannav_hk_static"
    r = read_rinex_obs(hk / "2020_06_03_TST_03.obs.gz")
    n = read_rinex_nav(sorted(glob.glob(str(hk / "hksc155*.gz"))))
    truth = geodetic_to_ecef(np.radians(22.299915404), np.radians(114.177707462), 4.89)
    print("\nurbannav_hk_static standalone, horizontal error [m] against the surveyed point")
    for syss in (("G",), ("G", "R", "E", "C")):
        sol = solve_standalone(build_epochs(r, n, None, None, PairingParams(systems=syss)), p)
        ok = np.isfinite(sol.pos_ecef_m[:, 0])
        e = ecef_to_enu(sol.pos_ecef_m[ok], truth)
        h = np.hypot(e[:, 0], e[:, 1])
        print(f"{'+'.join(syss):10s} epochs {ok.sum():4d}/{len(sol.t_gps_s)}  p68 {np.percentile(h, 68):.2f}  "
              f"p95 {np.percentile(h, 95):.2f}  p99 {np.percentile(h, 99):.2f}")


if __name__ == "__main__":
    main()
