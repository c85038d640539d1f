"""The paper's eight tasks as data: names, simulators, time limits, reward offsets, and the
table and column each belongs to. Torch- and Gymnasium-free, so that spec checks, the grid's
driver and the reports read it without loading a simulator; :mod:`tdterm.tasks` builds the
environments.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

__all__ = [
    "BACKEND_EXTRAS",
    "MissingExtraError",
    "SIGNS",
    "TASKS",
    "TRUNCATION_MODES",
    "TaskSpec",
    "get_task",
    "reward_offset",
    "tasks_of_table",
]

SIGNS = ("positive", "negative", "original")
TRUNCATION_MODES = ("terminal", "bootstrap")


class MissingExtraError(RuntimeError):
    """A task's simulator is not installed; the message names the extra to install."""


@dataclass(frozen=True)
class TaskSpec:
    name: str
    table: int  # the paper's table the task belongs to (1 or 2)
    backend: str  # "mujoco" (Gymnasium), "bullet" (pybullet-envs-gymnasium) or "dmc" (shimmy)
    env_id: str
    max_steps: int
    # Offsets per sign; "original" (offset 0) is allowed for every task.
    offsets: Mapping[str, float] = field(default_factory=dict)
    column: str = ""  # the paper's column heading

    @property
    def signs(self) -> tuple[str, ...]:
        return tuple(self.offsets) + ("original",)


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
    ]
}

# The pip extra each simulator backend comes with (MissingExtraError names it).
BACKEND_EXTRAS = {"mujoco": "mujoco", "bullet": "bullet", "dmc": "dmc"}


def get_task(name: str) -> TaskSpec:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None


def reward_offset(task: str, sign: str) -> float:
    """The offset added to the task's reward for this sign (0 for ``original``)."""
    spec = get_task(task)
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
