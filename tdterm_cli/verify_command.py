"""``tdterm verify``: re-execute stored runs and check their numbers bit for bit, or, where
bits cannot match, re-run whole cells and check that they replicate."""

from __future__ import annotations

import os

import typer

from tdterm.core.provenance import code_version
from tdterm.core.runs import MAX_SEED
from tdterm.core.task_table import tasks_of_table
from tdterm.grids.replicate import cells_of, replicate
from tdterm.grids.verify import EXIT_DIFFERS, EXIT_NOT_COMPARABLE, cheapest, cost, group_of, sample
from tdterm.grids.verify import verify as verify_runs
from tdterm.results.report import format_number
from tdterm_cli.common import (
    AllowPlugins,
    Db,
    GridName,
    Where,
    consent_to_plugins,
    fail,
    open_store,
    printable,
    selected_records,
)


def verify(
    db: Db = "experiments.db",
    run_ids: list[int] | None = typer.Option(None, "--run", help="A run id to verify (repeatable)."),
    sample_n: int | None = typer.Option(None, "--sample", help="Verify N finished runs picked at random (seed 0)."),
    cheapest_n: int | None = typer.Option(
        None, "--cheapest", help="Verify the N cheapest finished runs (with --replicate: the N cheapest cells)."
    ),
    anyway: bool = typer.Option(
        False, "--anyway", help="Re-run a run even where its provenance says bits cannot match (not comparable)."
    ),
    replicate: bool = typer.Option(
        False,
        "--replicate",
        help="Re-run whole cells here and judge them statistically: is each re-run cell mean inside the stored "
        "cell's 95% bootstrap interval, is each group's underline verdict the same.",
    ),
    where: Where = None,
    grid: GridName = None,
    table: int | None = typer.Option(None, "--table", help="With --replicate: only the cells of Table 1 or 2."),
    seeds: str | None = typer.Option(
        None, "--seeds", help="With --replicate: re-run with these seeds (comma-separated) instead of the stored ones."
    ),
    workers: int | None = typer.Option(
        None, "--workers", min=1, help="With --replicate: processes at once (default: this machine's cores)."
    ),
    allow_plugins: AllowPlugins = None,
) -> None:
    """Re-execute stored runs from their stored configuration (a stacked SAC run with its seed
    group) and report whether test median, test returns and learning curve match bit for bit.
    A run made under other package versions or numeric CPU facts (instruction sets, torch's
    kernels, NumPy's BLAS) is reported 'not comparable bit for bit' with what differs, and not
    re-run. Exit 0: every run matches; 1: some run DIFFERS; 3: none differs, some are not
    comparable. --replicate: exit 0 where every cell lies within its interval and every
    verdict is the same, else 1."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if replicate:
        _replicate(db, cheapest_n, where, grid, table, seeds, workers, allow_plugins)
        return
    for name, value in (("--where", where), ("--grid", grid), ("--table", table), ("--seeds", seeds),
                        ("--workers", workers)):  # fmt: skip
        if value:
            raise fail(f"{name} is an option of --replicate")
    picks = [x for x in (run_ids, sample_n, cheapest_n) if x is not None and x != []]
    if len(picks) != 1:
        raise fail("give one of --run ID (repeatable), --sample N or --cheapest N (or --replicate)")
    for name, n in (("--sample", sample_n), ("--cheapest", cheapest_n)):
        if n is not None and n < 1:
            raise fail(f"{name} must be at least 1, got {n}")
    store = open_store(db, must_exist=True, allow_empty=False)

    finished = _finished(store)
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

    members: dict = {}  # every run a re-run trains: the chosen ones and their seed groups' members
    for run in runs:
        try:
            group = group_of(store, run)
        except LookupError as exc:
            raise fail(str(exc.args[0]))
        members.update((m.id, m) for m in group)
    consent_to_plugins(allow_plugins, [m.config for m in members.values()], list(members))
    now = code_version()
    typer.echo(f"verifying {len(runs)} runs of {store.display_url} with code {now}", err=True)

    def report(v) -> None:
        took = f"{v.seconds:.1f} s; " if v.rerun else ""
        typer.echo(f"run {v.run_id} {v.label}: {v.outcome} ({took}made with {v.stored_code})")
        if v.not_comparable:
            typer.echo("    made under other conditions than this machine's: " + "; ".join(v.not_comparable))
        for line in v.differences:
            typer.echo(f"    {line}")

    try:
        verdicts = verify_runs(store, runs, on_verdict=report, anyway=anyway)
    except LookupError as exc:
        raise fail(str(exc.args[0]))
    outcomes = [v.outcome for v in verdicts]
    apart, bad = outcomes.count("not comparable bit for bit"), outcomes.count("DIFFERS")
    line = f"{outcomes.count('match')} of {len(verdicts)} runs match bit for bit"
    if apart:
        line += (
            f"; {apart} not comparable bit for bit (made under other versions or CPU facts: "
            "tdterm verify --replicate re-runs their cells and checks them statistically)"
        )
    typer.echo(line, err=True)
    if bad:
        raise typer.Exit(EXIT_DIFFERS)
    if apart:
        raise typer.Exit(EXIT_NOT_COMPARABLE)


def _replicate(db, cheapest_n, where, grid, table, seeds, workers, allow_plugins) -> None:
    if cheapest_n is not None and cheapest_n < 1:
        raise fail(f"--cheapest must be at least 1, got {cheapest_n}")
    if table is not None and table not in (1, 2):
        raise fail(f"--table must be 1 or 2, got {table}")
    seed_list = None
    if seeds is not None:
        try:
            seed_list = [int(s) for s in seeds.split(",") if s.strip()]
        except ValueError:
            raise fail(f"--seeds must be comma-separated integers, got {seeds!r}")
        if not seed_list or any(not 0 <= s <= MAX_SEED for s in seed_list):
            raise fail(f"--seeds must be integers in [0, {MAX_SEED}], got {seeds!r}")
    store = open_store(db, must_exist=True, allow_empty=False)
    from sqlalchemy import select

    from tdterm.results.store import Run  # noqa: PLC0415  (loads sqlalchemy on first use)

    picked = {r["id"] for r in selected_records(store, where, grid)}
    if table is not None:
        names = {t.name for t in tasks_of_table(table)}
        with store.session() as s:
            picked &= {i for i, t in s.execute(select(Run.id, Run.task)) if t in names}
    runs = _finished(store)
    every = cells_of(runs)
    cells = {k: v for k, v in every.items() if any(r.id in picked for r in v)}
    cells = {k: [r for r in v if r.id in picked] for k, v in cells.items()}
    if not cells:
        raise fail(f"no finished cell of {store.display_url} matches the selection")
    if cheapest_n:
        chosen = sorted(cells, key=lambda k: (sum(cost(r) for r in cells[k]), k))[:cheapest_n]
        cells = {k: cells[k] for k in chosen}
    consent_to_plugins(
        allow_plugins, [r.config for v in cells.values() for r in v], [r.id for v in cells.values() for r in v]
    )
    n_runs = sum(len(seed_list) if seed_list else len(v) for v in cells.values())
    workers = workers or os.cpu_count() or 1
    typer.echo(f"replicating {len(cells)} cells ({n_runs} runs, {workers} at once) of {store.display_url}", err=True)
    result = replicate(cells, seeds=seed_list, workers=workers, stored_cells=list(every),
                       on_run=lambda done, total: typer.echo(f"  {done}/{total} runs done", err=True))  # fmt: skip

    rows = [("cell", "stored mean [95% CI]", "n", "re-run mean", "n", "within")]
    for c in result.cells:
        rows.append((f"{c.algorithm}/{c.handler} {c.task} {c.reward_sign} {c.config_hash[:8]}",
                     f"{format_number(c.stored_mean)} [{format_number(c.low)}, {format_number(c.high)}]",
                     str(len(c.stored)), format_number(c.rerun_mean), str(len(c.rerun)),
                     "yes" if c.within else "NO"))  # fmt: skip
    _echo_rows(rows)
    if result.groups:
        typer.echo("")
        rows = [("group", "underlined, stored", "underlined, re-run", "same")]
        for g in result.groups:
            rows.append((f"{g.algorithm} {g.task} {g.reward_sign}", _underlined(g.stored), _underlined(g.rerun),
                         "yes" if g.same else "NO"))  # fmt: skip
        _echo_rows(rows)
    typer.echo(f"{result.summary()} ({result.seconds:.0f} s)")
    if not all(c.within for c in result.cells) or not all(g.same for g in result.groups):
        raise typer.Exit(1)


def _finished(store) -> list:
    """The finished runs, each row checked; a malformed one named and left out."""
    from tdterm.results.store import Run  # noqa: PLC0415  (loads sqlalchemy on first use)

    runs = store.read(where=[Run.status == "done"])
    for line in store.malformed:
        typer.echo(f"warning: {printable(line)}", err=True)
    return runs


def _underlined(verdicts: dict) -> str:
    return ", ".join(h for h, u in verdicts.items() if u) or "none"


def _echo_rows(rows: list) -> None:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        typer.echo("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
