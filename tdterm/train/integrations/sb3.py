"""The paper's terminal handlers inside Stable-Baselines3: ``HandlerSAC`` and ``HandlerPPO``.

Everything but the TD target at terminal transitions is SB3's own code (its networks,
losses, optimizers, ``learn``, callbacks, ``save``/``load``); at a terminal transition the
target comes from :func:`tdterm.core.handlers.td_target`, with the handler and lambda named, and
tdterm's value bounds (``value_bounds=True``): V(s) and V(s') clamped into the range the
rewards seen so far allow, and the terminal target after the rule.

* SAC: the replay buffer hands SB3 each sampled batch with the reward of every terminal
  transition replaced by the handler's target (computed at that moment from the current actor
  and target critics: V = min_i Q'_i(s, a) - alpha log pi(a|s), a ~ pi) and its done flag
  kept, so SB3's own target r + (1 - done) gamma V(s') is exactly the handler's.
* PPO: after each env step, before SB3 stores it, the reward of a terminal step is replaced
  by y - that is, SB3's one-step TD error at an episode end, r - V(s), becomes y - V(s), as in
  tdterm's PPO -- with V(s') from SB3's value network on the terminal observation.

``truncation``: ``"bootstrap"`` (SB3's default: a time-limit end bootstraps as if the episode
went on) or ``"terminal"`` (the paper's setting: it is a termination, and the handler applies).

``targets`` (SAC): ``"terminal"`` (default) -- only terminal targets are the handler's and
bounded, SB3's non-terminal targets are its own; ``"all"`` -- every target of a batch is
:func:`tdterm.core.handlers.td_target`'s, so the value bounds clamp V(s') and y of every
transition, as in tdterm's own SAC. The buffer then hands SB3 each target as the reward with
the done flag set, so that SB3's r + (1 - done) gamma V(s') is exactly it; V(s') is computed
with the sampled actions SB3 itself would draw (the same generator state, in SB3's order),
so that with ``handler="zero"`` and ``value_bounds=False`` training is SB3's bit for bit
(a test checks it).

    from tdterm.train.integrations.sb3 import HandlerSAC
    model = HandlerSAC("MlpPolicy", env, handler="underest", lam=0.5, value_bounds=True)
    model.learn(60_000)
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
from stable_baselines3.common.utils import obs_as_tensor

from tdterm.core.handlers import get_handler, td_target
from tdterm.core.plugins import load_handler_plugins
from tdterm.core.runs import check_lam, check_truncation
from tdterm.train.learners.common import RewardRange

__all__ = ["HandlerPPO", "HandlerReplayBuffer", "HandlerSAC"]


def _set_handler(model, handler: str, lam: float, value_bounds: bool, truncation: str, targets: str) -> None:
    """Check the handler's settings (as a run's are checked) and keep them on ``model``."""

    load_handler_plugins()
    get_handler(handler)
    check_lam(lam)
    check_truncation(truncation)
    if targets not in ("terminal", "all"):
        raise ValueError(f"targets must be 'terminal' or 'all', got {targets!r}")
    model.handler, model.lam, model.value_bounds, model.truncation = handler, lam, value_bounds, truncation
    model.targets = targets


class _HandlerSettings:
    """What :func:`_set_handler` keeps on a model (declared for the type checker; no behaviour)."""

    handler: str
    lam: float
    value_bounds: bool
    truncation: str
    targets: str


class HandlerReplayBuffer(ReplayBuffer):
    """SB3's replay buffer, keeping the reward range seen, whose samples carry the handler's
    targets at terminal transitions (:meth:`HandlerSAC.handler_targets`)."""

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.reward_range_seen = RewardRange()
        self.algorithm: HandlerSAC | None = None

    def add(self, obs, next_obs, action, reward, done, infos) -> None:
        for r in np.asarray(reward, dtype=float).ravel():
            self.reward_range_seen.update(float(r))
        super().add(obs, next_obs, action, reward, done, infos)

    def sample(self, batch_size: int, env=None):
        samples = super().sample(batch_size, env=env)
        return samples if self.algorithm is None else self.algorithm.handler_targets(samples)

    def __getstate__(self) -> dict:  # save_replay_buffer pickles the buffer, not the model
        state = self.__dict__.copy()
        state["algorithm"] = None
        return state


class HandlerSAC(_HandlerSettings, SAC):
    """SB3's SAC with ``handler`` (zero, ignore, underest, or a plug-in's) deciding the TD
    target at terminal transitions; every other argument is SAC's."""

    replay_buffer: HandlerReplayBuffer

    def __init__(self, policy, env, *, handler: str = "underest", lam: float = 0.5, value_bounds: bool = True,
                 truncation: str = "bootstrap", targets: str = "terminal", **kwargs: Any):  # fmt: skip
        _set_handler(self, handler, lam, value_bounds, truncation, targets)
        if kwargs.get("replay_buffer_class") not in (None, HandlerReplayBuffer):
            raise ValueError("HandlerSAC brings its own replay buffer (HandlerReplayBuffer)")
        kwargs["replay_buffer_class"] = HandlerReplayBuffer
        buffer_kwargs = dict(kwargs.pop("replay_buffer_kwargs", None) or {})
        buffer_kwargs["handle_timeout_termination"] = truncation == "bootstrap"
        if kwargs.get("optimize_memory_usage") and truncation == "bootstrap":
            raise ValueError("optimize_memory_usage needs truncation='terminal' (SB3 cannot bootstrap timeouts then)")
        super().__init__(policy, env, replay_buffer_kwargs=buffer_kwargs, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        self.replay_buffer.algorithm = self

    def load_replay_buffer(self, *args: Any, **kwargs: Any) -> None:
        super().load_replay_buffer(*args, **kwargs)
        self.replay_buffer.algorithm = self

    def _soft_value(self, obs: th.Tensor, alpha: th.Tensor) -> th.Tensor:
        actions, log_prob = self.actor.action_log_prob(obs)
        q = th.cat(self.critic_target(obs, actions), dim=1).min(dim=1).values
        return q - alpha * log_prob.reshape(-1)

    def handler_targets(self, samples):
        """``samples`` with each terminal transition's reward replaced by the handler's target
        (with ``targets="all"``: every transition's reward by its target, done set)."""
        if getattr(self, "targets", "terminal") == "all":
            return self._all_targets(samples)
        terminal = samples.dones.reshape(-1) > 0.5
        if not bool(terminal.any()):
            return samples
        # The values' sampled actions draw from a fork of torch's global generator: SB3's own
        # draws (its next actions, its policy's) stay what they would be without the handler.
        with th.no_grad(), th.random.fork_rng(devices=[]):
            alpha = th.exp(self.log_ent_coef.detach()) if self.log_ent_coef is not None else self.ent_coef_tensor
            alpha = alpha.reshape(-1)[0]
            next_value = self._soft_value(samples.next_observations[terminal], alpha)
            value = self._soft_value(samples.observations[terminal], alpha) if get_handler(self.handler).uses_value \
                else next_value  # fmt: skip
            reward = samples.rewards.reshape(-1)[terminal]
            bounds = self.replay_buffer.reward_range_seen.bounds(self.gamma) if self.value_bounds else None
            target = td_target(reward, value, next_value, th.ones_like(reward), gamma=self.gamma,
                               handler=self.handler, lam=self.lam, bounds=bounds)  # fmt: skip
            rewards = samples.rewards.clone()
            rewards[terminal.nonzero().reshape(-1), 0] = target.to(rewards.dtype)
        return samples._replace(rewards=rewards)

    def _all_targets(self, samples):
        with th.no_grad(), th.random.fork_rng(devices=[]):
            alpha = th.exp(self.log_ent_coef.detach()) if self.log_ent_coef is not None else self.ent_coef_tensor
            alpha = alpha.reshape(-1)[0]
            if self.ent_coef_optimizer is not None:
                # SAC.train draws the policy's actions at s for its temperature loss first, then
                # those at s' for its target: the same draws here, in that order.
                self.actor.action_log_prob(samples.observations)
            next_value = self._soft_value(samples.next_observations, alpha)
            value = self._soft_value(samples.observations, alpha) if get_handler(self.handler).uses_value \
                else next_value  # fmt: skip
            reward = samples.rewards.reshape(-1)
            bounds = self.replay_buffer.reward_range_seen.bounds(self.gamma) if self.value_bounds else None
            target = td_target(reward, value, next_value, samples.dones.reshape(-1), gamma=self.gamma,
                               handler=self.handler, lam=self.lam, bounds=bounds)  # fmt: skip
        return samples._replace(rewards=target.to(samples.rewards.dtype).reshape(-1, 1),
                                dones=th.ones_like(samples.dones))  # fmt: skip


class _TerminalTargets(BaseCallback):
    """HandlerPPO's hook: each env step, before SB3 stores it, the reward of a terminal step
    becomes the handler's target (and, with truncation='terminal', a time-limit end is one)."""

    def __init__(self, algorithm: HandlerPPO):
        super().__init__()
        self.algorithm = algorithm

    def _on_step(self) -> bool:
        a = self.algorithm
        rewards, dones, infos = self.locals["rewards"], self.locals["dones"], self.locals["infos"]
        for r in np.asarray(rewards, dtype=float).ravel():
            a.reward_range_seen.update(float(r))
        values = self.locals["values"].reshape(-1)
        for idx in np.flatnonzero(dones):
            info = infos[idx]
            if info.get("TimeLimit.truncated", False):
                if a.truncation == "bootstrap":
                    continue  # SB3 bootstraps it itself
                info["TimeLimit.truncated"] = False  # a termination: SB3 must not bootstrap it
            terminal_obs = info.get("terminal_observation")
            if terminal_obs is None:
                continue
            with th.no_grad():
                obs = obs_as_tensor(np.asarray(terminal_obs)[None], a.device)
                next_value = a.policy.predict_values(obs).reshape(-1).float()
                value = values[idx : idx + 1].float()
                reward = th.tensor([float(rewards[idx])])
                bounds = a.reward_range_seen.bounds(a.gamma) if a.value_bounds else None
                target = td_target(reward, value.cpu(), next_value.cpu(), th.ones(1), gamma=a.gamma,
                                   handler=a.handler, lam=a.lam, bounds=bounds)  # fmt: skip
            rewards[idx] = float(target[0])
        return True


class HandlerPPO(_HandlerSettings, PPO):
    """SB3's PPO with ``handler`` deciding the TD target at terminal transitions (through the
    one-step TD errors its GAE sums); every other argument is PPO's."""

    def __init__(self, policy, env, *, handler: str = "underest", lam: float = 0.5, value_bounds: bool = True,
                 truncation: str = "bootstrap", targets: str = "terminal", **kwargs: Any):  # fmt: skip
        _set_handler(self, handler, lam, value_bounds, truncation, targets)
        self.reward_range_seen = RewardRange()
        super().__init__(policy, env, **kwargs)

    def _setup_learn(self, total_timesteps, callback=None, *args: Any, **kwargs: Any):
        if callback is None:
            callbacks = []
        elif isinstance(callback, list):
            callbacks = list(callback)
        elif isinstance(callback, BaseCallback):
            callbacks = [callback]
        else:
            callbacks = [ConvertCallback(callback)]
        # The hook runs first, so that the user's callbacks see the rewards SB3 stores.
        return super()._setup_learn(total_timesteps, [_TerminalTargets(self), *callbacks], *args, **kwargs)
