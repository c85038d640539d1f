"""initial schema: grids, runs, grid_runs

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "grids",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("spec", sa.JSON(), nullable=False),
        sa.Column("code_version", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_grids")),
    )
    op.create_table(
        "runs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("algorithm", sa.String(length=20), nullable=False),
        sa.Column("handler", sa.String(length=50), nullable=False),
        sa.Column("task", sa.String(length=50), nullable=False),
        sa.Column("reward_sign", sa.String(length=20), nullable=False),
        sa.Column("seed", sa.Integer(), nullable=False),
        sa.Column("config_hash", sa.String(length=32), nullable=False),
        sa.Column("episodes_budget", sa.Integer(), nullable=False),
        sa.Column("max_steps", sa.Integer(), nullable=True),
        sa.Column("test_episodes", sa.Integer(), nullable=False),
        sa.Column("config", sa.JSON(), nullable=False),
        sa.Column("hyperparameters", sa.JSON(), nullable=False),
        sa.Column("status", sa.String(length=10), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("host", sa.String(length=255), nullable=True),
        sa.Column("pid", sa.Integer(), nullable=True),
        sa.Column("heartbeat_at", sa.DateTime(), nullable=True),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("finished_at", sa.DateTime(), nullable=True),
        sa.Column("error_tail", sa.Text(), nullable=True),
        sa.Column("progress_episodes", sa.Integer(), nullable=True),
        sa.Column("code_version", sa.String(length=100), nullable=True),
        sa.Column("test_median", sa.Float(), nullable=True),
        sa.Column("test_returns", sa.JSON(), nullable=True),
        sa.Column("learning_curve", sa.JSON(), nullable=True),
        sa.Column("episodes", sa.Integer(), nullable=True),
        sa.Column("env_steps", sa.Integer(), nullable=True),
        sa.Column("train_seconds", sa.Float(), nullable=True),
        sa.Column("diverged_episode", sa.Integer(), nullable=True),
        sa.Column("diverged_reason", sa.Text(), nullable=True),
        sa.Column("resumed_from_episode", sa.Integer(), nullable=True),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_runs")),
        sa.UniqueConstraint("algorithm", "handler", "task", "reward_sign", "seed", "config_hash", name="uq_runs_key"),
    )
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_runs_status"), ["status"], unique=False)

    op.create_table(
        "grid_runs",
        sa.Column("grid_id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["grid_id"], ["grids.id"], name=op.f("fk_grid_runs_grid_id_grids"), ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name=op.f("fk_grid_runs_run_id_runs"), ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("grid_id", "run_id", name=op.f("pk_grid_runs")),
    )


def downgrade() -> None:
    op.drop_table("grid_runs")
    with op.batch_alter_table("runs", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_runs_status"))

    op.drop_table("runs")
    op.drop_table("grids")
