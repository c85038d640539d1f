"""A PPO-based learner with the terminal handler as its one plug-in point.

Proximal Policy Optimization (Schulman et al., 2017) with the clipped surrogate objective.
Advantages are generalized advantage estimates (GAE) built from one-step TD errors
delta = y - V(s), where every TD target y comes from :func:`tdterm.handlers.td_target`, so
the terminal handler decides what an episode end is worth; the value network is regressed
on the same targets (GAE returns). The paper used the author's PPO variant (policy gradient
weighted by the TD error with reward bonuses and gain scheduling), which has no public code;
this is standard PPO.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from torch import Tensor, nn

from ..handlers import td_target
from .common import (
    PRECISIONS,
    NumpyMLP,
    RewardRange,
    autocast,
    check_divergence,
    make_adam,
    mlp,
    numpy_rng_state,
    set_numpy_rng_state,
)


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters: one set of defaults for every task, handler and sign."""

    gamma: float = 0.99  # discount factor
    gae_lambda: float = 0.95  # GAE's trace decay
    hidden: int = 64  # width of the two tanh hidden layers of the policy and the value net
    n_steps: int = 2048  # env steps per rollout (one update per rollout)
    epochs: int = 10  # passes over each rollout
    minibatch_size: int = 64  # transitions per gradient step
    lr: float = 3e-4  # Adam step size
    adam_eps: float = 1e-5  # Adam's epsilon (Stable-Baselines3's PPO value)
    clip_range: float = 0.2  # PPO's ratio clip
    ent_coef: float = 0.0  # entropy bonus weight
    vf_coef: float = 0.5  # value loss weight
    max_grad_norm: float = 0.5  # global gradient-norm clip
    init_log_std: float = 0.0  # initial log standard deviation of the Gaussian policy
    normalize_advantage: bool = True  # per minibatch
    value_bounds: bool = True  # clamp V, V' and targets to the reward-derived range (README)
    precision: str = "fp32"  # "bf16": bf16 matrix products, fp32 weights and optimizer state
    divergence_factor: float = 100.0  # stop as diverged when |mean V| exceeds this x the bounds


def _orthogonal(module: nn.Sequential, out_gain: float) -> nn.Sequential:
    linears = [m for m in module if isinstance(m, nn.Linear)]
    for i, layer in enumerate(linears):
        nn.init.orthogonal_(layer.weight, out_gain if i == len(linears) - 1 else math.sqrt(2))
        nn.init.zeros_(layer.bias)
    return module


class Rollout:
    """The transitions of one rollout, preallocated (NumPy: one item store costs little)."""

    KEYS = ("obs", "next_obs", "action", "log_prob", "reward", "terminated", "done")

    def __init__(self, n: int, obs_dim: int, act_dim: int):
        self.n = n
        self.obs = np.empty((n, obs_dim), np.float32)
        self.next_obs = np.empty((n, obs_dim), np.float32)
        self.action = np.empty((n, act_dim), np.float32)
        self.log_prob = np.empty(n, np.float32)
        self.reward = np.empty(n, np.float32)
        self.terminated = np.empty(n, np.float32)
        self.done = np.empty(n, np.float32)  # the episode ended here (terminated or truncated)
        self.size = 0

    def tensors(self) -> dict[str, Tensor]:
        return {k: torch.from_numpy(getattr(self, k)) for k in self.KEYS}

    def state_dict(self) -> dict:
        n = self.size
        return {"size": n, **{k: getattr(self, k)[:n].copy() for k in self.KEYS}}

    def load_state_dict(self, state: dict) -> None:
        n = state["size"]
        for k in self.KEYS:
            getattr(self, k)[:n] = np.asarray(state[k])
        self.size = n


