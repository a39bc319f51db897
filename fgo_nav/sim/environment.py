"""Signal environment of the simulated rover: street canyons, NLOS reception, C/N0, tunnels.

* Buildings: two rows of blocks along the route (left and right of the road), each block with a length, a
  height and a setback from the road axis, with gaps (cross streets, open lots). The route is a chain of
  streets, so the blocks are indexed by the distance travelled ``s``.
* Masking (street-canyon geometry): a satellite at azimuth ``az`` and elevation ``el`` seen from a vehicle with
  heading ``psi`` is on the right of the road if ``sin(az - psi) > 0``. Its ray reaches the building face of
  that side (setback ``d``) after a horizontal distance ``L = d / |sin(az - psi)|``, at the along-road offset
  ``L cos(az - psi)``; the satellite is masked when the block there rises above the ray:
  ``tan(el) L < H - h_antenna``.
* NLOS: a masked satellite is received by reflection from the opposite building row with probability
  ``p_nlos`` (a smooth per-satellite random process, so NLOS comes in runs); the extra path is
  ``2 d_opposite cos(el) |sin(az - psi)|`` (specular reflection on a vertical wall) plus 0.5 to 3 m, on code
  and phase alike, with the C/N0 lowered by 8 to 18 dB.
* C/N0 in line of sight: ``cn0_min + (cn0_max - cn0_min) sqrt(sin el)`` + a per-satellite offset + a slow
  fluctuation; 2 to 8 dB less near a building edge (diffraction, within 3 deg of the edge).
* Outages: tunnels/underpasses of 5 to 30 s where nothing is tracked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .imu_model import gauss_markov


@dataclass(frozen=True)
class BuildingRows:
    """Block boundaries, heights and setbacks of the two rows (index 0 left, 1 right)."""

    edges_m: tuple[np.ndarray, np.ndarray]       # (n_blocks + 1,) along-route boundaries of each side
    height_m: tuple[np.ndarray, np.ndarray]      # (n_blocks,) heights above ground, 0 for a gap
    setback_m: tuple[np.ndarray, np.ndarray]     # (n_blocks,) lateral distances of the faces

    def lookup(self, side: int, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        e = self.edges_m[side]
        k = np.clip(np.searchsorted(e, s_m, side="right") - 1, 0, len(e) - 2)
        return self.height_m[side][k], self.setback_m[side][k]


def make_buildings(total_length_m: float, height_range_m, setback_range_m, block_range_m, p_gap: float,
                   rng: np.random.Generator) -> BuildingRows:
    """Random building rows covering ``[-500, total_length + 500]`` m of route."""
    edges, heights, setbacks = [], [], []
    for _side in range(2):
        s = -500.0
        e = [s]
        h, d = [], []
        while s < total_length_m + 500.0:
            ln = rng.uniform(*block_range_m)
            s += ln
            e.append(s)
            gap = rng.uniform() < p_gap
            h.append(0.0 if gap else rng.uniform(*height_range_m))
            d.append(rng.uniform(*setback_range_m))
        edges.append(np.array(e))
        heights.append(np.array(h))
        setbacks.append(np.array(d))
    return BuildingRows(tuple(edges), tuple(heights), tuple(setbacks))


@dataclass
class Visibility:
    """Per (epoch, satellite) signal conditions of one receiver.

    Attributes:
        los: line of sight free.
        nlos: received only by reflection (extra delay ``nlos_delay_m``).
        cn0_dbhz: carrier-to-noise density of the received signal (NaN when not received).
        received: los or nlos.
    """

    los: np.ndarray
    nlos: np.ndarray
    nlos_delay_m: np.ndarray
    cn0_dbhz: np.ndarray
    received: np.ndarray


def cn0_open_sky(el_rad: np.ndarray, cn0_min: float, cn0_max: float) -> np.ndarray:
    """Line-of-sight C/N0 from the elevation [dB-Hz]."""
    return cn0_min + (cn0_max - cn0_min) * np.sqrt(np.clip(np.sin(el_rad), 0.0, 1.0))


def evaluate_visibility(el_rad: np.ndarray, az_rad: np.ndarray, heading_rad: np.ndarray, s_m: np.ndarray,
                        buildings: BuildingRows | None, antenna_height_m: float, p_nlos: float,
                        cn0_min: float, cn0_max: float, epoch_dt_s: float, rng: np.random.Generator,
                        zero_noise: bool) -> Visibility:
    """Masking, NLOS and C/N0 for a receiver (``buildings=None``: open sky).

    Args:
        el_rad, az_rad: (n_ep, n_sat) elevation and azimuth.
        heading_rad: (n_ep,) road direction (vehicle yaw, clockwise from north).
        s_m: (n_ep,) distance along the route.
        buildings: building rows, or None.
        antenna_height_m: antenna height above the road [m].
        p_nlos: probability of receiving a masked satellite by reflection.
        cn0_min, cn0_max: C/N0 at the horizon and zenith [dB-Hz].
        epoch_dt_s: epoch interval [s] (for the correlation of the random processes).
        rng: random generator (always consumed identically, also with ``zero_noise``).
        zero_noise: no C/N0 fluctuation and no NLOS.
    """
    n_ep, n_sat = el_rad.shape
    sat_offset = rng.normal(0.0, 1.5, n_sat)
    fluct = gauss_markov(n_ep, epoch_dt_s, np.full(n_sat, 1.0), 30.0, rng)
    u_nlos = gauss_markov(n_ep, epoch_dt_s, np.ones(n_sat), 20.0, rng)
    nlos_loss = rng.uniform(8.0, 18.0, n_sat)
    nlos_extra = rng.uniform(0.5, 3.0, n_sat)
    cn0 = cn0_open_sky(el_rad, cn0_min, cn0_max)
    if not zero_noise:
        cn0 = cn0 + sat_offset + fluct
    above = el_rad > 0.0
    if buildings is None:
        los = above.copy()
        nlos = np.zeros_like(los)
        delay = np.zeros(el_rad.shape)
    else:
        alpha = az_rad - heading_rad[:, None]
        sa, ca = np.sin(alpha), np.cos(alpha)
        side = (sa > 0).astype(int)  # 1 right, 0 left
        abs_sa = np.maximum(np.abs(sa), 1e-6)
        hgt = np.zeros(el_rad.shape)
        d_side = np.zeros(el_rad.shape)
        d_opp = np.zeros(el_rad.shape)
        for sd in (0, 1):
            m = side == sd
            # setback at the vehicle gives the ray length to the face
            _h0, d_here = buildings.lookup(sd, np.broadcast_to(s_m[:, None], el_rad.shape)[m])
            ell = d_here / abs_sa[m]
            h_at, _ = buildings.lookup(sd, np.broadcast_to(s_m[:, None], el_rad.shape)[m] + np.clip(
                ell * ca[m], -300.0, 300.0))
            hgt[m] = h_at
            d_side[m] = d_here
            _h1, d_o = buildings.lookup(1 - sd, np.broadcast_to(s_m[:, None], el_rad.shape)[m])
            d_opp[m] = d_o
        h_rel = np.maximum(hgt - antenna_height_m, 0.0)
        edge_el = np.arctan2(h_rel * abs_sa, d_side)
        los = above & (el_rad > edge_el)
        margin = el_rad - edge_el
        diffr = los & (h_rel > 0) & (margin < np.radians(3.0))
        if not zero_noise:
            cn0 = cn0 - np.where(diffr, 2.0 + 6.0 * (1.0 - margin / np.radians(3.0)), 0.0)
        thresh = _norm_ppf(1.0 - p_nlos) if 0.0 < p_nlos < 1.0 else (np.inf if p_nlos <= 0 else -np.inf)
        nlos = above & ~los & (u_nlos > thresh) & (not zero_noise)
        delay = np.where(nlos, 2.0 * d_opp * np.cos(el_rad) * abs_sa + nlos_extra, 0.0)
        cn0 = cn0 - np.where(nlos, nlos_loss, 0.0)
    received = los | nlos
    cn0 = np.where(received, cn0, np.nan)
    return Visibility(los, nlos, delay, cn0, received)


def _norm_ppf(p: float) -> float:
    from scipy.stats import norm

    return float(norm.ppf(p))


def draw_outages(t_gps_s: np.ndarray, moving: np.ndarray, rate_per_10min: float, dur_range_s,
                 rng: np.random.Generator) -> list[tuple[float, float]]:
    """Tunnel/underpass intervals (start, end) [s], starting while the vehicle moves, not overlapping."""
    t0, t1 = float(t_gps_s[0]), float(t_gps_s[-1])
    n = rng.poisson(rate_per_10min * (t1 - t0) / 600.0)
    starts = np.sort(rng.uniform(t0 + 60.0, max(t1 - 10.0, t0 + 61.0), n))
    durs = rng.uniform(*dur_range_s, n)
    out = []
    last_end = -np.inf
    for a, d in zip(starts, durs):
        k = np.searchsorted(t_gps_s, a)
        # move the start to the next moving epoch (tunnels are driven through)
        mv = np.nonzero(moving[k:])[0]
        if len(mv) == 0:
            continue
        a = float(t_gps_s[k + mv[0]])
        if a <= last_end + 30.0 or a + d > t1:
            continue
        out.append((a, a + d))
        last_end = a + d
    return out
