"""Fix-and-hold of integer ambiguities in the factor graph.

Design
------
The graph's phase variables are rover-base single-difference (SD) ambiguity ARCS in cycles (``N(j)`` in
:mod:`fgo_nav.estimators.graph`): one variable per continuous arc, and the double-difference (DD) phase
factors see ``N_ref - N_tgt``. Within one group (system, band) the difference of ANY two SD arcs is an
integer (the receiver phase offsets are common to the group and cancel), even for arcs that never overlap
in time, because the graph links them through chains of simultaneous DDs. So:

* :meth:`AmbiguityFixer.try_fix` takes the current estimate and joint marginal covariance of the arcs of
  an epoch (or, in batch, of the whole campaign), forms per group ``dd_j = N_j - N_ref`` for every arc not
  already tied to the reference by held fixes, resolves them with LAMBDA, validates (ratio with an
  n-adaptive threshold, bootstrapped success rate, chi-square bound on the cost increase, partial
  resolution; :mod:`fgo_nav.ambiguity`) and returns the accepted integers as tight
  ``BetweenFactorDouble(ref_key, tgt_key, dd, hold_sigma_cyc)`` (``N_tgt - N_ref = dd``) to add to the graph.
* A fix on an arc holds for the whole arc: the arc is one variable, so the smoother carries it backwards
  to the arc's first epoch. A slip makes a new arc variable (builder), which is searched again; the old
  hold stays valid for the old variable and needs no release.
* :meth:`AmbiguityFixer.release` drops the holds touching given arcs (a slip found after the fact on an arc
  that was continued); :meth:`AmbiguityFixer.check_residuals` runs the per-epoch residual test of the DD
  phase factors with the holds and releases the suspect one. The caller removes the released factors
  (iSAM2: ``removeFactorIndices`` with the indices recorded by :meth:`AmbiguityFixer.set_factor_indices`;
  these go stale when a solver rebuilds itself, e.g. the fixed-lag QR fallback, so look them up again there;
  batch: rebuild the graph with :meth:`AmbiguityFixer.hold_graph`). Released arcs are not re-fixed for
  ``cooldown_s``.
* :func:`batch_fix_and_hold` drives the batch case: float LM, marginals, one LAMBDA over all arcs of each
  group against one anchor arc, re-solve with the holds, residual test (:func:`fgo_nav.ambiguity.
  fixed_cost_consistent`), release everything if it fails.

GLONASS policy: GLONASS arcs (system ``"R"``) are never fixed. The graph carries them in METRES with the
phase inter-channel bias absorbed (FDMA: different wavelengths, so the DD of SD ambiguities is not an
integer times one wavelength, and the receiver-dependent inter-frequency phase biases do not cancel
between receiver types). They could be fixed for identical rover/base receivers (zero phase ICB) with a
per-frequency SD formulation in cycles, which the graph does not have; keeping them float is the safe choice.
"""

from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import gtsam
import numpy as np

from fgo_nav.ambiguity import ArParams, ArResult, fixed_cost_consistent, resolve
from fgo_nav.errors import InputFileError

log = logging.getLogger(__name__)

FIXABLE_SYSTEMS = ("G", "E", "C", "J")


@dataclass(frozen=True)
class ArcInfo:
    """One SD ambiguity arc offered to the fixer.

    Attributes:
        key: GTSAM key of the SD ambiguity variable [cycles].
        sat: satellite (``"G05"``); system: ``"G"``, ``"E"``, ...; band: ``"L1"``.
        is_ref: this arc is the group's reference (the DD factors' reference satellite); when no arc of a
            group is flagged, the highest one is taken.
        el_rad: current elevation [rad] (NaN unknown).
        slip_t_s: time of the last detected slip or re-acquisition of the channel [s] (NaN none).
    """

    key: int
    sat: str
    system: str
    band: str
    is_ref: bool = False
    el_rad: float = math.nan
    slip_t_s: float = math.nan

    @property
    def group(self) -> tuple[str, str]:
        return (self.system, self.band)


