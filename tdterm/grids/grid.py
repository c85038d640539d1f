"""Grid specs (TOML) and presets -> the list of runs.

A spec's top-level keys are the axes ``algorithms``, ``handlers``, ``tasks``, ``signs``,
``seeds`` (lists) and the budget ``episodes``, ``max_steps`` (optional), ``test_episodes``,
plus optional ``lam``, ``truncation`` and one table per algorithm (``[sac]``, ``[ppo]``: the
names of :data:`tdterm.core.algorithms.ALGORITHMS`) overriding learner hyperparameters.
Unknown keys and values are errors, never ignored.

Budgets per algorithm and task: tables ``[budget.sac]``, ``[budget."reacher-mujoco"]`` and
``[budget."sac.reacher-mujoco"]`` set ``episodes``, ``max_steps`` and ``test_episodes`` for
those runs (the most specific table wins, then the top-level keys).

Sweeps: ``lam``, ``truncation`` and any learner field may be a list, which expands the grid
like the other axes (``lam = [0, 0.5, 1]``; ``[sac] hidden = [64, 256]``: every SAC run once
per width). Each combination is its own configuration (its own config hash): reports keep
them apart and show a swept value with ``--by``.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import tomllib

from tdterm.core.algorithms import ALGORITHMS
from tdterm.core.handlers import HANDLERS
from tdterm.core.hyperparameters import PRECISIONS
from tdterm.core.machine import resolve_precision
from tdterm.core.plugins import PluginError, load_plugins
from tdterm.core.runs import RunConfig, check_count, check_lam, check_seed, check_truncation
from tdterm.core.task_table import TASKS, define_task, get_task
from tdterm.grids.estimate import DEFAULT_STACK, choose_stack, grid_seconds, source, unmeasured
from tdterm.results.report import short_count
from tdterm.train.learners import learner_config

__all__ = [
    "GridSpec",
    "PRESETS",
    "SpecError",
    "load_spec",
    "preset",
    "presets_table",
    "resolve_precisions",
    "spec_from_dict",
]

AXES = ("algorithms", "handlers", "tasks", "signs", "seeds")
SCALARS = (
    "episodes",
    "max_steps",
    "test_episodes",
    "lam",
    "truncation",
    "name",
    "handler_modules",
    "task_modules",
    "budget",
)
TASK_TABLE = "task"  # [task.NAME]: a task the spec defines (tdterm.core.task_table.define_task)
BUDGET_KEYS = ("episodes", "max_steps", "test_episodes")
LEARNER_TABLES = tuple(ALGORITHMS)  # [sac], [ppo]: one table of hyperparameters per algorithm


class SpecError(ValueError):
    """A grid spec that cannot be run; the message names the offending key or value."""


@dataclass(frozen=True)
class GridSpec:
    algorithms: tuple[str, ...]
    handlers: tuple[str, ...]
    tasks: tuple[str, ...]
    signs: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: int
    max_steps: int | None = None
    test_episodes: int = 100
    lam: Any = 0.5  # a number, or a list of them (a sweep)
    # A mode, or a list of them; None: each task's own (a spec that sets none, where a task has one)
    truncation: Any = "terminal"
    learners: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # algorithm -> overrides
    name: str = "custom"
    handler_modules: tuple[str, ...] = ()  # plug-in modules defining handlers (tdterm.core.plugins)
    budget: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # "sac", "task", "sac.task" -> budget
    task_modules: tuple[str, ...] = ()  # plug-in modules defining tasks (tdterm.core.plugins)
    task_definitions: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # [task.NAME] tables

    def budget_for(self, algorithm: str, task: str) -> tuple[int, int | None, int]:
        """(episodes, max_steps, test_episodes) of a run: the top-level keys, overridden by
        ``[budget.TASK]``, then ``[budget.ALGO]``, then ``[budget."ALGO.TASK"]``."""
        out: dict[str, Any] = {
            "episodes": self.episodes,
            "max_steps": self.max_steps,
            "test_episodes": self.test_episodes,
        }
        for key in (task, algorithm, f"{algorithm}.{task}"):
            out.update(self.budget.get(key, {}))
        return out["episodes"], out["max_steps"], out["test_episodes"]

    def overrides(self, algorithm: str) -> dict:
        """The spec's hyperparameters for ``algorithm`` (its ``[algorithm]`` table, lists included)."""
        return dict(self.learners.get(algorithm, {}))

    @property
    def lams(self) -> tuple:
        return tuple(self.lam) if isinstance(self.lam, (list, tuple)) else (self.lam,)

    @property
    def truncations(self) -> tuple:
        return tuple(self.truncation) if isinstance(self.truncation, (list, tuple)) else (self.truncation,)

    def learner_settings(self, algorithm: str) -> list[dict]:
        """Every combination of ``algorithm``'s swept fields (one dict when nothing is swept)."""
        table = self.overrides(algorithm)
        swept = [k for k, v in table.items() if isinstance(v, (list, tuple))]
        out = []
        for values in itertools.product(*(table[k] for k in swept)):
            out.append({**table, **dict(zip(swept, values))})
        return out

    def sweeps(self) -> dict[str, list]:
        """The swept keys and their values: lam, truncation, "ALGO.FIELD" for learner fields."""
        out = {}
        if len(self.lams) > 1:
            out["lam"] = list(self.lams)
        if len(self.truncations) > 1:
            out["truncation"] = list(self.truncations)
        for algo in self.algorithms:
            for key, value in self.overrides(algo).items():
                if isinstance(value, (list, tuple)):
                    out[f"{algo}.{key}"] = list(value)
        return out

    def runs(self) -> list[RunConfig]:
        """Every grid point, in a stable order (seeds outermost, so early results span cells;
        swept values innermost)."""
        out = []
        settings = {algo: self.learner_settings(algo) for algo in self.algorithms}
        for seed, algo, task, sign, handler in itertools.product(
            self.seeds, self.algorithms, self.tasks, self.signs, self.handlers
        ):
            episodes, max_steps, test_episodes = self.budget_for(algo, task)
            own = self._task_truncation(task)
            for lam, truncation, overrides in itertools.product(self.lams, self.truncations, settings[algo]):
                truncation = own if truncation is None else truncation
                out.append(
                    RunConfig(
                        algo,
                        handler,
                        task,
                        sign,
                        int(seed),
                        episodes,
                        max_steps,
                        test_episodes,
                        truncation,
                        lam,
                        overrides,
                        tuple(self.handler_modules),
                        self.task_definitions.get(task),
                        tuple(self.task_modules),
                    )
                )
        return out

    def _task_truncation(self, task: str) -> str:
        definition = self.task_definitions.get(task)
        if definition is not None:
            return definition.get("truncation") or "terminal"
        return get_task(task).default_truncation

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in AXES:
            d[k] = list(d[k])
        for k in ("lam", "truncation"):
            if isinstance(d[k], tuple):
                d[k] = list(d[k])
        del d["learners"]
        if not self.budget:
            del d["budget"]  # a spec without per-task budgets is stored as it always was
        d.update({algo: self.overrides(algo) for algo in LEARNER_TABLES})  # as a spec file writes them
        for key in ("handler_modules", "task_modules"):
            if getattr(self, key):
                d[key] = list(getattr(self, key))
            else:
                del d[key]
        del d["task_definitions"]
        if self.task_definitions:
            d[TASK_TABLE] = json.loads(json.dumps(self.task_definitions))

        # Where each handler came from when the grid was launched, where one is a plug-in's.
        sources = {h: HANDLERS[h].source for h in self.handlers if h in HANDLERS}
        if any((src or {}).get("distribution") != "tdterm" for src in sources.values()):
            d["handler_sources"] = sources
        return d

    def with_precision(self, precision: str, speedup: float | None = None) -> GridSpec:
        """The grid with every learner's ``precision`` set (tdterm run --precision); ``auto``
        resolved by this CPU (``speedup``: its bf16 speed-up, measured when not given)."""

        if precision not in PRECISIONS + ("auto",):
            raise SpecError(f"unknown precision {precision!r}; known: {', '.join(PRECISIONS + ('auto',))}")
        learners = {algo: {**self.overrides(algo), "precision": precision} for algo in self.algorithms}
        learners = resolve_precisions({**self.learners, **learners}, self.algorithms, speedup)
        return dataclasses.replace(self, learners=learners).validate()

    def validate(self) -> GridSpec:
        for key, what in (("handler_modules", "handler"), ("task_modules", "task")):
            if not isinstance(getattr(self, key), (list, tuple)):
                raise SpecError(f"'{key}' must be a list of module names, got {getattr(self, key)!r}")
            try:
                load_plugins(getattr(self, key), trusted=True, what=what)  # a spec the user gave
            except PluginError as exc:
                raise SpecError(str(exc)) from None
        if not isinstance(self.task_definitions, Mapping):
            raise SpecError(f"[{TASK_TABLE}] must be tables of task definitions, got {self.task_definitions!r}")
        for name, definition in self.task_definitions.items():
            if name not in self.tasks:
                raise SpecError(f"[{TASK_TABLE}.{name}] defines a task that 'tasks' does not list: {list(self.tasks)}")
            try:
                define_task(name, definition)
            except ValueError as exc:
                raise SpecError(f"[{TASK_TABLE}.{name}]: {exc}") from None

        known: dict[str, Mapping[str, Any]] = {"algorithms": ALGORITHMS, "handlers": HANDLERS, "tasks": TASKS}
        for axis, registry in known.items():
            for value in getattr(self, axis):
                if value not in registry:
                    raise SpecError(f"unknown {axis[:-1]} {value!r} in '{axis}'; known: {', '.join(registry)}")
        for axis in AXES:
            values = getattr(self, axis)
            if not values:
                raise SpecError(f"'{axis}' must list at least one value")
            if len(set(values)) != len(values):
                raise SpecError(f"'{axis}' lists a value twice: {list(values)}")
        from tdterm.results.store.models import MAX_GRID_NAME  # noqa: PLC0415  (loads sqlalchemy on first use)

        try:
            for seed in self.seeds:
                check_seed(seed, "each of 'seeds'")
        except ValueError as exc:
            raise SpecError(str(exc)) from None
        if not isinstance(self.name, str) or not self.name.strip():
            raise SpecError(f"'name' must be a non-empty string, got {self.name!r}")
        if len(self.name) > MAX_GRID_NAME:
            raise SpecError(f"'name' must be at most {MAX_GRID_NAME} characters, got {len(self.name)}")
        for task in self.tasks:
            offered = get_task(task).signs
            for sign in self.signs:
                if sign not in offered:
                    raise SpecError(f"task {task!r} offers the signs {', '.join(offered)}, not {sign!r}")
        budgets: list[tuple[str, Mapping[str, Any]]] = [
            ("", {"episodes": self.episodes, "test_episodes": self.test_episodes, "max_steps": self.max_steps})
        ]
        if not isinstance(self.budget, Mapping):
            raise SpecError(f"'budget' must be a table of budgets, got {self.budget!r}")
        scopes = set(self.algorithms) | set(self.tasks) | {f"{a}.{t}" for a in self.algorithms for t in self.tasks}
        for scope, table in self.budget.items():
            if scope not in scopes:
                raise SpecError(f"[budget.{scope!r}]: not an algorithm, task or 'algorithm.task' of this grid; "
                                f"known: {', '.join(sorted(scopes))}")  # fmt: skip
            if not isinstance(table, Mapping) or set(table) - set(BUDGET_KEYS):
                raise SpecError(f"[budget.{scope!r}] may set {', '.join(BUDGET_KEYS)}, got {table!r}")
            budgets.append((f"[budget.{scope!r}] ", table))
        _check_sweep("lam", self.lams)
        _check_sweep("truncation", self.truncations)
        try:
            for where, table in budgets:
                for key in BUDGET_KEYS:
                    if key in table:
                        check_count(f"{where}'{key}'", table[key], optional=key == "max_steps")
            for lam in self.lams:
                check_lam(lam, "'lam'")
            for truncation in self.truncations:
                if truncation is not None or len(self.truncations) > 1:
                    check_truncation(truncation)
        except ValueError as exc:
            raise SpecError(str(exc)) from None
        for algo in LEARNER_TABLES:
            for key, value in self.overrides(algo).items():
                if isinstance(value, (list, tuple)):
                    _check_sweep(f"[{algo}] {key}", value)
            for settings in self.learner_settings(algo):
                try:
                    learner_config(algo, settings)
                except ValueError as exc:
                    raise SpecError(f"[{algo}]: {exc}") from None
        return self

    def core_hours(self, workers: int = 1, stack: int | None = None) -> tuple[float, float]:
        """(core-hours, wall hours with ``workers`` processes) of the grid on this machine's
        measured rates (:mod:`tdterm.grids.estimate`), SAC stacked ``stack`` to a process (default:
        what `tdterm run` chooses for these workers)."""

        runs = self.runs()
        if stack is None:
            stack = choose_stack([c.algorithm for c in runs], workers)
        core, wall = grid_seconds(runs, workers, stack)
        return core / 3600.0, wall / 3600.0


