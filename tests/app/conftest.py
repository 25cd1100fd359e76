"""Researcher-side fixtures: a client logged in through the real login form."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient
from httpx import Response
from sqlalchemy.orm import Session, sessionmaker

from app.accounts import auth

PASSWORD = "correct horse battery staple"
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
    with session_factory() as session:
        auth.set_password(session, password=password)


@pytest.fixture
def researcher_client(client: TestClient, session_factory: sessionmaker[Session]) -> TestClient:
    """The app's TestClient, logged in as the researcher."""
    set_test_password(session_factory)
    response = login(client)
    assert response.status_code == 303, response.text
    return client
