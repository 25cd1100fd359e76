"""Researcher access: password hashing, signed session cookies, CSRF tokens, login rate limit.

Routes use two dependencies:

- ``ResearcherDep``: the logged-in ``ResearcherAccount``. Without a valid session, an HTML
  request is redirected to ``/login?next=...`` and an API request (path under ``/api/``, or
  one that asks for JSON) gets ``401 {"detail": ...}``. ``ResearcherDownloadDep`` (the CSV
  exports) always answers 401.
- ``ResearcherCsrfDep``: the same, and the request must carry the session's CSRF token (form
  field ``csrf_token`` or header ``X-CSRF-Token``); otherwise 403 and the route never runs.

Templates get ``csrf_field(request)`` (a hidden input) and ``csrf_token(request)`` as globals.

The cookie holds a JSON payload and its HMAC-SHA256 under a key kept in ``ServerSecret``, so
every web process signs and checks alike. A logged-in cookie names a row of
``researcher_session`` (app.accounts.service), so the server can end it: logout, "log out
everywhere", a password change, a disabled account, the idle and absolute time-outs. Each
researcher has a named account (``python -m app researchers add NAME``); the password of the
account ``researcher`` comes from ``RESEARCHER_PASSWORD`` or, on the first start without one, is
generated and printed once to stderr. Failed logins are limited in the database
(app.accounts.login_limit).
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import logging
import secrets
import sys
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import Depends, FastAPI, Request
from fastapi.responses import JSONResponse, Response
from markupsafe import Markup, escape
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError
from sqlalchemy.orm import Session, sessionmaker

from app import pages
from app.accounts import service as accounts
from app.accounts.login_limit import LoginLimits
from app.accounts.passwords import b64 as _b64
from app.accounts.passwords import hash_password, verify_password
from app.accounts.passwords import unb64 as _unb64
from app.deps import SessionDep
from app.errors import ErrorCode, error_body
from app.models import ResearcherAccount, ServerSecret, utcnow
from app.settings import Settings

log = logging.getLogger(__name__)

USERNAME = accounts.DEFAULT_USERNAME
PASSWORD_ENV = "RESEARCHER_PASSWORD"
SESSION_COOKIE = "rbrl_session"
CSRF_FIELD = "csrf_token"
CSRF_HEADER = "x-csrf-token"
SIGNING_SECRET_NAME = "session_signing_key"


# --- accounts and secrets -------------------------------------------------------------------


def set_password(session: Session, *, password: str, username: str = USERNAME) -> ResearcherAccount:
    """Create the account or replace its password (commits). Its existing sessions end."""
    account = session.scalar(select(ResearcherAccount).where(ResearcherAccount.username == username))
    if account is None:
        account = ResearcherAccount(username=username, password_hash=hash_password(password))
        session.add(account)
        session.commit()
    else:
        accounts.change_password(session, account=account, password=password, now=utcnow())
    return account


def ensure_account(session: Session, *, password: str | None, username: str = USERNAME) -> str | None:
    """Make sure the researcher account exists; return a newly generated password, if one was made.

    With ``password`` (from the environment), the stored hash is made to match it. Without one,
    a missing account gets a random password, returned so the caller can show it once.
    """
    account = session.scalar(select(ResearcherAccount).where(ResearcherAccount.username == username))
    if password:
        if account is None or not verify_password(password, account.password_hash):
            try:
                set_password(session, password=password, username=username)
            except IntegrityError:  # another process created it at the same moment
                session.rollback()
                set_password(session, password=password, username=username)
        return None
    if account is not None:
        return None
    generated = secrets.token_urlsafe(12)
    session.add(ResearcherAccount(username=username, password_hash=hash_password(generated)))
    try:
        session.commit()
    except IntegrityError:  # another web process won the race; it prints its password
        session.rollback()
        return None
    return generated


def ensure_secret(session: Session, name: str) -> str:
    """A random secret shared by every web process, made on first use (commits)."""
    row = session.get(ServerSecret, name)
    if row is not None:
        return row.value
    session.add(ServerSecret(name=name, value=secrets.token_urlsafe(32)))
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
    row = session.get(ServerSecret, name, populate_existing=True)
    assert row is not None
    return row.value


# --- client address -------------------------------------------------------------------------


def client_address(request: Request) -> str:
    """The client's address: the peer's, or what a trusted proxy says (TRUSTED_PROXIES; uvicorn
    rewrites the peer only for those, see app.__main__.serve_command)."""
    return request.client.host if request.client else "unknown"


# --- signed session cookies -----------------------------------------------------------------


@dataclass
class AuthState:
    """Per-app auth state: the signing key (loaded on first need) and the session and login rules."""

    session_factory: sessionmaker[Session]
    password: str | None
    policy: accounts.SessionPolicy
    limits: LoginLimits
    cookie_secure: bool | None = None
    _key: bytes | None = None
    _lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)

    def key(self) -> bytes:
        if self._key is None:
            with self._lock:
                if self._key is None:
                    self.start()
        assert self._key is not None
        return self._key

    def start(self) -> None:
        """Load (or create) the signing key and the account; print a generated password once."""
        with self.session_factory() as session:
            secret = ensure_secret(session, SIGNING_SECRET_NAME)
            generated = ensure_account(session, password=self.password)
        self._key = hashlib.sha256(b"rbrl-session\x00" + secret.encode()).digest()
        if generated is not None:
            print(
                f"\nResearcher login created. username: {USERNAME}  password: {generated}\n"
                f"(shown only this once; set {PASSWORD_ENV} to choose your own)\n",
                file=sys.stderr,
                flush=True,
            )


def auth_state(request: Request) -> AuthState:
    return request.app.state.auth  # type: ignore[no-any-return]


def _sign(key: bytes, payload: dict[str, Any]) -> str:
    body = _b64(json.dumps(payload, separators=(",", ":"), sort_keys=True).encode())
    mac = _b64(hmac.new(key, body.encode("ascii"), hashlib.sha256).digest())
    return f"{body}.{mac}"


def _unsign(key: bytes, value: str, max_age_s: float) -> dict[str, Any] | None:
    body, sep, mac = value.partition(".")
    if not sep or not value.isascii():
        return None
    expected = _b64(hmac.new(key, body.encode("ascii"), hashlib.sha256).digest())
    if not hmac.compare_digest(mac.encode("ascii"), expected.encode("ascii")):
        return None
    try:
        payload = json.loads(_unb64(body))
    except ValueError:
        return None
    if not isinstance(payload, dict):
        return None
    issued = payload.get("iat")
    if not isinstance(issued, int) or not (0 <= time.time() - issued <= max_age_s):
        return None
    return payload


_UNREAD = object()


def read_session(request: Request) -> dict[str, Any] | None:
    """The verified payload of this request's session cookie (logged in or not), or None."""
    cached = getattr(request.state, "rbrl_session", _UNREAD)
    if cached is not _UNREAD:
        return cached  # type: ignore[no-any-return]
    raw = request.cookies.get(SESSION_COOKIE)
    state = auth_state(request)
    payload = _unsign(state.key(), raw, state.policy.absolute.total_seconds()) if raw else None
    request.state.rbrl_session = payload
    return payload


