"""The Dask executor: each run goes to a Dask worker, where it still runs as its own subprocess.

Results come back to the driver through the futures, so the driver alone writes the
database (SQLite keeps working with a cluster). A Dask worker that dies mid-run: the
scheduler reschedules the task elsewhere, or the driver retries the run up to
``--max-attempts``; a run finds its checkpoint where the checkpoint directory is shared.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

from distributed import Client, LocalCluster

from .local import LocalExecutor, Outcome

__all__ = ["DaskExecutor", "run_on_worker"]


class RunFailed(RuntimeError):
    pass


def run_on_worker(runs: list, checkpoint_dir: str, checkpoint_every: int) -> list[dict]:
    """The Dask task: one run (or seeds of one cell) as a subprocess of this worker; the
    results come back together when the process ends."""
    handle = LocalExecutor(Path(checkpoint_dir), checkpoint_every).submit([tuple(r) for r in runs])
    outcomes: dict[int, Outcome] = {}
    try:
        while not handle.done:
            outcomes.update(handle.poll())
            time.sleep(0.2)
        outcomes.update(handle.poll())
    finally:
        handle.cancel()
    failed = [o.error for o in outcomes.values() if not o.ok]
    if failed:
        raise RunFailed(failed[0])
    return [outcomes[r[0]].result for r in runs]


class DaskHandle:
    def __init__(self, run_ids: list[int], future):
        self.run_ids = list(run_ids)
        self.future = future
        self.episodes: dict[int, int] = {}  # per-episode progress stays on the worker
        self.open = set(self.run_ids)

    @property
    def done(self) -> bool:
        return not self.open

    def poll(self) -> list[tuple[int, Outcome]]:
        if not self.open or not self.future.done():
            return []
        self.open.clear()
        if self.future.status == "finished":
            return [(rid, Outcome(True, result)) for rid, result in zip(self.run_ids, self.future.result())]
        try:
            exc = self.future.exception()
        except Exception as e:  # cancelled, or the scheduler went away
            exc = e
        return [(rid, Outcome(False, error=f"dask task failed: {type(exc).__name__}: {exc}"))
                for rid in self.run_ids]

    def cancel(self) -> None:
        self.future.cancel()


class DaskExecutor:
    def __init__(self, checkpoint_dir: Path, checkpoint_every: int, *, scheduler: Optional[str] = None,
                 local_cluster: Optional[int] = None):
        self.checkpoint_dir = Path(checkpoint_dir).resolve()
        self.checkpoint_every = checkpoint_every
        self.cluster = None
        if local_cluster is not None:
            if local_cluster < 1:
                raise ValueError(f"--local-cluster must be at least 1, got {local_cluster}")
            # One thread per worker process: each holds one run's subprocess at a time.
            self.cluster = LocalCluster(n_workers=local_cluster, threads_per_worker=1, processes=True,
                                        dashboard_address=None, host="127.0.0.1")
            self.client = Client(self.cluster)
        else:
            self.client = Client(scheduler, timeout=30)
        self.attempt = 0

    def slots(self, requested: Optional[int]) -> int:
        threads = sum(self.client.nthreads().values()) or 1
        return requested if requested is not None else threads

    def submit(self, runs: list[tuple[int, str, dict]]) -> DaskHandle:
        self.attempt += 1
        future = self.client.submit(run_on_worker, [list(r) for r in runs], str(self.checkpoint_dir),
                                    self.checkpoint_every, key=f"tdterm-run-{runs[0][0]}-{self.attempt}",
                                    pure=False)
        return DaskHandle([r[0] for r in runs], future)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
