"""Shared machinery of the fuzz tests (issue 10): seeded mutators, a per-case watchdog and the outcome checks.

A *case* is a seed file changed by one or two mutations. Mutations keep the provenance of every line, so a
test can tell which lines of the original a case touched (``Case.touched``: original 0-based line indices,
widened by one line on each side because damage to a line can legitimately spoil the record before it, e.g.
a destroyed epoch line makes the previous epoch look too long) or whether it changed the whole file
(``Case.touched is None``: encodings, random bytes, empty file). ``Case.neutral`` marks changes that must not
change the parsed values at all (CRLF line endings, gzip, trailing blanks, a final newline).

Everything is driven by ``random.Random(seed)``: a run is reproducible from its seed and case number, which
every failure report prints (``FuzzStats.failures``).
"""

from __future__ import annotations

import gzip
import logging
import os
import random
import re
import signal
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from fgo_nav.errors import ConfigError, FgoNavError, InputFileError

DATA_DIR = Path(__file__).resolve().parent / "data" / "fuzz"

# Texts that stress number parsing: out of range, not finite, too wide for fixed columns, not numbers.
HOSTILE_NUMBERS = (
    "1e300", "-1e300", "9999999999999.999", "-9999999999999.999", "1.0D+300", "1e-320", "nan", "NaN", "-nan",
    "inf", "-inf", "Infinity", "+inf", "99999999999999999999999", "-0", "0", "", " ", "1,5", "0x1F", "1e",
    "--1", "1.2.3", "\u00e9", "1_000", "١٢٣",
)
# Characters that str.splitlines() treats as line breaks besides \n (readers that use it see more lines).
_EXTRA_BREAKS = re.compile(rb"[\r\x0b\x0c\x1c\x1d\x1e\x85]")
_NUMBER_RE = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][+-]?\d+)?")


class CaseTimeout(BaseException):
    """Raised by the watchdog; a BaseException so that no ``except Exception`` in a reader swallows it."""


@dataclass
class Case:
    """One generated input.

    Attributes:
        data: the bytes to write.
        names: the mutations applied, for the failure report.
        touched: original line indices (0-based, widened by one each side) the mutations may have
            affected, or None when the whole file was changed.
        neutral: the mutations must leave the parsed values unchanged.
        truncated: the file was cut (records after the cut are legitimately missing, without warning).
        extra_breaks: the data holds characters that ``str.splitlines`` takes as line breaks, which shift the
            line numbers of readers using it.
        out_lines: 1-based line numbers, in the mutated file, of lines that are new or changed.
    """

    data: bytes
    names: list[str]
    touched: set[int] | None
    neutral: bool
    truncated: bool
    extra_breaks: bool
    out_lines: set[int]


# --------------------------------------------------------------------------------------------------
# Mutations on a list of (original line index or None, line bytes)
def _mark(o):
    """Provenance of a changed line: None stays new, an original index i becomes -1 - i (changed)."""
    return None if o is None else (-1 - o if o >= 0 else o)


def _orig(o):
    return None if o is None else (o if o >= 0 else -1 - o)


def _rand_line_idx(rng: random.Random, doc) -> int:
    return rng.randrange(len(doc)) if doc else 0


def _m_flip_byte(rng, doc, st):
    i = _rand_line_idx(rng, doc)
    o, b = doc[i]
    if not b:
        b = b" "
    k = rng.randrange(len(b))
    new = rng.choice((rng.randrange(256), b[k] ^ (1 << rng.randrange(8)), rng.choice(b"0123456789 .-+DEe>GRCE\t")))
    doc[i] = (_mark(o), b[:k] + bytes([new]) + b[k + 1:])
    return "flip_byte"


def _m_delete_line(rng, doc, st):
    if len(doc) <= 1:
        return None
    i = _rand_line_idx(rng, doc)
    o, _ = doc.pop(i)
    if o is not None:
        st["deleted"].add(_orig(o))
    return "delete_line"


def _m_duplicate_line(rng, doc, st):
    i = _rand_line_idx(rng, doc)
    o, b = doc[i]
    doc.insert(i + 1, (_mark(_orig(o)), b))
    return "duplicate_line"


