"""Scale-out: the Dask executor on a real LocalCluster, and PostgreSQL as the results database."""

import pytest

from helpers import kill, results, spawn_tdterm, status, status_when_ready, tdterm, wait_for, worker_pids

pytest.importorskip("distributed", reason="the 'dist' extra is not installed")


@pytest.fixture(scope="module")
def local_reference(smoke_db):
    return results(smoke_db)


def _medians(runs):
    return {k: (v["test_median"], v["curve"]) for k, v in runs.items()}


def test_smoke_grid_through_dask_matches_the_local_executor(local_reference, tmp_path):
    db = tmp_path / "dask.db"
    tdterm("run", "--preset", "smoke", "--db", db, "--executor", "dask", "--local-cluster", "2", check=True)
    assert status(db) == {"pending": 0, "running": 0, "done": 8, "failed": 0}
    assert _medians(results(db)) == _medians(local_reference)


def test_a_dask_worker_killed_mid_grid(local_reference, tmp_path):
    db = tmp_path / "dask-kill.db"
    driver = spawn_tdterm(
        "run", "--preset", "smoke", "--db", db, "--executor", "dask", "--local-cluster", "2", "--checkpoint-every", "2",
        "--checkpoint-seconds", "0",
    )  # fmt: skip
    pid = wait_for(lambda: worker_pids(tmp_path) and worker_pids(tmp_path)[0], what="a run on a Dask worker")
    with open(f"/proc/{pid}/stat") as f:
        dask_worker = int(f.read().split(")")[1].split()[1])  # the run's parent: the Dask worker
    kill(dask_worker)
    out, err = driver.communicate(timeout=600)
    assert driver.returncode == 0, err
    runs = results(db)
    assert len(runs) == 8 and all(r["status"] == "done" for r in runs.values())
    assert _medians(runs) == _medians(local_reference)


def test_dask_needs_a_scheduler_or_a_local_cluster(tmp_path):
    proc = tdterm("run", "--preset", "smoke", "--db", tmp_path / "x.db", "--executor", "dask")
    assert proc.returncode == 2 and "--scheduler" in proc.stderr and "Traceback" not in proc.stderr


# -- PostgreSQL -----------------------------------------------------------------------------


def _pg_results(url):
    from tdterm.results.store import Store

    store = Store(url, must_exist=True)
    out = {
        (r.algorithm, r.handler, r.task, r.reward_sign, r.seed, r.config_hash): (
            r.status,
            r.test_median,
            r.learning_curve,
            r.attempts,
        )
        for r in store.runs()
    }
    store.dispose()
    return out


def test_postgres_migrations(pg_url):
    assert "empty -> 0006" in tdterm("db", "upgrade", "--db", pg_url, check=True).stdout
    assert "already at 0006" in tdterm("db", "upgrade", "--db", pg_url, check=True).stdout
    assert ":***@" in tdterm("db", "upgrade", "--db", pg_url).stdout  # the password is never shown


def test_postgres_smoke_grid_resume_and_report(pg_url, local_reference, tmp_path):
    checkpoints = ("--checkpoint-dir", tmp_path / "ck")
    driver = spawn_tdterm("run", "--preset", "smoke", "--db", pg_url, "--workers", "2", *checkpoints)
    wait_for(lambda: (status_when_ready(pg_url) or {"done": 0})["done"] >= 2, what="two runs done on PostgreSQL")
    kill(driver.pid)
    driver.wait()
    wait_for(lambda: not worker_pids(tmp_path), timeout=30, what="workers to die with the driver")
    assert status(pg_url)["done"] < 8
    tdterm("resume", "--db", pg_url, "--workers", "2", *checkpoints, check=True)
    assert status(pg_url) == {"pending": 0, "running": 0, "done": 8, "failed": 0}
    runs = _pg_results(pg_url)
    assert {k: (v[1], v[2]) for k, v in runs.items()} == _medians(local_reference)
    md = tdterm("report", "--db", pg_url, "--table", "1", "--format", "markdown", check=True).stdout
    assert "| SAC-based | underest |" in md
    csv = tdterm("export", "--db", pg_url, check=True).stdout
    assert len(csv.splitlines()) == 9
