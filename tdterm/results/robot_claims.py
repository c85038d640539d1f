"""The paper's three claims about its robot experiment (Section V), checked on ``swing-chain``
or ``swing-chain-v1`` runs (``tdterm report --tasks swing-chain-v1 --claims``).

The paper, SAC only: (1) ``zero`` overestimates the value at the failure and converges to the
failure as fast as possible; (2) ``ignore`` repeats the failure without learning why the
episode ended, so it gets fewer samples per episode and learns worse; (3) ``underest`` alone
learns to swing while keeping the current down. The paper evaluates a failed episode "as if
the lowest value of each criterion was obtained in the remaining time steps": here the
*evaluated return* of an episode is its return plus the lowest reward (-4) for each step of the
time limit it did not live, and each term's episode metric already scores 0 there.

Evidence per handler, over its seeds (each seed's value first, then mean and SD over seeds):
the training episodes' mean length (samples per episode), the failure rate over the last fifth
of training (an episode that ended before the time limit failed: the task ends otherwise only
by its time limit), and over the test episodes the survival, the three terms and the evaluated
return. The criteria, fixed before the preset was run:

1. holds where ``zero``'s test survival is at most 0.1 (it fails within 30 of 300 steps) and
   its late failure rate is at least 0.9;
2. holds where ``ignore``'s late failure rate is at least 0.5, its training episodes are
   clearly shorter than ``underest``'s, and its evaluated test return is clearly lower;
3. holds where ``underest``'s test survival is at least 0.9, its amplitude term is above the
   task's swing threshold (:data:`SWING_AMPLITUDE`: it swings), and both other handlers'
   evaluated test returns are clearly lower than its own.

"Clearly" is the tables' test: one-sided Welch over seeds, Holm-adjusted where two are made,
p < alpha.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping

from tdterm.core.handlers import PAPER_HANDLERS
from tdterm.core.stats import holm, one_sided_welch

__all__ = ["HOLD_STILL_AMPLITUDE", "LOWEST_REWARD", "ROBOT_TASKS", "SWING_AMPLITUDE", "evidence",
           "render_robot_claims"]  # fmt: skip

ROBOT_TASKS = ("swing-chain", "swing-chain-v1")  # the versions of the robot experiment, oldest first
LOWEST_REWARD = -4.0  # the reward's floor: -1 * 2 * 2 (swing_chain's three factors at their largest)
TIME_LIMIT = 300
# The amplitude term of the chain held still (zero actions), 20 test-seeded episodes:
# python benchmarks/swing_chain.py (0.0001 at the commit that added swing-chain).
HOLD_STILL_AMPLITUDE = 0.0001
# Claim 3's "it swings": the amplitude term above which a policy swings the chain, per version.
# Version 1's was fixed before any learner ran on it, between the hand-made policies' test
# amplitudes (20 test-seeded episodes each, tdterm.train.envs.swing_chain_policies): held still 0.00037
# (at most 0.0014), the resonant pump 0.144 (at least 0.10); 0.007 is their geometric mean, a
# sustained swing of about 0.12 rad. Version 0 kept its first criterion.
SWING_AMPLITUDE = {"swing-chain": HOLD_STILL_AMPLITUDE, "swing-chain-v1": 0.007}
HOLDS, FAILS = "holds", "does not hold"


def _per_run(run: Mapping) -> dict | None:
    d = run.get("diagnostics")
    if not isinstance(d, dict) or not isinstance(d.get("test"), dict) or not run.get("test_returns"):
        return None
    cols, test = d["columns"], d["test"]
    lengths = [x for x in cols.get("length", []) if x is not None]
    if not lengths or "survival" not in test:
        return None
    # A stored point is one episode, or the mean of a bin of episodes (diagnostics.compact): a
    # point whose mean length is below the time limit holds a failure; the rate counts them.
    late = lengths[len(lengths) - max(1, len(lengths) // 5) :]
    survival = test["survival"]
    evaluated = [r + LOWEST_REWARD * TIME_LIMIT * (1.0 - s) for r, s in zip(run["test_returns"], survival)]
    return {
        "seed": run["seed"],
        "episode_length": statistics.fmean(lengths),
        "late_failure": sum(1 for x in late if x < TIME_LIMIT - 0.5) / len(late),
        "survival": statistics.fmean(survival),
        "amplitude": statistics.fmean(test.get("amplitude", [math.nan])),
        "frequency": statistics.fmean(test.get("frequency", [math.nan])),
        "synchrony": statistics.fmean(test.get("synchrony", [math.nan])),
        "evaluated_return": statistics.fmean(evaluated),
        "test_median": run["test_median"],
    }


def evidence(runs: Iterable[Mapping], task: str = "swing-chain") -> dict[str, list[dict]]:
    """handler -> one row per finished SAC run of ``task`` (with diagnostics)."""
    out: dict[str, list[dict]] = {}
    for run in runs:
        if run.get("task") != task or run.get("status") != "done" or run.get("algorithm") != "sac":
            continue
        row = _per_run(run)
        if row is not None:
            out.setdefault(run["handler"], []).append(row)
    for rows in out.values():
        rows.sort(key=lambda r: r["seed"])
    return out


def _mean(rows, key) -> float:
    return statistics.fmean(r[key] for r in rows)


def _sd(rows, key) -> float:
    return statistics.stdev([r[key] for r in rows]) if len(rows) > 1 else math.nan


def _lower(rows, ref, key) -> float:
    """p of the one-sided Welch test that ``rows`` are lower than ``ref`` on ``key``."""
    if len(rows) < 2 or len(ref) < 2:
        return math.nan
    return one_sided_welch([r[key] for r in rows], [r[key] for r in ref])


COLUMNS = [
    ("episode_length", "training episode length", 1),
    ("late_failure", "failure rate, last fifth of training", 2),
    ("survival", "test survival", 3),
    ("amplitude", "test amplitude", 4),
    ("frequency", "test frequency", 4),
    ("synchrony", "test synchrony", 3),
    ("evaluated_return", "evaluated test return", 1),
    ("test_median", "test median return (raw)", 1),
]


def evidence_table(ev: dict[str, list[dict]]) -> str:
    handlers = [h for h in PAPER_HANDLERS if h in ev] + sorted(set(ev) - set(PAPER_HANDLERS))
    lines = ["| handler | seeds | " + " | ".join(label for _, label, _ in COLUMNS) + " |",
             "| --- | --- |" + " --- |" * len(COLUMNS)]  # fmt: skip
    for h in handlers:
        rows = ev[h]
        cells = []
        for key, _, digits in COLUMNS:
            sd = _sd(rows, key)
            cells.append(f"{_mean(rows, key):.{digits}f}" + ("" if math.isnan(sd) else f" ({sd:.{digits}f})"))
        lines.append(f"| {h} | {len(rows)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _threshold_words(task: str, threshold: float) -> str:
    # (version 0's reports say what they said when its database shipped)
    return f"{threshold} held still" if task == "swing-chain" else f"the swing threshold {threshold}"


def render_robot_claims(runs: Iterable[Mapping], *, alpha: float = 0.05, task: str = "swing-chain") -> str:
    """The evidence table (mean (SD) over seeds) and the three claims on ``task``, each marked."""
    ev = evidence(runs, task)
    threshold = SWING_AMPLITUDE[task]
    missing = [h for h in ("zero", "ignore", "underest") if len(ev.get(h, [])) < 2]
    if missing:
        raise LookupError(
            f"the robot experiment's claims need at least 2 finished SAC seeds of {task} (with diagnostics) "
            f"per handler; too few for: {', '.join(missing)}"
        )
    zero, ignore, under = ev["zero"], ev["ignore"], ev["underest"]
    out = [evidence_table(ev), ""]

    ok1 = _mean(zero, "survival") <= 0.1 and _mean(zero, "late_failure") >= 0.9
    out.append(
        f"1. **`zero` converges to the failure as fast as possible** — {HOLDS if ok1 else FAILS}: test survival "
        f"{_mean(zero, 'survival'):.3f} (criterion ≤ 0.1, i.e. failing within 30 of 300 steps), failure rate over "
        f"the last fifth of training {_mean(zero, 'late_failure'):.2f} (≥ 0.9)."
    )
    p_len = _lower(ignore, under, "episode_length")
    p_ret = _lower(ignore, under, "evaluated_return")
    ok2 = _mean(ignore, "late_failure") >= 0.5 and p_len < alpha and p_ret < alpha
    out.append(
        f"2. **`ignore` repeats the failure, with fewer samples per episode and worse learning** — "
        f"{HOLDS if ok2 else FAILS}: late failure rate {_mean(ignore, 'late_failure'):.2f} (≥ 0.5); training "
        f"episodes {_mean(ignore, 'episode_length'):.1f} steps against `underest`'s "
        f"{_mean(under, 'episode_length'):.1f} (one-sided Welch p = {p_len:.3g}); evaluated test return "
        f"{_mean(ignore, 'evaluated_return'):.1f} against {_mean(under, 'evaluated_return'):.1f} (p = {p_ret:.3g})."
    )
    raw = [_lower(zero, under, "evaluated_return"), _lower(ignore, under, "evaluated_return")]
    adjusted = holm(raw) if not any(math.isnan(p) for p in raw) else [math.nan, math.nan]
    survives = _mean(under, "survival") >= 0.9
    swings = _mean(under, "amplitude") > threshold
    best = all(p < alpha for p in adjusted)
    ok3 = survives and swings and best
    out.append(
        f"3. **`underest` alone learns to swing while keeping the current down** — {HOLDS if ok3 else FAILS}: "
        f"test survival {_mean(under, 'survival'):.3f} (≥ 0.9: {'yes' if survives else 'no'}); amplitude term "
        f"{_mean(under, 'amplitude'):.5f} against {_threshold_words(task, threshold)} "
        f"({'swings' if swings else 'does not swing'}); "
        f"evaluated test return {_mean(under, 'evaluated_return'):.1f} against `zero` "
        f"{_mean(zero, 'evaluated_return'):.1f} and `ignore` {_mean(ignore, 'evaluated_return'):.1f} (Holm-adjusted "
        f"p = {adjusted[0]:.3g}, {adjusted[1]:.3g}: {'both clearly lower' if best else 'not both clearly lower'})."
    )
    out.append("")
    out.append(
        "Evaluated return: an episode's return plus the lowest reward (-4) for each step of the 300-step time limit "
        "it did not live (the paper's rule for a failed episode); the raw test median is the reward as designed, "
        "on which failing at once scores best."
    )
    return "\n".join(out) + "\n"
