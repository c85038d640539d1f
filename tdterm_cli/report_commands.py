"""Report commands: the paper's tables and learning-curve plots from a results database."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tdterm_cli.common import Db, GridName, Where, check_out, fail, open_store, replacing, selected_records

FORMATS = ("rich", "markdown", "latex", "csv")


def report(
    db: Db = "experiments.db",
    table: int = typer.Option(1, "--table", help="1 (positive/negative rewards) or 2 (sparse/complex tasks)."),
    fmt: str = typer.Option("rich", "--format", help="rich, markdown, latex or csv."),
    alpha: float = typer.Option(0.05, "--alpha", help="Significance level of the underline test."),
    paper: bool = typer.Option(False, "--paper", help="Show the paper's published value beside each cell."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write to this file instead of stdout."),
    where: Where = None,
    grid: GridName = None,
    by: Optional[str] = typer.Option(None, "--by", help="Show a swept key's values as rows (lam, sac.hidden, ...)."),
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
) -> None:
    """Render Table I or II: mean (SD) of per-seed test medians, clearly worse handlers underlined.

    A cell holds one configuration: where the database holds several for one cell (another
    lambda, budget or hyperparameter), pick with --where or --grid, or show a swept key with --by."""
    from tdterm.report import PAPER_TABLES, STATS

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
    runs = selected_records(store, where, grid, diagnostics=disagreements)
    if not runs:
        picked = " matching --where/--grid" if where or grid else ""
        raise fail(f"the database {store.display_url} holds no runs{picked}")
    _check_by(runs, by)
    from tdterm.report import render

    options = {"alpha": alpha, "paper": paper, "stat": stat, "ci": ci, "by": by}
    try:
        if fmt == "rich" and out is None and not (claims or disagreements):
            _print_rich(runs, table, **options)
            return
        text = render(runs, table, "markdown" if fmt == "rich" else fmt, **options)
        if claims:
            from tdterm.claims import render_claims

            text += "\nThe paper's claims, checked on this table:\n\n" + render_claims(runs, table, alpha=alpha)
        if disagreements:
            from tdterm.disagreements import render_disagreements

            text += "\nCells whose underline verdict is not the paper's, and why:\n\n"
            text += render_disagreements(runs, table, alpha=alpha)
    except LookupError as exc:
        raise fail(str(exc.args[0]))
    if out is None:
        typer.echo(text, nl=False)
    else:
        with replacing(out) as tmp:
            tmp.write_text(text)
        typer.echo(f"wrote Table {table} to {out}", err=True)


def _check_by(runs, by: Optional[str]) -> None:
    """One line, exit 2, for a --by key no selected run has."""
    if by is None:
        return
    from tdterm.selection import check_key

    try:
        check_key(runs, by)
    except ValueError as exc:
        raise fail(str(exc))


UNDERLINE_MARK = "_"  # _26.9_: underlined, visible without a terminal's styles (a pipe, a log)


def _print_rich(runs, table: int, *, alpha: float, paper: bool, stat: str, ci: bool, by: Optional[str]) -> None:
    """The table for a terminal. Columns where nothing ran are hidden (listed below it); a
    number is never cut: when the columns do not fit the width, the table is printed in
    blocks of columns, each with its method and handler."""
    import os
    import sys

    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    from tdterm.report import (
        UNDERLINE_RULE,
        agreement_line,
        algorithm_label,
        budget_line,
        build_table,
        cell_text,
        improvement_lines,
        interval_line,
    )

    paper_table = build_table(runs, table, alpha=alpha, paper=paper, stat=stat, ci=ci, by=by)
    rows, cells, columns = paper_table.rows, paper_table.cells, paper_table.columns
    width = int(os.environ["COLUMNS"]) if os.environ.get("COLUMNS", "").isdigit() else None
    console = Console(width=width) if sys.stdout.isatty() or width else Console(width=120)

    def marked(value: str, underline: bool) -> str:
        return f"{UNDERLINE_MARK}{value}{UNDERLINE_MARK}" if underline else value

    def styled(c) -> Text:
        t = cell_text(c, paper, ci)
        text = Text()
        text.append(marked(t.mean, t.underline), style="underline bold red" if t.underline else "")
        if t.sd is not None:
            text.append(f"\n{t.sd}")
        if t.short:
            text.append(f" {t.short}", style="yellow")
        if t.paper is not None:
            mean, underlined, sd = t.paper
            text.append("\npaper ", style="dim")
            text.append(marked(mean, underlined), style="dim underline" if underlined else "dim")
            if sd is not None:
                text.append(f"\n{sd}", style="dim")
        return text

    measured = [j for j in range(len(columns)) if any(not cells[(a, h, j)].empty for (a, h) in rows)]
    shown = measured or list(range(len(columns)))  # nothing ran: the published table alone (--paper)
    texts = {(a, h, j): styled(cells[(a, h, j)]) for (a, h) in rows for j in shown}

    def need(j: int) -> int:  # the widest line of the column (numbers are never cut) + padding
        lines = [line for (a, h) in rows for line in texts[(a, h, j)].plain.split("\n")]
        label = max(len(w) for w in columns[j].label.split())
        return max([label] + [len(x) for x in lines]) + 3

    fixed = max(len(algorithm_label(a)) for a, _ in rows) + max(len(h) for _, h in rows) + 8
    blocks, block, used = [], [], fixed
    for j in shown:
        if block and used + need(j) > console.width:
            blocks.append(block)
            block, used = [], fixed
        block.append(j)
        used += need(j)
    blocks.append(block)
    name = paper_table.name
    for k, block in enumerate(blocks):
        part = f" ({k + 1} of {len(blocks)})" if len(blocks) > 1 else ""
        t = Table(title=f"{name}: {paper_table.heading}{part}")
        t.add_column("method", no_wrap=True)
        t.add_column("handler", no_wrap=True)
        for j in block:
            t.add_column(columns[j].label.replace(" ", "\n"), justify="right", no_wrap=True, min_width=need(j) - 3)
        previous = None
        for i, (a, h) in enumerate(rows):
            last_of_algorithm = i + 1 < len(rows) and rows[i + 1][0] != a
            t.add_row(
                algorithm_label(a) if a != previous else "",
                h,
                *[texts[(a, h, j)] for j in block],
                end_section=last_of_algorithm,
            )
            previous = a
        console.print(t)
    if measured:
        console.print(budget_line(paper_table), highlight=False)
    hidden = [columns[j].label for j in range(len(columns)) if j not in shown]
    if hidden:
        console.print(f"Not shown, no runs: {', '.join(hidden)}.", style="dim", highlight=False)
    if not measured:
        console.print(
            f"The database holds no runs for {name}: the paper's published values only.", style="dim", highlight=False
        )
    console.print(
        UNDERLINE_RULE.format(alpha=alpha) + f" An underlined value is also marked "
        f"{UNDERLINE_MARK}like this{UNDERLINE_MARK}.",
        style="dim",
        highlight=False,
    )
    if paper and measured:
        console.print(agreement_line(cells), highlight=False)
    if ci and measured:
        console.print(interval_line(paper_table), style="dim", highlight=False)
        for line in improvement_lines(paper_table):
            console.print(line, highlight=False)


def plot(
    db: Db = "experiments.db",
    out: Path = typer.Option(..., "--out", help="Image file: .png or .svg."),
    table: int = typer.Option(1, "--table", help="1 or 2."),
    smooth: int = typer.Option(
        10,
        "--smooth",
        help="Moving-average window in stored points (an episode each up to 250 episodes, else a bin of episodes).",
    ),
    x: Optional[str] = typer.Option(
        None, "--x", help="x axis: env_steps (default, where runs stored diagnostics) or episodes."
    ),
    metric: str = typer.Option("return", "--metric", help="return, or a stored diagnostic (q_mean, u_mean, ...)."),
    band: str = typer.Option("sd", "--band", help="sd, or ci (95% bootstrap interval of the mean over seeds)."),
    by: Optional[str] = typer.Option(None, "--by", help="One line per handler and value of a swept key (lam, ...)."),
    where: Where = None,
    grid: GridName = None,
    profile: bool = typer.Option(
        False, "--profile", help="Performance profiles and the IQM per handler (scores normalised per task)."
    ),
) -> None:
    """Learning curves (or --metric: a stored diagnostic) against env steps (or --x episodes):
    one panel per algorithm and table column, one line per handler, mean and band over seeds.

    With --profile: per algorithm and handler, the fraction of runs above each normalised
    score, and the interquartile mean of the normalised scores, with bootstrap bands."""
    from tdterm.report import PAPER_TABLES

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
    check_out(out)
    store = open_store(db, must_exist=True, allow_empty=False)
    runs = selected_records(store, where, grid, curves=not profile, diagnostics=not profile)
    _check_by(runs, by)
    from tdterm.plot import plot_learning_curves, plot_profiles
    from tdterm.selection import check_configurations

    try:
        check_configurations([r for r in runs if r["status"] == "done"], by=None if profile else by)
        if x is None and not profile and not any(r.get("diagnostics") for r in runs if r["status"] == "done"):
            axis = "episode"  # runs stored before diagnostics (schema 0004) know no env steps per episode
            typer.echo("note: these runs were stored without diagnostics: curves against episodes", err=True)
        with replacing(out) as tmp:
            if profile:
                plot_profiles(runs, tmp, table=table)
            else:
                plot_learning_curves(runs, tmp, table=table, smooth=smooth, x=axis, metric=metric, band=band, by=by)
    except LookupError as exc:
        raise fail(str(exc.args[0]))
    typer.echo(f"wrote {out}", err=True)
