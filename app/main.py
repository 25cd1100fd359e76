"""The FastAPI application factory."""

from __future__ import annotations

import logging
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from sqlalchemy.exc import DataError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

from app import api_docs
from app.accounts import auth
from app.accounts import routes as accounts_routes
from app.clips import routes as clips_routes
from app.dashboard import routes as dashboard_routes
from app.db import make_engine, make_session_factory
from app.enrolment import routes as enrolment_routes
from app.errors import ErrorCode, ServiceError, error_body
from app.experiments import routes as experiments_routes
from app.experiments.uploads import MAX_SAMPLE_BYTES
from app.export import tables as export_tables
from app.export import routes as export_routes
from app.middleware import BodySizeLimit, JsonBodyCheck, SecurityHeaders
from app.participants import pages as participant_pages
from app.participants import routes as participant_routes
from app.raters import routes as raters_routes
from app.runs import routes as runs_routes
from app.settings import Settings, get_settings

FRONTEND = Path(__file__).resolve().parent.parent / "frontend"
log = logging.getLogger(__name__)

# The code of a framework error by its status (an unknown path, a wrong method, ...).
_HTTP_CODES = {404: ErrorCode.not_found, 405: ErrorCode.method_not_allowed, 413: ErrorCode.body_too_large}


def install_error_handlers(app: FastAPI) -> None:
    """Every error answers {"detail": ..., "code": ...} (app.errors), whoever raised it."""

    @app.exception_handler(ServiceError)
    async def _service_error(_request: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse(exc.body(), status_code=exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own list of problems stays the detail (each names its field and says why).
        return JSONResponse(error_body(jsonable_encoder(exc.errors()), ErrorCode.validation_error), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, ErrorCode.http_error)
        return JSONResponse(error_body(exc.detail, code), status_code=exc.status_code, headers=exc.headers)

    async def _out_of_range(_request: Request, _exc: Exception) -> JSONResponse:
        # An id beyond the database's integer range in a URL (PostgreSQL: DataError, SQLite's
        # driver: OverflowError) is bad input, not a server error.
        return JSONResponse(error_body("a value in the request is out of range", ErrorCode.out_of_range), status_code=422)

    app.add_exception_handler(DataError, _out_of_range)
    app.add_exception_handler(OverflowError, _out_of_range)

    @app.exception_handler(OperationalError)
    async def _database_unavailable(request: Request, exc: OperationalError) -> JSONResponse:
        # A locked or unreachable database is temporary: tell the client to retry, not a 500.
        # The operator sees the driver's reason (it may be lasting: e.g. a missing table).
        reason = str(exc.orig or exc).strip().partition("\n")[0]
        log.warning("database error on %s %s: %s", request.method, request.url.path, reason)
        return JSONResponse(
            error_body("the database is busy or unavailable; please retry", ErrorCode.database_unavailable),
            status_code=503,
            headers={"Retry-After": "1"},
        )

    @app.exception_handler(Exception)
    async def _internal_error(_request: Request, _exc: Exception) -> JSONResponse:
        # Starlette logs the traceback and re-raises after this answer; the client gets no details.
        return JSONResponse(error_body("internal server error", ErrorCode.internal_error), status_code=500)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    # FastAPI's own /docs and /redoc need a CDN and inline script, which the CSP forbids: off;
    # API_DOCS=true serves our own page with local assets instead (app/api_docs.py).
    app = FastAPI(title="RbRL studio", version="0.1.0", docs_url=None, redoc_url=None)
    app.state.settings = settings
    app.state.engine = make_engine(
        settings.database_url,
        sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms,
        lock_timeout_ms=settings.sqlite_busy_timeout_ms,
    )
    app.state.session_factory = make_session_factory(app.state.engine)
    app.state.templates = Jinja2Templates(directory=str(FRONTEND / "templates"))
    # The export links on the researcher's pages name the service's tables, so they cannot drift.
    app.state.templates.env.globals["export_tables"] = export_tables.TABLES
    auth.install(app)  # researcher login: signing key, account, handlers, csrf_field() in templates
    clips_routes.install(app)  # the clip URL key; clip_url() in templates
    install_error_handlers(app)

    # Inside the size limit: every JSON body is checked once here (non-finite numbers, NUL in text).
    app.add_middleware(JsonBodyCheck)
    # JSON bodies are small; sample-video uploads are checked again, exactly, by their route.
    app.add_middleware(
        BodySizeLimit, default_bytes=256 * 1024, upload_bytes=MAX_SAMPLE_BYTES + 1024 * 1024, upload_path_part="/samples"
    )
    app.add_middleware(SecurityHeaders)
    app.mount("/static", StaticFiles(directory=str(FRONTEND / "static")), name="static")
    # One router per feature (docs/layout.md).
    for router in (
        participant_routes.router, clips_routes.router, participant_pages.router, enrolment_routes.router,
        accounts_routes.router, experiments_routes.router, raters_routes.router, dashboard_routes.router,
        export_routes.router, runs_routes.router,
    ):
        app.include_router(router)
    if settings.api_docs:
        app.include_router(api_docs.router)
    return app
