"""A run's names resolved where a run is built or launched: its plug-in modules imported, its
task registered and looked up, its handler found, its hyperparameters checked.

:class:`~tdterm.core.runs.RunConfig` is plain data -- reading one imports nothing -- and these
functions are the one place that turns its names into the things they name.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

from tdterm.core.algorithms import get_algorithm, learner_config
from tdterm.core.handlers import get_handler
from tdterm.core.plugins import load_plugins
from tdterm.core.runs import RunConfig, RunResult, check_count, check_lam, check_seed, check_truncation
from tdterm.core.task_table import TaskSpec, define_task, get_task, reward_offset

__all__ = ["budget_warnings", "check_run", "run_task"]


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


def budget_warnings(configs: Sequence[RunConfig], result: RunResult | None = None) -> list[str]:
    """One line per distinct budget too small for the learner to update even once (the run
    would end as the untrained initial policy): PPO's first update waits for ``n_steps``
    env steps, SAC's for ``learning_starts``. Before a run the budget's most steps are
    checked; with ``result`` (one run), the steps it took."""
    lines, seen = [], set()
    for c in configs:
        # One check per distinct budget and learner (a grid repeats them over seeds and handlers).
        key = (
            c.algorithm,
            c.task,
            c.episodes,
            c.max_steps,
            json.dumps(c.learner_overrides(), sort_keys=True, default=str),
        )
        if result is None and key in seen:
            continue
        seen.add(key)
        spec = run_task(c)
        hp = learner_config(c.algorithm, c.learner_overrides())
        name = get_algorithm(c.algorithm).first_update
        needed = max(getattr(hp, name), 1)
        if result is not None:
            if result.env_steps < needed:
                lines.append(
                    f"the run ended after {result.env_steps} env steps ({result.episodes} episodes), before "
                    f"the {needed} its first update needs ({name}): it tested an untrained policy"
                )
            continue
        most = c.episodes * spec.max_steps if c.max_steps is None else min(c.max_steps, c.episodes * spec.max_steps)
        if most < needed:
            lines.append(
                f"{c.algorithm} on {c.task}: {c.episodes} episodes"
                + (f" / {c.max_steps} steps" if c.max_steps else "")
                + f" give at most {most} env steps, fewer than the {needed} its first update needs "
                f"({name}): the run tests an untrained policy"
            )
    return lines
