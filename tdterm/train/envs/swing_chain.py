"""``swing-chain``: the paper's robot experiment (Section V) in simulation.

The paper's robot is five variable-stiffness actuators (VSAs) connected serially and hanging
passively from a bar; the task is "synchronized swinging", rewarded by a negative reward, and an
episode fails when any motor's current exceeds 1 A -- which the reward never mentions. This env
keeps what makes that experiment a test of terminal handling:

* **The chain** (MuJoCo): six links of 0.1 m and 0.3 kg; the first hangs from a bar by a passive
  hinge, each of the other five is joined to the one above by an actuated hinge (a VSA). Six
  axes in all, as in the paper.
* **A VSA**: a spring of commanded stiffness k between the joint and a commanded angle theta,
  torque = k (theta - q) - 0.05 qdot, simulated inside MuJoCo at 200 Hz (a position actuator
  whose gain is set to k each control step). The action (10 numbers in [-1, 1]) are the
  deviations of the angle and stiffness commands; they are smoothed (d <- 0.8 d + 0.2 a) and
  added to the commands (at most 0.15 rad and 0.1 Nm/rad a step; angles in [-pi/2, pi/2],
  stiffness in [0.5, 4] Nm/rad), so the commands and the
  smoothed deviations are in the state, as in the paper.
* **The current** (the stand-in for the motor current, in "A"): a VSA's |torque| / 1.5 Nm plus
  its stiffness' pretension k / 16 Nm/rad, read before the transition (the new commands against
  the old state) and after it; the episode **fails** (a termination) when any VSA's exceeds 1.
* **The reward** (the paper's eq. for synchronized swinging, over the six axes):
  r = -cos(max(|q_pend|, |q_pend'|)) * (2 - |qdot_pend'| / 2 pi) * (2 - |sum_i qdot_i'| / sum_i |qdot_i'|),
  where q_pend is the angle from the vertical of the line from the bar to the chain's centre of
  mass. The paper's reward is negative because |q_pend| < pi/2 and |qdot_pend| < 4 pi on the
  robot; here the first two factors are floored at 0.05 and 0.1 so that it stays negative
  whatever the simulator does (r <= -0.005).
* **Control rate and time limit**: 20 Hz (10 physics steps of 5 ms), 300 steps -- the paper's
  "300 steps (approximately 15 seconds)". The task's time limit is a truncation (bootstrap):
  the paper's robot experiment does not treat it as an exception.
* **Episode metrics** (``info["metrics"]`` each step; the training loop divides their sums by
  the time limit, so a failed episode scores the lowest value, 0, for its remaining steps --
  the paper's rule): ``amplitude`` 1 - cos(max(|q_pend|, |q_pend'|)), ``frequency``
  |qdot_pend'| / 4 pi (at most 1), ``synchrony`` |sum_i qdot_i'| / sum_i |qdot_i'|, and
  ``survival`` 1 (the fraction of the time limit survived).

Why these numbers: holding the chain still costs little current (0.04 "A") and survives the
time limit; a random policy (uniform actions) swings the chain weakly and survives about half
of it (its commands wander; the current's 99th percentile is at the limit); an aggressive one
-- stiff springs and full-range angle commands, the quickest way to move the chain -- trips
the limit within about 13 steps. So failing is easy and, the reward being negative, an early
failure earns more than surviving: the trap the paper's ``zero`` falls into.
``benchmarks/swing_chain.py`` measures these policies.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["CURRENT_LIMIT", "ChainView", "METRICS", "N_VSA", "SwingChainEnv"]

N_VSA = 5  # actuated joints; with the passive joint at the bar, six axes
LINK_LENGTH = 0.1
LINK_MASS = 0.3
FRAME_SKIP = 10  # physics steps of 5 ms per control step: 20 Hz
THETA_MAX = math.pi / 2  # the angle commands' range
K_MIN, K_MAX = 0.5, 4.0  # the stiffness commands' range, Nm/rad
STEP_THETA, STEP_K = 0.15, 0.1  # the largest change of a command in one step
SMOOTHING = 0.8
ACTUATOR_DAMPING = 0.05
TORQUE_PER_AMP = 1.5  # Nm of output torque per "A"
PRETENSION_PER_AMP = 16.0  # Nm/rad of stiffness per "A"
CURRENT_LIMIT = 1.0
METRICS = ("amplitude", "frequency", "synchrony", "survival")


def _model_xml() -> str:
    links = []
    for i in range(N_VSA + 1):
        joint = (
            '<joint name="bar" type="hinge" axis="0 1 0" damping="0.005"/>'
            if i == 0
            else f'<joint name="vsa{i}" type="hinge" axis="0 1 0" damping="0.01" range="-2.6 2.6" limited="true"/>'
        )
        pos = "0 0 0" if i == 0 else f"0 0 {-LINK_LENGTH}"
        links.append(
            f'<body name="link{i}" pos="{pos}">{joint}'
            f'<geom type="capsule" fromto="0 0 0 0 0 {-LINK_LENGTH}" size="0.02" mass="{LINK_MASS}" '
            f'rgba="{0.2 + 0.12 * i} 0.4 0.8 1"/>'
        )
    chain = "".join(links) + "</body>" * (N_VSA + 1)
    actuators = "".join(
        f'<position name="a{i}" joint="vsa{i}" kp="1" kv="{ACTUATOR_DAMPING}" ctrlrange="{-THETA_MAX} {THETA_MAX}"/>'
        for i in range(1, N_VSA + 1)
    )
    return (
        '<mujoco model="swing-chain"><option timestep="0.005" integrator="implicitfast"/>'
        '<visual><global offwidth="480" offheight="480"/></visual>'
        '<worldbody><light pos="0 -1 2" dir="0 1 -1"/>'
        '<geom type="plane" size="1 1 0.1" pos="0 0 0" rgba="0.9 0.9 0.9 1"/>'
        '<geom type="cylinder" fromto="0 -0.2 1 0 0.2 1" size="0.01" rgba="0.3 0.3 0.3 1"/>'
        f'<body name="root" pos="0 0 1">{chain}</body>'
        '<camera name="side" pos="0 -1.5 0.72" xyaxes="1 0 0 0 0 1"/>'
        f"</worldbody><actuator>{actuators}</actuator></mujoco>"
    )


class ChainView:
    """What both versions of the chain share: the swing angle from the bar to the chain's centre
    of mass (what the paper's camera measures), and rendering. Needs ``model``, ``data``,
    ``_mj``, ``_root``, ``_first``, ``render_mode`` and ``_renderer``."""

    model: Any  # mujoco.MjModel
    data: Any  # mujoco.MjData
    _mj: Any  # the mujoco module
    _root: int
    _first: int

    def _pendulum(self) -> tuple[float, float]:
        """q_pend and its rate: the angle from the vertical of bar -> the chain's centre of mass."""
        mj, m, d = self._mj, self.model, self.data
        mj.mj_subtreeVel(m, d)
        p = d.subtree_com[self._first] - d.xpos[self._root]
        v = d.subtree_linvel[self._first]
        r2 = p[0] * p[0] + p[2] * p[2]
        return math.atan2(p[0], -p[2]), float((-p[2] * v[0] + p[0] * v[2]) / r2) if r2 > 1e-12 else 0.0

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = self._mj.Renderer(self.model, 480, 480)
        self._renderer.update_scene(self.data, camera="side")
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class SwingChainEnv(ChainView, gym.Env):
    """Synchronized swinging of a chain of five VSAs hanging from a bar (see the module)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, render_mode: str | None = None, current_limit: float = CURRENT_LIMIT):
        import mujoco  # noqa: PLC0415  (mujoco loads on first use)

        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(_model_xml())
        self.data = mujoco.MjData(self.model)
        self.render_mode = render_mode
        self.current_limit = float(current_limit)
        self._renderer = None
        self._bar = self.model.joint("bar").qposadr[0]
        self._root = self.model.body("root").id
        self._first = self.model.body("link0").id
        high = np.full(7 * N_VSA + 4, np.inf, np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2 * N_VSA,), dtype=np.float32)
        self._theta = np.zeros(N_VSA)
        self._k = np.full(N_VSA, K_MIN)
        self._smooth = np.zeros(2 * N_VSA)
        self._current = np.zeros(N_VSA)

    def _set_springs(self) -> None:
        self.model.actuator_gainprm[:, 0] = self._k
        self.model.actuator_biasprm[:, 1] = -self._k
        self.data.ctrl[:] = self._theta

    def _currents(self, torque: np.ndarray) -> np.ndarray:
        return np.abs(torque) / TORQUE_PER_AMP + self._k / PRETENSION_PER_AMP

    def _obs(self) -> np.ndarray:
        d = self.data
        q, qd = d.qpos[1:], d.qvel[1:]
        per_vsa = np.concatenate(
            [
                q,
                qd / 10.0,
                self._theta,
                (self._k - K_MIN) / (K_MAX - K_MIN),
                self._smooth,
                self._current,
            ]
        )
        q_pend, qd_pend = self._pendulum()
        top = [d.qpos[self._bar], d.qvel[self._bar] / 10.0, q_pend, qd_pend / 10.0]
        return np.concatenate([per_vsa, top]).astype(np.float32)

    # -- gymnasium ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._mj.mj_resetData(self.model, self.data)
        rng = self.np_random
        self.data.qpos[:] = rng.uniform(-0.05, 0.05, self.model.nq)
        self.data.qvel[:] = rng.uniform(-0.05, 0.05, self.model.nv)
        self._theta = self.data.qpos[1:].copy()
        self._k = np.full(N_VSA, K_MIN)
        self._smooth = np.zeros(2 * N_VSA)
        self._set_springs()
        self._mj.mj_forward(self.model, self.data)
        self._current = self._currents(self.data.actuator_force)
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        d = self.data
        q_pend, _ = self._pendulum()
        self._smooth = SMOOTHING * self._smooth + (1.0 - SMOOTHING) * a
        self._theta = np.clip(self._theta + STEP_THETA * self._smooth[:N_VSA], -THETA_MAX, THETA_MAX)
        self._k = np.clip(self._k + STEP_K * self._smooth[N_VSA:], K_MIN, K_MAX)
        q, qd = d.qpos[1:], d.qvel[1:]
        before = self._currents(self._k * (self._theta - q) - ACTUATOR_DAMPING * qd)
        self._set_springs()
        self._mj.mj_step(self.model, d, nstep=FRAME_SKIP)
        self._current = self._currents(d.actuator_force)
        q_next, qd_next = self._pendulum()
        axes = d.qvel  # the six axes: the bar's passive joint and the five VSAs
        spread = float(np.sum(np.abs(axes)))
        synchrony = abs(float(np.sum(axes))) / spread if spread > 1e-9 else 0.0
        swing = max(abs(q_pend), abs(q_next))
        amplitude = max(math.cos(swing), 0.05)
        frequency = max(2.0 - abs(qd_next) / (2.0 * math.pi), 0.1)
        reward = -amplitude * frequency * (2.0 - synchrony)
        current = float(max(before.max(), self._current.max()))
        failed = current > self.current_limit
        info: dict[str, Any] = {
            "metrics": {
                "amplitude": 1.0 - math.cos(min(swing, math.pi)),
                "frequency": min(abs(qd_next) / (4.0 * math.pi), 1.0),
                "synchrony": synchrony,
                "survival": 1.0,
            },
            "current": current,
        }
        if failed:
            info["failure"] = "overcurrent"
        return self._obs(), float(reward), bool(failed), False, info
