"""The fgo-nav command line end to end: results on disk, and bad input -> one clear message, exit status 2."""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.cli import EXIT_USER_ERROR, main

BASE_POS = [-2430697.636, -4704189.056, 3544329.070]


@pytest.fixture(scope="module")
def ucr_excerpt(tmp_path_factory):
    """First 120 s of the ucr drive (rover, base, nav, reference) written to a temp folder + config."""
    from conftest import SHARED_DATA

    src = SHARED_DATA / "ucr_riverside_rtk"
    if not src.exists():
        pytest.skip("shared dataset not available")
    from fgo_nav.io.rinex_obs import read_rinex_obs, write_rinex_obs

    d = tmp_path_factory.mktemp("ucr")
    rover = read_rinex_obs(src / "COM3_200712.obs.gz", systems=("G", "E", "C"))
    t0, t1 = rover.epochs[0].t_gps_s, rover.epochs[119].t_gps_s
    rover.epochs = rover.epochs[:120]
    base = read_rinex_obs(src / "rbst0711base.obs.gz", systems=("G", "E", "C"))
    base.epochs = [e for e in base.epochs if t0 - 2 <= e.t_gps_s <= t1 + 2]
    write_rinex_obs(d / "rover.obs", rover)
    write_rinex_obs(d / "base.obs.gz", base)
    shutil.copy(src / "COM3_200712.nav.gz", d / "nav.rnx.gz")
    shutil.copy(src / "groundtruth.csv.gz", d / "groundtruth.csv.gz")
    (d / "campaign.toml").write_text(f"""
[inputs]
rover_obs = "rover.obs"
base_obs = "base.obs.gz"
nav = ["nav.rnx.gz"]
base_position_ecef_m = {BASE_POS}
reference = "groundtruth.csv.gz"

[gnss]
systems = ["G", "E", "C"]

[solver]
mode = "dgnss"
kind = "batch"

[output]
plots = false
""")
    return d


