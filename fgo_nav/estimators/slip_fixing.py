"""Graph-level integer repair of cycle slips: resolve the float ties from the solver's joint marginal.

The slip detector (:mod:`fgo_nav.cycle_slip`) decides each slip from ONE epoch. When its float slip estimate
is too imprecise for an integer it continues the arc with a float tie (``ARC_CONTINUE_FLOAT``: a new ambiguity
variable tied to the previous one with 30 cycles, paper section 4.4), or starts a new arc. Either way the
difference ``N_after - N_before`` of the two single-difference ambiguity variables of the channel is an
integer (same satellite, same receivers, same signal), and after a few more epochs the solver knows it far
better than the detector did: every later phase of the arc adds to it.

:class:`SlipFixHook` collects those pairs of variables while the graph is built and resolves them:

* **batch** (:meth:`SlipFixHook.after_batch`): after the float Levenberg-Marquardt, the joint marginal of the
  differences (clusters of pairs close in time; an iSAM2 with QR on the campaign graph, as the batch re-fix of
  :mod:`fgo_nav.estimators.graph_fixing`), LAMBDA with the validation of :func:`fgo_nav.ambiguity.resolve`
  (ratio, bootstrapped success rate, cost bound, partial resolution), two guards of this module (standard
  deviation and distance to the integer), then ties (the paper's slip-free 1e-8 cycle^2 plus the variance of
  the unmodelled atmosphere's change between the two arcs, :func:`tie_drift_var_m2`) and a re-solve; a round whose re-solve raises the graph's cost beyond the chi-square bound of the number of new
  ties is dropped. Up to ``rounds`` rounds (a fixed pair sharpens its neighbours).
* **online** (:meth:`SlipFixHook.after_update`, ``isam2`` and ``fixed-lag``): ``delay_s`` after the slip,
  then every ``retry_s`` until ``max_wait_s``, the same test on the online solver's estimate and joint
  marginal; an accepted integer enters the solver as a tight tie. The fixed-lag smoother must still hold both
  variables (the old one is marginalised ``lag`` after its last use: such pairs expire).

The online solvers of the driver back-substitute only the re-eliminated part of the Bayes tree (wildfire
threshold), so the estimate of the old variable is stale; a zero-information factor on each due pair (a
between factor with a 1e6-cycle sigma) re-eliminates it first.

Reflected phases: a "slip" at a reflection can coincide with a change of the excess path, which is not an
integer. The cost bound and the distance guard (``max_offset_cyc``) refuse a float difference that is not
close to an integer relative to its precision; a whole-cycle excess-path change is indistinguishable from a
slip on phase alone. Channels the detector's C/N0 reflection screen suspects at the slip can be left out
(``skip_suspects``).

GLONASS arcs are metre-unit floats (phase ICB absorbed): never repaired here.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgo_nav.ambiguity import ArParams, fixed_cost_consistent, resolve

log = logging.getLogger(__name__)

TIGHT_SIGMA_CYC = 1e-4          # the paper's slip-free tie, 1e-8 cycle^2
PROBE_SIGMA_CYC = 1e6           # zero-information factor that makes iSAM2 re-eliminate a stale variable


@dataclass(frozen=True)
class SlipFixParams:
    """Parameters of the graph-level slip repair (``[cycle_slip] graph_repair*``).

    Attributes:
        delay_s: online: first test this long after the slip [s].
        retry_s: online: test again every this many seconds while not accepted [s].
        max_wait_s: online: give up this long after the slip [s].
        hopeless_sigma_cyc: online: give up at once on a difference less precise than this [cycles] (not
            observable, e.g. every satellite of a constellation slipped at once).
        float_sigma_min_cyc: a tie to the previous variable looser than this is a float tie to resolve [cycles].
        new_arcs: also resolve a new arc against the channel's previous variable.
        new_arc_max_gap_s: ... when the previous variable was last used at most this long before [s].
        skip_suspects: leave out channels the detector's reflection screen suspected within
            ``suspect_window_s`` of the slip (before it, and until the test; batch: after it too) [s].
        max_sigma_cyc: largest standard deviation of a difference fixed [cycles].
        max_offset_cyc: largest distance of the float difference to its integer [cycles].
        min_success_rate, ratio, cost_alpha: validation of :func:`fgo_nav.ambiguity.resolve`.
        cluster_s: batch: pairs whose slips are closer than this are resolved jointly [s].
        max_cluster: batch: most pairs in one joint resolution.
        rounds: batch: resolve/re-solve rounds.
        batch_cost_alpha: batch: significance of the cost check of a round's re-solve.
        atmo_mm_per_km: level of the unmodelled differential atmosphere of one single difference per km of
            baseline at the zenith [mm/km] (times 1/sin(el)); 0 ties exactly (``TIGHT_SIGMA_CYC``).
        atmo_tau_s: its correlation time [s] (first-order Gauss-Markov).

    Tie variance (:func:`tie_drift_var_m2`): each arc's float ambiguity absorbs the mean of the slowly
    varying phase error over the arc (residual differential ionosphere/troposphere over the baseline), so two
    arcs of one channel differ in metres by ``lambda * integer`` plus the change of that error between the
    arcs' means. A tie tighter than that forces the change into the position (measured on the simulated
    suburban s1: 63 exact ties moved the whole run by 3.5 cm east and 3.3 cm up; without the simulator's
    residual atmosphere the same ties helped). The tie and the integer test therefore carry that variance.
    """

    delay_s: float = 5.0
    retry_s: float = 2.0
    max_wait_s: float = 9.0
    hopeless_sigma_cyc: float = 1.0
    float_sigma_min_cyc: float = 0.5
    new_arcs: bool = True
    new_arc_max_gap_s: float = 10.0
    skip_suspects: bool = True
    suspect_window_s: float = 30.0
    max_sigma_cyc: float = 0.1
    max_offset_cyc: float = 0.2
    min_success_rate: float = 0.999
    ratio: float = 3.0
    cost_alpha: float = 1e-3
    cluster_s: float = 10.0
    max_cluster: int = 12
    rounds: int = 2
    batch_cost_alpha: float = 1e-3
    atmo_mm_per_km: float = 1.1
    atmo_tau_s: float = 600.0

    def ar_params(self) -> ArParams:
        return ArParams(ratio_nominal=self.ratio, min_success_rate=self.min_success_rate, min_fix=1,
                        cost_alpha=self.cost_alpha, partial=True)


@dataclass
class PendingTie:
    """A pair of SD ambiguity variables of one channel whose difference is an unknown integer.

    Attributes:
        t_gps_s: first epoch of the new variable [s]; t_before_s: last epoch of the previous one [s].
        sat, band: the channel.
        key_before, key_after: the variables (``N_after - N_before`` is the integer).
        kind: ``"float"`` (float tie of the detector) or ``"new"`` (new arc).
        suspect: the reflection screen suspected the channel at ``t_gps_s``.
        next_check_s: online: time of the next test [s].
        wavelength_m: carrier wavelength [m]; mapping, mapping_ref: 1/sin(elevation) of the satellite and of
            its DD reference at ``t_gps_s``; baseline_km: rover-base distance at ``t_gps_s`` [km].
    """

    t_gps_s: float
    t_before_s: float
    sat: str
    band: str
    key_before: int
    key_after: int
    kind: str
    suspect: bool = False
    next_check_s: float = 0.0
    record: dict = field(default_factory=dict)
    wavelength_m: float = math.nan
    mapping: float = 1.0
    mapping_ref: float = 1.0
    baseline_km: float = 0.0


def tie_drift_var_m2(atmo_mm_per_km: float, tau_s: float, baseline_km: float, mapping: float,
                     mapping_ref: float, gap_s: float, len_before_s: float, len_after_s: float) -> float:
    """Variance of the change of the unmodelled DD phase error between two arcs of one channel [m^2].

    The residual differential atmosphere of a single difference is modelled as a first-order Gauss-Markov
    process of standard deviation ``sigma = atmo_mm_per_km * baseline_km * mapping`` [mm] and correlation time
    ``tau``; the DD adds the reference satellite's (independent, ``mapping_ref``). A float ambiguity takes
    the mean of the process over its arc, so the tie must allow the change of the mean between two arcs of
    lengths ``L1``, ``L2`` separated by ``g``. For a continuous Gauss-Markov process, with ``x = L / tau``:
    ``Var(mean over L) = 2 sigma^2 (x - 1 + exp(-x)) / x^2`` and
    ``Cov(mean1, mean2) = sigma^2 exp(-g / tau) (1 - exp(-x1)) (1 - exp(-x2)) / (x1 x2)``;
    the variance is ``V(L1) + V(L2) - 2 Cov`` (for short arcs about ``2 sigma^2 / tau (g + L1/3 + L2/3)``).

    Args:
        atmo_mm_per_km: zenith level per km of baseline [mm/km]; tau_s: correlation time [s].
        baseline_km: rover-base distance [km].
        mapping, mapping_ref: 1/sin(elevation) of the satellite and of the DD reference.
        gap_s: time between the last epoch of the old arc and the first of the new one [s].
        len_before_s, len_after_s: lengths of the two arcs [s].

    Returns:
        The variance [m^2] (0 when ``atmo_mm_per_km`` or the baseline is 0).
    """
    sig2_m2 = (1e-3 * atmo_mm_per_km * baseline_km) ** 2 * (mapping ** 2 + mapping_ref ** 2)
    if sig2_m2 <= 0.0 or not tau_s > 0.0:
        return 0.0

    def v_mean(x):       # Var(mean over x tau) / sigma^2
        return 1.0 - x / 3.0 + x * x / 12.0 if x < 1e-4 else 2.0 * (x + math.expm1(-x)) / (x * x)

    def f(x):            # (1 - exp(-x)) / x
        return 1.0 - x / 2.0 if x < 1e-8 else -math.expm1(-x) / x

    x1 = max(len_before_s, 0.0) / tau_s
    x2 = max(len_after_s, 0.0) / tau_s
    cov = math.exp(-max(gap_s, 0.0) / tau_s) * f(x1) * f(x2)
    return max(sig2_m2 * (v_mean(x1) + v_mean(x2) - 2.0 * cov), 0.0)


def _mapping(el_rad: float) -> float:
    return 1.0 / math.sin(max(float(el_rad), math.radians(5.0))) if math.isfinite(el_rad) else 1.0 / math.sin(
        math.radians(5.0))


def _rover_ecef(builder):
    """The builder's latest rover antenna position [m] (its origin before the first state)."""
    st = getattr(builder, "prev_state", None)
    pose = getattr(st, "pose", None) if st is not None else None
    if pose is not None:
        try:
            return np.asarray(builder._antenna_ecef(pose), float)
        except (AttributeError, TypeError, ValueError):
            pass
    return getattr(builder, "origin", None)


