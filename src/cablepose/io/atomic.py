"""Atomic file output: a file is either the complete new version or the untouched old one.

The writer writes a temporary file in the destination's folder (same file system), flushes
and fsyncs it, then ``os.replace``s it over the destination (atomic on POSIX and Windows) and
fsyncs the folder. A crash, a kill or an exception before the rename leaves the old file as it
was and removes (or, after SIGKILL, leaves behind) only the hidden temporary file.
"""

from __future__ import annotations

from cablepose.errors import OutputPathError  # noqa: F401 - re-exported

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_path", "check_output_path", "OutputPathError"]


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on normal exit move it over ``path`` atomically.

    >>> with atomic_path("est.parquet") as tmp:   # doctest: +SKIP
    ...     frame.to_parquet(tmp)
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            fh.flush()
            os.fsync(fh.fileno())
        try:  # keep the permissions of the file being replaced, or the umask default
            mode = path.stat().st_mode & 0o777 if path.exists() else 0o666 & ~_umask()
            os.chmod(tmp, mode)
        except OSError:
            pass
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def check_output_path(path, suffixes=(".csv", ".parquet"), inputs=(), option: str = "--out") -> Path:
    """Refuse an output path before any work: wrong suffix, missing parent folder, a directory,
    a folder or file without write permission, or the same file as one of ``inputs``."""
    p = Path(path)
    if p.is_dir():
        example = f", e.g. {p / ('out' + suffixes[0])}" if suffixes else ""
        raise OutputPathError(f"{option} {p}: is a folder; give a file name{example}")
    if suffixes and p.suffix.lower() not in suffixes:
        raise OutputPathError(f"{option} {p}: unknown file type {p.suffix!r}; use {' or '.join(suffixes)}")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise OutputPathError(f"{option} {p}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputPathError(f"{option} {p}: folder {parent} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputPathError(f"{option} {p}: file exists and is not writable")
    for inp in inputs:
        if inp is None:
            continue
        q = Path(inp)
        try:
            same = q.exists() and p.exists() and os.path.samefile(p, q)
        except OSError:
            same = False
        if same or p.resolve() == q.resolve():
            raise OutputPathError(f"{option} {p}: is the input file {q}; it would be overwritten")
    return p
