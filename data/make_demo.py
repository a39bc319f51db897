"""Regenerate the demo campaign bundled in the package (fgo_nav/data/demo/).

    python3 data/make_demo.py

A 180 s simulated suburban drive (seed 7) from fgo_nav's own simulator on the bundled broadcast navigation file;
gzip-compressed, with the 100 Hz truth thinned to 10 Hz to keep the wheel small.
"""

from __future__ import annotations

import gzip
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fgo_nav.sim.campaign import simulate_campaign  # noqa: E402

SCENARIO, SEED, DURATION_S = "suburban", 7, 180.0
DEST = REPO / "fgo_nav" / "data" / "demo"


def _gz(src: Path, dst: Path) -> None:
    with open(src, "rb") as f, gzip.GzipFile(dst, "wb", mtime=0) as g:
        shutil.copyfileobj(f, g)


def main() -> None:
    with tempfile.TemporaryDirectory() as td:
        files = simulate_campaign(Path(td), scenario=SCENARIO, seed=SEED, duration_s=DURATION_S)
        DEST.mkdir(parents=True, exist_ok=True)
        for p in DEST.glob("*"):
            if p.name != "PROVENANCE.md":
                p.unlink()
        for name in ("rover.obs", "base.obs", "nav.rnx", "imu.csv"):
            _gz(Path(td) / name, DEST / f"{name}.gz")
        lines = (Path(td) / "truth.csv").read_text().splitlines(keepends=True)
        with gzip.GzipFile(DEST / "truth_10hz.csv.gz", "wb", mtime=0) as g:
            g.write(lines[0].encode())
            g.write("".join(lines[1::10]).encode())
        for name in ("events.csv", "ambiguities.csv", "truth_gnss.csv"):
            shutil.copy(Path(td) / name, DEST / name)
        cfg = files.config.read_text()
        for a, b in (('"rover.obs"', '"rover.obs.gz"'), ('"base.obs"', '"base.obs.gz"'), ('"nav.rnx"', '"nav.rnx.gz"'),
                     ('"imu.csv"', '"imu.csv.gz"'), ('reference = "truth.csv"', 'reference = "truth_10hz.csv.gz"')):
            assert a in cfg, a
            cfg = cfg.replace(a, b)
        (DEST / "config.toml").write_text(cfg)
    print(f"demo campaign written to {DEST}")


if __name__ == "__main__":
    main()
