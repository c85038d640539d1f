"""This machine's rates, for the estimates (``tdterm calibrate``): what a run of each task costs
here, measured the way a grid runs it, and cached per CPU (with the code version and load).

For each task, short runs through :mod:`tdterm.train.training` (the code a grid worker runs), two
processes at once (one a core, as ``--workers 2`` runs them, so that the rates include what
two busy cores cost each other):

Every time is the measuring process's CPU time (each wall-clock time read at the share of a core
the process had meanwhile): what a run costs on a core of its own, whatever else the machine
does while it is measured. The share each task had is kept (``cpu_share``), and the estimates
divide by the share the runs will have (:func:`tdterm.grids.estimate.process_share`).

- PPO (fp32): env steps per second of training, and seconds per test episode (each the
  difference between two runs, so that a process's set-up is not counted in them);
- SAC stacked 8 a process at the precision ``auto`` resolves to on this CPU (the presets'
  default): seconds per env step before updates start (random actions) and after (one update
  a step, per run of the stack: the slope between two update counts), and seconds per test
  episode; fp32 one run a process measured on the first task, the others at its ratio.

A bf16 stack is mixed as a preset's stacks are (three ``underest``, three ``zero``, two
``ignore``, both signs): ``underest`` reads V(s) as well as V(s'), a target pass twice the size.
``benchmarks/task_rates.py`` measures the same at full length and writes the shipped table
(``tdterm/data/rates.json``), the fallback where this machine has no calibration.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from importlib import metadata
from pathlib import Path
from typing import TypeVar

from tdterm.core.machine import cache_dir, cpu_flags, cpu_model, read_cache, resolve_precision, write_json
from tdterm.core.process import module_command
from tdterm.core.provenance import code_version
from tdterm.core.runs import RunConfig
from tdterm.core.task_table import TASKS, MissingExtraError, get_task

__all__ = ["FULL", "QUICK", "Sizes", "cache_path", "calibrate", "cached", "cpu_timed", "measure_task"]

STACK = 8
T = TypeVar("T")
# The stack's handlers: a preset's three in about equal shares, those that read V(s) together.
MIX = ("underest", "underest", "underest", "zero", "zero", "zero", "ignore", "ignore")


@dataclass(frozen=True)
class Sizes:
    ppo_steps: int  # PPO env steps (rollouts of 2048) beyond a first rollout: the rate is theirs
    sac_random: int  # SAC env steps of random actions (learning_starts)
    sac_updates: tuple[int, int]  # two runs' update steps after them: the rate is the difference's
    all_signs: bool  # PPO once per sign the presets run (a sign changes how long episodes last)


# tdterm calibrate: about 2 minutes for the eight tasks on two cores. The update rate is the
# slope between two update counts, so that the first updates' warm-up is not counted in it.
QUICK = Sizes(ppo_steps=4_096, sac_random=200, sac_updates=(20, 100), all_signs=False)
FULL = Sizes(ppo_steps=30_720, sac_random=1_000, sac_updates=(200, 2_000), all_signs=True)  # the shipped table


def measure_task(task: str, sizes: Sizes = QUICK, precision: str | None = None, single: bool = True) -> dict:
    """The rates of one task, in this process: {"ppo": ..., "sac-<precision>-x8": ...} and,
    with ``single``, "sac-fp32-x1" (one run a process)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    from tdterm.train.training import train, train_group  # noqa: PLC0415  (loads numpy on first use)

    precision = precision or resolve_precision("auto")
    signs = tuple(get_task(task).offsets) or ("original",)
    out: dict = {}

    shares: list[float] = []

    def timed(configs):
        """(seconds, results), both in this process's CPU time (:func:`cpu_timed`)."""
        results, wall, share = cpu_timed(lambda: train_group(configs) if len(configs) > 1 else [train(configs[0])])
        shares.append(share)
        return wall * share, [replace(r, train_seconds=r.train_seconds * share) for r in results]

    # PPO: two runs, one rollout and one test episode against ppo_steps more and three: the
    # differences are the training steps' and the test episodes' cost, without the process's
    # set-up (the env, the networks), which the estimate counts once a process.
    per_step, per_test = [], []
    for sign in signs if sizes.all_signs else signs[-1:]:
        wall_a, (a,) = timed([RunConfig("ppo", "zero", task, sign, 0, 10**9, 2048, 1)])
        wall_b, (b,) = timed([RunConfig("ppo", "zero", task, sign, 0, 10**9, 2048 + sizes.ppo_steps, 3)])
        # (A difference lost in noise -- tiny sizes -- falls back to the longer run's own rate.)
        slope = (b.train_seconds - a.train_seconds) / max(1, b.env_steps - a.env_steps)
        per_step.append(slope if slope > 0 else b.train_seconds / b.env_steps)
        per_test.append(max(0.0, (wall_b - b.train_seconds) - (wall_a - a.train_seconds)) / 2)
    out["ppo"] = {
        "train_steps_per_s": len(per_step) / sum(per_step),
        "test_s_per_episode": sum(per_test) / len(per_test),
        "cpu_share": min(shares),
    }
    variants = [(f"sac-{precision}-x{STACK}", precision, STACK)] + ([("sac-fp32-x1", "fp32", 1)] if single else [])
    for label, prec, k in variants:
        over = {"precision": prec, "learning_starts": sizes.sac_random}
        handlers = MIX if k == len(MIX) else ("zero",) * k

        def group(updates, tests, handlers=handlers, over=over, k=k):
            steps = sizes.sac_random + updates
            return [RunConfig("sac", handlers[s], task, signs[s % len(signs)], s, 10**9, steps, tests, overrides=over)
                    for s in range(k)]  # fmt: skip

        (few, many) = sizes.sac_updates
        wall_a, rs = timed(group(few, 1))
        train_a = max(r.train_seconds for r in rs)
        wall_b, rs = timed(group(many, 2))
        train_b = max(r.train_seconds for r in rs)
        update = (train_b - train_a) / (many - few) / k
        if update <= 0:  # lost in noise: the longer run's own time a step, random steps included
            update = train_b / (sizes.sac_random + many) / k
        out[label] = {
            "random_s_per_step": max(0.0, train_a - few * k * update) / sizes.sac_random / k,
            "update_s_per_step": update,
            "test_s_per_episode": max(0.0, (wall_b - train_b) - (wall_a - train_a)) / k,
            "cpu_share": min(shares[-2:]),
        }
    return out


