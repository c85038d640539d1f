"""One run: seed -> train N episodes -> test the deterministic policy -> a result record.

Protocol (paper, section IV): train for a number of episodes, then report the median
return of 100 test episodes on the task's original reward. Every source of randomness is
seeded from the run's seed: each training episode's env reset is seeded from (seed,
episode), test episodes from (seed, test index), so a run resumed from a checkpoint at an
episode boundary ends with the result an uninterrupted run gives.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from . import __version__
from .diagnostics import compact
from .files import atomic_write, remove_stale_temps
from .handlers import get_handler
from .provenance import provenance
from .task_table import TRUNCATION_MODES, get_task, reward_offset

__all__ = [
    "RunConfig",
    "RunResult",
    "Stopped",
    "budget_warnings",
    "check_group",
    "code_version",
    "is_one_cell",
    "load_checkpoint",
    "train",
    "train_group",
]


@dataclass(frozen=True)
class RunConfig:
    """Everything that decides a run's result."""

    algorithm: str
    handler: str
    task: str
    sign: str
    seed: int
    episodes: int
    max_steps: Optional[int] = None  # stop training early at this many env steps
    test_episodes: int = 100
    truncation: str = "terminal"
    lam: float = 0.5
    overrides: Mapping[str, Any] = field(default_factory=dict)  # learner hyperparameters
    handler_modules: tuple[str, ...] = ()  # plug-in modules to import for the handler (tdterm.plugins)

    def validate(self) -> None:
        from .learners import learner_config
        from .store.models import MAX_SEED

        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= MAX_SEED:
            raise ValueError(
                f"seed must be an integer in [0, {MAX_SEED}] (2**31 - 1, what every results "
                f"database stores), got {self.seed!r}"
            )
        for key in ("episodes", "test_episodes"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{key} must be an integer, got {value!r}")
        if self.max_steps is not None and (isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int)):
            raise ValueError(f"max_steps must be an integer, got {self.max_steps!r}")
        if isinstance(self.lam, bool) or not isinstance(self.lam, (int, float)) or self.lam != self.lam:
            raise ValueError(f"lam must be a number in [0, 1], got {self.lam!r}")
        from .plugins import load_handler_plugins

        load_handler_plugins(self.handler_modules)
        get_handler(self.handler)
        get_task(self.task)
        reward_offset(self.task, self.sign)
        learner_config(self.algorithm, self.overrides)
        if self.truncation not in TRUNCATION_MODES:
            raise ValueError(f"unknown truncation {self.truncation!r}; known: {', '.join(TRUNCATION_MODES)}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be at least 1, got {self.episodes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {self.max_steps}")
        if self.test_episodes < 1:
            raise ValueError(f"test_episodes must be at least 1, got {self.test_episodes}")
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"lam must lie in [0, 1], got {self.lam}")

    def hyperparameters(self) -> dict:
        """The learner's full hyperparameters after overrides."""
        from .learners import learner_config

        return dataclasses.asdict(learner_config(self.algorithm, self.overrides))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["overrides"] = dict(self.overrides)
        if self.handler_modules:
            d["handler_modules"] = list(self.handler_modules)
        else:
            del d["handler_modules"]  # a run without plug-ins keeps the config it always had
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "RunConfig":
        return cls(**{**d, "overrides": dict(d.get("overrides") or {}),
                      "handler_modules": tuple(d.get("handler_modules") or ())})  # fmt: skip


@dataclass
class RunResult:
    config: dict
    hyperparameters: dict
    code_version: str
    status: str  # "done" or "diverged"
    test_median: Optional[float]
    test_returns: list[float]
    episodes: int
    env_steps: int
    train_seconds: float
    learning_curve: list[float]
    diverged_episode: Optional[int] = None
    diverged_reason: Optional[str] = None
    resumed_from_episode: Optional[int] = None  # the checkpoint's episode, if it continued one
    # What was trained with it in one process, if anything: the seeds of its cell, or (a stack
    # across cells) each member's [handler, sign, seed, config hash].
    seed_group: Optional[list] = None
    handler_source: Optional[dict] = None  # where its handler came from: module, distribution, version
    diagnostics: Optional[dict] = None  # per-episode diagnostics, compacted (tdterm.diagnostics)
    provenance: Optional[dict] = None  # the versions, CPU and OS it ran with (tdterm.provenance)
    policy: Optional[bytes] = None  # the final policy (tdterm.policy), a torch.save file

    def to_dict(self) -> dict:
        """JSON-able: the policy's bytes as base64 text."""
        d = dataclasses.asdict(self)
        if self.policy is not None:
            d["policy"] = base64.b64encode(self.policy).decode("ascii")
        return d

    @staticmethod
    def policy_bytes(d: Mapping[str, Any]) -> Optional[bytes]:
        """The policy of a result dict (:meth:`to_dict`), as bytes."""
        text = d.get("policy")
        return None if text is None else base64.b64decode(text)


