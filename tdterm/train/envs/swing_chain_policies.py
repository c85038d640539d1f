"""Hand-made policies for ``swing-chain`` version 1: the design criteria of the task as code.

Each is a function ``policy(obs, rng) -> action`` of the measured observation (what a learner
sees), made by :func:`hold_still`, :func:`pump`, :func:`greedy_pump` and :func:`uniform`.
``benchmarks/swing_chain.py --version 1`` prints their table; ``tests/test_swing_chain.py``
keeps the orderings that make the task a test of terminal handling:

(a) a pump inside the current limit clearly beats holding still and swings the chain to 1 rad
    within the time limit;
(b) pumping hard (stiff springs, a long stroke) fails within about 30 steps;
(c) a gentle pump's return improves as its stroke grows from zero: holding still is no trap a
    learner must leap out of;
(d) every reward is negative, so failing early earns more than surviving -- the trap ``zero``
    falls into.
"""

from __future__ import annotations

import math

import numpy as np

from tdterm.train.envs.swing_chain_v1 import K_MAX, K_MIN, N_VSA, OBSERVATION, THETA_MAX

__all__ = ["PUMP", "episode", "greedy_pump", "hold_still", "pump", "uniform"]

_THETA = [OBSERVATION.index(f"vsa{i}.theta_command") for i in range(1, N_VSA + 1)]
_K = [OBSERVATION.index(f"vsa{i}.k_command") for i in range(1, N_VSA + 1)]
_CURRENTS = [OBSERVATION.index(f"vsa{i}.current{m}") for i in range(1, N_VSA + 1) for m in (1, 2)]
_ANGLE, _VELOCITY = OBSERVATION.index("pendulum_angle"), OBSERVATION.index("pendulum_velocity")
GAIN = 4.0  # from a command's error to its deviation action

# The resonant pump of the criteria: the best of a sweep over phase, stiffness and stroke
# (benchmarks/swing_chain.py --version 1 --sweep).
PUMP = {"stroke": 0.3, "stiffness": 2.0, "phase": 3 * math.pi / 4}


def _toward(obs: np.ndarray, theta: np.ndarray, k: float) -> np.ndarray:
    k_norm = (k - K_MIN) / (K_MAX - K_MIN)
    return np.r_[np.clip(GAIN * (theta - obs[_THETA]), -1, 1), np.clip(GAIN * (k_norm - obs[_K]), -1, 1)]


def hold_still():
    """Zero actions: the commands stay where the reset left them."""
    return lambda obs, rng: np.zeros(2 * N_VSA)


def pump(stroke: float = PUMP["stroke"], stiffness: float = PUMP["stiffness"], phase: float = PUMP["phase"],
         current_guard: float = 0.75):  # fmt: skip
    """Every VSA's angle command to ±``stroke``, switched by the chain's measured swing --
    cos(phase) of its velocity (over 5 rad/s, about its natural frequency) plus sin(phase) of
    its angle -- at ``stiffness``; the stroke shrinks to 30% while the largest measured current
    is above ``current_guard`` (current-aware)."""

    def policy(obs, rng):
        measured = max(float(np.max(obs[_CURRENTS])), 0.0)
        size = stroke * (0.3 if measured > current_guard else 1.0)
        swing = math.cos(phase) * obs[_VELOCITY] * 10.0 / 5.0 + math.sin(phase) * obs[_ANGLE]
        return _toward(obs, np.full(N_VSA, size * math.tanh(swing / 0.05)), stiffness)

    return policy


def greedy_pump():
    """Full stiffness and full-range angle commands with the measured swing velocity: the
    quickest way to move the chain, and the quickest to trip the limit."""

    def policy(obs, rng):
        action = _toward(obs, np.full(N_VSA, THETA_MAX * math.copysign(1.0, obs[_VELOCITY])), K_MAX)
        action[N_VSA:] = 1.0
        return action

    return policy


def uniform():
    """Uniform random actions."""
    return lambda obs, rng: rng.uniform(-1.0, 1.0, 2 * N_VSA)


def episode(env, policy, seed: int) -> dict:
    """One episode of ``policy`` on ``env`` (a SwingChainV1Env) from ``seed``: its return,
    length, largest true swing |q_pend| and current, whether it failed, its rewards' largest,
    the mean measured synchrony and the step the swing first reached 0.5 rad (None: never)."""
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    total, steps, swing, current, highest, synchrony, half = 0.0, 0, 0.0, 0.0, -math.inf, 0.0, None
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs, rng))
        steps += 1
        total += reward
        highest = max(highest, reward)
        swing = max(swing, info["swing"])
        current = max(current, info["current"])
        synchrony += info["metrics"]["synchrony"]
        if half is None and info["swing"] >= 0.5:
            half = steps
        if terminated or truncated or steps >= 300:
            break
    return {"return": total, "length": steps, "swing": swing, "current": current, "failed": terminated,
            "highest_reward": highest, "synchrony": synchrony / steps, "half_rad_step": half}  # fmt: skip