@dataclass(frozen=True)
class FixerParams:
    """Fix-and-hold parameters.

    Attributes:
        ar: LAMBDA acceptance rules (:class:`fgo_nav.ambiguity.ArParams`).
        hold_sigma_cyc: sigma of a hold constraint [cycles].
        low_elev_deg: arcs below this elevation are dropped first by partial resolution [deg].
        recent_slip_s: arcs slipped less than this ago are dropped before low ones [s].
        cooldown_s: a released arc is not fixed again for this long [s].
        residual_alpha: significance of the cost-increase test after fixing.
        confirm_calls: an integer becomes a hold only after the same value was accepted in this many
            consecutive calls (RTKLIB's ``arminfix`` idea: a biased float rarely passes several epochs in a
            row with the same integers); 1 holds at once.
        fix_glonass: must stay False (module docstring); True raises.
    """

    ar: ArParams = field(default_factory=ArParams)
    hold_sigma_cyc: float = 0.01
    low_elev_deg: float = 15.0
    recent_slip_s: float = 10.0
    cooldown_s: float = 30.0
    residual_alpha: float = 1e-3
    confirm_calls: int = 1
    fix_glonass: bool = False

    @classmethod
    def from_config(cls, cfg, **overrides) -> FixerParams:
        """From a :class:`fgo_nav.config.AmbiguityConfig`."""
        kw = {"ar": ArParams.from_config(cfg), "hold_sigma_cyc": cfg.hold_sigma_cyc}
        kw.update(overrides)
        return cls(**kw)


@dataclass
class Hold:
    """One accepted integer: ``N_tgt - N_ref = dd_cyc`` held with a tight factor."""

    ref_key: int
    tgt_key: int
    dd_cyc: int
    ref_sat: str
    tgt_sat: str
    system: str
    band: str
    t_fixed_s: float
    factor: gtsam.BetweenFactorDouble
    factor_index: int | None = None


@dataclass
class FixResult:
    """Outcome of one :meth:`AmbiguityFixer.try_fix`.

    Attributes:
        accepted: new integers were accepted.
        dd_fixed: {(ref_key, tgt_key): integer} of the NEW holds.
        factors: their hold factors, to add to the graph (same order as ``holds``).
        holds: the new :class:`Hold` records.
        ratio, threshold, success_rate, n_fixed: of the (last) set tested (:class:`ArResult`).
        n_candidates: DD ambiguities offered to LAMBDA.
        n_held: holds in force after this call (old + new).
        reason: why nothing was fixed ("" when accepted).
        t_s: epoch time [s].
    """

    accepted: bool
    dd_fixed: dict
    factors: list
    holds: list
    ratio: float
    threshold: float
    success_rate: float
    n_fixed: int
    n_candidates: int
    n_held: int
    reason: str = ""
    t_s: float = math.nan


class _UnionFind:
    def __init__(self):
        self.parent: dict = {}

    def find(self, a):
        self.parent.setdefault(a, a)
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a, b):
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[ra] = rb


def _read_values(values, keys: list[int]) -> np.ndarray:
    if isinstance(values, gtsam.Values):
        return np.array([values.atDouble(k) for k in keys])
    if isinstance(values, dict):
        return np.array([float(values[k]) for k in keys])
    if hasattr(values, "estimate"):
        return np.array([values.estimate(k, "double") for k in keys])
    raise TypeError(f"values must be gtsam.Values, a dict or a solver, got {type(values).__name__}")


