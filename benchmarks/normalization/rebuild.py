"""A lite table's database at today's PPO defaults, without training (issue 33): the shipped
table's grid made again from its stored spec (so its runs are today's: PPO at the current
generation of defaults, SAC as shipped, on any CPU), its SAC runs merged in from the shipped
database, and its PPO runs from the normalization grid's runs of the setting today's defaults
train with -- the same runs by key (their hyperparameters are equal), made before the default
changed. Nothing is trained; it exits 1 naming the runs still pending.

Usage: python benchmarks/normalization/rebuild.py --table 1 --out NEW.db
       [--shipped experiments.db.example] [--grid-db benchmarks/normalization/norm-table1.db]
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent.parent
sys.path.insert(0, str(ROOT))

SHIPPED = {1: ROOT / "experiments.db.example", 2: ROOT / "examples" / "table2-lite.db"}


def todays_setting() -> str:
    """Which normalization grid's runs today's PPO defaults are: "obs" or "both"."""
    from tdterm.train.learners import learner_config

    ppo = learner_config("ppo", {})
    if not ppo.normalize_obs:
        raise SystemExit("today's PPO defaults do not normalize observations: the shipped tables are already theirs")
    return "both" if ppo.normalize_reward else "obs"


def stored_spec(path: Path, name: str) -> dict:
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        row = db.execute("select spec from grids where name = ?", (name,)).fetchone()
    finally:
        db.close()
    if row is None:
        raise SystemExit(f"{path} holds no grid named {name!r}")
    return json.loads(row[0])


def tdterm(*args: str) -> None:
    print("$ tdterm " + " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", "tdterm_cli", *args], check=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--table", type=int, choices=(1, 2), required=True)
    parser.add_argument("--out", type=Path, required=True, help="the new database (must not exist)")
    parser.add_argument("--shipped", type=Path, help="the shipped table's database (default: the repository's)")
    parser.add_argument("--grid-db", type=Path, help="the normalization grid's database (default: the committed one)")
    args = parser.parse_args(argv)
    shipped = args.shipped or SHIPPED[args.table]
    grid_db = args.grid_db or ROOT / "benchmarks" / "normalization" / f"norm-table{args.table}.db"
    if args.out.exists():
        raise SystemExit(f"{args.out} exists: give a new path")
    setting = todays_setting()

    from tdterm.core.provenance import code_version
    from tdterm.grids.grid import spec_from_dict
    from tdterm.results.store import Store

    spec = spec_from_dict(stored_spec(shipped, f"table{args.table}-lite"))
    store = Store(str(args.out), must_exist=False, writable=True)
    store.upgrade()
    grid_id, new = store.add_grid(spec, code_version=code_version())
    print(f"grid {grid_id} ({spec.name}): {new} runs, at today's defaults (PPO: {setting})")
    store.dispose()
    tdterm("db", "merge", str(shipped), "--db", str(args.out), "--where", "algorithm=sac")
    reward = "true" if setting == "both" else "false"
    tdterm("db", "merge", str(grid_db), "--db", str(args.out), "--where", "algorithm=ppo",
           "--where", "normalize_obs=true", "--where", f"normalize_reward={reward}")  # fmt: skip

    db = sqlite3.connect(args.out)
    try:
        pending = db.execute(
            "select r.algorithm, r.task, r.reward_sign, r.handler, r.seed from runs r "
            "join grid_runs g on g.run_id = r.id where g.grid_id = ? and r.status not in ('done', 'diverged') "
            "order by r.id",
            (grid_id,),
        ).fetchall()
    finally:
        db.close()
    if pending:
        print(f"{len(pending)} runs of {spec.name} are not finished in what was merged:", file=sys.stderr)
        for row in pending[:20]:
            print("  " + " ".join(map(str, row)), file=sys.stderr)
        return 1
    print(f"{spec.name}: every run finished; tdterm report --db {args.out} --grid {spec.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
