"""Files that must survive a kill: atomic, durable writes under unique temporary names.

A write goes to a new temporary file beside its target (created with ``O_EXCL``, so it never
follows a planted symlink and two writers never share one), is flushed and fsynced, renamed
over the target, and the folder is fsynced so that the rename itself survives a power cut.
A killed writer leaves at most its own temporary file, which :func:`remove_stale_temps`
clears.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import IO, Callable

__all__ = ["TEMP_SUFFIX", "atomic_write", "atomic_write_text", "fsync_dir", "remove_stale_temps"]

TEMP_SUFFIX = ".tmp"


def fsync_dir(folder: Path) -> None:
    """Make a rename or unlink in ``folder`` durable (a no-op where folders can't be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[IO[bytes]], None]) -> None:
    """Write ``path`` through ``write(file)``: readers see the old file or the whole new one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def remove_stale_temps(path: Path) -> int:
    """Remove the temporary files a killed writer of ``path`` left beside it; returns how many.
    (Also the fixed ``NAME.tmp`` of tdterm before 0.2.)"""
    path = Path(path)
    removed = 0
    candidates = list(path.parent.glob(f".{path.name}.*{TEMP_SUFFIX}"))
    candidates.append(path.with_name(path.name + TEMP_SUFFIX))
    for tmp in candidates:
        try:
            if not tmp.is_symlink() and not tmp.is_file():
                continue
            tmp.unlink()
            removed += 1
        except OSError:
            pass
    return removed
