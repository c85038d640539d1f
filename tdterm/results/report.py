"""Per-seed results -> the paper's Tables I and II, with the underline test, and renderers.

The underline rule (printed under every rendered table): within each (algorithm, task,
reward_sign), the handler with the highest mean is the reference and is never underlined;
each other handler gets a one-sided Welch t-test (alternative: its mean is lower than the
reference's), the p-values of a group are Holm-adjusted, and a handler is underlined where
its adjusted p is below alpha. A group where a handler has fewer than 2 seeds is not tested.
Where both samples have zero variance, a strictly lower mean counts as p = 0, an equal one
as p = 1.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from typing import Any, cast

from tdterm.core.algorithms import ALGORITHMS
from tdterm.core.handlers import PAPER_HANDLERS
from tdterm.core.stats import BOOTSTRAP as b
from tdterm.core.stats import bootstrap_ci, holm, improvement_ci, iqm, one_sided_welch, probability_of_improvement
from tdterm.core.task_table import TASKS, tasks_of_table
from tdterm.results.records import RunRecord
from tdterm.results.selection import by_value, cell_of, check_configurations, value_text

# Plain Python throughout -- no pandas, no NumPy: `tdterm report` starts in a fraction of the
# time those imports take (pandas alone was most of its start-up).
Record = RunRecord  # one run as Queries.run_records reads it

__all__ = [
    "CELL",
    "Cell",
    "CellText",
    "Column",
    "PAPER_TABLES",
    "PaperTable",
    "STATS",
    "UNDERLINE_MARK",
    "UNDERLINE_RULE",
    "agreement_line",
    "algorithm_label",
    "budget_line",
    "build_table",
    "task_columns",
    "tasks_of_runs",
    "test_metrics_table",
    "cell_text",
    "format_cell",
    "format_number",
    "improvement_lines",
    "interval_line",
    "load_published",
    "render",
    "short_count",
    "summarize",
]

UNDERLINE_RULE = (
    "Underlined: within each algorithm, task and reward sign, the handler with the highest mean is "
    "the reference; each other handler gets a one-sided Welch t-test (its mean lower than the "
    "reference's), p-values Holm-adjusted within the group, underlined where adjusted p < {alpha:g}. "
    "Groups where a handler has fewer than 2 seeds are not tested."
)


def algorithm_label(algorithm: str) -> str:
    """The paper's row label of an algorithm ("PPO-based"), from the algorithm registry."""

    entry = ALGORITHMS.get(algorithm)
    return entry.label if entry is not None else algorithm


@dataclass(frozen=True)
class Column:
    task: str
    sign: str
    label: str


def _paper_columns(table: int) -> list[Column]:
    """A paper table's columns, from the task table: Table I a column per task and sign
    (positive, negative), Table II one per task (original reward)."""

    if table == 1:
        return [
            Column(t.name, sign, f"{t.column} {sign.capitalize()}")
            for t in tasks_of_table(1)
            for sign in ("positive", "negative")
        ]
    return [Column(t.name, "original", t.column) for t in tasks_of_table(table)]


# The paper's tables: number -> columns.
PAPER_TABLES: dict[int, list[Column]] = {n: _paper_columns(n) for n in (1, 2)}
SIGN_ORDER = ("positive", "negative", "original")


def task_columns(tasks: Sequence[str], runs: Iterable[Record]) -> list[Column]:
    """A table of any tasks (``tdterm report --tasks``): a column per task and each sign its
    runs have (positive, negative, original), headed by the task's column name (or its name)."""

    records = _records(runs)
    out = []
    for task in tasks:
        signs = {r["reward_sign"] for r in records if r["task"] == task}
        if not signs:
            held = sorted({r["task"] for r in records})
            raise LookupError(f"the selected runs hold no run of task {task!r}; they hold: {', '.join(held)}")
        named = [r["task_column"] for r in records if r["task"] == task and r.get("task_column")]
        heading = TASKS[task].heading if task in TASKS else (named[0] if named else task)
        for sign in sorted(signs, key=lambda x: (SIGN_ORDER.index(x) if x in SIGN_ORDER else 3, x)):
            out.append(Column(task, sign, heading if signs == {"original"} else f"{heading} {sign.capitalize()}"))
    return out


def tasks_of_runs(runs: Iterable[Record]) -> list[str]:
    """The tasks runs hold: registered ones in the registry's order, then the others by name."""

    held = {r["task"] for r in _records(runs)}
    return [t for t in TASKS if t in held] + sorted(held - set(TASKS))


