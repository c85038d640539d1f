"""The learners' hyperparameters, and what reads them without training: torch-free, so
that the grid's driver and the read-only commands can check a grid without importing it."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional

PRECISIONS = ("fp32", "bf16")


class Diverged(RuntimeError):
    """Losses or values became non-finite or left the value bounds by far."""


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


# The values each field may take, checked when a grid or run is checked -- so that a bad
# value is one line at spec time, never a failure in every worker attempt or a run that
# trains nothing and is stored as a result. (kind, low, high, how low and high may be met):
# "[" / "]" inclusive, "(" / ")" exclusive, None: unbounded.
_DOMAINS: dict[str, tuple] = {
    "gamma": ("float", 0.0, 1.0, "()"),  # 1 would make the value bounds r / (1 - gamma) infinite
    "gae_lambda": ("float", 0.0, 1.0, "[]"),
    "hidden": ("int", 1, None, "[]"),
    "lr": ("float", 0.0, None, "()"),
    "batch_size": ("int", 1, None, "[]"),
    "buffer_size": ("int", 1, None, "[]"),
    "learning_starts": ("int", 0, None, "[]"),
    "updates_per_step": ("int", 1, None, "[]"),
    "tau": ("float", 0.0, 1.0, "(]"),
    "init_alpha": ("float", 0.0, None, "()"),
    "target_entropy": ("float?", None, None, "()"),
    "n_steps": ("int", 1, None, "[]"),
    "epochs": ("int", 1, None, "[]"),
    "minibatch_size": ("int", 1, None, "[]"),
    "adam_eps": ("float", 0.0, None, "()"),
    "clip_range": ("float", 0.0, None, "()"),
    "ent_coef": ("float", 0.0, None, "[)"),
    "vf_coef": ("float", 0.0, None, "[)"),
    "max_grad_norm": ("float", 0.0, None, "()"),
    "init_log_std": ("float", None, None, "()"),
    "normalize_advantage": ("bool", None, None, ""),
    "value_bounds": ("bool", None, None, ""),
    "precision": ("choice", PRECISIONS, None, ""),
    "divergence_factor": ("float", 0.0, None, "()"),
}


def _describe(kind: str, low: Any, high: Any, ends: str) -> str:
    if kind == "bool":
        return "true or false"
    if kind == "choice":
        return "one of " + ", ".join(repr(c) for c in low)
    noun = "an integer" if kind == "int" else "a finite number"
    if low is None and high is None:
        return noun + (" or none" if kind.endswith("?") else "")
    left = "" if low is None else f"{ends[0]}{low}, "
    right = "inf)" if high is None else f"{high}{ends[1]}"
    return f"{noun} in {left or '(-inf, '}{right}"


def check_config(config: Any) -> Any:
    """Raise ValueError naming the field and its allowed range for any field out of it."""
    for f in dataclasses.fields(config):
        if f.name not in _DOMAINS:
            continue
        kind, low, high, ends = _DOMAINS[f.name]
        value = getattr(config, f.name)
        name = f"{type(config).__name__}.{f.name}"
        ok = True
        if kind == "bool":
            ok = isinstance(value, bool)
        elif kind == "choice":
            ok = value in low
        elif kind == "float?" and value is None:
            ok = True
        else:
            if kind == "int":
                ok = isinstance(value, int) and not isinstance(value, bool)
            else:
                ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if ok and low is not None:
                ok = value >= low if ends[0] == "[" else value > low
            if ok and high is not None:
                ok = value <= high if ends[1] == "]" else value < high
        if not ok:
            raise ValueError(f"{name} must be {_describe(kind, low, high, ends)}, got {value!r}")
    return config


def learner_config(algo: str, overrides: Optional[Mapping[str, Any]] = None):
    """The algorithm's default hyperparameters with ``overrides`` applied, every field checked."""
    from .registry import get_algorithm

    return check_config(apply_overrides(get_algorithm(algo).config(), overrides))


def apply_overrides(config: Any, overrides: Optional[Mapping[str, Any]]) -> Any:
    """A copy of a hyperparameter dataclass with fields replaced; strings are parsed by type."""
    if not overrides:
        return config
    fields = {f.name: f for f in dataclasses.fields(config)}
    changes: dict[str, Any] = {}
    for key, raw in overrides.items():
        if key not in fields:
            raise ValueError(f"unknown {type(config).__name__} field {key!r}; known fields: {', '.join(fields)}")
        current = getattr(config, key)
        changes[key] = _coerce(key, raw, current, fields[key].type)
    return dataclasses.replace(config, **changes)


def _coerce(key: str, raw: Any, current: Any, annotation: Any) -> Any:
    text = str(annotation)
    if not isinstance(raw, str):
        if isinstance(current, bool) and not isinstance(raw, bool):
            raise ValueError(f"{key} must be true or false, got {raw!r}")
        if isinstance(current, float) and isinstance(raw, int) and not isinstance(raw, bool):
            return float(raw)
        return raw
    value = raw.strip()
    try:
        if isinstance(current, bool) or text == "bool":
            lowered = value.lower()
            if lowered in ("true", "1", "yes", "on"):
                return True
            if lowered in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if value.lower() in ("none", "null") and ("None" in text or "Optional" in text):
            return None
        if isinstance(current, int) or text == "int":
            return int(float(value)) if float(value).is_integer() else int(value)
        if isinstance(current, float) or "float" in text:
            return float(value)
    except ValueError:
        raise ValueError(f"bad value {raw!r} for {key} (expected {text})") from None
    return value
