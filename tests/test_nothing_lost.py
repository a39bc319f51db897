"""Nothing lost: an online run that fails or is interrupted leaves valid partial solution files and says where."""

from __future__ import annotations

import pytest

from fgo_nav.cli import EXIT_INTERRUPTED, EXIT_RUN_FAILED, main
from fgo_nav.estimators import graph
from fgo_nav.io.reference import read_reference


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    from fgo_nav.sim.campaign import simulate_campaign

    return simulate_campaign(tmp_path_factory.mktemp("lost"), scenario="open-sky", seed=2, duration_s=40.0).config


def _fail_at(monkeypatch, k, exc):
    real = graph.GraphBuilder.build_epoch

    def build_epoch(self, i, *a, **kw):
        if i == k:
            raise exc
        return real(self, i, *a, **kw)

    monkeypatch.setattr(graph.GraphBuilder, "build_epoch", build_epoch)


@pytest.mark.parametrize("exc, code, word", [(RuntimeError("boom"), EXIT_RUN_FAILED, "stopped"),
                                             (KeyboardInterrupt(), EXIT_INTERRUPTED, "interrupted")])
def test_failing_online_run_keeps_partial_results(campaign, tmp_path, monkeypatch, capsys, exc, code, word):
    _fail_at(monkeypatch, 15, exc)
    out = tmp_path / "o"
    rc = main(["run", str(campaign), "--mode", "float-rtk", "--solver", "isam2", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == code
    assert f"{word} at epoch 15 of" in err and "Traceback" not in err
    rows = (out / "solution.csv").read_text().splitlines()
    assert len(rows) == 1 + 15                      # header + the epochs solved before the failure
    sol = read_reference(out / "solution.pos")      # the partial .pos is a valid RTKLIB solution file
    assert len(sol.t_gps_s) == 15
    assert not (out / "metrics.json").exists()
