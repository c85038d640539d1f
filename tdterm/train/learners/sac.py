"""A SAC-based learner with the terminal handler as its one plug-in point.

Soft Actor-Critic (Haarnoja et al., 2018) in its standard form: a tanh-Gaussian policy,
twin Q-networks with Polyak-averaged targets and an automatically tuned entropy
temperature. The state value the handler needs is V(s) = E_pi[min_i Q_i(s, a) - alpha log
pi(a|s)], estimated with one action sampled from the current policy and the target critics,
for s (only where the handler reads it) and s'. The paper used the author's SAC variant
with a truly-satisfied inequality constraint, which has no public code; this is plain SAC.

One learner trains one or several seeds ("members") of one grid cell at once: their
networks are stacked (:mod:`.stacked`) so that one batched matrix product serves every
seed, while each seed keeps its own replay buffer, random streams, Adam state, reward range
and schedule -- a seed's numbers do not depend on which other seeds share its process.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, cast

import numpy as np
import torch
from torch import Tensor

from tdterm.core.handlers import TargetStats, get_handler, td_target
from tdterm.core.hyperparameters import SACConfig, check_config
from tdterm.train.learners.base import Reordered, Transitions
from tdterm.train.learners.common import (
    RewardRange,
    check_divergence,
    member_exp,
    numpy_rng_state,
    set_numpy_rng_state,
    squashed_gaussian,
)
from tdterm.train.learners.stacked import MemberAdam, StackedMLP
from tdterm.train.policy import LOG_STD_MAX, LOG_STD_MIN, policy_bytes  # the clamp a saved policy applies too


class StackedReplay:
    """Each member's preallocated ring of transitions, rows (obs, action, reward, next_obs,
    terminated) in one (members, capacity, width) tensor; pages are touched as rows arrive."""

    def __init__(self, members: int, capacity: int, obs_dim: int, act_dim: int):
        self.members, self.capacity = members, capacity
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.width = 2 * obs_dim + act_dim + 2
        self.data = torch.empty(members, capacity, self.width)
        self.data[:, 0] = 0.0  # what a member with no transitions yet "samples" (masked out)
        self.flat = self.data.view(members * capacity, self.width)
        self.pos = np.zeros(members, np.int64)
        self.size = np.zeros(members, np.int64)
        self._offsets = torch.arange(members).unsqueeze(1) * capacity

    def add(self, members: np.ndarray, rows: np.ndarray) -> None:
        """rows: (len(members), width) for the members that stepped."""
        pos = self.pos[members]
        self.data[torch.from_numpy(members), torch.from_numpy(pos)] = torch.from_numpy(rows)
        self.pos[members] = (pos + 1) % self.capacity
        self.size[members] = np.minimum(self.size[members] + 1, self.capacity)

    def sample(
        self, batch_size: int, generators: Sequence[torch.Generator], mask: Sequence[bool] | np.ndarray
    ) -> Batch:
        zeros = torch.zeros(batch_size, dtype=torch.int64)
        idx = torch.stack(
            [
                torch.randint(0, int(self.size[m]), (batch_size,), generator=g) if on else zeros
                for m, (g, on) in enumerate(zip(generators, mask))
            ]
        )
        batch = self.flat.index_select(0, (idx + self._offsets).view(-1)).view(self.members, batch_size, -1)
        o, a = self.obs_dim, self.act_dim
        return Batch(
            batch[..., :o],
            batch[..., o : o + a],
            batch[..., o + a],
            batch[..., o + a + 1 : 2 * o + a + 1],
            batch[..., -1],
        )

    def member_state(self, m: int) -> dict:
        n = int(self.size[m])
        return {"data": self.data[m, :n].clone(), "pos": int(self.pos[m]), "size": n}

    def load_member(self, m: int, state: dict) -> None:
        n = state["size"]
        if n > self.capacity:
            raise ValueError(f"checkpoint holds {n} transitions, more than this buffer's {self.capacity}")
        self.data[m, :n] = state["data"]
        self.pos[m], self.size[m] = state["pos"], n


class Batch(NamedTuple):
    """Sampled transitions: (members, batch, ...) tensors."""

    obs: Tensor
    action: Tensor
    reward: Tensor
    next_obs: Tensor
    terminated: Tensor


# What an update adds to each member's diagnostics (episode_diagnostics): means of the first
# seven, sums of the terminal gaps and their count.
_SUMMED = (
    "q_mean",
    "critic_loss",
    "actor_loss",
    "alpha",
    "v_clamped",
    "next_v_clamped",
    "target_clamped",
    "gap_sum",
    "terminals",
)


def _twice(x: Tensor) -> Tensor:
    """(members, batch, in) -> (2 members, batch, in): each member's input for its twin critics."""
    return x.repeat_interleave(2, dim=0)


