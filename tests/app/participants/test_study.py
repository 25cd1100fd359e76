"""The participant's page and its study routes: opening the link starts nothing (the page's
script POSTs start), token pages are never cached, and an archived experiment's links are closed."""

from __future__ import annotations

import uuid

from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.conditions import RatingCondition
from app.models import Assignment, Experiment, Label, Participant, Run, RunStatus
from tests.app.conftest import page_csrf
from tests.app.participants.test_flow import make_study_participant
from tests.conftest import Study, make_study


def unopened_study(session_factory: sessionmaker[Session], real_segment, real_clip) -> Study:  # type: ignore[no-untyped-def]
    """An open-flow participant whose link nobody has opened: nothing started, runs waiting."""
    study = make_study(session_factory, condition=RatingCondition(n_classes=2), segment=real_segment, clip=real_clip)
    with session_factory() as session:
        for assignment in session.scalars(select(Assignment)):
            assignment.started_at = None
        session.get(Run, study.run_id).status = RunStatus.waiting.value  # type: ignore[union-attr]
        session.commit()
    return study


def progress(session_factory: sessionmaker[Session], token: str) -> tuple:  # type: ignore[type-arg]
    """What starting a participant changes: their stage's start, their condition's, their run's status."""
    with session_factory() as session:
        participant = session.scalars(select(Participant).where(Participant.token == token)).one()
        assignment = participant.assignments[0]
        run = session.get(Run, assignment.run_id)
        experiment = session.get(Experiment, participant.experiment_id)
        assert run is not None and experiment is not None
        return (participant.stage_index, participant.stage_started_at, assignment.started_at, run.status,
                experiment.started_at)


def test_the_page_starts_nothing_and_post_start_does_once(
    client: TestClient, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    study = unopened_study(session_factory, real_segment, real_clip)
    before = progress(session_factory, study.token)
    assert before[1:] == (None, None, RunStatus.waiting.value, None)

    page = client.get(f"/p/{study.token}")
    assert page.status_code == 200 and 'id="rater"' in page.text
    assert progress(session_factory, study.token) == before  # a link preview changes nothing
    assert client.get(f"/api/participant/{study.token}/next").json()["code"] == "condition_not_started"

    started = client.post(f"/api/participant/{study.token}/start")
    assert started.status_code == 200 and started.json()["kind"] == "condition"
    after = progress(session_factory, study.token)
    assert after[1] is not None and after[2] is not None and after[3] == RunStatus.queued.value
    assert client.post(f"/api/participant/{study.token}/start").status_code == 200  # a reload
    assert progress(session_factory, study.token) == after  # changed nothing
    assert client.get(f"/api/participant/{study.token}/next").status_code == 200


def test_starting_a_study_flow_participant_queues_their_runs_and_keeps_them_at_consent(
    client: TestClient, session_factory: sessionmaker[Session], real_segment, real_clip
) -> None:
    token = make_study_participant(session_factory, real_segment, real_clip)
    with session_factory() as session:
        for run in session.scalars(select(Run)):
            run.status = RunStatus.waiting.value  # as add_participants makes them
        session.commit()
    client.get(f"/p/{token}")
    with session_factory() as session:
        assert set(session.scalars(select(Run.status))) == {RunStatus.waiting.value}
    stage = client.post(f"/api/participant/{token}/start").json()
    assert (stage["kind"], stage["index"]) == ("consent", 0)
    with session_factory() as session:
        assert set(session.scalars(select(Run.status))) == {RunStatus.queued.value}


def test_pages_that_hold_a_token_are_not_stored(client: TestClient, study: Study) -> None:
    for path in (f"/p/{study.token}", "/p/nope"):
        assert client.get(path).headers["cache-control"] == "no-store", path


def test_an_unknown_link_gets_a_page_that_says_so(client: TestClient) -> None:
    page = client.get("/p/nope")
    assert page.status_code == 404 and page.headers["content-type"].startswith("text/html")
    assert "This link does not work" in page.text


def labels(session_factory: sessionmaker[Session]) -> list[tuple]:  # type: ignore[type-arg]
    with session_factory() as session:
        return [tuple(row) for row in session.execute(
            select(Label.client_id, Label.query_id, Label.rating, Label.skipped, Label.undone_at, Label.answered_at)
            .order_by(Label.id)
        )]


def test_archiving_closes_the_study_and_keeps_what_was_given(
    researcher_client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    client = researcher_client
    api = f"/api/participant/{study.token}"
    query_id = client.get(f"{api}/next").json()["query_id"]
    label_id = uuid.uuid4().hex
    assert client.post(f"{api}/labels", json={"id": label_id, "query_id": query_id, "rating": 2}).status_code == 201
    upcoming = client.get(f"{api}/next").json()["query_id"]
    given = labels(session_factory)

    csrf = page_csrf(client, f"/experiments/{study.experiment_id}")
    assert client.post(f"/experiments/{study.experiment_id}/archive", data={"csrf_token": csrf}).status_code == 200

    page = client.get(f"/p/{study.token}")
    assert page.status_code == 410 and "This study is closed" in page.text
    assert 'id="rater"' not in page.text and page.headers["cache-control"] == "no-store"
    refused = [
        client.get(api), client.get(f"{api}/stage"), client.get(f"{api}/next"), client.post(f"{api}/start"),
        client.post(f"{api}/labels", json={"id": uuid.uuid4().hex, "query_id": upcoming, "rating": 1}),
        client.delete(f"{api}/labels/{label_id}"), client.delete(f"{api}/labels/last"),
        client.post(f"{api}/advance", json={"from_stage": 0}),
        client.post(f"{api}/consent", json={"from_stage": 0, "consent": True}),
        client.post(f"{api}/questionnaire", json={"from_stage": 0, "answers": {}}),
    ]
    assert [(r.status_code, r.json()["code"]) for r in refused] == [(410, "study_closed")] * len(refused)
    assert labels(session_factory) == given  # nothing given is lost or changed

    # Unarchiving reopens the links where the participant left off.
    assert client.post(f"/experiments/{study.experiment_id}/unarchive", data={"csrf_token": csrf}).status_code == 200
    assert client.get(f"{api}/next").json()["query_id"] == upcoming
    assert labels(session_factory) == given
