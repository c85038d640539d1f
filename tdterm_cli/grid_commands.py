"""Grid commands: run, resume, status, export. Thin: the library does the work."""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path

import typer

from tdterm.core.algorithms import ALGORITHMS
from tdterm.core.machine import BF16_MIN_SPEEDUP, bf16_speedup, cpu_model
from tdterm.core.provenance import code_version
from tdterm.core.resolve import budget_warnings
from tdterm.core.runs import RunConfig
from tdterm.grids.calibrate import current_load
from tdterm.grids.estimate import (
    DEFAULT_STACK,
    choose_stack,
    grid_seconds,
    observed_count,
    observed_rates,
    process_share,
    rates,
    source,
    unmeasured,
)
from tdterm.grids.grid import SpecError, load_spec, presets_table
from tdterm.grids.grid import preset as get_preset
from tdterm.grids.launch import Launch, LaunchError, make_executor, parse_until
from tdterm.results.selection import configurations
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
from tdterm_cli.launch_options import launch_options
from tdterm_cli.machine_commands import ensure_rates
from tdterm_cli.run_commands import show_run


def _make_executor(store, launch):
    try:
        return make_executor(store, launch)
    except LaunchError as exc:
        raise fail(str(exc))


def _resume_hint(store) -> str:
    hint = f"tdterm resume --db {shlex.quote(store.hint_url)}"
    if store.hint_needs_password:
        hint += "  (the password is left out: set PGPASSWORD or use ~/.pgpass)"
    return hint


def _launch(store, ex, launch: Launch) -> None:
    from tdterm.grids.execution.driver import drive  # noqa: PLC0415  (loads sqlalchemy on first use)
    from tdterm.results.store import redact  # noqa: PLC0415  (loads sqlalchemy on first use)
    from tdterm_cli.progress import GridReporter  # noqa: PLC0415  (loads rich on first use)

    workers = ex.slots(launch.workers)
    _warn_slow_precision(store)
    share = _print_estimate(store, workers)
    until = parse_until(launch.until) if launch.until is not None else None
    if until is not None:
        typer.echo(
            f"until {time.strftime('%H:%M', time.localtime(until))} ({(until - time.time()) / 3600:.2f} h from now): "
            "a process whose runs are estimated not to finish by then is not started; at that time the running "
            "runs save their checkpoints at their next episode end and go back to pending",
            err=True,
        )
    stack = launch.stack
    if stack is None:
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
                until=until,
                need=_process_need(store, share) if until is not None else None,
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
    if summary.not_started:
        typer.echo(
            f"not started for --until: runs {_id_list(summary.not_started)} (a process of them needs "
            f"≈ {summary.not_started_need / 3600:.2f} h, {max(0.0, summary.not_started_left) / 3600:.2f} h were "
            f"left), nor the runs after them; continue with: {_resume_hint(store)}",
            err=True,
        )
    if summary.until and summary.interrupted:
        typer.echo(
            f"stopped at the --until time: {len(summary.released)} running runs went back to pending, each to "
            f"continue from its last checkpoint; continue with: {_resume_hint(store)}",
            err=True,
        )
        return
    if summary.until:
        return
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


@launch_options
def run(
    spec: Path | None = typer.Argument(None, help="Grid spec (TOML); default: the quick preset."),
    preset: str | None = typer.Option(None, "--preset", help="A preset grid by name (see --list-presets)."),
    db: Db = "experiments.db",
    allow_plugins: AllowPlugins = None,
    precision: str | None = typer.Option(
        None,
        "--precision",
        help="fp32, bf16 or auto for every learner of the grid, over what the spec or preset sets (SAC's "
        "default is auto: bf16 where this CPU's bf16 products are faster than fp32's, else fp32; "
        "--precision fp32 --stack 1 is the reference path). Part of each run's configuration: fp32 and "
        "bf16 runs are different runs.",
        show_default=False,
    ),
    list_presets: bool = typer.Option(False, "--list-presets", help="List the presets and exit."),
    *,
    launch: Launch,
) -> None:
    """Run a method x task x reward-sign x seed grid, storing every result in the database."""

    if list_presets:
        ensure_rates(reason="--list-presets")
        rows, note = presets_table(os.cpu_count() or 1)
        # Plain aligned text: a boxed table cut names and numbers at 80 columns.
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
        right = {1, 3, 4, 5}
        for r in rows:
            cells = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))]
            typer.echo("  ".join(cells) + "  " + r[-1])
        typer.echo(note)
        return
    if spec is not None and preset is not None:
        raise fail("give a spec file or --preset, not both")
    try:
        grid = load_spec(spec) if spec is not None else get_preset(preset or "quick")
        if precision is not None:
            grid = grid.with_precision(precision)
    except SpecError as exc:
        raise fail(str(exc))

    for line in budget_warnings(grid.runs()):
        typer.echo(f"warning: {line}", err=True)
    store = open_store(db, must_exist=False, writable=True)
    ex = _make_executor(store, launch)
    _consent(store, allow_plugins, ("pending", "running"))  # other grids' runs of this database
    # Nothing was written before this point: every bad input above leaves the database as it was.
    upgrade_store(store, db)
    with store_errors(db):
        grid_id, new = store.add_grid(grid, code_version=code_version())
    typer.echo(f"grid {grid_id} ({grid.name}): {len(grid.runs())} runs, {new} new to {store.display_url}", err=True)
    _print_precisions(grid)
    _launch(store, ex, launch)


