"""Learning parity with Stable-Baselines3 (issue 33): tdterm's PPO and SAC against SB3's with
the same hyperparameters, network sizes and budget -- the `zero` handler (SB3's own target),
time limits as truncations (`bootstrap`: what SB3 does), the original reward, 100 deterministic
test episodes seeded as tdterm's test episodes are, one torch thread a process.

Per cell (algorithm, task): each implementation's mean test median over seeds with its 95%
bootstrap interval, and whether tdterm is behind (one-sided Welch test of tdterm < SB3, p <
0.05, as the reports test). Results are appended one line a run to --out (JSON lines, each with
its CPU and code version); a run already there is not run again, so the benchmark resumes where
it stopped.

With ``--normalize obs`` (or ``both``) PPO runs normalized as the field runs it: tdterm with
``normalize_obs`` (and ``normalize_reward``), SB3 inside ``VecNormalize`` with the same clips and
discount (its test episodes read observations through the frozen statistics) -- a check that
tdterm's normalization is the field's.

Usage: python benchmarks/parity.py [--algos ppo,sac] [--tasks TASK,...] [--seeds 0 1 2]
       [--ppo-steps 300000] [--sac-steps 30000] [--sac-tasks pendulum-mujoco,walker-walk]
       [--normalize off|obs|both] [--workers 2] [--out parity.jsonl] [--summary-only]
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


def _sb3_model(algo: str, env, seed: int):
    import torch.nn as nn
    from stable_baselines3 import PPO, SAC

    from tdterm.train.learners import learner_config

    hp = learner_config(algo, {})
    if algo == "ppo":
        return PPO(
            "MlpPolicy", env, learning_rate=hp.lr, n_steps=hp.n_steps, batch_size=hp.minibatch_size,
            n_epochs=hp.epochs, gamma=hp.gamma, gae_lambda=hp.gae_lambda, clip_range=hp.clip_range,
            normalize_advantage=hp.normalize_advantage, ent_coef=hp.ent_coef, vf_coef=hp.vf_coef,
            max_grad_norm=hp.max_grad_norm, seed=seed, device="cpu", verbose=0,
            policy_kwargs={"net_arch": {"pi": [hp.hidden] * 2, "vf": [hp.hidden] * 2}, "activation_fn": nn.Tanh,
                           "log_std_init": hp.init_log_std, "optimizer_kwargs": {"eps": hp.adam_eps}},
        )  # fmt: skip
    return SAC(
        "MlpPolicy", env, learning_rate=hp.lr, buffer_size=hp.buffer_size, learning_starts=hp.learning_starts,
        batch_size=hp.batch_size, tau=hp.tau, gamma=hp.gamma, train_freq=1, gradient_steps=hp.updates_per_step,
        ent_coef=f"auto_{hp.init_alpha}", target_entropy="auto", seed=seed, device="cpu", verbose=0,
        policy_kwargs={"net_arch": [hp.hidden] * 2},
    )  # fmt: skip


def _run(job: dict) -> dict:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from tdterm.core.process import prepare_process

    prepare_process()  # one thread, subnormals flushed: as every tdterm training process
    from tdterm.core.runs import RunConfig, test_seed

    impl, algo, task, seed, steps = job["impl"], job["algo"], job["task"], job["seed"], job["steps"]
    norm = job.get("norm", "off")
    overrides = {"normalize_obs": norm != "off", "normalize_reward": norm == "both"} if algo == "ppo" else {}
    overrides.update(job.get("set", {}))  # tdterm's own --set fields (a diagnosis: what differs from SB3)
    config = RunConfig(algo, "zero", task, "original", seed, 10**7, steps, 100, "bootstrap", overrides=overrides)
    started = time.time()
    if impl == "tdterm":
        from tdterm.train.training import train

        result = train(config)
        median, returns = result.test_median, result.test_returns
    else:
        from tdterm.train.tasks import make_env

        env = make_env(task, "original", truncation="bootstrap")
        normalizer = None
        if norm != "off":
            from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

            from tdterm.train.learners import learner_config

            hp = learner_config("ppo", overrides)
            env = normalizer = VecNormalize(DummyVecEnv([lambda: env]), norm_obs=True, norm_reward=norm == "both",
                                            clip_obs=hp.obs_clip, clip_reward=hp.reward_clip, gamma=hp.gamma,
                                            epsilon=1e-8)  # fmt: skip
        model = _sb3_model(algo, env, seed)
        model.learn(steps)
        test = make_env(task, "original", truncation="bootstrap")
        returns = []
        for i in range(config.test_episodes):
            obs, _ = test.reset(seed=test_seed(seed, i))
            total = 0.0
            while True:
                seen = obs if normalizer is None else normalizer.normalize_obs(obs)
                action, _ = model.predict(seen, deterministic=True)
                obs, _, terminated, truncated, info = test.step(action)
                total += info["original_reward"]
                if terminated or truncated:
                    break
            returns.append(total)
        median = float(statistics.median(returns))
    from tdterm.core.machine import cpu_model
    from tdterm.core.provenance import code_version

    return {**job, "test_median": median, "seconds": round(time.time() - started, 1), "cpu": cpu_model(),
            "code": code_version()}  # fmt: skip


def _summary(rows: list[dict]) -> str:
    from tdterm.core.machine import cpu_model
    from tdterm.core.stats import bootstrap_ci, one_sided_welch

    cells: dict[tuple, dict] = {}
    for r in rows:
        cell = (r["algo"], r["task"], r["steps"], r.get("norm", "off"))
        impl = r["impl"] + "".join(f" {k}={v}" for k, v in sorted(r.get("set", {}).items()))
        cells.setdefault(cell, {}).setdefault(impl, []).append(r["test_median"])
    cpus = sorted({r.get("cpu", "?") for r in rows}) or [cpu_model()]
    lines = [f"CPU: {', '.join(cpus)}; zero handler, original reward, time limits as truncations, 100 test episodes",
             "| algorithm | task | env steps | normalization | tdterm mean [95% CI] (n) | SB3 mean [95% CI] (n) "
             "| tdterm behind? |",
             "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip

    def text(values):
        if not values:
            return "—"
        low, high = bootstrap_ci(values, "mean") if len(values) > 1 else (float("nan"), float("nan"))
        return f"{statistics.fmean(values):.1f} [{low:.1f}, {high:.1f}] ({len(values)})"

    for (algo, task, steps, norm), by in sorted(cells.items()):
        theirs = by.get("sb3", [])
        for impl in sorted(k for k in by if k.startswith("tdterm")):
            ours = by[impl]
            if len(ours) > 1 and len(theirs) > 1:
                p = one_sided_welch(ours, theirs)
                verdict = f"**yes** (p = {p:.3f})" if p < 0.05 else f"no (p = {p:.3f})"
            else:
                verdict = "—"
            label = norm + impl[len("tdterm") :].replace(" ", ", ", 1) if impl != "tdterm" else norm
            lines.append(f"| {algo} | {task} | {steps} | {label} | {text(ours)} | {text(theirs)} | {verdict} |")
    return "\n".join(lines)


def main() -> int:
    from tdterm.core.task_table import TASKS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", default="ppo,sac")
    parser.add_argument("--tasks", default=",".join(t for t, s in TASKS.items() if s.table))
    parser.add_argument("--sac-tasks", default="pendulum-mujoco,walker-walk")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--ppo-steps", type=int, default=300_000)
    parser.add_argument("--sac-steps", type=int, default=30_000)
    parser.add_argument("--normalize", choices=["off", "obs", "both"], default="off", help="PPO's normalization")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a tdterm hyperparameter for tdterm's runs only (SB3's runs are shared)")  # fmt: skip
    parser.add_argument("--impls", default="tdterm,sb3", help="which implementations' runs to run")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("parity.jsonl"))
    parser.add_argument("--summary-only", action="store_true")
    args = parser.parse_args()
    done = [json.loads(line) for line in args.out.read_text().splitlines() if line.strip()] if args.out.exists() else []
    key = lambda j: (j["impl"], j["algo"], j["task"], j["seed"], j["steps"], j.get("norm", "off"),  # noqa: E731
                     json.dumps(j.get("set", {}), sort_keys=True))  # fmt: skip
    tdterm_set = dict(item.split("=", 1) for item in args.set)
    have = {key(r) for r in done}
    jobs = []
    for algo in args.algos.split(","):
        tasks = args.tasks.split(",") if algo == "ppo" else args.sac_tasks.split(",")
        steps = args.ppo_steps if algo == "ppo" else args.sac_steps
        for seed in args.seeds:
            for task in tasks:
                for impl in args.impls.split(","):
                    job = {"impl": impl, "algo": algo, "task": task, "seed": seed, "steps": steps}
                    if algo == "ppo" and args.normalize != "off":
                        job["norm"] = args.normalize
                    if impl == "tdterm" and tdterm_set:
                        job["set"] = tdterm_set
                    if key(job) not in have:
                        jobs.append(job)
    if jobs and not args.summary_only:
        print(f"{len(jobs)} runs to do ({len(done)} already in {args.out}), {args.workers} workers", flush=True)
        started = time.time()
        with mp.get_context("spawn").Pool(args.workers) as pool, args.out.open("a") as out:
            for row in pool.imap_unordered(_run, jobs):
                done.append(row)
                out.write(json.dumps(row) + "\n")
                out.flush()
                print(f"{row['impl']:6s} {row['algo']} {row['task']:16s} seed {row['seed']}: "
                      f"{row['test_median']:9.1f} ({row['seconds']} s)", flush=True)  # fmt: skip
        print(f"wall time {time.time() - started:.0f} s")
    print(_summary(done))
    return 0


if __name__ == "__main__":
    sys.exit(main())
