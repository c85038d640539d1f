"""PPO's normalization as the field runs it (Stable-Baselines3's ``VecNormalize``, CleanRL's
``NormalizeObservation`` and ``NormalizeReward``): observations by a running mean and variance,
rewards divided by a running estimate of the discounted return's standard deviation.

The reward is scaled, never shifted, so its sign -- what the paper studies -- is the env's:
the learner's reward is ``clip(r / sqrt(var(G) + eps), -c, c)`` with ``G <- gamma G + r``
reset at each episode's end. The learner's value bounds (:class:`~.common.RewardRange`) and
every terminal handler read that scaled reward, the reward as the learner sees it."""

from __future__ import annotations

import math

import numpy as np

from tdterm.train.policy import NORM_EPSILON, normalize_observation


class RunningMeanStd:
    """A running mean and (population) variance in float64, updated a batch at a time by the
    parallel algorithm (Chan et al.), started as Stable-Baselines3's is: mean 0, variance 1,
    count 1e-4."""

    def __init__(self, shape: int | tuple = ()):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = 1e-4

    def update(self, x: np.ndarray | float) -> None:
        """Add one sample (an array of ``shape``)."""
        x = np.asarray(x, np.float64)
        delta = x - self.mean
        total = self.count + 1.0
        self.mean = self.mean + delta / total
        self.var = (self.var * self.count + delta * delta * self.count / total) / total
        self.count = total

    def state_dict(self) -> dict:
        import torch  # noqa: PLC0415  (checkpoints hold tensors: they load with weights_only=True)

        return {"mean": torch.from_numpy(np.array(self.mean)), "var": torch.from_numpy(np.array(self.var)),
                "count": float(self.count)}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.mean = np.array(state["mean"], np.float64)
        self.var = np.array(state["var"], np.float64)
        self.count = float(state["count"])


class ObservationNormalizer:
    """Observations to ``clip((obs - mean) / sqrt(var + eps), -clip, clip)`` (float32), the
    statistics updated with each observation acted on in training (not in test episodes)."""

    def __init__(self, obs_dim: int, clip: float):
        self.stats = RunningMeanStd(obs_dim)
        self.clip = float(clip)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return normalize_observation(obs, self.stats.mean, self.stats.var, self.clip)

    def policy_state(self) -> dict:
        """What a saved policy keeps to act as the learner does (:mod:`tdterm.train.policy`)."""
        state = self.stats.state_dict()
        return {"mean": state["mean"], "var": state["var"], "clip": self.clip}


class RewardScaler:
    """Rewards divided by the running standard deviation of the discounted return, clipped to
    [-clip, clip]: scaled, never shifted (the sign is kept)."""

    def __init__(self, gamma: float, clip: float):
        self.stats = RunningMeanStd()
        self.gamma = float(gamma)
        self.clip = float(clip)
        self.ret = 0.0  # the discounted return of the episode so far

    def __call__(self, reward: float, done: bool) -> float:
        self.ret = self.ret * self.gamma + reward
        self.stats.update(self.ret)
        scaled = reward / math.sqrt(float(self.stats.var) + NORM_EPSILON)
        if done:
            self.ret = 0.0
        return min(max(scaled, -self.clip), self.clip)

    def state_dict(self) -> dict:
        return {**self.stats.state_dict(), "ret": float(self.ret)}

    def load_state_dict(self, state: dict) -> None:
        self.stats.load_state_dict(state)
        self.ret = float(state["ret"])
