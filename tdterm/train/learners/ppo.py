"""A PPO-based learner with the terminal handler as its one plug-in point.

Proximal Policy Optimization (Schulman et al., 2017) with the clipped surrogate objective.
Advantages are generalized advantage estimates (GAE) built from one-step TD errors
delta = y - V(s), where every TD target y comes from :func:`tdterm.core.handlers.td_target`, so
the terminal handler decides what an episode end is worth; the value network is regressed
on the same targets (GAE returns). The paper used the author's PPO variant (policy gradient
weighted by the TD error with reward bonuses and gain scheduling), which has no public code;
this is standard PPO, with the field's optional observation normalization and reward scaling
(:mod:`.normalize`; off by default).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, cast

import numpy as np
import torch
from torch import Tensor, nn

from tdterm.core.handlers import TargetStats, td_target
from tdterm.core.hyperparameters import PPOConfig, check_config
from tdterm.train.learners.base import SeedsInTurn
from tdterm.train.learners.common import (
    RewardRange,
    check_divergence,
    gaussian_log_prob,
    numpy_rng_state,
    set_numpy_rng_state,
)
from tdterm.train.learners.normalize import ObservationNormalizer, RewardScaler
from tdterm.train.learners.stacked import MemberAdam, StackedMLP
from tdterm.train.policy import policy_bytes


def _orthogonal(net: StackedMLP, out_gains: tuple[float, ...], generator: torch.Generator) -> None:
    """Orthogonal weights (gain sqrt 2 in the hidden layers, ``out_gains[row]`` in the last),
    zero biases: the initialisation of Stable-Baselines3's PPO."""
    weights = net.master[0::2]
    with torch.no_grad():
        for j, block in enumerate(weights):
            for row in range(net.rows):
                gain = out_gains[row] if j == len(weights) - 1 else math.sqrt(2)
                w = torch.empty(block.shape[2], block.shape[1])  # (out, in), as nn.Linear holds it
                nn.init.orthogonal_(w, gain, generator=generator)
                block[row].copy_(w.t())
        for bias in net.master[1::2]:
            bias.zero_()
    net.refresh()


class RolloutTensors(NamedTuple):
    """A rollout's columns as tensors (views of its arrays), one field each."""

    obs: Tensor
    next_obs: Tensor
    action: Tensor
    log_prob: Tensor
    reward: Tensor
    terminated: Tensor
    done: Tensor  # the episode ended here (terminated or truncated)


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

    def tensors(self) -> RolloutTensors:
        return RolloutTensors(*(torch.from_numpy(getattr(self, k)) for k in self.KEYS))

    def state_dict(self) -> dict:
        n = self.size
        # Tensors, not NumPy arrays: checkpoints load with weights_only=True.
        return {"size": n, **{k: torch.from_numpy(getattr(self, k)[:n].copy()) for k in self.KEYS}}

    def load_state_dict(self, state: dict) -> None:
        n = state["size"]
        for k in self.KEYS:
            getattr(self, k)[:n] = state[k].numpy() if isinstance(state[k], Tensor) else np.asarray(state[k])
        self.size = n


