"""The database itself: URLs, engines and their pragmas, the migrations' revisions, and
transactions retried while another writer holds the lock. :class:`Database` is the base of
:class:`tdterm.results.store.Store`."""

from __future__ import annotations

import hashlib
import os
import re
import socket
import sqlite3
import stat
import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeVar, cast
from urllib.parse import quote

from sqlalchemy import create_engine, event, inspect, text
from sqlalchemy.engine import CursorResult, Engine, make_url
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session

from tdterm.results.store.secrets import redact, strip_password

T = TypeVar("T")

__all__ = [
    "Database",
    "DatabaseError",
    "READABLE_FROM",
    "database_url",
    "head_revision",
    "known_revisions",
    "readable_revisions",
    "updated",
    "utcnow",
]

MIGRATIONS = Path(__file__).resolve().parent / "migrations"  # in the package: a wheel carries them
SQLITE_HEADER = b"SQLite format 3\x00"


class DatabaseError(RuntimeError):
    """The database cannot be used as asked; the message says why in one line."""


def utcnow() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)


# How long SQLite waits for another writer's lock before a statement gives up (then the
# store's own retry loop waits on: see Store._write). TDTERM_SQLITE_BUSY_MS sets it (tests).
BUSY_TIMEOUT_MS = int(os.environ.get("TDTERM_SQLITE_BUSY_MS", "30000"))
# How long a write keeps retrying a busy database before it gives up (a concurrent writer
# adding a 24,000-run grid held the lock for 51 s before inserts were batched).
LOCK_WAIT_SECONDS = float(os.environ.get("TDTERM_LOCK_WAIT_SECONDS", "3600"))
# SQLSTATEs of PostgreSQL errors that a retry of the whole transaction resolves.
_RETRYABLE_SQLSTATES = {"40001", "40P01", "55P03"}  # serialization failure, deadlock, lock not available


def database_url(db: str) -> str:
    """A path or an SQLAlchemy URL -> an SQLAlchemy URL."""
    if not isinstance(db, str) or not db.strip():
        raise DatabaseError("--db is empty: give a file path or an SQLAlchemy URL")
    return db if "://" in db else f"sqlite:///{db}"


def _is_busy(exc: BaseException) -> bool:
    """A lock held by another writer (SQLite) or a conflict a retry resolves (PostgreSQL)."""
    orig = getattr(exc, "orig", exc)
    text = str(orig).lower()
    if "database is locked" in text or "database is busy" in text or "database table is locked" in text:
        return True
    return (
        getattr(orig, "sqlstate", None) in _RETRYABLE_SQLSTATES or getattr(orig, "pgcode", None) in _RETRYABLE_SQLSTATES
    )


def _sqlite_path(url: str) -> Path | None:
    try:
        u = make_url(url)
    except Exception:
        raise DatabaseError(redact(f"not a database path or SQLAlchemy URL: {url!r}", url)) from None
    if u.get_backend_name() != "sqlite":
        return None
    if not u.database or u.database == ":memory:" or u.query.get("mode") == "memory":
        raise DatabaseError("an in-memory database would lose every result when tdterm exits: give a file path")
    return Path(u.database)


def _connect_read_only(path: Path):
    """A connection of a command that only reads: ``mode=ro``, so that it can change nothing,
    and ``immutable=1`` where the file is in WAL mode and has no ``-wal`` beside it (no other
    connection is open: SQLite would otherwise create ``-wal`` and ``-shm`` files, which a
    reader cannot remove, beside a database it only read)."""

    uri = f"file:{quote(str(path.resolve()))}?mode=ro"
    try:
        with open(path, "rb") as f:
            wal_mode = f.read(20)[18:20] == b"\x02\x02"  # the header's write and read versions
    except OSError:
        wal_mode = False
    if wal_mode and not Path(f"{path}-wal").exists():
        uri += "&immutable=1"
    return sqlite3.connect(uri, uri=True, timeout=BUSY_TIMEOUT_MS / 1000, check_same_thread=False)


def _on_connect_sqlite(dbapi_connection, _record, *, writer: bool, private: Path | None = None) -> None:
    if private is not None and private.exists() and private.stat().st_size == 0:
        os.chmod(private, 0o600)  # the file this connection just made, before it holds anything
    # tdterm issues BEGIN itself (below), so that writers can take the write lock up front.
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    cursor.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
    cursor.execute("PRAGMA foreign_keys = ON")
    if writer:
        # WAL persists in the file; readers leave the file's journal mode as they find it,
        # so a read-only command never changes a database (experiments.db.example included).
        cursor.execute("PRAGMA journal_mode = WAL")
        cursor.execute("PRAGMA synchronous = FULL")
    cursor.close()


def _alembic_config(connection):
    from alembic.config import Config  # noqa: PLC0415  (alembic loads on first use)

    if not (MIGRATIONS / "env.py").exists():
        raise DatabaseError(
            f"the migrations folder is missing ({MIGRATIONS}): this tdterm was installed without its data files; "
            "reinstall it (pip install tdterm, or pip install -e . from its source tree)"
        )
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["connection"] = connection
    return config


