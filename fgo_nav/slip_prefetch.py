"""The navigation-independent half of the cycle-slip detector, computed ahead in a forked worker (issue #4).

Of :meth:`fgo_nav.cycle_slip.CycleSlipDetector.process`, three parts depend only on the stream of epochs,
never on the motion prediction or the rover state the estimator feeds back:

* the C/N0 reflection screen (``_reflection_suspects``: its state is its own C/N0 references);
* the base receiver's side (``_process_base``: the base is static at a known position; its state is the base
  records, the base chain, the base variance history and a few counters);
* the code-only rover position (``code_position(epoch, x_prev)``), a pure function of the epoch and of the
  previous epoch's position.

The gtsam wheel holds the GIL, so only a second *process* can use the second core. :func:`prefetching` forks a
worker over the epochs the estimator is expected to feed (the paired epochs with a base position, in order).
The worker runs a shadow detector through them and streams, per epoch, the screen's flags and deficits, the
code position with the previous position it started from, and the base side's decisions with every state
change it made (chain links, variance records, counter increments). :class:`PrefetchDetector` takes them in
place of computing them, and applies the same state changes, so its state, decisions and stats are those of
a plain :class:`~fgo_nav.cycle_slip.CycleSlipDetector` bit for bit (tests/test_build_speed.py):

* each record is used only for the very epoch object it was computed for, at the same position in the
  sequence, and a code position only when it started from the same previous position (bit for bit);
* on the first epoch that is not the expected one (the caller skipped or inserted an epoch), or when the
  worker fails, prefetching stops for good: the base state and positions are already the plain detector's,
  and the reflection screen's state is rebuilt by replaying the epochs processed so far.
"""

from __future__ import annotations

import logging
import os
import pickle
import signal
import struct
import weakref

import numpy as np

from .cycle_slip import CycleSlipDetector, _Side
from .forked import read_exact, reap_child

log = logging.getLogger(__name__)

#: master switch (tests turn it off to compare)
ENABLED = True
#: below this many expected epochs the fork (~10 ms) is not worth it
MIN_EPOCHS = 300
#: epochs per message from the worker
CHUNK = 16
#: a worker silent this long [s] is taken for hung: prefetching stops (the detector continues locally)
TIMEOUT_S = 600.0
#: the reflection screen's state (all of it is written by ``_reflection_suspects`` only); rebuilt on fallback
SCREEN_STATE = ("_cn0_ref", "_env", "_env_t", "_base_offset")

_HDR = struct.Struct("<Q")


def prefetching(source, epochs, min_epochs: int | None = None):
    """``source`` (a bound ``CycleSlipDetector.process``) turned into a :class:`PrefetchDetector`'s, or itself.

    Args:
        source: the slip source the graph would consult.
        epochs: the campaign's paired epochs; the worker prefetches those with a base position, in order.
        min_epochs: fewer expected epochs than this: no worker (default :data:`MIN_EPOCHS`).

    Returns:
        the new detector's bound ``process`` (same parameters, fresh state), or ``source`` unchanged when
        prefetching is off, unavailable (no ``fork``, one CPU) or not worth it.
    """
    det = getattr(source, "__self__", None)
    if not ENABLED or type(det) is not CycleSlipDetector or getattr(source, "__name__", "") != "process":
        return source
    if det.stats["epochs"] != 0 or not hasattr(os, "fork") or (os.cpu_count() or 1) < 2:
        return source
    expected = [e for e in epochs if e.has_base and e.base_pos_ecef_m is not None]
    if len(expected) < (MIN_EPOCHS if min_epochs is None else min_epochs):
        return source
    new = PrefetchDetector(det.params)
    if not new.start(expected):
        return source
    return new.process