def code_version() -> str:
    """The package version and, where the source is a git checkout, its commit (``.dirty``
    when tracked code -- the packages, migrations, pyproject.toml -- differs from it), so that
    every stored result names its code. Data files (a results database in the tree) do not
    count."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return __version__
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, timeout=5
        ).stdout.strip()
        dirty = subprocess.run(
            [
                "git",
                "-C",
                str(root),
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                "tdterm",
                "tdterm_cli",
                "migrations",
                "pyproject.toml",
            ],
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    if not commit:
        return __version__
    return f"{__version__}+{commit}" + (".dirty" if dirty else "")


def budget_warnings(configs: Sequence[RunConfig], result: Optional["RunResult"] = None) -> list[str]:
    """One line per distinct budget too small for the learner to update even once (the run
    would end as the untrained initial policy): PPO's first update waits for ``n_steps``
    env steps, SAC's for ``learning_starts``. Before a run the budget's most steps are
    checked; with ``result`` (one run), the steps it took."""
    from .learners import get_algorithm, learner_config

    lines, seen = [], set()
    for c in configs:
        # One check per distinct budget and learner (a grid repeats them over seeds and handlers).
        key = (c.algorithm, c.task, c.episodes, c.max_steps, json.dumps(dict(c.overrides), sort_keys=True, default=str))
        if result is None and key in seen:
            continue
        seen.add(key)
        spec = get_task(c.task)
        hp = learner_config(c.algorithm, c.overrides)
        name = get_algorithm(c.algorithm).first_update
        needed = max(getattr(hp, name), 1)
        if result is not None:
            if result.env_steps < needed:
                lines.append(
                    f"the run ended after {result.env_steps} env steps ({result.episodes} episodes), before "
                    f"the {needed} its first update needs ({name}): it tested an untrained policy"
                )
            continue
        most = c.episodes * spec.max_steps if c.max_steps is None else min(c.max_steps, c.episodes * spec.max_steps)
        if most < needed:
            lines.append(
                f"{c.algorithm} on {c.task}: {c.episodes} episodes"
                + (f" / {c.max_steps} steps" if c.max_steps else "")
                + f" give at most {most} env steps, fewer than the {needed} its first update needs "
                f"({name}): the run tests an untrained policy"
            )
    return lines


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def _episode_seed(seed: int, episode: int) -> int:
    return _seed(seed, 0, episode)


def _test_seed(seed: int, index: int) -> int:
    return _seed(seed, 1, index)


ProgressFn = Callable[[int, int, float], None]  # (episodes done, env steps, last return)
GroupProgressFn = Callable[[int, int, int, float], None]  # (member, episodes, env steps, return)


def train(
    config: RunConfig,
    *,
    progress: Optional[ProgressFn] = None,
    checkpoint_path: Optional[Path] = None,
    checkpoint_every: int = 0,
    checkpoint_seconds: float = 0.0,
    diagnostics: bool = True,
    tensorboard: Optional[Path] = None,
    stop: Optional[Callable[[], bool]] = None,
) -> RunResult:
    """Train and test one run. With ``checkpoint_path``, state is saved every
    ``checkpoint_every`` episodes (at most once in ``checkpoint_seconds`` of wall time) and a
    run finding a checkpoint there continues from it. ``diagnostics``, ``tensorboard`` and
    ``stop``: as :func:`train_group`."""
    member_progress = None if progress is None else (lambda m, e, s, r: progress(e, s, r))
    return train_group(
        [config],
        progress=member_progress,
        checkpoint_paths=None if checkpoint_path is None else [checkpoint_path],
        checkpoint_every=checkpoint_every,
        checkpoint_seconds=checkpoint_seconds,
        diagnostics=diagnostics,
        tensorboard=tensorboard,
        stop=stop,
    )[0]


# What runs trained in one process must share: the networks' shapes and every learner setting
# (a stack's members differ in seed, handler, sign, lambda, truncation and budget).
STACK_KEYS = ("algorithm", "task", "overrides", "handler_modules")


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


_MALLOC_TUNED = False


def tune_malloc() -> None:
    """Keep freed memory in the process instead of returning it to the kernel (glibc).

    An update allocates and frees activation tensors of a few MB each; above glibc's default
    mmap threshold each one is a fresh mmap whose pages fault in again on first touch.
    Measured on one SAC update: 15% of its time. A no-op where glibc is absent."""
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return
    _MALLOC_TUNED = True
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD: glibc's largest (32 MiB on 64-bit)
        libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD
        libc.mallopt(-2, 64 << 20)  # M_TOP_PAD
    except (OSError, AttributeError):
        pass


class Stopped(Exception):
    """:func:`train_group` stopped when asked to (its ``stop``): each run not yet done was
    checkpointed at its episode end and can continue from there (``members``: their places
    in the group)."""

    def __init__(self, members: Sequence[int]):
        super().__init__(f"stopped when asked to; members {list(members)} saved at their episode ends")
        self.members = list(members)


class _Member:
    """One seed's bookkeeping in the lockstep loop."""

    def __init__(self, config: RunConfig, env):
        self.config, self.env = config, env
        self.curve: list[float] = []
        self.diagnostics: list[dict] = []  # one row per episode (tdterm.diagnostics)
        self.env_steps, self.train_seconds, self.start_episode = 0, 0.0, 0
        self.obs = None
        self.episode_return = 0.0
        self.episode_steps = 0
        self.diverged: Optional[tuple[int, str]] = None
        self.done = False

    def budget_left(self) -> bool:
        return self.config.max_steps is None or self.env_steps < self.config.max_steps

    def reset(self) -> None:
        self.obs, _ = self.env.reset(seed=_episode_seed(self.config.seed, len(self.curve)))
        self.episode_return = 0.0
        self.episode_steps = 0


