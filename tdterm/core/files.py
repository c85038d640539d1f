"""Files that must survive a kill: atomic, durable writes under unique temporary names.

A write goes to a new temporary file beside its target (created with ``O_EXCL``, so it never
follows a planted symlink and two writers never share one), is flushed and fsynced, renamed
over the target, and the folder is fsynced so that the rename itself survives a power cut.
A killed writer leaves at most its own temporary file, which :func:`remove_stale_temps`
clears. A temporary file's name says who writes it (``.NAME.w<pid>@<host>.<random>.tmp``), so
that the clean-up never takes the file a live writer is about to rename: another copy of the
same run (a rescheduled Dask task, two submissions) may be writing the same target.
"""

from __future__ import annotations

import os
import re
import socket
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["TEMP_SUFFIX", "atomic_write", "atomic_write_text", "fsync_dir", "remove_stale_temps"]

TEMP_SUFFIX = ".tmp"
# A temporary file named by a writer on another machine (shared storage) is taken for stale only
# when it is this old: its writer cannot be asked whether it still runs.
FOREIGN_STALE_SECONDS = 3600.0
_WRITER = re.compile(r"\.w(\d+)@(.*)\.[A-Za-z0-9_]+" + re.escape(TEMP_SUFFIX) + "$")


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
    writer = f"w{os.getpid()}@{socket.gethostname()}"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{writer}.", suffix=TEMP_SUFFIX)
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
    def write(f: IO[bytes]) -> None:
        f.write(text.encode())

    atomic_write(path, write)


def _writer_alive(name: str, mtime: float) -> bool:
    """Whether the writer a temporary file's name gives may still be writing it: a process of
    this machine that runs (this one included), or a writer elsewhere within
    :data:`FOREIGN_STALE_SECONDS`. A name without a writer (a foreign file, or tdterm before
    0.2's) has none."""
    found = _WRITER.search(name)
    if found is None:
        return False
    pid, host = int(found.group(1)), found.group(2)
    if host != socket.gethostname():
        return time.time() - mtime < FOREIGN_STALE_SECONDS
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # it exists (another user's): not ours to take
    return True


def remove_stale_temps(path: Path) -> int:
    """Remove the temporary files a killed writer of ``path`` left beside it; returns how many.
    (Also the fixed ``NAME.tmp`` of tdterm before 0.2.) A file whose writer may still be writing
    it is kept (:func:`_writer_alive`)."""
    path = Path(path)
    removed = 0
    candidates = list(path.parent.glob(f".{path.name}.*{TEMP_SUFFIX}"))
    candidates.append(path.with_name(path.name + TEMP_SUFFIX))
    for tmp in candidates:
        try:
            if not tmp.is_symlink() and not tmp.is_file():
                continue
            if not tmp.is_symlink() and _writer_alive(tmp.name[len(path.name) + 1 :], tmp.stat().st_mtime):
                continue
            tmp.unlink()
            removed += 1
        except OSError:
            pass
    return removed
