"""The learners' hyperparameters, and what reads them without training: torch-free, so
that the grid's driver and the read-only commands can check a grid without importing it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

PRECISIONS = ("fp32", "bf16")

# The generation of defaults a new run is made with. A run stores the generation it was made
# under (RunConfig.defaults; a run stored without one is of generation 1), so that a stored run
# trains, hashes and verifies as it did when a later generation changes a default. A field whose
# default changed in generation N is written ``hp(new, ..., neutral=old, since=N)``.
#   1: the defaults up to and including tdterm 0.1.0+a24f04a.
#   2: PPO normalizes observations and scales rewards (normalize_obs=true,
#      normalize_reward=true; measured: docs/benchmarks.md, "PPO normalization").
DEFAULTS = 2


class Diverged(RuntimeError):
    """Losses or values became non-finite or left the value bounds by far."""


# What a field holds: an integer, a finite number, true or false, or one of a list of choices
# (and, where the domain is optional, None too).
DomainKind = Literal["int", "float", "bool", "choice"]


@dataclass(frozen=True)
class Domain:
    """The values a field may take: ``kind`` (:data:`DomainKind`); for a number ``low`` and
    ``high`` (None: unbounded) and ``ends`` ("[" / "]" inclusive, "(" / ")" exclusive); for a
    choice its ``choices``; ``optional``: None is a value too."""

    kind: DomainKind
    low: float | None = None
    high: float | None = None
    ends: str = "[]"
    choices: tuple[str, ...] = ()
    optional: bool = False

    def describe(self) -> str:
        if self.kind == "bool":
            return "true or false"
        if self.kind == "choice":
            return "one of " + ", ".join(repr(c) for c in self.choices)
        noun = "an integer" if self.kind == "int" else "a finite number"
        if self.low is None and self.high is None:
            return noun + (" or none" if self.optional else "")
        left = "(-inf, " if self.low is None else f"{self.ends[0]}{self.low}, "
        right = "inf)" if self.high is None else f"{self.high}{self.ends[1]}"
        return f"{noun} in {left}{right}"

    def admits(self, value: Any) -> bool:
        if self.kind == "bool":
            return isinstance(value, bool)
        if self.kind == "choice":
            return value in self.choices
        if self.optional and value is None:
            return True
        if self.kind == "int":
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if ok and self.low is not None:
            ok = value >= self.low if self.ends[0] == "[" else value > self.low
        if ok and self.high is not None:
            ok = value <= self.high if self.ends[1] == "]" else value < self.high
        return ok


_NO_NEUTRAL = object()


def hp(default: Any, doc: str, domain: Domain, neutral: Any = _NO_NEUTRAL, since: int = 1) -> Any:
    """A hyperparameter: its default, its one-line doc and the values it may take -- the one
    place each is written, read by the checks, ``tdterm config`` and the README's tables.

    ``neutral``: for a field added after runs were stored, the value that trains as those runs
    did; a config holding it leaves the field out of :func:`config_dict`, so that those runs'
    stored hyperparameters and configuration hashes stay what they were.

    ``since``: the generation of defaults (:data:`DEFAULTS`) from which ``default`` holds;
    runs of an earlier generation train with ``neutral``."""
    if since > 1 and neutral is _NO_NEUTRAL:
        raise ValueError("a default that changed in a later generation needs the neutral value runs had before")
    meta = {"doc": doc, "domain": domain, "neutral": neutral, "since": since}
    return dataclasses.field(default=default, metadata=meta)


def pinned(config: Any, generation: int) -> dict:
    """The fields whose default changed after ``generation``, at the values runs of that
    generation had (their neutral values): what a run of that generation trains with unless it
    sets them itself."""
    return {
        f.name: f.metadata["neutral"] for f in dataclasses.fields(config) if f.metadata.get("since", 1) > generation
    }


def config_dict(config: Any) -> dict:
    """A hyperparameter dataclass as a dict, without the later fields at their neutral values
    (what a run stores and its hash reads)."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        neutral = f.metadata.get("neutral", _NO_NEUTRAL)
        if neutral is _NO_NEUTRAL or value != neutral:
            out[f.name] = value
    return out


