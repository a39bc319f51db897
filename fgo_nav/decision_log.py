"""Compact per-epoch records for long runs: the cycle-slip decisions kept for metrics.json in numpy columns.

A campaign's slip decisions, kept as Python objects (a dict of :class:`~fgo_nav.records.SlipDecision` per
epoch), cost about 7 KB an epoch (200 MB over an 8-hour campaign at 1 Hz, measured with tracemalloc by
benchmarks/bench_long.py); :class:`DecisionLog` keeps the same content in about 30 bytes per channel-epoch
and gives it back, epoch by epoch, as the ``(t_gps_s, {(sat, band): SlipDecision})`` pairs that
:func:`fgo_nav.slip_report.evaluate_against_events` scores.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from .records import SlipDecision

_KNOWN = ("action", "slip_cycles", "sigma2_cyc2", "detected", "repaired_integer", "lli")
_DETECTED, _REPAIRED, _LLI = 1, 2, 4
_FLUSH_ROWS = 512      # pending channel-epoch rows moved into the numpy columns at once


class Column:
    """An append-only 1-D numpy array grown in fixed-size chunks (no copy of what is already stored).

    Args:
        dtype: element type.
        chunk: elements per chunk.
    """

    def __init__(self, dtype, chunk: int = 1 << 14):
        self.dtype = np.dtype(dtype)
        self.chunk = int(chunk)
        self._full: list[np.ndarray] = []
        self._cur = np.empty(self.chunk, self.dtype)
        self._n = 0

    def __len__(self) -> int:
        return len(self._full) * self.chunk + self._n

    def append(self, value) -> None:
        self._cur[self._n] = value
        self._n += 1
        if self._n == self.chunk:
            self._full.append(self._cur)
            self._cur = np.empty(self.chunk, self.dtype)
            self._n = 0

    def extend(self, values) -> None:
        v = np.asarray(values, self.dtype).ravel()
        while v.size:
            k = min(v.size, self.chunk - self._n)
            self._cur[self._n:self._n + k] = v[:k]
            self._n += k
            v = v[k:]
            if self._n == self.chunk:
                self._full.append(self._cur)
                self._cur = np.empty(self.chunk, self.dtype)
                self._n = 0

    def __getitem__(self, i: int):
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(i)
        c, j = divmod(i, self.chunk)
        return (self._full[c] if c < len(self._full) else self._cur)[j]

    def array(self) -> np.ndarray:
        """A copy of the content as one array."""
        return np.concatenate(self._full + [self._cur[:self._n]])

    @property
    def nbytes(self) -> int:
        return (len(self._full) + 1) * self.chunk * self.dtype.itemsize


class DecisionLog(Sequence):
    """``(t_gps_s, {(sat, band): SlipDecision})`` per epoch, in order, stored column-wise.

    Epochs whose decisions are not all :class:`SlipDecision` (a custom slip source) are kept as given; a
    decision field other than the six of :class:`SlipDecision` today is kept where it differs from its
    default, so what comes back always equals what went in.
    """

    def __init__(self):
        self._chan_id: dict = {}
        self._chan: list = []
        self._act_id: dict[str, int] = {}
        self._act: list[str] = []
        self._t = Column(np.float64)
        self._tb = Column(np.float64)
        self._start = Column(np.int64)     # first channel-epoch row of each epoch
        self._ch = Column(np.int32)
        self._a = Column(np.int8)
        self._flags = Column(np.uint8)
        self._slip = Column(np.float64)
        self._sig2 = Column(np.float64)
        self._rows = 0
        self._pend: tuple[list, ...] = ([], [], [], [], [])   # rows not yet in the columns (ch, a, flags, slip, sig2)
        self._raw: dict[int, object] = {}                      # epoch index -> decisions as given
        self._extra: dict[int, dict] = {}                      # row -> {field: value} beyond _KNOWN
        self._extra_defaults = {f.name: f.default for f in dataclasses.fields(SlipDecision)
                                if f.name not in _KNOWN}

    def __len__(self) -> int:
        return len(self._t)

    def append(self, t_gps_s: float, decisions, base_t_gps_s: float | None = None) -> None:
        """Record one epoch's decisions (``base_t_gps_s``: the paired base epoch's time, default the rover's)."""
        j = len(self._t)
        self._t.append(t_gps_s)
        self._tb.append(t_gps_s if base_t_gps_s is None else base_t_gps_s)
        self._start.append(self._rows)
        vals = decisions.values()
        if not all(type(d) is SlipDecision for d in vals):
            self._raw[j] = decisions
            return
        if self._extra_defaults:
            self._append_with_extras(decisions)
            return
        cid = self._chan_id
        ch = [cid.get(key) for key in decisions]
        if None in ch:
            ch = [self._chan_index(key) for key in decisions]
        aid = self._act_id
        a = [aid.get(d.action) for d in vals]
        if None in a:
            a = [self._act_index(d.action) for d in vals]
        pend = self._pend
        pend[0].extend(ch)
        pend[1].extend(a)
        pend[2].extend([(_DETECTED if d.detected else 0) | (_REPAIRED if d.repaired_integer else 0)
                        | (_LLI if d.lli else 0) for d in vals])
        pend[3].extend([d.slip_cycles for d in vals])
        pend[4].extend([d.sigma2_cyc2 for d in vals])
        self._rows += len(ch)
        if len(pend[0]) >= _FLUSH_ROWS:
            self._flush()

    def _chan_index(self, key) -> int:
        c = self._chan_id.get(key)
        if c is None:
            c = self._chan_id[key] = len(self._chan)
            self._chan.append(key)
        return c

    def _act_index(self, action: str) -> int:
        k = self._act_id.get(action)
        if k is None:
            k = self._act_id[action] = len(self._act)
            self._act.append(action)
        return k

    def _append_with_extras(self, decisions) -> None:
        # SlipDecision has fields beyond _KNOWN: those that differ from their defaults are kept per row
        for key, d in decisions.items():
            pend = self._pend
            pend[0].append(self._chan_index(key))
            pend[1].append(self._act_index(d.action))
            pend[2].append(_DETECTED * bool(d.detected) | _REPAIRED * bool(d.repaired_integer) | _LLI * bool(d.lli))
            pend[3].append(d.slip_cycles)
            pend[4].append(d.sigma2_cyc2)
            ex = {n: getattr(d, n) for n, v in self._extra_defaults.items() if getattr(d, n) != v}
            if ex:
                self._extra[self._rows] = ex
            self._rows += 1
        if len(self._pend[0]) >= _FLUSH_ROWS:
            self._flush()

    def _flush(self) -> None:
        """Move the pending rows (plain lists, so that an epoch costs no array constructions) into the columns."""
        pend = self._pend
        if not pend[0]:
            return
        for col, dtype, rows in zip((self._ch, self._a, self._flags, self._slip, self._sig2),
                                    (np.int32, np.int8, np.uint8, np.float64, np.float64), pend):
            col.extend(np.array(rows, dtype))
            rows.clear()

    def times(self) -> np.ndarray:
        """Rover epoch times [s]."""
        return self._t.array()

    def base_times(self) -> list[float]:
        """Base epoch time per entry [s] (the rover's where the epoch had none)."""
        return self._tb.array().tolist()

    @property
    def nbytes(self) -> int:
        """Bytes held by the columns (not counting the channel table and the epochs kept as given)."""
        self._flush()
        return sum(c.nbytes for c in (self._t, self._tb, self._start, self._ch, self._a, self._flags, self._slip,
                                      self._sig2))

    def _epoch(self, j: int, t, lo: int, hi: int, ch, a, fl, sl, s2, row0: int = 0):
        # rows lo:hi of the column values given; row0 + r is the global channel-epoch row of row r
        if j in self._raw:
            return float(t), self._raw[j]
        out = {}
        for r in range(lo, hi):
            f = int(fl[r])
            kw = self._extra.get(row0 + r, {})
            out[self._chan[ch[r]]] = SlipDecision(self._act[a[r]], float(sl[r]), float(s2[r]), bool(f & _DETECTED),
                                                  bool(f & _REPAIRED), bool(f & _LLI), **kw)
        return float(t), out

    def __getitem__(self, j):
        if isinstance(j, slice):
            return [self[k] for k in range(*j.indices(len(self)))]
        n = len(self)
        if j < 0:
            j += n
        if not 0 <= j < n:
            raise IndexError(j)
        self._flush()
        lo = int(self._start[j])
        hi = int(self._start[j + 1]) if j + 1 < n else self._rows
        cols = (self._ch, self._a, self._flags, self._slip, self._sig2)
        vals = [[c[r] for r in range(lo, hi)] for c in cols]
        return self._epoch(j, self._t[j], 0, hi - lo, *vals, row0=lo)

    def __iter__(self):
        self._flush()
        t = self._t.array()
        start = np.append(self._start.array(), self._rows)
        ch, a, fl = self._ch.array(), self._a.array(), self._flags.array()
        sl, s2 = self._slip.array(), self._sig2.array()
        for j in range(len(t)):
            yield self._epoch(j, t[j], int(start[j]), int(start[j + 1]), ch, a, fl, sl, s2)