def train_group(
    configs: Sequence[RunConfig],
    *,
    progress: Optional[GroupProgressFn] = None,
    checkpoint_paths: Optional[Sequence[Optional[Path]]] = None,
    checkpoint_every: int = 0,
    on_result: Optional[Callable[[int, "RunResult"], None]] = None,
    diagnostics: bool = True,
    tensorboard: Optional[Path] = None,
    checkpoint_seconds: float = 0.0,
    stop: Optional[Callable[[], bool]] = None,
) -> list[RunResult]:
    """Train and test several runs in one process, in lockstep: seeds of one grid cell, or
    runs of one task and learner setting from several cells (:func:`check_group`).

    Every member steps its own environment once per iteration and one batched update then
    serves all of them (SAC; PPO's seeds take turns). Each member is checkpointed on its own,
    at its own episode boundaries, to its own path, and continues from there: any subset of
    seeds can be resumed together. A member that reaches its budget is tested at once and
    handed to ``on_result`` while the others go on. A member due a checkpoint (every
    ``checkpoint_every`` episodes) skips it while less than ``checkpoint_seconds`` of wall time
    have passed since its last one: runs of short episodes (an agent that ends each episode at
    once) would otherwise spend more time saving than training. When a checkpoint is taken
    changes no number of the run.

    ``diagnostics`` records the learner's diagnostics per episode (they change no number of
    the run); ``tensorboard`` (a folder) also writes them live as TensorBoard event files,
    one subfolder per run (:func:`tdterm.tensorboard.run_folder`).

    ``stop`` (asked at each episode end): once it returns True, each member still training is
    checkpointed at its next episode end (where it has a checkpoint path), whatever the
    schedule, and steps no more; when none is left, :class:`Stopped` is raised (members done
    by then were handed to ``on_result``). A member continues from that checkpoint as from
    any other, to the numbers of an unbroken run.
    """
    check_group(configs)
    for config in configs:
        config.validate()
    # Members that need V(s) first: a stack's target passes go by runs of such members.
    order = sorted(range(len(configs)), key=lambda m: not get_handler(configs[m].handler).uses_value)
    if order == list(range(len(configs))):
        return _train_group(configs, progress, checkpoint_paths, checkpoint_every, checkpoint_seconds, on_result,
                            diagnostics, tensorboard, stop)  # fmt: skip
    paths = None if checkpoint_paths is None else [checkpoint_paths[m] for m in order]
    results = _train_group(
        [configs[m] for m in order],
        None if progress is None else (lambda m, *a: progress(order[m], *a)),
        paths,
        checkpoint_every,
        checkpoint_seconds,
        None if on_result is None else (lambda m, r: on_result(order[m], r)),
        diagnostics,
        tensorboard,
        stop,
    )
    out: list = [None] * len(configs)
    for position, m in enumerate(order):
        out[m] = results[position]
    return out


