"""Database maintenance: db upgrade, db compact, db merge. Thin: the library does the work."""

from __future__ import annotations

from typing import Annotated

import typer

from tdterm_cli.common import Db, GridName, Where, fail, open_store, printable, selected_records, store_errors


def db_compact(db: Db = "experiments.db") -> None:
    """Make a database small to ship or archive: drop the full per-episode learning curves of
    finished runs whose diagnostics keep their compacted curve (what `plot` draws), then
    VACUUM. Results, test returns, diagnostics and policies are kept."""
    store = open_store(db, must_exist=True, allow_empty=False, writable=True)
    from tdterm.results.store.engine import readable_revisions  # noqa: PLC0415  (loads sqlalchemy on first use)

    with store_errors(db):
        if store.current_revision() not in readable_revisions():
            raise fail(f"the database's schema is older than this tdterm's: run 'tdterm db upgrade --db {db}' first")
        running = store.counts().get("running", 0)
    if running:
        raise fail(f"{running} runs of the database are running: compact it once its grid has stopped")
    before = store.path.stat().st_size if store.path is not None else None
    with store_errors(db):
        dropped = store.drop_learning_curves()
        store.vacuum()
    size = ""
    if before is not None:
        size = f"; {before / 1e6:.1f} MB -> {store.path.stat().st_size / 1e6:.1f} MB"
    typer.echo(f"database {store.display_url}: dropped the full learning curves of {dropped} runs{size}")


def db_upgrade(db: Db = "experiments.db") -> None:
    """Create the results database or bring its schema to this tdterm's version."""
    store = open_store(db, must_exist=False, writable=True)
    with store_errors(db):
        before = store.current_revision()
        head = store.upgrade()
    typer.echo(
        f"database {store.display_url}: schema {before or 'empty'} -> {head}"
        if before != head
        else f"database {store.display_url}: schema already at {head}"
    )


def db_merge(
    source: Annotated[
        str,
        typer.Argument(
            metavar="SOURCE",
            show_default=False,
            help="The database whose finished runs to copy in: a path (SQLite) or an SQLAlchemy URL; only read.",
        ),
    ],
    db: Db = "experiments.db",
    where: Where = None,
    grid: GridName = None,
) -> None:
    """Copy another database's finished runs into this one (results made on several machines
    gathered in one). Runs are matched by their key: one new here is added with its policy and
    its grids, a pending or failed one takes the other's result, a finished one is kept (a
    different test median is said). Each run is first checked against its own stored
    configuration; one that does not match is left out, named. Nothing is imported or re-run."""
    from tdterm.results.store.engine import readable_revisions  # noqa: PLC0415  (loads sqlalchemy on first use)
    from tdterm.results.store.merge import merge_runs  # noqa: PLC0415  (loads sqlalchemy on first use)

    other = open_store(source, must_exist=True, allow_empty=False)
    with store_errors(source):
        if other.current_revision() not in readable_revisions():
            raise fail(f"{other.display_url}'s schema is older than this tdterm's: run 'tdterm db upgrade' on it first")
    ids = [r["id"] for r in selected_records(other, where, grid)]
    store = open_store(db, must_exist=False, writable=True)
    same_file = store.path is not None and other.path is not None and store.path.resolve() == other.path.resolve()
    if same_file or store.url == other.url:
        raise fail("a database cannot be merged into itself")
    with store_errors(db):
        store.upgrade()
        report = merge_runs(other, store, ids)
    for line in report.left_out + report.busy + report.differ:
        typer.echo(f"warning: {printable(line)}", err=True)
    typer.echo(
        f"merged {other.display_url} into {store.display_url}: {report.added} runs added, "
        f"{report.completed} pending or failed runs finished, {report.kept} already finished here (kept), "
        f"{len(report.left_out)} left out, {len(report.busy)} running here, {report.unfinished} not finished there"
    )
