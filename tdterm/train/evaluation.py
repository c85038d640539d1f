"""Test episodes of a policy: a run's test returns (:func:`evaluate`, on the task's original
reward, seeded as the run's test episodes are), the episodes ``tdterm verify`` replays
(:func:`rollout`, optionally filmed) and ``tdterm evaluate``'s rerun of a stored policy
(:func:`evaluate_stored`, :func:`write_video`)."""

from __future__ import annotations

import statistics
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from tdterm.core.resolve import check_run, run_task
from tdterm.core.runs import RunConfig, test_seed
from tdterm.train.policy import Policy

__all__ = ["StoredEvaluation", "add_metrics", "evaluate", "evaluate_stored", "rollout", "write_video"]


def add_metrics(sums: dict, info: dict) -> None:
    """Add a step's ``info["metrics"]`` to an episode's sums (of the task's metric names)."""
    step = info.get("metrics") or {}
    for name in sums:
        sums[name] += float(step.get(name, 0.0))


def evaluate(policy: Callable[[np.ndarray], np.ndarray], config: RunConfig) -> list[float]:
    """Returns (original reward) of a deterministic policy on separately seeded episodes."""
    return rollout(policy, config)[0]


def rollout(
    policy: Callable[[np.ndarray], np.ndarray] | None,
    config: RunConfig,
    *,
    episodes: int | None = None,
    seed: int | None = None,
    sample: Any = None,
    film: bool = False,
    max_frames: int | None = None,
    metrics: dict | None = None,
) -> tuple[list[float], list]:
    """Test episodes of a policy: their returns on the original reward and, with ``film``, the
    first episode's frames (``render_mode="rgb_array"``; at most ``max_frames``). The episodes are seeded as a run's
    test episodes are, from ``seed`` (default: the run's): with the run's own seed and test
    episodes, a run's deterministic policy gives its test returns. ``sample`` (a
    :class:`tdterm.train.policy.Policy`) acts stochastically instead, its noise seeded from the seed.
    ``metrics`` (a dict) receives, for each of the task's episode metrics, one value per episode:
    its sum over the steps divided by the time limit (as the training loop records them)."""
    from tdterm.train.tasks import make_env  # noqa: PLC0415  (the simulators load on first use)

    spec = run_task(config)
    env = make_env(spec, config.sign, truncation=config.truncation, **({"render_mode": "rgb_array"} if film else {}))
    base = config.seed if seed is None else seed
    rng = np.random.default_rng(base)
    act = cast(Callable[[np.ndarray], np.ndarray], policy) if sample is None else (lambda o: sample.sample(o, rng))
    returns, frames = [], []
    for i in range(config.test_episodes if episodes is None else episodes):
        obs, _ = env.reset(seed=test_seed(base, i))
        filming = film and i == 0
        if filming:
            frames.append(env.render())
        total = 0.0
        sums = dict.fromkeys(spec.metrics, 0.0)
        while True:
            obs, _, terminated, truncated, info = env.step(act(obs))
            total += info["original_reward"]
            if sums:
                add_metrics(sums, info)
            if filming and (max_frames is None or len(frames) < max_frames):
                frames.append(env.render())
            if terminated or truncated:
                break
        returns.append(total)
        if metrics is not None:
            for name, value in sums.items():
                metrics.setdefault(name, []).append(value / spec.max_steps)
    env.close()
    return returns, frames


@dataclass
class StoredEvaluation:
    """A stored policy run again: its returns and their median, the first episode's frames
    where filmed, and whether the episodes were the run's own test episodes (its median is
    then the stored test median, bit for bit on the CPU that made it)."""

    config: RunConfig
    returns: list[float]
    median: float
    frames: list
    own_test_episodes: bool


def evaluate_stored(
    policy_data: bytes,
    stored_config: Mapping[str, Any],
    *,
    episodes: int | None = None,
    seed: int | None = None,
    deterministic: bool = True,
    film: bool = False,
    max_frames: int | None = None,
) -> StoredEvaluation:
    """Rerun a stored run's saved policy (bytes from the results database, loaded by the
    bounded loader) on its stored configuration: ``episodes`` (default: its test episodes)
    seeded from ``seed`` (default: the run's), the mean action or, not ``deterministic``,
    samples of the policy. Raises ValueError, TypeError, KeyError or MissingExtraError for a
    policy or configuration this code refuses, before any episode runs."""
    policy = Policy.load(policy_data)
    config = RunConfig.from_dict(dict(stored_config))
    check_run(config)
    returns, frames = rollout(
        policy if deterministic else None,
        config,
        episodes=episodes if episodes is not None else config.test_episodes,
        seed=seed,
        sample=None if deterministic else policy,
        film=film,
        max_frames=max_frames,
    )
    own = seed is None and episodes in (None, config.test_episodes) and deterministic
    return StoredEvaluation(config, returns, statistics.median(returns), frames, own)


def write_video(path: Path, frames: list, fps: int) -> None:
    """An MP4 of ``frames`` (H.264 through imageio's ffmpeg: the 'video' extra)."""
    import imageio.v2 as imageio  # noqa: PLC0415  (the 'video' extra, loaded on first use)

    if not frames:
        raise ValueError("the environment rendered no frames")
    writer = imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7, macro_block_size=8)
    try:
        for frame in frames:
            writer.append_data(frame)
    finally:
        writer.close()
