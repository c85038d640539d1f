"""``tdterm tasks``: every task a grid can name -- built in, from installed packages' entry
points, from modules named with ``--task-module``, and those a grid spec defines (``--spec``)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from tdterm.core.plugins import PluginError, load_plugins
from tdterm.core.task_table import task_rows
from tdterm.grids.grid import SpecError, load_spec
from tdterm_cli.common import fail
from tdterm_cli.config_command import ConfigFormat


def tasks(
    spec: Path | None = typer.Option(None, "--spec", help="Also list the tasks this grid spec defines or loads."),
    task_modules: list[str] | None = typer.Option(
        None, "--task-module", help="Import this module for its tasks (repeatable; see tdterm.core.plugins)."
    ),
    format: ConfigFormat = typer.Option(ConfigFormat.text, "--format", help="text, or a markdown table."),
    as_json: bool = typer.Option(False, "--json", is_flag=True, help="One JSON object per task, one a line."),
) -> None:
    """List the tasks a grid, `tdterm train` or a report can name: each one's source, simulator
    and env id, time limit (steps, and whether reaching it is a termination or a truncation),
    signs with their reward offsets, and the episode metrics its env reports."""

    try:
        load_plugins(task_modules or (), what="task")  # entry points too, and the modules named here
        if spec is not None:
            load_spec(spec)  # registers its [task.NAME] tables and imports its task_modules
    except (PluginError, SpecError) as exc:
        raise fail(str(exc))
    rows = task_rows()
    if as_json:
        for row in rows:
            typer.echo(json.dumps(row))
        return
    typer.echo(tasks_text(rows, format.value))


def _signs(row: dict) -> str:
    return ", ".join(s if s == "original" else f"{s} ({offset:+g})" for s, offset in row["signs"].items())


def tasks_text(rows: list[dict], format: str = "text") -> str:
    heads = ["task", "source", "simulator", "env id", "time limit", "signs (reward offset)", "metrics"]
    cells = [
        [
            r["task"] + (f" (Table {'I' * r['table']})" if r["table"] else ""),
            r["source"],
            r["backend"],
            r["env_id"],
            f"{r['max_steps']} steps, {r['time_limit']}",
            _signs(r),
            ", ".join(r["metrics"]) or "-",
        ]
        for r in rows
    ]
    if format == "markdown":
        lines = ["| " + " | ".join(heads) + " |", "|" + " --- |" * len(heads)]
        lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in cells]
        return "\n".join(lines)
    widths = [max(len(h), *(len(row[i]) for row in cells)) for i, h in enumerate(heads)]
    out = ["  ".join(h.ljust(w) for h, w in zip(heads, widths)).rstrip()]
    out += ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells]
    out.append(
        "time limit: terminal = reaching it ends an episode as a termination (the paper's simulations); "
        "bootstrap = as a truncation"
    )
    return "\n".join(out)
