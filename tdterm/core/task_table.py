"""The task registry: each task as data -- its name, simulator and env id, time limit, reward
offsets per sign, how its time limit is treated, its episode metrics, and where it came from.
Torch- and Gymnasium-free, so that spec checks, the grid's driver and the reports read it
without loading a simulator; :mod:`tdterm.train.tasks` builds the environments.

Three kinds of entries, one registry (:data:`TASKS`):

* **built-in**: the paper's eight tasks (with the table and column each belongs to) and
  ``swing-chain``, the robot experiment in simulation (:mod:`tdterm.train.envs.swing_chain`);
* **defined** in a grid spec (``[task.NAME]``, :func:`define_task`): a Gymnasium env id with
  its kwargs, time limit, offsets and truncation. Data, not code: each run carries the
  definition in its configuration (``task_definition``), so its worker, ``resume`` and
  ``verify`` rebuild the same task;
* **plug-ins**: modules that call :func:`register_task` when imported, named by a spec's
  ``task_modules`` or an installed package's ``tdterm.tasks`` entry point, loaded like handler
  plug-ins (:mod:`tdterm.core.plugins`, the same consent rule for modules a database names).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from tdterm.core.plugins import describe_source, source_of

__all__ = [
    "BACKEND_EXTRAS",
    "BUILT_IN",
    "DEFINITION_KEYS",
    "MissingExtraError",
    "SIGNS",
    "TASKS",
    "TRUNCATION_MODES",
    "TaskSpec",
    "define_task",
    "get_task",
    "register_task",
    "reward_offset",
    "task_rows",
    "tasks_of_table",
]

SIGNS = ("positive", "negative", "original")
TRUNCATION_MODES = ("terminal", "bootstrap")


class MissingExtraError(RuntimeError):
    """A task's simulator is not installed; the message names the extra to install."""


BUILT_IN = {"kind": "built-in"}


@dataclass(frozen=True)
class TaskSpec:
    name: str
    table: int  # the paper's table the task belongs to (1 or 2; 0: none)
    # "mujoco" (Gymnasium's MuJoCo envs and tdterm's own), "bullet" (pybullet-envs-gymnasium),
    # "dmc" (dm_control through shimmy) or "gymnasium" (any registered Gymnasium id)
    backend: str
    env_id: str
    max_steps: int
    # Offsets per sign; "original" (offset 0) is allowed for every task.
    offsets: Mapping[str, float] = field(default_factory=dict)
    column: str = ""  # the paper's column heading (or the task's own)
    kwargs: Mapping[str, Any] = field(default_factory=dict)  # passed to gymnasium.make
    # How the time limit is treated where a run or grid does not say: "terminal", "bootstrap",
    # or None (the paper's simulations: "terminal").
    truncation: str | None = None
    metrics: tuple[str, ...] = ()  # episode metrics the env reports in info["metrics"] each step
    source: Mapping[str, Any] = field(default_factory=lambda: dict(BUILT_IN))  # where it came from

    @property
    def signs(self) -> tuple[str, ...]:
        return tuple(self.offsets) + ("original",)

    @property
    def heading(self) -> str:
        return self.column or self.name

    @property
    def default_truncation(self) -> str:
        return self.truncation or "terminal"


_TABLE1_OFFSETS = {
    # Appendix: Pendulum is positive already; 10 (its maximum reward) is subtracted for negative.
    "pendulum": {"positive": 0.0, "negative": -10.0},
    # Reacher-Mujoco is negative already; 10 is added for positive.
    "reacher-mujoco": {"positive": 10.0, "negative": 0.0},
    # Reacher-Pybullet has both signs; 10 is added / subtracted.
    "reacher-bullet": {"positive": 10.0, "negative": -10.0},
}

TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in [
        TaskSpec(
            "pendulum-mujoco",
            1,
            "mujoco",
            "InvertedDoublePendulum-v4",
            1000,
            _TABLE1_OFFSETS["pendulum"],
            "Pendulum Mujoco",
        ),
        TaskSpec(
            "pendulum-bullet",
            1,
            "bullet",
            "InvertedDoublePendulumBulletEnv-v0",
            1000,
            _TABLE1_OFFSETS["pendulum"],
            "Pendulum Pybullet",
        ),
        TaskSpec("reacher-mujoco", 1, "mujoco", "Reacher-v4", 50, _TABLE1_OFFSETS["reacher-mujoco"], "Reacher Mujoco"),
        TaskSpec(
            "reacher-bullet",
            1,
            "bullet",
            "ReacherBulletEnv-v0",
            150,
            _TABLE1_OFFSETS["reacher-bullet"],
            "Reacher Pybullet",
        ),
        TaskSpec("cartpole-sparse", 2, "dmc", "dm_control/cartpole-swingup_sparse-v0", 1000, {}, "CartPole (sparse)"),
        TaskSpec("finger-spin", 2, "dmc", "dm_control/finger-spin-v0", 1000, {}, "FingerSpin (sparse)"),
        TaskSpec("cheetah-run", 2, "dmc", "dm_control/cheetah-run-v0", 1000, {}, "Cheetah"),
        TaskSpec("walker-walk", 2, "dmc", "dm_control/walker-walk-v0", 1000, {}, "Walker"),
        # The paper's robot experiment (Section V) in simulation: its reward is negative as it
        # is ("original"), and its 300-step time limit is not treated as an exception.
        TaskSpec(
            "swing-chain",
            0,
            "mujoco",
            "tdterm/SwingChain-v0",
            300,
            {},
            "Swing chain",
            truncation="bootstrap",
            metrics=("amplitude", "frequency", "synchrony", "survival"),
        ),
        # Its second version (tdterm.train.envs.swing_chain_v1): a chain that can swing inside its
        # current limit (no contact at the pivot, lighter links), two motors a VSA with a current
        # each, and sensors as noisy as the robot's, read by the reward too. A task of its own,
        # so that the runs made on the first version rebuild the env they trained on.
        TaskSpec(
            "swing-chain-v1",
            0,
            "mujoco",
            "tdterm/SwingChain-v1",
            300,
            {},
            "Swing chain (v1)",
            truncation="bootstrap",
            metrics=("amplitude", "frequency", "synchrony", "survival"),
        ),
    ]
}

# The pip extra each simulator backend comes with (MissingExtraError names it; None: core).
BACKEND_EXTRAS = {"mujoco": "mujoco", "bullet": "bullet", "dmc": "dmc", "gymnasium": None}


