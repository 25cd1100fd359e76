"""Self-enrolment: the link a recruiting platform sends people to, declining consent, and the
researcher's controls of the link (on the experiment page). The work is in app.enrolment.service.

GET  /join/{slug}?PROLIFIC_PID=...           -> 303 to the participant's own page /p/{token}
POST /p/{token}/decline                      (form: from_stage) -> 303 back to /p/{token}
POST /experiments/{id}/enrolment             open the link, or change its settings
POST /experiments/{id}/enrolment/close       and .../reopen
"""

from __future__ import annotations

import re

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response

from app import pages
from app.accounts.auth import ResearcherCsrfDep
from app.deps import SessionDep, WriterSessionDep
from app.enrolment import service as enrolment
from app.errors import Invalid, ServiceError
from app.experiments import routes as experiment_pages
from app.experiments.service import get_experiment
from app.models import utcnow
from app.participants.labelling import get_participant

router = APIRouter()

_STAGE_INDEX = re.compile(r"[0-9]{1,6}")

# Nothing on these answers may be cached: each one depends on the link's state at that moment.
_NO_STORE = {"Cache-Control": "no-store"}


def _refused(request: Request, exc: ServiceError) -> HTMLResponse:
    reason = {409: "full", 410: "closed", 404: "unknown"}.get(exc.status_code, "invalid")
    return pages.render(
        request, "study/join.html", {"reason": reason, "message": exc.message},
        status_code=exc.status_code, headers=_NO_STORE,
    )  # fmt: skip


@router.get("/join/{slug}", include_in_schema=False)
def join(slug: str, request: Request, db: WriterSessionDep) -> Response:
    """Arrive through the link: to one's own session, or to a new one in a free place."""
    try:
        arrival = enrolment.enrol(db, slug=slug, params=dict(request.query_params), now=utcnow())
    except ServiceError as exc:
        return _refused(request, exc)
    return pages.redirect(f"/p/{arrival.participant.token}", headers=_NO_STORE)


@router.post("/p/{token}/decline", include_in_schema=False)
def decline(token: str, db: WriterSessionDep, form: pages.FormDep) -> Response:
    raw = str(form.get("from_stage") or "")
    if not _STAGE_INDEX.fullmatch(raw):  # not str.isdigit: "²" is a digit that int() refuses
        raise Invalid("from_stage is the index of the consent stage")
    participant = get_participant(db, token=token)
    enrolment.decline(db, participant=participant, from_stage=int(raw), now=utcnow())
    return pages.redirect(f"/p/{token}")


# --- the researcher's controls -----------------------------------------------------------------


@router.post("/experiments/{experiment_id}/enrolment", include_in_schema=False)
def open_link(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep
) -> Response:
    experiment = get_experiment(db, experiment_id)
    fields = pages.form_texts(form)
    data = {key: fields.get(key, "") for key in enrolment.FIELD_LABELS}
    try:
        link = enrolment.open_link(db, experiment=experiment, data=enrolment.parse_link(data), now=utcnow())
    except ServiceError as exc:
        return experiment_pages.render_experiment_page(  # the page with what is wrong, nothing stored
            request, db, experiment, error=exc.message, status_code=exc.status_code
        )
    notice = "enrolment-saved" if link.created_at != link.updated_at else "enrolment-opened"
    return pages.redirect(f"/experiments/{experiment_id}?notice={notice}#enrolment")


def _set_open(request: Request, db: SessionDep, experiment_id: int, *, is_open: bool) -> Response:
    experiment = get_experiment(db, experiment_id)
    try:
        enrolment.set_open(db, experiment=experiment, is_open=is_open, now=utcnow())
    except ServiceError as exc:
        return experiment_pages.render_experiment_page(request, db, experiment, error=exc.message, status_code=exc.status_code)
    notice = "enrolment-opened" if is_open else "enrolment-closed"
    return pages.redirect(f"/experiments/{experiment_id}?notice={notice}#enrolment")


@router.post("/experiments/{experiment_id}/enrolment/close", include_in_schema=False)
def close_link(experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep) -> Response:
    return _set_open(request, db, experiment_id, is_open=False)


@router.post("/experiments/{experiment_id}/enrolment/reopen", include_in_schema=False)
def reopen_link(experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep) -> Response:
    return _set_open(request, db, experiment_id, is_open=True)
