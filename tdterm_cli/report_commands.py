"""Report commands: the paper's tables and learning-curve plots from a results database."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import typer

from tdterm.core.plugins import PluginError, load_plugins
from tdterm.results.claims import render_claims
from tdterm.results.disagreements import render_disagreements
from tdterm.results.report import PAPER_TABLES, STATS, render, tasks_of_runs, test_metrics_table
from tdterm.results.robot_claims import ROBOT_TASKS, render_robot_claims
from tdterm.results.selection import check_configurations, check_key
from tdterm_cli.common import Db, GridName, Where, check_out, fail, open_store, replacing, selected_records

FORMATS = ("rich", "markdown", "latex", "csv")


def report(
    db: Db = "experiments.db",
    table: int = typer.Option(1, "--table", help="1 (positive/negative rewards) or 2 (sparse/complex tasks)."),
    fmt: str = typer.Option("rich", "--format", help="rich, markdown, latex or csv."),
    alpha: float = typer.Option(0.05, "--alpha", help="Significance level of the underline test."),
    paper: bool = typer.Option(False, "--paper", help="Show the paper's published value beside each cell."),
    out: Path | None = typer.Option(None, "--out", help="Write to this file instead of stdout."),
    where: Where = None,
    grid: GridName = None,
    by: str | None = typer.Option(None, "--by", help="Show a swept key's values as rows (lam, sac.hidden, ...)."),
    ci: bool = typer.Option(False, "--ci", help="95% bootstrap intervals per cell, and P(X > Y) per group."),
    stat: str = typer.Option("mean", "--stat", help="What a cell shows over seeds: mean, iqm or median."),
    claims: bool = typer.Option(
        False, "--claims", help="Also check the paper's claims about the table one by one (markdown list)."
    ),
    disagreements: bool = typer.Option(
        False,
        "--disagreements",
        help="Also list each cell whose underline verdict is not the paper's, with its evidence (markdown list).",
    ),
    tasks: list[str] | None = typer.Option(
        None,
        "--tasks",
        help="In place of a paper table, a table of these tasks (comma-separated or repeated; 'all': every task "
        "the selected runs hold): a column per task and sign, the same rows, test and formats.",
    ),
    test_metrics: bool = typer.Option(
        False,
        "--test-metrics",
        help="With --tasks: also a table of the tasks' episode metrics over the test episodes (swing-chain: "
        "amplitude, frequency, synchrony, survival), markdown.",
    ),
) -> None:
    """Render Table I or II: mean (SD) of per-seed test medians, clearly worse handlers underlined.
    With --tasks, the same table for any tasks (your own, swing-chain).

    A cell holds one configuration: where the database holds several for one cell (another
    lambda, budget or hyperparameter), pick with --where or --grid, or show a swept key with --by."""

    names = [n.strip() for item in tasks or [] for n in item.split(",") if n.strip()] or None
    if names is not None:
        robot_tasks = [
            n for n in names if n in ROBOT_TASKS
        ]  # the robot experiment's claims (tdterm.results.robot_claims)
        robot = claims and bool(robot_tasks)
        paper_only = [flag for flag, on in (("--paper", paper), ("--claims", claims and not robot),
                                            ("--disagreements", disagreements)) if on]  # fmt: skip
        if paper_only:
            raise fail(f"{paper_only[0]} compares with the paper's tables; it does not go with --tasks")
    elif test_metrics:
        raise fail("--test-metrics goes with --tasks")
    if table not in PAPER_TABLES:
        raise fail(f"unknown table {table}; known tables: 1, 2")
    if fmt not in FORMATS:
        raise fail(f"unknown format {fmt!r}; known formats: {', '.join(FORMATS)}")
    if not 0 < alpha < 1:
        raise fail(f"--alpha must lie in (0, 1), got {alpha}")
    if stat not in STATS:
        raise fail(f"unknown --stat {stat!r}; known: {', '.join(STATS)}")
    check_out(out)
    store = open_store(db, must_exist=True, allow_empty=False)
    robot = bool(names and claims)
    runs = selected_records(store, where, grid, diagnostics=disagreements or test_metrics or robot, test_returns=robot)
    if not runs:
        picked = " matching --where/--grid" if where or grid else ""
        raise fail(f"the database {store.display_url} holds no runs{picked}")
    _check_by(runs, by)

    if names is not None:
        _installed_tasks()
    if names == ["all"]:
        names = tasks_of_runs(runs)
    options = {"alpha": alpha, "paper": paper, "stat": stat, "ci": ci, "by": by, "tasks": names}
    try:
        if fmt == "rich" and out is None and not (claims or disagreements or test_metrics):
            columns = os.environ.get("COLUMNS", "")
            tty = sys.stdout.isatty()
            width = int(columns) if columns.isdigit() else (shutil.get_terminal_size().columns if tty else 120)
            typer.echo(render(runs, table, "rich", width=width, styles=tty, **options), nl=False)
            return
        text = render(runs, table, "markdown" if fmt == "rich" else fmt, **options)
        if test_metrics:
            text += "\n" + test_metrics_table(runs, names, alpha=alpha)
        if robot:
            for task in robot_tasks:
                text += f"\nThe paper's claims about its robot experiment, checked on {task}:\n\n"
                text += render_robot_claims(runs, alpha=alpha, task=task)
        elif claims:
            text += "\nThe paper's claims, checked on this table:\n\n" + render_claims(runs, table, alpha=alpha)
        if disagreements:
            text += "\nCells whose underline verdict is not the paper's, and why:\n\n"
            text += render_disagreements(runs, table, alpha=alpha)
    except LookupError as exc:
        raise fail(str(exc.args[0]))
    if out is None:
        typer.echo(text, nl=False)
    else:
        with replacing(out) as tmp:
            tmp.write_text(text)
        typer.echo(f"wrote {'the task table' if names else f'Table {table}'} to {out}", err=True)


def _installed_tasks() -> None:
    """Import installed packages' task plug-ins (their entry points: installing is the consent)
    for their headings; a database's own task modules are never imported by a report."""

    try:
        load_plugins(what="task")
    except PluginError as exc:
        raise fail(str(exc))