def _m_swap_lines(rng, doc, st):
    if len(doc) < 2:
        return None
    i = rng.randrange(len(doc) - 1)
    (o1, b1), (o2, b2) = doc[i], doc[i + 1]
    doc[i], doc[i + 1] = (_mark(o2), b2), (_mark(o1), b1)
    return "swap_lines"


def _m_insert_garbage(rng, doc, st):
    i = rng.randrange(len(doc) + 1)
    kind = rng.randrange(4)
    if kind == 0:
        b = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 90))).replace(b"\n", b"")
    elif kind == 1 and doc:
        b = doc[_rand_line_idx(rng, doc)][1][: rng.randrange(1, 81)]          # a fragment of another line
    elif kind == 2:
        b = b" " * rng.randrange(0, 100)
    else:
        b = rng.choice((b"G01", b"> 2020  7 12  1 36 24.0000000  0 99", b"#", b"%", b"END OF HEADER", b"\x00" * 8,
                        b"1,2,3,4,5,6,7", b"x" * 5000))
    doc.insert(i, (None, b))
    return "insert_line"


def _m_shift_columns(rng, doc, st):
    """Wrong column widths: a blank inserted or removed somewhere in a line."""
    i = _rand_line_idx(rng, doc)
    o, b = doc[i]
    k = rng.randrange(len(b) + 1)
    if rng.random() < 0.5 or not b:
        b = b[:k] + b" " * rng.randint(1, 3) + b[k:]
    else:
        b = b[:k] + b[k + 1:]
    doc[i] = (_mark(o), b)
    return "shift_columns"


def _m_hostile_number(rng, doc, st):
    """A number replaced by a hostile text, right-aligned in the same width half of the time."""
    for _ in range(4):
        i = _rand_line_idx(rng, doc)
        o, b = doc[i]
        nums = list(_NUMBER_RE.finditer(b))
        if nums:
            m = rng.choice(nums)
            txt = rng.choice(HOSTILE_NUMBERS).encode("utf-8")
            if rng.random() < 0.5:
                txt = txt.rjust(m.end() - m.start())    # keeps the columns when the text is not wider
            doc[i] = (_mark(o), b[:m.start()] + txt + b[m.end():])
            return "hostile_number"
    return None


def _m_tabs(rng, doc, st):
    i = _rand_line_idx(rng, doc)
    o, b = doc[i]
    nb = re.sub(rb" +", lambda m: b"\t" if rng.random() < 0.5 else m.group(0), b)
    doc[i] = (_mark(o), nb)
    return "tabs"


def _m_nul(rng, doc, st):
    i = _rand_line_idx(rng, doc)
    o, b = doc[i]
    k = rng.randrange(len(b) + 1)
    doc[i] = (_mark(o), b[:k] + b"\x00" + b[k:])
    return "nul_byte"


def _m_long_line(rng, doc, st):
    i = _rand_line_idx(rng, doc)
    o, b = doc[i]
    doc[i] = (_mark(o), b + rng.choice((b" ", b"9", b"D+")) * 20000)
    return "long_line"


LOCAL_MUTATORS = (_m_flip_byte, _m_flip_byte, _m_flip_byte, _m_delete_line, _m_duplicate_line, _m_swap_lines,
                  _m_insert_garbage, _m_shift_columns, _m_hostile_number, _m_hostile_number, _m_hostile_number,
                  _m_tabs, _m_nul, _m_long_line)


def _global_case(rng: random.Random, data: bytes, text: bytes) -> tuple[bytes, str, bool]:
    """(bytes, name, neutral) of a whole-file change."""
    k = rng.randrange(13)
    if k == 0:
        return b"", "empty", False
    if k == 1:
        return rng.choice((b"\n", b"   \n\n", b"\r\n", b"\t")), "blank", False
    if k == 2:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 3000))), "random_bytes", False
    if k == 3:
        return text.decode("latin-1").encode(rng.choice(("utf-16", "utf-16-le", "utf-32"))), "utf16", False
    if k == 4:
        return data.replace(b"\n", b"\r\n"), "crlf", True
    if k == 5:
        return gzip.compress(data, mtime=0), "gzip", True
    if k == 6:
        gz = gzip.compress(data, mtime=0)
        return gz[: rng.randrange(2, len(gz))], "gzip_truncated", False
    if k == 7:
        return data.replace(b" ", b"\t"), "tabs_everywhere", False
    if k == 8:
        return b"\xef\xbb\xbf" + data, "utf8_bom", False
    if k == 9:
        return data.rstrip(b"\n"), "no_final_newline", True
    if k == 10:
        return data + b"\n\n\n", "trailing_blank_lines", False
    if k == 11:
        return data.replace(b"\n", b"\r"), "cr_only", False
    return b"\x1f\x8b" + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200))), "bad_gzip", False


