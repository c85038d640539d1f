"""What the read-only commands read: counts, failures and one record per run."""

from __future__ import annotations

from typing import Optional

from sqlalchemy import case, func, select

from ..learners.registry import trained_hyperparameters
from .models import STATUSES, Grid, GridRun, Policy, Run

__all__ = ["Queries", "RECORD_COLUMNS"]

# What `report` and `export` read of each run.
RECORD_COLUMNS = [
    "id",
    "algorithm",
    "handler",
    "task",
    "reward_sign",
    "seed",
    "status",
    "test_median",
    "episodes",
    "env_steps",
    "train_seconds",
    "attempts",
    "episodes_budget",
    "max_steps",
    "test_episodes",
    "config_hash",
    "code_version",
    "diverged_episode",
]


class Queries:
    """Reads, on :class:`tdterm.store.engine.Database`'s read sessions."""

    def counts(self) -> dict[str, int]:
        with self.session() as s:
            rows = dict(s.execute(select(Run.status, func.count()).group_by(Run.status)).all())
        return {status: int(rows.get(status, 0)) for status in STATUSES}

    def unfinished_configs(self) -> list[dict]:
        """The stored configuration of every pending and running run, in id order."""
        with self.session() as s:
            return list(s.scalars(select(Run.config).where(Run.status.in_(("pending", "running"))).order_by(Run.id)))

    def timings(self) -> list[dict]:
        """What the estimates read of each finished run (:func:`tdterm.estimate.observed_rates`):
        its configuration, claim and result times, machine, stack and resumption."""
        cols = (Run.config, Run.started_at, Run.finished_at, Run.provenance, Run.seed_group, Run.resumed_from_episode)
        with self.session() as s:
            rows = s.execute(select(*cols).where(Run.status == "done")).all()
        return [dict(zip([c.key for c in cols], row)) for row in rows]

    def failures(self) -> list[Run]:
        with self.session() as s:
            return list(s.scalars(select(Run).where(Run.status == "failed").order_by(Run.id)))

    def runs(self) -> list[Run]:
        with self.session() as s:
            return list(s.scalars(select(Run).order_by(Run.id)))

    def run(self, run_id: int) -> Optional[Run]:
        with self.session() as s:
            return s.get(Run, run_id)

    def run_grids(self, run_id: int) -> list[Grid]:
        with self.session() as s:
            return list(
                s.scalars(
                    select(Grid)
                    .join(GridRun, GridRun.grid_id == Grid.id)
                    .where(GridRun.run_id == run_id)
                    .order_by(Grid.id)
                )
            )

    def policy(self, run_id: int) -> Optional[bytes]:
        """The run's saved policy file (:mod:`tdterm.policy`), or None."""
        with self.session() as s:
            return s.scalar(select(Policy.data).where(Policy.run_id == run_id))

    def run_records(self, *, curves: bool = False, test_returns: bool = False, diagnostics: bool = False) -> list[dict]:
        """One dict per run, in id order: the keys of :data:`RECORD_COLUMNS`, and what tells
        its configuration apart (``lam``, ``truncation``, ``hyperparameters``: a dict) and the
        names of the grids that hold it (``grids``); with ``curves`` its ``learning_curve``,
        with ``test_returns`` its test returns, with ``diagnostics`` its compacted
        diagnostics (:mod:`tdterm.diagnostics`)."""
        extra = [Run.config, Run.hyperparameters]
        if curves:
            extra.append(Run.learning_curve)
        if diagnostics:
            extra.append(Run.diagnostics)
        if test_returns:
            extra.append(Run.test_returns)
        with self.session() as s:
            rows = s.execute(select(*[getattr(Run, c) for c in RECORD_COLUMNS], *extra).order_by(Run.id)).all()
            grids: dict[int, list[str]] = {}
            for run_id, name in s.execute(
                select(GridRun.run_id, Grid.name).join(Grid, Grid.id == GridRun.grid_id).order_by(Grid.id)
            ).all():
                names = grids.setdefault(run_id, [])
                if name not in names:
                    names.append(name)
        out = []
        self.malformed: list[str] = []  # what run_records left out, a line each
        n = len(RECORD_COLUMNS)
        for row in rows:
            record = dict(zip(RECORD_COLUMNS, row[:n]))
            config, hyper = row[n] or {}, row[n + 1] or {}
            bad = [
                name for name, value in (("config", config), ("hyperparameters", hyper)) if not isinstance(value, dict)
            ]
            if bad:  # a damaged or crafted row: left out, and said, rather than a crash of every report
                self.malformed.append(f"run {record['id']}: its stored {bad[0]} is not a JSON object; left out")
                continue
            record["lam"] = config.get("lam")
            record["truncation"] = config.get("truncation")
            defined = config.get("task_definition")
            if isinstance(defined, dict) and isinstance(defined.get("column"), str) and defined["column"]:
                record["task_column"] = defined["column"]  # a spec-defined task's heading (report --tasks)
            # What it trained with: the fields stored runs leave out at their neutral values
            # written in, so that --where normalize_obs=false finds runs stored before the field.
            record["hyperparameters"] = trained_hyperparameters(record["algorithm"], hyper)
            record["grids"] = grids.get(record["id"], [])
            if curves:
                record["learning_curve"] = row[n + 2]
            if diagnostics:
                record["diagnostics"] = row[n + 2 + int(curves)]
            if test_returns:
                record["test_returns"] = row[-1]
            out.append(record)
        return out

    def grid_summaries(self) -> list[dict]:
        """Each grid: id, name, created_at, code_version, runs and runs done."""
        with self.session() as s:
            rows = s.execute(
                select(Grid.id, Grid.name, Grid.created_at, Grid.code_version, func.count(Run.id),
                       func.sum(case((Run.status == "done", 1), else_=0)))
                .join(GridRun, GridRun.grid_id == Grid.id).join(Run, Run.id == GridRun.run_id)
                .group_by(Grid.id, Grid.name, Grid.created_at, Grid.code_version).order_by(Grid.id)
            ).all()  # fmt: skip
        keys = ("id", "name", "created_at", "code_version", "runs", "done")
        return [dict(zip(keys, row)) for row in rows]
