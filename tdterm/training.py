"""One run: seed -> train N episodes -> test the deterministic policy -> a result record.

Protocol (paper, section IV): train for a number of episodes, then report the median
return of 100 test episodes on the task's original reward. Every source of randomness is
seeded from the run's seed: each training episode's env reset is seeded from (seed,
episode), test episodes from (seed, test index), so a run resumed from a checkpoint at an
episode boundary ends with the result an uninterrupted run gives.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional

import numpy as np

from . import __version__
from .handlers import get_handler
from .tasks import TRUNCATION_MODES, get_task, reward_offset

__all__ = ["RunConfig", "RunResult", "code_version", "train"]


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

    def validate(self) -> None:
        from .learners import learner_config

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
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "RunConfig":
        return cls(**{**d, "overrides": dict(d.get("overrides") or {})})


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

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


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
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
                                capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--",
                                "tdterm", "tdterm_cli", "migrations", "pyproject.toml"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    if not commit:
        return __version__
    return f"{__version__}+{commit}" + (".dirty" if dirty else "")


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


def _episode_seed(seed: int, episode: int) -> int:
    return _seed(seed, 0, episode)


def _test_seed(seed: int, index: int) -> int:
    return _seed(seed, 1, index)


ProgressFn = Callable[[int, int, float], None]  # (episodes done, env steps, last return)


def train(
    config: RunConfig,
    *,
    progress: Optional[ProgressFn] = None,
    checkpoint_path: Optional[Path] = None,
    checkpoint_every: int = 0,
) -> RunResult:
    """Train and test one run. With ``checkpoint_path``, state is saved every
    ``checkpoint_every`` episodes and a run finding a checkpoint there continues from it."""
    import torch

    from .learners import Diverged, make_learner
    from .tasks import make_env

    config.validate()
    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    spec = get_task(config.task)
    env = make_env(config.task, config.sign, truncation=config.truncation)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    capacity_hint = config.max_steps or config.episodes * spec.max_steps
    learner = make_learner(config.algorithm, obs_dim, act_dim, handler=config.handler,
                           lam=config.lam, seed=config.seed, overrides=config.overrides,
                           capacity_hint=capacity_hint)

    curve: list[float] = []
    env_steps, train_seconds, start_episode = 0, 0.0, 0
    if checkpoint_path is not None and Path(checkpoint_path).exists():
        state = torch.load(checkpoint_path, weights_only=False)
        if state["config"] != config.to_dict():
            raise ValueError(f"checkpoint {checkpoint_path} belongs to another run")
        learner.load_state_dict(state["learner"])
        curve = list(state["curve"])
        env_steps, train_seconds = state["env_steps"], state["train_seconds"]
        start_episode = len(curve)

    diverged: Optional[tuple[int, str]] = None
    budget_left = lambda: config.max_steps is None or env_steps < config.max_steps  # noqa: E731
    episode = start_episode
    started = time.perf_counter()
    while episode < config.episodes and budget_left():
        obs, _ = env.reset(seed=_episode_seed(config.seed, episode))
        episode_return = 0.0
        while True:
            action = learner.act(obs)
            next_obs, reward, terminated, truncated, info = env.step(action)
            learner.observe(obs, action, float(reward), next_obs, bool(terminated), bool(truncated))
            episode_return += info["original_reward"]
            env_steps += 1
            obs = next_obs
            if terminated or truncated or not budget_left():
                break
        episode += 1
        curve.append(episode_return)
        try:
            learner.check_divergence()
        except Diverged as exc:
            diverged = (episode, str(exc))
            break
        if progress is not None:
            progress(episode, env_steps, episode_return)
        if checkpoint_path is not None and checkpoint_every > 0 and episode % checkpoint_every == 0 \
                and episode < config.episodes and budget_left():
            _save_checkpoint(checkpoint_path, {
                "config": config.to_dict(), "learner": learner.state_dict(), "curve": curve,
                "env_steps": env_steps,
                "train_seconds": train_seconds + time.perf_counter() - started,
            })
    train_seconds += time.perf_counter() - started
    env.close()

    test_returns: list[float] = []
    test_median: Optional[float] = None
    if diverged is None:
        test_returns = evaluate(learner, config)
        test_median = float(statistics.median(test_returns))
    return RunResult(
        config=config.to_dict(), hyperparameters=config.hyperparameters(),
        code_version=code_version(), status="done" if diverged is None else "diverged",
        test_median=test_median, test_returns=test_returns, episodes=len(curve),
        env_steps=env_steps, train_seconds=round(train_seconds, 3), learning_curve=curve,
        diverged_episode=diverged[0] if diverged else None,
        diverged_reason=diverged[1] if diverged else None,
        resumed_from_episode=start_episode or None,
    )


def evaluate(learner, config: RunConfig) -> list[float]:
    """Returns (original reward) of the deterministic policy on separately seeded episodes."""
    from .tasks import make_env

    env = make_env(config.task, config.sign, truncation=config.truncation)
    returns = []
    for i in range(config.test_episodes):
        obs, _ = env.reset(seed=_test_seed(config.seed, i))
        total = 0.0
        while True:
            obs, _, terminated, truncated, info = env.step(learner.act(obs, deterministic=True))
            total += info["original_reward"]
            if terminated or truncated:
                break
        returns.append(total)
    env.close()
    return returns


def _save_checkpoint(path: Path, state: dict) -> None:
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)  # a kill mid-write leaves the previous checkpoint intact


def config_hash(config: Mapping[str, Any]) -> str:
    """A short stable hash of a JSON-able mapping."""
    blob = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
