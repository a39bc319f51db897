"""RTKLIB as a peer: an ``rnx2rtkp`` configuration that matches a :class:`fgo_nav.config.Config`, running it,
and reading its ``.pos`` back as a :class:`fgo_nav.records.Solution`.

What is matched (RTKLIB 2.4.3 option names):

========================  =================================================================================
ours                      RTKLIB
========================  =================================================================================
mode                      ``pos1-posmode``: standalone -> ``single``, dgnss and gnss-ins -> ``dgps``,
                          float-rtk and float-rtk-ins -> ``kinematic`` with ``pos2-armode=off`` (float),
                          fixed-rtk(-ins) -> ``kinematic`` with ``pos2-armode=continuous``
[gnss] frequencies        ``pos1-frequency`` 1 (L1), 2 (L1+L2), 3 (L1+L2+L5: 2.4.3 has no L1+L5 alone)
[gnss] systems            ``pos1-navsys`` bit mask (G 1, R 4, E 8, J 16, C 32)
[gnss] elevation mask     ``pos1-elmask`` [deg]
[gnss] C/N0 mask          ``pos1-snrmask_r/_b = on``, ``pos1-snrmask_L1/L2/L5`` the mask in all 9 elevation bins
[inputs] base position    ``ant2-postype=xyz`` + ``ant2-pos1..3``, or ``rinexhead`` without one
iono / tropo              ``pos1-ionoopt=brdc`` (Klobuchar, as our standalone; it cancels in the short-baseline
                          differences of both) and ``pos1-tropopt=saas`` (Saastamoinen, as ours)
GLONASS                   ``pos2-gloarmode=off`` (we never fix GLONASS ambiguities)
========================  =================================================================================

Not matched (RTKLIB has its own): the measurement weighting (its ``stats-eratio``/``stats-errphase`` error
model against our C/N0-elevation sigmas), the outlier tests and RTKLIB's Kalman filter dynamics; RTKLIB runs
forward only, where our ``batch`` smoother sees the whole campaign.

RTKLIB reads gzip files by calling gzip and writing the uncompressed copy next to the input, which fails on
read-only data folders, so :func:`prepare_inputs` decompresses into a work folder first.
"""

from __future__ import annotations

import gzip
import logging
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import MODES, Config
from .errors import ConfigError, FgoNavError, InputFileError
from .records import Solution

log = logging.getLogger(__name__)

# Our mode -> RTKLIB pos1-posmode
RTKLIB_MODE_FOR = {
    "standalone": "single",
    "dgnss": "dgps",
    "gnss-ins": "dgps",
    "float-rtk": "kinematic",
    "float-rtk-ins": "kinematic",
    "fixed-rtk": "kinematic-fix",
    "fixed-rtk-ins": "kinematic-fix",
}
RTKLIB_POSMODES = ("single", "dgps", "kinematic", "kinematic-fix")
NAVSYS_BITS = {"G": 1, "S": 2, "R": 4, "E": 8, "J": 16, "C": 32, "I": 64}
# Label shown in comparison tables: what RTKLIB was asked to compute
RTKLIB_LABELS = {"single": "rtklib:single", "dgps": "rtklib:dgps", "kinematic": "rtklib:kinematic-float",
                 "kinematic-fix": "rtklib:kinematic-fix"}


def find_rnx2rtkp() -> str | None:
    """Path of ``rnx2rtkp`` on PATH, or None."""
    return shutil.which("rnx2rtkp")


