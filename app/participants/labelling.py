"""What a participant does: get the next query, give a label, undo it."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import bindparam, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, contains_eager

from app.errors import Conflict, ErrorCode, Gone, Invalid, NotFound
from app.models import Assignment, Label, Participant, Query, QueryStatus, Run
from app.participants import admission, clock
from app.participants.flow import LabellingTarget, check_in_study, labelling_target
from app.raters import attention, repeats
from app.schemas import LabelIn
from app.vocabulary import PREFERENCE, RATING, given

# A few tries are enough: each lost race means another participant took a query.
_CLAIM_ATTEMPTS = 5

_SERVED = QueryStatus.served.value
_PENDING = QueryStatus.pending.value

# The statements of the label POST and the next GET are built once, with bound parameters:
# building a statement and its cache key costs more Python time than SQLite takes to run it.

# The experiment, the assignments and their runs come along: the flow needs them on every
# request (app.participants.flow reads them from the participant).
_PARTICIPANT_BY_TOKEN = (
    select(Participant)
    .join(Participant.experiment)
    .outerjoin(Participant.assignments)
    .outerjoin(Assignment.run)
    .options(
        contains_eager(Participant.experiment),
        contains_eager(Participant.assignments).contains_eager(Assignment.run),
    )
    .where(Participant.token == bindparam("token"))
    .order_by(Assignment.position)
)
# One statement per stage kind (app.vocabulary.given, for practice or for real), built once.
_COUNT_LABELS = {
    practice: select(func.count(Label.id)).where(
        Label.participant_id == bindparam("participant_id"),
        Label.run_id == bindparam("run_id"),
        *given(practice=practice),
    )
    for practice in (False, True)
}
_LABEL_BY_CLIENT_ID = select(Label).where(
    Label.participant_id == bindparam("participant_id"), Label.client_id == bindparam("client_id")
)
# Reloaded from the database each time (populate_existing): the served state is shared by
# requests, and _PROMOTE below changes it without touching loaded objects.
_SERVED_QUERIES = (
    select(Query)
    .where(
        Query.participant_id == bindparam("participant_id"),
        Query.run_id == bindparam("run_id"),
        Query.status == _SERVED,
    )
    .order_by(Query.serve_order, Query.id)
    .execution_options(populate_existing=True)
)
# Claim the run's first pending query in one statement: pick, take and load it. The update is
# conditional, so of two requests racing for one query exactly one gets it; on PostgreSQL the
# pick skips a row another transaction has locked (is claiming) instead of waiting for it.
# (Bound names inside an UPDATE must differ from its columns' names.)
_FIRST_PENDING = (
    select(Query.id)
    .where(Query.run_id == bindparam("from_run"), Query.status == _PENDING)
    .order_by(Query.id)
    .limit(1)
    .with_for_update(skip_locked=True)
    .scalar_subquery()
)
_CLAIM = (
    update(Query)
    .where(Query.id == _FIRST_PENDING, Query.status == _PENDING)
    .values(
        status=_SERVED,
        participant_id=bindparam("to_participant"),
        serve_order=bindparam("order"),
        shown_at=bindparam("shown"),
    )
    .returning(Query)
    .execution_options(synchronize_session=False, populate_existing=True)
)
# After an answer the preloaded query comes on screen: its shown time starts now. On the table,
# not the entity: no loaded object needs it (_SERVED_QUERIES reloads), and the ORM's update
# machinery costs more than the statement.
_QUERY = Query.__table__.c
_PROMOTE = (
    update(Query.__table__)
    .where(
        _QUERY.id
        == select(_QUERY.id)
        .where(
            _QUERY.participant_id == bindparam("of_participant"),
            _QUERY.run_id == bindparam("of_run"),
            _QUERY.status == _SERVED,
        )
        .order_by(_QUERY.serve_order, _QUERY.id)
        .limit(1)
        .scalar_subquery(),
        _QUERY.shown_at.is_(None),
    )
    .values(shown_at=bindparam("now"))
)
_ANY_PENDING = select(Query.id).where(Query.run_id == bindparam("run_id"), Query.status == _PENDING).limit(1)


@dataclass(frozen=True)
class SubmitResult:
    label: Label
    created: bool  # False when the client replayed an id already stored
    labels_given: int  # in the label's run and stage (practice or not), after this one


@dataclass(frozen=True)
class NextQueries:
    target: LabellingTarget  # where labels go now
    queries: list[Query]  # on screen now first, then the ones to preload; empty: nothing ready
    labels_given: int
    wait: admission.WaitInfo | None = None  # nothing ready: their place in line, the estimated wait


def get_participant(session: Session, *, token: str) -> Participant:
    """The participant with this link token; NotFound, or Gone if their experiment is archived."""
    participant = session.scalars(_PARTICIPANT_BY_TOKEN, {"token": token}).unique().first()
    if participant is None:
        raise NotFound("unknown participant token", code=ErrorCode.participant_not_found)
    if participant.experiment.archived:
        # Archiving ends labelling; what the participant gave is kept, and unarchiving reopens it.
        raise Gone("this study is closed", code=ErrorCode.study_closed)
    return participant


def run_for(session: Session, assignment: Assignment) -> Run:
    return assignment.run  # loaded with the assignment by the flow; else one lookup


def count_labels(session: Session, *, participant: Participant, run_id: int, practice: bool = False) -> int:
    """The participant's "Labels given" counter: labels given for one run (app.vocabulary.given)."""
    return session.scalar(_COUNT_LABELS[practice], {"participant_id": participant.id, "run_id": run_id}) or 0


