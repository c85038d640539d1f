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
import io
import math
import statistics
from dataclasses import dataclass
from importlib import resources
from typing import Any, Iterable, Mapping, Optional, Sequence

# Plain Python throughout -- no pandas, no NumPy: `tdterm report` starts in a fraction of the
# time those imports take (pandas alone was most of its start-up).
Record = Mapping[str, Any]

__all__ = ["TABLES", "UNDERLINE_RULE", "holm", "load_published", "render", "summarize", "table_cells"]

UNDERLINE_RULE = (
    "Underlined: within each algorithm, task and reward sign, the handler with the highest mean is "
    "the reference; each other handler gets a one-sided Welch t-test (its mean lower than the "
    "reference's), p-values Holm-adjusted within the group, underlined where adjusted p < {alpha:g}. "
    "Groups where a handler has fewer than 2 seeds are not tested."
)

ALGORITHM_LABELS = {"ppo": "PPO-based", "sac": "SAC-based"}
HANDLER_ORDER = ["zero", "ignore", "underest"]


@dataclass(frozen=True)
class Column:
    task: str
    sign: str
    label: str


TABLES: dict[int, list[Column]] = {
    1: [Column(task, sign, f"{label} {sign.capitalize()}")
        for task, label in [("pendulum-mujoco", "Pendulum Mujoco"), ("pendulum-bullet", "Pendulum Pybullet"),
                            ("reacher-mujoco", "Reacher Mujoco"), ("reacher-bullet", "Reacher Pybullet")]
        for sign in ("positive", "negative")],
    2: [Column("cartpole-sparse", "original", "CartPole (sparse)"),
        Column("finger-spin", "original", "FingerSpin (sparse)"),
        Column("cheetah-run", "original", "Cheetah"),
        Column("walker-walk", "original", "Walker")],
}

GROUP = ["algorithm", "task", "reward_sign"]
CELL = ["algorithm", "handler", "task", "reward_sign"]


