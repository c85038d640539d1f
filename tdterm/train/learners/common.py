"""What the SAC- and PPO-based learners share: the bounds, divergence, RNG state."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple, cast

import numpy as np
import torch
from torch import Tensor, nn

from tdterm.core.hyperparameters import Diverged  # noqa: F401  (raised here, defined where torch is not needed)

LOG_2PI = math.log(2 * math.pi)


def tanh_log_det(u: Tensor) -> Tensor:
    """log(1 - tanh(u)^2) in the stable form 2 (log 2 - u - softplus(-2u))."""
    return 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))


class SquashedSample(NamedTuple):
    u: Tensor  # mean + std * noise, before the tanh
    action: Tensor  # tanh(u), in (-1, 1)
    log_prob: Tensor  # log pi(action), summed over the action's dimensions
    std: Tensor  # exp(log_std)


# Elements per member that keep an elementwise kernel's vectorized body aligned to each member
# of a stack: torch's CPU loops run 2 vectors at a time (64 bf16 or 32 fp32 values on AVX-512)
# and the remainder through scalar code, whose exp, tanh and log1p can differ from the vector
# ones by an ulp. A member whose slab is a multiple of this is computed the same way alone and
# in any stack; one whose slab is not is computed on its own slice.
MEMBER_ALIGN = 64


def squashed_gaussian(mean: Tensor, log_std: Tensor, noise: Tensor) -> SquashedSample:
    """A reparameterized sample of the tanh-Gaussian policy and its log-probability:
    a = tanh(u), u = mean + std noise, log pi(a) = sum(log N(noise) - log_std - log(1 - a^2)).

    Stacked (members, batch, act_dim) inputs whose per-member slab is not a multiple of
    ``MEMBER_ALIGN`` elements (batch sizes other than the default's) are computed member by
    member, so that a member gets the numbers it gets alone."""
    if mean.dim() == 3 and mean.shape[0] > 1 and (mean.shape[1] * mean.shape[2]) % MEMBER_ALIGN:
        parts = [_squashed_gaussian(mean[m : m + 1], log_std[m : m + 1], noise[m : m + 1]) for m in range(len(mean))]
        return SquashedSample(*(torch.cat(xs) for xs in zip(*parts)))
    return _squashed_gaussian(mean, log_std, noise)


def _squashed_gaussian(mean: Tensor, log_std: Tensor, noise: Tensor) -> SquashedSample:
    std = log_std.exp()
    u = mean + std * noise
    log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * LOG_2PI).sum(-1) - tanh_log_det(u).sum(-1)
    return SquashedSample(u, torch.tanh(u), log_prob, std)


def member_exp(x: Tensor) -> Tensor:
    """exp of a per-member vector (members,), member by member: each value computed as it is
    for a learner of one member (see ``MEMBER_ALIGN``)."""
    if len(x) == 1:
        return x.exp()
    return torch.cat([x[m : m + 1].exp() for m in range(len(x))])


def gaussian_log_prob(z, log_std):
    """log N(action; mean, diag(exp(log_std))^2) from z = (action - mean) / std, for NumPy
    arrays or tensors with the action's dimensions last: -0.5 sum z^2 - sum log_std - d/2 log 2 pi."""
    return -0.5 * (z * z).sum(-1) - log_std.sum() - 0.5 * LOG_2PI * z.shape[-1]


class RewardRange:
    """Running min/max of the learner's reward, giving the value bounds.

    lo = min(0, min r) / (1 - gamma), hi = max(0, max r) / (1 - gamma): the range a
    discounted return of the rewards seen so far can take when an episode may end. Keeping
    0 inside matters: without it a short-lived agent with positive rewards has every value
    squeezed up to min r / (1 - gamma) (measured: learning stalls).
    """

    def __init__(self) -> None:
        self.low = math.inf
        self.high = -math.inf

    def update(self, reward: float) -> None:
        if reward < self.low:
            self.low = reward
        if reward > self.high:
            self.high = reward

    def bounds(self, gamma: float) -> tuple[float, float]:
        low = min(0.0, self.low if math.isfinite(self.low) else 0.0)
        high = max(0.0, self.high if math.isfinite(self.high) else 0.0)
        return low / (1.0 - gamma), high / (1.0 - gamma)

    def state_dict(self) -> dict:
        return {"low": self.low, "high": self.high}

    def load_state_dict(self, state: Mapping[str, float]) -> None:
        self.low, self.high = float(state["low"]), float(state["high"])


def check_divergence(
    name: str,
    loss: float,
    value_mean: float,
    bounds: tuple[float, float],
    factor: float,
    gamma: float,
) -> None:
    """Raise :class:`Diverged` if a loss or value is non-finite or far outside the bounds."""
    if not (math.isfinite(loss) and math.isfinite(value_mean)):
        raise Diverged(f"{name}: non-finite loss ({loss}) or value ({value_mean})")
    scale = max(abs(bounds[0]), abs(bounds[1]), 1.0 / (1.0 - gamma))
    if abs(value_mean) > factor * scale:
        raise Diverged(
            f"{name}: mean value {value_mean:.4g} left the bounds "
            f"[{bounds[0]:.4g}, {bounds[1]:.4g}] by more than {factor:g}x"
        )


def numpy_rng_state(rng: np.random.Generator) -> dict:
    return cast(dict, rng.bit_generator.state)


def set_numpy_rng_state(rng: np.random.Generator, state: dict) -> None:
    rng.bit_generator.state = state
