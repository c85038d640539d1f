"""Learners: a SAC-based and a PPO-based one, each with the terminal handler as plug-in point."""

from __future__ import annotations

from typing import Any, Mapping, Optional, Union

from .common import Diverged, apply_overrides
from .ppo import PPOConfig, PPOLearner
from .sac import SACConfig, SACLearner

ALGORITHMS = {"sac": (SACLearner, SACConfig), "ppo": (PPOLearner, PPOConfig)}

Learner = Union[SACLearner, PPOLearner]

__all__ = ["ALGORITHMS", "Diverged", "Learner", "PPOConfig", "PPOLearner", "SACConfig",
           "SACLearner", "learner_config", "make_learner"]


def learner_config(algo: str, overrides: Optional[Mapping[str, Any]] = None):
    """The algorithm's default hyperparameters with ``overrides`` applied."""
    try:
        _, config_cls = ALGORITHMS[algo]
    except KeyError:
        raise ValueError(f"unknown algorithm {algo!r}; known algorithms: {', '.join(ALGORITHMS)}") from None
    return apply_overrides(config_cls(), overrides)


def make_learner(algo: str, obs_dim: int, act_dim: int, *, handler: str, lam: float, seed: int,
                 overrides: Optional[Mapping[str, Any]] = None,
                 capacity_hint: Optional[int] = None) -> Learner:
    from ..handlers import get_handler

    get_handler(handler)  # fail early with the list of known handlers
    config = learner_config(algo, overrides)
    learner_cls, _ = ALGORITHMS[algo]
    return learner_cls(obs_dim, act_dim, handler=handler, lam=lam, seed=seed, config=config,
                       capacity_hint=capacity_hint)
