"""A condition's early end: why a timed condition ended before its time (`assignment.ended_early`,
an app.vocabulary.EarlyEnd value: run_done, run_failed, run_stopped, turned_away; None: it ran
its time). Conditions that ended so before this revision are found and flagged: their active
window (ends_at less started_at less the pauses) is shorter than the experiment's condition
minutes, which only an early end makes it.

Revision ID: 0009
Revises: 0008
"""

from __future__ import annotations

from datetime import datetime

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

# A window shorter than its minutes by more than this was cut short (float sums of the pauses
# are off by far less).
_TOLERANCE_S = 1.0
# The run's status at the end, as app.participants.clock.run_end_cause reads it (a done, failed or
# stopped run stays so).
_RUN_ENDED = {"done": "run_done", "failed": "run_failed", "stopped": "run_stopped"}

_assignment = sa.table(
    "assignment",
    sa.column("id", sa.Integer),
    sa.column("participant_id", sa.Integer),
    sa.column("run_id", sa.Integer),
    sa.column("started_at", sa.DateTime),
    sa.column("ends_at", sa.DateTime),
    sa.column("finished_at", sa.DateTime),
    sa.column("paused_s", sa.Float),
    sa.column("ended_early", sa.String),
)
_participant = sa.table(
    "participant", sa.column("id", sa.Integer), sa.column("experiment_id", sa.Integer),
    sa.column("turned_away_at", sa.DateTime),
)  # fmt: skip
_experiment = sa.table(
    "experiment", sa.column("id", sa.Integer), sa.column("flow", sa.String), sa.column("condition_minutes", sa.Float)
)
_run = sa.table("run", sa.column("id", sa.Integer), sa.column("status", sa.String))


def _cause(
    *, started_at: datetime, ends_at: datetime, finished_at: datetime | None, paused_s: float, minutes: float,
    turned_away_at: datetime | None, run_status: str,
) -> str | None:
    if turned_away_at is not None and finished_at == turned_away_at:
        return "turned_away"  # the turn-away finished it (app.enrolment.service.turn_away)
    active_s = (ends_at - started_at).total_seconds() - (paused_s or 0.0)
    if active_s >= minutes * 60 - _TOLERANCE_S:
        return None
    return _RUN_ENDED.get(run_status)  # ended dry (app.participants.clock.end_dry)


def upgrade() -> None:
    with op.batch_alter_table("assignment", schema=None) as batch_op:
        batch_op.add_column(sa.Column("ended_early", sa.String(length=20), nullable=True))
    bind = op.get_bind()
    rows = bind.execute(
        sa.select(
            _assignment.c.id, _assignment.c.started_at, _assignment.c.ends_at, _assignment.c.finished_at,
            _assignment.c.paused_s, _experiment.c.condition_minutes, _participant.c.turned_away_at, _run.c.status,
        )
        .join(_participant, _participant.c.id == _assignment.c.participant_id)
        .join(_experiment, _experiment.c.id == _participant.c.experiment_id)
        .join(_run, _run.c.id == _assignment.c.run_id)
        .where(_experiment.c.flow == "study", _assignment.c.started_at.is_not(None), _assignment.c.ends_at.is_not(None))
    ).all()  # fmt: skip
    for id_, started_at, ends_at, finished_at, paused_s, minutes, turned_away_at, status in rows:
        cause = _cause(
            started_at=started_at, ends_at=ends_at, finished_at=finished_at, paused_s=paused_s, minutes=minutes,
            turned_away_at=turned_away_at, run_status=status,
        )  # fmt: skip
        if cause is not None:
            bind.execute(sa.update(_assignment).where(_assignment.c.id == id_).values(ended_early=cause))


def downgrade() -> None:
    with op.batch_alter_table("assignment", schema=None) as batch_op:
        batch_op.drop_column("ended_early")
