"""Where PPO's time goes per env step: tdterm's PPO and Stable-Baselines3's PPO inside
``VecNormalize``, at their defaults (observation and reward normalization), side by side.

Each side trains ``--steps`` env steps of one task in its own process (one torch thread),
alternating A B A B over ``--repeats``, with timers around the parts of a step: the
simulator's ``step`` and ``reset`` (the same gymnasium env on both sides), the policy's
forward pass as it acts, the normalizers, the rollout's storage, the update (PPO's epochs of
minibatches) and what is left (the training loop's own Python). Prints microseconds per env
step for each part, the rates, and what the simulator alone would allow: the ratio a learner
that cost nothing could reach against SB3.

The timers wrap methods in place (a perf_counter pair per call); their own cost is measured
and printed, and the rates they give are a little below throughput.py's.

With ``--stacking K`` it also measures what stepping K members of a grid together (one NumPy
call for all, as SAC's stacks do) would save: the policy's forward pass as it acts and a
minibatch's forward and backward pass, K members one by one against one batched call, with
whether the batched numbers are the same bits.

With ``--against DIR`` (another checkout, e.g. ``git worktree add DIR COMMIT``) that tree's
tdterm is profiled too, in the same alternation: a change's profile before and after.

Usage: python benchmarks/profile_ppo.py [--task pendulum-mujoco] [--steps 20480] [--repeats 2]
       [--against DIR] [--stacking 8]
Needs the 'bench' extra (stable-baselines3).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PARTS = {
    "tdterm": ["env.step", "env.reset", "policy forward (acting)", "normalizers", "act (sampling, the rest)",
               "observe (rollout storage)", "update: targets (td_target)", "update: minibatch gradients",
               "update: Adam + weights refresh", "update (values, GAE, the rest)", "loop (the rest)"],
    "sb3": ["env.step", "env.reset", "policy forward (acting)", "VecNormalize", "rollout storage", "update",
            "loop (the rest)"],
}  # fmt: skip


class Timers:
    """Exclusive times: a timed call's own time, less the timed calls inside it, goes to its
    label, so the parts add up to the whole."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.calls = 0
        self.stack: list[list[float]] = []  # [start, time of the timed calls inside]

    def wrap(self, owner, name: str, label: str) -> None:
        """Time ``owner.name`` (a class's method or an instance's attribute) under ``label``."""
        inner = getattr(owner, name)
        seconds, stack = self.seconds, self.stack
        seconds.setdefault(label, 0.0)
        clock = time.perf_counter

        def timed(*args, **kwargs):
            frame = [clock(), 0.0]
            stack.append(frame)
            try:
                return inner(*args, **kwargs)
            finally:
                elapsed = clock() - frame[0]
                stack.pop()
                seconds[label] += elapsed - frame[1]
                if stack:
                    stack[-1][1] += elapsed
                self.calls += 1

        setattr(owner, name, timed)


def timer_cost() -> float:
    """Seconds one timed call adds, measured on a no-op."""

    class Box:
        def f(self):
            return None

    t = Timers()
    t.wrap(Box, "f", "x")
    b, n = Box(), 200_000
    start = time.perf_counter()
    for _ in range(n):
        b.f()
    timed = time.perf_counter() - start
    plain = Box.__dict__["f"]
    start = time.perf_counter()
    for _ in range(n):
        plain(b)
    return max(0.0, (timed - (time.perf_counter() - start)) / n)


def _timed_env(t: Timers, env):
    t.wrap(env, "step", "env.step")
    t.wrap(env, "reset", "env.reset")
    return env


def child_tdterm(task: str, steps: int, t: Timers) -> float:
    import tdterm.train.learners.ppo as ppo
    import tdterm.train.tasks as tasks
    from tdterm.core.runs import RunConfig
    from tdterm.train.learners.normalize import ObservationNormalizer, RewardScaler, RunningMeanStd
    from tdterm.train.learners.stacked import MemberAdam, StackedMLP
    from tdterm.train.training import train_group

    make_env = tasks.make_env
    tasks.make_env = lambda *a, **k: _timed_env(t, make_env(*a, **k))
    t.wrap(ppo.PPOLearner, "act", "act (sampling, the rest)")
    t.wrap(ppo.PPOLearner, "_policy_mean", "policy forward (acting)")
    for owner, name in ((RunningMeanStd, "update"), (ObservationNormalizer, "__call__"), (RewardScaler, "__call__")):
        t.wrap(owner, name, "normalizers")
    t.wrap(ppo.PPOLearner, "observe", "observe (rollout storage)")
    t.wrap(ppo.PPOLearner, "update", "update (values, GAE, the rest)")
    t.wrap(ppo, "td_target", "update: targets (td_target)")
    t.wrap(ppo.PPOLearner, "_numpy_gradient", "update: minibatch gradients")
    t.wrap(MemberAdam, "step", "update: Adam + weights refresh")
    t.wrap(StackedMLP, "refresh", "update: Adam + weights refresh")
    config = RunConfig("ppo", "zero", task, "original", 0, episodes=10**9, max_steps=steps, test_episodes=1,
                       truncation="bootstrap")  # fmt: skip
    (result,) = train_group([config])
    return result.train_seconds


