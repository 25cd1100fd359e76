"""Researcher-side fixtures: a client logged in through the real login form."""

from __future__ import annotations

import re
from datetime import datetime

import pytest
from fastapi.testclient import TestClient
from httpx import Response
from sqlalchemy.orm import Session, sessionmaker

from app.accounts import auth
from app.conditions import RatingCondition, dump_conditions
from app.experiments.records import assign, create_participant, create_run
from app.models import Assignment, Experiment, Participant
from app.participants import flow
from tests.conftest import PASSWORD, store_test_password

_CSRF = re.compile(r'name="csrf_token" value="([^"]*)"')


def csrf_from(response: Response) -> str:
    match = _CSRF.search(response.text)
    assert match, "the page has no CSRF field"
    return match.group(1)


def page_csrf(client: TestClient, path: str = "/") -> str:
    """The CSRF token of the logged-in session, read from a page's form."""
    return csrf_from(client.get(path))


def login(client: TestClient, password: str = PASSWORD, *, username: str = "researcher", next: str = "/") -> Response:
    token = csrf_from(client.get("/login"))
    return client.post(
        "/login",
        data={"csrf_token": token, "username": username, "password": password, "next": next},
        follow_redirects=False,
    )


def set_test_password(session_factory: sessionmaker[Session], password: str = PASSWORD) -> None:
    """The researcher account's password, before a test logs in: PASSWORD as `store_test_password`
    keeps it; another through `auth.set_password`, which also ends the account's sessions."""
    with session_factory() as session:
        if password == PASSWORD:
            store_test_password(session)
        else:
            auth.set_password(session, password=password)


@pytest.fixture
def researcher_client(client: TestClient, session_factory: sessionmaker[Session]) -> TestClient:
    """The app's TestClient, logged in as the researcher."""
    set_test_password(session_factory)
    response = login(client)
    assert response.status_code == 303, response.text
    return client


# --- a timed study, built directly (the early-end, pause and archive tests share it) ---------------

TIMED_MINUTES = 10


def timed_study(session: Session, *, n: int) -> tuple[Experiment, list[Participant]]:
    """A study of one rating condition of TIMED_MINUTES, no practice, and `n` participants with a run each."""
    experiment = Experiment(name="s", env_id="HalfCheetah-v5", env_kwargs={}, flow="study", practice_queries=0,
                            condition_minutes=TIMED_MINUTES,
                            conditions=dump_conditions([RatingCondition(n_classes=2)]))  # fmt: skip
    session.add(experiment)
    session.flush()
    people = []
    for _ in range(n):
        participant = create_participant(session, experiment=experiment)
        run = create_run(session, experiment=experiment, condition=RatingCondition(n_classes=2))
        assign(session, participant=participant, run=run, position=0)
        people.append(participant)
    session.commit()
    return experiment, people


def enter_condition(session: Session, participant: Participant, now: datetime) -> Assignment:
    """Start the study at `now` and enter its one condition."""
    flow.start(session, participant=participant, now=now)
    index = next(s.index for s in flow.stages_of(session, participant) if s.kind == "condition")
    flow.enter_stage(session, participant=participant, index=index, now=now)
    return participant.assignments[0]
