"""The interface between the grid's driver and the machines that train: an :class:`Executor`
launches runs and hands back a :class:`Handle` per launch, whose :meth:`Handle.poll` yields one
:class:`Outcome` per run.

Executors are named in :data:`EXECUTORS` (``tdterm run --executor NAME``). Adding one: a module
with a class implementing :class:`Executor` (its handles implementing :class:`Handle`) and one
entry in :data:`EXECUTORS`, whose ``options`` become the command line's options of `run` and
`resume` (``--NAME VALUE``) and reach the class as keyword arguments; nothing else to edit.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

__all__ = [
    "CONFIG_HASH",
    "EXECUTORS",
    "Executor",
    "ExecutorEntry",
    "ExecutorOption",
    "Handle",
    "Outcome",
    "RunSpec",
    "load_executor",
]

# What a run's config hash is (tdterm.core.runs.config_hash): the one pattern the driver checks
# a stored hash against and an executor builds file names from.
CONFIG_HASH = re.compile(r"[0-9a-f]{16}")

# (run id, config hash, RunConfig.to_dict(), sealing): sealing is {"key": the run's key,
# "attempt": the claim token} (tdterm.grids.execution.seal), with which its result file is sealed.
RunSpec = tuple[int, str, dict, dict]


@dataclass
class Outcome:
    """How one run ended: its result (``ok``), or the error and whether to try it again."""

    ok: bool
    result: dict | None = None
    error: str = ""
    retryable: bool = True  # False: the same error would come back on every attempt


class Handle(Protocol):
    """One launch: a run, or seeds of one grid cell trained together."""

    run_ids: list[int]
    open: set[int]  # runs without an outcome yet
    episodes: dict[int, int]  # run id -> episodes done (where the executor sees progress)
    steps: dict[int, int]  # run id -> env steps done

    @property
    def done(self) -> bool:
        """Every run's outcome was handed back and nothing of the launch is left running."""

    def poll(self) -> list[tuple[int, Outcome]]:
        """The outcomes that arrived since the last poll, each run's once."""

    def settle(self, run_id: int) -> None:
        """The database holds this run's result now: its files may go."""

    def stop(self) -> None:
        """Ask what is still running to save each run's checkpoint at its next episode end and
        end (returns at once; :meth:`poll` hands back what finished meanwhile)."""

    def cancel(self) -> None:
        """Stop what is still running now (its runs go back to pending, by the driver)."""


class Executor(Protocol):
    def submit(self, runs: list[RunSpec]) -> Handle:
        """Launch one run, or seeds of one grid cell (to train together in one process)."""

    def slots(self, requested: int | None) -> int:
        """How many launches to keep running at once (``requested``, or what the machines hold)."""

    def close(self) -> None:
        """Release the executor's resources (a cluster, a client)."""


@dataclass(frozen=True)
class ExecutorOption:
    """An executor's own option: ``--NAME`` (underscores as dashes) on `run` and `resume`."""

    name: str
    type: type
    help: str


@dataclass(frozen=True)
class ExecutorEntry:
    name: str
    factory: str  # "module:Class", called as Class(checkpoint_dir, checkpoint_every, **options)
    extra: str | None  # the optional dependency group it needs, for the error message
    help: str
    options: tuple[ExecutorOption, ...] = ()
    # Checks the options given (those not None) before any database is touched: ValueError.
    check: Callable[[Mapping[str, Any]], None] | None = None
    # What could not be reached, in words, for the options given.
    where: Callable[[Mapping[str, Any]], str] = lambda options: "the executor's machines"

    @property
    def option_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.options)


def _check_dask(options: Mapping[str, Any]) -> None:
    if ("scheduler" in options) == ("local_cluster" in options):
        raise ValueError("--executor dask needs exactly one of --scheduler tcp://HOST:PORT or --local-cluster N")
    if options.get("local_cluster") is not None and options["local_cluster"] < 1:
        raise ValueError(f"--local-cluster must be at least 1, got {options['local_cluster']}")


EXECUTORS: dict[str, ExecutorEntry] = {
    e.name: e
    for e in [
        ExecutorEntry("local", "tdterm.grids.execution.local:LocalExecutor", None, "subprocesses on this machine"),
        ExecutorEntry(
            "dask",
            "tdterm.grids.execution.dask:DaskExecutor",
            "dist",
            "a Dask cluster (--scheduler tcp://HOST:PORT or --local-cluster N)",
            options=(
                ExecutorOption("scheduler", str, "Dask scheduler address tcp://HOST:PORT (--executor dask)."),
                ExecutorOption("local_cluster", int, "Start a Dask LocalCluster of N workers (--executor dask)."),
            ),
            check=_check_dask,
            where=lambda o: f"the Dask scheduler {o.get('scheduler') or 'a local cluster'}",
        ),
    ]
}


def load_executor(name: str, checkpoint_dir: Path, checkpoint_every: int, **options: Any) -> Executor:
    """Build the executor ``name``. Raises ValueError for an unknown name or a bad option,
    ImportError (naming the extra to install) when its dependencies are missing; other errors
    (a scheduler that cannot be reached) pass through."""
    try:
        entry = EXECUTORS[name]
    except KeyError:
        raise ValueError(f"unknown executor {name!r}; known: {', '.join(EXECUTORS)}") from None
    module, _, attr = entry.factory.partition(":")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except ImportError as exc:
        hint = f"pip install 'tdterm[{entry.extra}]'" if entry.extra else "reinstall tdterm"
        raise ImportError(f"--executor {name} needs the '{entry.extra}' extra: {hint} ({exc})") from exc
    return cls(checkpoint_dir, checkpoint_every, **options)
