"""Grid commands: run, resume, status, export, db upgrade. Thin: the library does the work."""

from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from tdterm_cli.app import app, fail

db_app = typer.Typer(help="Database maintenance.", no_args_is_help=True)
app.add_typer(db_app, name="db")

DB_HELP = "Results database: a path (SQLite) or an SQLAlchemy URL."


def _open_store(db: str, *, must_exist: bool, allow_empty: bool = True, upgrade: bool = False):
    """Open a results database; with ``upgrade``, one of an older schema is migrated first."""
    from tdterm.store import DatabaseError, Store

    try:
        store = Store(db, must_exist=must_exist)
        current = store.check_schema(allow_empty=allow_empty or upgrade)
        if upgrade:
            if current is None and not allow_empty:
                store.check_schema(allow_empty=False)
            store.upgrade()
        store.check_schema(allow_empty=allow_empty)
    except DatabaseError as exc:
        raise fail(str(exc))
    return store


def _default_checkpoint_dir(store) -> Path:
    if store.path is not None:
        return store.path.with_name(store.path.name + ".checkpoints")
    return Path("tdterm-checkpoints")


def _check_launch_options(workers: Optional[int], max_attempts: int, checkpoint_every: int,
                          seed_batch: int = 1) -> Optional[int]:
    if seed_batch < 1:
        raise fail(f"--seed-batch must be at least 1, got {seed_batch}")
    if workers is not None and workers < 1:
        raise fail(f"--workers must be at least 1, got {workers}")
    if max_attempts < 1:
        raise fail(f"--max-attempts must be at least 1, got {max_attempts}")
    if checkpoint_every < 0:
        raise fail(f"--checkpoint-every must be 0 (never) or more, got {checkpoint_every}")
    return workers


def _launch(store, *, workers: int, max_attempts: int, checkpoint_dir: Optional[Path],
            checkpoint_every: int, executor: str, scheduler: Optional[str],
            local_cluster: Optional[int], stale_after: float, seed_batch: int = 1) -> None:
    from tdterm.execution.driver import drive
    from tdterm_cli.progress import GridReporter

    checkpoint_dir = checkpoint_dir or _default_checkpoint_dir(store)
    if executor == "local":
        from tdterm.execution.local import LocalExecutor

        ex = LocalExecutor(checkpoint_dir, checkpoint_every)
        workers = workers or os.cpu_count() or 1
    elif executor == "dask":
        try:
            from tdterm.execution.dask import DaskExecutor
        except ImportError as exc:
            raise fail(f"--executor dask needs the 'dist' extra: pip install 'tdterm[dist]' ({exc})")
        if (scheduler is None) == (local_cluster is None):
            raise fail("--executor dask needs exactly one of --scheduler tcp://HOST:PORT or --local-cluster N")
        try:
            ex = DaskExecutor(checkpoint_dir, checkpoint_every, scheduler=scheduler,
                              local_cluster=local_cluster)
        except ValueError as exc:
            raise fail(str(exc))
        except (OSError, TimeoutError) as exc:
            raise fail(f"cannot reach the Dask scheduler {scheduler}: {exc}")
        workers = ex.slots(workers)
    else:
        raise fail(f"unknown executor {executor!r}; known: local, dask")
    with GridReporter(store) as reporter:
        summary = drive(store, ex, workers=workers, max_attempts=max_attempts,
                        stale_after=stale_after, reporter=reporter, seed_batch=seed_batch)
    if summary.recovered:
        typer.echo(f"{len(summary.recovered)} interrupted runs (driver gone or heartbeat stale) went back "
                   "to pending and ran again", err=True)
    counts = store.counts()
    typer.echo(f"grid: {counts['done']} done, {counts['running']} running, {counts['pending']} pending, "
               f"{counts['failed']} failed", err=True)
    if summary.interrupted:
        typer.echo(f"interrupted: {len(summary.released)} running runs went back to pending; "
                   f"continue with: tdterm resume --db {store.display_url}", err=True)
        raise typer.Exit(130)
    if counts["failed"]:
        raise typer.Exit(1)


