"""What the read-only commands read: counts, failures and one record per run."""

from __future__ import annotations

from typing import cast

from sqlalchemy import case, func, select, type_coerce
from sqlalchemy.types import NullType

from tdterm.core.algorithms import trained_hyperparameters
from tdterm.results.records import RunRecord, StatusCounts
from tdterm.results.store.engine import Database
from tdterm.results.store.models import STATUSES, Grid, GridRun, Run
from tdterm.results.store.rows import parse_time, read_policy, read_runs

__all__ = ["Queries", "RECORD_COLUMNS", "RunRecord"]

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


class Queries(Database):
    """Reads, on :class:`tdterm.results.store.engine.Database`'s read sessions."""

    def counts(self) -> StatusCounts:
        with self.session() as s:
            rows = dict(s.execute(select(Run.status, func.count()).group_by(Run.status)).all())
        return cast(StatusCounts, {status: int(rows.get(status, 0)) for status in STATUSES})

    def unfinished_configs(self) -> list[dict]:
        """The stored configuration of every pending and running run, in id order."""
        with self.session() as s:
            return list(s.scalars(select(Run.config).where(Run.status.in_(("pending", "running"))).order_by(Run.id)))

    def stored_configs(self, statuses: tuple[str, ...]) -> list[tuple[int, object]]:
        """(id, stored configuration) of every run with one of ``statuses``, in id order; read
        from the columns every schema has, so that a command can check what it would import
        before it migrates or writes anything. Empty where the database has no schema yet."""
        if self.current_revision() is None:
            return []
        with self.session() as s:
            return [(row[0], row[1]) for row in s.execute(
                select(Run.id, Run.config).where(Run.status.in_(statuses)).order_by(Run.id)).all()]  # fmt: skip

    def timings(self) -> list[dict]:
        """What the estimates read of each finished run (:func:`tdterm.grids.estimate.observed_rates`):
        its configuration, claim and result times, machine, stack and resumption."""
        keys = ("config", "started_at", "finished_at", "provenance", "seed_group", "resumed_from_episode")
        runs = self.read(where=[Run.status == "done"], columns=keys)
        return [{k: getattr(r, k) for k in keys} for r in runs]

    def read(self, *, where=(), columns=None) -> list[Run]:
        """Runs matching ``where``, each column checked (:func:`tdterm.results.store.rows.read_runs`);
        the rows left out are said in :attr:`malformed`, a line each."""
        with self.session() as s:
            rows = read_runs(s, where=where, columns=columns)
        self.malformed = rows.malformed
        return rows.runs

    def failures(self) -> list[Run]:
        return self.read(where=[Run.status == "failed"])

    def runs(self) -> list[Run]:
        return self.read()

    def run(self, run_id: int) -> Run | None:
        """Run ``run_id``, or None; a ValueError naming the column where its row is malformed."""
        found = self.read(where=[Run.id == run_id])
        if self.malformed:
            raise ValueError(self.malformed[0].removesuffix("; left out"))
        return found[0] if found else None

    def run_grids(self, run_id: int) -> list:
        """The grids that hold run ``run_id``: (id, name) rows, in id order."""
        with self.session() as s:
            return list(
                s.execute(
                    select(Grid.id, Grid.name)
                    .join(GridRun, GridRun.grid_id == Grid.id)
                    .where(GridRun.run_id == run_id)
                    .order_by(Grid.id)
                ).all()
            )

    def policy(self, run_id: int) -> bytes | None:
        """The run's saved policy file (:mod:`tdterm.train.policy`), or None; a ValueError where the
        stored value is not bytes."""
        with self.session() as s:
            return read_policy(s, run_id)

    def run_records(
        self, *, curves: bool = False, test_returns: bool = False, diagnostics: bool = False
    ) -> list[RunRecord]:
        """One dict per run, in id order: the keys of :data:`RECORD_COLUMNS`, and what tells
        its configuration apart (``lam``, ``truncation``, ``hyperparameters``: a dict) and the
        names of the grids that hold it (``grids``); with ``curves`` its ``learning_curve``,
        with ``test_returns`` its test returns, with ``diagnostics`` its compacted
        diagnostics (:mod:`tdterm.core.diagnostics`)."""
        columns = [*RECORD_COLUMNS, "config", "hyperparameters"]
        columns += ["learning_curve"] * curves + ["diagnostics"] * diagnostics + ["test_returns"] * test_returns
        runs = self.read(columns=columns)
        with self.session() as s:
            grids: dict[int, list[str]] = {}
            for run_id, name in s.execute(
                select(GridRun.run_id, Grid.name).join(Grid, Grid.id == GridRun.grid_id).order_by(Grid.id)
            ).all():
                names = grids.setdefault(run_id, [])
                if name not in names:
                    names.append(name)
        out: list[RunRecord] = []
        for run in runs:
            record = cast(RunRecord, {c: getattr(run, c) for c in RECORD_COLUMNS})
            config, hyper = run.config, run.hyperparameters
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
                record["learning_curve"] = run.learning_curve
            if diagnostics:
                record["diagnostics"] = run.diagnostics
            if test_returns:
                record["test_returns"] = run.test_returns
            out.append(record)
        return out

    def grid_summaries(self) -> list[dict]:
        """Each grid: id, name, created_at, code_version, runs and runs done."""
        created = type_coerce(Grid.created_at, NullType())  # parsed below: a damaged one reads as unknown
        with self.session() as s:
            rows = s.execute(
                select(Grid.id, Grid.name, created, Grid.code_version, func.count(Run.id),
                       func.sum(case((Run.status == "done", 1), else_=0)))
                .join(GridRun, GridRun.grid_id == Grid.id).join(Run, Run.id == GridRun.run_id)
                .group_by(Grid.id, Grid.name, created, Grid.code_version).order_by(Grid.id)
            ).all()  # fmt: skip
        keys = ("id", "name", "created_at", "code_version", "runs", "done")
        out = []
        for row in rows:
            summary = dict(zip(keys, row))
            try:
                summary["created_at"] = parse_time(summary["created_at"])
            except ValueError:
                summary["created_at"] = None
            for key in ("name", "code_version"):
                if not isinstance(summary[key], str):
                    summary[key] = repr(summary[key])[:40]
            out.append(summary)
        return out
