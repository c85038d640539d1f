"""Same numbers before and after a change: short runs of both learners -- PPO alone, SAC alone
and stacked (across cells), in fp32 and in bf16 -- trained by this checkout and by another one
(``--against DIR``, e.g. ``git worktree add DIR COMMIT``), each in a fresh process, their whole
results compared field by field (everything a run stores but its wall time, code version and
provenance), side by side in one run.

Usage: python benchmarks/same_numbers.py --against DIR [--only NAME,...]
Prints one line per run set: equal or the fields that differ, and each side's time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SMALL_PPO = {"hidden": 16, "n_steps": 64, "minibatch_size": 32, "epochs": 2}
SMALL_SAC = {"hidden": 32, "batch_size": 32, "learning_starts": 50, "buffer_size": 2000}

# name -> list of configs (RunConfig fields) trained in one train_group call
SETS = {
    "ppo-single": [dict(algorithm="ppo", handler="underest", task="pendulum-mujoco", sign="negative", seed=3,
                        episodes=15, test_episodes=3, overrides=SMALL_PPO)],
    "ppo-reacher": [dict(algorithm="ppo", handler="ignore", task="reacher-mujoco", sign="positive", seed=1,
                         episodes=6, test_episodes=2, truncation="bootstrap", overrides=SMALL_PPO)],
    "sac-fp32-single": [dict(algorithm="sac", handler="underest", task="pendulum-mujoco", sign="positive", seed=2,
                             episodes=10, test_episodes=2, overrides={**SMALL_SAC, "precision": "fp32"})],
    "sac-fp32-stack": [dict(algorithm="sac", handler=h, task="pendulum-mujoco", sign=s, seed=k, episodes=10,
                            test_episodes=2, overrides={**SMALL_SAC, "precision": "fp32"})
                       for h, s, k in (("zero", "negative", 0), ("underest", "positive", 1),
                                       ("ignore", "negative", 2))],
    "sac-bf16-single": [dict(algorithm="sac", handler="zero", task="pendulum-mujoco", sign="negative", seed=5,
                             episodes=8, test_episodes=2, overrides={**SMALL_SAC, "precision": "bf16"})],
    "sac-bf16-stack": [dict(algorithm="sac", handler=h, task="pendulum-mujoco", sign="negative", seed=k, episodes=8,
                            test_episodes=2, overrides={**SMALL_SAC, "precision": "bf16"})
                       for h, k in (("zero", 0), ("underest", 1))],
}  # fmt: skip

IGNORED = {"train_seconds", "code_version", "provenance"}

CHILD = r"""
import json, sys, time
import torch
torch.set_num_threads(1)
import tdterm
try:
    from tdterm.train import training  # the four wings
except ImportError:
    from tdterm import training  # before them
configs = json.loads(sys.argv[1])
RunConfig = getattr(training, "RunConfig", None)
if RunConfig is None:
    from tdterm.core.runs import RunConfig
t = time.perf_counter()
results = training.train_group([RunConfig(**c) for c in configs])
print(json.dumps({"file": tdterm.__file__, "seconds": time.perf_counter() - t,
                  "results": [r.to_dict() for r in results]}))
"""


def run(tree: Path, configs: list) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "MUJOCO_GL": "disable"}
    with tempfile.TemporaryDirectory() as cwd:
        proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(configs)], capture_output=True, text=True,
                              env=env, cwd=cwd)  # fmt: skip
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: {proc.stderr[-2000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if not out["file"].startswith(str(tree)):
        raise SystemExit(f"{tree}: imported tdterm from {out['file']}, not from the tree")
    return out


def differences(a: dict, b: dict, ignored: frozenset = frozenset()) -> list[str]:
    keys = (set(a) | set(b)) - IGNORED - ignored
    return sorted(k for k in keys if a.get(k) != b.get(k))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--against", type=Path, required=True, help="another checkout of tdterm")
    parser.add_argument("--only", help="comma-separated run sets: " + ",".join(SETS))
    parser.add_argument("--ignore", default="", help="comma-separated result fields not compared (said in the output)")
    args = parser.parse_args()
    ignored = {f for f in args.ignore.split(",") if f}
    names = args.only.split(",") if args.only else list(SETS)
    import platform

    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor())  # fmt: skip
    flags = next((line.split(":", 1)[1].split() for line in open("/proc/cpuinfo") if line.startswith("flags")), [])
    wide = [f for f in ("avx512f", "amx_bf16") if f in flags]
    print(f"CPU: {cpu} ({', '.join(wide) or 'no AVX-512, no AMX'}); this tree {ROOT}, against {args.against}")
    if ignored:
        print(f"not compared: {', '.join(sorted(ignored))} (besides {', '.join(sorted(IGNORED))})")
    unequal = 0
    for name in names:
        configs = SETS[name]
        t = time.perf_counter()
        mine, theirs = run(ROOT, configs), run(args.against.resolve(), configs)
        diffs = [differences(a, b, frozenset(ignored)) for a, b in zip(mine["results"], theirs["results"])]
        same = all(not d for d in diffs) and len(mine["results"]) == len(theirs["results"])
        unequal += not same
        medians = ", ".join(f"{r['test_median']:.6g}" for r in mine["results"])
        what = "equal" if same else "DIFFER in " + "; ".join(",".join(d) or "-" for d in diffs)
        print(
            f"{name:16s} {len(configs)} run(s)  {what:10s}  medians {medians}  "
            f"time {mine['seconds']:.1f} s here, {theirs['seconds']:.1f} s there ({time.perf_counter() - t:.0f} s)"
        )
    print("all equal" if not unequal else f"{unequal} run set(s) differ")
    return 1 if unequal else 0


if __name__ == "__main__":
    raise SystemExit(main())
