"""The researcher's pages: the overview, and experiments (create, edit, clone, archive, participants).

Every page needs a login (``ResearcherDep``); every POST also a CSRF token (``ResearcherCsrfDep``).
Views are thin: the work is in the package's other modules (``service``, ``forms``, ``samples``,
``balancing``, ``roster``, ``editable``).
"""

from __future__ import annotations

import random
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse, Response
from starlette.datastructures import UploadFile

from app import pages
from app.accounts import service as accounts
from app.accounts.auth import ResearcherCsrfDep, ResearcherDep
from app.conditions import MAX_CLASSES, parse_conditions, shown_conditions
from app.deps import SessionDep
from app.enrolment import service as enrolment_service
from app.errors import Conflict, ErrorCode, Invalid, ServiceError
from app.experiments import balancing, editable, forms, overview, roster, samples, service, uploads
from app.markdown import render_markdown
from app.middleware import NO_STORE
from app.models import Experiment, utcnow
from app.participants.study import consent_summary
from app.raters import anchors, attention
from app.runs import service as runs

router = APIRouter()

# Messages shown after a redirect, chosen by a fixed key (no text from the URL is echoed).
NOTICES = {
    "created": "Experiment created.",
    "saved": "Changes saved.",
    "cloned": "This is a new copy: edit it, then add participants.",
    "archived": "Experiment archived: it is hidden from the overview; its data is kept; its runs are paused.",
    "unarchived": "Experiment restored to the overview; the runs archiving paused are resumed.",
    "run-pause": "Run paused: a worker training it saves a checkpoint and lets it go at its next rollout end.",
    "run-resume": "Run resumed: a worker will take it up from its newest checkpoint.",
    "run-stop": "Run stopped for good: a worker training it saves a last checkpoint at its next rollout end.",
    "sample-added": "Sample video added.",
    "sample-deleted": "Sample video removed.",
    "participants-added": "Participants added: send each their link.",
    "enrolment-opened": "The enrolment link is open: give it to the recruiting platform.",
    "enrolment-saved": "Enrolment settings saved.",
    "enrolment-closed": "The enrolment link is closed: nobody new can join; who joined can still come back.",
    "anchor-added": "Class anchor added.",
    "anchor-deleted": "Class anchor removed.",
    "check-added": "Attention check added.",
    "check-deleted": "Attention check removed.",
}


# --- overview -------------------------------------------------------------------------------


@router.get("/", response_class=HTMLResponse, include_in_schema=False)
def index(request: Request, db: SessionDep, researcher: ResearcherDep) -> HTMLResponse:
    return pages.render(
        request,
        "researcher/index.html",
        {"experiments": overview.list_experiments(db), "archived": service.list_archived(db)},
    )


# --- experiments ----------------------------------------------------------------------------


def _form_page(
    request: Request,
    *,
    experiment: Experiment | None,
    values: dict[str, Any],
    errors: dict[str, str] | None = None,
    refusal: str | None = None,
    locked: bool = False,
    status_code: int = 200,
) -> HTMLResponse:
    return pages.render(
        request,
        "researcher/experiment_form.html",
        {
            "experiment": experiment,
            "values": values,
            "errors": errors or {},
            "labels": forms.FIELD_LABELS,
            "refusal": refusal,
            "locked": locked,
            "max_conditions": forms.MAX_CONDITIONS,
            "max_classes": MAX_CLASSES,
        },
        status_code=status_code,
    )


@router.get("/experiments/new", response_class=HTMLResponse, include_in_schema=False)
def new_experiment_page(request: Request, researcher: ResearcherDep) -> HTMLResponse:
    return _form_page(request, experiment=None, values=forms.form_values(None))


@router.post("/experiments/new", response_class=HTMLResponse, include_in_schema=False)
def create_experiment(request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep) -> Response:
    fields = pages.form_texts(form)
    try:
        data = forms.parse_experiment_form(fields)
    except forms.FormErrors as exc:
        return _form_page(request, experiment=None, values=fields, errors=exc.errors, status_code=422)
    experiment = service.create_experiment(db, data=data, created_by=researcher)
    return pages.redirect(f"/experiments/{experiment.id}?notice=created")


