"""Throughput: tdterm's learners against Stable-Baselines3's, side by side, one core each.

For SAC and PPO on pendulum-mujoco (and on one dm_control task), each learner trains the
same number of env steps with the same network sizes, batch size, update ratio and
optimizer, in its own process pinned to one torch thread, alternating A B A B over the
repeats. Prints env-steps/s of each, the median ratio tdterm/SB3, peak memory, and the
core-hours the paper presets need at each rate.

tdterm's learners run the ``zero`` handler -- the computation Stable-Baselines3's SAC and PPO
do (targets from s' only) -- unless a variant names another (``underest`` also needs V(s):
one more actor and target-critic pass per SAC update).
SAC runs one seed per process and, stacked, several seeds per process (``--sac-variants``;
the rate is then the env steps of all the process's seeds over its wall time: what one
core does, against one SB3 run on one core).

Usage: python benchmarks/throughput.py [--repeats 3] [--sac-steps 3000] [--ppo-steps 20480]
       [--sac-variants fp32x1,bf16x1,bf16x8,bf16x8:underest] [--dmc-task walker-walk]
       [--only sac|ppo] [--ppo-normalize on|off] [--json-out FILE] [--against DIR]

PPO runs at tdterm's defaults -- observation and reward normalization on -- against SB3's PPO
inside ``VecNormalize`` (the same normalization, the comparison a user makes); ``--ppo-normalize
off`` compares both without it.
Needs the 'bench' extra (stable-baselines3), which tdterm itself never imports.

With ``--against DIR`` (another checkout of tdterm, e.g. ``git worktree add DIR COMMIT``)
the yardstick is that code instead of SB3: each tdterm variant runs from this tree and from
DIR, alternating, and the ratio is this tree's rate over DIR's (a refactor's "same speed").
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

# The shared settings: SB3's SAC/PPO defaults, which tdterm's defaults follow.
SAC_WARMUP = 1000  # random-action steps before updates (both sides)


def sac_settings(steps: int) -> dict:
    """SB3's and sbx's SAC, set as tdterm's SAC runs (SB3's defaults, which tdterm's follow)."""
    return dict(learning_rate=3e-4, buffer_size=max(steps, 1000), batch_size=256, learning_starts=SAC_WARMUP,
                train_freq=1, gradient_steps=1, tau=0.005, gamma=0.99, policy_kwargs={"net_arch": [256, 256]},
                seed=0, verbose=0)  # fmt: skip


def child(args) -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    if args.code:
        sys.path.insert(0, str(Path(args.code).resolve()))  # the tdterm to measure
    import resource

    import torch

    torch.set_num_threads(1)
    try:
        from tdterm.train.tasks import make_env
    except ImportError:  # a checkout from before the four wings (--against an older tree)
        from tdterm.tasks import make_env

    env = make_env(args.task, "original", truncation="bootstrap")
    steps = args.steps
    if args.impl == "sbx":
        # JAX's CPU backend: one core (affinity) and one intra-op thread (XLA_FLAGS, set by
        # measure() before jax is imported).
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        from sbx import SAC as SBXSAC

        model = SBXSAC("MlpPolicy", env, **sac_settings(steps))
        start = time.perf_counter()
        model.learn(total_timesteps=steps)
        seconds = time.perf_counter() - start
    elif args.impl == "sb3":
        from stable_baselines3 import PPO, SAC

        if args.algo == "sac":
            model = SAC("MlpPolicy", env, device="cpu", **sac_settings(steps))
        else:
            if args.normalize == "on":  # tdterm's PPO defaults: observations and rewards normalized
                from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

                env = VecNormalize(DummyVecEnv([lambda: env]), norm_obs=True, norm_reward=True, clip_obs=10.0,
                                   clip_reward=10.0, gamma=0.99)  # fmt: skip
            model = PPO(
                "MlpPolicy",
                env,
                learning_rate=3e-4,
                n_steps=2048,
                batch_size=64,
                n_epochs=10,
                gamma=0.99,
                gae_lambda=0.95,
                policy_kwargs={"net_arch": [64, 64]},
                device="cpu",
                seed=0,
                verbose=0,
            )
        start = time.perf_counter()
        model.learn(total_timesteps=steps)
        seconds = time.perf_counter() - start
    else:
        try:
            from tdterm.core.runs import RunConfig
            from tdterm.train.training import train_group
        except ImportError:  # a checkout from before the four wings (--against an older tree)
            from tdterm.runs import RunConfig
            from tdterm.training import train_group

        overrides = {"learning_starts": SAC_WARMUP} if args.algo == "sac" else {}
        if args.algo == "ppo" and args.normalize == "off":
            overrides.update(normalize_obs=False, normalize_reward=False)
        if args.precision != "fp32":
            overrides["precision"] = args.precision
        configs = [
            RunConfig(
                args.algo,
                args.handler,
                args.task,
                "original",
                seed,
                episodes=10**9,
                max_steps=steps,
                test_episodes=1,
                truncation="bootstrap",
                overrides=overrides,
            )
            for seed in range(args.seed_batch)
        ]
        results = train_group(configs)
        # All the process's seeds' env steps over the wall time the group trained for: the
        # work one core does, comparable with one SB3 run on one core.
        seconds = max(r.train_seconds for r in results) / len(results)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({"steps_per_s": steps / seconds, "seconds": seconds, "peak_mb": peak}))


