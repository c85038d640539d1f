"""Nothing lost, nothing run that shouldn't be: each test is one item of the reliability audit
(issue 12), on real files, real processes and a real PostgreSQL server where CI starts one."""

import json
import math
import os
import shlex
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from helpers import counts_now, results, status, tdterm, wait_for, worker_pids
from tdterm.core.runs import RunConfig, run_key
from tdterm.grids.execution.driver import drive
from tdterm.grids.execution.local import LocalExecutor
from tdterm.grids.grid import spec_from_dict
from tdterm.results.store import Store
from tdterm.train.training import train

# A run's sealing as a driver gives it (tdterm.grids.execution.seal): its key and its claim.
SEALING = {"key": "ab" * 32, "attempt": "0" * 32}
SMALL_PPO = {"hidden": 16, "n_steps": 32, "minibatch_size": 16, "epochs": 2}
ONE_RUN = {
    "name": "one",
    "algorithms": ["ppo"],
    "handlers": ["zero"],
    "tasks": ["pendulum-mujoco"],
    "signs": ["negative"],
    "seeds": [0],
    "episodes": 4,
    "test_episodes": 2,
    "ppo": SMALL_PPO,
}


def _toml(data: dict) -> str:
    lines, tables = [], []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append(f"[{k}]\n" + "\n".join(f"{a} = {json.dumps(b)}" for a, b in v.items()))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n" + "\n".join(tables) + "\n"


def _spec_file(tmp_path, **changes) -> Path:
    path = tmp_path / "grid.toml"
    path.write_text(_toml({**ONE_RUN, **changes}))
    return path


def _db_with_grid(tmp_path, **changes):
    db = tmp_path / "g.db"
    tdterm("db", "upgrade", "--db", db, check=True)
    store = Store(str(db))
    store.add_grid(spec_from_dict({**ONE_RUN, **changes}), code_version="test")
    return db, store


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


# -- 1. a crafted checkpoint never runs ------------------------------------------------------


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(self.marker)}",))


def test_a_crafted_checkpoint_is_refused_and_its_payload_never_runs(tmp_path, capfd):
    config = RunConfig("ppo", "zero", "pendulum-mujoco", "negative", 0, 4, test_episodes=2, overrides=SMALL_PPO)
    marker = tmp_path / "payload-ran"
    path = tmp_path / "run.pt"
    torch.save({"config": config.to_dict(), "learner": _Payload(marker)}, path)
    reference = train(config)
    capfd.readouterr()
    result = train(config, checkpoint_path=path, checkpoint_every=1)
    err = capfd.readouterr().err
    assert not marker.exists()
    assert [line for line in err.splitlines() if "refused checkpoint" in line] == [err.strip()]
    assert (tmp_path / "run.pt.refused").exists()
    assert result.test_median == reference.test_median and result.learning_curve == reference.learning_curve


def test_a_crafted_checkpoint_in_a_grids_folder_never_runs(tmp_path):
    spec = _spec_file(tmp_path)
    db = tmp_path / "g.db"
    (config,) = spec_from_dict(ONE_RUN).runs()
    folder = tmp_path / "g.db.checkpoints"
    folder.mkdir()
    marker = tmp_path / "payload-ran"
    torch.save({"config": config.to_dict(), "learner": _Payload(marker)}, folder / f"run-1-{run_key(config)[5]}.pt")
    tdterm("run", spec, "--db", db, "--workers", "1", check=True)
    assert not marker.exists()
    (run,) = results(db).values()
    assert run["status"] == "done" and run["attempts"] == 1
    assert run["test_median"] == train(config).test_median


def test_every_checkpoint_tdterm_writes_loads_with_weights_only(tmp_path):
    for algo, overrides in (("ppo", SMALL_PPO), ("sac", {"hidden": 16, "batch_size": 16, "learning_starts": 20})):
        config = RunConfig(algo, "underest", "pendulum-mujoco", "negative", 0, 2, test_episodes=1, overrides=overrides)
        path = tmp_path / f"{algo}.pt"
        # Two episodes, a checkpoint after each but the last: the file holds episode 1.
        train(config, checkpoint_path=path, checkpoint_every=1)
        state = torch.load(path, weights_only=True)
        assert state["config"]["algorithm"] == algo and len(state["curve"]) == 1


# -- 2. passwords never printed ---------------------------------------------------------------

