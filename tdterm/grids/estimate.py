"""What a run costs on one core: the estimate behind `tdterm run --list-presets`.

A run's seconds on one core, from per-task rates measured two runs at once as a 2-worker grid
runs them: this machine's own (``tdterm calibrate``, :mod:`tdterm.grids.calibrate`, cached per CPU
and code version) where they exist, else the shipped table ``data/rates.json``
(``benchmarks/task_rates.py --write``, another CPU's: :func:`source` says which). PPO's
training steps at its rate; SAC's random steps before ``learning_starts`` and its update
steps after, at the rate of its precision and stacking (stacked 8 a process, the default, or
one a process); and the test episodes at their measured cost. The
steps are the run's step budget, or its episodes at the task's time limit where no step
budget is set (an upper bound: episodes that end early are cheaper). A task without measured
rates falls back to the algorithm's one rate (:attr:`tdterm.core.algorithms.Algorithm.rate`).
"""

from __future__ import annotations

import functools
import json
import math
import os
import statistics
from collections.abc import Iterable, Sequence
from pathlib import Path

from tdterm.core.algorithms import ALGORITHMS, learner_config
from tdterm.core.machine import bf16_speedup, cpu_flags, cpu_model
from tdterm.core.provenance import code_version
from tdterm.core.runs import RunConfig, read_seed_group
from tdterm.core.task_table import TASKS
from tdterm.grids.calibrate import cached

RATES_FILE = Path(__file__).resolve().parents[1] / "data" / "rates.json"  # tdterm/data
# A worker process's start before its first step: Python, torch, the simulator, the env
# (measured: 2.9 s wall for those imports and one make_env on this machine, idle).
PROCESS_SECONDS = 3.0


@functools.lru_cache(maxsize=1)
def rates() -> dict:
    """The rates the estimates use: {"cpu", "tasks": {task: {"ppo": ..., "sac-bf16-x8": ...}},
    "source": "calibrated" or "shipped"}: this machine's calibration, else the shipped table."""

    doc = cached()
    if doc is not None:
        return {**doc, "source": "calibrated"}
    try:
        return {**json.loads(RATES_FILE.read_text()), "source": "shipped"}
    except (OSError, ValueError):
        return {"tasks": {}, "source": "shipped"}


def source() -> str:
    """Where the estimates' rates come from, in words (printed beside every estimate)."""
    r = rates()
    if r["source"] == "calibrated":
        line = f"rates measured on this CPU ({r.get('cpu', '?')}) by tdterm calibrate"

        made = str(r.get("code_version", "?"))
        if made.removesuffix(".dirty") != code_version().removesuffix(".dirty"):
            line += f" at code {made}"
        if r.get("busy") and r.get("clock") == "cpu":
            line += f" in CPU time, while the machine was busy (load {r.get('load', 0):.1f} on {r.get('cores', '?')}"
            line += " cores)"
        elif r.get("busy"):  # wall times, from a calibration before they were CPU time
            line += (
                f", while the machine was busy (load {r.get('load', 0):.1f} on {r.get('cores', '?')} cores: "
                "they may be low; tdterm calibrate when it is idle)"
            )
        return line
    return (
        f"the shipped rates, measured on {r.get('cpu', '?')} at commit {r.get('commit', '?')}, not on this "
        f"CPU, and {SHIPPED_OFF}: run tdterm calibrate (about 2 minutes) for estimates measured here"
    )


# How far the shipped table (a Xeon with AMX) is from another CPU kind's own rates: its PPO and
# SAC rates over a quiet calibration's on a 2-core AMD EPYC with AVX2 only, per task.
SHIPPED_OFF = "on another CPU they can be several times off (1.7x to 2.9x too fast on a 2-core AVX2-only AMD EPYC)"


def time_limit(config) -> int:
    """A run's time limit in steps, read without importing a plug-in (an estimate may come
    before the consent to import one): a defined task's own, a registered task's, else 1000
    (the paper's longest)."""
    definition = config.task_definition
    if isinstance(definition, dict) and isinstance(definition.get("max_steps"), int) and definition["max_steps"] > 0:
        return definition["max_steps"]
    spec = TASKS.get(config.task)
    return spec.max_steps if spec is not None else 1000


