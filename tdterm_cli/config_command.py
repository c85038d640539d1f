"""``tdterm config ALGORITHM``: a learner's hyperparameters -- field, default, range and what
each does -- from the one place they are written (tdterm.core.hyperparameters)."""

from __future__ import annotations

from enum import Enum

import typer

from tdterm.core.algorithms import ALGORITHMS
from tdterm.core.hyperparameters import DEFAULTS, fields_table
from tdterm_cli.common import fail


class ConfigFormat(str, Enum):
    text = "text"
    markdown = "markdown"


def config(
    algorithm: str = typer.Argument(..., help="An algorithm of the registry: sac or ppo."),
    format: ConfigFormat = typer.Option(ConfigFormat.text, "--format", help="text, or a markdown table."),
) -> None:
    """Show an algorithm's hyperparameters: each field's default, the values it may take, and
    what it does. Set one with `--set FIELD=VALUE` (tdterm train) or a [sac]/[ppo] table of a grid."""
    typer.echo(config_text(algorithm, format.value))


def config_text(algorithm: str, format: str = "text") -> str:
    entry = ALGORITHMS.get(algorithm)
    if entry is None:
        raise fail(f"unknown algorithm {algorithm!r}; known: {', '.join(ALGORITHMS)}")
    rows = fields_table(entry.config())
    defaults = [_default(r["default"]) for r in rows]
    changed = [_changed(r) for r in rows]
    if format == "markdown":
        lines = ["| field | default | values | what it does |", "| --- | --- | --- | --- |"]
        cell = lambda text: text.replace("|", "\\|")  # noqa: E731  (a table cell's own bars)
        lines += [f"| `{r['field']}` | `{d}`{c and f' ({c})'} | {cell(r['range'])} | {cell(r['doc'])} |"
                  for r, d, c in zip(rows, defaults, changed)]  # fmt: skip
        return "\n".join(lines)
    name_w = max(len(r["field"]) for r in rows)
    value_w = max(len(d) for d in defaults)
    lines = [f"{entry.config.__name__}: one set of defaults for every task, handler and sign"]
    for r, d, c in zip(rows, defaults, changed):
        lines.append(f"  {r['field']:<{name_w}}  {d:<{value_w}}  {r['doc']}")
        lines.append(f"  {'':<{name_w}}  {'':<{value_w}}  values: {r['range']}" + (c and f"; default {c}"))

    lines.append(f"Defaults of generation {DEFAULTS}; a stored run keeps the generation it was made under.")
    return "\n".join(lines)


def _changed(row: dict) -> str:
    """Where a field's default changed: since which generation, and what it was before."""
    if row["since"] == 1:
        return ""
    return f"since generation {row['since']}; before: {_default(row['before'])}"


def _default(value) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)
