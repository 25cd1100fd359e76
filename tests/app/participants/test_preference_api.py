"""The preference condition's API: two clips, 0 / 1 / 0.5 / null (can't tell), skip."""

from __future__ import annotations

import uuid

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.models import Label
from tests.conftest import Study


def serve(client: TestClient, token: str) -> dict:
    r = client.get(f"/api/participant/{token}/next")
    assert r.status_code == 200, r.text
    return r.json()


def post(client: TestClient, token: str, body: dict):  # type: ignore[no-untyped-def]
    return client.post(f"/api/participant/{token}/labels", json={"id": uuid.uuid4().hex, **body})


def test_next_serves_two_clips(client: TestClient, preference_study: Study) -> None:
    body = serve(client, preference_study.token)
    assert body["kind"] == "preference"
    assert body["classes"] == []
    assert len(body["clips"]) == 2
    assert body["clips"][0]["id"] != body["clips"][1]["id"]


@pytest.mark.parametrize(
    ("value", "stored", "cant_tell"),
    [(0, 0.0, False), (1, 1.0, False), (0.5, 0.5, False), (1.0, 1.0, False), (None, None, True)],
)
def test_preference_values_are_stored(
    client: TestClient, preference_study: Study, session_factory: sessionmaker[Session],
    value: float | None, stored: float | None, cant_tell: bool,
) -> None:
    query_id = serve(client, preference_study.token)["query_id"]
    r = post(client, preference_study.token, {"query_id": query_id, "preference": value})
    assert r.status_code == 201, r.text
    assert (r.json()["preference"], r.json()["cant_tell"]) == (stored, cant_tell)
    with session_factory() as session:
        label = session.scalars(select(Label)).one()
        assert (label.preference, label.cant_tell, label.skipped, label.rating) == (stored, cant_tell, False, None)


@pytest.mark.parametrize(
    "body",
    [
        {"preference": 2},
        {"preference": 0.3},
        {"preference": -1},
        {"preference": "0"},
        {"preference": True},
        {"rating": 1},  # the wrong field for a preference query
        {"rating": 1, "preference": 0},
        {},  # no answer at all
    ],
)
def test_bad_preference_is_422_and_stores_nothing(
    client: TestClient, preference_study: Study, session_factory: sessionmaker[Session], body: dict
) -> None:
    query_id = serve(client, preference_study.token)["query_id"]
    r = post(client, preference_study.token, {"query_id": query_id, **body})
    assert r.status_code == 422, r.text
    with session_factory() as session:
        assert session.scalar(select(func.count(Label.id))) == 0


def test_preference_field_on_a_rating_query_is_422(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    query_id = serve(client, study.token)["query_id"]
    assert post(client, study.token, {"query_id": query_id, "preference": 0}).status_code == 422
    assert post(client, study.token, {"query_id": query_id, "preference": None}).status_code == 422
    with session_factory() as session:
        assert session.scalar(select(func.count(Label.id))) == 0


def test_skip_and_undo_work_for_preferences(
    client: TestClient, preference_study: Study, session_factory: sessionmaker[Session]
) -> None:
    token = preference_study.token
    first = serve(client, token)["query_id"]
    assert post(client, token, {"query_id": first, "skip": True}).json()["skipped"] is True
    second = serve(client, token)["query_id"]
    assert post(client, token, {"query_id": second, "preference": 1}).status_code == 201
    undone = client.delete(f"/api/participant/{token}/labels/last").json()
    assert (undone["query_id"], undone["preference"], undone["undone"]) == (second, 1.0, True)
    assert serve(client, token)["query_id"] == second


def test_replay_of_a_cant_tell_is_idempotent(
    client: TestClient, preference_study: Study, session_factory: sessionmaker[Session]
) -> None:
    query_id = serve(client, preference_study.token)["query_id"]
    body = {"id": uuid.uuid4().hex, "query_id": query_id, "preference": None}
    url = f"/api/participant/{preference_study.token}/labels"
    assert client.post(url, json=body).status_code == 201
    assert client.post(url, json=body).status_code == 200
    assert client.post(url, json={**body, "preference": 0.5}).status_code == 409
    with session_factory() as session:
        assert session.scalar(select(func.count(Label.id))) == 1