def served_queries(session: Session, *, participant: Participant, run_id: int) -> list[Query]:
    """Queries served to this participant in this run and not answered: the current one first."""
    return list(session.scalars(_SERVED_QUERIES, {"participant_id": participant.id, "run_id": run_id}))


def _check_or_repeat(
    session: Session, *, participant: Participant, run: Run, previous: Query | None, serve_order: int,
    shown_at: datetime | None,
) -> Query | None:
    """Now and then a clip with a known answer (app.raters.attention), else, for rater
    consistency, one they labelled before (app.raters.repeats); None when neither is due."""
    experiment = participant.experiment
    for share, make in ((experiment.attention_share, attention.make_check), (experiment.repeat_share, repeats.make_repeat)):
        if share:
            query = make(
                session, experiment=experiment, participant=participant, run=run, previous=previous,
                serve_order=serve_order, shown_at=shown_at,
            )
            if query is not None:
                return query
    return None


def next_queries(session: Session, *, participant: Participant, now: datetime, ahead: int = 1) -> NextQueries:
    """Where labels go now, and the query on screen now, then up to `ahead` more for the page to preload.

    Queries already served to the participant and unanswered come first (a reload shows the
    same clip; an undone label's query comes back); more are claimed from the run's pending
    queue with a conditional update, so two participants never get the same one.
    Empty when nothing is ready. One commit at the end.
    """
    target = labelling_target(session, participant=participant, now=now)
    served = served_queries(session, participant=participant, run_id=target.run.id)
    attempts = 0
    while len(served) < 1 + ahead and attempts < _CLAIM_ATTEMPTS:
        order, shown = ((served[-1].serve_order or 0) + 1 if served else 1), (None if served else now)
        if not target.practice:
            rater_query = _check_or_repeat(
                session, participant=participant, run=target.run, previous=served[-1] if served else None,
                serve_order=order, shown_at=shown,
            )
            if rater_query is not None:
                served.append(rater_query)
                continue
        claimed = session.scalars(
            _CLAIM,
            {"from_run": target.run.id, "to_participant": participant.id, "order": order, "shown": shown},
        ).first()
        if claimed is not None:
            served.append(claimed)
        elif not session.scalar(_ANY_PENDING, {"run_id": target.run.id}):
            break  # the queue is empty
        else:
            attempts += 1  # another participant took it
    if served and served[0].shown_at is None:
        served[0].shown_at = now  # the preloaded query comes on screen now
    if not target.practice:
        # The clock counts only time with a clip on offer (app.participants.clock).
        clock.set_offer(target.assignment, offered=bool(served), now=now)
        cause = clock.run_end_cause(target.run) if not served else None
        if cause is not None:
            clock.end_dry(target.assignment, now, cause)  # none will come: their next request finds time up
    labels_given = count_labels(session, participant=participant, run_id=target.run.id, practice=target.practice)
    wait = None
    if not served:
        since = participant.stage_started_at if target.practice else target.assignment.paused_since
        if admission.should_turn_away(session, participant=participant, since=since, now=now):
            from app.enrolment.service import turn_away  # enrolment builds on the flow, as this does

            turn_away(session, participant=participant, now=now)
            check_in_study(participant)  # raises: the page goes to the last page, with the full code, at once
        wait = admission.wait_info(session, participant=participant, run_id=target.run.id, since=since, now=now)
    session.commit()
    return NextQueries(target, served, labels_given, wait)


