"""The shipped experiments.db.example: a real grid made by tdterm, readable on a fresh install."""

import hashlib
import sqlite3
from pathlib import Path

from helpers import tdterm

EXAMPLE = Path(__file__).resolve().parent.parent / "experiments.db.example"


def test_example_database_reports_table_1_and_stays_unchanged():
    assert EXAMPLE.exists(), "experiments.db.example is part of the repository"
    before = hashlib.sha256(EXAMPLE.read_bytes()).hexdigest()
    proc = tdterm("report", "--db", EXAMPLE, "--table", "1", check=True)
    assert "PPO-based" in proc.stdout and "Pendulum" in proc.stdout
    md = tdterm("report", "--db", EXAMPLE, "--table", "1", "--format", "markdown", check=True).stdout
    assert "| PPO-based | underest |" in md
    assert hashlib.sha256(EXAMPLE.read_bytes()).hexdigest() == before


def test_example_database_is_a_finished_traceable_grid():
    con = sqlite3.connect(f"file:{EXAMPLE}?mode=ro", uri=True)
    statuses = dict(con.execute("select status, count(*) from runs group by status").fetchall())
    assert statuses.get("done", 0) >= 18 and set(statuses) == {"done"}
    assert con.execute("select count(*) from grids").fetchone()[0] >= 1
    missing = con.execute(
        "select count(*) from runs where code_version is null or hyperparameters is null "
        "or config is null or test_returns is null"
    ).fetchone()[0]
    assert missing == 0