def _joint_cov(marginals_or_cov, keys: list[int], all_keys: list[int]) -> np.ndarray:
    """Joint covariance of ``keys`` from a matrix (ordered like ``all_keys``), gtsam.Marginals, an ISAM2,
    a solver with ``joint_marginal`` (returning {(a, b): block} or the full matrix in the order of ``keys``)
    or a callable returning a matrix ordered like ``keys``."""
    src = marginals_or_cov
    if callable(src) and not hasattr(src, "joint_marginal") and not isinstance(src, (gtsam.Marginals, gtsam.ISAM2)):
        src = src(keys)
    if isinstance(src, np.ndarray):
        # a matrix from the caller is ordered like all_keys (the arcs), one from a callable like keys
        order = all_keys if src is marginals_or_cov else keys
        if src.shape != (len(order), len(order)):
            raise ValueError(f"covariance has shape {src.shape}, expected ({len(order)}, {len(order)})")
        pos = {k: i for i, k in enumerate(order)}
        idx = [pos[k] for k in keys]
        return np.asarray(src, float)[np.ix_(idx, idx)]
    if isinstance(src, (gtsam.Marginals, gtsam.ISAM2)):
        jm = src.jointMarginalCovariance(gtsam.KeyVector(keys))
        blocks = {(a, b): np.asarray(jm.at(a, b)) for a in keys for b in keys}
    elif hasattr(src, "joint_marginal"):
        blocks = src.joint_marginal(keys)
        if not isinstance(blocks, dict):
            # the solvers' full matrix, blocks in the order of keys (scalar ambiguity keys: 1x1 blocks)
            q = np.asarray(blocks, float)
            if q.shape != (len(keys), len(keys)):
                raise ValueError(f"joint marginal has shape {q.shape}, expected ({len(keys)}, {len(keys)})")
            return 0.5 * (q + q.T)
    elif isinstance(src, dict):
        blocks = src
    else:
        raise TypeError(f"cannot read a covariance from {type(src).__name__}")
    n = len(keys)
    q = np.zeros((n, n))
    for i, a in enumerate(keys):
        for j, b in enumerate(keys):
            q[i, j] = float(np.asarray(blocks[(a, b)]).reshape(-1)[0])
    return 0.5 * (q + q.T)