def resolve_precisions(learners: Mapping[str, Mapping], algorithms, speedup: float | None = None) -> dict:
    """The learner tables with every ``precision = "auto"`` -- written, or an algorithm's
    :attr:`~tdterm.core.algorithms.Algorithm.grid_precision` where the table sets none --
    replaced by what this CPU resolves it to (:func:`tdterm.core.machine.resolve_precision`;
    ``speedup`` given: without measuring). A grid is one configuration wherever it is run:
    its runs are stored with the precision resolved where the grid was created."""

    out = {algo: dict(table) for algo, table in learners.items()}
    for algo in algorithms:
        entry = ALGORITHMS.get(algo)
        value = out.get(algo, {}).get("precision", entry.grid_precision if entry else None)
        if value == "auto":
            out.setdefault(algo, {})["precision"] = resolve_precision("auto", speedup)
        elif isinstance(value, (list, tuple)) and "auto" in value:
            resolved = resolve_precision("auto", speedup)
            out[algo]["precision"] = [resolved if v == "auto" else v for v in value]
    return out


def _check_sweep(key: str, values) -> None:
    if not values:
        raise SpecError(f"'{key}' lists no values")
    seen = [json.dumps(v, sort_keys=True) for v in values]
    if len(set(seen)) != len(seen):
        raise SpecError(f"'{key}' lists a value twice: {list(values)}")


