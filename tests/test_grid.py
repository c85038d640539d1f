"""The grid: presets, the database, launching, crashes and resume (each on a real SQLite file)."""

import json
import re
import signal
import sqlite3

import pytest

from helpers import counts_now, kill, results, spawn_tdterm, status, status_when_ready, tdterm, wait_for, worker_pids
from tdterm.core.machine import resolve_precision
from tdterm.grids.grid import PRESETS, SpecError, load_spec, preset, spec_from_dict


def test_smoke_preset_completes_every_run(smoke_db):
    assert status(smoke_db) == {"pending": 0, "running": 0, "done": 8, "failed": 0}
    con = sqlite3.connect(smoke_db)
    rows = con.execute(
        "select algorithm, handler, seed, test_median, test_returns, learning_curve, "
        "code_version, config, hyperparameters, episodes_budget, test_episodes, "
        "attempts from runs"
    ).fetchall()
    assert len(rows) == 8
    for _algo, handler, seed, median, returns, curve, version, config, hyper, budget, tests, attempts in rows:
        assert median is not None and len(json.loads(returns)) == tests == 3
        assert len(json.loads(curve)) == budget == 20
        assert version.startswith("0.1.0")
        assert json.loads(config)["seed"] == seed and json.loads(config)["handler"] == handler
        assert json.loads(hyper)["hidden"] == 16
        assert attempts == 1
    assert con.execute("select count(*) from grid_runs").fetchone()[0] == 8
    assert json.loads(con.execute("select spec from grids").fetchone()[0])["name"] == "smoke"
    assert con.execute("pragma journal_mode").fetchone()[0] == "wal"


def test_running_a_grid_again_runs_nothing_twice(smoke_db, fresh_copy):
    db = fresh_copy(smoke_db)
    before = results(db)
    proc = tdterm("run", "--preset", "smoke", "--db", db, "--workers", "2", check=True)
    assert "8 runs, 0 new" in proc.stderr
    assert results(db) == before


def test_driver_killed_then_resume_gives_the_uninterrupted_results(smoke_db, tmp_path):
    db = tmp_path / "killed.db"
    driver = spawn_tdterm("run", "--preset", "smoke", "--db", db, "--workers", "2", "--checkpoint-every", "2",
                          "--checkpoint-seconds", "0")  # fmt: skip
    # Polled in-process and killed at once: a `tdterm status` per poll took up to a second on
    # a loaded machine, long enough for the running runs to finish before the kill landed.
    wait_for(
        lambda: (lambda c: c is not None and c["done"] >= 2 and c["running"] >= 1)(counts_now(db)),
        interval=0.02,
        what="two runs done and one running",
    )
    kill(driver.pid)
    driver.wait()
    wait_for(lambda: not worker_pids(tmp_path), timeout=30, what="workers to die with the driver")
    before_resume = results(db)
    done_before = {k: v["finished_at"] for k, v in before_resume.items() if v["status"] == "done"}
    assert 2 <= len(done_before) < 8, "the kill must land mid-grid"
    assert any(v["status"] == "running" for v in before_resume.values())

    tdterm("resume", "--db", db, "--workers", "2", check=True)
    after = results(db)
    reference = results(smoke_db)
    assert status(db) == {"pending": 0, "running": 0, "done": 8, "failed": 0}
    assert set(after) == set(reference)
    for key, run in after.items():
        assert run["test_median"] == reference[key]["test_median"], key
        assert run["curve"] == reference[key]["curve"], key
        if key in done_before:  # done before the kill: never run again
            assert run["finished_at"] == done_before[key] and run["attempts"] == 1


def test_worker_killed_mid_run_resumes_from_its_checkpoint(tmp_path):
    spec = tmp_path / "one.toml"
    spec.write_text(
        'algorithms = ["ppo"]\nhandlers = ["underest"]\ntasks = ["pendulum-mujoco"]\n'
        'signs = ["negative"]\nseeds = [5]\nepisodes = 400\ntest_episodes = 3\n'
        "[ppo]\nhidden = 16\nn_steps = 64\nminibatch_size = 32\nepochs = 2\n"
    )
    db = tmp_path / "one.db"
    checkpoints = tmp_path / "ck"
    driver = spawn_tdterm(
        "run", spec, "--db", db, "--workers", "1", "--checkpoint-every", "50", "--checkpoint-seconds", "0",
        "--checkpoint-dir", checkpoints,
    )  # fmt: skip
    wait_for(lambda: list(checkpoints.glob("*.pt")), what="a checkpoint")
    (pid,) = wait_for(lambda: worker_pids(tmp_path), what="the worker")
    kill(pid)
    out, err = driver.communicate(timeout=600)
    assert driver.returncode == 0, err
    (run,) = results(db).values()
    assert run["status"] == "done" and run["attempts"] == 2
    assert run["resumed_from"] is not None and run["resumed_from"] % 50 == 0

    from tdterm.grids.grid import load_spec
    from tdterm.train.training import train

    whole = train(load_spec(spec).runs()[0])
    assert run["curve"] == whole.learning_curve and run["diagnostics"] == whole.diagnostics
    assert run["test_returns"] == whole.test_returns
    assert not list(checkpoints.glob("*.pt")), "a finished run's checkpoint is removed"


