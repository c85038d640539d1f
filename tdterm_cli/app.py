"""The Typer app: every command registered here, from the modules that define them. Heavy
imports (torch, simulators) happen inside the commands that need them, so ``tdterm --help``
answers at once.

Commands live in ``train_command`` (one run), ``grid_commands`` (run, resume, status,
export), ``db_commands`` (db upgrade, compact, merge), ``report_commands`` (report, plot),
``verify_command`` (verify), ``run_commands`` (evaluate, status --run), ``machine_commands``
(calibrate), ``config_command`` (config); what they share is in ``common``.
"""

from __future__ import annotations

import typer

from tdterm_cli import (
    config_command,
    db_commands,
    grid_commands,
    machine_commands,
    report_commands,
    run_commands,
    tasks_command,
    train_command,
    verify_command,
)
from tdterm_cli.common import database_errors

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


COMMANDS = (
    train_command.train,
    grid_commands.run,
    grid_commands.resume,
    grid_commands.status,
    grid_commands.export,
    report_commands.report,
    report_commands.plot,
    verify_command.verify,
    run_commands.evaluate,
    machine_commands.calibrate,
    config_command.config,
    tasks_command.tasks,
)
for command in COMMANDS:
    app.command()(database_errors(command))
db_app = typer.Typer(help="Database maintenance.", no_args_is_help=True)
db_app.command("upgrade")(database_errors(db_commands.db_upgrade))
db_app.command("compact")(database_errors(db_commands.db_compact))
db_app.command("merge")(database_errors(db_commands.db_merge))
app.add_typer(db_app, name="db")


def main() -> None:
    app()
