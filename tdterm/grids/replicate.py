"""Replication where bits cannot match (``tdterm verify --replicate``): re-run stored cells
on this machine and judge them as a scientist would.

A *cell* is one algorithm, handler, task, reward sign and setting (the run key's config
hash) over its seeds; a *group* is a cell's algorithm, task, sign and setting over its
handlers -- what the report's underline test compares. For each re-run cell: whether the
re-run mean of test medians lies inside the stored cell's 95% bootstrap interval of the mean
(:func:`tdterm.core.stats.bootstrap_ci`); for each group whose every cell was re-run: whether the
underline verdicts (:func:`tdterm.results.report.summarize`) are the same.

The runs re-run from their stored configuration (precision included), with the stored seeds
or others, one a process in ``workers`` processes (a stacked SAC run computes what it computes
alone).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from tdterm.core.runs import RunConfig
from tdterm.core.stats import bootstrap_ci
from tdterm.results.report import summarize

__all__ = ["CellReplication", "GroupReplication", "Replication", "cells_of", "replicate"]


@dataclass
class CellReplication:
    algorithm: str
    handler: str
    task: str
    reward_sign: str
    config_hash: str
    stored: list[float]  # the stored seeds' test medians
    rerun: list[float] = field(default_factory=list)
    low: float = math.nan  # the stored mean's 95% bootstrap interval
    high: float = math.nan

    @property
    def stored_mean(self) -> float:
        return sum(self.stored) / len(self.stored)

    @property
    def rerun_mean(self) -> float:
        return sum(self.rerun) / len(self.rerun) if self.rerun else math.nan

    @property
    def within(self) -> bool:
        return self.low <= self.rerun_mean <= self.high


@dataclass
class GroupReplication:
    algorithm: str
    task: str
    reward_sign: str
    stored: dict  # handler -> underlined in the stored runs
    rerun: dict  # handler -> underlined in the re-runs

    @property
    def same(self) -> bool:
        return self.stored == self.rerun


@dataclass
class Replication:
    cells: list[CellReplication]
    groups: list[GroupReplication]
    seconds: float

    def summary(self) -> str:
        inside = sum(c.within for c in self.cells)
        line = f"{inside} of {len(self.cells)} cells within their interval"
        if self.groups:
            line += f"; {sum(g.same for g in self.groups)} of {len(self.groups)} verdicts the same"
        else:
            line += "; no group had every handler re-run, so no verdict to compare"
        return line


def _cell_key(run) -> tuple:
    return (run.algorithm, run.handler, run.task, run.reward_sign, run.config_hash)


def cells_of(runs: Sequence) -> dict[tuple, list]:
    """Stored done runs (store rows) by cell, in first-seen order."""
    out: dict[tuple, list] = {}
    for run in runs:
        if run.test_median is not None:
            out.setdefault(_cell_key(run), []).append(run)
    return out


def _worker_init() -> None:
    # One thread a process, and the simulators' C libraries kept off the terminal (pybullet
    # writes to file descriptor 1 when it loads).
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)


def _train_one(config: dict) -> float | None:
    from tdterm.train.training import train  # noqa: PLC0415  (loads numpy on first use)

    return train(RunConfig.from_dict(config), diagnostics=False).test_median


def replicate(
    cells: dict[tuple, list],
    *,
    seeds: Sequence[int] | None = None,
    workers: int = 1,
    stored_cells: Sequence[tuple] | None = None,
    on_run: Callable[[int, int], None] | None = None,
) -> Replication:
    """Re-run ``cells`` (:func:`cells_of`, perhaps a subset) with their stored seeds, or
    ``seeds``, and compare; ``on_run(done, total)`` after each run. A group's verdicts are
    compared where every handler of it among ``stored_cells`` (default: ``cells``) was re-run."""

    jobs: list[tuple[tuple, dict]] = []
    out: dict[tuple, CellReplication] = {}
    for key, runs in cells.items():
        stored = [float(r.test_median) for r in runs]
        low, high = bootstrap_ci(stored, "mean") if len(stored) > 1 else (stored[0], stored[0])
        algorithm, handler, task, reward_sign, config_hash = key
        out[key] = CellReplication(
            algorithm, handler, task, reward_sign, config_hash, stored=stored, low=low, high=high
        )
        template = dict(runs[0].config)
        for seed in seeds if seeds is not None else [r.seed for r in runs]:
            jobs.append((key, {**template, "seed": int(seed)}))
    from concurrent.futures import ProcessPoolExecutor, as_completed  # noqa: PLC0415  (kept off the CLI's start-up path: every command imports this module)
    from multiprocessing import get_context  # noqa: PLC0415  (kept off the CLI's start-up path: every command imports this module)

    started = time.perf_counter()
    results: dict[tuple, list[tuple[int, float | None]]] = {}
    with ProcessPoolExecutor(max(1, workers), mp_context=get_context("spawn"), initializer=_worker_init) as pool:
        futures = {pool.submit(_train_one, config): (key, config["seed"]) for key, config in jobs}
        for done, future in enumerate(as_completed(futures), 1):
            key, seed = futures[future]
            results.setdefault(key, []).append((seed, future.result()))
            if on_run is not None:
                on_run(done, len(jobs))
    for key, values in results.items():
        out[key].rerun = [m for _, m in sorted(values) if m is not None]

    def records(which: str) -> list[dict]:
        rows = []
        for c in out.values():
            for i, m in enumerate(c.stored if which == "stored" else c.rerun):
                # The group's setting rides in the task name, so that two settings are two groups.
                rows.append({"algorithm": c.algorithm, "handler": c.handler, "task": (c.task, c.config_hash),
                             "reward_sign": c.reward_sign, "seed": i, "test_median": m})  # fmt: skip
        return rows

    verdicts: dict[str, dict] = {which: {} for which in ("stored", "rerun")}
    for which in verdicts:
        for row in summarize(records(which)):
            group = (row["algorithm"], row["task"], row["reward_sign"])
            verdicts[which].setdefault(group, {})[row["handler"]] = row["underline"]
    handlers: dict[tuple, set] = {}
    for key in stored_cells if stored_cells is not None else cells:
        handlers.setdefault((key[0], key[2], key[3], key[4]), set()).add(key[1])
    groups = []
    for group, stored in verdicts["stored"].items():
        algorithm, (task, digest), sign = group
        if len(stored) < 2 or set(stored) != handlers[(algorithm, task, sign, digest)]:
            continue  # a handler alone (no test), or a group only partly re-run
        groups.append(GroupReplication(algorithm, task, sign, stored, verdicts["rerun"].get(group, {})))
    return Replication(list(out.values()), groups, time.perf_counter() - started)
