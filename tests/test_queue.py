"""The run queue's state machine, in process: pending -> running -> done / failed, claims and
their tokens, attempts, releases and recovery (tdterm.results.store.queue)."""

from datetime import timedelta

import pytest

from tdterm.grids.grid import spec_from_dict
from tdterm.results.store import Run, Store, utcnow

GRID = {
    "name": "q",
    "algorithms": ["sac"],
    "handlers": ["zero", "underest"],
    "tasks": ["pendulum-mujoco"],
    "signs": ["negative"],
    "seeds": [0, 1, 2],
    "episodes": 4,
    "test_episodes": 2,
}
RESULT = {
    "code_version": "t",
    "test_median": 1.5,
    "test_returns": [1.5],
    "learning_curve": [0.0],
    "episodes": 4,
    "env_steps": 40,
    "train_seconds": 0.1,
}


@pytest.fixture
def store(tmp_path):
    s = Store(str(tmp_path / "q.db"))
    s.upgrade()
    s.add_grid(spec_from_dict(GRID), code_version="t")
    yield s
    s.dispose()


def _row(store, run_id) -> Run:
    with store.session() as s:
        return s.get(Run, run_id)


def _claim(store, max_attempts=3):
    return store.claim(host="here", pid=1, max_attempts=max_attempts)


def test_a_claim_takes_the_first_pending_run_with_a_fresh_token(store):
    assert store.counts() == {"pending": 6, "running": 0, "done": 0, "failed": 0}
    first, second = _claim(store), _claim(store)
    assert (first.id, second.id) == (1, 2)
    assert first.status == "running" and first.attempts == 1 and first.claim_token
    assert first.claim_token != second.claim_token
    assert store.counts()["running"] == 2


def test_finish_is_done_once(store):
    run = _claim(store)
    assert store.finish(run.id, RESULT) is True
    assert store.finish(run.id, {**RESULT, "test_median": 99.0}) is False  # a second copy is ignored
    row = _row(store, run.id)
    assert (row.status, row.test_median, row.claim_token, row.pid) == ("done", 1.5, None, None)


def test_failures_retry_until_the_attempts_are_spent(store):
    for attempt in (1, 2):
        run = _claim(store, max_attempts=3)
        assert run.id == 1 and run.attempts == attempt
        assert store.fail(run.id, "boom", max_attempts=3, token=run.claim_token) == "pending"
    run = _claim(store, max_attempts=3)
    assert run.attempts == 3
    assert store.fail(run.id, "boom", max_attempts=3, token=run.claim_token) == "failed"
    assert _row(store, 1).error_tail == "boom"
    assert store.retry_failed(max_attempts=3) == 0  # no attempts left
    assert store.retry_failed(max_attempts=4) == 1
    assert _claim(store, max_attempts=4).id == 1


def test_a_deterministic_error_fails_at_once(store):
    run = _claim(store)
    assert store.fail(run.id, "ConfigError", max_attempts=3, token=run.claim_token, retryable=False) == "failed"


def test_a_stale_token_changes_nothing(store):
    run = _claim(store)
    store.release([(run.id, run.claim_token)])
    again = _claim(store)
    assert again.id == run.id and again.claim_token != run.claim_token
    # The first claim's driver reports late: its failure, release and heartbeat are ignored.
    assert store.fail(run.id, "late", max_attempts=3, token=run.claim_token) == "running"
    store.release([(run.id, run.claim_token)])
    store.heartbeat({run.id: 3}, {run.id: run.claim_token})
    row = _row(store, run.id)
    assert (row.status, row.claim_token, row.progress_episodes) == ("running", again.claim_token, 0)
    store.heartbeat({run.id: 3}, {run.id: again.claim_token})
    assert _row(store, run.id).progress_episodes == 3


def test_a_release_does_not_count_the_attempt(store):
    run = _claim(store)
    store.release([(run.id, run.claim_token)])
    row = _row(store, run.id)
    assert (row.status, row.attempts, row.claim_token) == ("pending", 0, None)


def test_recovery_takes_back_stale_and_orphaned_runs_only(store):
    stale, orphan, live = _claim(store), _claim(store), _claim(store)
    with store.writer() as s, s.begin():
        s.get(Run, stale.id).heartbeat_at = utcnow() - timedelta(hours=1)
        s.get(Run, orphan.id).pid = 2**22 + 12345  # no such process on this host
        s.get(Run, orphan.id).host = __import__("socket").gethostname()
    assert sorted(store.recover_stale(stale_after=60)) == [stale.id, orphan.id]
    for run_id in (stale.id, orphan.id):
        row = _row(store, run_id)
        assert (row.status, row.attempts) == ("pending", 0)
        assert "back to pending" in row.error_tail
    assert _row(store, live.id).status == "running"
    with pytest.raises(ValueError, match="stale_after"):
        store.recover_stale(stale_after=0)


def test_companions_are_other_seeds_of_the_same_cell(store):
    run = _claim(store)  # seed 0, zero
    companions = store.claim_companions(run, host="here", pid=1, max_attempts=3, limit=5)
    assert [c.seed for c in companions] == [1, 2]
    assert {(c.handler, c.config_hash) for c in companions} == {(run.handler, run.config_hash)}
    assert all(c.status == "running" for c in companions)
    assert store.claim_companions(run, host="here", pid=1, max_attempts=3, limit=0) == []


def test_companions_across_cells_follow_the_queue_so_a_stopped_grid_is_balanced(store):
    # The grid's order is seed-major: (zero, 0), (underest, 0), (zero, 1), ... A stack across
    # cells takes the next runs in that order, so stopping after the first stack leaves each
    # handler with its first seed, not one handler with three seeds and the other with none.
    run = _claim(store)
    companions = store.claim_companions(run, host="here", pid=1, max_attempts=3, limit=2, across_cells=True)
    assert [(c.handler, c.seed) for c in [run, *companions]] == [("zero", 0), ("underest", 0), ("zero", 1)]
    assert all(c.status == "running" for c in companions)


def test_stranded_runs_are_counted_and_claims_end(store):
    assert store.claim_possible(max_attempts=3)
    with store.writer() as s, s.begin():
        for row in s.query(Run):
            row.attempts = 3
    assert not store.claim_possible(max_attempts=3)
    assert _claim(store, max_attempts=3) is None
    assert store.stranded(max_attempts=3) == 6
    assert store.stranded(max_attempts=4) == 0
