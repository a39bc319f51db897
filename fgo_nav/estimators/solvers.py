"""Solvers that consume the graph builder's stream of per-epoch increments.

* :class:`Isam2Solver`: causal incremental smoothing (each epoch's output is the estimate right after that
  epoch's update).
* :class:`FixedLagSolver`: ``IncrementalFixedLagSmoother`` (bounded memory; the builder refreshes the
  timestamps of long-lived keys, GTSAM_NOTES pitfall 5).
* :func:`batch_optimize`: Levenberg-Marquardt over the whole graph (iteration count reported: pitfall 3).

Indeterminant systems (GTSAM ``IndeterminantLinearSystemException``): with the vehicle constraints and the
clock model the Cholesky factorisation of a clique fails already at the second epoch of every simulated
campaign (urban canyon and suburban), and on every IMU-only stretch of the urban canyon, although the problem
is well posed (QR solves it; the diagonally scaled condition number of the two-epoch urban graph is 4e9).
The cause is GTSAM's check in ``choleskyPartial``: a frontal block fails when its last diagonal of R is
2^12 times smaller than the one before (or, for a 1-dimensional block, below 2^-12 in absolute terms). The
native GNSS factors take clocks in seconds and drifts in s/s, so their R is 1e7-1e10 next to an ambiguity in
cycles or a position in metres (R 0.05-1e3): whenever the elimination puts such a pair in one clique, the
check fires. The solvers therefore rebuild themselves with QR (no such check) on the first failure, from
their own factors and linearisation point; a second failure (a genuinely unconstrained variable) is met by
a rebuild with a very weak prior on every variable (:data:`REGULARISATION_SIGMA`) so that an
indeterminant-system error never reaches the user, and the causal outputs written so far are untouched.
The iSAM2 rebuild keeps the newest epoch's variables last in the elimination order (otherwise COLAMD over
the whole history leaves them deep in the Bayes tree and every later update re-eliminated most of it:
3.5x the update time on a 5-min suburban campaign, measured).

Ambiguity arcs across gaps: :data:`ISAM2_MAX_ARC_GAP_S` (the fixed-lag smoother has 0.8 lag, the EKF
``amb_max_gap_s`` = 10 s). On the simulated urban canyon (seed 0) a satellite absent through a 23 s outage
came back one epoch after the others, when the cycle-slip detector (which had restarted its own history
for it at the previous epoch) reported "slip-free": the full-history iSAM2 continued the pre-outage
ambiguity variable with the tight tie, wrong by the cycles lost in the outage, and diverged to kilometres
(float-rtk-ins and float-rtk).

ISAM2 parameters use per-variable relinearisation thresholds (pitfall 6): clocks, drifts, ambiguities and
the other linear nuisance variables get a huge threshold (they enter the factors linearly, relinearising
them is pointless and was the cause of the latency spikes and memory growth), poses/velocities/biases the
usual small ones.

Speed notes (1 h campaign, benchmarks/bench_graph.py): the driver (graph.solve_graph) runs the causal online
solvers with a wildfire threshold that stops the back-substitution at the re-eliminated top of the Bayes tree
(the outputs are the newest states, which are always there), the fixed-lag smoother with
``find_unused_factor_slots`` (otherwise the factor array and the update cost grow through the campaign), and
reads single estimates through :func:`_estimate_isam` (the wrapper's ``calculateEstimateX(key)`` is O(size)).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np

log = logging.getLogger(__name__)

# key characters of linear nuisance variables (see graph.py key table)
LINEAR_KEY_CHARS = "CDONIGRK"

# an ambiguity arc unused for longer than this starts a new variable in the full-history iSAM2 [s]
ISAM2_MAX_ARC_GAP_S = 10.0

# sigmas of the last-resort regularising priors (per key character, in the variable's tangent units): a
# few orders of magnitude beyond any physical value, i.e. information far below that of any measurement
REGULARISATION_SIGMA = {"X": np.r_[np.full(3, 3.0), np.full(3, 1e4)], "P": 1e4, "V": 1e3, "A": 1e3,
                        "B": np.r_[np.full(3, 10.0), np.full(3, 1.0)], "C": 1e-2, "D": 1e-4, "O": 1e-4,
                        "N": 1e6, "I": 1e4, "G": 1e4, "R": 1e4, "K": 1e4}


def isam2_params(rot_threshold: float = 5e-3, pos_threshold: float = 0.05, vel_threshold: float = 0.05,
                 bias_threshold: float = 1e-3, relinearize_skip: int = 1, qr: bool = False,
                 wildfire: float | None = None, partial_check: bool = False, relinearize: bool = True,
                 find_unused_factor_slots: bool = False) -> gtsam.ISAM2Params:
    """ISAM2 parameters with per-variable relinearisation thresholds (pitfall 6).

    The attitude threshold must be small (5 mrad): with 0.05 rad the IMU factors stayed linearised at a
    wrong initial yaw and the fixed-lag smoother raised IndeterminantLinearSystem when marginalising;
    position/velocity thresholds of 2 cm / 1 cm/s tripled the update time (relinearisation cascades as the
    float ambiguities converge) for no accuracy gain in the tests.
    """
    p = gtsam.ISAM2Params()
    thr = gtsam.ISAM2ThresholdMap()
    thr.insert(("X", np.r_[np.full(3, rot_threshold), np.full(3, pos_threshold)]))
    thr.insert(("P", np.full(3, pos_threshold)))
    thr.insert(("V", np.full(3, vel_threshold)))
    thr.insert(("A", np.full(3, 1e9)))
    thr.insert(("B", np.full(6, bias_threshold)))
    for ch in LINEAR_KEY_CHARS:
        thr.insert((ch, np.full(1, 1e9)))
    p.setRelinearizeThreshold(thr)
    p.relinearizeSkip = int(relinearize_skip)
    p.enablePartialRelinearizationCheck = bool(partial_check)
    p.enableRelinearization = bool(relinearize)
    p.findUnusedFactorSlots = bool(find_unused_factor_slots)
    if qr:
        p.setFactorization("QR")
    if wildfire is not None:
        p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(wildfire))
    return p


def _estimate_isam(isam: gtsam.ISAM2, key: int, kind: str):
    """One variable's estimate, linearisation point retracted by its delta (what ``calculateEstimate(key)``
    does, bit for bit).

    The wrapper's ``ISAM2.calculateEstimateDouble(key)`` & co. cost O(number of variables) per call (50 us
    at 10k variables, 220 us at 40k, measured: they evaluate the whole estimate), and the driver reads some
    30 variables an epoch; ``getLinearizationPoint``/``getDelta`` return references (1-2 us, any size).
    """
    theta = isam.getLinearizationPoint()
    d = isam.getDelta().at(key)
    if kind == "double":
        return float(theta.atDouble(key) + d[0])
    if kind == "pose":
        return theta.atPose3(key).retract(d)
    if kind == "vector":
        return np.asarray(theta.atVector(key), float) + d
    if kind == "point":
        return np.asarray(theta.atPoint3(key), float) + d
    if kind == "bias":
        return theta.atConstantBias(key).retract(d)
    raise ValueError(kind)


def _estimates_isam(isam: gtsam.ISAM2, keys) -> gtsam.Values:
    """The estimates of ``keys`` as one ``gtsam.Values`` (linearisation point retracted by the delta): the same
    values bit for bit as :func:`_estimate_isam` key by key, in two native calls instead of ~3 wrapper calls and
    a Python conversion per key (the FDE and the state read-back take ~30 keys an epoch)."""
    return isam.getLinearizationPoint().extract(list(keys)).retract(isam.getDelta())


def _estimate(obj, key: int, kind: str):
    if kind == "pose":
        return obj.calculateEstimatePose3(key)
    if kind == "point":
        return np.asarray(obj.calculateEstimatePoint3(key), float)
    if kind == "vector":
        return np.asarray(obj.calculateEstimateVector(key), float)
    if kind == "double":
        return float(obj.calculateEstimateDouble(key))
    if kind == "bias":
        return obj.calculateEstimateConstantBias(key)
    raise ValueError(kind)


def _valid_factors(graph: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
    out = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if f is not None:
            out.add(f)
    return out


def is_indeterminant(err: BaseException) -> bool:
    """True for GTSAM's IndeterminantLinearSystemException (the wheel raises it as RuntimeError)."""
    msg = str(err)
    return isinstance(err, RuntimeError) and ("Indeterminant" in msg or "ndeterminate" in msg)


