"""What a stack's handlers cost: one bf16 SAC stack of 8 runs, an update per env step, with
the handlers all `zero`, all `underest` (which reads V(s) as well as V(s')), and mixed as
`tdterm run` mixes them across cells; blocks of updates alternate between the stacks in one
process, so a busy machine slows each alike. Prints ms an update per run and the ratio to
`zero` alone (min over blocks).

Usage: python benchmarks/stack_mix.py [--obs-dim 4 --act-dim 1] [--blocks 4] [--updates 60]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

STACKS = {
    "zero x8": ["zero"] * 8,
    "underest x8": ["underest"] * 8,
    "mixed: underest x2, ignore x6": ["underest"] * 2 + ["ignore"] * 6,
    "mixed: underest, zero, ignore, zero x5": ["underest", "zero", "ignore"] + ["zero"] * 5,
    "mixed: underest x3, zero x3, ignore x2": ["underest"] * 3 + ["zero"] * 3 + ["ignore"] * 2,
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--obs-dim", type=int, default=4)  # pendulum-mujoco's
    parser.add_argument("--act-dim", type=int, default=1)
    parser.add_argument("--blocks", type=int, default=4)
    parser.add_argument("--updates", type=int, default=60)
    args = parser.parse_args()

    import numpy as np
    import torch

    from benchmarks.profile_sac import random_step
    from tdterm.learners import learner_config
    from tdterm.learners.sac import SACLearner
    from tdterm.training import tune_malloc

    tune_malloc()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as training does
    k, od, ad = 8, args.obs_dim, args.act_dim
    rng = np.random.default_rng(0)

    def step(learner):
        random_step(learner, rng, k, od, ad, terminal=0.05)

    config = learner_config("sac", {"precision": "bf16", "learning_starts": 3000})
    learners = {}
    for name, handlers in STACKS.items():
        learner = SACLearner(od, ad, handler=handlers, lam=[0.5] * k, seed=list(range(k)), config=config,
                             capacity_hint=50_000)  # fmt: skip
        for _ in range(3020):
            step(learner)
        learners[name] = learner
    times = {name: [] for name in STACKS}
    for _ in range(args.blocks):
        for name, learner in learners.items():
            start = time.perf_counter()
            for _ in range(args.updates):
                step(learner)
            times[name].append((time.perf_counter() - start) / args.updates / k * 1e3)
    base = min(times["zero x8"])
    for name, values in times.items():
        print(f"{name:42s} {min(values):6.2f} ms an update a run (min), {min(values) / base:4.2f}x zero x8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
