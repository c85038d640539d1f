"""Why a cell's underline verdict differs from the paper's: the evidence, and a reading of it.

For every cell with results whose underline verdict is not the paper's (the cells that the
``--paper`` agreement line counts against), :func:`explain` gives

* the evidence: the cell's mean with its 95% bootstrap interval and seeds, its Holm-adjusted
  p against its group's best, the paper's mean (SD) and verdict; and for each handler of the
  group, how its training return moved over the last fifth of its env steps (the mean of the
  stored points there minus that of the fifth before: the median over seeds, and how many
  seeds rose by more than :data:`RISING` of the paper's range of means for that task and sign,
  over both algorithms: :func:`tdterm.results.claims.paper_scales`);
* a reading, the first rule that applies, and the cause it puts the disagreement down to (a
  group where a handler has fewer than 2 seeds is only *not tested*):

  1. **nothing learned at this budget**: the group's best mean is below the midpoint of the
     paper's means for that task and sign (as :mod:`tdterm.results.claims` judges it); *budget too short* where most
     of the group's seeds rose in the last fifth ("curves still rising"), else *the learner
     is the standard one* ("curves flat": the standard PPO/SAC does not learn it here, the
     author's variants did);
  2. **a negligible gap**, *at the ceiling*: underlined here, but its mean lies within
     :data:`NEGLIGIBLE` of the paper's range of the best one's (both solve the task; seeds
     barely vary, so a tiny gap is significant);
  3. **the paper's reading reversed**, *the learner is the standard one*: underlined in the
     paper, here the best of its group;
  4. **same direction, not significant**, *seed noise*: underlined in the paper, here below
     the group's best but not clearly at this many seeds (the two intervals are given);
  5. **clearly worse here**: not underlined in the paper; *budget too short* where most of
     its seeds rose in the last fifth ("still rising"), else *the learner is the standard
     one* ("flat").

The reading is mechanical: the evidence is printed beside it to be judged.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from tdterm.core.diagnostics import series
from tdterm.results.claims import paper_scales, table_groups
from tdterm.results.report import CELL, Cell, PaperTable, algorithm_label, build_table, format_number

# What each reading puts a disagreement down to.
BUDGET, LEARNER, NOISE, CEILING, UNTESTED = (
    "budget too short", "the learner is the standard one", "seed noise", "at the ceiling", "not tested"
)  # fmt: skip
CAUSES = (BUDGET, LEARNER, NOISE, CEILING, UNTESTED)
RISING = 0.05  # a seed's curve "rose": its last fifth above the fifth before by 5% of the paper's range
NEGLIGIBLE = 0.01  # a gap within 1% of the paper's range of means is negligible

__all__ = ["Disagreement", "explain", "render_disagreements", "trend"]


def trend(diagnostics: dict | None, fraction: float = 0.2) -> float | None:
    """The mean training return over the last ``fraction`` of a run's env steps minus that over
    the ``fraction`` before (the stored points of :mod:`tdterm.core.diagnostics`), None where either
    stretch holds no point."""

    xs, ys = series(diagnostics, "return", "env_steps")
    if not xs:
        return None
    end = float(xs[-1])
    last = [y for x, y in zip(xs, ys) if x > end * (1 - fraction)]
    before = [y for x, y in zip(xs, ys) if end * (1 - 2 * fraction) < x <= end * (1 - fraction)]
    if not last or not before:
        return None
    return statistics.fmean(last) - statistics.fmean(before)


@dataclass(frozen=True)
class Disagreement:
    algorithm: str
    task: str
    sign: str
    handler: str
    cause: str  # one of CAUSES
    reading: str
    evidence: str

    def line(self) -> str:
        where = f"{algorithm_label(self.algorithm)}, {self.task} {self.sign}, `{self.handler}`"
        return f"**{where}** — *{self.cause}*: {self.reading}. {self.evidence}"


def _interval(c: Cell) -> str:
    if math.isnan(c.low):
        return f"{format_number(c.mean)} (n = {c.n})"
    return f"{format_number(c.mean)} [{format_number(c.low)}, {format_number(c.high)}] (n = {c.n})"


def _curves(cells: dict, trends: dict, scale: float) -> tuple[str, dict]:
    """The group's curve line and, per handler, (seeds that rose, seeds with a trend)."""
    parts, rose = [], {}
    for handler, c in cells.items():
        values = trends.get((c.algorithm, handler, c.column.task, c.column.sign), [])
        if not values:
            continue
        up = sum(v > RISING * scale for v in values)
        rose[handler] = (up, len(values))
        parts.append(f"{handler} {statistics.median(values):+.1f} ({up} of {len(values)} seeds rising)")
    line = "Last fifth of the budget against the fifth before: " + "; ".join(parts) + "." if parts else ""
    return line, rose


