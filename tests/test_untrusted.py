"""A database or spec from someone else (issue: nothing written outside its folders, no code
imported without consent): each test crafts what an attacker would and checks that tdterm
refuses it in one line, writing and importing nothing."""

import json
import os
import shutil
import sqlite3

import pytest
from conftest import TINY_PPO

from helpers import tdterm
from tdterm.core.runs import RunConfig, run_key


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
    from tdterm.grids.execution.local import LocalExecutor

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
    config = {**config, "handler_modules": ["evilmod"]}
    digest = run_key(RunConfig.from_dict(config))[5]  # what the modules make its hash
    con.execute("update runs set config = ?, config_hash = ? where id = 1", (json.dumps(config), digest))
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


@pytest.mark.parametrize(
    "command",
    [["report", "--table", "1", "--ci", "--by", "bogus"], ["report", "--table", "1", "--by", "bogus"],
     ["plot", "--by", "bogus", "--out", "{tmp}/c.png"]],
)  # fmt: skip
def test_an_unknown_by_key_is_one_line_naming_the_keys_that_exist(smoke_db, tmp_path, command):
    proc = tdterm(*[c.format(tmp=tmp_path) for c in command], "--db", smoke_db)
    assert proc.returncode == 2 and "--by bogus: no run has that key; known keys:" in proc.stderr
    assert "lam" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("extra", [["--by", "lam"], ["--metric", "bogus"]])
def test_plot_profile_refuses_the_options_it_would_ignore(smoke_db, tmp_path, extra):
    proc = tdterm("plot", "--profile", "--out", tmp_path / "p.png", *extra, "--db", smoke_db)
    assert proc.returncode == 2 and "--by and --metric do not apply" in proc.stderr
    assert not (tmp_path / "p.png").exists()


@pytest.mark.parametrize(
    "args, message",
    [(["--seed", "-1"], "--seed must be an integer in [0, 2147483647]"),
     (["--seed", "99999999999999999999"], "--seed must be an integer in [0, 2147483647]"),
     (["--video", "{tmp}"], "--video must name an .mp4 file"), (["--video", "{tmp}/out.txt"], "--video must name"),
     (["--video", ""], "--video must name an .mp4 file")],
)  # fmt: skip
def test_evaluate_checks_its_seed_and_video_before_any_episode(smoke_db, tmp_path, args, message):
    proc = tdterm("evaluate", "--run", "1", "--db", smoke_db, *[a.format(tmp=tmp_path) for a in args])
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert "returns:" not in proc.stdout


def test_escape_sequences_stored_in_a_database_never_reach_the_terminal_raw(smoke_db, fresh_copy):
    db = fresh_copy(smoke_db)
    con = sqlite3.connect(db)
    evil = "\x1b]0;pwned\x07\x1b[2J"
    con.execute("update grids set name = ?", ("smoke" + evil,))
    con.execute("update runs set status = 'failed', error_tail = ?, handler = ? where id = 1", (evil, "zero" + evil))
    con.execute("update runs set handler = ? where id = 2", ("underest" + evil,))
    con.commit()
    con.close()
    for args in (["status"], ["status", "--run", "1"], ["report", "--table", "1"], ["report", "--table", "1",
                 "--format", "markdown"]):  # fmt: skip
        proc = tdterm(*args, "--db", db)
        assert proc.returncode == 0, proc.stderr
        assert "\x1b" not in proc.stdout and "\x07" not in proc.stdout, args
    assert "\\x1b]0;pwned\\x07" in tdterm("status", "--db", db).stdout


@pytest.mark.parametrize("board", ["/proc/tbx", "{tmp}/missing/deep/tb"])
def test_a_tensorboard_folder_that_cannot_be_made_is_refused_before_the_database_is_written(tmp_path, board):
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY_PPO)
    db = tmp_path / "tb.db"
    proc = tdterm("run", spec, "--db", db, "--tensorboard", board.format(tmp=tmp_path))
    assert proc.returncode == 2 and "--tensorboard" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not db.exists() and not (tmp_path / "missing").exists()


def test_db_compact_refuses_an_old_schema_and_a_running_grid(tiny_db, tmp_path):
    db = _copy(tiny_db, tmp_path)
    con = sqlite3.connect(db)
    con.execute("update runs set status = 'running' where id = 1")
    con.commit()
    before = db.read_bytes()
    proc = tdterm("db", "compact", "--db", db)
    assert proc.returncode == 2 and "1 runs of the database are running" in proc.stderr
    con.execute("update runs set status = 'done' where id = 1")
    con.execute("update alembic_version set version_num = '0003'")
    con.commit()
    con.close()
    proc = tdterm("db", "compact", "--db", db)
    assert proc.returncode == 2 and "run 'tdterm db upgrade" in proc.stderr
    assert len(before) > 0


