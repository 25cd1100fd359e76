"""Rater consistency: re-showing a participant clips they labelled before, and how well their
answers agree with themselves (the numbers come from app.raters.agreement).

With an experiment's `repeat_share` above 0, a share of the queries each participant is served
in a condition re-show a clip (or pair) they labelled earlier in that condition: when serving
the next query, the web app makes a *repeat* from one of their earlier answered queries of the
same run, picked at random. A repeat looks like any other query. Never two in a row, never the
query just labelled, never a practice query, never a clip twice, and only answers that stand
(not undone, not skipped) are repeated.

A repeat's label is compared with the standing label of the query it repeats. The trainer
trains on first answers only, unless the experiment's `repeats_train` is set
(`trains_on_repeats`, used by trainer/store.py).
"""

from __future__ import annotations

import random
from collections import defaultdict
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import ColumnElement, and_, exists, func, or_, select
from sqlalchemy.orm import Session, aliased

from app.models import Assignment, Experiment, Label, Participant, Query, QueryStatus, Run
from app.raters.agreement import Agreement, Answer, retest_agreement
from app.vocabulary import RATING, condition_name, given

MAX_REPEAT_SHARE = 0.5  # above this, two repeats in a row could not be avoided
_rng = random.SystemRandom()


# --- which labels train ----------------------------------------------------------------------------


def trains_on_repeats(run_id: int) -> ColumnElement[bool]:
    """SQL on `Label`: the label is a first answer, or a repeat's answer in a run whose experiment
    trains on repeats. One of the trainer's conditions for a trainable label."""
    # Aliases: the statements this goes into may join Query or Run themselves.
    query, run, experiment = aliased(Query), aliased(Run), aliased(Experiment)
    is_repeat = exists().where(query.id == Label.query_id, query.repeat_of_query_id.is_not(None))
    repeats_train = exists().where(
        run.id == run_id, experiment.id == run.experiment_id, experiment.repeats_train.is_(True)
    )
    return or_(~is_repeat, repeats_train)


# --- making repeats --------------------------------------------------------------------------------


def _standing(participant_id: int, run_id: int) -> tuple[ColumnElement[bool], ...]:
    """This participant's labels for real in this run (app.vocabulary.given)."""
    return (Label.participant_id == participant_id, Label.run_id == run_id, *given())


def last_answered_query(session: Session, *, participant: Participant, run: Run) -> Query | None:
    """The query of the participant's newest standing label in this run: the one "just labelled"
    that neither a repeat nor an attention check may follow."""
    return session.scalar(
        select(Query)
        .join(Label, Label.query_id == Query.id)
        .where(Label.participant_id == participant.id, Label.run_id == run.id, Label.undone_at.is_(None))
        .order_by(Label.answered_at.desc(), Label.id.desc())
        .limit(1)
    )


def make_repeat(
    session: Session,
    *,
    experiment: Experiment,
    participant: Participant,
    run: Run,
    previous: Query | None,
    serve_order: int,
    shown_at: datetime | None,
    rng: random.Random | None = None,
) -> Query | None:
    """The next query to serve, as a repeat, if one is due; else None (flushes, does not commit).

    `previous` is the query served just before this one (None: none, or it is answered and the
    participant's last label says which). A repeat is due when the repeats so far, plus this
    one, stay within `repeat_share` of the participant's queries in this condition.
    """
    share = experiment.repeat_share or 0.0
    if share <= 0:
        return None
    if previous is None:
        previous = last_answered_query(session, participant=participant, run=run)
    if previous is not None and previous.repeat_of_query_id is not None:
        return None  # never two in a row
    repeats = session.scalar(
        select(func.count(Query.id)).where(
            Query.participant_id == participant.id, Query.run_id == run.id, Query.repeat_of_query_id.is_not(None)
        )
    ) or 0
    originals = session.scalar(
        select(func.count(Label.id))
        .join(Query, Query.id == Label.query_id)
        .where(*_standing(participant.id, run.id), Query.repeat_of_query_id.is_(None))
    ) or 0
    if repeats + 1 > share * (originals + repeats + 1) + 1e-9:  # (the epsilon: 0.1 * 10 is 1, not less)
        return None
    repeated = aliased(Query)
    candidates = list(
        session.execute(
            select(Query.id, Label.id)
            .join(Label, Label.query_id == Query.id)
            .where(
                *_standing(participant.id, run.id),
                Query.repeat_of_query_id.is_(None),
                Query.status == QueryStatus.answered.value,
                ~exists().where(repeated.repeat_of_query_id == Query.id, repeated.participant_id == participant.id),
            )
            .order_by(Label.answered_at, Label.id)
        ).all()
    )
    last = session.scalar(
        select(Label.id)
        .where(Label.participant_id == participant.id, Label.run_id == run.id, Label.undone_at.is_(None))
        .order_by(Label.answered_at.desc(), Label.id.desc())
        .limit(1)
    )
    candidates = [(query_id, label_id) for query_id, label_id in candidates if label_id != last]
    if previous is not None:
        candidates = [c for c in candidates if c[0] != previous.id]
    if not candidates:
        return None
    original_id, _ = (rng or _rng).choice(candidates)
    original = session.get(Query, original_id)
    assert original is not None
    repeat = Query(
        run_id=run.id, kind=original.kind, clip_a_id=original.clip_a_id, clip_b_id=original.clip_b_id, score=None,
        status=QueryStatus.served.value, participant_id=participant.id, serve_order=serve_order, shown_at=shown_at,
        repeat_of_query_id=original.id,
    )  # fmt: skip
    session.add(repeat)
    session.flush()
    return repeat


