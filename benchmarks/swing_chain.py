"""The swing-chain task under fixed policies: what a random policy, holding still, an aggressive
policy and a hand-made pump do to the chain -- the numbers behind the task's design
(tdterm/train/envs/swing_chain.py, "Why these numbers") -- and the env's speed.

For each policy, over EPISODES seeded episodes: the mean episode length (of the 300-step time
limit), the return, each episode metric (as the training loop records it: its sum over the
steps / 300, so a failed episode scores 0 for its remaining steps), the failure rate, and the
median and 99th percentile of the current ("A"; the failure limit is 1).

Usage: python benchmarks/swing_chain.py [--episodes 20]
       python benchmarks/swing_chain.py --version 1 [--episodes 10] [--sweep]

``--version 1``: the design criteria of ``swing-chain-v1`` as a table of the hand-made policies
of tdterm.train.envs.swing_chain_policies (what tests/test_swing_chain.py keeps): per policy, over its
seeded episodes, the mean return, the largest swing |q_pend| (true, not measured), the largest
current, the mean length (steps to failure where it fails), the failures, the measured synchrony
and the first step at which the chain swung 0.5 rad. ``--sweep`` also searches the pump's phase,
stiffness and stroke (how PUMP was chosen).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    import numpy as np

    from tdterm.core.machine import cpu_model
    from tdterm.train.envs.swing_chain import METRICS
    from tdterm.train.tasks import make_env

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--version", type=int, default=0, choices=(0, 1))
    parser.add_argument("--sweep", action="store_true")
    args = parser.parse_args()
    if args.version == 1:
        return criteria(args.episodes, args.sweep)
    env = make_env("swing-chain", "original", truncation="bootstrap")
    rng = np.random.default_rng(0)

    def pump(step, obs):
        # commands toward minus the chain's swing velocity: the best of a few hand-made pumps
        theta = obs[10:15]
        target = -0.45 * np.sign(obs[-1]) * np.ones(5)
        return np.r_[np.clip(4.0 * (target - theta), -1, 1), np.zeros(5)]

    policies = {
        "random (uniform actions)": lambda step, obs: rng.uniform(-1, 1, 10),
        "hold still (zero actions)": lambda step, obs: np.zeros(10),
        "aggressive (stiff, full-range square wave)": lambda step, obs: np.r_[
            np.full(5, 1.0 if (step // 10) % 2 else -1.0), np.ones(5)
        ],
        "pump (soft, against the swing velocity)": pump,
    }
    print(f"CPU: {cpu_model()}; {args.episodes} episodes a policy, time limit 300 steps")
    header = ["policy", "length", "return", *METRICS, "failed", "current p50", "p99"]
    print("| " + " | ".join(header) + " |")
    print("|" + " --- |" * len(header))
    steps_total, seconds = 0, 0.0
    for name, policy in policies.items():
        lengths, returns, failed, currents = [], [], 0, []
        sums = dict.fromkeys(METRICS, 0.0)
        for episode in range(args.episodes):
            obs, _ = env.reset(seed=episode)
            total, step = 0.0, 0
            started = time.perf_counter()
            while True:
                obs, _, terminated, truncated, info = env.step(policy(step, obs))
                step += 1
                total += info["original_reward"]
                currents.append(info["current"])
                for k in METRICS:
                    sums[k] += info["metrics"][k] / 300 / args.episodes
                if terminated or truncated:
                    failed += int(terminated)
                    break
            seconds += time.perf_counter() - started
            steps_total += step
            lengths.append(step)
            returns.append(total)
        p50, p99 = np.percentile(currents, [50, 99])
        row = [name, f"{np.mean(lengths):.1f}", f"{np.mean(returns):.1f}", *(f"{sums[k]:.4f}" for k in METRICS),
               f"{failed}/{args.episodes}", f"{p50:.2f}", f"{p99:.2f}"]  # fmt: skip
        print("| " + " | ".join(row) + " |")
    print(f"env speed (with the wrappers and the policies): {steps_total / seconds:.0f} steps/s on one core")
    return 0


def criteria(episodes: int, sweep: bool) -> int:
    import math

    import numpy as np

    from tdterm.core.machine import cpu_flags, cpu_model
    from tdterm.train.envs.swing_chain_policies import PUMP, episode, greedy_pump, hold_still, pump, uniform
    from tdterm.train.envs.swing_chain_v1 import SwingChainV1Env

    env = SwingChainV1Env()
    policies = {
        "hold still (zero actions)": hold_still(),
        f"pump (stroke {PUMP['stroke']}, stiffness {PUMP['stiffness']}, current-aware)": pump(),
        "pump hard (stroke 0.45, stiffness 3, no guard)": pump(stroke=0.45, stiffness=3.0, current_guard=math.inf),
        "greedy (full stiffness, full range)": greedy_pump(),
        "uniform random": uniform(),
        **{f"gentle pump, stroke {a}": pump(stroke=a) for a in (0.02, 0.05, 0.1, 0.15, 0.2)},
    }
    flags = ", ".join(cpu_flags()) or "no AVX-512, no AMX"
    print(f"CPU: {cpu_model()} ({flags}); swing-chain-v1, {episodes} episodes a policy, time limit 300 steps")
    header = ["policy", "return", "peak swing (rad)", "peak current", "length", "failed", "synchrony", "0.5 rad at"]
    print("| " + " | ".join(header) + " |")
    print("|" + " --- |" * len(header))
    for name, policy in policies.items():
        runs = [episode(env, policy, seed) for seed in range(episodes)]
        reached = [r["half_rad_step"] for r in runs if r["half_rad_step"] is not None]
        row = [name, f"{np.mean([r['return'] for r in runs]):.1f}", f"{np.mean([r['swing'] for r in runs]):.2f}",
               f"{np.mean([r['current'] for r in runs]):.2f}", f"{np.mean([r['length'] for r in runs]):.1f}",
               f"{sum(r['failed'] for r in runs)}/{episodes}", f"{np.mean([r['synchrony'] for r in runs]):.2f}",
               f"step {np.mean(reached):.0f} ({len(reached)}/{episodes})" if reached else "never"]  # fmt: skip
        print("| " + " | ".join(row) + " |")
    if sweep:
        print("\nsweep (3 episodes each): phase, stiffness, stroke -> return, peak swing, peak current, length")
        found = []
        for phase in np.linspace(0, 2 * math.pi, 8, endpoint=False):
            for stiffness in (1.0, 2.0, 3.0):
                for stroke in (0.2, 0.3, 0.45):
                    runs = [episode(env, pump(stroke, stiffness, phase), seed) for seed in range(3)]
                    found.append((np.mean([r["return"] for r in runs]), phase, stiffness, stroke,
                                  np.mean([r["swing"] for r in runs]), np.mean([r["current"] for r in runs]),
                                  np.mean([r["length"] for r in runs])))  # fmt: skip
        surviving = [f for f in found if f[6] >= 300]
        for f in sorted(surviving, key=lambda f: -f[0])[:8]:
            print(
                f"  phase {f[1]:.2f} stiffness {f[2]} stroke {f[3]}: {f[0]:.1f}, {f[4]:.2f} rad, {f[5]:.2f}, {f[6]:.0f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
