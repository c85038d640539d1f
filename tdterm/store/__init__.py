"""The results database: engine set-up, migrations and the few queries tdterm needs.

Only the grid driver writes; workers hand results back to it. SQLite is the default and is
opened with WAL, ``synchronous=FULL``, a busy timeout and foreign keys on; any SQLAlchemy URL
(PostgreSQL included) works too.
"""

from __future__ import annotations

import os
import socket
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Iterable, Optional

from sqlalchemy import create_engine, event, func, select, update
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import Session

from .models import STATUSES, Base, Grid, GridRun, Run

__all__ = ["Base", "DatabaseError", "Grid", "GridRun", "RECORD_COLUMNS", "Run", "STATUSES", "Store",
           "database_url", "utcnow"]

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


def database_url(db: str) -> str:
    """A path or an SQLAlchemy URL -> an SQLAlchemy URL."""
    return db if "://" in db else f"sqlite:///{db}"


def _sqlite_path(url: str) -> Optional[Path]:
    try:
        u = make_url(url)
    except Exception:
        raise DatabaseError(f"not a database path or SQLAlchemy URL: {url!r}") from None
    if u.get_backend_name() != "sqlite" or not u.database or u.database == ":memory:":
        return None
    return Path(u.database)


def _on_connect_sqlite(dbapi_connection, _record, *, writer: bool) -> None:
    # tdterm issues BEGIN itself (below), so that writers can take the write lock up front.
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA busy_timeout = 30000")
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
    """A results database. ``must_exist`` refuses to create a missing SQLite file."""

    def __init__(self, db: str, *, must_exist: bool = False):
        self.url = database_url(db)
        path = _sqlite_path(self.url)
        if path is not None:
            if path.exists():
                if path.is_dir():
                    raise DatabaseError(f"{str(path)!r} is a directory, not a database")
                with open(path, "rb") as f:
                    header = f.read(16)
                if header and header != SQLITE_HEADER:
                    raise DatabaseError(f"{str(path)!r} is not an SQLite database")
            elif must_exist:
                raise DatabaseError(f"no database at {str(path)!r}")
            elif not path.parent.exists():
                raise DatabaseError(f"the folder of {str(path)!r} does not exist")
        try:
            parsed = make_url(self.url)
        except Exception:
            raise DatabaseError(f"not a database path or SQLAlchemy URL: {db!r}") from None
        self.is_sqlite = parsed.get_backend_name() == "sqlite"
        # For messages: never print a password.
        self.display_url = parsed.render_as_string(hide_password=True)
        self.path = path
        kwargs = {"connect_args": {"timeout": 30}} if self.is_sqlite else {"pool_pre_ping": True}
        try:
            # Reads and writes use separate engines on SQLite: a write transaction starts with
            # BEGIN IMMEDIATE (it waits for the write lock, never fails half-way with "database
            # is locked"), while readers in WAL mode never wait for writers.
            self.engine: Engine = create_engine(self.url, **kwargs)
            self.write_engine: Engine = create_engine(self.url, **kwargs) if self.is_sqlite else self.engine
        except Exception as exc:  # bad URL, missing driver
            raise DatabaseError(f"cannot open database {db!r}: {exc}") from None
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

        try:
            with self.engine.connect() as conn:
                if not inspect(conn).has_table("alembic_version"):
                    return None
                return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
        except Exception as exc:
            raise DatabaseError(f"cannot read database {self.display_url!r}: {exc.__class__.__name__}: "
                                f"{str(exc).splitlines()[0]}") from None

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

        self.check_schema()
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

    # -- grids and runs ------------------------------------------------------------------
    def add_grid(self, spec, *, code_version: str) -> tuple[int, int]:
        """Store a grid and its runs; runs already present (same key) are linked, not duplicated.
        Returns (grid id, number of runs new to the database)."""
        from ..grid import run_key

        new = 0
        with self.writer() as s, s.begin():
            grid = Grid(name=spec.name, spec=spec.to_dict(), code_version=code_version, created_at=utcnow())
            s.add(grid)
            s.flush()
            for config in spec.runs():
                algorithm, handler, task, sign, seed, digest = run_key(config)
                run = s.scalar(select(Run).where(
                    Run.algorithm == algorithm, Run.handler == handler, Run.task == task,
                    Run.reward_sign == sign, Run.seed == seed, Run.config_hash == digest))
                if run is None:
                    run = Run(algorithm=algorithm, handler=handler, task=task, reward_sign=sign,
                              seed=seed, config_hash=digest, episodes_budget=config.episodes,
                              max_steps=config.max_steps, test_episodes=config.test_episodes,
                              config=config.to_dict(), hyperparameters=config.hyperparameters(),
                              status="pending", attempts=0)
                    s.add(run)
                    s.flush()
                    new += 1
                s.add(GridRun(grid_id=grid.id, run_id=run.id))
            return grid.id, new

    def claim(self, *, host: str, pid: int, max_attempts: int) -> Optional[Run]:
        """Atomically move one pending run to running for this driver (None if none is left).

        One UPDATE statement picks and takes the run, so two drivers on one database never
        take the same grid point."""
        while True:
            now = utcnow()
            pick = (select(Run.id).where(Run.status == "pending", Run.attempts < max_attempts)
                    .order_by(Run.id).limit(1).scalar_subquery())
            with self.writer() as s, s.begin():
                claimed = s.execute(
                    update(Run).where(Run.id == pick, Run.status == "pending")
                    .values(status="running", host=host, pid=pid, attempts=Run.attempts + 1,
                            heartbeat_at=now, started_at=now, progress_episodes=0, error_tail=None)
                    .returning(Run.id)).scalar()
                if claimed is not None:
                    return s.get(Run, claimed)
                left = s.scalar(select(func.count()).select_from(Run).where(
                    Run.status == "pending", Run.attempts < max_attempts))
                if not left:
                    return None
            # Another driver took that run between the pick and the write: try the next one.

    def claim_companions(self, run: Run, *, host: str, pid: int, max_attempts: int, limit: int) -> list[Run]:
        """Take up to ``limit`` more pending runs of ``run``'s grid cell (same algorithm,
        handler, task, sign and config hash; other seeds), to train with it in one process."""
        if limit < 1:
            return []
        now = utcnow()
        pick = (select(Run.id).where(
            Run.status == "pending", Run.attempts < max_attempts, Run.algorithm == run.algorithm,
            Run.handler == run.handler, Run.task == run.task, Run.reward_sign == run.reward_sign,
            Run.config_hash == run.config_hash, Run.id != run.id).order_by(Run.id).limit(limit))
        with self.writer() as s, s.begin():
            ids = s.execute(
                update(Run).where(Run.id.in_(pick.scalar_subquery()), Run.status == "pending")
                .values(status="running", host=host, pid=pid, attempts=Run.attempts + 1,
                        heartbeat_at=now, started_at=now, progress_episodes=0, error_tail=None)
                .returning(Run.id)).scalars().all()
            return [s.get(Run, i) for i in sorted(ids)]

    def finish(self, run_id: int, result: dict) -> bool:
        """Store a result; idempotent: a run that executed twice is stored once."""
        with self.writer() as s, s.begin():
            done = s.execute(
                update(Run).where(Run.id == run_id, Run.status != "done").values(
                    status="done", finished_at=utcnow(), heartbeat_at=utcnow(),
                    code_version=result["code_version"], test_median=result["test_median"],
                    test_returns=result["test_returns"], learning_curve=result["learning_curve"],
                    episodes=result["episodes"], env_steps=result["env_steps"],
                    train_seconds=result["train_seconds"], progress_episodes=result["episodes"],
                    diverged_episode=result.get("diverged_episode"),
                    diverged_reason=result.get("diverged_reason"),
                    resumed_from_episode=result.get("resumed_from_episode"),
                    seed_group=result.get("seed_group"), error_tail=None, pid=None)).rowcount
            return done == 1

    def fail(self, run_id: int, error_tail: str, *, max_attempts: int) -> str:
        """Record a failure; the run goes back to pending while attempts are left."""
        with self.writer() as s, s.begin():
            run = s.get(Run, run_id)
            if run is None or run.status == "done":
                return "done"
            run.status = "pending" if run.attempts < max_attempts else "failed"
            run.error_tail = error_tail[-4000:]
            run.finished_at = utcnow()
            run.pid = None
            return run.status

    def release(self, run_ids: Iterable[int]) -> None:
        """Runs interrupted on purpose (Ctrl-C) go back to pending; the attempt is not counted."""
        ids = list(run_ids)
        if not ids:
            return
        with self.writer() as s, s.begin():
            s.execute(update(Run).where(Run.id.in_(ids), Run.status == "running").values(
                status="pending", pid=None, attempts=func.max(Run.attempts - 1, 0)
                if self.is_sqlite else func.greatest(Run.attempts - 1, 0)))

    def heartbeat(self, progress: dict[int, int]) -> None:
        if not progress:
            return
        now = utcnow()
        with self.writer() as s, s.begin():
            for run_id, episodes in progress.items():
                s.execute(update(Run).where(Run.id == run_id, Run.status == "running")
                          .values(heartbeat_at=now, progress_episodes=episodes))

    def recover_stale(self, *, stale_after: float) -> list[int]:
        """Running rows whose driver is gone (pid dead on this host) or whose heartbeat is
        older than ``stale_after`` seconds go back to pending."""
        host = socket.gethostname()
        cutoff = utcnow() - timedelta(seconds=stale_after)
        recovered = []
        with self.writer() as s, s.begin():
            for run in s.scalars(select(Run).where(Run.status == "running")):
                dead = run.host == host and run.pid is not None and not _pid_alive(run.pid)
                stale = run.heartbeat_at is None or run.heartbeat_at < cutoff
                if dead or stale:
                    run.error_tail = ("driver gone" if dead else "heartbeat stale") + \
                        f" (host {run.host}, pid {run.pid}); back to pending"
                    run.status, run.pid = "pending", None
                    recovered.append(run.id)
        return recovered

    def retry_failed(self, *, max_attempts: int) -> int:
        with self.writer() as s, s.begin():
            return s.execute(update(Run).where(Run.status == "failed", Run.attempts < max_attempts)
                             .values(status="pending")).rowcount

    def claim_possible(self, *, max_attempts: int) -> bool:
        with self.session() as s:
            return bool(s.scalar(select(func.count()).select_from(Run).where(
                Run.status == "pending", Run.attempts < max_attempts)))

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
