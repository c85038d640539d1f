"""Learners: a SAC-based and a PPO-based one, each with the terminal handler as plug-in point.

The hyperparameters (:mod:`.configs`) import without torch; the learners load on first use.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional

from .configs import CONFIGS, Diverged, PPOConfig, SACConfig, apply_overrides, learner_config

ALGORITHMS = CONFIGS  # algorithm name -> its hyperparameter dataclass

__all__ = ["ALGORITHMS", "Diverged", "PPOConfig", "PPOLearner", "SACConfig", "SACLearner",
           "apply_overrides", "learner_config", "make_learner"]


def __getattr__(name: str):
    if name == "SACLearner":
        from .sac import SACLearner
        return SACLearner
    if name == "PPOLearner":
        from .ppo import PPOLearner
        return PPOLearner
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_learner(algo: str, obs_dim: int, act_dim: int, *, handler: str, lam: float, seed: Any,
                 overrides: Optional[Mapping[str, Any]] = None, capacity_hint: Optional[int] = None):
    from ..handlers import get_handler

    get_handler(handler)  # fail early with the list of known handlers
    config = learner_config(algo, overrides)
    if algo == "sac":
        from .sac import SACLearner as learner_cls
    else:
        from .ppo import PPOLearner as learner_cls
    return learner_cls(obs_dim, act_dim, handler=handler, lam=lam, seed=seed, config=config,
                       capacity_hint=capacity_hint)