def _consent(store, allow_plugins, statuses) -> None:
    """The consent check over the runs of ``statuses`` a driver would train, read before
    anything is migrated or written: a refusal leaves the database exactly as it was."""
    with store_errors(store.display_url):
        stored = store.stored_configs(statuses)
    consent_to_plugins(allow_plugins, [c for _, c in stored], [i for i, _ in stored])


def _print_precisions(grid) -> None:
    """Say what precision each learner of a new grid trains in, where 'auto' chose it."""

    chosen = [f"{a} {grid.overrides(a)['precision']}" for a in grid.algorithms
              if ALGORITHMS[a].grid_precision == "auto" and "precision" in grid.overrides(a)]  # fmt: skip
    if chosen:
        typer.echo(
            f"precision: {', '.join(chosen)} (auto and unset precisions are bf16 only where this CPU's bf16 "
            f"products are at least {BF16_MIN_SPEEDUP:g}x as fast as fp32's; stored with each run)",
            err=True,
        )


@launch_options
def resume(db: Db = "experiments.db", allow_plugins: AllowPlugins = None, *, launch: Launch) -> None:
    """Continue the grid stored in the database after a crash; done runs are never run again."""
    store = open_store(db, must_exist=True, allow_empty=False, writable=True)
    ex = _make_executor(store, launch)
    _consent(store, allow_plugins, ("pending", "running", "failed"))  # before the first write
    upgrade_store(store, db)
    retried = store.retry_failed(max_attempts=launch.max_attempts)
    typer.echo(f"resume: {retried} failed runs back to pending", err=True)
    _say_checkpoints(store, ex, launch)
    _launch(store, ex, launch)


def _say_checkpoints(store, ex, launch: Launch) -> None:
    """Which runs that trained before continue from a checkpoint, and which start again
    because theirs is not where this executor looks (a checkpoint stays on the machine that
    wrote it: a database carried to another machine without its folder)."""
    paths = getattr(ex, "paths", None)
    trained = store.trained_before(max_attempts=launch.max_attempts)
    if paths is None or not trained:
        return

    def checkpointed(run_id: int, config_hash: str) -> bool:
        try:
            return paths(run_id, config_hash)["checkpoint"].exists()
        except ValueError:  # not a run's identity (a crafted row): refused when claimed, not said here
            return True

    missing = [(i, episodes) for i, h, episodes in trained if not checkpointed(i, h)]
    kept = len(trained) - len(missing)
    if kept:
        typer.echo(f"resume: {kept} runs continue from their checkpoints", err=True)
    if missing:
        folder = printable(str(getattr(ex, "checkpoint_dir", "the checkpoint folder")))
        typer.echo(
            f"resume: {len(missing)} runs had trained (up to {max(e for _, e in missing)} episodes: runs "
            f"{_id_list([i for i, _ in missing])}) but have no checkpoint in {folder}: they start again from "
            "their first episode (a checkpoint stays on the machine that wrote it: carry the folder with the "
            "database, or --checkpoint-dir where it is)",
            err=True,
        )


def _id_list(ids: list[int], shown: int = 8) -> str:
    return ", ".join(map(str, ids[:shown])) + (f" and {len(ids) - shown} more" if len(ids) > shown else "")


def status(
    db: Db = "experiments.db",
    as_json: bool = typer.Option(False, "--json", help='Print {"pending": n, "running": n, "done": n, "failed": n}.'),
    run_id: int | None = typer.Option(
        None, "--run", help="One run whole: config, budget, timings, result, provenance (with --json: as JSON)."
    ),
    workers: int | None = typer.Option(
        None, "--workers", min=1, help="Workers the time left is estimated for (default: this machine's cores)."
    ),
) -> None:
    """Counts of runs by status, the failures with their error tails, and the time left."""
    store = open_store(db, must_exist=True, allow_empty=False)
    if run_id is not None:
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
    _print_time_left(console, store, workers or os.cpu_count() or 1)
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