def budget_steps(config) -> int:
    """A run's step budget: its max_steps, or its episodes at the time limit where that is less."""
    steps = config.episodes * time_limit(config)
    return steps if config.max_steps is None else min(steps, config.max_steps)


def run_seconds(config, stack: int = 1) -> float:
    """Seconds on one core of the run ``config`` (a RunConfig), trained ``stack`` to a process."""
    seconds = _measured_seconds(config, stack)
    return seconds if seconds is not None else budget_steps(config) / ALGORITHMS[config.algorithm].rate


def _measured_seconds(config, stack: int) -> float | None:
    """:func:`run_seconds` from the task's measured rates, or None where none covers the run."""
    steps = budget_steps(config)
    measured = rates()["tasks"].get(config.task, {})
    learner = learner_config(config.algorithm, config.learner_overrides())
    if config.algorithm == "ppo" and "ppo" in measured:
        r = measured["ppo"]
        return steps / r["train_steps_per_s"] + config.test_episodes * r["test_s_per_episode"]
    if config.algorithm == "sac":
        r = _sac_rates(measured, learner.precision, stack)
        if r is not None:
            random = min(steps, learner.learning_starts)
            return (
                random * r["random_s_per_step"]
                + (steps - random) * r["update_s_per_step"]
                + config.test_episodes * r["test_s_per_episode"]
            )
    return None


def unmeasured(configs: Iterable, stack: int, observed: dict | None = None) -> list[str]:
    """'task (algorithm)' for the runs among ``configs`` that :func:`grid_seconds` costs at the
    algorithm's generic rate, which can be several times off: no observed time (``observed``)
    and no measured rate of their task (a task newer than this CPU's calibration, or not in the
    shipped table)."""
    return sorted(
        {
            f"{c.task} ({c.algorithm})"
            for c in configs
            if observed_key(c, _stack_of(c, stack)) not in (observed or {})
            and _measured_seconds(c, _stack_of(c, stack)) is None
        }
    )


def _sac_rates(measured: dict, precision: str, stack: int) -> dict | None:
    if stack > 1:
        exact = measured.get(f"sac-{precision}-x8")
        if exact is not None:
            return exact
        if precision == "bf16" and "sac-fp32-x8" in measured:
            # A bf16 stack where this CPU's calibration is fp32's (bf16 is slow here): fp32's
            # updates at the bf16 products' measured slow-down.

            r = dict(measured["sac-fp32-x8"])
            r["update_s_per_step"] /= min(1.0, bf16_speedup())
            return r
    single = measured.get("sac-fp32-x1")  # one a process (a bound for a stack of fp32 runs)
    if single is not None and precision == "bf16" and rates()["source"] == "calibrated":
        speedup = bf16_speedup()
        if speedup < 1.0:  # bf16 one a process where bf16 is slow: fp32's updates at its slow-down
            single = {**single, "update_s_per_step": single["update_s_per_step"] / speedup}
    return single


def observed_key(config, stack: int) -> tuple:
    """What a run's observed rate is kept by: its algorithm, task, precision, and whether it
    trains stacked with others."""
    precision = getattr(learner_config(config.algorithm, config.learner_overrides()), "precision", None)
    return (config.algorithm, config.task, precision, stack > 1)


def observed_rates(records: Iterable[dict]) -> dict[tuple, float]:
    """Seconds on one core per step of budget that a database's finished runs took on this CPU
    (``records``: :meth:`tdterm.results.store.queries.Queries.timings`), by :func:`observed_key`, the
    median of their runs: the wall time from claim to result (process start and test episodes
    included, beside whatever else ran then, as a grid of the same workers runs again), a
    stack's over its members. Runs made on another CPU model or flags, resumed from a
    checkpoint, or of a configuration this code cannot read are left out."""

    here, flags = cpu_model(), list(cpu_flags())
    by_key: dict[tuple, list[float]] = {}
    for r in records:
        prov = r["provenance"] if isinstance(r.get("provenance"), dict) else {}
        numerics = prov["numerics"] if isinstance(prov.get("numerics"), dict) else {}
        if prov.get("cpu") != here or numerics.get("cpu_flags", flags) != flags or r.get("resumed_from_episode"):
            continue
        started, finished = r.get("started_at"), r.get("finished_at")
        if started is None or finished is None:
            continue
        try:
            members = len(read_seed_group(r.get("seed_group"))) or 1
            config = RunConfig.from_dict(r["config"])
            key, steps = observed_key(config, members), budget_steps(config)
        except (KeyError, TypeError, ValueError):
            continue
        seconds = (finished - started).total_seconds() / members
        if steps > 0 and seconds > 0:
            by_key.setdefault(key, []).append(seconds / steps)
    return {key: statistics.median(v) for key, v in by_key.items()}


