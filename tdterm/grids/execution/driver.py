"""The grid driver: claims runs, hands them to an executor, and alone writes the database."""

from __future__ import annotations

import os
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from tdterm.core.runs import RunConfig, run_key
from tdterm.grids.estimate import stacks_seeds
from tdterm.grids.execution.base import CONFIG_HASH, Outcome
from tdterm.grids.execution.seal import is_sealed, result_key
from tdterm.results.records import StatusCounts
from tdterm.results.store import Store

__all__ = ["DriveSummary", "Reporter", "drive"]


class Reporter(Protocol):
    def started(self, run: Any) -> None: ...
    def progress(self, run_id: int, episodes: int, steps: int = 0) -> None: ...
    def finished(self, run_id: int, status: str, detail: str = "") -> None: ...
    def counts(self, counts: StatusCounts) -> None: ...
    def stopping(self, grace: float) -> None: ...


class _Quiet:
    def started(self, run):
        pass

    def progress(self, run_id, episodes, steps=0):
        pass

    def finished(self, run_id, status, detail=""):
        pass

    def counts(self, counts):
        pass

    def stopping(self, grace):
        pass


@dataclass
class DriveSummary:
    completed: int = 0
    failed: int = 0
    retried: int = 0
    interrupted: bool = False
    until: bool = False  # stopped at the --until time (interrupted too), or left work that would not fit
    not_started: list[int] = field(default_factory=list)  # runs left pending: their estimate passed --until
    not_started_need: float = 0.0  # seconds their process was estimated to take
    not_started_left: float = 0.0  # seconds left before --until then
    recovered: list[int] = field(default_factory=list)  # stale running rows sent back to pending
    released: list[int] = field(default_factory=list)