def regularising_priors(values: gtsam.Values) -> gtsam.NonlinearFactorGraph:
    """A very weak prior on every variable of ``values``, centred on its value (:data:`REGULARISATION_SIGMA`).

    Makes any linear system determinate; each prior carries less information than the weakest measurement
    or model factor by orders of magnitude, so the estimates of observed variables are unchanged.
    """
    out = gtsam.NonlinearFactorGraph()
    for key in values.keys():
        ch = chr(gtsam.Symbol(key).chr())
        sig = REGULARISATION_SIGMA.get(ch, 1e4)
        if ch == "X":
            out.add(gtsam.PriorFactorPose3(key, values.atPose3(key), gtsam.noiseModel.Diagonal.Sigmas(sig)))
        elif ch == "B":
            out.add(gtsam.PriorFactorConstantBias(key, values.atConstantBias(key),
                                                  gtsam.noiseModel.Diagonal.Sigmas(sig)))
        elif ch == "P":
            out.add(gtsam.PriorFactorPoint3(key, values.atPoint3(key), gtsam.noiseModel.Isotropic.Sigma(3, sig)))
        elif ch in "VA":
            out.add(gtsam.PriorFactorVector(key, values.atVector(key), gtsam.noiseModel.Isotropic.Sigma(3, sig)))
        else:
            out.add(gtsam.PriorFactorDouble(key, values.atDouble(key), gtsam.noiseModel.Isotropic.Sigma(1, sig)))
    return out


