"""Synthetic campaigns: a rover (vehicle with GNSS antenna and IMU) and a base station, with exact truth.

``simulate_campaign`` writes, in ``out_dir``: ``rover.obs``, ``base.obs`` (RINEX 3.04), ``nav.rnx`` (the
bundled broadcast navigation file), ``imu.csv``, ``truth.csv``, ``truth_gnss.csv``, ``ambiguities.csv``,
``events.csv`` and ``config.toml`` (ready for ``fgo-nav run``). Same seed and parameters give byte-identical
files.

Measurement model (all terms in metres unless stated; ``rho`` is the geometric range with light time and
Earth rotation, from satellite states evaluated at the transmit time and rotated into the ECEF frame of the
true reception time ``t_tag - dt_r``, the receiver at its true position at that instant)::

    code    = rho + c (dt_r - dt_s) + I + T + icb_code + mp_code + nlos + e_code
    phase   = (rho + c (dt_r - dt_s) - I + T + icb_phase + mp_phase + nlos + e_phase) / lambda + N   [cycles]
    doppler = -(rho_dot + c (ddt_r - ddt_s) + dT/dt - dI/dt) / lambda + e_doppler                [Hz]

* ``dt_s`` = broadcast clock incl. relativity minus ``gamma * TGD`` (``gamma = (f_L1/f)^2`` for GPS/QZSS, 1
  otherwise), exactly the satellite clock :mod:`fgo_nav.gnss.pairing` applies.
* ``I``: Klobuchar (header coefficients) at each receiver scaled by ``(f_L1/f)^2``; ``T``: Saastamoinen at
  each receiver; the rover also gets a residual (unmodelled) part growing with the baseline
  (``iono_residual_mm_per_km`` times a mapping function times a slow random factor, same for tropo) that is
  absent with ``zero_noise``.
* GLONASS (rover only, a rover-base single-difference bias): code ICB per frequency number (a slope plus a
  random part, peak-to-peak at most ``glonass_code_icb_max_p2p_m``) and a phase ICB linear in the frequency
  number. Off with ``zero_noise`` unless ``glonass_icb=True``.
* ``N``: random integer per arc (new after each loss of lock), changed by cycle slips (also with
  ``zero_noise`` unless ``slips=False``: the truth ambiguities in ambiguities.csv include them).
* Ephemeris selection: the record :func:`fgo_nav.gnss.ephemeris.select_ephemeris` picks at the epoch time
  tag (what the estimators use). Beyond a record's validity window (e.g. campaigns longer than the bundled
  file covers) the simulator relaxes it and keeps the nearest record for that satellite (an estimator with
  the standard window then rejects those satellites; it never sees different orbits).
* The receiver clocks: bias and drift by the two-state model with Table 2's h-parameters (TCXO rover, OCXO
  base) and a large initial bias (rover 50-100 us, base 10-30 us). Because the clock bias is not steered,
  the epoch tags are receiver time: the true reception time is ``t_tag - dt_r``; truth.csv is in true GPS
  time, so an estimator solving for the position "at the tag" is off by ``v dt_r`` (|dt_r| stays below
  about 3e-4 s in an hour, i.e. below 5 mm at 15 m/s).

Files (all times ``t_gps_s``; one row per line, comma separated, a header line):

* ``truth.csv`` (IMU rate): ``t_gps_s, gps_week, tow_s, x/y/z_ecef_m`` (ANTENNA), ``lat_deg, lon_deg,
  height_m`` (antenna), ``vel_e/n/u_mps`` (antenna velocity, ENU), ``roll/pitch/yaw_deg`` (body FRD w.r.t.
  NED, aviation), ``imu_x/y/z_ecef_m`` and ``imu_vel_e/n/u_mps`` (the IMU point).
* ``truth_gnss.csv`` (GNSS epochs): receiver clock bias [m] and drift [m/s] of rover and base, the GLONASS
  code ICB per frequency number and the phase ICB slope (rover minus base), satellites visible (above the
  5 deg simulation mask, healthy), tracked and usable (el > 10 deg, C/N0 >= 35 dB-Hz, not in an outage) at
  the rover, tracked at the base, and the stationary flag.
* ``ambiguities.csv``: ``sat, receiver, band, arc_start_gps_s, arc_end_gps_s, N_cycles``: one row per interval
  of constant true ambiguity (a new row after each re-acquisition and each cycle slip).
* ``events.csv``: ``type, t_start_gps_s, t_end_gps_s, sat, receiver, band, size_cycles, lli_flagged`` with
  types ``slip`` (at one epoch, size in cycles), ``loss_of_lock`` (from the first epoch without the signal to
  its re-acquisition epoch, where the LLI is set; size = new minus old ambiguity), ``outage`` (a tunnel: no
  satellite at all; these epochs are absent from rover.obs) and ``nlos`` (a run of reflected-only reception).
* ``faults.csv`` (only with ``faults=``): the fault switches applied (:mod:`fgo_nav.sim.faults`: receiver clock
  jumps, epoch flags, duplicated/out-of-order epochs, gaps, broken ephemerides, base dropouts, degenerate
  geometry), with their parameters as resolved.
* ``config.toml``: every section in full (``config_to_toml``), inputs relative to the folder, the simulated
  IMU noise, lever arm, gravity and clock h-parameters, ``[simulation]`` with the scenario, seed, the
  nav-frame origin, ``earth_rotation`` and the realised turn-on biases.

Default time and place: 2024-06-24 08:10 GPST (within the bundled navigation file, see
fgo_nav/data/brdc/PROVENANCE.md), in Nagoya (35.17 N, 136.90 E).
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import logging
import shutil
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..gnss import constants as K
from ..gnss import ephemeris
from ..gnss.atmosphere import klobuchar_l1_m, saastamoinen_m
from ..gnss.geodesy import (
    ecef_to_enu_rotation,
    ecef_to_geodetic,
    geodetic_to_ecef,
    sagnac_rotate,
)
from ..gnss.timesys import datetime_to_gps_s
from ..records import ObsData, ObsEpoch, ObsHeader, Trajectory
from . import environment as env
from .imu_model import corrupt_imu, get_grade, write_imu_csv
from .receiver import clock_process, cn0_scale, make_arcs
from .trajectory import TrajectoryParams, VehicleTrajectory, generate_trajectory

log = logging.getLogger(__name__)

BUNDLED_NAV = Path(__file__).resolve().parents[1] / "data" / "brdc" / "nagoya_20240624.nav.gz"
DEFAULT_START_GPS_S = datetime_to_gps_s(2024, 6, 24, 8, 10, 0.0)
DEFAULT_ORIGIN_LLH = (35.17, 136.90, 50.0)  # deg, deg, m (ellipsoidal)

# Observation codes written per system and band (RINEX 3.03+ naming: BeiDou B1I is "2I").
SIM_SIGNALS = {
    "G": {"L1": "1C", "L2": "2W", "L5": "5Q"},
    "R": {"L1": "1C", "L2": "2C"},
    "E": {"L1": "1C", "L2": "7Q", "L5": "5Q"},
    "C": {"L1": "2I", "L2": "7I", "L5": "6I"},
    "J": {"L1": "1C", "L2": "2L", "L5": "5Q"},
}


@dataclass(frozen=True)
class ScenarioParams:
    """Everything a campaign depends on besides the seed (override any field by keyword).

    Attributes (units in the names; probabilities per epoch unless stated):
        name: scenario name.
        start_gps_s: first epoch [s GPST].
        origin_llh: route start (latitude [deg], longitude [deg], ellipsoidal height [m]).
        baseline_m: horizontal distance base - route start [m]; base_height_offset_m: base above the start.
        epoch_interval_s: GNSS epoch interval [s]; imu_rate_hz: IMU rate [Hz].
        systems, frequencies: constellations and bands simulated.
        elevation_mask_deg: signals below are not tracked.
        grade: IMU grade; imu_bias_model: "gauss-markov" or "flicker" (see imu_model). Default
            "gauss-markov" (the estimator's model), except in the ``static`` scenario, which is meant for
            Allan-variance analysis and uses "flicker" so that the Allan deviation shows the flat floor
            0.664 B that Table 1 was read from.
        lever_arm_body_m: IMU -> antenna, body FRD [m]; earth_rotation: Earth rate/Coriolis in the IMU.
        trajectory: driving parameters.
        buildings: building rows on (True) or open sky; building_height_m, building_setback_m,
            building_block_m: (min, max) ranges; building_gap_prob: share of gaps.
        p_nlos: probability that a masked satellite is received by reflection.
        outages_per_10min, outage_s: tunnels (count rate, (min, max) duration).
        slip_rate: rover slip probability per tracked epoch (scaled up at low C/N0, low elevation, NLOS).
        base_slip_rate: the same for the base station.
        p_slip_lli: share of slips flagged by the LLI.
        cn0_min_dbhz, cn0_max_dbhz: C/N0 at horizon and zenith; track_cn0_dbhz: tracking threshold.
        reacquisition_s: a lost signal must be receivable this long before it is tracked again.
        rover_code_sigma_m, rover_phase_sigma_m, rover_doppler_sigma_mps: white noise at 45 dB-Hz (rover).
        base_*: same for the base (a geodetic receiver).
        multipath_code_m, multipath_phase_m: multipath level at 45 dB-Hz (rover; base a quarter of it).
        multipath_tau_s: correlation time of the multipath.
        iono_residual_mm_per_km, tropo_residual_mm_per_km: unmodelled differential atmosphere.
        glonass_code_icb_max_p2p_m, glonass_phase_icb_slope_m: GLONASS inter-channel biases (rover).
        rover_h, base_h: clock (h0, h_-1, h_-2).
        glonass_icb, slips: force on/off (None: on unless zero_noise / always on).
    """

    name: str = "urban-canyon"
    start_gps_s: float = DEFAULT_START_GPS_S
    origin_llh: tuple[float, float, float] = DEFAULT_ORIGIN_LLH
    baseline_m: float = 3000.0
    base_height_offset_m: float = 25.0
    epoch_interval_s: float = 1.0
    imu_rate_hz: float = 100.0
    systems: tuple[str, ...] = ("G", "R", "E", "C", "J")
    frequencies: tuple[str, ...] = ("L1",)
    elevation_mask_deg: float = 5.0
    grade: str = "mti"
    imu_bias_model: str = "gauss-markov"
    lever_arm_body_m: tuple[float, float, float] = (0.5, 0.0, -1.2)
    earth_rotation: bool = True
    trajectory: TrajectoryParams = field(default_factory=TrajectoryParams)
    buildings: bool = True
    building_height_m: tuple[float, float] = (20.0, 80.0)
    building_setback_m: tuple[float, float] = (5.0, 10.0)
    building_block_m: tuple[float, float] = (30.0, 150.0)
    building_gap_prob: float = 0.05
    p_nlos: float = 0.3
    outages_per_10min: float = 2.0
    outage_s: tuple[float, float] = (5.0, 30.0)
    slip_rate: float = 0.0025
    base_slip_rate: float = 5e-5
    p_slip_lli: float = 0.6
    cn0_min_dbhz: float = 30.0
    cn0_max_dbhz: float = 50.0
    track_cn0_dbhz: float = 25.0
    reacquisition_s: float = 2.0
    rover_code_sigma_m: float = 0.3
    rover_phase_sigma_m: float = 0.002
    rover_doppler_sigma_mps: float = 0.03
    base_code_sigma_m: float = 0.15
    base_phase_sigma_m: float = 0.001
    base_doppler_sigma_mps: float = 0.01
    multipath_code_m: float = 0.8
    multipath_phase_m: float = 0.003
    multipath_tau_s: float = 5.0
    iono_residual_mm_per_km: float = 1.0
    tropo_residual_mm_per_km: float = 0.5
    glonass_code_icb_max_p2p_m: float = 9.0
    glonass_phase_icb_slope_m: float = 0.005
    rover_h: tuple[float, float, float] = (2e-19, 7e-21, 2e-20)
    base_h: tuple[float, float, float] = (2e-25, 7e-25, 6e-25)
    glonass_icb: bool | None = None
    slips: bool | None = None


def _scenario(name: str) -> ScenarioParams:
    base = ScenarioParams()
    if name == "urban-canyon":
        return base
    if name == "suburban":
        return dataclasses.replace(
            base, name=name, trajectory=TrajectoryParams(max_speed_mps=25.0, turn_speed_mps=(6.0, 10.0),
                                                         p_stop=0.15, max_radius_m=3000.0),
            building_height_m=(4.0, 14.0), building_setback_m=(10.0, 25.0), building_block_m=(15.0, 60.0),
            building_gap_prob=0.4, p_nlos=0.2, outages_per_10min=0.5, slip_rate=0.001, multipath_code_m=0.4,
            multipath_phase_m=0.002)
    if name == "open-sky":
        return dataclasses.replace(
            base, name=name, trajectory=TrajectoryParams(max_speed_mps=25.0, turn_speed_mps=(6.0, 10.0),
                                                         p_stop=0.1, max_radius_m=3000.0),
            buildings=False, p_nlos=0.0, outages_per_10min=0.0, slip_rate=2e-4, multipath_code_m=0.15,
            multipath_phase_m=0.001)
    if name == "static":
        return dataclasses.replace(
            base, name=name, trajectory=TrajectoryParams(static=True), buildings=False, p_nlos=0.0,
            outages_per_10min=0.0, slip_rate=0.0, multipath_code_m=0.1, multipath_phase_m=0.001,
            imu_bias_model="flicker")
    raise ConfigError(f"unknown scenario {name!r}; expected one of {', '.join(SCENARIO_NAMES)}", key="scenario")


SCENARIO_NAMES = ("open-sky", "suburban", "urban-canyon", "static")


def scenario_params(scenario: str = "urban-canyon", **overrides) -> ScenarioParams:
    """The parameters of a scenario with keyword overrides (ScenarioParams or TrajectoryParams fields)."""
    p = _scenario(scenario)
    traj_fields = {f.name for f in dataclasses.fields(TrajectoryParams)}
    scen_fields = {f.name for f in dataclasses.fields(ScenarioParams)}
    traj_over = {k: v for k, v in overrides.items() if k in traj_fields and k not in scen_fields}
    bad = [k for k in overrides if k not in traj_fields and k not in scen_fields]
    if bad:
        raise ConfigError(f"unknown simulation parameter(s) {', '.join(bad)}; expected fields of "
                          f"fgo_nav.sim.campaign.ScenarioParams or fgo_nav.sim.trajectory.TrajectoryParams",
                          section="simulation")
    scen_over = {k: (tuple(v) if isinstance(v, list) else v) for k, v in overrides.items() if k in scen_fields}
    p = dataclasses.replace(p, **scen_over)
    if traj_over:
        p = dataclasses.replace(p, trajectory=dataclasses.replace(p.trajectory, **traj_over))
    return p


@dataclass
class CampaignFiles:
    """Paths written by :func:`simulate_campaign`."""

    out_dir: Path
    rover_obs: Path
    base_obs: Path
    nav: Path
    imu: Path
    truth: Path
    truth_gnss: Path
    ambiguities: Path
    events: Path
    config: Path


@dataclass
class ReceiverSim:
    """Everything simulated for one receiver (arrays (n_ep, n_sat, n_band) unless stated)."""

    name: str
    t_tag_gps_s: np.ndarray
    clock_s: np.ndarray
    clock_drift_sps: np.ndarray
    pos_ecef_m: np.ndarray          # (n_ep, 3) at the true reception time
    sats: list
    el_rad: np.ndarray               # (n_ep, n_sat)
    az_rad: np.ndarray
    range_m: np.ndarray              # (n_ep, n_sat)
    sat_clk_band_s: np.ndarray
    iono_m: np.ndarray
    tropo_m: np.ndarray
    wavelength_m: np.ndarray         # (n_sat, n_band)
    code_model_m: np.ndarray         # noise-free model (incl. ICB, without residual atmosphere)
    phase_model_cyc: np.ndarray      # incl. the true ambiguity
    code_m: np.ndarray
    phase_cyc: np.ndarray
    doppler_hz: np.ndarray
    cn0_dbhz: np.ndarray
    lli: np.ndarray
    tracked: np.ndarray              # (n_ep, n_sat)
    usable: np.ndarray
    visible: np.ndarray
    nlos: np.ndarray
    code_sigma_m: np.ndarray
    amb_cyc: np.ndarray
    arcs: list                       # per band ArcTruth
    outages: list


@dataclass
class CampaignResult:
    """In-memory result of :func:`run_campaign` (what the files are written from)."""

    params: ScenarioParams
    seed: int
    zero_noise: bool
    traj: VehicleTrajectory
    imu_accel_mps2: np.ndarray
    imu_gyro_radps: np.ndarray
    imu_errors: object
    rover: ReceiverSim
    base: ReceiverSim
    base_pos_ecef_m: np.ndarray
    glonass_code_icb_m: dict
    glonass_phase_icb_slope_m: float
    nav: object


def _rng(seed: int, stream: str) -> np.random.Generator:
    """Independent generator per purpose: switching one effect off never changes the others."""
    return np.random.default_rng([int(seed), zlib.crc32(stream.encode())])


def load_bundled_nav():
    from ..io.rinex_nav import read_rinex_nav

    return read_rinex_nav(BUNDLED_NAV)


def _selection_times(nav, sats: list, t_tag: np.ndarray) -> np.ndarray:
    """Per (epoch, sat) ephemeris-selection time: the tag where a record is valid (what an estimator
    selects), else a time inside the validity window of the nearest record (relaxed validity)."""
    out = np.empty((len(t_tag), len(sats)))
    for j, sat in enumerate(sats):
        recs = nav.glonass.get(sat) if sat[0] == "R" else nav.kepler.get(sat)
        tmax = ephemeris.MAX_DTOE_S.get(sat[0])
        if not recs or tmax is None:
            out[:, j] = t_tag
            continue
        toes = np.array([r.toe_gps_s for r in recs])
        dt = t_tag[:, None] - toes[None, :]
        if sat[0] == "E":  # select_ephemeris: Galileo records with toe before t only
            valid = np.any((dt > 0) & (dt <= tmax), axis=1)
        else:
            valid = np.any(np.abs(dt) <= tmax, axis=1)
        nearest = toes[np.argmin(np.abs(dt), axis=1)] + (1.0 if sat[0] == "E" else 0.0)
        out[:, j] = np.where(valid, t_tag, nearest)
    return out


def _sat_states_light_time(nav, sats: list, t_true: np.ndarray, t_sel: np.ndarray, rx_ecef: np.ndarray):
    """Transmit-time satellite states for all (epoch, sat), rotated to the reception frame (vectorised).

    The light-time iteration of :func:`fgo_nav.gnss.ephemeris.transmit_states` with the selection time given:
    from tau = 75 ms each step shrinks the error by about |range rate| / c (3e-6), so two steps reach 1e-13 s.
    Satellites more than 5 deg below the horizon after the first step are not iterated further.
    """
    n_ep, n_sat = t_sel.shape
    n = n_ep * n_sat
    flat_sats = np.array(sats * n_ep, dtype=object)
    tt = np.repeat(t_true, n_sat)
    ts = t_sel.reshape(-1)
    rx = np.repeat(rx_ecef, n_sat, axis=0)
    tau = np.full(n, 0.075)
    st = ephemeris.satellite_states(nav, list(flat_sats), tt - tau, t_eph_gps_s=ts)
    rot = sagnac_rotate(st.pos_ecef_m, tau)
    los = rot - rx
    dist = np.linalg.norm(los, axis=1)
    up = rx / np.linalg.norm(rx, axis=1)[:, None]
    sin_el = np.sum(los * up, axis=1) / dist
    keep = np.nonzero(np.isfinite(dist) & (sin_el > np.sin(np.radians(-5.0))))[0]
    tau_k = dist[keep] / K.C_MPS
    sats_k = list(flat_sats[keep])
    for _ in range(2):
        st_k = ephemeris.satellite_states(nav, sats_k, tt[keep] - tau_k, t_eph_gps_s=ts[keep])
        new_tau = np.linalg.norm(sagnac_rotate(st_k.pos_ecef_m, tau_k) - rx[keep], axis=1) / K.C_MPS
        tau_k = np.where(np.isfinite(new_tau), new_tau, tau_k)
    st_k = ephemeris.satellite_states(nav, sats_k, tt[keep] - tau_k, t_eph_gps_s=ts[keep])
    pos = np.full((n, 3), np.nan)
    vel = np.full((n, 3), np.nan)
    clk = np.full(n, np.nan)
    drift = np.full(n, np.nan)
    tgd = np.zeros(n)
    ok = np.zeros(n, bool)
    pos[keep] = sagnac_rotate(st_k.pos_ecef_m, tau_k)
    vel[keep] = sagnac_rotate(st_k.vel_ecef_mps, tau_k)
    clk[keep], drift[keep], tgd[keep], ok[keep] = st_k.clk_s, st_k.clk_drift_sps, st_k.tgd_s, st_k.ok
    pos = pos.reshape(n_ep, n_sat, 3)
    return (pos, vel.reshape(n_ep, n_sat, 3), clk.reshape(n_ep, n_sat), drift.reshape(n_ep, n_sat),
            tgd.reshape(n_ep, n_sat), ok.reshape(n_ep, n_sat) & np.isfinite(pos[..., 0]))


def _simulate_receiver(name: str, p: ScenarioParams, nav, sats: list, glo_k: dict, t_tag: np.ndarray,
                       clock: tuple, pos_fn, heading: np.ndarray | None, s_route: np.ndarray | None,
                       buildings, outages: list, seed: int, zero_noise: bool, baseline_km: float,
                       icb_code: dict, icb_phase_slope: float) -> ReceiverSim:
    n_ep, n_sat = len(t_tag), len(sats)
    bands = p.frequencies
    n_b = len(bands)
    dt_r, ddt_r = clock
    t_true = t_tag - dt_r
    rx_pos, rx_vel = pos_fn(t_true)
    t_sel = _selection_times(nav, sats, t_tag)
    spos, svel, sclk, sdrift, stgd, sok = _sat_states_light_time(nav, sats, t_true, t_sel, rx_pos)
    los_vec = spos - rx_pos[:, None, :]
    rng_m = np.linalg.norm(los_vec, axis=2)
    e = los_vec / rng_m[..., None]
    rate = np.einsum("esk,esk->es", e, svel - rx_vel[:, None, :])
    llh = ecef_to_geodetic(rx_pos)
    el = np.empty((n_ep, n_sat))
    az = np.empty((n_ep, n_sat))
    iono_l1 = np.empty((n_ep, n_sat))
    for i in range(n_ep):
        r = ecef_to_enu_rotation(llh[i, 0], llh[i, 1])
        enu = e[i] @ r.T
        el[i] = np.arcsin(np.clip(enu[:, 2], -1, 1))
        az[i] = np.mod(np.arctan2(enu[:, 0], enu[:, 1]), 2 * np.pi)
        iono_l1[i] = klobuchar_l1_m(t_true[i], llh[i, 0], llh[i, 1], az[i], el[i], nav.ion_alpha, nav.ion_beta)
    tropo = saastamoinen_m(llh[:, 0:1], llh[:, 2:3], el)
    sok = sok & np.isfinite(rng_m)
    el = np.where(sok, el, -np.pi / 2)
    # wavelengths and band clocks
    lam = np.full((n_sat, n_b), np.nan)
    for j, sat in enumerate(sats):
        for b, band in enumerate(bands):
            code = SIM_SIGNALS.get(sat[0], {}).get(band)
            if code is None:
                continue
            lam[j, b] = K.wavelength_m(sat[0], band, glo_k.get(sat), code)
    f = K.C_MPS / lam
    is_gj = np.array([s[0] in ("G", "J") for s in sats])
    gamma = np.where(is_gj[:, None], (K.FREQ_L1 / f) ** 2, 1.0)           # (n_sat, n_b)
    sat_clk_band = sclk[..., None] - gamma[None] * stgd[..., None]        # (n_ep, n_sat, n_b)
    iono = iono_l1[..., None] * (K.FREQ_L1 / f)[None] ** 2
    # environment
    vis_rng = _rng(seed, f"{name}-visibility")
    if buildings is not None:
        vis = env.evaluate_visibility(el, az, heading, s_route, buildings, 1.7, p.p_nlos, p.cn0_min_dbhz,
                                      p.cn0_max_dbhz, p.epoch_interval_s, vis_rng, zero_noise)
    else:
        vis = env.evaluate_visibility(el, az, np.zeros(n_ep), np.zeros(n_ep), None, 0.0, 0.0, p.cn0_min_dbhz,
                                      p.cn0_max_dbhz, p.epoch_interval_s, vis_rng, zero_noise)
    in_outage = np.zeros(n_ep, bool)
    for a, b in outages:
        in_outage |= (t_tag >= a) & (t_tag <= b)
    mask = np.radians(p.elevation_mask_deg)
    visible = sok & (el > mask)
    cn0_sat = vis.cn0_dbhz
    strong = np.nan_to_num(cn0_sat, nan=0.0) >= p.track_cn0_dbhz
    receivable = visible & vis.received & strong & ~in_outage[:, None]
    tracked = _reacquisition(receivable, round(p.reacquisition_s / p.epoch_interval_s))
    usable = tracked & (el > np.radians(10.0)) & (np.nan_to_num(cn0_sat, nan=0.0) >= 35.0)
    # band C/N0: L2/L5 a little weaker
    band_loss = np.array([{"L1": 0.0, "L2": 3.0, "L5": 1.0}[b] for b in bands])
    cn0 = cn0_sat[..., None] - band_loss
    ch_ok = tracked[..., None] & np.isfinite(lam)[None]
    # slips and arcs (per band channel)
    slips_on = p.slips if p.slips is not None else True
    low_cn0 = np.clip((40.0 - np.nan_to_num(cn0_sat, nan=40.0)) / 10.0, 0.0, 2.0)
    rate0 = p.slip_rate if name == "rover" else p.base_slip_rate
    slip_prob = (rate0 * p.epoch_interval_s * (1.0 + 3.0 * low_cn0) * (1.0 + 2.0 * (el < np.radians(15.0)))
                 * np.where(vis.nlos, 3.0, 1.0))
    arc_rng = _rng(seed, f"{name}-arcs")
    arcs = [make_arcs(ch_ok[..., b], slip_prob, p.p_slip_lli, arc_rng, enable_slips=slips_on) for b in range(n_b)]
    amb = np.stack([a.amb_cyc for a in arcs], axis=-1).astype(float)
    lli = np.stack([a.lli for a in arcs], axis=-1)
    # GLONASS ICBs (rover only)
    icb_c = np.zeros((n_sat, n_b))
    icb_p = np.zeros((n_sat, n_b))
    for j, sat in enumerate(sats):
        if sat[0] == "R" and sat in glo_k:
            icb_c[j, :] = icb_code.get(glo_k[sat], 0.0)
            icb_p[j, :] = icb_phase_slope * glo_k[sat]
    clk_term = K.C_MPS * (dt_r[:, None, None] - sat_clk_band)
    geo = rng_m[..., None] + clk_term
    code_model = geo + iono + tropo[..., None] + icb_c[None]
    phase_model = (geo - iono + tropo[..., None] + icb_p[None]) / lam[None] + amb
    # the Doppler is the carrier-phase rate, so it also carries the (slow) atmospheric rates
    if n_ep > 1:
        atm_rate = np.gradient(tropo, p.epoch_interval_s, axis=0)[..., None] - np.gradient(
            iono, p.epoch_interval_s, axis=0)
    else:
        atm_rate = np.zeros_like(iono)
    dopp_model = -(rate[..., None] + K.C_MPS * (ddt_r[:, None, None] - sdrift[..., None]) + atm_rate) / lam[None]
    # errors
    is_rover = name == "rover"
    sig_c = p.rover_code_sigma_m if is_rover else p.base_code_sigma_m
    sig_p = p.rover_phase_sigma_m if is_rover else p.base_phase_sigma_m
    sig_d = p.rover_doppler_sigma_mps if is_rover else p.base_doppler_sigma_mps
    mp_c = p.multipath_code_m * (1.0 if is_rover else 0.25)
    mp_p = p.multipath_phase_m * (1.0 if is_rover else 0.25)
    scale = cn0_scale(np.nan_to_num(cn0, nan=45.0))
    noise_rng = _rng(seed, f"{name}-noise")
    shape = (n_ep, n_sat, n_b)
    wn = noise_rng.standard_normal((3,) + shape)
    mp_rng = _rng(seed, f"{name}-multipath")
    mp = env.gauss_markov(n_ep, p.epoch_interval_s, np.ones(2 * n_sat * n_b), p.multipath_tau_s,
                          mp_rng).reshape((n_ep, 2) + (n_sat, n_b))
    atm_rng = _rng(seed, f"{name}-atmosphere")
    atm = env.gauss_markov(n_ep, p.epoch_interval_s, np.ones(2 * n_sat), 600.0, atm_rng).reshape(n_ep, 2, n_sat)
    code = code_model.copy()
    phase = phase_model.copy()
    dopp = dopp_model.copy()
    code_sigma = sig_c * scale
    if not zero_noise:
        code += code_sigma * wn[0] + mp_c * scale * mp[:, 0]
        phase += (sig_p * scale * wn[1] + mp_p * scale * mp[:, 1]) / lam[None]
        dopp += sig_d * scale * wn[2] / lam[None]
        nl = vis.nlos_delay_m[..., None]
        code += nl
        phase += nl / lam[None]
        # the receiver's Doppler follows its phase: inside an NLOS run the reflected path's rate of change
        # enters the Doppler too (central differences; one-sided at the ends of a run)
        if n_ep > 1:
            d = vis.nlos_delay_m
            run = vis.nlos
            prev_ok = np.vstack([np.zeros((1, d.shape[1]), bool), run[:-1] & run[1:]])
            next_ok = np.vstack([run[:-1] & run[1:], np.zeros((1, d.shape[1]), bool)])
            dt_ep = np.gradient(t_tag)[:, None]
            back = np.vstack([np.zeros((1, d.shape[1])), np.diff(d, axis=0)])
            fwd = np.vstack([np.diff(d, axis=0), np.zeros((1, d.shape[1]))])
            both = prev_ok & next_ok
            rate = np.where(both, (back + fwd) / 2.0, np.where(prev_ok, back, np.where(next_ok, fwd, 0.0)))
            rate = np.where(run, rate, 0.0) / dt_ep
            dopp -= rate[..., None] / lam[None]
        if is_rover:
            mapf = 1.0 / np.sin(np.maximum(el, np.radians(5.0)))
            # a part growing with the baseline plus a slow random part of the same size (GM, 10 min)
            d_iono = baseline_km * 1e-3 * p.iono_residual_mm_per_km * mapf * (1.0 + atm[:, 0])
            d_tropo = baseline_km * 1e-3 * p.tropo_residual_mm_per_km * mapf * (1.0 + atm[:, 1])
            d_iono_b = d_iono[..., None] * (K.FREQ_L1 / f)[None] ** 2
            code += d_iono_b + d_tropo[..., None]
            phase += (-d_iono_b + d_tropo[..., None]) / lam[None]
    nan = ~ch_ok
    for arr in (code, phase, dopp, cn0, code_model, phase_model):
        arr[nan] = np.nan
    lli = np.where(nan, 0, lli).astype(np.int8)
    return ReceiverSim(name, t_tag, dt_r, ddt_r, rx_pos, sats, el, az, rng_m, sat_clk_band, iono, tropo, lam,
                       code_model, phase_model, code, phase, dopp, cn0, lli, tracked, usable, visible, vis.nlos,
                       code_sigma, amb, arcs, outages)


def _reacquisition(receivable: np.ndarray, n_delay: int) -> np.ndarray:
    """Tracking with a re-acquisition delay: after a loss (not at the first epoch) a signal must be
    receivable for ``n_delay`` epochs before it is tracked again."""
    if n_delay <= 0:
        return receivable.copy()
    n_ep = receivable.shape[0]
    # length of the current receivable run at each epoch
    run = np.zeros(receivable.shape, np.int64)
    cur = np.zeros(receivable.shape[1], np.int64)
    for i in range(n_ep):
        cur = np.where(receivable[i], cur + 1, 0)
        run[i] = cur
    from_start = np.cumprod(receivable, axis=0).astype(bool)  # receivable since the first epoch
    return receivable & ((run > n_delay) | from_start)


def _obsdata(rs: ReceiverSim, p: ScenarioParams, glo_k: dict, marker: str, approx_pos) -> ObsData:
    signals = {(s, b): SIM_SIGNALS[s][b] for s in p.systems for b in p.frequencies if b in SIM_SIGNALS[s]}
    slots = {s: glo_k[s] for s in rs.sats if s[0] == "R" and s in glo_k}
    header = ObsHeader(path="", version=3.04, marker_name=marker, approx_pos_ecef_m=np.asarray(approx_pos, float),
                       interval_s=p.epoch_interval_s, glonass_slots=slots, receiver_type="FGO_NAV SIM")
    epochs = []
    order = np.argsort(rs.sats)
    for i, t in enumerate(rs.t_tag_gps_s):
        have = order[np.any(np.isfinite(rs.code_m[i][order]), axis=1)]
        if len(have) == 0:
            continue
        epochs.append(ObsEpoch(float(t), 0, [rs.sats[j] for j in have], rs.code_m[i, have], rs.phase_cyc[i, have],
                               rs.doppler_hz[i, have], rs.cn0_dbhz[i, have], rs.lli[i, have]))
    return ObsData(header, tuple(p.frequencies), epochs, signals)


def run_campaign(scenario: str = "urban-canyon", seed: int = 0, duration_s: float = 600.0, zero_noise: bool = False,
                 params: ScenarioParams | None = None, faults=None, **overrides) -> CampaignResult:
    """Simulate a campaign in memory (see :func:`simulate_campaign` for the files).

    ``faults``: fault switches (:mod:`fgo_nav.sim.faults`); only the clock stage is applied here, the
    receiver stage by :func:`fgo_nav.sim.faults.apply_receiver_faults`.
    """
    p = params if params is not None else scenario_params(scenario, **overrides)
    if int(seed) != seed or seed < 0:
        raise ConfigError(f"seed {seed!r}: expected a non-negative integer", key="seed")
    if not duration_s >= 2.0 * p.epoch_interval_s or not np.isfinite(duration_s):
        raise ConfigError(f"duration {duration_s} s: expected at least two epoch intervals "
                          f"({2.0 * p.epoch_interval_s} s)", key="duration_s")
    nav = load_bundled_nav()
    lat0, lon0, h0 = np.radians(p.origin_llh[0]), np.radians(p.origin_llh[1]), p.origin_llh[2]
    origin = geodetic_to_ecef(lat0, lon0, h0)
    # vehicle and IMU
    traj = generate_trajectory(p.start_gps_s, duration_s, p.imu_rate_hz, origin, p.trajectory,
                               _rng(seed, "trajectory"), p.lever_arm_body_m, p.earth_rotation)
    acc, gyr, imu_err = corrupt_imu(traj.specific_force_body_mps2, traj.gyro_body_radps, p.imu_rate_hz, p.grade,
                                    _rng(seed, "imu"), zero_noise=zero_noise, bias_model=p.imu_bias_model)
    # epochs
    n_ep = int(np.floor(duration_s / p.epoch_interval_s + 1e-9)) + 1
    t_tag = p.start_gps_s + np.arange(n_ep) * p.epoch_interval_s
    sats = sorted(s for s in list(nav.kepler) + list(nav.glonass) if s[0] in p.systems)
    glo_k = dict(nav.glonass_freq_num)
    # base station: baseline in a random direction, above the start
    brng = _rng(seed, "base")
    ang = brng.uniform(0, 2 * np.pi)
    r_e2e = ecef_to_enu_rotation(lat0, lon0).T
    base_enu = np.array([p.baseline_m * np.sin(ang), p.baseline_m * np.cos(ang), p.base_height_offset_m])
    base_pos = origin + r_e2e @ base_enu
    # clocks
    crng = _rng(seed, "clocks")
    b0_r = crng.choice([-1, 1]) * crng.uniform(50e-6, 100e-6)
    d0_r = crng.normal(0.0, 2e-8)
    b0_b = crng.choice([-1, 1]) * crng.uniform(10e-6, 30e-6)
    d0_b = crng.normal(0.0, 1e-10)
    rover_clk = clock_process(n_ep, p.epoch_interval_s, *p.rover_h, b0_r, d0_r, crng)
    base_clk = clock_process(n_ep, p.epoch_interval_s, *p.base_h, b0_b, d0_b, crng)
    if faults:
        from .faults import apply_clock_faults

        rover_clk, base_clk = apply_clock_faults(faults, t_tag, rover_clk, base_clk)
    # GLONASS ICBs
    irng = _rng(seed, "glonass-icb")
    slope = irng.uniform(-0.5, 0.5)
    ks = sorted(set(glo_k.values()))
    icb = {k: slope * k + irng.normal(0.0, 1.0) for k in ks}
    if ks:
        vals = np.array([icb[k] for k in ks])
        vals = vals - vals.mean()
        p2p = vals.max() - vals.min()
        if p2p > p.glonass_code_icb_max_p2p_m:
            vals *= p.glonass_code_icb_max_p2p_m / p2p
        icb = {k: float(v) for k, v in zip(ks, vals)}
    phase_slope = float(irng.uniform(-1.0, 1.0) * p.glonass_phase_icb_slope_m)
    use_icb = p.glonass_icb if p.glonass_icb is not None else not zero_noise
    if not use_icb:
        icb = {k: 0.0 for k in ks}
        phase_slope = 0.0
    # environment of the rover
    t_imu0 = traj.t_gps_s[0]
    idx = np.clip(np.round((t_tag - t_imu0) * p.imu_rate_hz).astype(int), 0, len(traj.t_gps_s) - 1)
    heading = traj.rpy_rad[idx, 2]
    s_route = traj.distance_m[idx]
    moving = traj.speed_mps[idx] > 0.5
    erng = _rng(seed, "environment")
    buildings = None
    if p.buildings:
        buildings = env.make_buildings(float(traj.distance_m[-1]), p.building_height_m, p.building_setback_m,
                                       p.building_block_m, p.building_gap_prob, erng)
    outages = env.draw_outages(t_tag, moving, p.outages_per_10min, p.outage_s, _rng(seed, "outages"))

    def rover_pos(t):
        pos_enu, vel_enu = traj.antenna_at(t)
        return origin + pos_enu @ r_e2e.T, vel_enu @ r_e2e.T

    def base_posfn(t):
        return np.repeat(base_pos[None], len(t), axis=0), np.zeros((len(t), 3))

    baseline_km = np.linalg.norm(base_enu[:2]) / 1000.0
    rover = _simulate_receiver("rover", p, nav, sats, glo_k, t_tag, rover_clk, rover_pos, heading, s_route,
                               buildings, outages, seed, zero_noise, baseline_km, icb, phase_slope)
    base = _simulate_receiver("base", p, nav, sats, glo_k, t_tag, base_clk, base_posfn, None, None, None, [],
                              seed, zero_noise, 0.0, {}, 0.0)
    return CampaignResult(p, seed, zero_noise, traj, acc, gyr, imu_err, rover, base, base_pos, icb, phase_slope, nav)


# --------------------------------------------------------------------------------------------------
# Files
def _fmt_csv(path: Path, header: list[str], columns: list, fmts: list[str]) -> None:
    n = len(columns[0])
    with open(path, "w", newline="\n") as fh:
        fh.write(",".join(header) + "\n")
        fmt = ",".join(fmts) + "\n"
        cols = [np.asarray(c) for c in columns]
        rows = zip(*[c.tolist() for c in cols])
        fh.writelines(fmt % r for r in rows) if n else None


def _write_truth(path: Path, res: CampaignResult) -> None:
    tr = res.traj
    r_e2e = ecef_to_enu_rotation(*ecef_to_geodetic(tr.origin_ecef_m)[:2]).T
    ant = tr.origin_ecef_m + tr.pos_ant_enu_m @ r_e2e.T
    imu = tr.origin_ecef_m + tr.pos_imu_enu_m @ r_e2e.T
    llh = ecef_to_geodetic(ant)
    week = np.floor(tr.t_gps_s / 604800.0)
    tow = tr.t_gps_s - week * 604800.0
    cols = [tr.t_gps_s, week.astype(int), tow, ant[:, 0], ant[:, 1], ant[:, 2], np.degrees(llh[:, 0]),
            np.degrees(llh[:, 1]), llh[:, 2], tr.vel_ant_enu_mps[:, 0], tr.vel_ant_enu_mps[:, 1],
            tr.vel_ant_enu_mps[:, 2], *np.degrees(tr.rpy_rad).T, imu[:, 0], imu[:, 1], imu[:, 2],
            *tr.vel_imu_enu_mps.T]
    header = ["t_gps_s", "gps_week", "tow_s", "x_ecef_m", "y_ecef_m", "z_ecef_m", "lat_deg", "lon_deg", "height_m",
              "vel_e_mps", "vel_n_mps", "vel_u_mps", "roll_deg", "pitch_deg", "yaw_deg", "imu_x_ecef_m",
              "imu_y_ecef_m", "imu_z_ecef_m", "imu_vel_e_mps", "imu_vel_n_mps", "imu_vel_u_mps"]
    # positions to 0.01 mm so that checks of the 1e-3-cycle RINEX phase are not limited by the truth file
    fmts = ["%.4f", "%d", "%.4f"] + ["%.5f"] * 3 + ["%.11f", "%.11f", "%.5f"] + ["%.6f"] * 3 + ["%.6f"] * 3 + \
        ["%.5f"] * 3 + ["%.6f"] * 3
    _fmt_csv(path, header, cols, fmts)


def _write_truth_gnss(path: Path, res: CampaignResult) -> None:
    rv, bs = res.rover, res.base
    c = K.C_MPS
    ks = sorted(res.glonass_code_icb_m)
    t = rv.t_tag_gps_s
    idx = np.clip(np.round((t - res.traj.t_gps_s[0]) * res.params.imu_rate_hz).astype(int), 0,
                  len(res.traj.t_gps_s) - 1)
    # a planned stop integrates to a speed of ~1e-15 m/s, not exactly 0: compare with a round-off bound
    stationary = (res.traj.speed_mps[idx] < 1e-9) & (np.abs(res.traj.yaw_rate_radps[idx]) < 1e-9)
    cols = [t, rv.clock_s * c, rv.clock_drift_sps * c, bs.clock_s * c, bs.clock_drift_sps * c]
    header = ["t_gps_s", "rover_clock_m", "rover_clock_drift_mps", "base_clock_m", "base_clock_drift_mps"]
    fmts = ["%.4f", "%.6f", "%.7f", "%.6f", "%.7f"]
    for k in ks:
        cols.append(np.full(len(t), res.glonass_code_icb_m[k]))
        header.append(f"glo_code_icb_k{k:+d}_m".replace("+", "p").replace("-", "m"))
        fmts.append("%.4f")
    cols.append(np.full(len(t), res.glonass_phase_icb_slope_m))
    header.append("glo_phase_icb_slope_m_per_k")
    fmts.append("%.6f")
    cols += [rv.visible.sum(1), rv.tracked.sum(1), rv.usable.sum(1), bs.tracked.sum(1), stationary.astype(int)]
    header += ["n_visible", "n_tracked", "n_usable", "base_n_tracked", "stationary"]
    fmts += ["%d"] * 5
    _fmt_csv(path, header, cols, fmts)


def _write_ambiguities(path: Path, res: CampaignResult) -> None:
    rows = []
    for rs in (res.rover, res.base):
        for b, arc in enumerate(rs.arcs):
            band = res.params.frequencies[b]
            for ch, a, e, n in arc.segments:
                rows.append((rs.sats[ch], rs.name, band, rs.t_tag_gps_s[a], rs.t_tag_gps_s[e], n))
    with open(path, "w", newline="\n") as fh:
        fh.write("sat,receiver,band,arc_start_gps_s,arc_end_gps_s,N_cycles\n")
        fh.writelines(f"{r[0]},{r[1]},{r[2]},{r[3]:.4f},{r[4]:.4f},{r[5]:d}\n" for r in rows)


def _runs(mask: np.ndarray):
    """(start, end) index pairs of the True runs of a 1-D mask."""
    m = np.concatenate([[False], mask, [False]])
    d = np.diff(m.astype(int))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0] - 1))


def _write_events(path: Path, res: CampaignResult) -> None:
    rows = []
    for rs in (res.rover, res.base):
        t = rs.t_tag_gps_s
        for a, b in rs.outages:
            rows.append(("outage", a, b, "", rs.name, "", 0, 0))
        for b, arc in enumerate(rs.arcs):
            band = res.params.frequencies[b]
            for ch, k, size, flagged in arc.slips:
                rows.append(("slip", t[k], t[k], rs.sats[ch], rs.name, band, size, int(flagged)))
            for ch, k0, k1, dn in arc.relocks:
                rows.append(("loss_of_lock", t[k0], t[k1], rs.sats[ch], rs.name, band, dn, 1))
        for j, sat in enumerate(rs.sats):
            for a, b in _runs(rs.nlos[:, j] & rs.tracked[:, j]):
                rows.append(("nlos", t[a], t[b], sat, rs.name, "", 0, 0))
    rows.sort(key=lambda r: (r[1], r[0], r[3], r[4], r[5]))
    with open(path, "w", newline="\n") as fh:
        fh.write("type,t_start_gps_s,t_end_gps_s,sat,receiver,band,size_cycles,lli_flagged\n")
        fh.writelines(f"{r[0]},{r[1]:.4f},{r[2]:.4f},{r[3]},{r[4]},{r[5]},{r[6]:d},{r[7]:d}\n" for r in rows)


def _config_dict(res: CampaignResult, files: dict) -> dict:
    p = res.params
    g = get_grade(p.grade)
    sim = {
        "scenario": p.name, "seed": int(res.seed), "zero_noise": bool(res.zero_noise),
        "start_gps_s": float(p.start_gps_s), "nav_origin_ecef_m": [float(v) for v in res.traj.origin_ecef_m],
        "earth_rotation": bool(p.earth_rotation), "gravity_frame": "fixed ENU at nav_origin_ecef_m",
        "imu_grade": p.grade, "imu_bias_model": p.imu_bias_model, "imu_rate_hz": float(p.imu_rate_hz),
        "epoch_interval_s": float(p.epoch_interval_s), "baseline_m": float(p.baseline_m),
        "ambiguities": files["ambiguities"], "truth_gnss": files["truth_gnss"],
        "accel_turn_on_bias_mps2": [float(v) for v in res.imu_errors.accel_turn_on_mps2],
        "gyro_turn_on_bias_radps": [float(v) for v in res.imu_errors.gyro_turn_on_radps],
        "rover_code_sigma_m_at_45dbhz": p.rover_code_sigma_m, "rover_phase_sigma_m_at_45dbhz": p.rover_phase_sigma_m,
        "rover_doppler_sigma_mps_at_45dbhz": p.rover_doppler_sigma_mps,
        "glonass_phase_icb_slope_m_per_k": float(res.glonass_phase_icb_slope_m),
    }
    return {
        "inputs": {"rover_obs": files["rover_obs"], "base_obs": files["base_obs"], "nav": [files["nav"]],
                   "base_position_ecef_m": [float(v) for v in res.base_pos_ecef_m], "imu": files["imu"],
                   "reference": files["truth"], "truth": files["truth_gnss"], "events": files["events"]},
        "gnss": {"systems": [s for s in p.systems], "frequencies": list(p.frequencies)},
        "imu": {"accel_noise_density": list(g.accel_noise_density), "gyro_noise_density": list(g.gyro_noise_density),
                "accel_bias_instability": list(g.accel_bias_instability),
                "gyro_bias_instability": list(g.gyro_bias_instability),
                "bias_correlation_time_s": float(g.bias_correlation_time_s),
                "accel_turn_on_bias_sigma_mps2": float(g.accel_turn_on_bias_sigma_mps2),
                "gyro_turn_on_bias_sigma_radps": float(g.gyro_turn_on_bias_sigma_radps),
                "lever_arm_body_m": [float(v) for v in p.lever_arm_body_m],
                "gravity_mps2": float(res.traj.gravity_mps2)},
        "clock": {"rover_h0": p.rover_h[0], "rover_h_1": p.rover_h[1], "rover_h_2": p.rover_h[2],
                  "base_h0": p.base_h[0], "base_h_1": p.base_h[1], "base_h_2": p.base_h[2]},
        "solver": {"mode": "float-rtk-ins", "kind": "batch"},
        "simulation": sim,
    }


def _config_toml(res: CampaignResult, files: dict, out_dir: Path) -> str:
    from ..config import config_from_dict, config_to_toml

    cfg = config_from_dict(_config_dict(res, files), base_dir=out_dir, check_files=False)
    return config_to_toml(cfg, relative_to=out_dir, only_changed=False)


def write_campaign(res: CampaignResult, out_dir) -> CampaignFiles:
    """Write the files of a simulated campaign (see the module docstring)."""
    from ..io.rinex_obs import write_rinex_obs

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = {"rover_obs": "rover.obs", "base_obs": "base.obs", "nav": "nav.rnx", "imu": "imu.csv",
             "truth": "truth.csv", "truth_gnss": "truth_gnss.csv", "ambiguities": "ambiguities.csv",
             "events": "events.csv", "config": "config.toml"}
    paths = {k: out / v for k, v in names.items()}
    write_rinex_obs(paths["rover_obs"], _obsdata(res.rover, res.params, dict(res.nav.glonass_freq_num), "ROVER",
                                                 res.rover.pos_ecef_m[0]))
    write_rinex_obs(paths["base_obs"], _obsdata(res.base, res.params, dict(res.nav.glonass_freq_num), "BASE",
                                                res.base_pos_ecef_m))
    with gzip.open(BUNDLED_NAV, "rb") as src, open(paths["nav"], "wb") as dst:
        shutil.copyfileobj(src, dst)
    write_imu_csv(paths["imu"], res.traj.t_gps_s, res.imu_accel_mps2, res.imu_gyro_radps)
    _write_truth(paths["truth"], res)
    _write_truth_gnss(paths["truth_gnss"], res)
    _write_ambiguities(paths["ambiguities"], res)
    _write_events(paths["events"], res)
    paths["config"].write_text(_config_toml(res, names, out))
    return CampaignFiles(out, **paths)


def simulate_campaign(out_dir, scenario: str = "urban-canyon", seed: int = 0, duration_s: float = 600.0,
                      zero_noise: bool = False, faults=None, **overrides) -> CampaignFiles:
    """Simulate a campaign and write its files.

    Args:
        out_dir: output folder (created).
        scenario: ``"open-sky"``, ``"suburban"``, ``"urban-canyon"`` or ``"static"``.
        seed: random seed (same seed and parameters -> byte-identical files).
        duration_s: campaign length [s] (up to about 1 h within the bundled navigation data; longer works
            with relaxed ephemeris validity).
        zero_noise: no measurement noise, multipath, NLOS, C/N0 fluctuation, residual atmosphere, GLONASS
            ICBs or IMU errors; cycle slips and re-acquisitions stay (truth ambiguities include them).
        faults: receiver faults / degenerate geometry, specs such as ``"clock-jump:t=30,phase=no"`` or
            :class:`fgo_nav.sim.faults.Fault` (see that module); ``faults.csv`` lists them as applied.
        **overrides: any :class:`ScenarioParams` or :class:`TrajectoryParams` field.

    Returns:
        The paths written.
    """
    if faults:
        from . import faults as fault_mod

        faults = fault_mod.parse_faults(faults)
        res = run_campaign(scenario, seed, duration_s, zero_noise, faults=faults, **overrides)
        resolved = fault_mod.apply_receiver_faults(res, faults, seed)
        files = write_campaign(res, out_dir)
        fault_mod.apply_file_faults(files, resolved)
        return files
    res = run_campaign(scenario, seed, duration_s, zero_noise, **overrides)
    return write_campaign(res, out_dir)


def file_digest(paths) -> dict:
    """SHA-256 of files (for determinism checks)."""
    return {Path(p).name: hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths}


# --------------------------------------------------------------------------------------------------
# IMU along a recorded reference trajectory
def _pad_quadratic(t_s: np.ndarray, x: np.ndarray, n_pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Extend samples (n,) / (n, m) by ``n_pad`` points at each end, on the least-squares quadratic in time
    through the first / last 5 s of samples, at the end spacings (spline end support)."""
    def ext(tt, xx, t_new):
        c = np.polynomial.polynomial.polyfit(tt - tt[0], xx, 2)
        return np.polynomial.polynomial.polyval(t_new - tt[0], c).T

    head = t_s <= t_s[0] + 5.0
    tail = t_s >= t_s[-1] - 5.0
    if head.sum() < 3 or tail.sum() < 3 or n_pad <= 0:
        return t_s, x
    dt0, dt1 = t_s[1] - t_s[0], t_s[-1] - t_s[-2]
    t_head = t_s[0] - dt0 * np.arange(n_pad, 0, -1)
    t_tail = t_s[-1] + dt1 * np.arange(1, n_pad + 1)
    x_head, x_tail = ext(t_s[head], x[head], t_head), ext(t_s[tail], x[tail], t_tail)
    return np.concatenate([t_head, t_s, t_tail]), np.concatenate([x_head, x, x_tail])


def imu_along_reference(reference: Trajectory, imu_rate_hz: float = 100.0, max_gap_s: float = 5.0,
                        position_sigma_m: float = 0.005, earth_rotation: bool = True,
                        roll_gain_rad_per_mps2: float = 0.008, min_speed_mps: float = 1.0,
                        attitude_sigma_m: float = 0.02) -> dict:
    """True IMU signals along a (1 Hz) reference trajectory of the IMU point.

    The ENU positions (about the first reference point) are fitted by quintic smoothing splines (residual
    sigma ``position_sigma_m``, which absorbs the reference noise), giving C4 position, C3 velocity and C2
    acceleration. The default 5 mm is the reference's own precision (ucr: RTKLIB fixed solutions scatter
    3/4/11 mm E/N/U about it): the GNSS phase sees the true antenna path at that level, so an IMU synthesised
    along a looser fit (0.02 m gave 2.8 cm rms horizontally off the reference, 8 cm at most) contradicts the
    carrier phase and the IMU cannot improve a float solution. Heading and pitch are taken from a second, smoother fit (residual
    sigma ``attitude_sigma_m``): the direction of the tight fit's velocity is noisy at low speed (5 mm at 1 Hz
    swung the heading by up to 100 deg at 1-3 m/s, i.e. yaw rates of 7 rad/s no car has); the attitude only has
    to be plausible, the specific force is the tight fit's acceleration resolved in it, so the IMU stays exact
    (the body velocity then has a few cm/s of side slip, as a real car). Heading and pitch follow the velocity direction where the speed exceeds ``min_speed_mps``
    and are held while slower (stops); both are smoothed again by quintic splines so the angular rates are
    continuous. Roll is the outward lean ``-roll_gain * lateral acceleration``. Gaps in the reference are
    bridged by the splines; samples farther than ``max_gap_s / 2`` from any reference epoch (i.e. inside
    gaps longer than ``max_gap_s``) are flagged ``in_gap`` because their motion is the spline's invention.

    Returns:
        dict with ``t_gps_s``, ``pos_ecef_m``, ``vel_enu_mps``, ``rpy_rad``, ``accel_mps2`` (true specific
        force, body FRD), ``gyro_radps``, ``in_gap``, ``origin_ecef_m``, ``gravity_mps2``.
    """
    from scipy.interpolate import UnivariateSpline

    from ..frames import ENU_R_NED
    from .imu_model import normal_gravity_mps2

    t_ref = np.asarray(reference.t_gps_s, float)
    pos_ref = np.asarray(reference.pos_ecef_m, float)
    good = np.isfinite(t_ref) & np.all(np.isfinite(pos_ref), axis=1)
    t_ref, pos_ref = t_ref[good], pos_ref[good]
    if len(t_ref) < 10:
        raise ValueError(f"reference trajectory has {len(t_ref)} valid epochs; at least 10 are needed")
    origin = pos_ref[0]
    lat0, lon0, h0 = ecef_to_geodetic(origin)
    r_enu = ecef_to_enu_rotation(lat0, lon0)
    enu = (pos_ref - origin) @ r_enu.T
    n_grid = int(np.floor((t_ref[-1] - t_ref[0]) * imu_rate_hz + 1e-6)) + 1
    t = t_ref[0] + np.arange(n_grid) / imu_rate_hz
    # a quintic smoothing spline is unconstrained at its ends (the first second of ucr got 19 m/s^2 with a 5 mm
    # fit): pad each end with points of the quadratic through its first/last 5 s (5 s each side); the
    # IMU is only evaluated on the reference span
    t_fit, enu_fit = _pad_quadratic(t_ref - t_ref[0], enu, 5)
    s_fac = len(t_fit) * position_sigma_m ** 2
    splines = [UnivariateSpline(t_fit, enu_fit[:, i], k=5, s=s_fac) for i in range(3)]
    tr = t - t_ref[0]
    p = np.column_stack([sp(tr) for sp in splines])
    v = np.column_stack([sp.derivative(1)(tr) for sp in splines])
    a = np.column_stack([sp.derivative(2)(tr) for sp in splines])
    s_att = len(t_fit) * max(attitude_sigma_m, position_sigma_m) ** 2
    v_att = np.column_stack([UnivariateSpline(t_fit, enu_fit[:, i], k=5, s=s_att).derivative(1)(tr)
                             for i in range(3)])
    speed_h = np.hypot(v_att[:, 0], v_att[:, 1])
    fast = speed_h > min_speed_mps
    yaw_raw = np.arctan2(v_att[:, 0], v_att[:, 1])
    pitch_raw = np.arctan2(v_att[:, 2], np.maximum(speed_h, 1e-9))
    def held(valid):
        if not valid.any():
            valid = np.ones_like(valid)
        k = np.maximum.accumulate(np.where(valid, np.arange(n_grid), 0))
        k[:int(np.argmax(valid))] = int(np.argmax(valid))
        return k

    yaw_h = np.unwrap(yaw_raw[held(fast)])
    # the climb angle is noisy at low speed (vertical velocity noise / speed): hold it below 3 m/s too
    pitch_h = pitch_raw[held(speed_h > max(min_speed_mps, 3.0))]
    # smooth the held angles (10 Hz knots) so the rates are continuous
    step = max(int(imu_rate_hz // 10), 1)
    # the direction of travel is as uncertain as velocity noise / speed: weigh the heading samples by speed
    # (full weight from 3 m/s), or the smoothed heading swings at walking pace (1.4 rad/s at 1 m/s on ucr)
    w_yaw = np.clip(speed_h[::step] / 3.0, 0.05, 1.0)
    ys = UnivariateSpline(tr[::step], yaw_h[::step], w=w_yaw, k=5, s=len(tr[::step]) * np.radians(0.2) ** 2)
    ps = UnivariateSpline(tr[::step], pitch_h[::step], k=5, s=len(tr[::step]) * np.radians(0.1) ** 2)
    yaw, yaw_rate = ys(tr), ys.derivative(1)(tr)
    pitch, pitch_rate = ps(tr), ps.derivative(1)(tr)
    a_lat = speed_h * yaw_rate
    roll = -roll_gain_rad_per_mps2 * a_lat
    roll_rate = np.gradient(roll, 1.0 / imu_rate_hz)
    cr, sr, cp, sp_, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    ned_R_b = np.empty((n_grid, 3, 3))
    ned_R_b[:, 0] = np.column_stack([cy * cp, cy * sp_ * sr - sy * cr, cy * sp_ * cr + sy * sr])
    ned_R_b[:, 1] = np.column_stack([sy * cp, sy * sp_ * sr + cy * cr, sy * sp_ * cr - cy * sr])
    ned_R_b[:, 2] = np.column_stack([-sp_, cp * sr, cp * cr])
    nav_R_b = np.einsum("ij,njk->nik", ENU_R_NED, ned_R_b)
    w_nb = np.column_stack([roll_rate - yaw_rate * sp_, pitch_rate * cr + yaw_rate * cp * sr,
                            yaw_rate * cp * cr - pitch_rate * sr])
    g = normal_gravity_mps2(lat0, h0)
    w_ie = OMEGA_E * np.array([0.0, np.cos(lat0), np.sin(lat0)]) if earth_rotation else np.zeros(3)
    f_nav = a + np.array([0.0, 0.0, g]) + np.cross(2.0 * w_ie, v)
    f_b = np.einsum("nji,nj->ni", nav_R_b, f_nav)
    gyro = w_nb + np.einsum("nji,j->ni", nav_R_b, w_ie)
    near = np.searchsorted(t_ref, t)
    d_prev = np.abs(t - t_ref[np.clip(near - 1, 0, len(t_ref) - 1)])
    d_next = np.abs(t_ref[np.clip(near, 0, len(t_ref) - 1)] - t)
    in_gap = np.minimum(d_prev, d_next) > max_gap_s / 2.0
    pos_ecef = origin + p @ r_enu
    return {"t_gps_s": t, "pos_ecef_m": pos_ecef, "vel_enu_mps": v, "rpy_rad": np.column_stack(
        [roll, pitch, np.mod(yaw, 2 * np.pi)]), "accel_mps2": f_b, "gyro_radps": gyro, "in_gap": in_gap,
        "origin_ecef_m": origin, "gravity_mps2": g, "nav_R_body": nav_R_b, "pos_enu_m": p}


OMEGA_E = K.OMEGA_E_RADPS


def simulate_imu_along_reference(reference: Trajectory, out_dir, seed: int = 0, grade: str = "mti",
                                 imu_rate_hz: float = 100.0, zero_noise: bool = False,
                                 bias_model: str = "gauss-markov", **kwargs) -> Path:
    """Write a synthetic IMU log (``imu.csv``, default ``[imu_format]``) and ``imu_truth.csv`` along a reference.

    Args:
        reference: reference trajectory (e.g. from :func:`fgo_nav.io.reference.read_reference`), taken as the
            IMU position (lever arm 0).
        out_dir: output folder (created).
        seed: random seed of the IMU errors.
        grade: IMU grade (``"mti"``, ``"consumer"``, ``"tactical"``).
        imu_rate_hz: sampling rate [Hz].
        zero_noise: write the true signals.
        bias_model: see :func:`fgo_nav.sim.imu_model.corrupt_imu`.
        **kwargs: passed to :func:`imu_along_reference` (``max_gap_s``, ``position_sigma_m``, ...).

    Returns:
        Path of ``imu.csv``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = imu_along_reference(reference, imu_rate_hz, **kwargs)
    if sim["in_gap"].any():
        log.warning("reference has gaps longer than the bridging limit: %d IMU samples inside them are "
                    "flagged in_gap in imu_truth.csv", int(sim["in_gap"].sum()))
    acc, gyr, err = corrupt_imu(sim["accel_mps2"], sim["gyro_radps"], imu_rate_hz, grade, _rng(seed, "imu"),
                                zero_noise=zero_noise, bias_model=bias_model)
    path = write_imu_csv(out / "imu.csv", sim["t_gps_s"], acc, gyr)
    llh = ecef_to_geodetic(sim["pos_ecef_m"])
    cols = [sim["t_gps_s"], *sim["pos_ecef_m"].T, np.degrees(llh[:, 0]), np.degrees(llh[:, 1]), llh[:, 2],
            *sim["vel_enu_mps"].T, *np.degrees(sim["rpy_rad"]).T, *sim["accel_mps2"].T, *sim["gyro_radps"].T,
            *err.accel_bias_mps2.T, *err.gyro_bias_radps.T, sim["in_gap"].astype(int)]
    header = ["t_gps_s", "x_ecef_m", "y_ecef_m", "z_ecef_m", "lat_deg", "lon_deg", "height_m", "vel_e_mps",
              "vel_n_mps", "vel_u_mps", "roll_deg", "pitch_deg", "yaw_deg", "true_ax_mps2", "true_ay_mps2",
              "true_az_mps2", "true_gx_radps", "true_gy_radps", "true_gz_radps", "bias_ax_mps2", "bias_ay_mps2",
              "bias_az_mps2", "bias_gx_radps", "bias_gy_radps", "bias_gz_radps", "in_gap"]
    fmts = ["%.4f"] + ["%.4f"] * 3 + ["%.10f", "%.10f", "%.4f"] + ["%.5f"] * 3 + ["%.6f"] * 3 + ["%.7f"] * 3 + \
        ["%.9f"] * 3 + ["%.7f"] * 3 + ["%.9f"] * 3 + ["%d"]
    _fmt_csv(out / "imu_truth.csv", header, cols, fmts)
    return path
