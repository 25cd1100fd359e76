"""A chat app's link preview fetches a participant link: the real server (a uvicorn process)
answers the page and changes nothing in the database; the participant's own page script, with
POST start, is what starts them."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition
from app.models import Assignment, Base, Participant, Run, RunStatus
from app.settings import Settings
from research.participant_client import ParticipantClient
from tests.conftest import free_port, make_study
from tests.integration.processes import start_server

PREVIEW_HEADERS = {"User-Agent": "Slackbot-LinkExpanding 1.0 (+https://api.slack.com/robots)", "Accept": "text/html"}


def snapshot(session_factory: sessionmaker[Session]) -> dict[str, list[tuple]]:  # type: ignore[type-arg]
    """Every row of every table."""
    with session_factory() as session:
        return {
            table.name: sorted((tuple(map(repr, row)) for row in session.execute(table.select())))
            for table in Base.metadata.sorted_tables
        }


@pytest.mark.slow  # a real server process
def test_a_link_preview_changes_nothing_and_the_page_script_starts_the_participant(
    settings: Settings, session_factory: sessionmaker[Session], real_segment, real_clip, tmp_path: Path
) -> None:
    study = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=real_segment, clip=real_clip)
    with session_factory() as session:
        for assignment in session.scalars(select(Assignment)):
            assignment.started_at = None  # the link was never opened
        session.get(Run, study.run_id).status = RunStatus.waiting.value  # type: ignore[union-attr]
        session.commit()

    server = start_server(database_url=settings.database_url, data_dir=settings.data_dir, port=free_port(),
                          log_path=tmp_path / "server.log")
    try:
        with httpx.Client(base_url=server.base_url, timeout=20) as http:
            before = snapshot(session_factory)
            for _ in range(2):  # previews often fetch twice
                page = http.get(f"/p/{study.token}", headers=PREVIEW_HEADERS)
                assert page.status_code == 200 and 'id="rater"' in page.text
                assert page.headers["cache-control"] == "no-store"
                assert http.head(f"/p/{study.token}", headers=PREVIEW_HEADERS).status_code in (200, 405)
            assert snapshot(session_factory) == before

            participant = ParticipantClient(f"/p/{study.token}", http=http)  # as the page's script
            assert participant.start().kind == "condition"
            with session_factory() as session:
                assert session.get(Run, study.run_id).status == RunStatus.queued.value  # type: ignore[union-attr]
                mine = session.scalars(select(Participant).where(Participant.token == study.token)).one()
                assert mine.stage_started_at is not None and mine.assignments[0].started_at is not None
            assert participant.next() is not None
    finally:
        server.cleanup()
