"""The paper's claims about its Tables I and II, checked one by one on a filled table.

Verdict agreement cell by cell is a weak measure: a cell where no handler learns "agrees"
with every paper cell that is not underlined. So each claim the paper's text makes about a
table (Section V) is checked where it applies -- per algorithm, task and reward sign -- and
marked:

* ``holds`` / ``does not hold``, from the table's underline test (a handler is "clearly
  worse" where it is underlined: one-sided Welch against the group's best, Holm-adjusted);
* ``not testable``: a handler of the group has fewer than 2 finished seeds, or the group did
  not learn at this budget -- its best mean is below the midpoint of the paper's lowest and
  highest means for that task and sign, over both algorithms (the paper's own scale of what
  learning the task reaches: a learner that falls at once near the bottom, one that solves
  it at the top), so that "no handler is clearly worse" says nothing. (The scale is the
  column's, not the group's: where every handler of a group learned in the paper, the
  group's own range is narrow and its midpoint would call real learning "nothing".)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from tdterm.results.report import PaperTable, algorithm_label, build_table, format_number, load_published

HOLDS, FAILS, UNTESTABLE = "holds", "does not hold", "not testable"


@dataclass(frozen=True)
class Claim:
    table: int
    text: str  # as the paper says it, shortened
    algorithms: tuple[str, ...]
    tasks: tuple[str, ...] | None  # None: every task of the table
    signs: tuple[str, ...] | None  # None: every sign of the table
    # (group's cells by handler) -> (True: holds / False: does not, the evidence)
    rule: Callable[[dict], tuple[bool, str]]


def _clearly_worse(handler: str) -> Callable[[dict], tuple[bool, str]]:
    def rule(cells: dict) -> tuple[bool, str]:
        c, best = cells[handler], _best(cells)
        if c is best:
            return False, f"{handler} is the best, {_mean(c)}"
        return c.underline, f"{handler} {_mean(c)} against {best.handler} {_mean(best)}, {_p(c)}"

    return rule


def _never_clearly_worse(handler: str) -> Callable[[dict], tuple[bool, str]]:
    def rule(cells: dict) -> tuple[bool, str]:
        c, best = cells[handler], _best(cells)
        if c is best:
            return True, f"{handler} is the best, {_mean(c)}"
        return not c.underline, f"{handler} {_mean(c)} against {best.handler} {_mean(best)}, {_p(c)}"

    return rule


def _learns_where(better: str, worse: str) -> Callable[[dict], tuple[bool, str]]:
    def rule(cells: dict) -> tuple[bool, str]:
        b, w = cells[better], cells[worse]
        ok = w.underline and not b.underline and b.mean > w.mean
        return ok, f"{better} {_mean(b)} ({_p(b)}), {worse} {_mean(w)} ({_p(w)})"

    return rule


PENDULUMS = ("pendulum-mujoco", "pendulum-bullet")
BOTH = ("ppo", "sac")
CLAIMS = [
    Claim(1, "with the negative reward `zero` does not learn Pendulum (clearly worse than the best handler)",
          BOTH, PENDULUMS, ("negative",), _clearly_worse("zero")),
    Claim(1, "with the negative reward `underest` learns Pendulum where `zero` does not",
          BOTH, PENDULUMS, ("negative",), _learns_where("underest", "zero")),
    Claim(1, "`underest` is never clearly worse than the best handler", BOTH, None, None,
          _never_clearly_worse("underest")),
    Claim(1, "with the PPO-based learner `ignore` does not solve Pendulum, whatever the reward",
          ("ppo",), PENDULUMS, None, _clearly_worse("ignore")),
    Claim(1, "with the SAC-based learner `ignore` fails on no task", ("sac",), None, None,
          _never_clearly_worse("ignore")),
    Claim(2, "with the SAC-based learner `zero` is clearly worse than the others", ("sac",), None, None,
          _clearly_worse("zero")),
    Claim(2, "with the SAC-based learner `ignore` is consistently high", ("sac",), None, None,
          _never_clearly_worse("ignore")),
    Claim(2, "with the PPO-based learner `underest` scores high except on FingerSpin", ("ppo",),
          ("cartpole-sparse", "cheetah-run", "walker-walk"), None, _never_clearly_worse("underest")),
]  # fmt: skip


@dataclass(frozen=True)
class Verdict:
    claim: Claim
    algorithm: str
    task: str
    sign: str
    verdict: str
    evidence: str

    def line(self) -> str:
        where = f"{algorithm_label(self.algorithm)}, {self.task} {self.sign}"
        return f"**{self.verdict}** — {where}: {self.evidence}"


def _mean(cell) -> str:
    return f"{format_number(cell.mean)} (n = {cell.n})"


def _p(cell) -> str:
    if cell.p_value != cell.p_value:  # NaN: the reference, or not tested
        return "the reference"
    return f"adjusted p = {cell.p_value:.3g}"


def _best(cells: dict):
    return max(cells.values(), key=lambda c: c.mean)


def check(table: PaperTable) -> list[Verdict]:
    """Every claim about ``table`` at every group it applies to (a table built with
    ``paper=True``, whose cells carry the paper's means)."""
    out = []
    groups = table_groups(table)
    scales = paper_scales(table)
    for claim in CLAIMS:
        if claim.table != table.number:
            continue
        for (algorithm, task, sign), cells in groups.items():
            if algorithm not in claim.algorithms or (claim.tasks and task not in claim.tasks):
                continue
            if (claim.signs and sign not in claim.signs) or not {"zero", "ignore", "underest"} <= set(cells):
                continue
            if all(c.n == 0 for c in cells.values()):
                continue  # nothing ran in this group
            out.append(_judge(claim, algorithm, task, sign, cells, scales.get((task, sign))))
    return out


def table_groups(table: PaperTable) -> dict[tuple[str, str, str], dict]:
    """(algorithm, task, sign) -> {handler: its Cell}: the groups the underline test compares within."""
    groups: dict[tuple, dict] = {}
    for (algorithm, handler, j), cell in table.cells.items():
        col = table.columns[j]
        groups.setdefault((algorithm, col.task, col.sign), {})[handler] = cell
    return groups


def paper_scales(table: PaperTable) -> dict[tuple[str, str], tuple[float, float]]:
    """(task, sign) -> the paper's lowest and highest published mean in each column of
    ``table``, over every algorithm and handler: the scale "learned" is judged on."""
    columns = {(c.task, c.sign) for c in table.columns}
    means: dict[tuple[str, str], list[float]] = {}
    for row in load_published():
        key = (row["task"], row["reward_sign"])
        if key in columns:
            means.setdefault(key, []).append(row["mean"])
    return {key: (min(v), max(v)) for key, v in means.items()}


def _judge(claim: Claim, algorithm: str, task: str, sign: str, cells: dict, scale) -> Verdict:
    few = [h for h, c in cells.items() if c.n < 2]
    if few:
        return Verdict(claim, algorithm, task, sign, UNTESTABLE, f"fewer than 2 seeds for {', '.join(sorted(few))}")
    best = _best(cells)
    if scale is not None:
        low, high = scale
        midpoint = (low + high) / 2
        if best.mean < midpoint:
            return Verdict(claim, algorithm, task, sign, UNTESTABLE,
                           f"nothing learned at this budget: the best mean, {best.handler} {_mean(best)}, is below "
                           f"{format_number(midpoint)}, the midpoint of the paper's means for {task} {sign} "
                           f"({format_number(low)}–{format_number(high)})")  # fmt: skip
    ok, evidence = claim.rule(cells)
    return Verdict(claim, algorithm, task, sign, HOLDS if ok else FAILS, evidence)


def render_claims(runs, table: int, *, alpha: float = 0.05) -> str:
    """The claim list as markdown: each claim, then one line per group it applies to."""
    t = build_table(runs, table, alpha=alpha, paper=True)
    verdicts = check(t)
    lines = []
    for claim in (c for c in CLAIMS if c.table == table):
        mine = [v for v in verdicts if v.claim is claim]
        counts = {k: sum(v.verdict == k for v in mine) for k in (HOLDS, FAILS, UNTESTABLE)}
        summary = ", ".join(f"{k} {n}" for k, n in counts.items() if n)
        lines.append(f"- {claim.text}: {summary or 'no group with results'}")
        lines += [f"  - {v.line()}" for v in mine]
    return "\n".join(lines) + "\n"