def measure(
    impl: str,
    algo: str,
    task: str,
    steps: int,
    precision: str = "fp32",
    seed_batch: int = 1,
    handler: str = "zero",
    code_dir: Path | None = None,
    normalize: str = "on",
) -> dict:
    code = [] if code_dir is None else ["--code", str(code_dir)]
    cmd = [
        sys.executable,
        __file__,
        "--child",
        impl,
        "--algo",
        algo,
        "--task",
        task,
        "--steps",
        str(steps),
        "--precision",
        precision,
        "--seed-batch",
        str(seed_batch),
        "--handler",
        handler,
        "--normalize",
        normalize,
        *code,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    if impl == "sbx":
        env["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if out.returncode != 0:
        raise RuntimeError(f"{impl} {algo} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--child", choices=["tdterm", "sb3", "sbx"])
    parser.add_argument("--algo", default="sac")
    parser.add_argument("--task", default="pendulum-mujoco")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--precision", default="fp32")
    parser.add_argument("--seed-batch", type=int, default=1, help=argparse.SUPPRESS)  # child only
    parser.add_argument("--handler", default="zero", help=argparse.SUPPRESS)  # child only
    parser.add_argument("--normalize", default="on", help=argparse.SUPPRESS)  # child only
    parser.add_argument(
        "--ppo-normalize",
        choices=["on", "off"],
        default="on",
        help="PPO with observation and reward normalization (tdterm's default; SB3 in VecNormalize)",
    )
    parser.add_argument(
        "--sac-variants",
        default="fp32x1,bf16x1,bf16x8,bf16x8:underest",
        help="SAC precision x seeds per process [:handler] to measure (handler: zero, the "
        "computation SB3's SAC does, unless named), e.g. fp32x1,bf16x8,bf16x8:underest",
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sac-steps", type=int, default=4000)
    parser.add_argument("--ppo-steps", type=int, default=20480)
    parser.add_argument("--dmc-task", default="walker-walk")
    parser.add_argument("--only", choices=["sac", "ppo"])
    parser.add_argument("--json-out", type=Path)
    parser.add_argument("--against", type=Path, help="another tdterm checkout as the yardstick instead of SB3")
    parser.add_argument("--code", help=argparse.SUPPRESS)  # child only: the tdterm tree to import
    args = parser.parse_args()
    if args.child:
        args.impl = args.child
        child(args)
        return 0

    import platform

    cpu = next(
        (line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
        platform.processor(),
    )
    print(f"CPU: {cpu}; one torch thread per process; {args.repeats} repeats, alternating A B A B")
    yardstick = "SB3" if args.against is None else f"tdterm at {args.against}"
    if args.against is not None:
        print(f"yardstick: each variant from {args.against}, run alternately with this tree's")
    import importlib.util

    has_sbx = args.against is None and importlib.util.find_spec("sbx") is not None
    if args.against is None and not has_sbx:
        print("sbx-rl is not installed: no sbx row (pip install 'tdterm[bench]')")
    cases = []
    sac_variants = []
    for item in args.sac_variants.split(","):
        item, _, handler = item.strip().partition(":")
        precision, _, k = item.partition("x")
        sac_variants.append((precision, int(k or 1), handler or "zero"))
    for task in ("pendulum-mujoco", args.dmc_task):
        if args.only in (None, "sac"):
            cases.append(("sac", task, args.sac_steps, sac_variants))
        if args.only in (None, "ppo"):
            cases.append(("ppo", task, args.ppo_steps, [("fp32", 1, "zero")]))
    table = []
    rates: dict[str, dict[str, float]] = {}
    for algo, task, steps, variants in cases:
        # (impl, precision, seeds, handler, code): code None is this tree. The yardstick of a
        # row: SB3's one-seed run, or with --against the same variant from the other tree.
        if args.against is None:
            keys = [("sb3", "fp32", 1, "zero", None)]
            if algo == "sac" and has_sbx:
                keys.append(("sbx", "fp32", 1, "zero", None))  # the second yardstick: SB3's JAX port
            keys += [("tdterm", p, k, h, None) for p, k, h in variants]
        else:
            keys = [("tdterm", p, k, h, code) for p, k, h in variants for code in (args.against, None)]
        runs: dict[tuple, list] = {key: [] for key in keys}
        for _ in range(args.repeats):
            for key in runs:  # A B A B: one of each per repeat, in turn
                runs[key].append(measure(key[0], algo, task, steps, key[1], key[2], key[3], key[4],
                                         normalize=args.ppo_normalize))  # fmt: skip
        for (impl, precision, k, handler, code), rs in runs.items():
            base = (
                runs[("sb3", "fp32", 1, "zero", None)]
                if args.against is None
                else runs[(impl, precision, k, handler, args.against)]
            )
            rate = statistics.median(r["steps_per_s"] for r in rs)
            ratios = [r["steps_per_s"] / b["steps_per_s"] for r, b in zip(rs, base)]
            yard = impl == "sb3" or code is not None
            sbx_runs = runs.get(("sbx", "fp32", 1, "zero", None))
            over_sbx = (
                statistics.median(r["steps_per_s"] / b["steps_per_s"] for r, b in zip(rs, sbx_runs))
                if sbx_runs and impl == "tdterm"
                else None
            )
            row = {
                "algo": algo,
                "task": task,
                "impl": impl if code is None else f"tdterm@{code}",
                "precision": precision,
                "seed_batch": k,
                "handler": handler,
                "steps": steps,
                "steps_per_s": rate,
                "ratio_vs_sb3" if args.against is None else "ratio_vs_against": 1.0
                if yard
                else statistics.median(ratios),
                "peak_mb": max(r["peak_mb"] for r in rs),
                "all": [round(r["steps_per_s"], 1) for r in rs],
            }
            if over_sbx is not None:
                row["ratio_vs_sbx"] = over_sbx
            table.append(row)
            label = f"{impl}-{precision}-x{k}" + ("" if handler == "zero" else f"-{handler}")
            if task == "pendulum-mujoco" and code is None:
                rates.setdefault(label, {})[algo] = rate
            seeds = f"{k} seed{'s' if k > 1 else ''}/process"
            who = (
                "this tree" if impl == "tdterm" and code is None else {"sb3": "SB3", "sbx": "sbx"}.get(impl, "against")
            )
            ratio = (
                ""
                if yard
                else f"ratio over {yardstick} {statistics.median(ratios):.3f} "
                f"(paired: {', '.join(f'{x:.3f}' for x in ratios)})  "
            )
            if over_sbx is not None:
                ratio += f"over sbx {over_sbx:.3f}  "
            print(
                f"{algo.upper():4s} {task:16s} {who:9s} {precision:5s} {seeds:16s} {handler:8s} "
                f"{rate:8.1f} env-steps/s per core  {ratio}peak {row['peak_mb']:.0f} MB/process  "
                f"runs {row['all']}",
                flush=True,
            )

    from tdterm.core.task_table import get_task
    from tdterm.grids.grid import preset

    if args.against is not None:
        if args.json_out:
            args.json_out.write_text(json.dumps({"cpu": cpu, "rows": table}, indent=1))
        return 0
    print("\nCore-hours for the paper presets (upper bound: every episode at its time limit):")
    for name in ("paper-table1", "paper-table2"):
        grid = preset(name)
        for label, by_algo in rates.items():
            # A variant measured for one algorithm only (SAC's bf16 and batches) borrows the
            # other algorithm's one-seed fp32 rate.
            by_algo = {**rates.get(label.split("-")[0] + "-fp32-x1", {}), **by_algo}
            if label.startswith("sb3"):
                label = "sb3"
            if not all(a in by_algo for a in grid.algorithms):
                continue
            hours = 0.0
            for algo in grid.algorithms:
                for task in grid.tasks:
                    n = len(grid.handlers) * len(grid.signs) * len(grid.seeds)
                    hours += n * grid.episodes * get_task(task).max_steps / by_algo[algo] / 3600
            print(f"  {name:13s} at {label:16s} rates: {hours:9.0f} core-hours")
    if args.json_out:
        args.json_out.write_text(json.dumps({"cpu": cpu, "rows": table, "rates": rates}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