def drive(
    store: Store,
    executor,
    *,
    workers: int,
    max_attempts: int = 3,
    stale_after: float = 300.0,
    heartbeat_every: float = 5.0,
    reporter: Reporter | None = None,
    poll_interval: float = 0.2,
    seed_batch: int = 1,
    stack: int = 1,
    stop_grace: float = 120.0,
    until: float | None = None,
    need: Callable[[list], float] | None = None,
) -> DriveSummary:
    """Run every pending run of the database, at most ``workers`` processes at once.

    With ``seed_batch`` > 1 a process trains up to that many pending seeds of one SAC grid
    cell together; with ``stack`` > 1, up to that many pending SAC runs of one task and
    learner setting, across cells (tdterm.train.training.train_group); each still gets its own row,
    checkpoint and result.
    SIGINT/SIGTERM stop cleanly: each running run saves its checkpoint at its next episode
    end (:meth:`Handle.stop`; at most ``stop_grace`` seconds, or until a second signal), runs
    that finish meanwhile are stored, and the others go back to pending.
    With ``until`` (epoch seconds) the same stop comes at that time, and a process is not
    started where ``need(runs)`` -- the seconds its claimed runs are estimated to take -- is
    more than the time left: its runs go back untouched and nothing more is claimed.
    """
    if seed_batch < 1:
        raise ValueError(f"seed_batch must be at least 1, got {seed_batch}")
    if stack < 1:
        raise ValueError(f"stack must be at least 1, got {stack}")
    reporter = reporter or _Quiet()
    host, pid = socket.gethostname(), os.getpid()
    summary = DriveSummary()
    running: list[Any] = []  # handles, each with run_ids, open (runs still without outcome), done
    tokens: dict[int, str | None] = {}  # run id -> the claim this driver holds on it
    keys: dict[int, str] = {}  # run id -> the key its result must be sealed with
    # Renewed before stale runs are taken back, so that a run a driver that died here left
    # running keeps the secret its waiting result file was sealed with; a database from
    # elsewhere gets a new one whatever it holds (Store.result_secret).
    store.result_secret(renew=True)
    stop = {"flag": False, "now": False}
    returning: list[int] = []  # runs whose process ended on the stop: back to pending

    def on_signal(signum, frame):
        stop["now"] = stop["flag"]  # a second signal: stop at once
        stop["flag"] = True

    def collect(handle, stopping: bool = False) -> None:
        """Store the handle's outcomes; when ``stopping``, a run that did not finish is not a
        failure: it goes back to pending."""
        settled = handle.poll()
        for run_id in handle.open:
            reporter.progress(run_id, handle.episodes.get(run_id, 0), handle.steps.get(run_id, 0))
        for run_id, outcome in settled:
            if outcome.ok and not is_sealed(outcome.result, keys.get(run_id, "")):
                # An executor handed back a result no worker of this run sealed: never stored.
                outcome = Outcome(False, error="its result was not sealed with this run's key: refused, not stored")
            if outcome.ok:
                store.finish(run_id, outcome.result)
                # Only now, with the result committed, may its files go.
                handle.settle(run_id)
                summary.completed += 1
                reporter.finished(run_id, "done")
            elif stopping:
                returning.append(run_id)
                continue
            else:
                status = store.fail(
                    run_id,
                    outcome.error,
                    max_attempts=max_attempts,
                    token=tokens.get(run_id),
                    retryable=outcome.retryable,
                )
                summary.retried += status == "pending"
                summary.failed += status == "failed"
                detail = (
                    "" if outcome.retryable else "not retried, the same error would recur: " + _cause(outcome.error)
                )
                reporter.finished(run_id, "failed" if status == "failed" else "retry", detail)
            tokens.pop(run_id, None)
            keys.pop(run_id, None)
        if settled:
            reporter.counts(store.counts())
        if handle.done:
            running.remove(handle)

    last_beat = 0.0

    def beat() -> None:
        """The running runs' heartbeat and progress, every ``heartbeat_every`` seconds."""
        nonlocal last_beat
        now = time.monotonic()
        if now - last_beat < heartbeat_every:
            return
        store.heartbeat(
            {rid: h.episodes.get(rid, 0) for h in running for rid in h.open},
            {rid: token for h in running for rid in h.open if (token := tokens.get(rid))},
        )
        last_beat = now

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    unwinding = True  # until the loop ends normally: an error is on its way out
    try:
        summary.recovered = store.recover_stale(stale_after=stale_after)
        reporter.counts(store.counts())
        closed = False  # --until: the next process would not have finished; nothing more is claimed
        while not stop["flag"]:
            if until is not None and time.time() >= until:
                summary.until = stop["flag"] = True
                break
            launched = False
            while (
                len(running) < workers
                and not stop["flag"]
                and not closed
                and store.claim_possible(max_attempts=max_attempts)
            ):
                run = store.claim(host=host, pid=pid, max_attempts=max_attempts)
                if run is None:
                    break
                group = [run]
                size = max(seed_batch, stack)
                if size > 1 and stacks_seeds(run.algorithm):
                    group += store.claim_companions(
                        run, host=host, pid=pid, max_attempts=max_attempts, limit=size - 1, across_cells=stack > 1
                    )
                # A row whose identity is not its config's (a crafted or damaged database) is
                # failed once, with the reason: its hash never names a file.
                refused = {r.id: why for r in group if (why := identity_error(r)) is not None}
                for r in group:
                    if r.id in refused:
                        store.fail(r.id, refused[r.id], max_attempts=max_attempts, token=r.claim_token, retryable=False)
                        summary.failed += 1
                        reporter.finished(r.id, "failed", "not run: " + refused[r.id])
                group = [r for r in group if r.id not in refused]
                if not group:
                    launched = True
                    continue
                left = None if until is None else until - time.time()
                needed = need(group) if left is not None and need is not None else 0.0
                if left is not None and needed > left:
                    store.release([(r.id, r.claim_token) for r in group])  # untouched: no attempt counted
                    summary.until, closed = True, True
                    summary.not_started = [r.id for r in group]
                    summary.not_started_need, summary.not_started_left = needed, left
                    break
                # The secret as it is now, read after the claim: another driver that renewed it
                # while this one had nothing running cannot leave this claim's key stale.
                secret = store.result_secret()
                keys.update({r.id: result_key(secret, r.id, r.config_hash) for r in group})
                sealing = {r.id: {"key": keys[r.id], "attempt": r.claim_token} for r in group}
                try:
                    handle = executor.submit([(r.id, r.config_hash, r.config, sealing[r.id]) for r in group])
                except BaseException:
                    # Not launched: the claim goes back untouched (no attempt counted).
                    store.release([(r.id, r.claim_token) for r in group])
                    raise
                tokens.update({r.id: r.claim_token for r in group})
                running.append(handle)
                launched = True
                for r in group:
                    reporter.started(r)
            if launched:
                reporter.counts(store.counts())
            for handle in list(running):
                collect(handle)
            if not running and (closed or not store.claim_possible(max_attempts=max_attempts)):
                break
            beat()
            time.sleep(poll_interval)
        if stop["flag"]:
            summary.interrupted = True
            # Each running run saves its checkpoint at its next episode end and its process
            # ends; what finishes meanwhile is stored. A second signal, or the grace, ends it.
            if running:
                reporter.stopping(stop_grace)
                for handle in running:
                    handle.stop()
                deadline = time.monotonic() + stop_grace
                while running and not stop["now"] and time.monotonic() < deadline:
                    for handle in list(running):
                        collect(handle, stopping=True)
                    beat()
                    time.sleep(poll_interval)
        unwinding = False
    finally:
        unfinished = returning + [rid for h in running for rid in h.open]
        for handle in running:
            handle.cancel()
        if unfinished:
            try:
                store.release([(rid, tokens.get(rid)) for rid in unfinished])
                summary.released = unfinished
            except Exception:
                # The database itself failed (the reason we are here, likely): the rows stay
                # running, and the next driver takes them back as interrupted.
                if not unwinding:
                    raise
        for s, handler in previous.items():
            signal.signal(s, handler)
        executor.close()
    reporter.counts(store.counts())
    return summary


def identity_error(run) -> str | None:
    """Why a claimed row cannot be run as it stands, or None: its id must be an integer and
    its config hash the hash this code computes from its stored config (16 hex digits), the
    two things a run's file names are built from."""
    if isinstance(run.id, bool) or not isinstance(run.id, int):
        return f"run id {run.id!r} is not an integer"
    digest = run.config_hash
    if not isinstance(digest, str) or not CONFIG_HASH.fullmatch(digest):
        return f"stored config hash {digest!r} is not a config hash (16 hex digits): the database is damaged or crafted"
    try:
        expected = run_key(RunConfig.from_dict(run.config))[5]
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        return f"its stored config cannot be read: {exc}"
    if expected != digest:
        return f"stored config hash {digest} is not its config's ({expected}): the database is damaged or crafted"
    return None


def _cause(error: str) -> str:
    """The line of a worker's error that names the exception."""
    lines = [line.strip() for line in error.splitlines() if line.strip()]
    for line in reversed(lines):
        if "Error" in line.split(":")[0] or "Exception" in line.split(":")[0]:
            return line[:300]
    return (lines[0] if lines else error)[:300]