# The launching options shared by `run` and `resume`.
Db = Annotated[str, typer.Option("--db", help=DB_HELP)]
Workers = Annotated[Optional[int], typer.Option("--workers", help="Runs at once (default: the core count).")]
MaxAttempts = Annotated[int, typer.Option("--max-attempts", help="Attempts per run before it stays failed.")]
CheckpointDir = Annotated[Optional[Path], typer.Option(
    "--checkpoint-dir", help="Where runs checkpoint (default: beside the database).")]
CheckpointEvery = Annotated[int, typer.Option("--checkpoint-every", help="Checkpoint every K episodes (0: never).")]
Executor = Annotated[str, typer.Option("--executor", help="local (subprocesses on this machine) or dask.")]
Scheduler = Annotated[Optional[str], typer.Option("--scheduler", help="Dask scheduler address tcp://HOST:PORT.")]
LocalCluster = Annotated[Optional[int], typer.Option("--local-cluster", help="Start a Dask LocalCluster of N workers.")]
StaleAfter = Annotated[float, typer.Option(
    "--stale-after", help="Seconds without a heartbeat before a running run is taken back.")]
SeedBatch = Annotated[int, typer.Option(
    "--seed-batch", help="Train up to N seeds of one SAC grid cell together in one process (stacked "
    "networks: faster per seed, most with precision=bf16; each seed's numbers are unchanged).")]


@app.command()
def run(
    spec: Optional[Path] = typer.Argument(None, help="Grid spec (TOML); default: the quick preset."),
    preset: Optional[str] = typer.Option(None, "--preset", help="A preset grid by name (see --list-presets)."),
    db: Db = "experiments.db",
    workers: Workers = None,
    max_attempts: MaxAttempts = 3,
    checkpoint_dir: CheckpointDir = None,
    checkpoint_every: CheckpointEvery = 25,
    executor: Executor = "local",
    scheduler: Scheduler = None,
    local_cluster: LocalCluster = None,
    stale_after: StaleAfter = 300.0,
    seed_batch: SeedBatch = 1,
    list_presets: bool = typer.Option(False, "--list-presets", help="List the presets and exit."),
) -> None:
    """Run a method x task x reward-sign x seed grid, storing every result in the database."""
    from tdterm.grid import PRESETS, SpecError, load_spec
    from tdterm.grid import preset as get_preset

    if list_presets:
        from rich.console import Console
        from rich.table import Table

        table = Table(title="tdterm presets")
        for col in ("preset", "runs", "episodes", "max steps", "seeds", "core-hours (estimate)"):
            table.add_column(col)
        for name in PRESETS:
            g = get_preset(name)
            table.add_row(name, str(len(g.runs())), str(g.episodes), str(g.max_steps or "—"),
                          str(len(g.seeds)), f"{g.core_hours():.1f}")
        Console().print(table)
        typer.echo("core-hours: every episode at its time limit, at one core's measured rate per algorithm")
        return
    workers = _check_launch_options(workers, max_attempts, checkpoint_every, seed_batch)
    if spec is not None and preset is not None:
        raise fail("give a spec file or --preset, not both")
    try:
        grid = load_spec(spec) if spec is not None else get_preset(preset or "quick")
    except SpecError as exc:
        raise fail(str(exc))
    store = _open_store(db, must_exist=False)
    from tdterm.store import DatabaseError
    from tdterm.training import code_version

    try:
        store.upgrade()
    except DatabaseError as exc:
        raise fail(str(exc))
    grid_id, new = store.add_grid(grid, code_version=code_version())
    typer.echo(f"grid {grid_id} ({grid.name}): {len(grid.runs())} runs, {new} new to {store.display_url}", err=True)
    _launch(store, workers=workers, max_attempts=max_attempts, checkpoint_dir=checkpoint_dir,
            checkpoint_every=checkpoint_every, executor=executor, scheduler=scheduler,
            local_cluster=local_cluster, stale_after=stale_after, seed_batch=seed_batch)


