"""What a participant does: get the next query, give a label, undo it."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.errors import Conflict, Invalid, NotFound
from app.models import Experiment, Label, Participant, Query, QueryStatus
from app.schemas import LabelIn

# A few tries are enough: each lost race means another participant took a query.
_CLAIM_ATTEMPTS = 5


@dataclass(frozen=True)
class SubmitResult:
    label: Label
    created: bool  # False when the client replayed an id already stored


def get_participant(session: Session, *, token: str) -> Participant:
    """The participant with this link token, or NotFound."""
    participant = session.scalar(select(Participant).where(Participant.token == token))
    if participant is None:
        raise NotFound("unknown participant token")
    return participant


def experiment_of(session: Session, participant: Participant) -> Experiment:
    experiment = session.get(Experiment, participant.experiment_id)
    assert experiment is not None  # foreign key
    return experiment


def count_labels(session: Session, *, participant: Participant) -> int:
    """Labels given and not undone, skips excluded."""
    return session.scalar(
        select(func.count(Label.id)).where(
            Label.participant_id == participant.id,
            Label.undone_at.is_(None),
            Label.skipped.is_(False),
        )
    ) or 0


def next_query(session: Session, *, participant: Participant, now: datetime) -> Query | None:
    """The query this participant should see now, or None when nothing is ready.

    A query already served to them and unanswered comes first (a reload shows the same clip;
    an undone label's query comes back); otherwise the oldest pending query of their run is
    claimed with a conditional update, so two participants never get the same one.
    """
    served = session.scalar(
        select(Query)
        .where(Query.participant_id == participant.id, Query.status == QueryStatus.served.value)
        .order_by(Query.shown_at.desc(), Query.id.desc())
        .limit(1)
    )
    if served is not None:
        return served
    if participant.run_id is None:
        return None

    for _ in range(_CLAIM_ATTEMPTS):
        candidate_id = session.scalar(
            select(Query.id)
            .where(Query.run_id == participant.run_id, Query.status == QueryStatus.pending.value)
            .order_by(Query.id)
            .limit(1)
        )
        if candidate_id is None:
            return None
        claimed = session.execute(
            update(Query)
            .where(Query.id == candidate_id, Query.status == QueryStatus.pending.value)
            .values(status=QueryStatus.served.value, participant_id=participant.id, shown_at=now)
        )
        session.commit()
        if claimed.rowcount == 1:
            return session.get(Query, candidate_id, populate_existing=True)
    return None


def _check_value(experiment: Experiment, query: Query, data: LabelIn) -> None:
    if data.skip:
        if data.rating is not None:
            raise Invalid("a skip carries no rating")
        return
    if query.kind != "rating":
        raise Invalid(f"query {query.id} is a {query.kind} query; this API takes ratings only")
    if data.rating is None:
        raise Invalid("rating is required (or skip: true)")
    if not 0 <= data.rating < experiment.n_classes:
        raise Invalid(f"rating must be an integer in 0..{experiment.n_classes - 1}")


def _same_answer(label: Label, data: LabelIn) -> bool:
    return label.query_id == data.query_id and label.rating == data.rating and label.skipped == data.skip


def submit_label(session: Session, *, participant: Participant, data: LabelIn, now: datetime) -> SubmitResult:
    """Store one label. Replaying a stored client id returns that label and stores nothing."""
    existing = session.scalar(
        select(Label).where(Label.participant_id == participant.id, Label.client_id == data.id)
    )
    if existing is not None:
        if not _same_answer(existing, data):
            raise Conflict(f"label id {data.id} was already used for a different answer")
        return SubmitResult(existing, created=False)

    query = session.get(Query, data.query_id)
    if query is None:
        raise NotFound(f"unknown query {data.query_id}")
    experiment = experiment_of(session, participant)
    _check_value(experiment, query, data)
    if query.participant_id != participant.id:
        raise Conflict(f"query {query.id} was not served to this participant")
    if query.status != QueryStatus.served.value:
        raise Conflict(f"query {query.id} is already answered")

    response_ms = data.response_ms
    if response_ms is None and query.shown_at is not None:
        response_ms = (now - query.shown_at).total_seconds() * 1000
    label = Label(
        client_id=data.id,
        query_id=query.id,
        participant_id=participant.id,
        run_id=query.run_id,
        rating=None if data.skip else data.rating,
        skipped=data.skip,
        shown_at=query.shown_at,
        client_shown_at=data.client_shown_at,
        answered_at=now,
        response_ms=response_ms,
    )
    # The status check and the label insert commit together; the conditional update
    # makes a concurrent second answer to the same query lose cleanly.
    answered = session.execute(
        update(Query)
        .where(Query.id == query.id, Query.status == QueryStatus.served.value)
        .values(status=QueryStatus.answered.value)
    )
    if answered.rowcount == 1:
        session.add(label)
        try:
            session.commit()
            return SubmitResult(label, created=True)
        except IntegrityError:
            pass
    # Lost a race: another request answered this query first, perhaps a retry of this one.
    session.rollback()
    stored = session.scalar(
        select(Label).where(Label.participant_id == participant.id, Label.client_id == data.id)
    )
    if stored is not None and _same_answer(stored, data):
        return SubmitResult(stored, created=False)
    raise Conflict(f"query {query.id} is already answered")


def undo_last_label(session: Session, *, participant: Participant, now: datetime) -> Label:
    """Mark the participant's last label undone (kept, never trained on) and serve its query again."""
    label = session.scalar(
        select(Label)
        .where(Label.participant_id == participant.id, Label.undone_at.is_(None))
        .order_by(Label.answered_at.desc(), Label.id.desc())
        .limit(1)
    )
    if label is None:
        raise NotFound("there is no label to undo")
    label.undone_at = now
    session.execute(
        update(Query)
        .where(Query.id == label.query_id)
        .values(status=QueryStatus.served.value, participant_id=participant.id, shown_at=now)
    )
    session.commit()
    return label
