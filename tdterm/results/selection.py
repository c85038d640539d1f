"""Which runs a report reads: one configuration per table cell, picked by rule, never pooled.

A run's *configuration* is everything but its cell (algorithm, handler, task, sign) and its
seed that changes its result -- budget, truncation, lambda, every learner hyperparameter --
as its config hash records. Two configurations in what would be one cell are kept apart:
``--where KEY=VALUE`` and ``--grid NAME`` pick runs, ``--by KEY`` shows a swept key's values
as rows, and anything left mixed is refused with :class:`MixedConfigurations`, whose message
lists the configurations and how to pick. Plain Python, like :mod:`tdterm.results.report`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

from tdterm.results.records import RunRecord

__all__ = [
    "MixedConfigurations",
    "by_value",
    "check_configurations",
    "check_key",
    "configuration",
    "configurations",
    "parse_where",
    "select_runs",
    "value_text",
]

Record = RunRecord  # one run as Queries.run_records reads it
CELL = ("algorithm", "handler", "task", "reward_sign")


def cell_of(run: Record) -> tuple[str, str, str, str]:
    """The table cell a run belongs to: (algorithm, handler, task, reward sign)."""
    return (run["algorithm"], run["handler"], run["task"], run["reward_sign"])


# Keys of a run's record that --where and --by read directly (besides the hyperparameters).
RUN_KEYS = {
    "algorithm": "algorithm", "handler": "handler", "task": "task", "sign": "reward_sign",
    "reward_sign": "reward_sign", "seed": "seed", "lam": "lam", "truncation": "truncation",
    "episodes": "episodes_budget", "max_steps": "max_steps", "test_episodes": "test_episodes",
    "config": "config_hash", "code_version": "code_version",
}  # fmt: skip
CONFIG_KEYS = ("episodes", "max_steps", "test_episodes", "truncation", "lam")


class MixedConfigurations(LookupError):
    """The runs hold more than one configuration for one cell; the message says how to pick."""


def configuration(run: Record) -> dict:
    """What besides cell and seed decides the run's result: budget, truncation, lambda and
    the hyperparameters (as ``algorithm.field``)."""
    out = {key: run.get(RUN_KEYS[key]) for key in CONFIG_KEYS}
    for key, value in sorted((run.get("hyperparameters") or {}).items()):
        out[f"{run['algorithm']}.{key}"] = value
    return out


def parse_where(items: Sequence[str] | None) -> list[tuple[str, str]]:
    """``["lam=0.25", "sac.hidden=64"]`` -> ``[("lam", "0.25"), ("sac.hidden", "64")]``."""
    out = []
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--where expects KEY=VALUE, got {item!r}")
        out.append((key.strip(), value.strip()))
    return out


def _value(run: Record, key: str) -> tuple[bool, Any]:
    """(whether the run has ``key``, its value): a run key, ``algo.field`` or a bare field of
    the run's hyperparameters."""
    if key in RUN_KEYS:
        return True, run.get(RUN_KEYS[key])
    hyper = run.get("hyperparameters") or {}
    algo, dot, field = key.partition(".")
    if dot and field in RUN_KEYS:  # sac.max_steps=60000: a run key of one algorithm's runs
        return run["algorithm"] == algo, run.get(RUN_KEYS[field])
    if dot:
        return (run["algorithm"] == algo and field in hyper), hyper.get(field)
    return key in hyper, hyper.get(key)


def _equal(actual: Any, wanted: str) -> bool:
    if actual is None:
        return wanted.lower() in ("none", "null", "")
    if isinstance(actual, bool):
        return wanted.lower() in (("true", "1", "yes", "on") if actual else ("false", "0", "no", "off"))
    if isinstance(actual, (int, float)):
        try:
            return math.isclose(float(actual), float(wanted), rel_tol=1e-12, abs_tol=1e-12)
        except ValueError:
            return False
    return str(actual) == wanted or (len(wanted) >= 4 and str(actual).startswith(wanted) and wanted.isalnum())


def _known_keys(runs: Sequence[Record]) -> list[str]:
    keys = set(RUN_KEYS) - {"reward_sign"}
    for run in runs:
        keys |= {f"{run['algorithm']}.{k}" for k in run.get("hyperparameters") or {}}
        keys |= set(run.get("hyperparameters") or {})
    return sorted(keys)


