"""Grid commands: run, resume, status, export, db upgrade. Thin: the library does the work."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import typer

from tdterm_cli.common import (
    AllowPlugins,
    Db,
    GridName,
    Where,
    check_out,
    consent_to_plugins,
    fail,
    open_store,
    printable,
    replacing,
    selected_records,
    store_errors,
    upgrade_store,
)


def _default_checkpoint_dir(store) -> Path:
    if store.path is not None:
        return store.path.with_name(store.path.name + ".checkpoints")
    return Path("tdterm-checkpoints")


# More processes than this per core only thrash: each run holds one core (torch, one thread).
WORKERS_PER_CORE = 4


@dataclass(frozen=True)
class Launch:
    """The launching options `run` and `resume` share, checked (:func:`_check_launch`)."""

    workers: Optional[int]
    max_attempts: int
    checkpoint_dir: Optional[Path]
    checkpoint_every: int
    checkpoint_seconds: float
    executor: str
    scheduler: Optional[str]
    local_cluster: Optional[int]
    stale_after: float
    seed_batch: int
    stack: Optional[int]  # None: chosen from the grid and the workers (driver.choose_stack)
    tensorboard: Optional[Path]


def _check_launch(launch: Launch) -> Launch:
    """Every launch option checked before the database is touched; the workers capped for the
    local executor."""
    import dataclasses
    import math

    x = launch
    if x.seed_batch < 1:
        raise fail(f"--seed-batch must be at least 1, got {x.seed_batch}")
    if x.stack is not None and x.stack < 1:
        raise fail(f"--stack must be at least 1, got {x.stack}")
    if x.stack is not None and x.stack > 1 and x.seed_batch > 1:
        raise fail("give --seed-batch (seeds of one cell) or --stack (runs across cells), not both")
    if x.workers is not None and x.workers < 1:
        raise fail(f"--workers must be at least 1, got {x.workers}")
    if x.max_attempts < 1:
        raise fail(f"--max-attempts must be at least 1, got {x.max_attempts}")
    if x.checkpoint_every < 0:
        raise fail(f"--checkpoint-every must be 0 (never) or more, got {x.checkpoint_every}")
    if not (math.isfinite(x.checkpoint_seconds) and x.checkpoint_seconds >= 0):
        raise fail(f"--checkpoint-seconds must be 0 or more seconds, got {x.checkpoint_seconds}")
    if not (math.isfinite(x.stale_after) and x.stale_after > 0):
        raise fail(f"--stale-after must be a positive number of seconds, got {x.stale_after}")
    from tdterm.execution.base import EXECUTORS

    if x.executor not in EXECUTORS:
        raise fail(f"unknown executor {x.executor!r}; known: {', '.join(EXECUTORS)}")
    if x.executor == "dask":
        if (x.scheduler is None) == (x.local_cluster is None):
            raise fail("--executor dask needs exactly one of --scheduler tcp://HOST:PORT or --local-cluster N")
        if x.local_cluster is not None and x.local_cluster < 1:
            raise fail(f"--local-cluster must be at least 1, got {x.local_cluster}")
    elif x.scheduler is not None or x.local_cluster is not None:
        raise fail("--scheduler and --local-cluster need --executor dask")
    if x.tensorboard is not None:
        _check_tensorboard(x.tensorboard)
    if x.executor == "local" and x.workers is not None:
        cap = WORKERS_PER_CORE * (os.cpu_count() or 1)
        if x.workers > cap:
            typer.echo(
                f"--workers {x.workers} capped at {cap} ({WORKERS_PER_CORE} per core: each run holds a core)", err=True
            )
            return dataclasses.replace(x, workers=cap)
    return x


def _check_checkpoint_dir(path: Path) -> Path:
    """The checkpoint folder exists (or can be made) and takes files, checked before any run
    is claimed: a run must never be left 'running' because its folder was unusable."""
    import tempfile

    if path.exists() and not path.is_dir():
        raise fail(f"--checkpoint-dir {str(path)!r} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise fail(f"cannot write checkpoints to {str(path)!r}: {exc.strerror or exc}")
    return path


def _executor_options(executor: str, scheduler: Optional[str], local_cluster: Optional[int]) -> dict:
    """The command-line options an executor takes (checked in _check_launch)."""
    return {"scheduler": scheduler, "local_cluster": local_cluster} if executor == "dask" else {}


def _make_executor(store, launch: Launch):
    from tdterm.execution.base import load_executor

    checkpoint_dir = _check_checkpoint_dir(launch.checkpoint_dir or _default_checkpoint_dir(store))
    scheduler = launch.scheduler
    options = _executor_options(launch.executor, scheduler, launch.local_cluster)
    if launch.tensorboard is not None:
        options["tensorboard"] = launch.tensorboard
    options["checkpoint_seconds"] = launch.checkpoint_seconds
    try:
        return load_executor(launch.executor, checkpoint_dir, launch.checkpoint_every, **options)
    except (ImportError, ValueError) as exc:
        raise fail(str(exc))
    except Exception as exc:  # OSError, TimeoutError, distributed's CommClosedError ...
        where = scheduler if scheduler is not None else "a local cluster"
        first = str(exc).splitlines()[0] if str(exc) else ""
        raise fail(f"cannot reach the Dask scheduler {where}: {type(exc).__name__}: {first}")


def _check_tensorboard(path: Path) -> Path:
    from tdterm.tensorboard import EXTRA_HINT, available

    if not available():
        raise fail(EXTRA_HINT)
    if path.exists() and not path.is_dir():
        raise fail(f"--tensorboard {str(path)!r} is a file, not a folder")
    # The folder, or the folder it goes in, must exist and be writable: checked before the
    # database is written, so that a bad path is one line, not a run failed in every attempt.
    folder = path if path.exists() else path.absolute().parent
    if not folder.is_dir():
        raise fail(f"--tensorboard {str(path)!r}: the folder {str(folder)!r} does not exist")
    try:
        path.mkdir(exist_ok=True)  # the folder itself, never a chain of them
        probe = path / f".tdterm-write-check-{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise fail(f"--tensorboard {str(path)!r} cannot be written: {exc.strerror}")
    return path


def _resume_hint(store) -> str:
    import shlex

    hint = f"tdterm resume --db {shlex.quote(store.hint_url)}"
    if store.hint_needs_password:
        hint += "  (the password is left out: set PGPASSWORD or use ~/.pgpass)"
    return hint


def _launch(store, ex, launch: Launch) -> None:
    from tdterm.execution.driver import drive
    from tdterm.store import redact
    from tdterm_cli.progress import GridReporter

    workers = ex.slots(launch.workers)
    _warn_slow_precision(store)
    _print_estimate(store, workers)
    stack = launch.stack
    if stack is None:
        from tdterm.execution.driver import DEFAULT_STACK, choose_stack

        pending = store.claimable_algorithms(max_attempts=launch.max_attempts)
        stack = 1 if launch.seed_batch > 1 else choose_stack(pending, workers)
        if stack > 1:
            typer.echo(
                f"stacking up to {stack} SAC runs of one task a process (the default: at most {DEFAULT_STACK}, "
                f"enough processes for {workers} workers; --stack 1: one run a process)",
                err=True,
            )
    try:
        with GridReporter(store) as reporter:
            summary = drive(
                store,
                ex,
                workers=workers,
                max_attempts=launch.max_attempts,
                stale_after=launch.stale_after,
                reporter=reporter,
                seed_batch=launch.seed_batch,
                stack=stack,
            )
    except Exception as exc:
        from sqlalchemy.exc import SQLAlchemyError

        if not isinstance(exc, (SQLAlchemyError, OSError)):
            raise
        first = str(exc).splitlines()[0] if str(exc) else ""
        typer.echo(redact(f"error: the grid stopped: {type(exc).__name__}: {first}"), err=True)
        typer.echo(
            "finished results stay in the checkpoint folder until the database holds them; "
            f"continue with: {_resume_hint(store)}",
            err=True,
        )
        raise typer.Exit(1)
    if summary.recovered:
        typer.echo(
            f"{len(summary.recovered)} interrupted runs (driver gone or heartbeat stale) went back "
            "to pending and ran again",
            err=True,
        )
    counts = store.counts()
    typer.echo(
        f"grid: {counts['done']} done, {counts['running']} running, {counts['pending']} pending, "
        f"{counts['failed']} failed",
        err=True,
    )
    if summary.interrupted:
        typer.echo(
            f"interrupted: {len(summary.released)} running runs went back to pending, each to continue from "
            "its last checkpoint; "
            f"continue with: {_resume_hint(store)}",
            err=True,
        )
        raise typer.Exit(130)
    stranded = store.stranded(max_attempts=launch.max_attempts)
    if stranded:
        typer.echo(
            f"{stranded} pending runs will not run: they have used their {launch.max_attempts} attempts; "
            f"give them more with --max-attempts N (N > {launch.max_attempts})",
            err=True,
        )
        raise typer.Exit(1)
    if counts["failed"]:
        raise typer.Exit(1)


# The launching options shared by `run` and `resume`.
Workers = Annotated[Optional[int], typer.Option("--workers", help="Runs at once (default: the core count).")]
MaxAttempts = Annotated[int, typer.Option("--max-attempts", help="Attempts per run before it stays failed.")]
CheckpointDir = Annotated[
    Optional[Path], typer.Option("--checkpoint-dir", help="Where runs checkpoint (default: beside the database).")
]
CheckpointEvery = Annotated[int, typer.Option("--checkpoint-every", help="Checkpoint every K episodes (0: never).")]
CheckpointSeconds = Annotated[
    float,
    typer.Option(
        "--checkpoint-seconds",
        help="At most one checkpoint a run in this many seconds of wall time (runs of very short episodes "
        "would otherwise spend their time saving); 0: every K episodes.",
    ),
]
Executor = Annotated[
    str, typer.Option("--executor", help="local (subprocesses on this machine) or dask (a Dask cluster).")
]
Scheduler = Annotated[Optional[str], typer.Option("--scheduler", help="Dask scheduler address tcp://HOST:PORT.")]
LocalCluster = Annotated[Optional[int], typer.Option("--local-cluster", help="Start a Dask LocalCluster of N workers.")]
StaleAfter = Annotated[
    float, typer.Option("--stale-after", help="Seconds without a heartbeat before a running run is taken back.")
]
SeedBatch = Annotated[
    int,
    typer.Option(
        "--seed-batch",
        help="Train up to N seeds of one SAC grid cell together in one process (stacked "
        "networks: faster per seed, most with precision=bf16; each seed's numbers are unchanged).",
    ),
]
Stack = Annotated[
    Optional[int],
    typer.Option(
        "--stack",
        help="Train up to N SAC runs of one task and learner setting together in one process, across cells "
        "(handlers, signs, lambdas, seeds, budgets; each run's numbers are unchanged). Default: up to 8, "
        "fewer where the grid would not fill --workers processes; 1: one run a process.",
        show_default=False,
    ),
]
TensorBoard = Annotated[
    Optional[Path],
    typer.Option(
        "--tensorboard",
        help="Also write each run's per-episode diagnostics live as TensorBoard event files under this "
        "folder, one subfolder per run (the 'tensorboard' extra).",
    ),
]


def run(
    spec: Optional[Path] = typer.Argument(None, help="Grid spec (TOML); default: the quick preset."),
    preset: Optional[str] = typer.Option(None, "--preset", help="A preset grid by name (see --list-presets)."),
    db: Db = "experiments.db",
    workers: Workers = None,
    max_attempts: MaxAttempts = 3,
    checkpoint_dir: CheckpointDir = None,
    checkpoint_every: CheckpointEvery = 25,
    checkpoint_seconds: CheckpointSeconds = 60.0,
    executor: Executor = "local",
    scheduler: Scheduler = None,
    local_cluster: LocalCluster = None,
    stale_after: StaleAfter = 300.0,
    seed_batch: SeedBatch = 1,
    stack: Stack = None,
    tensorboard: TensorBoard = None,
    allow_plugins: AllowPlugins = None,
    precision: Optional[str] = typer.Option(
        None,
        "--precision",
        help="fp32, bf16 or auto for every learner of the grid, over what the spec or preset sets (SAC's "
        "default is auto: bf16 where this CPU's bf16 products are faster than fp32's, else fp32; "
        "--precision fp32 --stack 1 is the reference path). Part of each run's configuration: fp32 and "
        "bf16 runs are different runs.",
        show_default=False,
    ),
    list_presets: bool = typer.Option(False, "--list-presets", help="List the presets and exit."),
) -> None:
    """Run a method x task x reward-sign x seed grid, storing every result in the database."""
    from tdterm.grid import PRESETS, SpecError, load_spec
    from tdterm.grid import preset as get_preset

    if list_presets:
        from tdterm.execution.driver import DEFAULT_STACK
        from tdterm_cli.machine_commands import ensure_rates
        from tdterm_cli.progress import short_count

        ensure_rates(reason="--list-presets")

        cores = os.cpu_count() or 1
        rows = [("preset", "runs", "budget", "seeds", "core-h", f"h, {cores} cores", "sweeps")]
        for name in PRESETS:
            g = get_preset(name)
            sweeps = "; ".join(f"{k} {'/'.join(f'{v:g}' if isinstance(v, float) else str(v) for v in vs)}"
                               for k, vs in g.sweeps().items()) or "—"  # fmt: skip
            # The binding budget: a step budget where one is set (the episodes then never bind).
            texts = {}
            for algo in g.algorithms:
                for task in g.tasks:
                    episodes, max_steps, _ = g.budget_for(algo, task)
                    texts.setdefault(algo, set()).add(
                        f"{short_count(max_steps)} steps" if max_steps else f"{episodes} episodes"
                    )
            if len({t for v in texts.values() for t in v}) == 1:
                budget = next(iter(texts[g.algorithms[0]]))
            else:
                budget = ", ".join(f"{a} {'/'.join(sorted(v))}" for a, v in texts.items())
            hours, wall = g.core_hours(workers=cores)
            rows.append((name, str(len(g.runs())), budget, str(len(g.seeds)), f"{hours:.1f}", f"{wall:.1f}",
                         sweeps))  # fmt: skip
        # Plain aligned text: a boxed table cut names and numbers at 80 columns.
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
        right = {1, 3, 4, 5}
        for r in rows:
            cells = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))]
            typer.echo("  ".join(cells) + "  " + r[-1])
        from tdterm.estimate import source
        from tdterm.machine import resolve_precision

        typer.echo(
            "core-h: the runs' steps (their step budget, else every episode at its time limit) and test episodes "
            f"at the rates measured per task and learner (SAC stacked {DEFAULT_STACK} a process, in "
            f"{resolve_precision('auto')}: what precision 'auto' resolves to on this CPU), two runs at once; "
            f"{source()}; h, {cores} cores: wall hours with {cores} workers"
        )
        return
    launch = _check_launch(Launch(workers, max_attempts, checkpoint_dir, checkpoint_every, checkpoint_seconds,
                                  executor, scheduler, local_cluster, stale_after, seed_batch, stack,
                                  tensorboard))  # fmt: skip
    if spec is not None and preset is not None:
        raise fail("give a spec file or --preset, not both")
    try:
        grid = load_spec(spec) if spec is not None else get_preset(preset or "quick")
        if precision is not None:
            grid = grid.with_precision(precision)
    except SpecError as exc:
        raise fail(str(exc))
    from tdterm.training import budget_warnings, code_version

    for line in budget_warnings(grid.runs()):
        typer.echo(f"warning: {line}", err=True)
    store = open_store(db, must_exist=False, writable=True)
    ex = _make_executor(store, launch)
    # Nothing was written before this point: every bad input above leaves the database as it was.
    upgrade_store(store, db)
    with store_errors(db):
        grid_id, new = store.add_grid(grid, code_version=code_version())
    typer.echo(f"grid {grid_id} ({grid.name}): {len(grid.runs())} runs, {new} new to {store.display_url}", err=True)
    _print_precisions(grid)
    consent_to_plugins(allow_plugins, store.unfinished_configs())  # other grids' runs of this database
    _launch(store, ex, launch)


def _print_precisions(grid) -> None:
    """Say what precision each learner of a new grid trains in, where 'auto' chose it."""
    from tdterm.learners.registry import ALGORITHMS

    chosen = [f"{a} {grid.overrides(a)['precision']}" for a in grid.algorithms
              if ALGORITHMS[a].grid_precision == "auto" and "precision" in grid.overrides(a)]  # fmt: skip
    if chosen:
        from tdterm.machine import BF16_MIN_SPEEDUP

        typer.echo(
            f"precision: {', '.join(chosen)} (auto and unset precisions are bf16 only where this CPU's bf16 "
            f"products are at least {BF16_MIN_SPEEDUP:g}x as fast as fp32's; stored with each run)",
            err=True,
        )


def resume(
    db: Db = "experiments.db",
    workers: Workers = None,
    max_attempts: MaxAttempts = 3,
    checkpoint_dir: CheckpointDir = None,
    checkpoint_every: CheckpointEvery = 25,
    checkpoint_seconds: CheckpointSeconds = 60.0,
    executor: Executor = "local",
    scheduler: Scheduler = None,
    local_cluster: LocalCluster = None,
    stale_after: StaleAfter = 300.0,
    seed_batch: SeedBatch = 1,
    stack: Stack = None,
    tensorboard: TensorBoard = None,
    allow_plugins: AllowPlugins = None,
) -> None:
    """Continue the grid stored in the database after a crash; done runs are never run again."""
    launch = _check_launch(Launch(workers, max_attempts, checkpoint_dir, checkpoint_every, checkpoint_seconds,
                                  executor, scheduler, local_cluster, stale_after, seed_batch, stack,
                                  tensorboard))  # fmt: skip
    store = open_store(db, must_exist=True, allow_empty=False, writable=True)
    ex = _make_executor(store, launch)
    upgrade_store(store, db)
    consent_to_plugins(allow_plugins, store.unfinished_configs() + [r.config for r in store.failures()])
    retried = store.retry_failed(max_attempts=max_attempts)
    typer.echo(f"resume: {retried} failed runs back to pending", err=True)
    _launch(store, ex, launch)


def status(
    db: Db = "experiments.db",
    as_json: bool = typer.Option(False, "--json", help='Print {"pending": n, "running": n, "done": n, "failed": n}.'),
    run_id: Optional[int] = typer.Option(
        None, "--run", help="One run whole: config, budget, timings, result, provenance (with --json: as JSON)."
    ),
    workers: Optional[int] = typer.Option(
        None, "--workers", min=1, help="Workers the time left is estimated for (default: this machine's cores)."
    ),
) -> None:
    """Counts of runs by status, the failures with their error tails, and the time left."""
    store = open_store(db, must_exist=True, allow_empty=False)
    if run_id is not None:
        from tdterm_cli.run_commands import show_run

        show_run(store, run_id, as_json=as_json)
        return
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
    _print_grids_and_configurations(console, store)
    for line in getattr(store, "malformed", []):
        console.print("warning: " + printable(line), markup=False, highlight=False)
    if counts.get("pending") or counts.get("running"):
        from tdterm_cli.machine_commands import ensure_rates

        ensure_rates(reason="the time left")
    _print_time_left(console, store.unfinished_configs(), workers or os.cpu_count() or 1)
    for run in store.failures():
        tail = (run.error_tail or "").strip().splitlines()[-6:]
        label = printable(f"{run.algorithm}/{run.handler} {run.task} {run.reward_sign}").replace("[", "\\[")
        console.print(f"[red]failed[/red] run {run.id} {label} seed {run.seed} after {run.attempts} attempts:")
        for line in tail:
            console.print("    " + printable(line), markup=False, highlight=False)


def _warn_slow_precision(store) -> None:
    """Before training: runs left in bf16 on a CPU whose bf16 is slow (a grid made on an AMX
    machine, resumed on an AVX2-only one) are said, with the measured factor and what to do."""
    configs = store.unfinished_configs()
    bf16 = sum(1 for c in configs if isinstance(c, dict) and (c.get("overrides") or {}).get("precision") == "bf16")
    if not bf16:
        return
    from tdterm.machine import BF16_MIN_SPEEDUP, bf16_speedup
    from tdterm.provenance import cpu_model

    speedup = bf16_speedup()
    if speedup >= BF16_MIN_SPEEDUP:
        return
    typer.echo(
        f"warning: {bf16} of the {len(configs)} runs left train in bf16, whose matrix products this CPU "
        f"({cpu_model()}) does {1 / speedup:.1f}x slower than fp32 (measured; no AMX or AVX512-BF16): they take "
        "that much longer than where the grid was made. What to do: continue on a CPU with native bf16; or "
        "run the grid anew in fp32 here (tdterm run SPEC --precision fp32 --db NEW.db: fp32 and bf16 runs are "
        "different configurations); or let it run (Ctrl-C stops it without losing work).",
        err=True,
    )


def _print_estimate(store, workers: int) -> None:
    """The run header's estimate of the runs left, from this CPU's rates (calibrated first
    where the shipped rates put it over an hour: then 2 minutes of calibration are worth it)."""
    from tdterm.estimate import grid_seconds, source
    from tdterm.execution.driver import choose_stack
    from tdterm.training import RunConfig

    try:
        runs = [RunConfig.from_dict(c) for c in store.unfinished_configs()]
        if not runs:
            return
        stack = choose_stack([r.algorithm for r in runs], workers)
        _, wall = grid_seconds(runs, workers, stack)
        from tdterm.estimate import rates

        if wall > 3600 and rates()["source"] != "calibrated":
            from tdterm_cli.machine_commands import ensure_rates

            ensure_rates(reason="the estimate of a grid over an hour")
            _, wall = grid_seconds(runs, workers, stack)
    except (KeyError, TypeError, ValueError):
        return
    typer.echo(f"estimate: {len(runs)} runs left, ≈ {wall / 3600:.2f} h of wall time with {workers} "
               f"worker{'s' if workers > 1 else ''} ({source()})", err=True)  # fmt: skip


def _print_time_left(console, configs: list, workers: int) -> None:
    """What the runs not yet done cost on this machine's measured rates (tdterm/estimate.py),
    stacked as `tdterm run` would stack them for ``workers``; nothing where a stored
    configuration is not one this code can estimate (a task or learner it does not know)."""
    if not configs:
        return
    from tdterm.estimate import grid_seconds, source
    from tdterm.execution.driver import choose_stack
    from tdterm.training import RunConfig

    try:
        runs = [RunConfig.from_dict(c) for c in configs]
        stack = choose_stack([r.algorithm for r in runs], workers)
        core, wall = grid_seconds(runs, workers, stack)
    except (KeyError, TypeError, ValueError):
        return
    plural = "s" if workers > 1 else ""
    console.print(
        f"left: {len(runs)} runs (running ones counted whole), ≈ {core / 3600:.1f} core-hours, "
        f"≈ {wall / 3600:.1f} h of wall time with {workers} worker{plural} ({source()})",
        highlight=False,
    )


def _print_grids_and_configurations(console, store) -> None:
    """The grids the database holds, and its configurations with what sets them apart (what a
    report's --where picks from)."""
    from rich.table import Table

    from tdterm.selection import configurations

    grids = Table(title="grids")
    for col, justify in (("id", "right"), ("name", "left"), ("runs", "right"), ("done", "right"),
                         ("created", "left"), ("code", "left")):  # fmt: skip
        grids.add_column(col, justify=justify, overflow="fold")
    for g in store.grid_summaries():
        created = g["created_at"].strftime("%Y-%m-%d %H:%M") if g["created_at"] else "—"
        grids.add_row(
            str(g["id"]), printable(g["name"]), str(g["runs"]), str(g["done"] or 0), created, g["code_version"] or "—"
        )
    console.print(grids)
    found = configurations(store.run_records())
    if not found:
        return
    table = Table(title=f"configurations ({len(found)}): pick with report --where KEY=VALUE or --grid NAME")
    for col, justify in (("config", "left"), ("algorithms", "left"), ("runs", "right"), ("done", "right"),
                         ("grids", "left"), ("sets it apart", "left")):  # fmt: skip
        table.add_column(col, justify=justify, overflow="fold")
    for c in found:
        table.add_row(c["config_hash"][:8], ", ".join(c["algorithms"]), str(c["runs"]), str(c["done"]),
                      printable(", ".join(c["grids"])) or "—", printable(c["settings"]) or "—")  # fmt: skip
    console.print(table)


# Export columns whose values are whole numbers or missing: nullable integers in parquet.
INTEGER_COLUMNS = ("seed", "episodes", "env_steps", "attempts", "episodes_budget", "max_steps", "test_episodes",
                   "diverged_episode")  # fmt: skip


def _nullable_dtype(series) -> str:
    """A column's type in parquet where some runs lack the field (a hyperparameter of the
    other algorithm): pandas' nullable Int64, Float64 or boolean, else what it holds."""
    values = [v for v in series if v is not None and v == v]
    if values and all(isinstance(v, bool) for v in values):
        return "boolean"
    if values and all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "Int64"
    if values and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return "Float64"
    return "object" if any(not isinstance(v, str) for v in values) else "string"


def export_rows(records: list) -> tuple[list[str], list[dict]]:
    """(columns, rows): every run's record, its lambda and truncation, each hyperparameter in
    a column of its own (empty where the run's algorithm has no such field), its grids and
    its test returns."""
    from tdterm.store import RECORD_COLUMNS

    hyper = sorted({k for r in records for k in r["hyperparameters"]})
    columns = [c for c in RECORD_COLUMNS if c != "id"] + ["lam", "truncation"] + hyper + ["grids", "test_returns"]
    rows = []
    for r in records:
        row = {c: r.get(c) for c in RECORD_COLUMNS if c != "id"}
        row.update(lam=r["lam"], truncation=r["truncation"], grids=list(r["grids"]), test_returns=r["test_returns"])
        row.update({k: r["hyperparameters"].get(k) for k in hyper})
        rows.append(row)
    return columns, rows


def export(
    db: Db = "experiments.db",
    fmt: str = typer.Option("csv", "--format", help="csv or parquet."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output file (csv default: stdout)."),
    where: Where = None,
    grid: GridName = None,
) -> None:
    """One row per run: algorithm, handler, task, reward_sign, seed, status, test_median, the
    budget, lam, truncation, config_hash, every hyperparameter, grids and test_returns (a
    list in parquet, JSON text in CSV). Runs of every configuration, each row naming its own."""
    if fmt not in ("csv", "parquet"):
        raise fail(f"unknown format {fmt!r}; known: csv, parquet")
    if fmt == "parquet" and out is None:
        raise fail("--format parquet needs --out FILE")
    check_out(out)
    store = open_store(db, must_exist=True, allow_empty=False)
    columns, rows = export_rows(selected_records(store, where, grid, test_returns=True))
    if fmt == "csv":  # the csv module: pandas would be most of this command's start-up
        import csv

        def text(value):
            if value is None:
                return ""
            return json.dumps(value) if isinstance(value, (list, dict)) else value

        def write(stream) -> None:
            writer = csv.writer(stream, lineterminator="\n")
            writer.writerow(columns)
            writer.writerows([text(r[c]) for c in columns] for r in rows)

        if out is None:
            write(sys.stdout)
        else:
            with replacing(out) as tmp, open(tmp, "w", newline="") as stream:
                write(stream)
    else:
        try:
            import pandas as pd

            frame = pd.DataFrame(rows, columns=columns)
            for column in columns:
                if column in INTEGER_COLUMNS:
                    frame[column] = frame[column].astype("Int64")
                elif column not in ("grids", "test_returns"):
                    frame[column] = frame[column].astype(_nullable_dtype(frame[column]))
            with replacing(out) as tmp:
                frame.to_parquet(tmp, index=False)
        except ImportError as exc:
            raise fail(f"--format parquet needs the 'parquet' extra: pip install 'tdterm[parquet]' ({exc})")
    if out is not None:
        typer.echo(f"wrote {len(rows)} runs to {out}", err=True)


def db_compact(db: Db = "experiments.db") -> None:
    """Make a database small to ship or archive: drop the full per-episode learning curves of
    finished runs whose diagnostics keep their compacted curve (what `plot` draws), then
    VACUUM. Results, test returns, diagnostics and policies are kept."""
    store = open_store(db, must_exist=True, allow_empty=False, writable=True)
    from tdterm.store.engine import head_revision

    with store_errors(db):
        if store.current_revision() != head_revision():
            raise fail(f"the database's schema is older than this tdterm's: run 'tdterm db upgrade --db {db}' first")
        running = store.counts().get("running", 0)
    if running:
        raise fail(f"{running} runs of the database are running: compact it once its grid has stopped")
    before = store.path.stat().st_size if store.path is not None else None
    with store_errors(db):
        dropped = store.drop_learning_curves()
        store.vacuum()
    size = ""
    if before is not None:
        size = f"; {before / 1e6:.1f} MB -> {store.path.stat().st_size / 1e6:.1f} MB"
    typer.echo(f"database {store.display_url}: dropped the full learning curves of {dropped} runs{size}")


def db_upgrade(db: Db = "experiments.db") -> None:
    """Create the results database or bring its schema to this tdterm's version."""
    store = open_store(db, must_exist=False, writable=True)
    with store_errors(db):
        before = store.current_revision()
        head = store.upgrade()
    typer.echo(
        f"database {store.display_url}: schema {before or 'empty'} -> {head}"
        if before != head
        else f"database {store.display_url}: schema already at {head}"
    )
