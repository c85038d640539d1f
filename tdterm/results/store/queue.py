"""The run queue: grids become runs, and runs move pending -> running -> done / failed.

Every change of a run's state is one conditional UPDATE: a claim takes a pending run and
gives it a fresh ``claim_token``; finishing, failing, releasing and heartbeats change a row
only while it is still running under the token its driver holds, so concurrent drivers
never overwrite each other's transitions. An interrupted attempt (Ctrl-C, a dead driver)
goes back to pending without counting; a failed one counts, up to ``max_attempts``.
"""

from __future__ import annotations

import base64
import math
import os
import secrets
import socket
import uuid
from collections.abc import Iterable
from datetime import datetime, timedelta, timezone
from typing import Any, TypeGuard

from sqlalchemy import String, case, cast, delete, func, insert, null, select, tuple_, update
from sqlalchemy.orm import Session

from tdterm.core.runs import run_key, stack_key
from tdterm.results.store.engine import Database, updated, utcnow
from tdterm.results.store.models import Grid, GridRun, Key, Policy, Run

__all__ = ["RunQueue", "claimable", "held"]

# Runs a grid inserts per transaction: each holds the write lock for milliseconds.
INSERT_CHUNK = 500


def _is_secret(value: object) -> TypeGuard[str]:
    """A result secret as the migration makes one: 64 lower-case hex digits."""
    return isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value)


# A claim's pick was taken by another driver between the pick and the write: pick again.
_RACED = object()


def claimable(max_attempts: int) -> tuple:
    """The rows a claim may take: pending, with attempts left."""
    return (Run.status == "pending", Run.attempts < max_attempts)


def held(run_id: int, token: str | None) -> list:
    """Run ``run_id`` while it is running under claim ``token`` (any claim where None)."""
    conditions = [Run.id == run_id, Run.status == "running"]
    if token is not None:
        conditions.append(Run.claim_token == token)
    return conditions


# A heartbeat this far ahead of this machine's clock was not written by a clock like it (a
# crafted row, or a clock that jumped): such a run's driver is not believed alive.
FUTURE_SKEW_SECONDS = 600.0


def _when(text) -> datetime | None:
    """A stored time as its text reads (with or without microseconds, a 'T' or a space), as a
    naive UTC datetime; None where it is not one."""
    if not isinstance(text, str):
        return None
    try:
        value = datetime.fromisoformat(text.strip())
    except ValueError:
        return None
    return value.astimezone(timezone.utc).replace(tzinfo=None) if value.tzinfo else value


def _staleness(here: bool, pid, heartbeat_at, cutoff, future) -> str | None:
    """Why a running row is taken back, or None: its driver gone (a pid on this host that is
    dead), no heartbeat, one older than ``cutoff`` or one past ``future``."""
    if here and pid is not None and not _pid_alive(pid):
        return "driver gone"
    if heartbeat_at is None:
        return "no heartbeat"
    beat = _when(heartbeat_at)
    if beat is None:
        return "heartbeat unreadable"
    if beat < cutoff:
        return "heartbeat stale"
    if beat > future:
        return "heartbeat in the future"
    return None


def uncounted_attempt():
    """attempts - 1, not below 0: an interrupted attempt is not a failed one."""
    return case((Run.attempts > 0, Run.attempts - 1), else_=0)


