"""runs.config_hash covers a spec-defined task's definition and the plug-in modules

A run's config hash (tdterm.core.runs.run_key) now also hashes its ``task_definition``,
``handler_modules`` and ``task_modules`` where it has them: two definitions of one task name are
two runs. The runs that have them get the hash this code computes (and the stacks that name
them, in ``seed_group``, the new hash); every other run's hash is unchanged. A configuration
this code cannot read keeps its hash (a driver refuses it, named).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-22
"""

import json

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

_TOUCHED = ("task_definition", "handler_modules", "task_modules")


def _load(value):
    if isinstance(value, (str, bytes)):
        try:
            return json.loads(value)
        except ValueError:
            return None
    return value


def upgrade() -> None:
    from tdterm.core.runs import RunConfig, run_key  # noqa: PLC0415  (today's run identity, read only when the migration runs)

    conn = op.get_bind()
    rows = conn.execute(
        sa.text("SELECT id, algorithm, task, handler, reward_sign, seed, config_hash, config FROM runs")
    )
    new_hash: dict = {}
    for run_id, algorithm, task, handler, sign, seed, digest, config in rows.fetchall():
        config = _load(config)
        if not isinstance(config, dict) or not any(config.get(k) for k in _TOUCHED):
            continue
        try:
            fresh = run_key(RunConfig.from_dict(config))[5]
        except Exception:  # not a configuration this code can read: left to the driver's checks
            continue
        if fresh != digest:
            new_hash[(algorithm, task, handler, sign, seed, digest)] = fresh
            conn.execute(sa.text("UPDATE runs SET config_hash = :h WHERE id = :i"), {"h": fresh, "i": run_id})
    if not new_hash:
        return
    stacked = conn.execute(sa.text("SELECT id, algorithm, task, seed_group FROM runs WHERE seed_group IS NOT NULL"))
    for run_id, algorithm, task, group in stacked.fetchall():
        group = _load(group)
        if not isinstance(group, list) or not group or not all(isinstance(k, list) and len(k) == 4 for k in group):
            continue  # a cell's seeds (or malformed): no hash in it
        changed = [[h, s, seed, new_hash.get((algorithm, task, h, s, seed, d), d)] for h, s, seed, d in group]
        if changed != group:
            update = sa.text("UPDATE runs SET seed_group = :g WHERE id = :i").bindparams(
                sa.bindparam("g", type_=sa.JSON)
            )
            conn.execute(update, {"g": changed, "i": run_id})


def downgrade() -> None:
    pass  # the old hashes are not kept: a downgraded database's defined-task runs would not resume
