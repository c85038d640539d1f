"""The wall-time estimate (`tdterm run --list-presets`, tdterm/grids/estimate.py) against a grid
that ran: per algorithm and task, the estimated core-seconds of its finished runs against the
core time their processes took (a process's start to its last run's end, shared by a stack's
runs), and the grid's wall time from its segments.

Usage: python benchmarks/estimate_check.py --db table1-lite.db [--segments FILE] [--workers 2]

--segments: a file of "start EPOCH ..." / "end EPOCH ..." lines, one pair per launch (run,
then each resume); without it the wall time is the first start to the last end in the
database, which counts any pause between launches.
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
from collections import defaultdict
from datetime import datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _time(text: str) -> float:
    return datetime.fromisoformat(text).timestamp()


def _process(run_id: int, task: str, group):
    """The process a run trained in: a stack's task and seed group (the group names its members'
    handler, sign and seed, not the task, so stacks of two tasks can have equal groups), or the
    run itself."""
    return (task, group) if group else run_id


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", type=Path, required=True)
    parser.add_argument("--segments", type=Path)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    import json

    from tdterm.core.runs import RunConfig
    from tdterm.grids.estimate import grid_seconds, run_seconds

    con = sqlite3.connect(f"file:{args.db}?mode=ro", uri=True)
    rows = con.execute(
        "select id, algorithm, task, config, seed_group, started_at, finished_at, status from runs"
    ).fetchall()
    configs, done = [], defaultdict(list)
    processes: dict = defaultdict(list)  # _process(...) -> the (start, end) of each of its runs
    for run_id, algorithm, task, config, group, started, finished, status in rows:
        c = RunConfig.from_dict(json.loads(config))
        configs.append(c)
        if status != "done" or not started or not finished:
            continue
        k = len(json.loads(group)) if group else 1
        done[(algorithm, task)].append((run_seconds(c, k), k))
        processes[_process(run_id, task, group)].append((_time(started), _time(finished)))
    # Core time per (algorithm, task): a process's span (its first start to its last end),
    # split evenly over its runs.
    spent = defaultdict(float)
    for run_id, algorithm, task, _config, group, started, finished, status in rows:
        if status != "done" or not started or not finished:
            continue
        spans = processes[_process(run_id, task, group)]
        span = max(e for _, e in spans) - min(s for s, _ in spans)
        spent[(algorithm, task)] += span / len(spans)
    print(f"{'algorithm':9s} {'task':16s} {'runs':>4s} {'estimate core-s':>15s} {'spent core-s':>12s} {'ratio':>6s}")
    total_est = total_spent = 0.0
    for key in sorted(done):
        est = sum(e for e, _ in done[key])
        total_est += est
        total_spent += spent[key]
        print(f"{key[0]:9s} {key[1]:16s} {len(done[key]):4d} {est:15.0f} {spent[key]:12.0f} {spent[key] / est:6.2f}")
    if total_est:
        print(f"{'all':26s} {total_est:15.0f} {total_spent:12.0f} {total_spent / total_est:6.2f}")
    _, wall_estimate = grid_seconds(configs, args.workers, 8)
    if args.segments and args.segments.exists():
        starts = [float(line.split()[1]) for line in args.segments.read_text().splitlines() if line.startswith("start")]
        ends = [float(line.split()[1]) for line in args.segments.read_text().splitlines() if line.startswith("end")]
        import time

        ends += [time.time()] * (len(starts) - len(ends))  # a launch still running: until now
        wall = sum(e - s for s, e in zip(starts, ends))
    else:
        times = [(_time(s), _time(f)) for *_, s, f, st in rows if s and f]
        wall = max(f for _, f in times) - min(s for s, _ in times)
    finished = sum(len(v) for v in done.values())
    print(f"grid: {finished} of {len(rows)} runs done; wall {wall / 3600:.2f} h; the estimate for the whole grid "
          f"{wall_estimate / 3600:.2f} h with {args.workers} workers")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
