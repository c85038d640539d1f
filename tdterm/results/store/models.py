"""SQLAlchemy 2 models of the results database (Alembic migrations in ``tdterm/results/store/migrations/``)."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

# Alembic's recommended naming convention: constraints get stable names, so that batch
# migrations on SQLite can find and alter them.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

# A run's state in the queue (runs.status): pending -> running -> done | failed.
Status = Literal["pending", "running", "done", "failed"]
STATUSES: tuple[Status, ...] = ("pending", "running", "done", "failed")

# Limits every backend enforces alike (SQLite would store more; PostgreSQL would refuse):
# checked when a grid or run is checked, so no run fails on one backend only.
MAX_GRID_NAME = 200  # grids.name
MAX_NAME = 50  # runs.handler, runs.task


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Grid(Base):
    """One launched grid spec; its runs are linked through ``grid_runs``."""

    __tablename__ = "grids"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(MAX_GRID_NAME))
    spec: Mapped[dict] = mapped_column(JSON)
    code_version: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(DateTime)
    runs: Mapped[list[Run]] = relationship(secondary="grid_runs", back_populates="grids")


class GridRun(Base):
    __tablename__ = "grid_runs"

    grid_id: Mapped[int] = mapped_column(ForeignKey("grids.id", ondelete="CASCADE"), primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)


class Run(Base):
    """One grid point: its key, the config it ran with, its state and its result."""

    __tablename__ = "runs"
    __table_args__ = (
        UniqueConstraint("algorithm", "handler", "task", "reward_sign", "seed", "config_hash", name="uq_runs_key"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    algorithm: Mapped[str] = mapped_column(String(20))
    handler: Mapped[str] = mapped_column(String(MAX_NAME))
    task: Mapped[str] = mapped_column(String(MAX_NAME))
    reward_sign: Mapped[str] = mapped_column(String(20))
    seed: Mapped[int] = mapped_column(Integer)
    config_hash: Mapped[str] = mapped_column(String(32))
    # Budget, stored as columns so that reports can say what the cells were trained with.
    episodes_budget: Mapped[int] = mapped_column(Integer)
    max_steps: Mapped[int | None] = mapped_column(Integer)
    test_episodes: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict] = mapped_column(JSON)  # the full RunConfig
    hyperparameters: Mapped[dict] = mapped_column(JSON)  # the learner's fields after overrides

    status: Mapped[str] = mapped_column(String(10), default="pending", index=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    host: Mapped[str | None] = mapped_column(String(255))
    pid: Mapped[int | None] = mapped_column(Integer)
    # A new token per claim: a driver changes a running row only while it holds that claim,
    # so a driver whose run was taken back (stale heartbeat) cannot overwrite the new claim.
    claim_token: Mapped[str | None] = mapped_column(String(32))
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime)
    started_at: Mapped[datetime | None] = mapped_column(DateTime)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime)
    error_tail: Mapped[str | None] = mapped_column(Text)
    progress_episodes: Mapped[int | None] = mapped_column(Integer)

    code_version: Mapped[str | None] = mapped_column(String(100))
    test_median: Mapped[float | None] = mapped_column(Float)
    test_returns: Mapped[list | None] = mapped_column(JSON)
    learning_curve: Mapped[list | None] = mapped_column(JSON)
    episodes: Mapped[int | None] = mapped_column(Integer)
    env_steps: Mapped[int | None] = mapped_column(Integer)
    train_seconds: Mapped[float | None] = mapped_column(Float)
    diverged_episode: Mapped[int | None] = mapped_column(Integer)
    diverged_reason: Mapped[str | None] = mapped_column(Text)
    resumed_from_episode: Mapped[int | None] = mapped_column(Integer)
    # The seeds it was trained with in one process (stacked SAC), None when it ran alone.
    seed_group: Mapped[list | None] = mapped_column(JSON(none_as_null=True))
    # Per-episode diagnostics, compacted (tdterm.core.diagnostics); where the handler came from;
    # the versions, CPU and OS it ran with (tdterm.core.provenance).
    diagnostics: Mapped[dict | None] = mapped_column(JSON(none_as_null=True))
    handler_source: Mapped[dict | None] = mapped_column(JSON(none_as_null=True))
    provenance: Mapped[dict | None] = mapped_column(JSON(none_as_null=True))

    grids: Mapped[list[Grid]] = relationship(secondary="grid_runs", back_populates="runs")


class Policy(Base):
    """A finished run's final policy: a policy file's bytes (tdterm.train.policy), apart from the
    runs table so that reading runs never reads them."""

    __tablename__ = "policies"

    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class Key(Base):
    """A secret of this database, made when its schema is (``result``: the key that seals its
    runs' result files, tdterm.grids.execution.seal). Never printed, exported or sent to a worker:
    a worker gets only its run's own key, derived from it."""

    __tablename__ = "keys"

    name: Mapped[str] = mapped_column(String(50), primary_key=True)
    value: Mapped[str] = mapped_column(String(128))
