"""The shipped rates table (tdterm/data/rates.json): what `tdterm run --list-presets` and the
other estimates fall back to on a CPU that has not run `tdterm calibrate`.

The same measurement as `tdterm calibrate` (tdterm.grids.calibrate: two runs at once, one a core, as
`--workers 2` runs them), at full length (tdterm.grids.calibrate.FULL: PPO on every sign the presets
run; SAC 2000 updates), with the stack in bf16 (the presets' precision on an AMX CPU, where
the table is made) and fp32 one run a process measured on every task.

Usage: python benchmarks/task_rates.py [--tasks pendulum-mujoco,...] [--precision bf16] [--write]
With --write the measured rates replace tdterm/data/rates.json (with the commit and the CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> int:
    from tdterm.core.task_table import tasks_of_table
    from tdterm.grids.calibrate import FULL, calibrate

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=",".join(t.name for table in (1, 2) for t in tasks_of_table(table)))
    parser.add_argument("--precision", default="bf16", choices=["bf16", "fp32"])
    parser.add_argument("--write", action="store_true", help="write tdterm/data/rates.json")
    args = parser.parse_args()

    def show(task: str, row: dict) -> None:
        p, f = row["ppo"], row["sac-fp32-x1"]
        b = row[f"sac-{args.precision}-x8"]
        print(f"{task:16s} PPO {p['train_steps_per_s']:7.0f} steps/s, test {p['test_s_per_episode']:.3f} s/ep | "
              f"SAC {args.precision}x8 {1 / b['update_s_per_step']:5.0f} upd-steps/s a run, "
              f"random {1 / b['random_s_per_step']:6.0f}/s, test {b['test_s_per_episode']:.3f} s/ep | "
              f"SAC fp32x1 {1 / f['update_s_per_step']:5.0f} upd-steps/s", flush=True)  # fmt: skip

    doc = calibrate(args.tasks.split(","), sizes=FULL, precision=args.precision, single_everywhere=True,
                    cache=False, on_task=show)  # fmt: skip
    print(f"wall {doc['seconds']:.0f} s")
    if args.write:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT)
        path = ROOT / "tdterm" / "data" / "rates.json"
        old = json.loads(path.read_text()).get("tasks", {}) if path.exists() else {}
        out = {
            "measured_by": "python benchmarks/task_rates.py --write (two runs at once, one torch thread each)",
            "commit": commit.stdout.strip(),
            "cpu": doc["cpu"],
            "cores": os.cpu_count(),
            "tasks": {**old, **doc["tasks"]},
        }
        path.write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
