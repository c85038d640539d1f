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


def run_on_worker(run_id: int, config_hash: str, config: dict, checkpoint_dir: str,
                  checkpoint_every: int) -> dict:
    """The Dask task: one run as a subprocess of this worker, its result handed back."""
    handle = LocalExecutor(Path(checkpoint_dir), checkpoint_every).submit(run_id, config_hash, config)
    try:
        while True:
            outcome = handle.poll()
            if outcome is not None:
                break
            time.sleep(0.2)
    finally:
        handle.cancel()
    if not outcome.ok:
        raise RunFailed(outcome.error)
    return outcome.result


class DaskHandle:
    def __init__(self, run_id: int, future):
        self.run_id = run_id
        self.future = future
        self.episodes = 0  # per-episode progress stays on the worker

    def poll(self) -> Optional[Outcome]:
        if not self.future.done():
            return None
        if self.future.status == "finished":
            return Outcome(True, self.future.result())
        try:
            exc = self.future.exception()
        except Exception as e:  # cancelled, or the scheduler went away
            exc = e
        return Outcome(False, error=f"dask task failed: {type(exc).__name__}: {exc}")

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

    def submit(self, run_id: int, config_hash: str, config: dict) -> DaskHandle:
        self.attempt += 1
        future = self.client.submit(run_on_worker, run_id, config_hash, config, str(self.checkpoint_dir),
                                    self.checkpoint_every, key=f"tdterm-run-{run_id}-{self.attempt}",
                                    pure=False)
        return DaskHandle(run_id, future)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
