"""The results database: engine set-up, migrations and the few queries tdterm needs.

Only the grid driver writes; workers hand results back to it. SQLite is the default and is
opened with WAL, ``synchronous=FULL``, a busy timeout and foreign keys on; any SQLAlchemy URL
(PostgreSQL included) works too.
"""

from __future__ import annotations

import math
import os
import socket
import stat
import sys
import time
import uuid
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Callable, Iterable, Optional, TypeVar

from sqlalchemy import case, create_engine, event, func, insert, select, tuple_, update
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session

from .models import MAX_GRID_NAME, MAX_NAME, MAX_SEED, STATUSES, Base, Grid, GridRun, Run
from .secrets import redact, strip_password

T = TypeVar("T")

__all__ = ["Base", "DatabaseError", "Grid", "GridRun", "MAX_GRID_NAME", "MAX_NAME", "MAX_SEED",
           "RECORD_COLUMNS", "Run", "STATUSES", "Store", "database_url", "redact", "strip_password", "utcnow"]

MIGRATIONS = Path(__file__).resolve().parents[2] / "migrations"
SQLITE_HEADER = b"SQLite format 3\x00"
# What `report` and `export` read of each run.
RECORD_COLUMNS = ["id", "algorithm", "handler", "task", "reward_sign", "seed", "status", "test_median",
                  "episodes", "env_steps", "train_seconds", "attempts", "episodes_budget", "max_steps",
                  "test_episodes", "config_hash", "code_version", "diverged_episode"]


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
# Runs a grid inserts per transaction: each holds the write lock for milliseconds.
INSERT_CHUNK = 500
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
    return getattr(orig, "sqlstate", None) in _RETRYABLE_SQLSTATES or \
        getattr(orig, "pgcode", None) in _RETRYABLE_SQLSTATES


def _sqlite_path(url: str) -> Optional[Path]:
    try:
        u = make_url(url)
    except Exception:
        raise DatabaseError(redact(f"not a database path or SQLAlchemy URL: {url!r}", url)) from None
    if u.get_backend_name() != "sqlite":
        return None
    if not u.database or u.database == ":memory:" or u.query.get("mode") == "memory":
        raise DatabaseError("an in-memory database would lose every result when tdterm exits: give a file path")
    return Path(u.database)


def _on_connect_sqlite(dbapi_connection, _record, *, writer: bool) -> None:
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
    from alembic.config import Config

    if not (MIGRATIONS / "env.py").exists():
        raise DatabaseError(f"the migrations folder is missing ({MIGRATIONS}); install tdterm "
                            "from its source tree (pip install -e .)")
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["connection"] = connection
    return config


def _revisions() -> dict[str, Optional[str]]:
    """revision -> down_revision of the migrations shipped with this code (read from their
    files: read-only commands never import Alembic)."""
    import re

    rev = re.compile(r"^revision\s*=\s*['\"]([^'\"]+)['\"]", re.M)
    down = re.compile(r"^down_revision\s*=\s*(?:['\"]([^'\"]+)['\"]|None)", re.M)
    out: dict[str, Optional[str]] = {}
    for path in (MIGRATIONS / "versions").glob("*.py"):
        text = path.read_text()
        r, d = rev.search(text), down.search(text)
        if r:
            out[r.group(1)] = d.group(1) if d else None
    return out


def known_revisions() -> set[str]:
    """The revisions of the migrations shipped with this code."""
    return set(_revisions())


def head_revision() -> str:
    """The newest revision: the one no other migration builds on."""
    graph = _revisions()
    heads = set(graph) - {d for d in graph.values() if d}
    if len(heads) != 1:
        raise DatabaseError(f"the shipped migrations have {len(heads)} heads: {sorted(heads)}")
    return heads.pop()