class PPOLearner:
    algo = "ppo"

    def __init__(self, obs_dim: int, act_dim: int, *, handler: str, lam: float, seed: int,
                 config: PPOConfig = PPOConfig(), capacity_hint: Optional[int] = None):
        if config.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {config.precision!r}; known: {', '.join(PRECISIONS)}")
        self.config = c = config
        self.handler = handler
        self.lam = lam
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.policy = _orthogonal(mlp([obs_dim, c.hidden, c.hidden, act_dim], nn.Tanh), 0.01)
        self.value = _orthogonal(mlp([obs_dim, c.hidden, c.hidden, 1], nn.Tanh), 1.0)
        self.log_std = nn.Parameter(torch.full((act_dim,), c.init_log_std))
        self.params = [*self.policy.parameters(), *self.value.parameters(), self.log_std]
        self._policy_np = NumpyMLP(self.policy, "tanh")
        self._log_std_np = self.log_std.detach().numpy()
        self.opt = make_adam(self.params, c.lr, c.adam_eps)
        self.rollout = Rollout(c.n_steps, obs_dim, act_dim)
        self.rewards = RewardRange()
        self.env_steps = 0
        self.updates = 0
        self._pending: Optional[tuple[Tensor, Tensor]] = None
        self._last_loss = 0.0
        self._last_value = 0.0

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        mean = self._policy_np(obs)
        if deterministic:
            return np.clip(mean, -1.0, 1.0)
        noise = self.rng.standard_normal(mean.shape).astype(np.float32)
        action = mean + np.exp(self._log_std_np) * noise
        log_prob = float((-0.5 * noise * noise - self._log_std_np).sum() - 0.5 * math.log(2 * math.pi) * mean.size)
        self._pending = (action, log_prob)
        # The env sees the clipped action; the rollout keeps the sampled one for the ratio.
        return np.clip(action, -1.0, 1.0)

    def _log_prob(self, mean: Tensor, action: Tensor) -> Tensor:
        return (-0.5 * ((action - mean) / self.log_std.exp()).pow(2) - self.log_std
                - 0.5 * math.log(2 * math.pi)).sum(-1)

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        assert self._pending is not None, "observe() must follow act()"
        sampled, log_prob = self._pending
        self._pending = None
        r, i = self.rollout, self.rollout.size
        r.obs[i] = obs
        r.next_obs[i] = next_obs
        r.action[i] = sampled
        r.log_prob[i] = log_prob
        r.reward[i] = reward
        r.terminated[i] = float(terminated)
        r.done[i] = float(terminated or truncated)
        r.size += 1
        self.rewards.update(reward)
        self.env_steps += 1
        if r.size == r.n:
            self.update()
            r.size = 0

    def bounds(self) -> tuple[float, float]:
        return self.rewards.bounds(self.config.gamma)

    def update(self) -> None:
        c = self.config
        r = self.rollout.tensors()
        n = self.rollout.n
        bounds = self.bounds() if c.value_bounds else None
        with torch.no_grad(), autocast(c.precision):
            values = self.value(torch.cat([r["obs"], r["next_obs"]])).float().squeeze(-1)
        value, next_value = values.split(n)
        target = td_target(r["reward"], value, next_value, r["terminated"], gamma=c.gamma,
                           handler=self.handler, lam=self.lam, bounds=bounds)
        delta = (target - value).tolist()
        not_done = (1.0 - self.rollout.done).tolist()
        advantages = [0.0] * n
        running = 0.0
        for t in range(n - 1, -1, -1):
            running = delta[t] + c.gamma * c.gae_lambda * not_done[t] * running
            advantages[t] = running
        advantage = torch.tensor(advantages)
        returns = advantage + value
        if bounds is not None:
            returns = returns.clamp(*bounds)

        loss_sum, batches = 0.0, 0
        for _ in range(c.epochs):
            order = torch.randperm(n, generator=self.generator)
            for start in range(0, n, c.minibatch_size):
                idx = order[start:start + c.minibatch_size]
                adv = advantage[idx]
                if c.normalize_advantage and len(idx) > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                with autocast(c.precision):
                    mean = self.policy(r["obs"][idx]).float()
                    v = self.value(r["obs"][idx]).float().squeeze(-1)
                log_prob = self._log_prob(mean, r["action"][idx])
                ratio = (log_prob - r["log_prob"][idx]).exp()
                policy_loss = -torch.min(ratio * adv,
                                         ratio.clamp(1 - c.clip_range, 1 + c.clip_range) * adv).mean()
                value_loss = (returns[idx] - v).pow(2).mean()
                entropy = (0.5 + 0.5 * math.log(2 * math.pi) + self.log_std).sum()
                loss = policy_loss + c.vf_coef * value_loss - c.ent_coef * entropy
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.params, c.max_grad_norm)
                self.opt.step()
                loss_sum += loss.detach()
                batches += 1
        self._last_loss = float(loss_sum) / max(batches, 1)
        self._last_value = float(value.mean())
        self.updates += 1

    def check_divergence(self) -> None:
        if self.updates == 0:
            return
        c = self.config
        check_divergence("ppo", self._last_loss, self._last_value, self.bounds(),
                         c.divergence_factor, c.gamma)

    def diagnostics(self) -> dict:
        return {"v_mean": self._last_value, "loss": self._last_loss, "updates": self.updates,
                "std": self.log_std.detach().exp().tolist()}

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(), "value": self.value.state_dict(),
            "log_std": self.log_std.detach().clone(), "opt": self.opt.state_dict(),
            "rollout": self.rollout.state_dict(), "rewards": self.rewards.state_dict(),
            "env_steps": self.env_steps, "updates": self.updates,
            "last": (self._last_loss, self._last_value),
            "rng": numpy_rng_state(self.rng), "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.value.load_state_dict(state["value"])
        with torch.no_grad():
            self.log_std.copy_(state["log_std"])
        self.opt.load_state_dict(state["opt"])
        self.rollout.load_state_dict(state["rollout"])
        self.rewards.load_state_dict(state["rewards"])
        self.env_steps, self.updates = state["env_steps"], state["updates"]
        self._last_loss, self._last_value = state["last"]
        set_numpy_rng_state(self.rng, state["rng"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