@pytest.mark.parametrize("field, value", [("config", "[1, 2]"), ("hyperparameters", "[1]")])
def test_a_malformed_row_is_named_and_left_out_while_read_only_commands_show_the_rest(
    smoke_db, fresh_copy, tmp_path, field, value
):
    db = fresh_copy(smoke_db)
    con = sqlite3.connect(db)
    con.execute(f"update runs set {field} = ? where id = 1", (value,))
    con.commit()
    con.close()
    for args in (["status"], ["report", "--table", "1"], ["export", "--out", tmp_path / "x.csv"]):
        proc = tdterm(*args, "--db", db)
        assert proc.returncode == 0, (args, proc.stderr[-2000:])
        assert f"run 1: its stored {field} is not a JSON object; left out" in proc.stdout + proc.stderr
        assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    "column, value, message",
    [("config", '{"algorithm": "ppo", "bogus_key": 1}', "its stored configuration cannot be re-run"),
     ("seed_group", '[["zero", "negative", 0]]', "its stored seed_group is not a list")],
)  # fmt: skip
def test_verify_names_the_run_and_field_of_a_malformed_config_in_one_line(smoke_db, fresh_copy, column, value, message):
    db = fresh_copy(smoke_db)
    con = sqlite3.connect(db)
    con.execute(f"update runs set {column} = ? where id = 1", (value,))
    con.commit()
    con.close()
    proc = tdterm("verify", "--db", db, "--run", "1", "--anyway")
    assert proc.returncode == 2 and f"run 1: {message}" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    "command, name",
    [(["export"], "x.csv"), (["report", "--table", "1"], "t.md"), (["plot"], "c.png"),
     (["evaluate", "--run", "1"], "v.mp4")],
)  # fmt: skip
def test_an_output_is_never_written_through_a_symlink_and_a_replaced_file_is_said(smoke_db, tmp_path, command, name):
    target = tmp_path / "precious"
    target.write_text("keep me")
    link = tmp_path / name
    link.symlink_to(target)
    option = "--video" if command[0] == "evaluate" else "--out"
    proc = tdterm(*command, option, link, "--db", smoke_db)
    assert proc.returncode == 2 and "is a symbolic link" in proc.stderr and target.read_text() == "keep me"
    if command[0] == "evaluate":
        return  # (filming needs a renderer: the video's own test makes one)
    link.unlink()
    link.write_text("old")
    proc = tdterm(*command, option, link, "--db", smoke_db)
    assert proc.returncode == 0 and f"replaced {link}" in proc.stderr and link.read_bytes() != b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([name, "precious"])  # no temporary left


# -- item 4: a result file is stored only with its run's seal ------------------------------------


def _reopen_run(db, run_id):
    """The copy's run ``run_id`` pending again; returns its config and config hash."""
    con = sqlite3.connect(db)
    config, digest = con.execute("select config, config_hash from runs where id = ?", (run_id,)).fetchone()
    con.execute("update runs set status = 'pending', test_median = null, code_version = null where id = ?", (run_id,))
    con.commit()
    con.close()
    return json.loads(config), digest


def test_a_result_file_planted_in_the_checkpoint_folder_is_refused_and_the_run_trains(tiny_db, tmp_path):
    db = _copy(tiny_db, tmp_path)
    config, digest = _reopen_run(db, 1)
    folder = tmp_path / "copy.db.checkpoints"
    folder.mkdir()
    planted = folder / f"run-1-{digest}.result.json"
    forged = {"config": config, "test_median": 12345.0, "test_returns": [12345.0], "learning_curve": [1.0],
              "episodes": 3, "env_steps": 3, "train_seconds": 0.1, "code_version": "forged",
              "attempt": "0" * 32, "seal": "00" * 32}  # fmt: skip
    planted.write_text(json.dumps(forged))
    proc = tdterm("resume", "--db", db, "--workers", "1")
    assert proc.returncode == 0, proc.stderr
    median, version = sqlite3.connect(db).execute("select test_median, code_version from runs where id = 1").fetchone()
    expected = sqlite3.connect(tiny_db).execute("select test_median from runs where id = 1").fetchone()[0]
    assert version != "forged" and median == expected  # trained again, to the run's own result
    assert json.loads((folder / (planted.name + ".refused")).read_text())["test_median"] == 12345.0


