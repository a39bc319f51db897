"""Receiver faults and degenerate geometry for simulated campaigns (``simulate_campaign(faults=...)``,
``fgo-nav simulate --fault SPEC``).

A fault is given as ``kind`` or ``kind:key=value,key=value`` (times ``t`` and ``duration`` in seconds after the
first epoch), e.g. ``clock-jump:t=30,ms=1,phase=no`` or ``base-dropout:t=40,duration=60``. Each kind is applied
at the stage where it physically happens:

=========================  ============  ==============================================================================
kind                       stage         what it does (defaults)
=========================  ============  ==============================================================================
``clock-jump``             clock         receiver clock bias steps by ``ms`` (1) milliseconds at ``t`` (30) on
                                         ``receiver`` (rover); code, phase and the true reception time follow it
                                         exactly (the tag stays on the grid). ``phase=no`` (default, u-blox style):
                                         the carrier phase does not jump (``c ms / lambda`` removed again from the
                                         phase); ``repeat`` (0) > 0 repeats the jump every ``repeat`` s.
``power-failure``          receiver +    at ``t`` (30) every phase of ``receiver`` gets a new random integer
                           file          ambiguity without LLI, and the epoch carries RINEX epoch flag 1.
``cycle-slip-records``     receiver +    ``n`` (3) rover satellites slip at ``t`` (30) without LLI; a flag-6 record
                           file          lists them after that epoch (what a receiver writes when it knows).
``event``                  file          an external-event record (flag 5, no data) and a header-information record
                                         (flag 4, one COMMENT line) before the epoch at ``t`` (30).
``duplicate-epochs``       file          every epoch in [``t``, ``t + duration``] (30, 10) written twice.
``out-of-order``           file          epochs in the window (30, 10) written in swapped pairs.
``gap``                    receiver      ``receiver`` (rover) writes nothing for ``duration`` (120) s from ``t`` (30);
                                         tracking goes on (no LLI: a logger stop, not a loss of lock).
``unhealthy``              file (nav)    the navigation records of ``sat`` (auto: the highest GPS satellite) are
                                         marked unhealthy (SV health 1); its observations are unchanged.
``orbit-blunder``          file (nav)    the broadcast semi-major axis of ``sat`` (auto) is wrong by ``size``
                                         (5000) m: a radial error of about that size and a growing along-track one.
``base-dropout``           receiver      the base writes nothing for ``duration`` (60) s from ``t`` (30).
``few-sats``               receiver      the rover keeps only its ``n`` (2) highest satellites in the window
                                         (30, 20); ``n=0`` leaves the epochs out.
``single-sat-constellation``  receiver   ``system`` (E) keeps one satellite (the highest on average) for the whole
                                         campaign, at rover and base.
``narrow-street``          receiver      in the window (30, 30) the rover keeps satellites within ``width`` (15)
                                         deg of the street axis (its heading, either way) or above ``el`` (70) deg.
=========================  ============  ==============================================================================

``faults.csv`` (written next to the other files) lists the faults as resolved (satellites chosen, times).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..gnss import constants as K

FAULT_DEFAULTS: dict[str, dict] = {
    "clock-jump": {"t": 30.0, "ms": 1.0, "receiver": "rover", "phase": "no", "repeat": 0.0},
    "power-failure": {"t": 30.0, "receiver": "rover"},
    "cycle-slip-records": {"t": 30.0, "n": 3},
    "event": {"t": 30.0},
    "duplicate-epochs": {"t": 30.0, "duration": 10.0},
    "out-of-order": {"t": 30.0, "duration": 10.0},
    "gap": {"t": 30.0, "duration": 120.0, "receiver": "rover"},
    "unhealthy": {"sat": "auto"},
    "orbit-blunder": {"sat": "auto", "size": 5000.0},
    "base-dropout": {"t": 30.0, "duration": 60.0},
    "few-sats": {"t": 30.0, "duration": 20.0, "n": 2},
    "single-sat-constellation": {"system": "E"},
    "narrow-street": {"t": 30.0, "duration": 30.0, "width": 15.0, "el": 70.0},
}
FAULT_KINDS = tuple(FAULT_DEFAULTS)


@dataclass(frozen=True)
class Fault:
    """One fault switch: its kind and parameters (see the module docstring for the keys and defaults)."""

    kind: str
    params: dict = field(default_factory=dict)

    def get(self, key: str):
        return self.params.get(key, FAULT_DEFAULTS[self.kind].get(key))


def parse_fault(spec) -> Fault:
    """A :class:`Fault` from ``"kind"`` / ``"kind:key=value,..."`` (or a Fault / ``(kind, dict)``, returned as is).

    Raises:
        ConfigError: unknown kind or key, or a value of the wrong type.
    """
    if isinstance(spec, Fault):
        return spec
    if isinstance(spec, tuple) and len(spec) == 2:
        kind, given = spec[0], dict(spec[1])
    else:
        text = str(spec).strip()
        kind, _, rest = text.partition(":")
        given = {}
        for item in filter(None, (s.strip() for s in rest.split(","))):
            key, eq, val = item.partition("=")
            if not eq:
                raise ConfigError(f"fault {text!r}: {item!r} is not key=value", key="fault")
            given[key.strip()] = val.strip()
    kind = kind.strip()
    if kind not in FAULT_DEFAULTS:
        raise ConfigError(f"unknown fault {kind!r}; expected one of {', '.join(FAULT_KINDS)}", key="fault")
    defaults = FAULT_DEFAULTS[kind]
    params = {}
    for key, val in given.items():
        if key not in defaults:
            raise ConfigError(f"fault {kind}: unknown key {key!r}; expected {', '.join(defaults)}", key="fault")
        d = defaults[key]
        try:
            if isinstance(d, float):
                val = float(val)
                if not math.isfinite(val):
                    raise ValueError
            elif isinstance(d, int):
                val = int(val)
            else:
                val = str(val)
        except (TypeError, ValueError):
            raise ConfigError(f"fault {kind}: {key}={val!r} is not a {type(d).__name__}", key="fault") from None
        params[key] = val
    f = Fault(kind, params)
    if f.get("receiver") not in (None, "rover", "base"):
        raise ConfigError(f"fault {kind}: receiver must be rover or base", key="fault")
    if kind == "clock-jump" and f.get("phase") not in ("yes", "no"):
        raise ConfigError("fault clock-jump: phase must be yes or no", key="fault")
    return f


def parse_faults(specs) -> list[Fault]:
    if specs is None:
        return []
    if isinstance(specs, (str, Fault)):
        specs = [specs]
    return [parse_fault(s) for s in specs]


# --------------------------------------------------------------------------------------------------
# Stage 1: receiver clocks (inside run_campaign, before the measurements are generated)
def clock_jump_times(fault: Fault, t_tag: np.ndarray) -> list[float]:
    t0 = float(t_tag[0])
    first = t0 + fault.get("t")
    rep = fault.get("repeat")
    if rep and rep > 0:
        return [float(x) for x in np.arange(first, float(t_tag[-1]) + 1e-3, rep)]
    return [first]


def apply_clock_faults(faults, t_tag: np.ndarray, rover_clock: tuple, base_clock: tuple) -> tuple[tuple, tuple]:
    """Clock bias steps of the ``clock-jump`` faults: bias[t >= t_jump] += ms * 1e-3 (drift unchanged)."""
    clocks = {"rover": (rover_clock[0].copy(), rover_clock[1]), "base": (base_clock[0].copy(), base_clock[1])}
    for f in parse_faults(faults):
        if f.kind != "clock-jump":
            continue
        bias = clocks[f.get("receiver")][0]
        for tj in clock_jump_times(f, t_tag):
            bias[t_tag >= tj - 1e-3] += f.get("ms") * 1e-3
    return clocks["rover"], clocks["base"]


# --------------------------------------------------------------------------------------------------
# Stage 2: simulated receiver records (after run_campaign, before the files are written)
def _rs(res, name):
    return res.rover if name == "rover" else res.base


def _window(rs, f: Fault) -> np.ndarray:
    t = rs.t_tag_gps_s
    a = t[0] + f.get("t")
    return (t >= a - 1e-3) & (t <= a + f.get("duration") + 1e-3)


def _blank(rs, mask_ep_sat: np.ndarray) -> None:
    """Remove the measurements of (epoch, satellite) pairs (all bands)."""
    m = mask_ep_sat[..., None] & np.ones(rs.code_m.shape[2], bool)
    for arr in (rs.code_m, rs.phase_cyc, rs.doppler_hz, rs.cn0_dbhz):
        arr[m] = np.nan
    rs.lli[m] = 0


def _auto_sat(res, system: str = "G") -> str:
    rs = res.rover
    el = np.where(rs.tracked, rs.el_rad, np.nan)
    cand = [j for j, s in enumerate(rs.sats) if s[0] == system and np.isfinite(el[:, j]).mean() > 0.9]
    if not cand:
        raise ConfigError(f"no {system} satellite tracked through the campaign to apply the fault to", key="fault")
    return rs.sats[max(cand, key=lambda j: np.nanmean(el[:, j]))]


def apply_receiver_faults(res, faults, seed: int = 0) -> list[Fault]:
    """Apply the receiver-stage faults to a :class:`~fgo_nav.sim.campaign.CampaignResult` in place.

    Returns:
        The faults with their automatic choices resolved (``sat``), for the file stage and faults.csv.
    """
    rng = np.random.default_rng([int(seed), 0xFA17])
    out = []
    for f in parse_faults(faults):
        k = f.kind
        if k == "clock-jump" and f.get("phase") == "no":
            rs = _rs(res, f.get("receiver"))
            for tj in clock_jump_times(f, rs.t_tag_gps_s):
                after = rs.t_tag_gps_s >= tj - 1e-3
                # the clock step entered the phase as c*dt/lambda cycles: take it out again
                rs.phase_cyc[after] -= f.get("ms") * 1e-3 * K.C_MPS / rs.wavelength_m[None]
        elif k == "power-failure":
            rs = _rs(res, f.get("receiver"))
            after = rs.t_tag_gps_s >= rs.t_tag_gps_s[0] + f.get("t") - 1e-3
            jump = rng.integers(-100_000, 100_001, size=rs.phase_cyc.shape[1:]).astype(float)
            rs.phase_cyc[after] += jump[None]
        elif k == "cycle-slip-records":
            rs = res.rover
            k_ep = int(np.searchsorted(rs.t_tag_gps_s, rs.t_tag_gps_s[0] + f.get("t") - 1e-3))
            have = np.flatnonzero(np.isfinite(rs.phase_cyc[k_ep, :, 0]))
            pick = rng.choice(have, size=min(int(f.get("n")), len(have)), replace=False)
            sizes = rng.integers(5, 60, size=len(pick)) * rng.choice([-1, 1], size=len(pick))
            for j, s in zip(pick, sizes):
                rs.phase_cyc[k_ep:, j, :] += float(s)
            f = dataclasses.replace(f, params={**f.params, "sats": " ".join(sorted(rs.sats[j] for j in pick))})
        elif k == "gap":
            rs = _rs(res, f.get("receiver"))
            _blank(rs, _window(rs, f)[:, None] & np.ones(len(rs.sats), bool))
        elif k == "base-dropout":
            _blank(res.base, _window(res.base, f)[:, None] & np.ones(len(res.base.sats), bool))
        elif k == "few-sats":
            rs = res.rover
            win = _window(rs, f)
            el = np.where(np.isfinite(rs.code_m[..., 0]), rs.el_rad, -np.inf)
            rank = np.argsort(np.argsort(-el, axis=1), axis=1)
            _blank(rs, win[:, None] & (rank >= int(f.get("n"))))
        elif k == "single-sat-constellation":
            system = f.get("system")
            keep = _auto_sat(res, system)
            for rs in (res.rover, res.base):
                drop = np.array([s[0] == system and s != keep for s in rs.sats])
                _blank(rs, np.ones(len(rs.t_tag_gps_s), bool)[:, None] & drop[None])
            f = dataclasses.replace(f, params={**f.params, "sat": keep})
        elif k == "narrow-street":
            rs = res.rover
            win = _window(rs, f)
            tr = res.traj
            idx = np.clip(np.round((rs.t_tag_gps_s - tr.t_gps_s[0]) * res.params.imu_rate_hz).astype(int), 0,
                          len(tr.t_gps_s) - 1)
            heading = tr.rpy_rad[idx, 2]
            across = np.abs(np.sin(rs.az_rad - heading[:, None]))
            along = across <= math.sin(math.radians(f.get("width")))
            high = rs.el_rad >= math.radians(f.get("el"))
            _blank(rs, win[:, None] & ~(along | high))
        elif k in ("unhealthy", "orbit-blunder") and f.get("sat") == "auto":
            f = dataclasses.replace(f, params={**f.params, "sat": _auto_sat(res, "G")})
        out.append(f)
    return out


# --------------------------------------------------------------------------------------------------
# Stage 3: files (after write_campaign)
def _split_obs(text: str) -> tuple[str, list[str]]:
    head, sep, body = text.partition("END OF HEADER")
    nl = body.find("\n")
    header = head + sep + body[:nl + 1]
    blocks = re.split(r"(?m)^(?=>)", body[nl + 1:])
    return header, [b for b in blocks if b]


def _block_time(block: str) -> float:
    from ..gnss.timesys import datetime_to_gps_s

    s = block[1:29].split()
    y, mo, d, h, mi = (int(v) for v in s[:5])
    return datetime_to_gps_s(y, mo, d, h, mi, float(s[5]))


def _with_flag(block: str, flag: int, n_rec: int | None = None) -> str:
    line, _, rest = block.partition("\n")
    n = int(line[32:35]) if n_rec is None else n_rec
    return f"{line[:29]}{flag:3d}{n:3d}{line[35:]}\n{rest}"


def _apply_obs_file(path: Path, faults: list[Fault]) -> None:
    header, blocks = _split_obs(path.read_text())
    times = np.array([_block_time(b) for b in blocks])
    t0 = times[0]
    for f in faults:
        k = f.kind
        if k in ("duplicate-epochs", "out-of-order"):
            a = t0 + f.get("t")
            idx = [i for i, t in enumerate(times) if a - 1e-6 <= t <= a + f.get("duration") + 1e-6]
            if k == "duplicate-epochs":
                for i in idx:
                    blocks[i] = blocks[i] + blocks[i]
            else:
                for i, j in zip(idx[0::2], idx[1::2]):
                    blocks[i], blocks[j] = blocks[j], blocks[i]
                    times[i], times[j] = times[j], times[i]
            continue
        i = int(np.argmin(np.abs(times - (t0 + f.get("t")))))
        if k == "power-failure":
            blocks[i] = _with_flag(blocks[i], 1)
        elif k == "event":
            line = blocks[i].partition("\n")[0]
            comment = f"{'simulated receiver event (fault switch)':<60s}COMMENT\n"
            blocks[i] = (_with_flag(line + "\n", 5, 0) + _with_flag(line + "\n", 4, 1) + comment + blocks[i])
        elif k == "cycle-slip-records":
            sats = set(f.get("sats").split())
            line, _, rest = blocks[i].partition("\n")
            recs = [r for r in rest.splitlines(keepends=True) if r[:3] in sats]
            blocks[i] = blocks[i] + _with_flag(line + "\n", 6, len(recs)) + "".join(recs)
    path.write_text(header + "".join(blocks))


def _fmt19(v: float) -> str:
    return f"{v:19.12E}"


def _apply_nav_file(path: Path, faults: list[Fault]) -> None:
    lines = path.read_text().splitlines(keepends=True)
    body = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    for f in faults:
        if f.kind not in ("unhealthy", "orbit-blunder"):
            continue
        sat = f.get("sat")
        if sat[0] not in "GECJ":
            raise ConfigError(f"fault {f.kind}: only Keplerian systems (G, E, C, J), not {sat}", key="fault")
        for i in range(body, len(lines)):
            if not lines[i].startswith(sat + " "):
                continue
            if f.kind == "unhealthy":
                ln = lines[i + 6]
                lines[i + 6] = ln[:23] + _fmt19(1.0) + ln[42:]
            else:
                ln = lines[i + 2]
                sqrt_a = float(ln[61:80].replace("D", "E"))
                new = math.sqrt(sqrt_a ** 2 + f.get("size"))
                lines[i + 2] = ln[:61] + _fmt19(new) + ln[80:]
    path.write_text("".join(lines))


def apply_file_faults(files, faults: list[Fault]) -> None:
    """Apply the file-stage faults to a written campaign (:class:`~fgo_nav.sim.campaign.CampaignFiles`) and
    write ``faults.csv``."""
    faults = parse_faults(faults)
    rover = [f for f in faults if f.kind in ("duplicate-epochs", "out-of-order", "event", "cycle-slip-records")
             or (f.kind == "power-failure" and f.get("receiver") == "rover")]
    base = [f for f in faults if f.kind == "power-failure" and f.get("receiver") == "base"]
    if rover:
        _apply_obs_file(Path(files.rover_obs), rover)
    if base:
        _apply_obs_file(Path(files.base_obs), base)
    _apply_nav_file(Path(files.nav), faults)
    write_faults_csv(Path(files.out_dir) / "faults.csv", faults, files)


def write_faults_csv(path: Path, faults: list[Fault], files=None) -> None:
    with open(path, "w", newline="\n") as fh:
        fh.write("kind,parameters\n")
        for f in faults:
            params = {**FAULT_DEFAULTS[f.kind], **f.params}
            fh.write(f"{f.kind},\"{' '.join(f'{k}={v}' for k, v in params.items())}\"\n")


__all__ = [
    "FAULT_DEFAULTS",
    "FAULT_KINDS",
    "Fault",
    "apply_clock_faults",
    "apply_file_faults",
    "apply_receiver_faults",
    "parse_fault",
    "parse_faults",
]
