"""Long campaigns keep bounded memory: the IMU reader parses in pieces, the per-epoch bookkeeping is compact.

The piecewise IMU parse must give exactly what a parse of the whole file gives (values, line numbers of the
errors, precedence of the errors), whatever the piece size.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgo_nav.config import ImuFormat
from fgo_nav.errors import InputFileError
from fgo_nav.io import imu as imu_mod
from fgo_nav.io.imu import read_imu

SIM_HEADER = "t_gps_s,ax_mps2,ay_mps2,az_mps2,gx_radps,gy_radps,gz_radps"


def _rows(n: int, t0: float = 1.3e9) -> list[str]:
    rng = np.random.default_rng(n)
    v = rng.normal(size=(n, 6))
    return [f"{t0 + 0.01 * i:.3f}," + ",".join(f"{x:.6f}" for x in v[i]) for i in range(n)]


def _read(path, fmt, chunk, monkeypatch):
    monkeypatch.setattr(imu_mod, "_CHUNK_CHARS", chunk)
    try:
        out = read_imu(path, fmt)
        return ("ok", out.t_gps_s.copy(), out.accel_mps2.copy(), out.gyro_radps.copy())
    except InputFileError as e:
        return ("err", str(e), e.line)


def _same(a, b):
    assert a[0] == b[0], (a[:2], b[:2])
    if a[0] == "ok":
        for x, y in zip(a[1:], b[1:]):
            np.testing.assert_array_equal(x, y)
    else:
        assert a[1:] == b[1:]


def test_text_pieces_split_like_splitlines():
    text = "a\r\nb\n\nc\rd\x0ce\n" * 7 + "last"
    for chunk in (1, 2, 3, 5, 8, 13, 1000):
        pieces = list(imu_mod._text_pieces(text, chunk))
        lines = [ln for _l0, ls in pieces for ln in ls]
        assert lines == text.splitlines()
        starts = [l0 for l0, _ in pieces]
        sizes = [len(ls) for _, ls in pieces]
        assert starts == list(np.cumsum([1] + sizes[:-1]))
    assert list(imu_mod._text_pieces("", 4)) == []


def test_clean_file_matches_loadtxt_for_any_piece_size(tmp_path, monkeypatch):
    rows = _rows(500)
    p = tmp_path / "imu.csv"
    p.write_text(SIM_HEADER + "\n# a comment\n" + "\n".join(rows[:200]) + "\n\n" + "\r\n".join(rows[200:]) + "\n")
    ref = np.loadtxt(rows, delimiter=",")
    for chunk in (7, 64, 1000, 1 << 23):
        r = _read(p, ImuFormat(), chunk, monkeypatch)
        assert r[0] == "ok"
        np.testing.assert_array_equal(r[1], ref[:, 0])
        np.testing.assert_array_equal(r[2], ref[:, 1:4])
        np.testing.assert_array_equal(r[3], ref[:, 4:7])


@pytest.mark.parametrize("skip_first, skip_last", [(0, 0), (3, 0), (0, 4), (5, 7), (250, 245)])
def test_skipped_rows_across_pieces(tmp_path, monkeypatch, skip_first, skip_last):
    rows = _rows(500)
    rows[1] = "garbage,1"                    # skipped when skip_first > 1
    rows[-2] = "1.0,partial"                 # skipped when skip_last > 1
    p = tmp_path / "imu.csv"
    p.write_text(SIM_HEADER + "\n" + "\n".join(rows) + "\n")
    fmt = ImuFormat(skip_first_rows=skip_first, skip_last_rows=skip_last)
    whole = _read(p, fmt, 1 << 30, monkeypatch)
    for chunk in (1, 50, 333, 4096):
        _same(_read(p, fmt, chunk, monkeypatch), whole)
    if skip_first > 1 and skip_last > 1:
        assert whole[0] == "ok" and len(whole[1]) == 500 - skip_first - skip_last
        np.testing.assert_array_equal(whole[1], np.loadtxt(rows[skip_first:500 - skip_last], delimiter=",")[:, 0])
    else:
        assert whole[0] == "err"


def test_error_precedence_is_that_of_the_whole_file(tmp_path, monkeypatch):
    """A non-numeric field early and a wrong column count late: the column error is reported (as by a parse
    of the whole file), whichever piece each is in; too few samples wins over both."""
    rows = _rows(400)
    rows[30] = rows[30].replace(",", ",x", 1)                                # non-numeric, 7 fields
    rows[350] = rows[350].rsplit(",", 1)[0]                                  # 6 fields
    p = tmp_path / "imu.csv"
    p.write_text(SIM_HEADER + "\n" + "\n".join(rows) + "\n")
    whole = _read(p, ImuFormat(), 1 << 30, monkeypatch)
    assert whole[0] == "err" and "expected 7 columns" in whole[1] and whole[2] == 352
    for chunk in (1, 100, 2000, 10000):
        _same(_read(p, ImuFormat(), chunk, monkeypatch), whole)
    # only the non-numeric field
    rows[350] = _rows(400)[350]
    p.write_text(SIM_HEADER + "\n" + "\n".join(rows) + "\n")
    whole = _read(p, ImuFormat(), 1 << 30, monkeypatch)
    assert whole[0] == "err" and "expected numbers" in whole[1] and whole[2] == 32
    for chunk in (1, 100, 2000, 10000):
        _same(_read(p, ImuFormat(), chunk, monkeypatch), whole)
    # one sample left after the skips: "too few" even though that row is malformed
    p.write_text(SIM_HEADER + "\n" + rows[0] + "\nbad\n" + rows[2] + "\n")
    for chunk in (1, 10, 1 << 30):
        r = _read(p, ImuFormat(skip_first_rows=1, skip_last_rows=1), chunk, monkeypatch)
        assert r[0] == "err" and "too few IMU samples: 1 data line" in r[1]


def test_random_mutations_agree_with_whole_file_parse(tmp_path, monkeypatch):
    rng = np.random.default_rng(7)
    base = _rows(120)
    for case in range(40):
        rows = list(base)
        for _ in range(int(rng.integers(0, 4))):
            j = int(rng.integers(0, len(rows)))
            kind = int(rng.integers(0, 5))
            if kind == 0:
                rows[j] = rows[j][: int(rng.integers(0, len(rows[j])))]
            elif kind == 1:
                rows[j] = rows[j].replace(",", ";", 1)
            elif kind == 2:
                rows.insert(j, "# comment")
            elif kind == 3:
                rows[j] = ""
            else:
                rows[j] = rows[j] + ",1.0"
        p = tmp_path / f"m{case}.csv"
        p.write_text(SIM_HEADER + "\n" + "\n".join(rows) + "\n")
        fmt = ImuFormat(skip_first_rows=int(rng.integers(0, 3)), skip_last_rows=int(rng.integers(0, 3)))
        whole = _read(p, fmt, 1 << 30, monkeypatch)
        for chunk in (1, int(rng.integers(2, 500)), 3000):
            _same(_read(p, fmt, chunk, monkeypatch), whole)


# ------------------------------------------------------------------------------------------------------
# compact slip-decision log (pipeline._SlipRecorder)
import dataclasses  # noqa: E402
import tracemalloc  # noqa: E402

from fgo_nav.decision_log import Column, DecisionLog  # noqa: E402
from fgo_nav.records import ARC_CONTINUE, ARC_CONTINUE_FLOAT, ARC_NEW, SlipDecision  # noqa: E402


def _random_log(n_epochs: int, seed: int = 3, t0: float = 1.4e9):
    rng = np.random.default_rng(seed)
    sats = [f"G{k:02d}" for k in range(1, 13)] + [f"E{k:02d}" for k in range(1, 9)]
    log, btimes = [], []
    for j in range(n_epochs):
        dec = {}
        for s in sats:
            if rng.random() < 0.2:
                continue
            u = rng.random()
            if u < 0.85:
                d = SlipDecision()
            elif u < 0.93:
                d = SlipDecision(ARC_CONTINUE, float(rng.integers(-5, 6)), 2e-8, True, True, bool(rng.random() < .5))
            elif u < 0.97:
                d = SlipDecision(ARC_CONTINUE_FLOAT, float(rng.normal(0, 3)), 900.0, True)
            else:
                d = SlipDecision(ARC_NEW, 0.0, float("inf"), bool(rng.random() < .5), lli=True)
            dec[(s, "L1")] = d
        log.append((t0 + j, dec))
        btimes.append(t0 + j - (rng.random() < 0.1))
    return log, btimes


def test_column_chunks():
    c = Column(np.float32, chunk=5)
    ref = []
    for k in range(23):
        if k % 3:
            c.append(k * 0.5)
            ref.append(k * 0.5)
        else:
            c.extend(np.arange(k) * 1.0)
            ref.extend(range(k))
    assert len(c) == len(ref)
    np.testing.assert_array_equal(c.array(), np.asarray(ref, np.float32))
    assert c[0] == ref[0] and c[-1] == ref[-1] and c[7] == ref[7]
    with pytest.raises(IndexError):
        c[len(ref)]


def test_decision_log_gives_back_what_went_in(monkeypatch):
    log, btimes = _random_log(300)
    monkeypatch.setattr(Column.__init__, "__defaults__", (257,))   # many chunk boundaries
    d = DecisionLog()
    custom = {("G01", "L1"): {"action": "continue"}}                # not SlipDecisions: kept as given
    for j, ((t, dec), tb) in enumerate(zip(log, btimes)):
        d.append(t, custom if j == 17 else dec, tb)
    d.append(log[-1][0] + 1, {}, None)
    expect = [(t, custom if j == 17 else dec) for j, (t, dec) in enumerate(log)] + [(log[-1][0] + 1, {})]
    assert len(d) == len(expect)
    assert list(d) == expect
    assert [d[j] for j in (0, 17, 150, -1)] == [expect[j] for j in (0, 17, 150, -1)]
    assert d[5:8] == expect[5:8]
    assert d.base_times() == btimes + [log[-1][0] + 1]
    # key order of each epoch is kept
    assert [list(dec) for _t, dec in d] == [list(dec) for _t, dec in expect]
    # infinity and the float slips survive bit for bit
    assert any(x.sigma2_cyc2 == float("inf") for _t, dec in d for x in dec.values())


def test_decision_log_keeps_unknown_fields(monkeypatch):
    """A decision field added to SlipDecision later still comes back."""
    Ext = dataclasses.make_dataclass("Ext", [("extra", float, dataclasses.field(default=0.0))],
                                     bases=(SlipDecision,), frozen=True)
    import fgo_nav.decision_log as dl

    monkeypatch.setattr(dl, "SlipDecision", Ext)
    d = DecisionLog()
    dec = {("G01", "L1"): Ext(extra=2.5), ("G02", "L1"): Ext(action=ARC_NEW, sigma2_cyc2=float("inf"))}
    d.append(1.0, dec)
    d.append(2.0, {("G02", "L1"): Ext(extra=-1.0)})
    assert list(d) == [(1.0, dec), (2.0, {("G02", "L1"): Ext(extra=-1.0)})]
    assert d[1] == (2.0, {("G02", "L1"): Ext(extra=-1.0)})


def _events(path, t0):
    rows = ["type,t_start_gps_s,t_end_gps_s,sat,receiver,band,size_cycles,lli_flagged"]
    for k, (s, dt, size) in enumerate([("G03", 10, 2), ("G05", 40, -1), ("E02", 77, 3), ("G07", 120, 1),
                                       ("G01", 200, 5)]):
        rows.append(f"slip,{t0 + dt},{t0 + dt},{s},rover,L1,{size},0")
    rows.append(f"slip,{t0 + 90},{t0 + 90},G09,base,L1,1,0")
    rows.append(f"loss_of_lock,{t0 + 150},{t0 + 153},G11,rover,L1,4,1")
    rows.append(f"outage,{t0 + 250},{t0 + 252},,rover,,0,0")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_scores_from_the_compact_log_equal_those_from_the_list(tmp_path):
    from fgo_nav.slip_report import evaluate_against_events

    log, btimes = _random_log(300)
    ev = _events(tmp_path / "events.csv", log[0][0])
    d = DecisionLog()
    for (t, dec), tb in zip(log, btimes):
        d.append(t, dec, tb)
    ref = evaluate_against_events(log, ev, base_times=btimes)
    got = evaluate_against_events(d, ev, base_times=d.base_times())
    assert ref["satellite_epochs"] > 3000 and ref["false_alarms"] > 100 and ref["injected"] > 0
    assert _eq_nan(got, ref)


def _eq_nan(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_eq_nan(a[k], b[k]) for k in a)
    if isinstance(a, float) and a != a:
        return isinstance(b, float) and b != b
    return a == b


def test_compact_log_is_small():
    """The log costs < 60 B per channel-epoch (the decision dicts cost ~400 B per channel-epoch)."""
    log, btimes = _random_log(2000, seed=5)
    n_rows = sum(len(dec) for _t, dec in log)
    fresh = [(t, {k: dataclasses.replace(x) for k, x in dec.items()}) for t, dec in log]   # new objects
    tracemalloc.start()
    try:
        a0 = tracemalloc.get_traced_memory()[0]
        d = DecisionLog()
        for (t, dec), tb in zip(fresh, btimes):
            d.append(t, dec, tb)
        del fresh      # the recorder holds no reference to the decisions
        compact = tracemalloc.get_traced_memory()[0] - a0
        b0 = tracemalloc.get_traced_memory()[0]
        kept = [(t, {(k[0], k[1]): dataclasses.replace(x) for k, x in dec.items()}) for t, dec in log]
        objects = tracemalloc.get_traced_memory()[0] - b0
    finally:
        tracemalloc.stop()
    assert len(kept) == len(d) == 2000
    assert compact / n_rows < 60, compact / n_rows
    assert objects / compact > 5, (objects, compact)


def test_recorder_records_compactly_and_reports(tmp_path):
    from types import SimpleNamespace

    from fgo_nav import pipeline

    log, btimes = _random_log(120)
    it = iter(log)

    def source(epoch, prediction=None, *args):
        return next(it)[1]

    rec = pipeline._SlipRecorder(source)
    for (t, _dec), tb in zip(log, btimes):
        rec(SimpleNamespace(t_gps_s=t, base_t_gps_s=None if tb == t else tb))
    assert isinstance(rec.log, DecisionLog) and list(rec.log) == log and rec.base_times == btimes
    ev = _events(tmp_path / "events.csv", log[0][0])
    cfg = SimpleNamespace(inputs=SimpleNamespace(events=ev))
    from fgo_nav.slip_report import evaluate_against_events, metrics_block

    assert rec.report(cfg)["cycle_slips"] == metrics_block(evaluate_against_events(log, ev, base_times=btimes))
