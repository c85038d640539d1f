"""Grid throughput: env-steps per second of a whole grid with 1 worker and with 2.

Runs the same small grid (PPO, pendulum-mujoco, 4 seeds x 2 handlers, a fixed env-step
budget) through `tdterm run` twice into fresh databases, with --workers 1 and --workers 2,
and prints the grid's env-steps per second (all runs' env steps / wall time of the
command, subprocess start-up included) and the ratio.

Usage: python benchmarks/grid_throughput.py [--steps 40000] [--algo ppo]
"""

from __future__ import annotations

import argparse
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPEC = """algorithms = ["{algo}"]
handlers = ["zero", "underest"]
tasks = ["pendulum-mujoco"]
signs = ["negative"]
seeds = [0, 1, 2, 3]
episodes = 1000000
max_steps = {steps}
test_episodes = 1
"""


def run(workers: int, spec: Path, tmp: Path) -> tuple[float, int]:
    db = tmp / f"w{workers}.db"
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "tdterm_cli", "run", str(spec), "--db", str(db), "--workers", str(workers)],
        check=True,
        capture_output=True,
    )
    wall = time.perf_counter() - start
    steps = sqlite3.connect(db).execute("select sum(env_steps) from runs where status = 'done'").fetchone()[0]
    return wall, steps


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--algo", default="ppo")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        spec = tmp / "grid.toml"
        spec.write_text(SPEC.format(algo=args.algo, steps=args.steps))
        rates = {}
        for workers in (1, 2):
            wall, steps = run(workers, spec, tmp)
            rates[workers] = steps / wall
            print(f"--workers {workers}: {steps} env steps in {wall:.1f} s = {rates[workers]:.0f} env-steps/s")
        print(f"ratio 2 workers / 1 worker: {rates[2] / rates[1]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