def with_neutral_fields(config: Any, stored: Mapping[str, Any]) -> dict:
    """Stored hyperparameters (a :func:`config_dict`) with the fields it left out at their
    neutral values written back in: what the run trained with, so that a run stored before a
    field existed and one that set it compare field by field (reports, ``--where``, export)."""
    out = dict(stored)
    for f in dataclasses.fields(config):
        neutral = f.metadata.get("neutral", _NO_NEUTRAL)
        if neutral is not _NO_NEUTRAL and f.name not in out:
            out[f.name] = neutral
    return out


# Fields both learners have, written once.
GAMMA = Domain("float", 0.0, 1.0, "()")  # 1 would make the value bounds r / (1 - gamma) infinite
POSITIVE = Domain("float", 0.0, None, "()")
AT_LEAST_1 = Domain("int", 1)
BOOL = Domain("bool")
PRECISION = Domain("choice", choices=PRECISIONS)
VALUE_BOUNDS_DOC = "clamp V, V' and the targets to the range the reward allows (README: value bounds)"
PRECISION_DOC = "bf16: bf16 matrix products, fp32 weights and optimizer state; auto in a grid: bf16 where faster"
ENGINES = ("fast", "autograd")
ENGINE = Domain("choice", choices=ENGINES)
ENGINE_DOC = "autograd: the losses as written, through torch's autograd (slower; where to try a loss first)"


@dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters: one set of defaults for every task, handler and sign."""

    gamma: float = hp(0.99, "discount factor", GAMMA)
    hidden: int = hp(256, "width of the two ReLU hidden layers of the actor and of each critic", AT_LEAST_1)
    lr: float = hp(3e-4, "Adam step size of the actor, the critics and the temperature", POSITIVE)
    batch_size: int = hp(256, "transitions per gradient step", AT_LEAST_1)
    buffer_size: int = hp(1_000_000, "replay capacity (a ring: the oldest transitions leave first)", AT_LEAST_1)
    learning_starts: int = hp(5_000, "env steps of uniform random actions before the first update", Domain("int", 0))
    updates_per_step: int = hp(1, "gradient steps per env step once learning has started", AT_LEAST_1)
    tau: float = hp(0.005, "Polyak factor of the target critics", Domain("float", 0.0, 1.0, "(]"))
    init_alpha: float = hp(1.0, "initial entropy temperature", POSITIVE)
    target_entropy: float | None = hp(None, "the temperature's target entropy; none: -(action dimension)",
                                         Domain("float", optional=True))  # fmt: skip
    value_bounds: bool = hp(True, VALUE_BOUNDS_DOC, BOOL)
    precision: str = hp("fp32", PRECISION_DOC, PRECISION)
    divergence_factor: float = hp(100.0, "stop as diverged when |mean Q| exceeds this times the bounds", POSITIVE)
    # Added after runs were stored: "fast" (gradients by hand) is what they trained with.
    engine: str = hp("fast", ENGINE_DOC, ENGINE, neutral="fast")


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters: one set of defaults for every task, handler and sign."""

    gamma: float = hp(0.99, "discount factor", GAMMA)
    gae_lambda: float = hp(0.95, "GAE's trace decay", Domain("float", 0.0, 1.0, "[]"))
    hidden: int = hp(64, "width of the two tanh hidden layers of the policy and of the value net", AT_LEAST_1)
    n_steps: int = hp(2048, "env steps per rollout (one update per rollout)", AT_LEAST_1)
    epochs: int = hp(10, "passes over each rollout", AT_LEAST_1)
    minibatch_size: int = hp(64, "transitions per gradient step", AT_LEAST_1)
    lr: float = hp(3e-4, "Adam step size", POSITIVE)
    adam_eps: float = hp(1e-5, "Adam's epsilon (Stable-Baselines3's PPO value)", POSITIVE)
    clip_range: float = hp(0.2, "PPO's clip of the probability ratio", POSITIVE)
    ent_coef: float = hp(0.0, "weight of the entropy bonus", Domain("float", 0.0, None, "[)"))
    vf_coef: float = hp(0.5, "weight of the value loss", Domain("float", 0.0, None, "[)"))
    max_grad_norm: float = hp(0.5, "clip of the global gradient norm", POSITIVE)
    init_log_std: float = hp(0.0, "initial log standard deviation of the Gaussian policy", Domain("float"))
    normalize_advantage: bool = hp(True, "normalize the advantages of each minibatch", BOOL)
    value_bounds: bool = hp(True, VALUE_BOUNDS_DOC, BOOL)
    precision: str = hp("fp32", PRECISION_DOC, PRECISION)
    divergence_factor: float = hp(100.0, "stop as diverged when |mean V| exceeds this times the bounds", POSITIVE)
    normalize_obs: bool = hp(True, "normalize observations by a running mean and variance (README: normalization)",
                             BOOL, neutral=False, since=2)  # fmt: skip
    obs_clip: float = hp(10.0, "clip of the normalized observations", POSITIVE, neutral=10.0)
    normalize_reward: bool = hp(True, "divide rewards by a running std of the discounted return (never shifted)",
                                BOOL, neutral=False, since=2)  # fmt: skip
    reward_clip: float = hp(10.0, "clip of the scaled rewards", POSITIVE, neutral=10.0)
    engine: str = hp("fast", ENGINE_DOC, ENGINE, neutral="fast")


