"""Learning-quality benchmark (not part of the test suite).

Runs the checks of the core issue side by side, two worker processes at a time, each
pinned to one torch thread, and prints every run's test median and the pass/fail verdicts:

* SAC `ignore`, pendulum-mujoco, original: test median >= 9000 within 60k env steps;
* SAC `zero`, pendulum-mujoco, negative: collapses (< 100); `underest` on the same task and
  budget reaches >= 5x zero's median on each seed; the same `underest` with
  `value_bounds = false` is reported as what it does;
* PPO `zero`, reacher-mujoco, original: >= -8 within 300k env steps;
* PPO on pendulum-mujoco within 200k env steps: `zero` original >= 9000, `zero` negative
  < 100, `underest` negative >= 5x zero's median on each seed.

Usage: python benchmarks/learning.py [--seeds 0 1] [--workers 2] [--only sac|ppo]
       [--checks LABEL ...] [--seed-batch N] [--set field=value ...] [--json-out FILE]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

# (label, algorithm, handler, task, sign, max env steps, learner overrides)
CHECKS = [
    ("sac-ignore-orig", "sac", "ignore", "pendulum-mujoco", "original", 60_000, {}),
    ("sac-zero-neg", "sac", "zero", "pendulum-mujoco", "negative", 60_000, {}),
    ("sac-underest-neg", "sac", "underest", "pendulum-mujoco", "negative", 60_000, {}),
    ("sac-underest-neg-unbounded", "sac", "underest", "pendulum-mujoco", "negative", 60_000, {"value_bounds": False}),
    ("ppo-zero-reacher", "ppo", "zero", "reacher-mujoco", "original", 300_000, {}),
    ("ppo-zero-orig", "ppo", "zero", "pendulum-mujoco", "original", 200_000, {}),
    ("ppo-zero-neg", "ppo", "zero", "pendulum-mujoco", "negative", 200_000, {}),
    ("ppo-underest-neg", "ppo", "underest", "pendulum-mujoco", "negative", 200_000, {}),
]


def _run(job):
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from tdterm.core.runs import RunConfig
    from tdterm.train.training import train_group

    label, algo, handler, task, sign, steps, overrides, seeds, extra = job
    configs = [
        RunConfig(
            algo,
            handler,
            task,
            sign,
            seed,
            episodes=10**9,
            max_steps=steps,
            test_episodes=100,
            overrides={**overrides, **extra},
        )
        for seed in seeds
    ]
    started = time.time()
    out = []
    for seed, result in zip(seeds, train_group(configs)):
        out.append(
            {
                "label": label,
                "seed": seed,
                "status": result.status,
                "test_median": result.test_median,
                "env_steps": result.env_steps,
                "episodes": result.episodes,
                "train_seconds": result.train_seconds,
                "wall_seconds": round(time.time() - started, 1),
                "seed_group": result.seed_group,
                "diverged_episode": result.diverged_episode,
                "diverged_reason": result.diverged_reason,
            }
        )
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--only", choices=["sac", "ppo"])
    parser.add_argument(
        "--checks",
        nargs="+",
        metavar="LABEL",
        help="run only these checks, by label: " + ", ".join(c[0] for c in CHECKS),
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        help="learner field=value applied to every run (e.g. precision=bf16)",
    )
    parser.add_argument(
        "--seed-batch",
        type=int,
        default=1,
        help="SAC: train up to N seeds of a check together in one process (stacked)",
    )
    parser.add_argument("--json-out", type=Path)
    args = parser.parse_args()
    extra = dict(kv.split("=", 1) for kv in args.overrides)
    unknown = set(args.checks or ()) - {c[0] for c in CHECKS}
    if unknown:
        parser.error(f"unknown check(s) {', '.join(sorted(unknown))}; known: {', '.join(c[0] for c in CHECKS)}")
    jobs = []
    for check in CHECKS:
        if args.only is not None and check[1] != args.only:
            continue
        if args.checks and check[0] not in args.checks:
            continue
        size = args.seed_batch if check[1] == "sac" else 1
        for i in range(0, len(args.seeds), size):
            jobs.append((*check, tuple(args.seeds[i : i + size]), extra))
    results = []
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        for r in (r for group in pool.imap_unordered(_run, jobs) for r in group):
            results.append(r)
            median = "—" if r["test_median"] is None else f"{r['test_median']:.1f}"
            print(
                f"{r['label']:28s} seed {r['seed']}: {r['status']:8s} test median {median:>8s} "
                f"({r['env_steps']} steps, {r['episodes']} episodes, {r['train_seconds']:.0f} s)"
                + (
                    f" diverged at episode {r['diverged_episode']}: {r['diverged_reason']}"
                    if r["status"] == "diverged"
                    else ""
                ),
                flush=True,
            )
    by = {(r["label"], r["seed"]): r for r in results}

    def med(label, seed):
        r = by.get((label, seed))
        return None if r is None or r["test_median"] is None else r["test_median"]

    verdicts = []

    ran = {job[0] for job in jobs}

    def verdict(name, ok, *labels):
        if ran.issuperset(labels):  # a check left out by --checks gets no verdict
            verdicts.append((name, ok))
            rates.setdefault(name.split(" (seed")[0], []).append(ok)

    rates: dict[str, list[bool]] = {}

    for s in args.seeds:
        if args.only in (None, "sac"):
            m = med("sac-ignore-orig", s)
            verdict(f"SAC ignore original >= 9000 (seed {s}): {m}", m is not None and m >= 9000, "sac-ignore-orig")
            z, u = med("sac-zero-neg", s), med("sac-underest-neg", s)
            verdict(f"SAC zero negative < 100 (seed {s}): {z}", z is not None and z < 100, "sac-zero-neg")
            verdict(
                f"SAC underest negative >= 5x zero (seed {s}): {u} vs {z}",
                u is not None and z is not None and u >= 5 * z,
                "sac-zero-neg",
                "sac-underest-neg",
            )
            ub = by.get(("sac-underest-neg-unbounded", s))
            if ub:
                print(
                    f"SAC underest negative, value_bounds=false (seed {s}): {ub['status']}, "
                    f"test median {ub['test_median']}"
                )
        if args.only in (None, "ppo"):
            m = med("ppo-zero-reacher", s)
            verdict(f"PPO zero reacher-mujoco >= -8 (seed {s}): {m}", m is not None and m >= -8, "ppo-zero-reacher")
            m = med("ppo-zero-orig", s)
            verdict(f"PPO zero pendulum original >= 9000 (seed {s}): {m}", m is not None and m >= 9000, "ppo-zero-orig")
            z, u = med("ppo-zero-neg", s), med("ppo-underest-neg", s)
            verdict(f"PPO zero pendulum negative < 100 (seed {s}): {z}", z is not None and z < 100, "ppo-zero-neg")
            verdict(
                f"PPO underest negative >= 5x zero (seed {s}): {u} vs {z}",
                u is not None and z is not None and u >= 5 * z,
                "ppo-zero-neg",
                "ppo-underest-neg",
            )
    print()
    for name, ok in verdicts:
        print(("PASS " if ok else "FAIL ") + name)
    print(f"{sum(ok for _, ok in verdicts)} of {len(verdicts)} checks passed")
    for name, oks in rates.items():
        print(f"  {name}: {sum(oks)} of {len(oks)} seeds")
    if args.json_out:
        args.json_out.write_text(json.dumps({"runs": results, "verdicts": verdicts}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
