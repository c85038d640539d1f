"""The launching options `run` and `resume` share, written once: :func:`launch_options` adds
them to a command and hands it one checked :class:`tdterm.grids.launch.Launch`. Each executor's own
options come from its registry entry (tdterm.grids.execution.base.EXECUTORS): a new executor needs
no edit here."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Optional

import typer

from tdterm.grids.execution.base import EXECUTORS
from tdterm.grids.launch import Launch, LaunchError, check_launch
from tdterm_cli.common import fail

_SHARED = [
    ("workers", Optional[int], None, typer.Option("--workers", help="Runs at once (default: the core count).")),
    ("max_attempts", int, 3, typer.Option("--max-attempts", help="Attempts per run before it stays failed.")),
    ("checkpoint_dir", Optional[Path], None,
     typer.Option("--checkpoint-dir", help="Where runs checkpoint (default: beside the database).")),
    ("checkpoint_every", int, 25, typer.Option("--checkpoint-every", help="Checkpoint every K episodes (0: never).")),
    ("checkpoint_seconds", float, 60.0, typer.Option(
        "--checkpoint-seconds",
        help="At most one checkpoint a run in this many seconds of wall time (runs of very short episodes "
        "would otherwise spend their time saving); 0: every K episodes.")),
    ("executor", str, "local", typer.Option(
        "--executor", help="Where runs train: " + "; ".join(f"{e.name} ({e.help})" for e in EXECUTORS.values()) + ".")),
    ("stale_after", float, 300.0,
     typer.Option("--stale-after", help="Seconds without a heartbeat before a running run is taken back.")),
    ("seed_batch", int, 1, typer.Option(
        "--seed-batch",
        help="Train up to N seeds of one SAC grid cell together in one process (stacked networks: faster per "
        "seed, most with precision=bf16; each seed's numbers are unchanged).")),
    ("stack", Optional[int], None, typer.Option(
        "--stack",
        help="Train up to N SAC runs of one task and learner setting together in one process, across cells "
        "(handlers, signs, lambdas, seeds, budgets; each run's numbers are unchanged). Default: up to 8, "
        "fewer where the grid would not fill --workers processes; 1: one run a process.",
        show_default=False)),
    ("until", Optional[str], None, typer.Option(
        "--until",
        help="Stop by this time: a clock time HH:MM (the next one) or a duration (45m, 2.5h). A process "
        "whose runs this CPU's rates say cannot finish by then is not started; at the time, running runs "
        "save their checkpoints at their next episode end and go back to pending (exit 0; tdterm resume "
        "continues). For a session or an allocation with an end: no core spends its time on work that "
        "would be cut off.",
        show_default=False)),
    ("tensorboard", Optional[Path], None, typer.Option(
        "--tensorboard",
        help="Also write each run's per-episode diagnostics live as TensorBoard event files under this "
        "folder, one subfolder per run (the 'tensorboard' extra).")),
]  # fmt: skip

# Every executor's own options, once each (two executors may share a name).
_EXECUTOR_OPTIONS = {o.name: o for e in EXECUTORS.values() for o in e.options}


def _parameters() -> list[inspect.Parameter]:
    params = [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=Annotated[kind, option])
        for name, kind, default, option in _SHARED
    ]
    for o in _EXECUTOR_OPTIONS.values():
        option = typer.Option("--" + o.name.replace("_", "-"), help=o.help)
        params.append(
            inspect.Parameter(
                o.name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=Annotated[o.type | None, option]
            )  # fmt: skip
        )
    return params


def launch_options(command: Callable) -> Callable:
    """``command(..., launch)`` as a Typer command with every launching option; it is called
    with the options checked into one Launch (a bad one: one line, exit 2, nothing touched)."""

    signature = inspect.signature(command, eval_str=True)
    own = [p for p in signature.parameters.values() if p.name != "launch"]
    added = _parameters()

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        shared = {name: kwargs.pop(name) for name, *_ in _SHARED}
        executor_options = {name: kwargs.pop(name) for name in _EXECUTOR_OPTIONS}
        try:
            launch, notes = check_launch(Launch(**shared, executor_options=executor_options))
        except LaunchError as exc:
            raise fail(str(exc))
        for note in notes:
            typer.echo(note, err=True)
        return command(*args, launch=launch, **kwargs)

    wrapper.__signature__ = signature.replace(parameters=own + added)
    wrapper.__annotations__ = {**{p.name: p.annotation for p in own}, **{p.name: p.annotation for p in added}}
    return wrapper