# Four small PPO runs: a grid for the tests about drivers and the database, not about learning.
PPO_GRID = (
    'algorithms = ["ppo"]\nhandlers = ["zero", "underest"]\ntasks = ["pendulum-mujoco"]\nsigns = ["negative"]\n'
    "seeds = [0, 1]\nepisodes = 150\ntest_episodes = 3\n[ppo]\nhidden = 16\nn_steps = 64\nminibatch_size = 32\n"
    "epochs = 2\n"
)


def test_status_while_run_writes_never_sees_a_locked_database(tmp_path):
    db = tmp_path / "busy.db"
    spec = tmp_path / "ppo.toml"
    spec.write_text(PPO_GRID)
    driver = spawn_tdterm("run", spec, "--db", db, "--workers", "2")
    wait_for(lambda: status_when_ready(db), what="the database and its schema")
    errors, reads = [], 0
    while driver.poll() is None:
        proc = tdterm("status", "--db", db, "--json")
        if proc.returncode != 0 or "locked" in proc.stderr:
            errors.append(proc.stderr)
        else:
            assert set(json.loads(proc.stdout)) == {"pending", "running", "done", "failed"}
            reads += 1
    assert driver.returncode == 0
    assert not errors, errors[0]
    assert reads >= 3


def test_two_drivers_never_run_the_same_grid_point(tmp_path):
    db = tmp_path / "two.db"
    tdterm("db", "upgrade", "--db", db, check=True)
    spec = tmp_path / "ppo.toml"
    spec.write_text(PPO_GRID.replace("episodes = 150", "episodes = 20"))
    a = spawn_tdterm("run", spec, "--db", db, "--workers", "1")
    b = spawn_tdterm("run", spec, "--db", db, "--workers", "1")
    assert a.wait(timeout=600) == 0 and b.wait(timeout=600) == 0
    runs = results(db)
    assert len(runs) == 4
    assert all(r["status"] == "done" and r["attempts"] == 1 for r in runs.values())


def test_ctrl_c_sends_running_runs_back_to_pending(tmp_path):
    db = tmp_path / "int.db"
    driver = spawn_tdterm("run", "--preset", "smoke", "--db", db, "--workers", "2")
    wait_for(lambda: (status_when_ready(db) or {"running": 0})["running"] >= 1, what="a running run")
    driver.send_signal(signal.SIGINT)
    out, err = driver.communicate(timeout=60)
    assert driver.returncode == 130
    assert "stopping: each running run saves its checkpoint at its next episode end" in err
    assert "went back to pending" in err
    counts = status(db)
    assert counts["running"] == 0 and counts["pending"] >= 1
    con = sqlite3.connect(db)
    assert con.execute("select max(attempts) from runs where status = 'pending'").fetchone()[0] == 0
    tdterm("resume", "--db", db, check=True)
    assert status(db)["done"] == 8