def make_case(rng: random.Random, data: bytes, p_global: float = 0.12, max_mutations: int = 2) -> Case:
    """One mutated version of ``data`` (see :class:`Case`)."""
    if rng.random() < p_global:
        out, name, neutral = _global_case(rng, data, data)
        return Case(out, [name], None, neutral, False, bool(_EXTRA_BREAKS.search(out)), set())
    lines = data.split(b"\n")
    final_nl = bool(lines) and lines[-1] == b""
    if final_nl:
        lines.pop()
    doc = [(i, b) for i, b in enumerate(lines)]
    st = {"deleted": set()}
    names = []
    truncated = False
    for _ in range(rng.randint(1, max_mutations)):
        if rng.random() < 0.1 and doc:
            # Truncation at a random byte of a random line: the rest of the file is gone.
            i = _rand_line_idx(rng, doc)
            o, b = doc[i]
            cut = rng.randrange(len(b) + 1)
            doc = doc[:i] + [(_mark(o), b[:cut])]
            final_nl = rng.random() < 0.5
            truncated = True
            names.append("truncate")
            continue
        for _try in range(3):
            name = rng.choice(LOCAL_MUTATORS)(rng, doc, st)
            if name:
                names.append(name)
                break
    out = b"\n".join(b for _, b in doc) + (b"\n" if final_nl and doc else b"")
    # Touched original lines: changed (negative provenance), gone, and the neighbours of new lines.
    touched: set[int] = set(st["deleted"])
    out_lines: set[int] = set()
    for pos, (o, _) in enumerate(doc):
        if o is None or o < 0:
            out_lines.add(pos + 1)
            if o is not None:
                touched.add(-1 - o)
    orig = [None if o is None else (o if o >= 0 else -1 - o) for o, _ in doc]
    for pos, o in enumerate(orig):
        if o is None:             # a new line: its nearest original neighbours on both sides
            for rng_ in (range(pos - 1, -1, -1), range(pos + 1, len(orig))):
                q = next((orig[j] for j in rng_ if orig[j] is not None), None)
                if q is not None:
                    touched.add(q)
    # Every original line no longer in the file (deleted, or cut off by a truncation) was touched.
    touched.update(set(range(len(lines))) - {o for o in orig if o is not None})
    widened = set()
    for t in touched:
        widened.update((t - 1, t, t + 1))
    return Case(out, names, widened, False, truncated, bool(_EXTRA_BREAKS.search(out)), out_lines)


# --------------------------------------------------------------------------------------------------
# Running one case
class _Capture(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


def _on_alarm(signum, frame):
    raise CaseTimeout()


@dataclass
class Outcome:
    result: object = None
    error: BaseException | None = None
    elapsed_s: float = 0.0
    log: list[str] = field(default_factory=list)


def run_guarded(fn, limit_s: float = 2.0) -> Outcome:
    """Call ``fn()`` under a wall-clock watchdog (SIGALRM), capturing ``fgo_nav`` log messages.

    The watchdog needs the main thread (pytest runs tests there); elsewhere only the elapsed time is kept
    and checked by the caller.
    """
    cap = _Capture()
    lg = logging.getLogger("fgo_nav")
    old_level = lg.level
    lg.addHandler(cap)
    lg.setLevel(logging.DEBUG)
    use_alarm = hasattr(signal, "setitimer")
    if use_alarm:
        try:
            old = signal.signal(signal.SIGALRM, _on_alarm)
        except ValueError:        # not the main thread
            use_alarm = False
    out = Outcome()
    t0 = time.perf_counter()
    try:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, limit_s)
        out.result = fn()
    except BaseException as err:     # noqa: BLE001 - classified by the caller
        out.error = err
    finally:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
        out.elapsed_s = time.perf_counter() - t0
        lg.removeHandler(cap)
        lg.setLevel(old_level)
    out.log = cap.messages
    if out.error is None and out.elapsed_s > limit_s:
        out.error = CaseTimeout()
    return out


