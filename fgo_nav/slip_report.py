"""Score cycle-slip decisions against a simulation's truth (``events.csv`` of :mod:`fgo_nav.sim.campaign`).

``events.csv`` columns: ``type,t_start_gps_s,t_end_gps_s,sat,receiver,band,size_cycles,lli_flagged`` with
types ``slip`` (the ambiguity of a tracked channel jumps by ``size_cycles`` at ``t_start``),
``loss_of_lock`` (the channel is lost from ``t_start`` and re-acquired at ``t_end`` with a new ambiguity,
``size_cycles`` = new minus old), ``outage`` (receiver-wide) and ``nlos`` (ignored here).

Scoring, per channel (sat, band) and decision epoch, against the single-difference truth jump = rover
jumps minus base jumps since the channel's previous decision:

* a channel-epoch is *linked* when the channel had a decision at the previous decision epoch, not more
  than ``max_gap_s`` before, and no loss of lock or outage touched it in between; only linked
  channel-epochs are scored (``satellite_epochs``); a channel back after missing epochs or a loss of
  lock (within ``max_gap_s``) is a *re-acquisition*, scored apart (``relocks*``: exact when the decision
  continues the arc with the true ambiguity change); the rest are new arcs by nature;
* *plain* decision = ``ARC_CONTINUE`` with zero slip; *injected* = linked with a nonzero SD jump from
  ``slip`` events; *detected* = injected and not plain; *false alarm* = linked, zero jump, not plain;
* *repaired_exact* = injected, ``ARC_CONTINUE`` and slip equal to the truth; *repaired_wrong* = any
  linked channel-epoch decided ``ARC_CONTINUE`` with a slip different from the truth, other than zero
  (a zero on a slipped channel is a miss);
* ``chain_los_wrong`` (of ``chain_los_epochs``): channel-epochs on a direct signal whose ambiguity is tied
  tightly (``ARC_CONTINUE``) to a chain since the last float tie or new arc along which the tied slips do not
  sum to the true jumps: the integer error the estimators would carry (a wrong tie inside a reflected stretch
  that a float tie at its end cuts off does not count here);
* ``nlos_*``: the same restricted to channel-epochs whose satellite was received by reflection at either
  end of the interval. The reflected path's excess delay (0.5 m to tens of metres, changing with the street
  geometry and heading) enters the phase as a non-integer, non-geometric jump: the ambiguity did not
  change, yet the phase is inconsistent with the geometry, so flagging it is the detector doing its job on
  a measurement fault, not a false slip alarm; and an integer "repair" of such a jump is wrong against the
  ambiguity truth. They are therefore scored apart: ``false_alarms - nlos_false_alarms`` over the direct
  (line-of-sight) slip-free channel-epochs is the false-alarm rate of the slip test proper
  (``los_false_alarm_rate`` in :func:`run_on_simulation`), ``ge5_los_*`` the repair figures of slips on
  direct signals, ``nlos_repaired_wrong`` the integer ties of reflected phases.
* ``ge5_steady_*``: the >= 5 slip-free figures of slips inside one reflected run (reflected at both epochs,
  same run: the excess path is common to both ends, so the jump is the integer slip plus the small change of
  the excess path, and "exact" is well defined); ``ge5_transition_*``: the other slips on reflected channels
  (a reflection starting, ending or replaced between the epochs). At a transition the phase jump is the slip
  plus the whole excess path (metres): the ambiguity truth still defines "exact", but no phase-only decision
  can reach it except by chance, so a float tie there is the right decision, scored as not exact.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from fgo_nav.errors import InputFileError
from fgo_nav.records import ARC_CONTINUE, ARC_CONTINUE_FLOAT, ARC_NEW, SlipDecision

EVENT_COLUMNS = ("type", "t_start_gps_s", "t_end_gps_s", "sat", "receiver", "band", "size_cycles", "lli_flagged")


def read_events(path) -> list[dict]:
    """Rows of an ``events.csv`` as dicts with typed values (times [s], size [cycles])."""
    path = Path(path)
    try:
        fh = open(path, newline="")
    except OSError as err:
        raise InputFileError(path, f"cannot open: {err}") from err
    rows = []
    with fh:
        rd = csv.reader(fh)
        header = next(rd, None)
        if header is None or tuple(h.strip() for h in header[:len(EVENT_COLUMNS)]) != EVENT_COLUMNS:
            raise InputFileError(path, f"expected header {','.join(EVENT_COLUMNS)}, found {header}", 1)
        for ln, r in enumerate(rd, start=2):
            if not r:
                continue
            try:
                rows.append({"type": r[0], "t_start": float(r[1]), "t_end": float(r[2]), "sat": r[3],
                             "receiver": r[4], "band": r[5], "size": int(float(r[6])), "lli": int(float(r[7]))})
            except (ValueError, IndexError) as err:
                raise InputFileError(path, f"malformed event row {r}: {err}", ln) from err
    return rows


def _plain(d: SlipDecision) -> bool:
    return d.action == ARC_CONTINUE and d.slip_cycles == 0.0


def evaluate_against_events(decisions_log: Iterable, events_csv_path, *, base_times: list | None = None,
                            max_gap_s: float = 5.0, time_tol_s: float = 1e-3, details: list | None = None,
                            delayed_repairs: Iterable | None = None) -> dict:
    """Detection, false alarms and repair of cycle-slip decisions against the simulated truth.

    Args:
        decisions_log: ``(t_gps_s, {(sat, band): SlipDecision})`` per epoch in time order (or a mapping
            from time to decisions).
        events_csv_path: the simulation's events.csv.
        base_times: base epoch time per log entry (``GnssEpoch.base_t_gps_s``) for the base's events;
            default: the rover time.
        max_gap_s: the detector's ``max_gap_s`` (longer intervals start new arcs, not scored).
        time_tol_s: tolerance when comparing event and epoch times [s].
        details: when a list, one dict per linked channel-epoch with a nonzero truth jump or a wrong integer
            is appended (``t``, ``t_prev``, ``key``, ``action``, ``slip``, ``truth``, ``n_clean``, ``nlos``,
            ``reflection``: ``"direct"``, ``"steady"`` (one reflected run spans both epochs), ``"onset"``,
            ``"end"`` or ``"change"`` (reflected at both ends, different runs), ``delayed``: the delayed
            repair's SD integer or None), for per-slip analysis.
        delayed_repairs: the detector's delayed repairs (:attr:`fgo_nav.cycle_slip.CycleSlipDetector.
            delayed_repairs`: dicts with ``key``, ``t_gps_s`` of the slip epoch and the SD ``integer``), scored
            apart from the per-epoch decisions: ``delayed_repairs`` / ``delayed_exact`` / ``delayed_wrong`` over
            every linked channel-epoch they name (a nonzero integer on a slip-free one is wrong), and on the
            >= 5 slip-free denominator, for detected slips the per-epoch decision did not repair exactly,
            ``ge5_delayed_exact`` / ``ge5_delayed_wrong`` (also per class: ``ge5_delayed_{los,steady,
            transition}_{exact,wrong}``), and the totals ``ge5_combined_exact`` / ``ge5_combined_wrong``
            (per-epoch plus delayed) with ``ge5_combined_exact_rate`` / ``ge5_combined_wrong_rate``.

    Returns:
        The metrics.json ``cycle_slips`` block (``injected``, ``detected``, ``missed``, ``false_alarms``,
        ``satellite_epochs``, ``repaired_exact``) plus ``repaired_wrong``, ``detection_rate``,
        ``false_alarm_rate``, the same figures on epochs with >= 5 slip-free satellites (``ge5_*``),
        decision counts, re-acquisitions after a loss of lock (``relocks``, ``relocks_repaired_exact``),
        and ``cs_free_rate`` per satellite (share of its decision epochs with every channel plain).
    """
    if isinstance(decisions_log, Mapping):
        log = sorted(decisions_log.items())
    else:
        # a Sequence (list, pipeline's compact DecisionLog) is read as it is: no copy of a campaign's decisions
        log = decisions_log if isinstance(decisions_log, Sequence) else list(decisions_log)
    events = read_events(events_csv_path)
    if base_times is not None and len(base_times) != len(log):
        raise ValueError(f"base_times has {len(base_times)} entries, the log {len(log)}")
    times = [float(t) for t, _ in log]
    btimes = [float(b) if b is not None else t for b, t in zip(base_times or times, times)]

    # truth jumps and disturbances per channel: lists of (time, size) and (t0, t1)
    jumps = {"rover": defaultdict(list), "base": defaultdict(list)}
    cuts = {"rover": defaultdict(list), "base": defaultdict(list)}
    relock_at = {"rover": defaultdict(list), "base": defaultdict(list)}
    outages = {"rover": [], "base": []}
    nlos = {"rover": defaultdict(list), "base": defaultdict(list)}
    for ev in events:
        rx = ev["receiver"] if ev["receiver"] in ("rover", "base") else None
        if rx is None:
            continue
        key = (ev["sat"], ev["band"])
        if ev["type"] == "slip":
            jumps[rx][key].append((ev["t_start"], ev["size"]))
        elif ev["type"] == "loss_of_lock":
            cuts[rx][key].append((ev["t_start"], ev["t_end"]))
            relock_at[rx][key].append((ev["t_end"], ev["size"]))
        elif ev["type"] == "outage":
            outages[rx].append((ev["t_start"], ev["t_end"]))
        elif ev["type"] == "nlos":
            nlos[rx][ev["sat"]].append((ev["t_start"], ev["t_end"]))

    def _sum(lst, t0, t1):
        return sum(s for t, s in lst if t0 + time_tol_s < t <= t1 + time_tol_s)

    def _touched(rx, key, t0, t1):
        for a, b in cuts[rx].get(key, ()):
            if a <= t1 + time_tol_s and b > t0 + time_tol_s:
                return True
        for a, b in outages[rx]:
            if a <= t1 + time_tol_s and b > t0 + time_tol_s:
                return True
        return False

    def _nlos(sat, t0, t1):
        return any(a <= t1 + time_tol_s and b >= t0 - time_tol_s for a, b in nlos["rover"].get(sat, ()))

    def _reflection(sat, t0, t1):
        runs = nlos["rover"].get(sat, ())
        at0 = [r for r in runs if r[0] - time_tol_s <= t0 <= r[1] + time_tol_s]
        at1 = [r for r in runs if r[0] - time_tol_s <= t1 <= r[1] + time_tol_s]
        if at0 and at1:
            return "steady" if at0[0] == at1[0] else "change"
        if at1:
            return "onset"
        if at0:
            return "end"
        return "change" if _nlos(sat, t0, t1) else "direct"

    out = dict(injected=0, detected=0, missed=0, false_alarms=0, satellite_epochs=0, repaired_exact=0,
               nlos_satellite_epochs=0, nlos_false_alarms=0, nlos_injected=0, nlos_detected=0,
               nlos_repaired_exact=0, nlos_repaired_wrong=0, ge5_los_detected=0, ge5_los_repaired_exact=0,
               ge5_los_repaired_wrong=0,
               repaired_wrong=0, ge5_detected=0, ge5_repaired_exact=0, ge5_repaired_wrong=0, relocks=0,
               relocks_repaired_exact=0, relocks_new_arc=0, relocks_wrong=0, relocks_wrong_nlos=0,
               chain_los_epochs=0, chain_los_wrong=0, ge5_steady_detected=0, ge5_steady_repaired_exact=0,
               ge5_steady_repaired_wrong=0, ge5_transition_detected=0, ge5_transition_repaired_exact=0,
               decisions={ARC_CONTINUE: 0, ARC_CONTINUE_FLOAT: 0, ARC_NEW: 0},
               delayed_repairs=0, delayed_exact=0, delayed_wrong=0, ge5_delayed_exact=0, ge5_delayed_wrong=0,
               ge5_delayed_los_exact=0, ge5_delayed_los_wrong=0, ge5_delayed_steady_exact=0,
               ge5_delayed_steady_wrong=0, ge5_delayed_transition_exact=0, ge5_delayed_transition_wrong=0)
    delayed: dict = {}
    for rec in delayed_repairs or ():
        delayed[(tuple(rec["key"]), round(float(rec["t_gps_s"]), 3))] = float(rec["integer"])

    def _delayed(key, t, truth):
        z = delayed.get((key, round(float(t), 3)))
        if z is not None:
            out["delayed_repairs"] += 1
            out["delayed_exact"] += z == truth
            out["delayed_wrong"] += z != truth
        return z
    sat_n: dict[str, int] = defaultdict(int)
    sat_free: dict[str, int] = defaultdict(int)
    last_seen: dict = {}
    chain_err: dict = {}     # channel -> accumulated (tied slips - true jumps) since its last float tie / new arc

    def _chain(key, d, true_jump, t):
        # a tight tie carries the ambiguity on: its error accumulates until a float tie or a new arc cuts the
        # chain; what matters for positioning is a nonzero sum while the signal is direct again
        if d.action != ARC_CONTINUE:
            chain_err.pop(key, None)
            return
        err = chain_err.get(key, 0.0) + d.slip_cycles - true_jump
        chain_err[key] = err
        if not _nlos(key[0], t, t):
            out["chain_los_epochs"] += 1
            out["chain_los_wrong"] += abs(err) > 1e-6
    prev_t = None
    prev_tb = None
    for j, (t, dec) in enumerate(log):
        tb = btimes[j]
        per_sat: dict[str, bool] = {}
        scored = []
        for key, d in dec.items():
            out["decisions"][d.action] = out["decisions"].get(d.action, 0) + 1
            per_sat[key[0]] = per_sat.get(key[0], True) and _plain(d) and not d.detected
            last = last_seen.get(key)
            last_seen[key] = (t, tb)
            if last is None or t - last[0] > max_gap_s + time_tol_s:
                chain_err.pop(key, None)
                continue
            t0, tb0 = last
            touched = (t0 != prev_t or _touched("rover", key, t0, t) or _touched("base", key, tb0, tb))
            if touched:
                # a short outage or loss of lock that the detector may bridge: score the re-acquisition
                dn = _sum(relock_at["rover"].get(key, ()), t0, t) - _sum(relock_at["base"].get(key, ()), tb0, tb)
                dn += _sum(jumps["rover"].get(key, ()), t0, t) - _sum(jumps["base"].get(key, ()), tb0, tb)
                out["relocks"] += 1
                _delayed(key, t, dn)
                _chain(key, d, dn, t)
                if d.action == ARC_CONTINUE and d.slip_cycles == dn:
                    out["relocks_repaired_exact"] += 1
                elif d.action == ARC_NEW:
                    out["relocks_new_arc"] += 1
                elif d.action == ARC_CONTINUE:
                    out["relocks_wrong"] += 1
                    out["relocks_wrong_nlos"] += _nlos(key[0], t0, t)
                continue
            sd = _sum(jumps["rover"].get(key, ()), prev_t, t) - _sum(jumps["base"].get(key, ()), prev_tb, tb)
            scored.append((key, d, sd, _nlos(key[0], prev_t, t)))
            _chain(key, d, sd, t)
        n_clean = len({k[0] for k, _d, sd, _n in scored if sd == 0})
        for key, d, sd, is_nlos in scored:
            out["satellite_epochs"] += 1
            out["nlos_satellite_epochs"] += is_nlos
            plain = _plain(d)
            wrong = d.action == ARC_CONTINUE and d.slip_cycles != sd and d.slip_cycles != 0.0
            out["repaired_wrong"] += wrong
            out["nlos_repaired_wrong"] += wrong and is_nlos
            z_del = _delayed(key, t, sd)
            if details is not None and (sd != 0 or wrong or z_del is not None):
                details.append({"t": t, "t_prev": prev_t, "key": key, "action": d.action, "slip": d.slip_cycles,
                                "truth": sd, "n_clean": n_clean, "nlos": is_nlos,
                                "reflection": _reflection(key[0], prev_t, t), "delayed": z_del})
            if sd != 0:
                out["injected"] += 1
                out["nlos_injected"] += is_nlos
                if plain:
                    out["missed"] += 1
                else:
                    out["detected"] += 1
                    out["nlos_detected"] += is_nlos
                exact = d.action == ARC_CONTINUE and d.slip_cycles == sd
                out["repaired_exact"] += exact
                out["nlos_repaired_exact"] += exact and is_nlos
                if n_clean >= 5 and not plain:
                    out["ge5_detected"] += 1
                    out["ge5_repaired_exact"] += exact
                    out["ge5_repaired_wrong"] += wrong
                    if z_del is not None and not exact and not wrong:
                        cls = ("los" if not is_nlos else
                               "steady" if _reflection(key[0], prev_t, t) == "steady" else "transition")
                        out["ge5_delayed_exact"] += z_del == sd
                        out["ge5_delayed_wrong"] += z_del != sd
                        out[f"ge5_delayed_{cls}_exact"] += z_del == sd
                        out[f"ge5_delayed_{cls}_wrong"] += z_del != sd
                    if not is_nlos:
                        out["ge5_los_detected"] += 1
                        out["ge5_los_repaired_exact"] += exact
                        out["ge5_los_repaired_wrong"] += wrong
                    elif _reflection(key[0], prev_t, t) == "steady":
                        out["ge5_steady_detected"] += 1
                        out["ge5_steady_repaired_exact"] += exact
                        out["ge5_steady_repaired_wrong"] += wrong
                    else:
                        out["ge5_transition_detected"] += 1
                        out["ge5_transition_repaired_exact"] += exact
            elif not plain:
                out["false_alarms"] += 1
                out["nlos_false_alarms"] += is_nlos
        for sat, free in per_sat.items():
            sat_n[sat] += 1
            sat_free[sat] += free
        prev_t, prev_tb = t, tb
    clean = out["satellite_epochs"] - out["injected"]
    out["detection_rate"] = out["detected"] / out["injected"] if out["injected"] else math.nan
    out["false_alarm_rate"] = out["false_alarms"] / clean if clean else math.nan
    out["ge5_exact_rate"] = out["ge5_repaired_exact"] / out["ge5_detected"] if out["ge5_detected"] else math.nan
    out["ge5_wrong_rate"] = out["ge5_repaired_wrong"] / out["ge5_detected"] if out["ge5_detected"] else math.nan
    out["ge5_combined_exact"] = out["ge5_repaired_exact"] + out["ge5_delayed_exact"]
    out["ge5_combined_wrong"] = out["ge5_repaired_wrong"] + out["ge5_delayed_wrong"]
    n5 = out["ge5_detected"]
    out["ge5_combined_exact_rate"] = out["ge5_combined_exact"] / n5 if n5 else math.nan
    out["ge5_combined_wrong_rate"] = out["ge5_combined_wrong"] / n5 if n5 else math.nan
    out["cs_free_rate"] = {s: sat_free[s] / sat_n[s] for s in sorted(sat_n)}
    return out


def metrics_block(report: dict) -> dict:
    """The ``cycle_slips`` block of metrics.json (INTERFACE.md) from :func:`evaluate_against_events`."""
    return {k: int(report[k]) for k in ("injected", "detected", "missed", "false_alarms", "satellite_epochs",
                                        "repaired_exact")}


def run_on_simulation(campaign_dir, *, aided: bool = True, pred_sigma_m: float = 0.03, pos_sigma_m: float = 1.0,
                      seed: int = 0, params=None, details: list | None = None) -> tuple[dict, dict]:
    """Run the detector over a simulated campaign (``fgo-nav simulate`` folder) and score it.

    The rover position given to the detector is the truth plus ``pos_sigma_m`` noise (a navigation
    solution), and with ``aided`` the motion prediction is the true displacement plus ``pred_sigma_m``
    noise per axis (an INS prediction of that quality, no clock prediction). With ``details`` (a list), the
    per-slip records of :func:`evaluate_against_events` are appended to it; the detector's delayed repairs
    (``params.delayed_repair_s``) are scored with the decisions.

    Returns:
        ``(report, detector_stats)``: :func:`evaluate_against_events` of the decisions and the
        detector's counters, with ``ms_per_epoch_median`` added to the report.
    """
    import time

    import numpy as np

    from fgo_nav.config import load_config
    from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams
    from fgo_nav.pipeline import load_campaign
    from fgo_nav.records import MotionPrediction

    campaign_dir = Path(campaign_dir)
    camp = load_campaign(load_config(campaign_dir / "config.toml"))
    ref = camp.reference
    rng = np.random.default_rng(seed)
    det = CycleSlipDetector(params or CycleSlipParams(inertial_aiding=aided))
    log, btimes, wall = [], [], []
    prev = None
    for ep in camp.epochs:
        x = np.array([np.interp(ep.t_gps_s, ref.t_gps_s, ref.pos_ecef_m[:, i]) for i in range(3)])
        pred = None
        if aided and prev is not None:
            pred = MotionPrediction(x - prev + rng.normal(0.0, pred_sigma_m, 3), np.eye(3) * pred_sigma_m**2)
        t0 = time.perf_counter()
        dec = det.process(ep, pred, x + rng.normal(0.0, pos_sigma_m, 3))
        wall.append(time.perf_counter() - t0)
        log.append((ep.t_gps_s, dec))
        btimes.append(ep.base_t_gps_s)
        prev = x
    rep = evaluate_against_events(log, campaign_dir / "events.csv", base_times=btimes,
                                  max_gap_s=det.params.max_gap_s, details=details,
                                  delayed_repairs=det.delayed_repairs)
    los_clean = rep["satellite_epochs"] - rep["injected"] - rep["nlos_satellite_epochs"]
    rep["los_false_alarm_rate"] = ((rep["false_alarms"] - rep["nlos_false_alarms"]) / los_clean
                                   if los_clean > 0 else math.nan)
    rep["ms_per_epoch_median"] = float(np.median(wall) * 1e3) if wall else math.nan
    return rep, det.stats


def evaluate_graph_repairs(decisions_log, repairs: Iterable, events_csv_path, *, base_times: list | None = None,
                           max_gap_s: float = 5.0, time_tol_s: float = 1e-3) -> dict:
    """Score the graph-level slip repairs (:mod:`fgo_nav.estimators.slip_fixing`) with the detector's own.

    A repair ties the channel's ambiguity variable used last at ``t_before_s`` to the one first used at
    ``t_gps_s`` by an integer; its truth is the single-difference ambiguity change over ``(t_before_s,
    t_gps_s]`` (rover slips and re-acquisitions minus the base's, from ``events.csv``).

    Args:
        decisions_log, events_csv_path, base_times, max_gap_s, time_tol_s: as :func:`evaluate_against_events`.
        repairs: the records of ``Solution.stats["graph_slip_repair"]["repairs"]`` (``t_gps_s``,
            ``t_before_s``, ``sat``, ``band``, ``integer``, ``accepted``).

    Returns:
        ``graph_tested``, ``graph_accepted``, ``graph_exact``, ``graph_wrong`` (accepted with an integer other
        than the truth, over every pair, slipped or not), ``graph_wrong_nlos`` (of those, on a channel received
        by reflection in the interval), ``graph_rejected_integer_right`` (tested, refused, nearest integer
        right); on the detected slips of epochs with >= 5 slip-free satellites (the denominator of
        ``ge5_repaired_exact``): ``ge5_detected``, ``ge5_detector_exact``/``_wrong`` (the detector's own),
        ``ge5_graph_exact``/``_wrong`` (slips the detector left float, covered by an accepted repair),
        ``ge5_combined_exact``/``_wrong`` and their rates; ``details``: per repair its ``truth``.
    """
    log = sorted(decisions_log.items()) if isinstance(decisions_log, Mapping) else list(decisions_log)
    details: list = []
    rep = evaluate_against_events(log, events_csv_path, base_times=base_times, max_gap_s=max_gap_s,
                                  time_tol_s=time_tol_s, details=details)
    events = read_events(events_csv_path)
    change = {"rover": defaultdict(list), "base": defaultdict(list)}
    nlos = defaultdict(list)
    for ev in events:
        if ev["type"] in ("slip", "loss_of_lock") and ev["receiver"] in change:
            t_ev = ev["t_start"] if ev["type"] == "slip" else ev["t_end"]
            change[ev["receiver"]][(ev["sat"], ev["band"])].append((t_ev, ev["size"]))
        elif ev["type"] == "nlos" and ev["receiver"] == "rover":
            nlos[ev["sat"]].append((ev["t_start"], ev["t_end"]))

    def _truth(key, t0, t1):
        s = 0
        for rx, sgn in (("rover", 1), ("base", -1)):
            s += sgn * sum(sz for t, sz in change[rx].get(key, ()) if t0 + time_tol_s < t <= t1 + time_tol_s)
        return s

    out = dict(graph_tested=0, graph_accepted=0, graph_exact=0, graph_wrong=0, graph_wrong_nlos=0,
               graph_rejected_integer_right=0)
    accepted: dict = defaultdict(list)
    rdet = []
    for r in repairs:
        key = (str(r["sat"]), str(r["band"]))
        t0, t1 = float(r["t_before_s"]), float(r["t_gps_s"])
        truth = _truth(key, t0, t1)
        integer = r.get("integer", math.nan)
        tested = integer is not None and math.isfinite(float(integer))
        refl = any(a <= t1 + time_tol_s and b >= t0 - time_tol_s for a, b in nlos.get(key[0], ()))
        rdet.append({**r, "truth": truth, "nlos": refl})
        if not tested:
            continue
        out["graph_tested"] += 1
        right = int(round(float(integer))) == truth
        if r.get("accepted"):
            out["graph_accepted"] += 1
            out["graph_exact"] += right
            out["graph_wrong"] += not right
            out["graph_wrong_nlos"] += (not right) and refl
            accepted[key].append((t0, t1, right))
        else:
            out["graph_rejected_integer_right"] += right
    g = dict(ge5_detected=0, ge5_detector_exact=0, ge5_detector_wrong=0, ge5_graph_exact=0, ge5_graph_wrong=0)
    for d in details:
        plain = d["action"] == ARC_CONTINUE and d["slip"] == 0.0
        if d["truth"] == 0 or plain or d["n_clean"] < 5:
            continue
        g["ge5_detected"] += 1
        if d["action"] == ARC_CONTINUE:
            exact = d["slip"] == d["truth"]
            g["ge5_detector_exact"] += exact
            g["ge5_detector_wrong"] += not exact
            continue
        cover = [right for t0, t1, right in accepted.get(tuple(d["key"]), ())
                 if t0 + time_tol_s < float(d["t"]) <= t1 + time_tol_s]
        if cover:
            g["ge5_graph_exact"] += all(cover)
            g["ge5_graph_wrong"] += not all(cover)
    out.update(g)
    out["ge5_combined_exact"] = g["ge5_detector_exact"] + g["ge5_graph_exact"]
    out["ge5_combined_wrong"] = g["ge5_detector_wrong"] + g["ge5_graph_wrong"]
    n = g["ge5_detected"]
    out["ge5_detector_exact_rate"] = g["ge5_detector_exact"] / n if n else math.nan
    out["ge5_combined_exact_rate"] = out["ge5_combined_exact"] / n if n else math.nan
    out["ge5_combined_wrong_rate"] = out["ge5_combined_wrong"] / n if n else math.nan
    out["ge5_repaired_exact"] = rep["ge5_repaired_exact"]
    out["details"] = rdet
    return out