GROUP = ["algorithm", "task", "reward_sign"]
CELL = ["algorithm", "handler", "task", "reward_sign"]


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def _records(runs) -> list:
    """Mappings from an iterable of mappings or a pandas DataFrame (duck-typed: no import)."""
    if hasattr(runs, "to_dict") and hasattr(runs, "columns"):
        return runs.to_dict("records")
    return list(runs)


def summarize(runs, alpha: float = 0.05, *, ci: bool = False, bootstrap: Mapping[str, Any] | None = None) -> list[dict]:
    """One record per (algorithm, handler, task, reward_sign), in first-seen order: the cell's
    keys and n, mean, sd, iqm, median, underline, p_value; with ``ci``, the bootstrap
    intervals ci_low/ci_high (of the mean), iqm_low/iqm_high and median_low/median_high
    (:data:`tdterm.core.stats.BOOTSTRAP`, or ``bootstrap``'s method, resamples, seed and level).

    ``runs``: one mapping per run, or a pandas DataFrame, with the keys algorithm, handler,
    task, reward_sign, seed, test_median (runs without a test median are left out). Where
    they carry ``config_hash`` (as :meth:`tdterm.results.store.Store.run_records` and ``tdterm
    export`` give them), a cell holding two configurations is refused
    (:class:`tdterm.results.selection.MixedConfigurations`), never averaged.
    """

    runs = _records(runs)
    values: dict[tuple, list[float]] = {}
    for run in runs:
        missing = set(CELL + ["seed", "test_median"]) - set(run)
        if missing:
            raise ValueError(f"summarize needs the keys {sorted(missing)}")
        if not _missing(run["test_median"]):
            values.setdefault(tuple(run[c] for c in CELL), []).append(float(run["test_median"]))
    if runs and all("config_hash" in r for r in runs):
        check_configurations([r for r in runs if not _missing(r["test_median"])])
    out = [
        {
            **dict(zip(CELL, key)),
            "n": len(v),
            "mean": statistics.fmean(v),
            "sd": statistics.stdev(v) if len(v) > 1 else math.nan,
            "iqm": iqm(v),
            "median": float(statistics.median(v)),
            "underline": False,
            "p_value": math.nan,
        }
        for key, v in values.items()
    ]
    if ci:
        for cell, v in zip(out, values.values()):
            for name, prefix in (("mean", "ci"), ("iqm", "iqm"), ("median", "median")):
                cell[f"{prefix}_low"], cell[f"{prefix}_high"] = bootstrap_ci(v, name, **(bootstrap or {}))
    groups: dict[tuple, list[int]] = {}
    for i, cell in enumerate(out):
        groups.setdefault(tuple(cell[c] for c in GROUP), []).append(i)
    for members in groups.values():
        if len(members) < 2 or any(out[i]["n"] < 2 for i in members):
            continue
        reference = max(members, key=lambda i: out[i]["mean"])  # the first of equal means
        others = [i for i in members if i != reference]
        ref_values = values[tuple(out[reference][c] for c in CELL)]
        raw = [one_sided_welch(values[tuple(out[i][c] for c in CELL)], ref_values) for i in others]
        for i, p in zip(others, holm(raw)):
            out[i]["p_value"] = p
            out[i]["underline"] = bool(p < alpha)
    return out


def improvements(runs, *, bootstrap: Mapping[str, Any] | None = None) -> list[dict]:
    """Per (algorithm, task, reward_sign) group of two or more handlers: for each handler X,
    P(X > Y) over seeds against the best other handler Y (highest mean), with its bootstrap
    interval. Records: algorithm, task, reward_sign, handler, other, p, low, high, n, n_other."""

    values: dict[tuple, list[float]] = {}
    for run in _records(runs):
        if not _missing(run["test_median"]):
            values.setdefault(tuple(run[c] for c in CELL), []).append(float(run["test_median"]))
    groups: dict[tuple, list[tuple]] = {}
    for key in values:
        groups.setdefault((key[0], key[2], key[3]), []).append(key)
    out = []
    for (algorithm, task, sign), keys in groups.items():
        if len(keys) < 2:
            continue
        for key in keys:
            others = [k for k in keys if k != key]
            best = max(others, key=lambda k: statistics.fmean(values[k]))
            x, y = values[key], values[best]
            low, high = improvement_ci(x, y, **(bootstrap or {}))
            out.append({"algorithm": algorithm, "task": task, "reward_sign": sign, "handler": key[1],
                        "other": best[1], "p": probability_of_improvement(x, y), "low": low, "high": high,
                        "n": len(x), "n_other": len(y)})  # fmt: skip
    return out


