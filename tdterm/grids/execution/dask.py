"""The Dask executor: each run goes to a Dask worker, where it still runs as its own subprocess.

Results come back to the driver through the futures, so the driver alone writes the
database (SQLite keeps working with a cluster). A Dask worker that dies mid-run: the
scheduler reschedules the task elsewhere, or the driver retries the run up to
``--max-attempts``; a run finds its checkpoint where the checkpoint directory is shared.
"""

from __future__ import annotations

import dataclasses
import os
import time
import uuid
from pathlib import Path

from distributed import Client, Event, LocalCluster

from tdterm.core.plugins import allow_plugins as allow
from tdterm.core.plugins import allowed
from tdterm.grids.execution.base import Outcome, RunSpec
from tdterm.grids.execution.local import LocalExecutor, remove_run_files

__all__ = ["DaskExecutor", "run_on_worker"]


def _task_event(key: str, what: str = "cancel"):
    """The task's event the driver sets to stop it: ``cancel`` (now) or ``stop`` (at the runs'
    next episode ends, checkpointed)."""

    return Event(f"{key}-{what}")


def run_on_worker(
    runs: list,
    checkpoint_dir: str,
    checkpoint_every: int,
    key: str | None = None,
    tensorboard: str | None = None,
    checkpoint_seconds: float = 0.0,
    allow_plugins: list | None = None,
) -> list[dict]:
    """The Dask task: one run (or seeds of one cell) as a subprocess of this worker. Returns
    one outcome per run (``ok``, ``result``, ``error``, ``retryable``), settled per run as the
    local executor settles them. The driver cancels by setting the task's cancel event: the
    subprocess is then stopped here (``Future.cancel`` alone does not reach a running task);
    its stop event asks the subprocess to checkpoint its runs and end (LocalHandle.stop)."""

    allow(allow_plugins or [])  # the driver's consent, which this worker's environment lacks
    board = Path(tensorboard) if tensorboard else None
    handle = LocalExecutor(Path(checkpoint_dir), checkpoint_every, board, checkpoint_seconds).submit(
        [tuple(r) for r in runs]
    )
    outcomes: dict[int, Outcome] = {}
    event = _task_event(key) if key else None
    stop = _task_event(key, "stop") if key else None
    stopping = False
    try:
        while not handle.done:
            outcomes.update(handle.poll())
            if event is not None and event.is_set():
                handle.cancel()
                raise RunCancelled(f"{key} cancelled by its driver")
            if stop is not None and not stopping and stop.is_set():
                handle.stop()
                stopping = True
            time.sleep(0.2)
        outcomes.update(handle.poll())
    finally:
        handle.cancel()
    return [dataclasses.asdict(outcomes[r[0]]) for r in runs]


class RunCancelled(RuntimeError):
    pass


def settle_on_worker(paths: list[tuple[int, str]], checkpoint_dir: str) -> None:
    """Remove committed runs' result and checkpoint files (the checkpoint folder is shared)."""
    executor = LocalExecutor(Path(checkpoint_dir), 0)
    for run_id, digest in paths:
        remove_run_files(executor.paths(run_id, digest))


class DaskHandle:
    def __init__(self, runs: list, future, client, checkpoint_dir: str):
        self.run_ids = [r[0] for r in runs]
        self._digests = {r[0]: r[1] for r in runs}
        self.future = future
        self.client = client
        self.checkpoint_dir = checkpoint_dir
        self.episodes: dict[int, int] = {}  # per-episode progress stays on the worker
        self.steps: dict[int, int] = {}
        self.open = set(self.run_ids)

    @property
    def done(self) -> bool:
        return not self.open

    def poll(self) -> list[tuple[int, Outcome]]:
        if not self.open or not self.future.done():
            return []
        self.open.clear()
        if self.future.status == "finished":
            return [(rid, Outcome(**o)) for rid, o in zip(self.run_ids, self.future.result())]
        try:
            exc = self.future.exception()
        except Exception as e:  # cancelled, or the scheduler went away
            exc = e
        return [(rid, Outcome(False, error=f"dask task failed: {type(exc).__name__}: {exc}")) for rid in self.run_ids]

    def settle(self, run_id: int) -> None:
        """The result is committed: its files go (on a worker: the folder is shared)."""
        try:
            self.client.submit(settle_on_worker, [(run_id, self._digests[run_id])], self.checkpoint_dir, pure=False)
        except Exception:
            pass  # a leftover result file is harmless: the run is done in the database

    def stop(self) -> None:
        if self.open and not self.future.done():
            try:
                _task_event(self.future.key, "stop").set()
            except Exception:
                pass

    def cancel(self) -> None:
        if self.open and not self.future.done():
            try:
                _task_event(self.future.key).set()
            except Exception:
                pass
        self.future.cancel()


class DaskExecutor:
    def __init__(
        self,
        checkpoint_dir: Path,
        checkpoint_every: int,
        *,
        scheduler: str | None = None,
        local_cluster: int | None = None,
        tensorboard: Path | None = None,
        checkpoint_seconds: float = 0.0,
    ):
        self.checkpoint_dir = Path(checkpoint_dir).resolve()
        self.checkpoint_every = checkpoint_every
        self.checkpoint_seconds = checkpoint_seconds
        # A folder the workers can reach (shared, like the checkpoint folder).
        self.tensorboard = None if tensorboard is None else str(Path(tensorboard).resolve())
        self.cluster = None
        if local_cluster is not None:
            if local_cluster < 1:
                raise ValueError(f"--local-cluster must be at least 1, got {local_cluster}")
            # One thread per worker process: each holds one run's subprocess at a time.
            self.cluster = LocalCluster(
                n_workers=local_cluster, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1"
            )
            self.client = Client(self.cluster)
        else:
            self.client = Client(scheduler, timeout=float(os.environ.get("TDTERM_DASK_TIMEOUT", "30")))

    def slots(self, requested: int | None) -> int:
        threads = sum(self.client.nthreads().values()) or 1
        return requested if requested is not None else threads

    def submit(self, runs: list[RunSpec]) -> DaskHandle:
        key = f"tdterm-run-{runs[0][0]}-{uuid.uuid4().hex[:12]}"
        future = self.client.submit(
            run_on_worker,
            [list(r) for r in runs],
            str(self.checkpoint_dir),
            self.checkpoint_every,
            key,
            self.tensorboard,
            self.checkpoint_seconds,
            list(allowed()),
            key=key,
            pure=False,
        )
        return DaskHandle(runs, future, self.client, str(self.checkpoint_dir))

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