def test_ctrl_c_saves_each_running_run_at_its_episode_end_and_resume_continues_it_unbroken(tmp_path):
    """Two SAC runs stacked in one worker, no scheduled checkpoint (checkpoint_every 0): the
    stop's own checkpoints are all there is, and the runs continue from them to the unbroken
    numbers. The driver's signal handler gets SIGINT once both runs are 10 episodes in."""
    import os

    from tdterm.grids.execution.driver import _Quiet, drive
    from tdterm.grids.execution.local import LocalExecutor
    from tdterm.results.store import Store
    from tdterm.train.training import train_group

    spec = spec_from_dict(
        {"algorithms": ["sac"], "handlers": ["underest"], "tasks": ["pendulum-mujoco"], "signs": ["negative"],
         "seeds": [0, 1], "episodes": 100, "test_episodes": 3,
         "sac": {"hidden": 16, "batch_size": 16, "learning_starts": 30}}
    )  # fmt: skip
    db = tmp_path / "pair.db"
    tdterm("db", "upgrade", "--db", db, check=True)
    store = Store(str(db))
    store.add_grid(spec, code_version="test")

    class Reporter(_Quiet):
        def __init__(self):
            self.episodes, self.grace, self.sent = {}, None, False

        def progress(self, run_id, episodes, steps=0):
            self.episodes[run_id] = episodes
            if len(self.episodes) == 2 and min(self.episodes.values()) >= 10 and not self.sent:
                self.sent = True  # once: a second SIGINT means "stop at once"
                os.kill(os.getpid(), signal.SIGINT)

        def stopping(self, grace):
            self.grace = grace

    reporter, checkpoints = Reporter(), tmp_path / "ck"
    executor = LocalExecutor(checkpoints, 0)
    summary = drive(store, executor, workers=1, stack=2, reporter=reporter, poll_interval=0.05)
    assert summary.interrupted and reporter.grace == 120.0 and sorted(summary.released) == [1, 2]
    assert counts_now(db)["pending"] == 2
    assert len(list(checkpoints.glob("*.pt"))) == 2
    drive(store, LocalExecutor(checkpoints, 0), workers=1, stack=2, poll_interval=0.05)
    stored = results(db)
    configs = spec.runs()
    for config, whole in zip(configs, train_group(configs)):
        (run,) = [r for key, r in stored.items() if key[4] == config.seed]
        assert run["status"] == "done" and run["attempts"] == 1
        assert run["resumed_from"] is not None and 10 <= run["resumed_from"] < 100
        assert run["curve"] == whole.learning_curve and run["test_returns"] == whole.test_returns
    store.dispose()


def test_export_csv_and_parquet(smoke_db, tmp_path):
    import pandas as pd

    csv = tdterm("export", "--db", smoke_db, "--format", "csv", check=True).stdout.splitlines()
    assert csv[0].startswith(
        "algorithm,handler,task,reward_sign,seed,status,test_median,episodes,env_steps,train_seconds"
    )
    assert len(csv) == 9
    out = tmp_path / "runs.parquet"
    tdterm("export", "--db", smoke_db, "--format", "parquet", "--out", out, check=True)
    frame = pd.read_parquet(out)
    assert len(frame) == 8 and (frame.status == "done").all() and frame.test_median.notna().all()


def test_db_upgrade_on_an_empty_file_and_again(tmp_path):
    db = tmp_path / "empty.db"
    db.touch()
    first = tdterm("db", "upgrade", "--db", db, check=True)
    assert "empty -> 0006" in first.stdout
    again = tdterm("db", "upgrade", "--db", db, check=True)
    assert "already at 0006" in again.stdout
    assert status(db) == {"pending": 0, "running": 0, "done": 0, "failed": 0}


def test_list_presets_shows_runs_and_core_hours():
    out = tdterm("run", "--list-presets", check=True).stdout
    for name in PRESETS:
        assert name in out
    assert "576" in out and "288" in out  # paper-table1 / paper-table2 run counts


def test_presets_follow_the_papers_protocol():
    for name in ("paper-table1", "paper-table2"):
        g = preset(name)
        assert (g.episodes, len(g.seeds), g.test_episodes, g.truncation) == (2000, 12, 100, "terminal")
        # SAC's precision is 'auto', resolved by this CPU when the grid is read: bf16 where bf16 is fast.
        assert PRESETS[name]["sac"]["precision"] == "auto"
        assert g.overrides("sac")["precision"] == resolve_precision("auto")
    assert len(preset("smoke").runs()) >= 8
    quick = preset("quick")
    assert "negative" in quick.signs and {"zero", "underest"} <= set(quick.handlers)


def test_lite_presets_cover_every_cell_of_the_papers_tables_within_four_hours():
    from tdterm.core.handlers import PAPER_HANDLERS
    from tdterm.core.task_table import tasks_of_table

    for name, table, signs in (("table1-lite", 1, {"positive", "negative"}), ("table2-lite", 2, {"original"})):
        tasks = [t.name for t in tasks_of_table(table)]
        # As on the AMX Xeon whose rates the shipped table holds: SAC resolves to bf16 there.
        g = spec_from_dict({**PRESETS[name], "sac": {"precision": "bf16"}})
        assert set(g.algorithms) == {"ppo", "sac"} and set(g.tasks) == set(tasks) and set(g.signs) == signs
        assert set(g.handlers) == set(PAPER_HANDLERS) and len(g.seeds) >= 5
        assert (g.test_episodes, g.truncation) == (100, "terminal")
        for run in g.runs():
            # Budgets in env steps: the step budget binds, not the episodes.
            floor = 300_000 if run.algorithm == "ppo" else 50_000
            assert run.max_steps >= floor and run.episodes * 1000 > run.max_steps
            if run.algorithm == "sac":
                assert run.overrides["precision"] == "bf16"
        core, wall = g.core_hours(workers=2)
        assert wall <= 4.0 and core > wall  # the estimate at the shipped table's rates


