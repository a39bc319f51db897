"""User-facing errors: one clear message naming the file, line or key at fault."""

from __future__ import annotations


class FgoNavError(Exception):
    """Base class of errors caused by user input (files, configuration, options).

    The command-line tool prints ``str(err)`` on stderr and exits non-zero, without a traceback.
    """


class InputFileError(FgoNavError):
    """A malformed or unusable input file.

    Args:
        path: the file at fault.
        message: what was expected and what was found.
        line: 1-based line number, when known.
    """

    def __init__(self, path, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        self.detail = message
        where = f"{self.path}, line {line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


class ConfigError(FgoNavError):
    """A configuration problem: names the file, section and key."""

    def __init__(self, message: str, path=None, section: str | None = None, key: str | None = None):
        self.path = None if path is None else str(path)
        self.section = section
        self.key = key
        parts = []
        if self.path:
            parts.append(self.path)
        if section:
            parts.append(f"[{section}]" + (f" {key}" if key else ""))
        elif key:
            parts.append(key)
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class DataMismatchError(FgoNavError):
    """Inputs that are each valid but do not fit together (no common time, no navigation data, ...)."""


class RunFailed(FgoNavError):
    """An estimator stopped before the end of the campaign; what was solved before is on disk.

    Attributes:
        epoch: index of the first epoch not solved.
        interrupted: True for Ctrl-C.
    """

    def __init__(self, message: str, epoch: int, interrupted: bool = False):
        self.epoch = epoch
        self.interrupted = interrupted
        super().__init__(message)