def cpu_timed(call: Callable[[], T]) -> tuple[T, float, float]:
    """(what ``call`` returns, its wall seconds, the share of a core this process had
    meanwhile): its CPU time over its wall time, at most 1. A wall-clock time read inside the
    call, times that share, is the CPU time it stands for: the time it would have taken on a
    core of its own, whatever else the machine did meanwhile."""
    start, cpu = time.perf_counter(), time.process_time()
    out = call()
    wall = time.perf_counter() - start
    return out, wall, min(1.0, (time.process_time() - cpu) / wall) if wall > 0 else 1.0


def _key() -> str:
    """This CPU (model and numeric flags) and torch's version. Not the code's commit: a commit
    rarely changes what a run costs, and this CPU's last measurement is far nearer the truth
    than another CPU's shipped table (the rates document names the code it was measured with,
    and every estimate says so)."""

    try:
        torch_version = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch_version = None
    return hashlib.sha256(json.dumps([cpu_model(), list(cpu_flags()), torch_version]).encode()).hexdigest()[:16]


def machine_load() -> float | None:
    """The 1-minute load average, or None where the OS does not say."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def current_load(samples: int = 5, interval: float = 0.05, path: str = "/proc/loadavg") -> float | None:
    """How many processes besides this one want a core now: the count of runnable ones that
    ``/proc/loadavg`` gives (its fourth field, less this reader), averaged over ``samples``
    reads ``interval`` seconds apart; the 1-minute load average where there is no such file.
    (The average lags by minutes: it still counts work that has just ended.)"""
    counts = []
    for i in range(max(1, samples)):
        try:
            with open(path) as f:
                running = int(f.read().split()[3].split("/")[0])
        except (OSError, IndexError, ValueError):
            return machine_load()
        counts.append(max(0, running - 1))
        if i + 1 < samples:
            time.sleep(interval)
    return sum(counts) / len(counts)


def busy(load: float | None) -> bool:
    """Whether other work keeps at least half of this machine's cores busy: rates measured
    then would undercount this CPU by the share the other work takes."""
    cores = os.cpu_count() or 1
    return load is not None and load >= max(0.5 * cores, 1.0)


def clear() -> bool:
    """Forget this CPU's calibration (tdterm calibrate --clear); whether there was one."""
    try:
        cache_path().unlink()
        return True
    except FileNotFoundError:
        return False


def cache_path() -> Path:
    return cache_dir() / f"rates-{_key()}.json"


def cached() -> dict | None:
    """This machine's calibration, where one was made for this CPU (and torch version)."""
    doc = read_cache(cache_path())
    return doc if doc is not None and valid_rates(doc) else None


def valid_rates(doc: dict) -> bool:
    """Whether a rates document holds only rates an estimate can divide by: for each task a
    table of learners, each a table of numbers, rates (``*_per_s``) above 0 and times
    (``*_s_per_*``) at least 0. A damaged or planted cache is not believed."""
    tasks = doc.get("tasks")
    if not isinstance(tasks, dict):
        return False
    for learners in tasks.values():
        if not isinstance(learners, dict):
            return False
        for row in learners.values():
            if not isinstance(row, dict):
                return False
            for name, value in row.items():
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    return False
                if value < 0 or (name.endswith("_per_s") and value <= 0):
                    return False
    return True


