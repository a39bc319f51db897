"""A function call computed ahead in a forked child, to use the second core (issue #4).

The gtsam wheel holds the GIL, so threads do not overlap the estimator; a forked child does. :class:`ForkedCall`
starts ``fn(*args)`` in a child at once; :meth:`ForkedCall.result` returns the child's result, or, when the child
could not give one (no ``fork``, it raised, it died, its result does not pickle), computes ``fn(*args)`` here.
A deterministic ``fn`` therefore returns the same value either way, and raises its own exception in the caller
exactly as a direct call would (the child's exception is never re-raised: it is simply recomputed here).
"""

from __future__ import annotations

import logging
import os
import pickle
import select
import signal
import weakref

log = logging.getLogger(__name__)

#: master switch (tests turn it off to compare)
ENABLED = True
#: a child silent this long [s] is taken for hung (a fork from a multithreaded host can deadlock): killed,
#: and the value computed here
TIMEOUT_S = 600.0


def reap_child(state: dict, kill: bool) -> None:
    """Close ``state["rfd"]``, wait for ``state["pid"]`` (SIGKILL first when ``kill`` and it still runs), record
    its exit status and CPU time in ``state`` (idempotent; also used by :mod:`fgo_nav.slip_prefetch`)."""
    rfd, pid = state.get("rfd"), state.get("pid")
    state["rfd"] = state["pid"] = None
    if rfd is not None:
        try:
            os.close(rfd)
        except OSError:
            pass
    if pid is None:
        return
    try:
        got, status, usage = os.wait4(pid, os.WNOHANG)
        if got == 0 and kill:
            os.kill(pid, signal.SIGKILL)
        if got == 0:
            got, status, usage = os.wait4(pid, 0)
        state["status"] = status
        state["child_cpu_s"] = float(usage.ru_utime + usage.ru_stime)
    except (ChildProcessError, OSError):
        pass


def read_exact(fd: int, n: int, timeout_s: float | None) -> bytes | None:
    """``n`` bytes from the pipe ``fd``; None at end of file or when it stays silent for ``timeout_s`` [s]
    (None: wait for ever). Shared by the child processes' readers (slip_prefetch, batch_split)."""
    parts, got = [], 0
    while got < n:
        if timeout_s is not None and not select.select([fd], [], [], timeout_s)[0]:
            return None
        b = os.read(fd, min(n - got, 1 << 22))
        if not b:
            return None
        parts.append(b)
        got += len(b)
    return b"".join(parts)


class ForkedCall:
    """``fn(*args)`` started in a forked child; :meth:`result` gives its value (module docstring).

    Attributes:
        child_cpu_s: CPU time of the child [s], known once :meth:`result` or :meth:`cancel` ran.
        computed_here: True when :meth:`result` had to compute the value in this process.
    """

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args
        self._st = {"rfd": None, "pid": None, "child_cpu_s": 0.0}
        self._done = False
        self.computed_here = False
        if not ENABLED or not hasattr(os, "fork") or (os.cpu_count() or 1) < 2:
            return
        try:
            rfd, wfd = os.pipe()
        except OSError:
            return
        try:
            pid = os.fork()
        except OSError:
            os.close(rfd)
            os.close(wfd)
            return
        if pid == 0:     # the child: never returns
            code = 1
            try:
                os.close(rfd)
                signal.signal(signal.SIGINT, signal.SIG_IGN)
                blob = pickle.dumps(fn(*args), protocol=pickle.HIGHEST_PROTOCOL)
                view = memoryview(blob)
                while view:
                    view = view[os.write(wfd, view):]
                code = 0
            except BaseException:    # noqa: BLE001  (the parent recomputes)
                code = 1
            finally:
                os._exit(code)
        os.close(wfd)
        self._st.update(rfd=rfd, pid=pid)
        weakref.finalize(self, reap_child, self._st, True)

    @property
    def child_cpu_s(self) -> float:
        return float(self._st.get("child_cpu_s", 0.0))

    def cancel(self) -> None:
        """Stop the child (its result is not wanted)."""
        self._done = True
        reap_child(self._st, True)

    def result(self):
        """The child's value, or ``fn(*args)`` computed here when the child gave none."""
        if self._done:
            raise RuntimeError("ForkedCall.result() called twice")
        self._done = True
        rfd = self._st.get("rfd")
        blob = None
        if rfd is not None:
            parts = []
            try:
                while True:
                    if not select.select([rfd], [], [], TIMEOUT_S)[0]:
                        log.warning("forked call: no answer from the child in %.0f s; computing here", TIMEOUT_S)
                        parts = []
                        reap_child(self._st, True)
                        break
                    b = os.read(rfd, 1 << 22)
                    if not b:
                        break
                    parts.append(b)
                blob = b"".join(parts)
            except OSError:
                blob = None
        reap_child(self._st, False)
        st = self._st.get("status")
        if blob and st is not None and os.WIFEXITED(st) and os.WEXITSTATUS(st) == 0:
            try:
                return pickle.loads(blob)
            except Exception as err:    # noqa: BLE001
                log.debug("forked call: unpickling failed (%s); computing here", err)
        self.computed_here = True
        return self.fn(*self.args)
