"""Nobody stranded: who is turned away, in any flow or stage, is told so with the full code at once,
their runs wait for nobody, and link settings a flow never shows are refused where they are set."""

from __future__ import annotations

import time
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.enrolment import service as enrolment
from app.errors import Invalid
from app.models import Experiment, Participant, Run, RunStatus, utcnow
from tests.app.conftest import page_csrf
from app.conditions import RatingCondition, dump_conditions
from tests.app.enrolment.test_service import PROLIFIC, arrive, participants, places_taken, token_of

FULL_URL = "https://app.prolific.com/submissions/complete?cc=FULL"


def make_experiment(session_factory: sessionmaker[Session], *, flow: str = "study", **fields: Any) -> int:
    conditions = [RatingCondition(n_classes=2), RatingCondition(n_classes=3)]
    with session_factory() as session:
        experiment = Experiment(name="crowd study", env_id="HalfCheetah-v5", env_kwargs={}, flow=flow,
                                conditions=dump_conditions(conditions[: 1 if flow == "open" else 2]), **fields)  # fmt: skip
        session.add(experiment)
        session.commit()
        return experiment.id


def _settings(experiment_id: int, session_factory: sessionmaker[Session], **settings: Any) -> None:
    data = {"cap": 5, "parameters": "PROLIFIC_PID", "completion_url": enrolment.PROLIFIC_COMPLETION_URL, **settings}
    with session_factory() as session:
        experiment = session.get(Experiment, experiment_id)
        assert experiment is not None
        enrolment.open_link(session, experiment=experiment, data=enrolment.parse_link(data), now=utcnow())


def _wait_then_turned_away(
    client: TestClient, session_factory: sessionmaker[Session], experiment_id: int, **settings: Any
) -> str:
    """Enrol through a link with `settings`, wait for clips (none come), then the researcher lowers
    the longest wait: the next poll turns them away. Returns their token."""
    _settings(experiment_id, session_factory, **settings)
    with session_factory() as session:
        slug = enrolment.get_link(session, experiment_id=experiment_id).slug  # type: ignore[union-attr]
    token = token_of(arrive(client, slug, **PROLIFIC))
    api = f"/api/participant/{token}"
    assert client.post(f"{api}/start").status_code == 200
    if client.get(f"{api}/stage").json()["kind"] == "consent":
        assert client.post(f"{api}/consent", json={"from_stage": 0, "consent": True}).status_code == 200
        assert client.post(f"{api}/advance", json={"from_stage": 1}).status_code == 200  # samples → practice
    assert client.get(f"{api}/next").status_code == 204  # waiting, place in line
    assert client.get(f"{api}/stage").json()["left"] is False
    _settings(experiment_id, session_factory, **settings, max_wait_minutes=0.001)
    time.sleep(0.1)
    refused = client.get(f"{api}/next")
    assert refused.status_code == 409 and refused.json()["code"] == "left_study"
    return token


def _assert_full_page(client: TestClient, token: str) -> None:
    api = f"/api/participant/{token}"
    assert client.get(f"{api}/stage").json()["left"] is True
    assert client.get(f"{api}/next").json()["code"] == "left_study"  # every later poll says so too
    page = client.get(f"/p/{token}")
    assert page.status_code == 200
    assert "The study is full right now" in page.text and ">FULL<" in page.text
    assert f'content="{enrolment.REDIRECT_S};url={FULL_URL}"' in page.text


def test_an_open_flow_participant_turned_away_while_waiting_gets_the_full_page(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory, flow="open")
    token = _wait_then_turned_away(client, session_factory, experiment_id, full_code="FULL")
    _assert_full_page(client, token)
    (participant,) = participants(session_factory, experiment_id)
    assert participant.turned_away_at is not None
    assert places_taken(session_factory, experiment_id) == 0
    assert client.post(f"/api/participant/{token}/start").status_code == 200  # a reload queues nothing again
    with session_factory() as session:
        assert set(session.scalars(select(Run.status).where(Run.experiment_id == experiment_id))) == {"waiting"}


def test_a_study_participant_turned_away_in_practice_gets_the_full_page(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory, practice_queries=3)
    token = _wait_then_turned_away(
        client, session_factory, experiment_id, completion_code="DONE", declined_code="NO", full_code="FULL"
    )
    _assert_full_page(client, token)


def test_leaving_gives_back_queued_runs_even_trained_a_little_and_leaves_running_ones_to_their_worker(
    client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    experiment_id = make_experiment(session_factory)
    _settings(experiment_id, session_factory, completion_code="DONE", full_code="FULL")
    with session_factory() as session:
        slug = enrolment.get_link(session, experiment_id=experiment_id).slug  # type: ignore[union-attr]
    token = token_of(arrive(client, slug, **PROLIFIC))
    assert client.post(f"/api/participant/{token}/start").status_code == 200
    with session_factory() as session:
        first, second = session.scalars(select(Run).where(Run.experiment_id == experiment_id).order_by(Run.id))
        first.env_steps = 2048  # a worker trained it a little, then gave it back: queued
        second.status, second.env_steps = RunStatus.running.value, 4096
        session.commit()
        participant = session.scalars(select(Participant).where(Participant.experiment_id == experiment_id)).one()
        enrolment.turn_away(session, participant=participant, now=utcnow())
        statuses = list(session.scalars(select(Run.status).where(Run.experiment_id == experiment_id).order_by(Run.id)))
    assert statuses == [RunStatus.waiting.value, RunStatus.running.value]


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ({"completion_code": "DONE", "full_code": "FULL"}, "open flow.*Completion code"),
        ({"declined_code": "NO", "full_code": "FULL"}, "open flow.*Code for who declines consent"),
        ({"failed_check_code": "F", "full_code": "FULL"}, "open flow.*attention checks"),
        ({"completion_url": "https://example.org/done?c={code}", "full_code": ""}, "give the completion code"),
    ],
)
def test_codes_an_open_flow_never_shows_are_refused_where_they_are_set(
    session_factory: sessionmaker[Session], given: dict[str, str], message: str
) -> None:
    experiment_id = make_experiment(session_factory, flow="open")
    with pytest.raises(Invalid, match=message):
        _settings(experiment_id, session_factory, **given)
    with session_factory() as session:
        assert enrolment.get_link(session, experiment_id=experiment_id) is None  # nothing stored


def test_the_open_flow_takes_the_full_code_and_the_study_flow_needs_its_completion_code(
    session_factory: sessionmaker[Session],
) -> None:
    open_id = make_experiment(session_factory, flow="open")
    _settings(open_id, session_factory, full_code="FULL")  # the ending it has: turned away
    study_id = make_experiment(session_factory)
    with pytest.raises(Invalid, match="give the completion code"):
        _settings(study_id, session_factory, full_code="FULL")


def test_the_form_says_what_the_open_flow_never_shows(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    client = researcher_client
    experiment_id = make_experiment(session_factory, flow="open")
    csrf = page_csrf(client, f"/experiments/{experiment_id}")
    page = client.get(f"/experiments/{experiment_id}")
    assert 'id="enrolment-open-flow"' in page.text
    response = client.post(
        f"/experiments/{experiment_id}/enrolment",
        data={"csrf_token": csrf, "cap": "5", "parameters": "PROLIFIC_PID", "completion_url": "",
              "completion_code": "DONE"},  # fmt: skip
        follow_redirects=False,
    )
    assert response.status_code == 422 and "never see these: Completion code" in response.text