def _newest_last(keys) -> gtsam.KeyGroupMap:
    """Elimination constraint of a rebuild: ``keys`` (the newest epoch's) last, i.e. at the Bayes tree root."""
    groups = gtsam.KeyGroupMap()
    for k in keys:
        groups.insert2(int(k), 1)
    return groups


class Isam2Solver:
    """Full-history incremental smoothing with ISAM2.

    QR is the default factorisation here (module docstring): GTSAM's Cholesky check fails on these graphs
    (second epoch of the simulated urban canyon, epoch 211 of a suburban one) and the full-history rebuild
    that follows costs seconds (4.1 s CPU after 211 epochs, measured), against a QR update that is 1.3x the
    Cholesky one where Cholesky survives (benchmarks/bench_graph.py, 600 s: update 1.2 s against 0.9 s, RSS
    308 against 246 MB). ``factorization="CHOLESKY"`` keeps the rebuild-on-failure path. When an update
    raises IndeterminantLinearSystem the solver is rebuilt from its own factors and linearisation point with
    QR, then with regularising priors if needed (``self.fallbacks`` counts the rebuilds, ``self.regularised``
    those with priors).
    """

    name = "isam2"
    DEFAULT_FACTORIZATION = "QR"

    def __init__(self, params: gtsam.ISAM2Params | None = None, factorization: str | None = DEFAULT_FACTORIZATION):
        self._params = params or isam2_params()
        if factorization is not None:
            self._params.setFactorization(str(factorization).upper())
        self.isam = gtsam.ISAM2(self._params)
        # arcs unused for longer start afresh (module docstring: a stale arc continued across an outage)
        self.max_key_age_s = ISAM2_MAX_ARC_GAP_S
        self.fallbacks = 0
        self.regularised = 0

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, timestamps: dict) -> None:
        try:
            self.isam.update(factors, values)
        except RuntimeError as err:
            if not is_indeterminant(err):
                raise
            self._rebuild(err, list(values.keys()))

    def _rebuild(self, err: RuntimeError, newest_keys: list) -> None:
        """Refactorise from the solver's own factors (the failed update already holds the new ones, measured)
        and linearisation point."""
        graph = _valid_factors(self.isam.getFactorsUnsafe())
        lin = gtsam.Values(self.isam.getLinearizationPoint())
        newest = [k for k in newest_keys if lin.exists(k)]

        def restart(g: gtsam.NonlinearFactorGraph) -> None:
            self.isam = gtsam.ISAM2(self._params)
            self.isam.update(g, lin, [], _newest_last(newest) if newest else None)

        self._refactorise_qr(err, graph, lin, restart)

    def _refactorise_qr(self, err: RuntimeError, graph: gtsam.NonlinearFactorGraph, lin: gtsam.Values,
                        restart) -> None:
        """Run ``restart(graph)`` with QR, and if that fails too, with regularising priors added.

        QR has no Cholesky's pivot check: a QR failure is a genuinely unconstrained variable, so a solver
        already on QR goes straight to the priors."""
        for regularise in ((False, True) if self._params.getFactorization() != "QR" else (True,)):
            log.warning("%s (%s) failed: %s; rebuilding with QR%s", self.name, self._params.getFactorization(),
                        str(err).strip().splitlines()[0], " and regularising priors" if regularise else "")
            g = gtsam.NonlinearFactorGraph(graph)
            if regularise:
                g.push_back(regularising_priors(lin))
            self._params.setFactorization("QR")
            try:
                restart(g)
            except RuntimeError as err2:
                if regularise or not is_indeterminant(err2):
                    raise
                err = err2
                continue
            self.fallbacks += 1
            self.regularised += int(regularise)
            return

    def estimate(self, key: int, kind: str):
        return _estimate_isam(self.isam, key, kind)

    def estimates(self, keys) -> gtsam.Values:
        """Estimates of ``keys`` (all present: see :meth:`has_all`) as one ``gtsam.Values``."""
        return _estimates_isam(self.isam, keys)

    def has_all(self, keys) -> bool:
        lin = self.isam.getLinearizationPoint()
        return all(lin.exists(k) for k in keys)

    def marginal(self, key: int) -> np.ndarray:
        return np.asarray(self.isam.marginalCovariance(key))

    def joint_marginal(self, keys: list[int]) -> np.ndarray:
        """Joint marginal covariance, blocks in the order of ``keys``."""
        return np.asarray(self.isam.jointMarginalCovariance(list(keys)).fullMatrix())

    def has(self, key: int) -> bool:
        return self.isam.valueExists(key)

    def full_estimate(self) -> gtsam.Values:
        """All estimates. With a large wildfire threshold (the driver's causal setting) the variables outside
        the last re-eliminated part keep their older deltas (GTSAM_NOTES pitfall 7): re-solve before using
        the history."""
        return self.isam.calculateEstimate()