class AmbiguityFixer:
    """Fix-and-hold bookkeeping over SD ambiguity arcs (module docstring)."""

    def __init__(self, params: FixerParams | None = None):
        self.p = params or FixerParams()
        if self.p.fix_glonass:
            raise ValueError("GLONASS ambiguity fixing is not supported (metre-unit SD arcs, see module docstring)")
        self.holds: dict = {}
        self._released_t: dict = {}
        self._pending: dict = {}         # (ref_key, tgt_key) -> (integer, consecutive accepted calls)
        self.log: list[dict] = []

    # ---------------------------------------------------------------------------------------------
    def _components(self, group) -> _UnionFind:
        uf = _UnionFind()
        for h in self.holds.values():
            if (h.system, h.band) == group:
                uf.union(h.ref_key, h.tgt_key)
        return uf

    def is_held(self, key: int) -> bool:
        """The arc takes part in at least one hold."""
        return any(key in (h.ref_key, h.tgt_key) for h in self.holds.values())

    def held_integer(self, ref_key: int, tgt_key: int) -> int | None:
        """``N_tgt - N_ref`` implied by the holds (through chains), or None."""
        # breadth-first over the hold graph with signed edges
        adj: dict = {}
        for h in self.holds.values():
            adj.setdefault(h.ref_key, []).append((h.tgt_key, h.dd_cyc))
            adj.setdefault(h.tgt_key, []).append((h.ref_key, -h.dd_cyc))
        seen = {ref_key: 0}
        todo = [ref_key]
        while todo:
            a = todo.pop()
            for b, w in adj.get(a, []):
                if b not in seen:
                    seen[b] = seen[a] + w
                    todo.append(b)
        return seen.get(tgt_key)

    # ---------------------------------------------------------------------------------------------
    def try_fix(self, values, marginals_or_cov, arcs: list[ArcInfo], t: float = math.nan) -> FixResult:
        """Resolve the DD ambiguities of ``arcs`` not yet held and return the new hold factors.

        Args:
            values: current estimate (``gtsam.Values``, {key: value} or a solver with ``estimate``).
            marginals_or_cov: joint covariance source of the arc keys: ``gtsam.Marginals``, ``gtsam.ISAM2``,
                a solver with ``joint_marginal(keys)``, a callable ``keys -> cov``, or an (m, m) matrix
                ordered like ``arcs``.
            arcs: the arcs of this epoch (or all arcs in batch), with one reference per group.
            t: epoch time [s] (recency of slips, cooldown of released arcs, log).

        Returns:
            :class:`FixResult` (add ``result.factors`` to the graph when ``result.accepted``).
        """
        p = self.p
        groups: dict = {}
        for a in arcs:
            if a.system not in FIXABLE_SYSTEMS:
                continue
            groups.setdefault(a.group, []).append(a)
        pairs = []          # (ref ArcInfo, tgt ArcInfo)
        for g, members in groups.items():
            if len(members) < 2:
                continue
            refs = [a for a in members if a.is_ref]
            ref = refs[0] if refs else max(members, key=lambda a: (np.nan_to_num(a.el_rad, nan=-9.0), -a.key))
            uf = self._components(g)
            root = uf.find(ref.key)
            for a in members:
                if a.key == ref.key or uf.find(a.key) == root:
                    continue
                released = self._released_t.get(a.key)
                if released is not None and math.isfinite(t) and t - released < p.cooldown_s:
                    continue
                pairs.append((ref, a))
        n_dd = len(pairs)
        # min_fix counts the solution's fixed ambiguities: holds in force on these arcs count towards it
        keys_here = {a.key for g in groups.values() for a in g}
        n_held_here = sum(1 for h in self.holds.values() if h.tgt_key in keys_here and h.ref_key in keys_here)
        need = max(1, p.ar.min_fix - n_held_here)
        ar = replace(p.ar, min_fix=need)
        empty = FixResult(False, {}, [], [], math.nan, math.nan, math.nan, 0, n_dd, len(self.holds), t_s=t)
        if n_dd < need:
            empty.reason = f"{n_dd} DD ambiguities to resolve (< {need})"
            self._log(empty)
            return empty
        sd_keys = []
        for r, a in pairs:
            for k in (r.key, a.key):
                if k not in sd_keys:
                    sd_keys.append(k)
        arc_keys = [a.key for a in arcs]
        a_sd = _read_values(values, sd_keys)
        q_sd = _joint_cov(marginals_or_cov, sd_keys, arc_keys)
        col = {k: i for i, k in enumerate(sd_keys)}
        tmat = np.zeros((n_dd, len(sd_keys)))
        for i, (r, a) in enumerate(pairs):
            tmat[i, col[a.key]] = 1.0
            tmat[i, col[r.key]] = -1.0
        a_dd = tmat @ a_sd
        q_dd = tmat @ q_sd @ tmat.T
        prio = np.zeros(n_dd)
        for i, (r, a) in enumerate(pairs):
            if math.isfinite(a.slip_t_s) and math.isfinite(t) and t - a.slip_t_s < p.recent_slip_s:
                prio[i] = 2.0
            elif math.isfinite(a.el_rad) and a.el_rad < math.radians(p.low_elev_deg):
                prio[i] = 1.0
        res: ArResult = resolve(a_dd, q_dd, ar, prio)
        out = FixResult(res.accepted, {}, [], [], res.ratio, res.threshold, res.success_rate, res.n_fixed, n_dd,
                        len(self.holds), res.reason, t)
        if res.accepted and p.confirm_calls > 1:
            pending = {}
            for i in np.flatnonzero(res.fixed_mask):
                r, a = pairs[i]
                dd = round(float(res.a_fixed[i]))
                prev = self._pending.get((r.key, a.key))
                pending[(r.key, a.key)] = (dd, prev[1] + 1 if prev is not None and prev[0] == dd else 1)
            self._pending = pending
            confirmed = [i for i in np.flatnonzero(res.fixed_mask)
                         if pending[(pairs[i][0].key, pairs[i][1].key)][1] >= p.confirm_calls]
            if len(confirmed) < need:
                confirmed = []
                out.accepted = False
                out.reason = f"awaiting confirmation ({max(c for _, c in pending.values())}/{p.confirm_calls})"
            mask = np.zeros(n_dd, bool)
            mask[confirmed] = True
            out.n_fixed = len(confirmed)
        else:
            if not res.accepted:
                self._pending = {}
            mask = res.fixed_mask
        if out.accepted:
            nm = gtsam.noiseModel.Isotropic.Sigma(1, p.hold_sigma_cyc)
            for i in np.flatnonzero(mask):
                r, a = pairs[i]
                dd = round(float(res.a_fixed[i]))
                self._pending.pop((r.key, a.key), None)
                f = gtsam.BetweenFactorDouble(r.key, a.key, float(dd), nm)
                h = Hold(r.key, a.key, dd, r.sat, a.sat, a.system, a.band, t, f)
                self.holds[(r.key, a.key)] = h
                out.holds.append(h)
                out.factors.append(f)
                out.dd_fixed[(r.key, a.key)] = dd
            out.n_held = len(self.holds)
        self._log(out)
        return out

    def _log(self, res: FixResult) -> None:
        self.log.append({"t_s": res.t_s, "accepted": res.accepted, "n_fixed": res.n_fixed,
                         "n_candidates": res.n_candidates, "n_held": res.n_held, "ratio": res.ratio,
                         "threshold": res.threshold, "success_rate": res.success_rate, "reason": res.reason,
                         "fixed": [(h.ref_sat, h.tgt_sat, h.band, h.dd_cyc) for h in res.holds]})

    # ---------------------------------------------------------------------------------------------
    def set_factor_indices(self, result: FixResult, indices) -> None:
        """Record the graph indices of ``result.factors`` (e.g. ``ISAM2Result.getNewFactorsIndices()``)."""
        for h, i in zip(result.holds, list(indices)):
            h.factor_index = int(i)

    def release(self, arc_keys, t: float = math.nan) -> list[Hold]:
        """Drop the holds touching any of ``arc_keys``; returns them (remove their factors from the graph)."""
        ks = {int(k) for k in arc_keys}
        out = [h for pk, h in self.holds.items() if h.ref_key in ks or h.tgt_key in ks]
        for h in out:
            del self.holds[(h.ref_key, h.tgt_key)]
            # the reference of a group is shared by all its holds: only the target is put on cooldown
            self._released_t[h.tgt_key] = t
        if out:
            log.info("released %d held ambiguities", len(out))
        return out

    def release_all(self, t: float = math.nan) -> list[Hold]:
        """Drop every hold."""
        return self.release({k for h in self.holds.values() for k in (h.ref_key, h.tgt_key)}, t)

    def check_residuals(self, phase_factors, values, t: float = math.nan, alpha: float = 1e-4) -> list[Hold]:
        """Residual test of one epoch's DD phase factors with the holds in force; releases a suspect hold.

        Global test: the sum of squared whitened residuals against ``chi2^-1_{1-alpha}(n)`` (n factors; the
        residual degrees of freedom are fewer, so the test is conservative). When it fails, the factor with the
        largest whitened residual names the suspect arc: the holds on it are released (on its target arc when
        it is held, on nothing when it is float, which then absorbs the misfit by itself). A wrong integer
        shows up as a residual of about one wavelength over the DD sigma (tens of sigmas at L1), so one
        release per epoch and call is enough; call again on the next epoch.

        Args:
            phase_factors: this epoch's DD phase factors (keys ``(pos, amb_ref, amb_tgt)``).
            values: the estimate with the holds (``gtsam.Values``).
            t: epoch time [s] (cooldown of the released arc).
            alpha: false-alarm probability of the global test.

        Returns:
            The released holds (remove their factors from the graph).
        """
        factors = list(phase_factors)
        if not factors or not self.holds:
            return []
        w2 = np.array([2.0 * f.error(values) for f in factors])
        from scipy import stats

        if w2.sum() <= stats.chi2.ppf(1.0 - alpha, len(w2)):
            return []
        worst = factors[int(np.argmax(w2))]
        keys = list(worst.keys())
        tgt_key = keys[-1]
        if not self.is_held(tgt_key):
            return []
        suspects = [h for h in self.holds.values() if tgt_key in (h.ref_key, h.tgt_key)]
        for h in suspects:
            del self.holds[(h.ref_key, h.tgt_key)]
        self._released_t[tgt_key] = t
        log.info("residual test failed (max whitened residual %.1f): released %d holds", math.sqrt(w2.max()),
                 len(suspects))
        return suspects

    def hold_graph(self) -> gtsam.NonlinearFactorGraph:
        """All holds in force as a graph (batch: add to the float graph)."""
        g = gtsam.NonlinearFactorGraph()
        for h in self.holds.values():
            g.add(h.factor)
        return g

    def removal_indices(self, holds: list[Hold]) -> list[int]:
        """Graph indices of released holds (those recorded by :meth:`set_factor_indices`)."""
        return [h.factor_index for h in holds if h.factor_index is not None]


