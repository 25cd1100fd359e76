"""A rating's classes are its labels: `run.n_classes` and the `n_classes` of the experiments'
rating conditions (JSON) go, counted from `class_labels` instead (app.models.class_count).
Upgrading first checks that every stored count agrees with its labels and refuses, naming the
rows, where one does not: dropping it would change what that run or condition means.

Revision ID: 0011
Revises: 0010
"""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None

_run = sa.table(
    "run", sa.column("id", sa.Integer), sa.column("feedback_kind", sa.String), sa.column("n_classes", sa.Integer),
    sa.column("class_labels", sa.JSON),
)  # fmt: skip
_experiment = sa.table("experiment", sa.column("id", sa.Integer), sa.column("conditions", sa.JSON))


def _count(kind: str, labels: list[str] | None) -> int | None:
    return len(labels or []) if kind == "rating" else None  # app.models.class_count, as of this revision


def _disagreements(bind: Any) -> list[str]:
    found = [
        f"run {id_} ({kind}: n_classes {n}, {len(labels or [])} labels)"
        for id_, kind, n, labels in bind.execute(sa.select(_run).order_by(_run.c.id))
        if n != _count(kind, labels)
    ]
    for id_, conditions in bind.execute(sa.select(_experiment).order_by(_experiment.c.id)):
        for i, c in enumerate(conditions or []):
            if c.get("kind") == "rating" and c.get("n_classes") != _count("rating", c.get("class_labels")):
                found.append(f"experiment {id_} condition {i} (n_classes {c.get('n_classes')}, "
                             f"{len(c.get('class_labels') or [])} labels)")  # fmt: skip
    return found


def _set_conditions(bind: Any, change: Any) -> None:
    for id_, conditions in bind.execute(sa.select(_experiment).order_by(_experiment.c.id)).all():
        new = [change(c) if c.get("kind") == "rating" else c for c in conditions or []]
        if new != conditions:
            bind.execute(sa.update(_experiment).where(_experiment.c.id == id_).values(conditions=new))


def upgrade() -> None:
    bind = op.get_bind()
    disagree = _disagreements(bind)
    if disagree:
        raise RuntimeError(
            "migration 0010 counts a rating's classes from its labels, and these stored counts disagree with "
            f"theirs: {'; '.join(disagree)}. Make each count and its labels agree, then upgrade again."
        )
    _set_conditions(bind, lambda c: {k: v for k, v in c.items() if k != "n_classes"})
    # SQLite's own DROP COLUMN: a copy of the table would drop the old one, which the runs'
    # assignments, queries and labels refer to (foreign keys are on).
    with op.batch_alter_table("run", schema=None, recreate="never") as batch_op:
        batch_op.drop_column("n_classes")


def downgrade() -> None:
    with op.batch_alter_table("run", schema=None) as batch_op:
        batch_op.add_column(sa.Column("n_classes", sa.Integer(), nullable=True))
    bind = op.get_bind()
    for id_, kind, _, labels in bind.execute(sa.select(_run)).all():
        if kind == "rating":
            bind.execute(sa.update(_run).where(_run.c.id == id_).values(n_classes=_count(kind, labels)))
    _set_conditions(bind, lambda c: {"kind": c["kind"], "n_classes": _count("rating", c.get("class_labels")),
                                     **{k: v for k, v in c.items() if k != "kind"}})  # fmt: skip
