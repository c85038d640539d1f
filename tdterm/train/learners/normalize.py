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

from tdterm.train.policy import NORM_EPSILON, normalize_observation, observation_scale


def _add_sample(mean, var, count: float, x):
    """The mean, variance and count with one more sample ``x`` (Chan et al.'s update for a
    batch of one), in float64: NumPy arrays or Python floats, the same operations in one order."""
    delta = x - mean
    total = count + 1.0
    return mean + delta / total, (var * count + delta * delta * count / total) / total, total


class RunningMeanStd:
    """A running mean and (population) variance in float64, updated a batch at a time by the
    parallel algorithm (Chan et al.), started as Stable-Baselines3's is: mean 0, variance 1,
    count 1e-4. ``version`` counts the changes (a cached function of the statistics knows
    when it is stale)."""

    def __init__(self, shape: int | tuple = ()):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = 1e-4
        self.version = 0

    def update(self, x: np.ndarray | float) -> None:
        """Add one sample (an array of ``shape``)."""
        self.mean, self.var, self.count = _add_sample(self.mean, self.var, self.count, np.asarray(x, np.float64))
        self.version += 1

    def state_dict(self) -> dict:
        import torch  # noqa: PLC0415  (checkpoints hold tensors: they load with weights_only=True)

        return {"mean": torch.from_numpy(np.array(self.mean)), "var": torch.from_numpy(np.array(self.var)),
                "count": float(self.count)}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.mean = np.array(state["mean"], np.float64)
        self.var = np.array(state["var"], np.float64)
        self.count = float(state["count"])
        self.version += 1


class ScalarMeanStd:
    """:class:`RunningMeanStd` of one number, in Python floats: the same float64 operations in
    the same order, so the same bits, without NumPy's cost per operation on a 0-d array (about
    a microsecond each, ten a step); its state is RunningMeanStd's (0-d float64 tensors)."""

    def __init__(self):
        self.mean, self.var, self.count, self.version = 0.0, 1.0, 1e-4, 0

    def update(self, x) -> None:
        self.mean, self.var, self.count = _add_sample(self.mean, self.var, self.count, float(x))
        self.version += 1

    def state_dict(self) -> dict:
        import torch  # noqa: PLC0415

        return {"mean": torch.tensor(self.mean, dtype=torch.float64),
                "var": torch.tensor(self.var, dtype=torch.float64), "count": float(self.count)}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.var = float(state["mean"]), float(state["var"])
        self.count = float(state["count"])
        self.version += 1


class ObservationNormalizer:
    """Observations to ``clip((obs - mean) / sqrt(var + eps), -clip, clip)`` (float32), the
    statistics updated with each observation acted on in training (not in test episodes)."""

    def __init__(self, obs_dim: int, clip: float):
        self.stats = RunningMeanStd(obs_dim)
        self.clip = float(clip)
        self._std: tuple[int, np.ndarray] | None = None  # (stats.version, sqrt(var + eps))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        # sqrt(var + eps) once per change of the statistics (an observation acted on and the
        # next one normalized in between: one computation, not two).
        if self._std is None or self._std[0] != self.stats.version:
            self._std = (self.stats.version, observation_scale(self.stats.var))
        return normalize_observation(obs, self.stats.mean, self.stats.var, self.clip, std=self._std[1])

    def policy_state(self) -> dict:
        """What a saved policy keeps to act as the learner does (:mod:`tdterm.train.policy`)."""
        state = self.stats.state_dict()
        return {"mean": state["mean"], "var": state["var"], "clip": self.clip}


class RewardScaler:
    """Rewards divided by the running standard deviation of the discounted return, clipped to
    [-clip, clip]: scaled, never shifted (the sign is kept)."""

    def __init__(self, gamma: float, clip: float):
        self.stats = ScalarMeanStd()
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
