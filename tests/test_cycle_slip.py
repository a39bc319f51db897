"""Cycle-slip detection and repair (issue 6) on synthetic epochs with exactly known slips.

The generator below is independent of the detector: a vehicle at ~15 m/s with random heading changes,
satellites on circular orbits ~20,000 km away (3.9 km/s), drifting receiver clocks, 3 mm phase noise,
Doppler noise, integer slips of 1..100 cycles (several at once, LLI on most of them), a static base.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from fgo_nav.cycle_slip import CycleSlipDetector, CycleSlipParams, bootstrap_fix, code_position
from fgo_nav.errors import ConfigError
from fgo_nav.gnss.constants import C_MPS, FREQ_G1_BASE, FREQ_G1_STEP, FREQ_L1
from fgo_nav.gnss.geodesy import ecef_to_enu_rotation, elevation_azimuth, enu_to_ecef, geodetic_to_ecef
from fgo_nav.records import (ARC_CONTINUE, ARC_CONTINUE_FLOAT, ARC_NEW, LLI_HALF_CYCLE, LLI_SLIP, GnssEpoch,
                             MotionPrediction)

R_ORBIT_M = 26_560e3


@dataclass
class Truth:
    """Injected slips of one epoch: channel -> (rover slip, base slip) [cycles]."""
    slips: dict
    n_slip_free: int
    delta_pos_ecef_m: np.ndarray
    delta_clock_m: float


class SlipSim:
    """Synthetic rover/base epochs with known slips (ranges = ||sat - rx||, troposphere 2.3 m / sin el)."""

    def __init__(self, seed: int, n_sats: int = 12, phase_noise_m: float = 0.003,
                 doppler_noise_mps: float = 0.1, with_base: bool = True, n_glonass: int = 2):
        self.rng = np.random.default_rng(seed)
        rng = self.rng
        self.phase_noise_m = phase_noise_m
        self.doppler_noise_mps = doppler_noise_mps
        self.with_base = with_base
        self.rx0 = geodetic_to_ecef(math.radians(43.6), math.radians(1.44), 150.0)
        self.base_pos = enu_to_ecef(np.array([1500.0, -800.0, 5.0]), self.rx0)
        self.sats, self.lam, self.sys = [], [], []
        self.orb_r, self.orb_v = [], []
        az = rng.uniform(0, 2 * np.pi, n_sats)
        el = np.radians(rng.uniform(12.0, 85.0, n_sats))
        lat, lon = math.radians(43.6), math.radians(1.44)
        r_enu = ecef_to_enu_rotation(lat, lon)
        for j in range(n_sats):
            los_enu = np.array([np.cos(el[j]) * np.sin(az[j]), np.cos(el[j]) * np.cos(az[j]), np.sin(el[j])])
            u = r_enu.T @ los_enu
            # distance along the line of sight to the orbit sphere
            b = self.rx0 @ u
            dist = -b + math.sqrt(b * b - (self.rx0 @ self.rx0 - R_ORBIT_M**2))
            p = self.rx0 + dist * u
            rh = p / np.linalg.norm(p)
            t = np.cross(rh, rng.normal(size=3))
            t /= np.linalg.norm(t)
            self.orb_r.append(rh)
            self.orb_v.append(t)
            if j < n_glonass:
                k = int(rng.integers(-7, 7))
                self.sats.append(f"R{j + 1:02d}")
                self.lam.append(C_MPS / (FREQ_G1_BASE + k * FREQ_G1_STEP))
                self.sys.append("R")
            else:
                self.sats.append(f"G{j + 1:02d}")
                self.lam.append(C_MPS / FREQ_L1)
                self.sys.append("G")
        self.lam = np.array(self.lam)
        self.orb_w = 3874.0 / R_ORBIT_M
        self.clk_a0 = rng.uniform(-1e-4, 1e-4, n_sats)
        self.clk_a1 = rng.uniform(-1e-11, 1e-11, n_sats)
        self.amb_r = rng.integers(-10**6, 10**6, n_sats).astype(float)
        self.amb_b = rng.integers(-10**6, 10**6, n_sats).astype(float)
        # vehicle state, integrated on a fine grid
        self.t = 0.0
        self.x = self.rx0.copy()
        self.heading = rng.uniform(0, 2 * np.pi)
        self.yaw_rate = 0.0
        self.speed = 15.0
        self.e_hat = r_enu[0]
        self.n_hat = r_enu[1]
        self.clk_r = rng.uniform(-1e5, 1e5)
        self.drift_r = rng.uniform(-300.0, 300.0)       # m/s (1e-6 s/s)
        self.clk_b = rng.uniform(-1e5, 1e5)
        self.drift_b = rng.uniform(-100.0, 100.0)

    def sat_state(self, t: float):
        ang = self.orb_w * t
        r = np.array(self.orb_r)
        v = np.array(self.orb_v)
        pos = R_ORBIT_M * (np.cos(ang) * r + np.sin(ang) * v)
        vel = R_ORBIT_M * self.orb_w * (-np.sin(ang) * r + np.cos(ang) * v)
        return pos, vel

    def _vel(self):
        return self.speed * (np.sin(self.heading) * self.e_hat + np.cos(self.heading) * self.n_hat)

    def advance(self, dt: float, h: float = 0.01):
        """Integrate the vehicle and clocks over dt on a 10 ms grid (yaw acceleration changes randomly)."""
        n = max(1, int(round(dt / h)))
        h = dt / n
        rng = self.rng
        # yaw rate random walk: ~0.1 rad/s change per second (lively urban driving), LOS jerk ~1 m/s^3
        yaw_rate = np.clip(self.yaw_rate + np.cumsum(rng.normal(0.0, 0.01, n)), -0.3, 0.3)
        speed = np.clip(self.speed + np.cumsum(rng.normal(0.0, 0.02, n)), 5.0, 20.0)
        heading = self.heading + np.concatenate([[0.0], np.cumsum(yaw_rate * h)])
        sp = np.concatenate([[self.speed], speed])
        v = sp[:, None] * (np.sin(heading)[:, None] * self.e_hat + np.cos(heading)[:, None] * self.n_hat)
        self.x = self.x + np.sum(0.5 * (v[1:] + v[:-1]), axis=0) * h
        drift = self.drift_r + np.cumsum(rng.normal(0.0, 0.02, n))
        drift_b = self.drift_b + np.cumsum(rng.normal(0.0, 0.005, n))
        self.clk_r += float(np.sum(drift)) * h
        self.clk_b += float(np.sum(drift_b)) * h
        self.drift_r, self.drift_b = float(drift[-1]), float(drift_b[-1])
        self.yaw_rate, self.speed, self.heading = float(yaw_rate[-1]), float(speed[-1]), float(heading[-1])
        self.t += dt

    def observe(self, rover_slip: np.ndarray, base_slip: np.ndarray, lli_r: np.ndarray, lli_b: np.ndarray):
        """One GnssEpoch at the current time; slips are added to the ambiguities first [cycles]."""
        rng = self.rng
        self.amb_r += rover_slip
        self.amb_b += base_slip
        t = self.t
        n = len(self.sats)
        s, sv = self.sat_state(t)
        dts = self.clk_a0 + self.clk_a1 * t
        v = self._vel()
        d = s - self.x
        rho = np.linalg.norm(d, axis=1)
        rate = np.einsum("ij,ij->i", d / rho[:, None], sv - v)
        el, az = elevation_azimuth(s, self.x)
        tropo = 2.3 / np.sin(el)
        phase = (rho + self.clk_r - C_MPS * dts + tropo + rng.normal(0, self.phase_noise_m, n)) / self.lam + self.amb_r
        dop = -(rate + self.drift_r - C_MPS * self.clk_a1 + rng.normal(0, self.doppler_noise_mps, n)) / self.lam
        code = rho + self.clk_r - C_MPS * dts + tropo + rng.normal(0, 1.0, n)
        ep = GnssEpoch(
            t_gps_s=1.4e9 + t, sats=list(self.sats), systems=np.array(self.sys), bands=np.array(["L1"] * n),
            wavelength_m=self.lam.copy(), glo_freq_num=np.zeros(n, int), code_m=code, phase_cyc=phase,
            doppler_hz=dop, cn0_dbhz=np.full(n, 45.0), lli=lli_r.astype(np.int8), sat_pos_ecef_m=s,
            sat_vel_ecef_mps=sv, sat_clk_s=dts, sat_clk_drift_sps=self.clk_a1.copy(), el_rad=el, az_rad=az,
            iono_m=np.zeros(n), tropo_m=tropo, sat_ok=np.ones(n, bool))
        if self.with_base:
            db = s - self.base_pos
            rho_b = np.linalg.norm(db, axis=1)
            ep.base_t_gps_s = ep.t_gps_s
            ep.base_age_s = 0.0
            tropo_b = 2.3 / np.sin(elevation_azimuth(s, self.base_pos)[0])
            ep.base_phase_cyc = ((rho_b + self.clk_b - C_MPS * dts + tropo_b + rng.normal(0, self.phase_noise_m, n))
                                 / self.lam + self.amb_b)
            ep.base_code_m = rho_b + self.clk_b - C_MPS * dts
            ep.base_cn0_dbhz = np.full(n, 45.0)
            ep.base_lli = lli_b.astype(np.int8)
            ep.base_sat_pos_ecef_m = s.copy()
            ep.base_sat_clk_s = dts.copy()
            ep.base_pos_ecef_m = self.base_pos.copy()
        return ep


def random_slips(rng, n: int, p_slip: float, p_burst: float, p_small: float = 0.4, max_cyc: int = 100):
    """Slip vector: isolated slips with probability p_slip, bursts (several at once) with p_burst."""
    slips = np.zeros(n)
    hit = rng.random(n) < p_slip
    if rng.random() < p_burst:
        hit[rng.choice(n, size=int(rng.integers(2, max(3, n // 2))), replace=False)] = True
    k = int(hit.sum())
    small = rng.random(k) < p_small
    mag = np.where(small, rng.integers(1, 4, k), rng.integers(1, max_cyc + 1, k))
    slips[hit] = mag * rng.choice([-1, 1], k)
    return slips


def run_campaign(seed: int, n_epochs: int, aiding: bool, *, n_sats: int = 12, dt_choices=(1.0,),
                 p_slip: float = 0.02, p_burst: float = 0.05, p_base: float = 0.3, p_slip_base: float = 0.03,
                 pred_sigma_m: float = 0.03,
                 clock_pred: bool = True, pos_noise_m: float = 2.0, give_position: bool = True,
                 params: CycleSlipParams | None = None, force_slip_free: int | None = None,
                 doppler_noise_mps: float = 0.1):
    """Run the detector over a synthetic campaign; returns (per-channel-epoch records, detector)."""
    sim = SlipSim(seed, n_sats=n_sats, doppler_noise_mps=doppler_noise_mps)
    rng = np.random.default_rng(seed + 1000)
    det = CycleSlipDetector(params or CycleSlipParams(inertial_aiding=aiding))
    n = n_sats
    records = []
    zero = np.zeros(n)
    ep = sim.observe(zero, zero, np.zeros(n, int), np.zeros(n, int))
    det.process(ep, None, sim.x + rng.normal(0, pos_noise_m, 3) if give_position else None)
    for k in range(n_epochs):
        dt = float(rng.choice(dt_choices))
        x_before, clk_before = sim.x.copy(), sim.clk_r
        sim.advance(dt)
        rs = random_slips(rng, n, p_slip, p_burst)
        if force_slip_free is not None and k % 3 == 0:
            rs = np.zeros(n)
            bad = rng.choice(n, size=n - force_slip_free, replace=False)
            rs[bad] = rng.integers(1, 101, bad.size) * rng.choice([-1, 1], bad.size)
        bs = np.zeros(n)
        if rng.random() < p_base:
            bs = random_slips(rng, n, p_slip_base, 0.0)
        lli_r = np.where((rs != 0) & (rng.random(n) < 0.7), LLI_SLIP, 0) | np.where(rng.random(n) < 0.003, LLI_SLIP, 0)
        lli_b = np.where((bs != 0) & (rng.random(n) < 0.7), LLI_SLIP, 0)
        ep = sim.observe(rs, bs, lli_r, lli_b)
        pred = None
        if aiding:
            dpos = sim.x - x_before + rng.normal(0, pred_sigma_m, 3)
            dclk = sim.clk_r - clk_before + rng.normal(0, 0.1) if clock_pred else None
            pred = MotionPrediction(dpos, np.eye(3) * pred_sigma_m**2, dclk, 0.01 if clock_pred else None)
        x_given = sim.x + rng.normal(0, pos_noise_m, 3) if give_position else None
        dec = det.process(ep, pred, x_given)
        clean = (rs == 0) & (bs == 0)
        for i in range(n):
            d = dec[(sim.sats[i], "L1")]
            records.append((k, rs[i] - bs[i], rs[i] != 0 or bs[i] != 0, int(clean.sum()), d))
    return records, det


def score(records):
    """Detection / false alarm / repair figures from (epoch, sd_slip, slipped, n_clean, decision)."""
    inj = det = fa = clean = exact = wrong = det5 = exact5 = wrong5 = 0
    for _k, sd, _slipped, n_clean, d in records:
        plain = d.action == ARC_CONTINUE and d.slip_cycles == 0.0
        # equal rover and base slips cancel in the single difference: nothing to detect there
        if sd != 0:
            inj += 1
            hit = not plain
            det += hit
            right = d.action == ARC_CONTINUE and d.slip_cycles == sd
            bad = d.action == ARC_CONTINUE and d.slip_cycles != sd and d.slip_cycles != 0.0
            exact += right
            wrong += bad
            if n_clean >= 5 and hit:
                det5 += 1
                exact5 += right
                wrong5 += bad
        else:
            clean += 1
            fa += not plain
    return dict(injected=inj, detected=det, false_alarms=fa, clean=clean, exact=exact, wrong=wrong,
                detected5=det5, exact5=exact5, wrong5=wrong5)


# ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def aided():
    recs = []
    for seed in (1, 2):
        r, _ = run_campaign(seed, 500, True)
        recs += r
    return score(recs)


@pytest.fixture(scope="module")
def unaided():
    recs = []
    for seed in (1, 2):
        r, _ = run_campaign(seed, 500, False)
        recs += r
    return score(recs)


def test_detection_with_aiding(aided):
    s = aided
    print("aided", s)
    assert s["injected"] > 300
    assert s["detected"] / s["injected"] >= 0.99


def test_false_alarms_with_aiding(aided):
    assert aided["false_alarms"] / aided["clean"] <= 0.005


def test_repair_with_aiding(aided):
    s = aided
    assert s["detected5"] > 200
    assert s["exact5"] / s["detected5"] >= 0.95
    assert s["wrong5"] / s["detected5"] < 0.005


def test_without_aiding(unaided):
    s = unaided
    print("unaided", s)
    assert s["injected"] > 300
    # the paper's scheme alone (S >= 5 phases) still meets the targets with 12 satellites
    assert s["detected"] / s["injected"] >= 0.99
    assert s["false_alarms"] / s["clean"] <= 0.005
    assert s["wrong5"] / max(s["detected5"], 1) < 0.005


def test_only_three_slip_free_with_aiding():
    recs, _ = run_campaign(7, 240, True, force_slip_free=3, p_slip=0.0, p_burst=0.0, p_base=0.0)
    few = [r for r in recs if r[3] == 3]
    s = score(few)
    assert s["injected"] > 500
    assert s["detected"] / s["injected"] >= 0.99
    assert s["false_alarms"] / s["clean"] <= 0.005
    # with the prediction the three good phases are confirmed and the slips repaired
    assert s["exact"] / s["injected"] >= 0.9
    assert s["wrong"] == 0
    recs_u, _ = run_campaign(7, 240, False, force_slip_free=3, p_slip=0.0, p_burst=0.0, p_base=0.0)
    su = score([r for r in recs_u if r[3] == 3])
    # without aiding the paper's scheme cannot confirm S: the slips are detected but not repaired
    assert su["detected"] / su["injected"] >= 0.99
    assert su["exact"] < s["exact"]


def test_base_side_slips():
    recs, det = run_campaign(3, 300, True, p_slip=0.0, p_burst=0.0, p_base=1.0)
    s = score(recs)
    assert s["injected"] > 50
    assert s["detected"] == s["injected"]
    assert s["exact"] / s["injected"] >= 0.99
    assert s["false_alarms"] / s["clean"] <= 0.005
    assert det.stats["base_slips_detected"] >= s["injected"]


def test_irregular_intervals_and_code_position():
    recs, det = run_campaign(4, 300, True, dt_choices=(0.2, 0.3, 1.0), give_position=False)
    s = score(recs)
    assert s["detected"] / s["injected"] >= 0.99
    assert s["false_alarms"] / s["clean"] <= 0.005
    assert s["wrong"] / s["injected"] < 0.01


def test_determinism():
    a, da = run_campaign(5, 80, True)
    b, db = run_campaign(5, 80, True)
    assert [(r[0], r[4]) for r in a] == [(r[0], r[4]) for r in b]
    assert da.stats["slip_free_sats_per_epoch"] == db.stats["slip_free_sats_per_epoch"]


def test_stats_and_cs_free_rate():
    recs, det = run_campaign(6, 100, True)
    st = det.stats
    assert st["epochs"] == 101
    assert len(st["slip_free_sats_per_epoch"]) == 101
    rate = det.cs_free_rate()
    assert set(rate) == {f"R{i:02d}" for i in (1, 2)} | {f"G{i:02d}" for i in range(3, 13)}
    # independent count: the share of each satellite's epochs decided plain-continue
    for sat in ("G05", "R01"):
        mine = [r[4] for j, r in enumerate(recs) if j % 12 == (int(sat[1:]) - 1)]
        plain = sum(d.action == ARC_CONTINUE and d.slip_cycles == 0 and not d.detected for d in mine)
        assert rate[sat] == pytest.approx(plain / (len(mine) + 1))


def test_first_epoch_gap_and_methods():
    sim = SlipSim(11, n_sats=8)
    n = 8
    z, zi = np.zeros(n), np.zeros(n, int)
    det = CycleSlipDetector(CycleSlipParams())
    d0 = det.process(sim.observe(z, z, zi, zi), None, sim.x)
    assert len(d0) == n and all(d.action == ARC_NEW for d in d0.values())
    sim.advance(1.0)
    d1 = det.process(sim.observe(z, z, zi, zi), None, sim.x)
    assert all(d.action == ARC_CONTINUE and d.slip_cycles == 0 for d in d1.values())
    sim.advance(6.0)                     # longer than max_gap_s
    d2 = det.process(sim.observe(z, z, zi, zi), None, sim.x)
    assert all(d.action == ARC_NEW for d in d2.values())

    for method in ("lli-only", "reset"):
        sim = SlipSim(12, n_sats=8)
        det = CycleSlipDetector(CycleSlipParams(method=method))
        det.process(sim.observe(z, z, zi, zi), None, sim.x)
        sim.advance(1.0)
        rs = np.zeros(n)
        rs[2] = 40.0                     # a big slip without LLI
        lli = zi.copy()
        lli[5] = LLI_SLIP                # an LLI without slip
        d = det.process(sim.observe(rs, z, lli, zi), None, sim.x)
        assert d[(sim.sats[5], "L1")].action == ARC_NEW
        if method == "lli-only":
            assert d[(sim.sats[2], "L1")].action == ARC_CONTINUE
        else:
            assert d[(sim.sats[2], "L1")].action == ARC_NEW
        assert d[(sim.sats[0], "L1")].action == ARC_CONTINUE


def test_lli_without_slip_is_repaired_to_zero_and_half_cycle():
    sim = SlipSim(13, n_sats=10)
    n = 10
    z, zi = np.zeros(n), np.zeros(n, int)
    det = CycleSlipDetector(CycleSlipParams())
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    sim.advance(1.0)
    # the half-cycle grid needs twice the precision: put it on the highest satellite
    hi = int(np.argmax(elevation_azimuth(sim.sat_state(sim.t)[0], sim.x)[0]))
    lo = (hi + 1) % n
    lli = zi.copy()
    lli[lo] = LLI_SLIP
    lli[hi] = LLI_HALF_CYCLE
    rs = z.copy()
    rs[hi] = 0.5                         # a half-cycle slip on the half-cycle flagged channel
    d = det.process(sim.observe(rs, z, lli, zi), None, sim.x)
    d1, d3 = d[(sim.sats[lo], "L1")], d[(sim.sats[hi], "L1")]
    assert d1.action == ARC_CONTINUE and d1.slip_cycles == 0 and d1.lli and not d1.detected
    assert d3.action == ARC_CONTINUE and d3.slip_cycles == 0.5 and d3.repaired_integer


def test_missing_values_do_not_crash():
    sim = SlipSim(14, n_sats=9)
    n = 9
    z, zi = np.zeros(n), np.zeros(n, int)
    det = CycleSlipDetector(CycleSlipParams())
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    sim.advance(1.0)
    ep = sim.observe(z, z, zi, zi)
    ep.doppler_hz[0] = np.nan            # no Doppler: untested in step 1, still confirmed in step 2
    ep.phase_cyc[1] = np.nan             # no phase: no decision
    ep.base_phase_cyc[2] = np.nan        # no base phase: no SD decision
    d = det.process(ep, None, sim.x)
    assert (sim.sats[1], "L1") not in d and (sim.sats[2], "L1") not in d
    assert d[(sim.sats[0], "L1")].action == ARC_CONTINUE
    sim.advance(1.0)
    d = det.process(sim.observe(z, z, zi, zi), None, sim.x)
    assert d[(sim.sats[1], "L1")].action == ARC_CONTINUE      # linked across the one-epoch outage
    assert d[(sim.sats[2], "L1")].action == ARC_CONTINUE


def test_bootstrap_fix_against_rounding():
    rng = np.random.default_rng(0)
    a_true = rng.integers(-50, 50, 6).astype(float)
    q = np.diag(np.full(6, 0.03**2))
    a = a_true + rng.normal(0, 0.03, 6)
    fixed, z, ps = bootstrap_fix(a, q, np.ones(6), 0.15, 0.999, 0.001)
    assert fixed.all() and np.array_equal(z, a_true) and ps > 0.999
    # imprecise values are not fixed; a value halfway between integers fails the residual test
    q2 = np.diag([0.03**2, 0.4**2])
    fixed, _, _ = bootstrap_fix(np.array([3.01, 7.0]), q2, np.ones(2), 0.15, 0.999, 0.001)
    assert fixed.tolist() == [True, False]
    fixed, _, _ = bootstrap_fix(np.array([3.3]), np.array([[0.05**2]]), np.ones(1), 0.15, 0.999, 0.001)
    assert not fixed[0]


def test_code_position_recovers_truth():
    sim = SlipSim(15, n_sats=10, n_glonass=0)
    z, zi = np.zeros(10), np.zeros(10, int)
    ep = sim.observe(z, z, zi, zi)
    x = code_position(ep)
    assert np.linalg.norm(x - sim.x) < 10.0


def test_params_validation():
    with pytest.raises(ConfigError, match="method"):
        CycleSlipParams(method="magic")
    with pytest.raises(ConfigError, match="pfa_step1"):
        CycleSlipParams(pfa_step1=1.5)


# ----------------------------------------------------------------------------------------------------
# slip_report: scoring against an events.csv
def _write_events(path, rows):
    with open(path, "w") as fh:
        fh.write("type,t_start_gps_s,t_end_gps_s,sat,receiver,band,size_cycles,lli_flagged\n")
        for r in rows:
            fh.write(",".join(str(v) for v in r) + "\n")


def test_evaluate_against_events_counts(tmp_path):
    from fgo_nav.records import SlipDecision
    from fgo_nav.slip_report import evaluate_against_events, metrics_block

    ev = tmp_path / "events.csv"
    _write_events(ev, [
        ("slip", "102.0000", "102.0000", "G01", "rover", "L1", 5, 1),      # repaired exactly
        ("slip", "103.0000", "103.0000", "G02", "rover", "L1", -2, 0),     # missed
        ("slip", "104.0000", "104.0000", "G03", "base", "L1", 3, 0),       # base: SD slip -3, float
        ("slip", "104.0000", "104.0000", "G01", "rover", "L1", 7, 0),      # wrong integer
        ("loss_of_lock", "101.0000", "103.0000", "G04", "rover", "L1", 11, 1),
        ("nlos", "100.0000", "105.0000", "G02", "rover", "", 0, 0),
        ("outage", "106.5000", "107.5000", "", "rover", "", 0, 0),
    ])
    C, F, N = ARC_CONTINUE, ARC_CONTINUE_FLOAT, ARC_NEW
    plain = SlipDecision()
    log = []
    for t in (100.0, 101.0, 102.0, 103.0, 104.0, 105.0, 106.0, 107.0, 108.0):
        d = {(s, "L1"): plain for s in ("G01", "G02", "G03")}
        if t not in (101.0, 102.0):
            d[("G04", "L1")] = plain if t != 103.0 else SlipDecision(C, 11.0, repaired_integer=True)
        if t == 102.0:
            d[("G01", "L1")] = SlipDecision(C, 5.0, detected=True, repaired_integer=True)
        if t == 104.0:
            d[("G03", "L1")] = SlipDecision(F, -3.2, 900.0, detected=True)
            d[("G01", "L1")] = SlipDecision(C, 6.0, detected=True, repaired_integer=True)
        if t == 105.0:
            d[("G02", "L1")] = SlipDecision(F, 0.3, 900.0, detected=True)      # false alarm (NLOS)
        if t == 106.0:
            d[("G03", "L1")] = SlipDecision(N, detected=True)                  # false alarm
        log.append((t, d))
    rep = evaluate_against_events(log, ev)
    assert rep["injected"] == 4
    assert rep["detected"] == 3 and rep["missed"] == 1
    assert rep["repaired_exact"] == 1
    assert rep["repaired_wrong"] == 1
    assert rep["false_alarms"] == 2 and rep["nlos_false_alarms"] == 1
    # re-acquisitions, scored apart: G04 after its loss of lock (continued with the true +11) and the four
    # channels at 107 and 108, whose intervals the outage 106.5-107.5 touches (nothing changed: exact)
    assert rep["relocks"] == 9 and rep["relocks_repaired_exact"] == 9
    # linked channel-epochs: 3 at 101, 3 at 102, 3 at 103, 4 at 104..106, none at 107-108 (outage)
    assert rep["satellite_epochs"] == 3 + 3 + 3 + 4 * 3
    assert set(metrics_block(rep)) == {"injected", "detected", "missed", "false_alarms", "satellite_epochs",
                                       "repaired_exact"}
    assert rep["cs_free_rate"]["G02"] == pytest.approx(8 / 9)


def test_read_events_rejects_bad_header(tmp_path):
    from fgo_nav.errors import InputFileError
    from fgo_nav.slip_report import read_events

    p = tmp_path / "events.csv"
    p.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(InputFileError, match="expected header"):
        read_events(p)


def test_receiver_clock_jump_is_not_a_slip():
    """A millisecond clock jump moves every phase (not the Doppler): the common offset is estimated."""
    sim = SlipSim(16, n_sats=10)
    n = 10
    z, zi = np.zeros(n), np.zeros(n, int)
    det = CycleSlipDetector(CycleSlipParams(inertial_aiding=False))
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    sim.advance(1.0)
    sim.clk_r += 1e-3 * C_MPS
    rs = z.copy()
    rs[4] = 17.0
    d = det.process(sim.observe(rs, z, zi, zi), None, sim.x)
    for i, sat in enumerate(sim.sats):
        di = d[(sat, "L1")]
        assert di.action == ARC_CONTINUE
        assert di.slip_cycles == rs[i]


def test_epoch_flag_power_failure_resets():
    sim = SlipSim(17, n_sats=8)
    z, zi = np.zeros(8), np.zeros(8, int)
    det = CycleSlipDetector(CycleSlipParams())
    det.process(sim.observe(z, z, zi, zi), None, sim.x)
    sim.advance(1.0)
    ep = sim.observe(z, z, zi, zi)
    ep.flag = 1
    assert all(d.action == ARC_NEW for d in det.process(ep, None, sim.x).values())


@pytest.mark.parametrize("n_sats", [6, 20])
def test_satellite_count_range_with_aiding(n_sats):
    recs = []
    for seed in (21, 22):
        r, _ = run_campaign(seed, 300, True, n_sats=n_sats)
        recs += r
    s = score(recs)
    assert s["injected"] > 150
    assert s["detected"] / s["injected"] >= 0.99
    assert s["false_alarms"] / s["clean"] <= 0.005
    assert s["exact5"] / s["detected5"] >= 0.95
    assert s["wrong5"] / s["detected5"] < 0.005


def test_prediction_anchored_s_with_many_corrupted_phases():
    """7 of 12 phases jump by 0.15-1 m that the Doppler does not see (reflections), 1 slips, 4 are clean:
    with the inertial prediction the clean phases (the largest consistent set) still anchor S in most
    epochs and no corrupted phase is ever tied to its old arc; without it the corrupted majority gets
    into S. (The slip is then not repaired: the non-integer jumps in the same fix set fail the joint
    residual test, so the whole set stays float.)"""
    results = {}
    for aided in (True, False):
        sim = SlipSim(18, n_sats=12)
        rng = np.random.default_rng(5)
        n = 12
        z, zi = np.zeros(n), np.zeros(n, int)
        det = CycleSlipDetector(CycleSlipParams(inertial_aiding=aided))
        det.process(sim.observe(z, z, zi, zi), None, sim.x)
        ok = exact = bad_plain = 0
        extra_path_m = np.zeros(n)          # persistent, like a reflection's excess path
        for _ in range(30):
            x0 = sim.x.copy()
            sim.advance(1.0)
            order = rng.permutation(n)
            bad, slipped, clean = order[:7], order[7], order[8:]
            rs = z.copy()
            rs[slipped] = float(rng.integers(5, 60))
            ep = sim.observe(rs, z, zi, zi)
            extra_path_m[bad] += (0.15 + 0.13 * rng.permutation(7)) * rng.choice([-1, 1], 7)
            ep.phase_cyc += extra_path_m / sim.lam
            pred = MotionPrediction(sim.x - x0 + rng.normal(0, 0.03, 3), np.eye(3) * 0.03**2) if aided else None
            d = det.process(ep, pred, sim.x)
            ok += all(d[(sim.sats[i], "L1")].action == ARC_CONTINUE and d[(sim.sats[i], "L1")].slip_cycles == 0
                      for i in clean)
            ds = d[(sim.sats[slipped], "L1")]
            exact += ds.action == ARC_CONTINUE and ds.slip_cycles == rs[slipped]
            for i in bad:
                di = d[(sim.sats[i], "L1")]
                bad_plain += di.action == ARC_CONTINUE and di.slip_cycles == 0
        results[aided] = (ok, exact, bad_plain)
    print("aided (clean kept, slip exact, corrupted kept):", results[True], "unaided:", results[False])
    assert results[True][2] == 0
    assert results[True][0] >= 20
    # without the prediction the majority of corrupted phases defeats the paper's scheme
    assert results[False][2] > 0 and results[False][0] < results[True][0]
