"""Cycle-slip detection and repair with inertial aiding (Wang & Julien 2017, section 4.4).

The detector works epoch by epoch on time-differenced carrier phase. For the ROVER (moving, unknown
displacement) each channel i linked to its previous observation gives two between-epoch rows [m]::

    dPhi_i = lambda_i (Phi_i(k) - Phi_i(k-1))            = drho_i + ddt + lambda_i CS_i + noise
    dP_i   = -lambda_i (D_i(k) + D_i(k-1)) / 2 * dt_s     = drho_i + ddt + noise            (RINEX Doppler sign)

Both are corrected by the paper's delta-rho_corr: the between-epoch range change computed at the
previous rover position (linearised at the predicted position), the satellite clock change and the
troposphere change (2.3 m / sin el from our own geometry: the epoch's ``tropo_m`` comes from the
pairing's rough position and jumps with it), so that what remains is ``-e_i(k) . dX + ddt (+ lambda_i CS_i)``
with the rover displacement ``dX`` [m] and the receiver clock change ``ddt`` [m] as common unknowns.

The four steps, per epoch:

1. Doppler-predicted phase test: ``|dPhi_i - dP_i - c|`` against ``T(pfa_step1) sigma_i + margin_cycles
   lambda_i``; ``c`` is the common receiver clock jump that a Doppler cannot see (ms clock steering),
   estimated jointly as the offset with the largest consensus set (0 preferred), which unlike a median
   survives more than half of the channels slipping at once. LLI-flagged (loss of lock or half cycle) and
   below-mask channels go to F whatever their test value.
2. S = channels that passed (augmented to ``min_s_size - n_prediction_rows`` with the smallest test
   values among the non-flagged ones). Weighted least squares on the S phases (unknowns dX, ddt), plus
   the inertial prediction rows (predicted displacement with its covariance and, if given, the predicted
   clock change) when ``inertial_aiding``. A chi-square test (``pfa_step2``) confirms S. Beyond the
   paper (each measured on the synthetic tests, see tests/test_cycle_slip.py):

   * data snooping when the test fails: removing row i lowers the chi-square by exactly its w-test
     squared; the row whose removal alone makes the test pass is removed, else the largest w-test when it
     exceeds the step-1 critical value and is not too correlated with the second largest (the prediction
     rows are never removed); at least 2 redundancies must remain after a removal. (Stopping whenever
     several single removals would pass, the normal case when the chi-square fails by a little, sent 12 of
     the first 600 real ucr epochs to case b, every channel float, on one 3.7-sigma multipath row.);
   * a prediction that conflicts with the phases (S not confirmed with it) is dropped and S searched
     again from the phases alone before case b;
   * control: an S row of low redundancy absorbs its own slip into dX; rows whose minimal detectable
     slip exceeds ``max_mdb_cycles`` are moved to F (their slips are estimated like the others);
   * recovery: at pfa 0.2 one slip-free S in five fails; without an identifiable culprit S is still
     accepted when it passes the chi-square and all w-tests at ``pfa_step2_recover`` and is controlled
     at that level (the paper would declare every channel slipped).
3. S confirmed (case a): the slips of F are estimated with the S phases as precise constraints,
   ``CS_i = (dPhi_i - H_i theta) / lambda_i`` with the full covariance ``(R_F + H_F C_theta H_F^T) /
   lambda lambda^T``. Otherwise (case b): theta comes from the Dopplers of all channels (and the
   prediction; only those of the channels the reflection screen does not suspect when they determine it: a
   reflected Doppler carries its excess path's rate) and the slips of ALL channels are estimated. With the inertial prediction, S needs only
   ``5 - n_prediction_rows`` phases (e.g. 2 with a position prediction, 1 with position and clock) - the
   paper's future work for fewer than 4-5 slip-free satellites. (The paper's case a also carries the F
   Dopplers; at 1/400 of a phase row's weight they do not change theta, and NLOS Dopplers could bias it.)
4. Output per channel: ``ARC_CONTINUE`` (slip-free, or integer-repaired), ``ARC_CONTINUE_FLOAT`` (float
   estimate, variance ``float_sigma2_cyc2``) or ``ARC_NEW`` (no usable link: first epoch, gap, method
   ``reset``/``lli-only`` rules, estimate less precise than the float tie).

Integer repair: the float slips whose standard deviation is below ``repair_max_sigma_cyc`` are fixed by
integer bootstrapping (sequential conditional rounding, most precise first) on their full covariance,
scaled by the a-posteriori variance factor of the recent confirmed S sets (``repair_variance_window``:
the a-priori 5 mm is 2-3 times the real time-differenced noise, which left most simulated slips float).
A value failing its own residual test is left float (a non-integer jump); of the rest, the largest prefix
whose bootstrapping success rate (Teunissen's lower bound of the integer least-squares success rate) is
at least ``repair_min_success_rate`` is kept, and it is accepted only when the fixed residual
``(a - z)^T Q^-1 (a - z)`` passes a chi-square test at ``repair_pfa``. Channels whose half-cycle LLI
state is or was set are searched on a half-integer grid (``allow_half_cycle``); all others on integers.

LLI: bit 0 (loss of lock) flags a possible slip; bit 1 (half-cycle unresolved) is a state that u-blox
receivers hold for many epochs, so only its transitions flag one (as RTKLIB reads it, see ``_lli_flags``).

The BASE (static, known position ``epoch.base_pos_ecef_m``) has exactly known between-epoch geometry and
no Doppler in :class:`GnssEpoch`: its only common unknown is its clock change, estimated robustly (median,
then WLS with chi-square and data snooping), so its slips are found from the phases alone. The
single-difference decision combines both: ``slip = rover - base``, the worse action, summed variances.

Reflection screen (beyond the paper): a reflected (NLOS) signal carries an excess path on code and phase
alike, with a C/N0 8-18 dB below the direct one; its phase jumps by a non-integer amount at the onset, at
the end and whenever the street geometry changes, and with a float precision of ~0.1 cycle the integer
validation accepts most of those jumps (last session: 179 integer ties of reflected phases in 600 s of the
simulated urban canyon; a 4-s loss-of-lock repair 13 cycles wrong after a chain of them made the suburban
seed-1 fixed-lag run diverge). A rover channel is *suspect* when its C/N0 is ``nlos_cn0_drop_db`` below its
own leaky maximum, ``nlos_envelope_drop_db`` below the elevation envelope of all channels, or
``nlos_base_drop_db`` below the base's C/N0 for the satellite (beyond the usual rover-base difference). A
jump on an interval with a suspect end, or with a C/N0 step of ``nlos_cn0_drop_db``, is never integer-fixed
(float tie); suspects are kept out of S (a reflected S member biases theta for everyone) and continue
slip-free only when their estimated jump is zero within its precision. When the unsuspected channels cannot
confirm S, S is searched among all and nothing of that epoch is integer-fixed. The decisions are the
detector's, so the graph (every solver) and the EKF treat them the same way.

Steady reflections: most urban-canyon slips happen on reflected channels (weak, 3 times more slips), and
inside one reflection the excess path is common to both ends of an interval, so the jump is the integer slip
plus the change of the excess path. A specular reflection on a building face parallel to the street has the
excess path ``2 d cos(el) |sin(az - psi)|`` + const: it changes with the wall (a new face at another distance
``d``, the same step for every channel reflected on that side), the heading ``psi``, or when the satellite
crosses the street axis (the other wall takes over). A channel suspected at both ends with a steady C/N0
(``nlos_steady_cn0_db``) may therefore be integer-fixed when the other steady channels on its side of the
street, which did not jump, pin the wall shift and heading change (least squares, chi-square check) to
change its excess path by less than half a cycle; that predicted change is taken off its float slip (its
variance added) before the usual integer tests. At rest (``nlos_steady_still_m``) the geometry cannot change and
no witness is needed, which also repairs the slips of direct signals that the screen suspects (weakened near a
building edge) while the vehicle stands. Onsets and ends (a C/N0 step or a change of the suspicion)
stay float: their jump is the slip plus the whole excess path, metres.

Delayed repair (``delayed_repair_s``, off by default): a steady-reflection slip that the single-epoch tests
leave float (its float too imprecise for the 0.999 success rate, or the witness rule unable to vouch) is kept
pending and decided later from the window of its channel's steady intervals before and after it, with the
covariance of those interval floats across epochs (consecutive intervals share a phase) and the witness rule
re-run with windowed jumps (``CycleSlipDetector._delayed_decide``). Each interval float may be taken against a
displacement re-solved with the phases of the other steady channels that did not jump (inside a steady reflection
the excess path cancels in the time difference), which replaces most of the inertial prediction's share when S
holds few unsuspected phases. The per-epoch decisions are unchanged; the repairs are reported in
``CycleSlipDetector.delayed_repairs`` (the estimators do not use them yet).

Noise model: sigma of a phase = ``phase_sigma_m`` x 10^(-(C/N0 - 45)/20) (``weighting="cn0"``), of a
Doppler likewise; half-cycle flagged channels are allowed half-integer slips. Known limits: a reflection
that the C/N0 does not reveal (a loss of < 6 dB at a satellite seen only by reflection) can still get an
integer tie inside the reflected stretch (its end, a C/N0 step, then gets a float tie); genuine slips on
suspected channels (diffraction near a building edge) stay float unless the vehicle is at rest or witnesses
vouch, and so do those at a change of the suspicion or a C/N0 step of a direct signal (the screen cannot tell
them from a reflection's onset or end); 1-cycle slips on channels below ~28 dB-Hz are near the model's detection
limit.

A channel whose previous observation is not at the previous epoch (a short outage, up to ``max_gap_s``)
is still linked: the phase-derived displacements and clock changes of the intermediate epochs are
chained (their covariance added to the row), so short blockages need not open new arcs.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache
from operator import itemgetter

import numpy as np
from scipy import stats as _st
from scipy.special import ndtr as _ndtr

from fgo_nav.errors import ConfigError
from fgo_nav.gnss.constants import C_MPS
from fgo_nav.records import (ARC_CONTINUE, ARC_CONTINUE_FLOAT, ARC_NEW, LLI_HALF_CYCLE, LLI_SLIP, GnssEpoch,
                             MotionPrediction, SlipDecision)

log = logging.getLogger(__name__)

METHODS = ("csdr", "lli-only", "reset")
# envelope bins i <- j >= i: 2 dB less per bin above (the envelope of a higher elevation bounds a lower one)
_ENV_J = np.arange(19)
_ENV_SLOPE = np.where(_ENV_J[None, :] >= _ENV_J[:, None], -2.0 * (_ENV_J[None, :] - _ENV_J[:, None]), -np.inf)
_CONT, _FLOAT, _NEW = 0, 1, 2
_DR_KEY_SPACE = 1 << 16      # channel ids of the delayed repair's noise-source codes
_ACTION = (ARC_CONTINUE, ARC_CONTINUE_FLOAT, ARC_NEW)
_NO_ID = np.zeros(0, np.int64)      # a delayed-repair record without extra theta rows
_NO_F = np.zeros(0)


@dataclass(frozen=True)
class CycleSlipParams:
    """Parameters of the cycle-slip detector (paper defaults where it gives them).

    Attributes:
        method: ``"csdr"`` (the four steps), ``"lli-only"`` (new arc at each LLI, else continue) or
            ``"reset"`` (new arc at each LLI or step-1 failure, no repair).
        pfa_step1: false-alarm rate of the Doppler-predicted phase test (paper: 0.003).
        margin_cycles: absolute margin added to the step-1 threshold [cycles] (paper: 1).
        pfa_step2: false-alarm rate of the chi-square confirmation of S (paper: 0.2).
        min_s_size: S is augmented to this size before the confirmation (paper: 5).
        tight_sigma2_cyc2: tie variance of a slip-free or repaired channel [cycle^2] (paper: 1e-8).
        float_sigma2_cyc2: tie variance of a float slip estimate [cycle^2] (paper: 30^2).
        inertial_aiding: use the :class:`MotionPrediction` rows in steps 2-3 when one is given.
        integer_repair: fix precise float slips to integers (else they stay float).
        phase_sigma_m: standard deviation of one undifferenced phase at 45 dB-Hz (or at zenith) [m],
            scaled per channel by ``weighting``. 5 mm: above a low-cost receiver's thermal noise (2-3 mm),
            leaving room for the time-differenced multipath; with the exact noise level (3 mm on the
            synthetic tests) the pfa-0.2 chi-square rejects one slip-free S in five.
        doppler_sigma_mps: the same for one Doppler, as a range rate [m/s] (0.1: u-blox M8 class).
        los_jerk_sigma_mps3: unmodelled line-of-sight jerk [m/s^3]: the trapezoidal integration of the
            Doppler misses ``dt^3/12 * jerk`` (vehicle manoeuvres).
        weighting: noise scale per channel: ``"cn0"`` (tracking-loop jitter, 10^(-(C/N0 - 45)/20), the
            elevation model where C/N0 is missing), ``"elevation"`` (sqrt((1 + 1/sin^2 el) / 2)) or ``"none"``.
        elevation_mask_deg: channels below are not used to estimate the displacement (they go to F).
        max_gap_s: a channel (or the whole receiver) unseen for longer starts a new arc [s].
        repair_max_sigma_cyc: float slips less precise than this are not fixed [cycles].
        repair_min_success_rate: required bootstrapping success rate of the fixed set.
        repair_pfa: false-alarm rate of the residual test after fixing.
        allow_half_cycle: search half-cycle slips on channels with the half-cycle LLI bit.
        max_exclusions: data-snooping iterations of step 2.
        pfa_step2_recover: a failed step-2 test without identifiable culprit still confirms S when it
            passes at this level and is controlled (see ``_controlled``); None for the paper's behaviour
            (case b at once).
        max_cn0_jump_db: a channel whose C/N0 changed more since its previous epoch goes to F and is not
            integer-fixed (new propagation path, e.g. the onset of a reflection) [dB]; None: off (on the
            simulated urban canyon it removed no wrong repair and added false alarms).
        clock_drift_rw_mps: random walk of the receiver clock drift [m/s per sqrt(s)] (TCXO ~0.2): a
            common error of the Doppler-integrated clock change, added in case b.
        max_mdb_cycles: largest minimal detectable slip (80% power) of a row kept in S [cycles]; S rows
            of lower redundancy go to F.
        max_wtest_correlation: snooping stops (S not confirmed) when the two largest w-tests are
            correlated beyond this: the culprit cannot be told apart.
        repair_variance_window: epochs over which the a-posteriori variance factor of the confirmed S
            sets (pooled sum of squared residuals over pooled redundancy, per receiver) is estimated; the
            covariance of the float slips is scaled by it for the integer repair only (detection keeps the
            a-priori model). 0: a-priori covariance (factor 1).
        repair_variance_bounds: the factor is clipped to this range and used once 10 epochs are pooled.
        detection_variance_factor: also scale the phase variances of the step-2 tests by the factor.
            Off: on the simulated campaigns it raised the aided detection to 99.3-100 % (1-cycle slips at
            26-29 dB-Hz), but on the real ucr drive, whose time-differenced phase has heavy multipath tails,
            it sent 258 instead of 28 slip-free channel-epochs (of 8205) to float ties.
        repair_value_pfa: false-alarm rate of the per-value residual test of the repair (a value failing
            it stays float). 0.05 cut the integer ties of reflected phases by 30 % on the simulated
            campaigns but rejected 6 % of the genuine integers on the synthetic base-slip test; 0.001 keeps
            those (1 %).
        nonint_hold_s: a rover channel whose slip estimate failed the integer test (a non-integer phase
            jump: reflection, multipath) is not integer-fixed for this long afterwards (its slips stay
            float) [s]; 0: off (default: on the simulated urban canyon, seed 0, 10 s removed 34 of 179
            integer ties of reflected phases but cost 2 of 21 exact repairs of direct-signal slips).
        nlos_cn0_drop_db: reflection suspicion [dB]: a rover channel whose C/N0 is this far below its
            reference (a leaky maximum of the same satellite and band, kept across arcs), or changed by this
            much since its previous observation, is suspected of being received by reflection (NLOS: 8-18 dB
            weaker than direct). A jump estimated on an interval with a suspected end is never integer-fixed
            (it stays float): a reflection's excess path enters the phase as a non-integer jump that a
            precision of 0.1 cycle cannot tell from an integer. None: off.
        nlos_envelope_drop_db: also suspect a channel this far below the C/N0 envelope of all channels at
            its elevation (leaky maximum per 5-degree bin; a bin's envelope is at least that of lower bins and that of higher
            bins less 2 dB per bin) [dB]: catches
            satellites first seen by reflection, which have no direct reference of their own (on the
            simulated urban canyon, seed 1: 84 % of the reflected channel-epochs, 1.2 % of the direct ones).
            None: off.
        nlos_base_drop_db: also suspect a rover channel whose C/N0 is this much lower than the base's for the
            same satellite, beyond the usual rover-base difference (the median over the channels not
            suspected by the two other rules; its leaky minimum over time) [dB]: the base sees the direct signal. On the simulated urban
            canyon (seed 1) 8 dB flags 90 % of the reflected and 2 % of the direct channel-epochs. None: off.
        cn0_ref_decay_dbps: how fast the C/N0 references forget a maximum [dB/s] (a satellite whose direct
            C/N0 really fell, e.g. setting, is trusted again after ``nlos_cn0_drop_db / decay`` seconds).
        suspect_in_s: suspected channels may be members of S. False (default): they are kept out of the
            displacement/clock estimate (on the simulated urban canyon a reflected S member shifted theta by
            0.7 cycle and direct-signal slips were fixed one cycle off) and continue slip-free only when
            their estimated jump is zero within its precision (case a), else float. In case b their Dopplers
            are left out of theta too when the others (with the prediction rows) determine it: on the simulated
            urban canyon (seeds 0-4, aided) the median error of the float slips of direct signals in case-b epochs
            fell from 1.33 to 0.86 cycles (37 channel-epochs; seed 0: a slip of -18 estimated -15.94, now -17.08).
        prior_block_test: the inertial prediction's rows are one observation (one integrated inertial error):
            when S with them fails step 2 and the phases of S alone pass it, and the prediction as a block is
            the more significant outlier than any single phase row, the prediction is dropped instead of
            snooping precise phases that disagree with it (which would tie theta to the wrong prediction and
            leave correct, slip-free direct channels float). When S holds suspected reflections (the screen's
            second pass), a wall step fits a free displacement as well as a wrong prediction does: the
            prediction is dropped there only if an unsuspected phase conflicts with it and the phase-only S
            keeps every unsuspected phase. On the simulated urban canyon (seed 3, float-rtk-ins batch) the
            graph's prediction was off by 10-20 cm with a 3-cm covariance at 303 s and snooping removed E11,
            the only direct phase: p95 after 90 s 4.45 -> 3.47 m (oracle decisions 3.52), other seeds within
            2 cm; the truth-aided scoring unchanged. False: snoop phases only (the paper's step 2).
        nlos_steady_cn0_db: integer repair inside a steady reflection [dB]: a channel suspected at both ends of
            a one-epoch interval whose C/N0 changed by at most this much is inside one reflection, whose excess
            path is common to both ends; its jump may be integer-fixed when the other reflected channels show
            that the reflection geometry did not change (see ``CycleSlipDetector._steady_reflection``). On the
            simulated urban canyon (seeds 0-4, aided) exact repairs of detected slips rose from 6-15 % to
            24-42 % with no wrong integer on a slipped channel. None: off (every suspected jump float).
        nlos_steady_witnesses: standing, at least this many other steady channels without a jump; moving, at
            least max(this, 3) on the same side of the street (the geometry change has two unknowns).
        nlos_steady_still_m: at rest no witness is needed [m]: when the interval's horizontal displacement plus
            its standard deviation at the step-1 confidence (from the displacement estimate's covariance) is
            below this, the reflection point moved less than that, too little to pass a building boundary, so
            the reflection geometry did not change (other steady channels showing a path change still veto).
            The C/N0 screen also suspects direct signals weakened near a building edge (diffraction, 2-8 dB in
            the simulator), which have no other suspected channel to vouch for them: on the simulated suburban
            campaigns (seeds 0-2, aided and unaided) exact repairs of the >= 5 slip-free slips rose from
            43/26/36 to 45/28/38 (of 51/33/40; direct signals 41->42 of 43 and 36->38 of 39), the urban canyon
            unchanged (its displacement estimate at rest, prediction-dominated, is too uncertain), no wrong
            integer anywhere. None: witnesses always required.
        float_tie_from_estimate: a rover float slip of a case-a epoch (S confirmed) on a channel the reflection
            screen does not suspect is tied with the variance of its own estimate (the covariance of the integer
            tests, a-posteriori variance factor included) instead of ``float_sigma2_cyc2``; case b, suspected
            channels, the base side and estimates less precise than ``float_sigma2_cyc2`` keep the paper's tie.
            A precisely measured jump that is not an integer (real u-blox phases: 0.1-0.3 cycle steps at tracking
            events) is still known to that precision, and the 30-cycle tie cuts the arc there. On the real ucr
            drive without IMU (float-rtk batch) horizontal p50/p95 0.053/0.070 -> 0.037/0.051 m (lli-only
            0.032/0.046 m), but with the synthesised IMU (float-rtk-ins) p95 0.055 -> 0.075 m and on the
            simulated urban canyon (seed 4, float-rtk-ins) p68 1.23 -> 1.54 m: with the inertial prediction in
            theta, or reflected phases in S that the screen misses, the float estimate carries errors its
            covariance does not hold (7 such ties on that seed, 0.43 cycle median error). Off by default.
        base_offset_min_el_deg, base_offset_min_cn0_dbhz: the usual rover-base C/N0 difference of
            ``nlos_base_drop_db`` is the median over channels at or above this elevation [deg] and rover C/N0
            [dB-Hz] (the estimators' masks), when at least 4 are; else over all. None: no restriction. Below-mask channels in a canyon are mostly reflections: at the start of the
            simulated urban canyon (seed 0) the median over all 24 tracked channels was 10.4 dB, where direct
            signals differ by ~1 dB.
        delayed_repair_s: multi-epoch (delayed) repair of a steady-reflection slip left float [s]: the slip is
            kept pending for this long and decided from the window of its channel's steady intervals before
            and after it (see :meth:`CycleSlipDetector._delayed_decide`); the decisions returned by
            :meth:`CycleSlipDetector.process` are unchanged, the repairs are reported in
            :attr:`CycleSlipDetector.delayed_repairs`. On the simulated urban canyon (seeds 0-4, aided, 10 s)
            it repaired 23/28/17/9/20 more of the detected slips (>= 5 slip-free) exactly (unaided 21/11/9/9/26),
            with no wrong integer in any campaign (suburban seeds 0-2: none); all on reflected channels. 0: off.
    """

    method: str = "csdr"
    pfa_step1: float = 0.003
    margin_cycles: float = 1.0
    pfa_step2: float = 0.2
    min_s_size: int = 5
    tight_sigma2_cyc2: float = 1e-8
    float_sigma2_cyc2: float = 900.0
    inertial_aiding: bool = True
    integer_repair: bool = True
    phase_sigma_m: float = 0.005
    doppler_sigma_mps: float = 0.1
    los_jerk_sigma_mps3: float = 1.0
    weighting: str = "cn0"
    elevation_mask_deg: float = 0.0
    max_gap_s: float = 5.0
    repair_max_sigma_cyc: float = 0.15
    repair_min_success_rate: float = 0.999
    repair_pfa: float = 0.001
    allow_half_cycle: bool = True
    max_exclusions: int = 12
    max_wtest_correlation: float = 0.9
    pfa_step2_recover: float | None = 0.001
    clock_drift_rw_mps: float = 0.2
    max_cn0_jump_db: float | None = None
    max_mdb_cycles: float = 2.0
    repair_variance_window: int = 60
    repair_variance_bounds: tuple[float, float] = (0.1, 4.0)
    nonint_hold_s: float = 0.0
    detection_variance_factor: bool = False
    repair_value_pfa: float = 0.001
    nlos_cn0_drop_db: float | None = 6.0
    nlos_envelope_drop_db: float | None = 10.0
    nlos_base_drop_db: float | None = 8.0
    cn0_ref_decay_dbps: float = 0.02
    suspect_in_s: bool = False
    prior_block_test: bool = True
    nlos_steady_cn0_db: float | None = 1.0
    nlos_steady_witnesses: int = 2
    nlos_steady_still_m: float | None = 0.05
    base_offset_min_el_deg: float | None = None
    base_offset_min_cn0_dbhz: float | None = None
    delayed_repair_s: float = 0.0
    float_tie_from_estimate: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"unknown method {self.method!r}, expected one of {METHODS}",
                              section="cycle_slip", key="method")
        for key in ("pfa_step1", "pfa_step2", "repair_pfa"):
            v = getattr(self, key)
            if not 0.0 < v < 1.0:
                raise ConfigError(f"must be in (0, 1), got {v}", section="cycle_slip", key=key)
        if not 0.0 < self.repair_min_success_rate < 1.0:
            raise ConfigError(f"must be in (0, 1), got {self.repair_min_success_rate}",
                              section="cycle_slip", key="repair_min_success_rate")
        for key in ("phase_sigma_m", "doppler_sigma_mps", "max_gap_s", "tight_sigma2_cyc2",
                    "float_sigma2_cyc2", "repair_max_sigma_cyc"):
            v = getattr(self, key)
            if not v > 0.0:
                raise ConfigError(f"must be > 0, got {v}", section="cycle_slip", key=key)
        if self.margin_cycles < 0 or self.los_jerk_sigma_mps3 < 0:
            raise ConfigError("margins must be >= 0", section="cycle_slip")
        if self.weighting not in ("cn0", "elevation", "none"):
            raise ConfigError(f"unknown weighting {self.weighting!r}, expected cn0, elevation or none",
                              section="cycle_slip", key="weighting")
        if self.min_s_size < 1:
            raise ConfigError(f"must be >= 1, got {self.min_s_size}", section="cycle_slip", key="min_s_size")
        if self.pfa_step2_recover is not None and not 0.0 < self.pfa_step2_recover < 1.0:
            raise ConfigError(f"must be in (0, 1), got {self.pfa_step2_recover}", section="cycle_slip",
                              key="pfa_step2_recover")
        if not 0.0 < self.repair_value_pfa < 1.0:
            raise ConfigError(f"must be in (0, 1), got {self.repair_value_pfa}", section="cycle_slip",
                              key="repair_value_pfa")
        lo, hi = self.repair_variance_bounds
        if not 0.0 < lo <= hi:
            raise ConfigError(f"expected 0 < low <= high, got {self.repair_variance_bounds}", section="cycle_slip",
                              key="repair_variance_bounds")
        for key in ("nlos_cn0_drop_db", "nlos_envelope_drop_db", "nlos_base_drop_db", "nlos_steady_cn0_db",
                    "nlos_steady_still_m"):
            value = getattr(self, key)
            if value is not None and not value > 0.0:
                raise ConfigError(f"must be > 0 (or absent), got {value}", section="cycle_slip", key=key)
        if self.cn0_ref_decay_dbps < 0:
            raise ConfigError(f"must be >= 0, got {self.cn0_ref_decay_dbps}", section="cycle_slip",
                              key="cn0_ref_decay_dbps")
        if self.nlos_steady_witnesses < 1:
            raise ConfigError(f"must be >= 1, got {self.nlos_steady_witnesses}", section="cycle_slip",
                              key="nlos_steady_witnesses")
        if not self.delayed_repair_s >= 0.0:
            raise ConfigError(f"must be >= 0, got {self.delayed_repair_s}", section="cycle_slip",
                              key="delayed_repair_s")
        if self.repair_variance_window < 0 or self.nonint_hold_s < 0:
            raise ConfigError("repair_variance_window and nonint_hold_s must be >= 0", section="cycle_slip")


_FIRST, _SECOND = itemgetter(0), itemgetter(1)


def _median(x: np.ndarray) -> float:
    """``float(np.median(x))`` of a small 1-D float array, without numpy's per-call overhead.

    The same value bit for bit: the middle element, or ``(a + b) / 2`` of the two middle ones (numpy's
    ``mean`` of two), NaN when any element is NaN (numpy's NaN check); a zero result is numpy's own (the
    sign of a zero depends on its partition's order). Called ~7 times an epoch.
    """
    v = x.tolist()
    n = len(v)
    if n == 0 or any(c != c for c in v):
        return float(np.median(x))
    v.sort()
    m = n // 2
    r = v[m] if n % 2 else (v[m - 1] + v[m]) / 2.0
    # which of equal -0.0 / 0.0 numpy's partition puts in the middle is its own business
    return float(np.median(x)) if r == 0.0 else r


def _flatnz(a) -> np.ndarray:
    """``np.flatnonzero(a)`` (which is ``np.nonzero(np.ravel(a))[0]``) without its dispatch overhead."""
    return np.asarray(a).ravel().nonzero()[0]


def _cross_rows(u: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``np.cross(u[None, :], e)`` for a 3-vector and (m, 3) rows: numpy's own products and differences in
    the same order (no fused multiply-add), into the same C-ordered (m, 3) array, without its setup."""
    cp = np.empty(e.shape)
    e0, e1, e2 = e[:, 0], e[:, 1], e[:, 2]
    cp[:, 0] = u[1] * e2 - u[2] * e1
    cp[:, 1] = u[2] * e0 - u[0] * e2
    cp[:, 2] = u[0] * e1 - u[1] * e0
    return cp


def _with_ones(u: np.ndarray) -> np.ndarray:
    """``np.hstack([u, np.ones((m, 1))])`` of an (m, 3) array, without hstack's list handling."""
    out = np.empty((u.shape[0], 4))
    out[:, :3] = u
    out[:, 3] = 1.0
    return out


def _vnorm(v: np.ndarray) -> float:
    """``np.linalg.norm`` of one 1-D float vector: numpy computes exactly ``sqrt(v.dot(v))``."""
    return math.sqrt(v.dot(v))


def _rownorm(d: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(d, axis=1)`` of a real 2-D array (numpy: ``sqrt(add.reduce(d * d, axis=1))``)."""
    return np.sqrt(np.add.reduce(d * d, axis=1))


@lru_cache(maxsize=256)
def _chi2_thr(dof: int, pfa: float) -> float:
    return float(_st.chi2.isf(pfa, dof))


@lru_cache(maxsize=16)
def _norm_thr(pfa: float) -> float:
    return float(_st.norm.isf(pfa / 2.0))


def _phi(x: np.ndarray) -> np.ndarray:
    return _ndtr(x)


def bootstrap_fix(a: np.ndarray, q: np.ndarray, grid: np.ndarray, max_sigma: float, min_success: float,
                  pfa: float, allowed: np.ndarray | None = None,
                  rejected: np.ndarray | None = None,
                  value_pfa: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Integer bootstrapping of float values with a success-rate bound and a residual test.

    Sequential conditional rounding, always fixing next the value with the smallest CONDITIONAL
    standard deviation (given the values already fixed): a slip poorly known on its own becomes precise
    once the others are fixed, because they share the displacement/clock estimate. A value whose own
    conditional residual fails the test at ``pfa`` (a non-integer jump, e.g. a reflection's path change)
    is left float and not used to condition the others; the fixed set must then pass the joint residual
    test, else nothing is fixed. (Without the per-value test, one non-integer value in an epoch left every
    precise slip of that epoch float.)

    Args:
        a: float estimates (m,) [cycles].
        q: their covariance (m, m) [cycle^2].
        grid: step of each value's grid (1 for integers, 0.5 for half cycles) (m,).
        max_sigma: a value whose conditional standard deviation is larger is not fixed [grid steps].
        min_success: required bootstrapping success rate of the fixed subset.
        pfa: false-alarm rate of the chi-square test on the fixed residual.
        allowed: values that may be fixed (default all).
        rejected: optional boolean output array (m,), set where a value failed its own residual test
            (precise enough to be tested, yet not near a grid point: a non-integer jump).
        value_pfa: false-alarm rate of that per-value test (default ``pfa``).

    Returns:
        ``(fixed, z, success_rate)``: boolean mask of the fixed values, the fixed values (meaningful
        where ``fixed``), and the bootstrapping success rate of the fixed subset (1 when none).
    """
    m = a.size
    fixed = np.zeros(m, bool)
    z = np.zeros(m)
    if m == 0:
        return fixed, z, 1.0
    cu = a / grid
    cq = q / np.outer(grid, grid)
    rem = np.ones(m, bool) if allowed is None else np.asarray(allowed, bool).copy()
    p_cum = 1.0
    q_fix = 0.0
    zu = np.zeros(m)
    order = []
    for _ in range(m):
        dq = np.where(rem, np.diag(cq), np.inf)
        j = int(np.argmin(dq))
        var_j = dq[j]
        if not var_j > 0.0 or var_j >= max_sigma**2:
            break
        sd_j = math.sqrt(var_j)
        p_next = p_cum * (2.0 * float(_ndtr(0.5 / sd_j)) - 1.0)
        if p_next < min_success:
            break
        zj = np.round(cu[j])
        if (cu[j] - zj) ** 2 / var_j > _chi2_thr(1, value_pfa if value_pfa is not None else pfa):
            rem[j] = False
            if rejected is not None:
                rejected[j] = True
            continue
        p_cum = p_next
        zu[j] = zj
        q_fix += (cu[j] - zu[j]) ** 2 / var_j
        g = cq[:, j] / var_j
        cu = cu - g * (cu[j] - zu[j])
        cq = cq - np.outer(g, cq[j, :])
        rem[j] = False
        order.append(j)
    if not order or q_fix > _chi2_thr(len(order), pfa):
        return fixed, z, 1.0
    idx = np.array(order)
    fixed[idx] = True
    z[idx] = zu[idx] * grid[idx]
    return fixed, z, p_cum


def _wls(a: np.ndarray, y: np.ndarray):
    """Whitened least squares: estimate, covariance, whitened residuals, leverages (or None if singular)."""
    n_ = a.T @ a
    try:
        c = np.linalg.inv(n_)
    except np.linalg.LinAlgError:
        return None
    if not np.isfinite(c).all() or _cond2(n_) > 1e12:
        return None
    x = c @ (a.T @ y)
    v = y - a @ x
    lev = np.einsum("ij,jk,ik->i", a, c, a)
    return x, c, v, lev


def _cond2(n_: np.ndarray) -> float:
    """``np.linalg.cond(n_)`` of a square matrix (its 2-norm branch: the ratio of the extreme singular
    values, a NaN ratio turned into inf unless the matrix has NaN) without the wrapper's overhead."""
    s = np.linalg.svd(n_, compute_uv=False)
    with np.errstate(all="ignore"):
        r = s[0] / s[-1]
    if r != r:
        return math.nan if np.isnan(n_).any() else math.inf
    return float(r)


@dataclass
class _Chan:
    """The last observation of one channel on one receiver."""
    idx: int
    t: float
    phase: float
    doppler: float
    sat_pos: np.ndarray
    sat_clk: float
    atmo: float
    lam: float
    cn0: float = math.nan
    lli: int = 0
    suspect: bool = False


@dataclass
class _Side:
    """Per-receiver result arrays for one epoch (aligned with the epoch's channels)."""
    action: np.ndarray
    slip: np.ndarray
    var: np.ndarray
    detected: np.ndarray
    repaired: np.ndarray
    lli: np.ndarray
    precise: np.ndarray | None = None     # float ties with their estimate's variance (float_tie_from_estimate)

    @classmethod
    def new(cls, n: int) -> "_Side":
        # np.full's arrays (int64 and float64 fills) without its Python-level wrapper
        action = np.empty(n, np.int64)
        action.fill(_NEW)
        var = np.empty(n)
        var.fill(np.inf)
        return cls(action, np.zeros(n), var, np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool))


_ZERO4 = np.zeros(4)
_ZERO44 = np.zeros((4, 4))
_ZERO4.flags.writeable = False
_ZERO44.flags.writeable = False


@dataclass
class _Chain:
    """Prefix sums of the per-epoch estimated (dX, ddt) and covariance, to link across short outages."""
    cum: dict = field(default_factory=dict)        # epoch idx -> (sum theta (4,), sum cov (4,4), n_broken)

    def add(self, idx: int, theta, cov) -> None:
        prev = self.cum.get(idx - 1, (np.zeros(4), np.zeros((4, 4)), 0))
        if theta is None:
            self.cum[idx] = (prev[0], prev[1], prev[2] + 1)
        else:
            self.cum[idx] = (prev[0] + theta, prev[1] + cov, prev[2])
        # epochs are added in increasing order, so the dict's first keys are the oldest (no full scan)
        cum = self.cum
        while cum:
            k0 = next(iter(cum))
            if k0 >= idx - 200:
                break
            del cum[k0]

    def between(self, m: int, k_prev: int):
        """Sum of theta over epochs m+1..k_prev, its covariance, or None when broken/unknown."""
        if m == k_prev:
            # the common case (linked to the previous epoch): shared read-only zeros (callers only read or
            # copy them), not two new arrays per channel
            return _ZERO4, _ZERO44
        a, b = self.cum.get(m), self.cum.get(k_prev)
        if a is None or b is None or b[2] != a[2]:
            return None
        return b[0] - a[0], b[1] - a[1]


class CycleSlipDetector:
    """Stateful cycle-slip detector and repairer; one instance per rover(-base) pair, fed epoch by epoch.

    Attributes:
        params: the :class:`CycleSlipParams`.
        stats: running counters: ``epochs``, ``epochs_with_slips``, ``slip_free_sats_per_epoch`` (list),
            ``sat_epochs`` / ``sat_slip_free`` (per satellite), ``case_a``, ``case_b``, ``aided_epochs``,
            ``repair_attempted`` / ``repair_accepted`` (channels), ``base_slips_detected``; with
            ``delayed_repair_s``: ``delayed_pending``, ``delayed_fixed``, ``delayed_rejected`` (of which
            ``delayed_no_witness``: the windowed witness rule did not vouch), ``delayed_cancelled``.
        delayed_repairs: the delayed repairs decided so far (``delayed_repair_s``), one dict each: ``key``
            (sat, band), ``sat``, ``band``, ``t_gps_s`` and ``epoch_index`` of the slip's epoch, ``integer``
            (the single-difference slip: the rover's integer minus the base's slip of that epoch, the value a
            late tie between the two arcs takes), ``rover_integer``, ``float_cyc`` and ``sigma_cyc`` (window
            estimate), ``single_float_cyc`` and ``single_sigma_cyc`` (the epoch's own), ``t_decided_gps_s``,
            ``n_before`` / ``n_after`` (window intervals). :meth:`pop_delayed_repairs` returns the new ones.
    """

    def __init__(self, params: CycleSlipParams | None = None):
        self.params = params or CycleSlipParams()
        self.stats: dict = {"epochs": 0, "epochs_with_slips": 0, "slip_free_sats_per_epoch": [],
                            "sat_epochs": {}, "sat_slip_free": {}, "case_a": 0, "case_b": 0,
                            "aided_epochs": 0, "repair_attempted": 0, "repair_accepted": 0,
                            "base_slips_detected": 0, "rover_slips_detected": 0}
        self._idx = -1
        self._t_prev: float | None = None
        self._x_prev: np.ndarray | None = None
        self._rover: dict[tuple[str, str], _Chan] = {}
        self._base: dict[tuple[str, str], _Chan] = {}
        self._chain = _Chain()
        self._base_chain = _Chain()
        self._t1 = _norm_thr(self.params.pfa_step1)
        w = max(int(self.params.repair_variance_window), 1)
        self._vf_hist = {"rover": deque(maxlen=w), "base": deque(maxlen=w)}
        self._vf_memo: dict = {}     # receiver -> (history, its length, its last record, params, factor)
        self._nonint: dict[tuple[str, str], float] = {}
        self._cn0_ref: dict[tuple[str, str], tuple[float, float]] = {}    # key -> (reference [dB-Hz], t [s])
        self._suspect = np.zeros(0, bool)
        self._cn0_deficit = np.full((3, 0), np.nan)
        self._env = np.full(19, -np.inf)        # C/N0 envelope per 5-degree elevation bin [dB-Hz]
        self._env_t: float | None = None
        self._base_offset: tuple[float, float] | None = None    # (usual base - rover C/N0 [dB], t [s])
        self._dx_last: tuple[int, np.ndarray] | None = None     # (epoch idx, phase-derived displacement [m])
        self._turn_last: tuple[int, float] = (-2, math.inf)      # (epoch idx, heading change [rad])
        pp = self.params
        self._screen = any(v is not None for v in (pp.nlos_cn0_drop_db, pp.nlos_envelope_drop_db,
                                                   pp.nlos_base_drop_db))
        # delayed repair (``delayed_repair_s``): per channel the contiguous good steady intervals, the pending
        # slips, this epoch's interval records and new pendings, and the repairs decided so far
        self._dr_hist: dict[tuple[str, str], list] = {}
        self._dr_pending: list[dict] = []
        self._dr_epoch: dict = {}
        self._dr_epoch_geo: dict | None = None
        self._dr_buf: dict[tuple[str, str], dict] = {}      # key -> {epoch idx: record}, every steady interval
        self._dr_geo: dict[int, dict] = {}                  # epoch idx -> witness-rule inputs (pending slips)
        self._dr_ids: dict[tuple[str, str], int] = {}
        self._dr_new: list[dict] = []
        self.delayed_repairs: list[dict] = []
        self._dr_unread = 0

    # ------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget all arcs (the next epoch starts new arcs everywhere)."""
        self._t_prev = None
        self._x_prev = None
        self._rover.clear()
        self._base.clear()
        self._chain = _Chain()
        self._base_chain = _Chain()
        self._dx_last = None
        self._turn_last = (-2, math.inf)
        if self._dr_pending:
            self.stats["delayed_cancelled"] = self.stats.get("delayed_cancelled", 0) + len(self._dr_pending)
        self._dr_hist.clear()
        self._dr_buf.clear()
        self._dr_geo.clear()
        self._dr_pending = []

    def pop_delayed_repairs(self) -> list[dict]:
        """The delayed repairs decided since the last call (see :attr:`delayed_repairs` for their fields)."""
        new = self.delayed_repairs[self._dr_unread:]
        self._dr_unread = len(self.delayed_repairs)
        return new

    @property
    def reflection_suspects(self) -> np.ndarray:
        """Reflection-screen flags of the epoch last given to :meth:`process`, aligned with its channels (a copy;
        empty before the first epoch). The graph and the EKF inflate the code sigma of these channels
        (``[gnss] nlos_code_sigma_factor``)."""
        return self._suspect.copy()

    def reflection_suspects_with_margin(self, margin_db: float) -> np.ndarray:
        """The last epoch's reflection suspects with every screen threshold lowered by ``margin_db`` [dB].

        For uses where a false alarm costs less than for the integer decisions (down-weighting a code): the
        flags of :attr:`reflection_suspects` or'ed with the three rules at ``nlos_*_drop_db - margin_db``
        (a rule that is off stays off).
        """
        sus = self._suspect.copy()
        dfc = self._cn0_deficit
        if margin_db <= 0.0 or dfc.shape[1] != sus.size:
            return sus
        p = self.params
        for row, thr in enumerate((p.nlos_cn0_drop_db, p.nlos_envelope_drop_db, p.nlos_base_drop_db)):
            if thr is not None:
                lim = thr - margin_db
                # NaN (no reference) compares False, as nan_to_num's -inf did; +-inf compare as nan_to_num's
                # +-max float against a finite limit (np.nan_to_num costs ~9 us a call)
                sus |= (dfc[row] > lim) if -1e300 < lim < 1e300 else (np.nan_to_num(dfc[row], nan=-np.inf) > lim)
        return sus

    def variance_factor(self, receiver: str = "rover") -> float:
        """A-posteriori variance factor of the phase model used for the repair (1 until enough data).

        Pooled over the last ``repair_variance_window`` confirmed S sets of ``receiver``: the sum of their
        squared whitened residuals over the sum of their redundancies (the S sets passed the chi-square
        test, so gross outliers are out; the moderate tails are in). The a-priori phase sigma is deliberately
        conservative for detection (5 mm; measured on ucr: 2 mm time-differenced at 45 dB-Hz, simulated
        campaigns 2.8 mm), which made the float slips look 2-3 times less precise than they are and left
        most of them float.
        """
        p = self.params
        h = self._vf_hist[receiver]
        if p.repair_variance_window <= 0 or len(h) < 10:
            return 1.0
        # asked several times an epoch between two records: the sums only change with the history
        memo = self._vf_memo.get(receiver)
        if memo is not None and memo[0] is h and memo[1] == len(h) and memo[2] is h[-1] and memo[3] is p:
            return memo[4]
        # the same left-to-right sums as over generators, without their frames
        chi = sum(map(_FIRST, h))
        dof = sum(map(_SECOND, h))
        lo, hi = p.repair_variance_bounds
        out = float(np.clip(chi / dof, lo, hi)) if dof > 0 else 1.0
        self._vf_memo[receiver] = (h, len(h), h[-1], p, out)
        return out

    def _record_variance(self, receiver: str, v: np.ndarray, dof: float) -> None:
        if dof >= 1 and np.isfinite(v).all():
            self._vf_hist[receiver].append((float(v @ v), float(dof)))

    def cs_free_rate(self) -> dict[str, float]:
        """Share of each satellite's epochs on which it was slip-free (the paper's Tables 4-5)."""
        n = self.stats["sat_epochs"]
        return {s: self.stats["sat_slip_free"].get(s, 0) / n[s] for s in sorted(n) if n[s] > 0}

    def process(self, epoch: GnssEpoch, prediction: MotionPrediction | None = None,
                rover_pos_ecef_m: np.ndarray | None = None) -> dict[tuple[str, str], SlipDecision]:
        """Decide, for each channel, how its single-difference ambiguity continues at this epoch.

        Args:
            epoch: the paired epoch (rover, and base when ``epoch.has_base``).
            prediction: inertial/filter prediction of the rover displacement (and clock change) since the
                previous epoch given to this detector; used when ``params.inertial_aiding``.
            rover_pos_ecef_m: best current rover antenna position [m]; when None a code solution is used.

        Returns:
            ``{(sat, band): SlipDecision}`` for every channel with rover phase (and base phase when the
            epoch has a base). ``ARC_NEW`` decisions carry ``slip_cycles=0`` and ``sigma2_cyc2=inf`` (no
            tie); ``ARC_CONTINUE`` ties carry the summed rover and base variances (2e-8 by default).
            A gap longer than ``max_gap_s`` or a power-failure epoch flag starts new arcs everywhere.
        """
        p = self.params
        t = float(epoch.t_gps_s)
        n = epoch.n
        if (self._t_prev is not None and not (0.0 < t - self._t_prev <= p.max_gap_s)) or epoch.flag == 1:
            self.reset()
        self._idx += 1
        k = self._idx
        keys = list(zip(epoch.sats, [str(b) for b in epoch.bands]))
        self._keys_memo = (epoch, keys)      # the rover side and the state update use the same list
        phase = np.asarray(epoch.phase_cyc, float)
        lli = np.asarray(epoch.lli, int) if epoch.lli is not None else np.zeros(n, int)
        lam = np.asarray(epoch.wavelength_m, float)
        out_mask = np.isfinite(phase) & np.isfinite(lam)
        has_base = epoch.has_base and epoch.base_phase_cyc is not None
        if has_base:
            out_mask &= np.isfinite(np.asarray(epoch.base_phase_cyc, float))

        x_now = self._rover_position(epoch, rover_pos_ecef_m)
        self._suspect = self._reflection_suspects(epoch, keys, t)
        dr_on = p.delayed_repair_s > 0.0 and p.method == "csdr" and p.integer_repair
        if dr_on:
            self._dr_epoch = {}
            self._dr_epoch_geo = None
            self._dr_new = []
        rover = self._process_rover(epoch, k, t, phase, lli, lam, prediction, x_now)
        if has_base:
            base = self._process_base(epoch, k, lam)
        else:
            base = None
        decisions = self._combine(keys, out_mask, rover, base)
        if dr_on:
            self._delayed_step(k, t, keys, decisions, base)
        self._update_state(epoch, k, t, phase, lam, x_now, has_base, lli)
        self._update_stats(keys, decisions)
        self._t_prev = t
        return decisions

    # ------------------------------------------------------------------------------------------------
    def _reflection_suspects(self, epoch: GnssEpoch, keys, t: float) -> np.ndarray:
        """Rover channels suspected of reflected reception from their C/N0; updates the references.

        A channel is suspect when its C/N0 lies ``nlos_cn0_drop_db`` below the decayed leaky maximum of the
        same (satellite, band). The reference outlives the arc (a loss of lock in a canyon is often followed
        by re-acquisition of the reflection) and is forgotten 600 s after the channel was last seen.
        """
        p = self.params
        n = epoch.n
        sus = np.zeros(n, bool)
        # what each rule measured (own maximum, envelope, base difference beyond the usual) [dB], for
        # reflection_suspects_with_margin; NaN where a rule had no reference
        deficit = self._cn0_deficit = np.full((3, n), np.nan)
        if not self._screen or epoch.cn0_dbhz is None:
            return sus
        cn0 = np.asarray(epoch.cn0_dbhz, float).tolist()
        ref = self._cn0_ref
        drop = p.nlos_cn0_drop_db if p.nlos_cn0_drop_db is not None else math.inf
        decay = p.cn0_ref_decay_dbps
        for i in range(n):
            c = cn0[i]
            if not math.isfinite(c):
                continue
            got = ref.get(keys[i])
            r = c if got is None else max(c, got[0] - decay * max(t - got[1], 0.0))
            sus[i] = c < r - drop
            if got is not None:
                deficit[0, i] = r - c
            ref[keys[i]] = (r, t)
        if len(ref) > 4 * max(n, 1):
            for k in [k for k, (_, tr) in ref.items() if t - tr > 600.0]:
                del ref[k]
        if p.nlos_envelope_drop_db is not None:
            c = np.asarray(epoch.cn0_dbhz, float)
            el = np.asarray(epoch.el_rad, float)
            ok = np.isfinite(c) & np.isfinite(el)
            if self._env_t is not None:
                self._env -= decay * max(t - self._env_t, 0.0)
            self._env_t = t
            env = self._env
            b = np.minimum(np.maximum((np.degrees(np.where(ok, el, 0.0)) / 5.0).astype(int), 0), env.size - 1)
            # direct C/N0 grows with elevation (antenna gain): a lower bin bounds a bin from below, a higher one
            # from above less 2 dB per bin
            up = np.max(env[None, :] + _ENV_SLOPE, axis=1)
            near = np.maximum(np.maximum.accumulate(env), up)
            sus |= ok & (c < near[b] - p.nlos_envelope_drop_db)
            deficit[1] = np.where(ok & np.isfinite(near[b]), near[b] - c, np.nan)
            if ok.any():
                np.maximum.at(env, b[ok], c[ok])
        if p.nlos_base_drop_db is not None and epoch.base_cn0_dbhz is not None:
            d = np.asarray(epoch.base_cn0_dbhz, float) - np.asarray(epoch.cn0_dbhz, float)
            ok = np.isfinite(d)
            # the usual difference of direct signals: the median over the channels not already suspected
            # (reflections only make the difference larger; in a canyon they may be most channels)
            ref_ok = ok & ~sus
            if p.base_offset_min_cn0_dbhz is not None or p.base_offset_min_el_deg is not None:
                strong = ref_ok.copy()
                if p.base_offset_min_cn0_dbhz is not None:
                    strong &= np.asarray(epoch.cn0_dbhz, float) >= p.base_offset_min_cn0_dbhz
                if p.base_offset_min_el_deg is not None:
                    strong &= np.asarray(epoch.el_rad, float) >= math.radians(p.base_offset_min_el_deg)
                if strong.sum() >= 4:
                    ref_ok = strong
            if ref_ok.sum() >= 4:
                q = _median(d[ref_ok])
                # a leaky minimum: unrecognised reflections only raise the median, so the lowest recent value
                # is the direct-signal difference (rising at the C/N0 references' decay rate)
                off = q if self._base_offset is None else min(
                    q, self._base_offset[0] + decay * max(t - self._base_offset[1], 0.0))
                self._base_offset = (off, t)
            if self._base_offset is not None:
                sus |= ok & (d > self._base_offset[0] + p.nlos_base_drop_db)
                deficit[2] = np.where(ok, d - self._base_offset[0], np.nan)
        return sus

    def _epoch_keys(self, epoch: GnssEpoch) -> list:
        """``(sat, band)`` of each channel of ``epoch`` (the list :meth:`process` made for it, when it did)."""
        memo = getattr(self, "_keys_memo", None)
        if memo is not None and memo[0] is epoch:
            return memo[1]
        return list(zip(epoch.sats, [str(b) for b in epoch.bands]))

    def _rover_position(self, epoch: GnssEpoch, given) -> np.ndarray | None:
        if given is not None:
            x = np.asarray(given, float).reshape(3)
            if np.isfinite(x).all():
                return x
        return code_position(epoch, self._x_prev)

    def _noise_scale(self, el: np.ndarray, cn0) -> np.ndarray:
        """Per-channel noise scale of phase and Doppler (1 at 45 dB-Hz / zenith)."""
        p = self.params
        if p.weighting == "none":
            return np.ones(el.shape)
        if p.weighting == "cn0" and cn0 is not None:
            c = np.asarray(cn0, float)
            by_cn0 = 10.0 ** (-(np.minimum(np.maximum(c, 15.0), 60.0) - 45.0) / 20.0)
            if c.shape == np.shape(el) and np.isfinite(c).all():
                # every channel takes its C/N0 scale (np.where's pick): the elevation scale is not needed
                return by_cn0
        s = np.sin(np.maximum(np.where(np.isfinite(el), el, 0.5), math.radians(5.0)))
        sc = np.sqrt(0.5 + 0.5 / s**2)
        if p.weighting == "cn0" and cn0 is not None:
            sc = np.where(np.isfinite(c), by_cn0, sc)
        return sc

    def _links(self, store: dict, keys_idx: np.ndarray, keys, t: float, lam: np.ndarray, sat_pos: np.ndarray):
        """Channels linkable to a previous observation: mask and the list of previous records.

        ``lli-only`` needs no geometry: a channel without a satellite position (e.g. unhealthy, so
        the base side has none) is still linked; the other methods need the position to test it.
        """
        p = self.params
        need_pos = p.method != "lli-only"
        n = len(keys)
        ok = np.zeros(n, bool)
        prev: list[_Chan | None] = [None] * n
        pos_ok = np.isfinite(sat_pos).all(axis=1).tolist() if need_pos else [True] * n
        lam_l = lam.tolist()
        for i in keys_idx.tolist():
            c = store.get(keys[i])
            if c is None or not pos_ok[i] or not (0.0 < t - c.t <= p.max_gap_s) or abs(c.lam - lam_l[i]) > 1e-9 * lam_l[i]:
                continue
            ok[i] = True
            prev[i] = c
        return ok, prev

    def _process_rover(self, epoch, k, t, phase, lli, lam, prediction, x_now) -> _Side:
        p = self.params
        n = epoch.n
        side = _Side.new(n)
        keys = self._epoch_keys(epoch)
        sat_pos = np.asarray(epoch.sat_pos_ecef_m, float)
        have = _flatnz(np.isfinite(phase) & np.isfinite(lam))
        link, prev = self._links(self._rover, have, keys, t, lam, sat_pos)
        side.lli, lli_half = _lli_flags(lli, link, prev)

        if p.method == "lli-only":
            side.action[link & ~side.lli] = _CONT
            side.var[link & ~side.lli] = p.tight_sigma2_cyc2
            side.slip[:] = 0.0
            side.detected[link & side.lli] = True
            self._chain.add(k, None, None)
            return side

        idx_prev = k - 1
        geo_ok = self._x_prev is not None
        chain = []
        for i in _flatnz(link).tolist():
            ch = self._chain.between(prev[i].idx, idx_prev) if geo_ok else None
            if ch is None:
                link[i] = False
            chain.append(ch)
        chain = [c for c in chain if c is not None]
        L = _flatnz(link)
        if L.size == 0:
            self._chain.add(k, None, None)
            return side

        # ---- between-epoch rows, geometry-corrected (delta-rho_corr)
        x_prev = self._x_prev
        if prediction is not None and p.inertial_aiding:
            dx0 = np.asarray(prediction.delta_pos_ecef_m, float).reshape(3)
        elif x_now is not None:
            dx0 = x_now - x_prev
        else:
            dx0 = np.zeros(3)
        if not np.isfinite(dx0).all() or _vnorm(dx0) > 500.0 * (t - self._t_prev):
            dx0 = np.zeros(3)
        x_lin = x_prev + dx0
        pr = [prev[i] for i in L.tolist()]
        s_k = sat_pos[L]
        s_r = np.array([c.sat_pos for c in pr])
        # the previous records' scalars in one pass (one list per field, several times over, cost more)
        pr_clk, pr_atmo, pr_t, pr_phase, pr_dop, pr_cn0, pr_sus, pr_idx = np.array(
            [(c.sat_clk, c.atmo, c.t, c.phase, c.doppler, c.cn0, c.suspect, c.idx) for c in pr], float).T
        pr_sus = pr_sus != 0.0
        if all(c[0] is _ZERO4 for c in chain):
            # every channel linked to the previous epoch (the usual case): the same +0.0 arrays, unstacked
            chain_th, chain_cov = np.zeros((L.size, 4)), np.zeros((L.size, 4, 4))
        else:
            chain_th = np.array([c[0] for c in chain])
            chain_cov = np.array([c[1] for c in chain])
        d = s_k - x_lin
        rho_lin = _rownorm(d)
        e = d / rho_lin[:, None]
        x_ref = x_prev - chain_th[:, :3]
        rho_ref = _rownorm(s_r - x_ref)
        geo = rho_lin + e @ dx0 - rho_ref
        sat_clk = _nz(epoch.sat_clk_s)[L]
        atmo = _tropo_mapped(s_k, x_lin)
        corr = geo - C_MPS * (sat_clk - pr_clk) + _nz(atmo - pr_atmo)
        corr = corr + chain_th[:, 3]
        lam_l = lam[L]
        dt_i = t - pr_t
        h = _with_ones(-e)
        h_ref = _with_ones(-(s_r - x_ref) / rho_ref[:, None])
        chain_var = np.einsum("ij,ijk,ik->i", h_ref, chain_cov, h_ref)
        y_phi = lam_l * (phase[L] - pr_phase) - corr
        el = np.asarray(epoch.el_rad, float)[L]
        scale = self._noise_scale(el, None if epoch.cn0_dbhz is None else np.asarray(epoch.cn0_dbhz, float)[L])
        sig_phi = p.phase_sigma_m * scale
        vf_det = self.variance_factor("rover") if p.detection_variance_factor else 1.0
        var_phi = 2.0 * sig_phi**2 * vf_det + chain_var
        dop_k = np.asarray(epoch.doppler_hz, float)[L]
        dop_r = pr_dop
        y_dop = -lam_l * 0.5 * (dop_k + dop_r) * dt_i - corr
        var_dop = 0.5 * (p.doppler_sigma_mps * scale * dt_i) ** 2 + (p.los_jerk_sigma_mps3 * dt_i**3 / 12.0) ** 2 + chain_var
        has_dop = np.isfinite(y_dop)

        # ---- step 1: Doppler-predicted phase test, common clock jump estimated jointly
        forced = side.lli[L].copy()
        # a sudden C/N0 change marks a new propagation path (blockage, reflection): its phase may jump by
        # any amount, so it is treated like an LLI and never integer-fixed
        cn0_now = np.full(L.size, np.nan) if epoch.cn0_dbhz is None else np.asarray(epoch.cn0_dbhz, float)[L]
        cn0_jump = (np.abs(cn0_now - pr_cn0) > p.max_cn0_jump_db
                    if p.max_cn0_jump_db is not None else np.zeros(L.size, bool))
        forced |= cn0_jump
        self.stats["cn0_jumps"] = self.stats.get("cn0_jumps", 0) + int(cn0_jump.sum())
        # a possible reflection at either end of the interval: a jump there may be the excess path's, so it
        # is never integer-fixed (a wrong tight tie is what broke the suburban seed-1 fixed-lag run)
        no_fix = cn0_jump.copy()
        if self._screen:
            sus_now = self._suspect[L] if self._suspect.size == n else np.zeros(L.size, bool)
            no_fix |= sus_now | pr_sus
            if p.nlos_cn0_drop_db is not None:
                no_fix |= np.abs(cn0_now - pr_cn0) > p.nlos_cn0_drop_db
        steady = np.zeros(L.size, bool)
        if self._screen and p.nlos_steady_cn0_db is not None and not p.suspect_in_s:
            # suspected at both ends of a one-epoch interval with the same C/N0: inside one reflection (an LLI
            # is the tracking loop's event, not the path's: it does not end the reflection)
            steady = (sus_now & pr_sus & ~cn0_jump
                      & (np.abs(cn0_now - pr_cn0) <= p.nlos_steady_cn0_db)
                      & (pr_idx == k - 1))

        diff = y_phi - y_dop
        var_t = 2.0 * sig_phi**2 + var_dop - chain_var
        use = has_dop & ~forced
        thr1 = self._t1 * np.sqrt(var_t) + p.margin_cycles * lam_l
        c_jump = _consensus_offset(diff[use], thr1[use])
        stat1 = np.where(has_dop, np.abs(diff - c_jump) / np.sqrt(var_t), 0.0)
        pass1 = ~has_dop | (np.abs(diff - c_jump) <= thr1)

        if p.method == "reset":
            ok = pass1 & ~forced
            side.action[L[ok]] = _CONT
            side.var[L[ok]] = p.tight_sigma2_cyc2
            side.detected[L[~ok]] = True
            self._chain.add(k, None, None)
            return side

        # ---- inertial prediction rows (whitened)
        pri_a, pri_y = _prior_rows(prediction) if (prediction is not None and p.inertial_aiding) else (None, None)
        if pri_a is not None:
            self.stats["aided_epochs"] += 1
        n_pri = 0 if pri_a is None else pri_a.shape[0]

        masked = el < math.radians(p.elevation_mask_deg)
        eligible_all = ~forced & ~masked
        passes = [eligible_all]
        if not p.suspect_in_s and (eligible_all & no_fix).any():
            # S from unsuspected channels first; when they cannot confirm it (in a canyon nearly every channel
            # may be suspect), from all, and then nothing of this epoch is integer-fixed (theta may carry a
            # reflection's excess path) - slip-free continuation only, instead of a float tie everywhere
            passes = [eligible_all & ~no_fix, eligible_all]
        # ---- step 2: WLS on S and chi-square confirmation with data snooping. With a prediction that
        # conflicts with the phases (a poor filter prediction: on the real ucr drive one epoch in 600 left
        # the graph's constant-acceleration prediction off by more than 3 sigma and sent all 13 channels to a float
        # tie), S is searched again without it before giving up (case b).
        w_phi = 1.0 / np.sqrt(var_phi)
        attempts = (True, False) if pri_a is not None else (False,)
        got = None
        snooped: list[int] = []
        for n_pass, eligible in enumerate(passes):
            in_s0 = pass1 & eligible
            for use_prior in attempts:
                n_pri_a = n_pri if use_prior else 0
                in_s = in_s0.copy()
                # the paper's 5 = 4 unknowns + 1 redundancy; prediction rows supply part of it, and augmenting
                # with step-1 failures (likely slipped) only makes the confirmation harder
                s_target = max(1, p.min_s_size - n_pri_a)
                if in_s.sum() < s_target:
                    extra = _flatnz(eligible & ~in_s)
                    extra = extra[np.argsort(stat1[extra], kind="stable")][: s_target - int(in_s.sum())]
                    in_s[extra] = True
                block = p.prior_block_test and use_prior
                in_s_keep = in_s.copy()
                got, snooped = self._step2(in_s, use_prior, h, y_phi, var_phi, w_phi, pri_a, pri_y, lam_l, L,
                                           stat1, block_test=block)
                prior_outlier = self._prior_outlier
                if prior_outlier:
                    # the prediction, not a phase, is the outlier: S without it. When S holds suspected
                    # reflections (the second pass), a common excess-path change (a wall step) fits a free
                    # displacement as well as a wrong prediction does; only the unsuspected phases (no excess
                    # path, each passed its own Doppler test) tell them apart: the prediction is dropped there only
                    # when one of them conflicts with it (S with the prediction leaves it out) and the phase-only S
                    # keeps every one of them. When the phase-only S cannot be confirmed, the paper's snooping
                    # with the prediction stands.
                    prior_outlier = False
                    sus = len(passes) == 2 and n_pass == 1
                    in_p = in_s_keep.copy()
                    got_p, sn_p = self._step2(in_p, True, h, y_phi, var_phi, w_phi, pri_a, pri_y, lam_l, L, stat1)
                    wit = _flatnz(eligible_all & ~no_fix & pass1)
                    got_a = None
                    if not sus or (wit.size > 0 and (got_p is None or not np.isin(wit, got_p[0]).all())):
                        in_a = in_s0.copy()
                        if in_a.sum() < p.min_s_size:
                            extra = _flatnz(eligible & ~in_a)
                            extra = extra[np.argsort(stat1[extra], kind="stable")][: p.min_s_size - int(in_a.sum())]
                            in_a[extra] = True
                        got_a, sn_a = self._step2(in_a, False, h, y_phi, var_phi, w_phi, pri_a, pri_y, lam_l, L,
                                                  stat1)
                    if got_a is not None and (not sus or np.isin(wit, got_a[0]).all()):
                        got, snooped, in_s = got_a, sn_a, in_a
                        use_prior = False
                        self.stats["prior_block_dropped"] = self.stats.get("prior_block_dropped", 0) + 1
                        self.stats["s_without_prediction"] = self.stats.get("s_without_prediction", 0) + 1
                        break
                    got, snooped, in_s = got_p, sn_p, in_p
                if got is None and use_prior and not prior_outlier:
                    got = self._prediction_anchored_s(prediction, y_phi, var_phi, e, eligible, lam_l,
                                                      self._solver(h, y_phi, w_phi, pri_a, pri_y, True))
                if got is not None:
                    if not use_prior and pri_a is not None:
                        self.stats["s_without_prediction"] = self.stats.get("s_without_prediction", 0) + 1
                    break
            if got is not None:
                if n_pass == 1:
                    self.stats["s_with_suspects"] = self.stats.get("s_with_suspects", 0) + 1
                    no_fix[:] = True
                break
        if got is None:
            use_prior = pri_a is not None
        confirmed = got is not None
        if confirmed:
            in_s[:] = False
            in_s[got[0]] = True
            sol = got[1]

        # ---- step 3: slip estimation
        if confirmed:
            theta, c_theta = sol[0], sol[1]
            est = _flatnz(~in_s)
            a_e, q_e = self._slip_floats(est, y_phi, var_phi, h, theta, c_theta, lam_l)
            # redundancy of the phase rows only (the prediction rows' residuals are not phase noise)
            n_s = int(in_s.sum())
            self._record_variance("rover", sol[2][:n_s] * math.sqrt(vf_det), float(np.sum(1.0 - sol[3][:n_s])))
            q_fix = q_e * (self.variance_factor("rover") / vf_det)
            allow = ~no_fix[est]
            # the float tie carries the measured jump a_e (not a_fix: the excess-path change stays in the phase)
            q_tie = q_fix if p.float_tie_from_estimate else None
            tie_ok = allow.copy()
            a_fix = a_e
            turning = self._track_heading(theta[:3], x_lin, k)
            if n_pass == 0 and steady.any():
                ok_st, d_st, v_st = self._steady_reflection(steady[est], a_e, q_fix, e[est], lam_l[est], theta[:3],
                                                            x_lin, turning, c_theta[:3, :3])
                allow |= ok_st
                # the excess-path change the witnesses predict is taken off before the integer test
                a_fix = a_e - d_st
                q_fix = q_fix + np.diag(v_st)
            fixed, z = self._fix(a_fix, q_fix, lli_half[L][est], allow, [keys[i] for i in L[est].tolist()], t)
            self.stats["snooped"] = self.stats.get("snooped", 0) + len(snooped)
        if confirmed:
            self.stats["case_a"] += 1
            side.action[L[in_s]] = _CONT
            side.var[L[in_s]] = p.tight_sigma2_cyc2
            self._apply(side, L[est], a_e, q_e, fixed, z, q_tie, tie_ok)
            if not p.suspect_in_s:
                # suspected reflections kept out of S: no jump within their precision -> slip-free
                sd_e = np.sqrt(np.diag(q_e))
                zero = no_fix[est] & ~fixed & ~forced[est] & (np.abs(a_e) <= self._t1 * sd_e) & (np.abs(a_e) < 0.5)
                ch = L[est[zero]]
                side.action[ch] = _CONT
                side.slip[ch] = 0.0
                side.var[ch] = p.tight_sigma2_cyc2
                side.detected[ch] = False
                side.repaired[ch] = False
            if n_pass == 0 and steady.any() and p.delayed_repair_s > 0.0:
                self._delayed_record(k, t, keys, L, est, steady[est], ok_st, d_st, v_st, a_e, q_fix, h, in_s,
                                     c_theta, var_phi, lam_l, forced, lli_half[L], side, y_phi,
                                     self.variance_factor("rover") / vf_det, e[est], theta[:3], x_lin, turning)
        else:
            self.stats["case_b"] += 1
            in_s[:] = False
            rows_a, rows_y = [], []
            di = _flatnz(has_dop)
            if self._screen and not p.suspect_in_s:
                # a reflected Doppler follows its phase, so it carries the rate of the excess path (half a wall
                # step on each side of the epoch), which shifted the clock of every float here: the unsuspected
                # channels' Dopplers alone when, with the prediction rows, they determine theta
                clean = _flatnz(has_dop & ~no_fix)
                if clean.size < di.size and clean.size + (n_pri if use_prior else 0) >= 4:
                    di = clean
                    self.stats["case_b_clean_doppler"] = self.stats.get("case_b_clean_doppler", 0) + 1
            if di.size:
                wd = 1.0 / np.sqrt(var_dop[di])
                rows_a.append(h[di] * wd[:, None])
                rows_y.append(y_dop[di] * wd)
            if use_prior:
                rows_a.append(pri_a)
                rows_y.append(pri_y)
            sol = _wls(np.vstack(rows_a), np.concatenate(rows_y)) if rows_a and sum(
                r.shape[0] for r in rows_a) >= 4 else None
            if sol is None:
                self._chain.add(k, None, None)
                side.detected[L] = forced
                return side
            theta, c_theta = sol[0], sol[1].copy()
            # the Dopplers share one error: the receiver clock drift wanders within the interval, which the
            # trapezoid misses identically on every channel; left out, the clock (hence a common integer
            # shift of all slips) looks better known than it is
            dt_e = t - self._t_prev
            c_theta[3, 3] += (p.clock_drift_rw_mps * dt_e**1.5) ** 2 / 12.0
            est = np.arange(L.size)
            a_e, q_e = self._slip_floats(est, y_phi, var_phi, h, theta, c_theta, lam_l)
            fixed, z = self._fix(a_e, q_e, lli_half[L][est], ~no_fix[est], [keys[i] for i in L[est].tolist()], t)
            self._apply(side, L[est], a_e, q_e, fixed, z)
        self._chain.add(k, theta, c_theta)
        return side

    def _track_heading(self, dx, x, k: int) -> bool:
        """Record the phase-derived displacement of a confirmed epoch; True while the vehicle may be turning.

        The displacements are chords: the heading change between two of them lags the one between the epochs,
        so the previous change must be small too (the end of a turn). Unknown (no previous displacement, or
        too short to have a direction) counts as turning.
        """
        up = x / _vnorm(x)
        v = dx - (dx @ up) * up
        n1 = _vnorm(v)
        turn_rad = math.inf
        last = self._dx_last
        if last is not None and last[0] == k - 1 and n1 >= 0.2:
            v0 = last[1] - (last[1] @ up) * up
            n0 = _vnorm(v0)
            if n0 >= 0.2:
                c = float(v0 @ v / (n0 * n1))
                # np.clip of one float (NaN stays NaN), without its ~3 us
                turn_rad = math.acos(max(min(c, 1.0), -1.0))     # NaN first: it stays NaN
        turning = turn_rad > 0.01 or self._turn_last[0] != k - 1 or self._turn_last[1] > 0.01
        self._dx_last = (k, np.array(dx, float))
        self._turn_last = (k, turn_rad)
        return turning

    def _steady_reflection(self, steady, a, q, e, lam, dx, x, turning: bool, dx_cov=None,
                           exact_pair: bool = False, weights: dict | None = None):
        """Channels whose jump lies inside a steady reflection, so that it may be integer-fixed.

        The excess path of a reflection on a vertical wall parallel to the street is ``2 d cos(el) |sin(az
        - psi)|`` plus a constant (``d`` the wall's distance, ``psi`` the heading): it changes when the
        reflecting wall does (a new building face: ``d`` steps for every channel reflected on that side at
        once), when the vehicle turns, or when the satellite crosses the street axis (the other wall takes
        over). A slip is one channel's event. So a jump on a ``steady`` channel (suspected at both ends of a
        one-epoch interval, same C/N0) is taken as an integer slip only when

        * the vehicle stands (no wall change without motion) and at least ``nlos_steady_witnesses`` other
          steady channels show no jump and none shows a path change; none needs to when it is at rest
          (``nlos_steady_still_m``, with ``dx_cov``); or
        * it moves without turning (heading changes between the phase-derived displacements ``dx`` of the
          last three epochs below 0.01 rad), the satellite is off the street axis (``|sin(az - psi)| >=
          0.2``), none of the other steady channels on the same side shows a path change (a jump that is not
          a precisely named nonzero integer; those may have slipped and are left out), and at least
          ``max(nlos_steady_witnesses, 3)`` of them without a jump pin the geometry change of that side:
          ``a_j lam_j = 2 f_j dd + 2 c_j d dpsi`` (``f = cos(el) |sin(az - psi)|``, ``c = df/dpsi``; wall
          shift ``dd`` and heading term ``d dpsi``) by least squares on their covariance, whose residuals
          pass the chi-square test at ``pfa_step1``, such that the change predicted for this channel is
          below half a cycle at the step-1 confidence (``|D_i| + T sd(D_i) <= 0.5``).

        Args:
            steady: (m,) candidates among the estimated channels.
            a, q: their float slips [cycles] and covariance (scaled like the repair's).
            e: (m, 3) unit vectors to the satellites (ECEF); lam: (m,) wavelengths [m].
            dx: estimated rover displacement since the previous epoch (ECEF) [m]; x: rover position [m].
            turning: :meth:`_track_heading` of this epoch.
            dx_cov: covariance of ``dx`` [m^2] for the standstill test (``nlos_steady_still_m``); None: no
                standstill test (witnesses required).
            exact_pair: moving, also accept exactly 2 same-side witnesses (both off the street axis, ``|sin(az -
                psi)| >= 0.2``): they determine the two unknowns without redundancy (no chi-square check), the
                predicted change carries their full covariance. Only for the windowed re-run of the delayed
                repair (:meth:`_delayed_witnesses`), whose witness jumps are window estimates; the per-epoch
                rule keeps 3.
            weights: if a dict, filled with ``i -> (witness indices, b)`` for each vouched channel: its predicted
                change is ``b @ a[witnesses]`` (for the correction's covariance with other estimates).

        Returns:
            ``(ok, change, change_var)``: which channels may be fixed, and the predicted excess-path change of
            each [cycles] with its variance [cycle^2] (0 where not predicted), to take off before the fix.
        """
        p = self.params
        sd = np.sqrt(np.diag(q))
        tol = self._t1 * sd
        jump = (np.abs(a) > tol) | (np.abs(a) >= 0.5)
        # a jump that is not a whole number of cycles is a path change, not a slip; one precise enough to
        # name its integer (nonzero) may be either, and is left out of the witnesses; any other jump, even
        # imprecise, counts as a path change
        slip_like = jump & (tol < 0.5) & (np.abs(a - np.round(a)) <= tol) & (np.round(a) != 0.0)
        path_change = jump & ~slip_like
        up = x / _vnorm(x)
        v = dx - (dx @ up) * up
        speed = _vnorm(v)
        out = np.zeros(a.size, bool)
        corr = np.zeros(a.size)
        corr_var = np.zeros(a.size)
        if speed < 0.2:
            # standing: the geometry changes only with the satellites' motion (mm per second)
            n_wit = p.nlos_steady_witnesses
            if p.nlos_steady_still_m is not None and dx_cov is not None:
                # at rest the reflection geometry cannot change (the reflection point must pass a building
                # boundary for the wall to change): with the displacement's upper bound (its horizontal
                # standard deviation at the step-1 confidence) below nlos_steady_still_m, no witness is needed
                c_dx = np.asarray(dx_cov, float)
                sd_h = math.sqrt(max(float(np.trace(c_dx)) - float(up @ c_dx @ up), 0.0))     # trace of P C P
                if speed + self._t1 * sd_h < p.nlos_steady_still_m:
                    n_wit = 0
                    self.stats["steady_still"] = self.stats.get("steady_still", 0) + 1
            for i in _flatnz(steady):
                others = steady.copy()
                others[i] = False
                out[i] = (not (others & path_change).any()
                          and int(np.count_nonzero(others & ~jump)) >= n_wit)
        elif not turning:
            u = v / speed
            cr = _cross_rows(u, e) @ up          # cos(el) sin(az - psi), sign = side of the street
            f = np.abs(cr)
            sin_a = f / np.maximum(_rownorm(e - (e @ up)[:, None] * up[None, :]), 1e-9)
            side = np.sign(cr)
            # d/dpsi of cos(el) |sin(az - psi)|: the excess-path change of a heading change
            c_turn = -(e @ u) * side
            for i in _flatnz(steady & (sin_a >= 0.2)):
                same = steady & (side == side[i])
                same[i] = False
                if (same & path_change).any():
                    continue
                wit = _flatnz(same & ~jump)
                pair = (exact_pair and wit.size == 2 and p.nlos_steady_witnesses <= 2
                        and bool((sin_a[wit] >= 0.2).all()))
                if wit.size < max(p.nlos_steady_witnesses, 3) and not pair:
                    continue
                # the geometry change of that side from the witnesses' jumps: a_j lam_j = 2 f_j dd + 2 c_j
                # d dpsi (wall shift dd, heading change dpsi; c = -cos(el) cos(az - psi) sgn(sin(az - psi)))
                # by weighted least squares on their (correlated) covariance
                g = np.column_stack([f[wit], c_turn[wit]]) * (2.0 / lam[wit])[:, None]
                try:
                    qi = np.linalg.inv(q[np.ix_(wit, wit)])
                    c_geo = np.linalg.inv(g.T @ qi @ g)
                except np.linalg.LinAlgError:
                    continue
                geo_hat = c_geo @ (g.T @ qi @ a[wit])
                r = a[wit] - g @ geo_hat
                # the witnesses must agree with one change of the geometry
                if wit.size > 2 and float(r @ qi @ r) > _chi2_thr(wit.size - 2, p.pfa_step1):
                    continue
                h_i = np.array([f[i], c_turn[i]]) * (2.0 / lam[i])
                d_i, v_i = float(h_i @ geo_hat), float(h_i @ c_geo @ h_i)
                out[i] = abs(d_i) + self._t1 * math.sqrt(v_i) <= 0.5
                if out[i]:
                    corr[i], corr_var[i] = d_i, v_i
                    if weights is not None:
                        weights[i] = (wit, h_i @ c_geo @ g.T @ qi)
        self.stats["steady_reflection_fixable"] = self.stats.get("steady_reflection_fixable", 0) + int(out.sum())
        return out, corr, corr_var

    # ------------------------------------------------------------------------------------------------
    # delayed (multi-epoch) repair of steady-reflection slips
    def _delayed_record(self, k, t, keys, L, est, steady_e, ok_st, d_st, v_st, a_e, q_fix, h, in_s, c_theta,
                        var_phi, lam_l, forced, half, side: _Side, y_phi, vfr: float, e_est, dx, x_lin,
                        turning: bool) -> None:
        """This epoch's interval record of each steady candidate, for :meth:`_delayed_step`.

        A record holds what the window estimate needs to rebuild the covariance of the candidate's interval
        floats across epochs: its float ``a`` (the witnesses' predicted excess-path change taken off), its own
        single-epoch phase variance, the sensitivities ``b_s = h_i C_theta h_s^T / var_s`` of its float to
        each S phase (the S phase of epoch k enters theta of the intervals ending and starting at k with
        opposite signs), the part of ``h_i C_theta h_i^T`` that the prediction rows carry (their errors may
        be correlated across epochs in any way) and the witnesses' correction variance.

        The float is taken against one of three thetas, per record the one whose single-interval variance
        bound (phase part plus prediction share) is smallest; the choice depends on the geometry and on which
        channels jumped, never on the candidate's own value:

        * the epoch's own (S phases and prediction rows);
        * S phases alone, where at least 5 determine it (no prediction share);
        * either of these re-solved with the phases of the other *good* steady channels of the epoch as extra
          rows (no jump, no flag, their interval vouched for by the witness rule or quiet): inside a steady
          reflection the excess path cancels in the time difference, so such a phase constrains the
          displacement like a direct one. With 2-4 unsuspected phases in S the prediction's share (3 cm per
          axis, a quarter cycle) dominated the window bound; these rows replace most of it. Their phases
          enter the record as noise sources of those channels' own (``wid``, ``bw``), so the covariance with
          their floats (the windowed witness rule) stays exact.
        """
        S = _flatnz(in_s)
        if S.size == 0:
            return
        sig2_s = 0.5 * var_phi[S]
        # theta from the S phases alone where they determine it (with a redundancy): its errors are then the
        # S phases' only, whose correlation across epochs is known; the prediction's is not
        hs = h[S] / var_phi[S, None]
        c_s = None
        n_s = hs.T @ h[S]
        if S.size >= 5:
            if _cond2(n_s) < 1e10:
                c_s = np.linalg.inv(n_s)
        g_a = c_theta @ hs.T                    # (4, nS): the S phases' share of the epoch's theta
        if c_s is not None:
            theta_s = c_s @ (hs.T @ y_phi[S])
            g_s = c_s @ hs.T
        skeys = {keys[L[j]]: n_ for n_, j in enumerate(S.tolist())}
        sid = np.array([self._dr_id(keys[L[j]]) for j in S.tolist()], np.int64)
        ok_all = ok_st if ok_st is not None else np.zeros(est.size, bool)
        # an interval the witness rule cannot vouch for (too few witnesses, a turn) may still be quiet: no other
        # steady channel shows a precise non-integer jump (the wall steps move every channel of a side at once)
        sd_e = np.sqrt(np.diag(q_fix))
        tol_e = self._t1 * sd_e
        jump_e = (np.abs(a_e) > tol_e) | (np.abs(a_e) >= 0.5)
        slip_like_e = jump_e & (tol_e < 0.5) & (np.abs(a_e - np.round(a_e)) <= tol_e) & (np.round(a_e) != 0.0)
        pc_e = steady_e & jump_e & ~slip_like_e & (tol_e < 0.5)
        n_pc = int(np.count_nonzero(pc_e))
        up = x_lin / _vnorm(x_lin)
        dxh = np.asarray(dx, float) - (np.asarray(dx, float) @ up) * up
        calm = _vnorm(dxh) < 0.2 or not turning
        # steady channels usable as extra theta rows for the others' floats: no jump, no flag, their interval
        # vouched for (witness rule) or quiet
        quiet_w = np.full(est.size, calm and n_pc == 0)
        quiet_c = np.zeros(est.size, bool)
        sp = _vnorm(dxh)
        if calm and sp >= 0.2 and n_pc:
            # moving straight: a wall step moves the channels of one side of the street only (the same wall
            # model as the witness rule's), so a side without a precise path change is quiet for its channels;
            # for a candidate's own interval its own path change does not count (that interval is a jump)
            side_e = np.sign(_cross_rows(dxh / sp, e_est) @ up)
            for sg in (-1.0, 1.0):
                grp = side_e == sg
                pcg = pc_e & grp
                if not pcg.any():
                    quiet_w |= grp
                quiet_c |= grp & (np.count_nonzero(pcg) - pcg == 0)
        good_w = self._delayed_extra_rows(steady_e & ~jump_e & ~forced[est] & ~half[est], ok_all, quiet_w)
        n_a = None
        if good_w.sum() >= 2:
            try:
                n_a = np.linalg.inv(c_theta)
            except np.linalg.LinAlgError:
                n_a = None
            if n_a is not None:
                n_pred = n_a - n_s          # the prediction rows' part of the normal matrix
        # the inputs of the witness rule at this epoch, for a re-run with windowed jumps (_delayed_decide)
        sel = _flatnz(steady_e)
        self._dr_epoch_geo = dict(keys=[keys[L[int(est[j])]] for j in sel.tolist()], e=e_est[sel],
                                  lam=lam_l[est[sel]], dx=np.array(dx, float), x=np.array(x_lin, float),
                                  turning=turning)
        ext_cache: dict = {}        # per base (S-only or the epoch's theta): the inverse with every extra row
        for jj in _flatnz(steady_e).tolist():
            i = int(est[jj])
            sd1 = math.sqrt(q_fix[jj, jj])
            b = h[i] @ g_a
            s_part = float(b**2 @ var_phi[S])
            p_part = max(float(h[i] @ c_theta @ h[i]) - s_part, 0.0)
            a0 = float(a_e[jj])
            if c_s is not None:
                b_s = h[i] @ g_s
                white = vfr * (float(var_phi[i]) + s_part)
                white_s = vfr * (float(var_phi[i]) + float(b_s**2 @ var_phi[S]))
                if p_part == 0.0 or white_s <= white + p_part:
                    b, p_part = b_s, 0.0
                    a0 = float((y_phi[i] - h[i] @ theta_s) / lam_l[i])
            best = vfr * (float(var_phi[i]) + float(b**2 @ var_phi[S])) + p_part
            wid, bw, wvar = _NO_ID, _NO_F, _NO_F
            wset = good_w.copy()
            wset[jj] = False
            if n_a is not None and wset.any():
                # a Gauss-Newton step from the chosen theta with the other good steady phases as extra rows
                wi = est[_flatnz(wset)]
                hw = h[wi] / var_phi[wi, None]
                if p_part == 0.0 and c_s is not None:
                    n_b, n_p, r_w = n_s, None, y_phi[wi] - h[wi] @ theta_s
                else:
                    n_b, n_p, r_w = n_a, n_pred, lam_l[wi] * a_e[_flatnz(wset)]
                c_ext = self._delayed_ext_cov(ext_cache, n_p is None, n_b, est[good_w], h, var_phi, i,
                                              bool(good_w[jj]))
                if c_ext is not None:
                    ch = c_ext @ h[i]
                    b_x = hs @ ch
                    bw_x = hw @ ch
                    p_x = 0.0 if n_p is None else max(float(ch @ n_p @ ch), 0.0)
                    white_x = vfr * (float(var_phi[i]) + float(b_x**2 @ var_phi[S]) + float(bw_x**2 @ var_phi[wi]))
                    if white_x + p_x < best:
                        a0 = a0 - float(bw_x @ r_w) / float(lam_l[i])
                        b, p_part = b_x, p_x
                        wid = np.array([self._dr_id(keys[L[j]]) for j in wi.tolist()], np.int64)
                        bw, wvar = bw_x, 0.5 * var_phi[wi] * vfr
            a1 = a0 - float(d_st[jj])
            # a half-cycle channel is never good nor repaired here (its grid is half a cycle)
            hf = bool(half[i])
            self._dr_epoch[keys[L[i]]] = dict(
                src=None, key=keys[L[i]], oid=self._dr_id(keys[L[i]]), sid=sid, k=k, t=t, a=a1, a_raw=a0,
                sd1=sd1, q0=float(q_fix[jj, jj] - v_st[jj]), lam=float(lam_l[i]),
                own=0.5 * float(var_phi[i]) * vfr, b=b, skeys=skeys, sig2s=sig2_s, vfr=vfr, p=p_part,
                wid=wid, bw=bw, wvar=wvar,
                v=float(v_st[jj]), ok=bool(ok_all[jj]) and not hf,
                quiet=(calm and n_pc == int(pc_e[jj]) or bool(quiet_c[jj])) and not hf,
                half=hf, lli=bool(forced[i]), jump=max(abs(a1), abs(a0)) > min(self._t1 * sd1, 0.5),
                act=int(side.action[L[i]]), chan=int(L[i]))

    @staticmethod
    def _delayed_ext_cov(cache: dict, s_only: bool, n_b, rows, h, var_phi, i: int, drop: bool):
        """Covariance of theta re-solved with the extra rows ``rows`` (channel indices) on the normal matrix
        ``n_b``, without channel ``i``'s own row when ``drop``: the inverse with all rows is computed once per
        epoch and base (``cache``), each candidate's row taken out by a rank-1 (Sherman-Morrison) downdate."""
        c_all = cache.get(s_only)
        if c_all is None:
            hw = h[rows] / var_phi[rows, None]
            try:
                c_all = np.linalg.inv(n_b + hw.T @ h[rows])
            except np.linalg.LinAlgError:
                c_all = False
            cache[s_only] = c_all
        if c_all is False:
            return None
        if not drop:
            return c_all
        u = c_all @ h[i]
        den = float(var_phi[i] - h[i] @ u)
        if not den > 1e-12 * float(var_phi[i]):
            return None
        return c_all + np.outer(u, u) / den

    @staticmethod
    def _delayed_extra_rows(calm_steady, vouched, quiet: bool):
        """Which steady channels of an epoch serve as extra theta rows in :meth:`_delayed_record`: no jump, no
        loss-of-lock or half-cycle flag (``calm_steady``), and their interval vouched for by the witness rule
        (``vouched``) or the epoch ``quiet`` (not turning, no steady channel with a precise non-integer jump)."""
        return calm_steady & (vouched | quiet)

    def _dr_id(self, key) -> int:
        """A small integer per channel key (noise-source codes of :meth:`_delayed_loadings`)."""
        i = self._dr_ids.get(key)
        if i is None:
            i = self._dr_ids[key] = len(self._dr_ids) % _DR_KEY_SPACE
        return i

    def _delayed_step(self, k: int, t: float, keys, decisions: dict, base: _Side | None) -> None:
        """Extend or cancel the pending slips with this epoch's records, decide the due ones, open new ones.

        A pending slip is a jump of a steady candidate (suspected at both ends of a one-epoch interval, same
        C/N0; S confirmed from unsuspected channels) that the detector left float, with the base side
        slip-free or integer-repaired. Its window is the channel's run of *good* intervals around it, at
        most ``delayed_repair_s`` on each side: steady, no loss-of-lock or half-cycle flag, no jump of its
        own, and either the witness rule of :meth:`_steady_reflection` passing or, where that rule cannot
        vouch (too few witnesses, a turn), *quiet*: not turning, and no other steady channel with a precise
        non-integer jump (a wall step moves every channel of a side at once). Any other interval (a
        reflection onset or end, a C/N0 step, a path change, another slip, a case-b or unconfirmed epoch, a
        gap) ends the window before it: nothing of that interval enters the estimate; the slip is decided on
        the window so far (also when it holds the slip's interval alone) and the channel's history restarts.
        """
        p = self.params
        st = self.stats
        recs = self._dr_epoch
        keep = []
        for pd in self._dr_pending:
            r = recs.get(pd["key"])
            if r is None or not (r["ok"] or r["quiet"]) or r["jump"] or r["lli"]:
                # a reflection onset or end, a C/N0 step, a jump of its own (path change or another slip), a
                # loss-of-lock flag, an unconfirmed epoch, or the witness rule unable to vouch for the interval:
                # the window ends before it (nothing of it enters the estimate) and is decided as it is - also
                # when it holds the slip's interval alone: its float may be against a better theta than the
                # epoch's (_delayed_record) and the witness rule is re-run with the witnesses' own windows
                self._delayed_decide(pd, t)
                continue
            pd["after"].append(r)
            if t - pd["t"] >= p.delayed_repair_s - 1e-6:
                self._delayed_decide(pd, t)
            else:
                keep.append(pd)
        for key, r in recs.items():
            hist = self._dr_hist.get(key)
            if (r["ok"] or r["quiet"]) and not r["jump"] and not r["lli"]:
                if hist is None:
                    hist = self._dr_hist[key] = []
                hist.append(r)
                while hist and t - hist[0]["t"] >= p.delayed_repair_s - 1e-6:
                    hist.pop(0)
                continue
            d = decisions.get(key)
            i = r["chan"]
            # the witness rule at the slip is re-run at the decision with windowed jumps, so a slip the
            # single-epoch rule could not vouch for is kept pending too
            if (r["jump"] and not r["half"] and r["act"] == _FLOAT and d is not None
                    and d.action == ARC_CONTINUE_FLOAT and self._dr_epoch_geo is not None
                    and (base is None or int(base.action[i]) == _CONT)):
                keep.append(dict(key=key, k=k, t=t, rec=r, before=list(hist or ()), after=[],
                                 base_slip=0.0 if base is None else float(base.slip[i])))
                self._dr_geo[k] = self._dr_epoch_geo
                st["delayed_pending"] = st.get("delayed_pending", 0) + 1
            # after a jump the levels are consistent again among themselves: a fresh history; after any
            # other bad interval, none
            if r["ok"] or r["quiet"]:
                self._dr_hist[key] = []
            else:
                self._dr_hist.pop(key, None)
        for key in [kk for kk in self._dr_hist if kk not in recs]:
            del self._dr_hist[key]
        self._dr_pending = keep
        # every steady interval of the last 2 D (+1) epochs, the witnesses' windows at a decision
        horizon = 2.0 * p.delayed_repair_s + 1.0
        for key, r in recs.items():
            self._dr_buf.setdefault(key, {})[k] = r
        for key in list(self._dr_buf):
            buf = self._dr_buf[key]
            while buf:
                k0 = next(iter(buf))
                if t - buf[k0]["t"] <= horizon:
                    break
                del buf[k0]
            if not buf:
                del self._dr_buf[key]
        live = {pd["k"] for pd in keep}
        for kg in [kg for kg in self._dr_geo if kg not in live]:
            del self._dr_geo[kg]

    def _delayed_decide(self, pd: dict, t_now: float) -> None:
        """Integer decision of a pending slip from its window (the detector's validation standards).

        The interval floats ``a_j`` of one channel (cycles; the slip in interval ``k``, zero mean elsewhere
        when nothing changed) are correlated: consecutive intervals share the channel's own phase at their
        common epoch (covariance ``-sigma_i^2``) and, through the displacement/clock estimates, the S phases
        of that epoch (``-sum_s b_s(j) b_s(j+1) sigma_s^2``); together these terms are exact for the model
        (a difference operator on white phase noise, so the matrix is positive semi-definite), scaled by the
        a-posteriori variance factor as the single-epoch repair is. Two parts have an unknown correlation
        across epochs: the inertial prediction rows' share of theta and the witnesses' excess-path
        correction. The estimate is the best linear one given the others, ``s = a_k - Sigma_kr Sigma_rr^-1
        a_r`` (the level after the slip minus the level before, in effect). Each record's float is against the
        theta of smallest single-interval bound (:meth:`_delayed_record`: the epoch's, S-only, or either with
        the other good steady phases as extra rows). Where a prediction share remains, it is taken independent
        of the phase noise (as in the single-epoch repair) but with ANY correlation across epochs, ``sd^2 = w^T
        Sigma w + (sum_j |w_j| sd_pred_j)^2``, and the weights minimise that bound (:meth:`_delayed_window`).

        The excess path may change at the slip (a wall step, a turn): the witness rule of
        :meth:`_steady_reflection` is re-run at the slip epoch with every steady channel's jump there
        estimated from its own window (:meth:`_delayed_witnesses`), and its predicted change is taken off the
        estimate with its variance added (as the single-epoch rule does) and its covariance with the window's
        floats taken off (they share the witnesses' and S phases); the windowed rule also accepts exactly two
        same-side witnesses (``exact_pair``). Elsewhere the window takes no correction, and the residual tests
        check that it is flat.

        Accepted when, as for the single-epoch repair: the integer is nonzero, ``sd <=
        repair_max_sigma_cyc``, the success rate ``2 Phi(0.5 / sd) - 1 >= repair_min_success_rate``, the
        estimate and the single-epoch float each pass the per-value residual test at ``repair_value_pfa``
        against the integer, and the other intervals (zero mean) and the whole window with the integer taken
        off pass chi-square tests at ``repair_pfa``.
        """
        p = self.params
        st = self.stats
        recs = pd["before"] + [pd["rec"]] + pd["after"]
        n = len(recs)
        kk = len(pd["before"])
        k_end = recs[-1]["k"]
        a = np.array([r["a_raw"] for r in recs])
        sk = self._delayed_cov(recs)
        sd_p = np.sqrt([r["p"] for r in recs]) / recs[0]["lam"]
        got = self._delayed_window(a, sk, kk, sd_p)
        if got is None:
            st["delayed_rejected"] = st.get("delayed_rejected", 0) + 1
            return
        w, s_raw, sd_raw = got
        # tests that the witnesses' correction cannot help (it only adds variance and leaves the other
        # intervals alone) first: most pending jumps are path changes or too imprecise, and the windowed
        # witness rule is the costly part
        rest = np.array([j for j in range(n) if j != kk], int)
        sdes0 = sk + np.diag(sd_p**2)
        try:
            chi_rest = (float(a[rest] @ np.linalg.solve(sdes0[np.ix_(rest, rest)], a[rest])) if rest.size
                        else 0.0)
        except np.linalg.LinAlgError:
            chi_rest = math.inf
        if not self._delayed_precheck(sd_raw, chi_rest, int(rest.size)):
            st["delayed_rejected"] = st.get("delayed_rejected", 0) + 1
            return
        # the witness rule at the slip, re-run with every steady channel's jump there estimated from its own
        # window (ending where the candidate's does): the precision the windows give also serves the
        # path-change tests of the witnesses and the geometry fit
        rule = self._delayed_witnesses(pd, w, recs, k_end)
        if rule is None:
            st["delayed_rejected"] = st.get("delayed_rejected", 0) + 1
            st["delayed_no_witness"] = st.get("delayed_no_witness", 0) + 1
            return
        d_i, v_i, cv = rule
        s_hat = s_raw - d_i
        # the correction shares noise sources with the window (witness phases in theta, S phases): its
        # covariance with each interval float ``cv`` is taken off
        sd = math.sqrt(max(sd_raw**2 + v_i - 2.0 * float(w @ cv), 0.0))
        z = float(np.round(s_hat))
        a_c = a.copy()
        a_c[kk] -= d_i
        sdes = sdes0
        sdes[kk, kk] += v_i
        sdes[kk, :] -= cv
        sdes[:, kk] -= cv
        try:
            r_full = a_c.copy()
            r_full[kk] -= z
            chi_full = float(r_full @ np.linalg.solve(sdes, r_full))
        except np.linalg.LinAlgError:
            st["delayed_rejected"] = st.get("delayed_rejected", 0) + 1
            return
        sd1 = math.sqrt(pd["rec"]["q0"] + v_i)
        ok = self._delayed_tests_ok(s_hat, sd, z, float(a_c[kk]), sd1, chi_rest, int(rest.size), chi_full, n)
        self._delayed_accept(pd, ok, t_now, s_hat, sd, z, a_c, kk, n, sd1, chi_rest, chi_full)

    def _delayed_window(self, a, sk, kk: int, sd_p):
        """Linear estimate of interval ``kk`` of one channel's window from the others: ``(w, s, sd)`` with the
        weights (``w[kk] = 1``), the estimate and its standard deviation, or None when singular.

        The phase-noise part ``sk`` is exact. The prediction shares ``sd_p`` are taken, as in the single-epoch
        repair, independent of the phase noise, but with ANY correlation among the epochs: ``sd^2 = w^T sk w +
        (sum_j |w_j| sd_p_j)^2`` (with ``w = e_kk`` that is the single-epoch variance). For fixed signs of
        ``w`` the bound is the quadratic form of ``sk + u u^T`` (``u = sign(w) sd_p``), whose minimiser under
        ``w[kk] = 1`` is a generalised least-squares solve; from the best of the solutions with the prediction
        shares on the diagonal (weights 1 and n) and the single interval, the signs are iterated, and the
        weights with the smallest bound are kept (they depend on the covariances only, not on the values ``a``). With no prediction share it is the best linear estimate
        given the others.
        """
        n = a.size
        rest = np.array([j for j in range(n) if j != kk], int)

        def solve(cov):
            w_ = np.zeros(n)
            w_[kk] = 1.0
            if rest.size:
                w_[rest] = -np.linalg.solve(cov[np.ix_(rest, rest)], cov[rest, kk])
            return w_

        def bound(w_):
            return math.sqrt(max(float(w_ @ sk @ w_), 0.0) + float(np.abs(w_) @ sd_p) ** 2)

        try:
            w = solve(sk + np.diag(sd_p**2))
        except np.linalg.LinAlgError:
            return None
        sd = bound(w)
        if rest.size and sd_p.any():
            # the single interval, and a heavier prediction penalty (fewer, nearer intervals)
            w_one = np.zeros(n)
            w_one[kk] = 1.0
            cands = [w_one]
            try:
                cands.append(solve(sk + np.diag(float(n) * sd_p**2)))
            except np.linalg.LinAlgError:
                pass
            for w_c in cands:
                sd_c = bound(w_c)
                if sd_c < sd:
                    w, sd = w_c, sd_c
            w_try = w
            for _ in range(2):
                u = np.where(w_try < 0.0, -1.0, 1.0) * sd_p
                try:
                    w_new = solve(sk + np.outer(u, u))
                except np.linalg.LinAlgError:
                    break
                sd_new = bound(w_new)
                if sd_new < sd:
                    w, sd = w_new, sd_new
                if np.array_equal(np.sign(w_new), np.sign(w_try)):
                    break
                w_try = w_new
        return w, float(w @ a), sd

    def _delayed_witnesses(self, pd: dict, w_cand, recs_cand, k_end: int):
        """The witness rule (:meth:`_steady_reflection`) at the slip epoch with windowed jumps.

        Each steady channel of that epoch gets the estimate of its jump there from its own run of intervals
        without another jump or loss-of-lock flag (at most ``delayed_repair_s`` before, up to the candidate's
        last interval after); their joint covariance comes from the shared noise sources (each channel's own
        phases, the S phases through theta). Returns ``(change, change_var, cov)`` predicted for the candidate,
        ``cov`` the change's covariance with each of the candidate's interval floats, or None when the rule does
        not vouch for it."""
        p = self.params
        geo = self._dr_geo.get(pd["k"])
        if geo is None:
            return None
        k = pd["k"]
        groups, kks = [], []
        for key in geo["keys"]:
            if key == pd["key"]:
                recs, kk_c = recs_cand, None
            else:
                buf = self._dr_buf.get(key, {})
                r_k = buf.get(k)
                if r_k is None:
                    return None
                before, j = [], k - 1
                while (j in buf and not buf[j]["jump"] and not buf[j]["lli"]
                       and r_k["t"] - buf[j]["t"] < p.delayed_repair_s - 1e-6):
                    before.append(buf[j])
                    j -= 1
                after, j = [], k + 1
                while j <= k_end and j in buf and not buf[j]["jump"] and not buf[j]["lli"]:
                    after.append(buf[j])
                    j += 1
                recs, kk_c = before[::-1] + [r_k] + after, len(before)
            groups.append(recs)
            kks.append(kk_c)
        # one set of noise sources for all the windows: each window's own covariance is its block
        lmat, var = self._delayed_loadings(groups)
        lv = lmat * np.sqrt(var)[None, :]
        m = np.zeros((len(groups), lmat.shape[0]))
        vals = []
        row = 0
        for g_i, (recs, kk_c) in enumerate(zip(groups, kks)):
            nr = len(recs)
            if kk_c is None:
                w = w_cand
            else:
                blk = lv[row:row + nr]
                got = self._delayed_window(np.array([r["a_raw"] for r in recs]), blk @ blk.T, kk_c,
                                           np.sqrt([r["p"] for r in recs]) / recs[0]["lam"])
                if got is None:
                    return None
                w = got[0]
            m[g_i, row:row + nr] = w
            vals.append(float(w @ np.array([r["a_raw"] for r in recs])))
            row += nr
        ml = m @ lmat
        q = (ml * var[None, :]) @ ml.T
        row = 0
        sd_p = np.zeros(len(groups))
        for g_i, recs in enumerate(groups):
            sd_p[g_i] = float(np.abs(m[g_i, row:row + len(recs)]) @ (np.sqrt([r["p"] for r in recs]) / recs[0]["lam"]))
            row += len(recs)
        q = q + np.diag(sd_p**2)      # the prediction shares' bound (see _delayed_window)
        i_c = geo["keys"].index(pd["key"])
        saved = self.stats.get("steady_reflection_fixable", 0)
        beta: dict = {}
        ok, corr, corr_var = self._steady_reflection(np.ones(len(groups), bool), np.array(vals), q, geo["e"],
                                                     geo["lam"], geo["dx"], geo["x"], geo["turning"], exact_pair=True,
                                                     weights=beta)
        self.stats["steady_reflection_fixable"] = saved
        if not ok[i_c]:
            return None
        cv = np.zeros(len(recs_cand))
        if i_c in beta:
            wit, b_w = beta[i_c]
            row_c = sum(len(g) for g in groups[:i_c])
            lc = lmat[row_c:row_c + len(recs_cand)]
            cv = ((lc * var[None, :]) @ ml[wit].T) @ b_w
        return float(corr[i_c]), float(corr_var[i_c]), cv

    def _delayed_precheck(self, sd_raw: float, chi_rest: float, n_rest: int) -> bool:
        """The part of :meth:`_delayed_tests_ok` that the witnesses' correction cannot change: precision and
        success rate before the correction's variance is added, the other intervals flat."""
        p = self.params
        return (0.0 < sd_raw <= p.repair_max_sigma_cyc
                and 2.0 * float(_ndtr(0.5 / sd_raw)) - 1.0 >= p.repair_min_success_rate
                and (n_rest == 0 or chi_rest <= _chi2_thr(n_rest, p.repair_pfa)))

    def _delayed_tests_ok(self, s_hat, sd, z, a_k, sd1, chi_rest, n_rest: int, chi_full, n: int) -> bool:
        """The validation of a window estimate (:meth:`_delayed_decide`): precision, success rate, per-value
        tests of the estimate and of the single-epoch float, residual tests of the window at ``repair_pfa``."""
        p = self.params
        thr_v = _chi2_thr(1, p.repair_value_pfa)
        return (z != 0.0 and 0.0 < sd <= p.repair_max_sigma_cyc
                and 2.0 * float(_ndtr(0.5 / sd)) - 1.0 >= p.repair_min_success_rate
                and (s_hat - z) ** 2 / sd**2 <= thr_v
                and (a_k - z) ** 2 / sd1**2 <= thr_v
                and (n_rest == 0 or chi_rest <= _chi2_thr(n_rest, p.repair_pfa))
                and chi_full <= _chi2_thr(n, p.repair_pfa))

    def _delayed_cov(self, recs: list) -> np.ndarray:
        """Covariance of one channel's consecutive interval floats [cycle^2] from their records (the own and
        S-phase parts, see :meth:`_delayed_decide`)."""
        lmat, var = self._delayed_loadings([recs])
        return (lmat * var[None, :]) @ lmat.T

    @staticmethod
    def _delayed_loadings(groups: list):
        """Interval floats as linear combinations of independent noise sources: ``(L, var)``.

        A channel's float of the interval ending at epoch k is ``(n_own(k) - n_own(k-1))/lam - sum_s b_s(k)
        (n_s(k) - n_s(k-1))/lam`` (its own phases, and the S phases through theta); the sources are keyed by
        (kind, channel, epoch), so consecutive intervals and different channels share them where they share
        a phase. Variances come from the record of the source's own epoch where one is held, else from the
        next epoch's (the detector's own approximation, both ends at the current C/N0).
        """
        flat = [r for recs in groups for r in recs]
        for r in flat:
            if r["src"] is None:     # built when first needed: most records never enter a decision
                r["src"] = CycleSlipDetector._delayed_sources(r["k"], r["lam"], r["oid"], r["sid"], r["b"], r["own"],
                                                              r["sig2s"], r["vfr"], r["wid"], r["bw"], r["wvar"])
        code = np.concatenate([r["src"][0] for r in flat])
        rows = np.repeat(np.arange(len(flat)), [r["src"][0].size for r in flat])
        uniq, inv = np.unique(code, return_inverse=True)
        lmat = np.zeros((len(flat), uniq.size))
        np.add.at(lmat, (rows, inv), np.concatenate([r["src"][1] for r in flat]))
        # each source's variance from a record of its own epoch where there is one
        order = np.lexsort((~np.concatenate([r["src"][3] for r in flat]), inv))
        inv_s = inv[order]
        first = np.r_[True, inv_s[1:] != inv_s[:-1]]
        var = np.concatenate([r["src"][2] for r in flat])[order][first]
        return lmat, var

    @staticmethod
    def _delayed_sources(k: int, lam: float, oid: int, sid, b, own: float, sig2s, vfr: float, wid=_NO_ID, bw=_NO_F,
                         wvar=_NO_F):
        """One record's noise sources for :meth:`_delayed_loadings`: (codes, coefficients, variances, whether
        the variance is the source's own epoch's). Code: (epoch * key space + channel id) * 2 + kind (0: a
        steady channel's phase, its own or, ``wid`` with sensitivities ``bw`` and variances ``wvar``, an extra
        theta row of :meth:`_delayed_record`; 1: an S phase)."""
        m_ = _DR_KEY_SPACE
        bl = b / lam
        v = sig2s * vfr
        ns = sid.size
        code = np.concatenate([[(k * m_ + oid) * 2, ((k - 1) * m_ + oid) * 2], (k * m_ + sid) * 2 + 1,
                               ((k - 1) * m_ + sid) * 2 + 1])
        coef = np.concatenate([[1.0 / lam, -1.0 / lam], -bl, bl])
        var = np.concatenate([[own, own], v, v])
        cur = np.concatenate([[True, False], np.ones(ns, bool), np.zeros(ns, bool)])
        if wid.size:
            bwl = bw / lam
            nw = wid.size
            code = np.concatenate([code, (k * m_ + wid) * 2, ((k - 1) * m_ + wid) * 2])
            coef = np.concatenate([coef, -bwl, bwl])
            var = np.concatenate([var, wvar, wvar])
            cur = np.concatenate([cur, np.ones(nw, bool), np.zeros(nw, bool)])
        return code, coef, var, cur

    def _delayed_accept(self, pd, ok, t_now, s_hat, sd, z, a, kk, n, sd1, chi_rest, chi_full) -> None:
        st = self.stats
        log.debug("delayed repair %s at %.1f: n %d/%d float %.3f sd %.3f (single %.3f sd %.3f) chi rest %.1f/%d full "
                  "%.1f ok %s", pd["key"], pd["t"], kk, n - kk - 1, s_hat, sd, a[kk], sd1, chi_rest, n - 1, chi_full,
                  ok)
        if not ok:
            st["delayed_rejected"] = st.get("delayed_rejected", 0) + 1
            return
        st["delayed_fixed"] = st.get("delayed_fixed", 0) + 1
        sat, band = pd["key"]
        self.delayed_repairs.append(dict(
            key=pd["key"], sat=sat, band=band, t_gps_s=pd["t"], epoch_index=pd["k"],
            integer=z - pd["base_slip"], rover_integer=z, float_cyc=s_hat, sigma_cyc=sd,
            single_float_cyc=float(a[kk]), single_sigma_cyc=float(sd1), t_decided_gps_s=t_now,
            n_before=kk, n_after=n - kk - 1))

    @staticmethod
    def _solver(h, y_phi, w_phi, pri_a, pri_y, use_prior: bool):
        """WLS of the phase rows ``si_`` (and the prediction rows): ``(sol, chi2, dof)`` or None."""
        def solve(si_, with_prior=None):
            a_ = h[si_] * w_phi[si_, None]
            y_ = y_phi[si_] * w_phi[si_]
            if use_prior if with_prior is None else with_prior:
                a_ = np.vstack([a_, pri_a])
                y_ = np.concatenate([y_, pri_y])
            dof_ = a_.shape[0] - 4
            if dof_ < 1 or si_.size == 0:
                return None
            sol_ = _wls(a_, y_)
            if sol_ is None:
                return None
            return sol_, float(sol_[2] @ sol_[2]), dof_
        return solve

    def _step2(self, in_s, use_prior, h, y_phi, var_phi, w_phi, pri_a, pri_y, lam_l, L, stat1,
               block_test: bool = False):
        """Step 2: WLS on S, chi-square confirmation with data snooping, recovery and control.

        ``block_test`` (``prior_block_test``): before snooping a phase row, test the prediction rows as one
        block; when they are the outlier the search stops unconfirmed with ``self._prior_outlier`` set (the
        caller then searches S without the prediction).

        Returns:
            ``((si, sol), snooped)``: the confirmed S (indices into the linked channels) and its solution,
            or None; the rows removed by snooping.
        """
        p = self.params
        confirmed = False
        sol = None
        last = None
        snooped: list[int] = []
        solve = self._solver(h, y_phi, w_phi, pri_a, pri_y, use_prior)
        self._prior_outlier = False
        for _ in range(p.max_exclusions + 1):
            si = _flatnz(in_s)
            a_rows = h[si] * w_phi[si, None]
            y_rows = y_phi[si] * w_phi[si]
            if use_prior:
                a_rows = np.vstack([a_rows, pri_a])
                y_rows = np.concatenate([y_rows, pri_y])
            dof = a_rows.shape[0] - 4
            last = None
            if dof < 1 or si.size == 0:
                break
            sol = _wls(a_rows, y_rows)
            if sol is None:
                break
            _, _, v, lev = sol
            chi = float(v @ v)
            last = (si, sol, chi, dof)
            if log.isEnabledFor(logging.DEBUG):
                log.debug("step2 |S|=%d prior=%s dof=%d chi2=%.2f thr=%.2f", si.size, use_prior, dof, chi,
                          _chi2_thr(dof, p.pfa_step2))
            if chi <= _chi2_thr(dof, p.pfa_step2):
                confirmed = True
                break

            if block_test and use_prior:
                # the prediction rows are ONE observation (one integrated inertial error): when the phases of S
                # agree among themselves and reject it as a block more strongly than any single phase row is
                # rejected, the prediction is the outlier, not the phases
                got_p = solve(si, False)
                if got_p is not None:
                    _, chi_p, dof_p = got_p
                    n_pri_ = pri_a.shape[0]
                    d_blk = chi - chi_p
                    w2max = float(np.max(v[: si.size] ** 2 / np.maximum(1.0 - lev[: si.size], 1e-9)))
                    if (chi_p <= _chi2_thr(dof_p, p.pfa_step2) and d_blk > _chi2_thr(n_pri_, p.pfa_step1)
                            and _st.chi2.sf(d_blk, n_pri_) < _st.chi2.sf(w2max, 1)):
                        self._prior_outlier = True
                        self.stats["prior_block_rejected"] = self.stats.get("prior_block_rejected", 0) + 1
                        last = None
                        break
            # after a removal at least 2 redundancies must remain: with 1, any single removal fits and a
            # second slip hides in the displacement
            if dof < 3:
                break
            r = np.maximum(1.0 - lev, 1e-9)
            w2 = v[: si.size] ** 2 / r[: si.size]
            worst = int(np.argmax(w2))
            if w2[worst] <= self._t1**2:
                # no row is an outlier (the chi-square failed by accumulation): nothing to identify
                break
            # removing row i lowers the chi-square by exactly w_i^2: when exactly one removal passes, the
            # culprit is identified; when several do, it is not (a wrong choice would hide the slip)
            # (Several rows whose removal passes is the normal case when the chi-square barely fails: the
            # largest w-test is then removed as in Baarda's data snooping, unless it is not identifiable.
            # A wrongly removed row is not lost: its slip is estimated in step 3, near zero, and repaired.)
            passing = _flatnz(chi - w2 <= _chi2_thr(dof - 1, p.pfa_step2))
            if passing.size == 1:
                worst = int(passing[0])
            elif si.size >= 2:
                # identifiability: when the two largest w-tests are nearly the same test, removing either
                # one fits, and a wrong choice hides the slip in the displacement estimate
                second = int(np.argsort(w2)[-2])
                ai, aj = a_rows[worst], a_rows[second]
                c = sol[1]
                corr = -(ai @ c @ aj) / math.sqrt(max(r[worst] * r[second], 1e-18))
                if abs(corr) > p.max_wtest_correlation:
                    break
            if log.isEnabledFor(logging.DEBUG):
                log.debug("  S=%s w=%s stat1=%s", L[si], np.sqrt(w2).round(1), stat1[si].round(1))
            # the prediction is never excluded here: without it a free displacement absorbs several
            # corrupted phases at once; a wrong prediction leads to case b (floats), which is safe
            in_s[si[worst]] = False
            snooped.append(si[worst])
            last = None
        got = None
        if confirmed:
            got = self._controlled(*last, var_phi, lam_l, solve, p.pfa_step2, False)
        elif last is not None and p.pfa_step2_recover is not None:
            # the paper's pfa 0.2 rejects one slip-free S in five; without an identifiable culprit, S is
            # still accepted when it passes at pfa_step2_recover and is controlled at that level
            got = self._controlled(*last, var_phi, lam_l, solve, p.pfa_step2_recover, True)
            if got is not None:
                self.stats["s_recovered"] = self.stats.get("s_recovered", 0) + 1
        return got, snooped

    def _controlled(self, si, sol, chi, dof, var_phi, lam_l, solve, pfa: float, check_w: bool):
        """Keep S only where it is controlled: a slip of ``max_mdb_cycles`` in any S row must fail the test.

        A row of low redundancy (r_i -> 0) absorbs its own slip into the displacement estimate and
        passes any test; its minimal detectable bias ``sigma_i (k_alpha + k_0.8) / sqrt(r_i)`` must stay
        below ``max_mdb_cycles`` lambda (80% power). Such rows are moved to F once (their slips are then estimated) and the remaining
        S tested again. With ``check_w`` every w-test must also pass at ``pfa``.

        Returns:
            ``(si, sol)`` of the accepted S, or None.
        """
        k_w = _norm_thr(pfa)
        for attempt in range(2):
            _, _, v, lev = sol
            if chi > _chi2_thr(dof, pfa):
                return None
            r = np.maximum(1.0 - lev[: si.size], 1e-12)
            if check_w and np.max(np.abs(v[: si.size]) / np.sqrt(r)) > k_w:
                return None
            weak = np.sqrt(var_phi[si]) * (k_w + 0.84) / np.sqrt(r) > self.params.max_mdb_cycles * lam_l[si]
            if not weak.any():
                return si, sol
            if attempt == 1 or weak.all():
                return None
            self.stats["s_weak_rows"] = self.stats.get("s_weak_rows", 0) + int(weak.sum())
            si = si[~weak]
            got = solve(si)
            if got is None:
                return None
            sol, chi, dof = got
        return None

    def _prediction_anchored_s(self, prediction, y_phi, var_phi, e, eligible, lam_l, solve):
        """S from the inertial prediction when the Doppler-screened S cannot be confirmed.

        With many corrupted phases at once (slips, reflections) data snooping cannot untangle S; the
        predicted displacement can: each phase minus its predicted range change leaves the clock change
        plus noise, and the channels agreeing on one clock change (consensus, as in step 1) form a new S,
        confirmed by the same chi-square and control tests. This is what lets fewer than 4-5 slip-free
        satellites still be used (the paper's future work).
        """
        p = self.params
        dx = np.asarray(prediction.delta_pos_ecef_m, float).reshape(3)
        cov = np.asarray(prediction.cov_delta_pos_m2, float).reshape(3, 3)
        r = y_phi + e @ dx
        var_r = var_phi + np.einsum("ij,jk,ik->i", e, cov, e)
        thr = self._t1 * np.sqrt(var_r)
        if not eligible.any():
            return None
        # no preferred value here (the clock change is arbitrary): an ambiguous consensus gives up
        c = _unique_consensus(r[eligible], thr[eligible])
        if c is None:
            return None
        si = _flatnz(eligible & (np.abs(r - c) <= thr))
        if si.size == 0:
            return None
        got = solve(si, True)
        if got is None:
            return None
        sol, chi, dof = got
        out = self._controlled(si, sol, chi, dof, var_phi, lam_l, lambda s_: solve(s_, True), p.pfa_step2, False)
        if out is not None:
            self.stats["s_from_prediction"] = self.stats.get("s_from_prediction", 0) + 1
        return out

    @staticmethod
    def _slip_floats(est, y, var, h, theta, c_theta, lam_l):
        """Float slips [cycles] of the channels ``est`` given (dX, ddt), and their full covariance."""
        he = h[est]
        a = (y[est] - he @ theta) / lam_l[est]
        q = (np.diag(var[est]) + he @ c_theta @ he.T) / np.outer(lam_l[est], lam_l[est])
        return a, q

    def _decide_estimates(self, side: _Side, chans, a, q, half, vf: float = 1.0) -> None:
        fixed, z = self._fix(a, q * vf, half)
        self._apply(side, chans, a, q, fixed, z)

    def _fix(self, a, q, half, allowed=None, keys=None, t=None):
        """Integer repair; with ``keys`` (rover channels) and ``t``, the non-integer memory is applied.

        A channel whose slip estimate was recently rejected as non-integer (within ``nonint_hold_s``)
        is not fixed: its phase is corrupted by something other than whole cycles (a reflection's
        changing excess path, multipath), and an integer that happens to fit its next jump is likely
        wrong. On the simulated urban canyon every wrong integer was on such a (reflected) channel.
        """
        p = self.params
        if not p.integer_repair or a.size == 0:
            return np.zeros(a.size, bool), np.zeros(a.size)
        grid = np.where(half & p.allow_half_cycle, 0.5, 1.0)
        rej = np.zeros(a.size, bool)
        if keys is not None and p.nonint_hold_s > 0:
            hold = np.array([t - self._nonint.get(kk, -math.inf) <= p.nonint_hold_s for kk in keys], bool)
            self.stats["nonint_held"] = self.stats.get("nonint_held", 0) + int(hold.sum())
            allowed = ~hold if allowed is None else (np.asarray(allowed, bool) & ~hold)
        fixed, z, _ = bootstrap_fix(a, q, grid, p.repair_max_sigma_cyc, p.repair_min_success_rate, p.repair_pfa,
                                    allowed, rej, p.repair_value_pfa)
        if keys is not None:
            for j in _flatnz(rej):
                self._nonint[keys[j]] = t
        return fixed, z

    def _apply(self, side: _Side, chans, a, q, fixed, z, q_tie=None, tie_ok=None) -> None:
        """Write the decisions of the estimated channels; ``q_tie``: the covariance whose diagonal is the float
        tie variance of the channels ``tie_ok`` (``float_tie_from_estimate``; None: ``float_sigma2_cyc2``)."""
        p = self.params
        if p.integer_repair:
            self.stats["repair_attempted"] += int(a.size)
            self.stats["repair_accepted"] += int(fixed.sum())
        sd_all = np.sqrt(np.diag(q))
        for j, ch in enumerate(chans):
            if fixed[j]:
                side.action[ch] = _CONT
                side.slip[ch] = z[j]
                side.var[ch] = p.tight_sigma2_cyc2
                side.repaired[ch] = True
                side.detected[ch] = z[j] != 0.0
            elif sd_all[j] ** 2 <= p.float_sigma2_cyc2:
                side.action[ch] = _FLOAT
                side.slip[ch] = a[j]
                side.var[ch] = p.float_sigma2_cyc2
                side.detected[ch] = True
                if q_tie is not None and tie_ok[j] and q_tie[j, j] < p.float_sigma2_cyc2:
                    side.var[ch] = max(float(q_tie[j, j]), p.tight_sigma2_cyc2)
                    if side.precise is None:
                        side.precise = np.zeros(side.action.size, bool)
                    side.precise[ch] = True
            else:
                side.action[ch] = _NEW
                side.detected[ch] = True

    # ------------------------------------------------------------------------------------------------
    def _process_base(self, epoch: GnssEpoch, k: int, lam: np.ndarray) -> _Side:
        p = self.params
        n = epoch.n
        side = _Side.new(n)
        keys = list(zip(epoch.sats, [str(b) for b in epoch.bands]))
        phase = np.asarray(epoch.base_phase_cyc, float)
        lli = np.asarray(epoch.base_lli, int) if epoch.base_lli is not None else np.zeros(n, int)
        t_b = float(epoch.base_t_gps_s if epoch.base_t_gps_s is not None else epoch.t_gps_s)
        sat_pos, bclk_all = _base_geometry(epoch)
        have = _flatnz(np.isfinite(phase) & np.isfinite(lam))
        # the base epoch may repeat (lower base rate): a zero interval is a valid link
        link, prev = self._links(self._base, have, keys, t_b + 1e-9, lam, sat_pos)
        side.lli, half = _lli_flags(lli, link, prev)
        if p.method == "lli-only" or epoch.base_pos_ecef_m is None:
            ok = link & ~side.lli
            side.action[ok] = _CONT
            side.var[ok] = p.tight_sigma2_cyc2
            side.detected[link & side.lli] = True
            self._base_chain.add(k, None, None)
            return side
        chain = []
        for i in _flatnz(link):
            ch = self._base_chain.between(prev[i].idx, k - 1)
            if ch is None:
                link[i] = False
            else:
                chain.append(ch)
        L = _flatnz(link)
        if L.size == 0:
            self._base_chain.add(k, None, None)
            return side
        xb = np.asarray(epoch.base_pos_ecef_m, float)
        pr = [prev[i] for i in L]
        s_r = np.array([c.sat_pos for c in pr])
        rho = _rownorm(sat_pos[L] - xb) - _rownorm(s_r - xb)
        clk = bclk_all[L]
        atmo = _tropo_mapped(sat_pos[L], xb)
        chain_dt = np.array([c[0][3] for c in chain])
        chain_var = np.array([c[1][3, 3] for c in chain])
        y = (lam[L] * (phase[L] - np.array([c.phase for c in pr])) - rho
             + C_MPS * (clk - np.array([c.sat_clk for c in pr])) - _nz(atmo - np.array([c.atmo for c in pr])) - chain_dt)
        bcn0 = None if epoch.base_cn0_dbhz is None else np.asarray(epoch.base_cn0_dbhz, float)[L]
        var = 2.0 * (p.phase_sigma_m * self._noise_scale(np.asarray(epoch.el_rad, float)[L], bcn0)) ** 2 + chain_var
        forced = side.lli[L].copy()
        use = ~forced
        if use.sum() < 3:
            # too few channels to separate the base clock from a slip: trust the non-flagged channels
            ok = ~forced
            side.action[L[ok]] = _CONT
            side.var[L[ok]] = p.tight_sigma2_cyc2
            side.detected[L[~ok]] = True
            self._base_chain.add(k, None, None)
            return side
        med = _median(y[use])
        sd = np.sqrt(var)
        in_s = use & (np.abs(y - med) <= self._t1 * sd * 1.5 + (p.margin_cycles * lam[L] if p.method == "reset" else 0.0))
        if p.method == "reset":
            side.action[L[in_s]] = _CONT
            side.var[L[in_s]] = p.tight_sigma2_cyc2
            side.detected[L[~in_s]] = True
            self._base_chain.add(k, None, None)
            return side
        confirmed = False
        for _ in range(p.max_exclusions + 1):
            si = _flatnz(in_s)
            if si.size < 2:
                break
            w = 1.0 / var[si]
            dt_hat = float(np.sum(w * y[si]) / np.sum(w))
            v = (y[si] - dt_hat) / sd[si]
            chi = float(v @ v)
            if chi <= _chi2_thr(si.size - 1, p.pfa_step2):
                confirmed = True
                break
            if si.size < 3:
                break
            lev = w / np.sum(w)
            in_s[si[int(np.argmax(v**2 / (1.0 - lev)))]] = False
        if not confirmed:
            if log.isEnabledFor(logging.DEBUG):
                log.debug("base case b: sats %s y-med %s", [epoch.sats[i] for i in L], (y - med).round(4))
            self.stats["base_case_b"] = self.stats.get("base_case_b", 0) + 1
            side.detected[L] = True
            self._base_chain.add(k, None, None)
            return side
        var_dt = 1.0 / float(np.sum(1.0 / var[in_s]))
        si = _flatnz(in_s)
        self._record_variance("base", (y[si] - dt_hat) / sd[si], si.size - 1.0)
        side.action[L[in_s]] = _CONT
        side.var[L[in_s]] = p.tight_sigma2_cyc2
        est = _flatnz(~in_s)
        if est.size:
            lam_e = lam[L][est]
            a = (y[est] - dt_hat) / lam_e
            q = (np.diag(var[est]) + var_dt) / np.outer(lam_e, lam_e)
            self._decide_estimates(side, L[est], a, q, half[L][est], self.variance_factor("base"))
        self._base_chain.add(k, np.array([0.0, 0.0, 0.0, dt_hat]), np.diag([0.0, 0.0, 0.0, var_dt]))
        return side

    # ------------------------------------------------------------------------------------------------
    def _combine(self, keys, out_mask, rover: _Side, base: _Side | None) -> dict:
        p = self.params
        out: dict[tuple[str, str], SlipDecision] = {}
        sel = _flatnz(out_mask)
        if not sel.size:
            return out
        # element-wise over the epoch's channels: the same float operations as channel by channel (slip
        # rover - base, variance rover + base, the float tie's floor), then one plain-Python pass
        act = np.asarray(rover.action)[sel].astype(np.int64)
        slip = np.asarray(rover.slip, float)[sel]
        var = np.asarray(rover.var, float)[sel]
        r_det = np.asarray(rover.detected, bool)[sel]
        det = r_det.copy()
        rep = np.asarray(rover.repaired, bool)[sel]
        lli_f = np.asarray(rover.lli, bool)[sel]
        if base is not None:
            act = np.maximum(act, np.asarray(base.action)[sel].astype(np.int64))
            slip = slip - np.asarray(base.slip, float)[sel]
            var = var + np.asarray(base.var, float)[sel]
            b_det = np.asarray(base.detected, bool)[sel]
            det |= b_det
            rep = rep | np.asarray(base.repaired, bool)[sel]
            lli_f = lli_f | np.asarray(base.lli, bool)[sel]
            self.stats["base_slips_detected"] += int(b_det.sum())
        self.stats["rover_slips_detected"] += int(r_det.sum())
        new = act == _NEW
        flo = act == _FLOAT
        if new.any():
            slip[new] = 0.0
            var[new] = math.inf
        if flo.any():
            f = p.float_sigma2_cyc2
            if rover.precise is not None:
                # a float tie with its estimate's variance (float_tie_from_estimate) keeps it; summed with a
                # float tie of the base it is above f anyway
                flo &= ~np.asarray(rover.precise, bool)[sel]
            v = var[flo]
            var[flo] = np.where(f > v, f, v)       # Python's max(var, f): var unless f is larger
        rep &= act == _CONT
        names = _ACTION
        for i, a_i, s_i, v_i, d_i, r_i, l_i in zip(sel.tolist(), act.tolist(), slip.tolist(), var.tolist(),
                                                  det.tolist(), rep.tolist(), lli_f.tolist()):
            # positional: the frozen dataclass's keyword call costs ~0.3 us more a channel
            out[keys[i]] = SlipDecision(names[a_i], s_i, v_i, d_i, r_i, l_i)
        return out

    def _update_state(self, epoch: GnssEpoch, k: int, t: float, phase, lam, x_now, has_base: bool, lli) -> None:
        # a position the next epoch can linearise at; without any, the rover geometry cannot be corrected
        if x_now is None and self._x_prev is not None:
            got = self._chain.cum.get(k)
            prev = self._chain.cum.get(k - 1)
            if got is not None and prev is not None and got[2] == prev[2]:
                x_now = self._x_prev + (got[0][:3] - prev[0][:3])
        sat_pos = np.asarray(epoch.sat_pos_ecef_m, float)
        dop = np.asarray(epoch.doppler_hz, float)
        clk = _nz(epoch.sat_clk_s)
        atmo = _tropo_mapped(sat_pos, x_now) if x_now is not None else np.full(epoch.n, np.nan)
        cn0 = np.full(epoch.n, np.nan) if epoch.cn0_dbhz is None else np.asarray(epoch.cn0_dbhz, float)
        # plain Python scalars: indexing numpy arrays element by element dominates this loop otherwise
        ph_l, dop_l, clk_l, atmo_l, lam_l, cn0_l = (np.asarray(a, float).tolist() for a in (phase, dop, clk, atmo, lam, cn0))
        lli_l = np.asarray(lli, int).tolist()
        sus_l = (self._suspect.tolist() if self._suspect.size == epoch.n else [False] * epoch.n)
        keys = self._epoch_keys(epoch)
        # one copy for the epoch; each record keeps its row (a view: same values, no copy per channel)
        sat_pos = sat_pos.copy()
        for i in _flatnz(np.isfinite(phase) & np.isfinite(lam)).tolist():
            self._rover[keys[i]] = _Chan(k, t, ph_l[i], dop_l[i], sat_pos[i], clk_l[i], atmo_l[i], lam_l[i], cn0_l[i],
                                         lli_l[i], sus_l[i])
        if has_base:
            bp = np.asarray(epoch.base_phase_cyc, float)
            blli = (np.asarray(epoch.base_lli, int) if epoch.base_lli is not None else np.zeros(epoch.n, int))
            bpos, bclk = _base_geometry(epoch)
            bpos = bpos.copy()
            tb = float(epoch.base_t_gps_s if epoch.base_t_gps_s is not None else t)
            batmo = (_tropo_mapped(bpos, np.asarray(epoch.base_pos_ecef_m, float))
                     if epoch.base_pos_ecef_m is not None else np.full(epoch.n, np.nan))
            bp_l, bclk_l, batmo_l, blli_l = bp.tolist(), bclk.tolist(), np.asarray(batmo, float).tolist(), blli.tolist()
            for i in _flatnz(np.isfinite(bp) & np.isfinite(lam)).tolist():
                self._base[keys[i]] = _Chan(k, tb, bp_l[i], math.nan, bpos[i], bclk_l[i], batmo_l[i], lam_l[i],
                                            math.nan, blli_l[i])
        else:
            self._base_chain.add(k, None, None)
        self._x_prev = x_now
        drop = [key for key, c in self._rover.items() if t - c.t > self.params.max_gap_s]
        for key in drop:
            del self._rover[key]
        drop = [key for key, c in self._base.items() if t - c.t > self.params.max_gap_s + 60.0]
        for key in drop:
            del self._base[key]

    def _update_stats(self, keys, decisions: dict) -> None:
        st = self.stats
        st["epochs"] += 1
        per_sat: dict[str, bool] = {}
        any_slip = False
        for (sat, _band), d in decisions.items():
            clean = d.action == ARC_CONTINUE and d.slip_cycles == 0.0 and not d.detected
            per_sat[sat] = per_sat.get(sat, True) and clean
            any_slip |= d.detected
        for sat, clean in per_sat.items():
            st["sat_epochs"][sat] = st["sat_epochs"].get(sat, 0) + 1
            if clean:
                st["sat_slip_free"][sat] = st["sat_slip_free"].get(sat, 0) + 1
        st["epochs_with_slips"] += int(any_slip)
        st["slip_free_sats_per_epoch"].append(int(sum(per_sat.values())))


# ----------------------------------------------------------------------------------------------------
def _unique_consensus(r: np.ndarray, thr: np.ndarray) -> float | None:
    """Offset agreed by the largest set of residuals, or None when a disjoint set is as large [m]."""
    if r.size == 0:
        return None
    inl = np.abs(r[:, None] - r[None, :]) <= thr[:, None]
    cnt = inl.sum(axis=0)
    j = int(np.argmax(cnt))
    rivals = _flatnz((cnt == cnt[j]) & ~np.any(inl & inl[:, [j]], axis=0))
    if rivals.size:
        return None
    return _median(r[inl[:, j]])


def _consensus_offset(r: np.ndarray, thr: np.ndarray) -> float:
    """Common offset of residuals that most of them agree with (0 preferred on ties) [m].

    A median breaks down when more than half of the channels slipped at once (urban canyons); the
    offset with the largest consensus set does not, as long as the slip-free channels outnumber each
    group of equal slips.
    """
    if r.size == 0:
        return 0.0
    cand = np.empty(r.size + 1)     # [0, r...] without concatenate's list conversion
    cand[0] = 0.0
    cand[1:] = r
    inl = np.abs(r[:, None] - cand[None, :]) <= thr[:, None]
    cnt = inl.sum(axis=0)
    best = _flatnz(cnt == cnt.max())
    j = best[np.argmin(np.abs(cand[best]))]
    if j == 0 and cnt[0] == 0:
        return 0.0
    return _median(r[inl[:, j]])


def _base_geometry(epoch: GnssEpoch) -> tuple[np.ndarray, np.ndarray]:
    """Satellite positions [m] and clocks [s] for the base side (rover's where the base has none).

    The pairing leaves the base side of unhealthy satellites without a position; when the base epoch is
    (nearly) simultaneous with the rover's, the rover's satellite state is the base's to within the
    satellite's motion over that offset, common to both epochs of a between-epoch difference (< 1 mm).
    Without it such channels were never linked on the base side and opened a new arc at every epoch
    (1147 of the 1189 new arcs of the first 600 ucr epochs, on two unhealthy satellites).
    """
    rov_pos = np.asarray(epoch.sat_pos_ecef_m, float)
    rov_clk = np.asarray(epoch.sat_clk_s, float)
    if epoch.base_sat_pos_ecef_m is None:
        return rov_pos, _nz(rov_clk)
    pos = np.asarray(epoch.base_sat_pos_ecef_m, float)
    clk = np.asarray(epoch.base_sat_clk_s if epoch.base_sat_clk_s is not None else rov_clk, float)
    t_b = epoch.base_t_gps_s if epoch.base_t_gps_s is not None else epoch.t_gps_s
    if abs(float(t_b) - float(epoch.t_gps_s)) < 0.05:
        miss = ~np.isfinite(pos).all(axis=1)
        if miss.any():
            pos = pos.copy()
            pos[miss] = rov_pos[miss]
        clk = np.where(np.isfinite(clk), clk, rov_clk)
    return pos, _nz(clk)


def _lli_flags(lli: np.ndarray, link: np.ndarray, prev: list) -> tuple[np.ndarray, np.ndarray]:
    """Slip flags and half-cycle grid from the RINEX LLI, read as RTKLIB does.

    Bit 0 (loss of lock) flags a possible slip. Bit 1 (half-cycle ambiguity unresolved) is a STATE:
    u-blox receivers keep it set for many epochs after acquisition while the phase stays continuous
    (up to a constant half cycle), so only its transitions (set or cleared since the channel's previous
    epoch: the receiver may add/subtract the half cycle) flag a possible slip. Taking the persistent bit
    as a slip sent every such epoch to a float tie on the real ucr drive.

    Returns:
        ``(flagged, half_grid)``: possible slip at this epoch; slips to be searched on a half-cycle grid
        (bit 1 now or at the previous epoch).
    """
    lli = np.asarray(lli, int)
    half_now = (lli & LLI_HALF_CYCLE) != 0
    half_prev = np.array([p_ is not None and p_.lli & LLI_HALF_CYCLE for p_ in prev], bool)
    flagged = ((lli & LLI_SLIP) != 0) | (link & (half_now != half_prev))
    return flagged, half_now | (link & half_prev)


def _nz(x) -> np.ndarray:
    a = np.asarray(x, float)
    return np.where(np.isfinite(a), a, 0.0)


def _tropo_mapped(sat_pos_ecef_m: np.ndarray, rx_ecef_m: np.ndarray) -> np.ndarray:
    """Troposphere delay 2.3 m / sin(el) from our own geometry [m] (only its between-epoch change is used).

    The epoch's modelled ``tropo_m``/``iono_m`` come from the pairing's rough position and can jump by
    decimetres between epochs when that position jumps; the change of a simple mapping with the
    elevation seen from our reference position cannot. (The ionosphere's change, mm/s, is neglected.)
    """
    d = np.asarray(sat_pos_ecef_m, float) - rx_ecef_m
    up = rx_ecef_m / _vnorm(rx_ecef_m)
    sin_el = (d @ up) / _rownorm(d)
    return 2.3 / np.maximum(sin_el, 0.05)


def _prior_rows(pred: MotionPrediction):
    """Whitened rows of the predicted displacement (and clock change) for the unknowns (dX, ddt)."""
    dx = np.asarray(pred.delta_pos_ecef_m, float).reshape(3)
    cov = np.asarray(pred.cov_delta_pos_m2, float).reshape(3, 3)
    if not (np.isfinite(dx).all() and np.isfinite(cov).all()):
        return None, None
    try:
        lo = np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        return None, None
    wi = np.linalg.inv(lo)
    clock = (pred.delta_clock_m is not None and pred.var_delta_clock_m2 is not None and pred.var_delta_clock_m2 > 0
             and math.isfinite(pred.delta_clock_m))
    # the clock row written into the arrays directly (vstack / concatenate of the same values cost ~8 us)
    a = np.zeros((4 if clock else 3, 4))
    a[:3, :3] = wi
    if not clock:
        return a, wi @ dx
    s = math.sqrt(pred.var_delta_clock_m2)
    a[3, 3] = 1.0 / s
    y = np.empty(4)
    y[:3] = wi @ dx
    y[3] = pred.delta_clock_m / s
    return a, y


def code_position(epoch: GnssEpoch, x0=None, n_iter: int = 8) -> np.ndarray | None:
    """Rough code-only rover position (one clock per system) for the geometry correction, or None [m].

    Its error enters the between-epoch geometry only through the change of the line of sight
    (about 2e-4 per second), so metre-level accuracy is plenty.
    """
    code = np.asarray(epoch.code_m, float)
    ok = np.isfinite(code) & np.isfinite(epoch.sat_pos_ecef_m).all(axis=1) & np.asarray(epoch.sat_ok, bool)
    # one row per satellite: take the first band's code
    seen = set()
    rows = []
    sats = epoch.sats
    for i in _flatnz(ok).tolist():
        if sats[i] not in seen:
            seen.add(sats[i])
            rows.append(i)
    row_sys = [str(epoch.systems[i]) for i in rows]
    rows = np.array(rows, int)
    systems = sorted(set(row_sys))
    if rows.size < 3 + len(systems):
        return None
    s = np.asarray(epoch.sat_pos_ecef_m, float)[rows]
    pr = code[rows] + C_MPS * _nz(epoch.sat_clk_s)[rows] - _nz(epoch.tropo_m)[rows] - _nz(epoch.iono_m)[rows]
    sys_col = np.array([systems.index(sy) for sy in row_sys])
    x = np.zeros(3) if x0 is None else np.asarray(x0, float).copy()
    clk = np.zeros(len(systems))
    # the clock columns do not change between iterations (lstsq does not write into its matrix)
    a = np.zeros((rows.size, 3 + len(systems)))
    a[np.arange(rows.size), 3 + sys_col] = 1.0
    for _ in range(n_iter):
        d = s - x
        r = _rownorm(d)
        a[:, :3] = -d / r[:, None]
        v = pr - (r + clk[sys_col])
        dx, *_ = np.linalg.lstsq(a, v, rcond=None)
        x += dx[:3]
        clk += dx[3:]
        if _vnorm(dx[:3]) < 1e-3:
            break
    if not np.isfinite(x).all() or _vnorm(x) < 6.0e6:
        return None
    return x