def load_published() -> list[dict]:
    """The paper's published Tables I and II (72 cells): algorithm, handler, task,
    reward_sign, mean, sd, underlined."""
    text = resources.files("tdterm").joinpath("data/published_tables.csv").read_text()
    rows = []
    for row in csv.DictReader(io.StringIO(text)):
        row["mean"], row["sd"] = float(row["mean"]), float(row["sd"])
        row["underlined"] = row["underlined"].strip().lower() in ("1", "true")
        rows.append(row)
    return rows


@dataclass
class Cell:
    algorithm: str
    handler: str
    column: Column
    n: int = 0
    planned: int = 0
    mean: float = math.nan
    sd: float = math.nan
    underline: bool = False
    p_value: float = math.nan
    paper_mean: float | None = None
    paper_sd: float | None = None
    paper_underline: bool | None = None
    value: float = math.nan  # the statistic the table shows (the mean unless --stat)
    low: float = math.nan  # its confidence interval, where one was asked for
    high: float = math.nan

    @property
    def empty(self) -> bool:
        return self.n == 0


@dataclass
class PaperTable:
    """One of the paper's tables filled from runs: rows are (algorithm, handler) pairs, one
    :class:`Cell` per row and column; ``budget`` the runs' budget, ``paper`` whether the
    published values are shown beside the measured ones."""

    number: int
    columns: list[Column]
    rows: list[tuple[str, str]]
    cells: dict[tuple[str, str, int], Cell]
    budget: dict
    paper: bool = False
    stat: str = "mean"  # what a cell shows: mean, iqm or median over seeds
    ci: bool = False  # with its bootstrap interval in place of the SD
    by: str | None = None  # a swept key shown as rows ("underest lam=0.5")
    improvements: list = dataclasses.field(default_factory=list)  # P(X > Y) per group, with ci

    @property
    def heading(self) -> str:
        """What a cell holds: "mean of test medians (SD)", "iqm of test medians [95% CI]"."""
        return f"{self.stat} of test medians " + ("[95% CI]" if self.ci else "(SD)")

    @property
    def name(self) -> str:
        return table_name(self.number)

    def cell(self, algorithm: str, handler: str, j: int) -> Cell:
        return self.cells[(algorithm, handler, j)]


STATS = ("mean", "iqm", "median")