# --- agreement per participant and condition ---------------------------------------------------------


@dataclass(frozen=True)
class Consistency:
    """One participant's test–retest agreement in one condition (one assignment)."""

    assignment_id: int
    participant_id: int
    participant_code: str
    run_id: int
    condition: str
    position: int
    repeats_shown: int  # repeat queries served to them, answered or not (the one on screen too)
    repeats_answered: int  # of those, answered for real (app.vocabulary.given: not undone, skipped or practice)
    agreement: Agreement  # over the repeats answered, each against the answer it repeats


def _answer(kind: str, rating: int | None, preference: float | None, cant_tell: bool) -> Answer:
    if kind == RATING:
        return rating
    return None if cant_tell else preference


def consistency_rows(session: Session, *, experiment_id: int, run_id: int | None = None) -> list[Consistency]:
    """Per participant and condition of the experiment (or of one run): their repeats and agreement.

    A pair is a repeat's label given for real (not undone, skipped or practice) and the standing
    label of the query it repeats; a repeat whose original was taken back since has no pair.
    """
    runs_where = [Run.experiment_id == experiment_id] + ([Run.id == run_id] if run_id is not None else [])
    first, again = aliased(Label), aliased(Label)
    repeat = aliased(Query)
    pair_rows = session.execute(
        select(
            again.participant_id, again.run_id, Run.feedback_kind,
            first.rating, first.preference, first.cant_tell, again.rating, again.preference, again.cant_tell,
        )
        .select_from(again)
        .join(repeat, repeat.id == again.query_id)
        .join(Run, Run.id == again.run_id)
        .join(
            first,
            and_(
                first.query_id == repeat.repeat_of_query_id,
                first.participant_id == again.participant_id,
                first.undone_at.is_(None),
                first.skipped.is_(False),
                first.practice.is_(False),
            ),
        )
        .where(
            *runs_where, repeat.repeat_of_query_id.is_not(None),
            again.undone_at.is_(None), again.skipped.is_(False), again.practice.is_(False),
        )
        .order_by(again.id)
    )  # fmt: skip
    pairs: dict[tuple[int, int], list[tuple[Answer, Answer]]] = defaultdict(list)
    for pid, rid, kind, r1, p1, c1, r2, p2, c2 in pair_rows:
        pairs[(pid, rid)].append((_answer(kind, r1, p1, c1), _answer(kind, r2, p2, c2)))
    shown = dict(
        ((pid, rid), n)
        for pid, rid, n in session.execute(
            select(Query.participant_id, Query.run_id, func.count(Query.id))
            .join(Run, Run.id == Query.run_id)
            .where(*runs_where, Query.repeat_of_query_id.is_not(None))
            .group_by(Query.participant_id, Query.run_id)
        )
    )
    answered_repeats = dict(
        ((pid, rid), n)
        for pid, rid, n in session.execute(
            select(Label.participant_id, Label.run_id, func.count(Label.id))
            .join(Query, Query.id == Label.query_id)
            .join(Run, Run.id == Label.run_id)
            .where(*runs_where, Query.repeat_of_query_id.is_not(None), *given())
            .group_by(Label.participant_id, Label.run_id)
        )
    )
    rows = []
    for assignment, code, run in session.execute(
        select(Assignment, Participant.code, Run)
        .join(Participant, Participant.id == Assignment.participant_id)
        .join(Run, Run.id == Assignment.run_id)
        .where(*runs_where)
        .order_by(Participant.id, Assignment.position)
    ):
        key = (assignment.participant_id, run.id)
        rows.append(
            Consistency(
                assignment_id=assignment.id,
                participant_id=assignment.participant_id,
                participant_code=code,
                run_id=run.id,
                condition=condition_name(run.feedback_kind, run.n_classes),
                position=assignment.position,
                repeats_shown=shown.get(key, 0),
                repeats_answered=answered_repeats.get(key, 0),
                agreement=retest_agreement(run.feedback_kind, pairs.get(key, []), n_classes=run.n_classes),  # type: ignore[arg-type]
            )
        )
    return rows
