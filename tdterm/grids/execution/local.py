"""The local executor: each run a subprocess on this machine, torch single-threaded in each."""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
from pathlib import Path
from typing import IO, cast

from tdterm.core.files import atomic_write_text, fsync_dir, remove_stale_temps
from tdterm.core.plugins import allowed
from tdterm.core.process import module_command
from tdterm.grids.execution.base import CONFIG_HASH, Outcome, RunSpec
from tdterm.grids.execution.seal import is_sealed

__all__ = ["LocalExecutor", "Outcome", "LocalHandle", "read_result", "remove_run_files"]


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    # A driver killed with SIGKILL takes its runs with it (Linux); resume restarts them.
    os.setsid()
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _tail(path: Path, limit: int = 4000) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - limit))
            return f.read().decode(errors="replace")
    except OSError:
        return ""


def read_result(path: Path, config: dict, key: str) -> dict | None:
    """The result stored at ``path`` if it is a complete result of ``config`` sealed with the
    run's ``key`` (tdterm.grids.execution.seal: a run that finished, but whose result never reached
    the database), else None."""
    try:
        result = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None  # results are written atomically, so only a missing or foreign file lands here
    if not isinstance(result, dict) or result.get("config") != config or "test_median" not in result:
        return None
    return result if is_sealed(result, key) else None


def refuse_foreign_result(path: Path, config: dict, key: str) -> None:
    """A result file at ``path`` that is not this run's sealed result (planted, from another
    database, or from a tdterm before seals) is moved aside to ``NAME.refused``, never read."""
    if path.is_symlink() or path.exists():
        # Read again, not trusting the caller's miss: another copy of the run (a rescheduled
        # Dask task) may have just renamed its sealed result into place.
        if read_result(path, config, key) is None:
            os.replace(path, path.with_name(path.name + ".refused"))


def remove_run_files(paths: dict[str, Path]) -> None:
    """A committed run's result file and checkpoint (and their temporary files), durably."""
    for key in ("result", "checkpoint"):
        paths[key].unlink(missing_ok=True)
        remove_stale_temps(paths[key])
    fsync_dir(paths["result"].parent)


def worker_command() -> list[str]:
    """The worker's command line. ``-P`` (Python 3.11+) keeps the working folder off
    ``sys.path``, so a ``tdterm/`` folder there (a checkout) cannot shadow the installed
    package; the worker also starts in its checkpoint folder, for Python 3.10."""

    return module_command("tdterm.grids.execution.worker")


