"""A lite table before and after PPO's default changed (issue 33): the underline verdicts that
agree with the paper in each, and every cell whose verdict changed -- its mean and adjusted p
before and after, and whether it now agrees with the paper. Reads ``tdterm report --format csv``
of both databases (read-only).

Usage: python benchmarks/normalization/verdicts.py --table 1 --old experiments.db.example --new NEW.db
"""

from __future__ import annotations

import argparse
import csv
import io
import subprocess
import sys


def report(db: str, table: int) -> dict:
    out = subprocess.run([sys.executable, "-m", "tdterm_cli", "report", "--db", db, "--table", str(table), "--paper",
                          "--format", "csv"], capture_output=True, text=True, check=True).stdout  # fmt: skip
    cells = {}
    for row in csv.DictReader(io.StringIO(out)):
        if row["n"] in ("", "0"):
            continue
        key = (row["algorithm"], row["task"], row["reward_sign"], row["handler"])
        cells[key] = {"mean": float(row["mean"]), "underline": row["underline"] == "True",
                      "p": float(row["p_value"]) if row["p_value"] else None,
                      "paper": row["paper_underline"] == "True" if row["paper_underline"] else None}  # fmt: skip
    return cells


def agreeing(cells: dict) -> tuple[int, int]:
    known = [c for c in cells.values() if c["paper"] is not None]
    return sum(c["underline"] == c["paper"] for c in known), len(known)


def _p(p) -> str:
    return "—" if p is None else f"{p:.2g}"


def _cell(c: dict) -> str:
    return f"{c['mean']:.1f}, {'yes' if c['underline'] else 'no'} ({_p(c['p'])})"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--table", type=int, choices=(1, 2), required=True)
    parser.add_argument("--old", required=True)
    parser.add_argument("--new", required=True)
    args = parser.parse_args(argv)
    old, new = report(args.old, args.table), report(args.new, args.table)
    for name, cells in (("old", old), ("new", new)):
        agree, known = agreeing(cells)
        by_algo = {a: agreeing({k: c for k, c in cells.items() if k[0] == a}) for a in sorted({k[0] for k in cells})}
        print(f"{name}: verdicts agree with the paper in {agree} of {known} cells ("
              + ", ".join(f"{a.upper()} {x} of {n}" for a, (x, n) in by_algo.items()) + ")")  # fmt: skip
    print()
    print("| learner | task | sign | handler | before: mean, underlined (p) | after | paper underlined | agrees now |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for key in sorted(set(old) & set(new)):
        a, b = old[key], new[key]
        if a["underline"] == b["underline"]:
            continue
        print(f"| {key[0].upper()} | {key[1]} | {key[2]} | `{key[3]}` | {_cell(a)} | {_cell(b)} | "
              f"{'—' if b['paper'] is None else 'yes' if b['paper'] else 'no'} | "
              f"{'—' if b['paper'] is None else 'yes' if b['underline'] == b['paper'] else 'no'} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
