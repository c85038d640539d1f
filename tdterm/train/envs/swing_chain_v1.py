"""``swing-chain`` version 1 (``tdterm/SwingChain-v1``): the paper's robot experiment in
simulation, with a chain that can swing inside its current limit and sensors as noisy as the
robot's. Version 0 (:mod:`tdterm.train.envs.swing_chain`) stays registered, so the runs made on it
report and verify as they were.

What changed from version 0, and why (the measurements: ``benchmarks/swing_chain.py``):

* **No contact at the pivot.** Version 0's bar and first link overlapped, so MuJoCo kept a
  contact there whose friction braked the passive hinge (a free swing from 1 rad was down to
  0.19 rad after 15 s). Contacts are off: the chain touches nothing.
* **Lighter links** (0.1 kg, a third of version 0's): version 0's VSAs could not pump a chain
  that heavy inside the current limit (0.37 rad at best).
* **Two motors per VSA**, as on the robot: an antagonistic pair, each motor pulling the joint
  through a quadratic spring. The springs' deflections are d1 = m1 - q and d2 = q - m2 (a spring
  pulls only while stretched, d >= 0) and the joint torque is C (d1² - d2²) - b q̇. With the motors
  at m1,2 = theta ± k / (4 C) the torque is k (theta - q) while both springs pull: the VSA's
  equilibrium point theta and stiffness k. Each motor holds its spring's tension: its current is
  C d² / K_T, and the episode **fails** when the largest of the ten currents exceeds 1 "A",
  before the transition (the new commands against the old state) or after it. Stiffness costs
  current even at rest (the springs' pretension, C (k / 4C)² / K_T); so does pushing.
  The motors follow their targets with a first-order lag of 30 ms.
* **Sensors as noisy as the robot's**: each step the angles the robot measures (the motors', the
  joints', the hinge's and the chain's from the camera) get Gaussian noise of 0.005 rad and the
  velocities of 0.05 rad/s, drawn from the environment's own generator (the same seed gives the
  same numbers); the currents 0.005 "A". The observation *and* the reward read the measured
  values, as on the robot: a chain hanging still no longer scores as synchronized (six noisy
  velocities give a synchrony ratio of about 0.4, not version 0's 0.9).
* **The paper's state**, 72 numbers: per VSA both motors' angles and currents, the shaft's angle
  and velocity, its equilibrium point, the springs' energy, its torque and stiffness, the two
  commands and their smoothed deviations (14 x 5), and the chain's swing angle and its rate from
  the camera (``pendulum_angle``, ``pendulum_velocity``: the line from the bar to the chain's
  centre of mass, the q_pend the reward reads). The equilibrium point, stiffness, torque and
  energy are computed from the measured motor and shaft angles (the robot computes them so
  too). Stand-ins: the currents are the springs' tensions over a torque constant (no motor
  electrics), the energy is the springs' elastic energy, and the motors follow their targets
  with a first-order lag.

Kept from version 0: six links of 0.1 m, the first on a passive hinge; the action (10 numbers
in [-1, 1]) are the deviations of the angle and stiffness commands, smoothed (d <- 0.8 d + 0.2
a) and added to the commands (at most 0.15 rad and 0.1 Nm/rad a step; angles in [-pi/2, pi/2],
stiffness in [0.5, 4] Nm/rad); 20 Hz control, a 300-step time limit (a truncation); the paper's
reward over the six axes,
r = -cos(max(|q_pend|, |q_pend'|)) * (2 - |qdot_pend'| / 2 pi) * (2 - |sum_i qdot_i'| / sum_i |qdot_i'|),
its first two factors floored at 0.05 and 0.1 so that it stays negative (r <= -0.005); and the
episode metrics ``amplitude``, ``frequency``, ``synchrony``, ``survival``, now of the measured
values too.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from tdterm.train.envs.swing_chain import ChainView

__all__ = ["CURRENT_LIMIT", "METRICS", "N_VSA", "OBSERVATION", "SwingChainV1Env"]

N_VSA = 5
LINK_LENGTH = 0.1
LINK_MASS = 0.1
FRAME_SKIP = 10  # physics steps of 5 ms per control step: 20 Hz
TIMESTEP = 0.005
THETA_MAX = math.pi / 2
K_MIN, K_MAX = 0.5, 4.0  # Nm/rad
STEP_THETA, STEP_K = 0.15, 0.1
SMOOTHING = 0.8
SPRING = 2.0  # C, Nm/rad²: each spring's torque is C d²
TORQUE_PER_AMP = 1.0  # K_T, Nm of a spring's tension per "A" of its motor
MOTOR_LAG = 0.03  # s: the motors' first-order time constant
JOINT_DAMPING = 0.05  # b, Nms/rad (the VSA's own friction)
HINGE_DAMPING = 0.002
CURRENT_LIMIT = 1.0
ANGLE_NOISE, VELOCITY_NOISE, CURRENT_NOISE = 0.005, 0.05, 0.005
METRICS = ("amplitude", "frequency", "synchrony", "survival")
# The observation's entries, in order: what each of the 72 numbers is.
PER_VSA = ("motor1", "motor2", "current1", "current2", "angle", "velocity", "equilibrium", "energy", "torque",
           "stiffness", "theta_command", "k_command", "theta_deviation", "k_deviation")  # fmt: skip
OBSERVATION = tuple(f"vsa{i}.{name}" for i in range(1, N_VSA + 1) for name in PER_VSA) + (
    "pendulum_angle",
    "pendulum_velocity",
)


def _model_xml() -> str:
    links = []
    for i in range(N_VSA + 1):
        joint = (
            f'<joint name="bar" type="hinge" axis="0 1 0" damping="{HINGE_DAMPING}"/>'
            if i == 0
            else f'<joint name="vsa{i}" type="hinge" axis="0 1 0" damping="{JOINT_DAMPING}" range="-2.6 2.6" '
            'limited="true"/>'
        )
        pos = "0 0 0" if i == 0 else f"0 0 {-LINK_LENGTH}"
        links.append(
            f'<body name="link{i}" pos="{pos}">{joint}'
            f'<geom type="capsule" fromto="0 0 0 0 0 {-LINK_LENGTH}" size="0.02" mass="{LINK_MASS}" '
            f'rgba="{0.2 + 0.12 * i} 0.4 0.8 1"/>'
        )
    chain = "".join(links) + "</body>" * (N_VSA + 1)
    motors = "".join(f'<motor name="a{i}" joint="vsa{i}" gear="1"/>' for i in range(1, N_VSA + 1))
    return (
        f'<mujoco model="swing-chain-v1"><option timestep="{TIMESTEP}" integrator="implicitfast">'
        '<flag contact="disable"/></option>'
        '<visual><global offwidth="480" offheight="480"/></visual>'
        '<worldbody><light pos="0 -1 2" dir="0 1 -1"/>'
        '<geom type="plane" size="1 1 0.1" pos="0 0 0" rgba="0.9 0.9 0.9 1"/>'
        '<geom type="cylinder" fromto="0 -0.2 1 0 0.2 1" size="0.01" rgba="0.3 0.3 0.3 1"/>'
        f'<body name="root" pos="0 0 1">{chain}</body>'
        '<camera name="side" pos="0 -1.5 0.72" xyaxes="1 0 0 0 0 1"/>'
        f"</worldbody><actuator>{motors}</actuator></mujoco>"
    )


def spring_state(m1, m2, q):
    """The antagonistic springs at motor angles ``m1``, ``m2`` and shaft angle ``q`` (arrays):
    (torque without damping, current of motor 1, of motor 2, the springs' energy)."""
    d1 = np.maximum(m1 - q, 0.0)
    d2 = np.maximum(q - m2, 0.0)
    torque = SPRING * (d1 * d1 - d2 * d2)
    return (
        torque,
        SPRING * d1 * d1 / TORQUE_PER_AMP,
        SPRING * d2 * d2 / TORQUE_PER_AMP,
        SPRING * (d1**3 + d2**3) / 3.0,
    )


def motor_targets(theta, k):
    """The motor angles that give equilibrium ``theta`` and stiffness ``k``."""
    spread = k / (4.0 * SPRING)
    return theta + spread, theta - spread


class SwingChainV1Env(ChainView, gym.Env):
    """Synchronized swinging of a chain of five antagonistic VSAs hanging from a bar, with noisy
    sensors (see the module)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, render_mode: str | None = None, current_limit: float = CURRENT_LIMIT, noise: bool = True):
        import mujoco  # noqa: PLC0415  (mujoco loads on first use)

        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(_model_xml())
        self.data = mujoco.MjData(self.model)
        self.render_mode = render_mode
        self.current_limit = float(current_limit)
        self.noise = bool(noise)
        self._renderer = None
        self._bar = self.model.joint("bar").qposadr[0]
        self._root = self.model.body("root").id
        self._first = self.model.body("link0").id
        high = np.full(len(OBSERVATION), np.inf, np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2 * N_VSA,), dtype=np.float32)
        self._lag = 1.0 - math.exp(-TIMESTEP / MOTOR_LAG)
        self._theta = np.zeros(N_VSA)
        self._k = np.full(N_VSA, K_MIN)
        self._smooth = np.zeros(2 * N_VSA)
        self._m1 = np.zeros(N_VSA)
        self._m2 = np.zeros(N_VSA)

    # -- the chain ---------------------------------------------------------------------------
    def _noise(self, scale: float, size: int | None = None):
        if not self.noise:
            return 0.0 if size is None else np.zeros(size)
        return self.np_random.normal(0.0, scale, size)

    def _measure(self) -> dict:
        """What the robot's sensors read now: the true state plus noise."""
        d = self.data
        q_pend, qd_pend = self._pendulum()
        return {
            "q": d.qpos[1:] + self._noise(ANGLE_NOISE, N_VSA),
            "qd": d.qvel[1:] + self._noise(VELOCITY_NOISE, N_VSA),
            "hinge": d.qpos[self._bar] + self._noise(ANGLE_NOISE),
            "hinge_velocity": d.qvel[self._bar] + self._noise(VELOCITY_NOISE),
            "m1": self._m1 + self._noise(ANGLE_NOISE, N_VSA),
            "m2": self._m2 + self._noise(ANGLE_NOISE, N_VSA),
            "q_pend": q_pend + self._noise(ANGLE_NOISE),
            "qd_pend": qd_pend + self._noise(VELOCITY_NOISE),
        }

    def _obs(self, seen: dict, currents: tuple) -> np.ndarray:
        torque, _, _, energy = spring_state(seen["m1"], seen["m2"], seen["q"])
        per_vsa = np.stack(
            [
                seen["m1"],
                seen["m2"],
                currents[0] + self._noise(CURRENT_NOISE, N_VSA),
                currents[1] + self._noise(CURRENT_NOISE, N_VSA),
                seen["q"],
                seen["qd"] / 10.0,
                (seen["m1"] + seen["m2"]) / 2.0,
                energy,
                torque,
                (seen["m1"] - seen["m2"]) * 2.0 * SPRING / K_MAX,
                self._theta,
                (self._k - K_MIN) / (K_MAX - K_MIN),
                self._smooth[:N_VSA],
                self._smooth[N_VSA:],
            ],
            axis=1,
        ).ravel()
        return np.concatenate([per_vsa, [seen["q_pend"], seen["qd_pend"] / 10.0]]).astype(np.float32)

    def _physics(self) -> np.ndarray:
        """One control step: the motors move toward their targets, the springs push, for
        FRAME_SKIP physics steps; the largest current of each motor pair along the way."""
        target1, target2 = motor_targets(self._theta, self._k)
        d = self.data
        peak = np.zeros(N_VSA)
        for _ in range(FRAME_SKIP):
            self._m1 += self._lag * (target1 - self._m1)
            self._m2 += self._lag * (target2 - self._m2)
            torque, c1, c2, _ = spring_state(self._m1, self._m2, d.qpos[1:])
            d.ctrl[:] = torque
            self._mj.mj_step(self.model, d)
            peak = np.maximum(peak, np.maximum(c1, c2))
        return peak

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
        self._m1, self._m2 = motor_targets(self._theta, self._k)
        self._mj.mj_forward(self.model, self.data)
        _, c1, c2, _ = spring_state(self._m1, self._m2, self.data.qpos[1:])
        return self._obs(self._measure(), (c1, c2)), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        d = self.data
        q_pend, _ = self._pendulum()
        self._smooth = SMOOTHING * self._smooth + (1.0 - SMOOTHING) * a
        self._theta = np.clip(self._theta + STEP_THETA * self._smooth[:N_VSA], -THETA_MAX, THETA_MAX)
        self._k = np.clip(self._k + STEP_K * self._smooth[N_VSA:], K_MIN, K_MAX)
        # Before: the new commands' motor angles against the state the step starts from.
        _, b1, b2, _ = spring_state(*motor_targets(self._theta, self._k), d.qpos[1:])
        peak = self._physics()
        _, c1, c2, _ = spring_state(self._m1, self._m2, d.qpos[1:])
        current = float(max(b1.max(), b2.max(), peak.max(), c1.max(), c2.max()))
        seen = self._measure()
        q_before = q_pend + self._noise(ANGLE_NOISE)
        axes = np.r_[seen["hinge_velocity"], seen["qd"]]  # the six axes, as measured
        spread = float(np.sum(np.abs(axes)))
        synchrony = abs(float(np.sum(axes))) / spread if spread > 1e-9 else 0.0
        swing = max(abs(q_before), abs(seen["q_pend"]))
        amplitude = max(math.cos(swing), 0.05)
        frequency = max(2.0 - abs(seen["qd_pend"]) / (2.0 * math.pi), 0.1)
        reward = -amplitude * frequency * (2.0 - synchrony)
        failed = current > self.current_limit
        info: dict[str, Any] = {
            "metrics": {
                "amplitude": 1.0 - math.cos(min(swing, math.pi)),
                "frequency": min(abs(seen["qd_pend"]) / (4.0 * math.pi), 1.0),
                "synchrony": synchrony,
                "survival": 1.0,
            },
            "current": current,
            "swing": abs(self._pendulum()[0]),  # the true amplitude, for benchmarks
        }
        if failed:
            info["failure"] = "overcurrent"
        return self._obs(seen, (c1, c2)), float(reward), bool(failed), False, info