class RunQueue(Database):
    """The queue's operations, on :class:`tdterm.results.store.engine.Database`'s transactions."""

    def _insert_ignore(self, table):
        """INSERT ... ON CONFLICT DO NOTHING on SQLite and PostgreSQL (plain INSERT elsewhere)."""
        name = self.write_engine.dialect.name
        if name == "sqlite":
            from sqlalchemy.dialects.sqlite import insert as dialect_insert  # noqa: PLC0415  (sqlalchemy loads on first use)
        elif name == "postgresql":
            from sqlalchemy.dialects.postgresql import insert as dialect_insert  # noqa: PLC0415  (sqlalchemy loads on first use)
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

        key_columns = (Run.algorithm, Run.handler, Run.task, Run.reward_sign, Run.seed, Run.config_hash)
        rows = []
        for config in spec.runs():
            algorithm, handler, task, sign, seed, digest = run_key(config)
            rows.append(
                dict(
                    algorithm=algorithm,
                    handler=handler,
                    task=task,
                    reward_sign=sign,
                    seed=seed,
                    config_hash=digest,
                    episodes_budget=config.episodes,
                    max_steps=config.max_steps,
                    test_episodes=config.test_episodes,
                    config=config.to_dict(),
                    hyperparameters=config.hyperparameters(),
                    status="pending",
                    attempts=0,
                )
            )
        grid_id = self._write(
            lambda s: s.execute(
                insert(Grid)
                .values(name=spec.name, spec=spec.to_dict(), code_version=code_version, created_at=utcnow())
                .returning(Grid.id)
            ).scalar_one()
        )
        new = 0
        for start in range(0, len(rows), INSERT_CHUNK):
            chunk = rows[start : start + INSERT_CHUNK]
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
        return dict(
            status="running",
            host=host,
            pid=pid,
            attempts=Run.attempts + 1,
            heartbeat_at=now,
            started_at=now,
            progress_episodes=0,
            error_tail=None,
            claim_token=uuid.uuid4().hex,
        )

    def claim(self, *, host: str, pid: int, max_attempts: int) -> Run | None:
        """Atomically move one pending run to running for this driver (None if none is left).

        One UPDATE statement picks and takes the run, so two drivers on one database never
        take the same grid point. The run's new ``claim_token`` is what this driver's later
        changes of the row must present."""
        while True:
            pick = select(Run.id).where(*claimable(max_attempts)).order_by(Run.id).limit(1).scalar_subquery()

            def take(s: Session, pick=pick):
                claimed = s.execute(
                    update(Run)
                    .where(Run.id == pick, Run.status == "pending")
                    .values(**self._claimed_values(host, pid))
                    .returning(Run.id)
                ).scalar()
                if claimed is not None:
                    return s.get(Run, claimed)
                left = s.scalar(select(func.count()).select_from(Run).where(*claimable(max_attempts)))
                return _RACED if left else None

            run = self._write(take)
            if run is not _RACED:
                return run  # the run taken, or None: none is left

    def trained_before(self, *, max_attempts: int) -> list[tuple[int, str, int]]:
        """(id, config hash, episodes) of every run a claim may take that has trained before:
        a heartbeat counted its episodes, then it went back to pending (an interrupted driver,
        a lost worker). Whether it continues depends on its checkpoint being where it is sought."""
        with self.session() as s:
            rows = s.execute(
                select(Run.id, Run.config_hash, Run.progress_episodes)
                .where(*claimable(max_attempts), Run.progress_episodes > 0)
                .order_by(Run.id)
            ).all()
        return [(int(i), str(h), int(e or 0)) for i, h, e in rows]

    def claimable_algorithms(self, *, max_attempts: int) -> list[str]:
        """The algorithm of every run a claim may take."""
        with self.session() as s:
            return list(s.scalars(select(Run.algorithm).where(*claimable(max_attempts))))

    def claim_companions(
        self, run: Run, *, host: str, pid: int, max_attempts: int, limit: int, across_cells: bool = False
    ) -> list[Run]:
        """Take up to ``limit`` more pending runs to train with ``run`` in one process: other
        seeds of its grid cell (same algorithm, handler, task, sign and config hash), or with
        ``across_cells`` any run of its algorithm and task with the same learner settings
        (``overrides`` and plug-in modules of its config): other handlers, signs, lambdas,
        seeds and budgets, taken in the queue's order (the grid's: each seed's cells before the
        next seed's), so a grid stopped part-way has every cell at its first seeds rather than
        some cells complete and others not begun."""
        if limit < 1:
            return []
        if across_cells:
            same = (Run.algorithm == run.algorithm, Run.task == run.task, Run.id != run.id)
            with self.session() as s:
                rows = s.execute(select(Run.id, Run.handler, Run.reward_sign, Run.config_hash, Run.config)
                                 .where(*claimable(max_attempts), *same).order_by(Run.id)).all()  # fmt: skip
            mine = stack_key(run.config or {})
            chosen = [r.id for r in rows if stack_key(r.config or {}) == mine][:limit]
            if not chosen:
                return []
            condition = Run.id.in_(chosen)
        else:
            condition = Run.id.in_(
                select(Run.id)
                .where(
                    *claimable(max_attempts),
                    Run.algorithm == run.algorithm,
                    Run.handler == run.handler,
                    Run.task == run.task,
                    Run.reward_sign == run.reward_sign,
                    Run.config_hash == run.config_hash,
                    Run.id != run.id,
                )
                .order_by(Run.id)
                .limit(limit)
                .scalar_subquery()
            )

        def take(s: Session) -> list[Run]:
            ids = (
                s.execute(
                    update(Run)
                    .where(condition, Run.status == "pending")
                    .values(**self._claimed_values(host, pid))
                    .returning(Run.id)
                )
                .scalars()
                .all()
            )
            return [run for i in sorted(ids) if (run := s.get(Run, i)) is not None]

        return self._write(take)

    def finish(self, run_id: int, result: dict) -> bool:
        """Store a result; idempotent: a run that executed twice is stored once. (Results are
        deterministic, so a result from a claim that was taken back is still the run's.)"""
        values = dict(
            status="done",
            finished_at=utcnow(),
            heartbeat_at=utcnow(),
            code_version=result["code_version"],
            test_median=result["test_median"],
            test_returns=result["test_returns"],
            learning_curve=result["learning_curve"],
            episodes=result["episodes"],
            env_steps=result["env_steps"],
            train_seconds=result["train_seconds"],
            progress_episodes=result["episodes"],
            diverged_episode=result.get("diverged_episode"),
            diverged_reason=result.get("diverged_reason"),
            resumed_from_episode=result.get("resumed_from_episode"),
            seed_group=result.get("seed_group"),
            diagnostics=result.get("diagnostics"),
            handler_source=result.get("handler_source"),
            provenance=result.get("provenance"),
            error_tail=None,
            pid=None,
            claim_token=None,
        )
        policy = result.get("policy")
        data = base64.b64decode(policy) if isinstance(policy, str) else policy

        def store(s: Session) -> bool:
            stored = updated(s, update(Run).where(Run.id == run_id, Run.status != "done").values(**values)) == 1
            if stored and data is not None:
                s.execute(delete(Policy).where(Policy.run_id == run_id))
                s.add(Policy(run_id=run_id, data=data))
            return stored

        return self._write(store)

    def drop_learning_curves(self) -> int:
        """Empty the per-episode learning curve of every finished run whose diagnostics hold
        its compacted curve (returns against episodes and env steps, tdterm.core.diagnostics);
        returns how many. For a database to ship or archive: nothing else changes."""
        return self._write(
            lambda s: updated(
                s,
                update(Run)
                .where(Run.status == "done", Run.diagnostics.is_not(None), Run.learning_curve.is_not(None))
                .values(learning_curve=null()),
            )
        )

    def fail(
        self, run_id: int, error_tail: str, *, max_attempts: int, token: str | None = None, retryable: bool = True
    ) -> str:
        """Record a failure of this driver's claim ``token``: the run goes back to pending
        while attempts are left and the error may pass (``retryable``), else it is failed.
        One conditional UPDATE: a run since finished, or claimed again by another driver, is
        left as it is. Returns the run's status afterwards."""
        conditions = held(run_id, token)
        status: Any
        if retryable:
            status = case((Run.attempts < max_attempts, "pending"), else_="failed")
        else:
            status = "failed"

        def record(s: Session) -> str:
            changed = s.execute(
                update(Run)
                .where(*conditions)
                .values(status=status, error_tail=error_tail[-4000:], finished_at=utcnow(), pid=None, claim_token=None)
                .returning(Run.status)
            ).scalar()
            return changed if changed is not None else (s.scalar(select(Run.status).where(Run.id == run_id)) or "gone")

        return self._write(record)

    def release(self, claims: Iterable[tuple[int, str | None]]) -> None:
        """Runs interrupted on purpose (Ctrl-C, a failed launch) go back to pending; the
        attempt is not counted. ``claims``: (run id, claim token)."""
        claims = list(claims)
        if not claims:
            return

        def give_back(s: Session) -> None:
            for run_id, token in claims:
                s.execute(
                    update(Run)
                    .where(*held(run_id, token))
                    .values(status="pending", pid=None, claim_token=None, attempts=uncounted_attempt())
                )

        self._write(give_back)

    def heartbeat(self, progress: dict[int, int], tokens: dict[int, str] | None = None) -> None:
        if not progress:
            return
        now = utcnow()
        tokens = tokens or {}

        def beat(s: Session) -> None:
            for run_id, episodes in progress.items():
                s.execute(
                    update(Run)
                    .where(*held(run_id, tokens.get(run_id)))
                    .values(heartbeat_at=now, progress_episodes=episodes)
                )

        self._write(beat)

    def recover_stale(self, *, stale_after: float) -> list[int]:
        """Running rows whose driver is gone (pid dead on this host) or whose heartbeat is
        older than ``stale_after`` seconds go back to pending, their interrupted attempt not
        counted. Each row is taken back by one UPDATE conditional on the claim read, so a row
        that a live driver finishes meanwhile stays done."""
        if not (isinstance(stale_after, (int, float)) and math.isfinite(stale_after) and stale_after > 0):
            raise ValueError(f"stale_after must be a positive number of seconds, got {stale_after!r}")
        host = socket.gethostname()
        now = utcnow()
        cutoff = now - timedelta(seconds=stale_after)
        future = now + timedelta(seconds=FUTURE_SKEW_SECONDS)
        with self.session() as s:
            candidates = s.execute(
                select(Run.id, Run.host, Run.pid, cast(Run.heartbeat_at, String), Run.claim_token)
                .where(Run.status == "running")
                .order_by(Run.id)
            ).all()
        stale = {}
        for run_id, run_host, pid, heartbeat_at, token in candidates:
            why = _staleness(run_host == host, pid, heartbeat_at, cutoff, future)
            if why:
                stale[run_id] = (token, pid, heartbeat_at, f"{why} (host {run_host}, pid {pid})")
        if not stale:
            return []

        def take_back(s: Session) -> list[int]:
            # Read again inside the write transaction (SQLite: BEGIN IMMEDIATE holds the write
            # lock; PostgreSQL: the rows locked), and compared as datetimes, not as the text a
            # heartbeat happens to be written in: a driver that beat meanwhile keeps its run.
            rows = s.execute(
                select(Run.id, Run.pid, cast(Run.heartbeat_at, String), Run.claim_token)
                .where(Run.id.in_(list(stale)), Run.status == "running")
                .with_for_update()
            ).all()
            recovered = []
            for run_id, pid, heartbeat_at, token in rows:
                was_token, was_pid, was_beat, why = stale[run_id]
                if (token, pid, heartbeat_at) != (was_token, was_pid, was_beat):
                    continue  # claimed again, or beat, since it was read: not stale
                changed = updated(
                    s,
                    update(Run)
                    .where(*held(run_id, token))
                    .values(
                        status="pending",
                        pid=None,
                        claim_token=None,
                        attempts=uncounted_attempt(),
                        error_tail=f"{why}; back to pending (the interrupted attempt is not counted)",
                    ),
                )
                if changed:
                    recovered.append(run_id)
            return recovered

        return self._write(take_back)

    def result_secret(self, *, renew: bool = False) -> str:
        """This database's secret for sealing result files (tdterm.grids.execution.seal), made by
        its migration (or here, where the row is missing or damaged).

        ``renew`` (each driver, as it starts): a new secret where the database has come from
        somewhere else -- the secret was not made for the file (SQLite: this host, device and
        inode) or URL it is at now, as with every database shipped, copied or received -- and
        otherwise where no run is running, in the same statement that checks it. Only a
        running run of a driver that died here can have a result file waiting to be committed
        (its next resume stores it without training), so no sealed file of value is lost,
        while a database from someone else never carries its maker's secret into a run here,
        whatever its rows say is running."""
        place = self.place()

        def fresh_or_kept(s: Session) -> str:
            value = s.scalar(select(Key.value).where(Key.name == "result"))
            if _is_secret(value) and not renew:
                return value
            made_here = s.scalar(select(Key.value).where(Key.name == "result-place")) == place
            new = secrets.token_hex(32)
            if not _is_secret(value) or not made_here:
                s.execute(delete(Key).where(Key.name.in_(("result", "result-place"))))
                s.add_all([Key(name="result", value=new), Key(name="result-place", value=place)])
                return new
            nothing_running = ~select(Run.id).where(Run.status == "running").exists()
            changed = updated(s, update(Key).where(Key.name == "result", nothing_running).values(value=new))
            return new if changed else value

        with self.session() as s:
            value = s.scalar(select(Key.value).where(Key.name == "result"))
        if not renew and _is_secret(value):
            return value  # a read: no write lock taken
        return self._write(fresh_or_kept)

    def retry_failed(self, *, max_attempts: int) -> int:
        return self._write(
            lambda s: updated(
                s, update(Run).where(Run.status == "failed", Run.attempts < max_attempts).values(status="pending")
            )
        )

    def claim_possible(self, *, max_attempts: int) -> bool:
        with self.session() as s:
            return bool(s.scalar(select(func.count()).select_from(Run).where(*claimable(max_attempts))))

    def stranded(self, *, max_attempts: int) -> int:
        """Pending runs that no claim will take: their attempts are used up."""
        with self.session() as s:
            return int(
                s.scalar(
                    select(func.count()).select_from(Run).where(Run.status == "pending", Run.attempts >= max_attempts)
                )
                or 0
            )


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
