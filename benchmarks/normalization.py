"""PPO's normalization measured on every cell of both lite tables (issue 33): off (the shipped
tables' PPO runs), observations only, observations and reward scaling -- each cell's mean test
median over its seeds with a 95% bootstrap interval, and per setting the cells where it is
clearly better or clearly worse than off (one-sided Welch, p < 0.05, as the reports test), its
mean normalized score (each task and sign's cell means rescaled to [0, 1] between the lowest
and highest of all settings and handlers) and its diverged runs; and the default by a rule fixed
before the grids ran (:func:`choose`).

The runs come from databases (read-only): ``--off`` those of the shipped tables as of a24f04a
(the last with PPO at generation 1 of the defaults, read from git), ``--on`` those
of ``benchmarks/normalization/table1.toml`` and ``table2.toml``; only PPO runs that are done
(or diverged) are read, each setting known by its stored hyperparameters. Every setting's CPUs
are printed with it.

Usage: python benchmarks/normalization.py [--off DB ...]  (default: the shipped tables at a24f04a, from git)
       [--on benchmarks/normalization/norm-table1.db benchmarks/normalization/norm-table2.db]
       (prints Markdown tables; the two grids' databases are committed there, to resume and read)
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SETTINGS = ("off", "obs", "both")


def setting_of(hyper: dict) -> str:
    obs, reward = bool(hyper.get("normalize_obs")), bool(hyper.get("normalize_reward"))
    return {(False, False): "off", (True, False): "obs", (True, True): "both"}.get((obs, reward), "reward only")


def cpu_label(prov) -> str:
    """A run's CPU as its provenance gives it: the model name and its vector units (two CPUs of
    one model name can differ in them)."""
    prov = prov or {}
    flags = set((prov.get("numerics") or {}).get("cpu_flags") or ())
    units = "AMX" if "amx_bf16" in flags else "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else ""
    units += ", bf16" if units and "avx512_bf16" in flags and "amx_bf16" not in flags else ""
    return f"{prov.get('cpu', '?')}" + (f" ({units})" if units else "")


def read_runs(paths: list[Path]) -> list[dict]:
    rows = []
    for path in paths:
        if not path.exists():
            print(f"({path} is not there: skipped)", file=sys.stderr)
            continue
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        query = ("select task, reward_sign, handler, seed, status, test_median, hyperparameters, provenance, max_steps "
                 "from runs where algorithm = 'ppo' and status in ('done', 'diverged')")  # fmt: skip
        for task, sign, handler, seed, status, median, hyper, prov, steps in db.execute(query):
            rows.append({"task": task, "sign": sign, "handler": handler, "seed": seed, "status": status,
                         "median": median, "setting": setting_of(json.loads(hyper)), "steps": steps,
                         "cpu": cpu_label(json.loads(prov) if prov else None)})  # fmt: skip
        db.close()
    return rows


def analyse(rows: list[dict]) -> dict:
    """Cells {(task, sign, handler): {setting: [test medians]}}, and per setting its summary."""
    from tdterm.core.stats import one_sided_welch

    cells: dict[tuple, dict] = {}
    diverged = {s: 0 for s in SETTINGS}
    cpus: dict[str, set] = {s: set() for s in SETTINGS}
    for r in rows:
        if r["setting"] not in SETTINGS:
            continue
        cpus[r["setting"]].add(r["cpu"])
        if r["status"] == "diverged" or r["median"] is None:
            diverged[r["setting"]] += 1
            continue
        cells.setdefault((r["task"], r["sign"], r["handler"]), {}).setdefault(r["setting"], []).append(r["median"])
    summary = {s: {"better": 0, "worse": 0, "cells": 0, "scores": [], "diverged": diverged[s],
                   "cpus": sorted(cpus[s])} for s in SETTINGS}  # fmt: skip
    verdicts: dict[tuple, dict] = {}
    for key, by in cells.items():
        off = by.get("off", [])
        for s in ("obs", "both"):
            on = by.get(s, [])
            if len(on) < 2 or len(off) < 2:
                continue
            summary[s]["cells"] += 1
            if one_sided_welch(off, on) < 0.05:
                summary[s]["better"] += 1
                verdicts.setdefault(key, {})[s] = "better"
            elif one_sided_welch(on, off) < 0.05:
                summary[s]["worse"] += 1
                verdicts.setdefault(key, {})[s] = "worse"
    # Reward scaling on top of observations: both against obs, cell by cell.
    both_vs_obs = {"better": [], "worse": [], "cells": 0}
    for key, by in sorted(cells.items()):
        obs, both = by.get("obs", []), by.get("both", [])
        if len(obs) >= 2 and len(both) >= 2:
            both_vs_obs["cells"] += 1
            if one_sided_welch(obs, both) < 0.05:
                both_vs_obs["better"].append(key)
            elif one_sided_welch(both, obs) < 0.05:
                both_vs_obs["worse"].append(key)
    # Scores: within each task and sign, cell means rescaled over every setting and handler --
    # of the cells where every setting has run, so that a partial grid compares like with like.
    groups: dict[tuple, list] = {}
    for (task, sign, handler), by in cells.items():
        if not set(SETTINGS) <= set(by):
            continue
        for s, values in by.items():
            groups.setdefault((task, sign), []).append((s, handler, statistics.fmean(values)))
    for entries in groups.values():
        low, high = min(m for _, _, m in entries), max(m for _, _, m in entries)
        for s, _, m in entries:
            summary[s]["scores"].append((m - low) / (high - low) if high > low else 0.5)
    return {"cells": cells, "summary": summary, "verdicts": verdicts, "both_vs_obs": both_vs_obs,
            "choice": choose(cells, summary)}  # fmt: skip


def choose(cells: dict, summary: dict, seeds: int = 5) -> str:
    """The default by the rule fixed before the grids ran: only once every cell has ``seeds``
    runs of every setting; the setting with the most cells clearly better than off less those
    clearly worse (off: 0), a tie going to the higher mean normalized score, then to the
    setting that changes less (off, then obs)."""
    short = sum(1 for by in cells.values() for s in SETTINGS if len(by.get(s, [])) < seeds)
    if short:
        return f"not yet: {short} cell settings have fewer than {seeds} finished runs"

    def merit(s):
        net = 0 if s == "off" else summary[s]["better"] - summary[s]["worse"]
        score = statistics.fmean(summary[s]["scores"]) if summary[s]["scores"] else 0.0
        return (net, score, -SETTINGS.index(s))

    best = max(SETTINGS, key=merit)
    net, score, _ = merit(best)
    return f"{best} (clearly better less clearly worse than off: {net}; mean normalized score {score:.3f})"


def render(result: dict) -> str:
    from tdterm.core.stats import bootstrap_ci

    def text(values):
        if not values:
            return "—"
        low, high = bootstrap_ci(values, "mean")
        return f"{statistics.fmean(values):.1f} [{low:.1f}, {high:.1f}] ({len(values)})"

    lines = ["| task | sign | handler | off | obs | both |", "| --- | --- | --- | --- | --- | --- |"]
    for key in sorted(result["cells"]):
        by, marks = result["cells"][key], result["verdicts"].get(key, {})
        shown = [text(by.get(s, [])) + {"better": " ▲", "worse": " ▼"}.get(marks.get(s, ""), "") for s in SETTINGS]
        lines.append(f"| {' | '.join(key)} | {' | '.join(shown)} |")
    lines += ["", "▲ / ▼: clearly better / worse than off (one-sided Welch, p < 0.05)", "",
              "| setting | cells compared | clearly better | clearly worse | mean normalized score (cells) "
              "| diverged runs | CPU |", "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for s in SETTINGS:
        row = result["summary"][s]
        score = f"{statistics.fmean(row['scores']):.3f} ({len(row['scores'])})" if row["scores"] else "—"
        compared = "—" if s == "off" else str(row["cells"])
        better, worse = ("—", "—") if s == "off" else (row["better"], row["worse"])
        lines.append(f"| {s} | {compared} | {better} | {worse} | {score} | {row['diverged']} | "
                     f"{', '.join(row['cpus']) or '—'} |")  # fmt: skip
    b = result["both_vs_obs"]

    def named(keys):
        return "".join(f"\n  - {' '.join(k)}" for k in keys)

    lines += ["", f"Reward scaling on top of observations (both against obs): clearly better in {len(b['better'])}, "
              f"clearly worse in {len(b['worse'])} of {b['cells']} cells",
              f"- better:{named(b['better'])}", f"- worse:{named(b['worse'])}",
              "", f"Default by the rule (benchmarks/normalization.py: choose): {result['choice']}"]  # fmt: skip
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    root = Path(__file__).resolve().parent.parent
    parser.add_argument("--off", type=Path, nargs="+",
                        help=f"databases with the off runs (default: the shipped tables as of commit {OFF_COMMIT}, "
                             "read from git: the last with PPO at generation 1 of the defaults)")  # fmt: skip
    here = root / "benchmarks" / "normalization"
    parser.add_argument("--on", type=Path, nargs="+", default=[here / "norm-table1.db", here / "norm-table2.db"])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        off = args.off or shipped_at(OFF_COMMIT, root, Path(tmp))
        rows = [r for r in read_runs(off) if r["setting"] == "off"] + read_runs(args.on)
        print(render(analyse(rows)))
    return 0


# The shipped tables' PPO runs were the off setting up to this commit; from the next, the shipped
# databases hold the chosen setting's runs (benchmarks/normalization/rebuild.py).
OFF_COMMIT = "a24f04a"
SHIPPED = ("experiments.db.example", "examples/table2-lite.db")


def shipped_at(commit: str, root: Path, into: Path) -> list[Path]:
    """The shipped lite tables' databases as they were at ``commit`` (``git show``)."""
    out = []
    for name in SHIPPED:
        path = into / Path(name).name
        with open(path, "wb") as f:
            subprocess.run(["git", "-C", str(root), "show", f"{commit}:{name}"], stdout=f, check=True)
        out.append(path)
    return out


if __name__ == "__main__":
    sys.exit(main())
