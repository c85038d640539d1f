"""What recording diagnostics costs a run (not part of the test suite).

Trains the same run with diagnostics on and off (tdterm.train.training.train(diagnostics=...)), each
in a process of its own with one torch thread, the two side by side on two cores, which side
runs on which core swapped each repeat; the time is the run's own train_seconds (training only,
no test). Prints each pair, the median ratio on/off per learner, and checks that both sides
gave the same test returns and learning curve.

Usage: python benchmarks/diagnostics_cost.py [--repeats 3] [--sac-steps 3000] [--ppo-steps 40960]
       [--json-out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

VARIANTS = {
    # name: (algorithm, seeds stacked, overrides)
    "sac-fp32x1": ("sac", 1, {"learning_starts": 1000}),
    "sac-bf16x8": ("sac", 8, {"learning_starts": 1000, "precision": "bf16"}),
    "ppo-fp32": ("ppo", 1, {}),
}


def child(variant: str, steps: int, diagnostics: bool, core: int) -> dict:
    os.sched_setaffinity(0, {core % (os.cpu_count() or 1)})
    os.environ["OMP_NUM_THREADS"] = "1"
    from tdterm.core.runs import RunConfig
    from tdterm.train.training import train_group

    algorithm, seeds, overrides = VARIANTS[variant]
    configs = [
        RunConfig(algorithm, "underest", "pendulum-mujoco", "negative", s, 10**7, steps, 5, overrides=overrides)
        for s in range(seeds)
    ]
    results = train_group(configs, diagnostics=diagnostics)
    return {
        "seconds": max(r.train_seconds for r in results),
        "same": [[r.test_returns, r.learning_curve] for r in results],
    }


def pair(variant: str, steps: int, swap: bool) -> tuple[dict, dict]:
    procs = {}
    for on in (True, False):
        core = int(on) ^ int(swap)
        cmd = [sys.executable, __file__, "--child", variant, str(steps), str(int(on)), str(core)]
        procs[on] = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    out = {}
    for on, proc in procs.items():
        text, _ = proc.communicate()
        if proc.returncode != 0:
            raise SystemExit(f"{variant} (diagnostics {'on' if on else 'off'}) failed")
        out[on] = json.loads(text.strip().splitlines()[-1])
    return out[True], out[False]


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        variant, steps, on, core = sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1", int(sys.argv[5])
        print(json.dumps(child(variant, steps, on, core)))
        return 0
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sac-steps", type=int, default=3000)
    parser.add_argument("--ppo-steps", type=int, default=40960)
    parser.add_argument("--only", choices=sorted(VARIANTS), nargs="+")
    parser.add_argument("--json-out", type=Path)
    args = parser.parse_args()
    rows = []
    for variant in args.only or VARIANTS:
        steps = args.ppo_steps if variant.startswith("ppo") else args.sac_steps
        ratios = []
        for i in range(args.repeats):
            on, off = pair(variant, steps, swap=bool(i % 2))
            if on["same"] != off["same"]:
                raise SystemExit(f"{variant}: diagnostics changed the run's numbers")
            ratios.append(on["seconds"] / off["seconds"])
            print(f"{variant:11s} repeat {i + 1}: on {on['seconds']:7.2f} s, off {off['seconds']:7.2f} s, "
                  f"on/off {ratios[-1]:.3f}", flush=True)  # fmt: skip
        median = statistics.median(ratios)
        rows.append({"variant": variant, "steps": steps, "ratios": ratios, "median": median})
        print(f"{variant:11s} median on/off {median:.3f} ({(median - 1) * 100:+.1f}%); same numbers: yes", flush=True)
    if args.json_out:
        args.json_out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
