"""Test episodes of a policy: a run's test returns (:func:`evaluate`, on the task's original
reward, seeded as the run's test episodes are) and the episodes ``tdterm evaluate`` and
``tdterm verify`` replay (:func:`rollout`, optionally filmed)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import numpy as np

from tdterm.core.resolve import run_task
from tdterm.core.runs import RunConfig, test_seed

__all__ = ["add_metrics", "evaluate", "rollout"]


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
