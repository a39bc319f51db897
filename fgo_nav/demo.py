"""``fgo-nav demo``: the main job on the campaign bundled in the package (a simulated suburban drive with a
100 Hz IMU and exact truth, see ``fgo_nav/data/demo/PROVENANCE.md``)."""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path

from .config import load_config
from .errors import FgoNavError

DEMO_MODE = "float-rtk-ins"
DEMO_SOLVER = "batch"


def demo_config_path() -> Path:
    p = Path(str(resources.files("fgo_nav") / "data" / "demo" / "config.toml"))
    if not p.exists():
        raise FgoNavError(f"the bundled demo campaign is missing ({p}); reinstall fgo_nav")
    return p


def run_demo(out_dir: Path | str = "demo_out"):
    """Run the demo; returns (RunResult, a note saying which mode/solver ran)."""
    from .pipeline import available_modes, run

    cfg = load_config(demo_config_path())
    have = available_modes()
    if have["graph"]:
        mode, solver = DEMO_MODE, DEMO_SOLVER
        note = f"fgo-nav demo: {mode} with the {solver} factor-graph smoother on the bundled simulated campaign"
    else:
        mode, solver = "dgnss", "wls"
        note = ("fgo-nav demo: the factor graph is not in this build yet; running the best mode that exists, "
                "dgnss (epoch-wise single-differenced code + Doppler), on the bundled simulated campaign")
    cfg = dataclasses.replace(cfg, output=dataclasses.replace(cfg.output, plots=True))
    res = run(cfg, Path(out_dir), mode=mode, solver=solver)
    return res, note
