"""File helpers every layer uses: the one SHA-256 of a file and the one TOML reader.

The lowest layer beside :mod:`cablepose.errors` (standard library only), so that the robot
model, the calibration files, the log formats, the run configuration and the provenance read
TOML and hash files the same way, with the same error messages.
"""

from __future__ import annotations

import difflib
import hashlib
import tomllib
from pathlib import Path
from typing import Any

from cablepose.errors import InputError

__all__ = ["file_sha256", "read_toml", "did_you_mean"]


def file_sha256(path) -> str | None:
    """SHA-256 (hex) of a file's bytes, read in 1 MiB blocks; None if it cannot be read."""
    try:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        return h.hexdigest()
    except OSError:
        return None


def read_toml(path, what: str, error: type[InputError] = InputError) -> dict[str, Any]:
    """The table of a TOML file: the one TOML reader of the package (run configuration, robot,
    calibration, log-format and error-model files). ``what`` names the file in messages (e.g.
    ``"--config x.toml"``, ``"robot file x.toml"``); a missing file, a folder, unreadable bytes or
    invalid TOML raise the caller's ``error`` type with one line (``"<what>: cannot read: no such
    file"``, ``"<what>: invalid TOML: ... (at line 3, column 5)"``)."""
    p = Path(path)
    if not p.exists():
        raise error(f"{what}: cannot read: no such file")
    if p.is_dir():
        raise error(f"{what}: cannot read: is a folder, expected a TOML file")
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise error(f"{what}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise error(f"{what}: cannot read: is not a UTF-8 text file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{what}: invalid TOML: {' '.join(str(exc).split())}") from None


def did_you_mean(name: str, valid) -> str:
    """``"; did you mean 'x'?"`` for the closest valid name, or ``""``."""
    close = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""
