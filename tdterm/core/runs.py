"""A run's identity: what decides its result (:class:`RunConfig`), the record it ends with
(:class:`RunResult`), the key and hash a results database knows it by (:func:`run_key`,
:func:`config_hash`), what runs trained in one process share (:data:`STACK_KEYS`), and the
seeds of its episodes. Imports no torch, NumPy, simulator or database: everything above it --
the training loop, grids, the store, executors, reports -- reads a run from here.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

from tdterm.core.algorithms import learner_config, learner_overrides
from tdterm.core.hyperparameters import DEFAULTS, config_dict
from tdterm.core.plugins import module_names
from tdterm.core.task_table import TRUNCATION_MODES

__all__ = [
    "MAX_SEED",
    "STACK_KEYS",
    "RunConfig",
    "RunResult",
    "SeedGroup",
    "StackMember",
    "check_count",
    "check_group",
    "check_lam",
    "check_seed",
    "check_truncation",
    "config_hash",
    "episode_seed",
    "is_one_cell",
    "member_key",
    "plugin_modules",
    "read_seed_group",
    "run_key",
    "stack_key",
    "test_seed",
]

# How a run ended: trained to its budget, or stopped as diverged (a stored "diverged" run is
# "done" in the queue, with its diverged_episode set).
ResultStatus = Literal["done", "diverged"]

# Seeds every results backend stores alike: runs.seed is a 32-bit INTEGER on PostgreSQL.
MAX_SEED = 2**31 - 1


def check_seed(seed: Any, name: str = "seed") -> None:
    """A run's seed: what every results database stores."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ValueError(
            f"{name} must be an integer in [0, {MAX_SEED}] (2**31 - 1, what every results "
            f"database stores), got {seed!r}"
        )


def check_count(name: str, value: Any, *, optional: bool = False) -> None:
    """A budget: episodes, test episodes or env steps (``optional``: None means no limit)."""
    if optional and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def check_lam(lam: Any, name: str = "lam") -> None:
    """The underest handler's lambda."""
    if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not 0 <= lam <= 1:
        raise ValueError(f"{name} must lie in [0, 1], got {lam!r}")


def check_truncation(truncation: Any) -> None:
    if truncation not in TRUNCATION_MODES:
        raise ValueError(f"unknown truncation {truncation!r}; known: {', '.join(TRUNCATION_MODES)}")