# ------------------------------------------------------------------------------------------------
# Graph glue (duck-typed on GraphBuilder's bookkeeping, so that graph.py needs no import of this module)
def arcs_from_builder(builder, t_s: float, el_rad_by_sat: dict | None = None,
                      slip_t_by_channel: dict | None = None) -> list[ArcInfo]:
    """The SD arcs in use at epoch ``t_s`` from a :class:`fgo_nav.estimators.graph.GraphBuilder`.

    Reads ``builder.arcs`` ({(sat, band): arc with ``key``, ``last_t``, ``metres``}) and ``builder.refs``
    ({(system, band): reference satellite}); metre-unit (GLONASS) arcs are left out.

    Args:
        builder: the graph builder, after ``build_epoch`` of this epoch.
        t_s: epoch time [s] (arcs whose ``last_t`` is this epoch are the active ones).
        el_rad_by_sat: {sat: elevation [rad]} of this epoch (partial resolution drops low ones first).
        slip_t_by_channel: {(sat, band): time of the last slip/new arc [s]}.
    """
    el = el_rad_by_sat or {}
    slips = slip_t_by_channel or {}
    out = []
    for (sat, band), arc in builder.arcs.items():
        if arc.metres or arc.last_t != t_s:
            continue
        system = sat[0]
        out.append(ArcInfo(arc.key, sat, system, str(band), builder.refs.get((system, str(band))) == sat,
                           float(el.get(sat, math.nan)), float(slips.get((sat, band), math.nan))))
    return out


