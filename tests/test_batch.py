"""fgo-nav batch: process pool and Dask give the same solutions as a serial run; one failing campaign is
reported without stopping the others; summary tables."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from fgo_nav.batch import campaign_names, run_batch, run_one
from fgo_nav.cli import main
from fgo_nav.errors import FgoNavError


def _read_solution(path: Path) -> np.ndarray:
    return np.genfromtxt(path, delimiter=",", names=True)


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory):
    """Two small simulated campaigns (run as dgnss/wls, plots off) and one broken configuration."""
    from fgo_nav.sim.campaign import simulate_campaign

    root = tmp_path_factory.mktemp("batch")
    cfgs = []
    for k, scen in enumerate(("open-sky", "suburban")):
        files = simulate_campaign(root / f"sim{k}", scen, seed=10 + k, duration_s=60.0)
        text = Path(files.config).read_text()
        assert 'mode = "float-rtk-ins"' in text and "plots = true" in text
        p = root / f"sim{k}" / f"camp{k}.toml"
        p.write_text(text.replace('mode = "float-rtk-ins"', 'mode = "dgnss"').replace("plots = true", "plots = false"))
        cfgs.append(p)
    bad = root / "broken.toml"
    (root / "empty.obs").write_text("not a RINEX file\n")
    bad.write_text('[inputs]\nrover_obs = "empty.obs"\nnav = ["empty.obs"]\n[solver]\nmode = "standalone"\n'
                   'kind = "batch"\n')
    return root, cfgs, bad


def test_campaign_names_unique():
    assert campaign_names(["a/x.toml", "b/x.toml", "c/y.toml", "d/x.toml"]) == ["x", "x-2", "y", "x-3"]


def test_run_one_reports_failure(campaigns, tmp_path):
    _, _, bad = campaigns
    o = run_one(str(bad), str(tmp_path / "b"), "broken", "standalone", "wls")
    assert o.status == "failed" and "empty.obs" in o.message


def test_pool_matches_serial_and_isolates_failure(campaigns, tmp_path):
    root, cfgs, bad = campaigns
    serial = run_batch(cfgs, tmp_path / "serial", workers=1, solver="wls")
    pool = run_batch([cfgs[0], bad, cfgs[1]], tmp_path / "pool", workers=2, solver="wls")
    assert serial.backend == "serial" and pool.backend.startswith("process pool")
    assert [o.status for o in pool.outcomes] == ["ok", "failed", "ok"]
    assert pool.n_failed == 1 and "empty.obs" in pool.outcomes[1].message
    for k, name in enumerate(("camp0", "camp1")):
        a = _read_solution(tmp_path / "serial" / name / "solution.csv")
        b = _read_solution(tmp_path / "pool" / name / "solution.csv")
        assert a.shape == b.shape and len(a) >= 55
        for col in ("x_ecef_m", "y_ecef_m", "z_ecef_m", "n_sats", "quality"):
            np.testing.assert_array_equal(a[col], b[col])
        assert serial.outcomes[k].h_p95_m == pool.outcomes[2 * k].h_p95_m
        assert serial.outcomes[k].h_p95_m < 5.0
    rows = list(csv.DictReader((tmp_path / "pool" / "summary.csv").open()))
    assert [r["campaign"] for r in rows] == ["camp0", "broken", "camp1"]
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert rows[0]["mode"] == "dgnss" and rows[0]["solver"] == "wls" and float(rows[0]["h_p68_m"]) > 0
    md = (tmp_path / "pool" / "summary.md").read_text()
    assert "| broken | failed |" in md and "Failures:" in md


def test_dask_cluster_gives_identical_results(campaigns, tmp_path):
    distributed = pytest.importorskip("distributed")
    root, cfgs, bad = campaigns
    ref = run_batch(cfgs, tmp_path / "serial", workers=1, solver="wls")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster:
        res = run_batch(cfgs + [bad], tmp_path / "dask", scheduler=cluster.scheduler_address, solver="wls")
    assert res.backend == "dask"
    assert [o.status for o in res.outcomes] == ["ok", "ok", "failed"]
    for name in ("camp0", "camp1"):
        a = _read_solution(tmp_path / "serial" / name / "solution.csv")
        b = _read_solution(tmp_path / "dask" / name / "solution.csv")
        for col in a.dtype.names:
            np.testing.assert_array_equal(a[col], b[col])
    assert [o.h_p95_m for o in res.outcomes[:2]] == [o.h_p95_m for o in ref.outcomes]


def test_cli_batch_exit_status_and_errors(campaigns, tmp_path, capsys):
    _, cfgs, bad = campaigns
    code = main(["batch", str(cfgs[0]), str(bad), "--workers", "1", "--solver", "wls", "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 1 and "| camp0 | ok |" in out and "| broken | failed |" in out
    assert main(["batch", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o2")]) == 2
    assert "missing.toml" in capsys.readouterr().err
    with pytest.raises(FgoNavError, match="--workers"):
        run_batch(cfgs, tmp_path / "o3", workers=0)


def test_unreachable_scheduler_is_a_user_error(campaigns, tmp_path):
    pytest.importorskip("distributed")
    _, cfgs, _ = campaigns
    with pytest.raises(FgoNavError, match="scheduler"):
        run_batch(cfgs[:1], tmp_path / "x", scheduler="tcp://127.0.0.1:1", connect_timeout_s=1.0)


# --------------------------------------------------------------------------------------------------
# Progress (used by batch, compare and the estimators)
class _Tty:
    def __init__(self, tty):
        self.tty, self.text = tty, ""

    def isatty(self):
        return self.tty

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def test_progress_quiet_in_pipes_and_drawn_on_terminals():
    from fgo_nav.progress import Progress

    pipe = _Tty(False)
    with Progress(10, "run", stream=pipe) as p:
        for _ in range(10):
            p.update()
    assert pipe.text == "" and p.done == 10
    tty = _Tty(True)
    with Progress(4, "float-rtk batch", stream=tty, min_interval_s=0.0) as p:
        p.update(3)
        assert "float-rtk batch: 3/4 epochs" in tty.text and "ETA" in tty.text and "75.0%" in tty.text
        assert p.rate_per_s > 0 and p.eta_s >= 0
    assert tty.text.endswith("\n") and "3/4" in tty.text.split("\r")[-1]
    unknown = Progress(None, "x", stream=_Tty(True), min_interval_s=0.0)
    unknown.update(5)
    assert "5 epochs" in unknown.line() and "elapsed" in unknown.line()
