"""An experiment's clips from an existing Minari dataset instead of a live run:
`experiment.source_dataset`, the dataset's folder or its id in the local Minari root (None, as
every experiment before this revision: the trainer's own runs).

Revision ID: 0010
Revises: 0009
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # In place, as 0008: SQLite's foreign keys refuse a copy of the table while runs refer to it.
    with op.batch_alter_table("experiment", schema=None, recreate="never") as batch_op:
        batch_op.add_column(sa.Column("source_dataset", sa.String(length=1000), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("experiment", schema=None, recreate="never") as batch_op:
        batch_op.drop_column("source_dataset")
