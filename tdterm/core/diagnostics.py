"""Per-episode diagnostics of a run, stored compactly (torch-free: the CLI's plots read them).

While a run trains, the training loop records one row per episode: the episode's number, the
env steps at its end, its length and return on the original reward, and the learner's
diagnostics over the updates made during it (:meth:`tdterm.train.learners.base.Learner.episode_diagnostics`):

* ``q_mean`` (SAC) / ``v_mean`` (PPO): the mean Q(s, a) of the batch / V(s) of the rollout;
* ``critic_loss``, ``actor_loss`` (SAC) / ``value_loss``, ``policy_loss`` (PPO);
* ``alpha`` (SAC's entropy temperature) / ``std`` (PPO's policy standard deviation, mean);
* ``v_clamped``, ``next_v_clamped``, ``target_clamped``: the fractions of V(s), V(s') and the
  TD targets that the value bounds moved (V(s) is not computed by ``zero`` and ``ignore``);
* ``u_mean``, ``u_max``: at terminal transitions, the mean and largest of what the handler
  takes off the bootstrapped target, r + gamma V(s') - y: U~ for ``underest``, 0 for
  ``ignore``, gamma V(s') for ``zero`` (None where no update saw a terminal transition).

Stored rule (:func:`compact`): a run of at most ``POINTS`` episodes keeps every episode; a
longer one is cut into ``POINTS`` consecutive bins of equal episode count (sizes differing by
at most one), each bin one point: its last episode's number and env steps, the mean of every
value over its episodes (the largest, for ``u_max``). Values keep 6 significant digits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["POINTS", "RULE", "compact", "metric_names", "series"]

POINTS = 250
RULE = (
    f"every episode up to {POINTS}; beyond, {POINTS} consecutive bins of equal episode count, each "
    "its last episode's number and env steps and the mean of each value (the max of u_max); 6 significant digits"
)
# Columns every run has, whatever its learner.
AXES = ("episode", "env_steps")
MAXIMA = ("u_max",)


def _round(x: float | None) -> float | None:
    if x is None or not math.isfinite(x):
        return None if x is None or math.isnan(x) else x
    return float(f"{x:.6g}")


def _bins(n: int, points: int) -> list[tuple[int, int]]:
    """[start, stop) of ``points`` consecutive bins covering range(n), sizes differing by one."""
    size, extra = divmod(n, points)
    out, start = [], 0
    for i in range(points):
        stop = start + size + (1 if i < extra else 0)
        out.append((start, stop))
        start = stop
    return out


def compact(rows: Sequence[dict], points: int = POINTS) -> dict | None:
    """Rows (one dict per episode) -> ``{"rule", "episodes", "columns": {name: [values]}}``."""
    if not rows:
        return None
    names: list[str] = []
    for row in rows:
        for key in row:
            if key not in names:
                names.append(key)
    bins = [(i, i + 1) for i in range(len(rows))] if len(rows) <= points else _bins(len(rows), points)
    columns: dict[str, list[Any]] = {name: [] for name in names}
    for start, stop in bins:
        chunk = rows[start:stop]
        for name in names:
            if name in AXES:
                columns[name].append(chunk[-1].get(name))
                continue
            values = [v for r in chunk if (v := r.get(name)) is not None]
            if not values:
                columns[name].append(None)
            elif name in MAXIMA:
                columns[name].append(_round(max(values)))
            else:
                columns[name].append(_round(math.fsum(values) / len(values)))
    return {"rule": RULE, "episodes": len(rows), "columns": columns}


def metric_names(diagnostics: dict | None) -> list[str]:
    if not diagnostics:
        return []
    return [name for name in diagnostics["columns"] if name not in AXES]


def series(diagnostics: dict | None, name: str, x: str = "env_steps") -> tuple[list, list]:
    """The points (x, value) of one stored metric, points without a value left out."""
    if not diagnostics or name not in diagnostics["columns"]:
        return [], []
    cols = diagnostics["columns"]
    pairs = [(a, v) for a, v in zip(cols[x], cols[name]) if a is not None and v is not None]
    return [a for a, _ in pairs], [v for _, v in pairs]
