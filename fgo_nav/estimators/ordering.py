"""Elimination ordering of the campaign-long batch graph: METIS, computed in a throw-away child process first.

Measured on the 1-hour benchmark graph (``benchmarks/bench_graph.py``: 3600 epochs, ~230k factors, ~22k
variables, loaded 2-core machine, CPU): Levenberg-Marquardt with COLAMD 0.88 s set-up + 4.50 s for 3
iterations, with METIS 0.58 + 2.86 s, same iterations and final error to 2e-9 relative. 600 epochs: 0.79 against
0.48 s. A time-sorted ordering (epoch by epoch, arcs after their last epoch, long-lived biases last) was worse
than COLAMD at 1 h (5.3 / 7.1 s).

METIS once crashed the process (SIGSEGV inside LM, closing note of issue 4; GTSAM 4.3's METIS ordering segfaults
e.g. on a graph with isolated variables, tests/test_batch_speed.py) and a segfault cannot be caught in Python. :func:`guarded_metis_ordering` therefore computes the ordering in a forked child; the parent only
rebuilds it from the child's key list (the ordering is a deterministic function of the graph, so the child's
is the one the parent would have computed), checks that it is a permutation of the graph's keys, and falls
back to None (use COLAMD) when the child dies, times out or returns anything else.
"""

from __future__ import annotations

import faulthandler
import logging
import os
import select
import struct
import time

import gtsam
import numpy as np

from fgo_nav.forked import reap_child

log = logging.getLogger(__name__)

# below this many factors COLAMD is as fast and a fork is not worth it (and small graphs are where METIS bugs
# are reported)
METIS_MIN_FACTORS = 20_000


def _graph_keys(graph: gtsam.NonlinearFactorGraph) -> np.ndarray:
    return np.sort(np.asarray(list(graph.keyVector()), dtype=np.uint64))


def guarded_metis_ordering(graph: gtsam.NonlinearFactorGraph, timeout_s: float = 120.0,
                           min_factors: int = METIS_MIN_FACTORS) -> tuple[gtsam.Ordering | None, float]:
    """METIS ordering of ``graph`` computed in a forked child, or None (caller uses COLAMD).

    Args:
        graph: the graph to order.
        timeout_s: the child is killed after this long [s].
        min_factors: graphs with fewer factors get None without trying.

    Returns:
        (ordering, child_cpu_s): a ``gtsam.Ordering`` over exactly the graph's keys, or None when the graph is
        small, ``fork`` is not available, or the child failed in any way; and the child's CPU time [s] (it
        is not in the parent's ``time.process_time``).
    """
    return start_metis_ordering(graph, timeout_s, min_factors).result()


class MetisJob:
    """A METIS ordering being computed in a forked child (:func:`start_metis_ordering`); :meth:`result` waits.

    The parent is free in between: the batch driver builds its NHC slots and evaluates the initial error while
    the child orders the graph (on the 2-core machine that hides the child's ~0.5 s at 1 h). The graph must not
    change before :meth:`result` (its keys are checked against the child's ordering).
    """

    def __init__(self, graph: gtsam.NonlinearFactorGraph, pid: int | None = None, rfd: int | None = None,
                 t0: float = 0.0, timeout_s: float = 120.0):
        self.graph = graph
        self._pid, self._rfd, self._t0, self._timeout_s = pid, rfd, t0, float(timeout_s)
        self._result: tuple[gtsam.Ordering | None, float] | None = None if pid is not None else (None, 0.0)

    def result(self) -> tuple[gtsam.Ordering | None, float]:
        """(ordering or None, child CPU seconds), as :func:`guarded_metis_ordering` returns them."""
        if self._result is None:
            self._result = self._collect()
        return self._result

    def cancel(self) -> None:
        """Kill and reap a child whose result is no longer wanted (the caller failed in between)."""
        if self._result is None:
            reap_child({"rfd": self._rfd, "pid": self._pid}, kill=True)
            self._result = (None, 0.0)

    def _collect(self) -> tuple[gtsam.Ordering | None, float]:
        pid, rfd, t0 = self._pid, self._rfd, self._t0
        chunks = []
        ok = True
        deadline = t0 + self._timeout_s
        try:
            while True:
                left = deadline - time.perf_counter()
                if left <= 0:
                    ok = False
                    break
                ready, _, _ = select.select([rfd], [], [], left)
                if not ready:
                    ok = False
                    break
                b = os.read(rfd, 1 << 20)
                if not b:
                    break
                chunks.append(b)
        finally:
            state = {"rfd": rfd, "pid": pid}
            reap_child(state, kill=not ok)
        child_cpu_s = state.get("child_cpu_s", 0.0)
        status = state.get("status")
        if not ok or status is None or not os.WIFEXITED(status) or os.WEXITSTATUS(status) != 0:
            log.info("METIS ordering failed in its child process (%s); using COLAMD",
                     "timeout" if not ok else f"wait status {status}")
            return None, child_cpu_s
        data = b"".join(chunks)
        n = struct.unpack("<Q", data[:8])[0] if len(data) >= 8 else -1
        if n < 0 or len(data) != 8 + 8 * n:
            return None, child_cpu_s
        keys = np.frombuffer(data[8:], dtype="<u8").astype(np.uint64)
        if not np.array_equal(np.sort(keys), _graph_keys(self.graph)):
            log.warning("METIS ordering is not a permutation of the graph's keys; using COLAMD")
            return None, child_cpu_s
        order = gtsam.Ordering()
        for k in keys.tolist():
            order.push_back(int(k))
        log.debug("METIS ordering of %d keys in %.2f s wall, %.2f s CPU (child process)", n,
                  time.perf_counter() - t0, child_cpu_s)
        return order, child_cpu_s


def start_metis_ordering(graph: gtsam.NonlinearFactorGraph, timeout_s: float = 120.0,
                         min_factors: int = METIS_MIN_FACTORS) -> MetisJob:
    """Fork the child of :func:`guarded_metis_ordering` and return at once; ``.result()`` collects it (same
    arguments and the same outcomes, including None for a small graph or no ``fork``)."""
    if graph.size() < min_factors or not hasattr(os, "fork"):
        return MetisJob(graph)
    try:
        rfd, wfd = os.pipe()
    except OSError:
        return MetisJob(graph)
    t0 = time.perf_counter()
    try:
        pid = os.fork()
    except OSError:
        os.close(rfd)
        os.close(wfd)
        return MetisJob(graph)
    if pid == 0:  # child: compute, send the keys, leave without running any Python clean-up
        code = 1
        try:
            os.close(rfd)
            faulthandler.disable()   # a crash here is reported by the parent, not as a Python fatal error
            order = gtsam.Ordering.MetisNonlinearFactorGraph(graph)
            keys = np.fromiter((order.at(i) for i in range(order.size())), dtype=np.uint64, count=order.size())
            data = struct.pack("<Q", keys.size) + keys.astype("<u8").tobytes()
            view = memoryview(data)
            while view:
                view = view[os.write(wfd, view):]
            code = 0
        except BaseException:  # noqa: BLE001 - the child must never return into the caller's code
            code = 1
        finally:
            os._exit(code)
    os.close(wfd)
    return MetisJob(graph, pid, rfd, t0, timeout_s)