class FixedLagSolver(Isam2Solver):
    """``IncrementalFixedLagSmoother`` with a lag in seconds."""

    name = "fixed-lag"

    def __init__(self, lag_s: float, params: gtsam.ISAM2Params | None = None):
        self._params = params or isam2_params()
        # reuse the slots of marginalised factors (GTSAM's own default for this smoother): without it the
        # factor vectors grow by every factor ever added (~48 null slots per epoch, measured), i.e. memory and
        # per-update cost grow with the campaign length (benchmarks/bench_long.py)
        self._params.findUnusedFactorSlots = True
        self.smoother = gtsam.IncrementalFixedLagSmoother(float(lag_s), self._params)
        self.lag_s = float(lag_s)
        # keys older than this may already be marginalised: the builder must not reuse them
        self.max_key_age_s = 0.8 * float(lag_s)
        self.fallbacks = 0
        self.regularised = 0

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, timestamps: dict) -> None:
        try:
            self.smoother.update(factors, values, timestamps)
        except RuntimeError as err:
            if not is_indeterminant(err):
                raise
            # the failed update already holds the new factors and values (measured)
            graph = _valid_factors(self.smoother.getFactors())
            lin = gtsam.Values(self.smoother.getLinearizationPoint())
            stamps = {k: float(v) for k, v in dict(self.smoother.timestamps()).items()}

            def restart(g: gtsam.NonlinearFactorGraph) -> None:
                self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag_s, self._params)
                self.smoother.update(g, lin, stamps)

            self._refactorise_qr(err, graph, lin, restart)

    def estimate(self, key: int, kind: str):
        return _estimate_isam(self.smoother.getISAM2(), key, kind)

    def estimates(self, keys) -> gtsam.Values:
        return _estimates_isam(self.smoother.getISAM2(), keys)

    def has_all(self, keys) -> bool:
        lin = self.smoother.getISAM2().getLinearizationPoint()
        return all(lin.exists(k) for k in keys)

    def marginal(self, key: int) -> np.ndarray:
        return np.asarray(self.smoother.marginalCovariance(key))

    def joint_marginal(self, keys: list[int]) -> np.ndarray:
        return np.asarray(self.smoother.getISAM2().jointMarginalCovariance(list(keys)).fullMatrix())

    def has(self, key: int) -> bool:
        return self.smoother.getISAM2().valueExists(key)

    def full_estimate(self) -> gtsam.Values:
        return self.smoother.calculateEstimate()


def lm_signal_hook(iteration: int, error_before: float, error_after: float) -> None:
    """LM ``iterationHook``: a call into Python after each iteration, where a pending Ctrl-C is raised (inside
    one C++ ``optimize()`` call it would only surface after the last iteration); tests replace it to
    simulate a failure or an interrupt during LM."""


@dataclass
class BatchInfo:
    iterations: int
    initial_error: float
    final_error: float


def batch_optimize(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_iterations: int = 100,
                   relative_error_tol: float = 1e-7, ordering: str = "COLAMD") -> tuple[gtsam.Values, BatchInfo]:
    """Levenberg-Marquardt (METIS ordering) over the whole graph.

    Logs a warning when LM stops after 0 iterations with a non-negligible error (GTSAM_NOTES pitfall 3:
    an indeterminate system makes LM silently return its initial values).
    """
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(int(max_iterations))
    p.setRelativeErrorTol(relative_error_tol)
    p.setAbsoluteErrorTol(1e-9)
    try:
        p.setOrderingType(ordering)
    except Exception:  # pragma: no cover - depends on the wheel
        pass
    p.iterationHook = lm_signal_hook
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, p)
    e0 = graph.error(initial)
    result = opt.optimize()
    info = BatchInfo(int(opt.iterations()), float(e0), float(graph.error(result)))
    if info.iterations == 0 and e0 > 1e-6:
        log.warning("Levenberg-Marquardt made 0 iterations (error %.3g): system may be indeterminate", e0)
    return result, info