def n_fixed_dd(fixer: AmbiguityFixer, arcs: list[ArcInfo]) -> int:
    """Number of this epoch's DD ambiguities (non-reference arcs) whose integer is held.

    An epoch counts as fixed (RTKLIB Q = 1) when this is at least ``fixer.p.ar.min_fix``.
    """
    refs = {a.group: a.key for a in arcs if a.is_ref}
    return sum(1 for a in arcs if not a.is_ref and a.group in refs
               and fixer.held_integer(refs[a.group], a.key) is not None)


# ------------------------------------------------------------------------------------------------
# Batch
@dataclass
class BatchFixInfo:
    """What :func:`batch_fix_and_hold` did."""

    fix: FixResult
    chi2_float: float
    chi2_fixed: float
    cost_ok: bool
    cost_bound: float
    released: bool


def _lm(graph, initial, max_iterations):
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(int(max_iterations))
    p.setRelativeErrorTol(1e-8)
    p.setAbsoluteErrorTol(1e-10)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, p).optimize()


def batch_fix_and_hold(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, arcs: list[ArcInfo],
                       fixer: AmbiguityFixer, max_iterations: int = 100, float_values: gtsam.Values | None = None):
    """Batch fixing over a whole campaign: float solve, LAMBDA over all arcs, re-solve with holds, test.

    ``arcs`` lists every SD arc of the campaign, one flagged ``is_ref`` per group (the anchor: e.g. the
    longest arc). A fix on an arc applies along the whole arc (one variable).

    Args:
        graph: the float graph (without holds).
        initial: initial values.
        arcs: all arcs with one anchor per group.
        fixer: the :class:`AmbiguityFixer` (its holds are added to; released if the residual test fails).
        max_iterations: LM iterations per solve.
        float_values: an already optimised float solution (skips the first solve).

    Returns:
        ``(values, BatchFixInfo)``: the fixed solution when accepted and consistent, else the float one.
    """
    flt = float_values if float_values is not None else _lm(graph, initial, max_iterations)
    chi2_float = 2.0 * graph.error(flt)
    try:
        marg = gtsam.Marginals(graph, flt)
    except RuntimeError as err:
        # Cholesky of a campaign-long graph can fail on conditioning alone (clocks in seconds) where LM,
        # which damps, succeeded: stay float rather than guess a covariance
        log.warning("batch fixing skipped: marginal covariances failed (%s)", str(err).strip().splitlines()[0])
        fix = FixResult(False, {}, [], [], math.nan, math.nan, math.nan, 0, 0, len(fixer.holds),
                        "marginal covariances failed")
        return flt, BatchFixInfo(fix, chi2_float, math.nan, False, math.nan, False)
    fix = fixer.try_fix(flt, marg, arcs)
    if not fix.accepted:
        return flt, BatchFixInfo(fix, chi2_float, math.nan, False, math.nan, False)
    g2 = gtsam.NonlinearFactorGraph(graph)
    g2.push_back(fixer.hold_graph())
    fixed = _lm(g2, flt, max_iterations)
    chi2_fixed = 2.0 * graph.error(fixed)
    ok, _, bound = fixed_cost_consistent(chi2_float, chi2_fixed, len(fixer.holds), fixer.p.residual_alpha)
    if not ok:
        log.info("batch fix rejected by the residual test (chi2 %.1f -> %.1f, bound %.1f)", chi2_float,
                 chi2_fixed, bound)
        fixer.release([k for pair in fix.dd_fixed for k in pair])
        return flt, BatchFixInfo(fix, chi2_float, chi2_fixed, False, bound, True)
    return fixed, BatchFixInfo(fix, chi2_float, chi2_fixed, True, bound, False)