def build_table(
    runs: Iterable[Record],
    table: int,
    *,
    alpha: float = 0.05,
    paper: bool = False,
    stat: str = "mean",
    ci: bool = False,
    by: str | None = None,
    tasks: Sequence[str] | None = None,
) -> PaperTable:
    """Table ``table`` from one mapping per run (the keys of
    :meth:`tdterm.results.store.Store.run_records`). A cell shows ``stat`` over seeds with the SD or,
    with ``ci``, its bootstrap interval; ``by`` (a swept key: lam, truncation, sac.hidden ...)
    splits each handler's row by that key's value. ``tasks``: in place of a paper table, a
    table of these tasks (:func:`task_columns`; ``table`` is then 0), with the same rows, test
    and formats. A cell holding two configurations raises
    :class:`tdterm.results.selection.MixedConfigurations` (a LookupError)."""
    if tasks is not None:
        columns, table = task_columns(tasks, runs), 0
    elif table not in PAPER_TABLES:
        raise ValueError(f"unknown table {table!r}; known tables: 1, 2")
    else:
        columns = PAPER_TABLES[table]
    if stat not in STATS:
        raise ValueError(f"unknown statistic {stat!r}; known: {', '.join(STATS)}")
    wanted = {(c.task, c.sign) for c in columns}
    runs = [r for r in _records(runs) if (r["task"], r["reward_sign"]) in wanted]
    if not runs and not paper:
        raise LookupError(f"the database holds no runs for {table_name(table)} (--paper shows the published table)")
    if by is not None:
        check_configurations(runs, by)
        runs = [{**r, "handler": f"{r['handler']} {by}={value_text(by_value(r, by))}"} for r in runs]
    done = [r for r in runs if r["status"] == "done" and not _missing(r["test_median"])]
    index = {tuple(r[c] for c in CELL): r for r in summarize(done, alpha, ci=ci)}  # (summaries: plain dicts)
    planned: dict[tuple, int] = {}
    for r in runs:
        key = cell_of(r)
        planned[key] = planned.get(key, 0) + 1
    published = {}
    if paper:
        published = {(p["algorithm"], p["handler"], p["task"], p["reward_sign"]): p for p in load_published()}

    # With no runs at all (and --paper), the rows are the paper's.
    present = {r["algorithm"] for r in runs} or set(ALGORITHMS)
    algorithms = [a for a in ALGORITHMS if a in present] + sorted(present - set(ALGORITHMS))
    present = {r["handler"] for r in runs} or set(PAPER_HANDLERS)
    handlers = sorted(present, key=_handler_order)
    cells: dict[tuple[str, str, int], Cell] = {}
    for algorithm in algorithms:
        for handler in handlers:
            for j, column in enumerate(columns):
                key = (algorithm, handler, column.task, column.sign)
                cell = Cell(algorithm, handler, column, planned=planned.get(key, 0))
                row = index.get(key)
                if row is not None:
                    cell.n, cell.mean, cell.sd = row["n"], row["mean"], row["sd"]
                    cell.underline, cell.p_value = row["underline"], row["p_value"]
                    cell.value = row[stat]
                    if ci:
                        prefix = {"mean": "ci", "iqm": "iqm", "median": "median"}[stat]
                        cell.low, cell.high = row[f"{prefix}_low"], row[f"{prefix}_high"]
                p = published.get(key)
                if p is not None:
                    cell.paper_mean, cell.paper_sd, cell.paper_underline = p["mean"], p["sd"], p["underlined"]
                cells[(algorithm, handler, j)] = cell

    def median(key: str) -> float | None:
        values = [r[key] for r in cast("list[dict[str, Any]]", done) if not _missing(r.get(key))]
        return float(statistics.median(values)) if values else None

    def distinct(key: str) -> list[int]:
        return sorted({int(r[key]) for r in cast("list[dict[str, Any]]", runs) if not _missing(r.get(key))})

    budget = {
        "trained_episodes": median("episodes"),
        "trained_steps": median("env_steps"),
        "episodes": distinct("episodes_budget"),
        "max_steps": distinct("max_steps"),
        "test_episodes": distinct("test_episodes"),
        "seeds": len({r["seed"] for r in runs}),
        # (algorithm, task) -> "100000 episodes or 60000 env steps", where budgets differ
        "per_run": {
            (r["algorithm"], r["task"]): _budget_text(r["episodes_budget"], r.get("max_steps"))
            for r in runs
            if not _missing(r.get("episodes_budget"))
        },
    }
    rows = [(a, h) for a in algorithms for h in handlers]
    return PaperTable(table, columns, rows, cells, budget, paper, stat, ci, by, improvements(done) if ci else [])


def _handler_order(label: str) -> tuple:
    """zero, ignore, underest, then other handlers by name; a --by row after its handler's
    others, by its value (numbers in numeric order)."""
    handler, _, variant = label.partition(" ")
    rank = PAPER_HANDLERS.index(handler) if handler in PAPER_HANDLERS else len(PAPER_HANDLERS)
    value = variant.partition("=")[2]
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    return (rank, handler, 0 if number == number else 1, number if number == number else 0.0, value)


def table_name(table: int) -> str:
    """The paper's name of a table, the same in every title, header and message."""
    if table == 0:
        return "Task table"  # tdterm report --tasks
    return f"Table {'I' * table}" if table in (1, 2) else f"Table {table}"


def short_count(n: int) -> str:
    """12345 -> '12.3k', 200000 -> '200k': budgets stay short enough for 80 columns."""
    if n < 10_000:
        return str(n)
    if n < 1_000_000:
        return f"{n / 1000:.3g}k" if n < 100_000 else f"{n // 1000}k"
    return f"{n / 1e6:.3g}M"


def format_number(x: float | None, digits: int = 1) -> str:
    """A table's number: one decimal, "—" where there is none."""
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


@dataclass(frozen=True)
class CellText:
    """A cell's pieces, each formatted once; :func:`format_cell` (and the CLI's terminal
    table) lay them out and mark the underlines in their own markup."""

    mean: str  # "26.9", or "—" for a cell without runs
    underline: bool
    sd: str | None  # "(0.1)", None for a cell without runs
    short: str | None  # "n=2" where fewer seeds finished than were planned
    paper: tuple[str, bool, str | None] | None  # (mean, underlined, "(sd)"); ("—", False, None): not published


