"""The interface the training loop drives: a :class:`Learner` trains the seeds ("members")
of one grid cell in one process, in lockstep.

Arrays have a leading member axis; ``active`` marks the members still training (a member
that reached its budget is retired and steps no more). SAC implements the interface itself,
with its members' networks stacked (:mod:`.sac`); a learner of one seed (PPO) is wrapped in
:class:`SeedsInTurn`, whose members simply take turns.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol

import numpy as np

__all__ = ["Learner", "LearnerFactory", "SeedsInTurn", "SingleSeedLearner", "Transitions"]


class Transitions(NamedTuple):
    """One env step of every member: arrays with a leading member axis."""

    obs: np.ndarray  # (members, obs_dim)
    action: np.ndarray  # (members, act_dim), what act() returned
    reward: np.ndarray  # (members,), the shaped reward the learner trains on
    next_obs: np.ndarray  # (members, obs_dim)
    terminated: np.ndarray  # (members,) bool: the episode ended in a terminal state
    truncated: np.ndarray  # (members,) bool: the episode was cut off (time limit, budget)


class Learner(Protocol):
    """What :func:`tdterm.train.training.train_group` needs of a learner of ``n`` members."""

    n: int

    def act(self, obs: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Exploration actions (members, act_dim) in [-1, 1] for observations (members, obs_dim);
        rows of inactive members are ignored."""

    def act_member(self, m: int, obs: np.ndarray) -> np.ndarray:
        """Member ``m``'s deterministic action for one observation (the test policy)."""

    def observe(self, step: Transitions, active: np.ndarray) -> None:
        """Learn from one env step of the ``active`` members (updates happen in here)."""

    def retire(self, m: int) -> None:
        """Member ``m`` is done: it steps and learns no more."""

    def check_divergence(self, m: int) -> None:
        """Raise :class:`~tdterm.core.hyperparameters.Diverged` if member ``m``'s values left
        their bounds by far or became non-finite."""

    def episode_diagnostics(self, m: int) -> dict:
        """Member ``m``'s diagnostics (name -> float or None) over its updates since the
        previous call, which the training loop makes at each of its episode ends; {} while
        ``record_diagnostics`` is off. Reading them changes no number of the run."""

    def set_diagnostics(self, on: bool) -> None:
        """Whether updates record diagnostics (on by default; off only to measure their cost
        and to check that they change nothing)."""

    def member_policy(self, m: int, env, config: dict) -> bytes:
        """Member ``m``'s final policy as a policy file (:mod:`tdterm.train.policy`); ``env`` gives
        the spaces, ``config`` (the run's, as a dict) is stored with it."""

    def member_state(self, m: int) -> dict:
        """Member ``m``'s whole state (a checkpoint: tensors, numbers and plain containers,
        so that it loads with ``torch.load(weights_only=True)``)."""

    def load_member(self, m: int, state: dict) -> None:
        """Put back what :meth:`member_state` gave."""


class LearnerFactory(Protocol):
    """An algorithm's entry point (:class:`~tdterm.core.algorithms.Algorithm.factory`)."""

    def __call__(
        self,
        obs_dim: int,
        act_dim: int,
        *,
        handler: str | Sequence[str],
        lam: float | Sequence[float],
        seeds: Sequence[int],
        config: Any,
        budget_steps: int,
    ) -> Learner:
        """A learner of ``len(seeds)`` members: seeds of one cell (one ``handler`` and ``lam``)
        or members of several cells of one task (one handler and lambda each; a member's
        numbers must not depend on its companions'). ``budget_steps``: the most env steps a
        member will take (a replay buffer need not hold more)."""


class SingleSeedLearner(Protocol):
    """A learner of one seed, as :class:`SeedsInTurn` drives it."""

    record_diagnostics: bool  # whether it collects its per-episode diagnostics

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray: ...
    def observe(self, obs, action, reward: float, next_obs, terminated: bool, truncated: bool) -> None: ...
    def check_divergence(self) -> None: ...
    def episode_diagnostics(self) -> dict: ...
    def policy(self, env, config: dict) -> bytes: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...


class SeedsInTurn:
    """Learners of one seed each behind the :class:`Learner` interface: the members take
    turns, each with its own networks and optimizer (no stacking)."""

    def __init__(self, learners: Sequence[SingleSeedLearner], act_dim: int):
        self.learners = list(learners)
        self.n = len(self.learners)
        self.act_dim = act_dim

    def act(self, obs: np.ndarray, active: np.ndarray) -> np.ndarray:
        actions = np.zeros((self.n, self.act_dim), np.float32)
        for m in range(self.n):
            if active[m]:
                actions[m] = self.learners[m].act(obs[m])
        return actions

    def act_member(self, m: int, obs: np.ndarray) -> np.ndarray:
        return self.learners[m].act(obs, deterministic=True)

    def observe(self, step: Transitions, active: np.ndarray) -> None:
        for m in range(self.n):
            if active[m]:
                self.learners[m].observe(
                    step.obs[m],
                    step.action[m],
                    float(step.reward[m]),
                    step.next_obs[m],
                    bool(step.terminated[m]),
                    bool(step.truncated[m]),
                )

    def retire(self, m: int) -> None:
        pass  # a retired member is no longer asked to act or observe

    def check_divergence(self, m: int) -> None:
        self.learners[m].check_divergence()

    def episode_diagnostics(self, m: int) -> dict:
        return self.learners[m].episode_diagnostics() if self.learners[m].record_diagnostics else {}

    def member_policy(self, m: int, env, config: dict) -> bytes:
        return self.learners[m].policy(env, config)

    def set_diagnostics(self, on: bool) -> None:
        for learner in self.learners:
            learner.record_diagnostics = on

    def member_state(self, m: int) -> dict:
        return self.learners[m].state_dict()

    def load_member(self, m: int, state: dict) -> None:
        self.learners[m].load_state_dict(state)


class Reordered:
    """A :class:`Learner` whose members sit in another order inside: member ``m`` outside is
    member ``position[m]`` of ``inner``. A factory uses it where its learner works best with
    its members grouped (SAC: members that read V(s) together, one target pass each group),
    while the training loop keeps its runs in their own order."""

    def __init__(self, inner: Learner, order: Sequence[int]):
        self.inner, self.order = inner, list(order)  # inner member i is outside member order[i]
        self.position = [0] * len(self.order)
        for i, m in enumerate(self.order):
            self.position[m] = i
        self.n = inner.n

    def act(self, obs: np.ndarray, active: np.ndarray) -> np.ndarray:
        return self.inner.act(obs[self.order], active[self.order])[self.position]

    def act_member(self, m: int, obs: np.ndarray) -> np.ndarray:
        return self.inner.act_member(self.position[m], obs)

    def observe(self, step: Transitions, active: np.ndarray) -> None:
        self.inner.observe(Transitions(*(field[self.order] for field in step)), active[self.order])

    def retire(self, m: int) -> None:
        self.inner.retire(self.position[m])

    def check_divergence(self, m: int) -> None:
        self.inner.check_divergence(self.position[m])

    def episode_diagnostics(self, m: int) -> dict:
        return self.inner.episode_diagnostics(self.position[m])

    def set_diagnostics(self, on: bool) -> None:
        self.inner.set_diagnostics(on)

    def member_policy(self, m: int, env, config: dict) -> bytes:
        return self.inner.member_policy(self.position[m], env, config)

    def member_state(self, m: int) -> dict:
        return self.inner.member_state(self.position[m])

    def load_member(self, m: int, state: dict) -> None:
        self.inner.load_member(self.position[m], state)
