"""The grid path against the learner's own rate (issue 46): where a stacked SAC grid's wall time
goes, side by side with `throughput.py`'s stacked rate and one Stable-Baselines3 run.

One grid cell, 8 SAC seeds (zero handler, pendulum-mujoco, fp32, SB3's settings as in
throughput.py: 1000 random steps, batch 256), ``--steps`` env steps each, 1 test episode, run
three ways on this machine, one after the other:

1. ``tdterm run`` on the spec, 1 worker (tdterm stacks the 8 in one process): the whole
   command's env steps per second, and its wall time split from the database's own times --
   the driver's start (command start to the run's claim), the worker (claim to result: process
   start and imports, env creation, the training loop's ``train_seconds``, test episodes, the
   policy) and the driver's end;
2. the same 8 stacked in one process by throughput.py's child (its rate counts the training
   loop only);
3. one SB3 SAC run (``--sb3``; the 'bench' extra).

Then a profile of the training loop of the same 8 (cProfile, in this process): the functions
with the most time of their own.

Usage: python benchmarks/grid_path.py [--steps 4000] [--sb3] [--profile-top 15]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sqlite3
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

SPEC = """name = "grid-path"
algorithms = ["sac"]
handlers = ["zero"]
tasks = ["pendulum-mujoco"]
signs = ["original"]
seeds = [0, 1, 2, 3, 4, 5, 6, 7]
episodes = 1000000
max_steps = {steps}
test_episodes = 1
truncation = "bootstrap"

[sac]
precision = "fp32"
learning_starts = 1000
"""


def _epoch(text: str) -> float:
    return datetime.fromisoformat(text).timestamp()


def grid(steps: int, tmp: Path) -> dict:
    spec = tmp / "grid.toml"
    spec.write_text(SPEC.format(steps=steps))
    db = tmp / "grid.db"
    start = time.time()
    subprocess.run([sys.executable, "-m", "tdterm_cli", "run", str(spec), "--db", str(db), "--workers", "1",
                    "--stack", "8"], check=True, capture_output=True, cwd=tmp)  # fmt: skip
    end = time.time()
    con = sqlite3.connect(db)
    rows = con.execute("select started_at, finished_at, train_seconds, env_steps from runs where status = 'done'")
    rows = rows.fetchall()
    con.close()
    claimed = min(_epoch(r[0]) for r in rows)
    finished = max(_epoch(r[1]) for r in rows)
    loop = max(r[2] for r in rows)  # the stack's members train in lockstep: each its share of one loop
    env_steps = sum(r[3] for r in rows)
    return {"wall": end - start, "env_steps": env_steps, "driver_start": claimed - start,
            "worker": finished - claimed, "loop": loop, "driver_end": end - finished, "runs": len(rows)}  # fmt: skip


def stacked(steps: int) -> dict:
    from throughput import measure

    return measure("tdterm", "sac", "pendulum-mujoco", steps, "fp32", 8)


def profile(steps: int, top: int) -> str:
    import torch

    torch.set_num_threads(1)
    from tdterm.core.runs import RunConfig
    from tdterm.train.training import train_group

    configs = [RunConfig("sac", "zero", "pendulum-mujoco", "original", s, episodes=10**9, max_steps=steps,
                         test_episodes=1, truncation="bootstrap",
                         overrides={"precision": "fp32", "learning_starts": 1000}) for s in range(8)]  # fmt: skip
    prof = cProfile.Profile()
    prof.enable()
    train_group(configs)
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).strip_dirs().sort_stats("tottime").print_stats(top)
    return out.getvalue()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--sb3", action="store_true", help="also one SB3 SAC run (the 'bench' extra)")
    parser.add_argument("--profile-top", type=int, default=15, help="0: no profile")
    args = parser.parse_args()
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")), "?")
    flags = next((line.split(":", 1)[1].split() for line in open("/proc/cpuinfo") if line.startswith("flags")), [])
    wide = [f for f in ("avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    print(f"CPU: {cpu} ({', '.join(wide) or 'no AVX-512, no AMX'}); 8 SAC seeds x {args.steps} env steps, fp32")
    with tempfile.TemporaryDirectory() as tmp:
        g = grid(args.steps, Path(tmp))
    rate = g["env_steps"] / g["wall"]
    other = g["worker"] - g["loop"]
    print(f"tdterm run (1 worker, stacked 8): {g['env_steps']} env steps in {g['wall']:.1f} s = {rate:.1f} env-steps/s "
          f"per core")  # fmt: skip
    print(f"  driver start {g['driver_start']:.1f} s | worker {g['worker']:.1f} s: training loop {g['loop']:.1f} s, "
          f"the rest (process start, imports, envs, test episodes, policy, results) {other:.1f} s | driver end "
          f"{g['driver_end']:.1f} s")  # fmt: skip
    s = stacked(args.steps)
    print(f"throughput.py stacked 8: {s['steps_per_s']:.1f} env-steps/s per core (the training loop only); "
          f"grid / stacked = {rate / s['steps_per_s']:.2f}; the grid's loop alone "
          f"{g['env_steps'] / g['loop']:.1f} env-steps/s")  # fmt: skip
    if args.sb3:
        from throughput import measure

        b = measure("sb3", "sac", "pendulum-mujoco", args.steps)
        print(f"SB3 SAC, one run: {b['steps_per_s']:.1f} env-steps/s; grid / SB3 = {rate / b['steps_per_s']:.2f}, "
              f"stacked / SB3 = {s['steps_per_s'] / b['steps_per_s']:.2f}")  # fmt: skip
    if args.profile_top:
        print(f"\nthe training loop of the same 8, profiled in this process (top {args.profile_top} by own time):")
        print(profile(args.steps, args.profile_top))
    print(json.dumps({"grid": g, "stacked": s}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
