"""Fuzz tests of the configuration loader and "no surprises from files" (issue 10 items 1 and 6).

Seed: tests/data/fuzz/config.toml, every section with non-default values and inputs naming the other seeds.
Half of the cases are byte/line mutations (as for the readers), half replace one TOML value by a hostile one
(huge, non-finite, wrong type, NUL bytes, ``~user`` and ``../..`` paths, deep nesting, dates, long strings) or
rename a key or section.

Properties checked for every case:

* the loader returns a :class:`fgo_nav.config.Config` or raises one :class:`fgo_nav.errors.ConfigError` naming
  the file; no other exception, no hang, no MemoryError;
* a loaded config is sane (finite numbers in every float field, absolute input paths) and survives
  ``config_to_toml`` -> ``tomllib`` -> ``config_from_dict`` unchanged;
* a change inside one section leaves the other sections exactly as in the original.

Item 6: a config is data: nothing in the loader evaluates strings (checked by source inspection and by a
config whose strings are Python code with visible side effects), and no path in a config makes ``fgo-nav run``
write outside ``--out``.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import os
import random
import shutil
import tomllib
from pathlib import Path

import pytest

import fgo_nav.config as config_mod
from fgo_nav.config import Config, config_from_dict, config_to_toml, load_config
from fgo_nav.errors import ConfigError

from fuzz_util import DATA_DIR, CaseFile, FuzzStats, cases_per_reader, check_error, make_case, run_guarded

# A reader that warns (overflow, invalid value) on hostile input is as wrong as one that crashes.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

CI_CASES = 10_000
SEED_NAME = "config.toml"
INPUT_SEEDS = ("obs_v3_ucr.obs", "obs_v2_walk.obs", "nav_v3_ucr.nav", "nav_v2_walk.nav", "imu_fgo.csv",
               "ref_walk.pos", "ref_ucr.csv", "ref_urbannav.csv", "imu_rtklib_raw.csv")

HOSTILE_TOML = (
    "1e300", "-1e300", "nan", "inf", "-inf", "+inf", "99999999999999999999999999", "-99999999999999999999999999",
    "0", "-1", "1e-320", "9999999999999.999", "true", "false", '""', '"../../x"', '"/etc/passwd"',
    '"~nosuchuser_fgo_nav/x"', '"~/x"', '"a\\u0000b"', '"\\u0000"', '"' + "x" * 5000 + '"', '"\u00e9"',
    '"\\u001b[31m"', "[]", "[1, 2, 3]", '["a", 1]', "[[1, 2], [3]]", "[" * 3000 + "]" * 3000, "{}", "{ a = 1 }",
    "1979-05-27T07:32:00Z", "1979-05-27", "07:32:00", "'lit'", '"""multi\nline"""', "[1e300, 1e300, 1e300]",
    "[nan, nan, nan]", '"' + "a/" * 3000 + '"', '"' + "../" * 60 + 'x"', '"__import__(\'os\').system(\'id\')"',
    '["G", "G"]', '[""]', "0x7FFFFFFFFFFFFFFF", "1_000", '"\\\\server\\\\share"', '"con"', '"."', '"/"',
)


class _Seed:
    def __init__(self):
        self.data = (DATA_DIR / SEED_NAME).read_bytes()
        lines = self.data.decode().split("\n")
        self.section_of: list[str | None] = []
        cur = None
        for ln in lines:
            s = ln.strip()
            if s.startswith("[") and s.endswith("]") and not s.startswith("[["):
                cur = s[1:-1].strip()
            self.section_of.append(cur)


def _value_case(rng: random.Random, data: bytes):
    """One TOML-aware change: a value replaced, a key or section renamed, or a key added."""
    lines = data.decode().split("\n")
    kv = [i for i, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")]
    i = rng.choice(kv)
    key, _, value = lines[i].partition("=")
    k = rng.randrange(10)
    if k < 7:
        lines[i] = f"{key}= {rng.choice(HOSTILE_TOML)}"
        name = "hostile_value"
    elif k == 7:
        lines[i] = f"{key.strip()[:-1] or 'x'}z = {value.strip()}"          # misspelt key
        name = "renamed_key"
    elif k == 8:
        heads = [j for j, ln in enumerate(lines) if ln.startswith("[")]
        i = rng.choice(heads)
        lines[i] = lines[i].replace("]", "s]")
        name = "renamed_section"
    else:
        lines.insert(i + 1, f"{key.strip()} = {rng.choice(HOSTILE_TOML)}")   # duplicate key (TOML error)
        name = "duplicate_key"
    touched = {i - 1, i, i + 1}
    return "\n".join(lines).encode("utf-8", "surrogatepass"), name, touched


def _float_fields_finite(cfg: Config) -> str | None:
    for f in dataclasses.fields(cfg):
        sec = getattr(cfg, f.name)
        if not dataclasses.is_dataclass(sec):
            continue
        for g in dataclasses.fields(sec):
            v = getattr(sec, g.name)
            vals = v if isinstance(v, tuple) else tuple(v.values()) if isinstance(v, dict) else (v,)
            for x in vals:
                if isinstance(x, float) and not math.isfinite(x):
                    return f"[{f.name}] {g.name} = {x!r} is not finite"
                if isinstance(x, Path) and not x.is_absolute():
                    return f"[{f.name}] {g.name} = {x!r} is not an absolute path"
    return None


def _check_config(cfg: Config, seed: _Seed, orig: Config, touched: set[int] | None, path: Path) -> str | None:
    why = _float_fields_finite(cfg)
    if why:
        return why
    try:
        text = config_to_toml(cfg)
        back = config_from_dict(tomllib.loads(text), path=path, base_dir=cfg.base_dir, check_files=False)
    except Exception as err:         # noqa: BLE001 - any failure of the round trip is a finding
        return f"round trip failed: {type(err).__name__}: {err}"
    if back != cfg:
        # NaN != NaN: the free [simulation] table may hold nan, compare it by its text.
        diff = [f.name for f in dataclasses.fields(Config) if getattr(back, f.name) != getattr(cfg, f.name)
                and not (f.name == "simulation" and repr(back.simulation) == repr(cfg.simulation))]
    if back != cfg and diff:
        return f"config_to_toml -> load changed the configuration: {diff} " + "; ".join(
            f"{getattr(cfg, n)!r} -> {getattr(back, n)!r}" for n in diff)[:300]
    if touched is None:
        return None
    hit = {seed.section_of[i] for i in touched if 0 <= i < len(seed.section_of)}
    if None in hit:
        return None                # a change before the first section header
    for f in dataclasses.fields(Config):
        name = f.name
        if name in ("path", "base_dir") or name in hit:
            continue
        if getattr(cfg, name) != getattr(orig, name):
            return f"untouched section [{name}] changed"
    return None


def run_config_fuzz(n_cases: int, seed: int, tmp_dir: Path, limit_s: float = 2.0) -> FuzzStats:
    s = _seed_obj()
    stats = FuzzStats("config")
    rng = random.Random(seed)
    cf = CaseFile(tmp_dir, SEED_NAME)
    for name in INPUT_SEEDS:                  # the inputs the config names, next to it
        shutil.copy(DATA_DIR / name, cf.path.parent / name)
    orig = load_config(cf.write(s.data))
    for k in range(n_cases):
        if rng.random() < 0.5:
            case = make_case(rng, s.data)
            data, names, touched = case.data, case.names, case.touched
        else:
            data, name, touched = _value_case(rng, s.data)
            names = [name]
            case = None
        path = cf.write(data)
        out = run_guarded(lambda: load_config(path), limit_s)
        stats.n_cases += 1
        stats.max_case_s = max(stats.max_case_s, out.elapsed_s)
        label = ",".join(names)
        if out.error is not None:
            why = check_error(out.error, path, case)
            if why is None and not isinstance(out.error, ConfigError):
                why = f"{type(out.error).__name__} instead of ConfigError: {out.error}"
            if why is None and str(path) not in str(out.error):
                why = f"message does not name the file: {out.error}"
            if why:
                stats.fail(seed, k, case, f"[{label}] {why}")
            else:
                stats.n_user_error += 1
            continue
        why = _check_config(out.result, s, orig, touched, path)
        if why:
            stats.fail(seed, k, case, f"[{label}] {why}")
        else:
            stats.n_parsed += 1
    cf.close()
    return stats


_SEED = []


def _seed_obj() -> _Seed:
    if not _SEED:
        _SEED.append(_Seed())
    return _SEED[0]


def test_fuzz_config_10k(tmp_path):
    n = cases_per_reader(CI_CASES)
    stats = run_config_fuzz(n, seed=20261213, tmp_dir=tmp_path)
    print(stats.summary())
    assert stats.n_cases == n >= CI_CASES
    assert stats.n_failures == 0, "\n".join(stats.failures)
    assert stats.n_parsed > n // 10 and stats.n_user_error > n // 4


# --------------------------------------------------------------------------------------------------
# Item 6: configs are data
def test_loader_source_evaluates_nothing():
    """No eval/exec/compile/__import__/importlib/pickle/subprocess/os.system in the config module's code."""
    tree = ast.parse(inspect.getsource(config_mod))
    banned_calls = {"eval", "exec", "compile", "__import__", "getattr"}
    banned_modules = {"importlib", "pickle", "subprocess", "marshal", "shelve", "runpy", "yaml"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in banned_calls - {
                "getattr"}:
            pytest.fail(f"config.py calls {node.func.id}() at line {node.lineno}")
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in (
                "system", "popen", "spawn", "exec_module", "import_module"):
            pytest.fail(f"config.py calls .{node.func.attr}() at line {node.lineno}")
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            for m in mods:
                assert m.split(".")[0] not in banned_modules, f"config.py imports {m}"


def test_code_in_strings_stays_a_string(tmp_path):
    """Python code in every free-string field is kept verbatim and has no side effect."""
    marker = tmp_path / "pwned"
    code = f"__import__('pathlib').Path({str(marker)!r}).write_text('x')"
    for name in INPUT_SEEDS:
        shutil.copy(DATA_DIR / name, tmp_path / name)
    text = (DATA_DIR / SEED_NAME).read_text()
    text = text.replace('delimiter = ";"', f"delimiter = {code!r}").replace('comment = "//"', f"comment = {code!r}")
    text = text.replace('note = "free table: any keys"', f"note = {code!r}")
    p = tmp_path / "c.toml"
    p.write_text(text)
    cfg = load_config(p)
    assert cfg.reference_format.delimiter == code and cfg.simulation["note"] == code
    config_to_toml(cfg)
    assert not marker.exists()


def _snapshot(root: Path, skip: Path) -> dict[str, tuple[int, int]]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        if Path(dirpath).resolve() == skip.resolve():
            dirnames[:] = []
            continue
        for fn in filenames:
            p = Path(dirpath) / fn
            st = p.stat()
            out[str(p)] = (st.st_size, st.st_mtime_ns)
    return out


def test_config_paths_cannot_direct_writes_outside_out(tmp_path, monkeypatch):
    """``fgo-nav run cfg --out out`` on a simulated campaign whose config holds ``../../x``-style text in every
    free-string field writes only inside ``out`` (and reads the inputs it names)."""
    from fgo_nav import cli
    from fgo_nav.sim.campaign import simulate_campaign

    camp = tmp_path / "a" / "b" / "camp"
    files = simulate_campaign(camp, scenario="open-sky", duration_s=30, zero_noise=True)
    cfg_path = Path(getattr(files, "config", camp / "config.toml"))
    d = tomllib.loads(cfg_path.read_text())
    evil = "../../x/evil"
    d.setdefault("simulation", {}).update({"out": evil, "output_dir": evil, "path": evil, "name": evil,
                                           "plots": evil, "file": "/tmp/fgo_nav_evil_abs"})
    # The other free strings: [reference_format] comment and delimiter (ignored with preset "auto"). The
    # [imu_format] delimiter must split the IMU log, which the pipeline reads in every mode.
    d.setdefault("reference_format", {}).update({"comment": evil, "delimiter": evil})
    d.setdefault("output", {})
    d["output"].update({"plots": True, "write_pos": True, "write_csv": True, "kml": True})
    base = config_from_dict(d, path=cfg_path, check_files=False)
    cfg_text = config_to_toml(base, relative_to=camp)
    assert evil in cfg_text
    evil_cfg = camp / "evil.toml"
    evil_cfg.write_text(cfg_text)
    out = tmp_path / "a" / "b" / "camp" / "out"
    monkeypatch.chdir(camp)                  # relative "../../x" resolved against the cwd would also be caught
    before = _snapshot(tmp_path, out)
    abs_evil = Path("/tmp/fgo_nav_evil_abs")
    assert not abs_evil.exists()
    rc = cli.main(["run", str(evil_cfg), "--out", str(out), "--mode", "dgnss", "--solver", "wls"])
    assert rc == 0
    after = _snapshot(tmp_path, out)
    assert after == before, f"written outside --out: {sorted(set(after) - set(before))}"
    assert not (tmp_path / "a" / "x").exists() and not (tmp_path / "x").exists() and not abs_evil.exists()
    written = [p for p in out.rglob("*") if p.is_file()]
    assert any(p.name == "solution.pos" for p in written)
    assert all(out.resolve() in p.resolve().parents for p in written)


# --------------------------------------------------------------------------------------------------
# Regressions of the bugs the fuzzing found
@pytest.fixture
def cfg_dir(tmp_path):
    for name in INPUT_SEEDS:
        shutil.copy(DATA_DIR / name, tmp_path / name)
    return tmp_path


def _load_with(cfg_dir, old, new):
    text = (DATA_DIR / SEED_NAME).read_text()
    assert old in text
    p = cfg_dir / "c.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize("value, fragment", [
    ("[" * 3000 + "]" * 3000, "nested too deeply"),
    ("9" * 5000, "not readable"),
], ids=["deep-nesting", "5000-digit-int"])
def test_toml_parser_limits_are_config_errors(cfg_dir, value, fragment):
    p = _load_with(cfg_dir, "seed = 3", f"seed = {value}")
    with pytest.raises(ConfigError, match=fragment) as ei:
        load_config(p)
    assert str(p) in str(ei.value)