def _train_group(
    configs, progress, checkpoint_paths, checkpoint_every, checkpoint_seconds, on_result, diagnostics, tensorboard, stop
):
    import torch
    from threadpoolctl import threadpool_limits

    from .learners import Diverged, make_members
    from .learners.base import Transitions
    from .tasks import make_env

    tune_malloc()
    torch.set_num_threads(1)
    # NumPy's BLAS (acting, PPO's minibatches) too: by default it keeps a thread per core.
    # (Start the process with OMP_NUM_THREADS=1 as well, as the CLI and the grid's workers
    # do: a SAC update ran 8-12% slower without it, even with both limits set here.)
    threadpool_limits(1, user_api="blas")
    # Subnormal floats (Adam's second moments of tiny gradients) cost x86 cores a microcode
    # assist per operation: measured, fused Adam took 4x longer on a SAC run. Flush them to 0.
    torch.set_flush_denormal(True)
    torch.manual_seed(configs[0].seed)
    n = len(configs)
    paths = list(checkpoint_paths) if checkpoint_paths is not None else [None] * n
    if len(paths) != n:
        raise ValueError(f"{n} runs but {len(paths)} checkpoint paths")
    last_saved = [time.perf_counter()] * n  # when each member's last checkpoint was written
    c0 = configs[0]
    spec = get_task(c0.task)
    members = [_Member(config, make_env(config.task, config.sign, truncation=config.truncation)) for config in configs]
    space = members[0].env
    obs_dim = int(np.prod(space.observation_space.shape))
    act_dim = int(np.prod(space.action_space.shape))
    one_cell = is_one_cell(configs)
    learner = make_members(
        c0.algorithm,
        obs_dim,
        act_dim,
        handler=c0.handler if one_cell else [c.handler for c in configs],
        lam=c0.lam if one_cell else [c.lam for c in configs],
        seeds=[c.seed for c in configs],
        overrides=c0.overrides,
        budget_steps=max(c.max_steps or c.episodes * spec.max_steps for c in configs),
    )

    learner.set_diagnostics(diagnostics)
    for m, (member, path) in enumerate(zip(members, paths)):
        state = load_checkpoint(path, member.config) if path is not None else None
        if state is not None:
            learner.load_member(m, state["learner"])
            member.curve = list(state["curve"])
            # (A checkpoint from before diagnostics has none: its episodes get empty rows.)
            member.diagnostics = list(state.get("diagnostics") or [{} for _ in member.curve])
            member.env_steps, member.train_seconds = state["env_steps"], state["train_seconds"]
            member.start_episode = len(member.curve)
    writers = None
    if tensorboard is not None:
        from .tensorboard import RunWriters

        writers = RunWriters(tensorboard, configs)

    results: list[Optional[RunResult]] = [None] * n
    active = np.ones(n, bool)
    # What each result records of its group: the seeds (one cell), or each member's key.
    group: list = [c.seed for c in configs] if one_cell else [member_key(c) for c in configs]

    def finish(m: int) -> None:
        member = members[m]
        member.done = True
        active[m] = False
        learner.retire(m)
        results[m] = _result(member, lambda o: learner.act_member(m, o), group)
        if member.diverged is None:
            results[m].policy = learner.member_policy(m, member.env, member.config.to_dict())
        member.env.close()
        if writers is not None:
            writers.close(m)
        if on_result is not None:
            on_result(m, results[m])

    for m, member in enumerate(members):
        if len(member.curve) >= member.config.episodes or not member.budget_left():
            finish(m)
        else:
            member.reset()

    obs = np.zeros((n, obs_dim), np.float32)
    next_obs = np.zeros((n, obs_dim), np.float32)
    rewards = np.zeros(n, np.float32)
    terminated = np.zeros(n, bool)
    truncated = np.zeros(n, bool)
    live = [m for m in range(n) if active[m]]  # the members still training
    parked: list[int] = []  # members stopped (on ``stop``) at a checkpointed episode end
    while live:
        # Training time: a member's clock runs through every step of the lockstep loop and
        # the episode ends' bookkeeping and env resets; checkpoints and tests stop it.
        started = time.perf_counter()
        for m in live:
            obs[m] = members[m].obs
        actions = learner.act(obs, active)
        infos: list = [None] * n
        for m in live:
            o, r, te, tr, infos[m] = members[m].env.step(actions[m])
            next_obs[m], rewards[m], terminated[m], truncated[m] = o, r, te, tr
        learner.observe(Transitions(obs, actions, rewards, next_obs, terminated, truncated), active)
        untimed = 0.0
        ending, parking = [], False
        for m in live:
            member = members[m]
            member.episode_return += infos[m]["original_reward"]
            member.env_steps += 1
            member.episode_steps += 1
            member.obs = next_obs[m].copy()
            if terminated[m] or truncated[m] or not member.budget_left():
                ending.append(m)
        finishing = []
        for m in ending:
            member = members[m]
            member.curve.append(member.episode_return)
            episode = len(member.curve)
            if diagnostics:
                row = {
                    "episode": episode,
                    "env_steps": member.env_steps,
                    "return": member.episode_return,
                    "length": member.episode_steps,
                    **learner.episode_diagnostics(m),
                }
                member.diagnostics.append(row)
                if writers is not None:
                    writers.write(m, row)
            try:
                learner.check_divergence(m)
            except Diverged as exc:
                member.diverged = (episode, str(exc))
                finishing.append(m)
                continue
            if progress is not None:
                progress(m, episode, member.env_steps, member.episode_return)
            if episode >= member.config.episodes or not member.budget_left():
                finishing.append(m)
                continue
            path = paths[m]
            due = path is not None and checkpoint_every > 0 and episode % checkpoint_every == 0
            stopping = stop is not None and stop()
            if (stopping and path is not None) or (due and time.perf_counter() - last_saved[m] >= checkpoint_seconds):
                saving = time.perf_counter()
                _save_checkpoint(
                    path,
                    {
                        "config": member.config.to_dict(),
                        "learner": learner.member_state(m),
                        "curve": member.curve,
                        "diagnostics": member.diagnostics,
                        "env_steps": member.env_steps,
                        "train_seconds": member.train_seconds,
                    },
                )
                last_saved[m] = time.perf_counter()
                untimed += last_saved[m] - saving
            if stopping:
                active[m] = False
                parked.append(m)
                parking = True
                continue
            member.reset()
        elapsed = time.perf_counter() - started - untimed
        for m in live:
            members[m].train_seconds += elapsed
        for m in finishing:
            finish(m)
        if finishing or parking:
            live = [m for m in live if active[m]]
    if parked:
        for m in parked:
            members[m].env.close()
            if writers is not None:
                writers.close(m)
        raise Stopped(parked)
    return results  # type: ignore[return-value]


