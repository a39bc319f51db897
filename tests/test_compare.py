"""fgo-nav compare: run parsing, availability, the RTKLIB configuration, the table, HDOP, and the acceptance
check that the RTKLIB rows equal a hand-run rnx2rtkp with the same configuration."""

from __future__ import annotations

import gzip
import math
import shutil
import subprocess

import numpy as np
import pytest

from fgo_nav import compare as cmp
from fgo_nav import rtklib
from fgo_nav.cli import EXIT_USER_ERROR, main
from fgo_nav.config import config_from_dict
from fgo_nav.errors import ConfigError, FgoNavError
from fgo_nav.evaluate import evaluate
from fgo_nav.gnss.geodesy import ecef_to_enu_rotation, enu_to_ecef, geodetic_to_ecef

BASE_POS = [-2430697.636, -4704189.056, 3544329.070]
HAVE_RTKLIB = shutil.which("rnx2rtkp") is not None


# --------------------------------------------------------------------------------------------------
# --runs
def test_parse_runs_valid():
    specs = cmp.parse_runs("standalone:wls, dgnss ,float-rtk:batch,float-rtk-ins:isam2,gnss-ins:ekf")
    assert [s.label for s in specs] == ["standalone:wls", "dgnss:wls", "float-rtk:batch", "float-rtk-ins:isam2",
                                        "gnss-ins:ekf"]


@pytest.mark.parametrize("text, words", [
    ("", ["--runs"]),
    ("floatrtk:batch", ["floatrtk", "unknown mode"]),
    ("float-rtk", ["names no solver"]),
    ("dgnss:kalman", ["kalman", "unknown solver"]),
    ("float-rtk:wls", ["wls"]),
    ("dgnss:wls,dgnss", ["twice"]),
])
def test_parse_runs_errors(text, words):
    with pytest.raises(ConfigError) as e:
        cmp.parse_runs(text)
    for w in words:
        assert w in str(e.value)


def test_unavailable_run_names_it():
    with pytest.raises(FgoNavError) as e:
        cmp.check_available(cmp.parse_runs("dgnss:wls,float-rtk:batch,gnss-ins:ekf"),
                            available={"graph": False, "ekf": False})
    msg = str(e.value)
    assert "float-rtk:batch" in msg and "gnss-ins:ekf" in msg and "dgnss:wls" in msg.split("available:")[1]
    cmp.check_available(cmp.parse_runs("float-rtk:batch"), available={"graph": True, "ekf": False})
    with pytest.raises(FgoNavError, match="gnss-ins:ekf"):
        cmp.check_available(cmp.parse_runs("gnss-ins:ekf"), available={"graph": True, "ekf": False})


