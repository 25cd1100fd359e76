"""GET /docs: the API's reference, read from /openapi.json by a script of our own.

FastAPI's stock /docs and /redoc load Swagger UI from a CDN and start it with an inline script,
both of which the app's Content-Security-Policy forbids (and a study server should not depend on
a CDN). So they are off, and with API_DOCS=true this page, with local assets only, takes their
place. /openapi.json is always served.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from app import pages

router = APIRouter()


@router.get("/docs", response_class=HTMLResponse, include_in_schema=False)
def api_docs(request: Request) -> HTMLResponse:
    return pages.render(request, "api_docs.html", {})