def _secure(request: Request) -> bool:
    """Whether cookies get ``Secure``: COOKIE_SECURE, else when served over HTTPS."""
    configured = auth_state(request).cookie_secure
    if configured is not None:
        return configured
    settings = getattr(request.app.state, "settings", None)
    public_url = getattr(settings, "public_url", None) or ""
    return request.url.scheme == "https" or public_url.startswith("https://")


def open_session(request: Request, *, account: ResearcherAccount | None, db: Session | None = None) -> str:
    """A new signed session (anonymous, or for ``account``) with a fresh CSRF token; the cookie value.

    A session for an account is also a row in ``researcher_session`` (made through ``db``, which
    commits), which the server can end. The request sees the new session at once
    (``csrf_token(request)``), so a page rendered after this call carries the new token;
    ``write_session_cookie`` puts it on the response.
    """
    key = auth_state(request).key()
    payload: dict[str, Any] = {"csrf": secrets.token_urlsafe(32), "iat": int(time.time())}
    if account is not None:
        if db is None:
            raise TypeError("a logged-in session needs the database session to record it in")
        payload["sid"] = accounts.open_session(db, account=account, address=client_address(request), now=utcnow())
    request.state.rbrl_session = payload
    return _sign(key, payload)


def end_session(request: Request, db: Session) -> None:
    """End this request's logged-in session on the server (logout); nothing if it has none."""
    payload = read_session(request)
    if payload and isinstance(payload.get("sid"), str):
        accounts.end_session(db, raw=payload["sid"], now=utcnow())