@dataclass(frozen=True)
class RunConfig:
    """Everything that decides a run's result."""

    algorithm: str
    handler: str
    task: str
    sign: str
    seed: int
    episodes: int
    max_steps: int | None = None  # stop training early at this many env steps
    test_episodes: int = 100
    truncation: str = "terminal"
    lam: float = 0.5
    overrides: Mapping[str, Any] = field(default_factory=dict)  # learner hyperparameters
    handler_modules: tuple[str, ...] = ()  # plug-in modules to import for the handler (tdterm.core.plugins)
    # A task a grid spec defined ([task.NAME]: tdterm.core.task_table.define_task), carried by each of
    # its runs so that every process rebuilds the same task; None for a registered task.
    task_definition: Mapping[str, Any] | None = None
    task_modules: tuple[str, ...] = ()  # plug-in modules to import for the task (tdterm.core.plugins)
    # The generation of learner defaults it was made under (tdterm.core.hyperparameters.DEFAULTS):
    # a stored run without one is of generation 1. Kept as the earliest generation that trains
    # it alike, so that a run no later default touches is the run it always was.
    defaults: int = DEFAULTS

    def __post_init__(self) -> None:
        generation = self.defaults
        if isinstance(generation, bool) or not isinstance(generation, int) or not 1 <= generation <= DEFAULTS:
            raise ValueError(
                f"defaults must be a generation of learner defaults in [1, {DEFAULTS}], got {generation!r}"
            )
        mine = learner_overrides(self.algorithm, self.overrides, generation)
        for earlier in range(1, generation):
            if learner_overrides(self.algorithm, self.overrides, earlier) == mine:
                object.__setattr__(self, "defaults", earlier)
                break

    def learner_overrides(self) -> dict:
        """Its overrides with the fields whose default changed after its generation pinned at
        that generation's values: what to apply to today's defaults to train it."""
        return learner_overrides(self.algorithm, self.overrides, self.defaults)

    def hyperparameters(self) -> dict:
        """The learner's full hyperparameters after overrides."""
        return config_dict(learner_config(self.algorithm, self.learner_overrides()))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["overrides"] = dict(self.overrides)
        # A run without plug-ins or a defined task keeps the config (and hash) it always had.
        for key in ("handler_modules", "task_modules"):
            if getattr(self, key):
                d[key] = list(getattr(self, key))
            else:
                del d[key]
        if self.defaults == 1:
            del d["defaults"]
        if self.task_definition is None:
            del d["task_definition"]
        else:
            d["task_definition"] = json.loads(json.dumps(self.task_definition))
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunConfig:
        """The run a configuration (:meth:`to_dict`, maybe read from a database) describes; a
        malformed one is a ValueError (or TypeError) naming the field, before anything is
        imported. Module lists are read by :func:`tdterm.core.plugins.module_names` alone."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a run's configuration is a JSON object, got {type(d).__name__}")
        overrides = d.get("overrides")
        if overrides is not None and not isinstance(overrides, Mapping):
            raise ValueError(f"overrides must be a JSON object, got {type(overrides).__name__}")
        definition = d.get("task_definition")
        if definition is not None and not isinstance(definition, Mapping):
            raise ValueError(f"task_definition must be a JSON object, got {type(definition).__name__}")
        return cls(**{**d, "overrides": dict(overrides or {}),
                      "handler_modules": module_names(d.get("handler_modules"), "handler_modules"),
                      "task_modules": module_names(d.get("task_modules"), "task_modules"),
                      "defaults": d.get("defaults", 1)})  # fmt: skip


def plugin_modules(config: Mapping[str, Any]) -> list[str]:
    """The modules a run's configuration (a RunConfig as a dict, maybe read from a database)
    would have a process import by name: its handler and task modules, and every module a
    defined task names as ``module:Name`` -- its env id (Gymnasium imports the module) or any
    string among its keyword arguments (a compatibility env such as ``GymV26Environment-v0``
    makes the env id its ``env_id`` names). Module lists are read by
    :func:`tdterm.core.plugins.module_names`: a malformed one is a
    :class:`~tdterm.core.plugins.PluginError`, never a list of names to import."""
    if not isinstance(config, Mapping):
        raise ValueError(f"a run's configuration is a JSON object, got {type(config).__name__}")
    out: list[str] = []
    for key in ("handler_modules", "task_modules"):
        out += module_names(config.get(key), key)
    definition = config.get("task_definition")
    if definition is not None and not isinstance(definition, Mapping):
        raise ValueError(f"task_definition must be a JSON object, got {type(definition).__name__}")
    if isinstance(definition, Mapping):
        out += [name.split(":", 1)[0] for name in _strings(definition) if _names_a_module(name)]
    return list(dict.fromkeys(out))


def _strings(value: Any, depth: int = 0):
    """Every string in a JSON value (keys of objects included), at most 32 levels deep."""
    if depth > 32:
        raise ValueError("task_definition is nested more than 32 levels deep")
    if isinstance(value, str):
        yield value
    elif isinstance(value, Mapping):
        for k, v in value.items():
            yield str(k)
            yield from _strings(v, depth + 1)
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from _strings(v, depth + 1)


def _names_a_module(text: str) -> bool:
    """``text`` written ``module:Name`` (Gymnasium's way of naming an env in a module it imports)."""
    head, colon, tail = text.partition(":")
    return bool(colon and tail and head) and all(part.isidentifier() for part in head.split("."))


@dataclass
class RunResult:
    config: dict
    hyperparameters: dict
    code_version: str
    status: ResultStatus
    test_median: float | None
    test_returns: list[float]
    episodes: int
    env_steps: int
    train_seconds: float
    learning_curve: list[float]
    diverged_episode: int | None = None
    diverged_reason: str | None = None
    resumed_from_episode: int | None = None  # the checkpoint's episode, if it continued one
    # What was trained with it in one process, if anything: the seeds of its cell, or (a stack
    # across cells) each member's [handler, sign, seed, config hash] (read: read_seed_group).
    seed_group: list | None = None
    handler_source: dict | None = None  # where its handler came from: module, distribution, version
    diagnostics: dict | None = None  # per-episode diagnostics, compacted (tdterm.core.diagnostics)
    provenance: dict | None = None  # the versions, CPU and OS it ran with (tdterm.core.provenance)
    policy: bytes | None = None  # the final policy (tdterm.train.policy), a torch.save file

    def to_dict(self) -> dict:
        """JSON-able: the policy's bytes as base64 text."""
        d = dataclasses.asdict(self)
        if self.policy is not None:
            d["policy"] = base64.b64encode(self.policy).decode("ascii")
        return d

    @staticmethod
    def policy_bytes(d: Mapping[str, Any]) -> bytes | None:
        """The policy of a result dict (:meth:`to_dict`), as bytes."""
        text = d.get("policy")
        return None if text is None else base64.b64decode(text)


def run_key(config: RunConfig) -> tuple[str, str, str, str, int, str]:
    """(algorithm, handler, task, sign, seed, hash of everything else that changes the result:
    the budget, truncation, lambda, hyperparameters and, where present, the task's definition
    and the plug-in modules)."""
    rest: dict[str, Any] = {
        "episodes": config.episodes,
        "max_steps": config.max_steps,
        "test_episodes": config.test_episodes,
        "truncation": config.truncation,
        "lam": config.lam,
        "hyperparameters": config.hyperparameters(),
    }
    # What builds its task and handler, where anything does beyond the name: a spec-defined
    # task's definition and the plug-in modules (absent for the rest, whose hash stays as it was).
    if config.task_definition is not None:
        rest["task_definition"] = json.loads(json.dumps(config.task_definition, default=str))
    for key in ("handler_modules", "task_modules"):
        if getattr(config, key):
            rest[key] = list(getattr(config, key))
    return (config.algorithm, config.handler, config.task, config.sign, config.seed, config_hash(rest))


def config_hash(config: Mapping[str, Any]) -> str:
    """A short stable hash of a JSON-able mapping."""
    blob = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


# What runs trained in one process must share: the networks' shapes and every learner setting
# (a stack's members differ in seed, handler, sign, lambda, truncation and budget).
STACK_KEYS = ("algorithm", "task", "overrides", "defaults", "handler_modules", "task_definition", "task_modules")


def check_group(configs: Sequence[RunConfig]) -> None:
    """Runs trained together share their algorithm, task, learner settings and plug-ins; each
    run at most once."""
    if not configs:
        raise ValueError("a group needs at least one run")
    first = configs[0].to_dict()
    for config in configs[1:]:
        other = config.to_dict()
        if stack_key(other) == stack_key(first):
            continue
        differ = [k for k in STACK_KEYS if first.get(k) != other.get(k)]
        if differ:
            raise ValueError(
                f"runs trained together must share {', '.join(STACK_KEYS)}; these differ in {', '.join(differ)}"
            )
    keys = [json.dumps(c.to_dict(), sort_keys=True) for c in configs]
    if len(set(keys)) != len(keys):
        raise ValueError(f"a group lists a run twice: seeds {[c.seed for c in configs]}")


def stack_key(config: Mapping[str, Any]) -> str:
    """What a run (a RunConfig as a dict) must share with the runs it is trained with."""
    return json.dumps({k: config.get(k) for k in STACK_KEYS}, sort_keys=True, default=str)


def is_one_cell(configs: Sequence[RunConfig]) -> bool:
    """Whether the runs are seeds of one grid cell (equal but for the seed)."""
    first = {k: v for k, v in configs[0].to_dict().items() if k != "seed"}
    return all({k: v for k, v in c.to_dict().items() if k != "seed"} == first for c in configs[1:])


def member_key(config: RunConfig) -> list:
    """A member of a stack across cells, as its result records it: [handler, sign, seed,
    config hash] -- with the algorithm and task the stack shares, a run's key."""
    _, handler, _, sign, seed, digest = run_key(config)
    return [handler, sign, seed, digest]


class StackMember(NamedTuple):
    """A member of a stack across cells, read from a stored seed group (:func:`member_key`)."""

    handler: str
    sign: str
    seed: int
    config_hash: str


@dataclass(frozen=True)
class SeedGroup:
    """A stored ``seed_group`` read (:func:`read_seed_group`): what a run trained with in one
    process, itself included -- a stack of one cell's ``seeds``, or a stack across cells'
    ``members``; both empty where it trained alone."""

    seeds: tuple[int, ...] = ()
    members: tuple[StackMember, ...] = ()

    def __len__(self) -> int:
        return len(self.seeds) or len(self.members)


def read_seed_group(value: object) -> SeedGroup:
    """A stored ``seed_group`` (None, a list of seeds, or a list of :func:`member_key` lists)
    read; a ValueError, saying what it is not, where it is none of them."""
    if value is None or value == []:
        return SeedGroup()
    if not isinstance(value, list):
        raise ValueError("is not a list")
    if isinstance(value[0], list):
        if not all(
            isinstance(m, list) and len(m) == 4 and isinstance(m[0], str) and isinstance(m[1], str)
            and isinstance(m[2], int) and not isinstance(m[2], bool) and isinstance(m[3], str)
            for m in value
        ):  # fmt: skip
            raise ValueError("is not a list of [handler, sign, seed, hash]")
        return SeedGroup(members=tuple(StackMember(*key) for key in value))
    if not all(isinstance(seed, int) and not isinstance(seed, bool) for seed in value):
        raise ValueError("is not a list of seeds")
    return SeedGroup(seeds=tuple(value))


def _seed(*parts: int) -> int:
    import numpy as np  # NumPy loads with the first episode: a read-only command reads no seed

    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def episode_seed(seed: int, episode: int) -> int:
    """The seed of a run's training episode ``episode``'s env reset."""
    return _seed(seed, 0, episode)


def test_seed(seed: int, index: int) -> int:
    """The seed of a run's test episode ``index``'s env reset."""
    return _seed(seed, 1, index)
