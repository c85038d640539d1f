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
    def __init__(self, run_id: int, proc: subprocess.Popen, progress_fd: int, result: Path,
                 log: Path, spec: Path):
        self.run_id = run_id
        self.proc = proc
        self.episodes = 0
        self._fd = progress_fd
        self._buffer = b""
        self._result, self._log, self._spec = result, log, spec

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read_progress(self) -> None:
        while True:
            try:
                chunk = os.read(self._fd, 65536)
            except BlockingIOError:
                return
            except OSError:
                return
            if not chunk:
                return
            self._buffer += chunk
            *lines, self._buffer = self._buffer.split(b"\n")
            for line in lines:
                try:
                    self.episodes = int(json.loads(line)["episode"])
                except (ValueError, KeyError):
                    pass

    def poll(self) -> Optional[Outcome]:
        self._read_progress()
        code = self.proc.poll()
        if code is None:
            return None
        self._read_progress()
        os.close(self._fd)
        try:
            if code == 0 and self._result.exists():
                result = json.loads(self._result.read_text())
                return Outcome(True, result)
            how = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
            return Outcome(False, error=f"worker {how}\n{_tail(self._log)}")
        finally:
            if code == 0:
                for path in (self._result, self._log, self._spec):
                    path.unlink(missing_ok=True)

    def cancel(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        try:
            os.close(self._fd)
        except OSError:
            pass


class LocalExecutor:
    """Launches each run as ``python -m tdterm.execution.worker`` with its own checkpoint."""

    def __init__(self, checkpoint_dir: Path, checkpoint_every: int):
        self.checkpoint_dir = Path(checkpoint_dir)
        self.checkpoint_every = checkpoint_every

    def paths(self, run_id: int, config_hash: str) -> dict[str, Path]:
        stem = self.checkpoint_dir / f"run-{run_id}-{config_hash}"
        return {"checkpoint": stem.with_suffix(".pt"), "result": stem.with_suffix(".result.json"),
                "log": stem.with_suffix(".log"), "spec": stem.with_suffix(".spec.json")}

    def submit(self, run_id: int, config_hash: str, config: dict) -> LocalHandle:
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        paths = self.paths(run_id, config_hash)
        paths["result"].unlink(missing_ok=True)
        paths["spec"].write_text(json.dumps({
            "config": config, "result": str(paths["result"]), "checkpoint": str(paths["checkpoint"]),
            "checkpoint_every": self.checkpoint_every}))
        read_fd, write_fd = os.pipe()
        os.set_blocking(read_fd, False)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        env.setdefault("MUJOCO_GL", "disable")
        with open(paths["log"], "ab") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "tdterm.execution.worker", str(paths["spec"]),
                 "--progress-fd", str(write_fd)],
                stdin=subprocess.DEVNULL, stdout=log, stderr=log, pass_fds=(write_fd,), env=env,
                preexec_fn=_die_with_parent)
        os.close(write_fd)
        return LocalHandle(run_id, proc, read_fd, paths["result"], paths["log"], paths["spec"])

    def close(self) -> None:
        pass
