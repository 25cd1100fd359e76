"""Run control: researchers pause, resume and stop runs (statuses "paused" and "stopped"); a
run's `requested` pause or stop for the worker holding it, and who paused it (`paused_by`).
Runs of experiments already archived, not yet claimed, are paused by the archive.

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

_ARCHIVED = "experiment_id IN (SELECT id FROM experiment WHERE archived = :yes)"


def upgrade() -> None:
    with op.batch_alter_table("run", schema=None) as batch_op:
        batch_op.add_column(sa.Column("requested", sa.String(length=20), nullable=True))
        batch_op.add_column(sa.Column("paused_by", sa.String(length=20), nullable=True))
    op.get_bind().execute(
        sa.text(f"UPDATE run SET status = 'paused', paused_by = 'archive' "
                f"WHERE status IN ('queued', 'waiting') AND {_ARCHIVED}").bindparams(yes=True)
    )  # fmt: skip


def downgrade() -> None:
    # The old code knows neither status: a paused run waits in the queue, a stopped one failed.
    bind = op.get_bind()
    bind.execute(sa.text("UPDATE run SET status = 'queued' WHERE status = 'paused'"))
    bind.execute(sa.text("UPDATE run SET status = 'failed', error = 'stopped by a researcher' WHERE status = 'stopped'"))
    with op.batch_alter_table("run", schema=None) as batch_op:
        batch_op.drop_column("paused_by")
        batch_op.drop_column("requested")
