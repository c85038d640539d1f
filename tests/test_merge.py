"""tdterm db merge: another database's finished runs gathered into this one, matched by key,
each checked against its own stored configuration first."""

import sqlite3

from helpers import tdterm

RESULT = ("algorithm, handler, task, reward_sign, seed, config_hash, status, config, hyperparameters, test_median, "
          "test_returns, learning_curve, diagnostics, provenance, code_version, env_steps")  # fmt: skip


def _rows(db, sql, *args):
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return con.execute(sql, args).fetchall()
    finally:
        con.close()


def _results(db):
    return _rows(db, f"select {RESULT} from runs order by algorithm, handler, seed")


def _policies(db):
    return _rows(db, "select r.algorithm, r.handler, r.seed, p.data from runs r join policies p on p.run_id = r.id "
                     "order by r.algorithm, r.handler, r.seed")  # fmt: skip


def _report(db):
    return tdterm("report", "--db", db, "--table", "1", "--format", "markdown", check=True).stdout


def test_a_finished_grid_merged_into_a_new_database_keeps_every_result_policy_and_grid(smoke_db, tmp_path, fresh_copy):
    target = tmp_path / "gathered.db"
    proc = tdterm("db", "merge", smoke_db, "--db", target)
    assert proc.returncode == 0, proc.stderr
    assert "8 runs added, 0 pending or failed runs finished, 0 already finished here (kept), 0 left out" in proc.stdout
    assert _results(target) == _results(smoke_db) and len(_results(target)) == 8
    assert _policies(target) == _policies(smoke_db) and len(_policies(target)) == 8
    assert _rows(target, "select g.name, count(*) from grids g join grid_runs l on l.grid_id = g.id group by g.id") == [
        ("smoke", 8)
    ]
    assert _report(target) == _report(smoke_db)
    again = tdterm("db", "merge", smoke_db, "--db", target)
    assert "0 runs added" in again.stdout and "8 already finished here (kept)" in again.stdout
    unfinished = fresh_copy(smoke_db)  # a grid half done there: its pending runs wait, unsaid
    con = sqlite3.connect(unfinished)
    con.execute("update runs set status = 'pending' where id in (1, 2)")
    con.commit()
    con.close()
    partial = tdterm("db", "merge", unfinished, "--db", tmp_path / "partial.db")
    assert "6 runs added" in partial.stdout and "2 not finished there" in partial.stdout and not partial.stderr
    assert _rows(target, "select (select count(*) from runs), (select count(*) from grids)") == [(8, 1)]
    # The grid, added again here, finds every run it names already finished: nothing trains.
    rerun = tdterm("run", "--preset", "smoke", "--db", target, "--workers", "1")
    assert rerun.returncode == 0 and "8 runs, 0 new" in rerun.stderr
    assert _results(target) == _results(smoke_db)


def test_pending_and_failed_runs_take_the_others_results(smoke_db, fresh_copy):
    target = fresh_copy(smoke_db)
    con = sqlite3.connect(target)
    con.execute("update runs set status = 'pending', test_median = null, test_returns = null, learning_curve = null, "
                "diagnostics = null where id in (1, 2)")  # fmt: skip
    con.execute("update runs set status = 'failed', test_median = null, error_tail = 'killed' where id = 3")
    con.execute("delete from policies where run_id in (1, 2, 3)")
    con.commit()
    con.close()
    proc = tdterm("db", "merge", smoke_db, "--db", target)
    assert proc.returncode == 0, proc.stderr
    assert "0 runs added, 3 pending or failed runs finished, 5 already finished here (kept)" in proc.stdout
    assert _results(target) == _results(smoke_db) and _policies(target) == _policies(smoke_db)


