"""``tdterm train``: one run, trained and tested in this process."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import typer

from tdterm.core.files import atomic_write
from tdterm.core.machine import resolve_precision
from tdterm.core.plugins import PluginError, allow_plugins, load_plugins
from tdterm.core.resolve import budget_warnings, check_run
from tdterm.core.runs import RunConfig
from tdterm.core.task_table import MissingExtraError, get_task
from tdterm.train.tensorboard import EXTRA_HINT, available
from tdterm_cli.common import UsageError, fail, parse_sets, stdout_for_results


def train(
    algo: str = typer.Option(..., "--algo", help="Learner: sac or ppo."),
    handler: str = typer.Option(..., "--handler", help="Terminal handler: zero, ignore or underest."),
    task: str = typer.Option(..., "--task", help="Task name, e.g. pendulum-mujoco (tdterm tasks lists them)."),
    sign: str = typer.Option("original", "--sign", help="Reward sign: positive, negative or original."),
    seed: int = typer.Option(0, "--seed", help="Seed of every random number generator of the run."),
    episodes: int = typer.Option(2000, "--episodes", help="Training episodes."),
    max_steps: int | None = typer.Option(None, "--max-steps", help="Stop training at this many env steps."),
    test_episodes: int = typer.Option(100, "--test-episodes", help="Test episodes for the median."),
    truncation: str | None = typer.Option(
        None,
        "--truncation",
        help="terminal: a time-limit end is a termination (paper); bootstrap: a truncation. "
        "Default: the task's own (terminal for the paper's tasks, bootstrap for swing-chain).",
    ),
    lam: float = typer.Option(0.5, "--lam", help="The underest handler's lambda."),
    sets: list[str] | None = typer.Option(
        None, "--set", help="Learner hyperparameter field=value (repeatable; tdterm config ALGO lists the fields)."
    ),
    as_json: bool = typer.Option(False, "--json", is_flag=True, help="Print one JSON object instead of a summary."),
    handler_modules: list[str] | None = typer.Option(
        None, "--handler-module", help="Import this module for its handlers (repeatable; see tdterm.core.plugins)."
    ),
    task_modules: list[str] | None = typer.Option(
        None, "--task-module", help="Import this module for its tasks (repeatable; see tdterm.core.plugins)."
    ),
    tensorboard: Path | None = typer.Option(
        None,
        "--tensorboard",
        help="Also write the run's diagnostics live as TensorBoard event files under this folder.",
    ),
    policy_out: Path | None = typer.Option(
        None, "--policy-out", help="Save the final policy to this file (torch.load(..., weights_only=True) reads it)."
    ),
) -> None:
    """Train one run, test its deterministic policy and print the result."""
    # One thread per process, as grid workers run: set before torch's OpenMP starts.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    allow_plugins([*(handler_modules or ()), *(task_modules or ())])  # named on this command line: consent
    try:
        if truncation is None:
            load_plugins(task_modules or (), what="task")
            truncation = get_task(task).default_truncation
        overrides = parse_sets(sets)
        if overrides.get("precision") == "auto":  # resolved here: the run stores what it trained in
            overrides["precision"] = resolve_precision("auto")
        config = RunConfig(
            algo, handler, task, sign, seed, episodes, max_steps, test_episodes, truncation, lam, overrides,
            tuple(handler_modules or ()), None, tuple(task_modules or ()),
        )  # fmt: skip
        check_run(config)
    except (ValueError, UsageError, PluginError) as exc:
        raise fail(str(exc))
    if tensorboard is not None:
        if not available():
            raise fail(EXTRA_HINT)

    for line in budget_warnings([config]):
        typer.echo(f"warning: {line}", err=True)
    out = stdout_for_results() if as_json else sys.stdout
    from tdterm_cli.progress import train_with_progress  # noqa: PLC0415  (loads rich on first use)

    try:
        result = train_with_progress(config, tensorboard=tensorboard)
    except MissingExtraError as exc:
        raise fail(str(exc))
    if policy_out is not None and result.policy is not None:
        atomic_write(policy_out, lambda f: f.write(result.policy))
    for line in budget_warnings([config], result):
        typer.echo(f"warning: {line}", err=True)
    if as_json:
        keys = (
            "test_median",
            "test_returns",
            "episodes",
            "env_steps",
            "train_seconds",
            "learning_curve",
            "status",
            "diverged_episode",
            "diverged_reason",
            "code_version",
            "config",
            "hyperparameters",
            "handler_source",
            "diagnostics",
            "provenance",
        )
        out.write(json.dumps({k: getattr(result, k) for k in keys}) + "\n")
        out.flush()
        return
    from tdterm_cli.progress import print_result  # noqa: PLC0415  (loads rich on first use)

    print_result(result)
