"""Security headers on every response; oversized bodies refused before they are read."""

from __future__ import annotations

import uuid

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