class LocalHandle:
    """One worker process training one run or several seeds of one cell.

    :meth:`poll` hands back each run's outcome once: a run's result file appears the moment
    that run is done, while the others may still train. A result handed back stays on disk
    until :meth:`settle` -- called once the database holds it."""

    def __init__(
        self,
        run_ids: list[int],
        proc: subprocess.Popen | None,
        progress_fd: int,
        paths: list[dict[str, Path]],
        configs: list[dict],
        keys: list[str],
        log: Path,
        spec: Path,
        ready: dict[int, dict] | None = None,
    ):
        self.run_ids = list(run_ids)
        # The worker's member index -> run id (progress lines): the runs it trains, in order.
        self._members = [rid for rid in self.run_ids if rid not in (ready or {})]
        self.proc = proc
        self.episodes = {rid: 0 for rid in self.run_ids}
        self.steps = {rid: 0 for rid in self.run_ids}
        self.open = set(self.run_ids)  # runs without an outcome yet
        self._fd = progress_fd
        self._buffer = b""
        self._paths = dict(zip(self.run_ids, paths))
        self._configs = dict(zip(self.run_ids, configs))
        self._keys = dict(zip(self.run_ids, keys))
        self._log, self._spec = log, spec
        self._ready = dict(ready or {})  # results found on disk at submit: no training needed
        self._error: dict | None = None  # the failure the worker reported, if any

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    @property
    def done(self) -> bool:
        """The process has ended and every run's outcome was handed back."""
        return self._fd < 0 and not self.open

    def _read_progress(self) -> None:
        if self._fd < 0:
            return
        while True:
            try:
                chunk = os.read(self._fd, 65536)
            except (BlockingIOError, OSError):
                return
            if not chunk:
                return
            self._buffer += chunk
            *lines, self._buffer = self._buffer.split(b"\n")
            for line in lines:
                try:
                    msg = json.loads(line)
                    if "error" in msg:
                        self._error = msg
                        continue
                    rid = self._members[int(msg.get("member", 0))]
                    self.episodes[rid] = int(msg["episode"])
                    self.steps[rid] = int(msg.get("steps", 0))
                except (ValueError, KeyError, IndexError, TypeError, AttributeError):
                    pass

    def _take_result(self, run_id: int) -> Outcome | None:
        if run_id in self._ready:
            return Outcome(True, self._ready.pop(run_id))
        result = read_result(self._paths[run_id]["result"], self._configs[run_id], self._keys[run_id])
        return None if result is None else Outcome(True, result)

    def poll(self) -> list[tuple[int, Outcome]]:
        """Outcomes that arrived since the last poll; ``self.open`` is empty once all did."""
        self._read_progress()
        settled = []
        for run_id in sorted(self.open):
            outcome = self._take_result(run_id)
            if outcome is not None:
                settled.append((run_id, outcome))
                self.open.discard(run_id)
        code = 0 if self.proc is None else self.proc.poll()
        if code is None or (not self.open and self._fd < 0):  # still running, or already settled
            return settled
        self._read_progress()
        self._close_fd()
        how = (
            "exit code 0 without a result"
            if code == 0
            else (f"killed by signal {-code}" if code < 0 else f"exit code {code}")
        )
        retryable = True if self._error is None else bool(self._error.get("retryable", True))
        cause = "" if self._error is None else f"{self._error['error']}\n"
        for run_id in sorted(self.open):
            outcome = self._take_result(run_id) or Outcome(
                False, error=f"worker {how}: {cause}{_tail(self._log)}", retryable=retryable
            )
            settled.append((run_id, outcome))
        self.open.clear()
        if all(o.ok for _, o in settled) and code == 0:
            for path in (self._log, self._spec):
                path.unlink(missing_ok=True)
        return settled

    def settle(self, run_id: int) -> None:
        """The database holds this run's result now: remove its result file and checkpoint."""
        if run_id in self._paths:
            remove_run_files(self._paths[run_id])

    def _close_fd(self) -> None:
        if self._fd >= 0:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = -1

    def stop(self) -> None:
        """Ask the worker to checkpoint each unfinished run at its next episode end and exit
        (SIGTERM; tdterm.grids.execution.worker); :meth:`poll` sees it end."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()

    def cancel(self) -> None:
        """Stop the worker now (SIGKILL): its runs lose the work since their last checkpoint."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._close_fd()


