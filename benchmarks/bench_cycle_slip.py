"""Time the cycle-slip detector per epoch at 20 satellites (rover + base), with and without slips.

Run: ``cd /work/main && python3 benchmarks/bench_cycle_slip.py``. Prints the median and 95th percentile
of the wall time and of the thread CPU time (immune to other processes sharing the cores) of
``CycleSlipDetector.process`` per epoch [ms]; the target is < 2 ms (median).

``--sim``: also simulates 600 s urban-canyon and suburban campaigns (seeds 0 and 1) and scores the
detector against events.csv with and without aiding (:func:`fgo_nav.slip_report.run_on_simulation`);
``--sim-dir DIR`` keeps the simulated campaigns in DIR (reused when present), ``--seeds 0,1,2`` chooses the
seeds (default 0,1). ``--no-screen``: the same with the C/N0 reflection screen off (the detector of two sessions
ago); ``--no-steady``: without the integer repair inside steady reflections (the previous session's).
``--ucr``: decision counts of the three methods on the first 600 epochs of the real ucr drive.
``--delayed S``: the campaigns (and ucr) with the delayed repair on (``delayed_repair_s = S``): also prints the
delayed repairs on the >= 5 slip-free slips (exact / wrong, per class) and the combined exact rate.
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
          p_burst: float = 0.05, seed: int = 0, give_position: bool = True, delayed_s: float = 0.0) -> np.ndarray:
    sim = SlipSim(seed, n_sats=n_sats)
    rng = np.random.default_rng(seed + 1)
    det = CycleSlipDetector(CycleSlipParams(inertial_aiding=aiding, delayed_repair_s=delayed_s))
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


def main(delayed_s: float = 0.0) -> None:
    for label, kw in [("20 sats, aided, slips 2%/epoch + bursts", dict(aiding=True)),
                      ("20 sats, unaided", dict(aiding=False)),
                      ("20 sats, aided, no slips", dict(aiding=True, p_slip=0.0, p_burst=0.0)),
                      ("20 sats, aided, code position fallback", dict(aiding=True, give_position=False))]:
        ms, cpu_ms = bench(**kw, delayed_s=delayed_s)
        print(f"{label:42s} wall median {np.median(ms):.3f} ms  p95 {np.percentile(ms, 95):.3f} ms | "
              f"CPU median {np.median(cpu_ms):.3f} ms  p95 {np.percentile(cpu_ms, 95):.3f} ms")


def _ratio(a, b) -> str:
    return f"{a}/{b} = {a / b:.4f}" if b else f"{a}/0"


def sim_campaigns(out_root: Path, seeds=(0, 1), duration_s: float = 600.0, screen: bool = True,
                  steady: bool = True, delayed_s: float = 0.0) -> None:
    """Detection, false alarms (direct and reflected signals apart) and repair on simulated campaigns
    (``steady=False``: no integer repair inside a steady reflection, the previous session's detector)."""
    from fgo_nav.sim.campaign import simulate_campaign
    from fgo_nav.slip_report import run_on_simulation

    for scenario in ("urban-canyon", "suburban"):
        for seed in seeds:
            d = out_root / f"{scenario}_{seed}"
            if not (d / "events.csv").exists():
                simulate_campaign(d, scenario=scenario, seed=seed, duration_s=duration_s)
            for aided in (True, False):
                off = {} if screen else dict(nlos_cn0_drop_db=None, nlos_envelope_drop_db=None,
                                             nlos_base_drop_db=None, suspect_in_s=True)
                if not steady:
                    off["nlos_steady_cn0_db"] = None
                if delayed_s > 0.0:
                    off["delayed_repair_s"] = delayed_s
                r, _ = run_on_simulation(d, aided=aided, params=CycleSlipParams(inertial_aiding=aided, **off))
                clean = r["satellite_epochs"] - r["injected"]
                nlos_clean = r["nlos_satellite_epochs"] - r["nlos_injected"]
                print(f"{scenario} seed {seed} {'aided' if aided else 'unaided'}: "
                      f"detected {_ratio(r['detected'], r['injected'])}; false alarms: direct signals "
                      f"{_ratio(r['false_alarms'] - r['nlos_false_alarms'], clean - nlos_clean)}, reflected "
                      f"(flagged phase faults) {_ratio(r['nlos_false_alarms'], nlos_clean)}, all "
                      f"{_ratio(r['false_alarms'], clean)}; >=5 slip-free: exact "
                      f"{_ratio(r['ge5_repaired_exact'], r['ge5_detected'])}, wrong "
                      f"{_ratio(r['ge5_repaired_wrong'], r['ge5_detected'])}; direct-signal slips: exact "
                      f"{_ratio(r['ge5_los_repaired_exact'], r['ge5_los_detected'])}, wrong "
                      f"{_ratio(r['ge5_los_repaired_wrong'], r['ge5_los_detected'])}; slips inside a steady reflection: "
                      f"exact {_ratio(r['ge5_steady_repaired_exact'], r['ge5_steady_detected'])}, wrong "
                      f"{r['ge5_steady_repaired_wrong']}; at a reflection onset/end: exact "
                      f"{_ratio(r['ge5_transition_repaired_exact'], r['ge5_transition_detected'])}; integer ties of reflected "
                      f"phases {r['nlos_repaired_wrong']}; re-acquisitions exact "
                      f"{_ratio(r['relocks_repaired_exact'], r['relocks'])}, wrong {r['relocks_wrong']}; "
                      f"direct-signal epochs on a tight chain with a wrong integer "
                      f"{_ratio(r['chain_los_wrong'], r['chain_los_epochs'])}; "
                      f"{r['ms_per_epoch_median']:.2f} ms/epoch", flush=True)
                if delayed_s > 0.0:
                    print(f"    delayed repair {delayed_s:g} s: >=5 slip-free exact {r['ge5_delayed_exact']} (direct "
                          f"{r['ge5_delayed_los_exact']}, steady {r['ge5_delayed_steady_exact']}, onset/end "
                          f"{r['ge5_delayed_transition_exact']}), wrong {r['ge5_delayed_wrong']}; combined exact "
                          f"{_ratio(r['ge5_combined_exact'], r['ge5_detected'])}, wrong {r['ge5_combined_wrong']}; "
                          f"all delayed repairs {r['delayed_repairs']} (exact {r['delayed_exact']}, wrong "
                          f"{r['delayed_wrong']})", flush=True)


def ucr_counts(n_epochs: int = 600, delayed_s: float = 0.0) -> None:
    """New arcs, float ties and repairs per method on the first epochs of the real ucr drive."""
    import tempfile

    from fgo_nav.config import load_config
    from fgo_nav.pipeline import load_campaign

    data = ROOT.parent / "shared" / "data" / "ucr_riverside_rtk"
    toml = (f'[inputs]\nrover_obs = "{data / "COM3_200712.obs.gz"}"\nbase_obs = "{data / "rbst0711base.obs.gz"}"\n'
            f'nav = ["{data / "COM3_200712.nav.gz"}"]\n'
            "base_position_ecef_m = [-2430697.636, -4704189.056, 3544329.070]\n"
            '[gnss]\nsystems = ["G", "E"]\n[solver]\nmode = "float-rtk"\n')
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "ucr.toml"
        p.write_text(toml)
        epochs = load_campaign(load_config(p)).epochs[:n_epochs]
    for method in ("csdr", "lli-only", "reset"):
        det = CycleSlipDetector(CycleSlipParams(method=method, delayed_repair_s=delayed_s))
        c = dict(all_new=0, all_float=0, usable=0, new=0, float=0, repaired_nonzero=0, lli=0)
        for ep in epochs:
            d = det.process(ep)
            usable = {(s, str(b)) for s, b, ok in zip(ep.sats, ep.bands, ep.sat_ok) if ok}
            for key, x in d.items():
                c["all_new"] += x.action == "new_arc"
                c["all_float"] += x.action == "continue_float"
                if key in usable:
                    c["usable"] += 1
                    c["new"] += x.action == "new_arc"
                    c["float"] += x.action == "continue_float"
                    c["repaired_nonzero"] += x.repaired_integer and x.slip_cycles != 0.0
                    c["lli"] += x.lli
        print(f"ucr first {len(epochs)} epochs, {method}: all channels: {c['all_new']} new arcs, {c['all_float']} "
              f"float ties; healthy channels ({c['usable']} channel-epochs): {c['new']} new arcs, {c['float']} float, "
              f"{c['repaired_nonzero']} integer-repaired slips, {c['lli']} LLI-flagged; case b epochs "
              f"{det.stats.get('case_b', 0)}"
              + (f"; delayed repairs {len(det.delayed_repairs)} (integers "
                 f"{[r['integer'] for r in det.delayed_repairs]})" if delayed_s > 0.0 else ""), flush=True)


if __name__ == "__main__":
    delayed = float(sys.argv[sys.argv.index("--delayed") + 1]) if "--delayed" in sys.argv else 0.0
    main(delayed)
    if "--ucr" in sys.argv:
        ucr_counts(delayed_s=delayed)
    if "--sim" in sys.argv or "--sim-dir" in sys.argv:
        import tempfile

        screen = "--no-screen" not in sys.argv
        steady = "--no-steady" not in sys.argv
        seeds = (tuple(int(x) for x in sys.argv[sys.argv.index("--seeds") + 1].split(","))
                 if "--seeds" in sys.argv else (0, 1))
        if "--sim-dir" in sys.argv:
            sim_campaigns(Path(sys.argv[sys.argv.index("--sim-dir") + 1]), seeds=seeds, screen=screen, steady=steady,
                          delayed_s=delayed)
        else:
            with tempfile.TemporaryDirectory() as tmp:
                sim_campaigns(Path(tmp), seeds=seeds, screen=screen, steady=steady, delayed_s=delayed)
