"""Per-task cost of a run, measured the way a grid runs: the rates `tdterm run --list-presets`
estimates wall time from (tdterm/data/rates.json).

For each task, short runs through tdterm.training (the code a grid worker runs), two processes
at once (one a core, as `--workers 2` runs them, so the rates include what two busy cores cost
each other):

- PPO (fp32): env steps per second of training, and seconds per test episode;
- SAC in bf16 with 8 runs stacked (the presets' default) and in fp32 one run a process: seconds
  per env step before updates start (random actions) and after (one update a step, per run of
  the stack), and seconds per test episode.

PPO is measured once per reward sign the presets run and averaged (a sign changes how long
its episodes last). A bf16 stack is mixed as a preset's stacks are (`tdterm run` fills a
stack with runs of other cells of the task): three `underest`, three `zero`, two `ignore`
runs, of both signs. `underest` reads V(s) as well as V(s') (a target pass twice the size),
and each run of consecutive members that do or do not read it takes its own pass. (Until
this mix, the stack was `zero` alone: table1-lite's stacks at 63bce9b took 4.2 ms a
member-step against 3.4 calibrated. `python benchmarks/stack_mix.py` times stacks of each
make-up side by side.)

Usage: python benchmarks/task_rates.py [--tasks pendulum-mujoco,...] [--write]
With --write the measured rates replace tdterm/data/rates.json (with the commit and the CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PPO_STEPS = 30_720  # 15 rollouts of 2048
SAC_RANDOM = 1_000  # env steps of random actions (learning_starts) in the calibration
SAC_UPDATES = 2_000  # env steps with one update each, after them
TEST_EPISODES = 5
STACK = 8
# The stack's handlers: a preset's three in about equal shares, those that read V(s) together.
MIX = ("underest", "underest", "underest", "zero", "zero", "zero", "ignore", "ignore")


def child(task: str) -> dict:
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    from tdterm.task_table import get_task
    from tdterm.training import RunConfig, train, train_group

    signs = tuple(get_task(task).offsets) or ("original",)  # the signs the presets run
    out = {"task": task}

    def timed(configs):
        start = time.perf_counter()
        results = train_group(configs) if len(configs) > 1 else [train(configs[0])]
        return time.perf_counter() - start, results

    # PPO: training rate, then the test episodes' cost (total minus training), per sign.
    per_step, per_test = [], []
    for sign in signs:
        cfg = RunConfig("ppo", "zero", task, sign, 0, 10**9, PPO_STEPS, TEST_EPISODES)
        wall, (r,) = timed([cfg])
        per_step.append(r.train_seconds / r.env_steps)
        per_test.append((wall - r.train_seconds) / TEST_EPISODES)
    out["ppo"] = {"train_steps_per_s": len(signs) / sum(per_step), "test_s_per_episode": sum(per_test) / len(signs)}
    for label, precision, k in (("sac-bf16-x8", "bf16", STACK), ("sac-fp32-x1", "fp32", 1)):
        over = {"precision": precision, "learning_starts": SAC_RANDOM}
        handlers = MIX if k == len(MIX) else ("zero",) * k

        def group(steps, tests):
            return [RunConfig("sac", handlers[s], task, signs[s % len(signs)], s, 10**9, steps, tests, overrides=over)
                    for s in range(k)]  # fmt: skip

        # Random steps only, then random steps and updates: the difference is the updates'.
        wall_random, rs = timed(group(SAC_RANDOM, 1))
        train_random = max(r.train_seconds for r in rs)
        wall_full, rs = timed(group(SAC_RANDOM + SAC_UPDATES, TEST_EPISODES))
        train_full = max(r.train_seconds for r in rs)
        out[label] = {
            "random_s_per_step": train_random / SAC_RANDOM / k,
            "update_s_per_step": (train_full - train_random) / SAC_UPDATES / k,
            "test_s_per_episode": (wall_full - train_full) / TEST_EPISODES / k,
        }
    return out


def main() -> int:
    from tdterm.grid import TABLE1_TASKS, TABLE2_TASKS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--child")
    parser.add_argument("--tasks", default=",".join(TABLE1_TASKS + TABLE2_TASKS))
    parser.add_argument("--write", action="store_true", help="write tdterm/data/rates.json")
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child)))
        return 0
    tasks = args.tasks.split(",")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    pending, running, results = list(tasks), [], {}
    start = time.perf_counter()
    while pending or running:
        while pending and len(running) < 2:  # two at once: both cores busy, as a grid keeps them
            task = pending.pop(0)
            proc = subprocess.Popen([sys.executable, __file__, "--child", task], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)  # fmt: skip
            running.append((task, proc))
        time.sleep(0.5)
        for task, proc in list(running):
            if proc.poll() is None:
                continue
            running.remove((task, proc))
            out, err = proc.communicate()
            if proc.returncode != 0:
                print(f"{task} failed:\n{err[-2000:]}", file=sys.stderr)
                return 1
            row = json.loads(out.strip().splitlines()[-1])
            results[task] = {k: v for k, v in row.items() if k != "task"}
            p, b, f = row["ppo"], row["sac-bf16-x8"], row["sac-fp32-x1"]
            print(f"{task:16s} PPO {p['train_steps_per_s']:7.0f} steps/s, test {p['test_s_per_episode']:.3f} s/ep | "
                  f"SAC bf16x8 {1 / b['update_s_per_step']:5.0f} upd-steps/s a run, "
                  f"random {1 / b['random_s_per_step']:6.0f}/s, test {b['test_s_per_episode']:.3f} s/ep | "
                  f"SAC fp32x1 {1 / f['update_s_per_step']:5.0f} upd-steps/s", flush=True)  # fmt: skip
    print(f"wall {time.perf_counter() - start:.0f} s")
    if args.write:
        import platform

        cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
                   platform.processor())  # fmt: skip
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT)
        path = ROOT / "tdterm" / "data" / "rates.json"
        old = json.loads(path.read_text()).get("tasks", {}) if path.exists() else {}
        doc = {
            "measured_by": "python benchmarks/task_rates.py --write (two runs at once, one torch thread each)",
            "commit": commit.stdout.strip(),
            "cpu": cpu,
            "cores": os.cpu_count(),
            "tasks": {**old, **results},
        }
        path.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
