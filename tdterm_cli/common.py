"""What every command shares: one-line errors, ``--set`` parsing, the database option and
opening a store. Commands import from here; nothing here imports a command."""

from __future__ import annotations

import contextlib
import functools
import os
import re
import sqlite3
import sys
import tempfile
from pathlib import Path
from typing import Annotated

import typer

from tdterm.core.plugins import allow_plugins, refused
from tdterm.core.runs import plugin_modules
from tdterm.results.selection import parse_where, select_runs

__all__ = [
    "AllowPlugins",
    "DB_HELP",
    "Db",
    "GridName",
    "UsageError",
    "Where",
    "check_out",
    "consent_to_plugins",
    "fail",
    "open_store",
    "parse_sets",
    "printable",
    "replacing",
    "selected_records",
    "stdout_for_results",
    "store_errors",
    "upgrade_store",
]


class UsageError(Exception):
    """Bad input from the user: reported as one line, exit code 2."""


def fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


def check_out(path: Path | None, option: str = "--out") -> Path | None:
    """An --out file that can be written: not a folder, not a symbolic link (tdterm never
    writes through one), in a folder that exists."""
    if path is None:
        return None
    if path.is_symlink():
        raise fail(f"{option} {str(path)!r} is a symbolic link: tdterm does not write through one")
    if path.is_dir():
        raise fail(f"--out {str(path)!r} is a folder; give a file name")
    parent = path.parent
    if not parent.is_dir():
        raise fail(f"--out {str(path)!r}: the folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise fail(f"--out {str(path)!r} cannot be written (permission denied)")
    return path


@contextlib.contextmanager
def replacing(path: Path):
    """Write an output file whole or not at all: yields a temporary path in the same folder
    with the same suffix (what pandas, matplotlib and imageio read the format from), renamed
    over ``path`` when the block ends without error; says so when a file was replaced."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    existed = path.exists()
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    if existed:
        typer.echo(f"replaced {path}", err=True)


def parse_sets(pairs: list[str] | None) -> dict:
    overrides = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise UsageError(f"--set expects field=value, got {pair!r}")
        key, value = pair.split("=", 1)
        overrides[key.strip()] = value.strip()
    return overrides


def stdout_for_results():
    """A handle on the real stdout, with fd 1 sent to stderr from now on.

    pybullet's C library writes to file descriptor 1 when it loads; results must not mix
    with that, so machine-readable output goes through a duplicate of the original fd 1.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    return os.fdopen(saved, "w")


DB_HELP = (
    "Results database: a path (SQLite) or an SQLAlchemy URL. Keep a PostgreSQL password "
    "out of it (and out of shell history) with PGPASSWORD or ~/.pgpass."
)


Db = Annotated[str, typer.Option("--db", envvar="TDTERM_DB", help=DB_HELP)]


def database_errors(command):
    """``command`` with a database the driver cannot read (a damaged page, a file that is not
    one) said in one line, exit 2, instead of a traceback: every command is registered
    through this. Only the database driver's own errors are caught."""

    @functools.wraps(command)
    def wrapped(*args, **kwargs):
        from sqlalchemy.exc import DatabaseError as DriverError

        try:
            return command(*args, **kwargs)
        except (DriverError, sqlite3.DatabaseError) as exc:
            from tdterm.results.store import redact  # noqa: PLC0415  (loads sqlalchemy on first use)

            cause = getattr(exc, "orig", None) or exc
            first = str(cause).splitlines()[0] if str(cause) else type(cause).__name__
            raise fail(redact(f"cannot read the database: {type(cause).__name__}: {first}"))

    return wrapped


@contextlib.contextmanager
def store_errors(db: str):
    """DatabaseError and the driver's own errors (OperationalError ...) as one line, exit 2,
    never with a password."""
    from tdterm.results.store import DatabaseError, redact  # noqa: PLC0415  (loads sqlalchemy on first use)

    try:
        yield
    except DatabaseError as exc:
        raise fail(redact(str(exc), db))
    except typer.Exit:
        raise
    except Exception as exc:
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise fail(redact(f"cannot use the database {db!r}: {type(exc).__name__}: {first}", db))


def open_store(db: str, *, must_exist: bool, allow_empty: bool = True, writable: bool = False):
    """Open a results database and check its schema; nothing is written."""
    from tdterm.results.store import Store  # noqa: PLC0415  (loads sqlalchemy on first use)

    with store_errors(db):
        store = Store(db, must_exist=must_exist, writable=writable)
        # A writing command migrates an older schema (later, in upgrade_store); reads refuse it.
        current = store.check_schema(allow_empty=writable or allow_empty)
        if writable and not allow_empty and current is None:
            store.check_schema(allow_empty=False)
    return store


def upgrade_store(store, db: str) -> None:
    """Bring the schema to this code's (the first write of ``run`` and ``resume``)."""
    with store_errors(db):
        store.upgrade()


Where = Annotated[
    list[str] | None,
    typer.Option(
        "--where",
        help="Only runs with KEY=VALUE (repeatable): lam, truncation, episodes, max_steps, test_episodes, "
        "config (hash prefix), algorithm, handler, task, sign, seed, or a hyperparameter (hidden, sac.hidden).",
    ),
]
GridName = Annotated[str | None, typer.Option("--grid", help="Only the runs of the grid of this name.")]


def selected_records(store, where: list[str] | None, grid: str | None, **options) -> list:
    """The store's run records picked by ``--where`` and ``--grid`` (one line, exit 2, on a
    key or grid that is not there), their names made printable."""

    records = [
        {k: printable(v) if isinstance(v, str) else [printable(x) for x in v] if k == "grids" else v
         for k, v in r.items()}
        for r in store.run_records(**options)
    ]  # fmt: skip
    for line in getattr(store, "malformed", []):
        typer.echo(f"warning: {printable(line)}", err=True)
    try:
        return select_runs(records, parse_where(where), grid)
    except ValueError as exc:
        raise fail(str(exc))


_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def printable(text):
    """``text`` with control characters (a terminal's escape sequences among them) written as
    ``\\xNN``: a name or error stored in a database never reaches the terminal raw."""
    if not isinstance(text, str):
        return text
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", text)


AllowPlugins = Annotated[
    list[str] | None,
    typer.Option(
        "--allow-plugins",
        help="Handler and task modules that the database's runs name and that you consent to import (comma-separated "
        "or repeated): importing a module runs its code, so tdterm imports none a database names without this.",
    ),
]


def consent_to_plugins(allow: list[str] | None, configs, ids=None) -> None:
    """Allow the modules named on the command line; refuse, with one line and exit 2, a run
    configuration among ``configs`` that names modules not allowed (a spec's own modules were
    allowed when it was read), or whose module lists are malformed (``ids``: the runs'
    ids, to name the one). Every configuration a command will build a run from must pass
    here: the runs it was asked for and the ones trained with them (a seed group)."""

    allow_plugins([name for item in allow or [] for name in item.split(",")])
    asked: dict = {}
    for i, config in enumerate(configs):
        if not isinstance(config, dict):
            continue  # not a configuration at all: nothing in it is read as a module; its run is refused
        try:
            names = plugin_modules(config)
        except ValueError as exc:  # (PluginError is one)
            who = f"run {ids[i]}" if ids is not None else "a stored run"
            raise fail(f"{who}: its stored configuration is malformed ({exc}); nothing was imported")
        for module in names:
            asked[module] = None
    denied = refused(asked)
    if denied:
        raise fail(
            f"the database's runs name modules to import ({', '.join(denied)}): tdterm imports code a "
            f"database names only with your consent: add --allow-plugins {','.join(denied)}"
        )
