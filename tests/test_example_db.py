"""The shipped databases: experiments.db.example (the table1-lite grid), examples/table2-lite.db
(the table2-lite grid), examples/quick.db (the quick preset) and examples/robot-sim.db (the
robot-sim preset), real grids made by tdterm,
readable on a fresh install and reproduced by today's code."""

import hashlib
import json
import re
import shutil
import sqlite3
from pathlib import Path

import pytest

from helpers import tdterm
from tdterm.core.task_table import tasks_of_table

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "experiments.db.example"
QUICK = ROOT / "examples" / "quick.db"
TABLE2 = ROOT / "examples" / "table2-lite.db"
ROBOT = ROOT / "examples" / "robot-sim.db"
SHIPPED = pytest.mark.parametrize("db", [EXAMPLE, TABLE2, QUICK], ids=["table1-lite", "table2-lite", "quick"])
ALL_SHIPPED = pytest.mark.parametrize(
    "db", [EXAMPLE, TABLE2, QUICK, ROBOT], ids=["table1-lite", "table2-lite", "quick", "robot-sim"]
)


@SHIPPED
def test_a_shipped_database_reports_its_table_and_stays_unchanged(db):
    assert db.exists(), f"{db.name} is part of the repository"
    table, column = ("2", "CartPole") if db == TABLE2 else ("1", "Pendulum")
    before = hashlib.sha256(db.read_bytes()).hexdigest()
    proc = tdterm("report", "--db", db, "--table", table, check=True)
    assert "PPO-based" in proc.stdout and column in proc.stdout
    md = tdterm("report", "--db", db, "--table", table, "--format", "markdown", check=True).stdout
    assert "| PPO-based | underest |" in md
    assert ("| SAC-based | zero |" in md) == (db != QUICK)  # the quick preset is PPO alone
    assert hashlib.sha256(db.read_bytes()).hexdigest() == before


@ALL_SHIPPED
def test_a_shipped_database_is_a_finished_traceable_grid(db):
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    statuses = dict(con.execute("select status, count(*) from runs group by status").fetchall())
    assert statuses.get("done", 0) >= 15 and set(statuses) == {"done"}
    assert con.execute("select count(*) from grids").fetchone()[0] >= 1
    missing = con.execute(
        "select count(*) from runs where code_version is null or hyperparameters is null "
        "or config is null or test_returns is null"
    ).fetchone()[0]
    assert missing == 0


@ALL_SHIPPED
def test_a_shipped_database_keeps_diagnostics_policies_and_provenance_for_every_run(db):
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    runs = con.execute("select count(*) from runs").fetchone()[0]
    counts = con.execute(
        "select count(diagnostics), count(provenance), count(handler_source), (select count(*) from policies) from runs"
    ).fetchone()
    assert counts == (runs, runs, runs, runs)


def test_the_robot_sim_database_reports_its_task_table_test_metrics_and_claims_unchanged():
    before = hashlib.sha256(ROBOT.read_bytes()).hexdigest()
    args = ("report", "--db", ROBOT, "--tasks", "swing-chain", "--test-metrics", "--claims", "--format", "markdown")
    md = tdterm(*args, check=True).stdout
    for handler in ("zero", "ignore", "underest"):
        assert f"| SAC-based | {handler} |" in md and f"| {handler} | 5 |" in md
    assert md.count("— holds") + md.count("— does not hold") == 3
    page = (ROOT / "docs" / "results" / "robot-sim.md").read_text()
    assert md.strip() in page, "docs/results/robot-sim.md shows what the shipped database reports"
    con = sqlite3.connect(f"file:{ROBOT}?mode=ro", uri=True)
    for (diagnostics,) in con.execute("select diagnostics from runs"):
        test = json.loads(diagnostics)["test"]
        assert set(test) == {"amplitude", "frequency", "synchrony", "survival"} and len(test["survival"]) == 100
    assert hashlib.sha256(ROBOT.read_bytes()).hexdigest() == before


@pytest.mark.parametrize(
    "db, table, signs",
    [(EXAMPLE, 1, {"positive", "negative"}), (TABLE2, 2, {"original"})],
    ids=["table1-lite", "table2-lite"],
)
def test_a_lite_database_is_every_cell_of_its_table_with_both_learners(db, table, signs):
    tasks = {t.name for t in tasks_of_table(table)}
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    cells = con.execute(
        "select algorithm, task, reward_sign, handler, count(*) from runs group by 1, 2, 3, 4"
    ).fetchall()
    assert len(cells) == 2 * len(tasks) * len(signs) * 3 and all(n >= 5 for *_, n in cells)
    assert {c[0] for c in cells} == {"ppo", "sac"}
    assert {c[1] for c in cells} == tasks and {c[2] for c in cells} == signs


@SHIPPED
def test_todays_code_reproduces_the_cheapest_run_of_a_shipped_database_where_its_provenance_allows(db, tmp_path):
    """tdterm verify re-runs a shipped database's cheapest run from its stored config: where
    this machine has the versions and CPU facts the run was made with, the same test median,
    test returns and learning curve, bit for bit (under a minute); elsewhere verify says 'not
    comparable bit for bit', naming each difference, and exits 3 -- never an unexplained DIFFERS."""
    from tdterm.core.provenance import bit_differences, provenance

    copy = tmp_path / "shipped.db"
    shutil.copy(db, copy)  # verify only reads; the copy keeps the shipped file untouched
    proc = tdterm("verify", "--db", copy, "--cheapest", "1")
    (run_id,) = re.findall(r"^run (\d+) ", proc.stdout, re.M)
    stored = sqlite3.connect(copy).execute("select provenance from runs where id = ?", (int(run_id),)).fetchone()[0]
    differences = bit_differences(json.loads(stored), provenance())
    assert "DIFFERS" not in proc.stdout, proc.stdout + proc.stderr
    if not differences:
        assert proc.returncode == 0 and ": match" in proc.stdout
    else:
        assert proc.returncode == 3 and ": not comparable bit for bit" in proc.stdout
        for line in differences:
            assert line in proc.stdout
