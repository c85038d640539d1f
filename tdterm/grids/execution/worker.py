"""Runs in their own process: ``python -P -m tdterm.grids.execution.worker SPEC.json``.

SPEC.json holds ``runs`` -- one entry per run, each with ``config`` (a RunConfig as a dict),
``result`` (where to write its result), ``checkpoint`` and ``attempt`` (the claim it trains
under) -- ``checkpoint_every``, and ``tensorboard`` (a folder for live event files, or absent).
With ``--keys-on-stdin`` the runs' keys come as a JSON list on standard input, never in a
file: each result file is sealed with its run's key (tdterm.grids.execution.seal).
Several runs in one spec are seeds of one grid cell, trained together (stacked SAC).
Progress goes as JSON lines to the file descriptor named by ``--progress-fd``, and so does a
failure (``{"error": ..., "retryable": ...}``) before the process exits non-zero; stdout is
sent to stderr at once, because pybullet's C library writes to file descriptor 1 when it
loads.

SIGTERM asks the worker to stop without losing work: each run still training saves its
checkpoint at its next episode end, and the process then exits with :data:`EXIT_STOPPED`
(tdterm.train.training.train_group's ``stop``). SIGKILL stops it at once.

The worker writes each run's result file (atomically) and never deletes anything: the
driver removes a run's result and checkpoint only once the result is committed to the
database, so no crash between the two loses a finished run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import traceback
from pathlib import Path

from tdterm.core.files import atomic_write_text
from tdterm.core.plugins import allow_plugins
from tdterm.core.resolve import check_run
from tdterm.core.runs import RunConfig
from tdterm.core.task_table import MissingExtraError
from tdterm.grids.execution.seal import seal

# Errors that fail the same way on every attempt: retrying them only repeats the cause.
NOT_RETRYABLE = (ImportError, SyntaxError)

EXIT_STOPPED = 75  # stopped on SIGTERM, every unfinished run checkpointed (EX_TEMPFAIL)


class ConfigError(ValueError):
    """A run's configuration cannot be trained (the spec check should have caught it)."""


def is_retryable(exc: BaseException) -> bool:
    if isinstance(exc, NOT_RETRYABLE + (ConfigError,)):
        return False
    return not isinstance(exc, MissingExtraError)


def run_spec(spec: dict, progress_fd: int | None = None, keys: list | None = None) -> list[dict]:
    """Train the spec's runs -- one, or several seeds of one cell together -- writing each
    run's result file the moment that run is done, sealed with that run's key (``keys``, in
    the order of the spec's runs; tdterm.grids.execution.seal)."""
    from tdterm.train.training import Stopped, train_group  # noqa: PLC0415  (loads numpy on first use)

    members = spec["runs"]
    if not isinstance(keys, list) or len(keys) != len(members) or not all(isinstance(k, str) for k in keys):
        raise ConfigError("the worker needs one key per run on its standard input (tdterm.grids.execution.seal)")
    allow_plugins(spec.get("allow_plugins") or [])  # the modules its driver was allowed to import
    try:
        configs = [RunConfig.from_dict(m["config"]) for m in members]
        for config in configs:
            check_run(config)
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc)) from exc
    parent = os.getppid()
    progress_file = os.fdopen(progress_fd, "w", buffering=1) if progress_fd is not None else None

    def on_episode(member: int, episode: int, steps: int, ret: float) -> None:
        if os.getppid() != parent:  # the driver is gone: stop rather than run unobserved
            raise SystemExit(3)
        if progress_file is not None:
            progress_file.write(json.dumps({"member": member, "episode": episode, "steps": steps}) + "\n")

    def on_result(member: int, result) -> None:
        entry = members[member]
        if entry.get("result"):
            sealed = seal(result.to_dict(), keys[member], str(entry.get("attempt") or ""))
            atomic_write_text(Path(entry["result"]), json.dumps(sealed))

    checkpoints = [Path(m["checkpoint"]) if m.get("checkpoint") else None for m in members]
    asked = []
    signal.signal(signal.SIGTERM, lambda signum, frame: asked.append(signum))
    try:
        results = train_group(
            configs,
            progress=on_episode,
            checkpoint_paths=checkpoints,
            checkpoint_every=int(spec.get("checkpoint_every") or 0),
            checkpoint_seconds=float(spec.get("checkpoint_seconds") or 0.0),
            on_result=on_result,
            tensorboard=Path(spec["tensorboard"]) if spec.get("tensorboard") else None,
            stop=lambda: bool(asked),
        )
    except Stopped:
        raise SystemExit(EXIT_STOPPED) from None
    return [r.to_dict() for r in results]


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("spec", type=Path)
    parser.add_argument("--progress-fd", type=int)
    parser.add_argument("--keys-on-stdin", action="store_true", help="read the runs' keys (JSON) from stdin")
    args = parser.parse_args()
    keys = None
    if args.keys_on_stdin:
        try:
            keys = json.loads(sys.stdin.read() or "null")
        except ValueError:
            keys = None
    sys.stdout.flush()
    os.dup2(2, 1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        run_spec(json.loads(args.spec.read_text()), args.progress_fd, keys)
    except SystemExit:
        raise
    except BaseException as exc:
        traceback.print_exc()
        if args.progress_fd is not None:
            message = {"error": f"{type(exc).__name__}: {exc}", "retryable": is_retryable(exc)}
            try:
                os.write(args.progress_fd, ("\n" + json.dumps(message) + "\n").encode())
            except OSError:
                pass
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
