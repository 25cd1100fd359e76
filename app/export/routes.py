"""CSV export of labels, timings, questionnaires: one file per table, or a zip of all.

GET /experiments/{id}/export/{table}.csv   table: labels, sessions, questionnaires, runs, metrics, consistency
GET /experiments/{id}/export.zip           all of them, labels.csv ... metrics.csv
GET /experiments/{id}/export/dataset.zip   the study as datasets (app.export.feedback_dataset), built
                                           in a temporary folder first; ?conditions=rating-4,...

The CSV exports stream: rows are read in batches and sent as they are written (app.export.tables).
Each export is logged with the researcher who made it (shown on the experiment's page).
The stream reads through its own session, opened when the body starts and closed when it
ends, since the request's session may be closed before a streamed body is sent.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, StreamingResponse
from sqlalchemy.orm import Session, sessionmaker
from starlette.background import BackgroundTask

from app.accounts import service as accounts
from app.accounts.auth import ResearcherDownloadDep
from app.deps import SessionDep
from app.export import feedback_dataset, tables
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
    experiment_id: int, table: str, request: Request, db: SessionDep, researcher: ResearcherDownloadDep
) -> StreamingResponse:
    experiment = tables.check_export(db, experiment_id=experiment_id, table=table)
    now = utcnow()
    accounts.record_export(db, experiment_id=experiment_id, researcher_id=researcher.id, what=table, now=now)
    body = _body(
        request.app.state.session_factory,
        lambda session: tables.iter_csv(session, experiment_id=experiment_id, table=table, now=now),
    )
    return StreamingResponse(
        body,
        media_type="text/csv; charset=utf-8",
        headers=_headers(tables.filename(experiment, table, now) + ".csv"),
    )


@router.get("/experiments/{experiment_id}/export.zip", include_in_schema=False)
def export_zip(
    experiment_id: int, request: Request, db: SessionDep, researcher: ResearcherDownloadDep
) -> StreamingResponse:
    experiment = tables.check_export(db, experiment_id=experiment_id)
    now = utcnow()
    accounts.record_export(db, experiment_id=experiment_id, researcher_id=researcher.id, what="zip", now=now)
    body = _body(
        request.app.state.session_factory,
        lambda session: tables.iter_zip(session, experiment_id=experiment_id, now=now),
    )
    return StreamingResponse(
        body, media_type="application/zip", headers=_headers(tables.filename(experiment, "all", now) + ".zip")
    )


@router.get("/experiments/{experiment_id}/export/dataset.zip", include_in_schema=False)
def export_dataset(
    experiment_id: int, db: SessionDep, researcher: ResearcherDownloadDep, conditions: str | None = None
) -> FileResponse:
    """The study as datasets (app.export.feedback_dataset), built in a temporary folder and sent as
    one zip; `?conditions=rating-4,preference` to choose. 501 without the `datasets` extra."""
    feedback_dataset.require_libraries()
    experiment = tables.check_export(db, experiment_id=experiment_id)
    chosen = [c.strip() for c in conditions.split(",") if c.strip()] if conditions else None
    now = utcnow()
    folder = Path(tempfile.mkdtemp(prefix="rbrl-dataset-"))
    try:
        written = feedback_dataset.write_dataset(
            db, experiment_id=experiment_id, out=folder / "dataset", conditions=chosen, now=now
        )
        archive = Path(shutil.make_archive(str(folder / "dataset"), "zip", root_dir=written.out))
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    accounts.record_export(db, experiment_id=experiment_id, researcher_id=researcher.id, what="dataset", now=now)
    return FileResponse(
        archive, media_type="application/zip", headers=_headers(tables.filename(experiment, "dataset", now) + ".zip"),
        background=BackgroundTask(shutil.rmtree, folder, ignore_errors=True),
    )  # fmt: skip
