"""runs.diagnostics, runs.handler_source, runs.provenance; the policies table

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("diagnostics", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("handler_source", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("provenance", sa.JSON(), nullable=True))
    op.create_table(
        "policies",
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name="fk_policies_run_id_runs", ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("run_id", name="pk_policies"),
    )


def downgrade() -> None:
    op.drop_table("policies")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("provenance")
        batch.drop_column("handler_source")
        batch.drop_column("diagnostics")