def member_key(config: RunConfig) -> list:
    """A member of a stack across cells, as its result records it: [handler, sign, seed,
    config hash] -- with the algorithm and task the stack shares, a run's key."""
    from .grid import run_key

    _, handler, _, sign, seed, digest = run_key(config)
    return [handler, sign, seed, digest]


def _result(member: _Member, policy: Callable[[np.ndarray], np.ndarray], group: list) -> RunResult:
    config = member.config
    test_returns: list[float] = []
    test_median: Optional[float] = None
    if member.diverged is None:
        test_returns = evaluate(policy, config)
        test_median = float(statistics.median(test_returns))
    diverged = member.diverged
    return RunResult(
        config=config.to_dict(),
        hyperparameters=config.hyperparameters(),
        code_version=code_version(),
        status="done" if diverged is None else "diverged",
        test_median=test_median,
        test_returns=test_returns,
        episodes=len(member.curve),
        env_steps=member.env_steps,
        train_seconds=round(member.train_seconds, 3),
        learning_curve=member.curve,
        diverged_episode=diverged[0] if diverged else None,
        diverged_reason=diverged[1] if diverged else None,
        resumed_from_episode=member.start_episode or None,
        seed_group=group if len(group) > 1 else None,
        handler_source=get_handler(config.handler).source,
        diagnostics=compact(member.diagnostics),
        provenance=provenance(),
    )


