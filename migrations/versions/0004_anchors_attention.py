"""Class anchors and attention checks: example clips per rating class, clips with a known answer,
the queries and labels that are checks, the experiment's check settings, and the end code of
who fails the checks.

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "class_anchor",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("experiment_id", sa.Integer(), nullable=False),
        sa.Column("condition", sa.String(length=50), nullable=False),
        sa.Column("class_index", sa.Integer(), nullable=False),
        sa.Column("caption", sa.String(length=500), nullable=False),
        sa.Column("video", sa.LargeBinary(), nullable=False),
        sa.Column("mime_type", sa.String(length=50), nullable=False),
        sa.Column("clip_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["clip_id"], ["clip.id"]),
        sa.ForeignKeyConstraint(["experiment_id"], ["experiment.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_class_anchor_experiment_id", "class_anchor", ["experiment_id"])
    op.create_table(
        "attention_check",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("experiment_id", sa.Integer(), nullable=False),
        sa.Column("condition", sa.String(length=50), nullable=False),
        sa.Column("clip_id", sa.Integer(), nullable=False),
        sa.Column("other_clip_id", sa.Integer(), nullable=True),
        sa.Column("expected_class", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["clip_id"], ["clip.id"]),
        sa.ForeignKeyConstraint(["other_clip_id"], ["clip.id"]),
        sa.ForeignKeyConstraint(["experiment_id"], ["experiment.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_attention_check_experiment_id", "attention_check", ["experiment_id"])
    with op.batch_alter_table("experiment", schema=None) as batch_op:
        batch_op.add_column(sa.Column("attention_share", sa.Float(), server_default="0", nullable=False))
        batch_op.add_column(sa.Column("attention_min_pass_rate", sa.Float(), nullable=True))
    with op.batch_alter_table("query", schema=None) as batch_op:
        batch_op.add_column(sa.Column("attention_check_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key("fk_query_attention_check_id", "attention_check", ["attention_check_id"], ["id"])
    with op.batch_alter_table("label", schema=None) as batch_op:
        batch_op.add_column(sa.Column("attention_check", sa.Boolean(), server_default=sa.false(), nullable=False))
    with op.batch_alter_table("enrolment_link", schema=None) as batch_op:
        batch_op.add_column(sa.Column("failed_check_code", sa.String(length=100), server_default=sa.text("''"), nullable=False))


def downgrade() -> None:
    with op.batch_alter_table("enrolment_link", schema=None) as batch_op:
        batch_op.drop_column("failed_check_code")
    with op.batch_alter_table("label", schema=None) as batch_op:
        batch_op.drop_column("attention_check")
    with op.batch_alter_table("query", schema=None) as batch_op:
        batch_op.drop_constraint("fk_query_attention_check_id", type_="foreignkey")
        batch_op.drop_column("attention_check_id")
    with op.batch_alter_table("experiment", schema=None) as batch_op:
        batch_op.drop_column("attention_min_pass_rate")
        batch_op.drop_column("attention_share")
    op.drop_index("ix_attention_check_experiment_id", table_name="attention_check")
    op.drop_table("attention_check")
    op.drop_index("ix_class_anchor_experiment_id", table_name="class_anchor")
    op.drop_table("class_anchor")
