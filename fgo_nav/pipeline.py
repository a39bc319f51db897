"""From a configuration to results on disk: load the campaign, run one mode/solver, write outputs and metrics.

Data flow::

    config.toml --load_config--> Config
    RINEX obs (rover, base) --read_rinex_obs--> ObsData ┐
    RINEX nav --read_rinex_nav--> NavData ──────────────┼─ pairing.build_epochs --> [GnssEpoch]
    IMU csv --read_imu--> ImuData                       │                              │
    reference --read_reference--> Trajectory            │     estimators (spp, graph, ekf) <┘
                                                         └──> Solution --> output (pos, csv), evaluate (metrics.json), plots
"""

from __future__ import annotations

import json
import logging
import time
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import MODES_WITH_BASE, MODES_WITH_IMU, Config
from .errors import ConfigError, DataMismatchError, FgoNavError, RunFailed
from .gnss.pairing import PairingParams, build_epochs
from .records import GnssEpoch, ImuData, NavData, ObsData, Solution, Trajectory

log = logging.getLogger(__name__)


@dataclass
class Campaign:
    """Everything read from the files of one campaign."""

    cfg: Config
    rover: ObsData
    nav: NavData
    base: ObsData | None
    epochs: list[GnssEpoch]
    imu: ImuData | None = None
    reference: Trajectory | None = None
    load_s: dict = field(default_factory=dict)
    # the graph's initialiser started in a forked child by load_campaign(prefetch_init=True) (solve takes it)
    init_future: object = field(default=None, repr=False, compare=False)


def spp_params(cfg: Config):
    from .estimators.spp import SppParams

    g = cfg.gnss
    return SppParams(code_sigma_m=g.code_sigma_m, doppler_sigma_mps=g.doppler_sigma_mps,
                     elevation_mask_deg=g.elevation_mask_deg, cn0_mask_dbhz=g.cn0_mask_dbhz,
                     t_elev_deg=g.elevation_weight_threshold_deg)