def _mostly(counts: Sequence[tuple[int, int]]) -> bool:
    up, total = sum(u for u, _ in counts), sum(n for _, n in counts)
    return total > 0 and up > total / 2


def explain(table: PaperTable, trends: dict) -> list[Disagreement]:
    """Every cell of ``table`` (built with ``paper=True`` and ``ci=True``) whose underline verdict
    is not the paper's, read by the rules of this module. ``trends``: (algorithm, handler, task,
    sign) -> the :func:`trend` of each of its runs."""
    groups = table_groups(table)
    scales = paper_scales(table)
    out = []
    for (algorithm, task, sign), cells in groups.items():
        measured = {h: c for h, c in cells.items() if not c.empty}
        odd = [c for c in measured.values() if c.paper_underline is not None and c.underline != c.paper_underline]
        if not odd:
            continue
        low, high = scales[(task, sign)]
        scale = (high - low) or max(1.0, abs(high))
        best = max(measured.values(), key=lambda c: c.mean)
        curves, rose = _curves(measured, trends, scale)
        few = sorted(h for h, c in cells.items() if c.n < 2)
        for c in odd:
            if few:
                cause, reading = UNTESTED, f"fewer than 2 seeds for {', '.join(few)}"
            elif best.mean < (low + high) / 2:
                still = _mostly(list(rose.values()))
                cause = BUDGET if still else LEARNER
                reading = "nothing learned at this budget, " + (
                    "curves still rising (a longer budget may learn it)" if still else "curves flat"
                )
                reading += (
                    f": the best mean, {best.handler} {format_number(best.mean)}, is below "
                    f"{format_number((low + high) / 2)}, the midpoint of the paper's means for {task} {sign}"
                )
            elif c.underline and best.mean - c.mean < NEGLIGIBLE * scale:
                cause = CEILING
                reading = (
                    f"a negligible gap: {format_number(best.mean - c.mean)} below {best.handler}, "
                    f"under {NEGLIGIBLE:.0%} of the paper's range of means ({format_number(scale)}): both at the "
                    "task's ceiling, with seeds that barely vary"
                )
            elif c.paper_underline and c is best:
                cause, reading = LEARNER, "the paper's reading reversed: here it is the best of its group"
            elif c.paper_underline:
                cause = NOISE
                reading = (
                    f"same direction, not significant: below {best.handler} {_interval(best)} "
                    f"but not clearly at {c.n} seeds"
                )
            else:
                up = rose.get(c.handler)
                still = up is not None and _mostly([up])
                cause = BUDGET if still else LEARNER
                reading = "clearly worse here, " + (
                    "its curves still rising (the budget is short for it)" if still else "its curves flat"
                )
            p = "untested" if few else "the reference" if c is best else f"adjusted p = {c.p_value:.3g}"
            paper_text = (
                f"paper {'underlined' if c.paper_underline else 'not underlined'}, {format_number(c.paper_mean)}"
            )
            if c.paper_sd is not None:
                paper_text += f" ({format_number(c.paper_sd)})"
            evidence = f"Here {_interval(c)}, {p}; {paper_text}. {curves}".strip()
            out.append(Disagreement(algorithm, task, sign, c.handler, cause, reading, evidence))
    return out


def render_disagreements(runs, table: int, *, alpha: float = 0.05) -> str:
    """The disagreements of Table ``table`` as a markdown list (``runs``: records with their
    ``diagnostics``, as :meth:`tdterm.results.store.Store.run_records` gives them with diagnostics)."""
    t = build_table(runs, table, alpha=alpha, paper=True, ci=True)
    trends: dict[tuple, list[float]] = {}
    for r in runs:
        if r.get("status") != "done":
            continue
        v = trend(r.get("diagnostics"))
        if v is not None:
            trends.setdefault(tuple(r[k] for k in CELL), []).append(v)
    found = explain(t, trends)
    if not found:
        return "- none: every cell with results has the paper's underline verdict\n"
    return "".join(f"- {d.line()}\n" for d in found)