def write_session_cookie(request: Request, response: Response, value: str) -> None:
    response.set_cookie(
        SESSION_COOKIE,
        value,
        max_age=int(auth_state(request).policy.absolute.total_seconds()),
        path="/",
        httponly=True,
        samesite="lax",
        secure=_secure(request),
    )


def set_session_cookie(
    request: Request, response: Response, *, account: ResearcherAccount | None, db: Session | None = None
) -> str:
    """Open a new session on ``response``; returns its CSRF token."""
    write_session_cookie(request, response, open_session(request, account=account, db=db))
    return csrf_token(request)


def clear_session_cookie(request: Request, response: Response) -> None:
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="lax", secure=_secure(request))


# --- dependencies ---------------------------------------------------------------------------


class LoginRequired(Exception):
    """No valid researcher session: redirect (HTML) or 401 (API, or a download when `api`)."""

    def __init__(self, *, api: bool = False) -> None:
        super().__init__("researcher login required")
        self.api = api


class CsrfFailed(Exception):
    """A state-changing request without the session's CSRF token: 403."""


def wants_json(request: Request) -> bool:
    if request.url.path.startswith("/api/"):
        return True
    accept = request.headers.get("accept", "")
    return "application/json" in accept and "text/html" not in accept


def safe_next(target: str | None) -> str:
    """A same-site path to return to after login; anything else becomes ``/``."""
    if not target or not target.startswith("/") or target.startswith("//") or "\\" in target:
        return "/"
    if any(ch.isspace() or ord(ch) < 0x20 or ord(ch) == 0x7F for ch in target):
        return "/"  # browsers drop tabs and newlines: "/\t/evil.example" would become "//evil.example"
    return target


def current_researcher(request: Request, db: Session) -> ResearcherAccount | None:
    """The logged-in researcher, or None: no cookie, a bad signature, or a session that ended
    (logout, password change, disabled account) or timed out (idle or absolute)."""
    payload = read_session(request)
    if not payload or not isinstance(payload.get("sid"), str):
        return None
    row = accounts.live_session(db, raw=payload["sid"], policy=auth_state(request).policy, now=utcnow())
    return row.account if row is not None else None


def require_researcher(request: Request, db: SessionDep) -> ResearcherAccount:
    """Dependency: the logged-in researcher, else ``LoginRequired`` (redirect or 401)."""
    account = current_researcher(request, db)
    if account is None:
        raise LoginRequired()
    request.state.researcher = account
    return account


ResearcherDep = Annotated[ResearcherAccount, Depends(require_researcher)]


def require_researcher_download(request: Request, db: SessionDep) -> ResearcherAccount:
    """Dependency for a download (a CSV export): as ``require_researcher``, but 401 without a
    session, never a redirect, so a script fetching it sees the refusal, not a login page."""
    try:
        return require_researcher(request, db)
    except LoginRequired:
        raise LoginRequired(api=True) from None


ResearcherDownloadDep = Annotated[ResearcherAccount, Depends(require_researcher_download)]


def csrf_token(request: Request) -> str:
    """This session's CSRF token, for a form's hidden ``csrf_token`` field ("" without a session)."""
    payload = read_session(request)
    return str(payload.get("csrf", "")) if payload else ""


def csrf_field(request: Request) -> Markup:
    """The hidden form input that carries the CSRF token."""
    return Markup(f'<input type="hidden" name="{CSRF_FIELD}" value="{escape(csrf_token(request))}">')


