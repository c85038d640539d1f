"""The robot pilot's learning curves (issue 47, item 3): for each run of a pilot database, the
return, episode length, the reward's three terms and survival against env steps -- read from
the run's stored diagnostics where it finished, else from its latest checkpoint (a pilot
stopped part-way shows how far it got). Prints a table of the curves in bins and writes a
figure.

Usage: python benchmarks/robot/pilot_curves.py [--db benchmarks/robot/pilot-v1.db]
       [--checkpoints DIR] [--out docs/robot-pilot-v1.png] [--bins 8]
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
METRICS = ("return", "length", "amplitude", "frequency", "synchrony", "survival")


def curves(db: Path, checkpoints: Path) -> dict:
    """handler -> (env steps, the episodes' diagnostics rows, where they came from)."""
    import json

    import torch

    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    out = {}
    for run_id, handler, digest, status, diagnostics in con.execute(
        "select id, handler, config_hash, status, diagnostics from runs order by id"
    ):
        if status == "done" and diagnostics:
            d = json.loads(diagnostics)
            cols = d["columns"]
            rows = [dict(zip(cols, values)) for values in zip(*cols.values())]
            out[handler] = (rows[-1].get("env_steps"), rows, "finished")
            continue
        path = checkpoints / f"run-{run_id}-{digest}.pt"
        if path.exists():
            state = torch.load(path, weights_only=True)
            out[handler] = (state["env_steps"], list(state["diagnostics"]), "checkpoint")
    return out


def main() -> int:
    import numpy as np

    from tdterm.core.machine import cpu_model

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", type=Path, default=ROOT / "benchmarks/robot/pilot-v1.db")
    parser.add_argument("--checkpoints", type=Path, help="default: beside the database")
    parser.add_argument("--out", type=Path, default=ROOT / "docs/robot-pilot-v1.png")
    parser.add_argument("--bins", type=int, default=8)
    args = parser.parse_args()
    found = curves(args.db, args.checkpoints or args.db.with_name(args.db.name + ".checkpoints"))
    if not found:
        print("no run of the pilot has diagnostics or a checkpoint yet")
        return 1
    print(f"{args.db.name}, read on {cpu_model()}: per bin of env steps, the episodes' means")
    print("| handler | source | env steps | bin | " + " | ".join(METRICS) + " |")
    print("| --- | --- | --- | --- |" + " --- |" * len(METRICS))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, len(METRICS), figsize=(3.2 * len(METRICS), 3.0))
    for handler, (steps, rows, source) in found.items():
        x = np.array([r["env_steps"] for r in rows], float)
        edges = np.linspace(0, x.max(), args.bins + 1)
        for b in range(args.bins):
            inside = [
                r for r, s in zip(rows, x) if edges[b] <= s < edges[b + 1] or (b == args.bins - 1 and s == edges[-1])
            ]
            if not inside:
                continue
            means = [np.nanmean([np.nan if r.get(m) is None else r[m] for r in inside]) for m in METRICS]
            label = f"{edges[b] / 1000:.0f}k-{edges[b + 1] / 1000:.0f}k"
            print(f"| {handler} | {source} | {steps} | {label} | " + " | ".join(f"{v:.4g}" for v in means) + " |")
        for ax, metric in zip(axes, METRICS):
            y = np.array([np.nan if r.get(metric) is None else r[metric] for r in rows], float)
            k = max(1, len(y) // 50)
            smooth = np.convolve(np.nan_to_num(y), np.ones(k) / k, mode="valid")
            ax.plot(x[k - 1 :], smooth, label=handler)
            ax.set_title(metric)
            ax.set_xlabel("env steps")
            ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v / 1000:.0f}k"))
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=80)
    print(f"figure: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