def test_the_estimate_uses_each_tasks_measured_rates():
    from tdterm.core.runs import RunConfig
    from tdterm.grids.estimate import rates, run_seconds

    measured = rates()["tasks"]
    assert set(measured) >= {"pendulum-mujoco", "reacher-bullet", "walker-walk", "cartpole-sparse"}
    ppo = RunConfig("ppo", "zero", "walker-walk", "original", 0, 10**6, 300_000, 100)
    r = measured["walker-walk"]["ppo"]
    assert run_seconds(ppo) == pytest.approx(300_000 / r["train_steps_per_s"] + 100 * r["test_s_per_episode"])
    sac = RunConfig("sac", "zero", "pendulum-mujoco", "negative", 0, 10**6, 50_000, 100,
                    overrides={"precision": "bf16"})  # fmt: skip
    fp32 = RunConfig("sac", "zero", "pendulum-mujoco", "negative", 0, 10**6, 50_000, 100)
    assert run_seconds(sac, stack=8) < run_seconds(fp32)  # stacked bf16 is the fast path


def test_precision_option_sets_every_learner_and_is_checked(tmp_path):
    g = preset("smoke").with_precision("bf16")
    assert {r.overrides["precision"] for r in g.runs()} == {"bf16"}
    with pytest.raises(SpecError, match="unknown precision 'fp16'"):
        preset("smoke").with_precision("fp16")
    proc = tdterm("run", "--preset", "smoke", "--db", tmp_path / "x.db", "--precision", "fp16")
    assert proc.returncode == 2 and "unknown precision 'fp16'" in proc.stderr
    assert not (tmp_path / "x.db").exists()


BAD_SPECS = [
    ('algorithms = ["dqn"]', "unknown algorithm 'dqn'"),
    ('handlers = ["half"]', "unknown handler 'half'"),
    ('tasks = ["moon"]', "unknown task 'moon'"),
    ('signs = ["sideways"]', "offers the signs"),
    ('tasks = ["cheetah-run"]', "offers the signs original, not 'positive'"),
    ("episodes = -5", "'episodes' must be a positive integer"),
    ("test_episodes = 0", "'test_episodes' must be a positive integer"),
    ("colour = 3", "unknown key 'colour'"),
    ("[sac]\nhiden = 3", "[sac]: unknown SACConfig field 'hiden'"),
    ("lam = 2.0", "'lam' must lie in [0, 1]"),
    ("episodes = [", "malformed TOML"),
]


def _spec_text(change):
    base = {
        "algorithms": '["ppo"]',
        "handlers": '["zero"]',
        "tasks": '["pendulum-mujoco"]',
        "signs": '["positive"]',
        "seeds": "[0]",
        "episodes": "2",
        "test_episodes": "1",
    }
    key = change.split("=")[0].strip()
    lines = [f"{k} = {v}" for k, v in base.items() if k != key]
    return "\n".join(lines) + "\n" + change + "\n"


@pytest.mark.parametrize("change,message", BAD_SPECS)
def test_bad_spec_is_exit_2_and_leaves_the_database_unchanged(smoke_db, tmp_path, change, message):
    spec = tmp_path / "bad.toml"
    spec.write_text(_spec_text(change))
    before = smoke_db.read_bytes()
    proc = tdterm("run", spec, "--db", smoke_db)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert smoke_db.read_bytes() == before


@pytest.mark.parametrize(
    "args,message",
    [
        (["--preset", "huge"], "unknown preset 'huge'"),
        (["--preset", "smoke", "--workers", "0"], "--workers must be at least 1"),
        (["--preset", "smoke", "--max-attempts", "0"], "--max-attempts must be at least 1"),
    ],
)
def test_bad_run_options_are_exit_2(smoke_db, args, message):
    before = smoke_db.read_bytes()
    proc = tdterm("run", *args, "--db", smoke_db)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert smoke_db.read_bytes() == before


@pytest.mark.parametrize(
    "command", [["run", "--preset", "smoke"], ["resume"], ["status"], ["export"], ["db", "upgrade"]]
)
def test_a_file_that_is_not_a_database(tmp_path, command):
    junk = tmp_path / "notes.db"
    junk.write_text("these are my notes, not a database\n" * 20)
    before = junk.read_bytes()
    proc = tdterm(*command, "--db", junk)
    assert proc.returncode == 2 and "is not an SQLite database" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert junk.read_bytes() == before


@pytest.mark.parametrize("command", [["run", "--preset", "smoke"], ["resume"], ["status"], ["db", "upgrade"]])
def test_a_schema_newer_than_the_code(tmp_path, command):
    db = tmp_path / "future.db"
    tdterm("db", "upgrade", "--db", db, check=True)
    con = sqlite3.connect(db)
    con.execute("update alembic_version set version_num = '9999'")
    con.commit()
    con.close()
    before = db.read_bytes()
    proc = tdterm(*command, "--db", db)
    assert proc.returncode == 2 and "newer than this tdterm" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert db.read_bytes() == before