def get_task(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None


def register_task(spec: TaskSpec, *, module: str | None = None) -> TaskSpec:
    """Add a task to the registry (a plug-in module calls this when imported). A task whose
    ``source`` is left as built-in is recorded as the calling module's (``module``: another's),
    with its distribution and version. Registering the same task again is a no-op; another task
    under a taken name is a ValueError naming both."""

    if not isinstance(spec, TaskSpec):
        raise ValueError(f"register_task takes a TaskSpec, got {type(spec).__name__}")
    if spec.source.get("kind", "built-in") == "built-in" and spec.source.get("module") is None:
        caller = module or sys._getframe(1).f_globals.get("__name__", "__main__")
        if caller != __name__:
            spec = dataclasses.replace(spec, source={"kind": "module", **source_of(caller)})
    _check_spec(spec)
    known = TASKS.get(spec.name)
    if known is not None:
        if known == spec:
            return known
        raise ValueError(f"task {spec.name!r} is defined twice: by {_where(known.source)} and by {_where(spec.source)}")
    TASKS[spec.name] = spec
    return spec


def _where(source: Mapping[str, Any]) -> str:
    kind = source.get("kind")
    if kind == "module":
        return describe_source(source)
    if kind == "spec":
        return "a grid spec's [task] table"
    return "tdterm (built-in)"


def _check_spec(spec: TaskSpec) -> None:
    name = spec.name
    if not isinstance(name, str) or not name or len(name) > 50 or not all(c.isalnum() or c in "-_." for c in name):
        # runs.task holds 50 characters
        raise ValueError(f"a task's name is 1 to 50 letters, digits, '-', '_' or '.', got {name!r}")
    if spec.backend not in BACKEND_EXTRAS:
        raise ValueError(f"task {name!r}: unknown backend {spec.backend!r}; known: {', '.join(BACKEND_EXTRAS)}")
    if not isinstance(spec.env_id, str) or not spec.env_id.strip():
        raise ValueError(f"task {name!r}: 'env_id' must be a Gymnasium env id, got {spec.env_id!r}")
    if isinstance(spec.max_steps, bool) or not isinstance(spec.max_steps, int) or spec.max_steps < 1:
        raise ValueError(
            f"task {name!r}: 'max_steps' (its time limit) must be a positive integer, got {spec.max_steps!r}"
        )
    if not isinstance(spec.offsets, Mapping):
        raise ValueError(f"task {name!r}: 'offsets' must be a table of sign = number, got {spec.offsets!r}")
    for sign, offset in spec.offsets.items():
        if sign not in ("positive", "negative"):
            raise ValueError(f"task {name!r}: offsets are for 'positive' and 'negative' (original is 0), got {sign!r}")
        if (
            isinstance(offset, bool)
            or not isinstance(offset, (int, float))
            or offset != offset
            or abs(offset) == float("inf")
        ):
            raise ValueError(f"task {name!r}: the {sign} offset must be a finite number, got {offset!r}")
    if spec.truncation is not None and spec.truncation not in TRUNCATION_MODES:
        raise ValueError(f"task {name!r}: unknown truncation {spec.truncation!r}; known: {', '.join(TRUNCATION_MODES)}")
    if not isinstance(spec.kwargs, Mapping) or not all(isinstance(k, str) for k in spec.kwargs):
        raise ValueError(f"task {name!r}: 'kwargs' must be a table of keyword arguments, got {spec.kwargs!r}")
    if not isinstance(spec.metrics, tuple) or not all(isinstance(m, str) and m for m in spec.metrics):
        raise ValueError(f"task {name!r}: 'metrics' must list names, got {spec.metrics!r}")


# The keys of a task's definition in a grid spec ([task.NAME]) and in a run's configuration.
DEFINITION_KEYS = ("env_id", "max_steps", "kwargs", "offsets", "truncation", "backend", "column", "metrics")


def _backend_of(env_id: str) -> str:
    if env_id.startswith("dm_control/"):
        return "dmc"
    if "BulletEnv" in env_id:
        return "bullet"
    return "gymnasium"


def define_task(name: str, definition: Mapping[str, Any]) -> TaskSpec:
    """Register the task a grid spec defines (``[task.NAME]``) or a run's configuration carries
    (its ``task_definition``), and return it. ``env_id`` and ``max_steps`` are required;
    ``kwargs`` go to ``gymnasium.make``; ``offsets`` ({positive, negative}: numbers added to the
    reward); ``truncation`` ("terminal" or "bootstrap": how its time limit is treated where the
    grid does not say); ``backend`` (found from the id when not given); ``column`` (its heading
    in reports); ``metrics`` (names the env reports in ``info["metrics"]``)."""
    if not isinstance(definition, Mapping):
        raise ValueError(f"task {name!r}: a definition is a table of {', '.join(DEFINITION_KEYS)}")
    unknown = sorted(set(definition) - set(DEFINITION_KEYS))
    if unknown:
        raise ValueError(f"task {name!r}: unknown key {unknown[0]!r}; known keys: {', '.join(DEFINITION_KEYS)}")
    for key in ("env_id", "max_steps"):
        if key not in definition:
            raise ValueError(f"task {name!r}: missing key {key!r}")
    if name in TASKS and TASKS[name].source.get("kind") != "spec":
        raise ValueError(f"task {name!r} is {_where(TASKS[name].source)}; define yours under another name")
    env_id = definition["env_id"]
    metrics = definition.get("metrics", [])
    spec = TaskSpec(
        name,
        0,
        definition.get("backend") or (_backend_of(env_id) if isinstance(env_id, str) else "gymnasium"),
        env_id,
        definition["max_steps"],
        dict(definition.get("offsets") or {}),
        definition.get("column", ""),
        dict(definition.get("kwargs") or {}),
        definition.get("truncation"),
        tuple(metrics) if isinstance(metrics, (list, tuple)) else metrics,
        {"kind": "spec", "definition": dict(definition)},
    )
    if not isinstance(spec.column, str):
        raise ValueError(f"task {name!r}: 'column' must be a string, got {spec.column!r}")
    return register_task(spec)


def task_rows() -> list[dict]:
    """Every registered task as a row: name, source, simulator, env id, time limit and its
    treatment, signs with their offsets, the paper's table, metrics."""
    rows = []
    for t in TASKS.values():
        src = t.source
        kind = src.get("kind", "built-in")
        if kind == "module":
            origin = describe_source(src)
        else:
            origin = {"spec": "grid spec"}.get(kind, "built-in")
        rows.append(
            {
                "task": t.name,
                "source": origin,
                "backend": t.backend,
                "env_id": t.env_id,
                "max_steps": t.max_steps,
                "time_limit": t.default_truncation,
                "signs": {s: float(t.offsets.get(s, 0.0)) for s in t.signs},
                "table": t.table or None,
                "metrics": list(t.metrics),
            }
        )
    return rows


def reward_offset(task: str | TaskSpec, sign: str) -> float:
    """The offset added to the task's reward for this sign (0 for ``original``)."""
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    task = spec.name
    if sign == "original":
        return 0.0
    if sign not in SIGNS:
        raise ValueError(f"unknown sign {sign!r}; known signs: {', '.join(SIGNS)}")
    if sign not in spec.offsets:
        raise ValueError(f"task {task!r} offers the signs {', '.join(spec.signs)}, not {sign!r}")
    return float(spec.offsets[sign])


def tasks_of_table(table: int) -> list[TaskSpec]:
    """The tasks of the paper's Table ``table`` (1 or 2), in the paper's column order."""
    return [t for t in TASKS.values() if t.table == table]
