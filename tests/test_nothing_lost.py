"""Nothing lost: an online run that fails or is interrupted leaves valid partial solution files and says where."""

from __future__ import annotations

import numpy as np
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


# ---- batch: the forward pass's filtered rows survive a failure or Ctrl-C in the forward pass or in LM ----
def _batch(campaign, out):
    return main(["run", str(campaign), "--mode", "float-rtk", "--solver", "batch", "--out", str(out)])


def _partial(out) -> dict:
    import json

    return json.loads((out / "partial.json").read_text())


@pytest.mark.parametrize("exc, code, word", [(RuntimeError("boom"), EXIT_RUN_FAILED, "stopped"),
                                             (KeyboardInterrupt(), EXIT_INTERRUPTED, "interrupted")])
def test_batch_failing_in_forward_pass_keeps_filtered_rows(campaign, tmp_path, monkeypatch, capsys, exc, code,
                                                           word):
    _fail_at(monkeypatch, 15, exc)
    out = tmp_path / "b"
    rc = _batch(campaign, out)
    err = capsys.readouterr().err
    assert rc == code
    assert f"float-rtk:batch {word} at epoch 15 of 41 (forward pass)" in err and "Traceback" not in err
    assert "forward pass (filtered, not smoothed)" in err
    rows = (out / "solution.csv").read_text().splitlines()
    assert len(rows) == 1 + 15
    pos_text = (out / "solution.pos").read_text()
    assert "forward pass: filtered rows, not smoothed" in pos_text       # marked as such in the header
    sol = read_reference(out / "solution.pos")
    assert len(sol.t_gps_s) == 15
    p = _partial(out)
    assert p["stage"] == "forward pass" and p["stopped_at_epoch"] == 15 and p["n_epochs"] == 41
    assert p["status"] == ("interrupted" if code == EXIT_INTERRUPTED else "failed")
    assert (p["reason"] == "RuntimeError: boom") if code == EXIT_RUN_FAILED else "Ctrl-C" in p["reason"]
    assert not (out / "metrics.json").exists()


def _lm_fails(monkeypatch, how):
    """Make Levenberg-Marquardt stop after its first iteration: a RuntimeError, or a real SIGINT (Ctrl-C)
    delivered to this process while LM runs."""
    import os
    import signal
    import time

    from fgo_nav.estimators import solvers

    calls = []

    def hook(it, e0, e1):
        calls.append(it)
        if how == "error":
            raise RuntimeError("LM blew up")
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(1.0)            # the default SIGINT handler raises KeyboardInterrupt here

    monkeypatch.setattr(solvers, "lm_signal_hook", hook)
    return calls


@pytest.mark.parametrize("how, code", [("error", EXIT_RUN_FAILED), ("sigint", EXIT_INTERRUPTED)])
def test_batch_failing_in_lm_keeps_all_forward_rows(campaign, tmp_path, monkeypatch, capsys, how, code):
    import signal

    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        pytest.skip("SIGINT is not handled by Python's default handler here")
    calls = _lm_fails(monkeypatch, how)
    out = tmp_path / "b"
    t0 = __import__("time").perf_counter()
    rc = _batch(campaign, out)
    err = capsys.readouterr().err
    assert calls == [1]                              # stopped right after the first iteration, not after LM
    assert rc == code
    assert "in Levenberg-Marquardt after the forward pass of all 41 epochs" in err and "Traceback" not in err
    if how == "error":
        assert "RuntimeError: LM blew up" in err
    assert __import__("time").perf_counter() - t0 < 60.0
    sol = read_reference(out / "solution.pos")
    assert len(sol.t_gps_s) == 41
    csv = (out / "solution.csv").read_text().splitlines()
    assert len(csv) == 42
    assert all(int(line.split(",")[-2]) > 4 for line in csv[1:])      # n_sats column filled
    p = _partial(out)
    assert p["stage"] == "Levenberg-Marquardt" and p["stopped_at_epoch"] == 41


def test_batch_success_replaces_forward_rows_and_clears_partial_marker(campaign, tmp_path, monkeypatch):
    from fgo_nav.output import SolutionWriter

    out = tmp_path / "b"
    out.mkdir()
    (out / "partial.json").write_text("{}")          # left by an earlier failed run into the same folder
    snapshot = {}
    real_close = SolutionWriter.close

    def close(self):                                  # what the forward pass wrote, before LM's rows replace it
        real_close(self)
        if self.pos_path is not None and self.pos_path.exists():
            snapshot["pos"] = self.pos_path.read_text()

    monkeypatch.setattr(SolutionWriter, "close", close)
    no_plots = campaign.parent / "config_no_plots.toml"   # inputs are relative to the campaign folder
    no_plots.write_text(campaign.read_text().replace("plots = true", "plots = false"))
    assert _batch(no_plots, out) == 0
    assert "forward pass: filtered rows, not smoothed" in snapshot["pos"]
    (tmp_path / "forward.pos").write_text(snapshot["pos"])
    forward = read_reference(tmp_path / "forward.pos")
    assert not (out / "partial.json").exists()
    text = (out / "solution.pos").read_text()
    assert "forward pass" not in text and "(batch)" in text
    smoothed = read_reference(out / "solution.pos")
    assert len(smoothed.t_gps_s) == len(forward.t_gps_s) == 41
    # the smoothed solution is not the filtered one (LM moves the early epochs, which saw the least data)
    assert np.abs(smoothed.pos_ecef_m[:5] - forward.pos_ecef_m[:5]).max() > 1e-4
