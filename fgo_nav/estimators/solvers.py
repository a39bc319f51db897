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
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np

log = logging.getLogger(__name__)

# key characters of linear nuisance variables (see graph.py key table)
LINEAR_KEY_CHARS = "CDONIGRK"


def isam2_params(pose_threshold: float = 0.05, vel_threshold: float = 0.05, bias_threshold: float = 1e-3,
                 relinearize_skip: int = 1, qr: bool = False) -> gtsam.ISAM2Params:
    """ISAM2 parameters with per-variable relinearisation thresholds (pitfall 6)."""
    p = gtsam.ISAM2Params()
    thr = gtsam.ISAM2ThresholdMap()
    thr.insert(("X", np.full(6, pose_threshold)))
    thr.insert(("P", np.full(3, pose_threshold)))
    thr.insert(("V", np.full(3, vel_threshold)))
    thr.insert(("A", np.full(3, 1e9)))
    thr.insert(("B", np.full(6, bias_threshold)))
    for ch in LINEAR_KEY_CHARS:
        thr.insert((ch, np.full(1, 1e9)))
    p.setRelinearizeThreshold(thr)
    p.relinearizeSkip = int(relinearize_skip)
    if qr:
        p.setFactorization("QR")
    return p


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


class Isam2Solver:
    """Full-history incremental smoothing with ISAM2."""

    name = "isam2"

    def __init__(self, params: gtsam.ISAM2Params | None = None):
        self.isam = gtsam.ISAM2(params or isam2_params())
        self.max_key_age_s = np.inf

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, timestamps: dict) -> None:
        self.isam.update(factors, values)

    def estimate(self, key: int, kind: str):
        return _estimate(self.isam, key, kind)

    def marginal(self, key: int) -> np.ndarray:
        return np.asarray(self.isam.marginalCovariance(key))

    def joint_marginal(self, keys: list[int]) -> dict:
        jm = self.isam.jointMarginalCovariance(list(keys))
        return {(a, b): np.asarray(jm.at(a, b)) for a in keys for b in keys}

    def has(self, key: int) -> bool:
        return self.isam.valueExists(key)

    def full_estimate(self) -> gtsam.Values:
        return self.isam.calculateEstimate()


class FixedLagSolver(Isam2Solver):
    """``IncrementalFixedLagSmoother`` with a lag in seconds."""

    name = "fixed-lag"

    def __init__(self, lag_s: float, params: gtsam.ISAM2Params | None = None):
        self.smoother = gtsam.IncrementalFixedLagSmoother(float(lag_s), params or isam2_params())
        self.lag_s = float(lag_s)
        # keys older than this may already be marginalised: the builder must not reuse them
        self.max_key_age_s = 0.8 * float(lag_s)

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, timestamps: dict) -> None:
        self.smoother.update(factors, values, timestamps)

    def estimate(self, key: int, kind: str):
        return _estimate(self.smoother, key, kind)

    def marginal(self, key: int) -> np.ndarray:
        return np.asarray(self.smoother.marginalCovariance(key))

    def joint_marginal(self, keys: list[int]) -> dict:
        jm = self.smoother.getISAM2().jointMarginalCovariance(list(keys))
        return {(a, b): np.asarray(jm.at(a, b)) for a in keys for b in keys}

    def has(self, key: int) -> bool:
        return self.smoother.getISAM2().valueExists(key)

    def full_estimate(self) -> gtsam.Values:
        return self.smoother.calculateEstimate()


@dataclass
class BatchInfo:
    iterations: int
    initial_error: float
    final_error: float


def batch_optimize(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_iterations: int = 100,
                   relative_error_tol: float = 1e-7) -> tuple[gtsam.Values, BatchInfo]:
    """Levenberg-Marquardt (METIS ordering) over the whole graph.

    Logs a warning when LM stops after 0 iterations with a non-negligible error (GTSAM_NOTES pitfall 3:
    an indeterminate system makes LM silently return its initial values).
    """
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(int(max_iterations))
    p.setRelativeErrorTol(relative_error_tol)
    p.setAbsoluteErrorTol(1e-9)
    try:
        p.setOrderingType("METIS")
    except Exception:  # pragma: no cover - depends on the wheel
        pass
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, p)
    e0 = graph.error(initial)
    result = opt.optimize()
    info = BatchInfo(int(opt.iterations()), float(e0), float(graph.error(result)))
    if info.iterations == 0 and e0 > 1e-6:
        log.warning("Levenberg-Marquardt made 0 iterations (error %.3g): system may be indeterminate", e0)
    return result, info
