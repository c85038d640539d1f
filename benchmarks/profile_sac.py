"""Where one SAC update spends its time: torch.profiler over stacked updates.

Builds a SACLearner of ``--seeds`` stacked seeds (the default networks: 256x256, batch 256),
fills its buffers with random transitions, times updates (min and median of 6 blocks) and
prints the operators by self time, grouped into matrix products, elementwise work, copies
and the optimizer.

Usage: python benchmarks/profile_sac.py [--seeds 8] [--precision bf16] [--handler zero]
       [--obs-dim 11 --act-dim 1]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def random_step(learner, rng, k: int, obs_dim: int, act_dim: int, terminal: float = 0.1) -> None:
    """One env step of random transitions for every member of ``learner`` (reward -1, a
    ``terminal`` share of them terminal): the learner stores them and updates as in training."""
    import numpy as np

    from tdterm.train.learners.base import Transitions

    learner.observe(
        Transitions(
            rng.standard_normal((k, obs_dim)).astype(np.float32),
            rng.uniform(-1, 1, (k, act_dim)).astype(np.float32),
            -np.ones(k, np.float32),
            rng.standard_normal((k, obs_dim)).astype(np.float32),
            rng.random(k) < terminal,
            np.zeros(k, bool),
        ),
        np.ones(k, bool),
    )


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--precision", default="bf16")
    parser.add_argument("--handler", default="zero")
    parser.add_argument("--obs-dim", type=int, default=11)  # pendulum-mujoco's (walker-walk: 24)
    parser.add_argument("--act-dim", type=int, default=1)  # pendulum-mujoco's (walker-walk: 6)
    args = parser.parse_args()

    import numpy as np
    import torch
    from torch.profiler import profile

    from tdterm.core.process import tune_malloc
    from tdterm.train.learners import make_learner

    tune_malloc()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as training does
    k, od, ad = args.seeds, args.obs_dim, args.act_dim
    learner = make_learner(
        "sac",
        od,
        ad,
        handler=args.handler,
        lam=0.5,
        seed=list(range(k)),
        overrides={"precision": args.precision, "learning_starts": 300},
        capacity_hint=5000,
    )
    rng = np.random.default_rng(0)

    def step():
        random_step(learner, rng, k, od, ad)

    for _ in range(320):
        step()
    blocks = []
    for _ in range(6):
        start = time.perf_counter()
        for _ in range(20):
            step()
        blocks.append((time.perf_counter() - start) / 20 * 1e3)
    blocks.sort()
    print(
        f"{k} seeds, {args.precision}, handler {args.handler}: one update {blocks[0]:.2f} ms (min), "
        f"{blocks[3]:.2f} ms (median) -> {blocks[0] / k:.2f} ms per seed"
    )
    with profile(with_flops=True) as prof:
        for _ in range(10):
            step()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    products = [e for e in events if e.key in ("aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm")]
    flops = sum(e.flops for e in products)  # torch counts 2 per multiply-add
    seconds = sum(e.self_cpu_time_total for e in products) / 1e6
    print(f"  matrix products: {flops / 10 / 1e6:.0f} MFLOP an update, at {flops / seconds / 1e9:.0f} GFLOP/s")
    # The machine's rate for the update's largest product alone, warm in cache: the bound.
    rows = 2 * k
    for dtype in (torch.float32, torch.bfloat16):
        a, b = torch.randn(rows, 256, 256).to(dtype), torch.randn(rows, 256, 256).to(dtype)
        for _ in range(5):
            torch.bmm(a, b)
        start = time.perf_counter()
        for _ in range(50):
            torch.bmm(a, b)
        rate = 50 * 2 * rows * 256**3 / (time.perf_counter() - start) / 1e9
        print(f"  one [{rows}, 256, 256] x [{rows}, 256, 256] bmm alone in {str(dtype)[6:]}: {rate:.0f} GFLOP/s")
    groups = {
        "matrix products": ("aten::bmm", "aten::baddbmm", "aten::mm", "aten::addmm"),
        "ReLU forward and backward": ("aten::clamp_min_", "aten::relu_", "aten::threshold_backward"),
        "copies and casts": ("aten::copy_", "aten::_to_copy", "aten::cat", "aten::index_select"),
        "Adam and target update": ("aten::_fused_adam_", "aten::lerp_"),
    }
    for name, ops in groups.items():
        share = sum(e.self_cpu_time_total for e in events if e.key in ops) / total
        print(f"  {name:28s} {100 * share:5.1f}% of the update")
    print(events.table(sort_by="self_cpu_time_total", row_limit=12))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
