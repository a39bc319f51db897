"""Allan analysis: N and B recovered from synthetic and simulated static IMU records; outputs usable as [imu]."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from scipy.signal import lfilter

pytest.importorskip("allantools")  # a dependency of fgo_nav.allan (pyproject: to be added)

from fgo_nav import allan  # noqa: E402
from fgo_nav.cli import EXIT_USER_ERROR, main  # noqa: E402
from fgo_nav.config import config_from_dict  # noqa: E402
from fgo_nav.records import ImuData  # noqa: E402
from fgo_nav.sim.imu_model import corrupt_imu, get_grade, write_imu_csv  # noqa: E402

MTI = get_grade("mti")
N_TRUE = np.array(MTI.accel_noise_density + MTI.gyro_noise_density)
B_TRUE = np.array(MTI.accel_bias_instability + MTI.gyro_bias_instability)


def _gm(n, dt, sigma, tc, rng):
    """Our own first-order Gauss-Markov series (exact AR(1), stationary start)."""
    phi = np.exp(-dt / tc)
    e = rng.standard_normal(n) * sigma * np.sqrt(1.0 - phi * phi)
    return lfilter([1.0], [1.0, -phi], e, zi=[phi * rng.standard_normal() * sigma])[0]


def _static_imu(rate_hz, duration_s, seed, bias_model="flicker"):
    n = int(duration_s * rate_hz)
    rng = np.random.default_rng(seed)
    f = np.tile([0.0, 0.0, -9.797], (n, 1))   # at rest, FRD: specific force points up
    w = np.tile([3e-5, 0.0, -6e-5], (n, 1))   # Earth rate in the body frame
    acc, gyr, _ = corrupt_imu(f, w, rate_hz, MTI, rng, bias_model=bias_model)
    return ImuData(np.arange(n) / rate_hz + 1.4e9, acc, gyr)


def _errors(res):
    axes = res.accel + res.gyro
    n = np.array([a.n_white for a in axes])
    b = np.array([a.b_instability for a in axes])
    return n / N_TRUE - 1.0, b / B_TRUE - 1.0


def test_white_noise_alone():
    """White noise of density N: sigma(tau) = N / sqrt(tau), so N is read exactly at 1 s."""
    rng = np.random.default_rng(1)
    rate = 50.0
    x = rng.standard_normal(int(3600 * rate)) * 2e-3 * np.sqrt(rate)
    res, curve = allan.analyse_axis(x, rate)
    assert res.n_white == pytest.approx(2e-3, rel=0.02)
    i = np.argmin(abs(curve.tau_s - 10.0))
    assert curve.adev[i] == pytest.approx(2e-3 / np.sqrt(curve.tau_s[i]), rel=0.05)


def test_own_white_plus_gauss_markov():
    """Our own white + Gauss-Markov series (24 h at 2 Hz, so the bias is well sampled): the fitted Gauss-Markov
    model returns N, B (the steady-state sigma) and Tc."""
    rng = np.random.default_rng(104)
    rate, dur = 2.0, 24 * 3600.0
    n = int(rate * dur)
    nd = np.array([8e-4, 1e-3, 5e-4])
    b = np.array([4e-4, 2e-4, 3e-4])
    x = np.column_stack([rng.standard_normal(n) * nd[k] * np.sqrt(rate) + _gm(n, 1 / rate, b[k], 300.0, rng)
                         for k in range(3)])
    res = allan.analyse_imu(ImuData(np.arange(n) / rate, x, x[:, ::-1].copy()))
    for k, a in enumerate(res.accel):
        assert a.bias_model == "gauss-markov"
        assert a.n_white == pytest.approx(nd[k], rel=0.03)
        assert a.b_instability == pytest.approx(b[k], rel=0.15)
        assert a.corr_time_s == pytest.approx(300.0, rel=0.35)


@pytest.mark.slow
def test_simulator_imu_two_hours_100hz():
    """ACCEPTANCE (the simulator's IMU error model, flicker bias as Table 1 reads it, 2 h at 100 Hz): N and B of
    all six axes within 15 %."""
    res = allan.analyse_imu(_static_imu(100.0, 7200.0, seed=2))
    en, eb = _errors(res)
    assert np.max(np.abs(en)) < 0.15, en
    assert np.max(np.abs(eb)) < 0.15, eb
    assert np.max(np.abs(en)) < 0.02  # N is far better than required
    assert res.rate_hz == pytest.approx(100.0) and res.duration_s == pytest.approx(7200.0, abs=0.02)


def test_simulator_imu_two_hours_10hz_cli(tmp_path, capsys):
    """The command line on a 2 h, 10 Hz log in the simulator's CSV: Table 1 printed, both figures, and an
    imu_noise.toml that loads as the [imu] section of a configuration with N and B within 15 %."""
    imu = _static_imu(10.0, 7200.0, seed=5)
    path = write_imu_csv(tmp_path / "static_imu.csv", imu.t_gps_s, imu.accel_mps2, imu.gyro_radps)
    out = tmp_path / "allan"
    assert main(["allan", str(path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for row in ("Tc (s)", "0.664", "B ", "N ", "Accelerometer", "Gyroscope"):
        assert row in printed
    assert (out / "allan_gyro.png").stat().st_size > 10000 and (out / "allan_accel.png").stat().st_size > 10000
    doc = tomllib.loads((out / "imu_noise.toml").read_text())
    cfg = config_from_dict(doc, check_files=False, require_rover=False)
    n = np.array(cfg.imu.accel_noise_density + cfg.imu.gyro_noise_density)
    b = np.array(cfg.imu.accel_bias_instability + cfg.imu.gyro_bias_instability)
    assert np.all(np.abs(n / N_TRUE - 1) < 0.15), n / N_TRUE
    assert np.all(np.abs(b / B_TRUE - 1) < 0.15), b / B_TRUE
    assert 1.0 < cfg.imu.bias_correlation_time_s < 7200.0


def test_too_short_and_gappy_logs_are_user_errors(tmp_path, capsys):
    imu = _static_imu(10.0, 60.0, seed=0)
    p = write_imu_csv(tmp_path / "short.csv", imu.t_gps_s, imu.accel_mps2, imu.gyro_radps)
    assert main(["allan", str(p), "--out", str(tmp_path / "o")]) == EXIT_USER_ERROR
    assert "at least 100 s" in capsys.readouterr().err
    imu = _static_imu(10.0, 600.0, seed=0)
    keep = np.ones(len(imu.t_gps_s), bool)
    keep[100:200] = False
    keep[3000:3100] = False
    keep[4000:4100] = False
    from fgo_nav.errors import InputFileError

    with pytest.raises(InputFileError, match="gaps"):
        allan.analyse_imu(ImuData(imu.t_gps_s[keep], imu.accel_mps2[keep], imu.gyro_radps[keep], "gappy.csv"))


@pytest.mark.slow
def test_simulated_static_campaign_two_hours(tmp_path, capsys):
    """The simulator's static scenario (2 h, 100 Hz IMU, flicker bias) through fgo-nav allan (about 1 min)."""
    from fgo_nav.sim.campaign import simulate_campaign

    files = simulate_campaign(tmp_path / "static", "static", seed=1, duration_s=7200.0, imu_bias_model="flicker")
    assert main(["allan", str(files.imu), "--out", str(tmp_path / "allan")]) == 0
    cfg = config_from_dict(tomllib.loads((tmp_path / "allan" / "imu_noise.toml").read_text()), check_files=False,
                           require_rover=False)
    n = np.array(cfg.imu.accel_noise_density + cfg.imu.gyro_noise_density)
    b = np.array(cfg.imu.accel_bias_instability + cfg.imu.gyro_bias_instability)
    assert np.all(np.abs(n / N_TRUE - 1) < 0.15), n / N_TRUE
    assert np.all(np.abs(b / B_TRUE - 1) < 0.15), b / B_TRUE


def test_moving_or_short_log_is_flagged():
    imu = _static_imu(10.0, 7200.0, seed=3)
    assert allan.analyse_imu(imu).warnings == []
    t = imu.t_gps_s - imu.t_gps_s[0]
    moving = ImuData(imu.t_gps_s, imu.accel_mps2 + np.column_stack([np.sin(t / 30.0), 0 * t, 0 * t]),
                     imu.gyro_radps + np.column_stack([0 * t, 0 * t, 0.05 * np.sin(t / 20.0)]))
    w = allan.analyse_imu(moving).warnings
    assert any("angular rate" in x for x in w) and any("specific force" in x for x in w)
    short = _static_imu(10.0, 900.0, seed=3)
    assert any("15 min" in x for x in allan.analyse_imu(short).warnings)