class _ShadowDetector(CycleSlipDetector):
    """The worker's detector: the real code for the screen, the code position and the base; no rover side."""

    def __init__(self, params):
        super().__init__(params)
        self.rec: dict = {}

    def _reflection_suspects(self, epoch, keys, t):
        sus = super()._reflection_suspects(epoch, keys, t)
        self.rec["sus"] = sus.copy()
        self.rec["deficit"] = self._cn0_deficit.copy()
        return sus

    def _rover_position(self, epoch, given):
        self.rec["x0"] = None if self._x_prev is None else np.array(self._x_prev, float)
        x = super()._rover_position(epoch, given)
        self.rec["x"] = None if x is None else np.array(x, float)
        return x

    def _process_rover(self, epoch, k, t, phase, lli, lam, prediction, x_now):
        return _Side.new(epoch.n)

    def _process_base(self, epoch, k, lam):
        chain = self._base_chain
        adds, vf = [], []
        add0, rec0 = chain.add, self._record_variance

        def add(idx, theta, cov):
            adds.append((idx, None if theta is None else np.array(theta), None if cov is None else np.array(cov)))
            add0(idx, theta, cov)

        def record(receiver, v, dof):
            vf.append((receiver, np.array(v), dof))
            rec0(receiver, v, dof)

        before = dict(self.stats)
        chain.add, self._record_variance = add, record
        try:
            side = super()._process_base(epoch, k, lam)
        finally:
            del chain.add
            del self._record_variance
        deltas = []
        for key, val in self.stats.items():
            old = before.get(key, 0)
            if type(val) is int and val != old:
                deltas.append((key, val - old))
        self.rec["base"] = (k, (side.action, side.slip, side.var, side.detected, side.repaired, side.lli),
                            adds, vf, deltas)
        return side

    def _combine(self, keys, out_mask, rover, base):
        return {}

    def _update_stats(self, keys, decisions):
        return None


def _worker(expected, params, wfd: int) -> None:
    det = _ShadowDetector(params)
    out = []
    for seq, e in enumerate(expected):
        det.rec = {"seq": seq, "t": float(e.t_gps_s)}
        det.process(e, None, None)
        r = det.rec
        out.append((r["seq"], r["t"], r.get("sus"), r.get("deficit"), "x0" in r, r.get("x0"), r.get("x"),
                    r.get("base")))
        if len(out) >= CHUNK or seq == len(expected) - 1:
            blob = pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL)
            view = memoryview(_HDR.pack(len(blob)) + blob)
            while view:
                view = view[os.write(wfd, view):]
            out = []


def _reap(state: dict) -> None:
    """Close the pipe, stop the worker if it still runs, collect its CPU time (idempotent)."""
    reap_child(state, kill=True)