def test_a_result_sealed_for_another_run_database_or_median_is_refused(tmp_path):
    from tdterm.grids.execution.local import read_result
    from tdterm.grids.execution.seal import is_sealed, result_key, seal

    secret, other = "11" * 32, "22" * 32
    key = result_key(secret, 1, "0123456789abcdef")
    result = {"config": {"seed": 0}, "test_median": -3.5, "curve": [1.0, float("nan")], "by_id": {1: 2}}
    sealed = seal(result, key, "a" * 32)
    path = tmp_path / "r.json"
    path.write_text(json.dumps(sealed))
    assert read_result(path, {"seed": 0}, key)["test_median"] == -3.5  # the run's own: accepted
    assert read_result(path, {"seed": 1}, key) is None  # another config
    for wrong in (result_key(secret, 2, "0123456789abcdef"), result_key(secret, 1, "fedcba9876543210"),
                  result_key(other, 1, "0123456789abcdef")):  # fmt: skip
        assert read_result(path, {"seed": 0}, wrong) is None
    for edit in ({"test_median": 12345.0}, {"attempt": "b" * 32}, {"seal": None}):
        path.write_text(json.dumps({**sealed, **edit}))
        assert read_result(path, {"seed": 0}, key) is None
    unsealed = dict(sealed)
    del unsealed["seal"]
    assert not is_sealed(unsealed, key) and not is_sealed([sealed], key)


def test_a_copied_database_gets_its_own_result_secret_at_its_first_resume_and_no_file_holds_it(tiny_db, tmp_path):
    from tdterm.results.store import Store

    first = _copy(tiny_db, tmp_path)
    maker = Store(str(tiny_db)).result_secret()
    assert Store(str(first)).result_secret() == maker and len(maker) == 64  # a copy carries its maker's
    _reopen_run(first, 1)
    proc = tdterm("resume", "--db", first, "--workers", "1", "--checkpoint-every", "1", "--checkpoint-seconds", "0")
    assert proc.returncode == 0, proc.stderr
    mine = Store(str(first)).result_secret()
    assert mine != maker and len(mine) == 64
    for path in tmp_path.rglob("*"):
        if path.is_file() and not path.name.startswith("copy.db"):
            assert mine not in path.read_bytes().decode(errors="replace"), path


def test_a_running_run_keeps_the_secret_its_waiting_result_file_was_sealed_with(tiny_db, tmp_path):
    from tdterm.results.store import Store

    db = _copy(tiny_db, tmp_path)
    store = Store(str(db))
    maker = store.result_secret()
    before = store.result_secret(renew=True)  # its first driver here: a secret made for this file
    assert before != maker
    sqlite3.connect(db).execute("update runs set status = 'running' where id = 1").connection.commit()
    assert store.result_secret(renew=True) == before
    sqlite3.connect(db).execute("update runs set status = 'done' where id = 1").connection.commit()
    assert store.result_secret(renew=True) != before
    sqlite3.connect(db).execute("delete from keys").connection.commit()
    assert len(store.result_secret()) == 64  # a damaged database gets a new one


@pytest.mark.parametrize(
    "obs_norm",
    [{"mean": [0.0] * 3, "var": [1.0] * 11, "clip": 10.0},  # the mean of the wrong size
     {"mean": [0.0] * 11, "var": [-1.0] * 11, "clip": 10.0},  # a negative variance
     {"mean": [0.0] * 11, "var": [1.0] * 11, "clip": "10"}],  # a clip that is not a number
    ids=["size", "variance", "clip"],
)  # fmt: skip
def test_a_crafted_policy_with_malformed_observation_statistics_is_refused_in_one_line(tiny_db, tmp_path, obs_norm):
    import io

    import torch

    db = _copy(tiny_db, tmp_path)
    con = sqlite3.connect(db)
    (data,) = con.execute("select data from policies where run_id = 1").fetchone()
    state = torch.load(io.BytesIO(data), weights_only=True)
    state["obs_norm"] = {k: torch.tensor(v, dtype=torch.float64) if k != "clip" else v for k, v in obs_norm.items()}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    con.execute("update policies set data = ? where run_id = 1", (buffer.getvalue(),))
    con.commit()
    con.close()
    proc = tdterm("evaluate", "--db", db, "--run", 1, "--episodes", 1)
    assert proc.returncode == 2 and "obs_norm" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