def render_experiment_page(
    request: Request, db: SessionDep, experiment: Experiment, *, notice: str | None = None,
    error: str | None = None, status_code: int = 200, archive_anyway: bool = False,
) -> HTMLResponse:
    now = utcnow()
    rows = roster.participant_rows(db, experiment=experiment, now=now)
    settings = request.app.state.settings
    return pages.render(
        request,
        "researcher/experiment.html",
        {
            "experiment": experiment,
            "instructions_html": render_markdown(experiment.instructions),
            "consent_html": render_markdown(experiment.consent_text),
            "consent_summary": consent_summary(experiment),
            "samples": samples.list_samples(db, experiment=experiment),
            "rows": rows,
            "condition_names": [c.name for c in parse_conditions(experiment.conditions)],
            "order_counts": balancing.order_counts(db, experiment=experiment),
            "base_url": settings.base_url.rstrip("/"),
            "refusal": editable.edit_refusal(db, experiment),
            "exports": accounts.export_history(db, experiment_id=experiment.id),
            "notice": NOTICES.get(notice or ""),
            "error": error,
            "archive_anyway": archive_anyway,  # archiving was refused: offer to archive anyway
            "format_seconds": roster.format_seconds,
            "max_sample_mb": uploads.MAX_SAMPLE_BYTES // (1024 * 1024),
            "max_participants": balancing.MAX_PARTICIPANTS_AT_ONCE,
            "enrolment": enrolment_service.link_panel(db, experiment=experiment, base_url=settings.base_url),
            "anchor_groups": anchors.groups(db, experiment=experiment),
            "checks": attention.check_rows(db, experiment=experiment),
            "run_rows": runs.run_rows(db, experiment=experiment, now=now),
        },
        status_code=status_code,
        headers=NO_STORE,  # it lists every participant's link
    )


@router.get("/experiments/{experiment_id}", response_class=HTMLResponse, include_in_schema=False)
def experiment_page(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherDep, notice: str | None = None
) -> HTMLResponse:
    experiment = service.get_experiment(db, experiment_id)
    return render_experiment_page(request, db, experiment, notice=notice)


@router.get("/experiments/{experiment_id}/edit", response_class=HTMLResponse, include_in_schema=False)
def edit_experiment_page(experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherDep) -> HTMLResponse:
    experiment = service.get_experiment(db, experiment_id)
    refusal = editable.edit_refusal(db, experiment)
    return _form_page(
        request, experiment=experiment, values=forms.form_values(experiment), refusal=refusal,
        locked=refusal is not None, status_code=409 if refusal else 200,
    )


@router.post("/experiments/{experiment_id}/edit", response_class=HTMLResponse, include_in_schema=False)
def edit_experiment(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep
) -> Response:
    experiment = service.get_experiment(db, experiment_id)
    fields = pages.form_texts(form)
    refusal = editable.edit_refusal(db, experiment)
    if refusal:
        return _form_page(
            request, experiment=experiment, values=fields, refusal=refusal, locked=True, status_code=409
        )
    try:
        data = forms.parse_experiment_form(fields)
    except forms.FormErrors as exc:
        return _form_page(request, experiment=experiment, values=fields, errors=exc.errors, status_code=422)
    try:
        service.update_experiment(db, experiment=experiment, data=data)
    except Conflict as exc:
        return _form_page(request, experiment=experiment, values=fields, refusal=exc.message, status_code=409)
    return pages.redirect(f"/experiments/{experiment.id}?notice=saved")


@router.post("/experiments/{experiment_id}/clone", include_in_schema=False)
def clone_experiment(experiment_id: int, db: SessionDep, researcher: ResearcherCsrfDep) -> Response:
    copy = service.clone_experiment(db, experiment=service.get_experiment(db, experiment_id), created_by=researcher)
    return pages.redirect(f"/experiments/{copy.id}/edit")


@router.post("/experiments/{experiment_id}/archive", include_in_schema=False)
def archive_experiment(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep
) -> Response:
    """Archive; refused (409, the page saying why, with a button that archives anyway) while
    participants are in a timed condition, unless the form says end_conditions=1."""
    experiment = service.get_experiment(db, experiment_id)
    try:
        service.set_archived(db, experiment=experiment, archived=True, end_conditions=form.get("end_conditions") == "1")
    except ServiceError as exc:
        db.rollback()
        return render_experiment_page(
            request, db, experiment, error=exc.message, status_code=exc.status_code, archive_anyway=True
        )
    return pages.redirect(f"/experiments/{experiment_id}?notice=archived")


@router.post("/experiments/{experiment_id}/unarchive", include_in_schema=False)
def unarchive_experiment(experiment_id: int, db: SessionDep, researcher: ResearcherCsrfDep) -> Response:
    service.set_archived(db, experiment=service.get_experiment(db, experiment_id), archived=False)
    return pages.redirect(f"/experiments/{experiment_id}?notice=unarchived")


# --- sample videos --------------------------------------------------------------------------


class UploadTooLarge(ServiceError):
    status_code = 413
    code = ErrorCode.body_too_large