# ------------------------------------------------------------------------------------------------
# Metrics
def load_truth_ambiguities(path) -> dict:
    """Read the simulator's ``ambiguities.csv`` (:func:`fgo_nav.sim.campaign._write_ambiguities`).

    Returns:
        {(sat, receiver, band): [(arc_start_gps_s, arc_end_gps_s, N_cycles), ...]} with receiver
        ``"rover"``/``"base"``.

    Raises:
        InputFileError: missing columns or unparsable rows.
    """
    path = Path(path)
    out: dict = {}
    with open(path, newline="") as fh:
        rd = csv.reader(fh)
        header = next(rd, None)
        need = ["sat", "receiver", "band", "arc_start_gps_s", "arc_end_gps_s", "N_cycles"]
        if header is None or [h.strip() for h in header[:6]] != need:
            raise InputFileError(path, f"expected header {','.join(need)}, found {header}", 1)
        for ln, row in enumerate(rd, start=2):
            if not row:
                continue
            try:
                key = (row[0].strip(), row[1].strip(), row[2].strip())
                out.setdefault(key, []).append((float(row[3]), float(row[4]), int(row[5])))
            except (ValueError, IndexError) as err:
                raise InputFileError(path, f"bad row {row}: {err}", ln) from err
    return out


def truth_sd(truth: dict, sat: str, band: str, t_s: float, tol_s: float = 0.01) -> int | None:
    """True rover-minus-base SD ambiguity [cycles] at ``t_s`` (None when either receiver has no arc)."""
    vals = []
    for rx in ("rover", "base"):
        n = None
        for t0, t1, nn in truth.get((sat, rx, band), ()):
            if t0 - tol_s <= t_s <= t1 + tol_s:
                n = nn
                break
        if n is None:
            return None
        vals.append(n)
    return vals[0] - vals[1]


def truth_dd(truth: dict, ref_sat: str, tgt_sat: str, band: str, t_s: float) -> int | None:
    """True DD ambiguity ``N_tgt - N_ref`` (SD, rover minus base) at ``t_s``, or None."""
    a = truth_sd(truth, tgt_sat, band, t_s)
    b = truth_sd(truth, ref_sat, band, t_s)
    return None if a is None or b is None else a - b


