"""CSV export of labels, timings, questionnaires: one file per table, or a zip of all.

GET /experiments/{id}/export/{table}.csv   table: labels, sessions, questionnaires, runs, metrics, consistency
GET /experiments/{id}/export.zip           all of them, labels.csv ... metrics.csv

Both stream: rows are read in batches and sent as they are written (app.export.export).
Each export is logged with the researcher who made it (shown on the experiment's page).
The stream reads through its own session, opened when the body starts and closed when it
ends, since the request's session may be closed before a streamed body is sent.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse
from sqlalchemy.orm import Session, sessionmaker

from app.accounts import accounts
from app.accounts.auth import ResearcherDep
from app.deps import SessionDep
from app.export import export as service
from app.models import utcnow

router = APIRouter()


def _body(factory: sessionmaker[Session], produce: Callable[[Session], Iterator[bytes]]) -> Iterator[bytes]:
    with factory() as session:
        yield from produce(session)


def _headers(filename: str) -> dict[str, str]:
    return {
        "Content-Disposition": f'attachment; filename="{filename}"',
        "Cache-Control": "no-store",
        "X-Content-Type-Options": "nosniff",
    }


@router.get("/experiments/{experiment_id}/export/{table}.csv", include_in_schema=False)
def export_table(
    experiment_id: int, table: str, request: Request, db: SessionDep, researcher: ResearcherDep
) -> StreamingResponse:
    experiment = service.check_export(db, experiment_id=experiment_id, table=table)
    now = utcnow()
    accounts.record_export(db, experiment_id=experiment_id, researcher_id=researcher.id, what=table, now=now)
    body = _body(
        request.app.state.session_factory,
        lambda session: service.iter_csv(session, experiment_id=experiment_id, table=table, now=now),
    )
    return StreamingResponse(
        body,
        media_type="text/csv; charset=utf-8",
        headers=_headers(service.filename(experiment, table, now) + ".csv"),
    )


@router.get("/experiments/{experiment_id}/export.zip", include_in_schema=False)
def export_zip(experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherDep) -> StreamingResponse:
    experiment = service.check_export(db, experiment_id=experiment_id)
    now = utcnow()
    accounts.record_export(db, experiment_id=experiment_id, researcher_id=researcher.id, what="zip", now=now)
    body = _body(
        request.app.state.session_factory,
        lambda session: service.iter_zip(session, experiment_id=experiment_id, now=now),
    )
    return StreamingResponse(
        body, media_type="application/zip", headers=_headers(service.filename(experiment, "all", now) + ".zip")
    )