def _from_mapping(data: Mapping[str, Any], origin: str) -> GridSpec:
    keys = AXES + SCALARS + LEARNER_TABLES + (TASK_TABLE,)
    unknown = sorted(set(data) - set(keys))
    if unknown:
        hint = ""
        if unknown[0] == "tasks" or (isinstance(data.get("tasks"), dict)):
            hint = f" (define a task under [{TASK_TABLE}.NAME] and list it in 'tasks')"
        raise SpecError(f"{origin}: unknown key {unknown[0]!r}; known keys: {', '.join(keys)}{hint}")
    if isinstance(data.get("tasks"), dict):
        raise SpecError(f"{origin}: 'tasks' must be a list of task names; define a task under [{TASK_TABLE}.NAME]")
    missing = [k for k in AXES + ("episodes",) if k not in data]
    if missing:
        raise SpecError(f"{origin}: missing key {missing[0]!r}")
    for axis in AXES:
        if not isinstance(data[axis], list):
            raise SpecError(f"{origin}: '{axis}' must be a list, got {data[axis]!r}")
        kind = int if axis == "seeds" else str
        for value in data[axis]:
            if not isinstance(value, kind) or isinstance(value, bool):
                raise SpecError(f"{origin}: '{axis}' must list {'integers' if kind is int else 'names'}, got {value!r}")
    for table in LEARNER_TABLES:
        if table in data and not isinstance(data[table], dict):
            raise SpecError(f"{origin}: '{table}' must be a table of hyperparameters")
    kwargs: dict[str, Any] = {k: tuple(data[k]) for k in AXES}
    kwargs.update({k: data[k] for k in SCALARS if k in data})
    if "budget" in kwargs and isinstance(kwargs["budget"], dict):
        kwargs["budget"] = {k: dict(v) if isinstance(v, dict) else v for k, v in kwargs["budget"].items()}
    for key in ("handler_modules", "task_modules"):
        if isinstance(kwargs.get(key), list):
            kwargs[key] = tuple(kwargs[key])
    if TASK_TABLE in data:
        table = data[TASK_TABLE]
        if not isinstance(table, dict) or not all(isinstance(v, dict) for v in table.values()):
            raise SpecError(f"{origin}: [{TASK_TABLE}] must hold one table per task: [{TASK_TABLE}.NAME]")
        kwargs["task_definitions"] = {k: dict(v) for k, v in table.items()}
    if "truncation" not in data and kwargs["tasks"] and all(isinstance(t, str) for t in kwargs["tasks"]):
        # No truncation given: each task's own, where one has its own (stored as before otherwise).

        try:
            load_plugins(kwargs.get("task_modules") or (), trusted=True, what="task")
        except (PluginError, TypeError) as exc:
            raise SpecError(f"{origin}: {exc}") from None

        definitions = kwargs.get("task_definitions", {})
        owns = [
            (definitions[t].get("truncation") if t in definitions else TASKS[t].truncation if t in TASKS else None)
            for t in kwargs["tasks"]
        ]
        if any(o not in (None, "terminal") for o in owns):
            kwargs["truncation"] = None
    learners = {k: dict(data[k]) for k in LEARNER_TABLES if k in data}
    if all(isinstance(a, str) for a in kwargs["algorithms"]):
        kwargs["learners"] = resolve_precisions(learners, kwargs["algorithms"])
    else:
        kwargs["learners"] = learners
    return GridSpec(**kwargs).validate()