def fix_metrics(solution, reference=None, truth_ambiguities=None, fix_log=None, max_dt_s: float = 0.05,
                offset_enu_m=None, wrong_fix_m: float = 0.3) -> dict:
    """Fix statistics of a solution.

    Args:
        solution: :class:`fgo_nav.records.Solution` (fixed epochs have ``quality == 1``).
        reference: :class:`fgo_nav.records.Trajectory` truth/reference, or None.
        truth_ambiguities: path of the simulator's ``ambiguities.csv`` or its :func:`load_truth_ambiguities`
            dict; with ``fix_log`` gives the wrong-integer rate.
        fix_log: accepted fixes, rows ``(t_s, ref_sat, tgt_sat, band, dd_cyc)`` or the
            :attr:`AmbiguityFixer.log` (list of dicts).
        max_dt_s: time matching tolerance to the reference [s].
        offset_enu_m: constant offset of the reference removed from the errors [m].
        wrong_fix_m: a fixed epoch farther than this (3-D) from the reference is a wrong fix [m].

    Returns:
        dict with ``n_epochs``, ``fix_rate``, ``time_to_first_fix_s``, ``fix_rate_after_first_fix``,
        ``n_fixed``, and with a reference ``wrong_fix_rate`` (fixed epochs beyond ``wrong_fix_m`` over fixed
        matched epochs), ``n_wrong_fix``, ``fixed_h_p95_m``; with truth ambiguities ``wrong_integer_rate``,
        ``n_integers_checked``.
    """
    t = np.asarray(solution.t_gps_s, float)
    valid = np.isfinite(t) & np.all(np.isfinite(solution.pos_ecef_m), axis=1)
    q = np.asarray(solution.quality)
    fixed = valid & (q == 1)
    n = int(valid.sum())
    out: dict = {"n_epochs": n, "n_fixed": int(fixed.sum()),
                 "fix_rate": float(fixed.sum() / n) if n else math.nan}
    if fixed.any():
        t0 = float(np.min(t[valid]))
        tf = float(np.min(t[fixed]))
        out["time_to_first_fix_s"] = tf - t0
        after = valid & (t >= tf)
        out["fix_rate_after_first_fix"] = float(fixed[after].sum() / after.sum())
    else:
        out["time_to_first_fix_s"] = math.nan
        out["fix_rate_after_first_fix"] = math.nan
    if reference is not None:
        from fgo_nav.evaluate import horizontal_errors
        m = horizontal_errors(solution, reference, max_dt_s, offset_enu_m)
        fx = np.asarray(q)[m.sol_index] == 1
        err3 = np.linalg.norm(m.err_enu_m, axis=1)
        nf = int(fx.sum())
        out["n_fixed_matched"] = nf
        out["n_wrong_fix"] = int((fx & (err3 > wrong_fix_m)).sum())
        out["wrong_fix_rate"] = float(out["n_wrong_fix"] / nf) if nf else math.nan
        out["fixed_h_p95_m"] = float(np.percentile(m.horizontal_m[fx], 95)) if nf else math.nan
    if truth_ambiguities is not None and fix_log is not None:
        truth = truth_ambiguities if isinstance(truth_ambiguities, dict) else load_truth_ambiguities(truth_ambiguities)
        rows = []
        for r in fix_log:
            if isinstance(r, dict):
                rows.extend((r["t_s"], *f) for f in r.get("fixed", []))
            else:
                rows.append(tuple(r))
        n_chk = n_wrong = 0
        for t_s, ref_sat, tgt_sat, band, dd in rows:
            tr = truth_dd(truth, ref_sat, tgt_sat, band, float(t_s))
            if tr is None:
                continue
            n_chk += 1
            n_wrong += int(int(dd) != tr)
        out["n_integers_checked"] = n_chk
        out["n_wrong_integers"] = n_wrong
        out["wrong_integer_rate"] = float(n_wrong / n_chk) if n_chk else math.nan
    return out
