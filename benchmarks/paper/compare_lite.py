"""Table I's PPO half at the paper's protocol against its lite version, cell by cell (issue 44):
for each PPO cell (task, reward sign, handler) the mean over seeds and the underline verdict of
the paper-protocol database, of the lite database and of the paper, and which verdicts the
protocol changed. Reads both through `tdterm report --table 1 --format csv --paper`.

Usage: python benchmarks/paper/compare_lite.py [--paper-db benchmarks/paper/table1-ppo.db]
       [--lite-db experiments.db.example]
Prints a markdown table and the counts of agreement with the paper.
"""

from __future__ import annotations

import argparse
import csv
import io
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def cells(db: Path) -> dict[tuple[str, str, str], dict]:
    """(task, sign, handler) -> the report's CSV row of each PPO cell of Table I in ``db``."""
    argv = [sys.executable, "-m", "tdterm_cli", "report", "--db", str(db), "--table", "1", "--format", "csv", "--paper"]
    out = subprocess.run(argv, capture_output=True, text=True, check=True, cwd=ROOT)
    rows = csv.DictReader(io.StringIO(out.stdout))
    return {(r["task"], r["reward_sign"], r["handler"]): r for r in rows if r["algorithm"] == "ppo"}


def _verdict(row: dict | None, key: str = "underline") -> str:
    if row is None or not row.get("n") or row.get(key) in ("", None):
        return "—"
    return "underlined" if row[key] == "True" else "not"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--paper-db", type=Path, default=ROOT / "benchmarks" / "paper" / "table1-ppo.db")
    parser.add_argument("--lite-db", type=Path, default=ROOT / "experiments.db.example")
    args = parser.parse_args()
    full, lite = cells(args.paper_db), cells(args.lite_db)
    print("| task | sign | handler | paper protocol: mean (n) | verdict | lite: mean (n) | verdict | paper | changed |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    agree = {"protocol": 0, "lite": 0}
    changed = total = 0
    for key in sorted(set(full) | set(lite)):
        f, li = full.get(key), lite.get(key)
        vf, vl = _verdict(f), _verdict(li)
        paper = _verdict(f or li, "paper_underline")
        total += 1
        agree["protocol"] += vf == paper and vf != "—"
        agree["lite"] += vl == paper and vl != "—"
        moved = vf != vl and "—" not in (vf, vl)
        changed += moved

        def mean(row):
            return f"{float(row['mean']):.1f} ({row['n']})" if row and row.get("mean") else "—"

        print(f"| {key[0]} | {key[1]} | {key[2]} | {mean(f)} | {vf} | {mean(li)} | {vl} | {paper} | "
              f"{'yes' if moved else ''} |")  # fmt: skip
    print(f"\nverdicts agreeing with the paper: paper protocol {agree['protocol']} of {total}, lite {agree['lite']} "
          f"of {total}; verdicts the protocol changed: {changed}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