# A spec is a page of TOML; anything larger is not one (and a device could stream forever).
MAX_SPEC_BYTES = 1 << 20


def load_spec(path: Path | str) -> GridSpec:
    path = Path(path)
    try:
        info = path.stat()
        if stat.S_ISDIR(info.st_mode):
            raise SpecError(f"grid spec {str(path)!r} is a folder, not a TOML file")
        if not stat.S_ISREG(info.st_mode):  # a FIFO would block the read forever
            raise SpecError(f"grid spec {str(path)!r} is not a regular file")
        if info.st_size > MAX_SPEC_BYTES:
            raise SpecError(f"grid spec {str(path)!r} is {info.st_size} bytes; a spec is at most {MAX_SPEC_BYTES}")
        raw = path.read_bytes()
    except OSError as exc:
        raise SpecError(f"cannot read grid spec {str(path)!r}: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SpecError(f"grid spec {str(path)!r} is not UTF-8 text (byte {exc.start}); TOML files are UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"malformed TOML in {str(path)!r}: {exc}") from None
    except RecursionError:
        raise SpecError(f"malformed TOML in {str(path)!r}: nested too deeply") from None
    data.setdefault("name", path.stem)
    return _from_mapping(data, str(path))


def spec_from_dict(data: Mapping[str, Any]) -> GridSpec:
    return _from_mapping(data, "grid spec")