def cell_text(cell: Cell, paper: bool = False, ci: bool = False) -> CellText:
    """The cell's pieces: its statistic (``cell.value``, the mean by default) and SD, or with
    ``ci`` its interval ``[low, high]``."""
    published = None
    if paper:
        published = (
            ("—", False, None)
            if cell.paper_mean is None
            else (format_number(cell.paper_mean), bool(cell.paper_underline), f"({format_number(cell.paper_sd)})")
        )
    if cell.empty:
        return CellText("—", False, None, None, published)
    value = cell.mean if _missing(cell.value) else cell.value
    spread = f"[{format_number(cell.low)}, {format_number(cell.high)}]" if ci else f"({format_number(cell.sd)})"
    return CellText(
        format_number(value), cell.underline, spread, f"n={cell.n}" if cell.n < cell.planned else None, published
    )


# style -> (underline markup, empty cell, seeds-short markup)
_STYLES = {
    "markdown": ("<u>{}</u>", "—", "{}"),
    "latex": ("\\underline{{{}}}", "---", "${}$"),
    "plain": ("_{}_", "—", "{}"),
}


def format_cell(cell: Cell, style: str, *, paper: bool = False, ci: bool = False) -> str:
    """One cell as text: ``markdown`` (``<u>`` underlines), ``latex`` (``\\underline``) or
    ``plain`` (``_26.9_``); with ``paper``, the published value follows."""
    try:
        under, empty, short = _STYLES[style]
    except KeyError:
        raise ValueError(f"unknown cell style {style!r}; known: {', '.join(_STYLES)}") from None
    t = cell_text(cell, paper, ci)
    mark = lambda text, on: under.format(text) if on else text  # noqa: E731
    text = empty if t.sd is None else f"{mark(t.mean, t.underline)} {t.sd}"
    if t.short:
        text += " " + short.format(t.short)
    if t.paper is not None:
        mean, underlined, sd = t.paper
        if style == "latex":  # the paper's layout: the published mean in brackets
            text += "" if sd is None else f" [paper {mark(mean, underlined)}]"
        else:
            text += f" · paper {mark(mean, underlined)}" + ("" if sd is None else f" {sd}")
    return text


def _budget_text(episodes: Any, max_steps: Any) -> str:
    steps = "" if _missing(max_steps) else f" or {int(max_steps)} env steps"
    return f"{int(episodes)} episodes{steps}"


def budget_line(table: PaperTable) -> str:
    budget = table.budget

    def join(values):
        return "/".join(str(v) for v in values) if values else "—"

    steps = f" or {join(budget['max_steps'])} env steps, whichever came first" if budget["max_steps"] else ""
    per_run = budget.get("per_run") or {}
    if len(set(per_run.values())) > 1:  # budgets per algorithm or task: say which is which
        groups: dict[str, list[str]] = {}
        for (algorithm, task), text in sorted(per_run.items()):
            groups.setdefault(f"{algorithm_label(algorithm)} {text}", []).append(task)
        listed = "; ".join(f"{k} ({', '.join(v)})" for k, v in groups.items())
        return (
            f"{table.name}: {table.stat} {'[95% CI]' if table.ci else '(SD)'} over seeds of each run's test median; "
            f"budgets, whichever came first: {listed}; {budget['seeds']} seeds; {join(budget['test_episodes'])} "
            "test episodes (the paper: 2000 episodes, 12 seeds, 100 test episodes)."
        )
    trained = ""
    if budget.get("trained_steps") is not None and budget.get("trained_episodes") is not None:
        trained = f" (median run: {budget['trained_episodes']:.0f} episodes, {budget['trained_steps']:.0f} env steps)"
    return (
        f"{table.name}: {table.stat} {'[95% CI]' if table.ci else '(SD)'} over seeds of each run's test median; "
        f"budget {join(budget['episodes'])} "
        f"episodes{steps}{trained}; {budget['seeds']} seeds; {join(budget['test_episodes'])} test episodes "
        f"(the paper: 2000 episodes, 12 seeds, 100 test episodes)."
    )


