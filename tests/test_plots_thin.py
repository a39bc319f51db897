"""The trajectory plots thin a long reference line (fgo_nav.plots._thin): a 100 Hz reference of a 1-h drive has
360k rows; the line keeps every k-th row and the last one, and short references are drawn in full."""

from __future__ import annotations

import numpy as np

from fgo_nav import plots


def test_short_rows_are_kept_unchanged():
    rows = np.arange(5, 1005)
    assert np.array_equal(plots._thin(rows, 1000), rows)


def test_long_rows_keep_first_last_and_a_regular_step():
    rows = np.flatnonzero(np.ones(360_001, bool))
    out = plots._thin(rows)
    assert out[0] == 0 and out[-1] == 360_000
    assert len(out) <= plots.MAX_LINE_POINTS + 1
    steps = np.diff(out[:-1])
    assert np.all(steps == steps[0]) and steps[0] == 19      # ceil(360001 / 20000)
    assert np.all(np.isin(out, rows))


def test_rows_with_gaps_are_taken_from_the_given_rows():
    rows = np.r_[np.arange(0, 30_000), np.arange(40_000, 70_001)]
    out = plots._thin(rows, 1000)
    assert np.all(np.isin(out, rows)) and out[-1] == 70_000 and len(out) <= 1001
