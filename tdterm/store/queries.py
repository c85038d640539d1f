"""What the read-only commands read: counts, failures and one record per run."""

from __future__ import annotations

from sqlalchemy import func, select

from .models import STATUSES, Run

__all__ = ["Queries", "RECORD_COLUMNS"]

# What `report` and `export` read of each run.
RECORD_COLUMNS = [
    "id",
    "algorithm",
    "handler",
    "task",
    "reward_sign",
    "seed",
    "status",
    "test_median",
    "episodes",
    "env_steps",
    "train_seconds",
    "attempts",
    "episodes_budget",
    "max_steps",
    "test_episodes",
    "config_hash",
    "code_version",
    "diverged_episode",
]


class Queries:
    """Reads, on :class:`tdterm.store.engine.Database`'s read sessions."""

    def counts(self) -> dict[str, int]:
        with self.session() as s:
            rows = dict(s.execute(select(Run.status, func.count()).group_by(Run.status)).all())
        return {status: int(rows.get(status, 0)) for status in STATUSES}

    def failures(self) -> list[Run]:
        with self.session() as s:
            return list(s.scalars(select(Run).where(Run.status == "failed").order_by(Run.id)))

    def runs(self) -> list[Run]:
        with self.session() as s:
            return list(s.scalars(select(Run).order_by(Run.id)))

    def run_records(self) -> list[dict]:
        """One dict per run (the keys of :data:`RECORD_COLUMNS`), in id order."""
        with self.session() as s:
            rows = s.execute(select(*[getattr(Run, c) for c in RECORD_COLUMNS]).order_by(Run.id)).all()
        return [dict(zip(RECORD_COLUMNS, row)) for row in rows]

    def runs_frame(self):
        """One row per run, as a pandas DataFrame (pandas is imported here only)."""
        import pandas as pd

        return pd.DataFrame(self.run_records(), columns=RECORD_COLUMNS)

    def curves_frame(self):
        """algorithm, handler, task, reward_sign, seed, learning_curve of every done run."""
        import pandas as pd

        columns = ["algorithm", "handler", "task", "reward_sign", "seed", "learning_curve"]
        with self.session() as s:
            rows = s.execute(
                select(*[getattr(Run, c) for c in columns]).where(Run.status == "done").order_by(Run.id)
            ).all()
        return pd.DataFrame(rows, columns=columns)
