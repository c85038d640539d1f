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


def test_example_database_keeps_diagnostics_policies_and_provenance_for_every_run():
    con = sqlite3.connect(f"file:{EXAMPLE}?mode=ro", uri=True)
    runs = con.execute("select count(*) from runs").fetchone()[0]
    counts = con.execute(
        "select count(diagnostics), count(provenance), count(handler_source), (select count(*) from policies) from runs"
    ).fetchone()
    assert counts == (runs, runs, runs, runs)


def test_todays_code_reproduces_the_cheapest_run_of_the_example_database(tmp_path):
    """tdterm verify re-runs the example database's cheapest run from its stored config: the
    same test median, test returns and learning curve, bit for bit (about 30 s)."""
    import shutil

    copy = tmp_path / "example.db"
    shutil.copy(EXAMPLE, copy)  # verify only reads; the copy keeps the shipped file untouched
    proc = tdterm("verify", "--db", copy, "--cheapest", "1")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "match" in proc.stdout and "DIFFERS" not in proc.stdout
