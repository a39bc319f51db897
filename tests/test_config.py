"""Configuration: the paper's defaults, validation messages, path resolution and TOML round trip."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from fgo_nav.config import (Config, ImuFormat, config_from_dict, config_to_toml, load_config)
from fgo_nav.errors import ConfigError


@pytest.fixture
def campaign(tmp_path: Path) -> Path:
    """A folder with empty input files and a minimal config using relative paths."""
    for name in ("rover.obs", "base.obs", "brdc.nav", "imu.csv", "truth.csv"):
        (tmp_path / name).write_text("x\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "g.nav").write_text("x\n")
    cfg = tmp_path / "campaign.toml"
    cfg.write_text('[inputs]\nrover_obs = "rover.obs"\nbase_obs = "base.obs"\nnav = "brdc.nav"\n'
                   'imu = "imu.csv"\nreference = "truth.csv"\n')
    return cfg


def _write(tmp_path: Path, campaign: Path, extra: str) -> Path:
    p = tmp_path / "c2.toml"
    p.write_text(campaign.read_text() + extra)
    return p


def test_defaults_are_the_papers():
    c = Config()
    # Table 1 (Xsens MTi, Allan variance)
    assert c.imu.accel_noise_density == (8e-4, 7.8e-4, 1e-3)
    assert c.imu.gyro_noise_density == (9.5e-4, 9e-4, 1e-3)
    assert c.imu.accel_bias_instability == (4.5181e-4, 3.012e-4, 3.012e-4)
    assert c.imu.gyro_bias_instability == (2.259e-4, 2.259e-4, 3.012e-4)
    assert c.imu.bias_correlation_time_s == 300.0
    # B is the Allan-deviation minimum (the table's "0.664" row) divided by 0.664
    for b, m in zip(c.imu.accel_bias_instability + c.imu.gyro_bias_instability,
                    (3e-4, 2e-4, 2e-4, 1.5e-4, 1.5e-4, 2e-4)):
        assert b == pytest.approx(m / 0.664, rel=1e-3)
    assert c.imu.scale_factor_noise == 1e-14
    assert c.imu.scale_factor_correlation_time_s == 3 * 3600.0
    # Table 2 (TCXO rover, OCXO base)
    assert (c.clock.rover_h0, c.clock.rover_h_1, c.clock.rover_h_2) == (2e-19, 7e-21, 2e-20)
    assert (c.clock.base_h0, c.clock.base_h_1, c.clock.base_h_2) == (2e-25, 7e-25, 6e-25)
    # masks, T_elev, FDE false-alarm rates, CS-DR ambiguity noise, NHC, immobility
    assert c.gnss.elevation_mask_deg == 10.0 and c.gnss.cn0_mask_dbhz == 35.0
    assert c.gnss.elevation_weight_threshold_deg == 25.0
    assert c.fde.pfa_global == 0.2 and c.fde.pfa_local == 0.03
    assert c.cycle_slip.tight_sigma2_cyc2 == 1e-8 and c.cycle_slip.float_sigma2_cyc2 == 30.0 ** 2
    assert c.cycle_slip.min_s_size == 5
    assert c.constraints.nhc_sigma_factor == (0.04, 0.08)
    assert c.constraints.immobility_speed_mps == 0.5 and c.constraints.immobility_acc_std_factor == 3.0
    assert c.constraints.zaru_sigma_radps[2] < c.constraints.zaru_sigma_radps[0]
    assert c.gnss.systems == ("G", "E", "C", "R") and c.gnss.frequencies == ("L1",)
    assert c.solver.mode == "float-rtk-ins" and c.solver.kind == "batch"


def test_sections_are_frozen():
    c = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.gnss.elevation_mask_deg = 5.0  # type: ignore[misc]


def test_load_resolves_relative_paths(campaign: Path):
    c = load_config(campaign)
    d = campaign.parent.resolve()
    assert c.inputs.rover_obs == d / "rover.obs"
    assert c.inputs.nav == (d / "brdc.nav",)  # a single string is accepted
    assert c.inputs.imu.is_absolute()
    assert c.path == campaign
    assert c.inputs.base_position_ecef_m is None
    # loaded from another working directory: same result
    c2 = config_from_dict(tomllib.loads(campaign.read_text()), path=campaign)
    assert c2 == c


def test_nav_list_and_base_position(tmp_path, campaign):
    p = _write(tmp_path, campaign, "")
    text = p.read_text().replace('nav = "brdc.nav"', 'nav = ["brdc.nav", "sub/g.nav"]\n'
                                                     'base_position_ecef_m = [-2430697, -4704189.056, 3544329.07]')
    p.write_text(text)
    c = load_config(p)
    assert [x.name for x in c.inputs.nav] == ["brdc.nav", "g.nav"]
    assert c.inputs.base_position_ecef_m == (-2430697.0, -4704189.056, 3544329.07)  # int accepted as float


def test_misspelled_key_suggests(tmp_path, campaign):
    p = _write(tmp_path, campaign, "[gnss]\nelevaton_mask_deg = 15\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and "[gnss] elevaton_mask_deg" in msg and "did you mean elevation_mask_deg" in msg
    assert e.value.section == "gnss" and e.value.key == "elevaton_mask_deg"


def test_unknown_section(tmp_path, campaign):
    p = _write(tmp_path, campaign, "[solvr]\nmode = 'dgnss'\n")
    with pytest.raises(ConfigError, match=r"\[solvr\].*did you mean solver"):
        load_config(p)


def test_wrong_type_names_key_and_value(tmp_path, campaign):
    p = _write(tmp_path, campaign, '[gnss]\ncn0_mask_dbhz = "35"\n')
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert "[gnss] cn0_mask_dbhz" in str(e.value) and "expected a number" in str(e.value) and "'35'" in str(e.value)
    p = _write(tmp_path, campaign, "[constraints]\nzupt = 1\n")
    with pytest.raises(ConfigError, match=r"\[constraints\] zupt: expected true or false"):
        load_config(p)
    p = _write(tmp_path, campaign, "[solver]\nmax_iterations = 2.5\n")
    with pytest.raises(ConfigError, match=r"\[solver\] max_iterations: expected an integer"):
        load_config(p)
    p = _write(tmp_path, campaign, "[gnss]\ncode_sigma_m = -1.0\n")
    with pytest.raises(ConfigError, match=r"\[gnss\] code_sigma_m: expected a positive number"):
        load_config(p)


def test_list_of_wrong_length(tmp_path, campaign):
    p = _write(tmp_path, campaign, "[imu]\nlever_arm_body_m = [0.1, 0.2]\n")
    with pytest.raises(ConfigError, match=r"\[imu\] lever_arm_body_m: expected a list of 3 values \[m\], got 2"):
        load_config(p)
    p = _write(tmp_path, campaign, '[imu]\ngyro_noise_density = [1e-3, "a", 1e-3]\n')
    with pytest.raises(ConfigError, match=r"\[imu\] gyro_noise_density: expected a list of numbers"):
        load_config(p)


def test_scalar_broadcast_to_axes(tmp_path, campaign):
    p = _write(tmp_path, campaign, "[imu]\naccel_noise_density = 2e-3\n")
    assert load_config(p).imu.accel_noise_density == (2e-3, 2e-3, 2e-3)
    p = _write(tmp_path, campaign, "[imu]\nlever_arm_body_m = 0.5\n")  # a position is not broadcast
    with pytest.raises(ConfigError, match=r"\[imu\] lever_arm_body_m: expected a list of numbers"):
        load_config(p)


def test_bad_enum(tmp_path, campaign):
    p = _write(tmp_path, campaign, '[solver]\nmode = "float_rtk_ins"\n')
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert "[solver] mode" in msg and "'float-rtk-ins'" in msg and "did you mean" in msg
    p = _write(tmp_path, campaign, '[gnss]\nsystems = ["G", "X"]\n')
    with pytest.raises(ConfigError, match=r"\[gnss\] systems: unknown item 'X'"):
        load_config(p)


def test_missing_input_file(tmp_path, campaign):
    p = _write(tmp_path, campaign, "")
    p.write_text(p.read_text().replace('imu = "imu.csv"', 'imu = "nothere/imu.csv"'))
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert "[inputs] imu" in msg and "not found" in msg and str(tmp_path.resolve() / "nothere" / "imu.csv") in msg
    # the check can be turned off (the simulator writes the config before the files)
    c = load_config(p, check_files=False)
    assert c.inputs.imu == tmp_path.resolve() / "nothere" / "imu.csv"


def test_rover_required_and_toml_syntax(tmp_path):
    p = tmp_path / "a.toml"
    p.write_text("[gnss]\nelevation_mask_deg = 5\n")
    with pytest.raises(ConfigError, match=r"\[inputs\] rover_obs: required"):
        load_config(p)
    p.write_text("[gnss\nx=1")
    with pytest.raises(ConfigError, match="TOML syntax error"):
        load_config(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


def test_overrides_are_validated(campaign):
    c = load_config(campaign)
    c2 = c.with_overrides(mode="dgnss", kind="isam2")
    assert (c2.solver.mode, c2.solver.kind) == ("dgnss", "isam2")
    assert c2.inputs == c.inputs and c.solver.mode == "float-rtk-ins"
    with pytest.raises(ConfigError, match=r"\[solver\] kind"):
        c.with_overrides(kind="lm")
    c3 = c.with_overrides(gnss={"elevation_mask_deg": 15})
    assert c3.gnss.elevation_mask_deg == 15.0


def test_check_inputs_for_mode(tmp_path):
    (tmp_path / "r.obs").write_text("x")
    (tmp_path / "n.nav").write_text("x")
    c = config_from_dict({"inputs": {"rover_obs": "r.obs", "nav": ["n.nav"]}}, base_dir=tmp_path)
    c.check_inputs_for_mode("standalone")
    with pytest.raises(ConfigError, match=r"\[inputs\] base_obs"):
        c.check_inputs_for_mode("float-rtk")
    with pytest.raises(ConfigError, match=r"\[inputs\] base_obs"):
        c.check_inputs_for_mode()  # the default mode float-rtk-ins needs the base first


def test_imu_format_preset_and_override(tmp_path, campaign):
    p = _write(tmp_path, campaign, '[imu_format]\npreset = "rtklib_raw"\nskip_last_rows = 2\n')
    f = load_config(p).imu_format
    assert f.accel_unit == "g" and f.gyro_unit == "degps" and f.time_base == "ms_since_start"
    assert f.columns["time"] == 6 and f.skip_first_rows == 1 and f.skip_last_rows == 2
    assert f == ImuFormat.from_preset("rtklib_raw", skip_last_rows=2)
    p = _write(tmp_path, campaign, '[imu_format]\ncolumns = {time = "gps_time"}\n')
    cols = load_config(p).imu_format.columns
    assert cols["time"] == "gps_time" and cols["gz"] == "gz_radps"  # other roles keep the preset's names
    p = _write(tmp_path, campaign, '[imu_format]\ncolumns = {time = 0, acx = 1}\n')
    with pytest.raises(ConfigError, match=r"\[imu_format\] columns: unknown column role 'acx'; did you mean ax"):
        load_config(p)


def test_round_trip(tmp_path, campaign):
    d = {
        "inputs": {"rover_obs": "rover.obs", "base_obs": "base.obs", "nav": ["brdc.nav", "sub/g.nav"],
                   "base_position_ecef_m": [-2430697.636, -4704189.056, 3544329.07], "imu": "imu.csv",
                   "truth": "truth.csv"},
        "gnss": {"systems": ["G", "E"], "frequencies": ["L1", "L2"], "elevation_mask_deg": 12.5,
                 "signal_priority": {"G": {"L1": ["1C", "1W"]}, "C": {"L1": ["2I"]}},
                 "glonass_icb": "table", "glonass_icb_table": {"-7": 0.25, "3": -1.5}},
        "imu": {"lever_arm_body_m": [0.1, -0.05, -0.65], "gravity_mps2": 9.796},
        "imu_format": {"preset": "rtklib_raw", "start_gps_s": 1.4e9},
        "reference_format": {"preset": "ucr", "offset_enu_m": [-0.011, 0.061, -0.143]},
        "constraints": {"nhc": False, "sigma_acc0_mps2": 0.02},
        "solver": {"mode": "fixed-rtk-ins", "kind": "fixed-lag", "lag_s": 5},
        "ambiguity": {"enabled": True},
        "simulation": {"scenario": "urban-canyon", "seed": 7, "duration_s": 600.0,
                       "slips": {"rate_per_hour": 3.5, "sats": ["G05", "E11"]}, "note": 'quote " and \\ ok'},
    }
    c = config_from_dict(d, base_dir=campaign.parent)
    text = config_to_toml(c)
    back = config_from_dict(tomllib.loads(text), base_dir=tmp_path / "elsewhere", check_files=True)
    assert back == c
    assert back.gnss.glonass_icb_table == {-7: 0.25, 3: -1.5}
    assert back.simulation["slips"]["sats"] == ["G05", "E11"]
    # relative paths make a relocatable folder
    rel = config_to_toml(c, relative_to=campaign.parent)
    assert 'rover_obs = "rover.obs"' in rel and 'nav = ["brdc.nav", "sub/g.nav"]' in rel
    p = campaign.parent / "written.toml"
    p.write_text(rel)
    assert load_config(p) == c
    # only the changes
    short = config_to_toml(c, only_changed=True)
    assert "elevation_mask_deg = 12.5" in short and "cn0_mask_dbhz" not in short
    assert config_from_dict(tomllib.loads(short), base_dir=tmp_path) == c
    # defaults round-trip too
    c0 = Config()
    assert config_from_dict(tomllib.loads(config_to_toml(c0)), require_rover=False) == c0
