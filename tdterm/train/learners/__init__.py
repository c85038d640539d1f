"""Learners: a SAC-based and a PPO-based one, each with the terminal handler as plug-in point.

:mod:`.registry` lists the algorithms (one entry each), :mod:`.base` the interface the
training loop drives, :mod:`.configs` the hyperparameters. These import without torch; the
learners themselves load on first use.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from tdterm.core.algorithms import ALGORITHMS, Algorithm, get_algorithm, learner_config
from tdterm.core.handlers import get_handler
from tdterm.core.hyperparameters import Diverged, PPOConfig, SACConfig, apply_overrides

__all__ = [
    "ALGORITHMS",
    "Algorithm",
    "Diverged",
    "PPOConfig",
    "PPOLearner",
    "SACConfig",
    "SACLearner",
    "apply_overrides",
    "get_algorithm",
    "learner_config",
    "make_learner",
    "make_members",
]


def __getattr__(name: str):
    if name == "SACLearner":
        from tdterm.train.learners.sac import SACLearner  # noqa: PLC0415  (loads numpy, torch on first use)

        return SACLearner
    if name == "PPOLearner":
        from tdterm.train.learners.ppo import PPOLearner  # noqa: PLC0415  (loads numpy, torch on first use)

        return PPOLearner
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_learner(
    algo: str,
    obs_dim: int,
    act_dim: int,
    *,
    handler: str,
    lam: float,
    seed: Any,
    overrides: Mapping[str, Any] | None = None,
    **kwargs: Any,
):
    """The algorithm's own learner class with its defaults and ``overrides`` (``kwargs`` go to
    its constructor: e.g. SAC's ``capacity_hint``)."""

    get_handler(handler)  # fail early with the list of known handlers
    config = learner_config(algo, overrides)
    return get_algorithm(algo).load_learner()(
        obs_dim, act_dim, handler=handler, lam=lam, seed=seed, config=config, **kwargs
    )


def make_members(
    algo: str,
    obs_dim: int,
    act_dim: int,
    *,
    handler: str | Sequence[str],
    lam: float | Sequence[float],
    seeds: list[int],
    overrides: Mapping[str, Any] | None = None,
    budget_steps: int,
):
    """A :class:`~tdterm.train.learners.base.Learner` of the members ``seeds``: seeds of one grid
    cell (one ``handler`` and ``lam``), or of several cells of one task (one each)."""

    for name in [handler] if isinstance(handler, str) else handler:
        get_handler(name)
    config = learner_config(algo, overrides)
    return get_algorithm(algo).load_factory()(
        obs_dim, act_dim, handler=handler, lam=lam, seeds=list(seeds), config=config, budget_steps=budget_steps
    )