def child_sb3(task: str, steps: int, t: Timers) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.buffers import RolloutBuffer
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from tdterm.train.tasks import make_env

    raw = _timed_env(t, make_env(task, "original", truncation="bootstrap"))
    env = VecNormalize(DummyVecEnv([lambda: raw]), norm_obs=True, norm_reward=True, clip_obs=10.0, clip_reward=10.0,
                       gamma=0.99)  # fmt: skip
    model = PPO("MlpPolicy", env, learning_rate=3e-4, n_steps=2048, batch_size=64, n_epochs=10, gamma=0.99,
                gae_lambda=0.95, policy_kwargs={"net_arch": [64, 64]}, device="cpu", seed=0, verbose=0)  # fmt: skip
    t.wrap(VecNormalize, "step_wait", "VecNormalize")
    t.wrap(ActorCriticPolicy, "forward", "policy forward (acting)")
    t.wrap(RolloutBuffer, "add", "rollout storage")
    t.wrap(PPO, "train", "update")
    # (The update's own forward passes go through evaluate_actions, not forward: inside "update".)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    return time.perf_counter() - start


def child(args) -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    if args.code:
        sys.path.insert(0, str(Path(args.code).resolve()))  # the tdterm to measure
    import torch

    torch.set_num_threads(1)
    t = Timers()
    seconds = (child_tdterm if args.impl == "tdterm" else child_sb3)(args.task, args.steps, t)
    s = dict(t.seconds)
    s["loop (the rest)"] = seconds - sum(s.values())
    print(json.dumps({"seconds": seconds, "parts": s, "calls": t.calls, "timer_s": timer_cost()}))


