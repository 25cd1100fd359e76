"""The researcher's run buttons on the experiment page: pause, resume, stop (login and CSRF,
as every researcher POST). Thin: the rules are in app.runs.service."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app import pages
from app.accounts.auth import ResearcherCsrfDep
from app.deps import SessionDep
from app.errors import ServiceError
from app.experiments.routes import render_experiment_page
from app.runs import service

router = APIRouter()

_ACTIONS = {"pause": service.pause, "resume": service.resume, "stop": service.stop}


def _act(action: str, run_id: int, request: Request, db: SessionDep) -> Response:
    run = service.get_run(db, run_id)
    try:
        _ACTIONS[action](db, run=run)
    except ServiceError as exc:
        db.rollback()
        return render_experiment_page(request, db, run.experiment, error=exc.message, status_code=exc.status_code)
    return pages.redirect(f"/experiments/{run.experiment_id}?notice=run-{action}#runs")


@router.post("/runs/{run_id}/pause", include_in_schema=False)
def pause_run(run_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep) -> Response:
    return _act("pause", run_id, request, db)


@router.post("/runs/{run_id}/resume", include_in_schema=False)
def resume_run(run_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep) -> Response:
    return _act("resume", run_id, request, db)


@router.post("/runs/{run_id}/stop", include_in_schema=False)
def stop_run(run_id: int, request: Request, db: SessionDep, researcher: ResearcherCsrfDep) -> Response:
    return _act("stop", run_id, request, db)
