"""The experiment page's class anchors and attention checks (app.raters.anchors, .attention).

POST /experiments/{id}/anchors                 upload an MP4 as an example of one rating class
POST /experiments/{id}/anchors/from-clip       or use a clip the trainer rendered
POST /experiments/{id}/anchors/{aid}/delete
POST /experiments/{id}/checks                  mark a clip (or a pair) with its known answer
POST /experiments/{id}/checks/{cid}/delete

A refusal shows the experiment page with the message and changes nothing.
"""

from __future__ import annotations

from collections.abc import Callable

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from starlette.datastructures import UploadFile

from app import pages
from app.accounts.auth import ResearcherCsrfDep
from app.deps import SessionDep
from app.errors import Invalid, ServiceError
from app.experiments import service, uploads
from app.experiments.routes import render_experiment_page, upload_size_limit
from app.models import utcnow
from app.raters import anchors, attention
from app.vocabulary import PREFERENCE

router = APIRouter()


def _whole_number(form: pages.FormDep, name: str, what: str) -> int:
    raw = str(form.get(name) or "").strip()
    if not raw.isdigit():
        raise Invalid(f"{what} is a whole number")
    return int(raw)


def _class_of(form: pages.FormDep) -> tuple[str, int]:
    """The form's `anchor_class`, "rating-4:2": a rating condition and a class index."""
    condition, _, index = str(form.get("anchor_class") or "").partition(":")
    if not index.isdigit():
        raise Invalid("choose the class the clip is an example of")
    return condition, int(index)


def _act(
    request: Request, db: SessionDep, experiment_id: int, action: Callable[..., object], notice: str, anchor: str
) -> Response:
    experiment = service.get_experiment(db, experiment_id)
    try:
        action(experiment)
    except ServiceError as exc:
        return render_experiment_page(request, db, experiment, error=exc.message, status_code=exc.status_code)
    return pages.redirect(f"/experiments/{experiment_id}?notice={notice}#{anchor}")


@router.post("/experiments/{experiment_id}/anchors", include_in_schema=False, dependencies=[Depends(upload_size_limit)])
def upload_anchor(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep
) -> Response:
    def add(experiment):  # type: ignore[no-untyped-def]
        upload = form.get("video")
        data = upload.file.read(uploads.MAX_SAMPLE_BYTES + 1) if isinstance(upload, UploadFile) else b""
        condition, index = _class_of(form)
        anchors.add_anchor(
            db, experiment=experiment, condition=condition, class_index=index, video=data,
            caption=str(form.get("caption") or ""), now=utcnow(),
        )

    return _act(request, db, experiment_id, add, "anchor-added", "anchors")


@router.post("/experiments/{experiment_id}/anchors/from-clip", include_in_schema=False)
def anchor_from_clip(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep
) -> Response:
    def add(experiment):  # type: ignore[no-untyped-def]
        condition, index = _class_of(form)
        anchors.add_anchor_from_clip(
            db, experiment=experiment, condition=condition, class_index=index,
            clip_id=_whole_number(form, "clip_id", "the clip id"), caption=str(form.get("caption") or ""),
            now=utcnow(),
        )

    return _act(request, db, experiment_id, add, "anchor-added", "anchors")


@router.post("/experiments/{experiment_id}/checks", include_in_schema=False)
def add_check(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep, form: pages.FormDep
) -> Response:
    def add(experiment):  # type: ignore[no-untyped-def]
        if str(form.get("check_condition") or "") == PREFERENCE:
            attention.add_preference_check(
                db, experiment=experiment, preferred_clip_id=_whole_number(form, "clip_id", "the clip to prefer"),
                other_clip_id=_whole_number(form, "other_clip_id", "the other clip"), now=utcnow(),
            )
            return
        condition, index = _class_of(form)
        attention.add_rating_check(
            db, experiment=experiment, condition=condition, clip_id=_whole_number(form, "clip_id", "the clip id"),
            expected_class=index, now=utcnow(),
        )

    return _act(request, db, experiment_id, add, "check-added", "checks")


def _delete_route(kind: str, delete: Callable[..., object], notice: str) -> None:
    """POST /experiments/{id}/{kind}/{item_id}/delete: `delete(db, experiment, item_id)`, then
    back to the page's section of that kind."""

    def endpoint(
        experiment_id: int, item_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep
    ) -> Response:
        return _act(request, db, experiment_id, lambda experiment: delete(db, experiment, item_id), notice, kind)

    router.add_api_route(f"/experiments/{{experiment_id}}/{kind}/{{item_id}}/delete", endpoint, methods=["POST"],
                         name=f"delete_{kind}", include_in_schema=False)  # fmt: skip


_delete_route("anchors", lambda db, experiment, item_id: anchors.delete_anchor(
    db, experiment=experiment, anchor_id=item_id), "anchor-deleted")  # fmt: skip
_delete_route("checks", lambda db, experiment, item_id: attention.delete_check(
    db, experiment=experiment, check_id=item_id), "check-deleted")  # fmt: skip
