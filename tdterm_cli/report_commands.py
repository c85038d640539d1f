"""Report commands: the paper's tables and learning-curve plots from a results database."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from tdterm_cli.app import app, fail
from tdterm_cli.grid_commands import Db, _open_store

FORMATS = ("rich", "markdown", "latex", "csv")


@app.command()
def report(
    db: Db = "experiments.db",
    table: int = typer.Option(1, "--table", help="1 (positive/negative rewards) or 2 (sparse/complex tasks)."),
    fmt: str = typer.Option("rich", "--format", help="rich, markdown, latex or csv."),
    alpha: float = typer.Option(0.05, "--alpha", help="Significance level of the underline test."),
    paper: bool = typer.Option(False, "--paper", help="Show the paper's published value beside each cell."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write to this file instead of stdout."),
) -> None:
    """Render Table I or II: mean (SD) of per-seed test medians, clearly worse handlers underlined."""
    from tdterm.report import TABLES

    if table not in TABLES:
        raise fail(f"unknown table {table}; known tables: 1, 2")
    if fmt not in FORMATS:
        raise fail(f"unknown format {fmt!r}; known formats: {', '.join(FORMATS)}")
    if not 0 < alpha < 1:
        raise fail(f"--alpha must lie in (0, 1), got {alpha}")
    store = _open_store(db, must_exist=True, allow_empty=False)
    runs = store.run_records()
    if not runs:
        raise fail(f"the database {store.display_url} holds no runs")
    from tdterm.report import render

    try:
        if fmt == "rich" and out is None:
            _print_rich(runs, table, alpha, paper)
            return
        text = render(runs, table, "markdown" if fmt == "rich" else fmt, alpha=alpha, paper=paper)
    except LookupError as exc:
        raise fail(str(exc.args[0]))
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.write_text(text)
        typer.echo(f"wrote Table {table} to {out}", err=True)


def _print_rich(runs, table: int, alpha: float, paper: bool) -> None:
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    from tdterm.report import ALGORITHM_LABELS, TABLES, UNDERLINE_RULE, _fmt, agreement_line, budget_line, table_cells

    rows, cells, budget = table_cells(runs, table, alpha=alpha, paper=paper)
    import sys

    # A pipe gets the full table; a terminal gets its own width.
    console = Console() if sys.stdout.isatty() else Console(width=200)
    t = Table(title=f"Table {'I' if table == 1 else 'II'}: mean of test medians (SD)",
              caption=budget_line(table, budget, alpha))
    t.add_column("method")
    t.add_column("handler")
    for col in TABLES[table]:
        t.add_column(col.label.replace(" ", "\n"), justify="right")
    previous = None
    for (a, h) in rows:
        texts = []
        for j in range(len(TABLES[table])):
            c = cells[(a, h, j)]
            text = Text()
            if c.empty:
                text.append("—")
            else:
                text.append(_fmt(c.mean), style="underline bold red" if c.underline else "")
                text.append(f"\n({_fmt(c.sd)})")
                if c.n < c.planned:
                    text.append(f" n={c.n}", style="yellow")
            if paper:
                text.append("\npaper ", style="dim")
                if c.paper_mean is None:
                    text.append("—", style="dim")
                else:
                    text.append(_fmt(c.paper_mean), style="dim underline" if c.paper_underline else "dim")
                    text.append(f" ({_fmt(c.paper_sd)})", style="dim")
            texts.append(text)
        t.add_row(ALGORITHM_LABELS.get(a, a) if a != previous else "", h, *texts,
                  end_section=(rows.index((a, h)) + 1 < len(rows) and rows[rows.index((a, h)) + 1][0] != a))
        previous = a
    console.print(t)
    console.print(UNDERLINE_RULE.format(alpha=alpha), style="dim")
    if paper:
        console.print(agreement_line(cells))


@app.command()
def plot(
    db: Db = "experiments.db",
    out: Path = typer.Option(..., "--out", help="Image file: .png or .svg."),
    table: int = typer.Option(1, "--table", help="1 or 2."),
    smooth: int = typer.Option(20, "--smooth", help="Moving-average window in episodes."),
) -> None:
    """Learning curves: one panel per table column and algorithm, one line per handler."""
    from tdterm.report import TABLES

    if table not in TABLES:
        raise fail(f"unknown table {table}; known tables: 1, 2")
    if out.suffix.lower() not in (".png", ".svg"):
        raise fail(f"--out must end in .png or .svg, got {out.name!r}")
    if smooth < 1:
        raise fail(f"--smooth must be at least 1, got {smooth}")
    store = _open_store(db, must_exist=True, allow_empty=False)
    from tdterm.plot import plot_learning_curves

    try:
        plot_learning_curves(store.curves_frame(), out, table=table, smooth=smooth)
    except LookupError as exc:
        raise fail(str(exc.args[0]))
    typer.echo(f"wrote {out}", err=True)