class SACLearner:
    """SAC for one seed or several seeds of one cell (``seed`` an int or a list of ints).

    Arrays passed to :meth:`act` and :meth:`observe` have a leading member axis; ``active``
    marks the members that stepped (a member that finished its episodes steps no more).
    """

    algo = "sac"

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        *,
        handler: str | Sequence[str],
        lam: float | Sequence[float],
        seed: int | Sequence[int],
        config: SACConfig = SACConfig(),
        capacity_hint: int | None = None,
    ):
        check_config(config)  # every field in its range (a learner built without learner_config too)
        self.seeds = [int(seed)] if isinstance(seed, (int, np.integer)) else [int(s) for s in seed]
        if not self.seeds:
            raise ValueError("a learner needs at least one seed")
        self.n = n = len(self.seeds)
        self.config = c = config
        # One handler and lambda for every member, or one each (members of several cells).
        self.handlers = [handler] * n if isinstance(handler, str) else list(handler)
        self.lams = [float(lam)] * n if isinstance(lam, (int, float)) else [float(x) for x in lam]
        if len(self.handlers) != n or len(self.lams) != n:
            raise ValueError(f"{n} seeds but {len(self.handlers)} handlers and {len(self.lams)} lambdas")
        self.member_uses_value = [get_handler(h).uses_value for h in self.handlers]
        self.handler, self.lam = self.handlers[0], self.lams[0]
        # Mixed stacks: runs of consecutive members that do / do not need V(s) (their target
        # passes differ in size), and the members of each (handler, lambda).
        self._segments = []
        start = 0
        for m in range(1, n + 1):
            if m == n or self.member_uses_value[m] != self.member_uses_value[start]:
                self._segments.append((slice(start, m), self.member_uses_value[start]))
                start = m
        groups: dict[tuple[str, float], list[int]] = {}
        for m, key in enumerate(zip(self.handlers, self.lams)):
            groups.setdefault(key, []).append(m)
        self._handler_groups = [(torch.tensor(ms), h, lm) for (h, lm), ms in groups.items()]
        self.obs_dim, self.act_dim = obs_dim, act_dim
        init = [torch.Generator().manual_seed(s) for s in self.seeds]
        self.rngs = [np.random.default_rng(s) for s in self.seeds]
        self.generators = [torch.Generator().manual_seed(s + 1) for s in self.seeds]
        self.actor = StackedMLP(
            n, 1, [obs_dim, c.hidden, c.hidden, 2 * act_dim], generators=init, precision=c.precision
        )
        critic_sizes = [obs_dim + act_dim, c.hidden, c.hidden, 1]
        self.critic = StackedMLP(n, 2, critic_sizes, generators=init, precision=c.precision)
        self.target = StackedMLP(n, 2, critic_sizes, generators=init, precision=c.precision, trainable=False)
        self.target.flat.copy_(self.critic.flat)
        self.target.refresh()
        self.log_alpha = torch.full((n,), math.log(c.init_alpha), requires_grad=True)
        self.alpha_grad = torch.zeros(n)
        self.target_entropy = -float(act_dim) if c.target_entropy is None else c.target_entropy
        # Per-member kernels: a member's updates must not depend on its companions (MemberAdam).
        self.critic_opt = MemberAdam([self.critic], n, c.lr, per_member=True)
        self.actor_opt = MemberAdam([self.actor], n, c.lr, extra=[(self.log_alpha, self.alpha_grad)], per_member=True)
        # The soft update, member by member and block by block, for the same reason.
        self._target_blocks = [b for m in range(n) for b in self.target.member_blocks(m)]
        self._critic_blocks = [b for m in range(n) for b in self.critic.member_blocks(m)]
        capacity = c.buffer_size if capacity_hint is None else max(1, min(c.buffer_size, capacity_hint))
        self.buffer = StackedReplay(n, capacity, obs_dim, act_dim)
        self.rewards = [RewardRange() for _ in range(n)]
        self.env_steps = np.zeros(n, np.int64)
        self.updates = np.zeros(n, np.int64)
        self.active = np.ones(n, bool)
        self._actor_np = [self.actor.numpy_layers(m) for m in range(n)]
        self._stacked_np = self.actor.numpy_layers()
        self._last_loss = torch.zeros(n)
        self._last_q = torch.zeros(n)
        # Diagnostics (episode_diagnostics): sums over each member's updates since its last
        # episode ended, and the largest terminal gap; reading them never changes a number.
        self.record_diagnostics = True
        self._diag_sum = torch.zeros(n, len(_SUMMED))
        self._diag_max = torch.full((n,), -math.inf)
        self._diag_updates = np.zeros(n, np.int64)
        self._diag_last: list[dict] = [{} for _ in range(n)]

    # -- acting --------------------------------------------------------------------------
    def act(self, obs: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """Exploration actions (members, act_dim) for observations (members, obs_dim)."""
        active = self.active if active is None else active
        x = self.actor.numpy_forward(self._stacked_np, np.asarray(obs, np.float32)[:, None, :])
        mean, log_std = np.split(x[:, 0, :], 2, axis=-1)
        std = np.exp(np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX))
        actions = np.zeros((self.n, self.act_dim), np.float32)
        for m in np.flatnonzero(active):
            rng = self.rngs[m]
            if self.env_steps[m] < self.config.learning_starts:
                actions[m] = rng.uniform(-1.0, 1.0, self.act_dim)
            else:
                actions[m] = np.tanh(mean[m] + std[m] * rng.standard_normal(self.act_dim).astype(np.float32))
        return actions

    def act_member(self, m: int, obs: np.ndarray) -> np.ndarray:
        """Member ``m``'s deterministic action (the tanh of the mean) for one observation."""
        x = self.actor.numpy_forward(self._actor_np[m], obs)
        return np.tanh(x[0, : self.act_dim])

    def observe(self, step: Transitions, active: np.ndarray | None = None) -> None:
        """One env step of the ``active`` members; each stepping member past
        ``learning_starts`` then takes ``updates_per_step`` gradient steps. (A replay buffer
        needs only ``terminated``: a truncated transition bootstraps like any other.)"""
        active = self.active if active is None else active
        members = np.flatnonzero(active)
        reward = np.asarray(step.reward, np.float32)
        rows = np.concatenate(
            [
                np.asarray(step.obs, np.float32)[members],
                np.asarray(step.action, np.float32)[members],
                reward[members, None],
                np.asarray(step.next_obs, np.float32)[members],
                np.asarray(step.terminated, np.float32)[members, None],
            ],
            axis=1,
        )
        self.buffer.add(members, rows)
        for m in members:
            self.rewards[m].update(float(reward[m]))
        self.env_steps[members] += 1
        mask = np.zeros(self.n, bool)
        mask[members] = self.env_steps[members] >= self.config.learning_starts
        if mask.any():
            for _ in range(self.config.updates_per_step):
                self.update(mask)

    def retire(self, m: int) -> None:
        """Member ``m`` is done: it steps and learns no more."""
        self.active[m] = False

    # -- learning ------------------------------------------------------------------------
    def bounds(self, m: int) -> tuple[float, float]:
        """Member ``m``'s value bounds (from the rewards it has seen)."""
        return self.rewards[m].bounds(self.config.gamma)

    def _noise(self, rows: int, mask: np.ndarray, members: slice = slice(None)) -> Tensor:
        """Standard normal noise (members, rows, act_dim), each member's from its generator
        (zeros for a member left out); ``members``: a slice of the members."""
        zeros = torch.zeros(rows, self.act_dim)
        return torch.stack(
            [
                torch.randn(rows, self.act_dim, generator=g) if on else zeros
                for g, on in zip(self.generators[members], mask[members])
            ]
        )

    def _sample(self, states: Tensor, noise: Tensor, rows: slice | None = None) -> tuple[Tensor, Tensor]:
        """Reparameterized actions in (-1, 1) and their log-probabilities (fp32), of every
        member or of the members ``rows``."""
        mean, log_std = self.actor(states, rows=rows).float().split(self.act_dim, dim=-1)
        sample = squashed_gaussian(mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX), noise)
        return sample.action, sample.log_prob

    def bounds_tensors(self) -> tuple[Tensor, Tensor] | None:
        """Every member's value bounds as (members, 1) tensors, or None without value bounds."""
        if not self.config.value_bounds:
            return None
        lo, hi = zip(*(self.bounds(m) for m in range(self.n)))
        return torch.tensor(lo).unsqueeze(1), torch.tensor(hi).unsqueeze(1)

    @torch.no_grad()
    def update(self, mask: np.ndarray) -> None:
        """One gradient step of every member in ``mask``: TD targets, critics, actor and
        temperature, then the targets. Gradients are taken by hand
        (:meth:`StackedMLP.backward`); :meth:`reference_update` is the same step through
        autograd, and a test checks one against the other."""
        if self.config.engine == "autograd":
            with torch.enable_grad():
                self.reference_update(mask)
            return
        batch = self.buffer.sample(self.config.batch_size, self.generators, mask)
        alpha = member_exp(self.log_alpha.detach()).unsqueeze(1)
        stats: TargetStats | None = {} if self.record_diagnostics else None
        target = self._td_targets(batch, alpha, mask, stats)
        critic_loss, q_mean = self._critic_step(batch, target, mask)
        actor_loss, log_prob = self._actor_step(batch.obs, alpha, mask)
        self._temperature_step(log_prob)
        # Actor and temperature share one Adam (one fused kernel call): one step for both.
        self.actor_opt.step(mask)
        self.actor.refresh()
        self._soft_update()
        self._record(mask, critic_loss, actor_loss, q_mean, alpha, stats)

    def _record(
        self, mask, critic_loss: Tensor, actor_loss: Tensor, q_mean: Tensor, alpha: Tensor, stats: TargetStats | None
    ) -> None:
        """What an update leaves for the divergence check and the diagnostics."""
        on = torch.from_numpy(mask)
        self._last_loss = torch.where(on, critic_loss + actor_loss, self._last_loss)
        self._last_q = torch.where(on, q_mean, self._last_q)
        self.updates += mask
        if stats is not None:
            named: dict[str, Tensor] = {
                **cast("dict[str, Tensor]", stats),
                "q_mean": q_mean,
                "critic_loss": critic_loss,
                "actor_loss": actor_loss,
                "alpha": alpha[:, 0],
            }
            row = torch.stack([named[k] for k in _SUMMED], 1)
            self._diag_sum += torch.where(on.unsqueeze(1), row, 0.0)
            self._diag_max = torch.where(on, torch.maximum(self._diag_max, stats["gap_max"]), self._diag_max)
            self._diag_updates += mask

    def set_diagnostics(self, on: bool) -> None:
        self.record_diagnostics = on

    def episode_diagnostics(self, m: int) -> dict:
        """Member ``m``'s diagnostics over the updates since its previous call (an episode's):
        means of the batch's Q, the critic and actor losses, alpha and the fractions the value
        bounds clamped; the mean and largest terminal gap r + gamma V(s') - y (U~ for
        ``underest``; None where no batch held a terminal transition). An episode without
        updates repeats the previous episode's values ({} before the first update)."""
        if not self.record_diagnostics:
            return {}
        k = int(self._diag_updates[m])
        if k == 0:
            return dict(self._diag_last[m])
        sums = dict(zip(_SUMMED, self._diag_sum[m].tolist()))
        terminals = sums.pop("terminals")
        gap = sums.pop("gap_sum")
        out = {name: value / k for name, value in sums.items()}
        if not self.member_uses_value[m]:
            out["v_clamped"] = None  # V(s) is never computed: V(s') stands in for it
        out["u_mean"] = gap / terminals if terminals else None
        out["u_max"] = float(self._diag_max[m]) if terminals else None
        self._diag_sum[m] = 0.0
        self._diag_max[m] = -math.inf
        self._diag_updates[m] = 0
        self._diag_last[m] = out
        return dict(out)

    def _td_targets(self, batch: Batch, alpha: Tensor, mask: np.ndarray, stats: TargetStats | None = None) -> Tensor:
        """y from :func:`tdterm.core.handlers.td_target`, with the soft values V = min_i Q'_i(s, a)
        - alpha log pi(a|s) of s' (and of s, where the handler reads it), one sampled action
        each: one actor pass and one target-critic pass serve both. In a stack across cells,
        each run of consecutive members that do (or do not) need V(s) takes its own passes, of
        the size it would have alone, and each (handler, lambda) its own targets -- so every
        member computes exactly what it computes alone (one segment and one group otherwise)."""
        size = self.config.batch_size
        values, next_values = [], []
        for rows, uses in self._segments:
            states = torch.cat([batch.obs[rows], batch.next_obs[rows]], 1) if uses else batch.next_obs[rows]
            sampled, log_prob = self._sample(states, self._noise(states.shape[1], mask, rows), rows)
            twins = slice(2 * rows.start, 2 * rows.stop)
            q_target = self.target(_twice(torch.cat([states, sampled], -1)), rows=twins).float()
            soft_value = q_target.view(rows.stop - rows.start, 2, -1).amin(1) - alpha[rows] * log_prob
            value, next_value = soft_value.split(size, 1) if uses else (soft_value, soft_value)
            values.append(value)
            next_values.append(next_value)
        value, next_value = (x[0] if len(x) == 1 else torch.cat(x) for x in (values, next_values))
        bounds = self.bounds_tensors()
        common = dict(gamma=self.config.gamma)
        if len(self._handler_groups) == 1:
            return td_target(batch.reward, value, next_value, batch.terminated, handler=self.handler, lam=self.lam,
                             bounds=bounds, stats=stats, **common)  # fmt: skip
        target = torch.empty(self.n, size)
        for members, handler, lam in self._handler_groups:
            part: TargetStats | None = {} if stats is not None else None
            target[members] = td_target(
                batch.reward[members],
                value[members],
                next_value[members],
                batch.terminated[members],
                handler=handler,
                lam=lam,
                bounds=None if bounds is None else (bounds[0][members], bounds[1][members]),
                stats=part,
                **common,
            )
            for key, v in (part or {}).items():
                cast(dict, stats).setdefault(key, torch.zeros(self.n))[members] = v  # part is a dict where stats is
        return target

    def _critic_step(self, batch: Batch, target: Tensor, mask: np.ndarray) -> tuple[Tensor, Tensor]:
        """Loss 0.5 mean (Q_i - y)^2 per critic, summed over the twins; its gradient by hand,
        one Adam step. Returns each member's loss and mean Q."""
        n, size = self.n, self.config.batch_size
        q, cache = self.critic.forward_cached(_twice(torch.cat([batch.obs, batch.action], -1)))
        q = q.float().view(n, 2, size)
        error = q - target.unsqueeze(1)
        loss = 0.5 * error.pow(2).mean(-1).sum(1)
        self.critic.backward(cache, (error / size).view(2 * n, size, 1))
        self.critic_opt.step(mask)
        self.critic.refresh()
        return loss, q.mean((1, 2))

    def _actor_step(self, obs: Tensor, alpha: Tensor, mask: np.ndarray) -> tuple[Tensor, Tensor]:
        """Loss mean(alpha log pi(a|s) - min_i Q_i(s, a)), a = tanh(mean + std noise), through
        the updated critics; its gradient by hand into the actor's gradient buffer. Returns
        each member's loss and the batch's log-probabilities (for the temperature)."""
        n, size, ad = self.n, self.config.batch_size, self.act_dim
        noise = self._noise(size, mask)
        out, actor_cache = self.actor.forward_cached(obs)
        mean, raw_log_std = out.float().split(ad, dim=-1)
        sample = squashed_gaussian(mean, raw_log_std.clamp(LOG_STD_MIN, LOG_STD_MAX), noise)
        q_new, critic_cache = self.critic.forward_cached(_twice(torch.cat([obs, sample.action], -1)))
        q_new = q_new.float().view(n, 2, size)
        loss = (alpha * sample.log_prob - q_new.amin(1)).mean(-1)
        # d loss / d Q_i: -1/batch to the smaller twin (half each at a tie, as amin's gradient).
        first = (q_new[:, 0] < q_new[:, 1]).float() + 0.5 * (q_new[:, 0] == q_new[:, 1]).float()
        g_q = torch.stack([first, 1.0 - first], 1) * (-1.0 / size)
        g_input = self.critic.backward(
            critic_cache, g_q.view(2 * n, size, 1), weights=False, input_grad=slice(self.obs_dim, None)
        )  # the action's columns
        g_action = cast(Tensor, g_input).float().view(n, 2, size, ad).sum(1)
        # Through a = tanh(u) and log pi = N(noise) - log_std - log(1 - tanh(u)^2):
        # d log pi / d u = 2 tanh(u), d u / d mean = 1, d u / d log_std = std noise.
        g_log_prob = (alpha / size).unsqueeze(-1)
        g_u = g_action * (1.0 - sample.action.pow(2)) + g_log_prob * 2.0 * sample.action
        in_range = (raw_log_std >= LOG_STD_MIN) & (raw_log_std <= LOG_STD_MAX)  # clamp's gradient
        g_log_std = (g_u * sample.std * noise - g_log_prob) * in_range
        self.actor.backward(actor_cache, torch.cat([g_u, g_log_std], -1))
        return loss, sample.log_prob

    def _temperature_step(self, log_prob: Tensor) -> None:
        """Loss -log_alpha mean(log pi + target entropy): its gradient, stepped with the actor's."""
        self.alpha_grad.copy_(-(log_prob + self.target_entropy).mean(-1))

    def _soft_update(self) -> None:
        """Polyak averaging of the target critics: theta' <- theta' + tau (theta - theta')."""
        torch._foreach_lerp_(self._target_blocks, self._critic_blocks, self.config.tau)
        self.target.refresh()

    def reference_update(self, mask: np.ndarray) -> None:
        """SAC's update as written, every gradient from torch's autograd: the readable
        specification of what :meth:`update` computes by hand (engine "autograd"; slower). The
        same random numbers in the same order, the same losses:

        * critics: 0.5 mean (Q_i(s, a) - y)^2 per twin, summed, y from the handler
          (:meth:`_td_targets`);
        * actor: mean(alpha log pi(a~|s) - min_i Q_i(s, a~)), a~ = tanh(mean + std noise) sampled
          afresh, through the critics just updated;
        * temperature: -log_alpha mean(log pi + target entropy);
        * then the targets' Polyak step.

        To try a variant of a loss, change it here and train with ``--set engine=autograd``;
        tests/test_gradients.py then says whether the fast path still agrees."""
        n, size = self.n, self.config.batch_size
        batch = self.buffer.sample(size, self.generators, mask)
        alpha = member_exp(self.log_alpha.detach()).unsqueeze(1)
        stats: TargetStats | None = {} if self.record_diagnostics else None
        with torch.no_grad():
            target = self._td_targets(batch, alpha, mask, stats)
        q = self.critic(_twice(torch.cat([batch.obs, batch.action], -1))).float().view(n, 2, size)
        critic_loss = 0.5 * (q - target.unsqueeze(1)).pow(2).mean(-1).sum(1)
        critic_loss.sum().backward()
        self.critic.collect_grads()
        self.critic_opt.step(mask)
        self.critic.refresh()
        self.critic.requires_grad_(False)
        new_action, log_prob = self._sample(batch.obs, self._noise(size, mask))
        q_new = self.critic(_twice(torch.cat([batch.obs, new_action], -1))).float().view(n, 2, size).amin(1)
        actor_loss = (alpha * log_prob - q_new).mean(-1)
        actor_loss.sum().backward()
        self.critic.requires_grad_(True)
        (-(self.log_alpha * (log_prob.detach() + self.target_entropy).mean(-1))).sum().backward()
        self.actor.collect_grads()
        self.alpha_grad.copy_(cast(Tensor, self.log_alpha.grad))
        self.log_alpha.grad = None
        self.actor_opt.step(mask)
        self.actor.refresh()
        with torch.no_grad():
            self._soft_update()
            self._record(mask, critic_loss.detach(), actor_loss.detach(), q.detach().mean((1, 2)), alpha, stats)

    def check_divergence(self, m: int) -> None:
        if self.updates[m] == 0:
            return
        c = self.config
        check_divergence(
            "sac", float(self._last_loss[m]), float(self._last_q[m]), self.bounds(m), c.divergence_factor, c.gamma
        )

    def member_policy(self, m: int, env, config: dict) -> bytes:
        """Member ``m``'s final policy as a policy file (:mod:`tdterm.train.policy`)."""

        rows = self.actor.member_rows(m)
        return policy_bytes(
            algorithm="sac",
            config=config,
            layers=[block[rows][0] for block in self.actor.master],
            activation=self.actor.activation,
            head="tanh",
            env=env,
        )

    # -- checkpoints (one member at a time) ------------------------------------------------
    def member_state(self, m: int) -> dict:
        return {
            "seed": self.seeds[m],
            "actor": self.actor.member_state(m),
            "critic": self.critic.member_state(m),
            "target": self.target.member_state(m),
            "log_alpha": float(self.log_alpha.detach()[m]),
            "actor_opt": self.actor_opt.member_state(m),
            "critic_opt": self.critic_opt.member_state(m),
            "buffer": self.buffer.member_state(m),
            "rewards": self.rewards[m].state_dict(),
            "env_steps": int(self.env_steps[m]),
            "updates": int(self.updates[m]),
            "rng": numpy_rng_state(self.rngs[m]),
            "generator": self.generators[m].get_state(),
            "last": (float(self._last_loss[m]), float(self._last_q[m])),
            "diagnostics": {
                "sum": self._diag_sum[m].clone(),
                "max": float(self._diag_max[m]),
                "updates": int(self._diag_updates[m]),
                "last": dict(self._diag_last[m]),
            },
        }

    def load_member(self, m: int, state: dict) -> None:
        if state["seed"] != self.seeds[m]:
            raise ValueError(f"checkpoint of seed {state['seed']} given to the member of seed {self.seeds[m]}")
        self.actor.load_member(m, state["actor"])
        self.critic.load_member(m, state["critic"])
        self.target.load_member(m, state["target"])
        with torch.no_grad():
            self.log_alpha[m] = state["log_alpha"]
        self.actor_opt.load_member(m, state["actor_opt"])
        self.critic_opt.load_member(m, state["critic_opt"])
        self.buffer.load_member(m, state["buffer"])
        self.rewards[m].load_state_dict(state["rewards"])
        self.env_steps[m], self.updates[m] = state["env_steps"], state["updates"]
        set_numpy_rng_state(self.rngs[m], state["rng"])
        self.generators[m].set_state(state["generator"])
        self._last_loss[m], self._last_q[m] = state["last"]
        diag = state.get("diagnostics")  # absent from checkpoints written before diagnostics
        if diag is not None:
            self._diag_sum[m] = diag["sum"]
            self._diag_max[m] = diag["max"]
            self._diag_updates[m] = diag["updates"]
            self._diag_last[m] = dict(diag["last"])


