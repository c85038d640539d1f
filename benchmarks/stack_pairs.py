"""The stack size for two workers: per-run cost of a bf16 SAC update when two processes train
stacks of the same size at once, one a core, as `tdterm run --workers 2` keeps this machine.

The default stack (8, tdterm/grids/execution/driver.py) was chosen from one process alone on an
idle machine (benchmarks/profile_sac.py --seeds N). Two stacks at once share the CPU's cache
and memory bandwidth, which favours smaller working sets: table1-lite's stacks at 63bce9b took
4.0-4.2 ms a member-step stacked 8 and 3.7 ms stacked 6 on the reachers. This measures it:
for each size, two child processes train a stack of that size at once through
tdterm.train.training.train_group (the code a grid worker runs) with the handlers mixed as a
preset's stacks are (``underest`` first, then ``zero`` and ``ignore``) and a buffer filled with
``--random`` env steps of random actions first (a real run's buffer grows to its budget), then
``--updates`` env steps with one update each. The update's cost is the difference to a run of
random steps only. Sizes alternate over ``--repeats`` rounds (A B C C B A ...), so a slow
moment slows each alike; prints each pair's ms an update per run, the median per size and the
ratio to the default's.

Usage: python benchmarks/stack_pairs.py [--task reacher-mujoco] [--sizes 4,6,8] [--repeats 2]
       [--random 20000] [--updates 1500]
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

MIX = ("underest", "zero", "ignore")


def child(task: str, k: int, random_steps: int, updates: int, slot: int) -> dict:
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    from tdterm.core.runs import RunConfig
    from tdterm.core.task_table import get_task
    from tdterm.train.training import train_group

    signs = tuple(get_task(task).offsets) or ("original",)
    # A preset's share of each handler; those that read V(s) first, as train_group orders them.
    handlers = sorted((MIX[m % 3] for m in range(k)), key=lambda h: h != "underest")
    over = {"precision": "bf16", "learning_starts": random_steps}

    def group(steps):
        return [RunConfig("sac", handlers[m], task, signs[m % len(signs)], 100 * slot + m, 10**9, steps, 1,
                          overrides=over) for m in range(k)]  # fmt: skip

    def train_seconds(steps):
        return max(r.train_seconds for r in train_group(group(steps)))

    base = train_seconds(random_steps)
    full = train_seconds(random_steps + updates)
    return {"k": k, "ms": 1000 * (full - base) / updates / k}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="reacher-mujoco")
    parser.add_argument("--sizes", default="4,6,8")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--random", type=int, default=20_000)
    parser.add_argument("--updates", type=int, default=1_500)
    parser.add_argument("--child", nargs=2, type=int, metavar=("K", "SLOT"))
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.task, args.child[0], args.random, args.updates, args.child[1])))
        return 0
    from tdterm.grids.estimate import DEFAULT_STACK

    sizes = [int(s) for s in args.sizes.split(",")]
    order = [k for r in range(args.repeats) for k in (sizes if r % 2 == 0 else sizes[::-1])]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    base = [sys.executable, __file__, "--task", args.task, "--random", str(args.random), "--updates", str(args.updates)]
    print(f"{args.task}: two stacks at once, {args.random} random steps then {args.updates} updates a run; "
          f"handlers mixed underest/zero/ignore", flush=True)  # fmt: skip
    measured: dict[int, list[float]] = {k: [] for k in sizes}
    start = time.perf_counter()
    for k in order:
        procs = [subprocess.Popen([*base, "--child", str(k), str(slot)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=env, cwd=ROOT) for slot in (0, 1)]  # fmt: skip
        pair = []
        for proc in procs:
            out, err = proc.communicate()
            if proc.returncode != 0:
                print(f"stack of {k} failed:\n{err[-2000:]}", file=sys.stderr)
                return 1
            pair.append(json.loads(out.strip().splitlines()[-1])["ms"])
        measured[k].extend(pair)
        print(f"stack of {k:2d}: {pair[0]:.2f} / {pair[1]:.2f} ms an update a run", flush=True)
    ref = statistics.median(measured[DEFAULT_STACK]) if DEFAULT_STACK in measured else None
    print(f"\nmedian ms an update a run, two stacks at once ({time.perf_counter() - start:.0f} s):")
    for k in sizes:
        med = statistics.median(measured[k])
        ratio = f"  {med / ref:.3f}x the default's ({DEFAULT_STACK})" if ref else ""
        print(f"  stack of {k:2d}: {med:.2f}{ratio}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