class PPOLearner:
    """PPO for one seed. The policy and the value network have one shape (the value's one
    output padded to the action width) and run as one stacked network: each layer of both is
    one batched matrix product, and one Adam step and one gradient-norm clip cover both."""

    algo = "ppo"

    def __init__(
        self, obs_dim: int, act_dim: int, *, handler: str, lam: float, seed: int, config: PPOConfig = PPOConfig()
    ):
        check_config(config)  # every field in its range (a learner built without learner_config too)
        self.config = c = config
        self.handler = handler
        self.lam = lam
        self.act_dim = act_dim
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed + 1)
        init = torch.Generator().manual_seed(seed)
        # Row 0 the policy mean, row 1 the value (its output in column 0; the padding columns
        # start at zero and get no gradient, so they stay zero).
        self.net = StackedMLP(
            1, 2, [obs_dim, c.hidden, c.hidden, act_dim], generators=[init], precision=c.precision, activation="tanh"
        )
        _orthogonal(self.net, (0.01, 1.0), init)
        with torch.no_grad():
            self.net.master[-2][1, :, 1:] = 0.0
        self.net.refresh()
        self.log_std = torch.full((1, act_dim), c.init_log_std, requires_grad=True)
        self.log_std_grad = torch.zeros(1, act_dim)
        self.opt = MemberAdam([self.net], 1, c.lr, c.adam_eps, extra=[(self.log_std, self.log_std_grad)])
        self._policy_np = self.net.numpy_layers(0)
        self._layers_np = self.net.numpy_layers()  # (2, in, out) / (2, 1, out) views
        self._grads_np = list(zip(*[iter([g.numpy() for g in cast(list, self.net.grads)])] * 2))
        self._log_std_np = self.log_std.detach().numpy()[0]
        self._log_std_grad_np = self.log_std_grad.numpy()[0]
        self.rollout = Rollout(c.n_steps, obs_dim, act_dim)
        # The learner's observations and rewards (README: normalization); None: the env's.
        self.obs_norm = ObservationNormalizer(obs_dim, c.obs_clip) if c.normalize_obs else None
        self.reward_scale = RewardScaler(c.gamma, c.reward_clip) if c.normalize_reward else None
        self._pending_obs: np.ndarray | None = None  # the normalized observation acted on
        self.rewards = RewardRange()  # of the reward as the learner sees it (scaled, if it is)
        self.env_steps = 0
        self.updates = 0
        self._pending: tuple[np.ndarray, float] | None = None
        self._last_loss = 0.0
        self._last_value = 0.0
        self.record_diagnostics = True
        self._diag_sum: dict = {}  # sums over the updates since the last episode ended
        self._diag_updates = 0
        self._diag_last: dict = {}

    def _policy_mean(self, obs: np.ndarray) -> np.ndarray:
        return self.net.numpy_forward(self._policy_np, obs)[0]

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        if self.obs_norm is not None:
            if not deterministic:  # training: the statistics take in each observation acted on
                self.obs_norm.stats.update(obs)
            obs = self._pending_obs = self.obs_norm(obs)
        mean = self._policy_mean(obs)
        if deterministic:
            return np.minimum(np.maximum(mean, -1.0), 1.0)
        noise = self.rng.standard_normal(mean.shape).astype(np.float32)
        action = mean + np.exp(self._log_std_np) * noise
        # log N(action; mean, std) with z = noise. Summed per dimension before the constant,
        # unlike gaussian_log_prob: the same value to rounding, and this rounding is what every
        # stored rollout (and so every PPO result) was computed with.
        log_prob = float((-0.5 * noise * noise - self._log_std_np).sum() - 0.5 * math.log(2 * math.pi) * mean.size)
        self._pending = (action, log_prob)
        # The env sees the clipped action; the rollout keeps the sampled one for the ratio.
        return np.minimum(np.maximum(action, -1.0), 1.0)

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        assert self._pending is not None, "observe() must follow act()"
        sampled, log_prob = self._pending
        self._pending = None
        r, i = self.rollout, self.rollout.size
        if self.obs_norm is not None:
            obs, next_obs = self._pending_obs, self.obs_norm(next_obs)
        if self.reward_scale is not None:
            reward = self.reward_scale(reward, terminated or truncated)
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
        with torch.no_grad():
            states = torch.cat([r.obs, r.next_obs]).unsqueeze(0)
            values = self.net(states, rows=slice(1, 2))[0, :, 0].float()
        value, next_value = values.split(n)
        stats: TargetStats | None = {} if self.record_diagnostics else None
        target = td_target(
            r.reward,
            value,
            next_value,
            r.terminated,
            gamma=c.gamma,
            handler=self.handler,
            lam=self.lam,
            bounds=bounds,
            stats=stats,
        )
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
        # Everything a minibatch reads, in one table: one gather per minibatch.
        table = torch.cat([r.obs, r.action, r.log_prob[:, None], advantage[:, None], returns[:, None]], 1).numpy()
        # fp32: forward and backward by hand in NumPy (measured: ~160 us a minibatch, against
        # ~780 us for ~150 small operations through autograd); bf16 needs torch; engine
        # "autograd" takes the loss as written (_autograd_gradient) in fp32 too.
        autograd = self.net.bf16 or c.engine == "autograd"
        gradient = self._autograd_gradient if autograd else self._numpy_gradient
        flat_grad, log_std_grad = cast(Tensor, self.net.grad).numpy(), self._log_std_grad_np
        loss_sum, batches = 0.0, 0
        parts = np.zeros(2)  # the policy and value losses, summed over minibatches
        for _ in range(c.epochs):
            order = torch.randperm(n, generator=self.generator).numpy()
            for start in range(0, n, c.minibatch_size):
                loss_sum += gradient(table[order[start : start + c.minibatch_size]], parts)
                # The global gradient-norm clip of both networks and log_std, as one.
                norm = math.sqrt(float(flat_grad @ flat_grad) + float(log_std_grad @ log_std_grad))
                scale = c.max_grad_norm / (norm + 1e-6)
                if scale < 1.0:
                    flat_grad *= scale
                    log_std_grad *= scale
                self.opt.step([True])
                self.net.refresh()
                batches += 1
        self._last_loss = loss_sum / max(batches, 1)
        self._last_value = float(value.mean())
        self.updates += 1
        if stats is not None:
            row = {
                "v_mean": self._last_value,
                "policy_loss": float(parts[0]) / max(batches, 1),
                "value_loss": float(parts[1]) / max(batches, 1),
                "std": float(self.log_std.detach().exp().mean()),
                **{k: float(stats[k]) for k in ("v_clamped", "next_v_clamped", "target_clamped")},
                "gap_sum": float(stats["gap_sum"]),
                "terminals": float(stats["terminals"]),
            }
            for key, v in row.items():
                self._diag_sum[key] = self._diag_sum.get(key, 0.0) + v
            gap_max = float(stats["gap_max"])
            self._diag_sum["gap_max"] = max(self._diag_sum.get("gap_max", -math.inf), gap_max)
            self._diag_updates += 1

    def episode_diagnostics(self) -> dict:
        """The diagnostics of the updates since the previous call (an episode's; usually none or
        one, a rollout being longer than most episodes): the mean V(s) of the rollout, the
        policy and value losses, the policy's std, the fractions the value bounds clamped, and
        the mean and largest terminal gap r + gamma V(s') - y (None without terminal
        transitions). An episode without an update repeats the previous values."""
        k = self._diag_updates
        if k == 0:
            return dict(self._diag_last)
        sums = dict(self._diag_sum)
        terminals, gap, gap_max = sums.pop("terminals"), sums.pop("gap_sum"), sums.pop("gap_max")
        out = {name: v / k for name, v in sums.items()}
        out["u_mean"] = gap / terminals if terminals else None
        out["u_max"] = gap_max if terminals else None
        self._diag_sum, self._diag_updates, self._diag_last = {}, 0, out
        return dict(out)

    def _split(self, mb: np.ndarray):
        """A minibatch's columns: obs, action, old log-prob, (normalized) advantage, return."""
        obs_dim, act_dim = mb.shape[1] - self.act_dim - 3, self.act_dim
        adv = mb[:, -2]
        if self.config.normalize_advantage and len(mb) > 1:
            adv = (adv - adv.mean()) / (adv.std(ddof=1) + 1e-8)
        return mb[:, :obs_dim], mb[:, obs_dim : obs_dim + act_dim], mb[:, -3], adv, mb[:, -1]

    def _numpy_gradient(self, mb: np.ndarray, parts: np.ndarray) -> float:
        """The PPO loss of one minibatch, its gradient written to ``net.grad`` and
        ``log_std_grad``: both tanh networks forward and backward by hand (fp32). The policy
        and value losses are added to ``parts``."""
        c = self.config
        obs, action, old_log_prob, adv, ret = self._split(mb)
        batch = len(mb)
        cache: list = []
        out = self.net.numpy_forward(self._layers_np, obs, cache=cache)  # row 0 the policy, row 1 the value
        mean, v = out[0], out[1, :, 0]
        log_std = self._log_std_np
        inv_std = np.exp(-log_std)
        z = (action - mean) * inv_std
        log_prob = gaussian_log_prob(z, log_std)
        ratio = np.exp(log_prob - old_log_prob)
        unclipped, clipped = ratio * adv, np.clip(ratio, 1 - c.clip_range, 1 + c.clip_range) * adv
        err = ret - v
        policy_loss, value_loss = -np.minimum(unclipped, clipped).mean(), (err * err).mean()
        loss = policy_loss + c.vf_coef * value_loss
        parts += (policy_loss, value_loss)
        # d loss / d log_prob: through the unclipped term where it is the smaller (at a tie the
        # ratio lies inside the clip range, where the clipped term has the same gradient).
        g_log_prob = np.where(unclipped <= clipped, ratio * adv * (-1.0 / batch), 0.0)
        g_out = np.zeros_like(out)
        g_z = g_log_prob[:, None] * z
        g_out[0] = g_z * inv_std
        g_out[1, :, 0] = err * (-2.0 * c.vf_coef / batch)
        g_log_std = (g_z * z).sum(0) - g_log_prob.sum()
        if c.ent_coef:
            g_log_std -= c.ent_coef
            loss -= c.ent_coef * float((0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum())
        self._log_std_grad_np[:] = g_log_std
        self.net.numpy_backward(self._layers_np, cache, g_out, self._grads_np)
        return float(loss)

    def _autograd_gradient(self, mb: np.ndarray, parts: np.ndarray) -> float:
        """PPO's loss as written, its gradient through torch's autograd: the readable
        specification of the update (engine "autograd", and bf16's path), which
        :meth:`_numpy_gradient` computes by hand. To try a variant of the loss, change it here
        and train with ``--set engine=autograd``; tests/test_gradients.py then says whether the
        fast path still agrees."""
        c = self.config
        obs, action, old_log_prob, adv, ret = (torch.from_numpy(np.ascontiguousarray(x)) for x in self._split(mb))
        log_std = self.log_std
        out = self.net(obs.unsqueeze(0).expand(2, -1, -1)).float()
        mean, v = out[0], out[1, :, 0]
        z = (action - mean) * (-log_std).exp()
        log_prob = gaussian_log_prob(z, log_std)
        ratio = (log_prob - old_log_prob).exp()
        policy_loss = -torch.min(ratio * adv, ratio.clamp(1 - c.clip_range, 1 + c.clip_range) * adv).mean()
        value_loss = (ret - v).pow(2).mean()
        loss = policy_loss + c.vf_coef * value_loss
        parts += (float(policy_loss.detach()), float(value_loss.detach()))
        if c.ent_coef:
            loss = loss - c.ent_coef * (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum()
        loss.backward()
        self.net.collect_grads()
        self.log_std_grad.copy_(cast(Tensor, log_std.grad))
        log_std.grad = None
        return float(loss.detach())

    def check_divergence(self) -> None:
        if self.updates == 0:
            return
        c = self.config
        check_divergence("ppo", self._last_loss, self._last_value, self.bounds(), c.divergence_factor, c.gamma)

    def policy(self, env, config: dict) -> bytes:
        """The final policy as a policy file (:mod:`tdterm.train.policy`): the mean network's row."""

        return policy_bytes(
            algorithm="ppo",
            config=config,
            layers=[block[0] for block in self.net.master],
            activation=self.net.activation,
            head="clip",
            env=env,
            log_std=self.log_std.detach(),
            obs_norm=None if self.obs_norm is None else self.obs_norm.policy_state(),
        )

    def state_dict(self) -> dict:
        return {
            "net": self.net.member_state(0),
            "log_std": self.log_std.detach().clone(),
            "opt": self.opt.member_state(0),
            "rollout": self.rollout.state_dict(),
            "rewards": self.rewards.state_dict(),
            "env_steps": self.env_steps,
            "updates": self.updates,
            "last": (float(self._last_loss), float(self._last_value)),
            "rng": numpy_rng_state(self.rng),
            "generator": self.generator.get_state(),
            "diagnostics": {"sum": dict(self._diag_sum), "updates": self._diag_updates, "last": dict(self._diag_last)},
            **({"obs_norm": self.obs_norm.stats.state_dict()} if self.obs_norm is not None else {}),
            **({"reward_scale": self.reward_scale.state_dict()} if self.reward_scale is not None else {}),
        }

    def load_state_dict(self, state: dict) -> None:
        self.net.load_member(0, state["net"])
        with torch.no_grad():
            self.log_std.copy_(state["log_std"])
        self.opt.load_member(0, state["opt"])
        self.rollout.load_state_dict(state["rollout"])
        self.rewards.load_state_dict(state["rewards"])
        self.env_steps, self.updates = state["env_steps"], state["updates"]
        self._last_loss, self._last_value = state["last"]
        set_numpy_rng_state(self.rng, state["rng"])
        self.generator.set_state(state["generator"])
        diag = state.get("diagnostics")  # absent from checkpoints written before diagnostics
        if diag is not None:
            self._diag_sum, self._diag_updates, self._diag_last = dict(diag["sum"]), diag["updates"], dict(diag["last"])
        if self.obs_norm is not None:
            self.obs_norm.stats.load_state_dict(state["obs_norm"])
        if self.reward_scale is not None:
            self.reward_scale.load_state_dict(state["reward_scale"])


def make_members(
    obs_dim: int,
    act_dim: int,
    *,
    handler: str | Sequence[str],
    lam: float | Sequence[float],
    seeds: Sequence[int],
    config: PPOConfig,
    budget_steps: int,
) -> SeedsInTurn:
    """PPO's :class:`~tdterm.train.learners.base.LearnerFactory`: one learner per member, taking
    turns (a rollout holds ``n_steps`` whatever the budget)."""
    n = len(seeds)
    handlers = [handler] * n if isinstance(handler, str) else list(handler)
    lams = [lam] * n if isinstance(lam, (int, float)) else list(lam)
    learners = [
        PPOLearner(obs_dim, act_dim, handler=h, lam=lm, seed=s, config=config)
        for h, lm, s in zip(handlers, lams, seeds)
    ]
    return SeedsInTurn(learners, act_dim)
