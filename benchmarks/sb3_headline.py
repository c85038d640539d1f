"""The paper's headline inside Stable-Baselines3's own SAC (not part of the test suite).

HandlerSAC (tdterm.train.integrations.sb3) on pendulum-mujoco with the negative offset (-10), 60k
env steps, one run per seed, two worker processes, one torch thread each: `zero` should
collapse (test median < 100: the agent learns to end the episode at once) and `underest`
reach >= 5x zero's median. Prints each run's test median (100 deterministic test episodes,
original reward), the verdicts, and the wall time.

Usage: python benchmarks/sb3_headline.py [--seeds 0 1 2 3] [--steps 60000] [--workers 2]
       [--truncation terminal|bootstrap] [--targets terminal|all] [--handlers zero underest]
       [--json-out FILE]

``--targets all``: every TD target from tdterm's td_target with the value bounds (as tdterm's own
SAC), not only the terminal ones.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _run(job):
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    from tdterm.train.integrations.sb3 import HandlerSAC
    from tdterm.train.tasks import make_env

    handler, seed, steps, truncation, targets = job
    started = time.time()
    env = make_env("pendulum-mujoco", "negative", truncation="bootstrap")  # SB3 decides (HandlerSAC's truncation)
    model = HandlerSAC("MlpPolicy", env, handler=handler, lam=0.5, value_bounds=True, truncation=truncation,
                       targets=targets, learning_starts=5000, device="cpu", seed=seed, verbose=0)  # fmt: skip
    model.learn(steps)
    test = make_env("pendulum-mujoco", "negative", truncation="bootstrap")
    returns = []
    for i in range(100):
        obs, _ = test.reset(seed=10_000 * (seed + 1) + i)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = test.step(action)
            total += info["original_reward"]
            done = terminated or truncated
        returns.append(total)
    return {"handler": handler, "seed": seed, "test_median": statistics.median(returns),
            "seconds": round(time.time() - started, 1)}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--truncation", default="terminal", choices=["terminal", "bootstrap"])
    parser.add_argument("--targets", default="terminal", choices=["terminal", "all"])
    parser.add_argument("--handlers", nargs="+", default=["zero", "underest"])
    parser.add_argument("--json-out", type=Path)
    args = parser.parse_args()
    jobs = [(h, s, args.steps, args.truncation, args.targets) for s in args.seeds for h in args.handlers]
    started = time.time()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        rows = []
        for row in pool.imap(_run, jobs):
            rows.append(row)
            print(f"{row['handler']:9s} seed {row['seed']}: test median {row['test_median']:8.1f} ({row['seconds']} s)",
                  flush=True)  # fmt: skip
    wall = time.time() - started
    by = {(r["handler"], r["seed"]): r["test_median"] for r in rows}
    if "zero" in args.handlers:
        collapsed = sum(by[("zero", s)] < 100 for s in args.seeds)
        print(f"zero collapses (< 100): {collapsed} of {len(args.seeds)} seeds")
    if {"zero", "underest"} <= set(args.handlers):
        learned = sum(by[("underest", s)] >= 5 * by[("zero", s)] for s in args.seeds)
        print(f"underest >= 5x zero: {learned} of {len(args.seeds)} seeds")
    print(f"wall time {wall / 60:.1f} min, {args.workers} workers")
    if args.json_out:
        args.json_out.write_text(json.dumps({"rows": rows, "wall_seconds": wall, "args": vars(args)}, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