def _check_by(runs, by: str | None) -> None:
    """One line, exit 2, for a --by key no selected run has."""
    if by is None:
        return

    try:
        check_key(runs, by)
    except ValueError as exc:
        raise fail(str(exc))


def plot(
    db: Db = "experiments.db",
    out: Path = typer.Option(..., "--out", help="Image file: .png or .svg."),
    table: int = typer.Option(1, "--table", help="1 or 2."),
    smooth: int = typer.Option(
        10,
        "--smooth",
        help="Moving-average window in stored points (an episode each up to 250 episodes, else a bin of episodes).",
    ),
    x: str | None = typer.Option(
        None, "--x", help="x axis: env_steps (default, where runs stored diagnostics) or episodes."
    ),
    metric: str = typer.Option(
        "return",
        "--metric",
        help="return, or a stored diagnostic (q_mean, u_mean, ...) or task metric (swing-chain: amplitude, "
        "frequency, synchrony, survival); comma-separated: a row of panels each.",
    ),
    band: str = typer.Option("sd", "--band", help="sd, or ci (95% bootstrap interval of the mean over seeds)."),
    by: str | None = typer.Option(None, "--by", help="One line per handler and value of a swept key (lam, ...)."),
    where: Where = None,
    grid: GridName = None,
    profile: bool = typer.Option(
        False, "--profile", help="Performance profiles and the IQM per handler (scores normalised per task)."
    ),
    tasks: list[str] | None = typer.Option(
        None, "--tasks", help="In place of a paper table, these tasks (comma-separated; 'all': every task held)."
    ),
) -> None:
    """Learning curves (or --metric: a stored diagnostic) against env steps (or --x episodes):
    one panel per algorithm and table column, one line per handler, mean and band over seeds.

    With --profile: per algorithm and handler, the fraction of runs above each normalised
    score, and the interquartile mean of the normalised scores, with bootstrap bands."""

    if table not in PAPER_TABLES:
        raise fail(f"unknown table {table}; known tables: 1, 2")
    if out.suffix.lower() not in (".png", ".svg"):
        raise fail(f"--out must end in .png or .svg, got {out.name!r}")
    if smooth < 1:
        raise fail(f"--smooth must be at least 1, got {smooth}")
    axis = {"env_steps": "env_steps", "steps": "env_steps", "episodes": "episode", "episode": "episode"}.get(
        x or "env_steps"
    )
    if axis is None:
        raise fail(f"--x must be env_steps or episodes, got {x!r}")
    if band not in ("sd", "ci"):
        raise fail(f"--band must be sd or ci, got {band!r}")
    if profile and (by is not None or metric != "return"):
        raise fail("--profile plots the runs' test medians: --by and --metric do not apply to it")
    names = [n.strip() for item in tasks or [] for n in item.split(",") if n.strip()] or None
    if profile and names:
        raise fail("--profile normalises scores over a paper table's tasks: it does not go with --tasks")
    metrics = [m.strip() for m in metric.split(",") if m.strip()] or ["return"]
    check_out(out)
    store = open_store(db, must_exist=True, allow_empty=False)
    runs = selected_records(store, where, grid, curves=not profile, diagnostics=not profile)
    _check_by(runs, by)
    from tdterm.results.plot import plot_learning_curves, plot_profiles  # noqa: PLC0415  (loads numpy, pandas on first use)

    try:
        check_configurations([r for r in runs if r["status"] == "done"], by=None if profile else by)
        if x is None and not profile and not any(r.get("diagnostics") for r in runs if r["status"] == "done"):
            axis = "episode"  # runs stored before diagnostics (schema 0004) know no env steps per episode
            typer.echo("note: these runs were stored without diagnostics: curves against episodes", err=True)
        if names is not None:
            _installed_tasks()
        if names == ["all"]:
            names = tasks_of_runs(runs)
        with replacing(out) as tmp:
            if profile:
                plot_profiles(runs, tmp, table=table)
            else:
                plot_learning_curves(runs, tmp, table=table, smooth=smooth, x=axis, metric=metrics if len(metrics) > 1
                                     else metrics[0], band=band, by=by, tasks=names)  # fmt: skip
    except LookupError as exc:
        raise fail(str(exc.args[0]))
    typer.echo(f"wrote {out}", err=True)