def _promote_next(session: Session, *, participant: Participant, run_id: int, now: datetime) -> None:
    """After an answer, the preloaded query comes on screen: its shown time starts now."""
    session.execute(_PROMOTE, {"of_participant": participant.id, "of_run": run_id, "now": now})


def _check_value(run: Run, query: Query, data: LabelIn) -> None:
    """The answer fits the query's kind and the run's classes, or Invalid."""
    sent = data.model_fields_set
    if "rating" in sent and "preference" in sent:
        raise Invalid("give either rating or preference, not both")
    if data.skip:
        if data.rating is not None or data.preference is not None:
            raise Invalid("a skip carries no rating or preference")
        return
    if query.kind == RATING:
        if "preference" in sent:
            raise Invalid(f"query {query.id} is a rating query: send rating, not preference")
        if data.rating is None:
            raise Invalid("rating is required (or skip: true)")
        assert run.n_classes is not None
        if not 0 <= data.rating < run.n_classes:
            raise Invalid(f"rating must be an integer in 0..{run.n_classes - 1}")
    else:
        if "rating" in sent:
            raise Invalid(f"query {query.id} is a preference query: send preference, not rating")
        if "preference" not in sent:
            raise Invalid("preference is required: 0, 1, 0.5 or null (can't tell); or skip: true")


def _same_answer(label: Label, data: LabelIn) -> bool:
    cant_tell = "preference" in data.model_fields_set and data.preference is None
    return (
        label.query_id == data.query_id
        and label.rating == data.rating
        and label.preference == data.preference
        and label.cant_tell == cant_tell
        and label.skipped == data.skip
    )


def _find_by_client_id(session: Session, participant: Participant, client_id: str) -> Label | None:
    return session.scalar(_LABEL_BY_CLIENT_ID, {"participant_id": participant.id, "client_id": client_id})


def _stored(session: Session, participant: Participant, label: Label, *, created: bool) -> SubmitResult:
    given = count_labels(session, participant=participant, run_id=label.run_id, practice=label.practice)
    return SubmitResult(label, created=created, labels_given=given)


