"""CLI start-up: wall time of the read-only commands on a database of 600 runs.

Builds a database with 600 finished runs (2000-episode learning curves, 100 test returns
each; synthetic numbers, real schema) and times `tdterm --help`, `status`, `report` and
`export`, median of 5, each a fresh process.

Usage: python benchmarks/cli_startup.py [--runs 600] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import random
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def build(db: Path, n: int) -> None:
    subprocess.run(
        [sys.executable, "-m", "tdterm_cli", "db", "upgrade", "--db", str(db)], check=True, capture_output=True
    )
    rng = random.Random(0)
    con = sqlite3.connect(db)
    tasks = (
        [("pendulum-mujoco", s) for s in ("positive", "negative")]
        + [("reacher-mujoco", s) for s in ("positive", "negative")]
        + [("walker-walk", "original")]
    )
    i = 0
    while i < n:
        for algo in ("ppo", "sac"):
            for handler in ("zero", "ignore", "underest"):
                for task, sign in tasks:
                    if i >= n:
                        break
                    seed = i // 30
                    con.execute(
                        "insert into runs (algorithm, handler, task, reward_sign, seed, config_hash, episodes_budget,"
                        " max_steps, test_episodes, config, hyperparameters, status, attempts, test_median,"
                        " test_returns, learning_curve, episodes, env_steps, train_seconds, code_version)"
                        " values (?, ?, ?, ?, ?, 'bench', 2000, null, 100, '{}', '{}', 'done', 1, ?, ?, ?, 2000,"
                        " 100000, 100.0, 'bench')",
                        (
                            algo,
                            handler,
                            task,
                            sign,
                            seed,
                            rng.gauss(100, 10),
                            json.dumps([rng.gauss(100, 10) for _ in range(100)]),
                            json.dumps([rng.gauss(100, 10) for _ in range(2000)]),
                        ),
                    )
                    i += 1
    con.commit()
    con.close()


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=600)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "600.db"
        build(db, args.runs)
        print(f"database of {args.runs} runs: {db.stat().st_size / 1e6:.1f} MB")
        commands = [
            ["--help"],
            ["status", "--db", str(db)],
            ["status", "--db", str(db), "--json"],
            ["report", "--db", str(db), "--table", "1"],
            ["report", "--db", str(db), "--table", "1", "--format", "markdown", "--paper"],
            ["export", "--db", str(db), "--out", str(Path(tmp) / "runs.csv")],
        ]
        for cmd in commands:
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                subprocess.run([sys.executable, "-m", "tdterm_cli", *cmd], check=True, capture_output=True)
                times.append(time.perf_counter() - start)
            label = "tdterm " + " ".join(
                c if not c.endswith(".db") else "DB" for c in cmd if "/" not in c or c.endswith(".db")
            )
            print(f"{label:55s} median {statistics.median(times):.3f} s  (min {min(times):.3f}, max {max(times):.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