def test_status_of_a_missing_database(tmp_path):
    proc = tdterm("status", "--db", tmp_path / "nothing.db")
    assert proc.returncode == 2 and "no database at" in proc.stderr
    assert not (tmp_path / "nothing.db").exists()


def test_spec_library_api(tmp_path):
    spec = tmp_path / "g.toml"
    spec.write_text(_spec_text("seeds = [0, 1, 2]"))
    g = load_spec(spec)
    assert len(g.runs()) == 3 and g.name == "g"
    with pytest.raises(SpecError, match="missing key 'seeds'"):
        spec_from_dict(
            {
                "algorithms": ["ppo"],
                "handlers": ["zero"],
                "tasks": ["pendulum-mujoco"],
                "signs": ["positive"],
                "episodes": 1,
            }
        )


def test_a_sweep_spec_expands_to_the_product_of_its_axes():
    spec = spec_from_dict(
        {"algorithms": ["ppo", "sac"], "handlers": ["zero", "underest"], "tasks": ["pendulum-mujoco"],
         "signs": ["negative"], "seeds": [0, 1], "episodes": 3, "lam": [0.0, 0.5, 1.0],
         "truncation": ["terminal", "bootstrap"], "sac": {"hidden": [16, 32], "batch_size": 16}}
    )  # fmt: skip
    runs = spec.runs()
    # seeds x handlers x lam x truncation, times 1 PPO setting and 2 SAC widths
    assert len(runs) == 2 * 2 * 3 * 2 * (1 + 2)
    keys = {(r.algorithm, r.handler, r.seed, r.lam, r.truncation, r.overrides.get("hidden")) for r in runs}
    assert len(keys) == len(runs)
    assert {r.overrides.get("hidden") for r in runs if r.algorithm == "sac"} == {16, 32}
    assert all(r.overrides == {} for r in runs if r.algorithm == "ppo")
    assert all(r.overrides["batch_size"] == 16 for r in runs if r.algorithm == "sac")
    assert spec.sweeps() == {"lam": [0.0, 0.5, 1.0], "truncation": ["terminal", "bootstrap"], "sac.hidden": [16, 32]}
    from tdterm.core.runs import run_key

    assert len({run_key(r) for r in runs}) == len(runs)  # every combination its own configuration
    # Without sweeps, the order of a grid's runs is what it always was.
    plain = preset("quick").runs()
    assert [(r.seed, r.sign, r.handler) for r in plain[:4]] == [
        (0, "positive", "zero"), (0, "positive", "ignore"), (0, "positive", "underest"), (0, "negative", "zero")
    ]  # fmt: skip


@pytest.mark.parametrize(
    "change,message",
    [({"lam": [0.5, 0.5]}, "lists a value twice"), ({"lam": [0.5, 2.0]}, "'lam' must lie in [0, 1]"),
     ({"lam": []}, "lists no values"), ({"truncation": ["terminal", "never"]}, "unknown truncation 'never'"),
     ({"sac": {"hidden": [16, -1]}}, "SACConfig.hidden must be"), ({"sac": {"hidden": []}}, "lists no values")],
)  # fmt: skip
def test_bad_sweep_values_are_refused(change, message):
    base = {"algorithms": ["sac"], "handlers": ["zero"], "tasks": ["pendulum-mujoco"], "signs": ["negative"],
            "seeds": [0], "episodes": 3}  # fmt: skip
    with pytest.raises(SpecError, match=re.escape(message)):
        spec_from_dict({**base, **change})


def test_verify_reexecutes_stored_runs_and_names_a_difference(smoke_db, fresh_copy):
    proc = tdterm("verify", "--db", smoke_db, "--cheapest", "2", check=True)
    assert proc.stdout.count(": match") == 2 and "2 of 2 runs match bit for bit" in proc.stderr
    db = fresh_copy(smoke_db)
    con = sqlite3.connect(db)
    run_id = con.execute("select id from runs where algorithm = 'ppo' order by id limit 1").fetchone()[0]
    con.execute("update runs set test_median = test_median + 1 where id = ?", (run_id,))
    con.commit()
    con.close()
    proc = tdterm("verify", "--db", db, "--run", run_id)
    assert proc.returncode == 1 and "DIFFERS" in proc.stdout and "test median" in proc.stdout
    for args, message in ((["--run", 999], "no finished run with id 999"), ([], "give one of"),
                          (["--cheapest", 0], "at least 1")):  # fmt: skip
        bad = tdterm("verify", "--db", db, *args)
        assert bad.returncode == 2 and message in bad.stderr