@pytest.mark.parametrize("value", ['"a\\u0000b"', '"' + "a/" * 3000 + '"', '"~nosuchuser_fgo_nav/x"'],
                         ids=["nul", "too-long", "unknown-user"])
def test_unusable_paths_are_config_errors(cfg_dir, value):
    p = _load_with(cfg_dir, 'imu = "imu_fgo.csv"', f"imu = {value}")
    with pytest.raises(ConfigError, match="unusable file path") as ei:
        load_config(p)
    assert str(p) in str(ei.value) and "[inputs] imu" in str(ei.value)


@pytest.mark.parametrize("value", ["[1, 2]", "{ a = 1 }"])
def test_imu_format_preset_of_wrong_type(cfg_dir, value):
    p = _load_with(cfg_dir, 'preset = "rtklib_raw"', f"preset = {value}")
    with pytest.raises(ConfigError, match="expected one of") as ei:
        load_config(p)
    assert "[imu_format] preset" in str(ei.value)


def test_control_characters_and_dates_round_trip(cfg_dir):
    p = _load_with(cfg_dir, 'note = "free table: any keys"',
                   'note = "bell\\u0007 esc\\u001b nul\\u0000 del\\u007f"\nwhen = 1979-05-27T07:32:00Z\n'
                   'day = 1979-05-27\nclock = 07:32:00')
    cfg = load_config(p)
    back = config_from_dict(tomllib.loads(config_to_toml(cfg)), path=p, check_files=False)
    assert back == cfg and back.simulation["note"] == "bell\x07 esc\x1b nul\x00 del\x7f"


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_glonass_icb_table_values_must_be_finite(cfg_dir, value):
    p = _load_with(cfg_dir, '"0" = 0.0', f'"0" = {value}')
    with pytest.raises(ConfigError, match="finite") as ei:
        load_config(p)
    assert "[gnss] glonass_icb_table" in str(ei.value)