def verify_csrf(request: Request, token: str | None) -> None:
    """Raise ``CsrfFailed`` unless ``token`` is this session's CSRF token."""
    expected = csrf_token(request)
    if not expected or not token or not hmac.compare_digest(token.encode(), expected.encode()):
        raise CsrfFailed()


async def submitted_csrf_token(request: Request) -> str | None:
    """The token a request carries: the ``X-CSRF-Token`` header, else the form field."""
    header = request.headers.get(CSRF_HEADER)
    if header:
        return header
    content_type = request.headers.get("content-type", "")
    if content_type.startswith(("application/x-www-form-urlencoded", "multipart/form-data")):
        form = await request.form()  # Starlette caches it; the route's Form() fields reuse it
        value = form.get(CSRF_FIELD)
        return value if isinstance(value, str) else None
    return None


async def require_csrf(request: Request) -> None:
    """Dependency: the request carries the session's CSRF token, else 403."""
    verify_csrf(request, await submitted_csrf_token(request))


async def require_researcher_csrf(request: Request, researcher: ResearcherDep) -> ResearcherAccount:
    """Dependency for state-changing researcher routes: logged in, then a valid CSRF token."""
    await require_csrf(request)
    return researcher


CsrfDep = Annotated[None, Depends(require_csrf)]
ResearcherCsrfDep = Annotated[ResearcherAccount, Depends(require_researcher_csrf)]


# --- wiring ---------------------------------------------------------------------------------


def _login_required(request: Request, exc: Exception) -> Response:
    if wants_json(request) or getattr(exc, "api", False):
        return JSONResponse(
            error_body("researcher login required", ErrorCode.login_required),
            status_code=401,
            headers={"WWW-Authenticate": "Cookie"},
        )
    if request.method in ("GET", "HEAD"):
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    else:  # a form sent after the session ended: come back to the overview, not to a POST-only URL
        target = "/"
    return pages.redirect(f"/login?next={quote(target, safe='')}")


_CSRF_MESSAGE = (
    "This form was refused because its security token is missing or out of date (nothing was changed). "
    "Go back, reload the page and submit it again."
)


def _csrf_failed(request: Request, _exc: Exception) -> Response:
    if wants_json(request):
        return JSONResponse(
            error_body("missing or invalid CSRF token; nothing was changed", ErrorCode.csrf_failed), status_code=403
        )
    return pages.render(
        request, "researcher/error.html", {"title": "Form refused", "message": _CSRF_MESSAGE, "back": "/"},
        status_code=403,
    )  # fmt: skip


def researcher_password(settings: Settings) -> str | None:
    """The configured password (RESEARCHER_PASSWORD), if any."""
    secret = settings.researcher_password
    return secret.get_secret_value() or None if secret is not None else None


def install(app: FastAPI) -> None:
    """Set up auth on an app made by ``create_app``: state, exception handlers, template globals.

    The signing key and the account are made now if the database is ready (so a generated
    password is printed at start-up), else on the first request that needs them.
    """
    settings: Settings = app.state.settings
    state = AuthState(
        session_factory=app.state.session_factory,
        password=researcher_password(settings),
        policy=accounts.SessionPolicy.from_settings(settings),
        limits=LoginLimits.from_settings(settings),
        cookie_secure=settings.cookie_secure,
    )
    app.state.auth = state
    app.add_exception_handler(LoginRequired, _login_required)
    app.add_exception_handler(CsrfFailed, _csrf_failed)
    templates = getattr(app.state, "templates", None)
    if templates is not None:
        templates.env.globals["csrf_field"] = csrf_field
        templates.env.globals["csrf_token"] = csrf_token
    try:
        state.key()
    except (OperationalError, ProgrammingError):  # not migrated yet: try again on first use
        log.info("auth set-up deferred: the database is not ready")
        state._key = None


__all__ = [
    "CsrfDep",
    "ResearcherCsrfDep",
    "ResearcherDep",
    "ResearcherDownloadDep",
    "csrf_field",
    "csrf_token",
    "hash_password",
    "install",
    "require_csrf",
    "require_researcher",
    "verify_csrf",
    "verify_password",
]