def test_verify_reruns_a_stacked_seed_with_its_group(tmp_path):
    spec = tmp_path / "stack.toml"
    spec.write_text(
        'name = "stack"\nalgorithms = ["sac"]\nhandlers = ["underest"]\ntasks = ["pendulum-mujoco"]\n'
        'signs = ["negative"]\nseeds = [3, 4]\nepisodes = 4\ntest_episodes = 1\n'
        "[sac]\nhidden = 16\nbatch_size = 16\nlearning_starts = 20\n"
    )
    db = tmp_path / "stack.db"
    tdterm("run", spec, "--db", db, "--seed-batch", "2", "--workers", "1", check=True)
    groups = sqlite3.connect(db).execute("select seed_group from runs").fetchall()
    assert all(json.loads(g) == [3, 4] for (g,) in groups)
    proc = tdterm("verify", "--db", db, "--run", "2", check=True)
    assert "match" in proc.stdout


def test_budgets_per_algorithm_and_task():
    spec = spec_from_dict(
        {"algorithms": ["ppo", "sac"], "handlers": ["zero"], "tasks": ["pendulum-mujoco", "reacher-mujoco"],
         "signs": ["negative"], "seeds": [0], "episodes": 100, "max_steps": 300_000,
         "budget": {"sac": {"max_steps": 50_000}, "sac.reacher-mujoco": {"max_steps": 20_000, "test_episodes": 10},
                    "reacher-mujoco": {"episodes": 50}}}
    )  # fmt: skip
    got = {(r.algorithm, r.task): (r.episodes, r.max_steps, r.test_episodes) for r in spec.runs()}
    assert got == {
        ("ppo", "pendulum-mujoco"): (100, 300_000, 100),
        ("ppo", "reacher-mujoco"): (50, 300_000, 100),
        ("sac", "pendulum-mujoco"): (100, 50_000, 100),
        ("sac", "reacher-mujoco"): (50, 20_000, 10),
    }
    assert spec.to_dict()["budget"]["sac"] == {"max_steps": 50_000}
    assert "budget" not in preset("quick").to_dict()  # specs without budgets are stored as before


@pytest.mark.parametrize(
    "budget,message",
    [({"td3": {"max_steps": 5}}, "not an algorithm, task or 'algorithm.task' of this grid"),
     ({"sac": {"steps": 5}}, "may set episodes, max_steps, test_episodes"),
     ({"sac": {"max_steps": 0}}, "'max_steps' must be a positive integer"),
     ({"sac.pendulum-mujoco": {"episodes": 1.5}}, "'episodes' must be a positive integer")],
)  # fmt: skip
def test_bad_budgets_are_refused(budget, message):
    base = {"algorithms": ["sac"], "handlers": ["zero"], "tasks": ["pendulum-mujoco"], "signs": ["negative"],
            "seeds": [0], "episodes": 3}  # fmt: skip
    with pytest.raises(SpecError, match=re.escape(message)):
        spec_from_dict({**base, "budget": budget})


def test_status_estimates_the_time_left_of_the_runs_not_done(tmp_path):
    from tdterm.grids.estimate import grid_seconds, process_share
    from tdterm.results.store import Store

    db = tmp_path / "left.db"
    store = Store(str(db))
    store.upgrade()
    spec = preset("table1-lite")
    store.add_grid(spec, code_version="t")
    store.dispose()
    out = tdterm("status", "--db", db, "--workers", "2", check=True).stdout
    core, wall = grid_seconds(spec.runs(), 2, 8, share=process_share(2, None))  # SAC stacks of 8 for 2 workers
    assert f"left: 240 runs (running ones counted whole), ≈ {core / 3600:.1f} core-hours" in " ".join(out.split())
    assert f"≈ {wall / 3600:.1f} h of wall time with 2 workers" in " ".join(out.split())
    one = " ".join(tdterm("status", "--db", db, "--workers", "1", check=True).stdout.split())
    assert "with 1 worker (the shipped rates, measured on" in one


