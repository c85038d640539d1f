"""The results database, one job per module: :mod:`.engine` (URLs, engines, pragmas,
migrations, retried transactions), :mod:`.queue` (grids into runs, and the runs' state
machine), :mod:`.queries` (what reports read), :mod:`.models` (the tables) and
:mod:`.secrets` (passwords kept off the screen).

Only the grid driver writes; workers hand results back to it. SQLite is the default and is
opened with WAL, ``synchronous=FULL``, a busy timeout and foreign keys on; any SQLAlchemy URL
(PostgreSQL included) works too.
"""

from __future__ import annotations

from tdterm.results.store.engine import DatabaseError, database_url, head_revision, known_revisions, utcnow
from tdterm.results.store.models import MAX_GRID_NAME, MAX_NAME, STATUSES, Base, Grid, GridRun, Run
from tdterm.results.store.queries import RECORD_COLUMNS, Queries
from tdterm.results.store.queue import RunQueue
from tdterm.results.store.secrets import redact, strip_password

__all__ = [
    "Base",
    "DatabaseError",
    "Grid",
    "GridRun",
    "MAX_GRID_NAME",
    "MAX_NAME",
    "RECORD_COLUMNS",
    "Run",
    "STATUSES",
    "Store",
    "database_url",
    "head_revision",
    "known_revisions",
    "redact",
    "strip_password",
    "utcnow",
]


class Store(RunQueue, Queries):
    """A results database: its connection (:class:`~.engine.Database`), its run queue
    (:class:`~.queue.RunQueue`) and its reads (:class:`~.queries.Queries`)."""