def interval_line(table: PaperTable) -> str:
    """How the intervals were computed (printed under a table that shows them)."""

    return (
        f"Intervals: {b['level']:.0%} {b['method']} bootstrap over seeds (scipy.stats.bootstrap), "
        f"{b['resamples']} resamples, seed {b['seed']}; P(X > Y): the probability that a seed of handler X "
        "ends above one of Y, the best other handler of its group (Mann-Whitney, ties count one half), "
        "each sample resampled on its own."
    )


def improvement_lines(table: PaperTable) -> list[str]:
    """One line per handler and group: P(X > Y) [low, high]."""
    out = []
    for r in table.improvements:
        where = f"{algorithm_label(r['algorithm'])} {r['task']} {r['reward_sign']}"
        out.append(
            f"{where}: P({r['handler']} > {r['other']}) = {r['p']:.2f} "
            f"[{format_number(r['low'], 2)}, {format_number(r['high'], 2)}] (n = {r['n']} / {r['n_other']})"
        )
    return out


UNDERLINE_MARK = "_"  # _26.9_: underlined, visible without a terminal's styles (a pipe, a log)


def _rich(paper_table: PaperTable, *, alpha: float, paper: bool, ci: bool, width: int, styles: bool) -> str:
    """The table for a terminal (rich): columns where nothing ran are hidden (listed below
    it); a number is never cut: when the columns do not fit ``width``, the table is printed in
    blocks of columns, each with its method and handler. ``styles``: with the terminal's
    styles (an underline in red and bold), else plain text with the marks alone."""
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    rows, cells, columns = paper_table.rows, paper_table.cells, paper_table.columns
    console = Console(width=width, record=True, file=io.StringIO(), force_terminal=styles,
                      color_system="standard" if styles else None)  # fmt: skip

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
    blocks: list[list[int]] = []
    block: list[int] = []
    used = fixed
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
    return console.export_text(styles=styles)


def render(
    runs: Iterable[Record],
    table: int,
    fmt: str = "markdown",
    *,
    alpha: float = 0.05,
    paper: bool = False,
    stat: str = "mean",
    ci: bool = False,
    by: str | None = None,
    width: int = 120,
    styles: bool = False,
    tasks: Sequence[str] | None = None,
) -> str:
    """The table as text in ``fmt``: ``rich`` (a terminal's table, ``width`` columns wide,
    with its ``styles`` or without), markdown, latex or csv. ``stat``, ``ci`` and ``by`` as in
    :func:`build_table`."""
    if fmt not in ("markdown", "latex", "csv", "rich"):
        raise ValueError(f"unknown format {fmt!r}; known formats: rich, markdown, latex, csv")
    t = build_table(runs, table, alpha=alpha, paper=paper, stat=stat, ci=ci, by=by, tasks=tasks)
    if fmt == "csv":
        return _csv(t)
    if fmt == "rich":
        return _rich(t, alpha=alpha, paper=paper, ci=ci, width=width, styles=styles)
    head, rule = budget_line(t), UNDERLINE_RULE.format(alpha=alpha)
    lines = []
    if fmt == "markdown":
        lines += [head, ""]
        lines.append("| method | handler | " + " | ".join(c.label for c in t.columns) + " |")
        lines.append("| --- | --- | " + " | ".join("---" for _ in t.columns) + " |")
        for a, h in t.rows:
            texts = [format_cell(t.cell(a, h, j), "markdown", paper=paper, ci=ci) for j in range(len(t.columns))]
            lines.append(f"| {algorithm_label(a)} | {h} | " + " | ".join(texts) + " |")
        lines += ["", rule]
        if paper:
            lines.append(agreement_line(t.cells))
        if ci:
            lines += ["", interval_line(t), ""] + [f"- {line}" for line in improvement_lines(t)]
        return "\n".join(lines) + "\n"
    # LaTeX, in the paper's layout
    lines.append(f"% {head}")
    lines.append("\\begin{tabular}{l l | " + " ".join("c" for _ in t.columns) + "}")
    lines.append("\\hline\\hline")
    lines.append("Method & & " + " & ".join(c.label for c in t.columns) + " \\\\")
    lines.append("\\hline")
    for i, (a, h) in enumerate(t.rows):
        label = algorithm_label(a) if i == 0 or t.rows[i - 1][0] != a else ""
        texts = [format_cell(t.cell(a, h, j), "latex", paper=paper, ci=ci) for j in range(len(t.columns))]
        lines.append(f"{label} & \\textit{{{h}}} & " + " & ".join(texts) + " \\\\")
        if i + 1 == len(t.rows) or t.rows[i + 1][0] != a:
            lines.append("\\hline")
    lines.append("\\hline")
    lines.append("\\end{tabular}")
    lines.append(f"% {rule}")
    if paper:
        lines.append(f"% {agreement_line(t.cells)}")
    if ci:
        lines += [f"% {interval_line(t)}"] + [f"% {line}" for line in improvement_lines(t)]
    return "\n".join(lines) + "\n"