def test_a_run_that_does_not_match_its_own_configuration_is_left_out_and_named(smoke_db, fresh_copy, tmp_path):
    source = fresh_copy(smoke_db)
    con = sqlite3.connect(source)
    con.execute("update runs set config_hash = '0123456789abcdef' where id = 1")
    con.execute("update runs set test_median = test_median + 1 where id = 2")
    con.execute("update runs set hyperparameters = json_set(hyperparameters, '$.hidden', 99) where id = 3")
    con.execute("update runs set config = '[1, 2]' where id = 4")
    con.execute("update runs set config = json_set(config, '$.seed', -5) where id = 5")
    con.commit()
    con.close()
    target = tmp_path / "gathered.db"
    proc = tdterm("db", "merge", source, "--db", target)
    assert proc.returncode == 0, proc.stderr
    for line in ("run 1: its key is not the one its stored configuration gives; left out",
                 "run 2: its test median is not the median of its test returns; left out",
                 "run 3: its hyperparameters are not the ones its stored configuration gives; left out",
                 "run 4: its stored config is not a JSON object; left out",
                 "run 5: its stored configuration cannot be read: seed must be an integer"):  # fmt: skip
        assert line in proc.stderr
    assert "3 runs added" in proc.stdout and "Traceback" not in proc.stderr
    assert sorted(r[0] for r in _rows(target, "select seed from runs")) == sorted(
        r[0] for r in _rows(smoke_db, "select seed from runs where id > 5")
    )


def test_a_run_finished_in_both_keeps_this_databases_result_and_a_different_median_is_said(smoke_db, fresh_copy):
    target = fresh_copy(smoke_db)
    con = sqlite3.connect(target)
    (mine,) = con.execute("update runs set test_median = 12.5 where id = 1 returning test_median").fetchone()
    con.commit()
    con.close()
    (theirs,) = _rows(smoke_db, "select test_median from runs where id = 1")[0]
    proc = tdterm("db", "merge", smoke_db, "--db", target)
    assert proc.returncode == 0, proc.stderr
    assert f"run 1: finished here too (run 1) with test median 12.5 against its {theirs}; this database's is kept" in (
        proc.stderr
    )
    assert _rows(target, "select test_median from runs where id = 1") == [(mine,)]


def test_where_picks_what_is_merged_and_a_database_is_not_merged_into_itself(smoke_db, fresh_copy, tmp_path):
    target = tmp_path / "ppo.db"
    proc = tdterm("db", "merge", smoke_db, "--db", target, "--where", "algorithm=ppo")
    assert proc.returncode == 0 and "4 runs added" in proc.stdout
    assert _rows(target, "select distinct algorithm from runs") == [("ppo",)]
    copy = fresh_copy(smoke_db)
    before = _results(copy)
    proc = tdterm("db", "merge", copy, "--db", copy)
    assert proc.returncode == 2 and "cannot be merged into itself" in proc.stderr
    assert _results(copy) == before
    missing = tdterm("db", "merge", tmp_path / "nowhere.db", "--db", target)
    assert missing.returncode == 2 and "Traceback" not in missing.stderr


def test_a_merge_into_postgresql_gives_the_same_report(smoke_db, pg_url):
    proc = tdterm("db", "merge", smoke_db, "--db", pg_url)
    assert proc.returncode == 0 and "8 runs added" in proc.stdout, proc.stderr
    assert _report(pg_url) == _report(smoke_db)
    assert "0 runs added" in tdterm("db", "merge", smoke_db, "--db", pg_url).stdout


def test_a_run_running_here_is_left_to_its_driver(smoke_db, fresh_copy):
    target = fresh_copy(smoke_db)
    con = sqlite3.connect(target)
    con.execute("update runs set status = 'running', test_median = null where id = 1")
    con.commit()
    con.close()
    proc = tdterm("db", "merge", smoke_db, "--db", target)
    assert "run 1: running here (run 1); left to its driver" in proc.stderr and "1 running here" in proc.stdout
    assert _rows(target, "select status, test_median from runs where id = 1") == [("running", None)]
