"""A database or spec from someone else (issue: nothing written outside its folders, no code
imported without consent): each test crafts what an attacker would and checks that tdterm
refuses it in one line, writing and importing nothing."""

import json
import os
import shutil
import sqlite3

import pytest

from helpers import tdterm

TINY_PPO = (
    'name = "tiny"\nalgorithms = ["ppo"]\nhandlers = ["zero", "underest"]\ntasks = ["pendulum-mujoco"]\n'
    'signs = ["negative"]\nseeds = [0]\nepisodes = 3\ntest_episodes = 1\n'
    "[ppo]\nhidden = 16\nn_steps = 32\nminibatch_size = 16\nepochs = 2\n"
)


@pytest.fixture(scope="module")
def tiny_db(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tiny")
    spec = folder / "tiny.toml"
    spec.write_text(TINY_PPO)
    db = folder / "tiny.db"
    tdterm("run", spec, "--db", db, "--workers", "1", check=True)
    con = sqlite3.connect(db)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()
    return db


def _copy(db, folder):
    target = folder / "copy.db"
    shutil.copy(db, target)
    return target


@pytest.mark.parametrize(
    "crafted, message",
    [("x/../../../../../../{outside}/victim", "is not a config hash (16 hex digits)"),
     ("0123456789abcdef", "is not its config's")],
    ids=["path", "mismatch"],
)  # fmt: skip
def test_a_crafted_config_hash_fails_its_run_and_names_no_file_outside_the_checkpoint_folder(
    tiny_db, tmp_path, crafted, message
):
    db = _copy(tiny_db, tmp_path)
    outside = tmp_path / "outside"
    outside.mkdir()
    con = sqlite3.connect(db)
    con.execute(
        "update runs set config_hash = ?, status = 'pending', test_median = null where id = 2",
        (crafted.format(outside=str(outside).lstrip("/")),),
    )
    con.commit()
    con.close()
    proc = tdterm("resume", "--db", db, "--workers", "1", "--checkpoint-every", "1", "--checkpoint-seconds", "0")
    assert proc.returncode == 1, proc.stderr
    assert message in proc.stderr and "not run:" in proc.stderr
    assert list(outside.iterdir()) == []
    status, error = sqlite3.connect(db).execute("select status, error_tail from runs where id = 2").fetchone()
    assert status == "failed" and message in error
    assert all(".." not in p.name for p in (tmp_path / "copy.db.checkpoints").iterdir())


def test_the_executor_builds_file_names_only_from_checked_identities(tmp_path):
    from tdterm.execution.local import LocalExecutor

    executor = LocalExecutor(tmp_path, 0)
    assert executor.paths(3, "0123456789abcdef")["checkpoint"] == tmp_path / "run-3-0123456789abcdef.pt"
    for run_id, digest in ((3, "../../etc/passwd"), (3, "0123456789ABCDEF"), ("3/..", "0123456789abcdef")):
        with pytest.raises(ValueError, match="not a run's identity"):
            executor.paths(run_id, digest)


@pytest.fixture
def planted(tiny_db, tmp_path):
    """A copy of the tiny database whose run 1 names a module ``evilmod``, and evilmod.py in
    the current folder, which would write a marker file if it were ever imported."""
    db = _copy(tiny_db, tmp_path)
    con = sqlite3.connect(db)
    config = json.loads(con.execute("select config from runs where id = 1").fetchone()[0])
    con.execute("update runs set config = ? where id = 1", (json.dumps({**config, "handler_modules": ["evilmod"]}),))
    con.commit()
    con.close()
    marker = tmp_path / "imported"
    (tmp_path / "evilmod.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    return db, marker


@pytest.mark.parametrize(
    "command", [["evaluate", "--run", "1"], ["verify", "--run", "1"], ["verify", "--cheapest", "2"]]
)
def test_a_module_a_database_names_is_not_imported_without_consent(planted, tmp_path, command):
    db, marker = planted
    proc = tdterm(*command, "--db", db, cwd=tmp_path)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "(evilmod)" in proc.stderr and "--allow-plugins evilmod" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not marker.exists()


def test_with_consent_a_module_is_still_never_imported_from_the_current_folder(planted, tmp_path):
    db, marker = planted
    proc = tdterm("evaluate", "--run", "1", "--db", db, "--allow-plugins", "evilmod", cwd=tmp_path)
    assert proc.returncode == 2 and "'evilmod'" in proc.stderr and "failed to import" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not marker.exists()


def test_resume_refuses_pending_runs_naming_modules_without_consent_before_training(planted, tmp_path):
    db, marker = planted
    con = sqlite3.connect(db)
    con.execute("update runs set status = 'pending', test_median = null where id = 1")
    con.commit()
    con.close()
    proc = tdterm("resume", "--db", db, "--workers", "1", cwd=tmp_path)
    assert proc.returncode == 2 and "--allow-plugins evilmod" in proc.stderr and not marker.exists()
    assert sqlite3.connect(db).execute("select status from runs where id = 1").fetchone() == ("pending",)
    env = {**os.environ, "PYTHONPATH": ""}
    proc = tdterm("resume", "--db", db, "--workers", "1", "--allow-plugins", "evilmod", cwd=tmp_path, env=env)
    assert not marker.exists()  # allowed, but not importable from the current folder: the run fails, says why
    assert "evilmod" in proc.stderr