def holm(p_values: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values, in the input order."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    adjusted = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted


def _incomplete_beta(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), by its continued fraction
    (modified Lentz), on the side of x where it converges fast."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - _incomplete_beta(b, a, 1.0 - x)
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    tiny, eps = 1e-300, 1e-16
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    f = d
    for m in range(1, 500):
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            f *= c * d
        if abs(c * d - 1.0) < eps:
            break
    return math.exp(log_front) * f / a


def student_t_cdf(dof: float, t: float) -> float:
    """P(T <= t) for Student's t with ``dof`` (real, > 0) degrees of freedom."""
    tail = 0.5 * _incomplete_beta(dof / 2.0, 0.5, dof / (dof + t * t))
    return tail if t < 0 else 1.0 - tail


def _one_sided_welch(sample: Sequence[float], reference: Sequence[float]) -> float:
    """p of Welch's t-test, alternative: mean(sample) < mean(reference).

    The same as scipy.stats.ttest_ind(sample, reference, equal_var=False, alternative="less")
    (the tests check it), with the t CDF computed here: importing SciPy would take a fifth of
    `tdterm report`'s start-up."""
    sample, reference = [float(x) for x in sample], [float(x) for x in reference]
    mean_s, mean_r = statistics.fmean(sample), statistics.fmean(reference)
    var_s, var_r = statistics.variance(sample, mean_s), statistics.variance(reference, mean_r)
    if var_s == 0 and var_r == 0:
        return 0.0 if mean_s < mean_r else 1.0
    a, b = var_s / len(sample), var_r / len(reference)
    t = (mean_s - mean_r) / math.sqrt(a + b)
    dof = (a + b) ** 2 / (a ** 2 / (len(sample) - 1) + b ** 2 / (len(reference) - 1))
    return student_t_cdf(float(dof), float(t))


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def summarize(runs: Iterable[Record], alpha: float = 0.05) -> list[dict]:
    """One record per (algorithm, handler, task, reward_sign), in first-seen order: the cell's
    keys and n, mean, sd, underline, p_value.

    ``runs`` holds one mapping per run with the keys algorithm, handler, task, reward_sign,
    seed, test_median (runs without a test median are left out).
    """
    values: dict[tuple, list[float]] = {}
    for run in runs:
        missing = set(CELL + ["seed", "test_median"]) - set(run)
        if missing:
            raise ValueError(f"summarize needs the keys {sorted(missing)}")
        if not _missing(run["test_median"]):
            values.setdefault(tuple(run[c] for c in CELL), []).append(float(run["test_median"]))
    out = [{**dict(zip(CELL, key)), "n": len(v), "mean": statistics.fmean(v),
            "sd": statistics.stdev(v) if len(v) > 1 else math.nan, "underline": False, "p_value": math.nan}
           for key, v in values.items()]
    groups: dict[tuple, list[int]] = {}
    for i, cell in enumerate(out):
        groups.setdefault(tuple(cell[c] for c in GROUP), []).append(i)
    for members in groups.values():
        if len(members) < 2 or any(out[i]["n"] < 2 for i in members):
            continue
        reference = max(members, key=lambda i: out[i]["mean"])  # the first of equal means
        others = [i for i in members if i != reference]
        ref_values = values[tuple(out[reference][c] for c in CELL)]
        raw = [_one_sided_welch(values[tuple(out[i][c] for c in CELL)], ref_values) for i in others]
        for i, p in zip(others, holm(raw)):
            out[i]["p_value"] = p
            out[i]["underline"] = bool(p < alpha)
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
    paper_mean: Optional[float] = None
    paper_sd: Optional[float] = None
    paper_underline: Optional[bool] = None

    @property
    def empty(self) -> bool:
        return self.n == 0


def table_cells(runs: Iterable[Record], table: int, *, alpha: float = 0.05, paper: bool = False):
    """(rows, cells, budget) for a table from one mapping per run (the keys of
    :meth:`tdterm.store.Store.run_records`); rows are (algorithm, handler) pairs."""
    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}; known tables: 1, 2")
    columns = TABLES[table]
    wanted = {(c.task, c.sign) for c in columns}
    runs = [r for r in runs if (r["task"], r["reward_sign"]) in wanted]
    if not runs and not paper:
        raise LookupError(f"the database holds no runs for {table_name(table)} (--paper shows the published table)")
    done = [r for r in runs if r["status"] == "done" and not _missing(r["test_median"])]
    index = {tuple(r[c] for c in CELL): r for r in summarize(done, alpha)}
    planned: dict[tuple, int] = {}
    for r in runs:
        key = tuple(r[c] for c in CELL)
        planned[key] = planned.get(key, 0) + 1
    published = {}
    if paper:
        published = {(p["algorithm"], p["handler"], p["task"], p["reward_sign"]): p for p in load_published()}
    # With no runs at all (and --paper), the rows are the paper's.
    present = {r["algorithm"] for r in runs} or {"ppo", "sac"}
    algorithms = [a for a in ("ppo", "sac") if a in present] + sorted(present - {"ppo", "sac"})
    present = {r["handler"] for r in runs} or set(HANDLER_ORDER)
    handlers = [h for h in HANDLER_ORDER if h in present] + sorted(present - set(HANDLER_ORDER))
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
                p = published.get(key)
                if p is not None:
                    cell.paper_mean, cell.paper_sd, cell.paper_underline = p["mean"], p["sd"], p["underlined"]
                cells[(algorithm, handler, j)] = cell

    def median(key: str) -> Optional[float]:
        values = [r[key] for r in done if not _missing(r.get(key))]
        return float(statistics.median(values)) if values else None

    def distinct(key: str) -> list[int]:
        return sorted({int(r[key]) for r in runs if not _missing(r.get(key))})

    budget = {
        "trained_episodes": median("episodes"),
        "trained_steps": median("env_steps"),
        "episodes": distinct("episodes_budget"),
        "max_steps": distinct("max_steps"),
        "test_episodes": distinct("test_episodes"),
        "seeds": len({r["seed"] for r in runs}),
    }
    return [(a, h) for a in algorithms for h in handlers], cells, budget


def table_name(table: int) -> str:
    """The paper's name of a table, the same in every title, header and message."""
    return f"Table {'I' * table}" if table in (1, 2) else f"Table {table}"


def _fmt(x: float) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f}"


def budget_line(table: int, budget: dict, alpha: float) -> str:
    def join(values):
        return "/".join(str(v) for v in values) if values else "—"

    steps = f" or {join(budget['max_steps'])} env steps, whichever came first" if budget["max_steps"] else ""
    trained = ""
    if budget.get("trained_steps") is not None and budget.get("trained_episodes") is not None:
        trained = (f" (median run: {budget['trained_episodes']:.0f} episodes, "
                   f"{budget['trained_steps']:.0f} env steps)")
    return (f"{table_name(table)}: mean (SD) over seeds of each run's test median; budget {join(budget['episodes'])} "
            f"episodes{steps}{trained}; {budget['seeds']} seeds; {join(budget['test_episodes'])} test episodes "
            f"(the paper: 2000 episodes, 12 seeds, 100 test episodes).")


