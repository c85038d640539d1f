"""The Typer app. Heavy imports (torch, simulators) happen inside the commands that need them,
so ``tdterm --help`` answers at once."""

from __future__ import annotations

import json
import os
import sys
from typing import List, Optional

import typer

app = typer.Typer(
    name="tdterm",
    help="Terminal-value handling in TD learning: train runs, run grids, report the paper's tables.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Click's plain help: Typer's rich help shows every flag as "--json <bool>", which reads
    # as if it took a value (it does not: "--json true" is refused).
    rich_markup_mode=None,
)


@app.callback()
def _root() -> None:
    """Terminal-value handling in TD learning: train runs, run grids, report the paper's tables."""


class UsageError(Exception):
    """Bad input from the user: reported as one line, exit code 2."""


def fail(message: str) -> "typer.Exit":
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


def check_out(path):
    """An --out file that can be written: not a folder, in a folder that exists."""
    if path is None:
        return None
    if path.is_dir():
        raise fail(f"--out {str(path)!r} is a folder; give a file name")
    parent = path.parent
    if not parent.is_dir():
        raise fail(f"--out {str(path)!r}: the folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise fail(f"--out {str(path)!r} cannot be written (permission denied)")
    return path


def parse_sets(pairs: Optional[List[str]]) -> dict:
    overrides = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise UsageError(f"--set expects field=value, got {pair!r}")
        key, value = pair.split("=", 1)
        overrides[key.strip()] = value.strip()
    return overrides


def _stdout_for_results():
    """A handle on the real stdout, with fd 1 sent to stderr from now on.

    pybullet's C library writes to file descriptor 1 when it loads; results must not mix
    with that, so machine-readable output goes through a duplicate of the original fd 1.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    return os.fdopen(saved, "w")


@app.command()
def train(
    algo: str = typer.Option(..., "--algo", help="Learner: sac or ppo."),
    handler: str = typer.Option(..., "--handler", help="Terminal handler: zero, ignore or underest."),
    task: str = typer.Option(..., "--task", help="Task name, e.g. pendulum-mujoco."),
    sign: str = typer.Option("original", "--sign", help="Reward sign: positive, negative or original."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random number generator of the run."),
    episodes: int = typer.Option(2000, "--episodes", help="Training episodes."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Stop training at this many env steps."),
    test_episodes: int = typer.Option(100, "--test-episodes", help="Test episodes for the median."),
    truncation: str = typer.Option("terminal", "--truncation",
                                   help="terminal: a time-limit end is a termination (paper); bootstrap: a truncation."),
    lam: float = typer.Option(0.5, "--lam", help="The underest handler's lambda."),
    sets: Optional[List[str]] = typer.Option(None, "--set", help="Learner hyperparameter field=value (repeatable)."),
    as_json: bool = typer.Option(False, "--json", is_flag=True, help="Print one JSON object instead of a summary."),
) -> None:
    """Train one run, test its deterministic policy and print the result."""
    # One thread per process, as grid workers run: set before torch's OpenMP starts.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from tdterm.tasks import MissingExtraError
    from tdterm.training import RunConfig

    try:
        config = RunConfig(algo, handler, task, sign, seed, episodes, max_steps, test_episodes,
                           truncation, lam, parse_sets(sets))
        config.validate()
    except (ValueError, UsageError) as exc:
        raise fail(str(exc))
    from tdterm.training import budget_warnings

    for line in budget_warnings([config]):
        typer.echo(f"warning: {line}", err=True)
    out = _stdout_for_results() if as_json else sys.stdout
    from tdterm_cli.progress import train_with_progress

    try:
        result = train_with_progress(config)
    except MissingExtraError as exc:
        raise fail(str(exc))
    for line in budget_warnings([config], result):
        typer.echo(f"warning: {line}", err=True)
    if as_json:
        keys = ("test_median", "test_returns", "episodes", "env_steps", "train_seconds",
                "learning_curve", "status", "diverged_episode", "diverged_reason",
                "code_version", "config", "hyperparameters")
        out.write(json.dumps({k: getattr(result, k) for k in keys}) + "\n")
        out.flush()
        return
    from tdterm_cli.progress import print_result

    print_result(result)


def main() -> None:
    from tdterm_cli import grid_commands, report_commands  # noqa: F401  (register their commands)

    app()
