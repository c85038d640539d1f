"""The swing-chain task under fixed policies: what a random policy, holding still, an aggressive
policy and a hand-made pump do to the chain -- the numbers behind the task's design
(tdterm/envs/swing_chain.py, "Why these numbers") -- and the env's speed.

For each policy, over EPISODES seeded episodes: the mean episode length (of the 300-step time
limit), the return, each episode metric (as the training loop records it: its sum over the
steps / 300, so a failed episode scores 0 for its remaining steps), the failure rate, and the
median and 99th percentile of the current ("A"; the failure limit is 1).

Usage: python benchmarks/swing_chain.py [--episodes 20]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    import numpy as np

    from tdterm.envs.swing_chain import METRICS
    from tdterm.machine import cpu_model
    from tdterm.tasks import make_env

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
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


if __name__ == "__main__":
    sys.exit(main())