@app.command()
def resume(
    db: Db = "experiments.db",
    workers: Workers = None,
    max_attempts: MaxAttempts = 3,
    checkpoint_dir: CheckpointDir = None,
    checkpoint_every: CheckpointEvery = 25,
    executor: Executor = "local",
    scheduler: Scheduler = None,
    local_cluster: LocalCluster = None,
    stale_after: StaleAfter = 300.0,
    seed_batch: SeedBatch = 1,
) -> None:
    """Continue the grid stored in the database after a crash; done runs are never run again."""
    workers = _check_launch_options(workers, max_attempts, checkpoint_every, seed_batch)
    store = _open_store(db, must_exist=True, allow_empty=False, upgrade=True)
    retried = store.retry_failed(max_attempts=max_attempts)
    typer.echo(f"resume: {retried} failed runs back to pending", err=True)
    _launch(store, workers=workers, max_attempts=max_attempts, checkpoint_dir=checkpoint_dir,
            checkpoint_every=checkpoint_every, executor=executor, scheduler=scheduler,
            local_cluster=local_cluster, stale_after=stale_after, seed_batch=seed_batch)


@app.command()
def status(
    db: Db = "experiments.db",
    as_json: bool = typer.Option(False, "--json", help='Print {"pending": n, "running": n, "done": n, "failed": n}.'),
) -> None:
    """Counts of runs by status, and the failures with their error tails."""
    store = _open_store(db, must_exist=True, allow_empty=False)
    counts = store.counts()
    if as_json:
        typer.echo(json.dumps(counts))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"tdterm status: {store.display_url}")
    for key in counts:
        table.add_column(key, justify="right")
    table.add_row(*[str(v) for v in counts.values()])
    console.print(table)
    for run in store.failures():
        tail = (run.error_tail or "").strip().splitlines()[-6:]
        console.print(f"[red]failed[/red] run {run.id} {run.algorithm}/{run.handler} {run.task} "
                      f"{run.reward_sign} seed {run.seed} after {run.attempts} attempts:")
        for line in tail:
            console.print("    " + line, markup=False, highlight=False)


@app.command()
def export(
    db: Db = "experiments.db",
    fmt: str = typer.Option("csv", "--format", help="csv or parquet."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output file (csv default: stdout)."),
) -> None:
    """One row per run: algorithm, handler, task, reward_sign, seed, status, test_median, ..."""
    if fmt not in ("csv", "parquet"):
        raise fail(f"unknown format {fmt!r}; known: csv, parquet")
    if fmt == "parquet" and out is None:
        raise fail("--format parquet needs --out FILE")
    store = _open_store(db, must_exist=True, allow_empty=False)
    from tdterm.store import RECORD_COLUMNS

    columns = [c for c in RECORD_COLUMNS if c != "id"]
    records = store.run_records()
    if fmt == "csv":  # the csv module: pandas would be most of this command's start-up
        import csv

        with (open(out, "w", newline="") if out is not None else contextlib.nullcontext(sys.stdout)) as stream:
            writer = csv.writer(stream, lineterminator="\n")
            writer.writerow(columns)
            writer.writerows([("" if r[c] is None else r[c]) for c in columns] for r in records)
    else:
        try:
            import pandas as pd

            pd.DataFrame(records, columns=RECORD_COLUMNS)[columns].to_parquet(out, index=False)
        except ImportError as exc:
            raise fail(f"--format parquet needs the 'parquet' extra: pip install 'tdterm[parquet]' ({exc})")
    if out is not None:
        typer.echo(f"wrote {len(records)} runs to {out}", err=True)


@db_app.command("upgrade")
def db_upgrade(db: Db = "experiments.db") -> None:
    """Create the results database or bring its schema to this tdterm's version."""
    from tdterm.store import DatabaseError

    store = _open_store(db, must_exist=False)
    try:
        before = store.current_revision()
        head = store.upgrade()
    except DatabaseError as exc:
        raise fail(str(exc))
    typer.echo(f"database {store.display_url}: schema {before or 'empty'} -> {head}"
               if before != head else f"database {store.display_url}: schema already at {head}")
