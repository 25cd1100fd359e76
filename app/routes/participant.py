"""The participant's page and the JSON API it (and any scripted rater) uses."""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, Request, Response
from fastapi.responses import HTMLResponse, JSONResponse

from app.deps import SessionDep
from app.models import Experiment, Label, Query, Run, utcnow
from app.schemas import ClipRef, LabelIn, LabelOut, NextQueryOut, ParticipantOut
from app.services import labelling

router = APIRouter()

# Seconds a client waits before asking again when no clip is ready.
RETRY_AFTER_S = 2


@router.get("/p/{token}", response_class=HTMLResponse, include_in_schema=False)
def participant_page(token: str, request: Request, db: SessionDep) -> HTMLResponse:
    participant = labelling.get_participant(db, token=token)
    assignment = labelling.current_assignment(db, participant=participant)
    run = labelling.run_of(db, assignment) if assignment is not None else None
    return request.app.state.templates.TemplateResponse(
        request,
        "participant.html",
        {
            "token": token,
            "experiment": db.get(Experiment, participant.experiment_id),
            "run": run,
            "kind": run.feedback_kind if run is not None else None,
            "classes": run.class_labels if run is not None else [],
        },
    )


def _query_out(query: Query, run: Run, ends_at: datetime | None, labels_given: int) -> NextQueryOut:
    clip_ids = [query.clip_a_id] + ([query.clip_b_id] if query.clip_b_id is not None else [])
    assert query.shown_at is not None  # set when served
    return NextQueryOut(
        query_id=query.id,
        kind=query.kind,  # type: ignore[arg-type]
        clips=[ClipRef(id=cid, url=f"/clips/{cid}.mp4") for cid in clip_ids],
        classes=run.class_labels,
        shown_at=query.shown_at,
        labels_given=labels_given,
        ends_at=ends_at,
    )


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


@router.get("/api/participant/{token}", response_model=ParticipantOut)
def participant_status(token: str, db: SessionDep) -> ParticipantOut:
    participant = labelling.get_participant(db, token=token)
    assignment = labelling.current_assignment(db, participant=participant)
    if assignment is None:
        return ParticipantOut(labels_given=0, classes=[], kind=None, ends_at=None)
    run = labelling.run_of(db, assignment)
    return ParticipantOut(
        labels_given=labelling.count_labels(db, participant=participant, run_id=run.id),
        classes=run.class_labels,
        kind=run.feedback_kind,  # type: ignore[arg-type]
        ends_at=assignment.ends_at,
    )


@router.get(
    "/api/participant/{token}/next",
    response_model=NextQueryOut,
    responses={204: {"description": "Nothing ready yet; ask again after Retry-After seconds."}},
)
def next_query(token: str, db: SessionDep) -> NextQueryOut | Response:
    participant = labelling.get_participant(db, token=token)
    query = labelling.next_query(db, participant=participant, now=utcnow())
    if query is None:
        return Response(status_code=204, headers={"Retry-After": str(RETRY_AFTER_S)})
    assignment = labelling.current_assignment(db, participant=participant)
    assert assignment is not None  # next_query checked it
    run = labelling.run_of(db, assignment)
    return _query_out(query, run, assignment.ends_at, labelling.count_labels(db, participant=participant, run_id=run.id))


@router.post(
    "/api/participant/{token}/labels",
    response_model=LabelOut,
    status_code=201,
    responses={200: {"description": "Replay of a stored label id: the stored label, nothing new stored."}},
)
def post_label(token: str, body: LabelIn, db: SessionDep) -> JSONResponse:
    participant = labelling.get_participant(db, token=token)
    result = labelling.submit_label(db, participant=participant, data=body, now=utcnow())
    out = _label_out(result.label, labelling.count_labels(db, participant=participant, run_id=result.label.run_id))
    return JSONResponse(out.model_dump(mode="json"), status_code=201 if result.created else 200)


@router.delete("/api/participant/{token}/labels/last", response_model=LabelOut)
def undo_last_label(token: str, db: SessionDep) -> LabelOut:
    participant = labelling.get_participant(db, token=token)
    label = labelling.undo_last_label(db, participant=participant, now=utcnow())
    return _label_out(label, labelling.count_labels(db, participant=participant, run_id=label.run_id))
