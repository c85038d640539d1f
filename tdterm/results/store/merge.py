"""Another results database's finished runs into this one (``tdterm db merge``): results made on
several machines, or by several grids, gathered in one database.

Runs are matched by their key (algorithm, handler, task, sign, seed, configuration hash): a run
new here is added with its policy and the grids that hold it; a pending or failed one here
takes the other's result; one finished here is kept (and a different test median is said). The
other database is input like any other: each of its runs is checked against its own stored
configuration -- its key and hyperparameters must be the ones that configuration gives today,
its test median the median of its test returns -- and one that does not match is left out,
named. Nothing is imported from it: a run naming plug-in modules is copied, not re-run.
"""

from __future__ import annotations

import io
import json
import math
import statistics
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import delete, select, type_coerce, update
from sqlalchemy.orm import Session
from sqlalchemy.types import NullType

from tdterm.core.runs import RunConfig, check_count, check_lam, check_seed, check_truncation, run_key
from tdterm.results.store.engine import DatabaseError, updated, utcnow
from tdterm.results.store.models import MAX_GRID_NAME, MAX_NAME, Grid, GridRun, Policy, Run
from tdterm.results.store.rows import parse_time, read_runs

__all__ = ["MergeReport", "check_source_run", "merge_runs"]

# Columns of a run that belong to a claim in the other database, not to its result.
_CLAIM_COLUMNS = ("id", "claim_token", "pid")
_KEY = ("algorithm", "handler", "task", "reward_sign", "seed", "config_hash")
CHUNK = 200  # runs per write transaction


@dataclass
class MergeReport:
    added: int = 0  # new to this database
    completed: int = 0  # pending or failed here, finished with the other's result
    kept: int = 0  # finished here already
    unfinished: int = 0  # pending, running or failed there: nothing to merge yet
    left_out: list[str] = field(default_factory=list)  # a line each: the other's id and why
    differ: list[str] = field(default_factory=list)  # finished in both with different test medians
    busy: list[str] = field(default_factory=list)  # running here: left to its driver


def _finite_numbers(value: Any) -> bool:
    return isinstance(value, list) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value
    )