def _run(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_run_dgnss_writes_outputs(ucr_excerpt, tmp_path, capsys):
    out = tmp_path / "o"
    code, stdout, err = _run(["run", ucr_excerpt / "campaign.toml", "--solver", "wls", "--out", out], capsys)
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "dgnss"
    assert m["n_epochs"] > 100
    assert m["horizontal_error_m"]["p68"] < 1.5
    lines = [ln for ln in (out / "solution.pos").read_text().splitlines() if not ln.startswith("%")]
    assert len(lines) == 120
    assert "horizontal error" in stdout
    # evaluate command on our own .pos reproduces the run's metrics
    code, stdout, err = _run(["evaluate", out / "solution.pos", ucr_excerpt / "groundtruth.csv.gz", "--out",
                              tmp_path / "m2.json"], capsys)
    assert code == 0, err
    m2 = json.loads((tmp_path / "m2.json").read_text())
    assert m2["horizontal_error_m"]["p68"] == pytest.approx(m["horizontal_error_m"]["p68"], abs=2e-3)


def _user_error(args, capsys, *needles):
    code, out, err = _run(args, capsys)
    assert code == EXIT_USER_ERROR
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


def test_misspelled_config_key(ucr_excerpt, tmp_path, capsys):
    _copy_campaign(ucr_excerpt, tmp_path / "c")
    cfg = tmp_path / "c" / "bad.toml"
    cfg.write_text((ucr_excerpt / "campaign.toml").read_text().replace("[gnss]", "[gnss]\nelevaton_mask_deg = 5"))
    _user_error(["run", cfg, "--out", tmp_path / "o"], capsys, "bad.toml", "gnss", "elevaton_mask_deg",
                "elevation_mask_deg")


def _copy_campaign(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst / "campaign.toml"


def test_truncated_rinex_reports_file(ucr_excerpt, tmp_path, capsys):
    cfg = _copy_campaign(ucr_excerpt, tmp_path / "c")
    rover = tmp_path / "c" / "rover.obs"
    text = rover.read_text().splitlines(keepends=True)
    header_end = next(i for i, l in enumerate(text) if "END OF HEADER" in l)
    rover.write_text("".join(text[:header_end - 3]))  # header cut: no END OF HEADER
    _user_error(["run", cfg, "--solver", "wls", "--out", tmp_path / "o"], capsys, "rover.obs")


def test_unknown_rinex_version(ucr_excerpt, tmp_path, capsys):
    cfg = _copy_campaign(ucr_excerpt, tmp_path / "c")
    rover = tmp_path / "c" / "rover.obs"
    text = rover.read_text()
    rover.write_text("     9.99" + text[9:])
    _user_error(["run", cfg, "--solver", "wls", "--out", tmp_path / "o"], capsys, "rover.obs", "version")


def test_obs_without_matching_nav(ucr_excerpt, tmp_path, capsys):
    from conftest import SHARED_DATA

    other = SHARED_DATA / "matrtklib_static_rtk" / "base.nav.gz"
    if not other.exists():
        pytest.skip("shared dataset not available")
    cfg = _copy_campaign(ucr_excerpt, tmp_path / "c")
    shutil.copy(other, tmp_path / "c" / "nav.rnx.gz")  # a nav file of another day (2024)
    _user_error(["run", cfg, "--solver", "wls", "--out", tmp_path / "o"], capsys, "rover.obs")


def test_rover_and_base_without_common_time(ucr_excerpt, tmp_path, capsys):
    from fgo_nav.io.rinex_obs import read_rinex_obs, write_rinex_obs

    cfg = _copy_campaign(ucr_excerpt, tmp_path / "c")
    base = read_rinex_obs(tmp_path / "c" / "base.obs.gz")
    for e in base.epochs:
        e.t_gps_s -= 7200.0
    write_rinex_obs(tmp_path / "c" / "base.obs.gz", base)
    _user_error(["run", cfg, "--solver", "wls", "--out", tmp_path / "o"], capsys, "no common time", "base.obs.gz")


def test_imu_not_overlapping_or_unsorted(ucr_excerpt, tmp_path, capsys):
    cfg = _copy_campaign(ucr_excerpt, tmp_path / "c")
    imu = tmp_path / "c" / "imu.csv"
    rows = ["t_gps_s,ax_mps2,ay_mps2,az_mps2,gx_radps,gy_radps,gz_radps"]
    rows += [f"{t:.2f},0,0,-9.8,0,0,0" for t in (1.0, 2.0, 1.5, 3.0)]
    imu.write_text("\n".join(rows) + "\n")
    text = cfg.read_text().replace('reference = "groundtruth.csv.gz"', 'reference = "groundtruth.csv.gz"\nimu = "imu.csv"')
    cfg.write_text(text)
    err = _user_error(["run", cfg, "--mode", "standalone", "--solver", "wls", "--out", tmp_path / "o"], capsys,
                      "imu.csv")
    assert "line" in err
    imu.write_text("t_gps_s,ax_mps2,ay_mps2,az_mps2,gx_radps,gy_radps,gz_radps\n")
    _user_error(["run", cfg, "--mode", "standalone", "--solver", "wls", "--out", tmp_path / "o"], capsys, "imu.csv")
    imu.write_text("\n".join(rows[:1] + [f"{t:.2f},0,0,-9.8,0,0,0" for t in (1.0, 2.0, 3.0)]) + "\n")
    _user_error(["run", cfg, "--mode", "standalone", "--solver", "wls", "--out", tmp_path / "o"], capsys, "imu.csv",
                "overlap")


def test_missing_input_file_named(ucr_excerpt, tmp_path, capsys):
    cfg = _copy_campaign(ucr_excerpt, tmp_path / "c")
    (tmp_path / "c" / "base.obs.gz").unlink()
    _user_error(["run", cfg, "--out", tmp_path / "o"], capsys, "inputs", "base_obs", "base.obs.gz")


def test_readme_test_command_is_what_ci_runs():
    import re

    repo = Path(__file__).resolve().parents[1]
    readme = (repo / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, re.S)
    test_cmd = blocks[1].strip()
    assert "pytest" in test_cmd
    assert test_cmd in (repo / ".ci" / "run").read_text()


def test_simulate_imu_config_declares_the_flat_gravity_frame(tmp_path):
    """The synthesised IMU uses constant gravity in a flat ENU frame at the first reference point: the written
    config must say so, or the EKF mechanises on the ellipsoid against a flat-frame IMU."""
    from fgo_nav.config import load_config
    from fgo_nav.io.reference import read_reference

    camp = tmp_path / "camp"
    assert main(["simulate", "--scenario", "open-sky", "--duration", "20", "--out", str(camp)]) == 0
    # a real campaign's config has no [simulation] table
    text = (camp / "config.toml").read_text()
    (camp / "real.toml").write_text(text.split("[simulation]")[0])
    base = load_config(camp / "real.toml")
    assert "gravity_frame" not in base.simulation
    out = tmp_path / "imu"
    assert main(["simulate-imu", "--reference", str(camp / "truth.csv"), "--config", str(camp / "real.toml"),
                 "--out", str(out)]) == 0
    cfg = load_config(out / "config.toml")
    assert cfg.simulation["gravity_frame"].startswith("fixed ENU")
    ref = read_reference(camp / "truth.csv", base.reference_format, t_ref_gps_s=None)
    np.testing.assert_allclose(cfg.simulation["nav_origin_ecef_m"], ref.pos_ecef_m[0], atol=1e-6)
    assert cfg.inputs.imu == (out / "imu.csv").resolve()
