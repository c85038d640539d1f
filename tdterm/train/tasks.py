"""Tasks as environments: reward offsets and the time-limit policy.

One registry (:data:`TASKS`, in the torch- and Gymnasium-free :mod:`tdterm.core.task_table`)
names every task: the paper's eight, ``swing-chain``, those a grid spec defines and those
plug-ins register. ``make_env`` returns a Gymnasium env whose
reward is the task's reward plus the offset of the chosen sign (paper, appendix "offset");
``info["original_reward"]`` keeps the task's own reward, on which every return is reported.
Actions are rescaled to [-1, 1] and observations are flat float32 vectors.
"""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from typing import Any, cast

import gymnasium as gym
import numpy as np

from tdterm.core.task_table import (
    BACKEND_EXTRAS,
    TRUNCATION_MODES,
    MissingExtraError,
    TaskSpec,
    get_task,
    reward_offset,
)

__all__ = ["make_env"]


class RewardOffset(gym.Wrapper):
    """Adds a constant to the reward; the task's own reward goes to ``info["original_reward"]``."""

    def __init__(self, env: gym.Env, offset: float):
        super().__init__(env)
        self.offset = float(offset)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["original_reward"] = float(reward)
        return obs, float(reward) + self.offset, terminated, truncated, info


class TimeLimitAsTermination(gym.Wrapper):
    """The old Gym API the paper used: reaching the time limit ends the episode as a termination.

    The end is still marked in ``info["time_limit"]`` so that nothing is lost.
    """

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if truncated and not terminated:
            info = dict(info)
            info["time_limit"] = True
            terminated, truncated = True, False
        return obs, reward, terminated, truncated, info


class Float32Observation(gym.ObservationWrapper):
    def __init__(self, env: gym.Env):
        super().__init__(env)
        space = cast(gym.spaces.Box, env.observation_space)
        self.observation_space = gym.spaces.Box(
            low=space.low.astype(np.float32), high=space.high.astype(np.float32), dtype=np.float32
        )

    def observation(self, observation):
        return np.asarray(observation, dtype=np.float32)


@contextlib.contextmanager
def _quiet_fds(*fds: int):
    """Send file descriptors to /dev/null for a while: pybullet's C library prints
    "pybullet build time ..." (fd 2) when it loads and "argv[0]=" (fd 1) on every connect,
    below Python, where redirecting sys.stdout cannot reach."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, ValueError, OSError):
            pass
    saved = []
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
    except OSError:
        yield
        return
    try:
        for fd in fds:
            try:
                saved.append((fd, os.dup(fd)))
                os.dup2(devnull, fd)
            except OSError:
                pass
        yield
    finally:
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


class QuietBullet(gym.Wrapper):
    """A Bullet env whose first reset (where it connects to its physics server) prints nothing."""

    _connected = False

    def reset(self, **kwargs):
        if self._connected:
            return self.env.reset(**kwargs)
        with _quiet_fds(1):
            out = self.env.reset(**kwargs)
        self._connected = True
        return out


def _register_backend(spec: TaskSpec) -> None:
    try:
        if spec.env_id.startswith("tdterm/"):
            from tdterm.train import envs  # noqa: F401, PLC0415  (registers tdterm's own envs)
        if spec.backend == "mujoco":
            import mujoco  # noqa: F401, PLC0415
        elif spec.backend == "bullet":
            with _quiet_fds(1, 2):
                import pybullet_envs_gymnasium  # noqa: F401, PLC0415  (registers the Bullet envs)
        elif spec.backend == "dmc":
            # No screen: no OpenGL backend is needed to simulate, and without this dm_control
            # probes GLFW and warns "GLFWError ... DISPLAY" in every process. (Set MUJOCO_GL,
            # e.g. to egl, to render.)
            if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
                os.environ["MUJOCO_GL"] = "disable"
            import dm_control  # noqa: F401, PLC0415
            import shimmy  # noqa: F401, PLC0415

            gym.register_envs(shimmy)
    except ImportError as exc:
        extra = BACKEND_EXTRAS[spec.backend]
        if extra is None:
            raise
        raise MissingExtraError(
            f"task {spec.name!r} needs the '{extra}' extra: pip install 'tdterm[{extra}]' ({exc})"
        ) from None


def make_env(task: str | TaskSpec, sign: str, *, truncation: str = "terminal", **kwargs: Any) -> gym.Env:
    """A Gymnasium env for ``task`` (a registered task's name, or its spec) with the reward
    offset of ``sign``; ``kwargs`` are passed to ``gymnasium.make`` after the task's own.

    ``truncation="terminal"`` makes the time limit a termination (the paper's simulations);
    ``"bootstrap"`` keeps it a truncation, so learners bootstrap through it.
    """
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    offset = reward_offset(spec, sign)
    if truncation not in TRUNCATION_MODES:
        raise ValueError(f"unknown truncation {truncation!r}; known: {', '.join(TRUNCATION_MODES)}")
    _register_backend(spec)
    with warnings.catch_warnings():
        # The v4 MuJoCo envs warn that they are deprecated; float64 spaces warn when cast.
        warnings.simplefilter("ignore")
        with _quiet_fds(1, 2) if spec.backend == "bullet" else contextlib.nullcontext():
            env = gym.make(
                spec.env_id,
                max_episode_steps=spec.max_steps,
                disable_env_checker=True,
                **{**dict(spec.kwargs), **kwargs},
            )
        if spec.backend == "bullet":
            env = QuietBullet(env)
        if spec.backend == "dmc":
            env = gym.wrappers.FlattenObservation(env)
        env = Float32Observation(env)
        space = cast(gym.spaces.Box, env.action_space)
        if not (np.all(space.low == -1.0) and np.all(space.high == 1.0)):  # already [-1, 1]: skip
            env = gym.wrappers.RescaleAction(env, np.float32(-1.0), np.float32(1.0))
    env = RewardOffset(env, offset)
    if truncation == "terminal":
        env = TimeLimitAsTermination(env)
    return env
