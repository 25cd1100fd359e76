"""Researcher access: password hashing, login, sessions, CSRF, rate limit, and participants kept out."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from datetime import timedelta

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from httpx import Response
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.accounts import auth
from app.accounts import service as accounts
from app.experiments import routes as researcher_routes
from app.main import create_app
from app.models import ResearcherAccount, ServerSecret, utcnow
from app.settings import Settings
from tests.app.conftest import PASSWORD, csrf_from, login, page_csrf, set_test_password


def _is_login_redirect(response: Response, path: str) -> bool:
    return response.status_code == 303 and response.headers["location"].startswith("/login?next=")


# --- passwords ------------------------------------------------------------------------------


def test_password_hash_is_scrypt_with_salt_and_parameters() -> None:
    stored = auth.hash_password(PASSWORD)
    assert PASSWORD not in stored
    scheme, params, salt, digest = stored.split("$")
    assert scheme == "scrypt" and params == "n=16384,r=8,p=1"
    assert len(salt) >= 16 and len(digest) >= 32
    assert auth.hash_password(PASSWORD) != stored  # a fresh random salt each time
    assert auth.verify_password(PASSWORD, stored)
    assert not auth.verify_password(PASSWORD + "!", stored)
    assert not auth.verify_password("", stored)


@pytest.mark.parametrize("stored", ["", "plain", "bcrypt$x$y$z", "scrypt$n=16384,r=8$AAAA$BBBB", "scrypt$n=x$a$b"])
def test_malformed_hash_never_verifies(stored: str) -> None:
    assert not auth.verify_password(PASSWORD, stored)


def test_password_from_environment_is_stored_hashed(
    settings: Settings, session_factory: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RESEARCHER_PASSWORD", PASSWORD)
    # Settings are read from the environment when a process starts.
    app = create_app(Settings(database_url=settings.database_url, data_dir=settings.data_dir))
    try:
        with session_factory() as session:
            account = session.scalar(select(ResearcherAccount))
            assert account is not None and account.username == "researcher"
            assert PASSWORD not in account.password_hash
            assert account.password_hash.startswith("scrypt$")
            assert auth.verify_password(PASSWORD, account.password_hash)
        with TestClient(app) as client:
            assert login(client).status_code == 303
            assert client.get("/", follow_redirects=False).status_code == 200
    finally:
        app.state.engine.dispose()


def test_first_start_generates_and_prints_a_password_once(
    settings: Settings, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("RESEARCHER_PASSWORD", raising=False)
    app = create_app(settings)
    printed = capsys.readouterr().err
    match = re.search(r"username: researcher\s+password: (\S+)", printed)
    assert match, printed
    try:
        with TestClient(app) as client:
            assert login(client, match.group(1)).status_code == 303
    finally:
        app.state.engine.dispose()
    second = create_app(settings)  # a restart, or a second web process
    second.state.engine.dispose()
    assert "password" not in capsys.readouterr().err


# --- login and sessions ---------------------------------------------------------------------


def test_every_researcher_route_requires_login(client: TestClient) -> None:
    checked = 0
    for route in researcher_routes.router.routes:
        assert isinstance(route, APIRoute)
        if route.path in ("/login", "/logout"):
            continue
        path = re.sub(r"\{[^}]+\}", "1", route.path)
        for method in route.methods:
            response = client.request(method, path, follow_redirects=False, headers={"accept": "text/html"})
            if path.startswith("/api/"):
                assert response.status_code == 401, (method, path)
                assert response.json()["detail"] == "researcher login required"
            else:
                assert _is_login_redirect(response, path), (method, path, response.status_code)
            checked += 1
    assert checked >= 10


def test_html_redirect_keeps_the_page_and_api_gets_401(client: TestClient) -> None:
    response = client.get("/experiments/new?x=1", follow_redirects=False, headers={"accept": "text/html"})
    assert response.headers["location"] == "/login?next=%2Fexperiments%2Fnew%3Fx%3D1"
    response = client.get("/experiments/new", follow_redirects=False, headers={"accept": "application/json"})
    assert response.status_code == 401
    assert client.get("/api/researcher/experiments").status_code == 401


def test_login_goes_to_next_but_never_off_site(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    set_test_password(session_factory)
    assert login(client, next="/experiments/new").headers["location"] == "/experiments/new"
    client.cookies.clear()
    assert login(client, next="//evil.example/x").headers["location"] == "/"
    client.cookies.clear()
    assert login(client, next="https://evil.example/").headers["location"] == "/"


def test_wrong_password_is_rejected(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    set_test_password(session_factory)
    response = login(client, "wrong password")
    assert response.status_code == 401
    assert "Wrong username or password" in response.text
    assert _is_login_redirect(client.get("/", follow_redirects=False), "/")
    assert login(client, PASSWORD, username="admin").status_code == 401


def test_session_cookie_is_signed_httponly_samesite(researcher_client: TestClient) -> None:
    client = researcher_client
    client.cookies.clear()
    response = login(client)
    cookie = response.headers["set-cookie"]
    assert cookie.startswith(f"{auth.SESSION_COOKIE}=")
    assert "httponly" in cookie.lower()
    assert "samesite=lax" in cookie.lower()
    assert "path=/" in cookie.lower()
    assert PASSWORD not in cookie
    assert client.get("/", follow_redirects=False).status_code == 200
    # A tampered cookie (another user id, same signature) is no session at all.
    value = client.cookies[auth.SESSION_COOKIE]
    body, mac = value.split(".")
    # The jar holds the server's cookie under its domain: replace it, not add a second one beside it.
    client.cookies.clear()
    client.cookies.set(auth.SESSION_COOKIE, body[:-2] + ("AA" if body[-2:] != "AA" else "BB") + "." + mac)
    assert _is_login_redirect(client.get("/", follow_redirects=False), "/")


def test_login_page_sets_an_anonymous_session_that_grants_nothing(client: TestClient) -> None:
    response = client.get("/login")
    assert auth.SESSION_COOKIE in response.headers["set-cookie"]
    assert csrf_from(response)
    assert _is_login_redirect(client.get("/", follow_redirects=False), "/")


def test_signing_key_is_shared_by_every_web_process(
    settings: Settings, session_factory: sessionmaker[Session], researcher_client: TestClient
) -> None:
    def signing_keys() -> list[ServerSecret]:
        with session_factory() as session:
            return list(session.scalars(select(ServerSecret).where(ServerSecret.name == auth.SIGNING_SECRET_NAME)))

    (key,) = signing_keys()
    other = create_app(settings)  # a second process on the same database
    try:
        with TestClient(other) as second:
            second.cookies.set(auth.SESSION_COOKIE, researcher_client.cookies[auth.SESSION_COOKIE])
            assert second.get("/", follow_redirects=False).status_code == 200
        assert [k.value for k in signing_keys()] == [key.value]  # the second one made none of its own
    finally:
        other.state.engine.dispose()


def test_changing_the_password_ends_existing_sessions(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    set_test_password(session_factory, "a new password")
    assert _is_login_redirect(researcher_client.get("/", follow_redirects=False), "/")


def test_logout_needs_csrf_and_ends_the_session(researcher_client: TestClient) -> None:
    client = researcher_client
    token = page_csrf(client)
    assert client.post("/logout", data={}, follow_redirects=False).status_code == 403
    assert client.post("/logout", data={"csrf_token": "wrong"}, follow_redirects=False).status_code == 403
    assert client.get("/", follow_redirects=False).status_code == 200  # still logged in
    response = client.post("/logout", data={"csrf_token": token}, follow_redirects=False)
    assert response.status_code == 303 and response.headers["location"] == "/login"
    assert _is_login_redirect(client.get("/", follow_redirects=False), "/")


def test_an_old_cookie_after_logout_opens_nothing(
    researcher_client: TestClient, settings: Settings, study: object
) -> None:
    client = researcher_client
    experiment_id = study.experiment_id  # type: ignore[attr-defined]
    old_cookie = client.cookies[auth.SESSION_COOKIE]
    export = f"/experiments/{experiment_id}/export/labels.csv"
    assert client.get(export).status_code == 200
    assert client.post("/logout", data={"csrf_token": page_csrf(client)}, follow_redirects=False).status_code == 303
    other = create_app(settings)  # another web process: the end is in the database, not in memory
    try:
        with TestClient(other) as replay:
            replay.cookies.set(auth.SESSION_COOKIE, old_cookie)
            assert replay.get("/api/researcher/experiments").status_code == 401
            assert _is_login_redirect(replay.get("/", follow_redirects=False), "/")
            assert replay.get(export, follow_redirects=False).status_code == 401  # a download: no login page
            assert replay.get(export, headers={"accept": "application/json"}).status_code == 401
    finally:
        other.state.engine.dispose()


def test_log_out_everywhere_ends_every_session_of_that_account_only(
    researcher_client: TestClient, settings: Settings, session_factory: sessionmaker[Session]
) -> None:
    with session_factory() as session:
        accounts.create_account(session, username="ada", password="ada's own password")
    app = create_app(settings)
    try:
        with TestClient(app) as laptop, TestClient(app) as ada:
            assert login(laptop).status_code == 303  # the researcher on a second device
            assert login(ada, "ada's own password", username="ada").status_code == 303
            response = researcher_client.post(
                "/logout/everywhere", data={"csrf_token": page_csrf(researcher_client)}, follow_redirects=False
            )
            assert response.status_code == 303 and response.headers["location"] == "/login"
            assert _is_login_redirect(researcher_client.get("/", follow_redirects=False), "/")
            assert _is_login_redirect(laptop.get("/", follow_redirects=False), "/")
            assert ada.get("/", follow_redirects=False).status_code == 200  # another account's session lives on
    finally:
        app.state.engine.dispose()


def test_sessions_time_out_idle_and_absolute(
    researcher_client: TestClient, session_factory: sessionmaker[Session], settings: Settings
) -> None:
    policy = accounts.SessionPolicy.from_settings(settings.model_copy(update={"session_idle_minutes": 30, "session_max_hours": 8}))
    start = utcnow()
    with session_factory() as session:
        account = accounts.get_account(session, "researcher")
        raw = accounts.open_session(session, account=account, address="192.0.2.1", now=start)
        # Busy: a request every 20 minutes keeps it alive, up to the absolute limit.
        for minutes in range(20, 8 * 60, 20):
            assert accounts.live_session(session, raw=raw, policy=policy, now=start + timedelta(minutes=minutes))
        assert accounts.live_session(session, raw=raw, policy=policy, now=start + timedelta(hours=8)) is None
        idle = accounts.open_session(session, account=account, address="192.0.2.1", now=start)
        assert accounts.live_session(session, raw=idle, policy=policy, now=start + timedelta(minutes=29))
        assert accounts.live_session(session, raw=idle, policy=policy, now=start + timedelta(minutes=60)) is None
        assert accounts.live_session(session, raw="not a session", policy=policy, now=start) is None


def test_a_short_idle_setting_ends_a_real_session(settings: Settings, session_factory: sessionmaker[Session]) -> None:
    set_test_password(session_factory)
    app = create_app(settings.model_copy(update={"session_idle_minutes": 0.5 / 60}))  # half a second
    try:
        with TestClient(app) as client:
            assert login(client).status_code == 303
            assert client.get("/", follow_redirects=False).status_code == 200
            time.sleep(0.7)
            assert _is_login_redirect(client.get("/", follow_redirects=False), "/")
    finally:
        app.state.engine.dispose()


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_cookie_secure_setting(settings: Settings, session_factory: sessionmaker[Session]) -> None:
    set_test_password(session_factory)
    cases = [  # (COOKIE_SECURE, PUBLIC_URL, served over, Secure expected)
        (True, None, "http", True), (False, None, "https", False), (None, None, "http", False),
        (None, None, "https", True), (None, "https://lab.example", "http", True),
    ]  # fmt: skip
    for secure, public_url, scheme, expected in cases:
        app = create_app(settings.model_copy(update={"cookie_secure": secure, "public_url": public_url}))
        try:
            with TestClient(app, base_url=f"{scheme}://testserver") as client:
                cookie = client.get("/login").headers["set-cookie"].lower()
                assert ("; secure" in cookie) is expected, (secure, public_url, scheme, cookie)
                if expected == (scheme == "https"):  # a cookie the client sends back: log in for real
                    assert "; secure" in login(client).headers["set-cookie"].lower() or not expected
        finally:
            app.state.engine.dispose()


def test_login_form_needs_csrf(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    set_test_password(session_factory)
    response = client.post("/login", data={"username": "researcher", "password": PASSWORD}, follow_redirects=False)
    assert response.status_code == 403
    assert "nothing was changed" in response.text
    assert _is_login_redirect(client.get("/", follow_redirects=False), "/")


# --- rate limit (the counters themselves: tests/app/accounts/test_login_limit.py) ----------------------


def test_login_rate_limit(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    set_test_password(session_factory)
    for _ in range(Settings().login_max_failures):
        assert login(client, "guess").status_code == 401
    response = login(client, PASSWORD)  # from the same address, even the right password waits now
    assert response.status_code == 429
    assert int(response.headers["retry-after"]) >= 1
    assert "Too many failed logins" in response.text
    assert _is_login_redirect(client.get("/", follow_redirects=False), "/")


def test_a_correct_login_takes_its_count_back(client: TestClient, session_factory: sessionmaker[Session]) -> None:
    set_test_password(session_factory)
    for _ in range(Settings().login_max_failures - 1):
        assert login(client, "guess").status_code == 401
    assert login(client).status_code == 303
    client.cookies.clear()
    assert login(client, "typo").status_code == 401  # a fresh count: not the last straw
    assert login(client).status_code == 303


def test_a_disabled_account_cannot_log_in_and_its_sessions_end(
    researcher_client: TestClient, session_factory: sessionmaker[Session]
) -> None:
    with session_factory() as session:
        account = accounts.get_account(session, "researcher")
        assert accounts.set_disabled(session, account=account, disabled=True, now=utcnow()) == 1
    assert _is_login_redirect(researcher_client.get("/", follow_redirects=False), "/")
    researcher_client.cookies.clear()
    response = login(researcher_client)
    assert response.status_code == 403 and "disabled" in response.text
    assert login(researcher_client, "wrong").status_code == 401  # without the password, nothing is told
    with session_factory() as session:
        accounts.set_disabled(session, account=accounts.get_account(session, "researcher"), disabled=False, now=utcnow())
    researcher_client.cookies.clear()
    assert login(researcher_client).status_code == 303


# --- participants are not researchers -------------------------------------------------------


@pytest.fixture
def participant_client(client: TestClient, study: object) -> Iterator[TestClient]:
    yield client


def test_participant_token_grants_no_researcher_access(participant_client: TestClient, study: object) -> None:
    client = participant_client
    token = study.token  # type: ignore[attr-defined]
    assert client.get(f"/p/{token}").status_code == 200  # their own page works
    for path in ("/", "/experiments/new", f"/experiments/{study.experiment_id}"):  # type: ignore[attr-defined]
        assert _is_login_redirect(client.get(path, follow_redirects=False), path)
        assert _is_login_redirect(client.get(f"{path}?token={token}", follow_redirects=False), path)
    api = "/api/researcher/experiments"
    assert client.get(api).status_code == 401
    assert client.get(api, headers={"authorization": f"Bearer {token}"}).status_code == 401
    client.cookies.set(auth.SESSION_COOKIE, token)
    assert client.get(api).status_code == 401
    assert client.post("/login", data={"username": "researcher", "password": token}).status_code in (401, 403)


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("/experiments/3", "/experiments/3"),
        ("/?a=b", "/?a=b"),
        (None, "/"),
        ("", "/"),
        ("//evil.example", "/"),
        ("/\\evil.example", "/"),
        ("/\t/evil.example", "/"),
        ("/\n/evil.example", "/"),
        ("https://evil.example", "/"),
        ("javascript:alert(1)", "/"),
    ],
)
def test_safe_next(target: str | None, expected: str) -> None:
    assert auth.safe_next(target) == expected


def test_a_form_sent_after_logout_returns_to_the_overview(client: TestClient) -> None:
    response = client.post("/experiments/1/archive", data={"csrf_token": "x"}, follow_redirects=False)
    assert response.status_code == 303 and response.headers["location"] == "/login?next=%2F"