class Store:
    """A results database. ``must_exist`` refuses to create a missing SQLite file; ``writable``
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
                raise DatabaseError(f"the folder of {str(path)!r} is read-only: SQLite keeps its "
                                    "write-ahead log beside the database")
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
            self.engine: Engine = create_engine(self.url, **kwargs)
            self.write_engine: Engine = create_engine(self.url, **kwargs) if self.is_sqlite else self.engine
        except Exception as exc:  # bad URL, missing driver
            raise DatabaseError(redact(f"cannot open database {self.display_url!r}: {exc}", db)) from None
        if self.is_sqlite:
            for engine, begin in ((self.engine, "BEGIN"), (self.write_engine, "BEGIN IMMEDIATE")):
                writer = engine is self.write_engine
                event.listen(engine, "connect",
                             lambda c, r, writer=writer: _on_connect_sqlite(c, r, writer=writer))
                event.listen(engine, "begin", lambda conn, begin=begin: conn.exec_driver_sql(begin))

    # -- schema --------------------------------------------------------------------------
    def current_revision(self) -> Optional[str]:
        """The schema revision stored in the database (None: no tdterm schema yet).

        Read with a plain query rather than through Alembic, so read-only commands stay quick."""
        from sqlalchemy import inspect, text

        if self.path is not None and not self.path.exists():
            return None  # connecting would create the file: a check must not
        try:
            with self.engine.connect() as conn:
                if not inspect(conn).has_table("alembic_version"):
                    return None
                return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
        except Exception as exc:
            raise DatabaseError(redact(f"cannot read database {self.display_url!r}: {exc.__class__.__name__}: "
                                       f"{str(exc).splitlines()[0]}")) from None

    def check_schema(self, *, allow_empty: bool = True) -> Optional[str]:
        """Refuse a schema newer than this code (or, with ``allow_empty=False``, none at all)."""
        current = self.current_revision()
        known = known_revisions()
        if current is not None and current not in known:
            raise DatabaseError(f"the database schema ({current}) is newer than this tdterm "
                                f"(which knows {', '.join(sorted(known))}): upgrade tdterm")
        if current is None and not allow_empty:
            raise DatabaseError(f"{self.display_url!r} holds no tdterm results (run 'tdterm db upgrade' or 'tdterm run')")
        if current is not None and not allow_empty and current != head_revision():
            raise DatabaseError(f"the database schema ({current}) is older than this tdterm's ({head_revision()}): "
                                f"run 'tdterm db upgrade --db {self.display_url}' (keeps every result)")
        return current

    def upgrade(self) -> str:
        from alembic import command

        if self.check_schema() == head_revision():
            return head_revision()  # nothing to do: no write, no lock taken
        with self.write_engine.begin() as conn:
            command.upgrade(_alembic_config(conn), "head")
        return head_revision()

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
                    sys.stderr.write(f"tdterm: the database {self.display_url} is busy (another process is "
                                     "writing); waiting for it\n")
                    said = True
            time.sleep(delay)
            delay = min(delay * 2, 2.0)

    # -- grids and runs ------------------------------------------------------------------
    def _insert_ignore(self, table):
        """INSERT ... ON CONFLICT DO NOTHING on SQLite and PostgreSQL (plain INSERT elsewhere)."""
        name = self.write_engine.dialect.name
        if name == "sqlite":
            from sqlalchemy.dialects.sqlite import insert as dialect_insert
        elif name == "postgresql":
            from sqlalchemy.dialects.postgresql import insert as dialect_insert
        else:
            return insert(table)
        return dialect_insert(table).on_conflict_do_nothing()

    def add_grid(self, spec, *, code_version: str) -> tuple[int, int]:
        """Store a grid and its runs; runs already present (same key) are linked, not duplicated.
        Returns (grid id, number of runs new to the database).

        Idempotent under concurrency: two drivers adding overlapping grids at once each link
        the shared runs (insert-or-ignore on the run key). Runs go in chunks of
        ``INSERT_CHUNK``, each its own short transaction, so a large grid never holds the
        write lock for long; a grid cut off half-way is completed by adding it again."""
        from ..grid import run_key

        key_columns = (Run.algorithm, Run.handler, Run.task, Run.reward_sign, Run.seed, Run.config_hash)
        rows = []
        for config in spec.runs():
            algorithm, handler, task, sign, seed, digest = run_key(config)
            rows.append(dict(algorithm=algorithm, handler=handler, task=task, reward_sign=sign, seed=seed,
                             config_hash=digest, episodes_budget=config.episodes, max_steps=config.max_steps,
                             test_episodes=config.test_episodes, config=config.to_dict(),
                             hyperparameters=config.hyperparameters(), status="pending", attempts=0))
        grid_id = self._write(lambda s: s.execute(insert(Grid).values(
            name=spec.name, spec=spec.to_dict(), code_version=code_version, created_at=utcnow())
            .returning(Grid.id)).scalar_one())
        new = 0
        for start in range(0, len(rows), INSERT_CHUNK):
            chunk = rows[start:start + INSERT_CHUNK]
            keys = [tuple(r[c.key] for c in key_columns) for r in chunk]

            def link(s: Session, chunk=chunk, keys=keys) -> int:
                # RETURNING gives the rows this statement inserted, not those a concurrent
                # driver inserted meanwhile (ON CONFLICT DO NOTHING skips those).
                inserted = s.execute(self._insert_ignore(Run).values(chunk).returning(Run.id)).scalars().all()
                ids = s.scalars(select(Run.id).where(tuple_(*key_columns).in_(keys))).all()
                s.execute(self._insert_ignore(GridRun).values([{"grid_id": grid_id, "run_id": i} for i in ids]))
                return len(inserted)

            new += self._write(link)
        return grid_id, new

    def _claimed_values(self, host: str, pid: int) -> dict:
        now = utcnow()
        return dict(status="running", host=host, pid=pid, attempts=Run.attempts + 1, heartbeat_at=now,
                    started_at=now, progress_episodes=0, error_tail=None, claim_token=uuid.uuid4().hex)

    @staticmethod
    def _claimable(max_attempts: int):
        return (Run.status == "pending", Run.attempts < max_attempts)

    def claim(self, *, host: str, pid: int, max_attempts: int) -> Optional[Run]:
        """Atomically move one pending run to running for this driver (None if none is left).

        One UPDATE statement picks and takes the run, so two drivers on one database never
        take the same grid point. The run's new ``claim_token`` is what this driver's later
        changes of the row must present."""
        while True:
            pick = (select(Run.id).where(*self._claimable(max_attempts))
                    .order_by(Run.id).limit(1).scalar_subquery())

            def take(s: Session):
                claimed = s.execute(
                    update(Run).where(Run.id == pick, Run.status == "pending")
                    .values(**self._claimed_values(host, pid)).returning(Run.id)).scalar()
                if claimed is not None:
                    return s.get(Run, claimed)
                left = s.scalar(select(func.count()).select_from(Run).where(*self._claimable(max_attempts)))
                return None if not left else False

            run = self._write(take)
            if run is not False:
                return run
            # Another driver took that run between the pick and the write: try the next one.

    def claim_companions(self, run: Run, *, host: str, pid: int, max_attempts: int, limit: int) -> list[Run]:
        """Take up to ``limit`` more pending runs of ``run``'s grid cell (same algorithm,
        handler, task, sign and config hash; other seeds), to train with it in one process."""
        if limit < 1:
            return []
        pick = (select(Run.id).where(
            *self._claimable(max_attempts), Run.algorithm == run.algorithm,
            Run.handler == run.handler, Run.task == run.task, Run.reward_sign == run.reward_sign,
            Run.config_hash == run.config_hash, Run.id != run.id).order_by(Run.id).limit(limit))

        def take(s: Session) -> list[Run]:
            ids = s.execute(
                update(Run).where(Run.id.in_(pick.scalar_subquery()), Run.status == "pending")
                .values(**self._claimed_values(host, pid)).returning(Run.id)).scalars().all()
            return [s.get(Run, i) for i in sorted(ids)]

        return self._write(take)

    def finish(self, run_id: int, result: dict) -> bool:
        """Store a result; idempotent: a run that executed twice is stored once. (Results are
        deterministic, so a result from a claim that was taken back is still the run's.)"""
        values = dict(
            status="done", finished_at=utcnow(), heartbeat_at=utcnow(),
            code_version=result["code_version"], test_median=result["test_median"],
            test_returns=result["test_returns"], learning_curve=result["learning_curve"],
            episodes=result["episodes"], env_steps=result["env_steps"],
            train_seconds=result["train_seconds"], progress_episodes=result["episodes"],
            diverged_episode=result.get("diverged_episode"),
            diverged_reason=result.get("diverged_reason"),
            resumed_from_episode=result.get("resumed_from_episode"),
            seed_group=result.get("seed_group"), error_tail=None, pid=None, claim_token=None)
        return self._write(lambda s: s.execute(
            update(Run).where(Run.id == run_id, Run.status != "done").values(**values)).rowcount) == 1

    def fail(self, run_id: int, error_tail: str, *, max_attempts: int, token: Optional[str] = None,
             retryable: bool = True) -> str:
        """Record a failure of this driver's claim ``token``: the run goes back to pending
        while attempts are left and the error may pass (``retryable``), else it is failed.
        One conditional UPDATE: a run since finished, or claimed again by another driver, is
        left as it is. Returns the run's status afterwards."""
        conditions = [Run.id == run_id, Run.status == "running"]
        if token is not None:
            conditions.append(Run.claim_token == token)
        if retryable:
            status = case((Run.attempts < max_attempts, "pending"), else_="failed")
        else:
            status = "failed"

        def record(s: Session) -> str:
            changed = s.execute(update(Run).where(*conditions).values(
                status=status, error_tail=error_tail[-4000:], finished_at=utcnow(), pid=None,
                claim_token=None).returning(Run.status)).scalar()
            return changed if changed is not None else (s.scalar(select(Run.status).where(Run.id == run_id)) or "gone")

        return self._write(record)

    def release(self, claims: Iterable[tuple[int, Optional[str]]]) -> None:
        """Runs interrupted on purpose (Ctrl-C, a failed launch) go back to pending; the
        attempt is not counted. ``claims``: (run id, claim token)."""
        claims = list(claims)
        if not claims:
            return

        def give_back(s: Session) -> None:
            for run_id, token in claims:
                conditions = [Run.id == run_id, Run.status == "running"]
                if token is not None:
                    conditions.append(Run.claim_token == token)
                s.execute(update(Run).where(*conditions).values(
                    status="pending", pid=None, claim_token=None, attempts=self._uncount()))

        self._write(give_back)

    def _uncount(self):
        """attempts - 1, not below 0: an interrupted attempt is not a failed one."""
        return case((Run.attempts > 0, Run.attempts - 1), else_=0)

    def heartbeat(self, progress: dict[int, int], tokens: Optional[dict[int, str]] = None) -> None:
        if not progress:
            return
        now = utcnow()
        tokens = tokens or {}

        def beat(s: Session) -> None:
            for run_id, episodes in progress.items():
                conditions = [Run.id == run_id, Run.status == "running"]
                if run_id in tokens:
                    conditions.append(Run.claim_token == tokens[run_id])
                s.execute(update(Run).where(*conditions).values(heartbeat_at=now, progress_episodes=episodes))

        self._write(beat)

    def recover_stale(self, *, stale_after: float) -> list[int]:
        """Running rows whose driver is gone (pid dead on this host) or whose heartbeat is
        older than ``stale_after`` seconds go back to pending, their interrupted attempt not
        counted. Each row is taken back by one UPDATE conditional on the claim read, so a row
        that a live driver finishes meanwhile stays done."""
        if not (isinstance(stale_after, (int, float)) and math.isfinite(stale_after) and stale_after > 0):
            raise ValueError(f"stale_after must be a positive number of seconds, got {stale_after!r}")
        host = socket.gethostname()
        cutoff = utcnow() - timedelta(seconds=stale_after)
        with self.session() as s:
            candidates = s.execute(select(Run.id, Run.host, Run.pid, Run.heartbeat_at, Run.claim_token)
                                   .where(Run.status == "running").order_by(Run.id)).all()
        stale = []
        for run_id, run_host, pid, heartbeat_at, token in candidates:
            dead = run_host == host and pid is not None and not _pid_alive(pid)
            if dead or heartbeat_at is None or heartbeat_at < cutoff:
                stale.append((run_id, token, pid, heartbeat_at,
                              ("driver gone" if dead else "heartbeat stale") + f" (host {run_host}, pid {pid})"))
        if not stale:
            return []

        def take_back(s: Session) -> list[int]:
            recovered = []
            for run_id, token, pid, heartbeat_at, why in stale:
                same_claim = Run.claim_token == token if token is not None else Run.claim_token.is_(None)
                same_beat = Run.heartbeat_at == heartbeat_at if heartbeat_at is not None else Run.heartbeat_at.is_(None)
                changed = s.execute(update(Run).where(
                    Run.id == run_id, Run.status == "running", same_claim, same_beat,
                    Run.pid == pid if pid is not None else Run.pid.is_(None)).values(
                    status="pending", pid=None, claim_token=None, attempts=self._uncount(),
                    error_tail=f"{why}; back to pending (the interrupted attempt is not counted)")).rowcount
                if changed:
                    recovered.append(run_id)
            return recovered

        return self._write(take_back)

    def retry_failed(self, *, max_attempts: int) -> int:
        return self._write(lambda s: s.execute(update(Run).where(Run.status == "failed", Run.attempts < max_attempts)
                                               .values(status="pending")).rowcount)

    def claim_possible(self, *, max_attempts: int) -> bool:
        with self.session() as s:
            return bool(s.scalar(select(func.count()).select_from(Run).where(*self._claimable(max_attempts))))

    def stranded(self, *, max_attempts: int) -> int:
        """Pending runs that no claim will take: their attempts are used up."""
        with self.session() as s:
            return int(s.scalar(select(func.count()).select_from(Run).where(
                Run.status == "pending", Run.attempts >= max_attempts)) or 0)

    def counts(self) -> dict[str, int]:
        with self.session() as s:
            rows = dict(s.execute(select(Run.status, func.count()).group_by(Run.status)).all())
        return {status: int(rows.get(status, 0)) for status in STATUSES}

    def failures(self) -> list[Run]:
        with self.session() as s:
            return list(s.scalars(select(Run).where(Run.status == "failed").order_by(Run.id)))

    def runs(self) -> list[Run]:
        with self.session() as s:
            return list(s.scalars(select(Run).order_by(Run.id)))

    def run_records(self) -> list[dict]:
        """One dict per run (the keys of :data:`RECORD_COLUMNS`), in id order."""
        with self.session() as s:
            rows = s.execute(select(*[getattr(Run, c) for c in RECORD_COLUMNS]).order_by(Run.id)).all()
        return [dict(zip(RECORD_COLUMNS, row)) for row in rows]

    def runs_frame(self):
        """One row per run, as a pandas DataFrame (pandas is imported here only)."""
        import pandas as pd

        return pd.DataFrame(self.run_records(), columns=RECORD_COLUMNS)


    def curves_frame(self):
        """algorithm, handler, task, reward_sign, seed, learning_curve of every done run."""
        import pandas as pd

        columns = ["algorithm", "handler", "task", "reward_sign", "seed", "learning_curve"]
        with self.session() as s:
            rows = s.execute(select(*[getattr(Run, c) for c in columns])
                             .where(Run.status == "done").order_by(Run.id)).all()
        return pd.DataFrame(rows, columns=columns)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie still answers kill(0); treat it as gone.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True