def _detector(slip_source):
    """The detector object behind the driver's slip source (bound method, recorder wrappers)."""
    src = slip_source
    for _ in range(4):
        obj = getattr(src, "__self__", src)
        if hasattr(obj, "reflection_suspects"):
            return obj
        src = getattr(src, "source", None)
        if src is None:
            break
    return None


class SlipFixHook:
    """Graph-level slip repair inside :func:`fgo_nav.estimators.graph.solve_graph` (module docstring).

    Args:
        params: :class:`SlipFixParams`.
        online: resolve during the run (``isam2``/``fixed-lag``); False for batch (after the float LM).
    """

    def __init__(self, params: SlipFixParams | None = None, online: bool = True):
        self.p = params or SlipFixParams()
        self.online = bool(online)
        self.pending: list[PendingTie] = []
        self.all_ties: list[PendingTie] = []
        self._last: dict = {}       # channel -> (key, last epoch used)
        self._suspected: dict = {}  # channel -> times [s] the reflection screen suspected it
        self._span: dict = {}       # ambiguity key -> [first, last] epoch used [s]
        self.repairs: list[dict] = []
        self.stats = {"pairs": 0, "pairs_float": 0, "pairs_new_arc": 0, "skipped_suspect": 0, "tests": 0,
                      "accepted": 0, "expired": 0, "update_failures": 0, "rounds": 0, "rounds_rejected": 0}
        self._ar = self.p.ar_params()

    # ---------------------------------------------------------------------------------------------
    def after_build(self, builder, inc, epoch) -> None:
        """Register this epoch's new variables that follow a previous variable of the same channel."""
        t = float(inc.t_gps_s)
        p = self.p
        new_pairs = []
        det = _detector(builder.slip_source) if p.skip_suspects else None
        if det is not None:
            fl = np.asarray(det.reflection_suspects, bool)
            if fl.size == epoch.n and fl.any():
                for j in np.flatnonzero(fl):
                    self._suspected.setdefault((str(epoch.sats[j]), str(epoch.bands[j])), []).append(t)
        for ch, arc in builder.arcs.items():
            if arc.last_t != t or arc.metres:
                continue
            span = self._span.get(arc.key)
            if span is None:
                self._span[arc.key] = [t, t]
            else:
                span[1] = t
            prev = self._last.get(ch)
            self._last[ch] = (arc.key, t)
            if prev is None or prev[0] == arc.key:
                continue
            tie = inc.new_amb_sigma.get(arc.key)
            if tie is None:
                continue
            k_prev, sig = tie
            if k_prev is not None:
                if k_prev != prev[0] or sig < p.float_sigma_min_cyc:
                    continue        # slip-free re-key or integer repair: nothing to resolve
                kind = "float"
            else:
                if not p.new_arcs or t - prev[1] > p.new_arc_max_gap_s:
                    continue
                kind = "new"
            new_pairs.append((ch, prev, kind, arc.key))
        if new_pairs:
            geo = self._geometry(builder, epoch)
        for ch, prev, kind, key in new_pairs:
            lam, m, m_ref, b_km = geo(ch)
            pt = PendingTie(t, float(prev[1]), str(ch[0]), str(ch[1]), int(prev[0]), int(key), kind,
                            self._was_suspected(ch, float(prev[1]) - p.suspect_window_s, t), t + p.delay_s,
                            wavelength_m=lam, mapping=m, mapping_ref=m_ref, baseline_km=b_km)
            self.stats["pairs"] += 1
            self.stats["pairs_float" if kind == "float" else "pairs_new_arc"] += 1
            self.pending.append(pt)
            self.all_ties.append(pt)

    @staticmethod
    def _geometry(builder, epoch):
        """Per channel of ``epoch``: (wavelength [m], mapping, mapping of its DD reference, baseline [km])."""
        idx = {(str(s), str(b)): j for j, (s, b) in enumerate(zip(epoch.sats, epoch.bands))}
        b_km = 0.0
        rx = _rover_ecef(builder)
        base = getattr(epoch, "base_pos_ecef_m", None)
        if rx is not None and base is not None:
            b_km = float(np.linalg.norm(np.asarray(base, float) - np.asarray(rx, float))) / 1000.0
        refs = getattr(builder, "refs", {})
        lam = getattr(epoch, "wavelength_m", None)

        def geo(ch):
            j = idx.get((str(ch[0]), str(ch[1])))
            if j is None or lam is None:
                return math.nan, 1.0, 1.0, b_km      # no geometry: an exact tie
            jr = idx.get((str(refs.get((str(epoch.systems[j]), str(ch[1])), "")), str(ch[1])))
            m_ref = _mapping(epoch.el_rad[jr]) if jr is not None else 1.0
            return float(epoch.wavelength_m[j]), _mapping(epoch.el_rad[j]), m_ref, b_km
        return geo

    def drift_var_cyc2(self, pt: PendingTie) -> float:
        """Variance of the unmodelled phase-error change between the pair's arcs [cycle^2]
        (:func:`tie_drift_var_m2`, with the arcs' spans as far as the graph has them)."""
        if not (pt.wavelength_m > 0.0):
            return 0.0
        sb = self._span.get(pt.key_before, (pt.t_before_s, pt.t_before_s))
        sa = self._span.get(pt.key_after, (pt.t_gps_s, pt.t_gps_s))
        v = tie_drift_var_m2(self.p.atmo_mm_per_km, self.p.atmo_tau_s, pt.baseline_km, pt.mapping, pt.mapping_ref,
                             pt.t_gps_s - pt.t_before_s, sb[1] - sb[0], sa[1] - sa[0])
        return v / pt.wavelength_m ** 2

    def _was_suspected(self, ch, t0: float, t1: float) -> bool:
        ts = self._suspected.get(ch)
        return bool(ts) and any(t0 - 1e-6 <= x <= t1 + 1e-6 for x in reversed(ts))

    def _screen(self, ties: list, t_s: float | None) -> list:
        """The pairs still free of reflection suspicion up to ``t_s`` (None: each pair's slip plus the window;
        the others are closed)."""
        if not self.p.skip_suspects:
            return ties
        out = []
        for pt in ties:
            t1 = pt.t_gps_s + self.p.suspect_window_s if t_s is None else t_s
            pt.suspect = pt.suspect or self._was_suspected((pt.sat, pt.band), pt.t_before_s - self.p.suspect_window_s,
                                                           t1)
            if pt.suspect:
                self.stats["skipped_suspect"] += 1
                pt.record = {"t_gps_s": pt.t_gps_s, "t_before_s": pt.t_before_s, "sat": pt.sat, "band": pt.band,
                             "kind": pt.kind, "suspect": True, "integer": math.nan, "float": math.nan,
                             "sigma_cyc": math.nan, "accepted": False, "tested_at_s": math.nan,
                             "reason": "reflection suspect"}
                self._close(pt)
            else:
                out.append(pt)
        return out

    # ---------------------------------------------------------------------------------------------
    def _test(self, ties: list[PendingTie], est: dict, cov: np.ndarray, idx: dict, t_s: float) -> list:
        """Joint resolution of the differences of ``ties``; returns [(tie, integer)] of the accepted ones and
        records every test."""
        n = len(ties)
        a = np.empty(n)
        jmat = np.zeros((n, len(idx)))
        for i, pt in enumerate(ties):
            a[i] = est[pt.key_after] - est[pt.key_before]
            jmat[i, idx[pt.key_after]] = 1.0
            jmat[i, idx[pt.key_before]] = -1.0
        q = jmat @ cov @ jmat.T
        q = 0.5 * (q + q.T)
        drift = np.array([self.drift_var_cyc2(pt) for pt in ties])
        q = q + np.diag(drift)
        sd = np.sqrt(np.clip(np.diag(q), 0.0, None))
        self.stats["tests"] += 1
        try:
            res = resolve(a, q, self._ar)
        except (ValueError, np.linalg.LinAlgError) as err:
            log.debug("slip repair: resolution failed (%s)", err)
            res = None
        self._last_s1 = float(res.s1) if res is not None and res.accepted else 0.0
        out = []
        for i, pt in enumerate(ties):
            ok = res is not None and res.accepted and bool(res.fixed_mask[i])
            integer = float(res.a_fixed[i]) if ok else float(np.rint(a[i]))
            reason = "" if ok else (res.reason if res is not None else "resolution failed")
            if ok and sd[i] > self.p.max_sigma_cyc:
                ok, reason = False, f"sigma {sd[i]:.3f} > {self.p.max_sigma_cyc}"
            if ok and abs(a[i] - integer) > self.p.max_offset_cyc:
                ok, reason = False, f"offset {a[i] - integer:+.3f} beyond {self.p.max_offset_cyc}"
            pt.record = {"t_gps_s": pt.t_gps_s, "t_before_s": pt.t_before_s, "sat": pt.sat, "band": pt.band,
                         "kind": pt.kind, "suspect": pt.suspect, "integer": integer, "float": float(a[i]),
                         "sigma_cyc": float(sd[i]), "accepted": ok, "tested_at_s": float(t_s), "reason": reason,
                         "tie_sigma_cyc": self._tie_sigma(pt)}
            if ok:
                out.append((pt, integer))
        return out

    def _tie_sigma(self, pt: PendingTie) -> float:
        return math.sqrt(TIGHT_SIGMA_CYC ** 2 + self.drift_var_cyc2(pt))

    def _tie(self, pt: PendingTie, integer: float):
        return gtsam.BetweenFactorDouble(pt.key_before, pt.key_after, float(integer),
                                         gtsam.noiseModel.Isotropic.Sigma(1, self._tie_sigma(pt)))

    # ---------------------------------------------------------------------------------------------
    def after_update(self, i: int, t_gps_s: float, online) -> bool:
        """Online: test the due pairs on the solver's marginal, tie the accepted ones. True: state changed."""
        if not self.online or not self.pending:
            return False
        from fgo_nav.estimators.graph_fixing import _update_raw

        t = float(t_gps_s)
        p = self.p
        due, keep = [], []
        for pt in self.pending:
            if not (online.has(pt.key_before) and online.has(pt.key_after)) or t - pt.t_gps_s > p.max_wait_s:
                self.stats["expired"] += 1
                self._close(pt)
                continue
            (due if t + 1e-6 >= pt.next_check_s else keep).append(pt)
        self.pending = keep
        due = self._screen(due, t)
        if not due:
            return False
        keys = sorted({k for pt in due for k in (pt.key_before, pt.key_after)})
        probe = gtsam.NonlinearFactorGraph()
        for pt in due:
            probe.add(gtsam.BetweenFactorDouble(pt.key_before, pt.key_after, 0.0,
                                                gtsam.noiseModel.Isotropic.Sigma(1, PROBE_SIGMA_CYC)))
        try:
            _update_raw(online, probe, [])
            est = {k: online.estimate(k, "double") for k in keys}
            cov = online.joint_marginal(keys)
        except RuntimeError as err:
            log.debug("epoch %d: slip repair marginal failed (%s)", i, str(err).splitlines()[0])
            self.stats["update_failures"] += 1
            self._requeue(due, t)
            return False
        idx = {k: j for j, k in enumerate(keys)}
        acc = self._test(due, est, cov, idx, t)
        if acc:
            g = gtsam.NonlinearFactorGraph()
            for pt, integer in acc:
                g.add(self._tie(pt, integer))
            try:
                _update_raw(online, g, [])
            except RuntimeError as err:
                log.warning("epoch %d: adding slip-repair ties failed (%s)", i, str(err).splitlines()[0])
                self.stats["update_failures"] += 1
                for pt, _ in acc:
                    pt.record["accepted"] = False
                    pt.record["reason"] = "solver update failed"
                acc = []
        done = {id(pt) for pt, _ in acc}
        self.stats["accepted"] += len(acc)
        for pt in due:
            if id(pt) in done:
                self._close(pt)
        self._requeue([pt for pt in due if id(pt) not in done
                       and not pt.record.get("sigma_cyc", 0.0) > p.hopeless_sigma_cyc], t)
        for pt in due:
            if id(pt) not in done and pt.record.get("sigma_cyc", 0.0) > p.hopeless_sigma_cyc:
                self._close(pt)
        return bool(acc)

    def _requeue(self, ties, t: float) -> None:
        for pt in ties:
            if t + self.p.retry_s - pt.t_gps_s <= self.p.max_wait_s + 1e-6:
                pt.next_check_s = t + self.p.retry_s
                self.pending.append(pt)
            else:
                self._close(pt)

    def _close(self, pt: PendingTie) -> None:
        if not pt.record:
            pt.record = {"t_gps_s": pt.t_gps_s, "t_before_s": pt.t_before_s, "sat": pt.sat, "band": pt.band,
                         "kind": pt.kind, "suspect": pt.suspect, "integer": math.nan, "float": math.nan,
                         "sigma_cyc": math.nan, "accepted": False, "tested_at_s": math.nan,
                         "reason": "expired untested"}
        self.repairs.append(pt.record)

    # ---------------------------------------------------------------------------------------------
    def after_batch(self, graph: gtsam.NonlinearFactorGraph, result: gtsam.Values,
                    max_iterations: int = 100) -> tuple[gtsam.Values, dict]:
        """Batch: resolve every pair on the smoothed float solution, tie, re-solve (module docstring).

        Args:
            graph: the float campaign graph (ties are added to a copy).
            result: its LM solution.
            max_iterations: LM iterations of a re-solve.

        Returns:
            ``(values, info)``.
        """
        import time

        from fgo_nav.estimators.solvers import batch_optimize, isam2_params

        cpu = {"elimination_s": 0.0, "marginals_s": 0.0, "lm_s": 0.0}
        have = {int(k) for k in result.keys()}  # noqa: SIM118 (a gtsam KeyVector)
        dof = sum(int(graph.at(j).dim()) for j in range(graph.size()) if graph.at(j) is not None) - int(result.dim())
        todo = [pt for pt in self.pending if pt.key_before in have and pt.key_after in have]
        self.stats["expired"] += len(self.pending) - len(todo)
        self.pending = []
        todo = self._screen(todo, None)
        ties = gtsam.NonlinearFactorGraph()
        new = gtsam.NonlinearFactorGraph()
        n_ties = 0
        cur = result
        isam = None
        in_isam = False     # the last round's ties are already in ``isam``
        for rnd in range(max(int(self.p.rounds), 1)):
            if not todo:
                break
            g = gtsam.NonlinearFactorGraph(graph)
            g.push_back(ties)
            c0 = time.process_time()
            try:
                if isam is None:
                    isam = gtsam.ISAM2(isam2_params(qr=True, relinearize=False))
                    # the pairs' variables eliminated last: they share the root clique, whose joint marginals are
                    # read off directly (1.6 s a cluster on a 600-s suburban graph otherwise)
                    last = gtsam.KeyGroupMap()
                    for pt in todo:
                        last.insert2(pt.key_before, 1)
                        last.insert2(pt.key_after, 1)
                    isam.update(g, cur, [], last)
                elif not in_isam:
                    # the previous round's ties join root-clique variables: only the root is re-eliminated
                    # (a new elimination of the campaign cost ~6 s on suburban for the same marginals; the
                    # linearisation point stays that of the float solution, the ambiguities enter linearly)
                    isam.update(new, gtsam.Values())
            except RuntimeError as err:
                log.warning("batch slip repair skipped: smoothed covariance failed (%s)", str(err).splitlines()[0])
                break
            acc = []
            ce = time.process_time()
            cpu["elimination_s"] += ce - c0
            c0 = ce
            todo.sort(key=lambda pt: pt.t_gps_s)
            clusters, c = [], []
            for pt in todo:
                if c and (pt.t_gps_s - c[0].t_gps_s > self.p.cluster_s or len(c) >= self.p.max_cluster):
                    clusters.append(c)
                    c = []
                c.append(pt)
            if c:
                clusters.append(c)
            s1 = 0.0
            for c in clusters:
                keys = sorted({k for pt in c for k in (pt.key_before, pt.key_after)})
                try:
                    cov = np.asarray(isam.jointMarginalCovariance(keys).fullMatrix())
                except RuntimeError:
                    continue
                est = {k: cur.atDouble(k) for k in keys}
                got = self._test(c, est, cov, {k: j for j, k in enumerate(keys)}, c[-1].t_gps_s)
                acc.extend(got)
                if got:
                    s1 += self._last_s1
            c1 = time.process_time()
            cpu["marginals_s"] += c1 - c0
            self.stats["rounds"] += 1
            if not acc:
                break
            g_new = gtsam.NonlinearFactorGraph(g)
            new = gtsam.NonlinearFactorGraph()
            for pt, integer in acc:
                new.add(self._tie(pt, integer))
            g_new.push_back(new)
            e0 = 2.0 * float(g.error(cur))
            # the re-solve: the ties enter the root clique of the elimination above, so the Gauss-Newton
            # solution of the tied system costs a root update and a back-substitution (the float solution is
            # the linearisation point and the ties are linear; the LM re-solve took 1-2 iterations and 2.6 s on
            # suburban, 20 s on a 1-h open-sky campaign). The LM stays the fallback.
            try:
                isam.update(new, gtsam.Values())
                res2 = isam.calculateBestEstimate()
                in_isam = True
            except RuntimeError as err:
                log.debug("batch slip repair: root update failed (%s); LM re-solve", str(err).splitlines()[0])
                isam, in_isam = None, False
                res2, binfo = batch_optimize(g_new, cur, max_iterations)
                self.stats["lm_iterations"] = self.stats.get("lm_iterations", 0) + binfo.iterations
            cpu["lm_s"] += time.process_time() - c1
            e1 = 2.0 * float(g_new.error(res2))
            ok, inc_chi2, bound = fixed_cost_consistent(e0, e1, len(acc), self.p.batch_cost_alpha)
            # a gross check of the joint re-solve against what the clusters predicted (their s1 sum): the clusters
            # ignore the correlation between them (a suburban round of 40 right ties cost 109 against a sum of
            # 47), and the a-priori sigmas are optimistic for the simulator's phases (a-posteriori factor below)
            vf = max(1.0, e0 / dof) if dof > 0 else 1.0
            bound = vf * (bound + 2.0 * s1)
            ok = inc_chi2 <= bound
            log.info("batch slip repair round %d: %d ties, cost +%.1f (sum of s1 %.1f, bound %.1f)", rnd + 1,
                     len(acc), inc_chi2, s1, bound)
            self.stats.setdefault("round_cost", []).append(
                (len(acc), round(inc_chi2, 2), round(s1, 2), round(vf, 2)))
            if not ok:
                log.info("batch slip repair round %d: cost rose by %.1f > %.1f for %d ties: round dropped",
                         rnd + 1, inc_chi2, bound, len(acc))
                self.stats["rounds_rejected"] += 1
                for pt, _ in acc:
                    pt.record["accepted"] = False
                    pt.record["reason"] = f"re-solve cost {inc_chi2:.1f} > {bound:.1f}"
                break
            ties.push_back(new)
            n_ties += len(acc)
            cur = res2
            done = {id(pt) for pt, _ in acc}
            todo = [pt for pt in todo if id(pt) not in done]
            self.stats["accepted"] += len(acc)
        # every pair once, with its last test
        self.repairs = [pt.record if pt.record else {
            "t_gps_s": pt.t_gps_s, "t_before_s": pt.t_before_s, "sat": pt.sat, "band": pt.band, "kind": pt.kind,
            "suspect": pt.suspect, "integer": math.nan, "float": math.nan, "sigma_cyc": math.nan,
            "accepted": False, "tested_at_s": math.nan, "reason": "not tested"} for pt in self.all_ties]
        self.stats.update({k: round(v, 3) for k, v in cpu.items()})
        return cur, {"ties_added": n_ties}

    # ---------------------------------------------------------------------------------------------
    def finish(self) -> None:
        """Online: close the pairs still pending at the end of the run."""
        if self.online:
            for pt in self.pending:
                self._close(pt)
            self.pending = []

    def report(self) -> dict:
        """The ``graph_slip_repair`` block of ``Solution.stats``: counters and one record per pair."""
        out = dict(self.stats)
        out["repairs"] = sorted(self.repairs, key=lambda r: (r["t_gps_s"], r["sat"], r["band"]))
        return out