PRESETS_DIR = resources.files("tdterm.grids").joinpath("presets")  # package data: a wheel carries them


def _read_presets() -> dict[str, dict]:
    """The presets: each a grid spec in ``tdterm/grids/presets/NAME.toml`` (its comments say what
    it is for), in the order ``--list-presets`` shows them (:data:`PRESET_ORDER`, then by name)."""
    found = {}
    for entry in PRESETS_DIR.iterdir():
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text())
            if data.get("name") != entry.name.removesuffix(".toml"):
                raise SpecError(f"preset file {entry.name}: its name must be {entry.name.removesuffix('.toml')!r}")
            found[data["name"]] = data
    order = [n for n in PRESET_ORDER if n in found] + sorted(set(found) - set(PRESET_ORDER))
    return {n: found[n] for n in order}


# The paper's tables first, then the lite ones, the robot, the laptop-sized and the smoke test.
PRESET_ORDER = ("paper-table1", "paper-table2", "table1-lite", "table2-lite", "robot-sim", "robot-sim-v1", "quick",
                "lambda-sweep", "truncation", "smoke")  # fmt: skip


class _Presets(Mapping[str, dict]):
    """The presets by name, read from their files on first use (not at import: every command
    imports this module)."""

    @functools.cached_property
    def _data(self) -> dict[str, dict]:
        return _read_presets()

    def __getitem__(self, name: str) -> dict:
        return self._data[name]

    def __iter__(self):
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)


