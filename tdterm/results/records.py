"""A stored run as the reports read it: :class:`RunRecord`, the rows that
:meth:`tdterm.results.store.Queries.run_records` returns and report, selection, the claims, the
plots and export take. Plain data -- a dict at run time, its keys checked by the type checker
-- and no database import, so the reports load without one."""

from __future__ import annotations

from typing import Any, TypedDict

__all__ = ["RunRecord", "StatusCounts"]


class RunRecord(TypedDict, total=False):
    """One run as report, export, the claims and the plots read it (:meth:`Queries.records`):
    the columns of :data:`RECORD_COLUMNS`, what tells its configuration apart, its grids and,
    where asked for, its curve, compacted diagnostics and test returns."""

    id: int
    algorithm: str
    handler: str
    task: str
    reward_sign: str
    seed: int
    status: str
    test_median: float | None
    episodes: int | None
    env_steps: int | None
    train_seconds: float | None
    attempts: int
    episodes_budget: int
    max_steps: int | None
    test_episodes: int
    config_hash: str
    code_version: str | None
    diverged_episode: int | None
    lam: float | None
    truncation: str | None
    task_column: str  # a spec-defined task's heading, where it has one
    hyperparameters: dict[str, Any]
    grids: list[str]
    learning_curve: list[float] | None
    diagnostics: dict[str, Any] | None
    test_returns: list[float] | None


class StatusCounts(TypedDict):
    """How many runs a results database holds in each state of the run queue
    (:meth:`tdterm.results.store.Queries.counts`)."""

    pending: int
    running: int
    done: int
    failed: int