def check_source_run(run: Run) -> str | None:
    """Why the other database's finished run cannot be merged (a line), or None."""
    for name in ("config", "hyperparameters"):
        if not isinstance(getattr(run, name), dict):
            return f"its stored {name} is not a JSON object"
    if not all(isinstance(getattr(run, c), str) and len(getattr(run, c)) <= MAX_NAME for c in ("handler", "task")):
        return f"its handler or task is not a name of at most {MAX_NAME} characters"
    try:
        config = RunConfig.from_dict(run.config)
        check_seed(config.seed)
        for name in ("episodes", "test_episodes", "max_steps"):
            check_count(name, getattr(config, name), optional=name == "max_steps")
        check_lam(config.lam)
        check_truncation(config.truncation)
        key, hyperparameters = run_key(config), config.hyperparameters()
    except (TypeError, ValueError, KeyError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return f"its stored configuration cannot be read: {first}"
    if key != tuple(getattr(run, c) for c in _KEY):
        return "its key is not the one its stored configuration gives"
    if hyperparameters != run.hyperparameters:
        return "its hyperparameters are not the ones its stored configuration gives"
    budget = (config.episodes, config.max_steps, config.test_episodes)
    if budget != (run.episodes_budget, run.max_steps, run.test_episodes):
        return "its budget columns are not its configuration's"
    if not _finite_numbers(run.test_returns):
        return "its test returns are not a list of finite numbers"
    if run.test_median is None:
        if run.diverged_episode is None:
            return "it has no test median and did not diverge"
    elif not run.test_returns or statistics.median(run.test_returns) != run.test_median:
        return "its test median is not the median of its test returns"
    return None


def _columns(run: Run) -> dict:
    return {c.key: getattr(run, c.key) for c in Run.__table__.columns if c.key not in _CLAIM_COLUMNS}


def _same_grid(a: Grid, b: Grid) -> bool:
    return (a.name, a.code_version, a.created_at, a.spec) == (b.name, b.code_version, b.created_at, b.spec)


def _read_source(source, wanted, report):
    """The other database's finished runs (each row checked: :func:`.rows.read_runs`), its
    grids and which grids hold which runs."""
    with source.session() as s:
        statuses = [(i, st) for i, st in s.execute(select(Run.id, Run.status)).all() if wanted is None or i in wanted]
        report.unfinished = sum(st != "done" for _, st in statuses)
        finished = {i for i, st in statuses if st == "done"}
        # Only the finished runs' whole rows (diagnostics and all) are read.
        rows = read_runs(s, where=[Run.status == "done"])
        runs = [r for r in rows.runs if r.id in finished]
        left_out = [line for i, line in zip(rows.malformed_ids, rows.malformed) if wanted is None or i in wanted]
        grids = {}
        columns = (Grid.id, Grid.name, Grid.spec, Grid.code_version, type_coerce(Grid.created_at, NullType()))
        for grid_id, name, spec, code, created in s.execute(select(*columns)).all():
            try:
                created = parse_time(created)
            except ValueError:
                created = None
            if isinstance(spec, str):
                try:
                    spec = json.loads(spec)
                except ValueError:
                    spec = None
            grids[grid_id] = Grid(id=grid_id, name=str(name), spec=spec if isinstance(spec, dict) else {},
                                  code_version=str(code)[:100], created_at=created or utcnow())  # fmt: skip
        links: dict[int, list[int]] = {}
        for run_id, grid_id in s.execute(select(GridRun.run_id, GridRun.grid_id).order_by(GridRun.grid_id)).all():
            links.setdefault(run_id, []).append(grid_id)
    return runs, grids, links, left_out


def _policies(source, ids: list[int]) -> tuple[dict[int, bytes], list[str]]:
    """The other database's policies of runs ``ids``: bytes whose archive directory reads,
    each; another value is left out, named (its run is merged without a policy)."""
    out, bad = {}, []
    with source.session() as s:
        rows = s.execute(
            select(Policy.run_id, type_coerce(Policy.data, NullType())).where(Policy.run_id.in_(ids))
        ).all()
    for run_id, data in rows:
        if not isinstance(data, (bytes, bytearray, memoryview)) or not _is_zip(bytes(data)):
            bad.append(f"run {run_id}: its stored policy is not a policy file; merged without it")
            continue
        out[run_id] = bytes(data)
    return out, bad


def _is_zip(data: bytes) -> bool:
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            return bool(archive.infolist())
    except (zipfile.BadZipFile, ValueError, OSError):
        return False


def merge_runs(source, target, ids: Iterable[int] | None = None) -> MergeReport:
    """Merge ``source``'s finished runs (those of ``ids``, or all) into ``target`` (Stores;
    ``source`` is only read). Idempotent: merging again adds nothing."""
    report = MergeReport()
    wanted = None if ids is None else set(ids)
    try:
        runs, grids, links, left_out = _read_source(source, wanted, report)
    except DatabaseError:
        raise
    except Exception as exc:  # a damaged file: named as the other database, not this one
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise DatabaseError(f"cannot read {source.display_url}: {type(exc).__name__}: {first}") from None
    report.left_out += left_out
    good = []
    for run in runs:
        why = check_source_run(run)
        if why is None:
            good.append(run)
        else:
            report.left_out.append(f"run {run.id}: {why}; left out")
    target_grids: dict[int, int] = {}  # the other's grid id -> this database's

    def grid_here(s: Session, grid_id: int, known: dict[int, int]) -> int:
        if grid_id not in known:
            theirs = grids[grid_id]
            name = str(theirs.name)[:MAX_GRID_NAME]
            same = [g for g in s.scalars(select(Grid).where(Grid.name == name)).all() if _same_grid(g, theirs)]
            if same:
                known[grid_id] = same[0].id
            else:
                mine = Grid(name=name, spec=theirs.spec, code_version=theirs.code_version, created_at=theirs.created_at)
                s.add(mine)
                s.flush()
                known[grid_id] = mine.id
        return known[grid_id]

    for start in range(0, len(good), CHUNK):
        chunk = good[start : start + CHUNK]
        policies, bad = _policies(source, [r.id for r in chunk])
        report.left_out += bad

        def write(s: Session, chunk=chunk, policies=policies) -> tuple[MergeReport, dict]:
            # A retried transaction starts again from the grids known before it.
            step, known = MergeReport(), dict(target_grids)
            for run in chunk:
                match = [getattr(Run, c) == getattr(run, c) for c in _KEY]
                here = s.execute(select(Run).where(*match)).scalar_one_or_none()
                if here is not None and here.status == "done":
                    step.kept += 1
                    if here.test_median != run.test_median:
                        step.differ.append(
                            f"run {run.id}: finished here too (run {here.id}) with test median "
                            f"{here.test_median} against its {run.test_median}; this database's is kept"
                        )
                    run_id = here.id
                elif here is not None and here.status == "running":
                    step.busy.append(f"run {run.id}: running here (run {here.id}); left to its driver")
                    continue
                elif here is not None:  # pending or failed: the other's result finishes it
                    result = {k: v for k, v in _columns(run).items() if k not in (*_KEY, "config", "hyperparameters")}
                    waiting = (Run.id == here.id, Run.status.in_(("pending", "failed")))
                    if not updated(s, update(Run).where(*waiting).values(**result, claim_token=None, pid=None)):
                        step.busy.append(f"run {run.id}: claimed here meanwhile (run {here.id}); left to its driver")
                        continue
                    s.execute(delete(Policy).where(Policy.run_id == here.id))
                    if run.id in policies:
                        s.add(Policy(run_id=here.id, data=policies[run.id]))
                    run_id = here.id
                    step.completed += 1
                else:
                    mine = Run(**_columns(run))
                    s.add(mine)
                    s.flush()
                    if run.id in policies:
                        s.add(Policy(run_id=mine.id, data=policies[run.id]))
                    run_id = mine.id
                    step.added += 1
                for grid_id in links.get(run.id, []):
                    _link(s, grid_here(s, grid_id, known), run_id)
            return step, known

        step, known = target._write(write)
        target_grids.update(known)
        report.added += step.added
        report.completed += step.completed
        report.kept += step.kept
        report.differ += step.differ
        report.busy += step.busy
    return report


def _link(s: Session, grid_id: int, run_id: int) -> None:
    exists = s.execute(select(GridRun).where(GridRun.grid_id == grid_id, GridRun.run_id == run_id)).first()
    if exists is None:
        s.add(GridRun(grid_id=grid_id, run_id=run_id))