SECRET_URLS = [
    "postgresql+psycopg2://u:SECRETPW@127.0.0.1:1/x",  # driver not installed
    "postgresql+bogus://u:SECRETPW@127.0.0.1:1/x",  # unknown driver
    "postgresql+psycopg://u:SECRETPW@127.0.0.1:notaport/x",  # bad port: not even a URL to SQLAlchemy
    "postgresql+psycopg://u:SECRETPW@nohost.invalid:5432/x",  # bad host
    "postgresql+psycopg://u:SECRETPW@127.0.0.1:1/x",  # nothing listens
    "postgresql+psycopg://u@127.0.0.1:1/x?password=SECRETPW",  # the password in the query
    "postgresql+psycopg://u:SEC%40RETPW@127.0.0.1:1/x",  # percent-encoded
]


@pytest.mark.parametrize("url", SECRET_URLS)
@pytest.mark.parametrize("command", [["status"], ["report"], ["resume"], ["run", "--preset", "smoke"]])
def test_a_database_password_never_appears_on_screen(url, command):
    proc = tdterm(*command, "--db", url, timeout=120)
    assert proc.returncode == 2, proc.stderr
    shown = proc.stdout + proc.stderr
    assert "SECRETPW" not in shown and "SEC%40RETPW" not in shown and "SEC@RETPW" not in shown
    assert "Traceback" not in shown and len(proc.stderr.strip().splitlines()) == 1


def test_the_resume_hint_runs_as_printed_and_names_no_password():
    from tdterm_cli.grid_commands import _resume_hint

    url = "postgresql+psycopg://u:SECRETPW@127.0.0.1:5432/x?sslmode=disable&password=SECRETPW"
    hint = _resume_hint(Store(url))
    assert "SECRETPW" not in hint and "PGPASSWORD" in hint
    assert shlex.split(hint.split("  (")[0]) == [
        "tdterm",
        "resume",
        "--db",
        "postgresql+psycopg://u@127.0.0.1:5432/x?sslmode=disable",
    ]
    assert Store(url).display_url.count("***") == 2


# -- 3. a finished result is never lost --------------------------------------------------------


class _FailingCommit(Store):
    """A store whose first result commit fails, as on a full disk."""

    def finish(self, run_id, result):
        from sqlalchemy.exc import OperationalError

        raise OperationalError("UPDATE runs ...", {}, sqlite3.OperationalError("database or disk is full"))


class _Recording(LocalExecutor):
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.handles = []

    def submit(self, runs):
        handle = super().submit(runs)
        self.handles.append(handle)
        return handle


def test_a_failed_commit_loses_no_result_and_resume_does_not_retrain(tmp_path):
    db, _ = _db_with_grid(tmp_path)
    folder = tmp_path / "ck"
    from sqlalchemy.exc import OperationalError

    with pytest.raises(OperationalError):
        drive(_FailingCommit(str(db)), LocalExecutor(folder, 1), workers=1, poll_interval=0.05)
    (result_file,) = folder.glob("*.result.json")
    kept = json.loads(result_file.read_text())
    assert counts_now(db)["running"] == 1  # the row never heard of it
    executor = _Recording(folder, 1)
    summary = drive(Store(str(db)), executor, workers=1, stale_after=0.001, poll_interval=0.05)
    assert summary.completed == 1 and summary.recovered == [1]
    (handle,) = executor.handles
    assert handle.proc is None  # picked up from the file: no process trained it again
    (run,) = results(db).values()
    assert (
        run["status"] == "done" and run["test_median"] == kept["test_median"] and run["curve"] == kept["learning_curve"]
    )
    assert not result_file.exists() and not list(folder.glob("*.pt"))  # removed once committed


# -- 4. no run stranded in pending ------------------------------------------------------------


def test_a_driver_killed_on_the_last_attempt_does_not_strand_its_run(tmp_path):
    db, store = _db_with_grid(tmp_path)
    run = store.claim(host=__import__("socket").gethostname(), pid=_dead_pid(), max_attempts=1)
    assert run is not None and run.attempts == 1
    proc = tdterm("resume", "--db", db, "--max-attempts", "1")
    assert proc.returncode == 0, proc.stderr
    (r,) = results(db).values()
    assert r["status"] == "done" and r["attempts"] == 1  # the interrupted attempt was not counted


def test_runs_that_will_never_run_are_named_and_the_exit_is_non_zero(tmp_path):
    db, _ = _db_with_grid(tmp_path)
    con = sqlite3.connect(db)
    con.execute("update runs set attempts = 3")
    con.commit()
    con.close()
    proc = tdterm("resume", "--db", db, "--max-attempts", "3")
    assert proc.returncode == 1 and "1 pending runs will not run" in proc.stderr and "--max-attempts" in proc.stderr


# -- 5. a second writer does not kill a live driver -------------------------------------------


