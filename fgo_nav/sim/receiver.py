"""Receiver models of the simulator: clock, measurement noise, tracking arcs, ambiguities and cycle slips.

* Clock: the two-state (bias, drift) model of the paper (Section 4.1) with the power-law coefficients of
  Table 2; each epoch step adds a zero-mean Gaussian vector with exactly the paper's ``Q_clk(t_s)``, so the
  estimator's clock process noise is the simulated one.
* Noise: standard deviations scale with the C/N0 as ``sigma_45 * 10^(-(cn0 - 45) / 20)`` (the tracking-loop
  noise goes as 1/sqrt(C/N0)); the same scaling drives the multipath level.
* Arcs: a channel is tracked while its signal is received above the tracking threshold; every run of
  tracked epochs is an arc with a new random integer ambiguity (re-acquisition) and the LLI set on its first
  epoch. Cycle slips inside arcs change the integer from their epoch on; each is flagged by the LLI with a
  probability (the rest are silent).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np


def clock_q(dt_s: float, h0: float, h_1: float, h_2: float) -> np.ndarray:
    """Discrete process noise of the (bias [s], drift [s/s]) clock model over ``dt_s`` (paper Q_clk) [s^2...]."""
    pi2 = np.pi ** 2
    q11 = h0 / 2 * dt_s + 2 * h_1 * dt_s ** 2 + 2.0 / 3.0 * pi2 * h_2 * dt_s ** 3
    q12 = h_1 * dt_s + pi2 * h_2 * dt_s ** 2
    q22 = h0 / (2 * dt_s) + 4 * h_1 + 8.0 / 3.0 * pi2 * h_2 * dt_s
    return np.array([[q11, q12], [q12, q22]])


def clock_process(n: int, dt_s: float, h0: float, h_1: float, h_2: float, bias0_s: float, drift0_sps: float,
                  rng: np.random.Generator, zero_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Receiver clock bias [s] and drift [s/s] at ``n`` epochs ``dt_s`` apart.

    ``x[k+1] = F x[k] + w[k]`` with ``F = [[1, dt], [0, 1]]`` and ``w ~ N(0, Q_clk(dt))``. The random walk is
    part of the truth (written to truth_gnss.csv), also with ``zero_noise`` (it only sets w = 0).
    """
    z = rng.standard_normal((n, 2))
    if zero_noise:
        z[:] = 0.0
    q = clock_q(dt_s, h0, h_1, h_2)
    w = z @ np.linalg.cholesky(q).T
    drift = drift0_sps + np.concatenate([[0.0], np.cumsum(w[:-1, 1])])
    bias = bias0_s + np.concatenate([[0.0], np.cumsum(drift[:-1] * dt_s + w[:-1, 0])])
    return bias, drift


def cn0_scale(cn0_dbhz) -> np.ndarray:
    """Noise scale relative to 45 dB-Hz: ``10^(-(cn0 - 45) / 20)``."""
    return 10.0 ** (-(np.asarray(cn0_dbhz, float) - 45.0) / 20.0)


@dataclass
class ArcTruth:
    """Ambiguity bookkeeping of one receiver.

    Attributes:
        amb_cyc: (n_ep, n_ch) true integer ambiguity per epoch (0 where not tracked).
        lli: (n_ep, n_ch) LLI bits written to RINEX.
        arc_id: (n_ep, n_ch) arc number (-1 where not tracked).
        segments: rows (channel, t_start, t_end, N) of constant-ambiguity intervals.
        slips: rows (channel, epoch index, size, flagged).
        relocks: rows (channel, first missing epoch index, re-acquisition epoch index, new minus old N).
    """

    amb_cyc: np.ndarray
    lli: np.ndarray
    arc_id: np.ndarray
    segments: list
    slips: list
    relocks: list


def make_arcs(tracked: np.ndarray, slip_prob: np.ndarray, p_lli: float, rng: np.random.Generator,
              enable_slips: bool = True, amb_range: int = 500_000) -> ArcTruth:
    """Arcs, ambiguities and cycle slips of one receiver.

    Args:
        tracked: (n_ep, n_ch) channel tracked at the epoch.
        slip_prob: (n_ep, n_ch) probability of a slip at the epoch (inside arcs).
        p_lli: probability that a slip is flagged by the LLI.
        rng: random generator (consumed identically whatever ``enable_slips``).
        enable_slips: inject the slips drawn.
        amb_range: ambiguities are uniform integers in ``[-amb_range, amb_range]``.
    """
    n_ep, n_ch = tracked.shape
    u = rng.uniform(size=(n_ep, n_ch))
    mag = np.round(10.0 ** rng.uniform(0.0, 2.0, size=(n_ep, n_ch))).astype(np.int64)
    sgn = np.where(rng.uniform(size=(n_ep, n_ch)) < 0.5, -1, 1)
    flag_u = rng.uniform(size=(n_ep, n_ch))
    new_amb = rng.integers(-amb_range, amb_range + 1, size=(n_ep, n_ch))
    prev = np.vstack([np.zeros((1, n_ch), bool), tracked[:-1]])
    start = tracked & ~prev
    slip = tracked & prev & (u < slip_prob) & enable_slips
    size = np.where(slip, sgn * mag, 0)
    amb = np.zeros((n_ep, n_ch), np.int64)
    arc_id = np.full((n_ep, n_ch), -1, np.int64)
    lli = np.zeros((n_ep, n_ch), np.int8)
    lli[start] = 1
    flagged = slip & (flag_u < p_lli)
    lli[flagged] = 1
    segments, slips, relocks = [], [], []
    for ch in range(n_ch):
        tr = tracked[:, ch]
        if not tr.any():
            continue
        st = np.nonzero(start[:, ch])[0]
        ends = np.nonzero(tr & ~np.concatenate([tr[1:], [False]]))[0]
        last_n = None
        last_end = None
        for a_i, (a, b) in enumerate(zip(st, ends)):
            n0 = int(new_amb[a, ch])
            if last_n is not None:
                relocks.append((ch, int(last_end) + 1, int(a), n0 - last_n))
            steps = size[a:b + 1, ch].copy()
            steps[0] = 0
            amb[a:b + 1, ch] = n0 + np.cumsum(steps)
            arc_id[a:b + 1, ch] = a_i
            cuts = [a] + [int(k) for k in np.nonzero(steps)[0] + a] + [b + 1]
            for c0, c1 in itertools.pairwise(cuts):
                segments.append((ch, c0, c1 - 1, int(amb[c0, ch])))
            for k in np.nonzero(steps)[0] + a:
                slips.append((ch, int(k), int(size[k, ch]), bool(flagged[k, ch])))
            last_n = int(amb[b, ch])
            last_end = b
    return ArcTruth(amb, lli, arc_id, segments, slips, relocks)
