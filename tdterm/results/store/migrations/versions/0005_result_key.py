"""the keys table: this database's secret, which seals the result files of its runs

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17
"""

import secrets

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    keys = op.create_table(
        "keys",
        sa.Column("name", sa.String(50), nullable=False),
        sa.Column("value", sa.String(128), nullable=False),
        sa.PrimaryKeyConstraint("name", name="pk_keys"),
    )
    # Made where the database is made or upgraded: never shipped with the code.
    op.bulk_insert(keys, [{"name": "result", "value": secrets.token_hex(32)}])


def downgrade() -> None:
    op.drop_table("keys")