def submit_label(session: Session, *, participant: Participant, data: LabelIn, now: datetime) -> SubmitResult:
    """Store one label. Replaying a stored client id returns that label and stores nothing."""
    existing = _find_by_client_id(session, participant, data.id)
    if existing is not None:
        if not _same_answer(existing, data):
            raise Conflict(
                f"label id {data.id} was already used for a different answer", code=ErrorCode.label_id_reused
            )
        return _stored(session, participant, existing, created=False)

    query = session.get(Query, data.query_id)
    if query is None:
        raise NotFound(f"unknown query {data.query_id}", code=ErrorCode.query_not_found)
    if query.participant_id != participant.id:
        raise Conflict(f"query {query.id} was not served to this participant", code=ErrorCode.query_not_served)
    target = labelling_target(session, participant=participant, now=now)
    if query.run_id != target.run.id:
        raise Conflict(f"query {query.id} belongs to another condition", code=ErrorCode.query_other_condition)
    _check_value(target.run, query, data)
    if query.status != _SERVED:
        raise Conflict(f"query {query.id} is already answered", code=ErrorCode.query_answered)

    response_ms = data.response_ms
    if response_ms is None and query.shown_at is not None:
        response_ms = (now - query.shown_at).total_seconds() * 1000
    label = Label(
        client_id=data.id,
        query_id=query.id,
        participant_id=participant.id,
        run_id=query.run_id,
        rating=data.rating,
        preference=data.preference,
        cant_tell=not data.skip and query.kind == PREFERENCE and data.preference is None,
        skipped=data.skip,
        practice=target.practice,
        shown_at=query.shown_at,
        client_shown_at=data.client_shown_at,
        answered_at=now,
        response_ms=response_ms,
        attention_check=query.attention_check_id is not None,  # kept apart by app.vocabulary
    )
    # The conditional update and the insert commit together: of two answers racing for one
    # query, exactly one is stored.
    answered = session.execute(
        update(Query)
        .where(Query.id == query.id, Query.status == _SERVED)
        .values(status=QueryStatus.answered.value)
    )
    if answered.rowcount == 1:
        session.add(label)
        try:
            session.flush()  # here, not in a later statement's autoflush: a taken id is an IntegrityError
        except IntegrityError:
            pass
        else:
            _promote_next(session, participant=participant, run_id=query.run_id, now=now)
            result = _stored(session, participant, label, created=True)  # counted before the commit: one transaction
            session.commit()
            return result
    # Lost a race: another request answered this query first, perhaps a retry of this one.
    session.rollback()
    stored = _find_by_client_id(session, participant, data.id)
    if stored is not None and _same_answer(stored, data):
        return _stored(session, participant, stored, created=False)
    raise Conflict(f"query {query.id} is already answered", code=ErrorCode.query_answered)


def _undo(session: Session, *, participant: Participant, label: Label, now: datetime) -> Label:
    """Mark a label undone (kept, never trained on) and put its query back in front."""
    if label.undone_at is not None:
        return label  # a retried undo
    label.undone_at = now
    served = served_queries(session, participant=participant, run_id=label.run_id)
    front = min((q.serve_order or 0 for q in served), default=1) - 1
    for query in served:
        query.shown_at = None  # no longer on screen
    session.execute(
        update(Query)
        .where(Query.id == label.query_id)
        .values(status=QueryStatus.served.value, participant_id=participant.id, serve_order=front, shown_at=now)
    )
    session.commit()
    return label


def undo_last_label(session: Session, *, participant: Participant, now: datetime) -> Label:
    """Undo the participant's last label in the current stage."""
    target = labelling_target(session, participant=participant, now=now, for_undo=True)
    label = session.scalar(
        select(Label)
        .where(
            Label.participant_id == participant.id,
            Label.run_id == target.run.id,
            Label.practice.is_(target.practice),
            Label.undone_at.is_(None),
        )
        .order_by(Label.answered_at.desc(), Label.id.desc())
        .limit(1)
    )
    if label is None:
        raise NotFound("there is no label to undo", code=ErrorCode.nothing_to_undo)
    return _undo(session, participant=participant, label=label, now=now)


def undo_label(session: Session, *, participant: Participant, client_id: str, now: datetime) -> Label:
    """Undo the label with this client id, if it is the last one given (safe to retry)."""
    label = _find_by_client_id(session, participant, client_id)
    if label is None:
        raise NotFound(f"unknown label {client_id}", code=ErrorCode.label_not_found)
    if label.undone_at is not None:
        return label
    target = labelling_target(session, participant=participant, now=now, for_undo=True)
    last = session.scalar(
        select(Label.id)
        .where(
            Label.participant_id == participant.id,
            Label.run_id == target.run.id,
            Label.practice.is_(target.practice),
            Label.undone_at.is_(None),
        )
        .order_by(Label.answered_at.desc(), Label.id.desc())
        .limit(1)
    )
    if last != label.id:
        raise Conflict("only the last label can be undone", code=ErrorCode.not_last_label)
    return _undo(session, participant=participant, label=label, now=now)