def calibrate(
    tasks: Sequence[str] | None = None,
    *,
    sizes: Sizes = QUICK,
    workers: int = 2,
    precision: str | None = None,
    single_everywhere: bool = False,
    cache: bool = True,
    on_task: Callable[[str, dict], None] | None = None,
) -> dict:
    """Measure ``tasks`` (default: every built-in task whose simulator is installed)
    ``workers`` at once, each in its own process, and cache the rates for this CPU, with the code
    version and the machine's load they were measured under (unless not ``cache``). The stack
    trains in ``precision`` (default: what ``auto`` resolves to here); one run a process is
    measured on the first task (the others at its ratio to the stack) or, ``single_everywhere``,
    on each. Returns the rates document
    ({"cpu", "code_version", "precision", "tasks": ...})."""

    tasks = list(TASKS) if tasks is None else list(tasks)
    # The processes that want a core now, before this calibration's own add theirs (not the
    # 1-minute average, which still counts a grid that stopped a minute ago).
    load = current_load()
    precision = precision or resolve_precision("auto")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    pending, results = list(tasks), {}
    running: list[tuple[str, subprocess.Popen[str], Path]] = []
    start = time.perf_counter()
    while pending or running:
        while pending and len(running) < max(1, workers):
            task = pending.pop(0)
            # The child writes its rates to a file: pybullet's C library writes to its stdout.
            fd, name = tempfile.mkstemp(prefix="tdterm-calibrate-", suffix=".json")
            os.close(fd)
            single = "1" if single_everywhere or task == tasks[0] else ""
            argv = module_command("tdterm.grids.calibrate", task, json.dumps(sizes.__dict__), precision, name, single)
            proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
            running.append((task, proc, Path(name)))
        time.sleep(0.2)
        for task, proc, result in list(running):
            if proc.poll() is None:
                continue
            running.remove((task, proc, result))
            _, err = proc.communicate()
            try:
                text = result.read_text()
            finally:
                result.unlink(missing_ok=True)
            if proc.returncode != 0 or not text:
                for _, other, path in running:
                    other.kill()
                    path.unlink(missing_ok=True)
                tail = (err.strip().splitlines() or ["(no output)"])[-1]
                raise RuntimeError(f"calibrating {task} failed: {tail}")
            row = json.loads(text)
            if "missing" in row:  # the task's simulator is not installed: nothing to measure
                continue
            results[task] = row
            if on_task is not None:
                on_task(task, results[task])
    # One run a process, measured on the first task: the other tasks' at its ratio to the stack.
    first = results.get(tasks[0], {})
    stacked = f"sac-{precision}-x{STACK}"
    if "sac-fp32-x1" in first:
        ratio = {k: first["sac-fp32-x1"][k] / max(first[stacked][k], 1e-12) for k in first["sac-fp32-x1"]}
        ratio["cpu_share"] = 1.0  # a derived row's share is its stack's, not a time to scale
        for row in results.values():
            row.setdefault("sac-fp32-x1", {k: row[stacked][k] * ratio[k] for k in row[stacked]})
    doc = {
        "measured_by": "tdterm calibrate (two runs at once, one torch thread each)",
        # Every time in CPU seconds of the measuring process (its wall times at the share of a
        # core it had, each task's least share as cpu_share): a core to itself's times.
        "clock": "cpu",
        "cpu": cpu_model(),
        "code_version": code_version(),
        "precision": precision,
        "seconds": round(time.perf_counter() - start, 1),
        "measured_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        # The other work on this machine as the measurement began, said with every estimate
        # (in CPU time it slows the calibration, not its rates; a calibration of wall times
        # from before, "clock" absent, taken busy is measured again once the machine is idle).
        "load": load,
        "cores": os.cpu_count(),
        "busy": busy(load),
        "sizes": {**sizes.__dict__, "sac_updates": list(sizes.sac_updates)},
        "tasks": results,
    }
    if cache:
        write_json(cache_path(), doc)
    return doc


if __name__ == "__main__":  # one task's measurement, as calibrate's child process
    try:
        _sizes = json.loads(sys.argv[2])
        _sizes["sac_updates"] = tuple(_sizes["sac_updates"])
        _rates = measure_task(sys.argv[1], Sizes(**_sizes), sys.argv[3], single=bool(sys.argv[5]))
    except MissingExtraError as _exc:
        _rates = {"missing": str(_exc)}
    Path(sys.argv[4]).write_text(json.dumps(_rates))