def test_the_estimate_of_the_runs_left_uses_the_times_this_databases_runs_took_on_this_cpu(smoke_db, fresh_copy):
    """A resumed grid is estimated from what its own finished runs took on this CPU (wall time
    from claim to result, a stack's over its members) before any calibrated or shipped rate;
    runs timed on another CPU, or resumed from a checkpoint, say nothing of this one."""
    from tdterm.grids.estimate import grid_seconds, observed_count, observed_key

    db = fresh_copy(smoke_db)
    con = sqlite3.connect(db)
    con.execute("update runs set status = 'pending' where seed = 1 and handler = 'zero'")  # one PPO, one SAC
    walls = {"ppo": 100, "sac": 400}
    for algorithm, wall in walls.items():
        con.execute("update runs set started_at = '2026-01-01 00:00:00', finished_at = datetime('2026-01-01 00:00:00', "
                    "?) where algorithm = ? and status = 'done'", (f"+{wall} seconds", algorithm))  # fmt: skip
    # Ignored: a SAC run timed on another CPU, a PPO run resumed from a checkpoint (each 100x slower).
    con.execute("update runs set provenance = json_set(provenance, '$.cpu', 'Another CPU'), finished_at = "
                "datetime(started_at, '+40000 seconds') where id = (select min(id) from runs where algorithm = 'sac' "
                "and status = 'done')")  # fmt: skip
    con.execute("update runs set resumed_from_episode = 10, finished_at = datetime(started_at, '+10000 seconds') "
                "where id = (select min(id) from runs where algorithm = 'ppo' and status = 'done')")  # fmt: skip
    con.commit()
    observed, left = _timed(db)
    assert sorted(c.algorithm for c in left) == ["ppo", "sac"]
    assert observed_count(left, 1, observed) == 2
    assert grid_seconds(left, 1, 1, observed) == pytest.approx((500.0, 500.0))  # 100 s + 400 s, no process start
    out = " ".join(tdterm("status", "--db", db, "--workers", "1", check=True).stdout.split())
    assert "left: 2 runs (running ones counted whole), ≈ 0.1 core-hours, ≈ 0.1 h of wall time with 1 worker" in out
    assert "(at the times this database's finished runs took on this CPU)" in out
    # PPO timed only elsewhere: its run at the rates at hand, SAC's still at its own.
    con.execute("update runs set provenance = json_set(provenance, '$.cpu', 'Another CPU') where algorithm = 'ppo'")
    con.commit()
    out = " ".join(tdterm("status", "--db", db, "--workers", "1", check=True).stdout.split())
    assert "(1 at the times this database's finished runs took on this CPU, the rest at the shipped rates" in out
    # A stack of 4 that took 800 s is 200 s a member, for a stacked run.
    con.execute("update runs set seed_group = json('[1, 2, 3, 4]'), finished_at = datetime(started_at, '+800 seconds')"
                " where algorithm = 'sac' and status = 'done'")  # fmt: skip
    con.commit()
    con.close()
    observed, _ = _timed(db)
    sac = [c for c in left if c.algorithm == "sac"]
    assert list(observed) == [observed_key(sac[0], 4)] and observed_key(sac[0], 4)[3]
    assert grid_seconds(sac, 1, 4, observed)[0] == pytest.approx(200.0)
    assert observed_count(sac, 1, observed) == 0  # one a process: not what the stack timed


def _timed(db):
    """The observed rates of a database's finished runs, and its runs left."""
    from tdterm.core.runs import RunConfig
    from tdterm.grids.estimate import observed_rates
    from tdterm.results.store import Store

    store = Store(str(db))
    try:
        return observed_rates(store.timings()), [RunConfig.from_dict(c) for c in store.unfinished_configs()]
    finally:
        store.dispose()


def test_the_presets_are_data_files_that_match_the_task_table():
    """Each preset is a spec file under tdterm/grids/presets/ (loaded like a user's); the paper's
    tables and their lite versions hold every task of their table and the paper's handlers."""
    from tdterm.core.handlers import PAPER_HANDLERS
    from tdterm.core.task_table import tasks_of_table
    from tdterm.grids.grid import PRESETS, PRESETS_DIR, load_spec, preset

    files = sorted(e.name.removesuffix(".toml") for e in PRESETS_DIR.iterdir() if e.name.endswith(".toml"))
    assert files == sorted(PRESETS) and len(files) >= 9
    for name in PRESETS:
        assert preset(name).runs() == load_spec(str(PRESETS_DIR.joinpath(f"{name}.toml"))).runs()
    for table, names in {1: ("paper-table1", "table1-lite"), 2: ("paper-table2", "table2-lite")}.items():
        for name in names:
            g = preset(name)
            assert list(g.tasks) == [t.name for t in tasks_of_table(table)], name
            assert tuple(g.handlers) == PAPER_HANDLERS and g.test_episodes == 100, name
    assert len(preset("paper-table1").runs()) == 576 and preset("paper-table1").episodes == 2000
    robot = preset("robot-sim-v1")  # the robot experiment as the issue asks it: SAC, 3 handlers, >= 5 seeds
    assert (robot.algorithms, robot.tasks, tuple(robot.handlers)) == (("sac",), ("swing-chain-v1",), PAPER_HANDLERS)
    assert len(robot.seeds) >= 5 and robot.test_episodes == 100 and robot.max_steps == 200_000


