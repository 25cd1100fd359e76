"""Security headers on every response; oversized bodies refused before they are read; every JSON
body checked once for what Python's parser takes and the app must not (NaN, NUL, deep nesting)."""

from __future__ import annotations

import uuid

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.models import Label
from tests.conftest import Study


def test_security_headers_on_pages_api_and_clips(client: TestClient, study: Study) -> None:
    body = client.get(f"/api/participant/{study.token}/next").json()
    for path in (f"/p/{study.token}", f"/api/participant/{study.token}/next", body["clips"][0]["url"], "/login",
                 "/api/participant/nope/next"):
        headers = client.get(path).headers
        csp = headers["content-security-policy"]
        assert "script-src 'self'" in csp and "unsafe-inline" not in csp
        assert headers["x-content-type-options"] == "nosniff"
        assert headers["referrer-policy"] == "no-referrer"


def test_oversized_body_is_413_and_stores_nothing(
    client: TestClient, study: Study, session_factory: sessionmaker[Session]
) -> None:
    query_id = client.get(f"/api/participant/{study.token}/next").json()["query_id"]
    padding = "x" * (300 * 1024)
    r = client.post(
        f"/api/participant/{study.token}/labels",
        content=f'{{"id": "{uuid.uuid4().hex}", "query_id": {query_id}, "rating": 1, "pad": "{padding}"}}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 413
    assert "too large" in r.json()["detail"]
    with session_factory() as session:
        assert session.scalar(select(func.count(Label.id))) == 0


def test_a_body_without_content_length_is_counted_too(client: TestClient, study: Study) -> None:
    def chunks():  # type: ignore[no-untyped-def]
        for _ in range(40):
            yield b"x" * 10_000

    r = client.post(f"/api/participant/{study.token}/labels", content=chunks(),
                    headers={"content-type": "application/json"})
    assert r.status_code == 413


# --- JSON bodies: non-finite numbers, NUL in text, absurd nesting --------------------------


def _post_raw(  # type: ignore[no-untyped-def]
    client: TestClient, path: str, body: str, content_type: str | None = "application/json"
):
    headers = {"content-type": content_type} if content_type else {}
    return client.post(path, content=body.encode(), headers=headers)


@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e999", "-1e999"])
def test_a_non_finite_number_in_a_json_body_is_a_422_before_the_token_is_read(
    client: TestClient, study: Study, session_factory: sessionmaker[Session], number: str
) -> None:
    query_id = client.get(f"/api/participant/{study.token}/next").json()["query_id"]
    for token in ("x", study.token):  # an unknown token too: the body is refused first
        r = _post_raw(client, f"/api/participant/{token}/labels",
                      f'{{"id": "{uuid.uuid4().hex}", "query_id": {query_id}, "rating": 1, "response_ms": {number}}}')
        assert r.status_code == 422, r.text
        assert r.json()["code"] == "validation_error"
        assert "finite" in r.json()["detail"]
    with session_factory() as session:
        assert session.scalar(select(func.count(Label.id))) == 0


def test_the_check_covers_every_json_body_and_every_json_content_type(client: TestClient, study: Study) -> None:
    nested = '{"from_stage": 0, "answers": {"effort": [1, {"x": NaN}]}}'
    for content_type in ("application/json", "application/json; charset=utf-8", "application/merge-patch+json", None):
        r = _post_raw(client, f"/api/participant/{study.token}/questionnaire", nested, content_type)
        assert r.status_code == 422, (content_type, r.text)
    # Any path: the researcher's API too, refused before the login is even looked at.
    assert _post_raw(client, "/api/researcher/experiments", '{"a": Infinity}').status_code == 422
    # Not JSON: the check stays out of the way of forms and uploads.
    r = client.post("/login", content=b"username=NaN&password=Infinity",
                    headers={"content-type": "application/x-www-form-urlencoded"})
    assert r.status_code != 422


def test_finite_numbers_and_an_escaped_backslash_u0000_are_taken(client: TestClient, study: Study) -> None:
    query_id = client.get(f"/api/participant/{study.token}/next").json()["query_id"]
    body = f'{{"id": "{uuid.uuid4().hex}", "query_id": {query_id}, "rating": 1, "response_ms": 1.25e3}}'
    r = _post_raw(client, f"/api/participant/{study.token}/labels", body)
    assert r.status_code == 201, r.text
    assert r.json()["response_ms"] == 1250.0
    # A backslash then "u0000" is plain text, not a NUL: the route answers (404: no such participant).
    r = _post_raw(client, "/api/participant/nope/questionnaire", r'{"from_stage": 0, "answers": {"a": "\\u0000"}}')
    assert r.status_code == 404


@pytest.mark.parametrize("text", [r'"a\u0000b"', r'"\u0000"'])
def test_a_nul_in_json_text_is_a_422_and_stores_nothing(
    client: TestClient, study: Study, session_factory: sessionmaker[Session], text: str
) -> None:
    query_id = client.get(f"/api/participant/{study.token}/next").json()["query_id"]
    label = f'{{"id": {text}, "query_id": {query_id}, "rating": 1}}'
    key = f'{{"from_stage": 0, "answers": {{{text}: 1}}}}'  # in a key too
    for path, body in ((f"/api/participant/{study.token}/labels", label),
                       (f"/api/participant/{study.token}/questionnaire", key)):
        r = _post_raw(client, path, body)
        assert r.status_code == 422, r.text
        assert "NUL" in r.json()["detail"]
    with session_factory() as session:
        assert session.scalar(select(func.count(Label.id))) == 0


@pytest.mark.parametrize("depth", [33, 900, 5000])
def test_a_deeply_nested_json_body_is_a_422(client: TestClient, study: Study, depth: int) -> None:
    body = '{"from_stage": 0, "answers": {"a": ' + "[" * depth + "]" * depth + "}}"
    r = _post_raw(client, f"/api/participant/{study.token}/questionnaire", body)
    assert r.status_code == 422, r.text
    assert "nested deeper" in r.json()["detail"]