def test_a_writer_holding_the_lock_past_the_busy_timeout_does_not_kill_the_driver(tmp_path):
    db = tmp_path / "busy.db"
    spec = _spec_file(tmp_path, seeds=[0, 1, 2, 3], episodes=30)
    env = {**os.environ, "TDTERM_SQLITE_BUSY_MS": "300"}  # stands for the 30 s default
    driver = subprocess.Popen(
        [sys.executable, "-m", "tdterm_cli", "run", str(spec), "--db", str(db), "--workers", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    wait_for(lambda: (counts_now(db) or {}).get("running"), what="a running run")
    for _ in range(3):  # three times the lock for 10x the busy timeout, while runs finish
        con = sqlite3.connect(db, timeout=30, isolation_level=None)
        con.execute("BEGIN IMMEDIATE")
        time.sleep(3)
        con.execute("COMMIT")
        con.close()
        time.sleep(0.3)
    out, err = driver.communicate(timeout=300)
    assert driver.returncode == 0, err
    assert status(db) == {"pending": 0, "running": 0, "done": 4, "failed": 0}
    assert "is busy" in err


def test_a_large_grid_is_added_in_short_transactions_and_again_adds_nothing(tmp_path):
    from sqlalchemy import event

    import tdterm.results.store.queue as store_module

    db = tmp_path / "big.db"
    tdterm("db", "upgrade", "--db", db, check=True)
    store = Store(str(db))
    commits = []
    event.listen(store.write_engine, "commit", lambda conn: commits.append(time.monotonic()))
    spec = spec_from_dict({**ONE_RUN, "seeds": list(range(1200))})
    _, new = store.add_grid(spec, code_version="t")
    assert new == 1200 and len(commits) >= 1 + math.ceil(1200 / store_module.INSERT_CHUNK)
    _, again = store.add_grid(spec, code_version="t")
    assert again == 0 and counts_now(db)["pending"] == 1200


# -- 6. concurrency on both backends ----------------------------------------------------------


@pytest.fixture(params=["sqlite", "postgresql"])
def any_db(request, tmp_path):
    """A fresh, migrated database on SQLite or on the PostgreSQL server CI starts."""
    if request.param == "sqlite":
        url = str(tmp_path / "c.db")
    else:
        url = request.getfixturevalue("pg_url")
    Store(url).upgrade()
    return url


def test_two_drivers_adding_overlapping_grids_at_once(any_db):
    first = spec_from_dict({**ONE_RUN, "seeds": list(range(0, 600))})
    second = spec_from_dict({**ONE_RUN, "seeds": list(range(300, 900))})
    errors, news = [], []

    def add(spec):
        try:
            news.append(Store(any_db).add_grid(spec, code_version="t")[1])
        except Exception as exc:  # noqa: BLE001 - the test reports it
            errors.append(exc)

    threads = [threading.Thread(target=add, args=(s,)) for s in (first, second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert sum(news) == 900 and Store(any_db).counts()["pending"] == 900


def test_taking_back_a_stale_run_never_overwrites_a_concurrent_finish(any_db, monkeypatch):
    import tdterm.results.store.queue as store_module

    store = Store(any_db)
    store.add_grid(spec_from_dict(ONE_RUN), code_version="t")
    run = store.claim(host=__import__("socket").gethostname(), pid=_dead_pid(), max_attempts=3)
    result = {
        "code_version": "t",
        "test_median": 1.0,
        "test_returns": [1.0],
        "learning_curve": [1.0],
        "episodes": 1,
        "env_steps": 1,
        "train_seconds": 0.0,
    }

    def finished_meanwhile(pid):  # the live driver's result lands between the read and the write
        assert Store(any_db).finish(run.id, result)
        return False

    monkeypatch.setattr(store_module, "_pid_alive", finished_meanwhile)
    assert store.recover_stale(stale_after=300) == []
    assert store.counts()["done"] == 1


def test_a_driver_whose_claim_was_taken_back_cannot_fail_the_new_claim(any_db):
    store = Store(any_db)
    store.add_grid(spec_from_dict(ONE_RUN), code_version="t")
    host = __import__("socket").gethostname()
    old = store.claim(host=host, pid=os.getpid(), max_attempts=3)
    time.sleep(0.01)
    assert store.recover_stale(stale_after=0.001) == [old.id]
    new = store.claim(host=host, pid=os.getpid(), max_attempts=3)
    assert new.id == old.id and new.claim_token != old.claim_token
    assert store.fail(old.id, "stale driver's error", max_attempts=3, token=old.claim_token) == "running"
    assert store.fail(new.id, "real error", max_attempts=3, token=new.claim_token) == "pending"


@pytest.mark.parametrize(
    "change,message",
    [
        ({"seeds": [2**31]}, "each of 'seeds' must be an integer in [0, 2147483647]"),
        ({"seeds": [2**40]}, "each of 'seeds' must be an integer in [0, 2147483647]"),
        ({"name": "g" * 201}, "'name' must be at most 200 characters"),
    ],
)
def test_limits_that_postgresql_enforces_are_checked_up_front_on_both(any_db, tmp_path, change, message):
    spec = _spec_file(tmp_path, **change)
    proc = tdterm("run", spec, "--db", any_db)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert Store(any_db).counts() == {"pending": 0, "running": 0, "done": 0, "failed": 0}


def test_the_largest_seed_is_stored_on_both(any_db):
    store = Store(any_db)
    _, new = store.add_grid(spec_from_dict({**ONE_RUN, "seeds": [2**31 - 1], "name": "n" * 200}), code_version="t")
    assert new == 1 and store.runs()[0].seed == 2**31 - 1


# -- 7. Ctrl-C with Dask stops the remote training; two copies cannot clobber --------------------


def test_cancelling_a_dask_run_stops_its_subprocess(tmp_path):
    pytest.importorskip("distributed", reason="the 'dist' extra is not installed")
    from tdterm.grids.execution.dask import DaskExecutor

    (config,) = spec_from_dict({**ONE_RUN, "episodes": 100_000}).runs()
    executor = DaskExecutor(tmp_path / "ck", 0, local_cluster=1)
    try:
        handle = executor.submit([(1, "0123456789abcdef", config.to_dict(), SEALING)])
        wait_for(lambda: worker_pids(tmp_path), timeout=120, what="the run's subprocess")
        handle.cancel()
        wait_for(lambda: not worker_pids(tmp_path), timeout=30, what="the subprocess to stop")
    finally:
        executor.close()


def test_stopping_a_dask_run_checkpoints_it_and_ends_its_subprocess(tmp_path):
    pytest.importorskip("distributed", reason="the 'dist' extra is not installed")
    from tdterm.grids.execution.dask import DaskExecutor
    from tdterm.grids.execution.worker import EXIT_STOPPED

    (config,) = spec_from_dict({**ONE_RUN, "episodes": 100_000}).runs()
    executor = DaskExecutor(tmp_path / "ck", 5, local_cluster=1)
    try:
        handle = executor.submit([(1, "0123456789abcdef", config.to_dict(), SEALING)])
        # A scheduled checkpoint on disk: the run is training (its SIGTERM handler is set).
        wait_for(lambda: (tmp_path / "ck" / "run-1-0123456789abcdef.pt").exists(), timeout=120, what="a checkpoint")
        handle.stop()
        wait_for(lambda: handle.poll() or handle.done, timeout=60, what="the stopped run's outcome")
        assert not worker_pids(tmp_path)
        assert f"exit code {EXIT_STOPPED}" in handle.future.result()[0]["error"]
        assert torch.load(tmp_path / "ck" / "run-1-0123456789abcdef.pt", weights_only=True)["curve"]
    finally:
        executor.close()


class _Stuck:
    """A launch that never ends by itself: what stop() and cancel() did to it."""

    def __init__(self, runs):
        self.run_ids = [r[0] for r in runs]
        self.open, self.episodes, self.steps = set(self.run_ids), {r: 1 for r in self.run_ids}, {}
        self.calls = []

    @property
    def done(self):
        return "cancel" in self.calls

    def poll(self):
        return []

    def settle(self, run_id):
        pass

    def stop(self):
        self.calls.append("stop")

    def cancel(self):
        self.calls.append("cancel")


class _StuckExecutor:
    def __init__(self):
        self.handles = []

    def submit(self, runs):
        self.handles.append(_Stuck(runs))
        return self.handles[-1]

    def close(self):
        pass


@pytest.mark.parametrize("second_signal", [False, True])
def test_a_stop_waits_at_most_its_grace_and_a_second_signal_ends_it_at_once(tmp_path, second_signal):
    """A worker that never ends on the stop: cancelled after ``stop_grace``, or at once on a
    second SIGINT; its run goes back to pending either way."""
    from tdterm.grids.execution.driver import _Quiet

    db, store = _db_with_grid(tmp_path)

    class Reporter(_Quiet):
        sent = False

        def progress(self, run_id, episodes, steps=0):
            if not self.sent:  # once: progress goes on being reported while it stops
                self.sent = True
                os.kill(os.getpid(), signal.SIGINT)

        def stopping(self, grace):
            if second_signal:
                os.kill(os.getpid(), signal.SIGINT)

    executor = _StuckExecutor()
    grace = 60.0 if second_signal else 0.5
    started = time.monotonic()
    summary = drive(store, executor, workers=1, reporter=Reporter(), poll_interval=0.05, stop_grace=grace)
    took = time.monotonic() - started
    (handle,) = executor.handles
    assert handle.calls == ["stop", "cancel"] and summary.interrupted and summary.released == [1]
    assert (took < 10) if second_signal else (took >= 0.5)
    assert counts_now(db)["pending"] == 1


def test_two_copies_of_one_run_writing_the_same_files_both_give_its_result(tmp_path):
    (config,) = spec_from_dict({**ONE_RUN, "episodes": 40}).runs()
    executor = LocalExecutor(tmp_path / "ck", 1)
    handles = [executor.submit([(1, "0123456789abcdef", config.to_dict(), SEALING)]) for _ in range(2)]
    outcomes = []
    for handle in handles:
        while not handle.done:
            outcomes += handle.poll()
            time.sleep(0.05)
    reference = train(config)
    assert len(outcomes) == 2 and all(o.ok for _, o in outcomes), outcomes
    assert {o.result["test_median"] for _, o in outcomes} == {reference.test_median}


# -- 8. bad input: one line, exit 2, database unchanged ----------------------------------------


def _one_line_exit_2(proc, message):
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.fixture
def failed_db(tmp_path):
    """A database with one failed run (attempts left): what `resume` would retry."""
    db, store = _db_with_grid(tmp_path)
    run = store.claim(host="h", pid=1, max_attempts=3)
    store.fail(run.id, "boom", max_attempts=3, token=run.claim_token)
    con = sqlite3.connect(db)
    con.execute("update runs set status = 'failed'")
    con.commit()
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()
    return db


RUN_OPTIONS = [
    (["--executor", "bogus"], "unknown executor 'bogus'"),
    (["--executor", "dask"], "needs exactly one of --scheduler"),
    (["--executor", "dask", "--local-cluster", "0"], "--local-cluster must be at least 1"),
    (["--executor", "dask", "--scheduler", "tcp://127.0.0.1:1"], "cannot reach the Dask scheduler"),
    (["--stale-after", "nan"], "--stale-after must be a positive number"),
    (["--stale-after", "inf"], "--stale-after must be a positive number"),
    (["--stale-after", "-1"], "--stale-after must be a positive number"),
]


@pytest.mark.parametrize("args,message", RUN_OPTIONS)
@pytest.mark.parametrize("command", ["run", "resume"])
def test_bad_launch_options_change_nothing(failed_db, tmp_path, command, args, message):
    before = failed_db.read_bytes()
    extra = [_spec_file(tmp_path)] if command == "run" else []
    env = {**os.environ, "TDTERM_DASK_TIMEOUT": "3"}
    proc = tdterm(command, *extra, "--db", failed_db, *args, env=env)
    _one_line_exit_2(proc, message)
    assert failed_db.read_bytes() == before
    fresh = tmp_path / "fresh.db"
    if command == "run":
        tdterm("run", *extra, "--db", fresh, *args, env=env)
        assert not fresh.exists()


@pytest.mark.parametrize(
    "text,message",
    [
        (b'name = "caf\xe9"\n', "is not UTF-8 text"),
        (b"x = " + b"[" * 5000 + b"]" * 5000 + b"\n", "malformed TOML"),
        (None, "'name' must be a non-empty string"),
    ],
)
def test_bad_spec_files(tmp_path, text, message):
    spec = tmp_path / "s.toml"
    if text is None:
        spec.write_text(_toml({**ONE_RUN, "name": [1, 2]}))
    else:
        spec.write_bytes(text)
    _one_line_exit_2(tdterm("run", spec, "--db", tmp_path / "x.db"), message)
    assert not (tmp_path / "x.db").exists()


def test_a_checkpoint_folder_that_is_a_file_or_cannot_be_made(tmp_path):
    spec = _spec_file(tmp_path)
    db = tmp_path / "x.db"
    afile = tmp_path / "afile"
    afile.write_text("x")
    _one_line_exit_2(tdterm("run", spec, "--db", db, "--checkpoint-dir", afile), "is a file, not a folder")
    _one_line_exit_2(tdterm("run", spec, "--db", db, "--checkpoint-dir", afile / "sub"), "cannot write checkpoints")
    assert not db.exists()


def test_a_read_only_database_is_refused_before_any_write(tmp_path, monkeypatch):
    """(The tests run as root, who may write any file: os.access is what tdterm asks.)"""
    from tdterm.results.store import DatabaseError

    db, _ = _db_with_grid(tmp_path)
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) == str(db) and mode & os.W_OK else real(p, mode))
    with pytest.raises(DatabaseError, match="is read-only"):
        Store(str(db), writable=True)
    Store(str(db))  # reading is fine


@pytest.mark.parametrize(
    "db,message", [("", "--db is empty"), (":memory:", "in-memory database"), ("sqlite://", "in-memory database")]
)
@pytest.mark.parametrize("command", [["status"], ["run", "--preset", "smoke"], ["db", "upgrade"]])
def test_an_empty_or_in_memory_database_is_refused(db, message, command):
    _one_line_exit_2(tdterm(*command, "--db", db), message)


@pytest.mark.parametrize("command", [["export"], ["report"], ["plot"]])
def test_out_in_a_missing_folder_or_naming_a_folder(smoke_db, tmp_path, command):
    out = tmp_path / "missing" / "x.png"
    _one_line_exit_2(tdterm(*command, "--db", smoke_db, "--out", out), "does not exist")
    folder = tmp_path / "adir.png"
    folder.mkdir()
    _one_line_exit_2(tdterm(*command, "--db", smoke_db, "--out", folder), "is a folder")


@pytest.mark.parametrize("seed", ["-1", str(2**66)])
def test_train_seed_out_of_range(seed):
    _one_line_exit_2(
        tdterm("train", "--algo", "ppo", "--handler", "zero", "--task", "pendulum-mujoco", "--seed", seed),
        "seed must be an integer in [0, 2147483647]",
    )


@pytest.mark.parametrize("what", ["db", "spec"])
def test_a_fifo_never_hangs(tmp_path, what):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    if what == "db":
        proc = tdterm("status", "--db", fifo, timeout=60)
        _one_line_exit_2(proc, "is not a regular file")
    else:
        proc = tdterm("run", fifo, "--db", tmp_path / "x.db", timeout=60)
        _one_line_exit_2(proc, "is not a regular file")


def test_workers_are_capped_and_the_cap_is_said(tmp_path):
    proc = tdterm("run", _spec_file(tmp_path), "--db", tmp_path / "x.db", "--workers", "10000")
    assert proc.returncode == 0, proc.stderr
    assert f"--workers 10000 capped at {4 * os.cpu_count()}" in proc.stderr


# -- 9. every hyperparameter checked at spec time -----------------------------------------------


@pytest.mark.parametrize(
    "table,field,value,message",
    [
        ("ppo", "hidden", 1.5, "PPOConfig.hidden must be an integer in [1, inf), got 1.5"),
        ("ppo", "precision", "fp64", "PPOConfig.precision must be one of 'fp32', 'bf16', got 'fp64'"),
        ("ppo", "minibatch_size", 0, "PPOConfig.minibatch_size must be an integer in [1, inf), got 0"),
        ("ppo", "gamma", 1.0, "PPOConfig.gamma must be a finite number in (0.0, 1.0), got 1.0"),
        ("ppo", "epochs", -1, "PPOConfig.epochs must be an integer in [1, inf), got -1"),
        ("ppo", "lr", "nan", "PPOConfig.lr must be a finite number in (0.0, inf), got nan"),
        ("sac", "tau", 0.0, "SACConfig.tau must be a finite number in (0.0, 1.0], got 0.0"),
        ("sac", "value_bounds", 1, "value_bounds must be true or false"),
    ],
)
def test_a_bad_hyperparameter_is_refused_at_spec_time(smoke_db, tmp_path, table, field, value, message):
    spec = tmp_path / "hp.toml"
    data = {**ONE_RUN, "algorithms": [table], table: {field: value}}
    data.pop("ppo" if table == "sac" else "sac", None)
    spec.write_text(_toml(data))
    before = smoke_db.read_bytes()
    _one_line_exit_2(tdterm("run", spec, "--db", smoke_db), message)
    assert smoke_db.read_bytes() == before


def test_every_hyperparameter_has_a_checked_range_and_a_doc():
    import dataclasses

    from tdterm.core.algorithms import ALGORITHMS
    from tdterm.core.hyperparameters import Domain, check_config

    for cls in (a.config for a in ALGORITHMS.values()):
        for f in dataclasses.fields(cls):
            assert isinstance(f.metadata.get("domain"), Domain) and f.metadata.get("doc"), (cls, f.name)
        check_config(cls())  # every default within its own range


# -- 10. deterministic errors are not retried ---------------------------------------------------


def test_an_import_error_in_the_worker_fails_once_and_says_why(tmp_path):
    broken = tmp_path / "broken"
    (broken / "mujoco").mkdir(parents=True)
    (broken / "mujoco" / "__init__.py").write_text("raise ImportError('this mujoco is broken on purpose')\n")
    env = {**os.environ, "PYTHONPATH": str(broken)}
    db = tmp_path / "x.db"
    proc = tdterm("run", _spec_file(tmp_path), "--db", db, "--max-attempts", "3", env=env)
    assert proc.returncode == 1
    (run,) = results(db).values()
    assert run["status"] == "failed" and run["attempts"] == 1
    assert proc.stderr.count("not retried") == 1 and "mujoco is broken on purpose" in proc.stderr


# -- 11. the working folder cannot shadow the package ----------------------------------------


def test_run_from_a_folder_that_holds_a_tdterm_checkout(tmp_path):
    (tmp_path / "tdterm").mkdir()  # what `git clone .../tdterm` leaves in the parent folder
    (tmp_path / "tdterm" / "README.md").write_text("a checkout\n")
    spec = _spec_file(tmp_path)
    script = Path(sys.executable).with_name("tdterm")
    proc = subprocess.run(
        [str(script), "run", str(spec), "--db", "x.db"], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    assert status(tmp_path / "x.db")["done"] == 1


# -- 12. progress counts the binding budget, header counts stay true, nothing cut ----------------


class _FakeRun:
    id, algorithm, handler, task, reward_sign, seed = 123, "sac", "underest", "pendulum-mujoco", "negative", 11
    episodes_budget, max_steps, attempts = 100_000, 200_000, 2


class _FakeStore:
    def counts(self):
        return {"pending": 10, "running": 2, "done": 12, "failed": 0}


@pytest.mark.parametrize("width", [80, 120])
def test_grid_progress_counts_the_binding_budget_uncut(width, monkeypatch):
    from rich.console import Console

    import tdterm_cli.progress as progress

    console = Console(width=width, record=True, force_terminal=False)
    monkeypatch.setattr(progress, "err_console", console)
    with progress.GridReporter(_FakeStore()) as reporter:
        reporter.started(_FakeRun())
        reporter.progress(123, 1234, 74_100)  # episodes say 1%, steps 37%: the steps bind
        console.print(reporter.bars.get_renderable())
    text = console.export_text()
    assert "37%" in text and "1234/100k" in text and "74.1k/200k" in text and "attempt 2" in text
    assert "12/24" in text and "running 2" in text and "…" not in text


def test_the_grid_header_counts_a_run_as_running_once_it_is_launched(tmp_path):
    db, _ = _db_with_grid(tmp_path)
    seen = []

    from tdterm.grids.execution.driver import _Quiet

    class Reporter(_Quiet):  # only the counts matter here
        def counts(self, counts):
            seen.append(dict(counts))

    drive(Store(str(db)), LocalExecutor(tmp_path / "ck", 0), workers=1, reporter=Reporter(), poll_interval=0.05)
    assert any(c["running"] == 1 for c in seen) and seen[-1]["done"] == 1


# -- 13. the rich report at 80 columns ---------------------------------------------------------


def _full_table1(db):
    con = sqlite3.connect(db)
    for task in ["pendulum-mujoco", "pendulum-bullet", "reacher-mujoco", "reacher-bullet"]:
        for sign in ["positive", "negative"]:
            for handler, base in [("zero", 35.0), ("ignore", 1234.5), ("underest", 9339.6)]:
                for seed in range(3):
                    con.execute(
                        "insert into runs (algorithm, handler, task, reward_sign, seed, config_hash, episodes_budget,"
                        " max_steps, test_episodes, config, hyperparameters, status, attempts, test_median, "
                        "learning_curve) values ('sac', ?, ?, ?, ?, 'h', 2000, null, 100, '{}', '{}', 'done', 1, ?, "
                        "'[1.0]')",
                        (handler, task, sign, seed, base + seed * 0.1),
                    )
    con.commit()
    con.close()


@pytest.mark.parametrize("width", ["80", "120"])
def test_the_rich_report_never_cuts_a_number(tmp_path, width):
    db = tmp_path / "t.db"
    tdterm("db", "upgrade", "--db", db, check=True)
    _full_table1(db)
    out = tdterm("report", "--db", db, "--paper", env={**os.environ, "COLUMNS": width}, check=True).stdout
    assert "…" not in out and all(len(line) <= int(width) for line in out.splitlines())
    assert out.count("9339.7") == 8 and out.count("_35.1_") == 8  # every cell, the losers marked
    assert "Table I: mean of test medians" in out and "Table I: mean (SD) over seeds" in out


def test_the_rich_report_hides_columns_where_nothing_ran(smoke_db):
    out = tdterm("report", "--db", smoke_db, env={**os.environ, "COLUMNS": "80"}, check=True).stdout
    assert "Not shown, no runs: Pendulum Mujoco Positive" in out and "—" not in out.split("Not shown")[0]


def test_report_table_2_paper_shows_the_published_table_without_runs(smoke_db):
    out = tdterm(
        "report", "--db", smoke_db, "--table", "2", "--paper", env={**os.environ, "COLUMNS": "80"}, check=True
    ).stdout
    assert "paper _496.1_" in out and "holds no runs for Table II" in out


# -- 14. noise ----------------------------------------------------------------------------------


@pytest.mark.parametrize("task", ["reacher-bullet", "finger-spin"])
def test_train_prints_no_library_noise_and_a_summary(task):
    proc = tdterm(
        "train",
        "--algo",
        "sac",
        "--handler",
        "zero",
        "--task",
        task,
        "--episodes",
        "1",
        "--test-episodes",
        "3",
        "--set",
        "hidden=16",
        "--set",
        "learning_starts=20",
        "--set",
        "batch_size=16",
        env={k: v for k, v in os.environ.items() if k != "MUJOCO_GL"},
        check=True,
    )
    shown = proc.stdout + proc.stderr
    for noise in ("argv[0]=", "GLFWError", "DISPLAY", "pybullet build time"):
        assert noise not in shown
    assert "tdterm train" in proc.stdout and "quartiles" in proc.stdout and "(3 episodes)" in proc.stdout


def test_a_budget_too_small_to_update_is_warned_about():
    proc = tdterm(
        "train",
        "--algo",
        "ppo",
        "--handler",
        "zero",
        "--task",
        "pendulum-mujoco",
        "--episodes",
        "5",
        "--test-episodes",
        "1",
        check=True,
    )
    assert "before the 2048 its first update needs (n_steps)" in proc.stderr


def test_json_is_a_flag_in_the_help():
    out = tdterm("train", "--help", check=True).stdout
    assert "--json " in out and "<bool>" not in out


# -- 15. leftovers: temporary files are unique, cleaned and never follow a symlink ---------------


def test_temporary_files_never_follow_a_planted_symlink(tmp_path):
    from tdterm.core.files import atomic_write_text

    victim = tmp_path / "victim"
    victim.write_text("precious")
    target = tmp_path / "run-1.result.json"
    (tmp_path / "run-1.result.json.tmp").symlink_to(victim)  # the fixed name tdterm used to write
    atomic_write_text(target, "{}")
    assert victim.read_text() == "precious" and target.read_text() == "{}"
    assert [p.name for p in tmp_path.glob(".run-1*")] == []


def test_a_temporary_file_whose_writer_still_runs_is_never_taken_for_stale(tmp_path):
    """Two copies of one run write the same files: the one that starts must not remove the file
    the other is about to rename (it did, and the other copy failed with FileNotFoundError)."""
    import socket

    from tdterm.core.files import FOREIGN_STALE_SECONDS, remove_stale_temps

    target = tmp_path / "run-1.pt"
    host = socket.gethostname()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    try:
        mine = tmp_path / f".run-1.pt.w{os.getpid()}@{host}.abc_1.tmp"
        other = tmp_path / f".run-1.pt.w{sleeper.pid}@{host}.abc_2.tmp"
        dead = tmp_path / f".run-1.pt.w{gone.pid}@{host}.abc_3.tmp"
        remote = tmp_path / ".run-1.pt.w1@elsewhere.example.abc_4.tmp"
        remote_old = tmp_path / ".run-1.pt.w2@elsewhere.example.abc_5.tmp"
        for p in (mine, other, dead, remote, remote_old):
            p.write_bytes(b"half a checkpoint")
        old = time.time() - FOREIGN_STALE_SECONDS - 60
        os.utime(remote_old, (old, old))
        assert remove_stale_temps(target) == 2
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in (mine, other, remote))
    finally:
        sleeper.kill()
        sleeper.wait()


def test_stale_temporary_files_are_cleared_when_a_run_resumes(tmp_path):
    db, _ = _db_with_grid(tmp_path)
    folder = tmp_path / "ck"
    folder.mkdir()
    (config,) = spec_from_dict(ONE_RUN).runs()
    stem = f"run-1-{run_key(config)[5]}"
    stale = [folder / f".{stem}.pt.abc123.tmp", folder / f"{stem}.pt.tmp", folder / f".{stem}.result.json.x.tmp"]
    for p in stale:
        p.write_bytes(b"half a checkpoint")
    drive(Store(str(db)), LocalExecutor(folder, 1), workers=1, poll_interval=0.05)
    assert not any(p.exists() for p in stale)
    assert sorted(p.name for p in folder.iterdir()) == []
