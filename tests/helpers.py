import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

# Commands a test runs in this process (Typer's CliRunner) unless it needs a process of its
# own: an environment or working folder of its own (env=, cwd=), or `train`, whose --json
# moves file descriptor 1. A process start costs about a second of imports; most tests run
# several commands.
SUBPROCESS_ONLY = {"train"}


def tdterm(*args, check=False, timeout=600, subprocess_=False, **kwargs):
    """Run ``tdterm ARGS``: a CompletedProcess-like object with returncode, stdout, stderr."""
    args = [str(a) for a in args]
    if subprocess_ or kwargs or (args and args[0] in SUBPROCESS_ONLY):
        proc = subprocess.run(
            [sys.executable, "-m", "tdterm_cli", *args], capture_output=True, text=True, timeout=timeout, **kwargs
        )
    else:
        proc = _in_process(args)
    if check and proc.returncode != 0:
        raise AssertionError(f"tdterm {' '.join(args)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


def _in_process(args):
    import traceback

    from typer.testing import CliRunner

    from tdterm.results.store.engine import Database
    from tdterm_cli.app import app

    opened = []
    init = Database.__init__

    def tracking(self, *a, **k):
        opened.append(self)
        init(self, *a, **k)

    Database.__init__ = tracking
    try:
        result = CliRunner().invoke(app, args, prog_name="tdterm")
    finally:
        Database.__init__ = init
        for store in opened:  # as a process exit would: SQLite checkpoints its WAL on the last close
            if hasattr(store, "engine"):
                store.dispose()
    stderr = result.stderr
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        stderr += "".join(traceback.format_exception(result.exception))  # as Python prints it
    return subprocess.CompletedProcess(["tdterm", *args], result.exit_code, result.stdout, stderr)


def spawn_tdterm(*args):
    return subprocess.Popen(
        [sys.executable, "-m", "tdterm_cli", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def status(db):
    return json.loads(tdterm("status", "--db", db, "--json", check=True).stdout)


def status_when_ready(db):
    """Status counts, or None while the database does not exist or has no schema yet."""
    proc = tdterm("status", "--db", db, "--json")
    return json.loads(proc.stdout) if proc.returncode == 0 else None


def counts_now(db):
    """Run counts by status, read straight from the SQLite file (milliseconds, where `tdterm
    status` takes a process start): None while the file or its schema is not there yet."""
    import sqlite3

    if not Path(db).exists():
        return None
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
    try:
        rows = dict(con.execute("select status, count(*) from runs group by status").fetchall())
    except sqlite3.OperationalError:
        return None
    finally:
        con.close()
    return {s: rows.get(s, 0) for s in ("pending", "running", "done", "failed")}


def wait_for(predicate, timeout=300, interval=0.2, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what}")


def results(db):
    """(key) -> (test_median, learning_curve, attempts, finished_at) of every run."""
    from tdterm.results.store import Store

    store = Store(str(db), must_exist=True)
    out = {}
    for run in store.runs():
        key = (run.algorithm, run.handler, run.task, run.reward_sign, run.seed, run.config_hash)
        out[key] = {
            "status": run.status,
            "test_median": run.test_median,
            "curve": run.learning_curve,
            "attempts": run.attempts,
            "finished_at": run.finished_at,
            "resumed_from": run.resumed_from_episode,
            "test_returns": run.test_returns,
            "diagnostics": run.diagnostics,
        }
    store.dispose()
    return out


def worker_pids(under):
    """The pids of tdterm worker processes whose spec file lies under the folder ``under`` (a
    test's tmp_path): a test sees its own workers only, not those of a test running beside it
    (``pytest -n 2``)."""
    roots = {str(Path(under).absolute()), str(Path(under).resolve())}
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if "tdterm.grids.execution.worker" in cmd and any(
            arg.startswith(root + os.sep) for arg in cmd for root in roots
        ):
            pids.append(int(entry.name))
    return pids


def kill(pid, sig=signal.SIGKILL):
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def built_once(tmp_path_factory, worker_id: str, name: str, build):
    """A folder that ``build(folder)`` fills, made once a test session: under xdist the first
    worker to need it builds it (the others wait) and each worker gets a copy of its own, so a
    test that must find it unchanged sees only its own worker's."""
    import shutil

    from filelock import FileLock

    mine = tmp_path_factory.mktemp(name)
    if worker_id == "master":
        build(mine)
        return mine
    shared = tmp_path_factory.getbasetemp().parent  # this session's, common to its workers
    built = shared / f"built-{name}"
    with FileLock(str(shared / f"built-{name}.lock")):
        if not (built / ".done").exists():
            shutil.rmtree(built, ignore_errors=True)
            built.mkdir()
            build(built)
            (built / ".done").write_text("")
    shutil.copytree(built, mine, dirs_exist_ok=True, ignore=shutil.ignore_patterns(".done"))
    return mine


def checkpointed(db):
    """``db`` with its WAL written into the file (a copy of the file alone is then whole)."""
    import sqlite3

    con = sqlite3.connect(db)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()
    return db
