"""The local executor: each run a subprocess on this machine, torch single-threaded in each."""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

__all__ = ["LocalExecutor", "Outcome", "LocalHandle"]


@dataclass
class Outcome:
    ok: bool
    result: Optional[dict] = None
    error: str = ""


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


class LocalHandle:
    """One worker process training one run or several seeds of one cell.

    :meth:`poll` hands back each run's outcome once: a run's result file appears the moment
    that run is done, while the others may still train."""

    def __init__(self, run_ids: list[int], proc: subprocess.Popen, progress_fd: int,
                 paths: list[dict[str, Path]], log: Path, spec: Path):
        self.run_ids = list(run_ids)
        self.proc = proc
        self.episodes = {rid: 0 for rid in self.run_ids}
        self.open = set(self.run_ids)  # runs without an outcome yet
        self._fd = progress_fd
        self._buffer = b""
        self._paths = dict(zip(self.run_ids, paths))
        self._log, self._spec = log, spec

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def done(self) -> bool:
        """The process has ended and every run's outcome was handed back."""
        return self._fd < 0 and not self.open

    def _read_progress(self) -> None:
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
                    self.episodes[self.run_ids[int(msg.get("member", 0))]] = int(msg["episode"])
                except (ValueError, KeyError, IndexError):
                    pass

    def _take_result(self, run_id: int) -> Optional[Outcome]:
        path = self._paths[run_id]["result"]
        if not path.exists():
            return None
        try:
            result = json.loads(path.read_text())
        except (OSError, ValueError):
            return None  # written atomically, so only a vanished file lands here
        path.unlink(missing_ok=True)
        return Outcome(True, result)

    def poll(self) -> list[tuple[int, Outcome]]:
        """Outcomes that arrived since the last poll; ``self.open`` is empty once all did."""
        self._read_progress()
        settled = []
        for run_id in sorted(self.open):
            outcome = self._take_result(run_id)
            if outcome is not None:
                settled.append((run_id, outcome))
                self.open.discard(run_id)
        code = self.proc.poll()
        if code is None or (not self.open and self._fd < 0):  # still running, or already settled
            return settled
        self._read_progress()
        self._close_fd()
        how = "exit code 0 without a result" if code == 0 else (
            f"killed by signal {-code}" if code < 0 else f"exit code {code}")
        for run_id in sorted(self.open):
            outcome = self._take_result(run_id) or Outcome(False, error=f"worker {how}\n{_tail(self._log)}")
            settled.append((run_id, outcome))
        self.open.clear()
        if all(o.ok for _, o in settled) and code == 0:
            for path in (self._log, self._spec):
                path.unlink(missing_ok=True)
        return settled

    def _close_fd(self) -> None:
        if self._fd >= 0:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = -1

    def cancel(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._close_fd()


class LocalExecutor:
    """Launches ``python -m tdterm.execution.worker`` per run (or per group of seeds of one
    cell), each run with its own checkpoint and result file."""

    def __init__(self, checkpoint_dir: Path, checkpoint_every: int):
        self.checkpoint_dir = Path(checkpoint_dir)
        self.checkpoint_every = checkpoint_every

    def paths(self, run_id: int, config_hash: str) -> dict[str, Path]:
        stem = self.checkpoint_dir / f"run-{run_id}-{config_hash}"
        return {"checkpoint": stem.with_suffix(".pt"), "result": stem.with_suffix(".result.json"),
                "log": stem.with_suffix(".log"), "spec": stem.with_suffix(".spec.json")}

    def submit(self, runs: list[tuple[int, str, dict]]) -> LocalHandle:
        """runs: (run id, config hash, config) of one run, or of seeds of one grid cell."""
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        paths = [self.paths(run_id, digest) for run_id, digest, _ in runs]
        for p in paths:
            p["result"].unlink(missing_ok=True)
        first = paths[0]  # the group's log and spec are named after its first run
        first["spec"].write_text(json.dumps({
            "runs": [{"config": config, "result": str(p["result"]), "checkpoint": str(p["checkpoint"])}
                     for (_, _, config), p in zip(runs, paths)],
            "checkpoint_every": self.checkpoint_every}))
        read_fd, write_fd = os.pipe()
        os.set_blocking(read_fd, False)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        env.setdefault("MUJOCO_GL", "disable")
        with open(first["log"], "ab") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "tdterm.execution.worker", str(first["spec"]),
                 "--progress-fd", str(write_fd)],
                stdin=subprocess.DEVNULL, stdout=log, stderr=log, pass_fds=(write_fd,), env=env,
                preexec_fn=_die_with_parent)
        os.close(write_fd)
        return LocalHandle([r[0] for r in runs], proc, read_fd, paths, first["log"], first["spec"])

    def close(self) -> None:
        pass
