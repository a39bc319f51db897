"""Time the cycle-slip detector per epoch at 20 satellites (rover + base), with and without slips.

Run: ``cd /work/main && python3 benchmarks/bench_cycle_slip.py``. Prints the median and 95th percentile
of the wall time and of the thread CPU time (immune to other processes sharing the cores) of
``CycleSlipDetector.process`` per epoch [ms]; the target is < 2 ms (median).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams  # noqa: E402
from fgo_nav.records import LLI_SLIP, MotionPrediction  # noqa: E402
from test_cycle_slip import SlipSim, random_slips  # noqa: E402


def bench(n_sats: int = 20, n_epochs: int = 600, aiding: bool = True, p_slip: float = 0.02,
          p_burst: float = 0.05, seed: int = 0, give_position: bool = True) -> np.ndarray:
    sim = SlipSim(seed, n_sats=n_sats)
    rng = np.random.default_rng(seed + 1)
    det = CycleSlipDetector(CycleSlipParams(inertial_aiding=aiding))
    z, zi = np.zeros(n_sats), np.zeros(n_sats, int)
    epochs = []
    ep = sim.observe(z, z, zi, zi)
    epochs.append((ep, None, sim.x.copy()))
    for _ in range(n_epochs):
        x0 = sim.x.copy()
        sim.advance(1.0)
        rs = random_slips(rng, n_sats, p_slip, p_burst)
        bs = random_slips(rng, n_sats, p_slip / 4, 0.0)
        lli = np.where(rs != 0, LLI_SLIP, 0)
        ep = sim.observe(rs, bs, lli, zi)
        pred = MotionPrediction(sim.x - x0 + rng.normal(0, 0.03, 3), np.eye(3) * 0.03**2) if aiding else None
        epochs.append((ep, pred, sim.x + rng.normal(0, 2.0, 3)))
    times, cpu = [], []
    for ep, pred, x in epochs:
        t0, c0 = time.perf_counter(), time.thread_time()
        det.process(ep, pred, x if give_position else None)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return np.array(times[1:]) * 1e3, np.array(cpu[1:]) * 1e3


def main() -> None:
    for label, kw in [("20 sats, aided, slips 2%/epoch + bursts", dict(aiding=True)),
                      ("20 sats, unaided", dict(aiding=False)),
                      ("20 sats, aided, no slips", dict(aiding=True, p_slip=0.0, p_burst=0.0)),
                      ("20 sats, aided, code position fallback", dict(aiding=True, give_position=False))]:
        ms, cpu_ms = bench(**kw)
        print(f"{label:42s} wall median {np.median(ms):.3f} ms  p95 {np.percentile(ms, 95):.3f} ms | "
              f"CPU median {np.median(cpu_ms):.3f} ms  p95 {np.percentile(cpu_ms, 95):.3f} ms")


if __name__ == "__main__":
    main()
