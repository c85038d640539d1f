"""``tdterm verify``: re-execute stored runs and check their numbers bit for bit."""

from __future__ import annotations

import os
from typing import List, Optional

import typer

from tdterm_cli.common import Db, fail, open_store


def verify(
    db: Db = "experiments.db",
    run_ids: Optional[List[int]] = typer.Option(None, "--run", help="A run id to verify (repeatable)."),
    sample_n: Optional[int] = typer.Option(None, "--sample", help="Verify N finished runs picked at random (seed 0)."),
    cheapest_n: Optional[int] = typer.Option(None, "--cheapest", help="Verify the N cheapest finished runs."),
) -> None:
    """Re-execute stored runs from their stored configuration (a stacked SAC run with its seed
    group) and report whether test median, test returns and learning curve match bit for bit.
    Exit 0 only if every verified run matches."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    picks = [x for x in (run_ids, sample_n, cheapest_n) if x is not None and x != []]
    if len(picks) != 1:
        raise fail("give one of --run ID (repeatable), --sample N or --cheapest N")
    for name, n in (("--sample", sample_n), ("--cheapest", cheapest_n)):
        if n is not None and n < 1:
            raise fail(f"{name} must be at least 1, got {n}")
    store = open_store(db, must_exist=True, allow_empty=False)
    from sqlalchemy import select

    from tdterm.store import Run
    from tdterm.training import code_version
    from tdterm.verify import cheapest, sample
    from tdterm.verify import verify as verify_runs

    with store.session() as s:
        finished = list(s.scalars(select(Run).where(Run.status == "done").order_by(Run.id)))
    if run_ids:
        by_id = {r.id: r for r in finished}
        unknown = [i for i in run_ids if i not in by_id]
        if unknown:
            raise fail(f"no finished run with id {', '.join(map(str, unknown))} in {store.display_url}")
        runs = [by_id[i] for i in run_ids]
    elif not finished:
        raise fail(f"the database {store.display_url} holds no finished runs")
    else:
        runs = cheapest(finished, cheapest_n) if cheapest_n else sample(finished, sample_n)
    now = code_version()
    typer.echo(f"verifying {len(runs)} runs of {store.display_url} with code {now}", err=True)

    def report(v) -> None:
        mark = "match" if v.matches else "DIFFERS"
        typer.echo(f"run {v.run_id} {v.label}: {mark} ({v.seconds:.1f} s; made with {v.stored_code})")
        for line in v.differences:
            typer.echo(f"    {line}")

    try:
        verdicts = verify_runs(store, runs, on_verdict=report)
    except LookupError as exc:
        raise fail(str(exc.args[0]))
    bad = [v for v in verdicts if not v.matches]
    typer.echo(f"{len(verdicts) - len(bad)} of {len(verdicts)} runs match bit for bit", err=True)
    if bad:
        raise typer.Exit(1)
