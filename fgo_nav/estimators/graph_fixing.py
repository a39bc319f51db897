"""Fix-and-hold wired into the factor graph's solvers (modes ``fixed-rtk`` and ``fixed-rtk-ins``).

:func:`fgo_nav.estimators.graph.solve_graph` builds the float problem of ``float-rtk``/``float-rtk-ins``
and calls a :class:`GraphFixHook`:

* **online** (``isam2``, ``fixed-lag`` and the batch solver's forward pass), :meth:`GraphFixHook.after_update`
  after each epoch's update:

  1. residual test of this epoch's accepted DD phase factors with the holds in force
     (:meth:`fgo_nav.estimators.fixing.AmbiguityFixer.check_residuals`); a failed test releases the holds of
     the suspect arc and their factors are removed from the solver (``removeFactorIndices``);
  2. LAMBDA on the DD ambiguities of the active arcs that are not yet tied to the group's reference by holds,
     from the solver's estimate and joint marginal covariance, with the validation of
     :func:`fgo_nav.ambiguity.resolve` (n-adaptive ratio, bootstrapped success rate, cost bound, partial
     resolution dropping recently slipped, then low arcs first) and ``confirm_calls`` consecutive agreeing
     calls;
  3. accepted integers enter the solver as tight ``BetweenFactorDouble`` holds (fix-and-hold) and the
     caller re-reads the state. A slip opens a new arc variable (graph builder), so the fixed integer no
     longer applies after the slip: the new arc is float until it is resolved again.

  An epoch is FIXED (quality 1, RTKLIB Q=1) when at least ``min_fix`` of its DD ambiguities are held.
* **batch**, :meth:`GraphFixHook.after_batch` after the float Levenberg-Marquardt: the holds still in force
  after the forward pass are added to the campaign graph and re-solved. An arc is one variable, so a hold
  applies to the whole arc: fixes are carried BACKWARDS to the start of each arc. Then the campaign is
  revised: the per-epoch residual test runs on every epoch of the smoothed solution, the holds of failing
  arcs are released and the graph re-solved (a few rounds), so a hold found wrong later is dropped over its
  whole arc. The per-epoch fixed status is recomputed from the final holds.

GLONASS stays float (:mod:`fgo_nav.estimators.fixing`: FDMA, metre-unit SD arcs with the phase ICB
absorbed, no per-frequency integer formulation).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from fgo_nav.estimators.fixing import AmbiguityFixer, ArcInfo, FixerParams, arcs_from_builder

log = logging.getLogger(__name__)

FIXED_MODES = {"fixed-rtk": "float-rtk", "fixed-rtk-ins": "float-rtk-ins"}


def default_fixer_params() -> FixerParams:
    """Defaults of the graph modes: two consecutive agreeing calls before a hold (a biased float rarely
    yields the same integers twice in a row; the first call on a new set costs one epoch)."""
    return FixerParams(confirm_calls=2)


def fixer_params_from_config(cfg_ambiguity, **overrides) -> FixerParams:
    """:class:`FixerParams` from ``[ambiguity]`` (:class:`fgo_nav.config.AmbiguityConfig`) and the defaults of
    :func:`default_fixer_params` for what the config does not have."""
    base = default_fixer_params()
    p = FixerParams.from_config(cfg_ambiguity)
    kw = {"confirm_calls": base.confirm_calls}
    kw.update(overrides)
    return replace(p, **kw)


def _kind(key: int) -> str:
    ch = chr(gtsam.Symbol(key).chr())
    return {"X": "pose", "P": "point", "V": "vector", "A": "vector", "B": "bias"}.get(ch, "double")


def _values_for(factors, solver) -> gtsam.Values:
    vals = gtsam.Values()
    for f in factors:
        for k in f.keys():
            if vals.exists(k):
                continue
            kind = _kind(k)
            v = solver.estimate(k, kind)
            if kind == "pose":
                vals.insert(k, v)
            elif kind == "bias":
                vals.insert(k, v)
            elif kind == "double":
                vals.insert(k, float(v))
            else:
                vals.insert(k, np.asarray(v, float))
    return vals


def _update_raw(online, graph: gtsam.NonlinearFactorGraph, remove: list[int]) -> list[int]:
    """One solver update with new factors (no new variables) and removals; returns the new factor indices."""
    remove = [int(i) for i in remove]
    if hasattr(online, "smoother"):
        online.smoother.update(graph, gtsam.Values(), {}, remove)
        res = online.smoother.getISAM2Result()
    else:
        res = online.isam.update(graph, gtsam.Values(), remove)
    return [int(i) for i in res.getNewFactorsIndices()]


def _isam(online):
    return online.smoother.getISAM2() if hasattr(online, "smoother") else online.isam


@dataclass
class _EpochRecord:
    t_s: float
    arcs: list                     # ArcInfo of the epoch's active arcs
    phase: list = field(default_factory=list)   # accepted DD phase factors (batch residual revision)
    pairs: list = field(default_factory=list)   # (ref arc key, tgt arc key) of the accepted DD phase rows
    residual_failed: bool = False               # the residual test with holds failed at this epoch


class GraphFixHook:
    """Integer ambiguity resolution inside :func:`fgo_nav.estimators.graph.solve_graph` (module docstring).

    Args:
        params: fix-and-hold parameters (:func:`default_fixer_params` when None).
        residual_alpha: false-alarm probability of the per-epoch residual test with holds.
        keep_phase_factors: keep each epoch's accepted DD phase factors (batch revision needs them).
        batch_rounds: release/re-solve rounds of the batch revision.
        batch_refix: batch: search the epochs still float again on the smoothed solution.
    """

    def __init__(self, params: FixerParams | None = None, residual_alpha: float = 1e-4,
                 keep_phase_factors: bool = False, batch_rounds: int = 3, batch_refix: bool = True):
        self.p = params or default_fixer_params()
        self.fixer = AmbiguityFixer(self.p)
        self.residual_alpha = float(residual_alpha)
        self.keep_phase = bool(keep_phase_factors)
        self.batch_rounds = int(batch_rounds)
        self.batch_refix = bool(batch_refix)
        self.records: list[_EpochRecord] = []
        self.fixed_online: list[bool] = []
        self.n_fixed_dd_online: list[int] = []
        self._arc_key: dict = {}
        self._slip_t: dict = {}
        self._fallbacks = 0
        self.stats = {"attempts": 0, "accepted": 0, "holds_added": 0, "released_residual": 0,
                      "released_batch": 0, "hold_update_failures": 0}

    # ---------------------------------------------------------------------------------------------
    def _active_arcs(self, epoch, builder) -> list[ArcInfo]:
        t = float(epoch.t_gps_s)
        el = {str(s): float(epoch.el_rad[j]) for j, s in enumerate(epoch.sats)}
        for (sat, band), arc in builder.arcs.items():
            if arc.last_t != t or arc.metres:
                continue
            ch = (sat, str(band))
            if self._arc_key.get(ch) != arc.key:
                # a new arc variable for the channel: a slip, a re-acquisition or the first epoch
                if ch in self._arc_key:
                    self._slip_t[ch] = t
                self._arc_key[ch] = arc.key
        slips = {(s, b): v for (s, b), v in self._slip_t.items()}
        return arcs_from_builder(builder, t, el, slips)

    def _n_held_rows(self, rec: _EpochRecord, comp: dict | None = None) -> int:
        """Accepted DD phase rows of an epoch whose two arcs are tied by holds (fixed measurements)."""
        comp = _components(self.fixer.holds) if comp is None else comp
        return sum(1 for r, a in rec.pairs if r in comp and a in comp and comp[r] == comp[a])

    def _is_fixed(self, rec: _EpochRecord, comp: dict | None = None) -> bool:
        """An epoch is fixed when at least ``min_fix`` of the DD phase measurements it USES (not rejected by
        FDE) have held integers and its residual test with the holds passed. Counting active arcs instead
        marked epochs whose phase FDE had rejected (position from code and motion only) as fixed."""
        return not rec.residual_failed and self._n_held_rows(rec, comp) >= self.p.ar.min_fix

    def _n_held(self, arcs: list[ArcInfo], uf_cache: dict | None = None) -> int:
        """DD ambiguities of ``arcs`` tied to their group's reference by the holds (through chains)."""
        comp = _components(self.fixer.holds)
        refs = {a.group: a.key for a in arcs if a.is_ref}
        n = 0
        for a in arcs:
            r = refs.get(a.group)
            if r is None or a.is_ref:
                continue
            if comp.get(a.key, a.key) == comp.get(r, r) and (a.key in comp):
                n += 1
        return n

    def _refresh_indices(self, online) -> None:
        """After a solver rebuild (QR fallback) the factor indices of the holds are stale: look them up."""
        if getattr(online, "fallbacks", 0) == self._fallbacks:
            return
        self._fallbacks = online.fallbacks
        graph = _isam(online).getFactorsUnsafe()
        where = {}
        for i in range(graph.size()):
            f = graph.at(i)
            if f is None or not isinstance(f, gtsam.BetweenFactorDouble):
                continue
            ks = tuple(f.keys())
            if len(ks) == 2:
                where[ks] = i
        for h in self.fixer.holds.values():
            h.factor_index = where.get((h.ref_key, h.tgt_key))

    def _removable(self, online, holds) -> list[int]:
        """Indices of the released holds' factors still in the solver (a fixed-lag smoother has folded the
        holds of marginalised arcs into its marginal factor: nothing to remove there)."""
        isam = _isam(online)
        graph = isam.getFactorsUnsafe()
        out = []
        for h in holds:
            i = h.factor_index
            if i is None or i >= graph.size():
                continue
            f = graph.at(i)
            if f is None or tuple(f.keys()) != (h.ref_key, h.tgt_key):
                continue
            out.append(int(i))
        return out

    # ---------------------------------------------------------------------------------------------
    def after_update(self, i: int, epoch, inc, online, builder, rejected=()) -> bool:
        """Residual test, integer resolution and holds after epoch ``i``'s update.

        Args:
            i: epoch index; epoch: the :class:`fgo_nav.records.GnssEpoch`; inc: its increment.
            online: the online solver (``Isam2Solver``/``FixedLagSolver``) after this epoch's update.
            builder: the graph builder.
            rejected: indices of ``inc.gnss`` rows rejected by FDE.

        Returns:
            True when the solver's estimate changed (holds added or removed): re-read the state.
        """
        t = float(epoch.t_gps_s)
        arcs = self._active_arcs(epoch, builder)
        rej = set(rejected)
        # accepted DD phase rows (GLONASS rows are SD phase on metre-unit arcs: never held)
        phase = [row.factor for ir, row in enumerate(inc.gnss)
                 if row.kind == "phase" and ir not in rej and not str(row.sat).startswith("R")
                 and len(row.factor.keys()) == 3]
        pairs = [tuple(f.keys())[1:] for f in phase]
        rec = _EpochRecord(t, arcs, phase if self.keep_phase else [], pairs)
        self.records.append(rec)
        self._refresh_indices(online)
        # holds whose arcs a fixed-lag smoother has marginalised live on in its marginal factor; keep the
        # bookkeeping only for arcs the solver still has
        changed = False
        remove: list[int] = []
        if self.fixer.holds and phase:
            try:
                vals = _values_for(phase, online)
                # a failed test makes the epoch float even when the worst row is on a float arc (nothing to
                # release): its fixed solution is not validated
                rec.residual_failed = not _residuals_consistent(phase, vals, self.residual_alpha)
                released = self.fixer.check_residuals(phase, vals, t, self.residual_alpha)
            except RuntimeError:
                released = []
            if released:
                rec.residual_failed = True
                self.stats["released_residual"] += len(released)
                remove = self._removable(online, released)
                self._restart_arc(builder, released)
        new_graph = gtsam.NonlinearFactorGraph()
        res = None
        arcs_ok = [a for a in arcs if online.has(a.key)]
        # no search on an epoch whose residual test just failed (an outlier or slip would bias the float)
        if not rec.residual_failed and self._needs_search(arcs_ok):
            self.stats["attempts"] += 1
            try:
                res = self.fixer.try_fix(online, online, arcs_ok, t)
            except (RuntimeError, np.linalg.LinAlgError, ValueError) as err:
                log.debug("epoch %d: integer resolution skipped (%s)", i, err)
                res = None
            if res is not None and res.accepted:
                self.stats["accepted"] += 1
                for f in res.factors:
                    new_graph.add(f)
        if new_graph.size() or remove:
            try:
                idx = _update_raw(online, new_graph, remove)
                if res is not None and res.accepted:
                    self.fixer.set_factor_indices(res, idx)
                    self.stats["holds_added"] += len(res.holds)
                changed = True
            except RuntimeError as err:
                # the update with the holds failed (ill-conditioned system): drop the new holds
                log.warning("epoch %d: adding holds failed (%s); staying float", i, str(err).splitlines()[0])
                self.stats["hold_update_failures"] += 1
                if res is not None and res.accepted:
                    self.fixer.release([h.tgt_key for h in res.holds], t)
        n_held = self._n_held_rows(rec)
        self.n_fixed_dd_online.append(n_held)
        self.fixed_online.append(self._is_fixed(rec))
        return changed

    def _restart_arc(self, builder, released) -> None:
        """Open a new arc variable for the suspect channel from the next epoch on.

        The residual test fails on an undetected slip as well as on a wrong integer; in both cases the float
        arc variable is spoiled (it averages phases before and after the slip), so it is not searched again:
        the builder starts a fresh arc (new variable, weak prior) as it does after a detected slip.
        """
        common = set.intersection(*[{h.ref_key, h.tgt_key} for h in released])
        suspect = released[0].tgt_key if released[0].tgt_key in common else next(iter(common), None)
        for ch, arc in list(builder.arcs.items()):
            if arc.key == suspect:
                del builder.arcs[ch]
                self.stats["arcs_restarted"] = self.stats.get("arcs_restarted", 0) + 1

    def _unheld(self, arcs: list[ArcInfo]) -> list[int]:
        """Keys of the fixable non-reference arcs not tied to their group's reference by holds."""
        comp = _components(self.fixer.holds)
        refs = {a.group: a.key for a in arcs if a.is_ref}
        out = []
        for a in arcs:
            r = refs.get(a.group)
            if r is None or a.is_ref or a.system not in ("G", "E", "C", "J"):
                continue
            if not (a.key in comp and comp[a.key] == comp.get(r)):
                out.append(a.key)
        return out

    def _needs_search(self, arcs: list[ArcInfo]) -> bool:
        return bool(self._unheld(arcs))

    def epoch_fixed(self, i: int) -> bool:
        """Fixed status of epoch ``i`` (online: right after its update; batch: after :meth:`after_batch`)."""
        return bool(self.fixed_online[i])

    # ---------------------------------------------------------------------------------------------
    def after_batch(self, graph: gtsam.NonlinearFactorGraph, float_result: gtsam.Values,
                    max_iterations: int = 100) -> tuple[gtsam.Values, dict]:
        """Add the holds to the campaign graph, re-solve, revise by per-epoch residual tests (module docstring).

        Args:
            graph: the float campaign graph (without holds).
            float_result: its Levenberg-Marquardt solution.
            max_iterations: LM iterations per solve.

        Returns:
            ``(values, info)``; ``self.fixed_online`` is replaced by the batch fixed status of each epoch.
        """
        from fgo_nav.estimators.solvers import batch_optimize

        info = {"holds_forward": len(self.fixer.holds), "rounds": 0}
        result = float_result
        have = set(int(k) for k in float_result.keys())
        for rnd in range(self.batch_rounds + 1):
            # holds on arcs missing from the graph cannot be applied (should not happen)
            for key in [k for k, h in self.fixer.holds.items() if h.ref_key not in have or h.tgt_key not in have]:
                del self.fixer.holds[key]
            if not self.fixer.holds:
                result = float_result
                break
            g2 = gtsam.NonlinearFactorGraph(graph)
            g2.push_back(self.fixer.hold_graph())
            result, binfo = batch_optimize(g2, float_result, max_iterations)
            info["rounds"] = rnd + 1
            info["lm_iterations_fixed"] = info.get("lm_iterations_fixed", 0) + binfo.iterations
            if not self.keep_phase or rnd == self.batch_rounds:
                break
            released = []
            for rec in self.records:
                if not rec.phase or not self.fixer.holds:
                    continue
                rel = self.fixer.check_residuals(rec.phase, result, rec.t_s, self.residual_alpha)
                released.extend(rel)
            if not released:
                break
            self.stats["released_batch"] += len(released)
            log.info("batch revision round %d: released %d holds", rnd + 1, len(released))
        if self.batch_refix:
            result = self._smoothed_refix(graph, result, max_iterations, info)
        info["holds_final"] = len(self.fixer.holds)
        if self.keep_phase and self.fixer.holds:
            # the fixed status of each epoch also needs its residual test on the final smoothed solution
            for rec in self.records:
                rec.residual_failed = bool(rec.phase) and not _residuals_consistent(rec.phase, result,
                                                                                    self.residual_alpha)
        comp = _components(self.fixer.holds)
        self.fixed_online = [self._is_fixed(rec, comp) for rec in self.records]
        info["epochs_failing_residual_test"] = int(sum(r.residual_failed for r in self.records))
        return result, info

    def _smoothed_refix(self, graph, result, max_iterations: int, info: dict):
        """Second search on the SMOOTHED float: epochs still not fixed get LAMBDA with the campaign's
        covariance (all data before and after), then one re-solve and one residual revision.

        The joint marginals come from an iSAM2 built with QR on the whole graph (Cholesky of a campaign-long
        graph fails on conditioning alone, clocks in seconds). Epochs with the same set of unheld arcs are
        searched once (same variables, same smoothed values).
        """
        from fgo_nav.estimators.solvers import batch_optimize, isam2_params

        comp = _components(self.fixer.holds)
        todo = [rec for rec in self.records if self._n_held_rows(rec, comp) < self.p.ar.min_fix]
        info["refix_epochs"] = len(todo)
        if not todo:
            return result
        g2 = gtsam.NonlinearFactorGraph(graph)
        g2.push_back(self.fixer.hold_graph())
        try:
            isam = gtsam.ISAM2(isam2_params(qr=True, relinearize=False))
            isam.update(g2, result)
        except RuntimeError as err:
            log.warning("batch re-fix skipped: smoothed covariance failed (%s)", str(err).splitlines()[0])
            return result
        p0 = self.fixer.p
        # consecutive calls see the same smoothed values: confirmation means nothing here
        self.fixer.p = replace(p0, confirm_calls=1)
        have = set(int(k) for k in result.keys())
        tried: set = set()
        new = []
        try:
            for rec in todo:
                arcs = [a for a in rec.arcs if a.key in have]
                sig = frozenset(self._unheld(arcs))
                if not sig or sig in tried:
                    continue
                tried.add(sig)
                try:
                    res = self.fixer.try_fix(result, isam, arcs, rec.t_s)
                except (RuntimeError, np.linalg.LinAlgError, ValueError):
                    continue
                if res.accepted:
                    new.extend(res.holds)
        finally:
            self.fixer.p = p0
        info["refix_searches"] = len(tried)
        info["refix_holds"] = len(new)
        if not new:
            return result
        g3 = gtsam.NonlinearFactorGraph(graph)
        g3.push_back(self.fixer.hold_graph())
        result, binfo = batch_optimize(g3, result, max_iterations)
        info["lm_iterations_fixed"] = info.get("lm_iterations_fixed", 0) + binfo.iterations
        released = []
        for rec in self.records:
            if rec.phase and self.fixer.holds:
                released.extend(self.fixer.check_residuals(rec.phase, result, rec.t_s, self.residual_alpha))
        if released:
            self.stats["released_batch"] += len(released)
            g4 = gtsam.NonlinearFactorGraph(graph)
            g4.push_back(self.fixer.hold_graph())
            result, binfo = batch_optimize(g4, result, max_iterations)
        return result

    # ---------------------------------------------------------------------------------------------
    def report(self) -> dict:
        """The ``ambiguity_fixing`` block of ``Solution.stats`` (and metrics.json)."""
        fixed = np.asarray(self.fixed_online, bool)
        out = dict(self.stats)
        out["holds_in_force"] = len(self.fixer.holds)
        out["fixed_epochs"] = int(fixed.sum())
        out["ratio_threshold_rule"] = self.p.ar.ratio_rule
        out["confirm_calls"] = int(self.p.confirm_calls)
        out["glonass"] = "float (FDMA: DDs are not integers of one wavelength; receiver ICBs)"
        return out

    def fix_log(self) -> list:
        """Accepted integers ``(t_s, ref_sat, tgt_sat, band, dd_cyc)`` (for the wrong-integer rate)."""
        return [(r["t_s"], *f) for r in self.fixer.log if r["accepted"] for f in r.get("fixed", [])]


def _residuals_consistent(factors, values, alpha: float) -> bool:
    """Global chi-square test of whitened residuals (the test of ``AmbiguityFixer.check_residuals``)."""
    from scipy import stats

    w2 = np.array([2.0 * f.error(values) for f in factors])
    return bool(w2.sum() <= stats.chi2.ppf(1.0 - alpha, len(w2)))


def _components(holds: dict) -> dict:
    """{arc key: component representative} of the hold graph (union-find)."""
    parent: dict = {}

    def find(a):
        parent.setdefault(a, a)
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for h in holds.values():
        ra, rb = find(h.ref_key), find(h.tgt_key)
        if ra != rb:
            parent[ra] = rb
    return {k: find(k) for k in list(parent)}
