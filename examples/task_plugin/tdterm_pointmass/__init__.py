"""An example tdterm task plug-in: ``point-mass``.

A point in the plane, pushed by the action (a force in [-1, 1]^2), rewarded by minus its
distance to the centre, fails (a termination) when it leaves the unit box. The reward is
negative as it is ("original", "negative": offset 0); "positive" adds 3, so that every reward
is positive. Its time limit, 100 steps, is a truncation (bootstrap). Importing this module
registers the Gymnasium env and the task; installing the package (its ``tdterm.tasks`` entry
point) makes every tdterm process import it.
"""

import gymnasium as gym
import numpy as np

from tdterm.core.task_table import TaskSpec, register_task

ENV_ID = "tdterm_pointmass/PointMass-v0"


class PointMass(gym.Env):
    def __init__(self, friction: float = 0.1):
        self.friction = float(friction)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.state = np.zeros(4)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.r_[self.np_random.uniform(-0.5, 0.5, 2), np.zeros(2)]
        return self.state.astype(np.float32), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        pos, vel = self.state[:2], self.state[2:]
        vel = (1.0 - self.friction) * vel + 0.05 * a
        pos = pos + vel
        self.state = np.r_[pos, vel]
        distance = float(np.linalg.norm(pos))
        failed = bool(np.any(np.abs(pos) > 1.0))
        info = {"metrics": {"distance": distance}}
        return self.state.astype(np.float32), -distance, failed, False, info


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=PointMass)

register_task(
    TaskSpec(
        "point-mass",
        0,
        "gymnasium",
        ENV_ID,
        100,
        {"positive": 3.0, "negative": 0.0},
        "Point mass",
        truncation="bootstrap",
        metrics=("distance",),
    )
)