def make_members(
    obs_dim: int,
    act_dim: int,
    *,
    handler: str | Sequence[str],
    lam: float | Sequence[float],
    seeds: Sequence[int],
    config: SACConfig,
    budget_steps: int,
) -> SACLearner | Reordered:
    """SAC's :class:`~tdterm.train.learners.base.LearnerFactory`: all members stacked in one
    learner (one handler and lambda, or one each), each replay buffer no larger than the
    budget's env steps. Members whose handler reads V(s) go first inside (a stack's target
    passes go by runs of such members: grouped, one pass each), behind
    :class:`~tdterm.train.learners.base.Reordered`; a member's numbers do not depend on its place."""
    seeds = list(seeds)
    n = len(seeds)
    handlers = [handler] * n if isinstance(handler, str) else list(handler)
    lams = [lam] * n if isinstance(lam, (int, float)) else list(lam)
    order = sorted(range(n), key=lambda m: not get_handler(handlers[m]).uses_value)
    if isinstance(handler, str) or order == list(range(n)):
        return SACLearner(obs_dim, act_dim, handler=handler, lam=lam, seed=seeds, config=config,
                          capacity_hint=budget_steps)  # fmt: skip
    inner = SACLearner(obs_dim, act_dim, handler=[handlers[m] for m in order], lam=[lams[m] for m in order],
                       seed=[seeds[m] for m in order], config=config, capacity_hint=budget_steps)  # fmt: skip
    return Reordered(inner, order)
