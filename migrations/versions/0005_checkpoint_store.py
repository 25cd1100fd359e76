"""Checkpoints every worker can reach: the bytes of a checkpoint in the database (checkpoint_chunk),
where it is stored, its size and SHA-256, and when its bytes were pruned.

Revision ID: 0005
Revises: 0004
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("checkpoint", schema=None) as batch_op:
        # Checkpoints from before this revision are folders under a worker's DATA_DIR.
        batch_op.add_column(sa.Column("store", sa.String(length=20), server_default="directory", nullable=False))
        batch_op.add_column(sa.Column("size_bytes", sa.BigInteger(), nullable=True))
        batch_op.add_column(sa.Column("sha256", sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column("pruned_at", sa.DateTime(), nullable=True))
        batch_op.alter_column("path", existing_type=sa.String(length=500), nullable=True)
    op.create_table(
        "checkpoint_chunk",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("checkpoint_id", sa.Integer(), nullable=False),
        sa.Column("seq", sa.Integer(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(["checkpoint_id"], ["checkpoint.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("checkpoint_id", "seq", name="uq_checkpoint_chunk_seq"),
    )
    op.create_index("ix_checkpoint_chunk_checkpoint_id", "checkpoint_chunk", ["checkpoint_id"])


def downgrade() -> None:
    op.drop_index("ix_checkpoint_chunk_checkpoint_id", table_name="checkpoint_chunk")
    op.drop_table("checkpoint_chunk")
    # Database-stored checkpoints have no folder; their rows (steps, labels) stay, with no path.
    op.execute("UPDATE checkpoint SET path = '' WHERE path IS NULL")
    with op.batch_alter_table("checkpoint", schema=None) as batch_op:
        batch_op.alter_column("path", existing_type=sa.String(length=500), nullable=False)
        batch_op.drop_column("pruned_at")
        batch_op.drop_column("sha256")
        batch_op.drop_column("size_bytes")
        batch_op.drop_column("store")