def upload_size_limit(request: Request) -> None:
    """Refuse an oversized upload from its Content-Length, before reading the body."""
    length = request.headers.get("content-length")
    if length and length.isdigit() and int(length) > uploads.MAX_SAMPLE_BYTES + 64 * 1024:
        raise UploadTooLarge(f"the upload is larger than {uploads.MAX_SAMPLE_BYTES // (1024 * 1024)} MB")


@router.post(
    "/experiments/{experiment_id}/samples", include_in_schema=False, dependencies=[Depends(upload_size_limit)]
)
def upload_sample(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep
) -> Response:
    experiment = service.get_experiment(db, experiment_id)
    upload = form.get("video")
    data = b""
    if isinstance(upload, UploadFile):
        data = upload.file.read(uploads.MAX_SAMPLE_BYTES + 1)
    try:
        samples.add_sample(
            db, experiment=experiment, video=data, desired=form.get("desired") == "desired",
            caption=str(form.get("caption") or ""),
        )
    except ServiceError as exc:
        return render_experiment_page(request, db, experiment, error=exc.message, status_code=exc.status_code)
    return pages.redirect(f"/experiments/{experiment_id}?notice=sample-added#samples")


@router.post("/experiments/{experiment_id}/samples/from-clip", include_in_schema=False)
def sample_from_clip(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep
) -> Response:
    experiment = service.get_experiment(db, experiment_id)
    raw = str(form.get("clip_id") or "").strip()
    try:
        if not raw.isdigit():
            raise Invalid("the clip id is a whole number")
        samples.add_sample_from_clip(
            db, experiment=experiment, clip_id=int(raw), desired=form.get("desired") == "desired",
            caption=str(form.get("caption") or ""),
        )
    except ServiceError as exc:
        return render_experiment_page(request, db, experiment, error=exc.message, status_code=exc.status_code)
    return pages.redirect(f"/experiments/{experiment_id}?notice=sample-added#samples")


@router.post("/experiments/{experiment_id}/samples/{sample_id}/delete", include_in_schema=False)
def delete_sample(
    experiment_id: int, sample_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep
) -> Response:
    experiment = service.get_experiment(db, experiment_id)
    try:
        samples.delete_sample(db, experiment=experiment, sample_id=sample_id)
    except Conflict as exc:
        return render_experiment_page(request, db, experiment, error=exc.message, status_code=409)
    return pages.redirect(f"/experiments/{experiment_id}?notice=sample-deleted#samples")


# --- participants ---------------------------------------------------------------------------


@router.post("/experiments/{experiment_id}/participants", include_in_schema=False)
def add_participants(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep
) -> Response:
    experiment = service.get_experiment(db, experiment_id)
    raw = str(form.get("n") or "").strip()
    try:
        n = int(raw)
        balancing.add_participants(db, experiment=experiment, n=n, rng=random.SystemRandom())
    except ValueError:
        return render_experiment_page(
            request, db, experiment, error="Enter how many participants to add, as a whole number.", status_code=422
        )
    except ServiceError as exc:
        return render_experiment_page(request, db, experiment, error=exc.message, status_code=exc.status_code)
    return pages.redirect(f"/experiments/{experiment_id}?notice=participants-added#participants")


# --- JSON API -------------------------------------------------------------------------------


@router.get("/api/researcher/experiments")
def api_experiments(db: SessionDep, researcher: ResearcherDep) -> list[dict[str, Any]]:
    """Every experiment, archived ones included."""
    experiments = service.all_experiments(db)
    return [
        {
            "id": e.id, "name": e.name, "env_id": e.env_id, "flow": e.flow, "archived": e.archived,
            "created_at": e.created_at, "started_at": e.started_at, "conditions": shown_conditions(e.conditions),
        }
        for e in experiments
    ]


@router.get("/api/researcher/experiments/{experiment_id}/participants")
def api_participants(
    request: Request, response: Response, experiment_id: int, db: SessionDep, researcher: ResearcherDep
) -> list[dict[str, Any]]:
    """Each participant's code, link, condition order, stage, labels per condition and time left."""
    experiment = service.get_experiment(db, experiment_id)
    response.headers.update(NO_STORE)  # the links are the participants' keys
    base = request.app.state.settings.base_url.rstrip("/")
    return [
        {
            "code": row.participant.code,
            "link": f"{base}/p/{row.participant.token}",
            "order": [c.name for c in row.conditions],
            "stage_index": row.participant.stage_index,
            "stage": row.stage,
            "labels": row.labels_by_condition,
            "seconds_left": row.seconds_left,
        }
        for row in roster.participant_rows(db, experiment=experiment, now=utcnow())
    ]