def render(runs: Iterable[Record], table: int, fmt: str = "markdown", *, alpha: float = 0.05,
           paper: bool = False) -> str:
    """The table as text in ``fmt`` (markdown, latex, csv); ``rich`` returns a markdown fallback
    here (the CLI renders Rich tables itself via :func:`table_cells`)."""
    if fmt not in ("markdown", "latex", "csv", "rich"):
        raise ValueError(f"unknown format {fmt!r}; known formats: rich, markdown, latex, csv")
    rows, cells, budget = table_cells(runs, table, alpha=alpha, paper=paper)
    columns = TABLES[table]
    if fmt == "csv":
        records = []
        for (a, h) in rows:
            for j, col in enumerate(columns):
                c = cells[(a, h, j)]
                rec = {"table": table, "algorithm": a, "handler": h, "task": col.task, "reward_sign": col.sign,
                       "n": c.n, "planned": c.planned, "mean": c.mean, "sd": c.sd,
                       "underline": c.underline, "p_value": c.p_value}
                if paper:
                    rec.update(paper_mean=c.paper_mean, paper_sd=c.paper_sd, paper_underline=c.paper_underline)
                records.append(rec)
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(records[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows({k: "" if _missing(v) else v for k, v in rec.items()} for rec in records)
        return buffer.getvalue()

    def cell_text(c: Cell, under) -> str:
        if c.empty:
            text = "—"
        else:
            text = f"{under(_fmt(c.mean))} ({_fmt(c.sd)})"
            if c.n < c.planned:
                text += f" n={c.n}"
        if paper:
            if c.paper_mean is None:
                text += " · paper —"
            else:
                text += f" · paper {under(_fmt(c.paper_mean)) if c.paper_underline else _fmt(c.paper_mean)} ({_fmt(c.paper_sd)})"
        return text

    lines = []
    head = budget_line(table, budget, alpha)
    rule = UNDERLINE_RULE.format(alpha=alpha)
    if fmt in ("markdown", "rich"):
        lines.append(head)
        lines.append("")
        lines.append("| method | handler | " + " | ".join(c.label for c in columns) + " |")
        lines.append("| --- | --- | " + " | ".join("---" for _ in columns) + " |")
        for (a, h) in rows:
            texts = []
            for j in range(len(columns)):
                c = cells[(a, h, j)]
                texts.append(cell_text(c, lambda s, c=c: f"<u>{s}</u>" if c.underline else s)
                             if not paper else _paper_markdown(c))
            lines.append(f"| {ALGORITHM_LABELS.get(a, a)} | {h} | " + " | ".join(texts) + " |")
        lines.append("")
        lines.append(rule)
        if paper:
            lines.append(agreement_line(cells))
        return "\n".join(lines) + "\n"
    # LaTeX, in the paper's layout
    def tex_under(c: Cell):
        return lambda s: f"\\underline{{{s}}}" if c.underline else s

    lines.append(f"% {head}")
    lines.append("\\begin{tabular}{l l | " + " ".join("c" for _ in columns) + "}")
    lines.append("\\hline\\hline")
    lines.append("Method & & " + " & ".join(c.label for c in columns) + " \\\\")
    lines.append("\\hline")
    for i, (a, h) in enumerate(rows):
        label = ALGORITHM_LABELS.get(a, a) if i == 0 or rows[i - 1][0] != a else ""
        texts = []
        for j in range(len(columns)):
            c = cells[(a, h, j)]
            t = "---" if c.empty else f"{tex_under(c)(_fmt(c.mean))} ({_fmt(c.sd)})" + \
                (f" $n={c.n}$" if c.n < c.planned else "")
            if paper and c.paper_mean is not None:
                pm = _fmt(c.paper_mean)
                pm = "\\underline{" + pm + "}" if c.paper_underline else pm
                t += f" [paper {pm}]"
            texts.append(t)
        lines.append(f"{label} & \\textit{{{h}}} & " + " & ".join(texts) + " \\\\")
        if i + 1 == len(rows) or rows[i + 1][0] != a:
            lines.append("\\hline")
    lines.append("\\hline")
    lines.append("\\end{tabular}")
    lines.append(f"% {rule}")
    if paper:
        lines.append(f"% {agreement_line(cells)}")
    return "\n".join(lines) + "\n"


def _paper_markdown(c: Cell) -> str:
    measured = "—" if c.empty else (f"<u>{_fmt(c.mean)}</u>" if c.underline else _fmt(c.mean)) + \
        f" ({_fmt(c.sd)})" + (f" n={c.n}" if c.n < c.planned else "")
    if c.paper_mean is None:
        return f"{measured} · paper —"
    pm = f"<u>{_fmt(c.paper_mean)}</u>" if c.paper_underline else _fmt(c.paper_mean)
    return f"{measured} · paper {pm} ({_fmt(c.paper_sd)})"


def agreement(cells: dict) -> tuple[int, int]:
    """(cells whose underline verdict agrees with the paper's, cells compared)."""
    compared = [c for c in cells.values() if not c.empty and c.paper_underline is not None]
    return sum(c.underline == c.paper_underline for c in compared), len(compared)


def agreement_line(cells: dict) -> str:
    agree, total = agreement(cells)
    return f"Underline verdicts agree with the paper in {agree} of {total} cells that have results."
