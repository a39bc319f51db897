"""Progress of long runs on a terminal: epochs done, rate and time left, on one rewritten stderr line.

Quiet when stderr is not a terminal (pipes, CI logs, notebooks), so redirected output stays clean::

    with Progress(len(epochs), "float-rtk batch") as prog:
        for g in epochs:
            ...
            prog.update()
"""

from __future__ import annotations

import sys
import time


def _fmt_duration(s: float) -> str:
    if s != s or s == float("inf"):  # NaN or inf
        return "--:--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


class Progress:
    """A progress line ``label: done/total (pct%) rate/s ETA mm:ss`` on a terminal, a no-op elsewhere.

    Args:
        total: number of items expected (epochs, campaigns); 0 or None when unknown.
        label: what is counted, shown first.
        unit: name of one item (``epochs``).
        stream: where to write (default ``sys.stderr``).
        enabled: force on/off; default: only when ``stream.isatty()``.
        min_interval_s: least time between two redraws [s] (redrawing costs more than an epoch of WLS).
    """

    def __init__(self, total: int | None, label: str = "", unit: str = "epochs", stream=None,
                 enabled: bool | None = None, min_interval_s: float = 0.2):
        self.total = int(total or 0)
        self.label = label
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            try:
                enabled = bool(isatty()) if isatty is not None else False
            except (ValueError, OSError):  # a closed stream
                enabled = False
        self.enabled = enabled
        self.min_interval_s = min_interval_s
        self.done = 0
        self._t0 = time.perf_counter()
        self._last_draw = -1e9
        self._drawn = False

    @property
    def elapsed_s(self) -> float:
        """Wall time since the start [s]."""
        return time.perf_counter() - self._t0

    @property
    def rate_per_s(self) -> float:
        """Items per second so far."""
        el = self.elapsed_s
        return self.done / el if el > 0 else 0.0

    @property
    def eta_s(self) -> float:
        """Estimated time left [s] (inf while the rate is unknown, NaN without a total)."""
        if not self.total:
            return float("nan")
        r = self.rate_per_s
        return max(self.total - self.done, 0) / r if r > 0 else float("inf")

    def line(self) -> str:
        """The text of the progress line."""
        head = f"{self.label}: " if self.label else ""
        if self.total:
            pct = 100.0 * self.done / self.total
            return (f"{head}{self.done}/{self.total} {self.unit} ({pct:5.1f}%) {self.rate_per_s:8.1f}/s "
                    f"ETA {_fmt_duration(self.eta_s)}")
        return f"{head}{self.done} {self.unit} {self.rate_per_s:8.1f}/s elapsed {_fmt_duration(self.elapsed_s)}"

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items done and redraw (at most every ``min_interval_s``)."""
        self.done += n
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last_draw >= self.min_interval_s or (self.total and self.done >= self.total):
            self._last_draw = now
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
            self._drawn = True

    def close(self) -> None:
        """Finish the line (a newline, so later output starts on its own line)."""
        if self.enabled and self._drawn:
            self.stream.write("\r" + self.line() + "\x1b[K\n")
            self.stream.flush()
            self._drawn = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