def _revisions() -> dict[str, str | None]:
    """revision -> down_revision of the migrations shipped with this code (read from their
    files: read-only commands never import Alembic)."""

    rev = re.compile(r"^revision\s*=\s*['\"]([^'\"]+)['\"]", re.M)
    down = re.compile(r"^down_revision\s*=\s*(?:['\"]([^'\"]+)['\"]|None)", re.M)
    out: dict[str, str | None] = {}
    for path in (MIGRATIONS / "versions").glob("*.py"):
        text = path.read_text()
        r, d = rev.search(text), down.search(text)
        if r:
            out[r.group(1)] = d.group(1) if d else None
    return out


def known_revisions() -> set[str]:
    """The revisions of the migrations shipped with this code."""
    return set(_revisions())


# The oldest schema whose runs and policies tables are this code's: reads (report, status,
# export, evaluate, verify) take a database from it on as it is. 0005 added only the keys table,
# which only a driver reads (and a driver's first write upgrades to it).
READABLE_FROM = "0004"


def readable_revisions() -> set[str]:
    """The revisions a read-only command takes as they are: :data:`READABLE_FROM` to the head."""
    graph = _revisions()
    chain: set[str] = set()
    revision: str | None = head_revision()
    while revision is not None:
        chain.add(revision)
        if revision == READABLE_FROM:
            return chain
        revision = graph.get(revision)
    return {head_revision()}


def head_revision() -> str:
    """The newest revision: the one no other migration builds on."""
    graph = _revisions()
    heads = set(graph) - {d for d in graph.values() if d}
    if len(heads) != 1:
        raise DatabaseError(f"the shipped migrations have {len(heads)} heads: {sorted(heads)}")
    return heads.pop()