def _csv(t: PaperTable) -> str:
    records = []
    for a, h in t.rows:
        for j, col in enumerate(t.columns):
            c = t.cell(a, h, j)
            rec = {
                "table": t.number,
                "algorithm": a,
                "handler": h,
                "task": col.task,
                "reward_sign": col.sign,
                "n": c.n,
                "planned": c.planned,
                "mean": c.mean,
                "sd": c.sd,
                "underline": c.underline,
                "p_value": c.p_value,
            }
            if t.stat != "mean" or t.ci:
                rec.update({t.stat if t.stat != "mean" else "value": c.value})
            if t.ci:
                rec.update(ci_low=c.low, ci_high=c.high)
            if t.paper:
                rec.update(paper_mean=c.paper_mean, paper_sd=c.paper_sd, paper_underline=c.paper_underline)
            records.append(rec)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(records[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: "" if _missing(v) else v for k, v in rec.items()} for rec in records)
    return buffer.getvalue()


def agreement(cells: dict) -> tuple[int, int]:
    """(cells whose underline verdict agrees with the paper's, cells compared)."""
    compared = [c for c in cells.values() if not c.empty and c.paper_underline is not None]
    return sum(c.underline == c.paper_underline for c in compared), len(compared)


def agreement_line(cells: dict) -> str:
    agree, total = agreement(cells)
    return f"Underline verdicts agree with the paper in {agree} of {total} cells that have results."


def test_metrics_table(runs: Iterable[Record], tasks: Sequence[str], *, alpha: float = 0.05) -> str:
    """A markdown table per task whose runs stored test metrics (a task's episode metrics over
    its test episodes: :mod:`tdterm.train.envs.swing_chain`'s amplitude, frequency, synchrony,
    survival): rows method x handler, a column per metric, each cell the mean (SD) over seeds of
    each run's mean over its test episodes, underlined where clearly lower than the group's best
    by the tables' test (higher is better for every metric). Runs need their ``diagnostics``."""
    records = [r for r in _records(runs) if r["status"] == "done"]
    out = []
    for task in tasks:
        own = [r for r in records if r["task"] == task and isinstance(r.get("diagnostics"), dict)]
        names: list[str] = []
        for r in own:
            for name in r["diagnostics"].get("test") or {}:
                if name not in names:
                    names.append(name)
        if not names:
            continue
        cells: dict[tuple, dict] = {}
        for name in names:
            scored = []
            for r in own:
                values = (r["diagnostics"].get("test") or {}).get(name)
                if values:
                    scored.append({**{k: r[k] for k in CELL + ["seed"]}, "test_median": statistics.fmean(values)})
            for row in summarize(scored, alpha):
                cells[(row["algorithm"], row["handler"], row["reward_sign"], name)] = row
        rows = sorted({(a, h, s) for a, h, s, _ in cells}, key=lambda k: (k[0], _handler_order(k[1]), k[2]))
        signs = {s for _, _, s in rows}
        out.append(f"{task}: test metrics, mean (SD) over seeds of each run's mean over its test episodes; "
                   f"underlined: clearly lower than the best of its group (p < {alpha} after Holm)\n")  # fmt: skip
        head = ["method", "handler"] + (["sign"] if signs != {"original"} else []) + names
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + " --- |" * len(head))
        for a, h, s in rows:
            texts = []
            for name in names:
                c = cells.get((a, h, s, name))
                if c is None:
                    texts.append("—")
                    continue
                mean = f"{c['mean']:.3f}"
                sd = "" if math.isnan(c["sd"]) else f" ({c['sd']:.3f})"
                texts.append((f"<u>{mean}</u>" if c["underline"] else mean) + sd)
            sign = [s] if signs != {"original"} else []
            out.append("| " + " | ".join([algorithm_label(a), h, *sign, *texts]) + " |")
        out.append("")
    if not out:
        raise LookupError(f"the selected runs of {', '.join(tasks)} stored no test metrics")
    return "\n".join(out)
