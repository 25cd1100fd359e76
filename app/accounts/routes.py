"""The researcher's login: the login page, logging in (through the login limit), logging out of
this session or of every session of the account."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response

from app import pages
from app.accounts import auth, login_limit
from app.accounts import service as accounts
from app.accounts.auth import ResearcherCsrfDep
from app.deps import SessionDep
from app.models import utcnow

router = APIRouter()


@router.get("/login", response_class=HTMLResponse, include_in_schema=False)
def login_page(request: Request, db: SessionDep, next: str = "/") -> Response:
    target = auth.safe_next(next)
    if auth.current_researcher(request, db) is not None:
        return pages.redirect(target)
    # The login form's CSRF token needs a session: an anonymous one until the password is right.
    cookie = None if auth.csrf_token(request) else auth.open_session(request, account=None)
    response = pages.render(request, "researcher/login.html", {"next": target, "error": None, "username": auth.USERNAME})
    if cookie is not None:
        auth.write_session_cookie(request, response, cookie)
    return response


@router.post("/login", response_class=HTMLResponse, include_in_schema=False)
def login(request: Request, db: SessionDep, form: pages.FormDep) -> Response:
    fields = pages.form_texts(form)
    target = auth.safe_next(fields.get("next"))
    username = fields.get("username", "").strip() or auth.USERNAME
    context = {"next": target, "username": username}
    auth.verify_csrf(request, fields.get(auth.CSRF_FIELD))
    outcome = login_limit.authenticate(
        db, username=username, password=fields.get("password", ""), address=auth.client_address(request),
        limits=auth.auth_state(request).limits, now=utcnow(),
    )  # fmt: skip
    if outcome.retry_after_s is not None:
        wait = int(outcome.retry_after_s) + 1
        response = pages.render(
            request, "researcher/login.html",
            {**context, "error": f"Too many failed logins. Wait {wait} seconds, then try again."},
            status_code=429,
        )  # fmt: skip
        response.headers["Retry-After"] = str(wait)
        return response
    if outcome.disabled:
        return pages.render(
            request, "researcher/login.html",
            {**context, "error": "This account is disabled. Ask the lab's administrator to enable it."},
            status_code=403,
        )  # fmt: skip
    if outcome.account is None:
        return pages.render(
            request, "researcher/login.html", {**context, "error": "Wrong username or password."}, status_code=401
        )
    response = pages.redirect(target)
    auth.set_session_cookie(request, response, account=outcome.account, db=db)
    return response


@router.post("/logout", include_in_schema=False)
def logout(request: Request, db: SessionDep, _csrf: auth.CsrfDep) -> Response:
    """End this session on the server (an old copy of the cookie opens nothing) and drop the cookie."""
    auth.end_session(request, db)
    response = pages.redirect("/login")
    auth.clear_session_cookie(request, response)
    return response


@router.post("/logout/everywhere", include_in_schema=False)
def logout_everywhere(request: Request, db: SessionDep, researcher: ResearcherCsrfDep) -> Response:
    """End every session of this researcher's account, on every device."""
    accounts.end_all_sessions(db, account_id=researcher.id, now=utcnow())
    response = pages.redirect("/login")
    auth.clear_session_cookie(request, response)
    return response