def test_resume_says_which_runs_that_trained_start_again_for_want_of_their_checkpoints(tmp_path):
    """A database carried to another machine without its checkpoint folder: the runs that had
    trained are named, with how far they had come, before they start again from episode one."""
    db = tmp_path / "moved.db"
    spec = tmp_path / "ppo.toml"
    spec.write_text(PPO_GRID.replace("episodes = 150", "episodes = 3"))
    tdterm("run", spec, "--db", db, "--workers", "2", check=True)
    con = sqlite3.connect(db)
    with con:  # two runs interrupted on another machine, 40 and 75 episodes in; one never started
        con.execute("update runs set status = 'pending', progress_episodes = 40 where id = 1")
        con.execute("update runs set status = 'pending', progress_episodes = 75 where id = 3")
        con.execute("update runs set status = 'pending', progress_episodes = 0 where id = 4")
    con.close()
    proc = tdterm("resume", "--db", db, "--workers", "2", check=True)
    assert "2 runs had trained (up to 75 episodes: runs 1, 3) but have no checkpoint in" in proc.stderr
    assert str(tmp_path) in proc.stderr and "continue from their checkpoints" not in proc.stderr
    assert status(db)["done"] == 4
    proc = tdterm("resume", "--db", db, "--workers", "1", check=True)
    assert "had trained" not in proc.stderr  # nothing left to say


def test_until_takes_a_clock_time_or_a_duration_and_refuses_anything_else(tmp_path):
    import datetime

    from tdterm.grids.launch import LaunchError, parse_until

    now = datetime.datetime(2026, 12, 25, 12, 0, 30).timestamp()
    assert parse_until("13:50", now) == datetime.datetime(2026, 12, 25, 13, 50).timestamp()
    assert parse_until("11:00", now) == datetime.datetime(2026, 12, 26, 11, 0).timestamp()  # past: tomorrow's
    assert parse_until("45m", now) == now + 2700 and parse_until("2.5h", now) == now + 9000
    assert parse_until("90s", now) == now + 90
    for bad in ("soon", "25:00", "0h", "-1h", "13:5", ""):
        with pytest.raises(LaunchError, match="--until"):
            parse_until(bad, now)
    proc = tdterm("resume", "--db", tmp_path / "none.db", "--until", "tea time")
    assert proc.returncode == 2 and "--until must be a clock time" in proc.stderr
    assert not (tmp_path / "none.db").exists()


def test_until_starts_no_process_that_would_be_cut_off_and_stops_the_running_ones_at_the_time(tmp_path):
    """A process estimated to need more than the time left is not started (its runs stay
    pending, no attempt counted, exit 0); at the time, a running run checkpoints and goes back
    to pending; resume then finishes the grid to the numbers of an uninterrupted one."""
    import time

    from tdterm.grids.execution.driver import drive
    from tdterm.grids.execution.local import LocalExecutor
    from tdterm.results.store import Store

    db = tmp_path / "until.db"
    spec = tmp_path / "ppo.toml"
    spec.write_text(PPO_GRID.replace("episodes = 150", "episodes = 100000\nmax_steps = 20000"))
    proc = tdterm("run", spec, "--db", db, "--workers", "2", "--until", "1s")
    assert proc.returncode == 0, proc.stderr
    assert "not started for --until: runs 1" in proc.stderr and "h were left" in proc.stderr
    assert status(db) == {"pending": 4, "running": 0, "done": 0, "failed": 0}
    con = sqlite3.connect(db)
    assert con.execute("select max(attempts) from runs").fetchone()[0] == 0
    con.close()
    store = Store(str(db))
    checkpoints = tmp_path / "ck"
    # Estimated to fit (need: 0 s), but 20000 env steps do not end within 10 s: stopped at the time.
    summary = drive(store, LocalExecutor(checkpoints, 1), workers=1, until=time.time() + 10.0,
                    need=lambda group: 0.0, poll_interval=0.05)  # fmt: skip
    assert summary.until and summary.interrupted and summary.released == [1]
    assert status(db)["pending"] == 4 and list(checkpoints.glob("run-1-*.pt"))
    store.dispose()
    tdterm("resume", "--db", db, "--workers", "2", "--checkpoint-dir", checkpoints, "--until", "2h", check=True)
    assert status(db)["done"] == 4
    reference = tmp_path / "reference.db"
    tdterm("run", spec, "--db", reference, "--workers", "2", check=True)
    mine, theirs = results(db), results(reference)
    assert {k: (v["curve"], v["test_returns"]) for k, v in mine.items()} == {
        k: (v["curve"], v["test_returns"]) for k, v in theirs.items()
    }
