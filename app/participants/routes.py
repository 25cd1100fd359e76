"""The participant's labelling API, used by the page and by any scripted rater."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from fastapi.responses import JSONResponse

from app.clips.service import participant_clip_url
from app.clips.routes import ClipKeyDep
from app.deps import SessionDep, WriterSessionDep
from app.middleware import NO_STORE, no_store
from app.models import Label, Query, utcnow
from app.participants import flow, labelling
from app.schemas import ClipRef, LabelIn, LabelOut, NextQueryOut, ParticipantOut, UpcomingQueryOut

router = APIRouter(dependencies=[Depends(no_store)])  # every answer is one participant's, under their token

# Seconds a client waits before asking again when no clip is ready.
RETRY_AFTER_S = 2


def _label_out(label: Label, labels_given: int) -> LabelOut:
    return LabelOut(
        id=label.client_id,
        query_id=label.query_id,
        rating=label.rating,
        preference=label.preference,
        cant_tell=label.cant_tell,
        skipped=label.skipped,
        shown_at=label.shown_at,
        answered_at=label.answered_at,
        response_ms=label.response_ms,
        undone=label.undone_at is not None,
        labels_given=labels_given,
    )


def _clips(query: Query, token: str, key: bytes) -> list[ClipRef]:
    """The query's clips, each with the URL that serves it to this participant (no cookie needed)."""
    clip_ids = [query.clip_a_id] + ([query.clip_b_id] if query.clip_b_id is not None else [])
    return [ClipRef(id=cid, url=participant_clip_url(key, token, cid)) for cid in clip_ids]


def _labels_given(db: SessionDep, participant, label: Label) -> int:  # type: ignore[no-untyped-def]
    return labelling.count_labels(db, participant=participant, run_id=label.run_id, practice=label.practice)


@router.get("/api/participant/{token}", response_model=ParticipantOut)
def participant_status(token: str, db: SessionDep) -> ParticipantOut:
    participant = labelling.get_participant(db, token=token)
    state = flow.current_state(db, participant=participant)
    if state.assignment is None or state.stage.kind not in ("practice", "condition"):
        return ParticipantOut(labels_given=0, classes=[], kind=None, ends_at=None)
    run = labelling.run_for(db, state.assignment)
    return ParticipantOut(
        labels_given=labelling.count_labels(
            db, participant=participant, run_id=run.id, practice=state.stage.kind == "practice"
        ),
        classes=run.class_labels,
        kind=run.feedback_kind,  # type: ignore[arg-type]
        ends_at=state.ends_at,
    )


@router.get(
    "/api/participant/{token}/next",
    response_model=NextQueryOut,
    responses={
        204: {
            "description": "Nothing ready yet; ask again after Retry-After seconds. The condition's clock stands "
            "still meanwhile. Wait-Workers: trainer workers alive; Wait-Place: the participant's run's place in "
            "line for a worker (absent: a worker trains it now); Wait-Estimate-S: the estimated wait (absent: "
            "cannot be told); Wait-Paused: 1 while a researcher has paused the participant's run (then no place "
            "and no estimate: it waits until they resume it, or stop it, which ends the condition)."
        }
    },
)
def next_query(token: str, db: WriterSessionDep, key: ClipKeyDep) -> NextQueryOut | Response:
    participant = labelling.get_participant(db, token=token)
    result = labelling.next_queries(db, participant=participant, now=utcnow(), ahead=1)
    target, queries = result.target, result.queries
    if not queries:
        headers = {"Retry-After": str(RETRY_AFTER_S), **NO_STORE}
        if result.wait is not None:  # why nothing is ready, for the waiting page
            headers["Wait-Workers"] = str(result.wait.workers_alive)
            if result.wait.paused:
                headers["Wait-Paused"] = "1"
            if result.wait.place is not None:
                headers["Wait-Place"] = str(result.wait.place)
            if result.wait.estimated_wait_s is not None:
                headers["Wait-Estimate-S"] = f"{result.wait.estimated_wait_s:.0f}"
        return Response(status_code=204, headers=headers)
    query = queries[0]
    assert query.shown_at is not None  # set when it comes on screen
    return NextQueryOut(
        query_id=query.id,
        kind=query.kind,  # type: ignore[arg-type]
        clips=_clips(query, token, key),
        upcoming=UpcomingQueryOut(
            query_id=queries[1].id, kind=queries[1].kind, clips=_clips(queries[1], token, key)  # type: ignore[arg-type]
        )
        if len(queries) > 1
        else None,
        classes=target.run.class_labels,
        shown_at=query.shown_at,
        labels_given=result.labels_given,
        ends_at=target.ends_at,
        practice=target.practice,
    )


@router.post(
    "/api/participant/{token}/labels",
    response_model=LabelOut,
    status_code=201,
    responses={200: {"description": "Replay of a stored label id: the stored label, nothing new stored."}},
)
def post_label(token: str, body: LabelIn, db: WriterSessionDep) -> JSONResponse:
    participant = labelling.get_participant(db, token=token)
    result = labelling.submit_label(db, participant=participant, data=body, now=utcnow())
    out = _label_out(result.label, result.labels_given)
    return JSONResponse(out.model_dump(mode="json"), status_code=201 if result.created else 200, headers=NO_STORE)


@router.delete("/api/participant/{token}/labels/last", response_model=LabelOut)
def undo_last_label(token: str, db: WriterSessionDep) -> LabelOut:
    """Undo the last label of the current stage; its query is served again."""
    participant = labelling.get_participant(db, token=token)
    label = labelling.undo_last_label(db, participant=participant, now=utcnow())
    return _label_out(label, _labels_given(db, participant, label))


@router.delete("/api/participant/{token}/labels/{label_id}", response_model=LabelOut)
def undo_label(token: str, label_id: str, db: WriterSessionDep) -> LabelOut:
    """Undo the label with this client id, if it is the last one; repeating it changes nothing."""
    participant = labelling.get_participant(db, token=token)
    label = labelling.undo_label(db, participant=participant, client_id=label_id, now=utcnow())
    return _label_out(label, _labels_given(db, participant, label))