def fields_table(config: Any) -> list[dict]:
    """Each field of a hyperparameter dataclass (or its class): name, type, default, range and
    doc -- what ``tdterm config`` prints and the README's tables show -- and the generation of
    defaults its default holds ``since``, with the default runs had ``before`` it."""
    rows = []
    for f in dataclasses.fields(config):
        domain = f.metadata["domain"]
        rows.append({"field": f.name, "kind": domain.kind, "default": f.default,
                     "range": domain.describe(), "doc": f.metadata["doc"], "since": f.metadata.get("since", 1),
                     "before": f.metadata.get("neutral")})  # fmt: skip
    return rows


def check_config(config: Any) -> Any:
    """Raise ValueError naming the field and its allowed range for any field out of it."""
    for f in dataclasses.fields(config):
        domain = f.metadata["domain"]
        value = getattr(config, f.name)
        if not domain.admits(value):
            raise ValueError(f"{type(config).__name__}.{f.name} must be {domain.describe()}, got {value!r}")
    return config


def apply_overrides(config: Any, overrides: Mapping[str, Any] | None) -> Any:
    """A copy of a hyperparameter dataclass with fields replaced; strings are parsed by the
    field's kind."""
    if not overrides:
        return config
    fields = {f.name: f for f in dataclasses.fields(config)}
    changes: dict[str, Any] = {}
    for key, raw in overrides.items():
        if key not in fields:
            raise ValueError(f"unknown {type(config).__name__} field {key!r}; known fields: {', '.join(fields)}")
        changes[key] = _coerce(key, raw, fields[key].metadata["domain"])
    return dataclasses.replace(config, **changes)


def _coerce(key: str, raw: Any, domain: Domain) -> Any:
    """``raw`` as a value of a field of ``domain`` (a string from ``--set`` is parsed; other
    values pass, an int becoming a float where the field is one)."""
    kind = domain.kind
    if not isinstance(raw, str):
        if kind == "bool" and not isinstance(raw, bool):
            raise ValueError(f"{key} must be true or false, got {raw!r}")
        if kind == "float" and isinstance(raw, int) and not isinstance(raw, bool):
            return float(raw)
        return raw
    value = raw.strip()
    try:
        if kind == "bool":
            lowered = value.lower()
            if lowered in ("true", "1", "yes", "on"):
                return True
            if lowered in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if value.lower() in ("none", "null") and domain.optional:
            return None
        if kind == "int":
            return int(float(value)) if float(value).is_integer() else int(value)
        if kind == "float":
            return float(value)
    except ValueError:
        expected = {"bool": "true or false", "int": "an integer", "float": "a number"}.get(kind, kind)
        expected += " or none" if domain.optional else ""
        raise ValueError(f"bad value {raw!r} for {key} (expected {expected})") from None
    return value
