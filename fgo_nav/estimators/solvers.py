"""Solvers that consume the graph builder's stream of per-epoch increments.

* :class:`Isam2Solver`: causal incremental smoothing (each epoch's output is the estimate right after that
  epoch's update).
* :class:`FixedLagSolver`: ``IncrementalFixedLagSmoother`` (bounded memory; the builder refreshes the
  timestamps of long-lived keys, GTSAM_NOTES pitfall 5).
* :func:`batch_optimize`: Levenberg-Marquardt over the whole graph (iteration count reported: pitfall 3).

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


class Isam2Solver:
    """Full-history incremental smoothing with ISAM2.

    Cholesky is the default factorisation (fast). When an update raises IndeterminantLinearSystem (seen with
    weak geometry: the weak clock/ISB gauges and the tiny IMU noise make the normal equations very poorly
    conditioned), the solver is rebuilt once from its own factors and linearisation point with QR, which
    survives those cases, and continues with QR (``self.fallbacks`` counts the rebuilds).
    """

    name = "isam2"

    def __init__(self, params: gtsam.ISAM2Params | None = None):
        self._params = params or isam2_params()
        self.isam = gtsam.ISAM2(self._params)
        self.max_key_age_s = np.inf
        self.fallbacks = 0

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, timestamps: dict) -> None:
        try:
            self.isam.update(factors, values)
        except RuntimeError as err:
            if "Indeterminant" not in str(err) and "ndeterminate" not in str(err):
                raise
            log.warning("iSAM2 (%s) failed: %s; rebuilding with QR", self._params.getFactorization(),
                        str(err).strip().splitlines()[0])
            graph = _valid_factors(self.isam.getFactorsUnsafe())
            lin = self.isam.getLinearizationPoint()
            self._params.setFactorization("QR")
            self.isam = gtsam.ISAM2(self._params)
            self.isam.update(graph, lin)
            self.fallbacks += 1

    def estimate(self, key: int, kind: str):
        return _estimate_isam(self.isam, key, kind)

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

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, timestamps: dict) -> None:
        try:
            self.smoother.update(factors, values, timestamps)
        except RuntimeError as err:
            if "Indeterminant" not in str(err) and "ndeterminate" not in str(err):
                raise
            log.warning("fixed-lag smoother (%s) failed: %s; rebuilding with QR", self._params.getFactorization(),
                        str(err).strip().splitlines()[0])
            # the failed update already holds the new factors and values (measured)
            graph = _valid_factors(self.smoother.getFactors())
            lin = self.smoother.getLinearizationPoint()
            stamps = {k: float(v) for k, v in dict(self.smoother.timestamps()).items()}
            self._params.setFactorization("QR")
            self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag_s, self._params)
            self.smoother.update(graph, lin, stamps)
            self.fallbacks += 1

    def estimate(self, key: int, kind: str):
        return _estimate_isam(self.smoother.getISAM2(), key, kind)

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
