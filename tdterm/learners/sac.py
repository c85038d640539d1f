"""A SAC-based learner with the terminal handler as its one plug-in point.

Soft Actor-Critic (Haarnoja et al., 2018) in its standard form: a tanh-Gaussian policy,
twin Q-networks with Polyak-averaged targets and an automatically tuned entropy
temperature. The state value the handler needs is V(s) = E_pi[min_i Q_i(s, a) - alpha log
pi(a|s)], estimated with one action sampled from the current policy and the target critics,
for s (only where the handler reads it) and s'. The paper used the author's SAC variant
with a truly-satisfied inequality constraint, which has no public code; this is plain SAC.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from torch import Tensor, nn

from ..handlers import get_handler, td_target
from .common import (
    MLP,
    PRECISIONS,
    NumpyMLP,
    ComputeCopy,
    EnsembleMLP,
    RewardRange,
    check_divergence,
    make_adam,
    numpy_rng_state,
    set_numpy_rng_state,
    tanh_log_det,
)

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


@dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters: one set of defaults for every task, handler and sign."""

    gamma: float = 0.99  # discount factor
    hidden: int = 256  # width of the two hidden layers of the actor and of each critic
    lr: float = 3e-4  # Adam step size for actor, critics and temperature
    batch_size: int = 256  # transitions per gradient step
    buffer_size: int = 1_000_000  # replay capacity (a ring: oldest transitions leave first)
    learning_starts: int = 5_000  # env steps of uniform random actions before any update
    updates_per_step: int = 1  # gradient steps per env step once learning has started
    tau: float = 0.005  # Polyak factor of the target critics
    init_alpha: float = 1.0  # initial entropy temperature
    target_entropy: Optional[float] = None  # None: -(action dimension)
    value_bounds: bool = True  # clamp V, V' and targets to the reward-derived range (README)
    precision: str = "fp32"  # "bf16": bf16 matrix products, fp32 weights and optimizer state
    divergence_factor: float = 100.0  # stop as diverged when |mean Q| exceeds this x the bounds


class TanhGaussianActor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.body = MLP([obs_dim, hidden, hidden, 2 * act_dim])
        self.act_dim = act_dim

    def forward(self, obs: Tensor, params: Optional[list[Tensor]] = None) -> tuple[Tensor, Tensor]:
        mean, log_std = self.body(obs, params).float().split(self.act_dim, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: Tensor, params: Optional[list[Tensor]] = None) -> tuple[Tensor, Tensor]:
        """A reparameterized action in (-1, 1) and its log-probability (fp32)."""
        mean, log_std = self(obs, params)
        std = log_std.exp()
        noise = torch.randn_like(mean)
        u = mean + std * noise
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - tanh_log_det(u).sum(-1)
        return torch.tanh(u), log_prob