PRESETS: Mapping[str, dict] = _Presets()


def preset(name: str) -> GridSpec:
    try:
        data = PRESETS[name]
    except KeyError:
        raise SpecError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None
    return _from_mapping(data, f"preset {name!r}")


def presets_table(cores: int) -> tuple[list[tuple[str, ...]], str]:
    """`tdterm run --list-presets`: a header row and one row per preset (name, runs, budget,
    seeds, core-hours, wall hours on ``cores`` workers, sweeps), and the note saying where the
    hours come from."""

    rows: list[tuple[str, ...]] = [("preset", "runs", "budget", "seeds", "core-h", f"h, {cores} cores", "sweeps")]
    for name in PRESETS:
        g = preset(name)
        sweeps = "; ".join(f"{k} {'/'.join(f'{v:g}' if isinstance(v, float) else str(v) for v in vs)}"
                           for k, vs in g.sweeps().items()) or "—"  # fmt: skip
        # The binding budget: a step budget where one is set (the episodes then never bind).
        texts: dict[str, set] = {}
        for algo in g.algorithms:
            for task in g.tasks:
                episodes, max_steps, _ = g.budget_for(algo, task)
                texts.setdefault(algo, set()).add(
                    f"{short_count(max_steps)} steps" if max_steps else f"{episodes} episodes"
                )
        if len({t for v in texts.values() for t in v}) == 1:
            budget = next(iter(texts[g.algorithms[0]]))
        else:
            budget = ", ".join(f"{a} {'/'.join(sorted(v))}" for a, v in texts.items())
        hours, wall = g.core_hours(workers=cores)
        rows.append((name, str(len(g.runs())), budget, str(len(g.seeds)), f"{hours:.1f}", f"{wall:.1f}", sweeps))
    missing = sorted({m for name in PRESETS for m in unmeasured(preset(name).runs(), DEFAULT_STACK)})
    note = (
        "core-h: the runs' steps (their step budget, else every episode at its time limit) and test episodes "
        f"at the rates measured per task and learner (SAC stacked {DEFAULT_STACK} a process, in "
        f"{resolve_precision('auto')}: what precision 'auto' resolves to on this CPU), two runs at once; "
        f"{source()}; h, {cores} cores: wall hours with {cores} workers"
        + (
            f"; no rate measured for {', '.join(missing)}: the algorithm's generic rate, which can be several "
            "times off (tdterm calibrate measures every task)"
            if missing
            else ""
        )
    )
    return rows, note
