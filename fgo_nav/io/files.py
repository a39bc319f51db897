"""Reading input files: bytes with transparent gzip (by magic number), one clear error per failure."""

from __future__ import annotations

import gzip
import zlib
from pathlib import Path

from ..errors import InputFileError


def read_file_bytes(path, what: str = "file") -> bytes:
    """The bytes of a file, gunzipped when it starts with the gzip magic bytes.

    Args:
        path: the file.
        what: how the error message names the file ("navigation file", ...).

    Raises:
        InputFileError: missing/unreadable file, corrupt gzip data, or a Unix-compressed (.Z) file.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise InputFileError(path, f"cannot read {what}: {err.strerror or err}") from None
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as err:
            raise InputFileError(path, f"corrupt gzip data: {err}") from None
    elif raw[:2] == b"\x1f\x9d":
        raise InputFileError(path, "Unix-compressed (.Z) files are not supported: decompress the file first")
    return raw
