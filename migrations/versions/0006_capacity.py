"""Capacity: worker heartbeats (one row per trainer worker, refreshed while it polls and trains,
so the dashboard and `status` show which workers are alive and what they train); a condition's
pauses for want of clips; who was turned away over capacity, and the enrolment link's code and
maximum wait for them.

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "worker_heartbeat",
        sa.Column("worker_id", sa.String(length=200), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=True),
        sa.Column("beat_s", sa.Float(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=False),
        sa.Column("seen_at", sa.DateTime(), nullable=False),
        sa.Column("stopped_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(["run_id"], ["run.id"]),
        sa.PrimaryKeyConstraint("worker_id"),
    )
    op.create_index("ix_worker_heartbeat_seen_at", "worker_heartbeat", ["seen_at"])
    with op.batch_alter_table("assignment", schema=None) as batch_op:
        batch_op.add_column(sa.Column("paused_s", sa.Float(), server_default="0", nullable=False))
        batch_op.add_column(sa.Column("paused_since", sa.DateTime(), nullable=True))
        batch_op.add_column(sa.Column("pauses", sa.Integer(), server_default="0", nullable=False))
    with op.batch_alter_table("participant", schema=None) as batch_op:
        batch_op.add_column(sa.Column("turned_away_at", sa.DateTime(), nullable=True))
    with op.batch_alter_table("enrolment_link", schema=None) as batch_op:
        batch_op.add_column(sa.Column("full_code", sa.String(length=100), server_default=sa.text("''"), nullable=False))
        batch_op.add_column(sa.Column("max_wait_minutes", sa.Float(), server_default="10", nullable=False))


def downgrade() -> None:
    with op.batch_alter_table("enrolment_link", schema=None) as batch_op:
        batch_op.drop_column("max_wait_minutes")
        batch_op.drop_column("full_code")
    with op.batch_alter_table("participant", schema=None) as batch_op:
        batch_op.drop_column("turned_away_at")
    with op.batch_alter_table("assignment", schema=None) as batch_op:
        batch_op.drop_column("pauses")
        batch_op.drop_column("paused_since")
        batch_op.drop_column("paused_s")
    op.drop_index("ix_worker_heartbeat_seen_at", table_name="worker_heartbeat")
    op.drop_table("worker_heartbeat")
