"""Self-enrolment links for recruiting platforms, and re-shown clips for rater consistency.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "enrolment_link",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("experiment_id", sa.Integer(), nullable=False),
        sa.Column("slug", sa.String(length=64), nullable=False),
        sa.Column("is_open", sa.Boolean(), nullable=False),
        sa.Column("cap", sa.Integer(), nullable=False),
        sa.Column("enrolled", sa.Integer(), nullable=False),
        sa.Column("parameters", sa.JSON(), nullable=False),
        sa.Column("completion_url", sa.String(length=2000), nullable=True),
        sa.Column("completion_code", sa.String(length=100), nullable=False),
        sa.Column("declined_code", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["experiment_id"], ["experiment.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("experiment_id"),
        sa.UniqueConstraint("slug"),
    )
    with op.batch_alter_table("participant", schema=None) as batch_op:
        batch_op.add_column(sa.Column("external_id", sa.String(length=200), nullable=True))
        batch_op.add_column(sa.Column("url_params", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("declined_at", sa.DateTime(), nullable=True))
        batch_op.create_unique_constraint("uq_participant_external_id", ["experiment_id", "external_id"])
    with op.batch_alter_table("experiment", schema=None) as batch_op:
        batch_op.add_column(sa.Column("repeat_share", sa.Float(), server_default="0", nullable=False))
        batch_op.add_column(sa.Column("repeats_train", sa.Boolean(), server_default=sa.false(), nullable=False))
    with op.batch_alter_table("query", schema=None) as batch_op:
        batch_op.add_column(sa.Column("repeat_of_query_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key("fk_query_repeat_of_query_id", "query", ["repeat_of_query_id"], ["id"])


def downgrade() -> None:
    with op.batch_alter_table("query", schema=None) as batch_op:
        batch_op.drop_constraint("fk_query_repeat_of_query_id", type_="foreignkey")
        batch_op.drop_column("repeat_of_query_id")
    with op.batch_alter_table("experiment", schema=None) as batch_op:
        batch_op.drop_column("repeats_train")
        batch_op.drop_column("repeat_share")
    with op.batch_alter_table("participant", schema=None) as batch_op:
        batch_op.drop_constraint("uq_participant_external_id", type_="unique")
        batch_op.drop_column("declined_at")
        batch_op.drop_column("url_params")
        batch_op.drop_column("external_id")
    op.drop_table("enrolment_link")
