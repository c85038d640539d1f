"""A run's names resolved where a run is built or launched: its plug-in modules imported, its
task registered and looked up, its handler found, its hyperparameters checked.

:class:`~tdterm.core.runs.RunConfig` is plain data -- reading one imports nothing -- and these
functions are the one place that turns its names into the things they name.
"""

from __future__ import annotations

from tdterm.core.algorithms import learner_config
from tdterm.core.handlers import get_handler
from tdterm.core.plugins import load_plugins
from tdterm.core.runs import RunConfig, check_count, check_lam, check_seed, check_truncation
from tdterm.core.task_table import TaskSpec, define_task, get_task, reward_offset

__all__ = ["check_run", "run_task"]


def run_task(config: RunConfig) -> TaskSpec:
    """The run's task: its plug-in modules imported and its definition registered first."""
    load_plugins(config.task_modules, what="task")
    if config.task_definition is not None:
        return define_task(config.task, config.task_definition)
    return get_task(config.task)


def check_run(config: RunConfig) -> None:
    """Raise ValueError (or a plug-in error) unless the run can be trained here: its budgets,
    seed and lambda in range, its handler's and task's plug-ins imported and their names known,
    its sign one its task has, its hyperparameters accepted by its algorithm."""
    check_seed(config.seed)
    for key in ("episodes", "test_episodes", "max_steps"):
        check_count(key, getattr(config, key), optional=key == "max_steps")
    check_lam(config.lam)
    load_plugins(config.handler_modules, what="handler")
    get_handler(config.handler)
    reward_offset(run_task(config), config.sign)
    learner_config(config.algorithm, config.learner_overrides())
    check_truncation(config.truncation)