def select_runs(runs: Iterable[Record], where: Sequence[tuple[str, str]] = (), grid: str | None = None) -> list:
    """The runs matching every ``where`` (KEY, VALUE) and, with ``grid``, in that grid.

    A hyperparameter without an algorithm (``hidden=64``) constrains the runs that have that
    field and leaves the others; ``sac.hidden=64`` (and ``sac.max_steps=60000``) constrains
    SAC's runs only."""
    runs = list(runs)
    if grid is not None:
        names = sorted({g for r in runs for g in r.get("grids") or ()})
        if grid not in names:
            raise ValueError(f"no grid named {grid!r} in the database; its grids: {', '.join(names) or 'none'}")
        runs = [r for r in runs if grid in (r.get("grids") or ())]
    for key, wanted in where:
        has = [(_value(r, key), r) for r in runs]
        if not any(h for (h, _), _ in has):
            raise ValueError(f"--where {key}: no run has that key; known keys: {', '.join(_known_keys(runs))}")
        runs = [r for (h, v), r in has if (not h and key not in RUN_KEYS) or (h and _equal(v, wanted))]
    return runs


def check_key(runs: Sequence[Record], key: str, option: str = "--by") -> None:
    """Refuse a key no run has (ValueError naming the keys that exist)."""
    if not any(_value(r, key)[0] for r in runs):
        raise ValueError(f"{option} {key}: no run has that key; known keys: {', '.join(_known_keys(runs))}")


def by_value(run: Record, key: str) -> Any:
    has, value = _value(run, key)
    return value if has else None


def value_text(value: Any) -> str:
    """A key's value as --where, --by and the messages write it (0.5, 1, true, none)."""
    if isinstance(value, float) and value.is_integer():
        return f"{value:g}" if abs(value) < 1e15 else str(value)
    return "none" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def configurations(runs: Sequence[Record]) -> list[dict]:
    """The configurations ``runs`` hold, one record each (config_hash, algorithms, runs, done,
    grids, values: the whole configuration, differ: the keys whose values differ between
    these configurations, settings: "lam=0.25, sac.hidden=64", those keys' values), ordered
    by those values."""
    values: dict[str, dict] = {}
    info: dict[str, dict] = {}
    for run in runs:
        h = run["config_hash"]
        values.setdefault(h, configuration(run))
        entry = info.setdefault(h, {"algorithms": [], "runs": 0, "done": 0, "grids": []})
        entry["runs"] += 1
        entry["done"] += run.get("status") == "done"
        if run["algorithm"] not in entry["algorithms"]:
            entry["algorithms"].append(run["algorithm"])
        entry["grids"] += [g for g in run.get("grids") or () if g not in entry["grids"]]
    # The keys whose values differ between configurations of one algorithm (an SAC and a PPO
    # configuration differ in every hyperparameter by nature: that sets nothing apart).
    keys = sorted({k for c in values.values() for k in c})
    by_algorithm: dict[str, list[dict]] = {}
    for h, c in values.items():
        by_algorithm.setdefault(info[h]["algorithms"][0], []).append(c)
    differ = [k for k in keys if any(len({value_text(c.get(k)) for c in group}) > 1 for group in by_algorithm.values())]
    out = []
    for h in sorted(values, key=lambda h: [value_text(values[h].get(k)) for k in differ] + [h]):
        settings = ", ".join(f"{k}={value_text(values[h].get(k))}" for k in differ if k in values[h])
        out.append({"config_hash": h, **info[h], "values": values[h], "differ": differ, "settings": settings})
    return out


def check_configurations(runs: Sequence[Record], by: str | None = None) -> None:
    """Raise :class:`MixedConfigurations` where a cell (and ``by``'s value) holds runs of more
    than one configuration; its one-line message lists them and how to pick one."""
    hashes: dict[tuple, set] = {}
    for run in runs:
        key = cell_of(run) + ((value_text(by_value(run, by)),) if by else ())
        hashes.setdefault(key, set()).add(run["config_hash"])
    mixed = [cell for cell, found in hashes.items() if len(found) > 1]
    if not mixed:
        return
    involved = set().union(*(hashes[c] for c in mixed))
    found = configurations([r for r in runs if r["config_hash"] in involved])
    differ = found[0]["differ"] if found else []
    parts = []
    for c in found:
        where = f"grid {', '.join(c['grids'])}" if c["grids"] else "no grid"
        parts.append(f"[{c['config_hash'][:8]}] {c['settings'] or 'same settings'} ({where}, {c['runs']} runs)")
    algorithm, handler, task, sign = mixed[0][:4]
    first = found[0]
    if differ:
        last = differ[-1]
        hint = f"--where {last}={value_text(first['values'].get(last))}"
    else:
        hint = f"--where config={first['config_hash'][:8]}"
    rows = [k for k in differ if k != by]
    by_hint = f", or show them as rows with --by {rows[0]}" if len(rows) == 1 else (
        f", or --where on all but one of {', '.join(rows)} and --by the other" if len(rows) > 1 else "")  # fmt: skip
    raise MixedConfigurations(
        f"the runs hold {len(found)} configurations for the same cells (e.g. {algorithm}/{handler} {task} {sign}), "
        f"and a cell never averages across them: {'; '.join(parts)}. Pick one with {hint} (several --where "
        f"allowed) or --grid NAME{by_hint}"
    )
