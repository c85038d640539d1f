"""The algorithms tdterm trains: one entry each, read by everything that needs to know one.

Torch-free: the grid's driver, the spec checks and the read-only commands read this table
without importing a learner. An entry names its hyperparameter dataclass, the factory that
builds its :class:`~tdterm.train.learners.base.Learner` (imported on first use), whether its seeds
of one grid cell train stacked in one process, the table label and a measured rate.

Adding an algorithm: write its learner (one module implementing
:class:`~tdterm.train.learners.base.Learner`, or a single-seed learner wrapped in
:class:`~tdterm.train.learners.base.SeedsInTurn`), its config dataclass in :mod:`.configs`, and one
:class:`Algorithm` entry in :data:`ALGORITHMS` below. Grid specs then take its ``[name]``
table of hyperparameters, reports label it, and the driver stacks its seeds if it says so.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from tdterm.core.hyperparameters import (
    DEFAULTS,
    PPOConfig,
    SACConfig,
    apply_overrides,
    check_config,
    pinned,
    with_neutral_fields,
)

__all__ = ["ALGORITHMS", "Algorithm", "get_algorithm", "learner_config", "learner_overrides", "trained_hyperparameters"]


@dataclass(frozen=True)
class Algorithm:
    name: str
    config: type  # the hyperparameter dataclass (one set of defaults for every task)
    factory: str  # "module:function" building its Learner (see learners.base.LearnerFactory)
    learner: str  # "module:Class" of its learner, for make_learner
    stacks_seeds: bool  # seeds of one cell can train in one process as stacked networks
    label: str  # the paper's row label
    rate: float  # env steps per second of one run on one core (benchmarks/throughput.py)
    first_update: str  # the config field: env steps before the learner's first update
    # The precision of a grid's runs where the spec sets none: "auto" resolves by this CPU
    # (tdterm.core.machine.resolve_precision) when the grid is created, and the runs store the result.
    grid_precision: str = "fp32"

    def load_factory(self) -> Callable[..., Any]:
        return _load(self.factory)

    def load_learner(self) -> type:
        return _load(self.learner)


def _load(path: str) -> Any:
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


# Rates: pendulum-mujoco, fp32, one seed a process, 2-core Xeon with AMX (see the README).
ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in [
        Algorithm(
            "ppo",
            PPOConfig,
            "tdterm.train.learners.ppo:make_members",
            "tdterm.train.learners.ppo:PPOLearner",
            stacks_seeds=False,
            label="PPO-based",
            rate=8590.6,
            first_update="n_steps",
        ),
        Algorithm(
            "sac",
            SACConfig,
            "tdterm.train.learners.sac:make_members",
            "tdterm.train.learners.sac:SACLearner",
            stacks_seeds=True,
            label="SAC-based",
            rate=165.9,
            first_update="learning_starts",
            # bf16 where this CPU's bf16 products are faster: an AMX Xeon's several times, an
            # AVX2-only EPYC's 50x slower. PPO keeps fp32: the shipped PPO runs are fp32.
            grid_precision="auto",
        ),
    ]
}


def get_algorithm(name: str) -> Algorithm:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; known algorithms: {', '.join(ALGORITHMS)}") from None


def learner_config(algo: str, overrides: Mapping[str, Any] | None = None):
    """The algorithm's default hyperparameters with ``overrides`` applied, every field checked."""
    return check_config(apply_overrides(get_algorithm(algo).config(), overrides))


def learner_overrides(algo: str, overrides: Mapping[str, Any] | None, generation: int = DEFAULTS) -> dict:
    """``overrides`` with the fields whose default changed after ``generation`` pinned at that
    generation's values (those it sets itself kept): applied to today's defaults, what a run of
    that generation trains with. An algorithm this tdterm does not know keeps ``overrides``."""
    entry = ALGORITHMS.get(algo)
    return {**({} if entry is None else pinned(entry.config, generation)), **dict(overrides or {})}


def trained_hyperparameters(algo: str, stored: Mapping[str, Any]) -> dict:
    """A run's stored hyperparameters with the fields left out at their neutral values written
    in (:func:`~.configs.with_neutral_fields`); an algorithm this tdterm does not know keeps
    what was stored."""
    entry = ALGORITHMS.get(algo)
    return dict(stored) if entry is None else with_neutral_fields(entry.config, stored)