def load_campaign(cfg: Config, need_base: bool = True, need_imu: bool = False, prefetch_init: bool = False) -> Campaign:
    """Read the campaign's files and pair rover and base epochs.

    ``prefetch_init``: start the factor graph's initialiser (:func:`graph_initialiser`) in a forked child once
    the epochs are paired, so that it runs on the second core while the IMU and reference files are read;
    :func:`solve` takes its result (the same values: :class:`fgo_nav.forked.ForkedCall`).
    """
    from .io.rinex_nav import read_rinex_nav
    from .io.rinex_obs import read_rinex_obs

    inp = cfg.inputs
    if inp.rover_obs is None:
        raise ConfigError("missing: the rover observation file is required", cfg.path, "inputs", "rover_obs")
    if not inp.nav:
        raise ConfigError("missing: at least one broadcast navigation file is required", cfg.path, "inputs", "nav")
    t = {}
    t0 = time.perf_counter()
    bands = tuple(cfg.gnss.frequencies)
    prio = cfg.gnss.signal_priority
    rover = read_rinex_obs(inp.rover_obs, bands=bands, systems=cfg.gnss.systems, signal_priority=prio)
    t["rover_s"] = time.perf_counter() - t0
    base = None
    if inp.base_obs is not None and need_base:
        t1 = time.perf_counter()
        base = read_rinex_obs(inp.base_obs, bands=bands, systems=cfg.gnss.systems, signal_priority=prio)
        t["base_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    nav = read_rinex_nav(list(inp.nav))
    t["nav_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    base_pos = None if inp.base_position_ecef_m is None else np.asarray(inp.base_position_ecef_m, float)
    pp = PairingParams(systems=tuple(cfg.gnss.systems), max_base_age_s=cfg.gnss.max_base_age_s)
    epochs = build_epochs(rover, nav, base, base_pos, pp)
    t["pairing_s"] = time.perf_counter() - t1
    init_future = None
    if prefetch_init:
        from .forked import ForkedCall

        init_future = ForkedCall(graph_initialiser, cfg, epochs)
    imu = None
    if inp.imu is not None and need_imu:
        from .io.imu import load_imu

        imu = load_imu(cfg, t_ref_gps_s=epochs[0].t_gps_s)
        if imu.t_gps_s[-1] < epochs[0].t_gps_s or imu.t_gps_s[0] > epochs[-1].t_gps_s:
            raise DataMismatchError(
                f"{inp.imu}: IMU data ({imu.t_gps_s[0]:.1f}-{imu.t_gps_s[-1]:.1f} s GPST) do not overlap the "
                f"observations ({epochs[0].t_gps_s:.1f}-{epochs[-1].t_gps_s:.1f} s)")
    from .io.reference import load_reference

    ref = load_reference(cfg, t_ref_gps_s=epochs[0].t_gps_s)
    return Campaign(cfg, rover, nav, base, epochs, imu, ref, t, init_future=init_future)


def graph_initialiser(cfg: Config, epochs: list[GnssEpoch]) -> Solution:
    """The factor graph's initial trajectory: DGNSS (``[solver] initializer = "dgnss"`` and a base) or standalone."""
    from .estimators import spp

    sp = spp_params(cfg)
    if cfg.solver.initializer == "dgnss" and any(g.has_base for g in epochs):
        return spp.solve_dgnss(epochs, sp)
    return spp.solve_standalone(epochs, sp)


def _take_initialiser(camp: Campaign, cfg: Config) -> Solution:
    """:func:`graph_initialiser` of the campaign, from the child load_campaign started when there is one."""
    fut = getattr(camp, "init_future", None)
    if fut is not None:
        camp.init_future = None
        if fut.args[0] is cfg and fut.args[1] is camp.epochs:
            init = fut.result()
            camp.load_s["initialiser_child_cpu_s"] = fut.child_cpu_s
            return init
        fut.cancel()
    return graph_initialiser(cfg, camp.epochs)


def solve(camp: Campaign, mode: str, solver: str, on_epoch=None) -> Solution:
    """Run one mode with one solver on a loaded campaign."""
    from .estimators import spp

    cfg = camp.cfg
    sp = spp_params(cfg)
    if mode in MODES_WITH_BASE and not any(g.has_base for g in camp.epochs):
        raise ConfigError(f"mode {mode} needs a base station: no rover epoch could be paired with a base epoch "
                          f"(check [inputs] base_obs and [gnss] max_base_age_s)", cfg.path, "inputs", "base_obs")
    if mode in MODES_WITH_IMU and camp.imu is None:
        raise ConfigError(f"mode {mode} needs an IMU file", cfg.path, "inputs", "imu")
    if mode == "standalone" and (camp.imu is None or solver == "wls"):
        return spp.solve_standalone(camp.epochs, sp)
    if mode == "dgnss" and (camp.imu is None or solver == "wls"):
        return spp.solve_dgnss(camp.epochs, sp)
    if solver == "ekf" and mode in ("fixed-rtk", "fixed-rtk-ins"):
        raise ConfigError(f"ekf: not supported in mode {mode} (integer ambiguity resolution runs in the factor "
                          f"graph: use solver batch, isam2 or fixed-lag)", cfg.path, "solver", "kind")
    if solver == "ekf":
        from .estimators import ekf

        return ekf.solve_campaign(camp, mode, on_epoch=on_epoch)
    init = _take_initialiser(camp, cfg)
    params = solver_graph_params(cfg, solver)
    from .estimators import graph

    source = slip_source(cfg, mode) if mode in ("float-rtk", "float-rtk-ins", "fixed-rtk", "fixed-rtk-ins") else None
    if source is not None:
        from .slip_prefetch import prefetching

        # the detector's navigation-independent half (C/N0 screen, base side, code position) runs ahead in a
        # forked worker on the second core; same decisions bit for bit (fgo_nav/slip_prefetch.py)
        source = prefetching(source, camp.epochs)
    prefetch = getattr(getattr(source, "__self__", None), "prefetch_stats", None)
    recorder = _SlipRecorder(source) if source is not None else None
    hook = None
    if mode in ("fixed-rtk", "fixed-rtk-ins"):
        from .estimators.graph_fixing import GraphFixHook, fixer_params_from_config

        hook = GraphFixHook(fixer_params_from_config(cfg.ambiguity), keep_phase_factors=solver == "batch")
    fwd_ekf = None
    if solver == "batch" and params.batch_forward == "ekf":
        from .estimators.ekf import campaign_ekf_params

        fwd_ekf = campaign_ekf_params(cfg)   # the EKF forward pass is configured as the ekf solver
    def fresh_sources(lo: int):
        # a split batch forward pass (graph.solve_graph, batch_split): its child's own detector (with its own
        # prefetch worker over the child's epochs) and constraint providers, made in the child
        src = slip_source(cfg, mode) if source is not None else None
        if src is not None:
            from .slip_prefetch import prefetching

            src = _SlipRecorder(prefetching(src, camp.epochs[lo:]))
        return src, constraint_providers(cfg, camp, mode, init)

    try:
        sol = graph.solve_graph(camp.epochs, camp.imu, params, mode, solver, init=init, slip_source=recorder,
                                on_epoch=on_epoch, providers=constraint_providers(cfg, camp, mode, init),
                                fix_hook=hook, slip_repair=slip_repair_params(cfg) if recorder is not None else None,
                                forward_ekf_params=fwd_ekf, split_factory=fresh_sources)
    finally:
        if prefetch is not None:
            source.__self__.close()
    if prefetch is not None:
        sol.stats["slip_prefetch"] = prefetch()
    if recorder is not None:
        sol.stats.update(recorder.report(cfg))
        _score_graph_repairs(cfg, recorder, sol)
    if hook is not None:
        sol.stats["ambiguity_fixing"].update(_integer_truth_check(cfg, hook))
    return sol


def _integer_truth_check(cfg: Config, hook) -> dict:
    """Wrong-integer rate of the accepted fixes against the simulator's ambiguities.csv (simulations only)."""
    sim = cfg.simulation if isinstance(getattr(cfg, "simulation", None), dict) else {}
    path = sim.get("ambiguities")
    if not path:
        return {}
    from .estimators.fixing import fix_metrics

    p = Path(path)
    if not p.is_absolute() and cfg.path is not None:
        p = Path(cfg.path).parent / p
    if not p.exists():
        return {}
    fixes = hook.fix_log()
    sol = Solution.empty(0, "", "")
    m = fix_metrics(sol, truth_ambiguities=p, fix_log=fixes)
    return {k: m[k] for k in ("n_integers_checked", "n_wrong_integers", "wrong_integer_rate") if k in m}


class _SlipRecorder:
    """Wraps the slip detector: passes its decisions on and keeps them for metrics.json (``cycle_slips``,
    ``cs_free_rate``; scored against ``events.csv`` when the campaign has one)."""

    def __init__(self, source):
        from .decision_log import DecisionLog

        self.source = source
        # numpy columns, not the decision objects: ~30 B per channel-epoch instead of ~7 KB an epoch
        self.log = DecisionLog()

    @property
    def base_times(self) -> list:
        return self.log.base_times()

    def __call__(self, epoch, prediction=None, *args):
        d = self.source(epoch, prediction, *args)
        self.log.append(epoch.t_gps_s, d, epoch.base_t_gps_s)
        return d

    # a split batch forward pass (fgo_nav.estimators.batch_split): the child's recorder exports what it decided
    # from the junction on, the parent's absorbs it
    def snapshot(self):
        det = getattr(self.source, "__self__", None)
        import copy

        return {"stats": copy.deepcopy(det.stats) if det is not None and hasattr(det, "stats") else None}

    def export(self, snap, t_from: float) -> dict:
        from .estimators.batch_split import slip_delta

        det = getattr(self.source, "__self__", None)
        tb = self.log.base_times()
        entries = [(t, d, tb[j]) for j, (t, d) in enumerate(self.log) if t >= t_from]
        delta = None
        if det is not None and snap.get("stats") is not None:
            delta = slip_delta(det.stats, snap["stats"])
        return {"entries": entries, "stats": delta}

    def absorb(self, payload: dict) -> None:
        from .estimators.batch_split import slip_add

        for t, d, tb in payload["entries"]:
            self.log.append(t, d, tb)
        det = getattr(self.source, "__self__", None)
        if det is not None and payload.get("stats") is not None and hasattr(det, "stats"):
            slip_add(det.stats, payload["stats"])

    def report(self, cfg: Config) -> dict:
        det = getattr(self.source, "__self__", None)
        out: dict = {}
        if det is not None and hasattr(det, "cs_free_rate"):
            out["cs_free_rate"] = {k: round(float(v), 4) for k, v in det.cs_free_rate().items()}
            st = det.stats
            out["cycle_slips"] = {"detected": int(st.get("rover_slips_detected", 0) + st.get("base_slips_detected", 0)),
                                  "epochs_with_slips": int(st.get("epochs_with_slips", 0)),
                                  "repair_attempted": int(st.get("repair_attempted", 0)),
                                  "repair_accepted": int(st.get("repair_accepted", 0))}
        if cfg.inputs.events is not None and self.log:
            from .slip_report import evaluate_against_events, metrics_block

            rep = evaluate_against_events(self.log, cfg.inputs.events, base_times=self.base_times)
            out["cycle_slips"] = {**out.get("cycle_slips", {}), **metrics_block(rep)}
        return out


def slip_repair_params(cfg: Config):
    """Graph-level slip repair (:class:`fgo_nav.estimators.slip_fixing.SlipFixParams`) from ``[cycle_slip]``
    ``graph_repair*`` (None: off; only with the ``csdr`` detector)."""
    cs = cfg.cycle_slip
    if not getattr(cs, "graph_repair", False) or cs.method != "csdr":
        return None
    from .estimators.slip_fixing import SlipFixParams

    return SlipFixParams(delay_s=float(cs.graph_repair_delay_s))


def _score_graph_repairs(cfg: Config, recorder, sol: Solution) -> None:
    """Simulations: the graph-level repairs scored against events.csv, with the detector's own repairs."""
    block = sol.stats.get("graph_slip_repair")
    if block is None or cfg.inputs.events is None or not recorder.log:
        return
    from .slip_report import evaluate_graph_repairs

    rep = evaluate_graph_repairs(recorder.log, block["repairs"], cfg.inputs.events, base_times=recorder.base_times)
    rep.pop("details")
    block["score"] = rep


def graph_params(cfg: Config):
    """The factor graph's parameters from the configuration sections (one place for the mapping)."""
    from factors.gnss import GnssNoise
    from factors.motion import ImuNoise

    from .estimators.graph import GraphParams

    g, im, sv, fde = cfg.gnss, cfg.imu, cfg.solver, cfg.fde
    noise = GnssNoise(code_sigma_m=g.code_sigma_m, phase_sigma_m=g.phase_sigma_m,
                      doppler_sigma_mps=g.doppler_sigma_mps, elev_threshold_deg=g.elevation_weight_threshold_deg,
                      cn0_ref_dbhz=g.cn0_ref_dbhz)
    imu_noise = ImuNoise(accel_n=tuple(im.accel_noise_density), gyro_n=tuple(im.gyro_noise_density),
                         accel_b=tuple(im.accel_bias_instability), gyro_b=tuple(im.gyro_bias_instability),
                         tau_s=im.bias_correlation_time_s)
    ck = cfg.clock
    earth_rot = bool(cfg.simulation.get("earth_rotation", True)) if isinstance(cfg.simulation, dict) else True
    return GraphParams(
        noise=noise, elevation_mask_deg=g.elevation_mask_deg, cn0_mask_dbhz=g.cn0_mask_dbhz,
        phase_cn0_mask_dbhz=getattr(g, "phase_cn0_mask_dbhz", None),
        systems=tuple(g.systems), clock_h=(ck.rover_h0, ck.rover_h_1, ck.rover_h_2),
        base_clock_h=(ck.base_h0, ck.base_h_1, ck.base_h_2), ca_jerk_psd_enu=tuple(cfg.motion.accel_psd_enu),
        amb_prior_sigma_cyc=cfg.ambiguity.initial_sigma_cyc,
        glo_icb_table_m=dict(g.glonass_icb_table or {}) if g.glonass_icb == "table" else {},
        lever_arm_body_m=tuple(im.lever_arm_body_m), imu_noise=imu_noise, imu_earth_rotation=earth_rot,
        imu_interp="linear",   # logged IMU samples are instantaneous values (the EKF's assumption too)
        gyro_bias_prior_radps=im.gyro_turn_on_bias_sigma_radps, accel_bias_prior_mps2=im.accel_turn_on_bias_sigma_mps2,
        lag_s=sv.lag_s, fde=fde.enabled, fde_pfa_global=fde.pfa_global, fde_pfa_local=fde.pfa_local,
        robust=None if fde.robust_kernel == "none" else fde.robust_kernel, robust_k=fde.robust_k,
        fde_max_reject=fde.max_rejections, nlos_code_sigma_factor=g.nlos_code_sigma_factor,
        nlos_code_margin_db=g.nlos_code_margin_db,
        batch_max_iterations=sv.max_iterations, batch_forward=getattr(sv, "batch_forward", "fixed-lag"),
        batch_workers=int(getattr(sv, "batch_workers", 2)))


def solver_graph_params(cfg: Config, solver: str):
    """:func:`graph_params` with the solver's own robust kernel (``[fde] robust_kernel_batch`` for ``batch``)."""
    params = graph_params(cfg)
    k = getattr(cfg.fde, "robust_kernel_batch", "same")
    if solver == "batch" and k != "same":
        params = dataclasses.replace(params, robust=None if k == "none" else k, batch_kernel_all_rows=k != "none")
    return params


def slip_source(cfg: Config, mode: str):
    """The cycle-slip detector the estimators consult (None: the graph's LLI-only default)."""
    try:
        from .cycle_slip import CycleSlipDetector, CycleSlipParams
    except ImportError:
        return None
    cs = cfg.cycle_slip
    if hasattr(cs, "to_params"):
        params = cs.to_params(cfg.path)
    else:
        params = CycleSlipParams(method=cs.method, pfa_step1=cs.pfa_step1, margin_cycles=cs.margin_cycles,
                                 pfa_step2=cs.pfa_step2, min_s_size=cs.min_s_size,
                                 tight_sigma2_cyc2=cs.tight_sigma2_cyc2, float_sigma2_cyc2=cs.float_sigma2_cyc2,
                                 inertial_aiding=cs.inertial_aiding, integer_repair=cs.integer_repair)
    det = CycleSlipDetector(params)
    return det.process


def vehicle_constraint_params(cfg: Config):
    """(:class:`factors.vehicle.VehicleConstraintParams`, :class:`fgo_nav.immobility.ImmobilityParams`) from
    ``[constraints]`` and the ``[imu]`` mounting (shared by the graph's provider and the EKF)."""
    from factors.vehicle import VehicleConstraintParams

    from .frames import ENU_R_NED, rpy_to_nav_R_body
    from .immobility import ImmobilityParams

    c = cfg.constraints
    # [imu] body_to_vehicle_rpy_deg: roll/pitch/yaw of the vehicle frame w.r.t. the IMU body (both FRD), i.e.
    # the rotation body_R_vehicle; the NHC holds in the vehicle frame
    r, p_, y = np.radians(cfg.imu.body_to_vehicle_rpy_deg)
    vehicle_R_body = (ENU_R_NED.T @ rpy_to_nav_R_body(r, p_, y)).T
    rate = float(getattr(c, "nhc_rate_hz", 10.0))
    vp = VehicleConstraintParams(nhc_speed_factors=tuple(c.nhc_sigma_factor),
                                 nhc_floor_mps=(c.nhc_sigma_floor_mps, c.nhc_sigma_floor_mps),
                                 zupt_sigma_mps=c.zupt_sigma_mps, zaru_sigma_radps=tuple(c.zaru_sigma_radps),
                                 vehicle_R_body=vehicle_R_body, nhc_rate_hz=rate if rate > 0 else None)
    imm = ImmobilityParams(window_s=c.immobility_window_s, speed_threshold_mps=c.immobility_speed_mps,
                           acc_std_factor=c.immobility_acc_std_factor,
                           sigma_acc0_mps2=getattr(c, "sigma_acc0_mps2", None),
                           use_doppler=bool(getattr(c, "immobility_doppler", False)),
                           doppler_speed_threshold_mps=float(getattr(c, "immobility_doppler_speed_mps", 0.2)))
    return vp, imm


def doppler_speeds(init: Solution | None, epoch_times_s) -> np.ndarray:
    """Speed [m/s] of the initialiser's Doppler velocity at each epoch time (NaN where it has none)."""
    t = np.asarray(epoch_times_s, float)
    out = np.full(t.shape, np.nan)
    if init is None or not len(init.t_gps_s):
        return out
    ti = np.asarray(init.t_gps_s, float)
    sp = np.linalg.norm(np.asarray(init.vel_enu_mps, float), axis=1)
    j = np.clip(np.searchsorted(ti, t), 0, len(ti) - 1)
    for jj in (j, np.clip(j - 1, 0, len(ti) - 1)):
        hit = np.abs(ti[jj] - t) < 0.05
        out[hit] = sp[jj][hit]
    return out


def constraint_providers(cfg: Config, camp: Campaign, mode: str, init: Solution | None = None):
    """Vehicle-constraint factor providers for the graph (ZUPT/ZARU/NHC), when the mode has an IMU.

    ``init``: the initialiser's solution, whose Doppler velocities confirm the stops when
    ``[constraints] immobility_doppler`` is on.
    """
    c = cfg.constraints
    if camp.imu is None or not (c.zupt or c.zaru or c.nhc):
        return None
    from factors.vehicle import VehicleConstraintProvider

    vp, imm = vehicle_constraint_params(cfg)
    doppler = None
    epochs = getattr(camp, "epochs", None)
    if imm.use_doppler and init is not None and epochs:
        te = np.array([e.t_gps_s for e in epochs], float)
        sp = doppler_speeds(init, te)
        lookup = dict(zip(te.tolist(), sp.tolist()))
        doppler = lambda t: lookup.get(float(t), np.nan)  # noqa: E731
    stop_states = getattr(c, "stop_states", "per-epoch")
    provider = VehicleConstraintProvider(vp, imm, nhc=c.nhc, zupt=c.zupt, zaru=c.zaru,
                                         gyro_noise_density=float(np.mean(cfg.imu.gyro_noise_density)),
                                         doppler_speed_mps=doppler, stop_tie=stop_states == "tied",
                                         share_stop_states=stop_states == "shared")
    if getattr(camp, "epochs", None):
        provider.epoch_times_s = np.array([e.t_gps_s for e in camp.epochs], float)
    return [provider]


def available_modes() -> dict[str, bool]:
    """Which estimators are installed in this build (the factor graph and EKF land in stages)."""
    import importlib.util

    have_graph = importlib.util.find_spec("fgo_nav.estimators.graph") is not None
    have_ekf = importlib.util.find_spec("fgo_nav.estimators.ekf") is not None
    return {"graph": have_graph, "ekf": have_ekf}


@dataclass
class RunResult:
    solution: Solution
    metrics: dict | None
    out_dir: Path
    files: list[Path]


def write_results(camp: Campaign, sol: Solution, out_dir: Path, plots: bool | None = None) -> RunResult:
    """solution.pos, solution.csv, metrics.json (with a reference) and plots."""
    from . import evaluate, output

    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    cfg = camp.cfg
    if cfg.output.write_pos:
        output.write_pos(out_dir / "solution.pos", sol)
        files.append(out_dir / "solution.pos")
    if cfg.output.write_csv:
        output.write_csv(out_dir / "solution.csv", sol)
        files.append(out_dir / "solution.csv")
    if cfg.output.kml:
        from . import export

        export.write_kml(out_dir / "solution.kml", sol, name=f"{sol.mode}:{sol.solver}")
        export.write_geojson(out_dir / "solution.geojson", sol)
        files += [out_dir / "solution.kml", out_dir / "solution.geojson"]
    metrics = None
    if camp.reference is not None:
        off = cfg.reference_format.offset_enu_m
        metrics = evaluate.evaluate(sol, camp.reference, max_dt_s=cfg.evaluation.max_dt_s,
                                    offset_enu_m=None if off is None else np.asarray(off, float))
        evaluate.write_metrics(out_dir / "metrics.json", metrics)
        files.append(out_dir / "metrics.json")
    if plots if plots is not None else cfg.output.plots:
        from . import plots as plotting

        files += [Path(p) for p in plotting.plot_solution(out_dir, sol, camp.reference, label=f"{sol.mode}:{sol.solver}") or []]
    return RunResult(sol, metrics, out_dir, files)


ONLINE_SOLVERS = ("isam2", "fixed-lag", "ekf")
_MODE_QUALITY = {"float-rtk": 2, "float-rtk-ins": 2, "gnss-ins": 4, "dgnss": 4, "standalone": 5}


def run(cfg: Config, out_dir: Path, mode: str | None = None, solver: str | None = None) -> RunResult:
    """Load, solve, write. Online solvers write solution.pos/solution.csv row by row (flushed), so an interrupted
    or failing run leaves valid partial files and a :class:`RunFailed` saying at which epoch and why it stopped.

    Batch writes the forward pass's filtered rows the same way while that pass runs (the ``.pos`` header says
    so); a successful run then overwrites them with the smoothed solution. A batch run that fails or is
    interrupted, in the forward pass or in Levenberg-Marquardt, keeps those filtered rows and adds
    ``partial.json`` (``status``, ``stage``, ``stopped_at_epoch``, ``n_epochs``, ``reason``, ``rows``)."""
    from .output import SolutionWriter

    mode = mode or cfg.solver.mode
    solver = solver or cfg.solver.kind
    camp = load_campaign(cfg, need_base=mode in MODES_WITH_BASE or cfg.inputs.base_obs is not None,
                         need_imu=mode in MODES_WITH_IMU or mode in ("standalone", "dgnss"),
                         prefetch_init=solver in ("batch", "isam2", "fixed-lag") and mode not in ("standalone", "dgnss"))
    out = Path(out_dir)
    writer = None
    on_epoch = None
    batch = solver == "batch"
    if (solver in ONLINE_SOLVERS or batch) and (cfg.output.write_pos or cfg.output.write_csv):
        label = f"{solver}, forward pass: filtered rows, not smoothed" if batch else solver
        writer = SolutionWriter(out, cfg.output.write_pos, cfg.output.write_csv, mode, label)
        quality = _MODE_QUALITY.get(mode, 2)

        def _write_row(i, row):
            writer.write_epoch(row["t_gps_s"], row["pos_ecef_m"], row.get("vel_enu_mps"), row.get("rpy_rad"),
                               row.get("clock_m", float("nan")), row.get("std_enu_m"), int(row.get("n_sats", 0)),
                               int(row.get("quality", quality)))

        on_epoch = _write_row
    try:
        sol = solve(camp, mode, solver, on_epoch=on_epoch)
    except (KeyboardInterrupt, Exception) as err:
        if writer is None or isinstance(err, FgoNavError):
            raise
        done = writer.n_written
        writer.close()
        n = len(camp.epochs)
        what = "epochs of the forward pass (filtered, not smoothed)" if batch else "epochs solved before"
        where = (f"the {done} {what} are in {out / 'solution.pos'} and {out / 'solution.csv'}"
                 if done else "nothing was solved")
        # every epoch went through the forward pass: the batch stopped in the smoothing (Levenberg-Marquardt)
        stage = ("Levenberg-Marquardt" if done >= n else "forward pass") if batch else None
        at = f"in {stage} after the forward pass of all {n} epochs" if stage == "Levenberg-Marquardt" else (
            f"at epoch {done} of {n}" + (" (forward pass)" if batch else ""))
        interrupted = isinstance(err, KeyboardInterrupt)
        reason = "interrupted (Ctrl-C)" if interrupted else f"{type(err).__name__}: {err}"
        if batch:
            (out / "partial.json").write_text(json_dump({
                "status": "interrupted" if interrupted else "failed", "mode": mode, "solver": solver,
                "stage": stage, "stopped_at_epoch": done, "n_epochs": n, "reason": reason,
                "rows": "forward pass (filtered, not smoothed)"}) + "\n")
        if interrupted:
            raise RunFailed(f"{mode}:{solver} interrupted {at}; {where}", done, interrupted=True) from None
        log.debug("estimator failure", exc_info=True)
        raise RunFailed(f"{mode}:{solver} stopped {at} ({reason}); {where}", done) from err
    if writer is not None:
        writer.close()
    (out / "partial.json").unlink(missing_ok=True)   # left by an earlier failed run into the same folder
    return write_results(camp, sol, out)


def json_dump(obj) -> str:
    return json.dumps(obj, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
