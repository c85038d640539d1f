"""How a grid is launched: the options `tdterm run` and `tdterm resume` share (:class:`Launch`),
checked before a database is touched (:func:`check_launch`), and the executor they build
(:func:`make_executor`, from :data:`tdterm.grids.execution.base.EXECUTORS`: an executor's own options
are declared in its registry entry, so a new executor needs no edit here or in the CLI)."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tdterm.grids.execution.base import EXECUTORS, load_executor
from tdterm.train.tensorboard import EXTRA_HINT, available

__all__ = [
    "Launch",
    "LaunchError",
    "WORKERS_PER_CORE",
    "check_launch",
    "default_checkpoint_dir",
    "make_executor",
    "parse_until",
]

# More processes than this per core only thrash: each run holds one core (torch, one thread).
WORKERS_PER_CORE = 4


class LaunchError(ValueError):
    """A launch option that cannot work: one line for the user, nothing touched yet."""


@dataclass(frozen=True)
class Launch:
    """The launching options of `run` and `resume`."""

    workers: int | None = None  # runs at once (None: what the executor holds)
    max_attempts: int = 3
    checkpoint_dir: Path | None = None  # None: beside the database
    checkpoint_every: int = 25
    checkpoint_seconds: float = 60.0
    executor: str = "local"
    executor_options: Mapping[str, Any] = field(default_factory=dict)  # the executor's own, by name
    stale_after: float = 300.0
    seed_batch: int = 1
    stack: int | None = None  # None: chosen from the grid and the workers (tdterm.grids.estimate.choose_stack)
    tensorboard: Path | None = None
    until: str | None = None  # --until: a clock time (HH:MM, the next one) or a duration (90m, 2.5h)


def parse_until(text: str, now: float | None = None) -> float:
    """``--until``'s time as epoch seconds: a clock time ``HH:MM`` (local, the next such
    moment) or a duration from now (``45m``, ``2.5h``, ``90s``); LaunchError otherwise."""
    import datetime  # noqa: PLC0415

    now = time.time() if now is None else now
    text = text.strip()
    clock = re.fullmatch(r"([01]?\d|2[0-3]):([0-5]\d)", text)
    if clock:
        today = datetime.datetime.fromtimestamp(now)
        at = today.replace(hour=int(clock[1]), minute=int(clock[2]), second=0, microsecond=0)
        if at.timestamp() <= now:
            at += datetime.timedelta(days=1)
        return at.timestamp()
    span = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(s|m|h)", text)
    if span and float(span[1]) > 0:
        return now + float(span[1]) * {"s": 1, "m": 60, "h": 3600}[span[2]]
    raise LaunchError(f"--until must be a clock time HH:MM or a duration such as 45m or 2.5h, got {text!r}")


def check_launch(launch: Launch) -> tuple[Launch, list[str]]:
    """Every option checked (LaunchError), and the workers capped for the local executor:
    (the launch to use, notes to show)."""
    x = launch
    if x.seed_batch < 1:
        raise LaunchError(f"--seed-batch must be at least 1, got {x.seed_batch}")
    if x.stack is not None and x.stack < 1:
        raise LaunchError(f"--stack must be at least 1, got {x.stack}")
    if x.stack is not None and x.stack > 1 and x.seed_batch > 1:
        raise LaunchError("give --seed-batch (seeds of one cell) or --stack (runs across cells), not both")
    if x.workers is not None and x.workers < 1:
        raise LaunchError(f"--workers must be at least 1, got {x.workers}")
    if x.until is not None:
        parse_until(x.until)
    if x.max_attempts < 1:
        raise LaunchError(f"--max-attempts must be at least 1, got {x.max_attempts}")
    if x.checkpoint_every < 0:
        raise LaunchError(f"--checkpoint-every must be 0 (never) or more, got {x.checkpoint_every}")
    if not (math.isfinite(x.checkpoint_seconds) and x.checkpoint_seconds >= 0):
        raise LaunchError(f"--checkpoint-seconds must be 0 or more seconds, got {x.checkpoint_seconds}")
    if not (math.isfinite(x.stale_after) and x.stale_after > 0):
        raise LaunchError(f"--stale-after must be a positive number of seconds, got {x.stale_after}")
    entry = EXECUTORS.get(x.executor)
    if entry is None:
        raise LaunchError(f"unknown executor {x.executor!r}; known: {', '.join(EXECUTORS)}")
    given = {k: v for k, v in x.executor_options.items() if v is not None}
    foreign = [k for k in given if k not in entry.option_names]
    if foreign:
        owners = sorted({e.name for e in EXECUTORS.values() for k in foreign if k in e.option_names})
        flags = " and ".join("--" + k.replace("_", "-") for k in foreign)
        raise LaunchError(f"{flags} need{'s' if len(foreign) == 1 else ''} --executor {' or '.join(owners) or '?'}")
    if entry.check is not None:
        try:
            entry.check(given)
        except ValueError as exc:
            raise LaunchError(str(exc)) from None
    if x.tensorboard is not None:
        check_tensorboard(x.tensorboard)
    notes = []
    if x.executor == "local" and x.workers is not None:
        cap = WORKERS_PER_CORE * (os.cpu_count() or 1)
        if x.workers > cap:
            notes.append(f"--workers {x.workers} capped at {cap} ({WORKERS_PER_CORE} per core: each run holds a core)")
            x = dataclasses.replace(x, workers=cap)
    return dataclasses.replace(x, executor_options=given), notes


def check_checkpoint_dir(path: Path) -> Path:
    """The checkpoint folder exists (or can be made) and takes files, checked before any run
    is claimed: a run must never be left 'running' because its folder was unusable."""
    if path.exists() and not path.is_dir():
        raise LaunchError(f"--checkpoint-dir {str(path)!r} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise LaunchError(f"cannot write checkpoints to {str(path)!r}: {exc.strerror or exc}") from None
    return path


def check_tensorboard(path: Path) -> Path:
    """The TensorBoard folder (made, never a chain of folders) and the extra it needs."""

    if not available():
        raise LaunchError(EXTRA_HINT)
    if path.exists() and not path.is_dir():
        raise LaunchError(f"--tensorboard {str(path)!r} is a file, not a folder")
    # The folder, or the folder it goes in, must exist and be writable: checked before the
    # database is written, so that a bad path is one line, not a run failed in every attempt.
    folder = path if path.exists() else path.absolute().parent
    if not folder.is_dir():
        raise LaunchError(f"--tensorboard {str(path)!r}: the folder {str(folder)!r} does not exist")
    try:
        path.mkdir(exist_ok=True)
        probe = path / f".tdterm-write-check-{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise LaunchError(f"--tensorboard {str(path)!r} cannot be written: {exc.strerror}") from None
    return path


def default_checkpoint_dir(store) -> Path:
    """``DB.checkpoints`` beside an SQLite file; ``tdterm-checkpoints`` for a server database."""
    if store.path is not None:
        return store.path.with_name(store.path.name + ".checkpoints")
    return Path("tdterm-checkpoints")


def make_executor(store, launch: Launch):
    """The launch's executor, its checkpoint folder checked: LaunchError for a bad option, a
    missing extra or a cluster that cannot be reached."""
    checkpoint_dir = check_checkpoint_dir(launch.checkpoint_dir or default_checkpoint_dir(store))
    options = dict(launch.executor_options)
    if launch.tensorboard is not None:
        options["tensorboard"] = launch.tensorboard
    options["checkpoint_seconds"] = launch.checkpoint_seconds
    try:
        return load_executor(launch.executor, checkpoint_dir, launch.checkpoint_every, **options)
    except (ImportError, ValueError) as exc:
        raise LaunchError(str(exc)) from None
    except Exception as exc:  # OSError, TimeoutError, distributed's CommClosedError ...
        first = str(exc).splitlines()[0] if str(exc) else ""
        where = EXECUTORS[launch.executor].where(launch.executor_options)
        raise LaunchError(f"cannot reach {where}: {type(exc).__name__}: {first}") from None