def run(impl: str, args, code: str | None = None) -> dict:
    cmd = [sys.executable, __file__, "--child", impl, "--task", args.task, "--steps", str(args.steps)]
    cmd += ["--code", code] if code else []
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if out.returncode != 0:
        raise SystemExit(f"{impl} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def stacking(k: int, obs_dim: int, act_dim: int, repeats: int = 900) -> None:
    """K members' acting forward pass and minibatch forward+backward, one by one and batched."""
    import numpy as np
    import torch

    from tdterm.train.learners.stacked import StackedMLP

    torch.set_num_threads(1)
    sizes = [obs_dim, 64, 64, act_dim]
    gens = [torch.Generator().manual_seed(s) for s in range(k)]
    stacked = StackedMLP(k, 2, sizes, generators=gens, activation="tanh")
    singles = [
        StackedMLP(1, 2, sizes, generators=[torch.Generator().manual_seed(s)], activation="tanh") for s in range(k)
    ]
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((k, obs_dim)).astype(np.float32)
    batch = rng.standard_normal((k, 64, obs_dim)).astype(np.float32)
    g_out = rng.standard_normal((2 * k, 64, act_dim)).astype(np.float32)
    policy_all = [(w[0::2], b[0::2]) for w, b in stacked.numpy_layers()]  # each member's policy row
    layers_all = stacked.numpy_layers()
    grads_all = list(zip(*[iter([g.numpy() for g in stacked.grads])] * 2))
    one = [(n.numpy_layers(0), n.numpy_layers(), list(zip(*[iter([g.numpy() for g in n.grads])] * 2))) for n in singles]

    def act_each():
        return [singles[m].numpy_forward(one[m][0], obs[m]) for m in range(k)]

    def act_batched():
        return stacked.numpy_forward(policy_all, obs[:, None, :])

    def minibatch_each():
        for m in range(k):
            cache: list = []
            singles[m].numpy_forward(one[m][1], batch[m], cache=cache)
            singles[m].numpy_backward(one[m][1], cache, g_out[2 * m : 2 * m + 2].copy(), one[m][2])

    def minibatch_batched():
        cache: list = []
        stacked.numpy_forward(layers_all, np.repeat(batch, 2, axis=0), cache=cache)
        stacked.numpy_backward(layers_all, cache, g_out.copy(), grads_all)

    def clock(f, n):
        start = time.perf_counter()
        for _ in range(n):
            f()
        return (time.perf_counter() - start) / n * 1e6

    def paired(f, g, rounds=9):
        """Medians over rounds alternating f and g (a busy machine's speed moves within seconds)."""
        f(), g()
        times = [(clock(f, max(1, repeats // rounds)), clock(g, max(1, repeats // rounds))) for _ in range(rounds)]
        return statistics.median(t for t, _ in times), statistics.median(t for _, t in times)

    # The same weights in both (the stacked net's rows copied into the singles), for the bits.
    for m, net in enumerate(singles):
        for block, mine in zip(stacked.master, net.master):
            mine.copy_(block[2 * m : 2 * m + 2])
    same_act = all(a.tobytes() == b.tobytes() for a, b in zip(act_each(), act_batched()[:, 0]))
    a_each, a_batched = paired(act_each, act_batched)
    mb_each, mb_batched = paired(minibatch_each, minibatch_batched)
    same_grad = all(
        np.array_equal(g1[0], g2[0][2 * m : 2 * m + 2]) for m in range(k) for g1, g2 in zip(one[m][2], grads_all)
    )
    print(f"\nstepping {k} members together ({obs_dim} observations, {act_dim} actions, 64x64 tanh, minibatch 64):")
    print(f"  acting forward:         {a_each / k:6.1f} us a member one by one, {a_batched / k:6.1f} batched "
          f"({a_each / a_batched:.1f}x; same bits: {same_act})")  # fmt: skip
    print(f"  minibatch fwd+backward: {mb_each / k:6.1f} us a member one by one, {mb_batched / k:6.1f} batched "
          f"({mb_each / mb_batched:.2f}x; same bits: {same_grad})")  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pendulum-mujoco")
    p.add_argument("--steps", type=int, default=20480)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--against", metavar="DIR", help="also profile the tdterm in DIR (before a change)")
    p.add_argument("--stacking", type=int, metavar="K", help="also measure K members stepped together")
    p.add_argument("--child", choices=["tdterm", "sb3"], dest="impl", help=argparse.SUPPRESS)
    p.add_argument("--code", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.impl:
        child(args)
        return 0
    import numpy as np

    from tdterm.core.machine import cpu_flags, cpu_model

    flags = cpu_flags()
    native = "amx" if "amx_bf16" in flags else ("avx512_bf16" if "avx512_bf16" in flags else "none")
    print(f"CPU: {cpu_model()} (native bf16: {native}); {args.task}, {args.steps} env steps a run, "
          f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)  # fmt: skip
    sides = {"sb3": ("sb3", None), "tdterm": ("tdterm", None)}
    if args.against:
        sides["tdterm@" + Path(args.against).name] = ("tdterm", args.against)
    runs: dict[str, list[dict]] = {side: [] for side in sides}
    for _ in range(args.repeats):
        for side, (impl, code) in sides.items():
            runs[side].append(run(impl, args, code))
    parts = {side: PARTS[impl] for side, (impl, _) in sides.items()}
    per_step = {
        side: {k: statistics.median(r["parts"].get(k, 0.0) for r in rs) / args.steps * 1e6 for k in parts[side]}
        for side, rs in runs.items()
    }
    total = {side: statistics.median(r["seconds"] for r in rs) / args.steps * 1e6 for side, rs in runs.items()}
    for side in runs:
        label = "SB3 PPO + VecNormalize" if side == "sb3" else f"{side} PPO (defaults: normalized)"
        print(f"\n{label}: {1e6 / total[side]:.0f} env-steps/s, {total[side]:.1f} us an env step "
              f"(median of {args.repeats})")  # fmt: skip
        for k in parts[side]:
            v = per_step[side][k]
            print(f"  {k:32s} {v:8.1f} us  {100 * v / total[side]:5.1f}%")
        r = runs[side][0]
        print(f"  (timers: {r['calls'] / args.steps:.1f} timed calls a step at {r['timer_s'] * 1e6:.2f} us each, "
              f"{r['calls'] / args.steps * r['timer_s'] * 1e6:.1f} us a step inside these figures)")  # fmt: skip
    for side in runs:
        if side.startswith("tdterm@"):
            pairs = [b["seconds"] / a["seconds"] for a, b in zip(runs["tdterm"], runs[side])]
            print(f"\ntdterm / {side}: {statistics.median(pairs):.3f}x (pairs: {', '.join(f'{x:.3f}' for x in pairs)})")
    if args.stacking:
        from tdterm.train.tasks import make_env

        env = make_env(args.task, "original", truncation="bootstrap")
        stacking(args.stacking, int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape)))
    pairs = [s["seconds"] / t["seconds"] for s, t in zip(runs["sb3"], runs["tdterm"])]
    env_us = per_step["tdterm"]["env.step"] + per_step["tdterm"]["env.reset"]
    print(f"\ntdterm / SB3: {statistics.median(pairs):.2f}x (pairs: {', '.join(f'{x:.2f}' for x in pairs)})")
    print(f"the simulator alone (tdterm's env.step + reset, {env_us:.1f} us a step): a learner that cost nothing "
          f"would reach {total['sb3'] / env_us:.1f}x SB3; tdterm's learner costs {total['tdterm'] - env_us:.1f} us "
          f"a step, SB3's {total['sb3'] - per_step['sb3']['env.step'] - per_step['sb3']['env.reset']:.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
