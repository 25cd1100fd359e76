"""The participant's page and the JSON API it (and any scripted rater) uses."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import HTMLResponse, JSONResponse

from app.deps import SessionDep
from app.models import Label, Query, utcnow
from app.schemas import ClipRef, LabelIn, LabelOut, NextQueryOut, ParticipantOut
from app.services import labelling

router = APIRouter()

# Seconds a client waits before asking again when no clip is ready.
RETRY_AFTER_S = 2


@router.get("/p/{token}", response_class=HTMLResponse, include_in_schema=False)
def participant_page(token: str, request: Request, db: SessionDep) -> HTMLResponse:
    participant = labelling.get_participant(db, token=token)
    experiment = labelling.experiment_of(db, participant)
    return request.app.state.templates.TemplateResponse(
        request,
        "participant.html",
        {"token": token, "experiment": experiment, "classes": experiment.class_labels},
    )


def _query_out(db: SessionDep, query: Query, classes: list[str], labels_given: int) -> NextQueryOut:
    clip_ids = [query.clip_a_id] + ([query.clip_b_id] if query.clip_b_id is not None else [])
    assert query.shown_at is not None  # set when served
    return NextQueryOut(
        query_id=query.id,
        kind=query.kind,  # type: ignore[arg-type]
        clips=[ClipRef(id=cid, url=f"/clips/{cid}.mp4") for cid in clip_ids],
        classes=classes,
        shown_at=query.shown_at,
        labels_given=labels_given,
    )


def _label_out(label: Label, labels_given: int) -> LabelOut:
    return LabelOut(
        id=label.client_id,
        query_id=label.query_id,
        rating=label.rating,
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
    experiment = labelling.experiment_of(db, participant)
    return ParticipantOut(
        labels_given=labelling.count_labels(db, participant=participant),
        classes=experiment.class_labels,
        kind=experiment.feedback_kind,  # type: ignore[arg-type]
    )


@router.get(
    "/api/participant/{token}/next",
    response_model=NextQueryOut,
    responses={204: {"description": "Nothing ready yet; ask again after Retry-After seconds."}},
)
def next_query(token: str, db: SessionDep) -> NextQueryOut | Response:
    participant = labelling.get_participant(db, token=token)
    experiment = labelling.experiment_of(db, participant)
    query = labelling.next_query(db, participant=participant, now=utcnow())
    if query is None:
        return Response(status_code=204, headers={"Retry-After": str(RETRY_AFTER_S)})
    return _query_out(db, query, experiment.class_labels, labelling.count_labels(db, participant=participant))


@router.post(
    "/api/participant/{token}/labels",
    response_model=LabelOut,
    status_code=201,
    responses={200: {"description": "Replay of a stored label id: the stored label, nothing new stored."}},
)
def post_label(token: str, body: LabelIn, db: SessionDep) -> JSONResponse:
    participant = labelling.get_participant(db, token=token)
    result = labelling.submit_label(db, participant=participant, data=body, now=utcnow())
    out = _label_out(result.label, labelling.count_labels(db, participant=participant))
    return JSONResponse(out.model_dump(mode="json"), status_code=201 if result.created else 200)


@router.delete("/api/participant/{token}/labels/last", response_model=LabelOut)
def undo_last_label(token: str, db: SessionDep) -> LabelOut:
    participant = labelling.get_participant(db, token=token)
    label = labelling.undo_last_label(db, participant=participant, now=utcnow())
    return _label_out(label, labelling.count_labels(db, participant=participant))