def evaluate(policy: Callable[[np.ndarray], np.ndarray], config: RunConfig) -> list[float]:
    """Returns (original reward) of a deterministic policy on separately seeded episodes."""
    return rollout(policy, config)[0]


def rollout(
    policy: Optional[Callable[[np.ndarray], np.ndarray]],
    config: RunConfig,
    *,
    episodes: Optional[int] = None,
    seed: Optional[int] = None,
    sample: Any = None,
    film: bool = False,
    max_frames: Optional[int] = None,
) -> tuple[list[float], list]:
    """Test episodes of a policy: their returns on the original reward and, with ``film``, the
    first episode's frames (``render_mode="rgb_array"``; at most ``max_frames``). The episodes are seeded as a run's
    test episodes are, from ``seed`` (default: the run's): with the run's own seed and test
    episodes, a run's deterministic policy gives its test returns. ``sample`` (a
    :class:`tdterm.policy.Policy`) acts stochastically instead, its noise seeded from the seed."""
    from .tasks import make_env

    env = make_env(
        config.task, config.sign, truncation=config.truncation, **({"render_mode": "rgb_array"} if film else {})
    )
    base = config.seed if seed is None else seed
    rng = np.random.default_rng(base)
    act = policy if sample is None else (lambda o: sample.sample(o, rng))
    returns, frames = [], []
    for i in range(config.test_episodes if episodes is None else episodes):
        obs, _ = env.reset(seed=_test_seed(base, i))
        filming = film and i == 0
        if filming:
            frames.append(env.render())
        total = 0.0
        while True:
            obs, _, terminated, truncated, info = env.step(act(obs))
            total += info["original_reward"]
            if filming and (max_frames is None or len(frames) < max_frames):
                frames.append(env.render())
            if terminated or truncated:
                break
        returns.append(total)
    env.close()
    return returns, frames


def _save_checkpoint(path: Path, state: dict) -> None:
    import torch

    path = Path(path)
    path.parent.mkdir(exist_ok=True)  # its folder, never a chain of them
    # A kill mid-write leaves the previous checkpoint intact (and a temporary file that the
    # next load clears).
    atomic_write(path, lambda f: torch.save(state, f))


def load_checkpoint(path: Path, config: RunConfig) -> Optional[dict]:
    """The state saved at ``path`` for ``config``, or None: no checkpoint there, or one that is
    refused, with one line on stderr (the run then starts from scratch, which gives the result
    of an uninterrupted run).

    Checkpoints are loaded with ``weights_only=True``: tensors, numbers, strings and plain
    containers only, so a crafted file in a shared checkpoint folder cannot run code. A refused
    file is renamed to ``NAME.refused`` for inspection, so it is read once, not every attempt.
    """
    import torch

    path = Path(path)
    remove_stale_temps(path)
    if not path.exists():
        return None
    reason = None
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # an UnpicklingError for anything but plain data, or a corrupt file
        reason = f"not a tdterm checkpoint that loads without running code ({type(exc).__name__})"
    else:
        if not isinstance(state, dict) or state.get("config") != config.to_dict():
            reason = "it belongs to another run"
    if reason is None:
        return state
    refused = path.with_name(path.name + ".refused")
    try:
        os.replace(path, refused)
    except OSError:
        refused = path
    sys.stderr.write(f"tdterm: refused checkpoint {path}: {reason}; moved to {refused.name}, starting from scratch\n")
    sys.stderr.flush()
    return None


def config_hash(config: Mapping[str, Any]) -> str:
    """A short stable hash of a JSON-able mapping."""
    blob = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