def test_cli_unavailable_is_one_message(tmp_path, capsys, monkeypatch):
    import fgo_nav.pipeline as pipeline

    monkeypatch.setattr(pipeline, "available_modes", lambda: {"graph": False, "ekf": False})
    cfg = tmp_path / "c.toml"
    for name in ("rover.obs", "base.obs", "nav.rnx"):
        (tmp_path / name).write_text("x")
    cfg.write_text('[inputs]\nrover_obs = "rover.obs"\nbase_obs = "base.obs"\nnav = ["nav.rnx"]\n')
    code = main(["compare", str(cfg), "--runs", "dgnss:wls,float-rtk-ins:fixed-lag", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == EXIT_USER_ERROR
    assert "float-rtk-ins:fixed-lag" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------------------------------
# RTKLIB configuration
def _cfg(**gnss):
    d = {"inputs": {"rover_obs": "r.obs", "base_obs": "b.obs", "nav": ["n.nav"], "base_position_ecef_m": BASE_POS},
         "gnss": {"systems": ["G", "E", "C"], "elevation_mask_deg": 15.0, "cn0_mask_dbhz": 30.0, **gnss}}
    return config_from_dict(d, check_files=False)


def test_rtklib_options_match_config():
    o = rtklib.rtklib_options(_cfg(), "kinematic")
    assert o["pos1-posmode"] == "kinematic" and o["pos2-armode"] == "off"
    assert o["pos1-navsys"] == str(1 + 8 + 32)
    assert o["pos1-elmask"] == "15"
    assert o["pos1-snrmask_L1"] == ",".join(["30"] * 9) and o["pos1-snrmask_r"] == "on"
    assert o["pos1-frequency"] == "1"
    assert o["pos1-ionoopt"] == "brdc" and o["pos1-tropopt"] == "saas"
    assert [float(o[f"ant2-pos{k}"]) for k in (1, 2, 3)] == BASE_POS and o["ant2-postype"] == "xyz"
    assert rtklib.rtklib_options(_cfg(frequencies=["L1", "L2"], systems=["G", "R"]), "dgps")["pos1-navsys"] == "5"
    assert rtklib.rtklib_options(_cfg(frequencies=["L1", "L2"]), "dgps")["pos1-frequency"] == "2"
    fix = rtklib.rtklib_options(_cfg(), "kinematic-fix")
    assert fix["pos1-posmode"] == "kinematic" and fix["pos2-armode"] == "continuous"
    no_base = config_from_dict({"inputs": {"rover_obs": "r.obs", "nav": ["n.nav"]}}, check_files=False)
    assert rtklib.rtklib_options(no_base, "single")["ant2-postype"] == "rinexhead"


def test_rtklib_mode_mapping():
    assert [rtklib.rtklib_posmode_for(m) for m in ("standalone", "dgnss", "float-rtk", "float-rtk-ins", "gnss-ins")] \
        == ["single", "dgps", "kinematic", "kinematic", "dgps"]
    assert cmp.rtklib_posmodes_for(cmp.parse_runs("standalone:wls,dgnss:wls,gnss-ins:ekf")) == ["single", "dgps"]
    assert cmp.rtklib_posmodes_for([], "kinematic,single,kinematic") == ["kinematic", "single"]
    with pytest.raises(ConfigError):
        cmp.rtklib_posmodes_for([], "ppp")


def test_gpst_arg():
    from fgo_nav.gnss.timesys import datetime_to_gps_s

    assert rtklib.gpst_arg(datetime_to_gps_s(2020, 7, 12, 1, 46, 23.994)) == ["2020/07/12", "01:46:24"]


# --------------------------------------------------------------------------------------------------
# Table
def test_table_formats():
    from fgo_nav.records import Solution

    sol = Solution.empty(4, "dgnss", "wls")
    sol.t_gps_s[:] = np.arange(4.0)
    sol.pos_ecef_m[:] = 1.0
    sol.quality[:] = [1, 1, 2, 4]
    sol.runtime_s = 1.25
    m = {"n_epochs": 4, "availability": 0.8, "fix_rate": 0.5,
         "horizontal_error_m": {"p50": 0.1, "p68": 0.2, "p95": 0.3, "p99": 0.4},
         "vertical_error_m": {"p68": 0.5, "p95": 0.6, "p99": 0.7}}
    r = cmp.table_row("dgnss:wls", sol, m)
    md = cmp.format_markdown([r, cmp.table_row("x:y", sol, None)])
    line = [ln for ln in md.splitlines() if ln.startswith("| dgnss:wls")][0]
    assert [c.strip() for c in line.strip("|").split("|")] == ["dgnss:wls", "4", "0.800", "0.100", "0.200", "0.300",
                                                              "0.400", "0.600", "0.500", "1.25"]
    # without metrics: fix rate from the solution's own Q, no errors
    line2 = [ln for ln in md.splitlines() if ln.startswith("| x:y")][0]
    assert "| - |" in line2 and "0.500" in line2
    csv_lines = cmp.format_csv([r]).splitlines()
    assert csv_lines[0].split(",") == list(cmp.TABLE_COLUMNS)
    assert float(csv_lines[1].split(",")[cmp.TABLE_COLUMNS.index("h_p95_m")]) == 0.3


# --------------------------------------------------------------------------------------------------
# HDOP
def test_hdop_known_geometry():
    """One satellite at zenith, three on the horizon 120 deg apart, one clock: HDOP = sqrt(4/3)."""
    from fgo_nav.plots_compare import dop_from_geometry

    rx = geodetic_to_ecef(math.radians(34.0), math.radians(-117.0), 100.0)
    dirs = [(0, 0, 1)] + [(math.sin(a), math.cos(a), 0.0) for a in np.radians([10.0, 130.0, 250.0])]
    sats = np.array([enu_to_ecef(np.array(d) * 2.0e7, rx) for d in dirs])
    d = dop_from_geometry(sats, rx, ["G"] * 4)
    assert d["hdop"] == pytest.approx(math.sqrt(4.0 / 3.0), rel=1e-6)
    # VDOP from the up/clock block [[1, -1], [-1, 4]]: inverse (1, 1) element = 4 / 3
    assert d["vdop"] == pytest.approx(math.sqrt(4.0 / 3.0), rel=1e-6)
    # two systems need one more satellite: 4 satellites, 5 unknowns -> no geometry
    assert dop_from_geometry(sats, rx, ["G", "G", "E", "E"]) is None


def test_hdop_matches_enu_computation():
    """Random geometry: DOP from the ECEF normal matrix rotated to ENU equals the one built in ENU directly."""
    from fgo_nav.plots_compare import dop_from_geometry

    rng = np.random.default_rng(3)
    lat, lon = math.radians(35.2), math.radians(136.9)
    rx = geodetic_to_ecef(lat, lon, 50.0)
    az = rng.uniform(0, 2 * np.pi, 9)
    el = rng.uniform(np.radians(10), np.radians(85), 9)
    u_enu = np.column_stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
    sats = np.array([enu_to_ecef(u * 2.2e7, rx) for u in u_enu])
    systems = ["G"] * 5 + ["E"] * 4
    h = np.column_stack([-u_enu, [1.0] * 5 + [0.0] * 4, [0.0] * 5 + [1.0] * 4])
    q = np.linalg.inv(h.T @ h)
    d = dop_from_geometry(sats, rx, systems)
    assert d["hdop"] == pytest.approx(math.sqrt(q[0, 0] + q[1, 1]), rel=1e-5)
    assert d["vdop"] == pytest.approx(math.sqrt(q[2, 2]), rel=1e-5)
    assert ecef_to_enu_rotation(lat, lon).shape == (3, 3)


# --------------------------------------------------------------------------------------------------
# End to end on the ucr drive
RTKLIB_HAND_CONF = """pos1-posmode       ={mode}
pos1-frequency     =l1
pos1-soltype       =forward
pos1-elmask        =10
pos1-snrmask_r     =on
pos1-snrmask_b     =on
pos1-snrmask_L1    =35,35,35,35,35,35,35,35,35
pos1-ionoopt       =brdc
pos1-tropopt       =saas
pos1-navsys        =41
pos2-armode        =off
pos2-maxage        =30
out-solformat      =xyz
ant2-postype       =xyz
ant2-pos1          =-2430697.636
ant2-pos2          =-4704189.056
ant2-pos3          =3544329.070
"""


@pytest.fixture(scope="module")
def ucr_config(tmp_path_factory):
    """A 7-minute excerpt of the ucr drive (rover epochs 540-960, plain RINEX) and its configuration."""
    from conftest import SHARED_DATA
    from fgo_nav.io.rinex_obs import read_rinex_obs, write_rinex_obs

    src = SHARED_DATA / "ucr_riverside_rtk"
    if not src.exists():
        pytest.skip("shared dataset not available")
    d = tmp_path_factory.mktemp("ucr_cmp")
    rover = read_rinex_obs(src / "COM3_200712.obs.gz", systems=("G", "E", "C"))
    rover.epochs = rover.epochs[540:960]
    t0, t1 = rover.epochs[0].t_gps_s, rover.epochs[-1].t_gps_s
    base = read_rinex_obs(src / "rbst0711base.obs.gz", systems=("G", "E", "C"))
    base.epochs = [e for e in base.epochs if t0 - 2 <= e.t_gps_s <= t1 + 2]
    write_rinex_obs(d / "rover.obs", rover)
    write_rinex_obs(d / "base.obs", base)
    (d / "nav.rnx").write_bytes(gzip.decompress((src / "COM3_200712.nav.gz").read_bytes()))
    cfg = d / "ucr.toml"
    cfg.write_text(f"""
[inputs]
rover_obs = "rover.obs"
base_obs = "base.obs"
nav = ["nav.rnx"]
base_position_ecef_m = {BASE_POS}
reference = "{src / 'groundtruth.csv.gz'}"

[gnss]
systems = ["G", "E", "C"]

[solver]
mode = "dgnss"

[output]
kml = true
""")
    return cfg, src, d


@pytest.mark.skipif(not HAVE_RTKLIB, reason="RTKLIB rnx2rtkp not installed")
def test_rtklib_rows_equal_hand_run(ucr_config):
    """ACCEPTANCE: on a 5-minute window of ucr_riverside_rtk, the RTKLIB rows of `compare` equal the metrics of
    rnx2rtkp run by hand (its own decompressed files, a hand-written configuration, -ts/-te) exactly."""
    from fgo_nav.config import load_config
    from fgo_nav.io.reference import read_reference

    cfg_path, src, d = ucr_config
    cfg = load_config(cfg_path)
    res = cmp.compare(cfg, "standalone:wls,dgnss:wls", d / "out", rtklib="single,dgps,kinematic", start=60,
                      end=360, plots=False)
    ts, te = res.window_gps_s
    assert te - ts == 300.0
    rows = {r["run"]: r for r in res.rows}
    assert set(rows) == {"standalone:wls", "dgnss:wls", "rtklib:single", "rtklib:dgps", "rtklib:kinematic-float"}

    hand = d / "hand"
    hand.mkdir()
    ref = read_reference(src / "groundtruth.csv.gz", t_ref_gps_s=ts)
    sel = (ref.t_gps_s >= ts - 0.5) & (ref.t_gps_s <= te + 0.5)
    ref.t_gps_s, ref.pos_ecef_m = ref.t_gps_s[sel], ref.pos_ecef_m[sel]
    window = ["-ts", "2020/07/12", "01:46:24", "-te", "2020/07/12", "01:51:24"]
    assert rtklib.gpst_arg(ts) == window[1:3] and rtklib.gpst_arg(te) == window[4:6]
    for mode, label in (("single", "rtklib:single"), ("dgps", "rtklib:dgps"), ("kinematic", "rtklib:kinematic-float")):
        conf = hand / f"{mode}.conf"
        conf.write_text(RTKLIB_HAND_CONF.format(mode=mode))
        pos = hand / f"{mode}.pos"
        args = ["rnx2rtkp", "-k", str(conf), "-o", str(pos), *window, str(d / "rover.obs")]
        if mode != "single":
            args.append(str(d / "base.obs"))
        args.append(str(d / "nav.rnx"))
        subprocess.run(args, check=True, capture_output=True)
        m = evaluate(read_reference(pos), ref, max_dt_s=cfg.evaluation.max_dt_s)
        r = rows[label]
        h, v = m["horizontal_error_m"], m["vertical_error_m"]
        assert (r["h_p50_m"], r["h_p68_m"], r["h_p95_m"], r["h_p99_m"]) == (h["p50"], h["p68"], h["p95"], h["p99"])
        assert r["v_p95_m"] == v["p95"] and r["availability"] == m["availability"]
        assert r["fix_rate"] == m["fix_rate"] and r["epochs"] == m["n_epochs"]
        assert m["n_epochs"] >= 290
    # our runs: the table equals evaluate() of the solutions compare returned
    for lab in ("standalone:wls", "dgnss:wls"):
        m = evaluate(res.solutions[lab], ref, max_dt_s=cfg.evaluation.max_dt_s)
        assert rows[lab]["h_p95_m"] == m["horizontal_error_m"]["p95"]
        assert rows[lab]["epochs"] == m["n_epochs"]
    # DGNSS beats standalone on this drive, for us and for RTKLIB
    assert rows["dgnss:wls"]["h_p68_m"] < rows["standalone:wls"]["h_p68_m"]
    assert rows["rtklib:dgps"]["h_p68_m"] < rows["rtklib:single"]["h_p68_m"]
    md = (d / "out" / "comparison.md").read_text()
    assert "rtklib:dgps" in md and "RTKLIB ver." in md
    assert (d / "out" / "rtklib" / "rtklib_dgps.conf").exists()


def test_compare_cli_on_ucr_excerpt(ucr_config, capsys):
    """The command line on 90 s of the drive: table printed, CSV, every plot, per-run results, KML/GeoJSON."""
    cfg_path, _, d = ucr_config
    out = d / "cli_out"
    code = main(["compare", str(cfg_path), "--runs", "standalone:wls,dgnss:wls", "--start", "0", "--end", "89",
                 "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    assert "| dgnss:wls |" in printed and "| standalone:wls |" in printed
    csv_rows = (out / "comparison.csv").read_text().splitlines()
    assert len(csv_rows) == 3
    for png in ("comparison_horizontal_error.png", "comparison_error_cdf.png", "comparison_trajectory.png",
                "comparison_error_per_run.png", "comparison_trajectory_state.png", "comparison_satellites_hdop.png",
                "comparison_table.png"):
        assert (out / png).stat().st_size > 5000, png
    assert (out / "dgnss_wls" / "solution.pos").exists() and (out / "dgnss_wls" / "metrics.json").exists()
    assert (out / "dgnss_wls.kml").exists() and (out / "standalone_wls.geojson").exists()


def test_plots_from_synthetic_runs(tmp_path):
    """Every comparison plot from two synthetic runs around a straight reference, including the CS-free rate
    (only drawn when a solver reports Solution.stats["cs_free_rate"])."""
    from fgo_nav import plots_compare as pc
    from fgo_nav.records import Solution, Trajectory

    n = 120
    origin = geodetic_to_ecef(math.radians(35.0), math.radians(136.9), 40.0)
    enu = np.column_stack([np.arange(n) * 5.0, np.zeros(n), np.zeros(n)])
    ref_pos = np.array([enu_to_ecef(e, origin) for e in enu])
    t = 1.4e9 + np.arange(n, dtype=float)
    ref = Trajectory(t, ref_pos)
    rng = np.random.default_rng(0)
    sols = {}
    for lab, sig, q in (("float-rtk:batch", 0.05, 2), ("dgnss:wls", 0.5, 4)):
        s = Solution.empty(n, *lab.split(":"))
        s.t_gps_s[:] = t
        s.pos_ecef_m[:] = np.array([enu_to_ecef(e + rng.normal(0, sig, 3), origin) for e in enu])
        s.quality[:] = q
        s.n_sats[:] = 9
        sols[lab] = s
    sols["float-rtk:batch"].stats["cs_free_rate"] = {"G01": 0.9, "G02": 0.5}
    files = [pc.plot_error_panels(tmp_path, sols, ref), pc.plot_trajectory_by_state(tmp_path, sols, ref),
             pc.plot_satellites_hdop(tmp_path, sols, {k: np.full(n, 1.2) for k in sols}),
             pc.plot_cs_free_rate(tmp_path, {"float-rtk:batch": sols["float-rtk:batch"].stats["cs_free_rate"]},
                                  {"G01": 60.0, "G02": 15.0}),
             pc.plot_percentile_table(tmp_path, [cmp.table_row(k, s, evaluate(s, ref)) for k, s in sols.items()])]
    for f in files:
        assert f is not None and f.stat().st_size > 5000, f