class ReplayBuffer:
    """Preallocated ring storage; pages are only touched as transitions arrive."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity = capacity
        self.obs = torch.empty(capacity, obs_dim)
        self.next_obs = torch.empty(capacity, obs_dim)
        self.action = torch.empty(capacity, act_dim)
        self.reward = torch.empty(capacity)
        self.terminated = torch.empty(capacity)
        self.pos = 0
        self.size = 0

    def add(self, obs, action, reward, next_obs, terminated) -> None:
        i = self.pos
        self.obs[i] = torch.from_numpy(obs)
        self.next_obs[i] = torch.from_numpy(next_obs)
        self.action[i] = torch.from_numpy(action)
        self.reward[i] = reward
        self.terminated[i] = float(terminated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator):
        idx = torch.randint(0, self.size, (batch_size,), generator=generator)
        return (self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx],
                self.terminated[idx])

    def state_dict(self) -> dict:
        n = self.size
        return {"obs": self.obs[:n].clone(), "next_obs": self.next_obs[:n].clone(),
                "action": self.action[:n].clone(), "reward": self.reward[:n].clone(),
                "terminated": self.terminated[:n].clone(), "pos": self.pos, "size": n}

    def load_state_dict(self, state: dict) -> None:
        n = state["size"]
        for key in ("obs", "next_obs", "action", "reward", "terminated"):
            getattr(self, key)[:n] = state[key]
        self.pos, self.size = state["pos"], n


class SACLearner:
    algo = "sac"

    def __init__(self, obs_dim: int, act_dim: int, *, handler: str, lam: float, seed: int,
                 config: SACConfig = SACConfig(), capacity_hint: Optional[int] = None):
        if config.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {config.precision!r}; known: {', '.join(PRECISIONS)}")
        self.config = c = config
        self.handler = handler
        self.uses_value = get_handler(handler).uses_value
        self.lam = lam
        self.act_dim = act_dim
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.actor = TanhGaussianActor(obs_dim, act_dim, c.hidden)
        self.critic = EnsembleMLP(2, [obs_dim + act_dim, c.hidden, c.hidden, 1])
        self.critic_target = EnsembleMLP(2, [obs_dim + act_dim, c.hidden, c.hidden, 1])
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(c.init_alpha), requires_grad=True)
        self.target_entropy = -float(act_dim) if c.target_entropy is None else c.target_entropy
        self.actor_opt = make_adam(self.actor.parameters(), c.lr)
        self.critic_opt = make_adam(self.critic.parameters(), c.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=c.lr)
        capacity = c.buffer_size if capacity_hint is None else max(1, min(c.buffer_size, capacity_hint))
        self.buffer = ReplayBuffer(capacity, obs_dim, act_dim)
        self.rewards = RewardRange()
        self.env_steps = 0
        self.updates = 0
        # What the updates compute with: the fp32 parameters, or bf16 copies of them.
        self._actor_np = NumpyMLP(self.actor.body, "relu")
        self.actor_c = ComputeCopy(self.actor, c.precision)
        self.critic_c = ComputeCopy(self.critic, c.precision)
        self.target_c = ComputeCopy(self.critic_target, c.precision)
        self._last_loss = torch.zeros(())
        self._last_q = torch.zeros(())

    # -- acting --------------------------------------------------------------------------
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        if not deterministic and self.env_steps < self.config.learning_starts:
            return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)
        mean, log_std = np.split(self._actor_np(obs), 2)
        if deterministic:
            return np.tanh(mean)
        std = np.exp(np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX))
        return np.tanh(mean + std * self.rng.standard_normal(self.act_dim).astype(np.float32))

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        self.buffer.add(obs, action, reward, next_obs, terminated)
        self.rewards.update(reward)
        self.env_steps += 1
        if self.env_steps >= self.config.learning_starts:
            for _ in range(self.config.updates_per_step):
                self.update()

    # -- learning ------------------------------------------------------------------------
    def bounds(self) -> tuple[float, float]:
        return self.rewards.bounds(self.config.gamma)

    def update(self) -> None:
        c = self.config
        actor_c, critic_c, target_c = self.actor_c, self.critic_c, self.target_c
        obs, action, reward, next_obs, terminated = self.buffer.sample(c.batch_size, self.generator)
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            # One actor pass and one target-critic pass serve V(s) and V(s') together.
            states = torch.cat([obs, next_obs]) if self.uses_value else next_obs
            sampled, log_prob = self.actor.sample(actor_c.cast(states), actor_c.params)
            q_target = self.critic_target(target_c.cast(torch.cat([states, sampled], -1)), target_c.params)
            soft_value = q_target.float().amin(0).squeeze(-1) - alpha * log_prob
            if self.uses_value:
                value, next_value = soft_value.split(c.batch_size)
            else:
                value, next_value = soft_value, soft_value
        target = td_target(reward, value, next_value, terminated, gamma=c.gamma,
                           handler=self.handler, lam=self.lam,
                           bounds=self.bounds() if c.value_bounds else None)

        obs_in = critic_c.cast(obs)
        q = self.critic(torch.cat([obs_in, critic_c.cast(action)], -1), critic_c.params).float().squeeze(-1)
        critic_loss = 0.5 * (q - target).pow(2).mean(-1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_c.grads_to_master()
        self.critic_opt.step()
        critic_c.refresh()

        critic_c.requires_grad_(False)
        new_action, log_prob = self.actor.sample(actor_c.cast(obs), actor_c.params)
        q_new = self.critic(torch.cat([obs_in, critic_c.cast(new_action)], -1), critic_c.params)
        actor_loss = (alpha * log_prob - q_new.float().amin(0).squeeze(-1)).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_c.grads_to_master()
        self.actor_opt.step()
        actor_c.refresh()
        critic_c.requires_grad_(True)

        alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()

        with torch.no_grad():
            torch._foreach_lerp_(target_c.master, critic_c.master, c.tau)
        target_c.refresh()
        self._last_loss = critic_loss.detach() + actor_loss.detach()
        self._last_q = q.detach().mean()
        self.updates += 1

    def check_divergence(self) -> None:
        if self.updates == 0:
            return
        c = self.config
        check_divergence("sac", float(self._last_loss), float(self._last_q), self.bounds(),
                         c.divergence_factor, c.gamma)

    def diagnostics(self) -> dict:
        return {"q_mean": float(self._last_q), "loss": float(self._last_loss),
                "alpha": float(self.log_alpha.exp()), "updates": self.updates}

    # -- checkpoints ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(), "buffer": self.buffer.state_dict(),
            "rewards": self.rewards.state_dict(), "env_steps": self.env_steps,
            "updates": self.updates, "rng": numpy_rng_state(self.rng),
            "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.buffer.load_state_dict(state["buffer"])
        self.rewards.load_state_dict(state["rewards"])
        self.env_steps, self.updates = state["env_steps"], state["updates"]
        set_numpy_rng_state(self.rng, state["rng"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        for copy in (self.actor_c, self.critic_c, self.target_c):
            copy.refresh()