class PrefetchDetector(CycleSlipDetector):
    """A :class:`~fgo_nav.cycle_slip.CycleSlipDetector` whose navigation-independent half comes from a worker.

    Same decisions, state and stats as the plain detector (module docstring). ``prefetch_stats()`` reports
    how many epochs used the worker's results, where it fell back, and the worker's CPU time.
    """

    def __init__(self, params=None):
        super().__init__(params)
        self._pf = {"rfd": None, "pid": None, "child_cpu_s": 0.0}
        self._pf_expected: list = []
        self._pf_seq = 0
        self._pf_buf: list = []
        self._pf_pos = 0
        self._pf_on = False
        self._pf_rec = None
        self._pf_history: list = []
        self._pf_used = {"screen": 0, "position": 0, "base": 0}
        self._pf_fallback: str | None = None
        self._pf_finalizer = None

    # ---------------------------------------------------------------------------------------------
    def start(self, expected) -> bool:
        """Fork the worker over ``expected`` (the epochs, in the order :meth:`process` will get them)."""
        try:
            rfd, wfd = os.pipe()
        except OSError:
            return False
        try:
            pid = os.fork()
        except OSError:
            os.close(rfd)
            os.close(wfd)
            return False
        if pid == 0:     # the worker: never returns
            code = 0
            try:
                os.close(rfd)
                signal.signal(signal.SIGINT, signal.SIG_IGN)
                _worker(expected, self.params, wfd)
            except BaseException:    # noqa: BLE001  (a broken pipe when the parent is done early, ...)
                code = 1
            finally:
                os._exit(code)
        os.close(wfd)
        self._pf.update(rfd=rfd, pid=pid)
        self._pf_expected = list(expected)
        self._pf_on = True
        self._pf_finalizer = weakref.finalize(self, _reap, self._pf)
        return True

    def close(self) -> None:
        """Stop prefetching and reap the worker (its CPU time then shows in :meth:`prefetch_stats`)."""
        self._pf_on = False
        self._pf_buf = []
        _reap(self._pf)

    def prefetch_stats(self) -> dict:
        return {"used": dict(self._pf_used), "fallback": self._pf_fallback,
                "child_cpu_s": round(float(self._pf.get("child_cpu_s", 0.0)), 3)}

    def _read_chunk(self) -> list | None:
        rfd = self._pf["rfd"]
        hdr = read_exact(rfd, _HDR.size, TIMEOUT_S)
        if hdr is None:
            return None
        blob = read_exact(rfd, _HDR.unpack(hdr)[0], TIMEOUT_S)
        return None if blob is None else pickle.loads(blob)

    def _stop(self, why: str) -> None:
        """Fall back to computing everything here from now on (state: module docstring)."""
        log.debug("slip prefetch off at epoch %d: %s", self._pf_seq, why)
        self._pf_fallback = f"{why} (at detector epoch {self._pf_seq})"
        self.close()
        fresh = CycleSlipDetector(self.params)
        for e in self._pf_history:
            fresh._reflection_suspects(e, list(zip(e.sats, [str(b) for b in e.bands])), float(e.t_gps_s))
        for a in SCREEN_STATE:
            setattr(self, a, getattr(fresh, a))
        self._pf_history = []

    def _next_record(self, epoch):
        if not self._pf_on:
            return None
        seq = self._pf_seq
        if seq >= len(self._pf_expected) or epoch is not self._pf_expected[seq]:
            self._stop("not the expected epoch")
            return None
        if self._pf_pos >= len(self._pf_buf):
            try:
                chunk = self._read_chunk()
            except (OSError, pickle.UnpicklingError, EOFError, ValueError) as err:
                chunk = None
                log.debug("slip prefetch: %s", err)
            if not chunk:
                self._stop("worker ended")
                return None
            self._pf_buf, self._pf_pos = chunk, 0
        rec = self._pf_buf[self._pf_pos]
        self._pf_pos += 1
        if rec[0] != seq or rec[1] != float(epoch.t_gps_s):
            self._stop("record out of step")
            return None
        return rec

    # ---------------------------------------------------------------------------------------------
    def process(self, epoch, prediction=None, rover_pos_ecef_m=None):
        self._pf_rec = self._next_record(epoch)
        self._pf_inside = True
        try:
            return super().process(epoch, prediction, rover_pos_ecef_m)
        finally:
            self._pf_inside = False
            if self._pf_on:
                self._pf_history.append(epoch)
                self._pf_seq += 1
            self._pf_rec = None

    def reset(self) -> None:
        # a reset from outside process() is not in the worker's stream: its later records would be wrong
        if getattr(self, "_pf_on", False) and not getattr(self, "_pf_inside", False):
            self._stop("reset from outside process()")
        super().reset()

    def _reflection_suspects(self, epoch, keys, t):
        rec = self._pf_rec
        if rec is None or rec[2] is None:
            return super()._reflection_suspects(epoch, keys, t)
        self._pf_used["screen"] += 1
        self._cn0_deficit = rec[3]
        return rec[2]

    def _rover_position(self, epoch, given):
        rec = self._pf_rec
        if given is not None:
            x = np.asarray(given, float).reshape(3)
            if np.isfinite(x).all():
                return super()._rover_position(epoch, given)
        if rec is None or not rec[4]:
            return super()._rover_position(epoch, given)
        x0, mine = rec[5], self._x_prev
        same = (x0 is None and mine is None) or (x0 is not None and mine is not None and
                                                 np.asarray(mine, float).tobytes() == x0.tobytes())
        if not same:
            return super()._rover_position(epoch, given)
        self._pf_used["position"] += 1
        return rec[6]

    def _process_base(self, epoch, k, lam):
        rec = self._pf_rec
        if rec is None or rec[7] is None or rec[7][0] != k:
            return super()._process_base(epoch, k, lam)
        _, arrays, adds, vf, deltas = rec[7]
        for idx, theta, cov in adds:
            self._base_chain.add(idx, theta, cov)
        for receiver, v, dof in vf:
            self._record_variance(receiver, v, dof)
        st = self.stats
        for key, d in deltas:
            st[key] = st.get(key, 0) + d
        self._pf_used["base"] += 1
        return _Side(*arrays)
