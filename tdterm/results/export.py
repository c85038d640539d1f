"""A database's runs as a table: one row per run (its record, lambda, truncation, every
hyperparameter in a column of its own, its grids and test returns), written as CSV (the csv
module: pandas would be most of `tdterm export`'s start-up) or parquet (pandas, nullable types)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import IO

from tdterm.results.store.queries import RECORD_COLUMNS

__all__ = ["INTEGER_COLUMNS", "export_rows", "write_csv", "write_parquet"]


# Export columns whose values are whole numbers or missing: nullable integers in parquet.
INTEGER_COLUMNS = ("seed", "episodes", "env_steps", "attempts", "episodes_budget", "max_steps", "test_episodes",
                   "diverged_episode")  # fmt: skip


def _nullable_dtype(series) -> str:
    """A column's type in parquet where some runs lack the field (a hyperparameter of the
    other algorithm): pandas' nullable Int64, Float64 or boolean, else what it holds."""
    values = [v for v in series if v is not None and v == v]
    if values and all(isinstance(v, bool) for v in values):
        return "boolean"
    if values and all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "Int64"
    if values and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return "Float64"
    return "object" if any(not isinstance(v, str) for v in values) else "string"


def export_rows(records: list) -> tuple[list[str], list[dict]]:
    """(columns, rows): every run's record, its lambda and truncation, each hyperparameter in
    a column of its own (empty where the run's algorithm has no such field), its grids and
    its test returns."""
    hyper = sorted({k for r in records for k in r["hyperparameters"]})
    columns = [c for c in RECORD_COLUMNS if c != "id"] + ["lam", "truncation"] + hyper + ["grids", "test_returns"]
    rows = []
    for r in records:
        row = {c: r.get(c) for c in RECORD_COLUMNS if c != "id"}
        row.update(lam=r["lam"], truncation=r["truncation"], grids=list(r["grids"]), test_returns=r["test_returns"])
        row.update({k: r["hyperparameters"].get(k) for k in hyper})
        rows.append(row)
    return columns, rows


def write_csv(stream: IO[str], columns: list[str], rows: list[dict]) -> None:
    """The rows as CSV, lists and tables as JSON text."""

    def text(value):
        if value is None:
            return ""
        return json.dumps(value) if isinstance(value, (list, dict)) else value

    writer = csv.writer(stream, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows([text(r[c]) for c in columns] for r in rows)


def write_parquet(path: Path, columns: list[str], rows: list[dict]) -> None:
    """The rows as parquet (ImportError without the 'parquet' extra): integer columns as
    nullable Int64, the others in the nullable type their values share."""
    import pandas as pd

    frame = pd.DataFrame(rows, columns=columns)
    for column in columns:
        if column in INTEGER_COLUMNS:
            frame[column] = frame[column].astype("Int64")
        elif column not in ("grids", "test_returns"):
            frame[column] = frame[column].astype(_nullable_dtype(frame[column]))
    frame.to_parquet(path, index=False)