def _estimate(store, configs: list, workers: int, *, calibrate_over: float | None, reason: str, share: float = 1.0):
    """(runs, core-seconds, wall seconds, where the rates came from) of the stored
    configurations ``configs`` with ``workers`` processes, stacked as `tdterm run` would stack
    them: each run at the rate that the database's own finished runs took on this CPU where it
    has one (:func:`tdterm.grids.estimate.observed_rates`), else at this CPU's calibrated rates --
    measured first (about 2 minutes) where the others' estimate is over ``calibrate_over``
    seconds of wall time -- else the shipped ones, each process at ``share`` of a core
    (:func:`tdterm.grids.estimate.process_share`). None where a configuration is not one this
    code can estimate (a task or learner it does not know)."""

    try:
        runs = [RunConfig.from_dict(c) for c in configs]
        stack = choose_stack([r.algorithm for r in runs], workers)
        observed = observed_rates(store.timings())
        seen = observed_count(runs, stack, observed)
        core, wall = grid_seconds(runs, workers, stack, observed, share)
        if (
            seen < len(runs)
            and calibrate_over is not None
            and wall > calibrate_over
            and rates()["source"] != "calibrated"
        ):
            ensure_rates(reason=reason)
            core, wall = grid_seconds(runs, workers, stack, observed, share)
    except (KeyError, TypeError, ValueError):
        return None
    if seen == len(runs):
        where = "at the times this database's finished runs took on this CPU"
    elif seen:
        where = f"{seen} at the times this database's finished runs took on this CPU, the rest at {source()}"
    else:
        where = source()
    missing = unmeasured(runs, stack, observed)
    if missing:
        where += (
            f"; no rate measured for {', '.join(missing)}: the algorithm's generic rate, which can be several "
            "times off (tdterm calibrate measures every task)"
        )
    return runs, core, wall, where


def _process_need(store, share: float) -> Callable[[list], float]:
    """--until's estimate: the wall seconds of one process training the claimed runs, at the
    rates of the run header (this database's finished runs here, else this CPU's calibration),
    each process at ``share`` of a core."""
    observed = observed_rates(store.timings())

    def need(group: list) -> float:
        try:
            runs = [RunConfig.from_dict(r.config) for r in group]
            return grid_seconds(runs, 1, len(runs), observed, share)[1]
        except (KeyError, TypeError, ValueError):
            return 0.0  # not a run this code can estimate: started, and its own error says why

    return need


def _print_estimate(store, workers: int) -> float:
    """The run header's estimate of the runs left (calibrating first where it is over an hour
    and no run of the database was timed here: then 2 minutes of calibration are worth it);
    returns each worker's expected share of a core."""
    load = current_load()  # the other work now, before this grid's processes start
    share = process_share(workers, load)
    found = _estimate(store, store.unfinished_configs(), workers, calibrate_over=3600.0,
                      reason="the estimate of a grid over an hour", share=share)  # fmt: skip
    if not found or not found[0]:
        return share
    runs, _, wall, where = found
    if share < 0.995 and load is not None:
        where += (
            f"; beside the machine's other work ({load:.1f} processes running on {os.cpu_count() or 1} cores) "
            f"each worker has ≈ {share:.2f} of a core"
        )
    typer.echo(f"estimate: {len(runs)} runs left, ≈ {wall / 3600:.2f} h of wall time with {workers} "
               f"worker{'s' if workers > 1 else ''} ({where})", err=True)  # fmt: skip
    return share


def _print_time_left(console, store, workers: int) -> None:
    """What the runs not yet done cost on this machine (:func:`_estimate`)."""
    configs = store.unfinished_configs()
    if not configs:
        return
    # Not the load: the grid's own workers may be what keeps the machine busy now.
    share = process_share(workers, None)
    found = _estimate(store, configs, workers, calibrate_over=0.0, reason="the time left", share=share)
    if not found:
        return
    runs, core, wall, where = found
    plural = "s" if workers > 1 else ""
    console.print(
        f"left: {len(runs)} runs (running ones counted whole), ≈ {core / 3600:.1f} core-hours, "
        f"≈ {wall / 3600:.1f} h of wall time with {workers} worker{plural} ({where})",
        highlight=False,
    )


def _print_grids_and_configurations(console, store) -> None:
    """The grids the database holds, and its configurations with what sets them apart (what a
    report's --where picks from)."""
    from rich.table import Table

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


def export(
    db: Db = "experiments.db",
    fmt: str = typer.Option("csv", "--format", help="csv or parquet."),
    out: Path | None = typer.Option(None, "--out", help="Output file (csv default: stdout)."),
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
    from tdterm.results.export import export_rows, write_csv, write_parquet  # noqa: PLC0415  (loads sqlalchemy on first use)

    columns, rows = export_rows(selected_records(store, where, grid, test_returns=True))
    if fmt == "csv":
        if out is None:
            write_csv(sys.stdout, columns, rows)
        else:
            with replacing(out) as tmp, open(tmp, "w", newline="") as stream:
                write_csv(stream, columns, rows)
    else:
        try:
            with replacing(out) as tmp:
                write_parquet(tmp, columns, rows)
        except ImportError as exc:
            raise fail(f"--format parquet needs the 'parquet' extra: pip install 'tdterm[parquet]' ({exc})")
    if out is not None:
        typer.echo(f"wrote {len(rows)} runs to {out}", err=True)