class Database:
    """A results database's connection. ``must_exist`` refuses to create a missing SQLite file; ``writable``
    refuses an SQLite file (or folder) this process cannot write, before anything is changed.

    Every write is one short transaction, retried while another writer holds the database
    (up to ``LOCK_WAIT_SECONDS``); every change of a run's state is one conditional UPDATE,
    so concurrent drivers never overwrite each other's transitions."""

    def __init__(self, db: str, *, must_exist: bool = False, writable: bool = False):
        self.url = database_url(db)
        # For messages: never print a password (in the user info, in the query, or in a URL
        # SQLAlchemy cannot parse).
        self.display_url = redact(self.url, db)
        path = _sqlite_path(self.url)
        if path is not None:
            if path.exists():
                mode = path.stat().st_mode
                if stat.S_ISDIR(mode):
                    raise DatabaseError(f"{str(path)!r} is a directory, not a database")
                if not stat.S_ISREG(mode):  # a FIFO or device would block or stream forever
                    raise DatabaseError(f"{str(path)!r} is not a regular file, so not a database")
                try:
                    with open(path, "rb") as f:
                        header = f.read(16)
                except OSError as exc:
                    raise DatabaseError(f"cannot read {str(path)!r}: {exc.strerror}") from None
                if header and header != SQLITE_HEADER:
                    raise DatabaseError(f"{str(path)!r} is not an SQLite database")
                if writable and not os.access(path, os.W_OK):
                    raise DatabaseError(f"the database {str(path)!r} is read-only: this command writes to it")
            elif must_exist:
                raise DatabaseError(f"no database at {str(path)!r}")
            elif not path.parent.exists():
                raise DatabaseError(f"the folder of {str(path)!r} does not exist")
            # SQLite writes its -wal and -shm files beside the database.
            if writable and not os.access(path.parent, os.W_OK | os.X_OK):
                raise DatabaseError(
                    f"the folder of {str(path)!r} is read-only: SQLite keeps its write-ahead log beside the database"
                )
        try:
            parsed = make_url(self.url)
        except Exception:
            raise DatabaseError(redact(f"not a database path or SQLAlchemy URL: {db!r}", db)) from None
        self.is_sqlite = parsed.get_backend_name() == "sqlite"
        self.path = path
        # A command to print for continuing: runnable as printed (quoted, and without the
        # password, which then comes from PGPASSWORD or ~/.pgpass).
        self.hint_url = strip_password(db) if "://" in db else db
        self.hint_needs_password = self.hint_url != db
        kwargs = {"connect_args": {"timeout": BUSY_TIMEOUT_MS / 1000}} if self.is_sqlite else {"pool_pre_ping": True}
        try:
            # Reads and writes use separate engines on SQLite: a write transaction starts with
            # BEGIN IMMEDIATE (it waits for the write lock, never fails half-way with "database
            # is locked"), while readers in WAL mode never wait for writers.
            read_kwargs = dict(kwargs)
            if path is not None and not writable:
                read_kwargs["creator"] = lambda: _connect_read_only(path)
            self.engine: Engine = create_engine(self.url, **read_kwargs)
            self.write_engine: Engine = create_engine(self.url, **kwargs) if self.is_sqlite else self.engine
        except Exception as exc:  # bad URL, missing driver
            raise DatabaseError(redact(f"cannot open database {self.display_url!r}: {exc}", db)) from None
        if self.is_sqlite:
            # A database this process creates is its maker's alone (0600; SQLite gives its -wal
            # and -shm files the database's mode): it holds its results' secret.
            new = path is not None and not path.exists()
            for engine, begin in ((self.engine, "BEGIN"), (self.write_engine, "BEGIN IMMEDIATE")):
                writer = engine is self.write_engine
                event.listen(engine, "connect", lambda c, r, writer=writer, new=new: _on_connect_sqlite(
                    c, r, writer=writer, private=path if new else None))  # fmt: skip
                event.listen(engine, "begin", lambda conn, begin=begin: conn.exec_driver_sql(begin))

    # -- schema --------------------------------------------------------------------------
    def current_revision(self) -> str | None:
        """The schema revision stored in the database (None: no tdterm schema yet).

        Read with a plain query rather than through Alembic, so read-only commands stay quick."""

        if self.path is not None and not self.path.exists():
            return None  # connecting would create the file: a check must not
        try:
            with self.engine.connect() as conn:
                if not inspect(conn).has_table("alembic_version"):
                    return None
                return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
        except Exception as exc:
            raise DatabaseError(
                redact(
                    f"cannot read database {self.display_url!r}: {exc.__class__.__name__}: {str(exc).splitlines()[0]}"
                )
            ) from None

    def check_schema(self, *, allow_empty: bool = True) -> str | None:
        """Refuse a schema newer than this code; with ``allow_empty=False`` (reads), none at all
        or one older than reads can take (:func:`readable_revisions`)."""
        current = self.current_revision()
        known = known_revisions()
        if current is not None and current not in known:
            raise DatabaseError(
                f"the database schema ({current}) is newer than this tdterm "
                f"(which knows {', '.join(sorted(known))}): upgrade tdterm"
            )
        if current is None and not allow_empty:
            raise DatabaseError(
                f"{self.display_url!r} holds no tdterm results (run 'tdterm db upgrade' or 'tdterm run')"
            )
        if current is not None and not allow_empty and current not in readable_revisions():
            raise DatabaseError(
                f"the database schema ({current}) is older than this tdterm's ({head_revision()}): "
                f"run 'tdterm db upgrade --db {self.display_url}' (keeps every result)"
            )
        return current

    def upgrade(self) -> str:
        from alembic import command  # noqa: PLC0415  (alembic loads on first use)

        if self.check_schema() == head_revision():
            return head_revision()  # nothing to do: no write, no lock taken
        with self.write_engine.begin() as conn:
            command.upgrade(_alembic_config(conn), "head")
        return head_revision()

    def vacuum(self) -> None:
        """Give freed pages back (SQLite: VACUUM, after a WAL checkpoint; PostgreSQL's
        autovacuum does this itself)."""
        if self.path is None:
            return

        self.dispose()  # no pooled connection of ours may hold the file
        con = sqlite3.connect(self.path, isolation_level=None, timeout=LOCK_WAIT_SECONDS)
        try:
            con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            con.execute("VACUUM")
            con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        finally:
            con.close()

    def place(self) -> str:
        """Where this database is, as a digest: an SQLite file's host, device and inode (a copy,
        a clone or a download is another file), a server database's URL without its
        password. What a result secret is bound to (:meth:`RunQueue.result_secret`)."""

        if self.path is not None:
            info = self.path.stat()
            where = f"sqlite {socket.gethostname()} {info.st_dev} {info.st_ino}"
        else:
            where = f"server {strip_password(self.url)}"
        return hashlib.sha256(where.encode()).hexdigest()

    def session(self) -> Session:
        """A session for reading."""
        return Session(self.engine, expire_on_commit=False)

    def writer(self) -> Session:
        """A session for writing (on SQLite its transaction takes the write lock at BEGIN)."""
        return Session(self.write_engine, expire_on_commit=False)

    def dispose(self) -> None:
        self.engine.dispose()
        self.write_engine.dispose()

    def _write(self, work: Callable[[Session], T]) -> T:
        """Run ``work`` in one write transaction; while another writer holds the database
        (SQLite's lock past the busy timeout, a PostgreSQL serialization conflict) the whole
        transaction is retried, for up to ``LOCK_WAIT_SECONDS``, saying so once on stderr."""
        deadline = time.monotonic() + LOCK_WAIT_SECONDS
        delay, said = 0.05, False
        while True:
            try:
                with self.writer() as s, s.begin():
                    return work(s)
            except (OperationalError, DBAPIError) as exc:
                if not _is_busy(exc) or time.monotonic() + delay > deadline:
                    raise
                if not said:
                    sys.stderr.write(
                        f"tdterm: the database {self.display_url} is busy (another process is "
                        "writing); waiting for it\n"
                    )
                    said = True
            time.sleep(delay)
            delay = min(delay * 2, 2.0)


def updated(session: Session, statement: Any) -> int:
    """Execute an UPDATE or DELETE in ``session``; how many rows it changed."""
    return cast(CursorResult, session.execute(statement)).rowcount