def observed_count(configs, stack: int, observed: dict) -> int:
    """How many of the runs ``configs`` :func:`grid_seconds` estimates at an observed rate."""
    return sum(1 for c in configs if observed_key(c, _stack_of(c, stack)) in observed)


def _stack_of(config, stack: int) -> int:
    return stack if ALGORITHMS[config.algorithm].stacks_seeds else 1


def grid_seconds(
    configs, workers: int, stack: int, observed: dict | None = None, share: float = 1.0
) -> tuple[float, float]:
    """(core-seconds, wall seconds) of the runs ``configs`` with ``workers`` processes at once,
    each process's start included: the core-seconds over the workers, or the longest process
    where that is longer (a stack of runs ends with its longest). ``observed``
    (:func:`observed_rates`): the rates this database's own runs took here, used first, as
    they were (beside whatever ran then); the other runs' rates are CPU time on a core of their
    own, stretched in the wall time by each process's ``share`` of a core
    (:func:`process_share`)."""
    share = min(1.0, max(share, 1e-3))
    core = wall = longest = 0.0
    for c in configs:
        k = _stack_of(c, stack)
        rate = observed.get(observed_key(c, k)) if observed else None
        if rate is not None:  # an observed time has its process's start in it
            seconds = budget_steps(c) * rate
            stretched = seconds
        else:
            seconds = run_seconds(c, k) + PROCESS_SECONDS / k
            stretched = seconds / share
        core += seconds
        wall += stretched
        longest = max(longest, stretched * k)  # a process of k such runs
    return core, max(wall / max(1, workers), longest)


def process_share(workers: int, load: float | None, cores: int | None = None) -> float:
    """The share of a core each of a grid's ``workers`` processes can expect: the machine's
    cores shared evenly among them and the other work already there (``load``: how many other
    processes want a core as they start, :func:`tdterm.grids.calibrate.current_load`; None:
    none known), at most a core each.
    Two workers on two idle cores: 1; one worker beside one busy core: 1; one worker beside
    two busy cores: 2/3; four workers on two idle cores: 1/2."""
    cores = cores or os.cpu_count() or 1
    return min(1.0, cores / (max(0.0, load or 0.0) + max(1, workers)))


# The most runs a process stacks by default. Per-member time of one bf16 SAC update at the
# default sizes (256x256, batch 256) on one core of this CPU (benchmarks/profile_sac.py
# --seeds N, 2b50d76, idle): 1: 5.26 ms, 4: 3.06, 8: 2.93, 12: 3.31, 16: 3.43, 36: 3.67 --
# fastest at 8; larger stacks no longer fit in cache, and hold more runs to one process.
DEFAULT_STACK = 8


def choose_stack(algorithms: Sequence[str], workers: int) -> int:
    """The stack size a grid runs with when none is given: :data:`DEFAULT_STACK`, or fewer
    where the grid's stackable runs would otherwise fill fewer than ``workers`` processes
    (``algorithms``: one entry per run left to claim)."""
    stackable = sum(1 for algorithm in algorithms if stacks_seeds(algorithm))
    if stackable == 0:
        return 1
    return max(1, min(DEFAULT_STACK, math.ceil(stackable / max(1, workers))))


def stacks_seeds(algorithm: str) -> bool:
    """Whether seeds of one cell of ``algorithm`` can train together in one process."""
    entry = ALGORITHMS.get(algorithm)
    return entry is not None and entry.stacks_seeds