def check_error(err: BaseException, path: Path, case: Case | None = None, line_slack: int = 1) -> str | None:
    """None when ``err`` is an acceptable user error for a bad ``path``, else why it is not.

    Acceptable: a :class:`FgoNavError` whose message names the file; an :class:`InputFileError` line must lie
    in the file and, for a local mutation whose line numbers are not shifted by extra line breaks, within
    ``line_slack`` lines of a changed line (or at the last line, e.g. "END OF HEADER not found").
    """
    if isinstance(err, CaseTimeout):
        return "timeout"
    if isinstance(err, MemoryError):
        return "MemoryError"
    if not isinstance(err, FgoNavError):
        return f"crash {type(err).__name__}: {err}"
    msg = str(err)
    if str(path) not in msg and not (isinstance(err, ConfigError) and err.section):
        return f"message does not name the file: {msg[:200]!r}"
    if isinstance(err, InputFileError) and err.line is not None and not (case and case.data[:2] == b"\x1f\x8b"):
        n_lines = None
        if case is not None:    # readers using str.splitlines() see more lines than there are LFs
            n_lines = max(case.data.count(b"\n"), len(case.data.decode("latin-1").splitlines())) + 1
        if err.line < 1 or (n_lines is not None and err.line > n_lines + 1):
            return f"line {err.line} outside the file ({n_lines} lines): {msg[:200]!r}"
    return None


def line_near_change(err: InputFileError, case: Case, header_lines: int, slack: int = 1) -> bool:
    """Whether the error's line is at a changed line (within ``slack``), in the header, or at the end."""
    if err.line is None or case.touched is None or case.extra_breaks:
        return True
    n_lines = case.data.count(b"\n") + 1
    if err.line <= header_lines + 1 or err.line >= n_lines - 1:
        return True
    return any(abs(err.line - k) <= slack for k in case.out_lines) or not case.out_lines


def all_finite_or_nan(*arrays) -> bool:
    """No +-inf anywhere (NaN means 'no value' in the records; inf is never a valid measurement)."""
    import numpy as np

    for a in arrays:
        if a is None:
            continue
        a = np.asarray(a, dtype=float)
        if np.isinf(a).any():
            return False
    return True


@dataclass
class FuzzStats:
    """Counts of outcomes and the first failures (each with the seed and case number to replay it)."""

    name: str
    n_cases: int = 0
    n_parsed: int = 0
    n_user_error: int = 0
    max_case_s: float = 0.0
    failures: list[str] = field(default_factory=list)
    n_failures: int = 0
    kinds: dict = field(default_factory=dict)

    def fail(self, seed: int, k: int, case: Case | None, why: str) -> None:
        self.n_failures += 1
        if len(self.failures) < 20:
            names = ",".join(case.names) if case else "-"
            self.failures.append(f"{self.name} seed={seed} case={k} [{names}]: {why[:400]}")

    def summary(self) -> str:
        return (f"{self.name}: {self.n_cases} cases, {self.n_parsed} parsed, {self.n_user_error} user errors, "
                f"{self.n_failures} failures, slowest case {self.max_case_s * 1e3:.1f} ms")


class CaseFile:
    """One file rewritten in place for every case (truncating re-opens cost milliseconds on some disks)."""

    def __init__(self, tmp_dir: Path, name: str):
        self._tmp = None
        if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):
            # tmpfs: rewriting a file costs microseconds instead of milliseconds on a journaling disk.
            self._tmp = tempfile.TemporaryDirectory(dir="/dev/shm", prefix="fgo_fuzz_")
            tmp_dir = self._tmp.name
        self.path = Path(tmp_dir) / name

    def write(self, data: bytes) -> Path:
        with open(self.path, "wb") as fh:
            fh.write(data)
        return self.path

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def cases_per_reader(default: int) -> int:
    """Case count: ``FGO_NAV_FUZZ_CASES`` overrides the CI default (never below it in CI)."""
    v = os.environ.get("FGO_NAV_FUZZ_CASES")
    return int(v) if v else default