def rtklib_version(pos_path) -> str:
    """The program and version in the header of a ``.pos`` file RTKLIB wrote (``"RTKLIB ver.2.4.3"``), or ``""``."""
    try:
        with open(pos_path, encoding="ascii", errors="replace") as f:
            for _, line in zip(range(20), f):
                if line.startswith("% program"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def rtklib_posmode_for(mode: str) -> str:
    """The RTKLIB positioning mode that corresponds to one of ours (see the module table)."""
    if mode in RTKLIB_POSMODES:
        return mode
    try:
        return RTKLIB_MODE_FOR[mode]
    except KeyError:
        raise ConfigError(f"no RTKLIB counterpart for mode {mode!r}; expected one of {', '.join(MODES)} or an "
                          f"RTKLIB mode {', '.join(RTKLIB_POSMODES)}") from None


def _frequency_option(frequencies) -> str:
    f = set(frequencies)
    if f == {"L1"}:
        return "1"
    if f == {"L1", "L2"}:
        return "2"
    if "L5" in f:
        if "L2" not in f:
            log.warning("RTKLIB 2.4.3 cannot use L1+L5 without L2: running it with L1+L2+L5")
        return "3"
    raise ConfigError(f"RTKLIB needs L1 among the frequencies (got {sorted(f)})", section="gnss", key="frequencies")


def rtklib_options(cfg: Config, posmode: str) -> dict[str, str]:
    """The ``rnx2rtkp`` options that match ``cfg`` for an RTKLIB positioning mode.

    Args:
        cfg: our configuration.
        posmode: ``single``, ``dgps``, ``kinematic`` (float) or ``kinematic-fix`` (integer AR, continuous).

    Returns:
        option name -> value (text as written in the configuration file).
    """
    if posmode not in RTKLIB_POSMODES:
        raise ConfigError(f"unknown RTKLIB mode {posmode!r}; expected one of {', '.join(RTKLIB_POSMODES)}")
    g = cfg.gnss
    navsys = 0
    for s in g.systems:
        navsys |= NAVSYS_BITS[s]
    snr = ",".join([f"{g.cn0_mask_dbhz:g}"] * 9)
    opts = {
        "pos1-posmode": "kinematic" if posmode == "kinematic-fix" else posmode,
        "pos1-frequency": _frequency_option(g.frequencies),
        "pos1-soltype": "forward",
        "pos1-elmask": f"{g.elevation_mask_deg:g}",
        "pos1-snrmask_r": "on",
        "pos1-snrmask_b": "on",
        "pos1-snrmask_L1": snr,
        "pos1-snrmask_L2": snr,
        "pos1-snrmask_L5": snr,
        "pos1-dynamics": "off",
        "pos1-tidecorr": "off",
        "pos1-ionoopt": "brdc",
        "pos1-tropopt": "saas",
        "pos1-sateph": "brdc",
        "pos1-navsys": str(navsys),
        "pos2-armode": "continuous" if posmode == "kinematic-fix" else "off",
        "pos2-gloarmode": "off",
        "pos2-maxage": f"{g.max_base_age_s:g}",
        "out-solformat": "xyz",
        "out-outhead": "on",
        "out-timesys": "gpst",
        "out-timeform": "hms",
        "out-timendec": "3",
        "out-height": "ellipsoidal",
    }
    base = cfg.inputs.base_position_ecef_m
    if base is not None:
        opts.update({"ant2-postype": "xyz", "ant2-pos1": f"{base[0]:.4f}", "ant2-pos2": f"{base[1]:.4f}",
                     "ant2-pos3": f"{base[2]:.4f}"})
    else:
        opts["ant2-postype"] = "rinexhead"
    return opts


def write_rtklib_config(path, cfg: Config, posmode: str) -> Path:
    """Write an RTKLIB configuration file (``rnx2rtkp -k``) matching ``cfg``; returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# RTKLIB rnx2rtkp options written by fgo_nav.rtklib to match "
             + (str(cfg.path) if cfg.path else "a configuration")]
    lines += [f"{k:<20s}={v}" for k, v in rtklib_options(cfg, posmode).items()]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return path


def _plain_copy(src: Path, work_dir: Path, name: str) -> Path:
    with open(src, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    if not gz:
        return src
    dst = work_dir / name
    if not dst.exists() or dst.stat().st_mtime < src.stat().st_mtime:
        try:
            dst.write_bytes(gzip.decompress(src.read_bytes()))
        except (OSError, EOFError) as err:
            raise InputFileError(src, f"corrupt gzip file: {err}") from None
    return dst


@dataclass
class RtklibInputs:
    """Plain-text input files for rnx2rtkp."""

    rover_obs: Path
    base_obs: Path | None
    nav: list[Path] = field(default_factory=list)


def prepare_inputs(cfg: Config, work_dir) -> RtklibInputs:
    """Uncompressed copies of the campaign's RINEX files in ``work_dir`` (plain files are used in place)."""
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    inp = cfg.inputs
    if inp.rover_obs is None:
        raise ConfigError("missing: the rover observation file is required", cfg.path, "inputs", "rover_obs")

    def stem(p: Path) -> str:
        return p.name[:-3] if p.name.endswith(".gz") else p.name

    rover = _plain_copy(Path(inp.rover_obs), work, "rover_" + stem(Path(inp.rover_obs)))
    base = None if inp.base_obs is None else _plain_copy(Path(inp.base_obs), work, "base_" + stem(Path(inp.base_obs)))
    nav = [_plain_copy(Path(p), work, f"nav{k}_" + stem(Path(p))) for k, p in enumerate(inp.nav)]
    return RtklibInputs(rover, base, nav)


def gpst_arg(t_gps_s: float) -> list[str]:
    """``rnx2rtkp -ts/-te`` arguments (``yyyy/mm/dd``, ``hh:mm:ss``) for a GPS time [s], whole seconds."""
    from .output import format_gpst

    day, hms = format_gpst(float(t_gps_s), decimals=0).split()
    return [day, hms]


@dataclass
class RtklibRun:
    """One rnx2rtkp run: its files, command line and wall time."""

    posmode: str
    pos_path: Path
    conf_path: Path
    args: list[str]
    runtime_s: float
    stderr: str = ""


def run_rnx2rtkp(cfg: Config, posmode: str, out_dir, t_start_gps_s: float | None = None,
                 t_end_gps_s: float | None = None, exe: str | None = None, work_dir=None,
                 timeout_s: float = 3600.0) -> RtklibRun:
    """Run rnx2rtkp on the campaign of ``cfg`` with a matching configuration.

    Args:
        cfg: our configuration (input files, options).
        posmode: RTKLIB mode (see :func:`rtklib_posmode_for`).
        out_dir: where ``rtklib_<posmode>.conf`` and ``rtklib_<posmode>.pos`` are written.
        t_start_gps_s, t_end_gps_s: processing window (``-ts``/``-te``, whole GPS seconds), or None.
        exe: the rnx2rtkp executable (default: on PATH).
        work_dir: folder for uncompressed inputs (default ``out_dir/rtklib_inputs``).

    Raises:
        FgoNavError: rnx2rtkp missing or failing, or no solution written.
    """
    exe = exe or find_rnx2rtkp()
    if exe is None:
        raise FgoNavError("RTKLIB's rnx2rtkp is not installed (not found on PATH); install it (Debian: apt-get "
                          "install rtklib) or leave out --rtklib")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if posmode in ("dgps", "kinematic", "kinematic-fix") and cfg.inputs.base_obs is None:
        raise ConfigError(f"RTKLIB mode {posmode} needs base-station observations", cfg.path, "inputs", "base_obs")
    inputs = prepare_inputs(cfg, work_dir if work_dir is not None else out / "rtklib_inputs")
    conf = write_rtklib_config(out / f"rtklib_{posmode}.conf", cfg, posmode)
    pos = out / f"rtklib_{posmode}.pos"
    args = [exe, "-k", str(conf), "-o", str(pos)]
    if t_start_gps_s is not None:
        args += ["-ts", *gpst_arg(t_start_gps_s)]
    if t_end_gps_s is not None:
        args += ["-te", *gpst_arg(t_end_gps_s)]
    args.append(str(inputs.rover_obs))
    if posmode != "single" and inputs.base_obs is not None:
        args.append(str(inputs.base_obs))
    args += [str(p) for p in inputs.nav]
    if pos.exists():
        pos.unlink()
    log.info("running %s", " ".join(args))
    t0 = time.perf_counter()
    try:
        p = subprocess.run(args, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise FgoNavError(f"rnx2rtkp ({posmode}) did not finish within {timeout_s:.0f} s") from None
    dt = time.perf_counter() - t0
    if p.returncode != 0 or not pos.exists():
        tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
        raise FgoNavError(f"rnx2rtkp ({posmode}) failed with status {p.returncode}: {' | '.join(tail)}")
    return RtklibRun(posmode, pos, conf, args, dt, p.stderr)


def read_pos_solution(path, mode: str = "rtklib", solver: str = "", runtime_s: float = 0.0) -> Solution:
    """An RTKLIB ``.pos`` file as a :class:`Solution` (position, Q, ns, standard deviations).

    Raises:
        InputFileError: malformed file; also a file with no solution line.
    """
    from .io.reference import read_reference

    path = Path(path)
    traj = read_reference(path)
    n = len(traj.t_gps_s)
    sol = Solution.empty(n, mode=mode, solver=solver)
    sol.t_gps_s[:] = traj.t_gps_s
    sol.pos_ecef_m[:] = traj.pos_ecef_m
    if traj.std_enu_m is not None:
        sol.std_enu_m[:] = traj.std_enu_m
    if traj.vel_enu_mps is not None:
        sol.vel_enu_mps[:] = traj.vel_enu_mps
    if traj.quality is not None:
        sol.quality[:] = traj.quality
    # ns is the column after Q in both the llh and xyz layouts: 2 time fields, 3 coordinates, Q, ns
    from .io.imu import read_text

    ns_by_t: dict[float, int] = {}
    for line in read_text(path).splitlines():
        s = line.split()
        if len(s) >= 7 and not line.startswith("%"):
            try:
                t = _pos_time(s[0], s[1])
                ns_by_t.setdefault(round(t, 3), int(s[6]))
            except ValueError:
                continue
    sol.n_sats[:] = [ns_by_t.get(round(float(t), 3), 0) for t in sol.t_gps_s]
    sol.runtime_s = float(runtime_s)
    return sol


def _pos_time(a: str, b: str) -> float:
    from .gnss.timesys import SECONDS_PER_WEEK, datetime_to_gps_s

    if "/" in a:
        y, mo, d = (int(v) for v in a.split("/"))
        hh, mm, ss = b.split(":")
        return datetime_to_gps_s(y, mo, d) + int(hh) * 3600.0 + int(mm) * 60.0 + float(ss)
    return int(a) * SECONDS_PER_WEEK + float(b)


def solve_rtklib(cfg: Config, posmode: str, out_dir, t_start_gps_s: float | None = None,
                 t_end_gps_s: float | None = None, **kw) -> tuple[Solution, RtklibRun]:
    """Run rnx2rtkp (see :func:`run_rnx2rtkp`) and read its solution back."""
    run = run_rnx2rtkp(cfg, posmode, out_dir, t_start_gps_s, t_end_gps_s, **kw)
    label = RTKLIB_LABELS[posmode]
    sol = read_pos_solution(run.pos_path, mode=label.split(":", 1)[0], solver=label.split(":", 1)[1],
                            runtime_s=run.runtime_s)
    if np.count_nonzero(np.isfinite(sol.t_gps_s)) == 0:
        raise FgoNavError(f"rnx2rtkp ({posmode}) wrote no solution: {run.pos_path}")
    return sol, run
