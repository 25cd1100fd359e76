"""Crowd-study texts and records: an experiment's own consent text (Markdown); an enrolment link's
platform (a Prolific link checks the ids it takes); per participant the code their last page
showed and its kind, stored when shown, and every platform session id they arrived with.

Who arrived before this revision gets the session id their first arrival stored (the only one
kept until now). Their code stays unstored: the export works it out as it did before.

Revision ID: 0008
Revises: 0007
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

# The URL parameters that name a platform session (app.enrolment.service.SESSION_PARAMETERS).
_SESSION_PARAMETERS = ("SESSION_ID", "assignmentId")


def upgrade() -> None:
    # Plain columns, added and dropped in place: copying a table (alembic's batch mode on SQLite)
    # is refused by SQLite's foreign keys while rows refer to an experiment or a participant.
    with op.batch_alter_table("experiment", schema=None, recreate="never") as batch_op:
        batch_op.add_column(sa.Column("consent_text", sa.Text(), server_default=sa.text("''"), nullable=False))
    with op.batch_alter_table("enrolment_link", schema=None, recreate="never") as batch_op:
        batch_op.add_column(sa.Column("platform", sa.String(length=20), server_default=sa.text("''"), nullable=False))
    with op.batch_alter_table("participant", schema=None, recreate="never") as batch_op:
        batch_op.add_column(sa.Column("code_shown", sa.String(length=100), nullable=True))
        batch_op.add_column(sa.Column("code_kind", sa.String(length=20), nullable=True))
        batch_op.add_column(sa.Column("session_ids", sa.JSON(), nullable=True))
    participant = sa.table(
        "participant", sa.column("id", sa.Integer), sa.column("url_params", sa.JSON), sa.column("session_ids", sa.JSON)
    )
    bind = op.get_bind()
    rows = bind.execute(sa.select(participant.c.id, participant.c.url_params).where(participant.c.url_params.is_not(None)))
    for participant_id, params in rows.all():
        found = [params[name] for name in _SESSION_PARAMETERS if isinstance(params, dict) and params.get(name)]
        if found:
            bind.execute(participant.update().where(participant.c.id == participant_id).values(session_ids=found[:1]))


def downgrade() -> None:
    # In place as well (SQLite drops a plain column itself since 3.35).
    with op.batch_alter_table("participant", schema=None, recreate="never") as batch_op:
        batch_op.drop_column("session_ids")
        batch_op.drop_column("code_kind")
        batch_op.drop_column("code_shown")
    with op.batch_alter_table("enrolment_link", schema=None, recreate="never") as batch_op:
        batch_op.drop_column("platform")
    with op.batch_alter_table("experiment", schema=None, recreate="never") as batch_op:
        batch_op.drop_column("consent_text")
