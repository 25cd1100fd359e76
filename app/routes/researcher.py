"""The researcher's overview page."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from app.deps import SessionDep
from app.services import overview

router = APIRouter()


@router.get("/", response_class=HTMLResponse, include_in_schema=False)
def index(request: Request, db: SessionDep) -> HTMLResponse:
    return request.app.state.templates.TemplateResponse(
        request, "researcher/index.html", {"experiments": overview.list_experiments(db)}
    )