class LocalExecutor:
    """Launches ``python -P -m tdterm.grids.execution.worker`` per run (or per group of seeds of one
    cell), each run with its own checkpoint and result file."""

    def __init__(
        self,
        checkpoint_dir: Path,
        checkpoint_every: int,
        tensorboard: Path | None = None,
        checkpoint_seconds: float = 0.0,
    ):
        # Absolute: workers start in this folder, and the paths in their specs must not move.
        self.checkpoint_dir = Path(checkpoint_dir).absolute()
        self.checkpoint_every = checkpoint_every
        self.checkpoint_seconds = checkpoint_seconds  # the least wall time between two checkpoints
        self.tensorboard = None if tensorboard is None else Path(tensorboard).absolute()

    def paths(self, run_id: int, config_hash: str) -> dict[str, Path]:
        # Built only from checked values: a file name of a run never leaves the folder.
        if isinstance(run_id, bool) or not isinstance(run_id, int) or not CONFIG_HASH.fullmatch(str(config_hash)):
            raise ValueError(f"not a run's identity: id {run_id!r}, config hash {config_hash!r}")
        stem = self.checkpoint_dir / f"run-{run_id}-{config_hash}"
        return {
            "checkpoint": stem.with_suffix(".pt"),
            "result": stem.with_suffix(".result.json"),
            "log": stem.with_suffix(".log"),
            "spec": stem.with_suffix(".spec.json"),
        }

    def submit(self, runs: list[RunSpec]) -> LocalHandle:
        """runs: (run id, config hash, config, sealing) of one run, or of seeds of one grid
        cell; sealing: {"key", "attempt"} (tdterm.grids.execution.seal), given to the worker on its
        standard input, never written to the folder.

        A run whose complete result is already on disk (it finished, but the database never
        got it: a failed commit, a driver killed in between) is handed back from that file,
        not trained again -- if the file is sealed with the run's key; any other file there
        is moved aside (``.refused``) and the run trains."""
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        paths = [self.paths(run_id, digest) for run_id, digest, _, _ in runs]
        configs = [config for _, _, config, _ in runs]
        keys = [str(sealing["key"]) for _, _, _, sealing in runs]
        ready = {}
        for (run_id, _, config, sealing), p in zip(runs, paths):
            for name in ("checkpoint", "result", "spec"):
                remove_stale_temps(p[name])  # left by a killed writer
            result = read_result(p["result"], config, sealing["key"])
            if result is not None:
                ready[run_id] = result
            else:
                refuse_foreign_result(p["result"], config, sealing["key"])
        training = [(r, p) for r, p in zip(runs, paths) if r[0] not in ready]
        run_ids = [r[0] for r in runs]
        if not training:
            first = paths[0]
            return LocalHandle(run_ids, None, -1, paths, configs, keys, first["log"], first["spec"], ready)
        first = training[0][1]  # the group's log and spec are named after its first run trained
        atomic_write_text(
            first["spec"],
            json.dumps(
                {
                    "runs": [
                        {
                            "config": config,
                            "result": str(p["result"]),
                            "checkpoint": str(p["checkpoint"]),
                            "attempt": sealing.get("attempt"),
                        }
                        for (_, _, config, sealing), p in training
                    ],
                    "checkpoint_every": self.checkpoint_every,
                    "checkpoint_seconds": self.checkpoint_seconds,
                    "allow_plugins": list(allowed()),  # the consent this driver was given
                    **({"tensorboard": str(self.tensorboard)} if self.tensorboard is not None else {}),
                }
            ),
        )
        read_fd, write_fd = os.pipe()
        os.set_blocking(read_fd, False)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        env.setdefault("MUJOCO_GL", "disable")
        try:
            with open(first["log"], "ab") as log:
                proc = subprocess.Popen(
                    [*worker_command(), str(first["spec"]), "--progress-fd", str(write_fd), "--keys-on-stdin"],
                    stdin=subprocess.PIPE,
                    stdout=log,
                    stderr=log,
                    pass_fds=(write_fd,),
                    env=env,
                    cwd=self.checkpoint_dir,
                    preexec_fn=_die_with_parent,
                )
        except BaseException:
            os.close(read_fd)
            raise
        finally:
            os.close(write_fd)
        try:  # the keys of the runs it trains, in the spec's order (a few hundred bytes)
            stdin = cast(IO[bytes], proc.stdin)  # opened with stdin=PIPE above
            stdin.write(json.dumps([s["key"] for (_, _, _, s), _ in training]).encode())
            stdin.close()
        except OSError:
            pass  # the worker is already gone: poll reports how it ended
        return LocalHandle(run_ids, proc, read_fd, paths, configs, keys, first["log"], first["spec"], ready)

    def slots(self, requested: int | None) -> int:
        return requested if requested is not None else (os.cpu_count() or 1)

    def close(self) -> None:
        pass
