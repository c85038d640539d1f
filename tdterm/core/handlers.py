"""Terminal-value handlers: what TD learning assumes after an episode ends.

Implements the three exception handlings compared in Kobayashi, "Intentionally-
underestimated Value Function at Terminal State for Temporal-difference Learning with
Mis-designed Reward" (sections III-IV):

* ``zero``     -- y = r                       (the usual V(terminal) = 0)
* ``ignore``   -- y = r + gamma V(s')         (no exception at all)
* ``underest`` -- y = r + gamma V(s') - U~    (eq. "proposal"), with
  U~ = lam * kappa_max * { gamma max(dV', 0) - min(dV', 0) - gamma min(dVr, 0) + max(dVr, 0) },
  dV' = V(s') - V(s), dVr = r / (1 - gamma) - V(s), kappa_max = gamma ((1 - sqrt(gamma)) / (1 - gamma))^2.

Non-terminal transitions always get y = r + gamma V(s'). This module is the one place in
tdterm where the terminal exception lives; learners call :func:`td_target` and nothing else.

A handler of your own (:func:`register_handler`, or a plug-in: :mod:`tdterm.core.plugins`) is a
*rule* ``rule(reward, value, next_value, gamma, lam) -> target``:

* ``reward``, ``value`` = V(s), ``next_value`` = V(s') are tensors of one shape (a batch, or
  (members, batch) for the members of a stack that use the handler); ``gamma`` and ``lam``
  are floats. The rule returns the target for those transitions as a tensor of that shape:
  :func:`td_target` calls it on the whole batch and keeps its value only where the transition
  is terminal. Each entry must follow from that entry alone (elementwise; no reduction over
  the batch or the members), so that a run's numbers do not depend on its companions.
* It is called under ``torch.no_grad()`` on detached inputs: targets carry no gradient.
* With value bounds on (the default), ``value`` and ``next_value`` arrive clamped into the
  reward-derived range and the returned target is clamped after the rule.
* ``uses_value=False`` says the rule never reads ``value`` (V(s)): learners then skip
  computing it (SAC saves an actor and a target-critic pass) and pass ``next_value`` in its
  place, so a rule that does read it must say ``uses_value=True``.
* A plug-in module is imported by the grid's driver to check a spec: it must not import
  torch at import time (use the tensors' own methods, or import torch inside the rule).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypedDict, cast

from tdterm.core.plugins import describe_source, source_of

if TYPE_CHECKING:  # torch loads with the learners: checking a grid's handler names needs none of it
    from torch import Tensor

__all__ = [
    "HANDLERS",
    "PAPER_HANDLERS",
    "TargetStats",
    "TerminalHandler",
    "get_handler",
    "kappa_max",
    "register_handler",
    "td_target",
    "underest_correction",
]

# A terminal rule maps (reward, V(s), V(s'), gamma, lam) to the target at a terminal transition.
TerminalRule = Callable[["Tensor", "Tensor", "Tensor", float, float], "Tensor"]


@dataclass(frozen=True)
class TerminalHandler:
    """A named rule for the TD target at terminal transitions."""

    name: str
    rule: TerminalRule
    # Whether the rule reads V(s); learners skip computing it where it is not needed.
    uses_value: bool
    description: str = ""
    # Where it was defined: {"module": ..., "version": ...} (the distribution's version, where
    # the module belongs to an installed one); a run records it with its result.
    source: dict | None = None


HANDLERS: dict[str, TerminalHandler] = {}


def register_handler(
    name: str, rule: TerminalRule, *, uses_value: bool = True, description: str = "", module: str | None = None
) -> TerminalHandler:
    """Add a handler to the registry so that every learner can use it by name. ``module``
    (default: the caller's) is recorded as its source; a name another module already
    registered is an error naming both."""

    if not isinstance(name, str) or not name or len(name) > 50:  # runs.handler holds 50 characters
        raise ValueError(f"a handler's name must be 1 to 50 characters, got {name!r}")
    if not callable(rule):
        raise ValueError(f"handler {name!r}: its rule must be callable, got {rule!r}")
    module = module or sys._getframe(1).f_globals.get("__name__", "__main__")
    source = source_of(module)
    if name in HANDLERS:
        raise ValueError(
            f"handler {name!r} is defined twice: by {describe_source(HANDLERS[name].source)} and by "
            f"{describe_source(source)}"
        )
    handler = TerminalHandler(name, rule, uses_value, description, source)
    HANDLERS[name] = handler
    return handler


def get_handler(name: str) -> TerminalHandler:
    try:
        return HANDLERS[name]
    except KeyError:
        known = ", ".join(sorted(HANDLERS))
        raise ValueError(f"unknown handler {name!r}; known handlers: {known}") from None


def kappa_max(gamma: float) -> float:
    """Eq. (kappa_max): the largest value the coefficient kappa can take for this gamma."""
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must lie in (0, 1), got {gamma}")
    return gamma * ((1.0 - math.sqrt(gamma)) / (1.0 - gamma)) ** 2


def underest_correction(reward: Tensor, value: Tensor, next_value: Tensor, gamma: float, lam: float) -> Tensor:
    """U~ of eq. (proposal); non-negative by construction, zero where s is stationary."""
    dv_next = next_value - value
    dv_reward = reward / (1.0 - gamma) - value
    bound = (
        gamma * dv_next.clamp(min=0.0)
        - dv_next.clamp(max=0.0)
        - gamma * dv_reward.clamp(max=0.0)
        + dv_reward.clamp(min=0.0)
    )
    return lam * kappa_max(gamma) * bound


def _zero(reward, value, next_value, gamma, lam):
    return reward


def _ignore(reward, value, next_value, gamma, lam):
    return reward + gamma * next_value


def _underest(reward, value, next_value, gamma, lam):
    return reward + gamma * next_value - underest_correction(reward, value, next_value, gamma, lam)


register_handler("zero", _zero, uses_value=False, description="y = r: the value after termination is 0")
register_handler("ignore", _ignore, uses_value=False, description="y = r + gamma V(s'): termination is not special")
register_handler(
    "underest",
    _underest,
    uses_value=True,
    description="y = r + gamma V(s') - U~: the paper's always-underestimating correction",
)

# The paper's three handlers, in the order its tables list them (grids' default, report rows).
PAPER_HANDLERS = ("zero", "ignore", "underest")


class TargetStats(TypedDict, total=False):
    """What :func:`td_target` reports of a batch, each reduced over the last axis (one number
    per seed for stacked (members, batch) inputs); filled by the call, the targets unchanged."""

    v_clamped: Tensor  # the fraction of V(s) the bounds moved (0 without bounds)
    next_v_clamped: Tensor  # ... of V(s')
    target_clamped: Tensor  # ... of y
    gap_sum: Tensor  # at terminal transitions: the sum of r + gamma V(s') - y
    gap_max: Tensor  # ... its largest (-inf where there was no terminal transition)
    terminals: Tensor  # how many terminal transitions there were


def td_target(
    reward: Tensor,
    value: Tensor,
    next_value: Tensor,
    terminated: Tensor,
    *,
    gamma: float,
    handler: str,
    lam: float = 0.5,
    bounds: tuple[float | Tensor, float | Tensor] | None = None,
    stats: TargetStats | None = None,
) -> Tensor:
    """TD targets y for a batch of transitions (all tensors of one shape).

    ``terminated`` marks transitions whose next state is terminal; there the handler's
    rule applies, elsewhere y = r + gamma V(s'). With ``bounds=(lo, hi)`` V(s) and V(s') are
    clamped into [lo, hi] before the rule and y after it, for every transition (lo and hi
    may be tensors that broadcast against the batch: one range per seed); with
    ``bounds=None`` the paper's formula stands as written. The result carries no gradient.

    ``stats`` (a :class:`TargetStats`, a dict) receives diagnostics, reduced over the last axis
    (per seed for stacked (members, batch) inputs), without changing the targets: ``v_clamped``, ``next_v_clamped``
    and ``target_clamped``, the fractions of V(s), V(s') and y the bounds moved; and at
    terminal transitions ``gap_sum``, ``gap_max`` and ``terminals``: the sum and largest of
    what the handler takes off the bootstrapped target, r + gamma V(s') - y (U~ for
    ``underest``, 0 for ``ignore``, gamma V(s') for ``zero``), and how many there were
    (``gap_max`` is -inf where there were none).
    """
    import torch

    rule = get_handler(handler).rule
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"lam must lie in [0, 1], got {lam}")
    with torch.no_grad():
        reward, value, next_value = reward.detach(), value.detach(), next_value.detach()
        if bounds is not None:
            lo, hi = cast("tuple[Any, Any]", bounds)  # a float or a tensor each: clamp takes both
            if bool(torch.as_tensor(lo > hi).any()):
                raise ValueError(f"bounds must satisfy lo <= hi, got {bounds}")
            if stats is not None:
                stats["v_clamped"] = _outside(value, lo, hi)
                stats["next_v_clamped"] = _outside(next_value, lo, hi)
            value = value.clamp(lo, hi)
            next_value = next_value.clamp(lo, hi)
        target = reward + gamma * next_value
        terminal_target = rule(reward, value, next_value, gamma, lam)
        terminal = terminated.bool()
        if stats is not None:
            gap = target - terminal_target
            stats["gap_sum"] = torch.where(terminal, gap, 0.0).sum(-1)
            stats["gap_max"] = torch.where(terminal, gap, -math.inf).amax(-1)
            stats["terminals"] = terminal.sum(-1).to(gap.dtype)
        target = torch.where(terminal, terminal_target, target)
        if bounds is not None:
            if stats is not None:
                stats["target_clamped"] = _outside(target, lo, hi)
            target = target.clamp(lo, hi)
        elif stats is not None:
            none = torch.zeros(target.shape[:-1])
            stats["v_clamped"] = stats["next_v_clamped"] = stats["target_clamped"] = none
    return target


def _outside(x: Tensor, lo, hi) -> Tensor:
    """The fraction of ``x`` outside [lo, hi], over the last axis."""
    return ((x < lo) | (x > hi)).float().mean(-1)
